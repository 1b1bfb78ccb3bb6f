"""``rfp viz``: the paper's pictures as PNGs for a few pairs of a data folder.

For each selected pair and each ``--features`` method: the matches with ground-truth
inliers green and outliers red (``PAIR_matches_LABEL.png``). With two network
methods (before and after, e.g. the initial and the reinforced checkpoint), also
``PAIR_keypoint_change.png`` (points the second discards blue, its points red),
``PAIR_heatmap_difference.png`` and ``PAIR_match_probability_change.png`` (the
first checkpoint's MNN matches, coloured by how their matching probability
changed).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, replace
from pathlib import Path

from common import flags
from common.config import EstimatorConfig
from common.eval_spec import (
    FORMATS,
    EvalConfig,
    open_dataset,
    parse_data,
    parse_methods,
)
from common.evaluation import (
    NetworkMethod,
    build_method,
    eval_estimator_config,
    evaluate_pair,
    pair_rng,
)
from common.system import resolve_device
from common.viz import checkpoint_pictures, match_caption, matches_picture, save_png
from learner.eval.report import feature_flags


@dataclass(frozen=True)
class VizConfig:
    data: str = ""
    """Data folder (``[outdoor:|indoor:]PATH``; the tag is ignored here)."""
    format: str | None = None
    """Layout: yi, pairs or synthetic; None detects it from the files."""
    vis_threshold: float = 0.05
    """Yi layout only: keep pairs whose covisibility exceeds this."""
    features: tuple[str, ...] = ()
    """One or two methods ``NAME[:WEIGHTS]``; two networks add the comparisons."""
    weights: str | None = None
    """Weights of a single --features method given without inline weights."""
    estimator: str = "opencv-ransac"
    """Estimator whose pose error goes into the match pictures' captions."""
    pairs: tuple[int, ...] = (0,)
    """Indices of the pairs to draw (in the folder's pair order)."""
    max_image_dim: int | None = 640
    """Resize so the longer image side is at most this (K scaled)."""
    max_keypoints: int = 2000
    """Key points per image of the test procedure."""
    output: str = "viz"
    """Folder for the PNGs."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    seed: int = 0
    """Seed of the estimator."""


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text)


def main(cfg: VizConfig) -> Path:
    """Write the PNGs of ``cfg``; returns the output folder."""
    specs = parse_methods(cfg.features, cfg.weights)
    if len(specs) > 2:
        raise ValueError("--features: rfp viz takes one or two methods")
    device = resolve_device(cfg.device)
    methods = [
        build_method(s.features, s.weights, s.label, device, cfg.max_keypoints)
        for s in specs
    ]
    data_cfg = EvalConfig(
        format=cfg.format,
        vis_threshold=cfg.vis_threshold,
        max_image_dim=cfg.max_image_dim,
    )
    ds = open_dataset(parse_data(cfg.data), data_cfg)
    est_cfg = eval_estimator_config(EstimatorConfig(name=cfg.estimator))
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    compare = len(methods) == 2 and all(isinstance(m, NetworkMethod) for m in methods)
    for index in cfg.pairs:
        if not 0 <= index < len(ds):
            raise ValueError(f"--pair {index}: the folder has {len(ds)} pairs")
        pair = ds[index]
        stem = f"{index:03d}"
        for m in methods:
            rec = evaluate_pair(pair, m, est_cfg, pair_rng(cfg.seed, index))
            pic = matches_picture(pair, rec, match_caption(pair, rec, m.label))
            save_png(out / f"{stem}_matches_{_slug(m.label)}.png", pic)
        if compare:
            for name, pic in checkpoint_pictures(methods[0], methods[1], pair).items():
                save_png(out / f"{stem}_{name}.png", pic)
    print(f"wrote {out}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp viz`` flags: one per :class:`VizConfig` field."""
    flags.add_arguments(
        parser,
        VizConfig,
        repeat=("features", "pairs"),
        custom={
            "data": {"required": True, "metavar": "[KIND:]PATH"},
            "format": {"choices": FORMATS},
            "pairs": {"names": ["--pair"], "help_extra": " Repeat for several."},
            **feature_flags(),
        },
    )


def config_from_args(args: argparse.Namespace) -> VizConfig:
    """The :class:`VizConfig` of parsed ``rfp viz`` arguments (validated)."""
    cfg = flags.from_namespace(VizConfig, args)
    parse_methods(cfg.features, cfg.weights)
    return replace(cfg, pairs=cfg.pairs or (0,))
