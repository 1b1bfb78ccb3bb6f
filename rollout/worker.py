"""The black box as a plain class: correspondences in, task losses out.

:class:`RolloutWorker` has no Ray import; the Ray actor wraps it with
``num_cpus=1``, and ``workers = 0`` runs it in-process. A run that cannot estimate
is a result with ``failed=True`` and the maximal loss, never an exception.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

import numpy as np

from common.config import EstimatorConfig
from common.estimators import get_estimator
from common.geometry import (
    MAX_LOSS,
    normalize_points,
    pose_error,
    pose_loss,
)
from common.metrics import FAILURE_ERROR_DEG, gt_inlier_mask
from common.system import flush_denormals, limit_to_one_thread
from common.types import EstimateResult, RolloutResult, RolloutTask


def gt_inlier_ratio(pts0: np.ndarray, pts1: np.ndarray, T_0to1: np.ndarray) -> float:
    """Fraction of ground-truth inliers (0 for no correspondences)."""
    mask = gt_inlier_mask(pts0, pts1, T_0to1)
    return float(mask.mean()) if len(mask) else 0.0


class RolloutWorker:
    """Runs black-box tasks with one estimator configuration, one thread.

    ``limit_threads=False`` leaves the process's thread settings alone, for the
    in-process black box (``workers = 0``), where they belong to the learner.
    """

    def __init__(self, cfg: EstimatorConfig, limit_threads: bool = True):
        self.cfg = cfg
        # Unknown estimator names are a configuration error: raise here, once.
        self.estimator = get_estimator(cfg.name)
        self._thread_limit = limit_to_one_thread() if limit_threads else None

    def run(self, tasks: list[RolloutTask]) -> list[RolloutResult]:
        """Results in the order of ``tasks``; a bad task never stops the batch."""
        return [self.run_one(task) for task in tasks]

    def run_one(self, task: RolloutTask) -> RolloutResult:
        """One run: normalise, estimate, score against the GT (signed ``e_t``)."""
        # Denormals flushed wherever the run executes (actor, plain process, the
        # learner's own process): OpenCV's RANSAC is 1.4x faster so on real matches,
        # and every place gets the same float mode, hence the same results.
        with flush_denormals():
            return self._run_one(task)

    def _run_one(self, task: RolloutTask) -> RolloutResult:
        start = time.perf_counter()
        num = _num_points(task)
        est = EstimateResult(failed=True, inliers=np.zeros(num, bool))
        gt_ratio = 0.0
        err_R = err_t = FAILURE_ERROR_DEG
        try:
            pts0 = normalize_points(task.kpts0, task.K0)
            pts1 = normalize_points(task.kpts1, task.K1)
            if pts0.shape == pts1.shape:
                gt_ratio = gt_inlier_ratio(pts0, pts1, task.T_0to1)
            # Seeded per task, so a run is reproducible wherever it executes.
            rng = np.random.default_rng(task.seed)
            est = self.estimator(pts0, pts1, self.cfg, task.log_weights, rng)
            if not est.failed:
                T = np.asarray(task.T_0to1, dtype=np.float64)
                err_R, err_t = pose_error(est.R, est.t, T[:3, :3], T[:3, 3])
        except Exception as e:  # one bad task must not kill the batch
            est = EstimateResult(
                failed=True,
                inliers=np.zeros(num, bool),
                reason=f"exception: {type(e).__name__}: {e}",
            )
        failed = est.failed
        if failed:
            err_R = err_t = FAILURE_ERROR_DEG
            loss = MAX_LOSS
        else:
            loss = float(pose_loss(max(err_R, err_t)))
        inliers = np.asarray(est.inliers, dtype=bool).reshape(-1)
        return RolloutResult(
            pair_id=task.pair_id,
            run_id=task.run_id,
            loss=loss,
            err_R=float(err_R),
            err_t=float(err_t),
            failed=failed,
            reason=(est.reason or "unknown") if failed else "",
            num_inliers=int(inliers.sum()),
            inliers=inliers,
            gt_inlier_ratio=gt_ratio,
            policy_version=task.policy_version,
            counts=est.counts,
            time_s=time.perf_counter() - start,
        )

    @staticmethod
    def summarize(results: list[RolloutResult]) -> dict[str, Any]:
        return summarize(results)


def _num_points(task: RolloutTask) -> int:
    try:
        return int(np.asarray(task.kpts0).size // 2)
    except Exception:  # a malformed task still gets a result
        return 0


def summarize(results: list[RolloutResult]) -> dict[str, Any]:
    """Metrics of a list of runs for the dashboards.

    Keys: ``runs``, ``loss_mean``, ``loss_q10``/``q50``/``q90``, the same for
    ``err`` (``max(e_R, e_t)``, failures at 180), ``failure_rate``,
    ``failure_reasons`` (count per reason up to its first colon, so the details of
    a ``cv2-error`` do not split the histogram), ``num_inliers_mean``,
    ``gt_inlier_ratio_mean``, ``time_mean_s``. Empty input gives NaNs.
    """
    n = len(results)
    loss = np.array([r.loss for r in results], dtype=np.float64)
    err = np.array([max(r.err_R, r.err_t) for r in results], dtype=np.float64)
    out: dict[str, Any] = {"runs": n}
    for name, values in (("loss", loss), ("err", err)):
        out[f"{name}_mean"] = float(values.mean()) if n else float("nan")
        for q in (10, 50, 90):
            out[f"{name}_q{q}"] = float(np.percentile(values, q)) if n else float("nan")
    failures = [r.reason.split(":", 1)[0] or "unknown" for r in results if r.failed]
    out["failure_rate"] = len(failures) / n if n else float("nan")
    out["failure_reasons"] = dict(Counter(failures))

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    out["num_inliers_mean"] = mean([r.num_inliers for r in results])
    out["gt_inlier_ratio_mean"] = mean([r.gt_inlier_ratio for r in results])
    out["time_mean_s"] = mean([r.time_s for r in results])
    return out
