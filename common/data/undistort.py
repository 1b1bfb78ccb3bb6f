"""Lens distortion removed from images: every camera becomes a pinhole ``K``.

Why images and not key points: training samples key points from the network's
heat map over the image it is given, and everything after that (descriptors, the
black box, the reward) sees only pixels and ``K``. An undistorted image makes every
pair pinhole, so nothing downstream needs to know about distortion; undistorting
key points instead would carry a camera model through sampling, the estimators and
the evaluator.

How: the output image has the input's size and the pinhole part of the camera
(``fx, fy, cx, cy``; ``f`` for both axes in single-focal models). Each output pixel
is cast as a ray through that ``K`` and projected by the source camera's own model,
COLMAP's ``Camera.img_from_cam`` through pycolmap, so every COLMAP model (radial,
OpenCV, fisheye, FOV, thin prism, division, EUCM) is handled exactly as COLMAP
defines it; ``cv2.remap`` then samples the source bilinearly. Rays that fall
outside the source image are black. For fisheye lenses keeping the focal length
crops the periphery (what a pinhole of the same focal length would see), which is
the price of a pinhole image. Spherical cameras (``EQUIRECTANGULAR``) are rejected.

Pixel convention: COLMAP puts the top-left pixel's centre at ``(0.5, 0.5)``,
OpenCV (and this project's ``K``) at ``(0, 0)``: the returned ``K`` has
``cx - 0.5, cy - 0.5`` and the maps convert between the two.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.data.errors import BadInputError

#: Models whose first parameter is one focal length for both axes.
SINGLE_FOCAL = {
    "SIMPLE_PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "SIMPLE_DIVISION",
    "SIMPLE_FISHEYE",
}
#: Models that are pinholes once their distortion parameters (all but the focal
#: lengths and the principal point) are zero.
PINHOLE_WHEN_ZERO = {
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "FULL_OPENCV",
    "SIMPLE_DIVISION",
    "DIVISION",
}
SPHERICAL = {"EQUIRECTANGULAR"}


def pinhole_K(model: str, params, file: str | Path, field: str, line=None):
    """The OpenCV-convention pinhole ``K`` ``(3, 3)`` of a COLMAP camera."""
    params = np.asarray(params, dtype=np.float64)
    if model in SPHERICAL:
        raise BadInputError(
            file, field, f"{model} is a spherical camera, not supported", line
        )
    if model in SINGLE_FOCAL:
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params[:4]
    if not (fx > 0 and fy > 0):
        raise BadInputError(
            file, field, f"focal length must be positive: {fx}, {fy}", line
        )
    return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


def is_pinhole(model: str, params) -> bool:
    params = np.asarray(params, dtype=np.float64)
    n_pinhole = 3 if model in SINGLE_FOCAL else 4
    return model in PINHOLE_WHEN_ZERO and not np.any(params[n_pinhole:])


def undistort_maps(
    model: str, width: int, height: int, params
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps ``(H, W)`` float32: for each pixel of the pinhole image,
    where to sample the source (OpenCV pixel coordinates)."""
    import pycolmap

    K = pinhole_K(model, params, "camera", "PARAMS")
    camera = pycolmap.Camera.create_from_model_name(
        0, model, float(K[0, 0]), int(width), int(height)
    )
    camera.params = np.asarray(params, dtype=np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height))
    rays = np.stack(
        [(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1]], axis=1
    )
    rays = np.c_[rays, np.ones(len(rays))]  # (H W, 3)
    source = np.asarray(camera.img_from_cam(rays, False), dtype=np.float64)
    bad = ~np.all(np.isfinite(source), axis=1)
    source[bad] = -1e6  # outside: black
    source = (source - 0.5).reshape(height, width, 2)  # COLMAP -> OpenCV pixels
    return source[..., 0].astype(np.float32), source[..., 1].astype(np.float32)


class Undistorter:
    """Undistorts images of cameras ``(model, width, height, params)``, keeping
    the maps of each camera it has seen (one per camera of a scene)."""

    def __init__(self) -> None:
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, image: np.ndarray, model: str, params) -> np.ndarray:
        if is_pinhole(model, params):
            return image
        height, width = image.shape[:2]
        key = (model, width, height, tuple(np.asarray(params, float).tolist()))
        if key not in self._maps:
            self._maps[key] = undistort_maps(model, width, height, params)
        map_x, map_y = self._maps[key]
        return cv2.remap(
            image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )

    def __getstate__(self):  # maps are rebuilt where the dataset is unpickled
        return {"_maps": {}}
