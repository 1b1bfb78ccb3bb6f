"""Does training sample key points where the test procedure selects them? (issue 15,
item 3)

Training draws key points from ``P(x) = exp(L(x)) / sum exp(L)`` over the image
(``FeatureNet.keypoint_logits``); the paper's test procedure keeps the pixels of
``detection_scores`` that pass the threshold, survive NMS and the border, the
strongest ``max_keypoints``. The two agree when ``detection_scores`` is a monotone
function of ``L`` (XFeat: ``exp(L)`` itself) and when the training mass lies where
the selected key points are. Per image this measures:

- ``rank_agreement``: Spearman's rank correlation of ``L`` and the test score over
  the pixels (1 when the test ranks by the training distribution);
- ``mass_on_test``: the training mass on the selected key points' pixels;
  ``mass_near_test``: within ``radius`` of one (``near_test_area``: the share of
  the image that is), i.e. how many of the training draws land on a key point
  that the test would use;
- ``mass_above_threshold``: the mass on pixels whose test score passes the
  threshold; ``mass_border``: on the border the test drops;
- ``test_keypoints`` and ``above_threshold`` (pixels, before NMS): the counts the
  threshold decides. ``L`` is defined up to a constant for training (the sampler
  normalises it), so nothing in the training objective holds the absolute score
  level that this threshold reads.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from common import detection, sampling
from common.models.base import FeatureNet


def _spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra = torch.argsort(torch.argsort(a)).double()
    rb = torch.argsort(torch.argsort(b)).double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra @ rb) / (ra.norm() * rb.norm()))


@torch.no_grad()
def keypoint_match(
    model: FeatureNet,
    image: np.ndarray,
    max_keypoints: int | None = detection.MAX_KEYPOINTS,
    nms_radius: int = detection.NMS_RADIUS,
    border: int = detection.BORDER,
    rank_pixels: int = 200_000,
    test_model: FeatureNet | None = None,
    radius: int = 2,
) -> dict[str, float]:
    """The measures of the module docstring for one RGB image ``(H, W, 3)``.

    ``test_model`` (default ``model``) is the network whose test procedure
    selects (to measure another training distribution against the same
    selection); ``radius``: the neighbourhood ``(2 radius + 1)^2`` of a selected
    key point that counts as near it; ``rank_pixels`` caps the pixels of the
    rank correlation (an even subsample)."""
    test_model = test_model if test_model is not None else model
    model.eval()
    test_model.eval()
    device = next(model.parameters()).device
    H, W = np.asarray(image).shape[:2]
    score, _ = model(detection.image_to_tensor(image, device))
    logits = model.keypoint_logits(score, (H, W))[0]  # (H, W)
    p = sampling.keypoint_log_density(logits[None]).exp().view(H, W)
    test_score, _ = test_model(detection.image_to_tensor(image, device))
    test = test_model.detection_scores(test_score)[0][:H, :W]  # (H, W)
    kpts, _ = detection.select_keypoints(
        test, test_model.test_threshold, nms_radius, border, max_keypoints
    )
    near = torch.zeros(1, 1, H, W, device=device)
    xy = kpts.long()
    near[0, 0, xy[:, 1], xy[:, 0]] = 1.0
    on_test = near[0, 0] > 0
    near = F.max_pool2d(near, 2 * radius + 1, stride=1, padding=radius)[0, 0] > 0
    inner = torch.zeros_like(near)
    inner[border : H - border, border : W - border] = True
    thr = test_model.test_threshold
    above = test >= thr if thr is not None else torch.ones_like(near)
    step = max(1, (H * W) // rank_pixels)
    return {
        "rank_agreement": _spearman(logits.flatten()[::step], test.flatten()[::step]),
        "mass_on_test": float(p[on_test].sum()),
        "mass_near_test": float(p[near].sum()),
        "mass_above_threshold": float(p[above].sum()),
        "mass_border": float(p[~inner].sum()),
        "test_keypoints": float(len(kpts)),
        "above_threshold": float(above.sum()),
        "near_test_area": float(near.float().mean()),
    }
