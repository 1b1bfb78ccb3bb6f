"""Pairs with intrinsics and ground-truth pose: Yi et al. scenes, pairs-with-gt files,
COLMAP models, transforms.json (nerf) scenes, synthetic piecewise-planar scenes,
behind one :func:`build_dataset`."""

from common.data.colmap import ColmapDataset, PairBounds
from common.data.dataset import (
    SOURCES,
    PairDataset,
    build_dataset,
    detect_layout,
    open_folder,
)
from common.data.errors import BadInputError
from common.data.io import (
    read_image,
    resize_images,
    resize_pair,
    validate_calibration,
    validate_pose,
)
from common.data.nerf import NerfDataset
from common.data.pairs import PairsDataset
from common.data.synthetic import SyntheticDataset, render_pair
from common.data.yi import YiDataset

__all__ = [
    "SOURCES",
    "BadInputError",
    "ColmapDataset",
    "NerfDataset",
    "PairBounds",
    "PairDataset",
    "PairsDataset",
    "SyntheticDataset",
    "YiDataset",
    "build_dataset",
    "detect_layout",
    "open_folder",
    "read_image",
    "render_pair",
    "resize_images",
    "resize_pair",
    "validate_calibration",
    "validate_pose",
]
