"""SuperPoint (DeTone et al. 2018) with Magic Leap's architecture and weight format.

The layers and their names are those of ``SuperPointNet`` in Magic Leap's
``demo_superpoint.py`` (magicleap/SuperPointPretrainedNetwork), so its
``superpoint_v1.pth`` (a plain state dict of 24 tensors, ``conv1a.weight`` ...
``convDb.bias``, no batch norm) loads unchanged. Imports torch only.

Conventions (tested in tests/common/models):
- Input: RGB in ``[0, 1]`` ``(B, 3, H, W)`` (or grey ``(B, 1, H, W)``), converted to
  grey with the ITU-R BT.601 weights 0.299 R + 0.587 G + 0.114 B, which is what
  ``cv2.imread(..., IMREAD_GRAYSCALE)`` / ``cv2.cvtColor`` compute and so what the demo
  fed the network (grey / 255).
- Any size: the grey image is zero-padded at the bottom and right to a multiple of 8
  (zeros, like the convolutions' own padding at the top and left); the heat maps
  are cropped back with ``size`` (see :meth:`SuperPoint.keypoint_logits`).
- Heat map: channel ``k`` of cell ``(i, j)`` is pixel ``(8i + k // 8, 8j + k % 8)``,
  channel 64 is the dustbin.
- Descriptors: the centre of cell ``j`` lies at pixel ``8j + 3.5``; the cell grid is
  read with ``grid_sample(align_corners=True)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.atomic import save_atomic
from common.models.base import FeatureNet
from common.models.dense import bilinear_lookup, crop_map
from common.models.weights import check_state_dict, read_checkpoint

#: Cell size of the heat map and the descriptor grid.
CELL = 8
#: Pixel of the centre of cell 0 (cell j: ``CELL * j + CELL_CENTRE``).
CELL_CENTRE = 3.5
#: ITU-R BT.601 luma weights (OpenCV's RGB -> grey).
GREY_WEIGHTS = (0.299, 0.587, 0.114)

_C1, _C2, _C3, _C4, _C5, _D1 = 64, 64, 128, 128, 256, 256


def cells_to_pixels(cells: torch.Tensor) -> torch.Tensor:
    """Rearrange per-cell channels ``(B, 64, h, w)`` to pixels ``(B, 8h, 8w)``:
    channel ``k`` of cell ``(i, j)`` goes to pixel ``(8i + k // 8, 8j + k % 8)``."""
    # pixel_shuffle's layout: out[b, 0, r*i + a, r*j + c] = in[b, r*a + c, i, j].
    return F.pixel_shuffle(cells, CELL).squeeze(1)  # (B, 8h, 8w)


def to_grey(image: torch.Tensor) -> torch.Tensor:
    """RGB ``(B, 3, H, W)`` (or grey ``(B, 1, H, W)``) to grey ``(B, 1, H, W)``."""
    if image.dim() != 4 or image.shape[1] not in (1, 3):
        raise ValueError(
            f"SuperPoint expects images (B, 3, H, W) or (B, 1, H, W), "
            f"got {tuple(image.shape)}"
        )
    if image.shape[1] == 1:
        return image
    w = torch.tensor(GREY_WEIGHTS, dtype=image.dtype, device=image.device)
    return (image * w.view(1, 3, 1, 1)).sum(dim=1, keepdim=True)


class SuperPoint(FeatureNet):
    """Magic Leap's SuperPointNet behind the :class:`FeatureNet` interface."""

    test_threshold = 0.00015  # the paper's value (the demo's 0.015 is another setting)

    def __init__(self) -> None:
        super().__init__()
        conv = nn.Conv2d
        self.conv1a = conv(1, _C1, 3, 1, 1)
        self.conv1b = conv(_C1, _C1, 3, 1, 1)
        self.conv2a = conv(_C1, _C2, 3, 1, 1)
        self.conv2b = conv(_C2, _C2, 3, 1, 1)
        self.conv3a = conv(_C2, _C3, 3, 1, 1)
        self.conv3b = conv(_C3, _C3, 3, 1, 1)
        self.conv4a = conv(_C3, _C4, 3, 1, 1)
        self.conv4b = conv(_C4, _C4, 3, 1, 1)
        self.convPa = conv(_C4, _C5, 3, 1, 1)
        self.convPb = conv(_C5, 65, 1, 1, 0)
        self.convDa = conv(_C4, _C5, 3, 1, 1)
        self.convDb = conv(_C5, _D1, 1, 1, 0)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Image ``(B, 3, H, W)`` in ``[0, 1]`` to ``semi`` ``(B, 65, h, w)`` and
        unnormalised descriptors ``(B, 256, h, w)``, ``h = ceil(H / 8)``,
        ``w = ceil(W / 8)``."""
        x = to_grey(image)
        H, W = x.shape[-2:]
        x = F.pad(x, (0, -W % CELL, 0, -H % CELL))  # (B, 1, 8h, 8w)
        x = F.relu(self.conv1a(x))
        x = F.max_pool2d(F.relu(self.conv1b(x)), 2)
        x = F.relu(self.conv2a(x))
        x = F.max_pool2d(F.relu(self.conv2b(x)), 2)
        x = F.relu(self.conv3a(x))
        x = F.max_pool2d(F.relu(self.conv3b(x)), 2)
        x = F.relu(self.conv4a(x))
        x = F.relu(self.conv4b(x))
        semi = self.convPb(F.relu(self.convPa(x)))
        desc = self.convDb(F.relu(self.convDa(x)))
        return semi, desc

    def keypoint_logits(
        self, score: torch.Tensor, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """Per-pixel log-probabilities of the per-cell softmax, dustbin dropped.

        Args:
            score: ``semi`` ``(B, 65, h, w)``.
            size: ``(H, W)`` of the input image: crops the map of an image padded to
                a multiple of 8 back to it. None: the full ``(8h, 8w)`` map.

        Returns:
            ``(B, H, W)``; differentiable.
        """
        logp = F.log_softmax(score, dim=1)[:, :64]  # (B, 64, h, w), dustbin dropped
        return crop_map(cells_to_pixels(logp), size)

    def detection_scores(
        self, score: torch.Tensor, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """Per-cell softmax probabilities, dustbin dropped, ``(B, H, W)`` (the test
        procedure keeps pixels ``>= test_threshold``); ``size`` as in
        :meth:`keypoint_logits`."""
        prob = F.softmax(score, dim=1)[:, :64]  # (B, 64, h, w)
        return crop_map(cells_to_pixels(prob), size)

    def describe(self, desc: torch.Tensor, kpts: torch.Tensor) -> torch.Tensor:
        """L2-normalised descriptors ``(B, N, 256)`` at pixel key points ``(B, N, 2)``.

        As Magic Leap's demo (and SuperGlue's SuperPoint): the dense map is
        L2-normalised per cell first (the quantity SuperPoint's descriptor loss
        trained), interpolated bilinearly with the cell centre of cell ``j`` at pixel
        ``8j + 3.5``, and normalised again.
        """
        dense = F.normalize(desc, dim=1)
        out = bilinear_lookup(dense, kpts, stride=CELL, offset=CELL_CENTRE)
        return F.normalize(out, dim=-1)


def load_superpoint(path: str | os.PathLike) -> SuperPoint:
    """Load Magic Leap's format (a plain state dict of the 24 tensors) strictly.

    Raises:
        FileNotFoundError: no such file.
        common.models.weights.WeightsError: not a checkpoint, or a missing or
            unexpected key or a wrong shape (named with the file).
    """
    path = Path(path)
    model = SuperPoint()
    state = check_state_dict(read_checkpoint(path), model.state_dict(), path)
    model.load_state_dict(state, strict=True)
    return model


def save_superpoint(model: SuperPoint, path: str | os.PathLike) -> Path:
    """Write ``model`` in Magic Leap's format (plain state dict, 24 CPU tensors)."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return save_atomic(state, path)
