"""An epipolar error written out by hand, to check the project's
(``common.metrics``) against a second computation."""

from __future__ import annotations

import numpy as np


def sampson_sq(p0: np.ndarray, p1: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Squared Sampson errors ``(K,)`` of normalised points ``(K, 2)`` under
    ``T_0to1`` ``(4, 4)``, from ``E = [t]x R`` with a unit ``t``."""
    R, t = T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    h0 = np.c_[p0, np.ones(len(p0))]
    h1 = np.c_[p1, np.ones(len(p1))]
    Ex0, Etx1 = h0 @ E.T, h1 @ E
    num = np.einsum("ij,ij->i", h1, Ex0) ** 2
    return num / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2)
