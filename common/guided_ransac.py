"""NG-RANSAC's guided RANSAC for essential matrices, in numpy + PoseLib + OpenCV.

A re-implementation of the public C++ ``find_essential_mat`` (vislearn/ngransac)
without an extension to build: S minimal sets of 5 indices are drawn i.i.d. with
replacement from the sampling weights, each is solved with PoseLib's 5-point solver,
every solution is scored by its inlier count (squared Sampson error below thr^2),
all at once in numpy, and the best model's pose is recovered with ``cv2.recoverPose``
on its inliers, like the paper's ``opencv-ransac`` path.

Decisions:
- Solver: ``poselib.relpose_5pt`` on unit bearing vectors (about 12 us per set here,
  and it never asserts, unlike ``cv2.findEssentialMat`` on degenerate samples). It
  keeps only the solutions whose 5 points lie in front of both cameras, so the pool
  holds fewer wrong solutions than the public code's raw E matrices.
- Sets with a repeated correspondence are not solved (5 draws of 4 points have a
  family of solutions): they give no hypothesis but are still counted, since they
  were drawn and belong to the hypothesis pool's probability. Repeats are found by
  value, not by index: training tasks hold one correspondence at several indices
  (matches are drawn with replacement), so 5 distinct indices can be 4 points.
- Ties between hypotheses go to the first drawn (the public code's strict ``>``).
- Pose: ``cv2.recoverPose`` with the winning E on the winning inlier set chooses the
  cheirality-consistent (R, t) by a vote of all inliers. As for ``opencv-ransac``,
  ``inliers`` in the result are the winning model's inliers that also pass the
  cheirality check, and input checks and failure reasons are the shared ones of
  :mod:`common.estimators`, so all estimators fail alike on the same input.
"""

from __future__ import annotations

import cv2
import numpy as np
import poselib

from common.config import EstimatorConfig
from common.estimator_base import as_points, check_inputs, finish, register
from common.types import EstimateResult

#: Size of the minimal set of the 5-point essential matrix solver.
MIN_SET = 5
#: Hypotheses scored per numpy block, to bound memory at S = 1000 (up to 10
#: solutions per set) and K in the thousands: each costs a few (K,) float64 rows.
_SCORE_BLOCK = 256


def hypothesis_pool_log_prob(log_weights, counts):
    """Log-probability of a hypothesis pool: ``sum_c counts_c * log_weights_c``.

    The pool's minimal sets are i.i.d. ordered draws of single correspondences, so
    the probability of the drawn sequence is the product of the drawn weights; its
    gradient with respect to ``log_weights`` is ``counts``. Works on numpy arrays and
    on torch tensors (``log_weights`` ``(..., K)``, ``counts`` ``(..., K)``).
    """
    if hasattr(log_weights, "new_tensor"):  # torch, without importing it here
        counts = log_weights.new_tensor(np.asarray(counts))
        return (counts * log_weights).sum(-1)
    return (np.asarray(counts) * np.asarray(log_weights)).sum(-1)


def check_log_weights(log_weights: np.ndarray | None, K: int) -> str:
    """Why the log weights cannot be sampled from ('' when they can).

    NaN or ``+inf`` values (a diverged network) are a failure like any other;
    ``-inf`` means weight 0. Reasons follow :mod:`common.estimators`.
    """
    if log_weights is None:
        return ""
    if np.shape(log_weights) != (K,):
        return f"bad-input: log_weights shape {np.shape(log_weights)}, want ({K},)"
    lw = np.asarray(log_weights, dtype=np.float64)
    if np.isnan(lw).any() or np.isposinf(lw).any():
        return "non-finite: log weights contain NaN or +inf"
    if not np.isfinite(lw).any():
        return "degenerate: all log weights are -inf"
    return ""


def sampling_probabilities(log_weights: np.ndarray | None, K: int) -> np.ndarray:
    """Probabilities ``(K,)`` float64 from valid, possibly unnormalised log weights.

    None means uniform.
    """
    if log_weights is None:
        return np.full(K, 1.0 / K)
    lw = np.asarray(log_weights, dtype=np.float64).reshape(K)
    # Renormalise in float64: float32 network weights do not sum to 1 exactly, and
    # numpy's sampler rejects probabilities that do not.
    p = np.exp(lw - lw.max())
    return p / p.sum()


def draw_minimal_sets(p: np.ndarray, S: int, rng: np.random.Generator) -> np.ndarray:
    """``(S, 5)`` indices drawn i.i.d. with replacement from probabilities ``p``."""
    return rng.choice(len(p), size=(S, MIN_SET), replace=True, p=p)


