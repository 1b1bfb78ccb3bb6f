"""Synthetic scenes: determinism, exact ground truth, repetitive texture, SIFT check."""

from __future__ import annotations

import cv2
import numpy as np

from common.data import SyntheticDataset, render_pair
from common.data.synthetic import REPETITIVE
from tests.helpers.sift_check import check_pair

H, W = 240, 320


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours ``(K, 3)`` at ``(K, 2)`` points (pixel centres: integers)."""
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    fx = (uv[:, 0] - x0)[:, None]
    fy = (uv[:, 1] - y0)[:, None]
    im = image.astype(np.float64)
    return (
        im[y0, x0] * (1 - fx) * (1 - fy)
        + im[y0, x0 + 1] * fx * (1 - fy)
        + im[y0 + 1, x0] * (1 - fx) * fy
        + im[y0 + 1, x0 + 1] * fx * fy
    )


def _reproject(pair, extras, T_0to1):
    """Warp every pixel of image 0 into image 1 with depth0 and a pose.

    Returns the fraction of points seen *behind* what camera 1 renders there
    (impossible with the true pose), the label agreement and the colour
    differences (grey levels) of the non-occluded points.
    """
    depth0 = extras["depth0"]
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    pix = np.stack([jj, ii, np.ones_like(jj)], -1).reshape(-1, 3).astype(float)
    X0 = (np.linalg.inv(pair.K0) @ pix.T).T * depth0.reshape(-1, 1)
    X1 = X0 @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    q = X1 @ pair.K1.T
    z = q[:, 2]
    uv = q[:, :2] / z[:, None]
    inside = (
        (z > 0)
        & (uv[:, 0] >= 1)
        & (uv[:, 0] <= W - 2)
        & (uv[:, 1] >= 1)
        & (uv[:, 1] <= H - 2)
    )
    near = np.round(uv[inside]).astype(int)
    seen = extras["depth1"][near[:, 1], near[:, 0]]
    z = z[inside]
    occluded = seen < z * (1 - 1e-2)
    behind = seen > z * (1 + 1e-2)
    visible = ~occluded & ~behind
    labels_agree = (
        extras["labels1"][near[:, 1], near[:, 0]]
        == extras["labels0"].reshape(-1)[inside]
    )[visible]
    colour1 = _bilinear(pair.image1, uv[inside][visible])
    colour0 = pair.image0.reshape(-1, 3)[inside][visible].astype(np.float64)
    diff = np.abs(colour1 - colour0).mean(axis=1)
    return behind.mean(), labels_agree.mean(), diff, inside.mean()


def test_deterministic_by_seed():
    a, ea = render_pair(11, H, W, return_extras=True)
    b, eb = render_pair(11, H, W, return_extras=True)
    c = render_pair(12, H, W)
    for key in ("image0", "image1", "K0", "K1", "T_0to1"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert np.array_equal(ea["depth0"], eb["depth0"])
    assert np.array_equal(ea["labels1"], eb["labels1"])
    assert not np.array_equal(a.image0, c.image0)
    assert not np.allclose(a.T_0to1, c.T_0to1)
    assert a.name == "synthetic_000011" and a.scene == "synthetic"
    assert a.image0.shape == (H, W, 3) and a.image0.dtype == np.uint8


def test_cameras_and_scene_are_plausible():
    for seed in range(8):
        pair, extras = render_pair(seed, H, W, return_extras=True)
        angle = np.degrees(np.linalg.norm(cv2.Rodrigues(pair.R)[0]))
        assert 2.0 <= angle <= 16.0
        assert np.linalg.norm(pair.t) > 0.2  # a real baseline (wall at 6-10 m)
        for K in (pair.K0, pair.K1):
            fov = np.degrees(2 * np.arctan(W / 2 / K[0, 0]))
            assert 45 < fov < 75 and K[1, 1] == K[0, 0]
        # The wall covers everything; 2-4 rectangles in front, at several depths.
        assert np.all(extras["labels0"] >= 0) and np.all(extras["labels1"] >= 0)
        assert np.all(np.isfinite(extras["depth0"])) and extras["depth0"].min() > 1
        assert 3 <= len(extras["textures"]) <= 5
        assert len(np.unique(extras["labels0"])) >= 3


def test_ground_truth_is_exact():
    """Warping image 0 into image 1 with depth0 and T_0to1 reproduces image 1."""
    for seed in (0, 3, 5):
        pair, extras = render_pair(seed, H, W, return_extras=True)
        behind, labels_agree, diff, inside = _reproject(pair, extras, pair.T_0to1)
        assert inside > 0.8
        assert behind < 0.005  # only pixels on depth discontinuities
        assert labels_agree > 0.998
        # Colours agree up to bilinear resampling of the texture (grey levels).
        assert np.median(diff) < 1.5 and np.percentile(diff, 90) < 8
        # Control: a 10 % longer baseline or a 0.3 degree rotation is detected.
        T = pair.T_0to1.copy()
        T[:3, 3] *= 1.1
        wrong_behind, _, wrong_diff, _ = _reproject(pair, extras, T)
        assert wrong_behind > 0.01 or np.percentile(wrong_diff, 90) > 12
        T = pair.T_0to1.copy()
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.005, 0.0]))[0] @ T[:3, :3]
        _, _, wrong_diff, _ = _reproject(pair, extras, T)
        assert np.percentile(wrong_diff, 90) > 2 * np.percentile(diff, 90)


def test_repetitive_texture_is_present_and_periodic():
    for seed in range(6):
        pair, extras = render_pair(seed, H, W, return_extras=True)
        label = extras["repetitive_label"]
        assert extras["textures"][label] == REPETITIVE
        assert np.mean(extras["labels0"] == label) >= 0.03
        assert np.mean(extras["labels1"] == label) >= 0.03
        texture = extras["planes"][label].texture
        w = texture.shape[1]
        periods = [
            dx
            for dx in range(2, w // 3)
            if np.array_equal(texture[:, dx:], texture[:, :-dx])
        ]
        assert periods and periods[0] <= w // 4  # at least 4 repeats per side


def test_sift_ransac_recovers_ground_truth_pose():
    errors, sampson = [], []
    for seed in range(8):
        err, dist, _, _ = check_pair(render_pair(seed, H, W))
        errors.append(err)
        sampson.append(dist)
    assert np.median(errors) < 2.0
    assert np.median(np.concatenate(sampson)) < 0.5  # pixels


def test_dataset_caches_and_resizes():
    ds = SyntheticDataset(3, first_seed=40, height=H, width=W, max_image_dim=160)
    assert len(ds) == 3
    pair = ds[1]
    assert pair is ds[1]  # cached
    assert pair.name == "synthetic_000041"
    assert pair.image0.shape == (120, 160, 3)
    full = render_pair(41, H, W)
    # Halved, pixel centres at integers: f' = f / 2, c' = (c + 0.5) / 2 - 0.5.
    expected = full.K0[:2] * 0.5
    expected[:, 2] = (full.K0[:2, 2] + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(pair.K0[:2], expected)
    np.testing.assert_array_equal(pair.T_0to1, full.T_0to1)
