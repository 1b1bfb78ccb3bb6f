"""Evaluation metrics: pose error per pair, the two AUC forms, per-scene statistics.

Protocol (Yi et al. 2018, followed by NG-RANSAC and the paper): the error of a pair is
``max(e_R, e_t)`` in degrees with the sign-invariant translation angle; a pair whose
estimation failed counts as 180 degrees and is never dropped.

Two AUCs are reported at 5/10/20 degrees:

* :func:`auc_yi`, the paper's number: for a threshold ``T`` the mean over
  ``t in {5, 10, ..., T}`` of the fraction of pairs with error ``< t``. Strict ``<``
  is Yi et al.'s ``np.histogram`` over the bins ``0, 5, ..., 30`` (half-open below
  30). NG-RANSAC's ``util.AUC`` ends its bins at 20, and numpy closes the last bin, so
  it also counts an error of exactly 20 at the 20-degree step; that only matters
  for errors exactly equal to 20.
* :func:`auc_exact`, SuperGlue's ``pose_auc``: the area under the recall curve that
  goes linearly through ``(0, 0)`` and ``(e_(i), i / n)`` for the sorted errors,
  cut at ``T`` and divided by ``T``. (The area under the step-shaped empirical CDF,
  ``mean(max(0, 1 - e / T))``, is smaller by at most ``1 / (2 n)``; SuperGlue's
  trapezoid is the form other papers report, so it is the one used here.)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from common.geometry import (
    essential_from_pose,
    nearest_rotation,
    normalize_points,
    pose_error,
    sampson_error_sq,
)
from common.types import EstimateResult, Pair

#: Error given to a pair without a pose (no model, too few matches, cv2.error).
FAILURE_ERROR_DEG = 180.0
#: AUC thresholds in degrees.
AUC_THRESHOLDS = (5, 10, 20)
#: Yi et al.'s step between the cumulative fractions that are averaged.
YI_STEP_DEG = 5.0
#: Squared Sampson error (normalised coordinates) below which a match is a
#: ground-truth inlier: Sampson distance 0.001, the estimators' threshold.
GT_INLIER_THRESHOLD_SQ = 1e-6
#: Per-scene statistics, the paper's Table 1 columns.
STAT_KEYS = ("keypoints", "matches", "inlier_ratio", "gt_inlier_ratio")


def clean_errors(errors: Iterable[float]) -> np.ndarray:
    """Errors as float64 ``(n,)`` with non-finite values (a failure that slipped
    through as NaN or inf) replaced by :data:`FAILURE_ERROR_DEG`."""
    # An array or a list goes to numpy as it is: list() of an array boxes every
    # element, three quarters of a bootstrap resample's time.
    if not isinstance(errors, np.ndarray | list | tuple):
        errors = list(errors)
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    return np.where(np.isfinite(e), e, FAILURE_ERROR_DEG)


def estimate_error(
    result: EstimateResult, T_0to1: np.ndarray
) -> tuple[float, float, float]:
    """``(e_R, e_t, error)`` in degrees of an estimate against the ground truth.

    Sign-invariant translation angle; a failed estimate gives 180 for all three.
    Both rotations are projected onto SO(3) first: ground truth stored in text
    files is orthonormal only to ~1e-4 (TUM's pairs file: det 0.9996), and the
    angle ``arccos((tr - 1) / 2)`` turns such a deficit into a ~1 degree error
    floor near zero.
    """
    if result.failed:
        return FAILURE_ERROR_DEG, FAILURE_ERROR_DEG, FAILURE_ERROR_DEG
    T = np.asarray(T_0to1, dtype=np.float64)
    R, R_gt = nearest_rotation(result.R), nearest_rotation(T[:3, :3])
    e_R, e_t = pose_error(R, result.t, R_gt, T[:3, 3], sign_invariant=True)
    if not (np.isfinite(e_R) and np.isfinite(e_t)):
        return FAILURE_ERROR_DEG, FAILURE_ERROR_DEG, FAILURE_ERROR_DEG
    return e_R, e_t, max(e_R, e_t)


def auc_yi(
    errors: Iterable[float],
    thresholds: Sequence[float] = AUC_THRESHOLDS,
    step: float = YI_STEP_DEG,
) -> dict[str, float]:
    """Yi et al.'s AUC: mean of the fractions ``P(error < t)`` for
    ``t = step, 2 step, ..., T``; keys are the thresholds as strings."""
    e = clean_errors(errors)
    out: dict[str, float] = {}
    for T in thresholds:
        steps = step * np.arange(1, int(round(T / step)) + 1)  # (T / step,)
        if len(e) == 0:
            out[threshold_key(T)] = 0.0
            continue
        fractions = (e[None, :] < steps[:, None]).mean(axis=1)
        out[threshold_key(T)] = float(fractions.mean())
    return out


def auc_exact(
    errors: Iterable[float], thresholds: Sequence[float] = AUC_THRESHOLDS
) -> dict[str, float]:
    """SuperGlue's ``pose_auc``: trapezoid area under the recall curve through
    ``(0, 0)`` and the sorted errors, up to ``T``, divided by ``T``."""
    e = np.sort(clean_errors(errors))
    n = len(e)
    out: dict[str, float] = {}
    if n == 0:
        return {threshold_key(T): 0.0 for T in thresholds}
    recall = np.arange(n + 1) / n  # (n + 1,), recall[i] after the i-th error
    x = np.concatenate([[0.0], e])  # (n + 1,)
    for T in thresholds:
        last = int(np.searchsorted(x, T))  # points with x < T
        xs = np.concatenate([x[:last], [T]])
        # The curve stays at the recall of the last error below T until T.
        ys = np.concatenate([recall[:last], [recall[last - 1]]])
        area = float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2.0))
        out[threshold_key(T)] = area / float(T)
    return out


def auc_exact_weighted(
    errors: Iterable[float], weights: np.ndarray, T: float
) -> np.ndarray:
    """:func:`auc_exact` at ``T`` of the multisets that hold error ``i`` of
    ``errors`` ``(N,)`` ``weights[r, i]`` times, ``weights`` ``(R, N)`` of
    non-negative integers, ``(R,)``; an empty row gives 0.

    A bootstrap resample is such a multiset, so this reads every resample in
    one pass instead of sorting each. The trapezoid through the sorted errors
    is the step-shaped recall's area plus half a step of height ``1 / W`` (for
    ``W`` errors) at every distinct error below ``T``, so its area times ``W``
    is ``sum_i w_i (T - e_i)_+`` plus half the largest error below ``T``."""
    e = clean_errors(errors)
    w = np.asarray(weights, dtype=np.float64).reshape(-1, len(e))  # (R, N)
    below = np.flatnonzero(e < T)
    below = below[np.argsort(e[below], kind="stable")]  # ascending errors
    wb = w[:, below]  # (R, N_below)
    area = wb @ (T - e[below])  # (R,)
    if len(below):
        held = wb > 0
        # The largest error below T that the row holds: its last held column.
        last = held.shape[1] - 1 - np.argmax(held[:, ::-1], axis=1)  # (R,)
        area += np.where(held.any(axis=1), e[below][last], 0.0) / 2.0
    total = w.sum(axis=1)
    return np.where(total > 0, area / (np.maximum(total, 1.0) * T), 0.0)


def auc_yi_weighted(
    errors: Iterable[float],
    weights: np.ndarray,
    T: float,
    step: float = YI_STEP_DEG,
) -> np.ndarray:
    """:func:`auc_yi` at ``T`` of the multisets ``weights`` ``(R, N)`` makes of
    ``errors`` ``(N,)`` (as :func:`auc_exact_weighted`), ``(R,)``: each error's
    share of the steps it is below, averaged with the weights."""
    e = clean_errors(errors)
    w = np.asarray(weights, dtype=np.float64).reshape(-1, len(e))  # (R, N)
    steps = step * np.arange(1, int(round(T / step)) + 1)  # (T / step,)
    share = (e[:, None] < steps[None, :]).mean(axis=1)  # (N,)
    total = w.sum(axis=1)
    return np.where(total > 0, (w @ share) / np.maximum(total, 1.0), 0.0)


def threshold_key(T: float) -> str:
    """The key of threshold ``T`` in the AUC dicts: ``"10"`` for 10, ``"2.5"``."""
    return str(int(T)) if float(T).is_integer() else str(T)


def gt_inlier_mask(
    pts0: np.ndarray,
    pts1: np.ndarray,
    T_0to1: np.ndarray,
    threshold_sq: float = GT_INLIER_THRESHOLD_SQ,
) -> np.ndarray:
    """``(K,)`` bool: normalised correspondences whose squared Sampson error to
    the ground-truth essential matrix is below ``threshold_sq``."""
    pts0 = np.asarray(pts0, dtype=np.float64).reshape(-1, 2)
    if len(pts0) == 0:
        return np.zeros(0, dtype=bool)
    T = np.asarray(T_0to1, dtype=np.float64)
    t = T[:3, 3]
    # Sampson error is invariant to the scale of E; a unit t keeps E well scaled.
    t = t / max(np.linalg.norm(t), 1e-12)
    E = essential_from_pose(T[:3, :3], t)
    return sampson_error_sq(pts0, pts1, E) < threshold_sq


def pair_gt_inlier_mask(
    pair: Pair,
    m0: np.ndarray,
    m1: np.ndarray,
    threshold_sq: float = GT_INLIER_THRESHOLD_SQ,
) -> np.ndarray:
    """:func:`gt_inlier_mask` of the pixel matches ``m0``/``m1`` ``(K, 2)`` of
    ``pair``, each image's points normalised by its own K."""
    x0, x1 = normalize_points(m0, pair.K0), normalize_points(m1, pair.K1)
    return gt_inlier_mask(x0, x1, pair.T_0to1, threshold_sq)


