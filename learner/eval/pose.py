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
     # with exactly one method, its "scenes", "mean" and "pairs" also at top level
     "scenes": ..., "mean": ..., "pairs": ...}

Means are over scenes (each scene weighs the same); a kind without scenes has
``"scenes": 0`` and null AUCs. Untagged ``--data`` folders count in "all" only.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from common.config import EstimatorConfig, field_docs, from_namespace
from common.estimators import estimator_names
from common.evaluation import (
    DETECTIONS,
    FEATURE_NAMES,
    FeatureMethod,
    build_method,
    eval_estimator_config,
    evaluate_pair,
    json_record,
    pair_rng,
)
from common.viz import plot_cumulative_errors, save_png
from learner.dashboard import MODES
from learner.eval_report import (
    KINDS,
    add_feature_arguments,
    error_panels,
    markdown_table,
    summarise,
    write_report,
)

FORMATS = ("yi", "pairs", "colmap", "nerf", "synthetic")


COMMAND = "eval"
HELP = "evaluate feature networks for relative pose with the paper's protocol"


@dataclass(frozen=True)
class EvalConfig:
    data: tuple[str, ...] = ()
    """Data folders, each ``[outdoor:|indoor:][FORMAT:]PATH`` with FORMAT yi, pairs,
    colmap or nerf (``synthetic`` as PATH with --format synthetic); untagged
    folders count in the "all" mean only."""
    format: str | None = None
    """Layout of every folder without a FORMAT: prefix: yi, pairs, colmap, nerf or
    synthetic; None detects it from the files (images.txt + calibration.txt: yi;
    pairs_with_gt.txt: pairs; transforms.json: nerf; a COLMAP model: colmap)."""
    vis_threshold: float = 0.05
    """Yi layout only: keep pairs whose covisibility exceeds this."""
    features: tuple[str, ...] = ()
    """Methods, each ``NAME[:WEIGHTS]`` with NAME xfeat, superpoint, disk or
    rootsift."""
    weights: str | None = None
    """Weights of the single --features method given without inline weights."""
    estimator: str = "opencv-ransac"
    """Robust estimator: opencv-ransac, opencv-magsac, poselib or ngransac."""
    ngransac_weights: str | None = None
    """NG-RANSAC network (.net); required with --estimator ngransac."""
    max_image_dim: int | None = None
    """Resize so the longer image side is at most this (K scaled); None: as is."""
    max_pairs: int | None = None
    """Evaluate at most this many pairs per folder (the first ones)."""
    output: str = "results.json"
    """results.json path; the table (.md) and the plot (.png) go beside it."""
    max_keypoints: int = 2000
    """Key points kept per image (strongest first; SIFT features for rootsift)."""
    detection: str = "paper"
    """Detection of the networks: ``paper`` (threshold 0.00015, NMS 4, border 4,
    top-k) or ``native`` (XFeat's own: threshold 0.05, 5x5 NMS, score = key-point
    probability x reliability, top-k; xfeat methods only)."""
    nms_radius: int = 4
    """Non-maximum suppression radius of the test procedure, pixels."""
    seed: int = 0
    """Seed of the estimators' randomness (per pair, independent of order)."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    workers: int = 0
    """Parallel Ray evaluators; only 0 (in-process) is implemented so far."""
    synthetic_pairs: int = 16
    """Pairs of a synthetic data entry."""
    progress: bool = True
    """Show a progress bar over pairs."""
    wandb: str = "disabled"
    """Also log to wandb (online, offline, auto or disabled): the results table, the
    cumulative error curves and match pictures."""


@dataclass(frozen=True)
class DataSpec:
    kind: str  # outdoor, indoor or "" (untagged)
    path: str
    format: str | None = None  # a FORMAT: prefix, else None


@dataclass(frozen=True)
class MethodSpec:
    features: str
    weights: str | None
    label: str


def parse_data(text: str) -> DataSpec:
    """``[outdoor:|indoor:][FORMAT:]PATH``, e.g. ``indoor:colmap:scenes/room``."""
    kind, fmt, rest = "", None, text
    head, sep, tail = rest.partition(":")
    if sep and head in KINDS:
        kind, rest = head, tail
        head, sep, tail = rest.partition(":")
    if sep and head in FORMATS and head != "synthetic":
        fmt, rest = head, tail
    if not rest:
        raise ValueError(f"--data {text!r}: empty path")
    return DataSpec(kind, rest, fmt)


def parse_methods(specs: tuple[str, ...], weights: str | None) -> list[MethodSpec]:
    """``NAME[:WEIGHTS]`` specs to methods with unique labels (NAME, or
    ``NAME:<weights file stem>``; a repeated label gets ``#2``, ``#3``)."""
    if not specs:
        raise ValueError(f"--features: give at least one of {', '.join(FEATURE_NAMES)}")
    out: list[MethodSpec] = []
    for text in specs:
        name, sep, path = text.partition(":")
        if name not in FEATURE_NAMES:
            raise ValueError(
                f"--features {text!r}: unknown features {name!r}; choices: "
                f"{', '.join(FEATURE_NAMES)} (syntax NAME[:WEIGHTS])"
            )
        out.append(MethodSpec(name, path if sep else None, ""))
    if weights is not None:
        if len(out) != 1 or out[0].weights is not None:
            raise ValueError(
                "--weights applies to a single --features without inline weights; "
                "with several methods write --features NAME:WEIGHTS"
            )
        out[0] = MethodSpec(out[0].features, weights, "")
    for m in out:
        if m.features == "rootsift" and m.weights is not None:
            raise ValueError(f"--features rootsift takes no weights (got {m.weights})")
    labels: list[str] = []
    for m in out:
        base = (
            m.features if m.weights is None else f"{m.features}:{Path(m.weights).stem}"
        )
        label, k = base, 1
        while label in labels:
            k += 1
            label = f"{base}#{k}"
        labels.append(label)
    return [
        MethodSpec(m.features, m.weights, lab)
        for m, lab in zip(out, labels, strict=True)
    ]


def detect_format(path: Path) -> str:
    """The layout of a data folder from its files (``common.data.detect_layout``:
    images.txt + calibration.txt -> yi, pairs_with_gt.txt -> pairs; otherwise a
    BadInputError naming the folder)."""
    from common.data import detect_layout

    return detect_layout(path)


def open_dataset(spec: DataSpec, cfg: EvalConfig):
    """The dataset of one ``--data`` entry (indexable, with ``scene``)."""
    from common.data import SyntheticDataset, open_folder

    fmt = spec.format or cfg.format
    if fmt is None and spec.path == "synthetic":
        fmt = "synthetic"
    if fmt == "synthetic":
        ds = SyntheticDataset(
            cfg.synthetic_pairs, first_seed=cfg.seed, max_image_dim=cfg.max_image_dim
        )
        ds.scene = "synthetic"
        return ds
    if not Path(spec.path).is_dir():
        raise FileNotFoundError(f"--data {spec.path}: folder not found")
    if fmt is not None and fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: choices {', '.join(FORMATS)}")
    return open_folder(spec.path, fmt, cfg.vis_threshold, cfg.max_image_dim)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def check_config(cfg: EvalConfig) -> None:
    if not cfg.data:
        raise ValueError("--data: give at least one data folder")
    if cfg.format is not None and cfg.format not in FORMATS:
        raise ValueError(f"--format {cfg.format!r}: choices {', '.join(FORMATS)}")
    if cfg.estimator not in estimator_names():
        raise ValueError(
            f"--estimator {cfg.estimator!r}: choices {', '.join(estimator_names())}"
        )
    if cfg.estimator == "ngransac" and cfg.ngransac_weights is None:
        raise ValueError("--estimator ngransac needs --ngransac-weights PATH")
    if cfg.workers < 0:
        raise ValueError("--workers: 0 (in-process) or the number of Ray actors")
    methods = parse_methods(cfg.features, cfg.weights)
    if cfg.detection not in DETECTIONS:
        raise ValueError(
            f"--detection {cfg.detection!r}: choices {', '.join(DETECTIONS)}"
        )
    if cfg.detection == "native":
        others = [m.features for m in methods if m.features in ("superpoint", "disk")]
        if others:
            raise ValueError(
                f"--detection native is XFeat's own detection; --features "
                f"{others[0]} has only the paper's (use --detection paper)"
            )
    for text in cfg.data:
        parse_data(text)


class PairEvaluator:
    """Everything one process needs to evaluate pairs: the methods, the estimator,
    NG-RANSAC's network and the opened datasets. Built in the driver for
    ``--workers 0`` and once per Ray actor otherwise; both give the same records,
    since each pair's estimator seed depends on its running index only."""

    def __init__(self, cfg: EvalConfig, quiet: bool = False) -> None:
        device = resolve_device(cfg.device)
        self.specs = parse_methods(cfg.features, cfg.weights)
        self.methods: list[FeatureMethod] = []
        for s in self.specs:
            m = build_method(
                s.features,
                s.weights,
                s.label,
                device,
                cfg.max_keypoints,
                cfg.nms_radius,
                cfg.detection if s.features == "xfeat" else "paper",
            )
            if m.source and not quiet:
                print(f"{s.label}: {m.source}", file=sys.stderr)
            self.methods.append(m)
        self.est_cfg = eval_estimator_config(
            EstimatorConfig(name=cfg.estimator, ngransac_weights=cfg.ngransac_weights)
        )
        self.guidance = None
        if cfg.estimator == "ngransac":
            from common.models.ngransac import load_ngransac

            self.guidance = load_ngransac(cfg.ngransac_weights).to(device).eval()
        self.datasets = []
        for text in cfg.data:
            spec = parse_data(text)
            ds = open_dataset(spec, cfg)
            n = len(ds) if cfg.max_pairs is None else min(len(ds), cfg.max_pairs)
            self.datasets.append((spec, ds, n))
        self.seed = cfg.seed

    def items(self) -> list[tuple[int, int, int]]:
        """``(dataset, pair, running index)`` of every pair to evaluate."""
        out, index = [], 0
        for d, (_, _, n) in enumerate(self.datasets):
            for i in range(n):
                out.append((d, i, index))
                index += 1
        return out

    def evaluate(self, d: int, i: int, index: int) -> dict[str, dict]:
        """Records of one pair, per method label."""
        pair = self.datasets[d][1][i]
        with torch.no_grad():
            return {
                m.label: json_record(
                    evaluate_pair(
                        pair, m, self.est_cfg, pair_rng(self.seed, index), self.guidance
                    )
                )
                for m in self.methods
            }


def _records_in_process(evaluator: PairEvaluator, items, bar) -> list[dict]:
    out = []
    for d, i, index in items:
        out.append(evaluator.evaluate(d, i, index))
        bar.update(1)
    return out


def _records_on_ray(cfg: EvalConfig, items, bar) -> list[dict]:
    from rollout.actor import evaluate_on_actors  # Ray only at the edge

    return evaluate_on_actors(cfg, items, cfg.workers, on_done=lambda: bar.update(1))


def run(cfg: EvalConfig) -> dict:
    """Evaluate and summarise; returns the results.json content."""
    from tqdm import tqdm

    check_config(cfg)
    evaluator = PairEvaluator(cfg)
    specs, methods, datasets = evaluator.specs, evaluator.methods, evaluator.datasets
    scene_names = _unique([ds.scene for _, ds, _ in datasets])
    items = evaluator.items()
    bar = tqdm(total=len(items), unit="pair", disable=not cfg.progress)
    if cfg.workers > 0:
        per_pair = _records_on_ray(cfg, items, bar)
    else:
        per_pair = _records_in_process(evaluator, items, bar)
    bar.close()
    records = {m.label: {s: [] for s in scene_names} for m in methods}
    for (d, _, _), recs in zip(items, per_pair, strict=True):
        for label, rec in recs.items():
            records[label][scene_names[d]].append(rec)

    kinds = {
        scene: spec.kind
        for (spec, _, _), scene in zip(datasets, scene_names, strict=True)
    }
    out: dict = {"config": asdict(cfg), "methods": {}}
    for s, m in zip(specs, methods, strict=True):
        out["methods"][m.label] = summarise(records[m.label], kinds)
        out["methods"][m.label].update(
            features=s.features, weights=s.weights, estimator=cfg.estimator
        )
    if len(methods) == 1:
        only = out["methods"][methods[0].label]
        out.update(scenes=only["scenes"], mean=only["mean"], pairs=only["pairs"])
    return out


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
    from learner.dashboard import resolve_mode

    wandb_mode = resolve_mode(cfg.wandb)  # before the evaluation: fail fast
    results = run(cfg)
    path = Path(cfg.output)
    write_report(path, results, markdown_table(results))
    save_png(
        path.with_suffix(".png"),
        plot_cumulative_errors({}, panels=error_panels(results)),
    )
    print(f"wrote {path}, {path.with_suffix('.md')}, {path.with_suffix('.png')}")
    if wandb_mode != "disabled":
        from learner.dashboard import log_eval_results
        from learner.dashboard_media import eval_match_pictures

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp eval`` flags (one per :class:`EvalConfig` field)."""
    docs = {k: v.replace("``", "") for k, v in field_docs(EvalConfig).items()}
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _HELP_EPILOG
    a = parser.add_argument
    a(
        "--data",
        action="append",
        default=[],
        metavar="[KIND:][FORMAT:]PATH",
        help=docs["data"],
    )
    a("--format", choices=FORMATS, help=docs["format"])
    a("--vis-threshold", type=float, default=0.05, help=docs["vis_threshold"])
    add_feature_arguments(a, docs)
    a("--estimator", default="opencv-ransac", help=docs["estimator"])
    a("--ngransac-weights", help=docs["ngransac_weights"])
    a("--max-image-dim", type=int, help=docs["max_image_dim"])
    a("--max-pairs", type=int, help=docs["max_pairs"])
    a("--output", default="results.json", help=docs["output"])
    a("--max-keypoints", type=int, default=2000, help=docs["max_keypoints"])
    a("--nms-radius", type=int, default=4, help=docs["nms_radius"])
    a("--detection", choices=DETECTIONS, default="paper", help=docs["detection"])
    a("--seed", type=int, default=0, help=docs["seed"])
    a("--device", default="auto", help=docs["device"])
    a("--workers", type=int, default=0, help=docs["workers"])
    a("--synthetic-pairs", type=int, default=16, help=docs["synthetic_pairs"])
    a("--no-progress", dest="progress", action="store_false", help="no progress bar")
    a("--wandb", choices=MODES, default="disabled", help=docs["wandb"])


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of parsed ``rfp eval`` arguments (validated)."""
    cfg = from_namespace(EvalConfig, args, tuples=("data", "features"))
    check_config(cfg)
    return cfg


if __name__ == "__main__":
    from learner.cli import stage_main

    stage_main(COMMAND)
