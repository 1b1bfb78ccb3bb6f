"""``rfp headroom``: how far cleaner matches would move the pose, under the test
procedure, before a fine-tuning run is paid for.

Each network of ``--features`` matches every pair of ``--data`` once, as ``rfp
eval`` does; then each variant removes a share of the pair's matches and runs the
estimator on the rest: ``--drop-false f`` removes the fraction ``f`` of its false
matches (squared Sampson error to the ground-truth essential matrix of 1e-6 or
more, the GT-inlier test of the statistics), ``--drop-true g`` the fraction ``g``
of its true ones. The removed matches are the first of a random order of the
pair's matches, one order per seed and the same for every variant. So under a
seed the variants are nested: a larger fraction removes what a smaller one did
and more. An oracle that knows the ground truth,
not something a network could do exactly, it answers "how much cleaner must the
matches get for the pose to gain this much?" and, with ``--drop-true``, what a
loss of true matches costs.

Every variant runs under the estimator seeds ``--seed`` to ``--seed + --repeats
- 1``, each pair with ``rfp eval``'s generator of that seed (the untouched
matches give ``rfp eval --seed s``'s records exactly), and is compared with the
untouched matches by :func:`learner.eval.compare.compare`: AUC differences with
paired bootstrap intervals over pairs and over images, per scene and pooled.
Pairs are evaluated in this process, or with ``--workers N`` on Ray actors (the
same records; :meth:`rollout.evaluator.PairEvaluator.evaluate_variants`). Writes
``--output`` (JSON, the comparisons) and the markdown table beside it.

Measured on issue 15's held-out scenes with pretrained XFeat (docs/measurements-
xfeat.md, session 30): +2 AUC@10 points take about 7 % fewer false matches at
the same true ones, while no fine-tuned network lowered the test procedure's
false matches by more than 3 % (and each lost true ones with them).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common import flags
from common.eval_spec import EvalConfig, check_config
from learner.eval.compare import compare
from learner.eval.pose import add_arguments as add_eval_arguments
from learner.eval.pose import checked_items
from rollout.evaluator import PairEvaluator
from rollout.pool import evaluate_pairs

#: The untouched matches, the reference of every comparison.
NONE = "none"


@dataclass(frozen=True)
class HeadroomConfig(EvalConfig):
    drop_false: tuple[float, ...] = (0.1, 0.2, 0.35)
    """Fractions of each pair's false matches removed, one variant each (0 to 1)."""
    drop_true: tuple[float, ...] = (0.05,)
    """Fractions of each pair's true matches removed, one variant each (0 to 1)."""
    repeats: int = 2
    """Estimator seeds per variant: --seed, --seed + 1, ... (pooled per pair)."""
    resamples: int = 4000
    """Bootstrap resamples of each comparison."""
    output: str = "headroom.json"
    """Output JSON; the markdown table goes beside it."""


def check_headroom(cfg: HeadroomConfig) -> None:
    """:func:`common.eval_spec.check_config` and the fields of this stage."""
    check_config(cfg)
    for name in ("drop_false", "drop_true"):
        for f in getattr(cfg, name):
            if not 0.0 <= f <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} {f}: from 0 to 1")
    if not cfg.drop_false and not cfg.drop_true:
        raise ValueError("--drop-false, --drop-true: give at least one fraction")
    if cfg.repeats < 1:
        raise ValueError(f"--repeats {cfg.repeats}: at least 1")
    if cfg.wandb != "disabled":
        raise ValueError("--wandb: rfp headroom writes files only (disabled)")


def variant_name(kind: str, fraction: float) -> str:
    """``false-0.2``: the variant that removes 20 % of the false matches."""
    return f"{kind}-{fraction:g}"


def variants(cfg: HeadroomConfig) -> dict[str, tuple[bool, float]]:
    """Name -> (removes true matches, fraction), the reference first."""
    out = {NONE: (False, 0.0)}
    out.update({variant_name("false", f): (False, f) for f in cfg.drop_false})
    out.update({variant_name("true", g): (True, g) for g in cfg.drop_true})
    return out


