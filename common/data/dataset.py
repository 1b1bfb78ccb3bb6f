"""One entry point from a :class:`DataConfig` to a dataset of pairs.

Validation data: ``cfg.val_path`` (any folder layout, detected) when given, whatever
the training source; with ``cfg.split_images`` the held-out images of the training
folders; otherwise ``cfg.synthetic_val_pairs`` synthetic pairs whose seeds are
disjoint from the training ones.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Protocol, runtime_checkable

from common.config import ConfigError, DataConfig
from common.data import colmap, nerf
from common.data.colmap_model import find_model
from common.data.errors import BadInputError
from common.data.multi import open_many
from common.data.pairs import PAIRS_FILE, PairsDataset
from common.data.split import ImageSplit
from common.data.synthetic import SyntheticDataset
from common.data.yi import YiDataset
from common.types import Pair

SOURCES = ("synthetic", "yi", "pairs", "colmap", "nerf", "multi")
LAYOUTS = ("yi", "pairs", "colmap", "nerf")
SPLITS = ("train", "val")
# Seeds of split s of config seed c: c * 2 * STRIDE + s * STRIDE + index, so the
# train and val scenes never coincide, for any config seed.
SEED_STRIDE = 1_000_000


@runtime_checkable
class PairDataset(Protocol):
    """A sized, indexable collection of pairs.

    ``dataset[i]`` reads the pair (lazily) and raises BadInputError for a bad one;
    the trainer skips and counts those.
    """

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Pair: ...


def detect_layout(path: str | Path) -> str:
    """``"yi"`` (images.txt + calibration.txt), ``"pairs"`` (pairs_with_gt.txt),
    ``"nerf"`` (transforms.json) or ``"colmap"`` (cameras + images, ``.bin`` or
    ``.txt``, in the folder, ``sparse/0`` or ``sparse``)."""
    path = Path(path)
    if not path.is_dir():
        raise BadInputError(path, "path", "not a directory")
    if (path / "images.txt").is_file() and (path / "calibration.txt").is_file():
        return "yi"
    if (path / PAIRS_FILE).is_file():
        return "pairs"
    if (path / nerf.TRANSFORMS_FILE).is_file():
        return "nerf"
    if find_model(path) is not None:
        return "colmap"
    raise BadInputError(
        path,
        "layout",
        "unknown data layout: expected images.txt + calibration.txt (Yi et al.), "
        f"{PAIRS_FILE} (pairs with ground truth), {nerf.TRANSFORMS_FILE} (nerf) "
        "or a COLMAP model (cameras.bin/txt + images.bin/txt, also in sparse/0)",
    )


def pair_bounds(layout: str, cfg: DataConfig | None = None) -> colmap.PairBounds:
    """The colmap/nerf pair criteria: the reader's defaults, overridden by the
    configuration's fields that are not None."""
    bounds = nerf.DEFAULT_PAIRS if layout == "nerf" else colmap.DEFAULT_PAIRS
    if cfg is None:
        return bounds
    names = ("min_overlap", "max_overlap", "min_angle", "max_angle")
    given = {k: getattr(cfg, k) for k in names if getattr(cfg, k) is not None}
    return replace(bounds, **given)


def open_folder(
    path: str | Path,
    layout: str | None = None,
    vis_threshold: float = 0.05,
    max_image_dim: int | None = None,
    bounds: colmap.PairBounds | None = None,
) -> PairDataset:
    """The dataset in a folder; ``layout`` None detects it. ``bounds``: the pair
    criteria of the colmap and nerf layouts (None: their defaults)."""
    layout = layout or detect_layout(path)
    if layout == "yi":
        return YiDataset(path, vis_threshold, max_image_dim)
    if layout == "pairs":
        return PairsDataset(path, max_image_dim=max_image_dim)
    if layout in ("colmap", "nerf"):
        bounds = bounds or pair_bounds(layout)
        reader = colmap.ColmapDataset if layout == "colmap" else nerf.NerfDataset
        return reader(path, bounds, max_image_dim)
    raise ValueError(f"unknown layout {layout!r}; choices: {', '.join(LAYOUTS)}")


def synthetic_seed(cfg: DataConfig, split: str) -> int:
    """First scene seed of a synthetic split (train and val never overlap)."""
    return cfg.seed * 2 * SEED_STRIDE + SPLITS.index(split) * SEED_STRIDE


def build_dataset(cfg: DataConfig, split: str) -> PairDataset:
    """The ``train`` or ``val`` dataset of a data configuration."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choices: {', '.join(SPLITS)}")
    if cfg.source not in SOURCES:
        raise ConfigError(
            f"data.source: unknown source {cfg.source!r}; choices: {', '.join(SOURCES)}"
        )

    # The pair criteria choose what training learns from. Validation folders
    # (val_path) keep their readers' defaults, as `rfp eval` reads them, so the
    # curve during training predicts the held-out evaluation of the same folders.
    own_bounds = split == "train" or cfg.val_path is None

    def open_one(path: str, layout: str | None, expect: str | None = None):
        found = layout or detect_layout(path)
        if expect is not None and found != expect:
            raise ConfigError(
                f"data.source is {expect} but {path} holds the {found} layout"
            )
        bounds = pair_bounds(found, cfg if own_bounds else None)
        folder = open_folder(path, found, cfg.vis_threshold, cfg.max_image_dim, bounds)
        if cfg.split_images is None:
            return folder
        return ImageSplit(folder, cfg.split_images, split)

    if split == "val" and cfg.val_path is not None:
        return open_many(cfg.val_path, open_one)
    if cfg.split_images is not None and cfg.source == "synthetic":
        raise ConfigError("data.split_images: needs real folders in data.path")
    # Held-out images of the training folders validate when no val_path is given.
    if cfg.source != "synthetic" and (split == "train" or cfg.split_images is not None):
        if cfg.path is None:
            raise ConfigError(f"data.path: required for data.source={cfg.source}")
        if cfg.source == "multi":
            return open_many(cfg.path, open_one)
        return open_one(cfg.path, None, cfg.source)
    count = cfg.synthetic_pairs if split == "train" else cfg.synthetic_val_pairs
    if not 0 <= count < SEED_STRIDE:
        raise ConfigError(
            f"synthetic pair count must be in [0, {SEED_STRIDE}), got {count}"
        )
    if cfg.seed < 0:
        raise ConfigError(f"data.seed must be non-negative, got {cfg.seed}")
    return SyntheticDataset(
        count,
        first_seed=synthetic_seed(cfg, split),
        height=cfg.image_height,
        width=cfg.image_width,
        max_image_dim=cfg.max_image_dim,
    )
