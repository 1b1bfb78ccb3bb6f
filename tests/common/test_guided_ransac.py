"""NG-RANSAC's guided estimator on synthetic two-view scenes with known pose (real
PoseLib and OpenCV): accuracy, sampling statistics against the pool's log-probability,
guidance, degenerate input, repeatability."""

from __future__ import annotations

from itertools import product
from math import factorial

import numpy as np
import pytest
import torch
from scipy.stats import chi2

from common.config import EstimatorConfig
from common.estimators import get_estimator
from common.geometry import pose_error, sampson_error_sq
from common.guided_ransac import (
    MIN_SET,
    draw_minimal_sets,
    hypothesis_pool_log_prob,
    inlier_counts,
    ngransac,
    sampling_probabilities,
)
from tests.helpers.scenes import synthetic_matches


def max_error(result, R, t) -> float:
    return max(pose_error(result.R, result.t, R, t)) if not result.failed else 180.0


def test_registered_under_ngransac():
    assert get_estimator("ngransac") is ngransac


def test_recovers_known_pose_with_uniform_weights():
    pts0, pts1, R, t, inlier = synthetic_matches(400, 0.4, seed=1)
    S = 300
    res = ngransac(
        pts0, pts1, EstimatorConfig(hypotheses=S), None, np.random.default_rng(0)
    )
    assert not res.failed, res.reason
    assert max_error(res, R, t) < 2.0
    assert res.counts.shape == (400,) and res.counts.dtype == np.int64
    assert res.counts.sum() == MIN_SET * S
    # The winning inliers are ground-truth inliers (0.5 px noise, 0.52 px threshold
    # at f = 520: a few true inliers fall outside, outliers rarely inside).
    assert res.inliers.shape == (400,)
    precision = (res.inliers & inlier).sum() / res.inliers.sum()
    recall = (res.inliers & inlier).sum() / inlier.sum()
    assert precision > 0.95 and recall > 0.6


def test_deterministic_given_rng():
    pts0, pts1, *_ = synthetic_matches(200, 0.5, seed=2)
    cfg = EstimatorConfig(hypotheses=50)
    lw = np.log(np.random.default_rng(5).uniform(0.1, 1.0, 200))
    a = ngransac(pts0, pts1, cfg, lw, np.random.default_rng(7))
    b = ngransac(pts0, pts1, cfg, lw, np.random.default_rng(7))
    c = ngransac(pts0, pts1, cfg, lw, np.random.default_rng(8))
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert not np.array_equal(a.counts, c.counts)
    # The counts are exactly the draws of the sampler for the same generator state.
    sets = draw_minimal_sets(
        sampling_probabilities(lw, 200), 50, np.random.default_rng(7)
    )
    np.testing.assert_array_equal(a.counts, np.bincount(sets.ravel(), minlength=200))


def test_vectorised_scoring_matches_geometry_sampson():
    pts0, pts1, *_ = synthetic_matches(120, 0.5, seed=3)
    rng = np.random.default_rng(0)
    Es = rng.normal(size=(700, 3, 3))  # more than one scoring block
    x0 = np.c_[pts0, np.ones(120)]
    x1 = np.c_[pts1, np.ones(120)]
    thr = 0.01
    expected = [(sampson_error_sq(pts0, pts1, E) < thr**2).sum() for E in Es]
    np.testing.assert_array_equal(inlier_counts(x0, x1, Es, thr), expected)


