"""read_image, validation of K and poses, resize_pair's K scaling.

Pixel convention throughout: OpenCV's, the one of key points (pixel indices): the
centre of pixel (row i, col j) is the point (j, i)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.data import (
    BadInputError,
    read_image,
    resize_images,
    resize_pair,
    validate_calibration,
    validate_pose,
)
from common.types import Pair

K = np.array([[500.0, 0.0, 310.0], [0.0, 480.0, 245.0], [0.0, 0.0, 1.0]])


def _blob_image(H: int, W: int, centre: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blob in continuous coordinates (pixel (i, j) = point (j, i))."""
    jj, ii = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    r2 = (jj - centre[0]) ** 2 + (ii - centre[1]) ** 2
    return (255 * np.exp(-r2 / (2 * sigma**2))).astype(np.float32)


def _centroid(image: np.ndarray) -> np.ndarray:
    H, W = image.shape[:2]
    jj, ii = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    w = image.astype(np.float64)
    return np.array([(w * jj).sum() / w.sum(), (w * ii).sum() / w.sum()])


@pytest.mark.parametrize("max_dim", [400, 333, 97])
def test_resized_K_projects_onto_the_resized_image(max_dim):
    H, W = 480, 640
    X = np.array([0.4, -0.3, 2.0])  # a 3D point seen by the camera
    p = K @ X
    p = p[:2] / p[2]
    image = _blob_image(H, W, p, sigma=6.0)
    np.testing.assert_allclose(_centroid(image), p, atol=1e-3)
    small, K_small = resize_pair(image, K, max_dim)
    assert max(small.shape[:2]) == max_dim
    q = K_small @ X
    np.testing.assert_allclose(_centroid(small), q[:2] / q[2], atol=0.05)
    assert K_small[0, 1] == 0 and np.array_equal(K_small[2], [0, 0, 1])


def test_resize_keeps_aspect_and_never_upscales():
    image = np.zeros((100, 301, 3), np.uint8)
    same, K_same = resize_pair(image, K, None)
    assert same is image and K_same is K
    same, K_same = resize_pair(image, K, 500)
    assert same.shape == image.shape and np.array_equal(K_same, K)
    small, K_small = resize_pair(image, K, 150)
    assert small.shape == (50, 150, 3)
    sx, sy = 150 / 301, 50 / 100
    np.testing.assert_allclose(K_small[0], [500 * sx, 0, sx * (310 + 0.5) - 0.5])
    np.testing.assert_allclose(K_small[1], [0, 480 * sy, sy * (245 + 0.5) - 0.5])
    with pytest.raises(ValueError):
        resize_pair(image, K, 0)


def test_resize_images_resizes_both_sides():
    pair = Pair(
        np.zeros((200, 100, 3), np.uint8),
        np.zeros((50, 80, 3), np.uint8),
        K.copy(),
        K.copy(),
        np.eye(4),
    )
    out = resize_images(pair, 100)
    assert out.image0.shape == (100, 50, 3) and out.image1.shape == (50, 80, 3)
    half = [[250.0, 0.0, 0.5 * 310.5 - 0.5], [0.0, 240.0, 0.5 * 245.5 - 0.5]]
    np.testing.assert_allclose(out.K0[:2], half)
    np.testing.assert_array_equal(out.K1, K)
    assert resize_images(pair, None) is pair


