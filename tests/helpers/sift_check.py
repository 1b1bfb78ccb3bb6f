"""An independent check of ground-truth poses: OpenCV SIFT, ratio test, 5-point RANSAC.

Nothing here uses the project's geometry code: normalisation is cv2.undistortPoints,
rotation angles come from cv2.Rodrigues and the Sampson distance is computed in
pixels from the fundamental matrix.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np

_features: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def sift(image: np.ndarray, nfeatures: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Key points ``(N, 2)`` and descriptors ``(N, 128)``, cached by image content."""
    key = hashlib.sha1(image.tobytes()).hexdigest() + str(image.shape)
    if key not in _features:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        kps, desc = cv2.SIFT_create(nfeatures=nfeatures).detectAndCompute(gray, None)
        pts = np.array([kp.pt for kp in kps], np.float64).reshape(-1, 2)
        _features[key] = (pts, desc)
    return _features[key]


def match(image0, image1, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test SIFT matches: pixel coordinates ``(K, 2)`` in both images."""
    pts0, desc0 = sift(image0)
    pts1, desc1 = sift(image1)
    if desc0 is None or desc1 is None or len(desc0) < 2 or len(desc1) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc0, desc1, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    idx0 = np.array([m.queryIdx for m in good], int)
    idx1 = np.array([m.trainIdx for m in good], int)
    return pts0[idx0], pts1[idx1]


def rotation_error_deg(R: np.ndarray, R_gt: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(R @ R_gt.T)[0])))


def fundamental(K0, K1, T_0to1) -> np.ndarray:
    """``F`` with ``p1^T F p0 = 0`` in pixels, from ``E = [t]_x R``."""
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)


def sampson_px(p0: np.ndarray, p1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Sampson distance ``(K,)`` in pixels of pixel correspondences to ``F``."""
    x0 = np.c_[p0, np.ones(len(p0))]
    x1 = np.c_[p1, np.ones(len(p1))]
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1)
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.abs(num) / np.sqrt(den)


def check_pair(pair, threshold_px: float = 1.0, method: int = cv2.USAC_DEFAULT):
    """``(rotation error in degrees, Sampson distances in pixels, inliers0, inliers1)``.

    The last two are the pixel coordinates ``(K, 2)`` of the RANSAC inliers.

    The default method is OpenCV's LO-RANSAC: OpenCV 5.1's plain ``cv2.RANSAC``
    essential-matrix solver asserts in ``solvePoly`` on many real pairs (about one
    in six here). A failure scores 180 degrees and no distances (never skipped).
    """
    p0, p1 = match(pair.image0, pair.image1)
    if len(p0) < 5:
        return 180.0, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
    n0 = cv2.undistortPoints(p0.reshape(-1, 1, 2), pair.K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(p1.reshape(-1, 1, 2), pair.K1, None).reshape(-1, 2)
    focal = np.mean([pair.K0[0, 0], pair.K0[1, 1], pair.K1[0, 0], pair.K1[1, 1]])
    cv2.setRNGSeed(0)  # repeatable
    try:
        E, mask = cv2.findEssentialMat(
            n0, n1, np.eye(3), method, 0.999, threshold_px / focal
        )
        if E is None or E.shape[0] < 3:
            return 180.0, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
        _, R, _, mask = cv2.recoverPose(E[:3], n0, n1, np.eye(3), mask=mask.copy())
    except cv2.error:
        return 180.0, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
    inl = mask.ravel() > 0
    F = fundamental(pair.K0, pair.K1, pair.T_0to1)
    p0, p1 = p0[inl], p1[inl]
    return rotation_error_deg(R, pair.R), sampson_px(p0, p1, F), p0, p1
