"""Reader of COLMAP sparse models, text (``*.txt``) and binary (``*.bin``).

Own parser, not pycolmap's: a bad record then gets a BadInputError naming the file,
the line (text) or the record (binary) and the field, and only the two files that
pairs need are read (``cameras`` and ``images``; a model's ``points3D`` is not:
co-visibility comes from the 3D point ids each image observes, which COLMAP keeps
consistent with ``points3D``). Both formats are COLMAP's (``src/colmap/scene/
reconstruction_io.cc``); ``rigs``/``frames`` files of COLMAP 3.12+ are ignored, since
``images`` still holds every image's world-to-camera pose.

Errors: a file that is missing, truncated or has a line without a readable ID fails
the whole model; a record with an ID but a bad value (a non-number, an unknown
camera model, the wrong number of parameters, an unknown camera id) is kept with its
error in ``Camera.error`` / ``Image.error``, so it costs only the pairs that use it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.data.errors import BadInputError

#: COLMAP's camera models: name -> (model id in binary files, number of params),
#: as in ``src/colmap/sensor/models.h`` (tests check this against pycolmap).
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16),
    "SIMPLE_DIVISION": (12, 4),
    "DIVISION": (13, 5),
    "SIMPLE_FISHEYE": (14, 3),
    "FISHEYE": (15, 4),
    "EUCM": (16, 6),
    "EQUIRECTANGULAR": (17, 2),
}
MODEL_NAMES = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}


@dataclass
class Camera:
    """One ``cameras`` record; ``params`` in COLMAP's convention (the top-left
    pixel's centre at ``(0.5, 0.5)``)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray
    where: str  # "file:line" or "file (camera ID)", for error messages
    line: int | None = None
    error: BadInputError | None = None


@dataclass
class Image:
    """One ``images`` record: world-to-camera ``x_cam = R(qvec) X + tvec``, qvec
    scalar-first; ``point3D_ids`` the observed 3D points (``-1`` entries dropped)."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    line: int | None = None
    error: BadInputError | None = None


@dataclass
class Model:
    cameras: dict[int, Camera]
    images: dict[int, Image]
    cameras_file: Path
    images_file: Path
    binary: bool


def find_model(folder: str | Path) -> tuple[Path, bool] | None:
    """``(model folder, binary)`` of ``folder`` itself, ``folder/sparse/0`` or
    ``folder/sparse``, first match; binary wins when both formats are present (as in
    COLMAP's reader). None when there is no model."""
    folder = Path(folder)
    for candidate in (folder, folder / "sparse" / "0", folder / "sparse"):
        for binary, ext in ((True, "bin"), (False, "txt")):
            if (candidate / f"cameras.{ext}").is_file() and (
                candidate / f"images.{ext}"
            ).is_file():
                return candidate, binary
    return None


def read_model(folder: str | Path, binary: bool | None = None) -> Model:
    """The cameras and images of the model in ``folder`` (see :func:`find_model`
    for where it looks; ``binary`` None takes the format found)."""
    found = find_model(folder)
    if found is None:
        raise BadInputError(
            folder,
            "model",
            "no COLMAP model: expected cameras.{bin,txt} and images.{bin,txt} in the "
            "folder, in sparse/0 or in sparse",
        )
    path, found_binary = found
    binary = found_binary if binary is None else binary
    ext = "bin" if binary else "txt"
    cameras_file, images_file = path / f"cameras.{ext}", path / f"images.{ext}"
    for f in (cameras_file, images_file):
        if not f.is_file():
            raise BadInputError(f, "file", "file not found")
    if binary:
        cameras, images = _cameras_bin(cameras_file), _images_bin(images_file)
    else:
        cameras, images = _cameras_txt(cameras_file), _images_txt(images_file)
    for image in images.values():
        if image.error is None and image.camera_id not in cameras:
            image.error = BadInputError(
                images_file,
                "CAMERA_ID",
                f"camera {image.camera_id} of image {image.name} is not in "
                f"{cameras_file.name}",
                line=image.line,
            )
    return Model(cameras, images, cameras_file, images_file, binary)


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise BadInputError(path, "file", f"not a readable text file ({e})") from None
    return list(enumerate(text.splitlines(), start=1))


def _id(token: str, path: Path, field: str, line: int | None) -> int:
    try:
        value = int(token)
    except ValueError:
        raise BadInputError(path, field, f"not an integer: {token!r}", line) from None
    if value < 0:
        raise BadInputError(path, field, f"negative id {value}", line)
    return value


def _camera(cid, model, width, height, params, path, line, where) -> Camera:
    """A camera with its first problem (if any) in ``error``."""
    cam = Camera(cid, str(model), width, height, np.asarray(params, float), where, line)
    if model not in CAMERA_MODELS:
        cam.error = BadInputError(
            path, "MODEL", f"unknown camera model {model!r} (camera {cid})", line
        )
    elif len(cam.params) != CAMERA_MODELS[model][1]:
        cam.error = BadInputError(
            path,
            "PARAMS",
            f"camera {cid}: {model} takes {CAMERA_MODELS[model][1]} parameters, "
            f"got {len(cam.params)}",
            line,
        )
    elif width < 1 or height < 1:
        cam.error = BadInputError(
            path, "WIDTH/HEIGHT", f"camera {cid}: size {width}x{height}", line
        )
    elif not np.all(np.isfinite(cam.params)):
        cam.error = BadInputError(
            path, "PARAMS", f"camera {cid}: non-finite parameter", line
        )
    return cam


def _cameras_txt(path: Path) -> dict[int, Camera]:
    cameras: dict[int, Camera] = {}
    for number, text in _data_lines(path):
        tokens = text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        cid = _id(tokens[0], path, "CAMERA_ID", number)
        if cid in cameras:
            raise BadInputError(path, "CAMERA_ID", f"duplicate camera {cid}", number)
        if len(tokens) < 4:
            cam = Camera(cid, "", 0, 0, np.zeros(0), f"{path}:{number}", number)
            cam.error = BadInputError(
                path,
                "fields",
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], "
                f"got {len(tokens)} fields",
                number,
            )
        else:
            try:
                width, height = int(tokens[2]), int(tokens[3])
                params = [float(t) for t in tokens[4:]]
            except ValueError as e:
                where = f"{path}:{number}"
                cam = Camera(cid, tokens[1], 0, 0, np.zeros(0), where, number)
                cam.error = BadInputError(path, "WIDTH/HEIGHT/PARAMS", str(e), number)
            else:
                where = f"{path}:{number}"
                cam = _camera(
                    cid, tokens[1], width, height, params, path, number, where
                )
        cameras[cid] = cam
    return cameras


