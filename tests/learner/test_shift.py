"""``rfp diagnose --what shift``: a known change of a map worked out in closed
form, and nothing moves between a network and itself."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from common import detection
from common.config import ModelConfig, SamplingConfig
from common.models.registry import build_backbone
from learner.credit import fifths
from learner.diagnose import DiagnoseConfig, main
from learner.shift import image_shift
from tests.conftest import SHARED
from tests.helpers.mapnet import MapNet


def test_raising_the_strongest_fifth_matches_the_closed_form():
    g = torch.Generator().manual_seed(0)
    L = torch.randn(48, 48, generator=g)
    image = np.random.default_rng(0).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    sc = SamplingConfig(num_candidates=60, spread=None)
    # The reference's candidates and their strongest fifth, found here from the
    # detection functions, then the other map raised by delta on that fifth.
    det = L.exp()[None]
    support = detection.strongest_mask(det, detection.candidate_mask(det, None), 60)
    flat = torch.nonzero(support.flatten())[:, 0]
    top = flat[torch.as_tensor(fifths(-L.flatten()[flat].double().numpy()) == 0)]
    delta = 0.7
    raised = L.clone().flatten()
    raised[top] += delta
    out = image_shift(MapNet(L), {"b": MapNet(raised.view(48, 48))}, image, sc)["b"]
    # Softmax over the support: the fifth's mass s becomes e^d s / (e^d s + 1 - s)
    # and every other group's mass is divided by the same denominator.
    w = np.exp(L.flatten()[flat].double().numpy())
    groups = fifths(-L.flatten()[flat].double().numpy())
    m = np.bincount(groups, w / w.sum(), 5)
    den = math.exp(delta) * m[0] + 1 - m[0]
    expected = m / den - m
    expected[0] = math.exp(delta) * m[0] / den - m[0]
    assert out["mass_rank"] == pytest.approx(expected, abs=1e-6)
    assert out["mass_rank"].sum() == pytest.approx(0.0, abs=1e-6)
    assert out["mass_texture"].sum() == pytest.approx(0.0, abs=1e-6)
    assert out["share_texture"].sum() == pytest.approx(0.0, abs=1e-6)


def test_a_network_against_itself_moves_nothing(tmp_path):
    weights = tmp_path / "same.pt"
    model, _ = build_backbone(ModelConfig(backbone="xfeat"))
    torch.save(model.net.state_dict(), weights)
    settings = (
        "model.backbone=xfeat",
        "data.source=pairs",
        f"data.path={SHARED / 'data' / 'train' / 'strecha' / 'fountain_p11'}",
        "data.max_image_dim=256",
        "sampling.num_candidates=500",
        "sampling.spread=1.5",
    )
    cfg = DiagnoseConfig(
        what="shift",
        overrides=settings,
        pairs=1,
        weights=(f"same={weights}",),
        output=str(tmp_path / "out"),
    )
    result = json.loads(main(cfg).read_text())
    assert list(result) == ["same"]
    for k, v in result["same"].items():
        assert np.allclose(v["mean"], 0.0, atol=1e-12), k
    assert (tmp_path / "out" / "shift.md").read_text().count("| same |") == 4


def test_shift_without_weights_says_what_it_needs(tmp_path):
    cfg = DiagnoseConfig(what="shift", pairs=1, output=str(tmp_path))
    with pytest.raises(ValueError, match="--weights"):
        main(cfg)
