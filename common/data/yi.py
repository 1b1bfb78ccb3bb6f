"""Reader of the Yi et al. (CVPR 2018) scene layout, the data of the paper.

A scene folder holds ``images.txt``, ``calibration.txt`` and ``visibility.txt``, each
listing one file per image (paths relative to the folder, same order). Calibration
files are HDF5 with ``K`` (principal point stored *relative to the image centre*),
``R``, ``T`` (world to camera, ``x_cam = R X + T``) and ``imsize`` ``[[W, H]]``.
Visibility files hold one value per line: line ``j`` of image ``i``'s file is the
covisibility of images ``i`` and ``j``.

Listing pairs reads only the small text files; calibrations and images are read in
``__getitem__`` so that a bad file spoils one pair, not the dataset.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from common.data.errors import BadInputError
from common.data.io import (
    read_image,
    resize_images,
    validate_calibration,
    validate_pose,
)
from common.geometry import is_rotation
from common.types import Pair

SPLIT_NAMES = ("train", "val", "test")


def _read_list(path: Path) -> list[str]:
    if not path.is_file():
        raise BadInputError(path, "file", "file not found")
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]


def _read_visibility(path: Path, num_images: int) -> np.ndarray:
    """One image's covisibility values ``(num_images,)``."""
    if not path.is_file():
        raise BadInputError(path, "visibility", "file not found")
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if len(lines) != num_images:
        raise BadInputError(
            path, "visibility", f"expected {num_images} lines, got {len(lines)}"
        )
    values = np.empty(num_images)
    for k, text in enumerate(lines):
        try:
            values[k] = float(text)
        except ValueError:
            raise BadInputError(
                path, "visibility", f"not a number: {text!r}", line=k + 1
            ) from None
        if not np.isfinite(values[k]):
            raise BadInputError(path, "visibility", "non-finite value", line=k + 1)
    return values


class Calibration:
    """One Yi camera: ``K`` (absolute principal point), ``R``, ``T``, image size."""

    def __init__(self, K: np.ndarray, R: np.ndarray, T: np.ndarray, W: int, H: int):
        self.K, self.R, self.T, self.W, self.H = K, R, T, W, H


def read_calibration(path: str | Path) -> Calibration:
    """Read and validate one ``calibration_%06d.h5`` (principal point made absolute)."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(path, "calibration", "file not found")
    try:
        with h5py.File(path, "r") as f:
            data = {
                k: np.asarray(f[k][()]) for k in ("K", "R", "T", "imsize") if k in f
            }
    except OSError as e:
        raise BadInputError(
            path, "calibration", f"not a readable HDF5 file ({e})"
        ) from None
    for key in ("K", "R", "T", "imsize"):
        if key not in data:
            raise BadInputError(path, key, "missing")
    size = data["imsize"].astype(np.float64).reshape(-1)
    if size.size != 2 or not np.all(np.isfinite(size)) or np.any(size < 1):
        raise BadInputError(path, "imsize", f"expected [[W, H]], got {data['imsize']}")
    W, H = int(round(size[0])), int(round(size[1]))
    K = np.array(data["K"], dtype=np.float64)
    if K.shape == (3, 3):
        # Stored relative to the image centre (the dataset's convention).
        K[0, 2] += W / 2.0
        K[1, 2] += H / 2.0
    K = validate_calibration(K, path, "K")
    try:
        R = np.asarray(data["R"], dtype=np.float64)
        T = np.asarray(data["T"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BadInputError(path, "R", "not numeric") from None
    if not is_rotation(R):
        raise BadInputError(path, "R", "not a rotation matrix")
    if T.size != 3 or not np.all(np.isfinite(T)):
        raise BadInputError(path, "T", f"expected 3 finite values, got {data['T']}")
    return Calibration(K, R, T, W, H)


def relative_pose(cal0: Calibration, cal1: Calibration) -> np.ndarray:
    """``T_0to1`` ``(4, 4)`` from two world-to-camera poses."""
    R = cal1.R @ cal0.R.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cal1.T - R @ cal0.T
    return T


class YiDataset:
    """Pairs ``(i, j)``, ``i < j``, of a Yi scene with covisibility above a threshold.

    The outdoor scenes of Yi et al. store shared-point counts (threshold 100), the
    indoor ones fractions (0.5); ``vis_threshold`` is therefore explicit.
    """

    def __init__(
        self,
        root: str | Path,
        vis_threshold: float,
        max_image_dim: int | None = None,
        scene: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.vis_threshold = float(vis_threshold)
        self.max_image_dim = max_image_dim
        if scene is None:
            # <scene>/test, <scene>/train: the scene is the parent folder's name.
            name = self.root.resolve().name
            scene = self.root.resolve().parent.name if name in SPLIT_NAMES else name
        self.scene = scene
        self.images = _read_list(self.root / "images.txt")
        self.calibrations = _read_list(self.root / "calibration.txt")
        visibility = _read_list(self.root / "visibility.txt")
        n = len(self.images)
        for listing, entries in (
            ("calibration.txt", self.calibrations),
            ("visibility.txt", visibility),
        ):
            if len(entries) != n:
                raise BadInputError(
                    self.root / listing,
                    "file",
                    f"{len(entries)} entries but images.txt has {n}",
                )
        self.pairs: list[tuple[int, int]] = []
        for i in range(n):
            vis = _read_visibility(self.root / visibility[i], n)
            self.pairs += [(i, j) for j in range(i + 1, n) if vis[j] > vis_threshold]
        self._calibration_cache: dict[int, Calibration] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        i, j = self.pairs[index]
        return f"{Path(self.images[i]).stem}-{Path(self.images[j]).stem}"

    def pair_images(self, index: int) -> tuple[str, str]:
        """The two image names of pair ``index`` (no file is read)."""
        i, j = self.pairs[index]
        return self.images[i], self.images[j]

    def calibration(self, i: int) -> Calibration:
        if i not in self._calibration_cache:
            self._calibration_cache[i] = read_calibration(
                self.root / self.calibrations[i]
            )
        return self._calibration_cache[i]

    def _image(self, i: int, cal: Calibration) -> np.ndarray:
        image = read_image(self.root / self.images[i])
        if image.shape[:2] != (cal.H, cal.W):
            raise BadInputError(
                self.root / self.calibrations[i],
                "imsize",
                f"[{cal.W}, {cal.H}] but the image is "
                f"{image.shape[1]}x{image.shape[0]}",
            )
        return image

    def __getitem__(self, index: int) -> Pair:
        i, j = self.pairs[index]
        cal0, cal1 = self.calibration(i), self.calibration(j)
        T_0to1 = validate_pose(
            relative_pose(cal0, cal1), self.root / self.calibrations[j], "T"
        )
        pair = Pair(
            image0=self._image(i, cal0),
            image1=self._image(j, cal1),
            K0=cal0.K.copy(),
            K1=cal1.K.copy(),
            T_0to1=T_0to1,
            name=self.pair_name(index),
            scene=self.scene,
        )
        return resize_images(pair, self.max_image_dim)
