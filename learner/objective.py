"""Did a run lower its objective on pairs it never saw? The ground-truth match
objective of fine-tuned networks against the configured one, under training's
key-point distribution, on the same pairs and draws (``rfp diagnose --what
objective``; issue 15, session 22's check of K1, made repeatable).

Per pair and network: ``estimates`` key-point samples of each image drawn as
training draws them (:class:`learner.policy.KeypointPolicy`, the configured
support, spread and count), their mutual nearest neighbours scored by the ground
truth with the reward's own function (:func:`learner.match_reward.match_losses`):

- ``mnn``: mutual-nearest-neighbour matches a sample;
- ``true``: those that are ground-truth inliers at ``sampling.match_threshold``;
- ``true_paper``: the same at the paper's 0.001 (Table 1's statistic);
- ``loss``: the sample's summed match loss (-1 a true match,
  ``false_match_penalty`` any other): what ``reward=matches`` lowers.

Why these draws and not the test procedure's: the test's top-k is a step
function of the weights and its pose AUC is RANSAC's noise plus the network's; a
run's gradient follows this expectation, so this is where a small update shows
first, and where the first order of a run's step can be checked against what it
bought. Every network's generator is seeded per pair the same way (``train.seed``
plus the pair's index: common random numbers), so the networks' differences are
not the draws' noise.

``scales``: each network's displacement from the reference times ``s``,
``reference + s (w - reference)`` per tensor, a line search along what the run
moved: to first order the loss changes by ``s`` times the ``s = 1`` change;
where it stops growing the first order has run out (``s = 1`` is the network
itself and is not repeated).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from common import sampling
from common.bootstrap import MEAN, paired_bootstrap
from common.config import Config, SamplingConfig
from common.metrics import pair_gt_inlier_mask
from common.models.base import FeatureNet
from common.models.registry import build_backbone
from common.types import Pair
from learner.match_reward import match_losses
from learner.measuring import scene_indices, weights_networks
from learner.policy import KeypointPolicy

MEASURES = ("mnn", "true", "true_paper", "loss")


@torch.no_grad()
def pair_scores(
    policy: KeypointPolicy, pair: Pair, estimates: int, sc: SamplingConfig
) -> np.ndarray:
    """``MEASURES`` of ``estimates`` key-point samples of one pair ``(S, 4)``."""
    _, kpts0, desc0, _, _ = policy.draw(pair.image0, estimates)
    _, kpts1, desc1, _, _ = policy.draw(pair.image1, estimates)
    rows = []
    for x in range(estimates):
        mnn = sampling.mutual_nearest_neighbours(desc0[x], desc1[x], ratio=False)
        m0 = kpts0[x][mnn.idx0].cpu().numpy()  # (K, 2)
        m1 = kpts1[x][mnn.idx1].cpu().numpy()
        losses = match_losses(
            pair, m0, m1, sc.false_match_penalty, sc.match_threshold
        )  # (K,)
        paper = pair_gt_inlier_mask(pair, m0, m1)  # the paper's 0.001
        rows.append([len(mnn), (losses < 0).sum(), paper.sum(), losses.sum()])
    return np.asarray(rows, np.float64).reshape(estimates, len(MEASURES))


def scaled(reference: FeatureNet, model: FeatureNet, s: float) -> dict:
    """The state ``reference + s (model - reference)`` of every float tensor
    (integer buffers, e.g. batch-norm counters, are the model's)."""
    ref = reference.state_dict()
    out = {}
    for k, v in model.state_dict().items():
        out[k] = ref[k] + s * (v - ref[k]) if v.is_floating_point() else v
    return out


def measure(
    reference: FeatureNet,
    models: dict[str, FeatureNet],
    pairs: list[Pair],
    sc: SamplingConfig,
    estimates: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Per network (``reference`` first), its scores on every pair ``(P, S, 4)``."""
    nets = {"reference": reference, **models}
    out: dict[str, list] = {name: [] for name in nets}
    for net in nets.values():
        net.eval()
    device = next(reference.parameters()).device
    for i, pair in enumerate(pairs):
        for name, net in nets.items():
            generator = torch.Generator(device).manual_seed(seed + i)
            policy = KeypointPolicy(net, sc, generator)
            out[name].append(pair_scores(policy, pair, estimates, sc))
        if progress is not None:
            progress(i)
    return {name: np.stack(rows) for name, rows in out.items()}


def scene_groups(scenes: list[str]) -> dict[str, np.ndarray]:
    """The pairs' indices: ``all`` of them, then each scene's, in order."""
    return {"all": np.arange(len(scenes)), **scene_indices(scenes)}


def summarise(scores: dict[str, np.ndarray], scenes: list[str]) -> dict:
    """Per network and measure, all pairs and per scene: the reference's and the
    network's means over pairs and draws and their difference with a paired
    bootstrap interval over pairs (each pair's draws averaged first)."""
    ref = scores["reference"].mean(1)  # (P, 4)
    groups = scene_groups(scenes)
    result: dict = {}
    for name, arr in scores.items():
        if name == "reference":
            continue
        means = arr.mean(1)  # (P, 4)
        result[name] = {
            group: {
                m: paired_bootstrap(ref[idx, j], means[idx, j], MEAN)
                for j, m in enumerate(MEASURES)
            }
            for group, idx in groups.items()
        }
    return result


def table(summary: dict, pairs: dict[str, int]) -> str:
    """Markdown: one row per network and group, each measure's difference from
    the reference with its interval (the reference's mean in brackets)."""
    head = "| network | pairs | " + " | ".join(MEASURES) + " |"
    lines = [head, "|---" * (len(MEASURES) + 2) + "|"]
    for name, groups in summary.items():
        for group, cells in groups.items():
            row = [
                f"{c['diff']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}] ({c['a']:.1f})"
                for c in (cells[m] for m in MEASURES)
            ]
            lines.append(
                f"| {name} {group} | {pairs[group]} | " + " | ".join(row) + " |"
            )
    return "\n".join(lines)


def networks(
    config: Config, weights: tuple[str, ...], scales: tuple[float, ...]
) -> tuple[FeatureNet, dict[str, FeatureNet]]:
    """The configured network and each ``[NAME=]PATH`` network, with its
    displacement scaled by each of ``scales`` (named ``NAMExS``)."""
    reference, _ = build_backbone(config.model)
    models = {}
    for name, model in weights_networks(config, weights).items():
        if name == "reference":  # the configured network's key in the scores
            raise ValueError(f"--weights: the name {name!r} is taken")
        models[name] = model
        for s in scales:
            if s == 1.0:
                continue
            moved, _ = build_backbone(config.model)
            moved.load_state_dict(scaled(reference, model, s))
            models[f"{name}x{s:g}"] = moved
    return reference, models


def run(
    config: Config,
    pairs: list[Pair],
    weights: tuple[str, ...],
    scales: tuple[float, ...],
    estimates: int,
    out: Path,
) -> Path:
    """Measure, write ``objective.json`` and ``objective.md`` into ``out``."""
    if not weights:
        raise ValueError("--what objective needs --weights PATH (once per network)")
    reference, models = networks(config, weights, scales)

    def progress(i: int) -> None:
        print(f"objective: pair {i + 1}/{len(pairs)}", file=sys.stderr)

    seed = config.train.seed
    scores = measure(
        reference, models, pairs, config.sampling, estimates, seed, progress
    )
    scenes = [p.scene for p in pairs]
    summary = summarise(scores, scenes)
    counts = {group: len(idx) for group, idx in scene_groups(scenes).items()}
    text = table(summary, counts)
    result = {
        "summary": summary,
        "pairs": [f"{p.scene}/{p.name}" for p in pairs],
        "estimates": estimates,
        "scores": {k: v.tolist() for k, v in scores.items()},
        "measures": list(MEASURES),
    }
    (out / "objective.json").write_text(json.dumps(result, indent=1))
    (out / "objective.md").write_text(text + "\n")
    print(text)
    return out / "objective.json"
