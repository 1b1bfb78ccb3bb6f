"""Undistortion maps against OpenCV's own (a second implementation of the models)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.data import BadInputError
from common.data.undistort import Undistorter, is_pinhole, pinhole_K, undistort_maps

W, H = 160, 120


def test_opencv_model_matches_cv2_maps():
    fx, fy, cx, cy = 140.0, 138.0, 81.3, 59.1  # COLMAP convention
    k1, k2, p1, p2 = -0.12, 0.03, 1.5e-3, -8e-4
    map_x, map_y = undistort_maps("OPENCV", W, H, [fx, fy, cx, cy, k1, k2, p1, p2])
    K_cv = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    ref_x, ref_y = cv2.initUndistortRectifyMap(
        K_cv, np.array([k1, k2, p1, p2]), None, K_cv, (W, H), cv2.CV_32FC1
    )
    np.testing.assert_allclose(map_x, ref_x, atol=2e-3)
    np.testing.assert_allclose(map_y, ref_y, atol=2e-3)


def test_full_opencv_matches_cv2_rational_model():
    params = [
        150.0,
        150.0,
        80.0,
        60.0,
        -0.2,
        0.05,
        1e-3,
        2e-3,
        0.01,
        0.02,
        -0.01,
        0.005,
    ]
    map_x, map_y = undistort_maps("FULL_OPENCV", W, H, params)
    K_cv = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    dist = np.array(params[4:8] + params[8:12])  # k1 k2 p1 p2 k3 k4 k5 k6
    ref_x, ref_y = cv2.initUndistortRectifyMap(
        K_cv, dist, None, K_cv, (W, H), cv2.CV_32FC1
    )
    np.testing.assert_allclose(map_x, ref_x, atol=2e-3)
    np.testing.assert_allclose(map_y, ref_y, atol=2e-3)


def test_fisheye_matches_cv2_fisheye_maps():
    params = [90.0, 91.0, 80.5, 60.5, 0.05, -0.01, 0.002, -0.001]
    map_x, map_y = undistort_maps("OPENCV_FISHEYE", W, H, params)
    K_cv = np.array([[90.0, 0, 80.0], [0, 91.0, 60.0], [0, 0, 1]])
    ref_x, ref_y = cv2.fisheye.initUndistortRectifyMap(
        K_cv, np.array(params[4:]), np.eye(3), K_cv, (W, H), cv2.CV_32FC1
    )
    np.testing.assert_allclose(map_x, ref_x, atol=2e-3)
    np.testing.assert_allclose(map_y, ref_y, atol=2e-3)


def test_radial_distortion_moves_a_corner_as_worked_by_hand():
    # SIMPLE_RADIAL: x_d = x (1 + k r^2). The corner pixel (0, 0) of the pinhole
    # image is the ray x = (0 - 79.5)/100, y = (0 - 59.5)/100.
    k = 0.1
    map_x, map_y = undistort_maps("SIMPLE_RADIAL", W, H, [100.0, 80.0, 60.0, k])
    x, y = -0.795, -0.595
    s = 1 + k * (x * x + y * y)
    assert map_x[0, 0] == pytest.approx(100 * x * s + 79.5, abs=1e-3)
    assert map_y[0, 0] == pytest.approx(100 * y * s + 59.5, abs=1e-3)
    # The principal point does not move.
    assert map_x[60, 80] == pytest.approx(80.0, abs=1e-3)


def test_pinhole_K_and_pixel_centre():
    K = pinhole_K("SIMPLE_RADIAL", [100.0, 80.0, 60.0, 0.1], "f", "PARAMS")
    np.testing.assert_array_equal(K, [[100, 0, 79.5], [0, 100, 59.5], [0, 0, 1]])
    K = pinhole_K("OPENCV", [100.0, 90.0, 80.0, 60.0, 0, 0, 0, 0], "f", "PARAMS")
    np.testing.assert_array_equal(K, [[100, 0, 79.5], [0, 90, 59.5], [0, 0, 1]])
    with pytest.raises(BadInputError, match="spherical"):
        pinhole_K("EQUIRECTANGULAR", [W, H], "cameras.txt", "MODEL", 3)
    with pytest.raises(BadInputError, match="positive") as e:
        pinhole_K("PINHOLE", [-1.0, 1.0, 2.0, 2.0], "cameras.txt", "PARAMS", 4)
    assert e.value.line == 4


def test_pinhole_images_are_left_alone_and_others_remapped():
    assert is_pinhole("PINHOLE", [1, 1, 1, 1])
    assert is_pinhole("OPENCV", [1, 1, 1, 1, 0, 0, 0, 0])
    assert not is_pinhole("OPENCV", [1, 1, 1, 1, 0, 0, 1e-4, 0])
    assert not is_pinhole("SIMPLE_FISHEYE", [1, 1, 1])  # equidistant, no extras
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), np.uint8)
    undistort = Undistorter()
    assert undistort(image, "OPENCV", [100, 100, 80, 60, 0, 0, 0, 0]) is image
    out = undistort(image, "SIMPLE_RADIAL", [100.0, 80.0, 60.0, 0.0001])
    assert out.shape == image.shape and out is not image
    # A tiny distortion moves pixels by far less than one: nearly the same image.
    assert np.abs(out[10:-10, 10:-10].astype(int) - image[10:-10, 10:-10]).mean() < 5
