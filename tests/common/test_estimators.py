"""The robust estimators on synthetic two-view scenes with known pose (real OpenCV and
PoseLib): accuracy, degenerate input as failure values, thresholds, repeatability."""

from __future__ import annotations

import numpy as np
import poselib
import pytest

from common.config import EstimatorConfig
from common.estimators import (
    estimate,
    estimator_names,
    get_estimator,
    poselib_options,
)
from common.geometry import (
    essential_from_pose,
    normalize_points,
    pose_error,
    sampson_error_sq,
)
from tests.helpers.scenes import ESTIMATORS, make_scene


def normalised(scene: dict) -> tuple[np.ndarray, np.ndarray]:
    return (
        normalize_points(scene["kpts0"], scene["K0"]),
        normalize_points(scene["kpts1"], scene["K1"]),
    )


@pytest.fixture(scope="module")
def scene() -> dict:
    # OpenCV's 5-point RANSAC does no final refinement: on these scenes its error
    # has a median of ~0.35 deg and a 95th percentile near 1 deg (30 seeds), so the
    # 1-degree test uses a scene from the bulk (seed 1: ~0.25 deg), and the test
    # below checks the median over several scenes.
    return make_scene(seed=1)


def test_registry_lists_all_and_rejects_unknown():
    assert set(ESTIMATORS) | {"ngransac"} <= set(estimator_names())
    with pytest.raises(ValueError, match="opencv-magsac.*poselib"):
        get_estimator("ransac")


