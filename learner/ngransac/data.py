"""Correspondences and targets of NG-RANSAC's initialisation (``rfp ngransac-init``).

A pair becomes an :class:`InitItem`: the network's input (normalised coordinates and
the matching ratio), the target ``log q`` and the ground-truth inliers. A
:class:`Source` makes items either with the deterministic test procedure or with the
training sampler (see :mod:`learner.ngransac.init`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from common import sampling
from common.config import ModelConfig
from common.data.errors import BadInputError
from common.detection import image_to_tensor
from common.evaluation import build_method
from common.geometry import essential_from_pose, normalize_points
from common.models.ngransac import (
    NGRansacNet,
    init_kl_loss,
    init_target_log_weights,
    ngransac_inputs,
    sampson_error_sq_torch,
)
from common.models.registry import build_backbone
from common.types import Pair
from learner.ngransac.config import NGRansacInitConfig


@dataclass
class InitItem:
    """One pair's correspondences: network ``inputs`` ``(1, 5, K, 1)``, target
    ``log_q`` ``(K,)`` and ground-truth inliers ``gt`` ``(K,)`` (squared Sampson
    error to E_gt below thr^2)."""

    inputs: torch.Tensor
    log_q: torch.Tensor
    gt: torch.Tensor

    def __len__(self) -> int:
        return int(self.log_q.shape[0])

    def to(self, device: torch.device) -> InitItem:
        return InitItem(
            self.inputs.to(device), self.log_q.to(device), self.gt.to(device)
        )


def make_item(
    pair: Pair, kpts0: np.ndarray, kpts1: np.ndarray, ratio: np.ndarray, thr: float
) -> InitItem:
    """The item of pixel correspondences ``kpts0``/``kpts1`` ``(K, 2)`` with side
    information ``ratio`` ``(K,)``."""
    pts0 = normalize_points(np.asarray(kpts0, np.float64), pair.K0)  # (K, 2)
    pts1 = normalize_points(np.asarray(kpts1, np.float64), pair.K1)
    T = np.asarray(pair.T_0to1, dtype=np.float64)
    E = torch.from_numpy(essential_from_pose(T[:3, :3], T[:3, 3]))
    p0, p1 = torch.from_numpy(pts0), torch.from_numpy(pts1)
    # Target in float64: errors of 1e-7 against thr^2 = 1e-6 decide its shape.
    log_q = init_target_log_weights(p0, p1, E, thr)
    gt = sampson_error_sq_torch(p0, p1, E) < thr * thr
    return InitItem(ngransac_inputs(pts0, pts1, ratio), log_q.float(), gt)


class Source:
    """Correspondences of the training or validation pairs, per step."""

    def __init__(self, cfg: NGRansacInitConfig, device: torch.device) -> None:
        self.cfg = cfg
        self.device = device
        self.skipped = 0
        self.skip_reasons: list[str] = []
        self.method = None
        self.model = None
        if cfg.correspondences == "detect":
            self.method = build_method(
                cfg.features, cfg.weights, "", device, cfg.max_keypoints
            )
            self.message = self.method.source or cfg.features
        else:
            model, self.message = build_backbone(ModelConfig(cfg.features, cfg.weights))
            self.model = model.to(device).eval()
            for p in self.model.parameters():
                p.requires_grad_(False)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(cfg.seed)

    def item(self, dataset, index: int) -> InitItem | None:
        """The item of ``dataset[index]``, or None (counted, with the reason) for
        an unreadable pair or one with too few correspondences."""
        try:
            pair = dataset[index]
        except BadInputError as e:
            self.skipped += 1
            self.skip_reasons.append(str(e))
            return None
        if self.method is not None:
            m = self.method.match(pair)
            k0, k1, ratio = m.kpts0[m.idx0], m.kpts1[m.idx1], m.ratio
        else:
            k0, k1, ratio = self._sample(pair)
        if len(k0) < self.cfg.min_correspondences:
            self.skipped += 1
            self.skip_reasons.append(
                f"{pair.name or 'pair'}: {len(k0)} correspondences"
            )
            return None
        return make_item(pair, k0, k1, ratio, self.cfg.threshold).to(self.device)

    @torch.no_grad()
    def _sample(self, pair: Pair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One draw of the training sampler (as ``Learner._sample_pair``)."""
        kpts, descs = [], []
        for image in (pair.image0, pair.image1):
            score, desc_map = self.model(image_to_tensor(image, self.device))
            logits = self.model.keypoint_logits(score, image.shape[:2])  # (1, H, W)
            log_density = sampling.keypoint_log_density(logits)
            idx = sampling.sample_keypoints(
                log_density, 1, self.cfg.num_keypoints, self.generator
            )  # (1, 1, N)
            k = sampling.index_to_pixel(idx[0, 0], image.shape[1])  # (N, 2)
            kpts.append(k)
            descs.append(self.model.describe(desc_map, k[None])[0])  # (N, D)
        mnn = sampling.mutual_nearest_neighbours(descs[0], descs[1], kpts[1])
        n = sampling.num_match_draws(len(mnn), self.cfg.match_fraction)
        draws = sampling.sample_matches(mnn.dist, 1, n, self.generator)[0]  # (n,)
        k0 = kpts[0][mnn.idx0][draws].cpu().numpy()
        k1 = kpts[1][mnn.idx1][draws].cpu().numpy()
        return k0, k1, mnn.ratio[draws].cpu().numpy()


def pair_items(source: Source, dataset, count: int, progress: bool, desc: str):
    """Items of the first ``count`` pairs; bad and too small pairs skipped."""
    bar = tqdm(range(count), desc=desc, unit="pair", disable=not progress)
    return [it for i in bar if (it := source.item(dataset, i)) is not None]


def item_metrics(net: NGRansacNet, item: InitItem) -> dict[str, torch.Tensor]:
    """KL and the predicted weight mass on GT inliers of one pair (differentiable)."""
    log_w = net(item.inputs)[0]  # (K,)
    return {
        "kl": init_kl_loss(log_w, item.log_q),
        "gt_mass": log_w.exp()[item.gt].sum(),
        "gt_fraction": item.gt.float().mean(),
    }


@torch.no_grad()
def evaluate(net: NGRansacNet, items: list[InitItem]) -> dict[str, float]:
    """Mean KL and GT-inlier mass over items, the network in eval mode."""
    was_training = net.training
    net.eval()
    try:
        rows = [item_metrics(net, it) for it in items]
    finally:
        net.train(was_training)
    return {k: float(torch.stack([r[k] for r in rows]).mean()) for k in rows[0]}


__all__ = ["InitItem", "Source", "evaluate", "item_metrics", "make_item", "pair_items"]