def _solve_minimal_sets(b0: np.ndarray, b1: np.ndarray, sets: np.ndarray):
    """``[t]_x R`` ``(H, 3, 3)`` of every solution of every set without a repeated
    correspondence (compared by value: one may sit at several indices)."""
    # One id per distinct correspondence, so copies at other indices share it.
    rows = np.concatenate([b0, b1], axis=1)  # (K, 6)
    _, corr_id = np.unique(rows, axis=0, return_inverse=True)
    ordered = np.sort(corr_id.reshape(-1)[sets], axis=1)  # (S, 5)
    distinct = (np.diff(ordered, axis=1) > 0).all(axis=1)  # (S,)
    Rs, ts = [], []
    for idx in sets[distinct]:
        for pose in poselib.relpose_5pt(b0[idx], b1[idx]):
            Rs.append(pose.R)
            ts.append(pose.t)
    if not Rs:
        return np.zeros((0, 3, 3))
    t = np.asarray(ts)  # (H, 3)
    skew = np.zeros((len(t), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew = skew - skew.transpose(0, 2, 1)
    return skew @ np.asarray(Rs)


def inlier_masks(x0: np.ndarray, x1: np.ndarray, Es: np.ndarray, thr: float):
    """Inlier masks ``(H, K)`` bool: squared Sampson error below ``thr^2``.

    ``x0``, ``x1`` are homogeneous ``(K, 3)``, ``Es`` ``(H, 3, 3)``. Every term of
    the Sampson error is linear in E, so each is one 2-D matrix product.
    """
    e = Es.reshape(-1, 9)  # (H, 9), row-major: e[3 i + j] = E[i, j]
    outer = (x1[:, :, None] * x0[:, None, :]).reshape(-1, 9)  # (K, 9): x1_i x0_j
    num = (e @ outer.T) ** 2  # (x1^T E x0)^2, (H, K)
    den = (e[:, 0:3] @ x0.T) ** 2 + (e[:, 3:6] @ x0.T) ** 2  # (E x0)_0^2 + (E x0)_1^2
    den += (e[:, 0::3] @ x1.T) ** 2 + (e[:, 1::3] @ x1.T) ** 2  # (E^T x1)_0,1^2
    # num < thr^2 den is the Sampson test without dividing by a zero den.
    return num < (thr * thr) * den


def inlier_counts(
    x0: np.ndarray, x1: np.ndarray, Es: np.ndarray, thr: float
) -> np.ndarray:
    """Inliers per hypothesis ``(H,)`` int64 (see :func:`inlier_masks`), in blocks."""
    out = np.empty(len(Es), dtype=np.int64)
    for start in range(0, len(Es), _SCORE_BLOCK):
        block = Es[start : start + _SCORE_BLOCK]
        out[start : start + len(block)] = inlier_masks(x0, x1, block, thr).sum(1)
    return out


def _fail(reason: str, K: int, counts: np.ndarray | None = None) -> EstimateResult:
    if counts is None:
        counts = np.zeros(K, dtype=np.int64)
    return EstimateResult(
        failed=True, inliers=np.zeros(K, dtype=bool), counts=counts, reason=reason
    )


@register("ngransac")
def ngransac(
    pts0: np.ndarray,
    pts1: np.ndarray,
    cfg: EstimatorConfig,
    log_weights: np.ndarray | None,
    rng: np.random.Generator,
) -> EstimateResult:
    """Guided RANSAC on normalised correspondences ``pts0``, ``pts1`` ``(K, 2)``.

    Draws ``cfg.hypotheses`` minimal sets from ``log_weights`` ``(K,)`` (uniform when
    None) and scores at threshold ``cfg.threshold``. ``counts`` ``(K,)`` int64 is how
    often each correspondence was drawn (``counts.sum() == 5 * S`` whenever sets
    were drawn; zeros when the input was rejected before drawing). Deterministic
    given ``rng``. Expected failures are ``failed=True`` results, never exceptions.
    """
    pts0, pts1 = as_points(pts0), as_points(pts1)
    K = len(pts0)
    S = int(cfg.hypotheses)
    if S < 1:
        raise ValueError(f"estimator.hypotheses must be >= 1, got {S}")
    if reason := check_inputs(pts0, pts1) or check_log_weights(log_weights, K):
        return _fail(reason, K)

    sets = draw_minimal_sets(sampling_probabilities(log_weights, K), S, rng)
    counts = np.bincount(sets.ravel(), minlength=K).astype(np.int64)
    x0 = np.concatenate([pts0, np.ones((K, 1))], axis=1)  # (K, 3)
    x1 = np.concatenate([pts1, np.ones((K, 1))], axis=1)  # (K, 3)
    b0 = x0 / np.linalg.norm(x0, axis=1, keepdims=True)
    b1 = x1 / np.linalg.norm(x1, axis=1, keepdims=True)
    Es = _solve_minimal_sets(b0, b1, sets)
    if not len(Es):
        return _fail("no-model: no minimal set gave a solution", K, counts)
    best = int(np.argmax(inlier_counts(x0, x1, Es, cfg.threshold)))  # first of ties
    E = Es[best]
    inliers = inlier_masks(x0, x1, E[None], cfg.threshold)[0]
    try:
        n_good, R, t, pose_mask = cv2.recoverPose(
            E, pts0, pts1, np.eye(3), mask=inliers.astype(np.uint8)[:, None]
        )
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        return _fail(f"cv2-error: {msg}", K, counts)
    if n_good == 0:
        return _fail("no-model: no inlier passes the cheirality check", K, counts)
    result = finish(R, t, pose_mask.reshape(-1) > 0)
    result.counts = counts
    return result


__all__ = [
    "MIN_SET",
    "check_log_weights",
    "draw_minimal_sets",
    "hypothesis_pool_log_prob",
    "inlier_counts",
    "inlier_masks",
    "ngransac",
    "sampling_probabilities",
]
