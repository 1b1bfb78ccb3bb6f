"""The deterministic test procedure of DESIGN.md §2: detect, describe, match.

Scores from :meth:`FeatureNet.detection_scores`, pixels with score
``>= model.test_threshold`` (None: no threshold), non-maximum suppression with
radius 4, a border of 4 pixels removed, the strongest 2000 kept; descriptors from
:meth:`FeatureNet.describe`; mutual nearest neighbours from :mod:`common.sampling`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from common.models.base import FeatureNet
from common.sampling import Matches, mutual_nearest_neighbours

NMS_RADIUS = 4
BORDER = 4
MAX_KEYPOINTS = 2000


@dataclass
class Detections:
    """Key points of one image: pixel ``kpts`` ``(N, 2)`` ``(x, y)``, their
    ``scores`` ``(N,)`` (strongest first) and L2-normalised ``desc`` ``(N, D)``."""

    kpts: torch.Tensor
    scores: torch.Tensor
    desc: torch.Tensor

    def __len__(self) -> int:
        return int(self.kpts.shape[0])


def nms_mask(scores: torch.Tensor, radius: int = NMS_RADIUS) -> torch.Tensor:
    """``(B, H, W)`` bool: pixels that are the maximum of their
    ``(2 radius + 1)^2`` window (ties all survive; padding never wins)."""
    if radius <= 0:
        return torch.ones_like(scores, dtype=torch.bool)
    # -inf padding: a pixel at the image edge competes only with real pixels.
    padded = F.pad(scores[:, None], (radius,) * 4, value=float("-inf"))
    k = 2 * radius + 1
    # The window maximum is separable: rows then columns, 2k instead of k^2
    # comparisons per pixel (4x faster at radius 4 on a CPU).
    rows = F.max_pool2d(padded, kernel_size=(1, k), stride=1)
    local_max = F.max_pool2d(rows, kernel_size=(k, 1), stride=1)[:, 0]
    return scores == local_max


def candidate_mask(
    scores: torch.Tensor,
    threshold: float | None,
    nms_radius: int = NMS_RADIUS,
    border: int = BORDER,
) -> torch.Tensor:
    """``(B, H, W)`` bool: the pixels of score maps ``(B, H, W)`` that the test
    procedure can keep (threshold, NMS, border), before its top-k."""
    H, W = scores.shape[-2:]
    keep = nms_mask(scores, nms_radius)
    if threshold is not None:
        keep &= scores >= threshold
    if border > 0:
        inner = torch.zeros_like(keep)
        inner[:, border : H - border, border : W - border] = True
        keep &= inner
    return keep


def strongest_mask(scores: torch.Tensor, keep: torch.Tensor, k: int) -> torch.Tensor:
    """``(B, H, W)`` bool: the ``k`` highest ``scores`` among the pixels of ``keep``
    per image (all of them where ``keep`` holds fewer). A function of the scores'
    order alone, so it does not move when they are shifted or scaled."""
    flat = scores.flatten(1).masked_fill(~keep.flatten(1), float("-inf"))  # (B, P)
    k = min(k, flat.shape[1])
    idx = flat.topk(k, dim=1).indices  # (B, k)
    out = torch.zeros_like(flat, dtype=torch.bool).scatter_(1, idx, True)
    return (out & keep.flatten(1)).view_as(keep)


def rank_candidates(scores: torch.Tensor, k: int) -> torch.Tensor:
    """``(B, H, W)`` bool: ``sampling.candidates=rank``'s support, the ``k``
    strongest NMS maxima of score maps ``(B, H, W)`` (border removed, no
    threshold). The one definition that training's draws (learner/policy.py) and
    the measurements against a reference network (learner/shift.py) share."""
    return strongest_mask(scores, candidate_mask(scores, None), k)


def select_keypoints(
    scores: torch.Tensor,
    threshold: float | None,
    nms_radius: int = NMS_RADIUS,
    border: int = BORDER,
    max_keypoints: int | None = MAX_KEYPOINTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Threshold, NMS, border removal and top-k on one score map ``(H, W)``.

    Returns pixel key points ``(N, 2)`` ``(x, y)`` as float32 and their scores
    ``(N,)``, sorted by decreasing score (ties by raster order, so the result is
    deterministic).
    """
    if scores.dim() != 2:
        raise ValueError(f"scores: expected (H, W), got {tuple(scores.shape)}")
    keep = candidate_mask(scores[None], threshold, nms_radius, border)[0]
    ys, xs = torch.nonzero(keep, as_tuple=True)  # raster order
    vals = scores[ys, xs]
    order = torch.sort(vals, descending=True, stable=True).indices
    if max_keypoints is not None:
        order = order[:max_keypoints]
    kpts = torch.stack([xs[order], ys[order]], dim=-1).to(torch.float32)  # (N, 2)
    return kpts, vals[order]


def image_to_tensor(
    image: np.ndarray, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """RGB ``uint8`` ``(H, W, 3)`` to the networks' input ``(1, 3, H, W)`` in [0, 1]."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3), got {image.shape}")
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    return t.permute(2, 0, 1)[None].float() / 255.0  # (1, 3, H, W)


@torch.no_grad()
def detect(
    model: FeatureNet,
    image: np.ndarray,
    max_keypoints: int | None = MAX_KEYPOINTS,
    nms_radius: int = NMS_RADIUS,
    border: int = BORDER,
    threshold: float | None | str = "model",
) -> Detections:
    """Run the test procedure on one RGB ``uint8`` image ``(H, W, 3)``.

    ``threshold="model"`` uses ``model.test_threshold`` (0.00015 for SuperPoint).
    """
    device = next(model.parameters()).device
    score, desc = model(image_to_tensor(image, device))
    size = np.asarray(image).shape[:2]
    return detect_from_outputs(
        model, score, desc, size, max_keypoints, nms_radius, border, threshold
    )


@torch.no_grad()
def detect_from_outputs(
    model: FeatureNet,
    score: torch.Tensor,
    desc: torch.Tensor,
    size: tuple[int, int],
    max_keypoints: int | None = MAX_KEYPOINTS,
    nms_radius: int = NMS_RADIUS,
    border: int = BORDER,
    threshold: float | None | str = "model",
) -> Detections:
    """:func:`detect` on the outputs ``model(image)`` of an image of ``size``
    ``(H, W)`` (batch of one), for callers that reuse the forward pass."""
    H, W = int(size[0]), int(size[1])
    det = model.detection_scores(score)[0]  # (H', W')
    if det.shape[0] < H or det.shape[1] < W:
        raise ValueError(
            f"detection_scores: map {tuple(det.shape)} smaller than the image {(H, W)}"
        )
    # A backbone that pads its input may return a padded map; crop it so no key
    # point lands in the padding.
    det = det[:H, :W]
    thr = model.test_threshold if threshold == "model" else threshold
    kpts, vals = select_keypoints(det, thr, nms_radius, border, max_keypoints)
    descs = model.describe(desc, kpts[None])[0]  # (N, D)
    return Detections(kpts=kpts, scores=vals, desc=descs)


def match_detections(det0: Detections, det1: Detections) -> Matches:
    """Mutual nearest neighbours between the descriptors of two images."""
    return mutual_nearest_neighbours(det0.desc, det1.desc)
