"""Two-view test scenes with known pose and the black-box tasks and results built
from them, shared by the estimator, worker, pool and metrics tests."""

from __future__ import annotations

import cv2
import numpy as np

from common.geometry import essential_from_pose, normalize_points
from common.types import RolloutResult, RolloutTask

#: The estimators every robust-estimation test runs (NG-RANSAC has its own).
ESTIMATORS = ["opencv-ransac", "opencv-magsac", "poselib"]
#: The image of :func:`make_scene`.
WIDTH, HEIGHT = 1024, 768
#: The camera and image of :func:`synthetic_matches` (NG-RANSAC's tests).
GUIDED_WIDTH, GUIDED_HEIGHT = 640, 480
GUIDED_INTRINSICS = np.array([[520.0, 0, 320], [0, 520.0, 240], [0, 0, 1]])


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))[0]


def visible_points(
    rng: np.random.Generator,
    num: int,
    K0: np.ndarray,
    K1: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth: tuple[float, float],
    size: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """``num`` exact correspondences ``(num, 2)`` of both cameras: a uniform pixel of
    image 0 at a uniform depth in ``depth``, kept when it lies in front of camera 1
    and inside its ``size = (W, H)`` image (``x1 = R x0 + t``)."""
    W, H = size
    kpts0, kpts1 = [], []
    while len(kpts0) < num:
        x = rng.uniform([0, 0], [W, H])
        X0 = np.linalg.solve(K0, [x[0], x[1], 1.0]) * rng.uniform(*depth)
        X1 = R @ X0 + t
        p1 = K1 @ X1
        p1 = p1[:2] / p1[2]
        if X1[2] > 0.5 and 0 <= p1[0] < W and 0 <= p1[1] < H:
            kpts0.append(x)
            kpts1.append(p1)
    return np.array(kpts0).reshape(-1, 2), np.array(kpts1).reshape(-1, 2)


def make_scene(
    num: int = 300,
    outlier_frac: float = 0.3,
    noise_px: float = 0.5,
    seed: int = 0,
) -> dict:
    """Pixel correspondences of random 3D points seen by two cameras.

    Camera 1 is rotated by 12 degrees and displaced by a baseline of 1.6 (points at
    depth 2..6 in a 1024x768 image with focal length 800). The first
    ``round(outlier_frac * num)`` matches are outliers: uniform pixels in image 1 at
    least 10 px from the true epipolar line (checked in pixels with the fundamental
    matrix, independently of Sampson errors).
    Returns kpts0, kpts1 ``(K, 2)``, K0, K1, T_0to1 ``(4, 4)``, inlier ``(K,)``.
    """
    rng = np.random.default_rng(seed)
    K0 = np.array([[800.0, 0, 512], [0, 800.0, 384], [0, 0, 1]])
    K1 = np.array([[840.0, 0, 522], [0, 832.0, 379], [0, 0, 1]])
    R = rotation([0.3, 1.0, 0.2], 12.0)
    t = np.array([1.5, 0.2, 0.5])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    F = np.linalg.inv(K1).T @ essential_from_pose(R, t) @ np.linalg.inv(K0)
    kpts0, kpts1 = visible_points(rng, num, K0, K1, R, t, (2.0, 6.0), (WIDTH, HEIGHT))
    kpts0 += rng.normal(0, noise_px, kpts0.shape)
    kpts1 += rng.normal(0, noise_px, kpts1.shape)
    n_out = int(round(outlier_frac * num))
    for i in range(n_out):
        line = F @ [kpts0[i, 0], kpts0[i, 1], 1.0]
        while True:
            p = rng.uniform([0, 0], [WIDTH, HEIGHT])
            if abs(line @ [p[0], p[1], 1.0]) / np.hypot(line[0], line[1]) > 10:
                kpts1[i] = p
                break
    inlier = np.arange(num) >= n_out
    return dict(kpts0=kpts0, kpts1=kpts1, K0=K0, K1=K1, T_0to1=T, inlier=inlier)


def synthetic_matches(num: int, outlier_frac: float, seed: int, noise_px=0.5):
    """Normalised correspondences of random 3D points seen by two cameras.

    A random pose per seed (rotation about 10 degrees, unit baseline mostly
    sideways, points at depth 4..12), 0.5 px noise through ``GUIDED_INTRINSICS``;
    outliers are uniform pixels in both images. Returns pts0, pts1 ``(K, 2)``, R,
    t, and the ground-truth inlier mask ``(K,)``, shuffled.
    """
    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(rng.normal(0.0, 0.1, 3))[0]
    t = rng.normal(0.0, 1.0, 3) * [1.0, 1.0, 0.3]
    t /= np.linalg.norm(t)
    n_in = num - int(round(outlier_frac * num))
    K, size = GUIDED_INTRINSICS, (GUIDED_WIDTH, GUIDED_HEIGHT)
    kpts0, kpts1 = visible_points(rng, n_in, K, K, R, t, (4.0, 12.0), size)
    kpts0 = kpts0 + rng.normal(0, noise_px, (n_in, 2))
    kpts1 = kpts1 + rng.normal(0, noise_px, (n_in, 2))
    out0 = rng.uniform([0, 0], [GUIDED_WIDTH, GUIDED_HEIGHT], (num - n_in, 2))
    out1 = rng.uniform([0, 0], [GUIDED_WIDTH, GUIDED_HEIGHT], (num - n_in, 2))
    perm = rng.permutation(num)
    pts0 = normalize_points(np.vstack([kpts0, out0])[perm], GUIDED_INTRINSICS)
    pts1 = normalize_points(np.vstack([kpts1, out1])[perm], GUIDED_INTRINSICS)
    inlier = (np.arange(num) < n_in)[perm]
    return pts0, pts1, R, t, inlier


def task_from(scene: dict, seed: int = 0, **kw) -> RolloutTask:
    args = dict(
        pair_id=3,
        run_id=7,
        kpts0=scene["kpts0"],
        kpts1=scene["kpts1"],
        K0=scene["K0"],
        K1=scene["K1"],
        T_0to1=scene["T_0to1"],
        policy_version=11,
        seed=seed,
    )
    args.update(kw)
    return RolloutTask(**args)


def result(loss: float, err: float, failed: bool = False, reason: str = ""):
    return RolloutResult(
        pair_id=0,
        run_id=0,
        loss=loss,
        err_R=err,
        err_t=err / 2,
        failed=failed,
        reason=reason,
        num_inliers=10,
        inliers=np.zeros(0, bool),
        gt_inlier_ratio=0.5,
        policy_version=0,
        time_s=0.1,
    )
