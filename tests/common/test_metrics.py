"""Metrics pinned on hand-computed examples and against second implementations."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import essential_from_pose
from common.metrics import (
    FAILURE_ERROR_DEG,
    auc_exact,
    auc_exact_weighted,
    auc_yi,
    auc_yi_weighted,
    clean_errors,
    cumulative_curve,
    estimate_error,
    gt_inlier_mask,
    mean_summary,
    pair_gt_inlier_mask,
    scene_summary,
)
from common.types import EstimateResult, Pair

ERRORS = [1.0, 3.0, 7.0, 12.0, 180.0]


def test_clean_errors_reads_every_iterable_alike():
    # An array is converted without list() (the bootstrap's fast path); a
    # generator, a list, a tuple and a 2-D array must still give the same errors.
    expected = [1.0, 180.0, 180.0, 3.0]
    raw = [1.0, float("nan"), float("inf"), 3.0]
    for errors in (raw, tuple(raw), (x for x in raw), np.array(raw).reshape(2, 2)):
        assert clean_errors(errors).tolist() == expected


def test_auc_yi_hand_example():
    # n = 5; fractions below 5, 10, 15, 20: 2/5, 3/5, 4/5, 4/5.
    # T=5: 0.4. T=10: (0.4 + 0.6) / 2 = 0.5. T=20: (0.4 + 0.6 + 0.8 + 0.8) / 4 = 0.65.
    assert auc_yi(ERRORS) == pytest.approx({"5": 0.4, "10": 0.5, "20": 0.65})


def test_auc_yi_counts_errors_at_a_step_as_above_it():
    # Errors exactly 5, 10, 20: P(< 5) = 0, P(< 10) = 1/3, P(< 15) = 2/3, P(< 20) = 2/3.
    # T=5: 0. T=10: 1/6. T=20: (0 + 1/3 + 2/3 + 2/3) / 4 = 5/12.
    assert auc_yi([5.0, 10.0, 20.0]) == pytest.approx(
        {"5": 0.0, "10": 1 / 6, "20": 5 / 12}
    )


def test_auc_exact_hand_example():
    # Recall curve through (0,0), (1,.2), (3,.4), (7,.6), (12,.8), flat to T.
    # T=5: 1*.1 + 2*.3 + 2*.4 = 1.5 -> 0.3.
    # T=10: .1 + .6 + 4*.5 + 3*.6 = 4.5 -> 0.45.
    # T=20: .1 + .6 + 2.0 + 5*.7 + 8*.8 = 12.6 -> 0.63.
    assert auc_exact(ERRORS) == pytest.approx({"5": 0.3, "10": 0.45, "20": 0.63})


def test_auc_exact_single_error_and_all_failures():
    # One pair at 2 degrees: triangle to (2, 1) then 1: (1 + 3) / 5 = 0.8 at T=5.
    assert auc_exact([2.0])["5"] == pytest.approx(0.8)
    assert auc_exact([180.0, 180.0]) == {"5": 0.0, "10": 0.0, "20": 0.0}
    assert auc_yi([180.0, 180.0]) == {"5": 0.0, "10": 0.0, "20": 0.0}
    assert auc_exact([0.0, 0.0]) == pytest.approx({"5": 1.0, "10": 1.0, "20": 1.0})


def _yi_histogram(errors, thresholds=(5, 10, 20)):
    """Yi et al.'s code path: np.histogram over 0, 5, ..., 30, cumulative, mean."""
    hist, _ = np.histogram(errors, np.arange(7) * 5)
    acc = np.cumsum(hist / len(errors))
    return {str(t): float(np.mean(acc[: t // 5])) for t in thresholds}


def _recall_pointwise(errors, x, T):
    """SuperGlue's recall curve evaluated point by point: linear between the sorted
    errors below T (starting at (0, 0)), constant after the last one."""
    e = np.sort(errors)
    n = len(e)
    below = e[e < T]
    knots_x = np.concatenate([[0.0], below])
    knots_y = np.arange(len(below) + 1) / n
    out = np.empty_like(x)
    for i, xi in enumerate(x):
        k = np.searchsorted(knots_x, xi, side="right") - 1  # last knot <= xi
        if k + 1 < len(knots_x):
            frac = (xi - knots_x[k]) / (knots_x[k + 1] - knots_x[k])
            out[i] = knots_y[k] + frac * (knots_y[k + 1] - knots_y[k])
        else:
            out[i] = knots_y[k]
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_both_aucs_match_second_implementations(seed):
    rng = np.random.default_rng(seed)
    errors = np.concatenate(
        [
            rng.exponential(8.0, size=40),
            [5.0, 10.0, 15.0, 0.0, 3.0, 3.0],  # boundaries and ties
            np.full(5, 180.0),  # failures
        ]
    )
    assert auc_yi(errors) == pytest.approx(_yi_histogram(errors), abs=1e-12)
    for T in (5, 10, 20):
        x = np.linspace(0.0, T, 40001)
        y = _recall_pointwise(errors, x, T)
        numeric = float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x))) / T
        assert auc_exact(errors)[str(T)] == pytest.approx(numeric, abs=2e-4)


def test_weighted_aucs_by_hand():
    """Errors 2 and 2 to T = 10: the curve runs (0, 0), (2, 1/2), (2, 1), (10, 1),
    area 0.5 + 8 = 8.5, AUC 0.85; a 5 three times runs (0, 0), (5, 1/3), ...,
    (10, 1), area 5 / 6 + 5, AUC 7 / 12. Yi's form counts a 2 below both steps
    of T = 10 and a 5 below one."""
    counts = np.array([[1, 1, 0], [0, 0, 3], [0, 0, 0]])
    errors = [2.0, 2.0, 5.0]
    assert auc_exact_weighted(errors, counts, 10) == pytest.approx([0.85, 7 / 12, 0.0])
    assert auc_yi_weighted(errors, counts, 10) == pytest.approx([1.0, 0.5, 0.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weighted_aucs_are_those_of_the_repeated_errors(seed):
    """A row of counts is the multiset that repeats each error as often: the
    weighted forms must equal :func:`auc_exact` and :func:`auc_yi` of it, with
    ties, errors at 0 and at the thresholds, failures and absent errors."""
    rng = np.random.default_rng(seed)
    errors = np.concatenate(
        [rng.exponential(8.0, size=30), [0.0, 5.0, 10.0, 20.0, 3.0, 3.0, 180.0]]
    )
    errors[rng.integers(0, len(errors))] = np.nan  # a failure
    counts = rng.integers(0, 3, size=(25, len(errors)))
    counts[0] = 0
    counts[1] = 0
    counts[1, np.argmax(errors)] = 2  # only errors beyond every threshold
    for T in (5, 10, 20):
        exact = auc_exact_weighted(errors, counts, T)
        yi = auc_yi_weighted(errors, counts, T)
        for r, c in enumerate(counts):
            repeated = np.repeat(errors, c)
            assert exact[r] == pytest.approx(auc_exact(repeated, (T,))[str(T)])
            assert yi[r] == pytest.approx(auc_yi(repeated, (T,))[str(T)])


def test_non_finite_errors_count_as_failures_and_empty_is_zero():
    assert auc_yi([1.0, np.nan]) == auc_yi([1.0, 180.0])
    assert auc_exact([1.0, np.inf]) == auc_exact([1.0, 180.0])
    assert auc_yi([]) == {"5": 0.0, "10": 0.0, "20": 0.0}
    assert auc_exact([]) == {"5": 0.0, "10": 0.0, "20": 0.0}


def test_cumulative_curve():
    x, y = cumulative_curve([1.0, 3.0, 180.0], max_deg=4.0, num=5)
    assert x.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert y == pytest.approx([0.0, 1 / 3, 1 / 3, 2 / 3, 2 / 3])


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_estimate_error_sign_invariant_and_failure():
    T_gt = _T(np.eye(3), [1.0, 0.0, 0.0])
    # Rotation off by 10 degrees, translation flipped (E fixes t up to sign: 0).
    est = EstimateResult(failed=False, R=_rot_z(10.0), t=np.array([-1.0, 0.0, 0.0]))
    e_R, e_t, err = estimate_error(est, T_gt)
    assert e_R == pytest.approx(10.0)
    assert e_t == pytest.approx(0.0, abs=1e-6)
    assert err == pytest.approx(10.0)
    # Translation 30 degrees off: sign-invariant angle 30 (not 150) either way.
    t30 = [np.cos(np.radians(150)), np.sin(np.radians(150)), 0.0]
    e_R, e_t, err = estimate_error(EstimateResult(failed=False, t=np.array(t30)), T_gt)
    assert e_t == pytest.approx(30.0)
    assert err == pytest.approx(30.0)
    failed = EstimateResult(failed=True, reason="no-model")
    assert estimate_error(failed, T_gt) == (FAILURE_ERROR_DEG,) * 3


def test_gt_inlier_mask_threshold_by_hand():
    # R = I, t = (1, 0, 0): E = [t]_x, x1^T E x0 = y0 - y1, and the Sampson
    # denominator is 1 + 1 = 2, so the squared error is (y0 - y1)^2 / 2; below 1e-6
    # means |y0 - y1| < sqrt(2e-6) = 1.41421e-3.
    T = _T(np.eye(3), [2.0, 0.0, 0.0])  # the baseline length must not matter
    pts0 = np.array([[0.1, 0.2], [0.3, -0.1], [-0.2, 0.0], [0.0, 0.5]])
    dy = np.array([0.0, 1.41e-3, 1.42e-3, 0.05])
    pts1 = pts0 + np.stack([np.array([0.3, -0.2, 0.1, 0.0]), dy], axis=1)
    assert gt_inlier_mask(pts0, pts1, T).tolist() == [True, True, False, False]


def test_gt_inlier_mask_on_projected_points():
    rng = np.random.default_rng(0)
    R, t = _rot_z(5.0), np.array([0.5, 0.1, 0.05])
    X = rng.uniform([-1, -1, 4], [1, 1, 8], size=(50, 3))
    Y = X @ R.T + t
    pts0, pts1 = X[:, :2] / X[:, 2:], Y[:, :2] / Y[:, 2:]
    E = essential_from_pose(R, t / np.linalg.norm(t))
    x0 = np.c_[pts0, np.ones(50)]
    x1 = np.c_[pts1, np.ones(50)]
    assert np.abs(np.einsum("ki,ij,kj->k", x1, E, x0)).max() < 1e-12
    mask = gt_inlier_mask(pts0, pts1 + np.array([0.0, 0.02]), _T(R, t))
    assert gt_inlier_mask(pts0, pts1, _T(R, t)).all()
    assert mask.sum() < 5  # a 0.02 shift (20x the threshold) breaks nearly all


def test_pair_gt_inlier_mask_normalises_each_image_by_its_own_K():
    # R = I, t = (1, 0, 0) as above: the test reads |y0 - y1| in normalised
    # coordinates, 1.414e-3 at most. Image 1 has 4x image 0's focal length, so
    # 0.4 px in y is 1e-3 there (inlier) and 4e-3 in image 0 (not).
    K0 = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    K1 = np.array([[400.0, 0, 60], [0, 400.0, 30], [0, 0, 1]])
    img = np.zeros((8, 8, 3), np.uint8)
    pair = Pair(img, img, K0, K1, _T(np.eye(3), [1.0, 0.0, 0.0]))
    x = np.array([[0.1, 0.2], [0.1, 0.2], [-0.3, 0.1]])  # normalised, both images
    m0 = x * 100.0 + [50, 40]
    m1 = x * 400.0 + [60, 30]
    m1[1, 1] += 0.4
    m0[2, 1] += 0.4
    assert pair_gt_inlier_mask(pair, m0, m1).tolist() == [True, True, False]


def _record(error, failed, k0, k1, matches, inliers, gt):
    return dict(
        error=error,
        failed=failed,
        keypoints0=k0,
        keypoints1=k1,
        matches=matches,
        inliers=inliers,
        gt_inliers=gt,
    )


def test_scene_and_mean_summaries_by_hand():
    recs = [
        _record(2.0, False, 100, 200, 50, 25, 20),
        _record(180.0, True, 300, 400, 0, 0, 0),  # no matches: ratios 0
    ]
    s = scene_summary(recs)
    assert s["pairs"] == 2 and s["failures"] == 1
    # Key points per image: (100 + 200 + 300 + 400) / 4 = 250; matches (50 + 0) / 2.
    # Inlier ratio (25/50 + 0) / 2 = 0.25; GT (20/50 + 0) / 2 = 0.2.
    assert s["stats"] == pytest.approx(
        {
            "keypoints": 250.0,
            "matches": 25.0,
            "inlier_ratio": 0.25,
            "gt_inlier_ratio": 0.2,
        }
    )
    assert s["auc_yi"] == auc_yi([2.0, 180.0])
    assert s["auc"] == auc_exact([2.0, 180.0])
    other = scene_summary([_record(1.0, False, 10, 10, 10, 10, 10)] * 3)
    m = mean_summary([s, other])
    assert m["scenes"] == 2 and m["pairs"] == 5 and m["failures"] == 1
    # Scenes weigh the same (not pairs): mean of 0.25 and 1.0.
    assert m["stats"]["inlier_ratio"] == pytest.approx(0.625)
    assert m["auc"]["5"] == pytest.approx((s["auc"]["5"] + other["auc"]["5"]) / 2)
    empty = mean_summary([])
    assert empty["scenes"] == 0 and empty["auc"] is None


def test_estimate_error_projects_a_slightly_non_orthonormal_ground_truth():
    # TUM's pairs file stores R with det ~0.9996; arccos((tr - 1) / 2) of
    # R_est R_gt^T would then read ~1 degree for a perfect estimate.
    R = _rot_z(3.0)
    T_gt = _T(0.9998 * R, [0.0, 0.0, 1.0])
    e_R, e_t, _ = estimate_error(
        EstimateResult(failed=False, R=R, t=np.array([0, 0, 1.0])), T_gt
    )
    assert e_R == pytest.approx(0.0, abs=1e-5)
    est = EstimateResult(failed=False, R=_rot_z(5.0), t=np.array([0, 0, 1.0]))
    assert estimate_error(est, T_gt)[0] == pytest.approx(2.0)
