"""Where the reward wants key points: the REINFORCE gradient with respect to each
pixel's log-score, summed over groups of candidates (issue 15).

Every fine-tuning run on the shared scenes moved key-point probability off
textured structure onto smooth regions. This measures, without training, which
way the reward pulls on fixed pairs, so that pull can be compared between scenes
and against a control.

For one estimate (one training step's ``n_X x n_M`` runs of one pair), the
surrogate's gradient with respect to each pixel's log-score ``L(x)`` (a leaf cut
from the weights, ``KeypointPolicy.logit_leaves``) is ``g(x)``; the **pull** of a
group ``b`` of candidates is ``-sum_{x in b} g(x)``: the rate at which the pair's
expected (capped) loss falls, in degrees, per unit raise of the group's
log-scores. Positive: the reward wants more key points there. The pulls of a
partition of the support sum to zero (the density is normalised; the spread's
standardisation is shift-invariant too).

Groups (each image's candidates, the support training draws from):

- ``rank``: fifths of the candidates by the training log-density, strongest
  first (XFeat's test procedure ranks by the same score and keeps the strongest
  ``max_keypoints``);
- ``texture``: fifths by the grey level's standard deviation in the 9 x 9 window
  around the pixel (about one XFeat cell), smoothest first;
- ``match``: the candidate's mutual nearest neighbour among the other image's
  candidates is a ground-truth inlier (``gt``), is not (``wrong``), or it has none
  (``none``); among each image's strongest ``MATCH_CANDIDATES`` candidates, all of
  them with ``sampling.candidates=rank`` or ``test`` (with ``image`` every pixel
  is a candidate, and the rest are left out of this binning).

The **control** reads the same draws with the losses permuted among the runs
(``learner.control.shuffle_losses``, as ``train.shuffle_losses`` does): its pull
is zero in expectation, so its spread is the yardstick of the reward's.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch
import torch.nn.functional as F

from common import sampling
from common.bootstrap import bootstrap_statistic, percentile_interval
from common.config import Config
from common.metrics import pair_gt_inlier_mask
from common.models.registry import build_backbone
from common.types import Pair
from learner.control import shuffle_losses
from learner.learner import Learner
from learner.reinforce import reinforce_surrogate
from rollout.pool import make_pool

#: Groups of each binning, in order.
BINS = {
    "rank": ("strongest 1/5", "2/5", "3/5", "4/5", "weakest 1/5"),
    "texture": ("smoothest 1/5", "2/5", "3/5", "4/5", "most textured 1/5"),
    "match": ("gt", "wrong", "none"),
}
#: The strongest candidates per image that the ``match`` binning reads (the
#: test keeps 2000; ``sampling.candidates=rank`` draws from 3000 by default).
MATCH_CANDIDATES = 5000
#: Side of the window of the texture measure (pixels).
TEXTURE_WINDOW = 9


def local_std(image: np.ndarray, window: int = TEXTURE_WINDOW) -> np.ndarray:
    """``(H, W)`` standard deviation of the grey level (RGB mean, 0..255) over the
    ``window x window`` box around each pixel (edges replicated)."""
    grey = torch.as_tensor(np.asarray(image, np.float64))
    if grey.dim() == 3:
        grey = grey.mean(-1)
    x = F.pad(grey[None, None], (window // 2,) * 4, mode="replicate")
    mean = F.avg_pool2d(x, window, stride=1)
    sq = F.avg_pool2d(x * x, window, stride=1)
    return (sq - mean * mean).clamp_min(0.0).sqrt()[0, 0].numpy()


def fifths(values: np.ndarray) -> np.ndarray:
    """``(N,)`` group 0..4 of each value by its rank (ascending, ties by index),
    as equal as ``N`` allows."""
    order = np.argsort(values, kind="stable")
    out = np.empty(len(values), np.int64)
    out[order] = np.arange(len(values)) * 5 // max(len(values), 1)
    return out


def candidate_labels(learner: Learner, pair: Pair) -> list[dict[str, np.ndarray]]:
    """Per image, per binning: ``(H * W,)`` group of each pixel, -1 off the
    support training draws from (the same weights, so the same support) and,
    for ``match``, beyond the strongest ``MATCH_CANDIDATES``."""
    images = (pair.image0, pair.image1)
    idx, descs, out = [], [], []
    # The mode Learner.sample draws in, whatever the caller left.
    learner.model.train(learner.opt_features is not None)
    with torch.no_grad():
        for image in images:
            log_density, desc_map, support = learner.policy.forward(image)
            ld = log_density[0]  # (H * W,)
            keep = torch.isfinite(ld)
            flat = torch.nonzero(keep)[:, 0]  # (N,)
            # The match test on the strongest candidates only: with
            # sampling.candidates=image every pixel is one, and an (N, M) MNN
            # over all of them does not fit.
            order = torch.argsort(ld[flat], descending=True)
            top = flat[order[:MATCH_CANDIDATES]]
            idx.append(top)
            descs.append(
                learner.policy.describe(desc_map, top[None], image.shape[1])[0]
            )
            labels = {}
            for name, key in (
                ("rank", -ld[flat].double().numpy()),
                ("texture", local_std(image).reshape(-1)[flat.numpy()]),
            ):
                lab = np.full(ld.shape[0], -1, np.int64)
                lab[flat.numpy()] = fifths(key)
                labels[name] = lab
            out.append(labels)
        mnn = sampling.mutual_nearest_neighbours(descs[0], descs[1], ratio=False)
    W = [im.shape[1] for im in images]
    pts = [
        sampling.index_to_pixel(idx[i][sel], W[i]).numpy()
        for i, sel in ((0, mnn.idx0), (1, mnn.idx1))
    ]
    gt = pair_gt_inlier_mask(pair, pts[0], pts[1])
    for i, sel in ((0, mnn.idx0), (1, mnn.idx1)):
        lab = np.full(out[i]["rank"].shape, -1, np.int64)
        lab[idx[i].numpy()] = 2
        lab[idx[i][sel].numpy()] = np.where(gt, 0, 1)
        out[i]["match"] = lab
    return out


def pixel_credit(
    learner: Learner, blackbox, pair: Pair, step: int
) -> tuple[dict[str, list[np.ndarray]], np.ndarray]:
    """One estimate on ``pair``: per arm (``reward``, ``control``) the gradient
    ``g`` of the surrogate with respect to each image's log-scores, ``(H * W,)``
    each, and the runs' capped losses ``(n_X n_M,)``. ``step`` seeds the draws'
    runs and the control's permutation."""
    sc = learner.config.sampling
    nX, nM = sc.keypoint_samples, sc.match_samples
    learner.policy.logit_leaves = []
    try:
        samples, tasks = learner.sample([pair], [0], step=step)
        leaves = learner.policy.logit_leaves
    finally:
        learner.policy.logit_leaves = None
    results = blackbox.run(tasks)
    arms = {
        "reward": _capped(results, nX * nM, sc.loss_cap),
        "control": _capped(
            shuffle_losses(results, learner.config.train.seed, step, 0),
            nX * nM,
            sc.loss_cap,
        ),
    }
    s = samples[0]
    out = {}
    for arm, losses in arms.items():
        surrogate = reinforce_surrogate(
            losses.view(nX, nM),
            s.logp_kpts,
            s.logp_matches.detach(),
            None,
            sc.baseline,
            sc.advantage_std_floor,
        )
        grads = torch.autograd.grad(surrogate, leaves, retain_graph=True)
        out[arm] = [g.detach().reshape(-1).double().numpy() for g in grads]
    return out, arms["reward"].numpy()


