"""Plain records passed between the data, the learner and the rollout workers.

They hold numpy arrays only (no tensors), so they pickle cheaply into Ray's object
store and the rollout side never needs torch's autograd.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Pair:
    """One image pair with intrinsics and ground-truth relative pose.

    ``image0``/``image1`` are RGB ``uint8`` arrays ``(H, W, 3)`` (the two may differ
    in size); ``T_0to1`` is ``(4, 4)`` with ``x1 = R x0 + t``.
    """

    image0: np.ndarray
    image1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    name: str = ""
    scene: str = ""

    @property
    def R(self) -> np.ndarray:
        return self.T_0to1[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_0to1[:3, 3]


@dataclass
class EstimateResult:
    """Output of a robust estimator on normalised correspondences.

    ``failed`` is True when no model was found (too few points, degenerate sample,
    ``cv2.error``); ``reason`` says why. ``counts`` is NG-RANSAC's ``(K,)`` number of
    times each correspondence was drawn into a minimal set, else None.
    """

    failed: bool
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    counts: np.ndarray | None = None
    reason: str = ""


@dataclass
class RolloutTask:
    """One black-box run: a sampled correspondence set and what is needed to score it.

    ``kpts0``/``kpts1`` are ``(K, 2)`` pixel coordinates of the sampled matches.
    ``log_weights`` ``(K,)`` are NG-RANSAC's normalised log sampling weights (only for
    the ``ngransac`` estimator). ``policy_version`` is the learner step whose weights
    produced the sample; the learner uses it to measure staleness.
    """

    pair_id: int
    run_id: int
    kpts0: np.ndarray
    kpts1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    policy_version: int = 0
    log_weights: np.ndarray | None = None
    seed: int = 0


@dataclass
class RolloutResult:
    """Loss and diagnostics of one black-box run (failures included, never raised)."""

    pair_id: int
    run_id: int
    loss: float
    err_R: float
    err_t: float
    failed: bool
    reason: str
    num_inliers: int
    inliers: np.ndarray
    gt_inlier_ratio: float
    policy_version: int
    counts: np.ndarray | None = None
    time_s: float = 0.0
