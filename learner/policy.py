"""The feature network as a policy over one image's key points.

Its forward pass gives a log-density over the pixels; the key points are drawn
from it and described. The learner draws through it, rebuilds a replayed draw's
terms through it and ``rfp diagnose --what credit`` (learner/credit.py) reads its
densities, so every caller sees the same support and the same density.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from common import sampling
from common.config import SamplingConfig
from common.detection import candidate_mask, image_to_tensor, rank_candidates
from common.models.base import FeatureNet


def clock(device: torch.device) -> float:
    """Seconds, after the device's queued work is done."""
    # CUDA runs asynchronously: synchronise so forward time is not charged to
    # whatever waits next.
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


class KeypointPolicy:
    """Per-image forward pass, key-point draws and descriptors.

    Args:
        model: the feature network, already on ``device``.
        config: the sampling configuration (support, spread, key points per draw).
        generator: the random stream the draws take (the learner's, shared with
            the match draws so a seed fixes both).
    """

    def __init__(
        self, model: FeatureNet, config: SamplingConfig, generator: torch.Generator
    ) -> None:
        self.model = model
        self.config = config
        self.generator = generator
        self.device = generator.device
        #: Seconds spent in the network's forward passes since the last reset.
        self.forward_seconds = 0.0
        # A list: every forward's log-score map ``(1, H, W)`` enters the graph as
        # a fresh leaf appended here, cut from the weights, so a surrogate's
        # gradient with respect to it is the reward's pull on each pixel
        # (``rfp diagnose --what credit``, learner/credit.py). None in training.
        self.logit_leaves: list[torch.Tensor] | None = None

    def forward(
        self, image: np.ndarray, support: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Per-pixel key-point log-density ``(1, H * W)``, descriptor map and the
        support ``(1, H, W)`` it is normalised over (None: the whole image).

        With ``sampling.candidates=test`` (``rank``) and no ``support`` given, the
        support is the test procedure's candidates (the strongest
        ``num_candidates`` NMS maxima) under these weights. It is a step function
        of the weights, held fixed: the gradient is that of the draws' probability
        given the candidate set.
        """
        t0 = clock(self.device)
        score, desc_map = self.model(image_to_tensor(image, self.device))
        self.forward_seconds += clock(self.device) - t0
        size = image.shape[:2]
        logits = self.model.keypoint_logits(score, size)  # (1, H, W)
        if self.logit_leaves is not None:
            logits = logits.detach().requires_grad_(True)
            self.logit_leaves.append(logits)
        sc = self.config
        if support is None and sc.candidates in ("test", "rank"):
            with torch.no_grad():
                det = self.model.detection_scores(score, size)  # (1, H, W)
                if sc.candidates == "test":
                    support = candidate_mask(det, self.model.test_threshold)
                else:
                    support = rank_candidates(det, sc.num_candidates)
        log_density = sampling.keypoint_log_density(
            logits, support, sc.freeze_spread, sc.spread
        )
        return log_density, desc_map, support

    def describe(
        self, desc_map: torch.Tensor, idx: torch.Tensor, width: int
    ) -> torch.Tensor:
        """Descriptors ``(S, N, D)`` of the key points ``idx`` ``(S, N)``."""
        S, N = idx.shape
        kpts = sampling.index_to_pixel(idx, width)  # (S, N, 2)
        desc = self.model.describe(desc_map, kpts.reshape(1, -1, 2))  # (1, S * N, D)
        return desc.view(S, N, -1)

    def draw(
        self, image: np.ndarray, num_samples: int
    ) -> tuple[
        torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None
    ]:
        """Draw key points of one image: flat indices ``(S, N)``, ``kpts (S, N, 2)``,
        ``desc (S, N, D)``, each draw's log-probability term ``(S, N)`` (their sum
        is ``log P(X)``) and the support drawn from (None: the whole image)."""
        log_density, desc_map, support = self.forward(image)
        sc = self.config
        idx = sampling.sample_keypoints(
            log_density, num_samples, sc.num_keypoints, self.generator, sc.replacement
        )  # (1, S, N)
        terms = sampling.keypoint_log_prob(
            log_density, idx, sc.replacement, per_point=True
        )[0]  # (S, N)
        kpts = sampling.index_to_pixel(idx[0], image.shape[1])  # (S, N, 2)
        desc = self.describe(desc_map, idx[0], image.shape[1])
        return idx[0], kpts, desc, terms, support

    def redraw(
        self, image: np.ndarray, idx: torch.Tensor, support: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The terms ``(S, N)`` and descriptors ``(S, N, D)`` of earlier draws
        ``idx`` ``(S, N)`` under the current weights."""
        # The support the draws came from, not today's: the draws' probability is
        # conditional on it, and a drawn pixel may have left today's.
        log_density, desc_map, _ = self.forward(image, support)
        terms = sampling.keypoint_log_prob(
            log_density, idx[None], self.config.replacement, per_point=True
        )[0]  # (S, N)
        return terms, self.describe(desc_map, idx, image.shape[1])