def _capped(results: list, runs: int, cap: float | None) -> torch.Tensor:
    """The runs' losses ``(runs,)`` in run order, capped as the learner caps them."""
    by_run = {r.run_id: r.loss for r in results}
    losses = torch.tensor([by_run[i] for i in range(runs)], dtype=torch.float32)
    return losses if cap is None else losses.clamp_max(cap)


def group_pulls(grads: list[np.ndarray], labels: list[dict]) -> dict[str, np.ndarray]:
    """Per binning: ``(G,)`` pulls ``-sum g`` over each group, both images."""
    out = {}
    for name, groups in BINS.items():
        total = np.zeros(len(groups))
        for g, lab in zip(grads, labels, strict=True):
            on = lab[name] >= 0
            total -= np.bincount(lab[name][on], weights=g[on], minlength=len(groups))
        out[name] = total
    return out


def measure_credit(
    config: Config, pairs: list[Pair], estimates: int, model, blackbox
) -> dict:
    """``estimates`` estimates on each pair: per arm and binning the pulls
    ``(P, K, G)`` (lists), each group's candidates per image, the runs' mean loss
    per pair, and the first pair's mean pixel pulls of image 0 (for the picture)."""
    learner = Learner(config, model, "cpu")
    for p in learner.model.parameters():
        # Only the log-score leaves are differentiated: the weights' graph
        # would cost a backward pass through the network for nothing.
        p.requires_grad_(False)
    pulls = {arm: {n: [] for n in BINS} for arm in ("reward", "control")}
    sizes = {n: [] for n in BINS}
    loss_mean, first_map = [], None
    for p, pair in enumerate(pairs):
        labels = candidate_labels(learner, pair)
        for n, groups in BINS.items():
            sizes[n].append(
                [
                    np.mean([(lab[n] == g).sum() for lab in labels])
                    for g in range(len(groups))
                ]
            )
        per = {arm: {n: [] for n in BINS} for arm in pulls}
        losses = []
        for k in range(estimates):
            grads, ls = pixel_credit(learner, blackbox, pair, step=p * estimates + k)
            losses.append(ls.mean())
            for arm, g in grads.items():
                for n, v in group_pulls(g, labels).items():
                    per[arm][n].append(v.tolist())
            if p == 0:
                m = -grads["reward"][0] / estimates
                first_map = m if first_map is None else first_map + m
        for arm in pulls:
            for n in BINS:
                pulls[arm][n].append(per[arm][n])
        loss_mean.append(float(np.mean(losses)))
        print(f"credit: pair {p + 1}/{len(pairs)}", file=sys.stderr)
    H, W = pairs[0].image0.shape[:2]
    return {
        "pulls": pulls,
        "candidates_per_image": {
            n: np.mean(v, axis=0).tolist() for n, v in sizes.items()
        },
        "loss_mean": loss_mean,
        "first_map": None if first_map is None else first_map.reshape(H, W),
    }


