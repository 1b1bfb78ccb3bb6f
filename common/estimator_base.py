"""What every robust estimator shares: the registry it is entered in, and the
input checks and result helpers that make all of them fail the same way on the
same input. :mod:`common.estimators` (OpenCV, PoseLib) and
:mod:`common.guided_ransac` (NG-RANSAC) both build on it."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import EstimatorConfig
from common.geometry import is_rotation
from common.types import EstimateResult

#: name -> fn(pts0, pts1, cfg, log_weights, rng) -> EstimateResult
Estimator = Callable[
    [np.ndarray, np.ndarray, EstimatorConfig, "np.ndarray | None", np.random.Generator],
    EstimateResult,
]
REGISTRY: dict[str, Estimator] = {}

#: Distinct correspondences a 5-point solver needs.
MIN_MATCHES = 5
# Points on one line in either image leave E undetermined (a one-parameter family
# fits them all), yet OpenCV and PoseLib both return a confident model with every
# point an inlier; a relative second singular value below this counts as a line.
COLLINEAR_TOL = 1e-9


def register(name: str) -> Callable[[Estimator], Estimator]:
    def deco(fn: Estimator) -> Estimator:
        REGISTRY[name] = fn
        return fn

    return deco


def failure(reason: str, num_points: int) -> EstimateResult:
    """A failed estimate with an all-False ``(K,)`` inlier mask."""
    inliers = np.zeros(num_points, bool)
    return EstimateResult(failed=True, inliers=inliers, reason=reason)


def check_inputs(pts0: np.ndarray, pts1: np.ndarray) -> str:
    """Why ``(K, 2)`` correspondences cannot be estimated from, or ``""`` if they can.

    Shared by every estimator so that they all fail the same way on the same input.
    """
    if pts0.ndim != 2 or pts0.shape[1] != 2 or pts0.shape != pts1.shape:
        return f"bad-input: shapes {pts0.shape} and {pts1.shape}, want (K, 2)"
    if not (np.all(np.isfinite(pts0)) and np.all(np.isfinite(pts1))):
        return "non-finite: coordinates contain NaN or inf"
    distinct = len(np.unique(np.concatenate([pts0, pts1], axis=1), axis=0))
    if distinct < MIN_MATCHES:
        return f"too-few-matches: {distinct} distinct correspondences, need 5"
    for i, pts in enumerate((pts0, pts1)):
        s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        if s[1] <= COLLINEAR_TOL * max(s[0], 1e-300):
            return f"degenerate: the points of image {i} are collinear"
    return ""


def as_points(pts: np.ndarray) -> np.ndarray:
    # OpenCV and PoseLib both want contiguous float64 rows.
    pts = np.asarray(pts, dtype=np.float64)
    if pts.size == 0:
        pts = pts.reshape(0, 2)  # (0, 2): an empty list is no matches, not bad input
    return np.ascontiguousarray(pts)


def finish(R: np.ndarray, t: np.ndarray, inliers: np.ndarray) -> EstimateResult:
    """A successful result, or ``no-model`` when the pose is not a usable one."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(t)
    if not is_rotation(R) or not np.isfinite(norm) or norm < 1e-12:
        return failure("no-model: invalid pose", len(inliers))
    if not inliers.any():
        return failure("no-model: no inliers", len(inliers))
    return EstimateResult(
        failed=False, R=np.asarray(R, dtype=np.float64), t=t / norm, inliers=inliers
    )
