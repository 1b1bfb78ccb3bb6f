"""Pairs-with-gt layout on TUM fr3/office: parsing and ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.data import PairsDataset
from common.geometry import nearest_rotation
from tests.helpers.sift_check import check_pair

ROOT = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "tum_fr3_office"


def test_parses_every_line():
    ds = PairsDataset(ROOT)
    lines = (ROOT / "pairs_with_gt.txt").read_text().splitlines()
    assert len(ds) == len([ln for ln in lines if ln.strip()]) == 42
    values = lines[5].split()
    pair = ds[5]
    assert pair.image0.shape == (480, 640, 3)
    np.testing.assert_array_equal(pair.K0.ravel(), [float(v) for v in values[4:13]])
    np.testing.assert_array_equal(pair.K1.ravel(), [float(v) for v in values[13:22]])
    stored = np.array([float(v) for v in values[22:]]).reshape(4, 4)
    # t as stored; R as the nearest exact rotation of the stored one.
    np.testing.assert_array_equal(pair.T_0to1[:3, 3], stored[:3, 3])
    np.testing.assert_allclose(pair.T_0to1[:3, :3], stored[:3, :3], atol=1e-3)
    np.testing.assert_allclose(
        pair.T_0to1[:3, :3], nearest_rotation(stored[:3, :3]), atol=1e-12
    )
    assert pair.name == f"{Path(values[0]).stem}-{Path(values[1]).stem}"
    assert pair.scene == "tum_fr3_office"


def test_ground_truth_agrees_with_sift_ransac():
    """All 42 pairs at 640 px: SIFT, ratio 0.8, OpenCV LO-RANSAC (threshold 1 px)."""
    ds = PairsDataset(ROOT, max_image_dim=640)
    errors, sampson = [], []
    for k in range(len(ds)):
        err, dist, _, _ = check_pair(ds[k])
        errors.append(err)
        sampson.append(dist)
    median_err = np.median(errors)
    median_sampson = np.median(np.concatenate(sampson))
    assert median_err < 2.0, median_err  # measured 0.39 degrees
    # Motion-capture GT of a hand-held, rolling-shutter camera: about 1 px.
    assert median_sampson < 1.5, median_sampson  # measured 0.91 px


def test_ground_truth_rotation_is_exactly_orthonormal():
    """TUM's stored rotations are orthonormal to ~4e-4 only; the reader hands out
    the nearest exact rotation, so arccos-of-trace errors have no 1-degree floor."""
    import numpy as np

    from common.data.pairs import PairsDataset
    from common.geometry import rotation_angle_deg

    root = (
        Path(__file__).resolve().parents[3].parent
        / "shared"
        / "data"
        / "tum_fr3_office"
    )
    ds = PairsDataset(root)
    raw = np.array(
        (root / "pairs_with_gt.txt").read_text().split("\n")[0].split()[22:38], float
    ).reshape(4, 4)[:3, :3]
    assert np.abs(raw @ raw.T - np.eye(3)).max() > 1e-5  # the stored one is not exact
    for i in range(3):
        R = ds.parse(i)[4][:3, :3]
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
        assert abs(np.linalg.det(R) - 1) < 1e-12
        assert rotation_angle_deg(R @ R.T) < 1e-5
