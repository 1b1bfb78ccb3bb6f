"""End to end: the gradient that ``Learner.sample`` + ``Learner.backward`` put on the
parameters is, in expectation, the exact gradient of the expected loss.

The enumeration tests of test_reinforce.py check the sampling functions and the
surrogate; this one checks the glue around them (results mapped back to their
samples, per-pair baselines, the descriptor term reaching the model's parameters,
the NG-RANSAC term) with everything else real: the real ``Learner``, config and
sampling code, a tiny differentiable model and a deterministic black box.

- Images are 1 x 3 pixels; N = 2 key points per image, drawn with replacement.
  The model's per-pixel logits and 2-D descriptors are smooth functions of the
  pixel's value and position (a handful of parameters).
- Every MNN match is drawn (``match_fraction = 1``), so 1 or 2 draws per run.
- NG-RANSAC is a linear layer on its 5 inputs, log-softmax over the run's draws.
- The black box draws one correspondence from the run's NG-RANSAC weights with the
  task's seed and returns a fixed table's value at its two pixels (one table per
  kind of pair): the loss, and the draw as the hypothesis pool's counts.

The expected loss of a pair is then a finite sum (81 key-point sets, at most 4
match sets each, at most 2 hypotheses), written out below with its own softmaxes,
descriptors and MNN, and differentiated by autograd. With the leave-one-out
baseline the REINFORCE estimate is unbiased, so the Monte-Carlo mean over
repeated steps must agree with it per parameter within a few standard errors.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.config import Config, with_overrides
from common.models.base import FeatureNet
from common.types import Pair, RolloutResult
from learner.learner import Learner

pytestmark = pytest.mark.usefixtures("one_torch_thread")

W = 3  # pixels per image (one row)
N = 2  # key points per image
#: Grey values of the two images of each kind of pair.
VALUES = {
    "A": ([0.2, 0.5, 0.9], [0.7, 0.1, 0.4]),
    "B": ([0.6, 0.3, 0.0], [0.8, 0.5, 0.2]),
}
#: Loss of a correspondence (pixel x0 in image 0, pixel x1 in image 1) per kind.
TABLES = {
    "A": np.array([[1.0, 7.0, 3.0], [4.0, 0.0, 9.0], [6.0, 2.0, 5.0]]),
    "B": np.array([[8.0, 1.0, 4.0], [0.5, 6.0, 2.0], [3.0, 9.0, 1.5]]),
}
#: The kind of a pair travels to the black box in K's principal point.
CX = {"A": 1.0, "B": 1.5}
#: Focal length in pixels: small, so NG-RANSAC's normalised inputs spread widely.
F_PX = 0.5
Z_MAX = 4.0  # standard errors


def features(v: torch.Tensor) -> torch.Tensor:
    """Per-pixel inputs ``(3, W)``: value, squared value, 1."""
    return torch.stack([v, v * v, torch.ones_like(v)])


class TinyNet(FeatureNet):
    """Per pixel: logits ``a . f(v)[:2] + b[pos]``, descriptors
    ``C f(v) + E[:, pos]``."""

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(3)
        # No weight on the constant feature: it would shift every logit alike.
        self.kp_w = torch.nn.Parameter(torch.randn(2, generator=g, dtype=torch.float64))
        self.kp_b = torch.nn.Parameter(torch.randn(W, generator=g, dtype=torch.float64))
        self.desc_w = torch.nn.Parameter(
            torch.randn(2, 3, generator=g, dtype=torch.float64)
        )
        self.desc_b = torch.nn.Parameter(
            torch.randn(2, W, generator=g, dtype=torch.float64)
        )

    def forward(self, image: torch.Tensor):
        v = image[0, 0, 0].double()  # (W,) grey values of the single row
        f = features(v)  # (3, W)
        logits = (self.kp_w @ f[:2] + self.kp_b)[None, None]  # (1, 1, W)
        desc = (self.desc_w @ f + self.desc_b)[None, :, None]  # (1, 2, 1, W)
        return logits, desc

    def keypoint_logits(self, score, size=None):
        return score

    def detection_scores(self, score, size=None):
        return score

    def describe(self, desc, kpts):
        x = kpts[0, :, 0].long()  # integer pixels of the row
        return F.normalize(desc[0, :, 0, x].T, dim=-1)[None]  # (1, N, 2)


class TinyNGRansac(torch.nn.Module):
    """Log weights: log-softmax over the correspondences of ``w . (x0, x1)``.

    Of the 5 inputs only x0 and x1 vary here: y is 0 in a one-row image, and the
    ratio is 1 (no second neighbour outside the NMS window of 3 pixels)."""

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(4)
        # Near-uniform weights, where the expected loss is most sensitive to them.
        self.w = torch.nn.Parameter(torch.randn(2, generator=g) * 0.3)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:  # (B, 5, K, 1)
        x = inputs[:, [0, 2], :, 0]  # (B, 2, K): x0, x1
        logits = (self.w[None, :, None] * x).sum(1)  # (B, K)
        return torch.log_softmax(logits, dim=-1)


def grey(kind: str) -> list[torch.Tensor]:
    """The grey values ``(W,)`` the model sees (uint8, then float32 / 255)."""
    return [
        torch.from_numpy(np.round(np.array(v) * 255).astype(np.uint8)).float() / 255.0
        for v in VALUES[kind]
    ]


def make_pair(kind: str) -> Pair:
    images = [
        np.repeat(np.round(np.array(v) * 255).astype(np.uint8)[None, :, None], 3, 2)
        for v in VALUES[kind]
    ]  # (1, W, 3)
    K = np.array([[F_PX, 0.0, CX[kind]], [0.0, F_PX, 0.0], [0.0, 0.0, 1.0]])
    return Pair(images[0], images[1], K, K.copy(), np.eye(4), name=kind)


def table_blackbox(tasks) -> list[RolloutResult]:
    """One correspondence drawn from the task's weights with its seed; the loss is
    the table's value at its pixels."""
    out = []
    for t in tasks:
        k = len(t.kpts0)
        p = np.full(k, 1.0 / k) if t.log_weights is None else np.exp(t.log_weights)
        c = int(np.random.default_rng(t.seed).choice(k, p=p / p.sum()))
        kind = "A" if t.K0[0, 2] == CX["A"] else "B"
        x0, x1 = int(t.kpts0[c, 0]), int(t.kpts1[c, 0])
        out.append(
            RolloutResult(
                pair_id=t.pair_id,
                run_id=t.run_id,
                loss=float(TABLES[kind][x0, x1]),
                err_R=0.0,
                err_t=0.0,
                failed=False,
                reason="",
                num_inliers=k,
                inliers=np.ones(k, bool),
                gt_inlier_ratio=1.0,
                policy_version=t.policy_version,
                counts=np.bincount([c], minlength=k),
            )
        )
    return out