def test_pool_log_prob_predicts_minimal_set_frequencies():
    """Chi-square of drawn count vectors against exp(hypothesis_pool_log_prob).

    With K = 3 a minimal set's count vector c (c_0 + c_1 + c_2 = 5) has probability
    5! / prod(c!) * exp(sum c log w): the multinomial coefficient counts the ordered
    sequences, each of which has the pool probability of its counts.
    """
    log_w = np.log(np.array([0.6, 0.3, 0.1]))
    n = 40000
    sets = draw_minimal_sets(np.exp(log_w), n, np.random.default_rng(0))
    counts = np.stack([np.bincount(s, minlength=3) for s in sets])  # (n, 3)
    cats = [c for c in product(range(6), repeat=3) if sum(c) == MIN_SET]  # 21
    observed = np.array([(counts == c).all(1).sum() for c in cats])
    coef = np.array([factorial(5) / np.prod([factorial(k) for k in c]) for c in cats])
    prob = coef * np.exp([hypothesis_pool_log_prob(log_w, np.array(c)) for c in cats])
    assert prob.sum() == pytest.approx(1.0)
    expected = n * prob
    stat = ((observed - expected) ** 2 / expected).sum()
    assert chi2.sf(stat, len(cats) - 1) > 1e-3


def test_estimator_draw_frequencies_follow_weights():
    pts0, pts1, *_ = synthetic_matches(20, 0.3, seed=4)
    w = np.random.default_rng(1).uniform(0.2, 2.0, 20)
    log_w = np.log(w / w.sum()).astype(np.float32)  # float32, as from the network
    S = 4000
    res = ngransac(
        pts0, pts1, EstimatorConfig(hypotheses=S), log_w, np.random.default_rng(3)
    )
    assert res.counts.sum() == MIN_SET * S
    expected = MIN_SET * S * w / w.sum()
    stat = ((res.counts - expected) ** 2 / expected).sum()
    assert chi2.sf(stat, 19) > 1e-3


def test_pool_log_prob_numpy_and_torch_agree_and_gradient_is_counts():
    counts = np.array([3, 0, 2, 5])
    log_w = np.log(np.array([0.4, 0.1, 0.2, 0.3]))
    expected = 3 * np.log(0.4) + 2 * np.log(0.2) + 5 * np.log(0.3)
    assert hypothesis_pool_log_prob(log_w, counts) == pytest.approx(expected)
    lw = torch.tensor(log_w, requires_grad=True)
    lp = hypothesis_pool_log_prob(lw, counts)
    assert float(lp.detach()) == pytest.approx(expected)
    lp.backward()
    np.testing.assert_array_equal(lw.grad.numpy(), counts)


@pytest.mark.slow
def test_uniform_1000_hypotheses_no_worse_than_opencv_ransac():
    opencv = get_estimator("opencv-ransac")
    for frac in (0.4, 0.6):
        errs_ng, errs_cv = [], []
        for seed in range(5):
            pts0, pts1, R, t, _ = synthetic_matches(300, frac, seed=10 + seed)
            cfg = EstimatorConfig(hypotheses=1000)
            rng = np.random.default_rng(seed)
            errs_ng.append(max_error(ngransac(pts0, pts1, cfg, None, rng), R, t))
            errs_cv.append(max_error(opencv(pts0, pts1, cfg, None, rng), R, t))
        errs_ng, errs_cv = np.array(errs_ng), np.array(errs_cv)
        assert (errs_ng < 5).sum() >= (errs_cv < 5).sum(), (frac, errs_ng, errs_cv)
        assert np.median(errs_ng) <= 1.5 * np.median(errs_cv) + 0.25, (
            frac,
            errs_ng,
            errs_cv,
        )


def test_weights_favouring_inliers_win_at_high_outlier_ratio():
    """80% outliers, S = 16: uniform sampling almost never draws an all-inlier set
    (0.2^5 per set), weights 16x higher on inliers draw one with 0.8^5 per set.
    0.25 px noise so that minimal sets of inliers give models within 5 degrees."""
    cfg = EstimatorConfig(hypotheses=16)
    ok_uniform = ok_guided = 0
    for seed in range(12):
        pts0, pts1, R, t, inlier = synthetic_matches(
            400, 0.8, 100 + seed, noise_px=0.25
        )
        log_w = np.where(inlier, np.log(16.0), 0.0)
        rng = np.random.default_rng(seed)
        ok_uniform += max_error(ngransac(pts0, pts1, cfg, None, rng), R, t) < 5
        ok_guided += max_error(ngransac(pts0, pts1, cfg, log_w, rng), R, t) < 5
    assert ok_guided >= 11
    assert ok_uniform <= 3


