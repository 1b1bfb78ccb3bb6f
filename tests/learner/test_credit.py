"""``rfp diagnose --what credit``: the reward's pull on groups of candidates, on a
real Strecha pair with pretrained XFeat and PoseLib."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from common.config import load_config
from common.data import build_dataset
from common.detection import image_to_tensor
from common.models.registry import build_backbone
from learner import credit
from learner.diagnose import DiagnoseConfig, main
from learner.learner import Learner
from rollout.pool import make_pool
from tests.conftest import SHARED

SETTINGS = [
    "model.backbone=xfeat",
    "data.source=pairs",
    f"data.path={SHARED / 'data' / 'train' / 'strecha' / 'fountain_p11'}",
    "data.max_image_dim=256",
    "sampling.num_keypoints=300",
    "sampling.replacement=false",
    "sampling.candidates=rank",
    "sampling.num_candidates=500",
    "sampling.spread=1.5",
    "sampling.keypoint_samples=4",
    "sampling.match_samples=2",
    "sampling.baseline=loo",
    "sampling.loss_cap=20",
    "estimator.name=poselib",
    "train.workers=0",
    "train.train_groups=[heatmap_head]",
]


@pytest.fixture(scope="module")
def setup():
    config = load_config(None, SETTINGS)
    pair = build_dataset(config.data, "train")[0]
    return config, pair


def test_local_std_hand_worked():
    image = np.zeros((20, 20), np.uint8)
    image[:, 10:] = 255
    s = credit.local_std(image)
    assert s[10, 0] == 0.0 and s[10, 19] == 0.0  # flat windows
    # Column 10's window holds columns 6..14: 4 black and 5 white, so the
    # standard deviation is 255 sqrt(f (1 - f)) with f = 5/9.
    assert s[10, 10] == pytest.approx(255 * math.sqrt(5 / 9 * 4 / 9))


def test_fifths_are_equal_groups_in_rank_order():
    values = np.array([9.0, 0.0, 5.0, 1.0, 8.0, 2.0, 7.0, 3.0, 6.0, 4.0])
    groups = credit.fifths(values)
    assert np.bincount(groups).tolist() == [2, 2, 2, 2, 2]
    assert groups[values.argsort()].tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]


def test_labels_partition_the_support_and_pulls_of_a_partition_sum_to_zero(setup):
    config, pair = setup
    model, _ = build_backbone(config.model)
    learner = Learner(config, model)
    labels = credit.candidate_labels(learner, pair)
    with torch.no_grad():
        ld = learner.policy.forward(pair.image0)[0][0].numpy()
    support = np.isfinite(ld)
    for name, groups in credit.BINS.items():
        lab = labels[0][name]
        assert ((lab >= 0) == support).all(), name
        assert lab.max() == len(groups) - 1
    assert np.bincount(labels[0]["rank"][support]).tolist() == [100] * 5
    # Group 0 is the strongest fifth: every score in it beats every one in 1.
    r = labels[0]["rank"]
    assert ld[r == 0].min() >= ld[r == 1].max()
    # Half the MNN matches of pretrained XFeat on this pair are right.
    shares = np.bincount(labels[0]["match"][support], minlength=3) / support.sum()
    assert 0.1 < shares[0] < 0.9 and shares[2] > 0
    blackbox = make_pool(config)
    try:
        grads, losses = credit.pixel_credit(learner, blackbox, pair, step=0)
    finally:
        blackbox.close()
    assert losses.shape == (8,) and (losses <= 20).all()
    for arm, g in grads.items():
        # Off the support nothing can be drawn, so nothing is pulled there.
        assert not g[0][~support].any(), arm
        pulls = credit.group_pulls(g, labels)
        scale = np.abs(pulls["rank"]).max()
        assert scale > 0, arm
        for name, p in pulls.items():
            # The density is normalised and its spread fixed: raising every
            # candidate by the same amount changes no draw's probability.
            assert abs(p.sum()) < 1e-6 * scale, (arm, name)


def test_pixel_pull_is_the_gradient_training_follows(setup):
    """Through the network's log-score maps, the pixel gradient gives exactly the
    weights' gradient of Learner.backward (the reliability head reaches the
    descriptors nowhere, so only the key-point term trains it)."""
    config, pair = setup
    blackbox = make_pool(config)
    try:
        model, _ = build_backbone(config.model)
        grads, _ = credit.pixel_credit(Learner(config, model), blackbox, pair, step=3)
        trained = Learner(config, build_backbone(config.model)[0])
        samples, tasks = trained.sample([pair], [0], step=3)
        trained.zero_grad()
        trained.backward(samples, blackbox.run(tasks))
    finally:
        blackbox.close()
    params = [p for p in trained.model.net.heatmap_head.parameters()]
    expected = [p.grad.clone() for p in params]
    model.train(True)
    maps = []
    for image in (pair.image0, pair.image1):
        score, _ = model(image_to_tensor(image))
        maps.append(model.keypoint_logits(score, image.shape[:2])[0])
    heads = list(model.net.heatmap_head.parameters())
    vjp = torch.autograd.grad(
        maps,
        heads,
        grad_outputs=[
            torch.as_tensor(g).view_as(m).float()
            for g, m in zip(grads["reward"], maps, strict=True)
        ],
    )
    assert any(e.abs().max() > 0 for e in expected)
    for got, want in zip(vjp, expected, strict=True):
        torch.testing.assert_close(
            got,
            want,
            rtol=1e-4,
            atol=1e-6 * float(max(e.abs().max() for e in expected)),
        )


def test_diagnose_credit_writes_its_report(tmp_path, setup):
    cfg = DiagnoseConfig(
        what="credit",
        overrides=tuple(SETTINGS),
        pairs=2,
        estimates=2,
        output=str(tmp_path),
    )
    path = main(cfg)
    result = json.loads(path.read_text())
    for name in ("credit.md", "credit.png", "credit_map.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert len(result["pairs"]) == 2 and len(result["loss_mean"]) == 2
    for name, rows in result["summary"].items():
        assert [r["group"] for r in rows] == list(credit.BINS[name])
        for arm in ("reward", "control"):
            mean, lo, hi = np.array([r[arm] for r in rows]).T  # (3, G)
            assert (lo <= mean + 1e-12).all() and (mean <= hi + 1e-12).all()
            assert abs(mean.sum()) < 1e-6 * np.abs(mean).max()
        assert len(result["pulls"]["reward"][name]) == 2  # pairs
        assert np.asarray(result["pulls"]["reward"][name]).shape == (2, 2, len(rows))


def test_match_binning_reads_the_strongest_candidates_when_every_pixel_is_one():
    config = load_config(None, [*SETTINGS, "sampling.candidates=image"])
    pair = build_dataset(config.data, "train")[0]
    learner = Learner(config, build_backbone(config.model)[0])
    labels = credit.candidate_labels(learner, pair)
    with torch.no_grad():
        ld = learner.policy.forward(pair.image0)[0][0].numpy()
    assert (labels[0]["rank"] >= 0).all()  # every pixel is drawn from
    read = labels[0]["match"] >= 0
    assert read.sum() == credit.MATCH_CANDIDATES < ld.size
    assert ld[read].min() >= ld[~read].max()
