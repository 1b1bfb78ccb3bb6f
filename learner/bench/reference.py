"""The paper's training loop, reproduced for timing only (``rfp bench`` section 5).

This is the structure of the public code (aritra0593/Reinforced-Feature-Points,
``Training/engine.py`` and ``utils.py``), with our SuperPoint, our black box and
the paper's settings, so that the benchmark compares loop structures on the same
machine in the same run:

- one pair per step, both images in one forward pass;
- per key-point sample, the normalised heat map copied to the CPU and 600 pixels
  per image drawn with ``numpy.random.choice`` over the flattened map;
- matching with OpenCV's brute-force matcher with cross check on CPU copies of the
  descriptors, sorted by distance;
- per match sample, Python loops per match to gather distances, points and
  descriptors, a ``numpy.random.choice`` over the softmax of the distances, a small
  autograd graph for the match term, and a Python loop per match scattering its
  gradient back to the key points;
- the 9 black-box runs one after the other in the learner's process;
- gradients assembled as numpy maps (0/1 masks of the drawn pixels, as the public
  code did) and pushed through the network with one ``torch.autograd.backward``,
  then an Adam step.

It is not a training method of this project (the masks are the biased estimator
DESIGN.md rejects); only its cost matters. The black box is the same
``RolloutWorker.run_one`` as the trainer's, so the two loops differ in structure,
not in the robust estimator.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch

from common.config import Config
from common.detection import image_to_tensor
from common.types import Pair, RolloutTask
from learner.bench.parts import StageTimer, device_sync
from rollout.worker import RolloutWorker


class ReferenceLoop:
    """One step of the paper's loop per :meth:`step` (see the module docstring)."""

    def __init__(self, config: Config, model: torch.nn.Module, device: torch.device):
        self.config = config
        self.device = device
        self.model = model.to(device).train()
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.train.lr_features
        )
        self.worker = RolloutWorker(config.estimator, limit_threads=False)
        self.rng = np.random.default_rng(config.train.seed)
        self.matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)

    def step(self, pair: Pair) -> dict[str, float]:
        """One optimiser step on ``pair``; seconds per stage and in total."""
        if pair.image0.shape != pair.image1.shape:
            raise ValueError("the reference loop stacks both images: equal sizes only")
        sc = self.config.sampling
        timer = StageTimer(device_sync(self.device))
        t0 = time.perf_counter()
        H, W = pair.image0.shape[:2]
        with timer("forward"):
            x = torch.cat(
                [image_to_tensor(im, self.device) for im in (pair.image0, pair.image1)]
            )
            semi, desc_org = self.model(x)  # (2, 65, h, w), (2, D, h, w)
            # The public code differentiates the descriptors through a detached copy
            # and pushes the accumulated gradient into the network at the end.
            coarse = desc_org.detach().requires_grad_(True)
            log_map = self.model.keypoint_logits(semi, (H, W))  # (2, H, W)
            heat = log_map.detach().exp()
            heat = heat / heat.sum(dim=(1, 2), keepdim=True)
        masks, losses = [], []
        desc_total = np.zeros(tuple(coarse.shape))  # (2, D, h, w)
        for _ in range(sc.keypoint_samples):
            with timer("keypoints"):
                prob_map = heat.cpu().numpy().astype(np.float64)  # a copy per draw set
                pts, mask = [], np.zeros((2, H, W))
                for i in range(2):
                    p = prob_map[i].ravel()
                    idx = self.rng.choice(H * W, sc.num_keypoints, p=p / p.sum())
                    ys, xs = idx // W, idx % W
                    mask[i, ys, xs] = 1.0
                    pts.append(np.stack([xs, ys], axis=1).astype(np.float64))  # (N, 2)
                kp = torch.from_numpy(np.stack(pts)).float().to(self.device)
                desc = torch.cat(
                    [
                        self.model.describe(coarse[i : i + 1], kp[i : i + 1])
                        for i in (0, 1)
                    ]
                )  # (2, N, D)
            with timer("matching"):
                d_np = desc.detach().cpu().numpy()
                matches = sorted(
                    self.matcher.match(d_np[0], d_np[1]), key=lambda m: m.distance
                )
            mini, grads = [], []
            for _ in range(sc.match_samples):
                with timer("match_sampling"):
                    task, g = self._sample_matches(pair, matches, pts, d_np)
                with timer("blackbox"):
                    mini.append(self.worker.run_one(task).loss)
                grads.append(g)
                masks.append(mask)
            losses.extend(mini)
            with timer("backward"):
                adv = np.asarray(mini) - np.mean(mini)
                if all(g is not None for g in grads):
                    upd = sum(a * g for a, g in zip(adv, grads, strict=True)) / 3.0
                    upd = torch.from_numpy(upd).float().to(self.device)
                    desc_total += (
                        torch.autograd.grad(desc, coarse, upd)[0].cpu().numpy()
                    )
        with timer("backward"):
            adv = np.asarray(losses) - np.mean(losses)
            update = np.sum(adv[:, None, None, None] * np.asarray(masks), axis=0)
            torch.autograd.backward(
                [log_map, desc_org],
                [
                    torch.from_numpy(update / 9.0).float().to(self.device),
                    torch.from_numpy(desc_total / 3.0).float().to(self.device),
                ],
            )
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
        out = dict(timer.seconds)
        out["step"] = time.perf_counter() - t0
        out["loss_mean"] = float(np.mean(losses))
        return out

    def _sample_matches(self, pair, matches, pts, d_np):
        """One match sample as the public ``desc_sampling``: loops per match."""
        K = len(matches)
        if K == 0:
            empty = np.zeros((0, 2))
            return self._task(pair, empty, empty), None
        dist = np.zeros(K)
        d1, d2 = np.zeros((K, d_np.shape[2])), np.zeros((K, d_np.shape[2]))
        for i in range(K):
            dist[i] = matches[i].distance
            d1[i] = d_np[0][matches[i].queryIdx]
            d2[i] = d_np[1][matches[i].trainIdx]
        prob = np.exp(-dist) / np.sum(np.exp(-dist))
        k = int(0.5 * K)
        drawn = self.rng.choice(K, k, p=prob, replace=True)
        p0, p1 = np.zeros((k, 2)), np.zeros((k, 2))
        for j in range(k):
            p0[j] = pts[0][matches[drawn[j]].queryIdx]
            p1[j] = pts[1][matches[drawn[j]].trainIdx]
        picked = np.zeros(K)
        picked[drawn] = 1.0
        t1 = torch.tensor(d1, requires_grad=True)
        t2 = torch.tensor(d2, requires_grad=True)
        logp = torch.log_softmax(-torch.norm(t1 - t2, dim=1), dim=0)
        logp.backward(torch.from_numpy(picked))
        g = np.zeros(d_np.shape)  # (2, N, D)
        for i in range(K):
            g[0, matches[i].queryIdx] = t1.grad[i].numpy()
            g[1, matches[i].trainIdx] = t2.grad[i].numpy()
        return self._task(pair, p0, p1), g

    def _task(self, pair: Pair, p0: np.ndarray, p1: np.ndarray) -> RolloutTask:
        return RolloutTask(
            pair_id=0,
            run_id=0,
            kpts0=p0,
            kpts1=p1,
            K0=pair.K0,
            K1=pair.K1,
            T_0to1=pair.T_0to1,
            seed=int(self.rng.integers(0, 2**31 - 1)),
        )
