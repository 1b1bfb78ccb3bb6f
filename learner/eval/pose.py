"""``rfp eval``: relative-pose evaluation of feature configurations, the paper's way.

Every pair of every ``--data`` folder is evaluated with every ``--features`` method
(one load per pair, methods side by side): the deterministic test procedure, the
robust estimator, the pose error with the sign-invariant translation angle, failures
at 180 degrees. Writes ``results.json``, a markdown table beside it (``.md``, also
printed) and the cumulative error curves (``.png``).

results.json::

    {"config": {...},
     "methods": {LABEL: {"features", "weights", "estimator",
                         "scenes": {SCENE: {"kind", "pairs", "failures",
                                            "auc_yi": {"5", "10", "20"},
                                            "auc": {"5", "10", "20"},
                                            "stats": {"keypoints", "matches",
                                                      "inlier_ratio",
                                                      "gt_inlier_ratio"}}},
                         "mean": {"outdoor": ..., "indoor": ..., "all": ...},
                         "pairs": {SCENE: [per-pair records]}}},
     "skipped": [{"data", "pair", "name", "file", "line", "field", "reason"}],
     # with exactly one method, its "scenes", "mean" and "pairs" also at top level
     "scenes": ..., "mean": ..., "pairs": ...}

Means are over scenes (each scene weighs the same); a kind without scenes has
``"scenes": 0`` and null AUCs. Untagged ``--data`` folders count in "all" only.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from common import flags
from common.eval_spec import FORMATS, EvalConfig, check_config
from common.evaluation import DETECTIONS
from common.viz import plot_cumulative_errors, save_png
from learner.dashboard import MODES, log_eval_results, resolve_mode
from learner.dashboard_media import eval_match_pictures
from learner.eval.report import (
    bad_input_report,
    error_panels,
    feature_flags,
    markdown_table,
    skipped_table,
    summarize,
    write_report,
)
from rollout.evaluator import PairEvaluator
from rollout.pool import evaluate_pairs


def run(cfg: EvalConfig) -> dict:
    """Evaluate and summarize; returns the results.json content."""
    check_config(cfg)
    evaluator = PairEvaluator(cfg)
    specs, methods, datasets = evaluator.specs, evaluator.methods, evaluator.datasets
    items, bad, scene_names = checked_items(cfg, evaluator)
    bar = tqdm(total=len(items), unit="pair", disable=not cfg.progress)
    per_pair = evaluate_pairs(cfg, evaluator, items, on_done=lambda: bar.update(1))
    bar.close()
    records = {m.label: {s: [] for s in scene_names} for m in methods}
    for (d, _, _), recs in zip(items, per_pair, strict=True):
        for label, rec in recs.items():
            records[label][scene_names[d]].append(rec)

    kinds = {
        scene: spec.kind
        for (spec, _, _), scene in zip(datasets, scene_names, strict=True)
    }
    out: dict = {"config": asdict(cfg), "methods": {}, "skipped": bad}
    for s, m in zip(specs, methods, strict=True):
        out["methods"][m.label] = summarize(records[m.label], kinds)
        out["methods"][m.label].update(
            features=s.features, weights=s.weights, estimator=cfg.estimator
        )
    if len(methods) == 1:
        only = out["methods"][methods[0].label]
        out.update(scenes=only["scenes"], mean=only["mean"], pairs=only["pairs"])
    return out


def checked_items(
    cfg: EvalConfig, evaluator: PairEvaluator
) -> tuple[list[tuple[int, int, int]], list[dict], list[str]]:
    """The pairs to evaluate (:meth:`PairEvaluator.items`), the bad entries and
    each folder's scene name (made unique). The whole data is checked first, so
    every bad entry is reported at once: :class:`BadDataError` unless
    ``skip_bad``, which leaves them out and says so."""
    datasets = evaluator.datasets
    scene_names = _unique([ds.scene for _, ds, _ in datasets])
    bad = evaluator.bad_entries()
    if bad and not cfg.skip_bad:
        raise BadDataError(bad)
    if bad:
        print(
            f"skipping {len(bad)} bad entries (--skip-bad):\n" + bad_input_report(bad),
            file=sys.stderr,
        )
    spoilt = {(b["data"], b["pair"]) for b in bad}
    items = [
        it for it in evaluator.items() if (datasets[it[0]][0].path, it[1]) not in spoilt
    ]
    return items, bad, scene_names


class BadDataError(ValueError):
    """Bad entries in the data of ``rfp eval``, all of them (``entries``)."""

    def __init__(self, entries: list[dict]) -> None:
        self.entries = entries
        super().__init__(
            f"{len(entries)} bad entries in the data; nothing was evaluated "
            "(--skip-bad evaluates the rest):\n" + bad_input_report(entries)
        )


def _unique(names: list[str]) -> list[str]:
    out: list[str] = []
    for name in names:
        label, k = name, 1
        while label in out:
            k += 1
            label = f"{name}#{k}"
        out.append(label)
    return out


def main(cfg: EvalConfig) -> Path:
    """Run ``rfp eval``; returns the path of results.json (table and plot beside)."""
    wandb_mode = resolve_mode(cfg.wandb)  # before the evaluation: fail fast
    results = run(cfg)
    path = Path(cfg.output)
    write_report(
        path, results, markdown_table(results) + skipped_table(results["skipped"])
    )
    save_png(
        path.with_suffix(".png"),
        plot_cumulative_errors({}, panels=error_panels(results)),
    )
    print(f"wrote {path}, {path.with_suffix('.md')}, {path.with_suffix('.png')}")
    if wandb_mode != "disabled":
        log_eval_results(results, path, wandb_mode, eval_match_pictures(cfg))
    return path


_HELP_EPILOG = """\
methods: repeat --features (alias --method) to compare several side by side, e.g.
  --features disk:../shared/weights/disk_depth.pth --features disk:runs/x/final.pth
  --features rootsift
Labels are NAME or NAME:<weights file stem>. --weights PATH is the short form for a
single method (--features disk --weights PATH).

data: repeat --data, each tagged outdoor: or indoor: for the per-kind means, e.g.
  --data outdoor:../shared/data/reichstag/test
  --data indoor:../shared/data/tum_fr3_office
and optionally given a layout (else detected from the files):
  --data indoor:colmap:../shared/data/train/room --data nerf:../shared/data/train/fox
"""


def add_arguments(parser: argparse.ArgumentParser, cls: type = EvalConfig) -> None:
    """The ``rfp eval`` flags: one per field of :class:`EvalConfig` (or of a
    stage's config that extends it, ``cls``)."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _HELP_EPILOG
    flags.add_arguments(
        parser,
        cls,
        repeat=("data", "features"),
        custom={
            "data": {"metavar": "[KIND:][FORMAT:]PATH"},
            "format": {"choices": FORMATS},
            "detection": {"choices": DETECTIONS},
            "wandb": {"choices": MODES},
            **feature_flags(),
        },
    )


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of parsed ``rfp eval`` arguments (validated)."""
    cfg = flags.from_namespace(EvalConfig, args)
    check_config(cfg)
    return cfg
