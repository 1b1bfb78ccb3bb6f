"""Pair selection from poses and structure: overlap and viewing angle.

Overlap (the MegaDepth recipe of D2-Net's ``preprocess_scene.py``): the 3D points
two images both observe, divided by the number observed by the image that sees
fewer, ``|P_i & P_j| / min(|P_i|, |P_j|)``; 1 when one view's points are all in the
other's. Viewing angle: the angle between the two optical axes. A pair is kept
when both lie in their closed intervals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PairBounds:
    """Closed intervals of the pair criteria (overlap as a fraction, angles in
    degrees between the optical axes)."""

    min_overlap: float = 0.1
    max_overlap: float = 0.9
    min_angle: float = 5.0
    max_angle: float = 40.0


def point_overlap(point_ids: list[np.ndarray]) -> np.ndarray:
    """Overlap ``(N, N)`` of images observing the 3D point ids ``point_ids[i]``
    (diagonal 1; 0 for an image without points)."""
    sets = [np.unique(np.asarray(p, dtype=np.int64)) for p in point_ids]
    n = len(sets)
    out = np.eye(n)
    for i in range(n):
        for j in range(i + 1, n):
            smaller = min(len(sets[i]), len(sets[j]))
            if smaller:
                shared = len(np.intersect1d(sets[i], sets[j], assume_unique=True))
                out[i, j] = out[j, i] = shared / smaller
    return out


def optical_axes(R_world_to_cam: np.ndarray) -> np.ndarray:
    """World directions ``(N, 3)`` of the cameras' +z axes (OpenCV: looking)."""
    return np.asarray(R_world_to_cam)[:, 2, :]  # third row of R = R^T e_z


def axis_angles(R_world_to_cam: np.ndarray) -> np.ndarray:
    """Angles in degrees ``(N, N)`` between the optical axes of ``(N, 3, 3)``
    world-to-camera rotations."""
    z = optical_axes(R_world_to_cam)
    return np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))


def select_pairs(
    overlap: np.ndarray, angle: np.ndarray | None, bounds: PairBounds
) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``, with overlap and (when ``angle`` is given)
    viewing angle inside the closed bounds. A NaN angle (unknown pose) passes, so
    the pair's reader reports the bad pose instead of the pair vanishing."""
    n = len(overlap)
    i, j = np.triu_indices(n, k=1)
    keep = (overlap[i, j] >= bounds.min_overlap) & (overlap[i, j] <= bounds.max_overlap)
    if angle is not None:
        a = angle[i, j]
        keep &= np.isnan(a) | ((a >= bounds.min_angle) & (a <= bounds.max_angle))
    return [(int(a), int(b)) for a, b in zip(i[keep], j[keep], strict=True)]


def scene_centre(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The point ``(3,)`` nearest to all optical axes (least squares), where an
    object-centric capture looks; ``centres`` and ``axes`` ``(N, 3)``."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, axes, strict=True):
        P = np.eye(3) - np.outer(d, d)  # projects onto the plane normal to the axis
        A += P
        b += P @ c
    return np.linalg.lstsq(A, b, rcond=None)[0]


def view_overlap(
    K: np.ndarray,
    T_world_to_cam: np.ndarray,
    sizes: np.ndarray,
    centre: np.ndarray,
    grid: int = 16,
) -> np.ndarray:
    """Overlap ``(N, N)`` of views without 3D points: a ``grid x grid`` lattice of
    image i's pixels is lifted to the fronto-parallel plane through ``centre``
    (depth of the centre in camera i) and projected into image j; ``f_ij`` is the
    share that lands inside image j in front of it, and the overlap is
    ``max(f_ij, f_ji)``, which is what the point overlap measures (shared points
    over the smaller view). A camera with the centre behind it overlaps nothing,
    and so does a camera behind the plane of the other (it would see the back of
    what the other sees).

    ``K`` ``(N, 3, 3)``, ``T_world_to_cam`` ``(N, 4, 4)``, ``sizes`` ``(N, 2)`` as
    ``(W, H)``.
    """
    n = len(K)
    frac = np.eye(n)
    for i in range(n):
        W, H = sizes[i]
        depth = (T_world_to_cam[i, :3, :3] @ centre + T_world_to_cam[i, :3, 3])[2]
        if not depth > 0:
            frac[i] = 0.0
            continue
        u, v = np.meshgrid(
            (np.arange(grid) + 0.5) * W / grid, (np.arange(grid) + 0.5) * H / grid
        )
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # (3, G G)
        X_cam = depth * (np.linalg.inv(K[i]) @ pix)
        T_cam_to_world = np.linalg.inv(T_world_to_cam[i])
        X = T_cam_to_world[:3, :3] @ X_cam + T_cam_to_world[:3, 3:]
        normal = T_world_to_cam[i, 2, :3]  # camera i's axis, the plane's normal
        plane_offset = normal @ X[:, 0]
        for j in range(n):
            if j == i:
                continue
            centre_j = -T_world_to_cam[j, :3, :3].T @ T_world_to_cam[j, :3, 3]
            if normal @ centre_j >= plane_offset:
                continue  # camera j is behind the plane: it sees the back of it
            Xj = T_world_to_cam[j, :3, :3] @ X + T_world_to_cam[j, :3, 3:]
            front = Xj[2] > 1e-9
            p = K[j] @ Xj
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = p[0] / p[2], p[1] / p[2]
            Wj, Hj = sizes[j]
            inside = front & (x >= -0.5) & (x < Wj - 0.5) & (y >= -0.5) & (y < Hj - 0.5)
            frac[i, j] = inside.mean()
    return np.maximum(frac, frac.T)