@pytest.mark.parametrize("name", ESTIMATORS)
def test_recovers_known_pose(name, scene):
    pts0, pts1 = normalised(scene)
    T = scene["T_0to1"]
    res = estimate(name, pts0, pts1, rng=np.random.default_rng(1))
    assert not res.failed, res.reason
    e_R, e_t = pose_error(res.R, res.t, T[:3, :3], T[:3, 3])  # signed e_t
    assert e_R < 1.0 and e_t < 1.0, (e_R, e_t)
    assert res.inliers.shape == (len(pts0),) and res.inliers.dtype == bool
    # Outliers are >= 10 px off their epipolar line: none may be called an inlier.
    assert not res.inliers[~scene["inlier"]].any()
    assert res.inliers.sum() > 0.5 * scene["inlier"].sum()
    assert np.isclose(np.linalg.norm(res.t), 1.0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_median_error_over_scenes(name):
    errors = []
    # 15 scenes: over 5 the median of OpenCV's error (about 0.37 deg over 30
    # scenes) still depends on which samples the seeds draw.
    for seed in range(15):
        sc = make_scene(seed=seed)
        pts0, pts1 = normalised(sc)
        T = sc["T_0to1"]
        res = estimate(name, pts0, pts1, rng=np.random.default_rng(seed))
        errors.append(
            180 if res.failed else max(pose_error(res.R, res.t, T[:3, :3], T[:3, 3]))
        )
    assert np.median(errors) < 0.5, errors
    assert max(errors) < 2.0, errors


def degenerate_inputs() -> dict[str, tuple[np.ndarray, np.ndarray, str]]:
    """name -> (pts0, pts1, expected reason prefix), in normalised coordinates."""
    sc = make_scene(num=50, outlier_frac=0.0, seed=3)
    pts0, pts1 = normalised(sc)
    R, t = sc["T_0to1"][:3, :3], sc["T_0to1"][:3, 3]
    # A 3D line projects to a line in both images.
    s = np.linspace(0.0, 1.0, 50)[:, None]
    X0 = np.array([-1.0, -0.5, 5.0]) + s * np.array([2.0, 1.2, 2.0])  # (50, 3)
    X1 = X0 @ R.T + t
    # A plane through camera 0's centre: a line in image 0 only.
    u = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    P0 = u[:, :1] * np.array([1.0, 0.2, 0.0]) + (u[:, 1:] + 5) * np.array([0, 0, 1.0])
    P1 = P0 @ R.T + t
    nan0 = pts0.copy()
    nan0[7, 1] = np.nan
    return {
        "empty": (np.zeros((0, 2)), np.zeros((0, 2)), "too-few-matches"),
        "four": (pts0[:4], pts1[:4], "too-few-matches"),
        "identical": (
            np.repeat(pts0[:1], 50, axis=0),
            np.repeat(pts1[:1], 50, axis=0),
            "too-few-matches",
        ),
        "four-distinct-repeated": (
            np.tile(pts0[:4], (10, 1)),
            np.tile(pts1[:4], (10, 1)),
            "too-few-matches",
        ),
        "collinear": (X0[:, :2] / X0[:, 2:], X1[:, :2] / X1[:, 2:], "degenerate"),
        "plane-through-centre": (
            P0[:, :2] / P0[:, 2:],
            P1[:, :2] / P1[:, 2:],
            "degenerate",
        ),
        "nan": (nan0, pts1, "non-finite"),
        "inf": (
            pts0,
            np.where(np.arange(50)[:, None] == 3, np.inf, pts1),
            "non-finite",
        ),
        "shape-mismatch": (pts0, pts1[:40], "bad-input"),
    }


@pytest.mark.parametrize("case", list(degenerate_inputs()))
@pytest.mark.parametrize("name", ESTIMATORS)
def test_degenerate_input_is_a_failure_value(name, case):
    pts0, pts1, prefix = degenerate_inputs()[case]
    res = estimate(name, pts0, pts1)
    assert res.failed
    assert res.reason.startswith(prefix), res.reason
    assert res.inliers.shape == (len(pts0),) and not res.inliers.any()


@pytest.mark.parametrize("name", ESTIMATORS)
def test_exactly_five_points(name, scene):
    # OpenCV returns up to 10 stacked solutions for 5 points; every estimator must
    # give one valid model that fits the 5 points (the pose itself is ambiguous).
    pts0, pts1 = normalised(scene)
    idx = np.flatnonzero(scene["inlier"])[:5]
    res = estimate(name, pts0[idx], pts1[idx])
    assert not res.failed, res.reason
    E = essential_from_pose(res.R, res.t)
    assert np.all(sampson_error_sq(pts0[idx], pts1[idx], E) < 1e-6)
    # Of the stacked solutions the kept one passes the cheirality check on all 5:
    # depths from least squares on d1 x1 = d0 R x0 + t are positive in both views.
    for a, b in zip(pts0[idx], pts1[idx], strict=True):
        x0, x1 = np.append(a, 1.0), np.append(b, 1.0)
        A = np.stack([res.R @ x0, -x1], axis=1)  # (3, 2)
        d0, d1 = np.linalg.lstsq(A, -res.t, rcond=None)[0]
        assert d0 > 0 and d1 > 0


@pytest.mark.parametrize("name", ESTIMATORS)
def test_threshold_takes_effect(name):
    sc = make_scene(num=300, outlier_frac=0.3, noise_px=1.0, seed=5)
    pts0, pts1 = normalised(sc)
    n_true = sc["inlier"].sum()
    counts = {}
    for thr in (1e-5, 1e-3, 1e-2):
        cfg = EstimatorConfig(name=name, threshold=thr)
        res = estimate(name, pts0, pts1, cfg)
        counts[thr] = int(res.inliers.sum()) if not res.failed else 0
    # 1 px noise is ~0.0012 normalised: 1e-5 keeps a handful of lucky matches, 1e-2
    # (about 8 px) keeps nearly every true inlier.
    assert counts[1e-5] < 0.1 * n_true, counts
    assert counts[1e-5] < counts[1e-3] < counts[1e-2], counts
    assert counts[1e-2] >= 0.95 * n_true, counts


def test_poselib_inliers_follow_its_threshold():
    # Independent check of the units: PoseLib's inlier set must be exactly the
    # matches whose Sampson distance to its own model is below cfg.threshold.
    sc = make_scene(num=300, outlier_frac=0.3, noise_px=1.0, seed=6)
    pts0, pts1 = normalised(sc)
    for thr in (5e-4, 2e-3):
        cfg = EstimatorConfig(name="poselib", threshold=thr)
        res = estimate("poselib", pts0, pts1, cfg)
        assert not res.failed
        err = sampson_error_sq(pts0, pts1, essential_from_pose(res.R, res.t))
        agree = np.mean((err < thr**2) == res.inliers)
        assert agree > 0.99, (thr, agree)


def test_poselib_option_keys_exist_and_follow_config():
    cfg = EstimatorConfig(threshold=0.0025, confidence=0.99, max_iterations=77)
    ransac, bundle = poselib_options(cfg, seed=42)
    assert set(ransac) <= set(dict(poselib.RansacOptions()))
    assert set(bundle) <= set(dict(poselib.BundleOptions()))
    assert ransac["max_epipolar_error"] == 0.0025
    assert ransac["success_prob"] == 0.99
    assert ransac["max_iterations"] == 77
    assert ransac["min_iterations"] <= ransac["max_iterations"]
    assert ransac["seed"] == 42
    assert bundle["loss_scale"] == pytest.approx(0.00125)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_same_seed_same_result(name, scene):
    pts0, pts1 = normalised(scene)
    a = estimate(name, pts0, pts1, rng=np.random.default_rng(9))
    b = estimate(name, pts0, pts1, rng=np.random.default_rng(9))
    assert not a.failed and not b.failed
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.inliers, b.inliers)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_the_seed_takes_effect(name, scene):
    """Other seeds, other samples: RANSAC's own variance must be measurable
    (``rfp eval --seed``). OpenCV 5.1 seeds its sampler internally, so its
    estimators take the seed through the order of the correspondences; the
    inlier mask still refers to the caller's order."""
    pts0, pts1 = normalised(scene)
    results = [
        estimate(name, pts0, pts1, rng=np.random.default_rng(s)) for s in range(4)
    ]
    assert all(not r.failed for r in results)
    rotations = {r.R.tobytes() for r in results}
    assert len(rotations) > 1, "every seed gave the same pose"
    for r in results:  # the mask is in the input order: its points are inliers
        assert scene["inlier"][r.inliers].mean() > 0.97  # scrambled: about 0.7
        assert r.inliers.sum() > 0.5 * scene["inlier"].sum()
