"""``rfp diagnose --what objective``: the scores recomputed by a second method
(brute-force mutual nearest neighbours and a hand-written Sampson error), and the
same draws for every network, so a network and its zero displacement differ by
exactly nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.config import ModelConfig, load_config
from common.data import build_dataset
from common.models.registry import build_backbone
from learner.diagnose import DiagnoseConfig, main
from learner.objective import MEASURES, pair_scores, scaled
from learner.policy import KeypointPolicy
from tests.conftest import SHARED
from tests.helpers.epipolar import sampson_sq

FOUNTAIN = SHARED / "data" / "train" / "strecha" / "fountain_p11"
SETTINGS = (
    "model.backbone=xfeat",
    "data.source=pairs",
    f"data.path={FOUNTAIN}",
    "data.max_image_dim=256",
    "sampling.num_keypoints=300",
    "sampling.num_candidates=500",
    "sampling.candidates=rank",
    "sampling.replacement=false",
    "sampling.spread=1.5",
    "sampling.match_threshold=0.004",
)


def test_scores_match_a_second_computation():
    config = load_config(None, list(SETTINGS))
    pair = build_dataset(config.data, "train")[0]
    model, _ = build_backbone(config.model)
    model.eval()
    sc = config.sampling

    def policy():
        return KeypointPolicy(model, sc, torch.Generator().manual_seed(3))

    scores = pair_scores(policy(), pair, 2, sc)
    with torch.no_grad():
        p = policy()
        _, k0, d0, _, _ = p.draw(pair.image0, 2)
        _, k1, d1, _, _ = p.draw(pair.image1, 2)
    assert scores.shape == (2, len(MEASURES))
    for x in range(2):
        sim = (d0[x] @ d1[x].T).numpy()  # (N, M)
        fwd, bwd = sim.argmax(1), sim.argmax(0)
        i0 = np.flatnonzero(bwd[fwd] == np.arange(len(fwd)))
        m0, m1 = k0[x][i0].numpy(), k1[x][fwd[i0]].numpy()

        def norm(m, K):
            return (m - K[:2, 2]) / np.diag(K)[:2]

        err = sampson_sq(norm(m0, pair.K0), norm(m1, pair.K1), pair.T_0to1)
        true = int((err < 0.004**2).sum())
        paper = int((err < 1e-6).sum())
        false = len(i0) - true
        assert scores[x] == pytest.approx(
            [len(i0), true, paper, -true + sc.false_match_penalty * false]
        )
        assert 0 < paper < true < len(i0)  # the thresholds are told apart


def test_scaled_is_the_line_through_both_networks():
    a, _ = build_backbone(ModelConfig(backbone="xfeat"))
    b, _ = build_backbone(ModelConfig(backbone="xfeat"))
    with torch.no_grad():
        for p in b.parameters():
            p.add_(torch.randn_like(p))
    for s in (0.0, 1.0, -2.5):
        state = scaled(a, b, s)
        for k, v in a.state_dict().items():
            w = b.state_dict()[k]
            if not v.is_floating_point():  # batch-norm counters: the model's own
                assert torch.equal(state[k], w), k
                continue
            assert torch.allclose(state[k], v + s * (w - v), atol=1e-5), (k, s)


def test_the_same_draws_for_every_network(tmp_path):
    model, _ = build_backbone(ModelConfig(backbone="xfeat"))
    same, moved = tmp_path / "same.pt", tmp_path / "moved.pt"
    torch.save(model.net.state_dict(), same)
    with torch.no_grad():
        model.net.heatmap_head[2].bias.add_(0.5)
        model.net.keypoint_head[3].weight.mul_(1.5)
    torch.save(model.net.state_dict(), moved)
    cfg = DiagnoseConfig(
        what="objective",
        overrides=SETTINGS,
        pairs=2,
        estimates=2,
        weights=(f"same={same}", f"moved={moved}"),
        scales=(0.0, 1.0),
        output=str(tmp_path / "out"),
    )
    result = json.loads(main(cfg).read_text())
    assert list(result["scores"]) == ["reference", "same", "samex0", "moved", "movedx0"]
    summary = result["summary"]
    for name in ("same", "samex0", "movedx0"):
        for m in MEASURES:
            assert summary[name]["all"][m]["diff"] == 0.0, (name, m)
    assert any(summary["moved"]["all"][m]["diff"] != 0.0 for m in MEASURES)
    assert np.array(result["scores"]["reference"]).shape == (2, 2, len(MEASURES))
    assert (tmp_path / "out" / "objective.md").read_text().count("| moved all |") == 1


def test_objective_without_weights_says_what_it_needs(tmp_path):
    cfg = DiagnoseConfig(
        what="objective", overrides=SETTINGS, pairs=1, output=str(tmp_path)
    )
    with pytest.raises(ValueError, match="--weights"):
        main(cfg)


def test_a_repeated_name_is_refused(tmp_path):
    model, _ = build_backbone(ModelConfig(backbone="xfeat"))
    path = tmp_path / "w.pt"
    torch.save(model.net.state_dict(), path)
    cfg = DiagnoseConfig(
        what="objective",
        overrides=SETTINGS,
        pairs=1,
        weights=(f"a={path}", f"a={path}"),
        output=str(tmp_path / "out"),
    )
    with pytest.raises(ValueError, match="'a' is taken"):
        main(cfg)