def headroom_runs(cfg: HeadroomConfig) -> tuple[dict, list[dict]]:
    """Records ``{method: {variant: [{scene: [record]} per seed]}}`` and the
    skipped bad entries (``--skip-bad``), in this process or on ``--workers``
    Ray actors (the same records)."""
    evaluator = PairEvaluator(cfg)
    items, bad, scenes = checked_items(cfg, evaluator)
    seeds = list(range(cfg.seed, cfg.seed + cfg.repeats))
    todo = variants(cfg)
    runs = {
        m.label: {v: [{s: [] for s in scenes} for _ in seeds] for v in todo}
        for m in evaluator.methods
    }
    bar = tqdm(total=len(items), unit="pair", disable=not cfg.progress)
    per_pair = evaluate_pairs(
        cfg, evaluator, items, bar.update, "evaluate_variants", (todo, seeds)
    )
    bar.close()
    for (d, _, _), recs in zip(items, per_pair, strict=True):
        for label, by_variant in recs.items():
            for name, by_seed in by_variant.items():
                for j, rec in enumerate(by_seed):
                    runs[label][name][j][scenes[d]].append(rec)
    return runs, bad


def _row(label: str, scene: str, name: str, stats: dict, true: float) -> str:
    return (
        f"| {label} | {scene} | {name} | {stats['matches']:.0f} | {true:.0f} | "
        f"{stats['gt_inlier_ratio']:.3f} |"
    )


def markdown(result: dict, cfg: HeadroomConfig) -> str:
    seeds = f"seeds {cfg.seed}-{cfg.seed + cfg.repeats - 1} pooled per pair"
    lines = [
        "AUC@10 (exact) when a share of each pair's false or true matches is "
        f"removed (an oracle; {seeds}), against the untouched matches (none); "
        "95 % paired bootstrap intervals over pairs and over images. Matches "
        "and true matches: means a pair",
        "",
        "| network | scene | variant | matches | true | GT inlier ratio | AUC@10 "
        "| difference | pairs | images | AUC@10 (Yi) difference |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, by_variant in result.items():
        first = next(iter(by_variant.values()))
        for scene, r in first.items():
            d = r["auc"]["auc@10"]
            row = _row(label, scene, NONE, r["stats_a"], r["true_a"])
            lines.append(f"{row} {d['a']:.3f} | | | | |")
        for name, scenes in by_variant.items():
            for scene, r in scenes.items():
                d, y = r["auc"]["auc@10"], r["auc"]["auc_yi@10"]
                images = "-"
                if "images_lo" in d:
                    images = f"[{d['images_lo']:+.3f}, {d['images_hi']:+.3f}]"
                row = _row(label, scene, name, r["stats_b"], r["true_b"])
                lines.append(
                    f"{row} {d['b']:.3f} | {d['diff']:+.3f} | "
                    f"[{d['lo']:+.3f}, {d['hi']:+.3f}] | {images} | "
                    f"{y['diff']:+.3f} |"
                )
    return "\n".join(lines) + "\n"


def true_matches(records: list[dict], scene: str) -> float:
    """Mean true (GT-inlier) matches a pair of ``scene`` (``all``: every scene)
    over every seed's records ``[{scene: [record]}]``."""
    counts = [
        r["gt_inliers"]
        for run in records
        for name, recs in run.items()
        if scene in (name, "all")
        for r in recs
    ]
    return float(np.mean(counts))


def headroom(runs: dict, resamples: int, seed: int) -> dict:
    """``{method: {variant: {scene: comparison}}}``: each variant against the
    untouched matches (:func:`learner.eval.compare.compare`), with the mean
    true matches a pair of both (``true_a``, ``true_b``)."""
    out: dict = {}
    for label, by_variant in runs.items():
        out[label] = {}
        for name, records in by_variant.items():
            if name == NONE:
                continue
            result = compare(by_variant[NONE], records, resamples, seed)
            for scene, r in result.items():
                r["true_a"] = true_matches(by_variant[NONE], scene)
                r["true_b"] = true_matches(records, scene)
            out[label][name] = result
    return out


def main(cfg: HeadroomConfig) -> Path:
    """Run ``rfp headroom``; returns the JSON path (the table beside it)."""
    check_headroom(cfg)
    runs, bad = headroom_runs(cfg)
    result = headroom(runs, cfg.resamples, cfg.seed)
    out = Path(cfg.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"headroom": result, "skipped": bad}, indent=1))
    table = markdown(result, cfg)
    out.with_suffix(".md").write_text(table)
    print(table)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``rfp eval``'s flags and this stage's own (:class:`HeadroomConfig`)."""
    add_eval_arguments(parser, HeadroomConfig)


def config_from_args(args: argparse.Namespace) -> HeadroomConfig:
    """The :class:`HeadroomConfig` of parsed ``rfp headroom`` arguments."""
    cfg = flags.from_namespace(HeadroomConfig, args)
    check_headroom(cfg)
    return cfg
