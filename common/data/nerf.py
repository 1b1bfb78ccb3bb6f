"""Pairs of an instant-ngp / nerfstudio ``transforms.json`` scene (``--data
nerf:PATH``, ``data.source=nerf``).

Cameras: intrinsics from the top level, overridden per frame by the same keys
(nerfstudio writes per-frame intrinsics): ``fl_x`` (else from ``camera_angle_x``),
``fl_y`` (else ``camera_angle_y``, else ``fl_x``), ``cx``, ``cy`` (default the
image centre), ``w``, ``h`` (default the image's size) and the distortion ``k1 k2
k3 k4 p1 p2`` (missing = 0) of ``camera_model`` ``OPENCV`` (the default; radial
``k1 k2 k3`` and tangential ``p1 p2``; a perspective ``k4``, an ``r^8`` term in
nerfstudio, has no COLMAP model and is rejected) or ``OPENCV_FISHEYE`` (``k1`` to
``k4``). colmap2nerf copies ``cx, cy`` from COLMAP, whose pixel centres are at
``+0.5``: they are read in COLMAP's convention, so images are undistorted exactly
like a COLMAP scene's (:mod:`common.data.undistort`) and ``K`` is OpenCV's.

Poses: ``transform_matrix`` is camera-to-world with OpenGL axes (x right, y up, z
backwards); the OpenCV world-to-camera pose is ``inverse(M @ diag(1, -1, -1, 1))``.

Pairs (:mod:`common.data.covisibility`): with no 3D points, overlap is estimated
from the poses: a lattice of each image's pixels is lifted to the plane through
the scene centre (the point nearest to all optical axes, what an object-centric
capture looks at) and projected into the other view (``view_overlap``). Kept:
optical axes 5 to 40 degrees apart and overlap 0.3 to 1 (:data:`DEFAULT_PAIRS`;
overlap 1 is normal here, since one view's lattice can lie wholly inside the other).

Frames whose image file is missing are skipped and reported (``missing_frames``,
and one warning naming them); frames whose pose or intrinsics are bad are skipped
and reported the same way (``bad_frames``: name -> the BadInputError), since without
a pose they cannot be paired. A bad or wrongly sized image costs its pairs only.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from common.data.colmap import pair_stem
from common.data.covisibility import (
    PairBounds,
    axis_angles,
    optical_axes,
    scene_centre,
    select_pairs,
    view_overlap,
)
from common.data.errors import BadInputError
from common.data.io import read_image, resize_images, validate_pose
from common.data.undistort import Undistorter, pinhole_K
from common.geometry import is_rotation, nearest_rotation
from common.types import Pair

TRANSFORMS_FILE = "transforms.json"
DEFAULT_PAIRS = PairBounds(min_overlap=0.3, max_overlap=1.0, min_angle=5, max_angle=40)
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_INTRINSIC_KEYS = tuple(
    "fl_x fl_y camera_angle_x camera_angle_y cx cy w h k1 k2 k3 k4 p1 p2 "
    "camera_model".split()
)


def world_to_camera(transform_matrix) -> np.ndarray:
    """OpenCV world-to-camera ``(4, 4)`` of an OpenGL camera-to-world matrix."""
    return np.linalg.inv(np.asarray(transform_matrix, dtype=np.float64) @ GL_TO_CV)


class Frame:
    """One usable frame: image path, COLMAP camera ``(model, W, H, params)``, the
    pinhole ``K`` and the world-to-camera pose."""

    def __init__(self, name, path, model, width, height, params, K, T):
        self.name, self.path = name, path
        self.model, self.width, self.height = model, width, height
        self.params, self.K, self.T = params, K, T


class NerfDataset:
    """Pairs of a ``transforms.json`` scene with ground-truth relative poses."""

    def __init__(
        self,
        root: str | Path,
        bounds: PairBounds = DEFAULT_PAIRS,
        max_image_dim: int | None = None,
        transforms: str = TRANSFORMS_FILE,
        scene: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.file = self.root / transforms
        self.bounds = bounds
        self.max_image_dim = max_image_dim
        self.scene = scene if scene is not None else self.root.resolve().name
        meta = self._load()
        self.frames: list[Frame] = []
        self.missing_frames: list[str] = []
        self.bad_frames: dict[str, BadInputError] = {}
        for k, entry in enumerate(meta["frames"]):
            try:
                frame = self._frame(meta, entry, k)
            except BadInputError as e:
                self.bad_frames[self._name(entry, k)] = e
                continue
            if frame is None:
                self.missing_frames.append(self._name(entry, k))
            else:
                self.frames.append(frame)
        self._report()
        T = np.stack([f.T for f in self.frames]) if self.frames else np.zeros((0, 4, 4))
        self.angles = axis_angles(T[:, :3, :3])
        if len(self.frames) >= 2:
            centres = np.stack([np.linalg.inv(t)[:3, 3] for t in T])
            self.centre = scene_centre(centres, optical_axes(T[:, :3, :3]))
            sizes = np.array([(f.width, f.height) for f in self.frames])
            K = np.stack([f.K for f in self.frames])
            self.overlap = view_overlap(K, T, sizes, self.centre)
        else:
            self.centre, self.overlap = np.zeros(3), np.eye(len(self.frames))
        self.pairs = select_pairs(self.overlap, self.angles, bounds)
        self.undistort = Undistorter()

    def _load(self) -> dict:
        if not self.file.is_file():
            raise BadInputError(self.file, "file", "file not found")
        try:
            meta = json.loads(self.file.read_text())
        except json.JSONDecodeError as e:
            raise BadInputError(self.file, "json", e.msg, line=e.lineno) from None
        except (OSError, UnicodeDecodeError) as e:
            raise BadInputError(self.file, "file", f"not readable ({e})") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
            raise BadInputError(self.file, "frames", "missing or not a list")
        return meta

    @staticmethod
    def _name(entry, k: int) -> str:
        path = entry.get("file_path") if isinstance(entry, dict) else None
        return Path(str(path)).stem if path else f"frames[{k}]"

    def _frame(self, meta: dict, entry, k: int) -> Frame | None:
        """The frame, None when its image is missing, or a BadInputError."""
        where = f"frames[{k}]"
        if not isinstance(entry, dict):
            raise BadInputError(self.file, where, "not an object")
        if not isinstance(entry.get("file_path"), str):
            raise BadInputError(self.file, f"{where}.file_path", "missing")
        path = self.root / entry["file_path"]
        if not path.suffix and not path.exists():
            # The NeRF synthetic scenes leave the extension out.
            path = path.with_suffix(".png")
        if not path.is_file():
            return None
        try:
            M = np.asarray(entry.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            M = np.zeros(0)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise BadInputError(
                self.file, f"{where}.transform_matrix", "expected 4x4 finite numbers"
            )
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
            raise BadInputError(
                self.file, f"{where}.transform_matrix", "last row is not (0, 0, 0, 1)"
            )
        if not is_rotation(M[:3, :3]):
            # instant-ngp rescales the world's translation only.
            raise BadInputError(
                self.file,
                f"{where}.transform_matrix",
                "rotation part is not a rotation",
            )
        M[:3, :3] = nearest_rotation(M[:3, :3])
        T = world_to_camera(M)
        values = {key: meta[key] for key in _INTRINSIC_KEYS if key in meta}
        values.update({key: entry[key] for key in _INTRINSIC_KEYS if key in entry})
        model, width, height, params = self._camera(values, path, where)
        K = pinhole_K(model, params, self.file, f"{where} intrinsics")
        return Frame(
            Path(entry["file_path"]).stem, path, model, width, height, params, K, T
        )

    def _camera(self, values: dict, path: Path, where: str):
        def number(key, default=None):
            if key not in values:
                if default is None:
                    raise BadInputError(self.file, f"{where}: {key}", "missing")
                return float(default)
            try:
                out = float(values[key])
            except (TypeError, ValueError):
                raise BadInputError(
                    self.file, f"{where}: {key}", f"not a number: {values[key]!r}"
                ) from None
            if not math.isfinite(out):
                raise BadInputError(self.file, f"{where}: {key}", "non-finite")
            return out

        if "w" in values and "h" in values:
            width, height = int(number("w")), int(number("h"))
        else:
            shape = read_image(path).shape
            width, height = shape[1], shape[0]
        if "fl_x" in values:
            fx = number("fl_x")
        elif "camera_angle_x" in values:
            fx = 0.5 * width / math.tan(0.5 * number("camera_angle_x"))
        else:
            raise BadInputError(
                self.file, f"{where}: fl_x", "missing (and no camera_angle_x)"
            )
        if "fl_y" in values:
            fy = number("fl_y")
        elif "camera_angle_y" in values:
            fy = 0.5 * height / math.tan(0.5 * number("camera_angle_y"))
        else:
            fy = fx
        cx, cy = number("cx", width / 2), number("cy", height / 2)
        k1, k2, k3, k4 = (number(f"k{i}", 0) for i in range(1, 5))
        p1, p2 = number("p1", 0), number("p2", 0)
        model = values.get("camera_model", "OPENCV")
        if model == "OPENCV_FISHEYE":
            return model, width, height, [fx, fy, cx, cy, k1, k2, k3, k4]
        if model != "OPENCV":
            raise BadInputError(
                self.file,
                f"{where}: camera_model",
                f"{model!r} is not supported (OPENCV, OPENCV_FISHEYE)",
            )
        if k4:
            raise BadInputError(
                self.file, f"{where}: k4", "an r^8 radial term has no COLMAP model"
            )
        if k3:
            return (
                "FULL_OPENCV",
                width,
                height,
                [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0, 0, 0],
            )
        return "OPENCV", width, height, [fx, fy, cx, cy, k1, k2, p1, p2]

    def _report(self) -> None:
        if self.missing_frames:
            warnings.warn(
                f"{self.file}: {len(self.missing_frames)} frames have no image and "
                f"are skipped: {', '.join(self.missing_frames)}",
                stacklevel=3,
            )
        for name, error in self.bad_frames.items():
            warnings.warn(f"frame {name} skipped: {error}", stacklevel=3)

    def relative_pose(self, i: int, j: int) -> np.ndarray:
        """``T_0to1`` ``(4, 4)`` from frame ``i`` to frame ``j``."""
        T = self.frames[j].T @ np.linalg.inv(self.frames[i].T)
        return validate_pose(
            T, self.file, f"{self.frames[i].name}-{self.frames[j].name}"
        )

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        i, j = self.pairs[index]
        return f"{pair_stem(self.frames[i].name)}-{pair_stem(self.frames[j].name)}"

    def pair_images(self, index: int) -> tuple[str, str]:
        """The two frame names of pair ``index`` (no file is read)."""
        i, j = self.pairs[index]
        return self.frames[i].name, self.frames[j].name

    def _image(self, frame: Frame) -> np.ndarray:
        image = read_image(frame.path)
        if image.shape[:2] != (frame.height, frame.width):
            raise BadInputError(
                frame.path,
                "image",
                f"{image.shape[1]}x{image.shape[0]} but {self.file.name} says "
                f"{frame.width}x{frame.height}",
            )
        return self.undistort(image, frame.model, frame.params)

    def __getitem__(self, index: int) -> Pair:
        i, j = self.pairs[index]
        return self.pair(i, j)

    def pair(self, i: int, j: int) -> Pair:
        """The pair of frames ``i`` and ``j`` (of ``frames``), listed or not."""
        f0, f1 = self.frames[i], self.frames[j]
        pair = Pair(
            image0=self._image(f0),
            image1=self._image(f1),
            K0=f0.K.copy(),
            K1=f1.K.copy(),
            T_0to1=self.relative_pose(i, j),
            name=f"{pair_stem(f0.name)}-{pair_stem(f1.name)}",
            scene=self.scene,
        )
        return resize_images(pair, self.max_image_dim)
