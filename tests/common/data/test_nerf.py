"""transforms.json reader on the shared fox scene and on small edited copies."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from common.data import BadInputError, NerfDataset, PairBounds
from common.data.io import read_image, resize_pair
from tests.helpers.sift_check import check_pair

FOX = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "train" / "fox"
MISSING = (
    "0005 0016 0017 0024 0032 0051 0068 0071 0075 0083 0087 0088 0093 0099 0104 "
    "0106 0113"
).split()
# The pairs the data README checked, with eR 0.12, 1.82, 0.86, 0.36, 0.12 degrees.
README_PAIRS = ["0001-0008", "0012-0052", "0025-0031", "0034-0103", "0110-0115"]


@pytest.fixture(scope="module")
def fox() -> NerfDataset:
    with pytest.warns(UserWarning, match="17 frames have no image") as record:
        ds = NerfDataset(FOX, max_image_dim=1024)
    assert all(name in str(record[0].message) for name in MISSING)
    return ds


def test_missing_frames_are_reported_and_skipped(fox):
    assert fox.missing_frames == MISSING
    assert len(fox.frames) == 50 and not fox.bad_frames
    assert not set(MISSING) & {f.name for f in fox.frames}


def test_axes_intrinsics_and_pairs(fox):
    meta = json.loads((FOX / "transforms.json").read_text())
    by_name = {
        Path(f["file_path"]).stem: np.array(f["transform_matrix"])
        for f in meta["frames"]
    }
    # OpenGL camera-to-world: the centre is the last column and the camera looks
    # along -z; the OpenCV world-to-camera pose must agree.
    axes = []
    for frame in fox.frames:
        M = by_name[frame.name]
        centre = -frame.T[:3, :3].T @ frame.T[:3, 3]
        np.testing.assert_allclose(centre, M[:3, 3], atol=1e-6)
        np.testing.assert_allclose(frame.T[2, :3], -M[:3, 2], atol=1e-6)
        np.testing.assert_allclose(frame.T[1, :3], -M[:3, 1], atol=1e-6)
        axes.append(-M[:3, 2] / np.linalg.norm(M[:3, 2]))
    np.testing.assert_allclose(
        fox.frames[0].K,
        [[1375.52, 0, 554.558 - 0.5], [0, 1374.49, 965.268 - 0.5], [0, 0, 1]],
    )
    assert fox.frames[0].model == "OPENCV"
    np.testing.assert_allclose(
        fox.frames[0].params[4:], [0.0578421, -0.0805099, -0.000980296, 0.00015575]
    )
    # Angle criterion enumerated from the matrices; overlap (>= 0.3) removes none
    # of these on this object-centric scene, so the lists must be equal.
    expected = [
        f"{a.name}-{b.name}"
        for (i, a), (j, b) in itertools.combinations(enumerate(fox.frames), 2)
        if 5 <= np.degrees(np.arccos(np.clip(axes[i] @ axes[j], -1, 1))) <= 40
    ]
    assert [fox.pair_name(k) for k in range(len(fox))] == expected
    assert len(fox) == 557 and set(README_PAIRS) <= set(expected)
    assert fox.overlap[np.triu_indices(50, 1)].min() < 0.3  # it can bite


def test_ground_truth_agrees_with_sift_ransac_and_needs_undistortion(fox):
    """README pairs at 1024 px: measured eR 0.05, 3.19, 0.05, 0.10, 0.13 degrees;
    the GT explains the inliers better on undistorted images (median Sampson
    0.23 px) than on the raw ones (0.3 to 1.1 px per pair)."""
    names = [fox.pair_name(k) for k in range(len(fox))]
    errors, sampson, sampson_raw = [], [], []
    for name in README_PAIRS:
        k = names.index(name)
        pair = fox[k]
        err, dist, _, _ = check_pair(pair)
        errors.append(err)
        sampson.append(dist)
        i, j = fox.pairs[k]
        raw0 = resize_pair(read_image(fox.frames[i].path), pair.K0, 1024)[0]
        raw1 = resize_pair(read_image(fox.frames[j].path), pair.K1, 1024)[0]
        raw = type(pair)(**{**pair.__dict__, "image0": raw0, "image1": raw1})
        sampson_raw.append(check_pair(raw)[1])
    assert np.median(errors) < 0.5, errors
    assert sorted(errors)[-2] < 1.0, errors
    undistorted = np.median(np.concatenate(sampson))
    distorted = np.median(np.concatenate(sampson_raw))
    assert undistorted < 0.8 * distorted, (undistorted, distorted)


def _copy(tmp_path, frames: int = 4) -> Path:
    meta = json.loads((FOX / "transforms.json").read_text())
    meta["frames"] = [
        f for f in meta["frames"] if Path(f["file_path"]).stem not in MISSING
    ][:frames]
    root = tmp_path / "scene"
    (root / "images").mkdir(parents=True)
    for f in meta["frames"]:
        shutil.copy(FOX / f["file_path"], root / f["file_path"])
    (root / "transforms.json").write_text(json.dumps(meta, indent=1))
    return root


def test_per_frame_intrinsics_override_and_fisheye(tmp_path):
    root = _copy(tmp_path, 2)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][1].update({"fl_x": 1000.0, "k3": 0.01})
    meta["frames"][0].update({"camera_model": "OPENCV_FISHEYE", "k4": 0.001})
    (root / "transforms.json").write_text(json.dumps(meta))
    ds = NerfDataset(root, PairBounds(0, 1, 0, 180))
    assert ds.frames[0].model == "OPENCV_FISHEYE"
    np.testing.assert_allclose(
        ds.frames[0].params[4:], [0.0578421, -0.0805099, 0, 0.001]
    )
    assert ds.frames[1].model == "FULL_OPENCV" and ds.frames[1].K[0, 0] == 1000.0
    assert ds.frames[1].params[8] == 0.01


def test_bad_input(tmp_path):
    root = _copy(tmp_path, 4)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][1]["transform_matrix"][0][0] = "x"
    meta["frames"][2]["transform_matrix"] = (2 * np.eye(4)).tolist()
    meta["frames"][2]["transform_matrix"][3][3] = 1.0
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="skipped") as record:
        ds = NerfDataset(root, PairBounds(0, 1, 0, 180))
    assert len(record) == 2
    names = [Path(f["file_path"]).stem for f in meta["frames"]]
    assert list(ds.bad_frames) == names[1:3]
    e = ds.bad_frames[names[1]]
    assert e.file == str(root / "transforms.json")
    assert e.field == "frames[1].transform_matrix"
    assert "rotation" in ds.bad_frames[names[2]].reason
    assert len(ds.frames) == 2 and len(ds) == 1
    (root / meta["frames"][3]["file_path"]).write_bytes(b"not a jpeg")
    with pytest.raises(BadInputError) as err:
        ds[0]
    assert err.value.field == "image" and "readable" in err.value.reason
    # Broken JSON names the line; an unsupported model names the frame.
    (root / "transforms.json").write_text('{"frames": [\n  {"file_path": }\n]}')
    with pytest.raises(BadInputError) as err:
        NerfDataset(root)
    assert (err.value.field, err.value.line) == ("json", 2)
    meta["frames"] = meta["frames"][:1]
    meta["camera_model"] = "EQUIRECTANGULAR"
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="camera_model"):
        ds = NerfDataset(root)
    assert "EQUIRECTANGULAR" in str(ds.bad_frames[names[0]])