def _images_txt(path: Path) -> dict[int, Image]:
    images: dict[int, Image] = {}
    lines = _data_lines(path)
    k = 0
    while k < len(lines):
        number, text = lines[k]
        k += 1
        tokens = text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        iid = _id(tokens[0], path, "IMAGE_ID", number)
        if iid in images:
            raise BadInputError(path, "IMAGE_ID", f"duplicate image {iid}", number)
        # The POINTS2D line always follows (empty for an image without points),
        # as COLMAP's own reader assumes.
        points = lines[k][1].split() if k < len(lines) else []
        points_line = number + 1
        k += 1
        image = Image(iid, np.zeros(4), np.zeros(3), -1, " ".join(tokens[9:]))
        image.line = number
        if len(tokens) < 10:
            image.error = BadInputError(
                path,
                "fields",
                "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                f"got {len(tokens)} fields",
                number,
            )
            images[iid] = image
            continue
        try:
            values = np.array([float(t) for t in tokens[1:8]])
        except ValueError as e:
            image.error = BadInputError(path, "QW..TZ", str(e), number)
        else:
            image.qvec, image.tvec = values[:4], values[4:]
        try:
            image.camera_id = _id(tokens[8], path, "CAMERA_ID", number)
        except BadInputError as e:
            image.error = image.error or e
        if len(points) % 3:
            image.error = image.error or BadInputError(
                path,
                "POINTS2D",
                f"{len(points)} values, not (X, Y, POINT3D_ID) triples",
                points_line,
            )
        else:
            try:
                ids = np.array([int(t) for t in points[2::3]], np.int64)
            except ValueError as e:
                image.error = image.error or BadInputError(
                    path, "POINT3D_ID", str(e), points_line
                )
            else:
                image.point3D_ids = ids[ids >= 0]
        images[iid] = image
    return images


class _Reader:
    """Little-endian records from a binary file; running out names the record."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise BadInputError(path, "file", f"not readable ({e})") from None
        self.pos = 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise BadInputError(self.path, what, "file truncated")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise BadInputError(self.path, what, "file truncated in the name")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        return raw.decode("utf-8", errors="replace")

    def points(self, count: int, what: str) -> np.ndarray:
        dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        size = count * dtype.itemsize
        if self.pos + size > len(self.data):
            raise BadInputError(self.path, what, "file truncated in POINTS2D")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += size
        return out

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise BadInputError(
                self.path, "file", f"{len(self.data) - self.pos} bytes after the end"
            )


def _cameras_bin(path: Path) -> dict[int, Camera]:
    reader = _Reader(path)
    (count,) = reader.take("<Q", "num_cameras")
    cameras: dict[int, Camera] = {}
    for k in range(count):
        cid, model_id, width, height = reader.take("<iiQQ", f"camera record {k}")
        what = f"camera {cid}"
        if model_id not in MODEL_NAMES:
            # The parameter count is unknown: the rest of the file cannot be read.
            raise BadInputError(path, what, f"unknown camera model id {model_id}")
        model = MODEL_NAMES[model_id]
        params = reader.take(f"<{CAMERA_MODELS[model][1]}d", what)
        if cid in cameras:
            raise BadInputError(path, what, "duplicate camera id")
        cameras[cid] = _camera(
            cid, model, width, height, params, path, None, f"{path} ({what})"
        )
    reader.finish()
    return cameras


def _images_bin(path: Path) -> dict[int, Image]:
    reader = _Reader(path)
    (count,) = reader.take("<Q", "num_reg_images")
    images: dict[int, Image] = {}
    for k in range(count):
        (iid,) = reader.take("<I", f"image record {k}")
        what = f"image {iid}"
        values = np.array(reader.take("<7d", what))
        (cid,) = reader.take("<I", what)
        name = reader.name(what)
        (num_points,) = reader.take("<Q", what)
        ids = reader.points(num_points, what)["id"]
        if iid in images:
            raise BadInputError(path, what, "duplicate image id")
        images[iid] = Image(
            iid, values[:4], values[4:], cid, name, ids[ids >= 0].astype(np.int64)
        )
    reader.finish()
    return images