@pytest.mark.parametrize(
    "case", ["empty", "four", "identical", "nan-points", "nan-weights", "zero-weights"]
)
def test_degenerate_input_is_a_failure_value(case):
    pts0, pts1, *_ = synthetic_matches(50, 0.0, seed=5)
    lw = None
    if case == "empty":
        pts0, pts1 = np.zeros((0, 2)), np.zeros((0, 2))
    elif case == "four":
        pts0, pts1 = pts0[:4], pts1[:4]
    elif case == "identical":
        pts0, pts1 = np.repeat(pts0[:1], 30, 0), np.repeat(pts1[:1], 30, 0)
    elif case == "nan-points":
        pts0 = pts0.copy()
        pts0[7, 1] = np.nan
    elif case == "nan-weights":
        lw = np.zeros(50)
        lw[3] = np.nan
    elif case == "zero-weights":
        lw = np.full(50, -np.inf)
    res = ngransac(
        pts0, pts1, EstimatorConfig(hypotheses=16), lw, np.random.default_rng(0)
    )
    assert res.failed and res.reason
    assert res.counts.shape == (len(pts0),) and res.counts.sum() == 0
    assert res.inliers.shape == (len(pts0),) and not res.inliers.any()


def test_no_solution_keeps_the_drawn_counts():
    # Five correspondences, one set: repeated indices are likely (1 - 5!/5^5) and
    # such a set is not solved, yet it was drawn and must be counted.
    pts0, pts1, *_ = synthetic_matches(5, 0.0, seed=6)
    cfg = EstimatorConfig(hypotheses=1)
    res = ngransac(pts0, pts1, cfg, None, np.random.default_rng(0))
    sets = draw_minimal_sets(np.full(5, 0.2), 1, np.random.default_rng(0))
    assert len(np.unique(sets)) < 5  # the seed draws a repeated index
    assert res.failed and res.reason.startswith("no-model")
    np.testing.assert_array_equal(res.counts, np.bincount(sets[0], minlength=5))


def test_mismatched_log_weights_is_bad_input():
    pts0, pts1, *_ = synthetic_matches(30, 0.0, seed=7)
    res = ngransac(
        pts0, pts1, EstimatorConfig(), np.zeros(29), np.random.default_rng(0)
    )
    assert res.failed and res.reason.startswith("bad-input") and "(30,)" in res.reason


def test_a_correspondence_held_at_two_indices_is_a_repeat():
    """Training tasks hold one correspondence at several indices (matches are
    drawn with replacement). Indices 0..4 below are 4 distinct correspondences (4
    is a copy of 0); index 5 is distinct but has weight 0. Every drawn set is
    under-determined, so none may be solved: the run fails. Compared by index,
    the sets of 5 distinct indices (5!/5^5 of them, about 8 of 200) are solved
    and a pose comes back from 4 points."""
    pts0, pts1, *_ = synthetic_matches(5, 0.0, seed=8)
    pts0 = np.vstack([pts0[:4], pts0[:1], pts0[4:]])  # (6, 2): index 4 copies 0
    pts1 = np.vstack([pts1[:4], pts1[:1], pts1[4:]])
    lw = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -np.inf])
    cfg = EstimatorConfig(hypotheses=200)
    res = ngransac(pts0, pts1, cfg, lw, np.random.default_rng(0))
    p = sampling_probabilities(lw, 6)
    sets = draw_minimal_sets(p, 200, np.random.default_rng(0))
    assert (np.sort(sets, axis=1) == np.arange(5)).all(axis=1).sum() > 0
    assert res.failed and res.reason.startswith("no-model"), res.reason
    assert res.counts.sum() == 5 * 200 and res.counts[5] == 0