def test_read_image_rgb_and_errors(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV's order
    cv2.imwrite(str(tmp_path / "blue.png"), bgr)
    rgb = read_image(tmp_path / "blue.png")
    assert rgb.shape == (4, 5, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 200]
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((3, 3), 7, np.uint8))
    assert read_image(tmp_path / "grey.png").shape == (3, 3, 3)
    with pytest.raises(BadInputError) as e:
        read_image(tmp_path / "missing.png")
    assert e.value.field == "image" and e.value.file.endswith("missing.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(BadInputError) as e:
        read_image(tmp_path / "bad.png")
    assert e.value.field == "image" and "bad.png" in str(e.value)


@pytest.mark.parametrize(
    "value, reason",
    [
        (np.eye(2), "3x3"),
        ([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]], "non-finite"),
        ([[0.0, 0, 1], [0, 1, 1], [0, 0, 1]], "singular"),
        ([[1e-14, 0, 1], [0, 1, 1], [0, 0, 1]], "singular"),
        ([[-500.0, 0, 1], [0, 500, 1], [0, 0, 1]], "positive"),
        ([[500.0, 0, 1], [0, 500, 1], [0, 0, 2]], "last row"),
        ([["a", 0, 1], [0, 500, 1], [0, 0, 1]], "numeric"),
    ],
)
def test_validate_calibration_rejects(value, reason):
    with pytest.raises(BadInputError) as e:
        validate_calibration(value, "cam.h5", "K")
    assert e.value.file == "cam.h5" and e.value.field == "K"
    assert reason in e.value.reason
    assert str(e.value).startswith("cam.h5: field K: ")


def test_validate_calibration_accepts_flat_and_matrix():
    np.testing.assert_array_equal(validate_calibration(K.ravel(), "f", "K0"), K)
    assert validate_calibration(K.tolist(), "f", "K0").dtype == np.float64


def test_validate_pose():
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, 2.0, 3.0]
    # R is handed back as the nearest exact rotation: equal up to rounding here.
    np.testing.assert_allclose(validate_pose(T, "f"), T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(validate_pose(T[:3], "f"), T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(validate_pose(T.ravel(), "f"), T, rtol=0, atol=1e-12)
    bad = []
    scaled = T.copy()
    scaled[:3, :3] *= 2
    bad.append((scaled, "rotation"))
    mirrored = T.copy()
    mirrored[:3, 0] *= -1  # orthonormal but det -1
    bad.append((mirrored, "rotation"))
    nan_t = T.copy()
    nan_t[1, 3] = np.inf
    bad.append((nan_t, "non-finite"))
    zero_t = T.copy()
    zero_t[:3, 3] = 0
    bad.append((zero_t, "zero translation"))
    last = T.copy()
    last[3, 0] = 1
    bad.append((last, "last row"))
    bad.append((np.eye(3), "shape"))
    for value, reason in bad:
        with pytest.raises(BadInputError) as e:
            validate_pose(value, "pairs.txt", "T_0to1")
        assert e.value.field == "T_0to1" and e.value.file == "pairs.txt"
        assert reason in e.value.reason, (reason, e.value.reason)


def test_bad_input_error_pickles():
    import pickle

    err = BadInputError("a/b.h5", "K", "singular matrix", line=3)
    copy = pickle.loads(pickle.dumps(err))
    assert (copy.file, copy.field, copy.line, str(copy)) == (
        "a/b.h5",
        "K",
        3,
        "a/b.h5:3: field K: singular matrix",
    )
    assert isinstance(copy, ValueError)


def test_resize_keeps_the_principal_point_on_the_same_scene_point_by_hand():
    """8x8 halved to 4x4: the image centre is pixel 3.5 before and 1.5 after
    (pixel centres at integers: x' = s (x + 0.5) - 0.5), not s * 3.5 = 1.75."""
    image = np.zeros((8, 8, 3), np.uint8)
    K8 = np.array([[10.0, 0.0, 3.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]])
    small, K4 = resize_pair(image, K8, 4)
    assert small.shape == (4, 4, 3)
    np.testing.assert_allclose(K4, [[5.0, 0, 1.5], [0, 5.0, 1.5], [0, 0, 1]])
    # Pixel 0 of the small image covers source pixels 0 and 1: its centre, 0,
    # is source point 0.5. resize_pair with K = I returns that map.
    _, A = resize_pair(image, np.eye(3), 4)
    np.testing.assert_allclose(A @ [0.5, 0.5, 1.0], [0.0, 0.0, 1.0])
