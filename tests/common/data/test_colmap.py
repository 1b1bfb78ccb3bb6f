"""COLMAP reader on the shared room model: pairs, poses and K against pycolmap's
reader, and SIFT + RANSAC against the ground truth."""

from __future__ import annotations

import itertools
import pickle
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from common.data import BadInputError, ColmapDataset, PairBounds
from tests.helpers.colmap_files import (
    tiny_scene,
    write_binary,
    write_images,
    write_text,
)
from tests.helpers.sift_check import check_pair

ROOM = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "train" / "room"
# The pairs the data README checked, with eR 0.24, 0.09, 0.43, 0.16, 0.13 degrees.
README_PAIRS = ["0001-0013", "0006-0014", "0012-0015", "0020-0025", "0032-0035"]


@pytest.fixture(scope="module")
def room() -> ColmapDataset:
    return ColmapDataset(ROOM, max_image_dim=1024)


def test_pairs_are_those_enumerated_from_pycolmap(room):
    """Overlap and angle recomputed from pycolmap's reading of the model."""
    rec = pycolmap.Reconstruction(str(ROOM / "sparse" / "0"))
    images = sorted(rec.images.values(), key=lambda im: im.name)
    points = [{p.point3D_id for p in im.points2D if p.has_point3D()} for im in images]
    axes = [im.viewing_direction() for im in images]
    expected = []
    for (i, a), (j, b) in itertools.combinations(enumerate(images), 2):
        overlap = len(points[i] & points[j]) / min(len(points[i]), len(points[j]))
        angle = np.degrees(np.arccos(np.clip(axes[i] @ axes[j], -1, 1)))
        if 0.1 <= overlap <= 0.9 and 5 <= angle <= 40:
            expected.append(f"{a.name[:-4]}-{b.name[:-4]}")
    names = [room.pair_name(k) for k in range(len(room))]
    assert names == expected
    assert len(room) == 239
    assert set(README_PAIRS) <= set(names)


def test_pose_and_K_agree_with_pycolmap(room):
    rec = pycolmap.Reconstruction(str(ROOM / "sparse" / "0"))
    by_name = {im.name: im for im in rec.images.values()}
    pair = room[7]
    i, j = room.pairs[7]
    a, b = by_name[room.images[i].name], by_name[room.images[j].name]
    T = np.eye(4)
    T[:3] = (b.cam_from_world() * a.cam_from_world().inverse()).matrix()
    np.testing.assert_allclose(pair.T_0to1, T, atol=1e-9)
    fx, fy, cx, cy = rec.cameras[1].params[:4]
    sx, sy = 1024 / 1920, 576 / 1080  # resized by common.data.io.resize_pair
    # Pixel centres at integers: x' = s (x + 0.5) - 0.5, and COLMAP's centres are
    # at +0.5, so c' = s (c_colmap - 0.5 + 0.5) - 0.5 = s c_colmap - 0.5.
    A = np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]])
    np.testing.assert_allclose(
        pair.K0, A @ [[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]]
    )
    np.testing.assert_allclose(pair.K0[:2, 2], [sx * cx - 0.5, sy * cy - 0.5])
    assert pair.image0.shape == (576, 1024, 3) and pair.scene == "room"


def test_ground_truth_agrees_with_sift_ransac(room):
    """README pairs at 1024 px (measured eR 0.02, 0.02, 0.06, 0.08, 0.27 degrees)."""
    names = [room.pair_name(k) for k in range(len(room))]
    errors = [check_pair(room[names.index(n)])[0] for n in README_PAIRS]
    assert np.median(errors) < 0.5, errors
    assert max(errors) < 1.0, errors


def _tiny(tmp_path, binary: bool) -> Path:
    cameras, images = tiny_scene()
    writer = write_binary if binary else write_text
    writer(tmp_path / "sparse" / "0", cameras, images)
    write_images(tmp_path / "images", cameras, images)
    return tmp_path


