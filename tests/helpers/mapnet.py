"""A feature network whose key-point logits are a fixed map, for measurements
worked out by hand."""

from __future__ import annotations

import torch

from common.models.base import FeatureNet


class MapNet(FeatureNet):
    """Key-point logits = ``logits`` ``(H, W)``; the test score is
    ``exp(logits) / scale`` under ``threshold``; every descriptor is the same
    unit vector."""

    def __init__(
        self, logits: torch.Tensor, threshold: float | None = None, scale: float = 1.0
    ) -> None:
        super().__init__()
        self.logits = torch.nn.Parameter(logits)
        self.test_threshold = threshold
        self.scale = scale

    def forward(self, image):
        return self.logits[None, None], torch.zeros(1, 2, *self.logits.shape)

    def keypoint_logits(self, score, size=None):
        return score[:, 0]

    def detection_scores(self, score, size=None):
        return score[:, 0].exp() / self.scale

    def describe(self, desc, kpts):
        return torch.nn.functional.normalize(torch.ones(1, kpts.shape[1], 2), dim=-1)
