"""Robust relative-pose estimators behind one registry (the black box's core).

Every estimator takes normalised camera coordinates ``pts0``, ``pts1`` ``(K, 2)``
(float64) and returns an :class:`~common.types.EstimateResult`; expected failures
(too few points, no model, ``cv2.error``) are results with ``failed=True``, never
exceptions. ``reason`` starts with one of ``non-finite``, ``too-few-matches``,
``degenerate``, ``cv2-error``, ``poselib-error``, ``no-model``, ``bad-input``
(details may follow a colon).

Registered here: ``opencv-ransac`` (the paper's), ``opencv-magsac`` and ``poselib``;
``ngransac`` lives in :mod:`common.guided_ransac` and is imported on first use.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.config import EstimatorConfig
from common.estimator_base import (
    COLLINEAR_TOL,
    MIN_MATCHES,
    REGISTRY,
    Estimator,
    as_points,
    check_inputs,
    failure,
    finish,
    register,
)
from common.types import EstimateResult

__all__ = [
    "COLLINEAR_TOL",
    "MIN_MATCHES",
    "REGISTRY",
    "Estimator",
    "as_points",
    "check_inputs",
    "estimate",
    "estimator_names",
    "failure",
    "finish",
    "get_estimator",
    "register",
]


def get_estimator(name: str) -> Estimator:
    """The estimator registered under ``name``; unknown names list the choices."""
    if name == "ngransac" and name not in REGISTRY:
        import common.guided_ransac  # noqa: F401  (registers "ngransac")
    if name not in REGISTRY:
        choices = sorted(set(REGISTRY) | {"ngransac"})
        raise ValueError(f"unknown estimator {name!r}; choices: {', '.join(choices)}")
    return REGISTRY[name]


def estimator_names() -> list[str]:
    return sorted(set(REGISTRY) | {"ngransac"})


def estimate(
    name: str,
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig | None = None,
    log_weights: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> EstimateResult:
    """Run estimator ``name`` on normalised ``(K, 2)`` points.

    ``cfg`` defaults to :class:`EstimatorConfig` (the paper's settings); ``rng``
    defaults to a generator seeded with 0, so a call without one is repeatable.
    """
    cfg = EstimatorConfig(name=name) if cfg is None else cfg
    rng = np.random.default_rng(0) if rng is None else rng
    return get_estimator(name)(pts0, pts1, cfg, log_weights, rng)


# --------------------------------------------------------------------------- OpenCV


def opencv_estimate(
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig,
    rng: np.random.Generator,
    method: int,
) -> EstimateResult:
    """``findEssentialMat`` (identity camera), then ``recoverPose`` on its inliers.

    The threshold is OpenCV's Sampson distance in normalised units. When OpenCV
    returns several stacked solutions ``(3 s, 3)`` (it runs the 5-point solver
    directly when given exactly 5 points, so all of them fit every point), each is
    decomposed and the one with the most points passing the cheirality check is
    kept; ties go to the first in OpenCV's order. The inlier mask returned is the
    RANSAC inliers that also pass the cheirality check.
    """
    pts0, pts1 = as_points(pts0), as_points(pts1)
    if reason := check_inputs(pts0, pts1):
        return failure(reason, len(pts0))
    # OpenCV 5.1 seeds its RANSAC sampler internally (cv2.setRNGSeed does not reach
    # it), so every call on the same points draws the same samples. Its samples
    # are indices into the list, so a permutation drawn from ``rng`` makes the
    # seed take effect: repeated evaluations then measure RANSAC's own variance.
    perm = rng.permutation(len(pts0))
    pts0, pts1 = np.ascontiguousarray(pts0[perm]), np.ascontiguousarray(pts1[perm])
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    identity = np.eye(3)
    try:
        E, mask = cv2.findEssentialMat(
            pts0,
            pts1,
            identity,
            method=method,
            prob=cfg.confidence,
            threshold=cfg.threshold,
            maxIters=cfg.max_iterations,
        )
        if E is None or mask is None or E.size == 0 or E.shape[1:] != (3,):
            return failure("no-model: findEssentialMat found none", len(pts0))
        best = None
        for E_i in E.reshape(-1, 3, 3):  # (S, 3, 3) candidate solutions
            if not np.all(np.isfinite(E_i)):
                continue
            n, R, t, pose_mask = cv2.recoverPose(
                E_i, pts0, pts1, identity, mask=mask.copy()
            )
            if best is None or n > best[0]:
                best = (n, R, t, pose_mask)
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        return failure(f"cv2-error: {msg}", len(pts0))
    if best is None or best[0] == 0:
        return failure("no-model: no inlier passes the cheirality check", len(pts0))
    _, R, t, pose_mask = best
    inliers = np.zeros(len(perm), dtype=bool)
    inliers[perm] = pose_mask.reshape(-1) > 0  # back to the caller's order
    return finish(R, t, inliers)


@register("opencv-ransac")
def opencv_ransac(
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig,
    log_weights: np.ndarray | None,
    rng: np.random.Generator,
) -> EstimateResult:
    """The paper's black box: OpenCV's 5-point RANSAC (``log_weights`` unused)."""
    return opencv_estimate(pts0, pts1, cfg, rng, cv2.RANSAC)


@register("opencv-magsac")
def opencv_magsac(
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig,
    log_weights: np.ndarray | None,
    rng: np.random.Generator,
) -> EstimateResult:
    """OpenCV's USAC with MAGSAC++ scoring (``log_weights`` unused)."""
    return opencv_estimate(pts0, pts1, cfg, rng, cv2.USAC_MAGSAC)


# -------------------------------------------------------------------------- PoseLib

# Normalised coordinates are pixels of this camera, so PoseLib's thresholds (which it
# divides by the mean focal length) stay in normalised units.
IDENTITY_CAMERA = {
    "model": "PINHOLE",
    "width": 2,
    "height": 2,
    "params": [1.0, 1.0, 0.0, 0.0],
}


def poselib_options(cfg: EstimatorConfig, seed: int) -> tuple[dict, dict]:
    """PoseLib 2.0.5 ``(ransac_opt, bundle_opt)`` for ``cfg``: the only place built.

    PoseLib silently ignores unknown keys (and renamed them between releases), so
    every key set here is checked against ``poselib.RansacOptions()`` /
    ``poselib.BundleOptions()`` by the tests. ``min_iterations`` is 0 so that
    ``cfg.confidence`` decides when to stop, as in OpenCV; PoseLib's default (1000)
    equals ``max_iterations`` and would silently void the confidence.
    ``loss_scale`` is PoseLib's own default for relative pose (half the threshold),
    written out so it follows the threshold by construction.
    """
    ransac = {
        "max_epipolar_error": float(cfg.threshold),
        "success_prob": float(cfg.confidence),
        "max_iterations": int(cfg.max_iterations),
        "min_iterations": 0,
        "seed": int(seed),
    }
    bundle = {"loss_scale": 0.5 * float(cfg.threshold)}
    return ransac, bundle


@register("poselib")
def poselib_ransac(
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig,
    log_weights: np.ndarray | None,
    rng: np.random.Generator,
) -> EstimateResult:
    """PoseLib's LO-RANSAC with non-linear refinement (``log_weights`` unused).

    PoseLib picks the decomposition of E by cheirality itself; its inlier mask is
    the one of the refined model.
    """
    import poselib  # deferred: only runs that use it pay for the import

    pts0, pts1 = as_points(pts0), as_points(pts1)
    if reason := check_inputs(pts0, pts1):
        return failure(reason, len(pts0))
    ransac_opt, bundle_opt = poselib_options(cfg, int(rng.integers(0, 2**31 - 1)))
    try:
        pose, info = poselib.estimate_relative_pose(
            pts0, pts1, IDENTITY_CAMERA, IDENTITY_CAMERA, ransac_opt, bundle_opt
        )
    except (RuntimeError, ValueError) as e:  # pybind11 maps C++ exceptions to these
        return failure(f"poselib-error: {e}", len(pts0))
    inliers = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    if info.get("num_inliers", 0) == 0 or len(inliers) != len(pts0):
        return failure("no-model: PoseLib found none", len(pts0))
    return finish(pose.R, pose.t, inliers)
