"""Pair criteria on hand-worked examples."""

from __future__ import annotations

import numpy as np
import pytest

from common.data.covisibility import (
    PairBounds,
    axis_angles,
    point_overlap,
    scene_centre,
    select_pairs,
    view_overlap,
)


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_point_overlap_by_hand():
    ids = [np.arange(0, 40), np.arange(20, 60), np.r_[0:10, 50:60], np.zeros(0)]
    ov = point_overlap(ids)
    # 20 shared of 40 and 40; 10 of 40 and 20; 10 of 40 and 20; none without points.
    assert ov[0, 1] == ov[1, 0] == 0.5
    assert ov[0, 2] == 10 / 20 and ov[1, 2] == 10 / 20
    assert ov[3, 0] == 0.0 and ov[3, 3] == 1.0
    # Repeated ids (two key points on one 3D point) count once.
    assert point_overlap([np.array([1, 1, 2]), np.array([1])])[0, 1] == 1.0


def test_axis_angles_and_selection():
    R = np.stack([_rot_y(0), _rot_y(10), _rot_y(50), np.full((3, 3), np.nan)])
    ang = axis_angles(R)
    assert ang[0, 1] == pytest.approx(10) and ang[1, 2] == pytest.approx(40)
    assert ang[0, 2] == pytest.approx(50)
    overlap = np.array(
        [[1, 0.5, 0.2, 0.5], [0.5, 1, 0.95, 0.5], [0.2, 0.95, 1, 0.05], [0.5] * 4]
    )
    pairs = select_pairs(overlap, ang, PairBounds(0.1, 0.9, 5, 40))
    # (0,1): ok; (0,2): 50 deg; (1,2): overlap 0.95; (2,3): overlap 0.05;
    # (0,3), (1,3): unknown angle passes, so the bad pose is reported, not lost.
    assert pairs == [(0, 1), (0, 3), (1, 3)]
    assert select_pairs(overlap, None, PairBounds(0.1, 1.0, 5, 40)) == [
        (0, 1),
        (0, 2),
        (0, 3),
        (1, 2),
        (1, 3),
    ]


def _camera(R, centre):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    return T


def test_scene_centre_of_cameras_looking_at_a_point():
    target = np.array([0.5, -0.2, 3.0])
    centres, axes = [], []
    for deg in (0, 30, -40, 80):
        R = _rot_y(deg)
        axis = R[2]
        centres.append(target - 4.0 * axis)
        axes.append(axis)
    np.testing.assert_allclose(scene_centre(np.array(centres), np.array(axes)), target)


def test_view_overlap_by_hand():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    size = (100, 100)
    # Camera 0 at the origin looks along +z at the centre (0, 0, 2); the image
    # covers x in [-1, 1] at depth 2. Camera 1 is moved by 1 along x: half of
    # camera 0's lattice falls in its image, and vice versa. Camera 2 looks away.
    T = np.stack(
        [
            _camera(np.eye(3), np.zeros(3)),
            _camera(np.eye(3), np.array([1.0, 0, 0])),
            _camera(_rot_y(180), np.array([0, 0, -1.0])),
        ]
    )
    ov = view_overlap(np.stack([K] * 3), T, np.array([size] * 3), np.array([0, 0, 2.0]))
    assert ov[0, 1] == pytest.approx(0.5)
    assert ov[0, 2] == 0.0 and ov[1, 2] == 0.0
    # Seen from 30 degrees around the centre, at the same distance: most of it.
    C = np.array([0, 0, 2.0]) - 2.0 * _rot_y(30)[2]
    T2 = np.stack([T[0], _camera(_rot_y(30), C)])
    ov2 = view_overlap(
        np.stack([K] * 2), T2, np.array([size] * 2), np.array([0, 0, 2.0])
    )
    assert 0.5 < ov2[0, 1] < 1.0