def summarise(result: dict, resamples: int = 10_000) -> dict:
    """Per binning and group: the mean pull over pairs (each pair's mean over its
    estimates) of each arm and of reward - control (paired by pair), with 95 %
    bootstrap intervals over pairs."""
    out = {}
    for name, groups in BINS.items():
        arms = {
            arm: np.asarray(result["pulls"][arm][name]).mean(axis=1)  # (P, G)
            for arm in ("reward", "control")
        }
        arms["reward - control"] = arms["reward"] - arms["control"]
        rows = []
        for g, label in enumerate(groups):
            row = {
                "group": label,
                "candidates": result["candidates_per_image"][name][g],
            }
            for arm, per_pair in arms.items():
                dist = bootstrap_statistic(per_pair[:, g], np.mean, resamples)
                row[arm] = [float(per_pair[:, g].mean()), *percentile_interval(dist)]
            rows.append(row)
        out[name] = rows
    return out


def credit_table(summary: dict) -> str:
    """Markdown: one block per binning."""
    lines = []
    for name, rows in summary.items():
        lines += [
            f"**{name}** (pull: degrees of expected loss removed per unit raise of "
            "the group's log-scores)",
            "",
            "| group | candidates per image | reward | control | reward - control |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            cells = [
                f"{v[0]:+.3f} [{v[1]:+.3f}, {v[2]:+.3f}]"
                for v in (r["reward"], r["control"], r["reward - control"])
            ]
            lines.append(
                f"| {r['group']} | {r['candidates']:.0f} | " + " | ".join(cells) + " |"
            )
        lines.append("")
    return "\n".join(lines)


def plot_credit(summary: dict, path, title: str) -> None:
    """Bars of each group's pull, reward and control, with their intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(summary), figsize=(4.2 * len(summary), 3.8))
    for ax, (name, rows) in zip(np.atleast_1d(axes), summary.items(), strict=True):
        x = np.arange(len(rows))
        for dx, arm, colour in ((-0.2, "reward", "C3"), (0.2, "control", "C7")):
            v = np.array([r[arm] for r in rows])  # (G, 3)
            err = np.abs(v[:, 1:].T - v[:, 0])
            ax.bar(x + dx, v[:, 0], 0.4, yerr=err, color=colour, label=arm, capsize=3)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(x, [r["group"] for r in rows], rotation=30, ha="right")
        ax.set_title(name)
        ax.set_ylabel("pull (deg per unit log-score)")
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_map(image: np.ndarray, pull: np.ndarray, path, title: str) -> None:
    """The first pair's image 0 beside its mean pixel pull (red: the reward wants
    more key points there), each candidate's pull spread over its 9 x 9 window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = torch.as_tensor(pull, dtype=torch.float64)[None, None]
    smooth = F.avg_pool2d(p, TEXTURE_WINDOW, stride=1, padding=TEXTURE_WINDOW // 2)
    smooth = smooth[0, 0].numpy()
    lim = float(np.quantile(np.abs(smooth), 0.999)) or 1.0
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    axes[0].imshow(image)
    axes[1].imshow(image.mean(-1) if image.ndim == 3 else image, cmap="gray", alpha=0.5)
    # Pixels no candidate's window reaches stay transparent over the image.
    shown = np.ma.masked_where(smooth == 0, smooth)
    im = axes[1].imshow(shown, cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=axes[1], fraction=0.03)
    for ax in axes:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(config: Config, pairs: list[Pair], estimates: int, out, title: str):
    """``rfp diagnose --what credit``: writes ``credit.json``, ``credit.md``,
    ``credit.png`` and ``credit_map.png`` (the first pair) into ``out``; returns
    the JSON path."""
    model, _ = build_backbone(config.model)
    blackbox = make_pool(config)
    try:
        result = measure_credit(config, pairs, estimates, model, blackbox)
    finally:
        blackbox.close()
    summary = summarise(result)
    first_map = result.pop("first_map")
    result.update(
        summary=summary, pairs=[f"{p.scene}/{p.name}" for p in pairs], title=title
    )
    (out / "credit.json").write_text(json.dumps(result, indent=1))
    table = credit_table(summary)
    (out / "credit.md").write_text(table + "\n")
    plot_credit(summary, out / "credit.png", title)
    if first_map is not None:
        plot_map(pairs[0].image0, first_map, out / "credit_map.png", result["pairs"][0])
    print(table)
    return out / "credit.json"
