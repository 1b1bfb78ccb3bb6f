"""Pairs of a COLMAP sparse model (``--data colmap:PATH``, ``data.source=colmap``).

Layout: ``PATH/images/`` and the model in ``PATH/sparse/0/`` (what ``colmap
mapper`` and ``rfp reconstruct`` write), ``PATH/sparse/`` or ``PATH`` itself, in
text or binary form (:mod:`common.data.colmap_model`; binary wins when both are
there). Image names are relative to ``PATH/images`` (else ``PATH``; for ``PATH`` =
``ROOT/sparse/K``, ``ROOT/images``).

Pairs (:mod:`common.data.covisibility`): every two registered images whose 3D
point overlap ``|P_i & P_j| / min(|P_i|, |P_j|)`` is in ``[min_overlap,
max_overlap]`` and whose optical axes differ by ``[min_angle, max_angle]`` degrees.
The defaults (overlap 0.1 to 0.9, angle 5 to 40 degrees, :data:`DEFAULT_PAIRS`)
drop near-duplicate views, whose pose is nearly undefined, and views too far
apart to match: 5 to 40 degrees is the rule the pairs-layout training scenes were
chosen by (``../shared/data/README.md``). D2-Net trained on MegaDepth with overlap
0.5 to 1; on a small indoor scene every pair shares some points and half of them
are below 0.41 (room), so the lower bound is looser and the angle does the
selecting.

Every pair is undistorted to a pinhole camera of the same size
(:mod:`common.data.undistort`), then resized by ``common.data.io.resize_images``;
``K`` follows OpenCV's pixel convention (COLMAP's ``cx, cy`` minus 0.5).

Bad input: see :mod:`common.data.colmap_model`; a bad camera or image record, a
missing, unreadable or wrongly sized image costs the pairs that use it (raised by
``__getitem__``, which the trainer counts and skips).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.data.colmap_model import Image, Model, find_model, read_model
from common.data.covisibility import (
    PairBounds,
    axis_angles,
    point_overlap,
    select_pairs,
)
from common.data.errors import BadInputError
from common.data.io import read_image, resize_images, validate_pose
from common.data.undistort import Undistorter, pinhole_K
from common.types import Pair

DEFAULT_PAIRS = PairBounds(min_overlap=0.1, max_overlap=0.9, min_angle=5, max_angle=40)


def qvec_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation ``(3, 3)`` of a scalar-first quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def image_pose(image: Image, file: Path, binary: bool) -> np.ndarray:
    """World-to-camera ``(4, 4)`` of an image record, or a BadInputError."""
    if image.error is not None:
        raise image.error
    field = f"image {image.image_id} qvec" if binary else "QW QX QY QZ"
    line = None if binary else image.line
    q, t = np.asarray(image.qvec, float), np.asarray(image.tvec, float)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise BadInputError(file, field, f"{image.name}: non-finite pose", line)
    if np.linalg.norm(q) < 1e-12:
        raise BadInputError(file, field, f"{image.name}: zero quaternion", line)
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotation(q)
    T[:3, 3] = t
    return T


def pair_stem(name: str) -> str:
    """A pair-name part for an image name (sub-folders joined by ``_``)."""
    return Path(name).with_suffix("").as_posix().replace("/", "_")


class ColmapDataset:
    """Co-visible pairs of a COLMAP model with ground-truth relative poses."""

    def __init__(
        self,
        root: str | Path,
        bounds: PairBounds = DEFAULT_PAIRS,
        max_image_dim: int | None = None,
        image_dir: str | Path | None = None,
        scene: str | None = None,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise BadInputError(self.root, "path", "not a directory")
        self.model: Model = read_model(self.root)
        self.bounds = bounds
        self.max_image_dim = max_image_dim
        self.image_dir = Path(image_dir) if image_dir else self._find_images()
        model_dir = self.model.cameras_file.parent
        if scene is None:
            top = self.root if model_dir != self.root else self.root.parent.parent
            scene = top.resolve().name
        self.scene = scene
        self.images: list[Image] = sorted(
            self.model.images.values(), key=lambda im: im.name
        )
        self.by_name = {im.name: k for k, im in enumerate(self.images)}
        overlap = point_overlap([im.point3D_ids for im in self.images])
        self.overlap = overlap
        self.angles = axis_angles(self._rotations())
        self.pairs = select_pairs(overlap, self.angles, bounds)
        self.undistort = Undistorter()

    def _find_images(self) -> Path:
        model_dir = self.model.cameras_file.parent
        for candidate in (self.root / "images", model_dir.parent.parent / "images"):
            if candidate.is_dir():
                return candidate
        return self.root

    def _rotations(self) -> np.ndarray:
        """``(N, 3, 3)``; NaN for images whose pose is bad (kept in pairs)."""
        out = np.full((len(self.images), 3, 3), np.nan)
        for k in range(len(self.images)):
            try:
                out[k] = self.pose(k)[:3, :3]
            except BadInputError:
                pass
        return out

    def pose(self, k: int) -> np.ndarray:
        """World-to-camera ``(4, 4)`` of image ``k`` (name order)."""
        return image_pose(self.images[k], self.model.images_file, self.model.binary)

    def camera(self, k: int):
        """``(camera record, K)`` of image ``k``, or a BadInputError."""
        image = self.images[k]
        if image.error is not None:
            raise image.error
        cam = self.model.cameras[image.camera_id]
        if cam.error is not None:
            raise cam.error
        line = cam.line
        field = f"camera {cam.camera_id}" if self.model.binary else "PARAMS"
        K = pinhole_K(cam.model, cam.params, self.model.cameras_file, field, line)
        return cam, K

    def relative_pose(self, name0: str, name1: str) -> np.ndarray:
        """``T_0to1`` ``(4, 4)`` between two registered images by name."""
        for name in (name0, name1):
            if name not in self.by_name:
                raise KeyError(f"{name}: not a registered image of {self.root}")
        T0 = self.pose(self.by_name[name0])
        T1 = self.pose(self.by_name[name1])
        return validate_pose(
            T1 @ np.linalg.inv(T0), self.model.images_file, f"{name0}-{name1}"
        )

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        i, j = self.pairs[index]
        return f"{pair_stem(self.images[i].name)}-{pair_stem(self.images[j].name)}"

    def pair_images(self, index: int) -> tuple[str, str]:
        """The two image names of pair ``index`` (no file is read)."""
        i, j = self.pairs[index]
        return self.images[i].name, self.images[j].name

    def _image(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        cam, K = self.camera(k)
        path = self.image_dir / self.images[k].name
        image = read_image(path)
        if image.shape[:2] != (cam.height, cam.width):
            raise BadInputError(
                path,
                "image",
                f"{image.shape[1]}x{image.shape[0]} but camera {cam.camera_id} "
                f"({cam.where}) is {cam.width}x{cam.height}",
            )
        return self.undistort(image, cam.model, cam.params), K

    def __getitem__(self, index: int) -> Pair:
        i, j = self.pairs[index]
        return self.pair(i, j)

    def pair(self, i: int, j: int) -> Pair:
        """The pair of images ``i`` and ``j`` (name order), listed or not."""
        T_0to1 = self.relative_pose(self.images[i].name, self.images[j].name)
        image0, K0 = self._image(i)
        image1, K1 = self._image(j)
        name = f"{pair_stem(self.images[i].name)}-{pair_stem(self.images[j].name)}"
        pair = Pair(
            image0=image0,
            image1=image1,
            K0=K0,
            K1=K1,
            T_0to1=T_0to1,
            name=name,
            scene=self.scene,
        )
        return resize_images(pair, self.max_image_dim)


def is_colmap_folder(path: str | Path) -> bool:
    return find_model(path) is not None
