"""``rfp eval-homography``: mean matching accuracy on homography sequences, the
protocol of D2-Net (Dusmanu et al. 2019) on HPatches.

Sequences come from ``--hpatches DIR`` (HPatches-style folders: ``1.ppm..6.ppm``
and ``H_1_2..H_1_6``; D2-Net's eight high-resolution sequences left out unless
``--all-sequences``) or are generated from every image of ``--images DIR``
(:func:`common.homography.generate_sequence`: random homographies and photometric
changes, deterministic by ``--seed``). Every ``--features`` method matches the
reference with each target (MNN for networks under the deterministic test
procedure; RootSIFT with its ratio test); a match is correct at ``t`` pixels when
``|H x0 - x1| <= t``. MMA at 1..10 px is the mean over pairs of each pair's
fraction of correct matches (no matches: 0); ``auc`` is the mean of MMA over the
ten thresholds. Writes JSON, a markdown table (``.md``, also printed) and the MMA
curves (``.png``).

results.json::

    {"config": {...}, "source": "hpatches" | "generated",
     "thresholds": [1, ..., 10],
     "methods": {LABEL: {"features", "weights",
                         "groups": {GROUP: {"sequences", "pairs", "mma": [10],
                                            "auc", "keypoints", "matches"}},
                         "pairs": [{"sequence", "kind", "target", "keypoints0",
                                    "keypoints1", "matches", "accuracy": [10]}]}}}

GROUP is ``all`` and, for HPatches, ``illumination`` (``i_*``) and ``viewpoint``
(``v_*``); ``keypoints`` is the mean per image, ``matches`` the mean per pair.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common import flags
from common.data.io import read_image, resize_pair
from common.eval_spec import FeatureOptions, parse_methods
from common.evaluation import build_method
from common.homography import (
    D2NET_EXCLUDED,
    THRESHOLDS,
    Sequence,
    extract_features,
    generate_sequence,
    list_images,
    list_sequences,
    match_errors,
    match_features,
    matching_accuracy,
    mean_matching_accuracy,
    mma_auc,
    read_sequence,
    write_sequence,
)
from common.system import resolve_device
from common.viz import save_png
from learner.eval.report import feature_flags, write_report

GROUPS = ("illumination", "viewpoint")


@dataclass(frozen=True)
class HomographyEvalConfig(FeatureOptions):
    images: str | None = None
    """Folder of images; each becomes a generated sequence (reference + 5 warps)."""
    hpatches: str | None = None
    """HPatches root (or one sequence folder): 1.ppm..6.ppm and H_1_2..H_1_6."""
    output: str = "homography.json"
    """Results path; the table (.md) and the MMA curves (.png) go beside it."""
    max_image_dim: int | None = None
    """Downscale so the longer side is at most this (homographies adapted; errors
    then in resized pixels: leave unset to compare with published HPatches MMA)."""
    max_sequences: int | None = None
    """Evaluate at most this many sequences (the first ones by name)."""
    all_sequences: bool = False
    """HPatches: keep the 8 high-resolution sequences that D2-Net leaves out."""
    save_sequences: str | None = None
    """--images: also write the generated sequences here in the HPatches layout."""
    seed: int = 0
    """Seed of the generated sequences (sequence i uses [seed, i])."""
    progress: bool = True
    """Show a progress bar over sequences."""


def check_config(cfg: HomographyEvalConfig) -> None:
    if (cfg.images is None) == (cfg.hpatches is None):
        raise ValueError("give exactly one of --images DIR and --hpatches DIR")
    if cfg.save_sequences is not None and cfg.images is None:
        raise ValueError("--save-sequences applies to generated sequences (--images)")
    if cfg.max_sequences is not None and cfg.max_sequences < 1:
        raise ValueError(f"--max-sequences must be positive, got {cfg.max_sequences}")
    parse_methods(cfg.features, cfg.weights)


def sequences(cfg: HomographyEvalConfig):
    """``(count, iterator of Sequence)``: read or generated one at a time, so a
    large HPatches copy never sits in memory whole."""
    if cfg.hpatches is not None:
        exclude = () if cfg.all_sequences else D2NET_EXCLUDED
        folders = list_sequences(cfg.hpatches, exclude)[: cfg.max_sequences]
        return len(folders), (read_sequence(f, cfg.max_image_dim) for f in folders)
    files = list_images(cfg.images)[: cfg.max_sequences]

    def generated():
        for i, path in enumerate(files):
            image, _ = resize_pair(read_image(path), np.eye(3), cfg.max_image_dim)
            seq = generate_sequence(image, [cfg.seed, i], path.stem)
            seq.files = [str(path)]
            if cfg.save_sequences is not None:
                write_sequence(seq, Path(cfg.save_sequences) / path.stem)
            yield seq

    return len(files), generated()


def evaluate_sequence(seq: Sequence, method) -> list[dict]:
    """Records of the pairs (reference, target k) of one sequence, one method."""
    feats = [extract_features(method, image) for image in seq.images]
    out = []
    for k, H in enumerate(seq.homographies, start=2):
        f0, f1 = feats[0], feats[k - 1]
        idx0, idx1 = match_features(method, f0, f1)
        errors = match_errors(H, f0.kpts[idx0], f1.kpts[idx1])
        out.append(
            {
                "sequence": seq.name,
                "kind": seq.kind,
                "target": k,
                "keypoints0": len(f0),
                "keypoints1": len(f1),
                "matches": int(len(idx0)),
                "accuracy": matching_accuracy(errors).tolist(),
            }
        )
    return out


def summarize_pairs(records: list[dict]) -> dict:
    """MMA, its AUC and the mean counts of a group of pair records."""
    acc = [r["accuracy"] for r in records]
    mma = mean_matching_accuracy(acc)
    kpts = [r["keypoints1"] for r in records]
    kpts += [r["keypoints0"] for r in _first_per_sequence(records)]
    return {
        "sequences": len({r["sequence"] for r in records}),
        "pairs": len(records),
        "mma": mma.tolist(),
        "auc": mma_auc(mma),
        "keypoints": float(np.mean(kpts)),
        "matches": float(np.mean([r["matches"] for r in records])),
    }


def _first_per_sequence(records: list[dict]) -> list[dict]:
    seen, out = set(), []
    for r in records:
        if r["sequence"] not in seen:
            seen.add(r["sequence"])
            out.append(r)
    return out


def group_summaries(records: list[dict]) -> dict:
    out = {"all": summarize_pairs(records)}
    for group in GROUPS:
        recs = [r for r in records if r["kind"] == group]
        if recs:
            out[group] = summarize_pairs(recs)
    return out


def run(cfg: HomographyEvalConfig) -> dict:
    """Evaluate every method on every sequence; returns the results content."""
    check_config(cfg)
    device = resolve_device(cfg.device)
    specs = parse_methods(cfg.features, cfg.weights)
    methods = [
        build_method(
            s.features, s.weights, s.label, device, cfg.max_keypoints, cfg.nms_radius
        )
        for s in specs
    ]
    count, seqs = sequences(cfg)
    records: dict[str, list[dict]] = {m.label: [] for m in methods}
    for seq in tqdm(seqs, total=count, unit="seq", disable=not cfg.progress):
        for m in methods:
            records[m.label].extend(evaluate_sequence(seq, m))
    out = {
        "config": asdict(cfg),
        "source": "hpatches" if cfg.hpatches is not None else "generated",
        "thresholds": list(THRESHOLDS),
        "methods": {},
    }
    for s, m in zip(specs, methods, strict=True):
        out["methods"][m.label] = {
            "features": s.features,
            "weights": s.weights,
            "groups": group_summaries(records[m.label]),
            "pairs": records[m.label],
        }
    return out


def markdown_table(results: dict) -> str:
    """Rows per group and method: pairs, key points, matches, MMA at each
    threshold and its AUC."""
    ts = results["thresholds"]
    head = "| Group | Method | Pairs | KPs | Matches | " + " | ".join(
        f"MMA@{t}" for t in ts
    )
    rows = [head + " | AUC |", "|" + "---|" * (6 + len(ts))]
    methods = results["methods"]
    first = next(iter(methods.values()))
    for group in first["groups"]:
        for label, m in methods.items():
            g = m["groups"][group]
            mma = " | ".join(f"{v:.3f}" for v in g["mma"])
            rows.append(
                f"| {group} | {label} | {g['pairs']} | {g['keypoints']:.0f} "
                f"| {g['matches']:.0f} | {mma} | {g['auc']:.3f} |"
            )
    return "\n".join(rows) + "\n"


def plot_mma(results: dict) -> np.ndarray:
    """MMA against the threshold, one panel per group, methods as lines (RGB)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    methods = results["methods"]
    groups = list(next(iter(methods.values()))["groups"])
    fig = Figure(figsize=(4.5 * len(groups), 3.8), dpi=100)
    FigureCanvasAgg(fig)
    for i, group in enumerate(groups):
        ax = fig.add_subplot(1, len(groups), i + 1)
        for label, m in methods.items():
            g = m["groups"][group]
            ax.plot(
                results["thresholds"],
                g["mma"],
                marker="o",
                ms=3,
                label=f"{label} (AUC {g['auc']:.3f})",
            )
        ax.set_xlim(1, max(results["thresholds"]))
        ax.set_ylim(0, 1)
        ax.set_xlabel("threshold [px]")
        ax.set_ylabel("MMA")
        ax.set_title(f"{group} ({g['pairs']} pairs)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    return np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])


def main(cfg: HomographyEvalConfig) -> Path:
    """Run ``rfp eval-homography``; returns the JSON path (.md and .png beside)."""
    results = run(cfg)
    path = Path(cfg.output)
    write_report(path, results, markdown_table(results))
    save_png(path.with_suffix(".png"), plot_mma(results))
    print(f"wrote {path}, {path.with_suffix('.md')}, {path.with_suffix('.png')}")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp eval-homography`` flags: one per config field."""
    src = parser.add_mutually_exclusive_group(required=True)
    flags.add_arguments(
        parser,
        HomographyEvalConfig,
        repeat=("features",),
        custom={
            "images": {"group": src, "metavar": "DIR"},
            "hpatches": {"group": src, "metavar": "DIR"},
            "save_sequences": {"metavar": "DIR"},
            **feature_flags(" Repeat to compare methods side by side."),
        },
    )


def config_from_args(args: argparse.Namespace) -> HomographyEvalConfig:
    """The validated config of parsed ``rfp eval-homography`` arguments."""
    cfg = flags.from_namespace(HomographyEvalConfig, args)
    check_config(cfg)
    return cfg