def ratio(num: float, den: float) -> float:
    """``num / den``, 0 for an empty denominator (a pair without matches has no
    inliers; counting it as 0 keeps it in the mean instead of skipping it)."""
    return float(num) / float(den) if den > 0 else 0.0


def scene_summary(records: Sequence[dict]) -> dict:
    """Summary of one scene from per-pair records.

    Each record has ``error`` (degrees, 180 for failures), ``failed`` (bool),
    ``keypoints0``, ``keypoints1``, ``matches``, ``inliers`` (estimator) and
    ``gt_inliers``. Returns ``{"pairs", "failures", "auc_yi", "auc", "stats"}``;
    ``stats`` are means over pairs (key points: over images).
    """
    errors = [r["error"] for r in records]
    n = len(records)

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else 0.0

    stats = {
        "keypoints": mean(
            [r["keypoints0"] for r in records] + [r["keypoints1"] for r in records]
        ),
        "matches": mean([r["matches"] for r in records]),
        "inlier_ratio": mean([ratio(r["inliers"], r["matches"]) for r in records]),
        "gt_inlier_ratio": mean(
            [ratio(r["gt_inliers"], r["matches"]) for r in records]
        ),
    }
    return {
        "pairs": n,
        "failures": int(sum(bool(r["failed"]) for r in records)),
        "auc_yi": auc_yi(errors),
        "auc": auc_exact(errors),
        "stats": stats,
    }


