"""Per-pair evaluation shared by ``rfp eval``, the training loop's validation and the
evaluator actors: features -> matches -> estimator -> pose error and statistics.

A *method* turns a :class:`~common.types.Pair` into :class:`PairMatches` (pixel key
points of both images and the match list); :func:`evaluate_pair` runs the robust
estimator on the matches in normalised coordinates and scores the pose with the
protocol of :mod:`common.metrics`. Methods: :class:`NetworkMethod` (a
:class:`~common.models.base.FeatureNet` under the deterministic test procedure of
:mod:`common.detection`) and :class:`RootSiftMethod` (the classic baseline).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np
import torch

from common import detection, rootsift
from common.config import EstimatorConfig, ModelConfig
from common.estimators import get_estimator
from common.geometry import normalize_points
from common.metrics import estimate_error, gt_inlier_mask
from common.models.base import FeatureNet
from common.models.ngransac import ngransac_inputs
from common.models.registry import build_backbone
from common.types import EstimateResult, Pair
from common.xfeat_native import detect_native

FEATURE_NAMES = ("xfeat", "superpoint", "disk", "rootsift")
#: Detection procedures of a network: ``paper`` (DESIGN.md §2's test procedure, any
#: backbone) or ``native`` (XFeat's own, :mod:`common.xfeat_native`).
DETECTIONS = ("paper", "native")
#: NG-RANSAC hypotheses at test time (16 during training).
TEST_HYPOTHESES = 1000


@dataclass
class PairMatches:
    """Key points of both images (pixels, ``(N, 2)``/``(M, 2)`` float64), the match
    list ``idx0``/``idx1`` ``(K,)``, the matching ``ratio`` ``(K,)`` (first to second
    nearest-neighbour distance; NG-RANSAC's side information), and the seconds
    spent detecting (both images) and matching."""

    kpts0: np.ndarray
    kpts1: np.ndarray
    idx0: np.ndarray
    idx1: np.ndarray
    ratio: np.ndarray
    time_detect: float = 0.0
    time_match: float = 0.0

    def __len__(self) -> int:
        return int(len(self.idx0))


def drop_matches(
    matches: PairMatches, gt: np.ndarray, true: bool, fraction: float, order
) -> PairMatches:
    """``matches`` without the first ``round(fraction * n)`` of its ``n`` true
    (``true``) or false matches in ``order`` (a permutation of the K matches);
    ``gt`` ``(K,)`` marks the true ones. The key points stay. ``rfp headroom``'s
    oracle: how the pose would move with cleaner matches."""
    order = np.asarray(order)
    pool = order[gt[order] == true]
    keep = np.ones(len(gt), dtype=bool)
    keep[pool[: int(round(fraction * len(pool)))]] = False
    return replace(
        matches,
        idx0=matches.idx0[keep],
        idx1=matches.idx1[keep],
        ratio=matches.ratio[keep],
    )


class FeatureMethod:
    """A feature configuration: detection, description and matching of a pair."""

    #: Name in tables, plots and results.json.
    label: str = ""
    #: Where the weights came from (one line, for the log).
    source: str = ""

    def match(self, pair: Pair) -> PairMatches:
        raise NotImplementedError


class RootSiftMethod(FeatureMethod):
    """OpenCV SIFT (2000 features), RootSIFT, Lowe's ratio test (0.8)."""

    def __init__(
        self,
        label: str = "rootsift",
        max_features: int = rootsift.MAX_FEATURES,
        ratio: float = rootsift.RATIO,
    ) -> None:
        self.label, self.max_features, self.ratio = label, max_features, ratio

    def match(self, pair: Pair) -> PairMatches:
        t0 = time.perf_counter()
        f0 = rootsift.sift_features(pair.image0, self.max_features)
        f1 = rootsift.sift_features(pair.image1, self.max_features)
        t1 = time.perf_counter()
        m = rootsift.ratio_match(f0.desc, f1.desc, self.ratio)
        t2 = time.perf_counter()
        return PairMatches(f0.kpts, f1.kpts, m.idx0, m.idx1, m.ratio, t1 - t0, t2 - t1)


class NetworkMethod(FeatureMethod):
    """A :class:`FeatureNet` under the deterministic test procedure (threshold,
    NMS, border, top-k) with mutual-nearest-neighbour matching.

    Wraps a live model, so the training loop can validate its current weights.
    """

    def __init__(
        self,
        model: FeatureNet,
        label: str = "",
        max_keypoints: int | None = detection.MAX_KEYPOINTS,
        nms_radius: int = detection.NMS_RADIUS,
        border: int = detection.BORDER,
    ) -> None:
        self.model = model
        self.label = label or type(model).__name__.lower()
        self.max_keypoints, self.nms_radius, self.border = (
            max_keypoints,
            nms_radius,
            border,
        )

    def detect(self, image: np.ndarray) -> detection.Detections:
        return detection.detect(
            self.model, image, self.max_keypoints, self.nms_radius, self.border
        )

    def match(self, pair: Pair) -> PairMatches:
        was_training = self.model.training
        self.model.eval()
        try:
            t0 = time.perf_counter()
            d0, d1 = self.detect(pair.image0), self.detect(pair.image1)
            _sync(d0.desc)
            t1 = time.perf_counter()
            with torch.no_grad():
                m = detection.match_detections(d0, d1)
            idx0, idx1, ratio = (x.cpu().numpy() for x in (m.idx0, m.idx1, m.ratio))
            t2 = time.perf_counter()
        finally:
            self.model.train(was_training)
        return PairMatches(
            d0.kpts.cpu().numpy().astype(np.float64),
            d1.kpts.cpu().numpy().astype(np.float64),
            idx0.astype(np.int64),
            idx1.astype(np.int64),
            ratio.astype(np.float64),
            t1 - t0,
            t2 - t1,
        )


class NativeXFeatMethod(NetworkMethod):
    """XFeat under its own detection (:func:`common.xfeat_native.detect_native`:
    threshold 0.05, 5x5 NMS, score = key-point probability x reliability, top-k)
    with the same MNN matching; ``nms_radius`` and ``border`` do not apply."""

    def detect(self, image: np.ndarray) -> detection.Detections:
        return detect_native(self.model, image, self.max_keypoints)


def _sync(t: torch.Tensor) -> None:
    # CUDA runs asynchronously: without a sync the detection time would be charged
    # to matching.
    if t.is_cuda:
        torch.cuda.synchronize(t.device)


def build_method(
    features: str,
    weights: str | None = None,
    label: str = "",
    device: str | torch.device = "cpu",
    max_keypoints: int | None = detection.MAX_KEYPOINTS,
    nms_radius: int = detection.NMS_RADIUS,
    detection_name: str = "paper",
) -> FeatureMethod:
    """A method by name: ``rootsift`` (no weights), ``xfeat``, ``superpoint`` or
    ``disk`` (weights loaded by :func:`common.models.registry.build_backbone`;
    ``source`` on the result says from where). ``detection_name``: ``paper`` (the
    test procedure) or ``native`` (XFeat's own detection; xfeat only)."""
    if features not in FEATURE_NAMES:
        raise ValueError(
            f"unknown features {features!r}; choices: {', '.join(FEATURE_NAMES)}"
        )
    if detection_name not in DETECTIONS:
        raise ValueError(
            f"unknown detection {detection_name!r}; choices: {', '.join(DETECTIONS)}"
        )
    if detection_name == "native" and features != "xfeat":
        raise ValueError(
            f"detection 'native' is XFeat's own procedure; {features} has only 'paper'"
        )
    if features == "rootsift":
        if weights is not None:
            raise ValueError("rootsift takes no weights")
        return RootSiftMethod(label or "rootsift", max_features=max_keypoints or 2000)
    model, source = build_backbone(ModelConfig(backbone=features, weights=weights))
    model = model.to(device).eval()
    cls = NativeXFeatMethod if detection_name == "native" else NetworkMethod
    method = cls(model, label or features, max_keypoints, nms_radius)
    method.source = source
    return method


def eval_estimator_config(cfg: EstimatorConfig) -> EstimatorConfig:
    """The estimator settings at test time: NG-RANSAC draws 1000 hypotheses."""
    if cfg.name == "ngransac":
        return replace(cfg, hypotheses=TEST_HYPOTHESES)
    return cfg


def ngransac_log_weights(
    ngransac: torch.nn.Module | None,
    pts0: np.ndarray,
    pts1: np.ndarray,
    ratio: np.ndarray,
) -> np.ndarray | None:
    """NG-RANSAC's log sampling weights ``(K,)`` for normalised matches (None:
    no network, or too few matches for its instance norm; the estimator then
    samples uniformly or fails on the count)."""
    if ngransac is None or len(pts0) < 2:
        return None
    device = next(ngransac.parameters()).device
    with torch.no_grad():
        x = ngransac_inputs(pts0, pts1, ratio).to(device)  # (1, 5, K, 1)
        return ngransac(x)[0].double().cpu().numpy()


def evaluate_matches(
    pair: Pair,
    matches: PairMatches,
    estimator_cfg: EstimatorConfig,
    rng: np.random.Generator,
    ngransac: torch.nn.Module | None = None,
) -> dict:
    """Estimate and score a pair's matches; see :func:`evaluate_pair`."""
    k0 = matches.kpts0[matches.idx0]  # (K, 2) pixels
    k1 = matches.kpts1[matches.idx1]
    pts0 = normalize_points(k0, pair.K0)
    pts1 = normalize_points(k1, pair.K1)
    t0 = time.perf_counter()
    log_weights = None
    if estimator_cfg.name == "ngransac":
        log_weights = ngransac_log_weights(ngransac, pts0, pts1, matches.ratio)
    estimator = get_estimator(estimator_cfg.name)
    result: EstimateResult = estimator(pts0, pts1, estimator_cfg, log_weights, rng)
    t_est = time.perf_counter() - t0
    e_R, e_t, err = estimate_error(result, pair.T_0to1)
    K = len(matches)
    inliers = np.asarray(result.inliers, dtype=bool).reshape(-1)
    if len(inliers) != K:  # a failure may come back without a mask
        inliers = np.zeros(K, dtype=bool)
    gt = gt_inlier_mask(pts0, pts1, pair.T_0to1)
    return {
        "name": pair.name,
        "scene": pair.scene,
        "error": float(err),
        "err_R": float(e_R),
        "err_t": float(e_t),
        "failed": result.failed,
        "reason": result.reason,
        "keypoints0": int(len(matches.kpts0)),
        "keypoints1": int(len(matches.kpts1)),
        "matches": int(K),
        "inliers": int(inliers.sum()),
        "gt_inliers": int(gt.sum()),
        "time_detect": float(matches.time_detect),
        "time_match": float(matches.time_match),
        "time_estimate": float(t_est),
        "vis": {
            "kpts0": k0,
            "kpts1": k1,
            "inliers": inliers,
            "gt_inliers": gt,
            "R": np.asarray(result.R, dtype=np.float64),
            "t": np.asarray(result.t, dtype=np.float64).reshape(3),
        },
    }


def evaluate_pair(
    pair: Pair,
    method: FeatureMethod,
    estimator_cfg: EstimatorConfig,
    rng: np.random.Generator,
    ngransac: torch.nn.Module | None = None,
) -> dict:
    """Evaluate one pair with one method.

    Args:
        pair: images, intrinsics and ground truth.
        method: the feature configuration (:func:`build_method`).
        estimator_cfg: the robust estimator; pass it through
            :func:`eval_estimator_config` for the test-time NG-RANSAC setting.
        rng: the estimator's randomness.
        ngransac: NG-RANSAC's network (estimator ``ngransac`` only; None samples
            uniformly).

    Returns:
        A record: ``name``, ``scene``, ``error`` (``max(e_R, e_t)``, degrees,
        sign-invariant translation angle, 180 on failure), ``err_R``, ``err_t``,
        ``failed``, ``reason``, ``keypoints0``, ``keypoints1``, ``matches``,
        ``inliers`` (estimator), ``gt_inliers`` (squared Sampson error to the GT
        essential matrix below 1e-6), ``time_detect``, ``time_match``,
        ``time_estimate`` (seconds), and ``vis``: ``kpts0``, ``kpts1`` ``(K, 2)``
        pixel matches with the ``inliers`` and ``gt_inliers`` masks ``(K,)`` for
        pictures and the estimate ``R`` ``(3, 3)``, ``t`` ``(3,)`` (dropped by
        :func:`json_record`).
    """
    return evaluate_matches(pair, method.match(pair), estimator_cfg, rng, ngransac)


def json_record(record: dict) -> dict:
    """A record without its arrays, for results.json."""
    return {k: v for k, v in record.items() if k != "vis"}


def pair_rng(seed: int, index: int) -> np.random.Generator:
    """The estimator's generator of pair ``index``: independent of the order in which
    pairs are evaluated, so parallel and serial runs give the same numbers."""
    return np.random.default_rng([seed, index])


def evaluate_pairs(
    pairs: Iterable[Pair],
    methods: list[FeatureMethod],
    estimator_cfg: EstimatorConfig,
    seed: int = 0,
    ngransac: torch.nn.Module | None = None,
    on_pair: Callable[[int, Pair], None] | None = None,
) -> dict[str, list[dict]]:
    """Evaluate every method on every pair (each pair is loaded once): records per
    method label, in pair order, arrays dropped. ``on_pair(index, pair)`` runs after
    each pair (progress bars)."""
    out: dict[str, list[dict]] = {m.label: [] for m in methods}
    for index, pair in enumerate(pairs):
        for method in methods:
            rec = evaluate_pair(
                pair, method, estimator_cfg, pair_rng(seed, index), ngransac
            )
            out[method.label].append(json_record(rec))
        if on_pair is not None:
            on_pair(index, pair)
    return out
