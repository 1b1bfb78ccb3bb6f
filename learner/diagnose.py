"""``rfp diagnose``: measurements that say why training does or does not learn
(issue 15): the gradient's signal-to-noise ratio per parameter group on real pairs
(``--what snr``) and the match between training's key-point distribution and the
test procedure's selection (``--what keypoints``).

Both read the training configuration (``--config``, ``--set``), so they measure
the run that configuration trains: its data (``--split train`` or ``val``), image
size, backbone and weights, sampling and black box.

``snr``: ``--estimates K`` independent REINFORCE estimates (one step of one pair
each, new key-point and match draws and RANSAC seeds) on each of ``--pairs P``
pairs spread over the split; per group :func:`learner.snr.snr_from_samples`,
and per scene where the noise comes from (each pair's ``tr Sigma_p`` and its runs'
losses: a scene of pairs that RANSAC cannot solve gives losses that vary by tens
of degrees run to run, and a noise that drowns the other scenes').
Writes ``snr.json``, ``snr.md`` and ``snr.png`` into ``--output``.

``transfer``: the same estimates on ``--pairs`` pairs of each split, training
and validation: does the training pairs' mean gradient point where the held-out
pairs' does (:mod:`learner.transfer`; the transfer ratio, per group and per
scene of either split)? Writes ``transfer.json``, ``transfer.md`` and the pairs'
mean gradients, ``transfer_means.npz``. ``--pool DIR ...`` pools replicates of
the same pairs (each its own ``train.seed``) from their folders instead.

``reward``: where the noise of the reward itself comes from: on ``--pairs``
pairs, ``--estimates`` one-step samples each, every black-box task run
``--repeats`` times; the variance of one run's loss split into the key-point
draw, the match draw and RANSAC (:mod:`learner.reward_noise`). Writes
``reward.json`` and ``reward.md``.

``keypoints``: :func:`learner.keypoint_match.keypoint_match` on both images of
``--pairs`` pairs, for the configured distribution and for the cell softmax
alone (XFeat with ``reliability=False``, the distribution an adapter without the
reliability trained on). Writes ``keypoints.json`` and ``keypoints.md``.

``credit``: where the reward pulls key-point probability on ``--pairs`` pairs
(``--estimates`` one-step estimates each), by groups of candidates (score rank,
texture, ground-truth match), beside a shuffled-loss control
(:mod:`learner.credit`). Writes ``credit.json``, ``credit.md``, ``credit.png``
and ``credit_map.png``.

``shift``: where each ``--weights`` network (fine-tuned, a control, a random
change) moved key points against the configured one, on both images of
``--pairs`` pairs (:mod:`learner.shift`). Writes ``shift.json`` and ``shift.md``.

``objective``: the ground-truth match objective of each ``--weights`` network
against the configured one under training's key-point distribution,
``--estimates`` draws a pair on ``--pairs`` pairs of ``--split``, the same draws
for every network; ``--scale s`` adds each network's displacement times ``s``
(:mod:`learner.objective`). Writes ``objective.json`` and ``objective.md``.

``displacement``: how far each ``--weights`` network moved from the configured
one, per parameter tensor, and the cosine between every two networks' moves: do
two seeds of a run agree, and differ from a control (:mod:`learner.displacement`;
reads no data)? Writes ``displacement.json`` and ``displacement.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common import flags
from common.config import Config, load_config, preset_path, with_overrides
from common.data import build_dataset
from common.data.errors import BadInputError
from common.data.multi import spread_indices
from common.models.registry import build_backbone
from learner import credit, objective, reward_noise, transfer
from learner.displacement import displacement_table, displacements
from learner.keypoint_match import keypoint_match
from learner.measuring import measuring, weights_networks
from learner.shift import measure_shift, shift_table
from learner.snr import collect_grads, snr_from_samples

WHATS = (
    "snr",
    "transfer",
    "reward",
    "keypoints",
    "credit",
    "shift",
    "objective",
    "displacement",
)


@dataclass(frozen=True)
class DiagnoseConfig:
    what: str = "snr"
    """Which measurement: snr, transfer, reward, keypoints, credit, shift,
    objective or displacement."""
    config: str | None = None
    """Training YAML or preset whose run is measured."""
    overrides: tuple[str, ...] = ()
    """KEY=VALUE overrides of that training configuration, as rfp train --set."""
    split: str = "train"
    """Pairs from the training (train) or validation (val) data (transfer: both)."""
    pairs: int = 8
    """Pairs, spread evenly over the split (transfer: over each split)."""
    estimates: int = 8
    """snr, transfer, credit: independent one-pair REINFORCE estimates per pair;
    reward: one-step samples per pair; objective: key-point samples per pair."""
    repeats: int = 4
    """reward: black-box runs of each sampled match set (RANSAC's seeds)."""
    pool: tuple[str, ...] = ()
    """transfer: output folders of earlier measurements of the same pairs, each
    with its own train.seed, pooled instead of measuring (pair means weighted by
    their estimates)."""
    against: str | None = None
    """reward: another setting's reward.json on the same pairs (the same --split,
    --pairs and data; with the same sampling and train.seed, the same draws):
    each component's ratio to it, paired by pair."""
    groups: tuple[str, ...] = ()
    """snr, transfer: modules or parameters below a group, by dotted path
    (``heatmap_head.2.weight``), reported as groups of their own as well."""
    weights: tuple[str, ...] = ()
    """shift, objective, displacement: weights files of the configured backbone to
    set against the configured network, each NAME=PATH or PATH (named by its file
    name)."""
    scales: tuple[float, ...] = ()
    """objective: also each network's displacement from the configured one times
    each of these factors (a line search along what a run moved)."""
    output: str = "diagnose"
    """Output folder."""


def spread_pairs(dataset, count: int) -> list:
    """``count`` readable pairs at evenly spaced indices (bad ones skipped)."""
    out = []
    for i in spread_indices(len(dataset), count):
        try:
            out.append(dataset[i])
        except BadInputError as e:
            print(f"skipped pair {i}: {e}", file=sys.stderr)
    return out


def measure_snr(
    config: Config, pairs: list, estimates: int, extra: tuple[str, ...] = ()
) -> dict:
    """Per group (and ``all``): :func:`snr_from_samples` of ``estimates`` one-pair
    REINFORCE estimates on each pair, plus the seconds per estimate."""
    t0 = time.perf_counter()
    with measuring(config) as (learner, blackbox):
        grads, losses = collect_grads(learner, blackbox, pairs, estimates, extra)
    seconds = (time.perf_counter() - t0) / max(1, len(pairs) * estimates)
    out = {name: snr_from_samples(s) for name, s in grads.items()}
    for name in out:
        out[name]["parameters"] = int(grads[name][0][0].size)
    per_pair = [
        {
            "noise": noise,
            "runs": len(ls),
            "loss_mean": float(np.mean(ls)),
            "loss_std": float(np.std(ls)),
        }
        for noise, ls in zip(out["all"]["within_per_pair"], losses, strict=True)
    ]
    return {"groups": out, "per_pair": per_pair, "seconds_per_estimate": seconds}


def scene_table(result: dict) -> str:
    """Per scene: its pairs, their runs' mean loss and loss spread (std over each
    pair's runs, averaged), the mean noise ``tr Sigma_p`` of all trained parameters
    and the scene's share of the summed noise."""
    scenes: dict[str, list[dict]] = {}
    for name, row in zip(result["pairs"], result["per_pair"], strict=True):
        scenes.setdefault(name.rsplit("/", 1)[0], []).append(row)
    total = sum(r["noise"] for r in result["per_pair"])
    lines = [
        "| scene | pairs | mean loss | loss std over runs | noise tr Sigma_p "
        "| share of the noise |",
        "|---|---|---|---|---|---|",
    ]
    for scene, rows in scenes.items():
        noise = [r["noise"] for r in rows]
        share = sum(noise) / total if total > 0 else float("nan")
        lines.append(
            f"| {scene} | {len(rows)} | {np.mean([r['loss_mean'] for r in rows]):.2f} "
            f"| {np.mean([r['loss_std'] for r in rows]):.2f} | {np.mean(noise):.3g} "
            f"| {share:.2f} |"
        )
    return "\n".join(lines)


def snr_table(result: dict) -> str:
    lines = [
        "| group | parameters | snr (one pair, one step) | snr within a pair | "
        "pairs for snr 1 | coords with z>3 |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in result["groups"].items():
        need = 1.0 / r["snr"] if r["snr"] > 0 else float("inf")
        lines.append(
            f"| {name} | {r['parameters']} | {r['snr']:.4f} | {r['snr_within']:.4f} "
            f"| {need:.0f} | {r['z3']:.4f} |"
        )
    return "\n".join(lines)


def plot_snr(result: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["groups"])
    snr = [max(result["groups"][n]["snr"], 1e-5) for n in names]
    within = [max(result["groups"][n]["snr_within"], 1e-5) for n in names]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(x - 0.2, snr, 0.4, label="one pair, one step (all noise)")
    ax.bar(x + 0.2, within, 0.4, label="same pair (sampling noise only)")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel("||E g||^2 / tr Cov g")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def measure_keypoints(config: Config, pairs: list) -> dict:
    """Means over images of :func:`keypoint_match` for the configured model and,
    for XFeat, the cell softmax alone (both against the configured model's test
    selection)."""
    model, _ = build_backbone(config.model)
    variants = {"configured": model}
    if hasattr(model, "reliability"):
        import copy

        alone = copy.deepcopy(model)
        alone.reliability = False
        variants["cell softmax alone"] = alone
    out = {}
    for name, m in variants.items():
        rows = [
            keypoint_match(m, im, test_model=model)
            for pr in pairs
            for im in (pr.image0, pr.image1)
        ]
        out[name] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        out[name]["images"] = len(rows)
    return out


def keypoints_table(result: dict) -> str:
    keys = [k for k in next(iter(result.values())) if k != "images"]
    lines = ["| distribution | " + " | ".join(keys) + " |"]
    lines.append("|---" * (len(keys) + 1) + "|")
    for name, r in result.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.4g}" for k in keys) + " |")
    return "\n".join(lines)


def main(cfg: DiagnoseConfig) -> Path:
    """Run ``rfp diagnose``; returns the JSON path (tables beside it)."""
    if cfg.what not in WHATS:
        raise ValueError(f"what: {cfg.what!r}; choices: {', '.join(WHATS)}")
    path = preset_path(cfg.config) if cfg.config else None
    config = load_config(path, cfg.overrides)
    config = _in_process(config)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.train.seed)
    if cfg.pool and cfg.what != "transfer":
        raise ValueError("--pool: only with --what transfer")
    if cfg.what == "transfer" and cfg.pool:
        return transfer.pool(cfg.pool, out)
    if cfg.what == "transfer":
        pairs_a = spread_pairs(build_dataset(config.data, "train"), cfg.pairs)
        pairs_b = spread_pairs(build_dataset(config.data, "val"), cfg.pairs)
        meta = {"preset": cfg.config, "overrides": list(cfg.overrides)}
        return transfer.run(
            config, pairs_a, pairs_b, cfg.estimates, cfg.groups, out, meta
        )
    if cfg.what == "displacement":
        return _displacement(config, cfg.weights, out)
    pairs = spread_pairs(build_dataset(config.data, cfg.split), cfg.pairs)
    if cfg.what == "snr":
        result = measure_snr(config, pairs, cfg.estimates, cfg.groups)
        result["config"] = {"preset": cfg.config, "overrides": list(cfg.overrides)}
        result["pairs"] = [f"{p.scene}/{p.name}" for p in pairs]
        (out / "snr.json").write_text(json.dumps(result, indent=1))
        table = snr_table(result) + "\n\n" + scene_table(result)
        (out / "snr.md").write_text(table + "\n")
        plot_snr(result, out / "snr.png", " ".join(cfg.overrides)[:150])
        print(table)
        return out / "snr.json"
    if cfg.what == "shift":
        return _shift(config, pairs, cfg.weights, out)
    if cfg.what == "objective":
        return objective.run(config, pairs, cfg.weights, cfg.scales, cfg.estimates, out)
    if cfg.what == "reward":
        meta = {"preset": cfg.config, "overrides": list(cfg.overrides)}
        return reward_noise.run(
            config,
            {cfg.split: pairs},
            cfg.estimates,
            cfg.repeats,
            out,
            meta,
            cfg.against,
        )
    if cfg.what == "credit":
        return credit.run(config, pairs, cfg.estimates, out, " ".join(cfg.overrides))
    result = measure_keypoints(config, pairs)
    (out / "keypoints.json").write_text(json.dumps(result, indent=1))
    table = keypoints_table(result)
    (out / "keypoints.md").write_text(table + "\n")
    print(table)
    return out / "keypoints.json"