def mnn(dist: torch.Tensor) -> list[tuple[int, int]]:
    """Mutual nearest neighbours of a small distance matrix, ties to the first
    index (DESIGN.md's rule), by loops."""
    n, m = dist.shape
    out = []
    for i in range(n):
        j = min(range(m), key=lambda jj: (float(dist[i, jj]), jj))
        if min(range(n), key=lambda ii: (float(dist[ii, j]), ii)) == i:
            out.append((i, j))
    return out


def exact_expected_loss(model: TinyNet, ng: TinyNGRansac, kind: str) -> torch.Tensor:
    """The pair's expected loss by enumeration, differentiable in all parameters."""
    pix_logp, desc = [], []
    for v in grey(kind):
        f = features(v.double())
        pix_logp.append(torch.log_softmax(model.kp_w @ f[:2] + model.kp_b, dim=0))
        desc.append(F.normalize((model.desc_w @ f + model.desc_b).T, dim=-1))  # (W, 2)
    cx = CX[kind]
    total = torch.zeros((), dtype=torch.float64)
    for X0 in itertools.product(range(W), repeat=N):
        for X1 in itertools.product(range(W), repeat=N):
            p_x = (pix_logp[0][list(X0)].sum() + pix_logp[1][list(X1)].sum()).exp()
            d0, d1 = desc[0][list(X0)], desc[1][list(X1)]
            dist = torch.sqrt(torch.clamp(2 - 2 * d0 @ d1.T, min=1e-12))  # (N, N)
            matches = mnn(dist.detach())
            p_m = torch.softmax(-torch.stack([dist[i, j] for i, j in matches]), 0)
            for M in itertools.product(range(len(matches)), repeat=len(matches)):
                prob = p_x * torch.stack([p_m[m] for m in M]).prod()
                pix = [(X0[matches[m][0]], X1[matches[m][1]]) for m in M]
                losses = torch.tensor([TABLES[kind][a, b] for a, b in pix])
                if len(M) < 2:  # the learner gives NG-RANSAC at least 2
                    w = torch.ones(1)
                else:
                    # (2, k): normalised x0 and x1 ((x - cx) / f)
                    x = torch.tensor([[a - cx, b - cx] for a, b in pix]).T / F_PX
                    w = torch.softmax((ng.w[:, None] * x).sum(0), 0)
                total = total + prob * (w.double() * losses.double()).sum()
    return total


