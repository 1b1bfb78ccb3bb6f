"""Image reading, calibration and pose validation, resizing with consistent K.

Pixel convention for resizing: OpenCV's, the one of key points (pixel indices): the
centre of pixel ``(row i, col j)`` is the point ``(j, i)``, so the top-left pixel's
centre is ``(0, 0)``. Resizing a ``W x H`` image to ``W' x H'`` (``sx = W'/W``,
``sy = H'/H`` exactly) maps a point ``x`` to ``sx (x + 0.5) - 0.5`` (and likewise
in y): the image's corners stay the corners. :func:`pixel_centre_map` is that map
as a matrix ``A`` and ``K' = A K``; every stage that resizes (training, evaluation,
homographies, SfM) goes through :func:`resize_pair`, so they all agree. (Scaling K
by ``diag(sx, sy, 1)`` would shift the principal point by ``0.5 (1 - s)`` pixels.)
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from common.data.errors import BadInputError
from common.geometry import is_rotation, nearest_rotation
from common.types import Pair


def read_image(path: str | Path) -> np.ndarray:
    """RGB ``uint8`` image ``(H, W, 3)``; missing or unreadable -> BadInputError."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(path, "image", "file not found")
    # imdecode on the bytes instead of imread: it never prints warnings and handles
    # non-ASCII paths.
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None or image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
        raise BadInputError(path, "image", "not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def validate_calibration(K, file: str | Path, field: str = "K") -> np.ndarray:
    """``K`` as a float64 ``(3, 3)`` after checking it is a usable pinhole matrix.

    Finite, shape 3x3, last row ``(0, 0, 1)``, positive focal lengths, non-singular.
    """
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInputError(file, field, "not numeric") from None
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise BadInputError(file, field, f"expected a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise BadInputError(file, field, "non-finite value")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6):
        raise BadInputError(file, field, f"last row must be (0, 0, 1), got {K[2]}")
    if K[0, 0] == 0.0 or K[1, 1] == 0.0 or np.linalg.cond(K) > 1e12:
        raise BadInputError(file, field, "singular matrix")
    if K[0, 0] < 0.0 or K[1, 1] < 0.0:
        raise BadInputError(file, field, "focal length must be positive")
    return K


def validate_pose(T_0to1, file: str | Path, field: str = "T_0to1") -> np.ndarray:
    """``T_0to1`` as float64 ``(4, 4)``, given ``(4, 4)``, ``(3, 4)`` or 12/16 values.

    ``R`` must be a rotation (``common.geometry.is_rotation``), ``t`` finite and not
    zero: without a baseline the essential matrix, hence the pose error, is undefined.
    """
    try:
        T = np.asarray(T_0to1, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInputError(file, field, "not numeric") from None
    if T.size in (12, 16) and T.ndim <= 2:
        T = T.reshape(-1, 4)
    if T.shape not in ((3, 4), (4, 4)):
        raise BadInputError(file, field, f"expected 4x4 or 3x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise BadInputError(file, field, "non-finite value")
    if T.shape == (4, 4) and not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise BadInputError(file, field, f"last row must be (0, 0, 0, 1), got {T[3]}")
    if not is_rotation(T[:3, :3]):
        raise BadInputError(file, field, "R is not a rotation matrix")
    if np.linalg.norm(T[:3, 3]) < 1e-12:
        raise BadInputError(file, field, "zero translation (no baseline)")
    out = np.eye(4)
    # Ground truth stored in text (TUM's is orthonormal to only ~4e-4) would put a
    # floor of about 1 degree under every rotation error measured by arccos of the
    # trace: use the nearest exact rotation.
    out[:3, :3] = nearest_rotation(T[:3, :3])
    out[:3, 3] = T[:3, 3]
    return out


def pixel_centre_map(sx: float, sy: float) -> np.ndarray:
    """``(3, 3)`` map of pixel coordinates under a resize by ``(sx, sy)``:
    ``x -> sx (x + 0.5) - 0.5``, ``y -> sy (y + 0.5) - 0.5`` (module docstring)."""
    return np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1.0]])


def resize_pair(
    image: np.ndarray, K: np.ndarray, max_image_dim: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Downscale so the longer side is at most ``max_image_dim``, with K mapped.

    Never upscales; None leaves both unchanged. Returns the image and
    ``A K`` with ``A`` from :func:`pixel_centre_map` (pass ``K = I`` for ``A``
    itself, e.g. to map homographies or key points).
    """
    if max_image_dim is None:
        return image, K
    if max_image_dim < 1:
        raise ValueError(f"max_image_dim must be positive, got {max_image_dim}")
    H, W = image.shape[:2]
    s = max_image_dim / max(H, W)
    if s >= 1.0:
        return image, K
    W_new, H_new = max(1, round(W * s)), max(1, round(H * s))
    # INTER_AREA averages the covered source area: no aliasing when shrinking.
    resized = cv2.resize(image, (W_new, H_new), interpolation=cv2.INTER_AREA)
    # Per-axis factors from the rounded size keep K exact for the actual image.
    A = pixel_centre_map(W_new / W, H_new / H)
    return resized, A @ np.asarray(K, dtype=np.float64)


def resize_images(pair: Pair, max_image_dim: int | None) -> Pair:
    """A pair with both images resized by :func:`resize_pair` (pose unchanged)."""
    if max_image_dim is None:
        return pair
    image0, K0 = resize_pair(pair.image0, pair.K0, max_image_dim)
    image1, K1 = resize_pair(pair.image1, pair.K1, max_image_dim)
    return replace(pair, image0=image0, image1=image1, K0=K0, K1=K1)
