"""The training-vs-test key-point check on a map small enough to work by hand,
and on pretrained XFeat with a real image."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.config import ModelConfig
from common.data import PairsDataset
from common.models.registry import build_backbone
from learner.keypoint_match import keypoint_match
from tests.conftest import SHARED
from tests.helpers.mapnet import MapNet


def test_hand_worked_map():
    """A 20 x 20 map: 0 everywhere, log 10 at (10, 10) and log 2 at (3, 3), so
    the training mass is 1 / Z per plain pixel, 10 / Z and 2 / Z at the peaks,
    Z = 398 + 12. Test score 0.01 on the plain, 0.1 and 0.02 at the peaks: all
    pass the threshold 0.005; NMS radius 1 keeps the two peaks and the plain
    pixels away from them (ties survive), top-k = 2 the two peaks."""
    L = torch.zeros(20, 20)
    L[10, 10], L[3, 3] = math.log(10.0), math.log(2.0)
    model = MapNet(L, threshold=0.005, scale=100.0)
    r = keypoint_match(
        model,
        np.zeros((20, 20, 3), np.uint8),
        max_keypoints=2,
        nms_radius=1,
        border=2,
        radius=1,
    )
    Z = 398 + 10 + 2
    # Within the 3 x 3 windows of the two peaks: 8 + 10 and 8 + 2.
    assert r["mass_near_test"] == pytest.approx((18 + 10) / Z)
    assert r["mass_on_test"] == pytest.approx(12 / Z)
    assert r["test_keypoints"] == 2
    assert r["mass_above_threshold"] == pytest.approx(1.0)
    # Border of 2: 400 - 16 * 16 = 144 plane pixels.
    assert r["mass_border"] == pytest.approx(144 / Z)
    assert r["rank_agreement"] == pytest.approx(1.0)
    assert r["near_test_area"] == pytest.approx(18 / 400)


def test_pretrained_xfeat_ranks_by_its_training_distribution():
    model, _ = build_backbone(ModelConfig(backbone="xfeat"))
    pair = PairsDataset(SHARED / "data" / "train" / "ddad_scene_02", max_image_dim=320)[
        0
    ]
    r = keypoint_match(model, pair.image0)
    assert r["rank_agreement"] == pytest.approx(1.0, abs=1e-6)
    assert 0.0 < r["mass_near_test"] <= r["mass_above_threshold"] + 1e-6 <= 1.0 + 1e-6
    assert 0 < r["test_keypoints"] <= 2000