def _displacement(config: Config, weights: tuple[str, ...], out: Path) -> Path:
    if not weights:
        raise ValueError("--what displacement needs --weights PATH (once per network)")
    reference, _ = build_backbone(config.model)
    states = {n: m.state_dict() for n, m in weights_networks(config, weights).items()}
    result = displacements(reference.state_dict(), states)
    (out / "displacement.json").write_text(json.dumps(result, indent=1))
    table = displacement_table(result)
    (out / "displacement.md").write_text(table + "\n")
    print(table)
    return out / "displacement.json"


def _shift(config: Config, pairs: list, weights: tuple[str, ...], out: Path) -> Path:
    if not weights:
        raise ValueError("--what shift needs --weights PATH (once per network)")
    reference, _ = build_backbone(config.model)
    models = weights_networks(config, weights)
    images = [im for p in pairs for im in (p.image0, p.image1)]

    def progress(n: int) -> None:
        print(f"shift: image {n + 1}/{len(images)}", file=sys.stderr)

    result = measure_shift(reference, models, images, config.sampling, progress)
    (out / "shift.json").write_text(json.dumps(result, indent=1))
    table = shift_table(result)
    (out / "shift.md").write_text(table + "\n")
    print(table)
    return out / "shift.json"


def _in_process(config: Config) -> Config:
    # A measurement, not a run: the black box in this process, on the CPU, and
    # every sample's runs (the pose-reward measurements read them all).
    return with_overrides(
        config,
        train=dict(workers=0, device="cpu"),
        sampling=dict(monitor_samples=None),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp diagnose`` flags: one per config field."""
    flags.add_arguments(
        parser,
        DiagnoseConfig,
        repeat=("overrides", "weights", "groups", "pool", "scales"),
        custom={
            "what": {"choices": WHATS, "required": True},
            "overrides": {"names": ["--set"], "metavar": "KEY=VALUE"},
            "split": {"choices": ("train", "val")},
            "weights": {"metavar": "[NAME=]PATH"},
            "groups": {"names": ["--group"], "metavar": "DOTTED.PATH"},
            "pool": {"metavar": "DIR"},
            "scales": {"names": ["--scale"], "metavar": "S"},
        },
    )


def config_from_args(args: argparse.Namespace) -> DiagnoseConfig:
    return flags.from_namespace(DiagnoseConfig, args)