@pytest.mark.parametrize("binary", [False, True])
def test_tiny_model_text_and_binary_give_the_same_pairs(tmp_path, binary):
    ds = ColmapDataset(_tiny(tmp_path, binary), PairBounds(0.0, 1.0, 0.0, 180.0))
    assert ds.model.binary == binary
    assert [ds.pair_name(k) for k in range(len(ds))] == [
        "im1-im2",
        "im1-im3",
        "im2-im3",
    ]
    np.testing.assert_allclose(ds.overlap[0], [1, 0.5, 1.0])
    assert ds.overlap[1, 2] == 0.5
    assert ds.angles[0, 2] == pytest.approx(30)
    pair = ds[1]  # im1 (OPENCV) - im3 (SIMPLE_RADIAL, f 49, c 32 24)
    np.testing.assert_allclose(pair.K1, [[49, 0, 31.5], [0, 49, 23.5], [0, 0, 1]])
    assert pair.image0.shape == (48, 64, 3)
    # The overlap bound alone: 0.5 < 0.6 drops im1-im2 and im2-im3.
    ds = ColmapDataset(tmp_path, PairBounds(0.6, 1.0, 0.0, 180.0))
    assert [ds.pair_name(k) for k in range(len(ds))] == ["im1-im3"]
    # The angle bound alone: 12 and 18 degrees pass, 30 does not.
    ds = ColmapDataset(tmp_path, PairBounds(0.0, 1.0, 10.0, 20.0))
    assert [ds.pair_name(k) for k in range(len(ds))] == ["im1-im2", "im2-im3"]


def test_bad_record_costs_its_pairs_only(tmp_path):
    root = _tiny(tmp_path, False)
    lines = (root / "sparse/0/cameras.txt").read_text().splitlines()
    lines[3] = lines[3].replace(" 49.0 ", " -49.0 ")  # camera 7: negative focal
    (root / "sparse/0/cameras.txt").write_text("\n".join(lines) + "\n")
    ds = ColmapDataset(root, PairBounds(0.0, 1.0, 0.0, 180.0))
    assert len(ds) == 3
    assert ds[0].name == "im1-im2"  # cameras 1 and 1: fine
    for k in (1, 2):  # im3 has camera 7
        with pytest.raises(BadInputError) as e:
            ds[k]
        assert e.value.file == str(root / "sparse/0/cameras.txt")
        assert e.value.line == 4 and "positive" in e.value.reason
    (root / "images" / "im2.png").unlink()
    with pytest.raises(BadInputError) as e:
        ds[0]
    assert e.value.file == str(root / "images" / "im2.png") and e.value.field == "image"
    # A wrongly sized image is named with the camera it contradicts.
    cameras, images = tiny_scene()
    write_images(root / "images", {1: ("OPENCV", 32, 48, []), 7: cameras[7]}, images)
    with pytest.raises(BadInputError, match="32x48 but camera 1"):
        ds[0]


def test_pickles_without_its_undistortion_maps(room):
    first = room[0]
    assert room.undistort._maps  # OPENCV distortion: maps were built
    copy = pickle.loads(pickle.dumps(room))
    assert not copy.undistort._maps
    np.testing.assert_array_equal(copy[0].image0, first.image0)


def test_bad_pose_is_reported_by_its_pairs(tmp_path):
    root = _tiny(tmp_path, False)
    lines = (root / "sparse/0/images.txt").read_text().splitlines()
    head = lines[1].split()
    head[1:5] = ["0", "0", "0", "0"]
    lines[1] = " ".join(head)
    (root / "sparse/0/images.txt").write_text("\n".join(lines) + "\n")
    ds = ColmapDataset(root, PairBounds(0.0, 1.0, 20.0, 25.0))
    # im1's angle is unknown, so its pairs pass the angle bound and report;
    # im2-im3 (18 degrees) does not pass.
    assert [ds.pair_name(k) for k in range(len(ds))] == ["im1-im2", "im1-im3"]
    with pytest.raises(BadInputError) as e:
        ds[0]
    assert (e.value.line, e.value.field) == (2, "QW QX QY QZ")
    assert "zero quaternion" in e.value.reason
