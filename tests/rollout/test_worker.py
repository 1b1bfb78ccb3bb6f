"""The rollout worker end to end on synthetic pixel matches (real estimators)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.config import EstimatorConfig
from common.estimators import REGISTRY, estimate, opencv_ransac, register
from common.geometry import MAX_LOSS, normalize_points, pose_error, pose_loss
from common.system import flush_denormals
from common.types import RolloutTask
from rollout.worker import RolloutWorker, summarize
from tests.helpers.scenes import ESTIMATORS, make_scene, result, task_from


@pytest.fixture(scope="module")
def scene() -> dict:
    return make_scene(seed=1)


@pytest.fixture()
def restore_threads():
    import torch

    before = cv2.getNumThreads(), torch.get_num_threads()
    yield torch
    cv2.setNumThreads(before[0])
    torch.set_num_threads(before[1])


def test_worker_limits_threads(restore_threads):
    torch = restore_threads
    RolloutWorker(EstimatorConfig())
    assert cv2.getNumThreads() == 1
    assert torch.get_num_threads() == 1
    cv2.setNumThreads(2)
    torch.set_num_threads(2)
    RolloutWorker(EstimatorConfig(), limit_threads=False)
    assert (cv2.getNumThreads(), torch.get_num_threads()) == (2, 2)


def test_unknown_estimator_is_a_config_error():
    with pytest.raises(ValueError, match="choices"):
        RolloutWorker(EstimatorConfig(name="nope"))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_run_scores_against_ground_truth(name, scene):
    worker = RolloutWorker(EstimatorConfig(name=name))
    res = worker.run_one(task_from(scene))
    assert not res.failed and res.reason == ""
    assert (res.pair_id, res.run_id, res.policy_version) == (3, 7, 11)
    assert res.err_R < 1.0 and res.err_t < 1.0
    assert res.loss == pytest.approx(max(res.err_R, res.err_t))  # linear below 25
    assert res.inliers.shape == (300,) and res.num_inliers == res.inliers.sum()
    assert res.counts is None and res.time_s > 0


def test_loss_uses_signed_translation(scene):
    # Flip the GT translation: the estimate is now 180 degrees off in e_t, which the
    # training loss must see (sign-invariant scoring would call it perfect).
    T = scene["T_0to1"].copy()
    T[:3, 3] *= -1
    res = RolloutWorker(EstimatorConfig()).run_one(task_from(scene, T_0to1=T))
    assert not res.failed
    assert res.err_t > 179.0
    assert res.loss == pytest.approx(MAX_LOSS)


def test_gt_inlier_ratio_is_the_inlier_fraction():
    # Exact inliers (no noise) and outliers >= 10 px off the epipolar line.
    for frac in (0.0, 0.3, 0.75):
        sc = make_scene(num=200, outlier_frac=frac, noise_px=0.0, seed=4)
        res = RolloutWorker(EstimatorConfig()).run_one(task_from(sc))
        assert res.gt_inlier_ratio == pytest.approx(1.0 - frac, abs=1e-12)


def degenerate_tasks(scene: dict) -> dict[str, RolloutTask]:
    k0, k1 = scene["kpts0"], scene["kpts1"]
    nan0 = k0.copy()
    nan0[5, 0] = np.nan
    line = np.c_[np.linspace(10, 900, 40), np.linspace(20, 700, 40)]
    return {
        "empty": task_from(scene, kpts0=np.zeros((0, 2)), kpts1=np.zeros((0, 2))),
        "four": task_from(scene, kpts0=k0[:4], kpts1=k1[:4]),
        "identical": task_from(
            scene, kpts0=np.repeat(k0[:1], 50, 0), kpts1=np.repeat(k1[:1], 50, 0)
        ),
        "collinear": task_from(scene, kpts0=line, kpts1=line * 0.9 + 5),
        "nan": task_from(scene, kpts0=nan0),
        "mismatched": task_from(scene, kpts1=k1[:100]),
        "singular-K": task_from(scene, K0=np.zeros((3, 3))),
    }


@pytest.mark.parametrize("name", ESTIMATORS)
def test_degenerate_tasks_fail_with_max_loss(name, scene):
    worker = RolloutWorker(EstimatorConfig(name=name))
    tasks = degenerate_tasks(scene)
    results = worker.run(list(tasks.values()))
    for case, res in zip(tasks, results, strict=True):
        assert res.failed, case
        assert res.loss == MAX_LOSS and res.err_R == 180.0 and res.err_t == 180.0
        assert res.reason, case
        assert res.num_inliers == 0 and not res.inliers.any()
    reasons = dict(zip(tasks, (r.reason for r in results), strict=True))
    assert reasons["empty"].startswith("too-few-matches")
    assert reasons["identical"].startswith("too-few-matches")
    assert reasons["collinear"].startswith("degenerate")
    assert reasons["nan"].startswith("non-finite")
    assert reasons["singular-K"].startswith("exception: LinAlgError")


def test_a_bad_task_does_not_stop_the_batch(scene):
    worker = RolloutWorker(EstimatorConfig())
    tasks = [
        task_from(scene, run_id=0),
        task_from(scene, run_id=1, K1=np.eye(2)),  # malformed: raises inside
        task_from(scene, run_id=2),
    ]
    results = worker.run(tasks)
    assert [r.run_id for r in results] == [0, 1, 2]
    assert [r.failed for r in results] == [False, True, False]
    assert results[1].reason.startswith("exception:")


@pytest.mark.parametrize("name", ESTIMATORS)
def test_same_seed_same_result(name, scene):
    task = task_from(scene, seed=123)
    a = RolloutWorker(EstimatorConfig(name=name)).run_one(task)
    b = RolloutWorker(EstimatorConfig(name=name)).run_one(task)
    assert (a.loss, a.err_R, a.err_t, a.num_inliers) == (
        b.loss,
        b.err_R,
        b.err_t,
        b.num_inliers,
    )
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_counts_pass_through(scene):
    # An estimator that reports draw counts (as NG-RANSAC does) must see them
    # reach the result unchanged.
    name = "test-opencv-with-counts"

    @register(name)
    def with_counts(pts0, pts1, cfg, log_weights, rng):
        res = opencv_ransac(pts0, pts1, cfg, log_weights, rng)
        res.counts = np.arange(len(pts0))
        return res

    try:
        res = RolloutWorker(EstimatorConfig(name=name)).run_one(task_from(scene))
    finally:
        REGISTRY.pop(name)
    np.testing.assert_array_equal(res.counts, np.arange(300))


def test_the_black_box_runs_with_denormals_flushed_and_leaves_the_mode_as_found(scene):
    # OpenCV's RANSAC meets denormals on real matches and is 1.4x slower with
    # them; every process that runs the black box must flush them, and a worker
    # inside the learner's own flushed block must not turn flushing off.
    name = "test-sees-float-mode"
    tiny = np.array([1e-40], np.float32)  # a float32 denormal
    seen = []

    @register(name)
    def sees_mode(pts0, pts1, cfg, log_weights, rng):
        seen.append(float((tiny * np.float32(1.0))[0]))
        return opencv_ransac(pts0, pts1, cfg, log_weights, rng)

    try:
        worker = RolloutWorker(EstimatorConfig(name=name), limit_threads=False)
        worker.run_one(task_from(scene))
        assert float((tiny * np.float32(1.0))[0]) != 0.0  # off again outside
        with flush_denormals():
            worker.run_one(task_from(scene))
            assert float((tiny * np.float32(1.0))[0]) == 0.0  # still on inside
    finally:
        REGISTRY.pop(name)
    assert seen == [0.0, 0.0]


def test_summarize_hand_computed():
    results = [
        result(0.0, 0.0),
        result(1.0, 1.0),
        result(2.0, 2.0),
        result(3.0, 180.0, True, "cv2-error: assertion failed in solver"),
        result(4.0, 180.0, True, "too-few-matches: 3 distinct"),
        result(4.0, 180.0, True, "cv2-error: something else"),
    ]
    s = summarize(results)
    assert s["runs"] == 6
    assert s["loss_mean"] == pytest.approx(14.0 / 6)
    # Linear interpolation on [0, 1, 2, 3, 4, 4]: rank q/100 * 5.
    assert s["loss_q10"] == pytest.approx(0.5)
    assert s["loss_q50"] == pytest.approx(2.5)
    assert s["loss_q90"] == pytest.approx(4.0)
    assert s["err_q50"] == pytest.approx(91.0)  # between 2 and 180
    assert s["failure_rate"] == pytest.approx(0.5)
    assert s["failure_reasons"] == {"cv2-error": 2, "too-few-matches": 1}
    assert s["gt_inlier_ratio_mean"] == pytest.approx(0.5)
    assert RolloutWorker.summarize(results) == s
    empty = summarize([])
    assert empty["runs"] == 0 and math.isnan(empty["loss_mean"])
    assert empty["failure_reasons"] == {}


def test_loss_matches_geometry_on_a_real_run(scene):
    res = RolloutWorker(EstimatorConfig(name="opencv-magsac")).run_one(task_from(scene))
    # Recompute the loss from the pose the estimator returns, independently.
    est = estimate(
        "opencv-magsac",
        normalize_points(scene["kpts0"], scene["K0"]),
        normalize_points(scene["kpts1"], scene["K1"]),
        rng=np.random.default_rng(0),
    )
    T = scene["T_0to1"]
    e = max(pose_error(est.R, est.t, T[:3, :3], T[:3, 3]))
    assert res.loss == pytest.approx(pose_loss(e))