def flat_grads(params) -> torch.Tensor:
    # No grad: the parameter was not in this step's graph (NG-RANSAC when no run
    # had 2 draws), a zero estimate.
    return torch.cat(
        [
            (p.grad if p.grad is not None else torch.zeros_like(p)).double().reshape(-1)
            for p in params
        ]
    )


@pytest.mark.slow
def test_learner_gradient_matches_exact_gradient_by_enumeration():
    cfg = with_overrides(
        Config(),
        sampling=dict(
            num_keypoints=N,
            keypoint_samples=3,
            match_samples=3,
            match_fraction=1.0,
            baseline="loo",
        ),
        train=dict(device="cpu", workers=0, seed=0, lr_features=1.0, lr_ngransac=1.0),
    )
    model, ng = TinyNet(), TinyNGRansac()
    learner = Learner(cfg, model, "cpu", ngransac=ng)
    groups = {
        "keypoints": [model.kp_w, model.kp_b],
        "matches": [model.desc_w, model.desc_b],
        "ngransac": [ng.w],
    }
    pairs = [make_pair(k) for k in "AB" * 4]  # 4 pairs of each kind per step

    for p in [*model.parameters(), *ng.parameters()]:
        p.grad = None
    exact = sum(
        exact_expected_loss(model, ng, k) * 4 for k in "AB"
    )  # expected per-step sum of per-pair losses
    exact.backward()
    exact_g = {g: flat_grads(ps) for g, ps in groups.items()}

    steps = 500
    samples_g = {g: [] for g in groups}
    for step in range(steps):
        learner.zero_grad()
        # step= gives every repetition fresh black-box seeds.
        samples, tasks = learner.sample(pairs, list(range(len(pairs))), step=step)
        learner.backward(samples, table_blackbox(tasks))
        for g, ps in groups.items():
            samples_g[g].append(flat_grads(ps))

    report = {}
    for g in groups:
        draws = torch.stack(samples_g[g])  # (steps, P)
        mean = draws.mean(0)
        se = draws.std(0) / steps**0.5
        z = (mean - exact_g[g]) / se
        report[g] = (exact_g[g], mean, se, z)
        print(f"{g}: exact {exact_g[g].numpy().round(4)}")
        print(f"{g}: MC    {mean.numpy().round(4)} (SE {se.numpy().round(4)})")
        print(f"{g}: z     {z.numpy().round(2)}")
    for g, (ex, _, se, z) in report.items():
        assert (z.abs() < Z_MAX).all(), (g, z)
        # Power: the exact gradient stands well clear of the noise, so a term
        # that went missing or to the wrong sample would show.
        assert (ex.abs() / se).max() > 4, (g, ex, se)
