"""The evaluation protocol's configuration and its data and method specs: what
``rfp eval`` evaluates (:class:`EvalConfig`), how a ``--data`` entry
(``[outdoor:|indoor:][FORMAT:]PATH``) and a ``--features`` entry
(``NAME[:WEIGHTS]``) are read, and the opened datasets. The stage
(``learner.eval.pose``) and the pair evaluator (``rollout.evaluator``) share it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.data import SyntheticDataset, detect_layout, open_folder
from common.data.split import ImageSplit
from common.estimators import estimator_names
from common.evaluation import DETECTIONS, FEATURE_NAMES

#: The kinds a ``--data`` entry can be tagged with (per-kind means in results).
KINDS = ("outdoor", "indoor")
#: Data layouts (``--format`` and the FORMAT: prefix).
FORMATS = ("yi", "pairs", "colmap", "nerf", "synthetic")


@dataclass(frozen=True)
class FeatureOptions:
    """The fields every evaluation stage (pose, homography, SfM) shares: which
    networks, and the test procedure's detection. A stage's config inherits them."""

    features: tuple[str, ...] = ()
    """Methods, each ``[LABEL=]NAME[:WEIGHTS]`` with NAME xfeat, superpoint, disk
    or rootsift; LABEL names it in the results (default NAME, or
    NAME:<weights file stem>), so scripts can compare runs by names they chose."""
    weights: str | None = None
    """Weights of the single --features method given without inline weights."""
    max_keypoints: int = 2000
    """Key points kept per image (strongest first; SIFT features for rootsift)."""
    nms_radius: int = 4
    """Non-maximum suppression radius of the test procedure, pixels."""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""


@dataclass(frozen=True)
class EvalConfig(FeatureOptions):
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
    estimator: str = "opencv-ransac"
    """Robust estimator: opencv-ransac, opencv-magsac, poselib or ngransac."""
    ngransac_weights: str | None = None
    """NG-RANSAC network (.net); required with --estimator ngransac."""
    max_image_dim: int | None = None
    """Resize so the longer image side is at most this (K scaled); None: as is."""
    max_pairs: int | None = None
    """Evaluate at most this many pairs per folder (the first ones)."""
    split_images: int | None = None
    """Evaluate only pairs of two held-out images of each folder: of its images
    sorted by name every N-th, from the first, is a training image (training's
    ``data.split_images``), the rest are held out. None: every pair."""
    output: str = "results.json"
    """results.json path; the table (.md) and the plot (.png) go beside it."""
    detection: str = "paper"
    """Detection of the networks: ``paper`` (threshold 0.00015, NMS 4, border 4,
    top-k) or ``native`` (XFeat's own: threshold 0.05, 5x5 NMS, score = key-point
    probability x reliability, top-k; xfeat methods only)."""
    seed: int = 0
    """Seed of the estimators' randomness (per pair, independent of order)."""
    workers: int = 0
    """Ray actors evaluating pairs in parallel (one copy of the networks each); 0
    evaluates in this process. The records are the same either way."""
    synthetic_pairs: int = 16
    """Pairs of a synthetic data entry."""
    progress: bool = True
    """Show a progress bar over pairs."""
    skip_bad: bool = False
    """Bad entries in the data (every one is reported before anything is
    evaluated): stop (False) or evaluate the rest and record the skipped entries
    in results.json and the table (True)."""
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
    """``[LABEL=]NAME[:WEIGHTS]`` specs to methods with unique labels: LABEL as
    given (two alike are refused), else NAME or ``NAME:<weights file stem>``, a
    repeated one with ``#2``, ``#3``."""
    if not specs:
        raise ValueError(f"--features: give at least one of {', '.join(FEATURE_NAMES)}")
    out: list[MethodSpec] = []
    for text in specs:
        label, eq, method = text.partition("=")
        # "=" after the first ":" belongs to a weights path, not to a label.
        if not eq or ":" in label:
            label, method = "", text
        elif not label:
            raise ValueError(f"--features {text!r}: empty label before '='")
        name, sep, path = method.partition(":")
        if name not in FEATURE_NAMES:
            raise ValueError(
                f"--features {text!r}: unknown features {name!r}; choices: "
                f"{', '.join(FEATURE_NAMES)} (syntax [LABEL=]NAME[:WEIGHTS])"
            )
        out.append(MethodSpec(name, path if sep else None, label))
    if weights is not None:
        if len(out) != 1 or out[0].weights is not None:
            raise ValueError(
                "--weights applies to a single --features without inline weights; "
                "with several methods write --features NAME:WEIGHTS"
            )
        out[0] = MethodSpec(out[0].features, weights, out[0].label)
    for m in out:
        if m.features == "rootsift" and m.weights is not None:
            raise ValueError(f"--features rootsift takes no weights (got {m.weights})")
    given = [m.label for m in out if m.label]
    for lab in given:
        if given.count(lab) > 1:
            raise ValueError(f"--features: the label {lab!r} is given twice")
    labels: list[str] = []
    for m in out:
        if m.label:
            labels.append(m.label)
            continue
        base = (
            m.features if m.weights is None else f"{m.features}:{Path(m.weights).stem}"
        )
        label, k = base, 1
        while label in labels or label in given:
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
    return detect_layout(path)


def open_dataset(spec: DataSpec, cfg: EvalConfig):
    """The dataset of one ``--data`` entry (indexable, with ``scene``)."""
    fmt = spec.format or cfg.format
    if fmt is None and spec.path == "synthetic":
        fmt = "synthetic"
    if fmt == "synthetic" and cfg.split_images is not None:
        raise ValueError("--split-images: synthetic pairs share no images to split")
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
    folder = open_folder(spec.path, fmt, cfg.vis_threshold, cfg.max_image_dim)
    if cfg.split_images is None:
        return folder
    return ImageSplit(folder, cfg.split_images, "val")


def check_config(cfg: EvalConfig) -> None:
    """Every field of ``cfg`` checked before anything is opened or loaded."""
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
    if cfg.split_images is not None and cfg.split_images < 2:
        raise ValueError(f"--split-images: at least 2, got {cfg.split_images}")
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
