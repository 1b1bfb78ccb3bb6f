"""Yi et al. layout on the Reichstag test scene: pair listing, K, ground truth."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from common.data import YiDataset
from tests.helpers.sift_check import check_pair, fundamental, sampson_px

ROOT = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "reichstag"
SCENE = ROOT / "test"


def _count_pairs(threshold: float) -> int:
    """Pairs i < j with vis_i[j] > threshold, read with plain Python."""
    vis_files = (SCENE / "visibility.txt").read_text().split()
    rows = [[float(x) for x in (SCENE / f).read_text().split()] for f in vis_files]
    n = len(rows)
    return sum(rows[i][j] > threshold for i in range(n) for j in range(i + 1, n))


@pytest.mark.parametrize("threshold", [0.05, 0.25, 0.5])
def test_pairs_selected_by_threshold(threshold):
    ds = YiDataset(SCENE, vis_threshold=threshold)
    assert len(ds) == _count_pairs(threshold)
    assert all(i < j for i, j in ds.pairs)
    assert ds.scene == "reichstag"


def test_listing_is_lazy_and_counts_all_covisible_pairs():
    ds = YiDataset(SCENE, vis_threshold=0.05)
    assert len(ds) == 45  # the README: 10 images, 45 covisible pairs
    assert ds._calibration_cache == {}  # nothing but text files read yet


def test_principal_point_and_relative_pose():
    ds = YiDataset(SCENE, vis_threshold=0.05)
    pair = ds[7]
    i, j = ds.pairs[7]
    with h5py.File(SCENE / ds.calibrations[i]) as f:
        K_raw, R_i, T_i = f["K"][()], f["R"][()], f["T"][()].ravel()
        W, H = f["imsize"][()].ravel()
    with h5py.File(SCENE / ds.calibrations[j]) as f:
        R_j, T_j = f["R"][()], f["T"][()].ravel()
    assert pair.image0.shape == (int(H), int(W), 3)
    np.testing.assert_allclose(pair.K0[:2, :2], K_raw[:2, :2])
    np.testing.assert_allclose(pair.K0[:2, 2], K_raw[:2, 2] + [W / 2, H / 2])
    # x_j = R_j X + T_j and X = R_i^T (x_i - T_i) give T_0to1.
    X = np.array([[0.3, -1.0, 5.0], [2.0, 0.5, 9.0]])
    x_i = X @ R_i.T + T_i
    x_j = X @ R_j.T + T_j
    np.testing.assert_allclose(x_i @ pair.R.T + pair.t, x_j, atol=1e-9)


def test_ground_truth_agrees_with_sift_ransac():
    """All 45 pairs at 640 px: SIFT, ratio 0.8, OpenCV LO-RANSAC (threshold 1 px)."""
    ds = YiDataset(SCENE, vis_threshold=0.05, max_image_dim=640)
    errors, sampson, sampson_raw_K = [], [], []
    for k in range(len(ds)):
        pair = ds[k]
        assert max(pair.image0.shape[:2]) == 640
        err, dist, p0, p1 = check_pair(pair)
        errors.append(err)
        sampson.append(dist)
        if k % 9 == 0:
            # Control: leaving the principal point relative to the centre breaks
            # the epipolar geometry of the same inliers.
            K0, K1 = pair.K0.copy(), pair.K1.copy()
            K0[:2, 2] = 0
            K1[:2, 2] = 0
            sampson_raw_K.append(sampson_px(p0, p1, fundamental(K0, K1, pair.T_0to1)))
    median_err = np.median(errors)
    median_sampson = np.median(np.concatenate(sampson))
    assert median_err < 2.0, median_err  # measured 0.69 degrees
    assert median_sampson < 0.5, median_sampson  # measured 0.17 px
    assert np.median(np.concatenate(sampson_raw_K)) > 10 * median_sampson