def mean_summary(summaries: Sequence[dict]) -> dict:
    """Mean over scenes (each scene weighs the same, as in the paper's tables):
    AUCs and statistics averaged, pair and failure counts summed; None AUCs and
    statistics when there is no scene."""
    n = len(summaries)
    if n == 0:
        # No scene of this kind: null, not 0, which would read as a measurement.
        return {
            "scenes": 0,
            "pairs": 0,
            "failures": 0,
            "auc_yi": None,
            "auc": None,
            "stats": None,
        }

    def avg(section: str) -> dict[str, float]:
        keys = summaries[0][section].keys()
        return {k: float(np.mean([s[section][k] for s in summaries])) for k in keys}

    return {
        "scenes": n,
        "pairs": int(sum(s["pairs"] for s in summaries)),
        "failures": int(sum(s["failures"] for s in summaries)),
        "auc_yi": avg("auc_yi"),
        "auc": avg("auc"),
        "stats": avg("stats"),
    }


def cumulative_curve(
    errors: Iterable[float], max_deg: float = 30.0, num: int = 301
) -> tuple[np.ndarray, np.ndarray]:
    """The empirical CDF ``P(error <= x)`` on a grid ``x`` ``(num,)`` up to
    ``max_deg``, for plots."""
    e = np.sort(clean_errors(errors))
    x = np.linspace(0.0, max_deg, num)
    if len(e) == 0:
        return x, np.zeros_like(x)
    return x, np.searchsorted(e, x, side="right") / len(e)
