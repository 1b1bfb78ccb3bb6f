"""COLMAP model parser: text and binary against each other, against pycolmap's own
reader, and bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from common.data import BadInputError
from common.data.colmap_model import CAMERA_MODELS, find_model, read_model
from tests.helpers.colmap_files import tiny_scene, write_binary, write_text

ROOM = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "train" / "room"


def test_camera_model_table_matches_pycolmap():
    for name, mid in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        cam = pycolmap.Camera.create_from_model_name(1, name, 100.0, 10, 10)
        assert CAMERA_MODELS[name] == (int(mid), len(cam.params)), name
    assert len(CAMERA_MODELS) == len(pycolmap.CameraModelId.__members__) - 1


def _same(a, b):
    assert a.cameras.keys() == b.cameras.keys()
    for cid, cam in a.cameras.items():
        other = b.cameras[cid]
        assert (cam.model, cam.width, cam.height) == (
            other.model,
            other.width,
            other.height,
        )
        np.testing.assert_array_equal(cam.params, other.params)
        assert cam.error is None and other.error is None
    assert a.images.keys() == b.images.keys()
    for iid, im in a.images.items():
        other = b.images[iid]
        assert (im.name, im.camera_id) == (other.name, other.camera_id)
        np.testing.assert_array_equal(im.qvec, other.qvec)
        np.testing.assert_array_equal(im.tvec, other.tvec)
        np.testing.assert_array_equal(im.point3D_ids, other.point3D_ids)
        assert im.error is None and other.error is None


def test_hand_written_binary_equals_text(tmp_path):
    cameras, images = tiny_scene()
    text = read_model(write_text(tmp_path / "txt", cameras, images))
    binary = read_model(write_binary(tmp_path / "bin", cameras, images))
    assert binary.binary and not text.binary
    _same(text, binary)
    # And both equal what was written.
    assert text.cameras[7].model == "SIMPLE_RADIAL"
    np.testing.assert_array_equal(text.cameras[1].params, cameras[1][3])
    np.testing.assert_array_equal(text.images[3].point3D_ids, np.arange(10, 30))


def test_room_text_matches_pycolmap_and_its_binary(tmp_path):
    text = read_model(ROOM)
    assert not text.binary and len(text.images) == 35 and len(text.cameras) == 1
    rec = pycolmap.Reconstruction(str(ROOM / "sparse" / "0"))
    for iid, im in text.images.items():
        ref = rec.images[iid]
        assert im.name == ref.name and im.camera_id == ref.camera_id
        T = ref.cam_from_world().matrix()
        q = im.qvec / np.linalg.norm(im.qvec)
        xyzw = np.r_[q[1:], q[0]]
        np.testing.assert_allclose(xyzw, ref.cam_from_world().rotation.quat, atol=1e-12)
        np.testing.assert_allclose(im.tvec, T[:, 3], atol=1e-12)
        ids = [p.point3D_id for p in ref.points2D if p.has_point3D()]
        np.testing.assert_array_equal(np.sort(im.point3D_ids), np.sort(ids))
    np.testing.assert_array_equal(text.cameras[1].params, rec.cameras[1].params)
    rec.write_binary(str(tmp_path))
    binary = read_model(tmp_path)
    assert binary.binary
    _same(text, binary)


def test_find_model_prefers_binary_and_looks_in_sparse(tmp_path):
    cameras, images = tiny_scene()
    write_text(tmp_path / "sparse" / "0", cameras, images)
    assert find_model(tmp_path) == (tmp_path / "sparse" / "0", False)
    write_binary(tmp_path / "sparse" / "0", cameras, images)
    assert find_model(tmp_path) == (tmp_path / "sparse" / "0", True)
    model_dir = tmp_path / "sparse" / "0"
    assert find_model(model_dir) == (model_dir, True)
    assert not read_model(tmp_path, binary=False).binary
    assert find_model(tmp_path / "sparse" / "0" / "nowhere") is None
    with pytest.raises(BadInputError) as e:
        read_model(tmp_path / "empty")
    assert e.value.field == "model"


def test_truncated_binary_names_the_record(tmp_path):
    cameras, images = tiny_scene()
    folder = write_binary(tmp_path, cameras, images)
    data = (folder / "images.bin").read_bytes()
    (folder / "images.bin").write_bytes(data[:-10])
    with pytest.raises(BadInputError) as e:
        read_model(folder)
    assert e.value.file == str(folder / "images.bin")
    assert e.value.field == "image 3" and "truncated" in e.value.reason
    (folder / "images.bin").write_bytes(data + b"\0")
    with pytest.raises(BadInputError, match="1 bytes after the end"):
        read_model(folder)


def test_bad_text_records(tmp_path):
    cameras, images = tiny_scene()
    folder = write_text(tmp_path, cameras, images)
    cam_lines = (folder / "cameras.txt").read_text().splitlines()
    cam_lines[2] = cam_lines[2].replace("OPENCV", "NO_SUCH_MODEL")
    cam_lines[3] = cam_lines[3] + " 0.5"  # one parameter too many
    (folder / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    img_lines = (folder / "images.txt").read_text().splitlines()
    head = img_lines[3].split()
    head[2] = "abc"
    img_lines[3] = " ".join(head)  # image 2, line 4
    img_lines[6] = img_lines[6] + " 1.0"  # image 3's POINTS2D, line 7
    (folder / "images.txt").write_text("\n".join(img_lines) + "\n")
    model = read_model(folder)  # record errors do not fail the model
    e = model.cameras[1].error
    assert (e.file, e.line, e.field) == (str(folder / "cameras.txt"), 3, "MODEL")
    e = model.cameras[7].error
    assert (e.line, e.field) == (4, "PARAMS") and "takes 4" in e.reason
    e = model.images[2].error
    assert (e.file, e.line) == (str(folder / "images.txt"), 4)
    assert "abc" in e.reason
    e = model.images[3].error
    assert (e.line, e.field) == (7, "POINTS2D")
    assert model.images[1].error is None
    # An unreadable id or a duplicate fails the file.
    img_lines[1] = "x " + img_lines[1]
    (folder / "images.txt").write_text("\n".join(img_lines) + "\n")
    with pytest.raises(BadInputError) as err:
        read_model(folder)
    assert (err.value.line, err.value.field) == (2, "IMAGE_ID")
