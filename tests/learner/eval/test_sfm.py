"""``rfp eval-sfm`` on the shared Reichstag images: COLMAP maps from our RootSIFT
features, and the reported numbers are recomputed from the saved model read back
with pycolmap (own SIMPLE_RADIAL projection for the reprojection error); the
database holds exactly our key points (DISK and RootSIFT, recomputed here) and
matches; a folder without overlap is a value, not a crash; the Yi prior carries
the scene's calibration."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from common import rootsift, sfm
from common.config import ModelConfig
from common.data.errors import BadInputError
from common.data.io import read_image, resize_pair
from common.detection import detect
from common.models.registry import build_backbone
from learner.cli import main as cli_main
from learner.eval.sfm import SfmEvalConfig, image_list
from tests.conftest import SHARED

SCENE = SHARED / "data/reichstag/test"
IMAGES = SCENE / "images"
DISK = SHARED / "weights/disk_depth.pth"


def reprojection_errors(rec: pycolmap.Reconstruction) -> tuple[list, list]:
    """Per point: mean pixel error over its track (own SIMPLE_RADIAL projection)
    and track length."""
    errors, lengths = [], []
    for p in rec.points3D.values():
        e = []
        for el in p.track.elements:
            image = rec.images[el.image_id]
            cam = rec.cameras[image.camera_id]
            assert cam.model_name == "SIMPLE_RADIAL"
            f, cx, cy, k = cam.params
            T = image.cam_from_world()
            X = T.rotation.matrix() @ p.xyz + T.translation  # camera coordinates
            u, v = X[0] / X[2], X[1] / X[2]
            d = 1.0 + k * (u * u + v * v)
            px = np.array([f * u * d + cx, f * v * d + cy])
            e.append(np.linalg.norm(px - image.points2D[el.point2D_idx].xy))
        errors.append(np.mean(e))
        lengths.append(len(e))
    return errors, lengths


def db_keypoints(db_path: Path) -> dict[str, np.ndarray]:
    with pycolmap.Database.open(db_path) as db:
        return {
            im.name: np.asarray(db.read_keypoints(im.image_id))[:, :2]
            for im in db.read_all_images()
        }


def expected_colmap_keypoints(kpts: np.ndarray, full: np.ndarray, small: np.ndarray):
    """(x + 0.5) times the per-axis factor from the detection image to the file."""
    sx = full.shape[1] / small.shape[1]
    sy = full.shape[0] / small.shape[0]
    return (kpts + 0.5) * np.array([sx, sy])


@pytest.mark.slow
def test_reichstag_rootsift_reconstruction_matches_the_saved_model(tmp_path):
    out = tmp_path / "sfm.json"
    cli_main(
        [
            "eval-sfm",
            "--images",
            str(IMAGES),
            "--features",
            "rootsift",
            "--max-image-dim",
            "480",
            "--max-keypoints",
            "1000",
            "--num-threads",
            "2",
            "--output",
            str(out),
            "--no-progress",
        ]
    )
    results = json.loads(out.read_text())
    assert results["images"] == 10 and results["camera"] == "exif"
    m = results["methods"]["rootsift"]
    assert m["registered"] >= 8
    assert m["points3D"] > 100 and m["verified_pairs"] > 20 and m["pairs"] == 45
    assert Path(m["model"]).parent == tmp_path / "sfm_colmap" / "rootsift" / "sparse"

    rec = pycolmap.Reconstruction(m["model"])
    assert rec.num_reg_images() == m["registered"]
    assert len(rec.points3D) == m["points3D"]
    errors, lengths = reprojection_errors(rec)
    assert sum(lengths) == m["observations"]
    assert m["track_length"] == pytest.approx(np.mean(lengths), rel=1e-12)
    assert m["track_length"] > 2.0
    assert m["reprojection_error"] == pytest.approx(np.mean(errors), rel=1e-6)
    assert 0.0 < m["reprojection_error"] < 4.0  # COLMAP's filter: 4 px

    # Our key points, in the files' pixels, are what COLMAP reconstructed from.
    kpts = db_keypoints(Path(m["path"]) / "database.db")
    name = sorted(kpts)[3]
    full = read_image(IMAGES / name)
    small = resize_pair(full, np.eye(3), 480)[0]
    ours = rootsift.sift_features(small, 1000).kpts
    np.testing.assert_allclose(
        kpts[name], expected_colmap_keypoints(ours, full, small), atol=1e-3
    )
    for image in rec.images.values():
        if image.has_pose:
            xy = np.array([p.xy for p in image.points2D])
            np.testing.assert_allclose(xy, kpts[image.name], atol=1e-4)
            cam = rec.cameras[image.camera_id]
            H, W = cv2.imread(str(IMAGES / image.name)).shape[:2]
            assert (cam.width, cam.height) == (W, H)
    table = out.with_suffix(".md").read_text()
    assert f"| rootsift | 10 | {m['registered']} | {m['points3D']} |" in table


def build_backbone_disk():
    model, source = build_backbone(ModelConfig(backbone="disk", weights=str(DISK)))
    return model.eval(), source


@pytest.mark.slow
def test_disk_features_and_matches_are_ours_in_the_database(tmp_path):
    out = tmp_path / "disk.json"
    cli_main(
        [
            "eval-sfm",
            "--images",
            str(IMAGES),
            "--features",
            "disk",
            "--weights",
            str(DISK),
            "--max-images",
            "3",
            "--max-image-dim",
            "200",
            "--max-keypoints",
            "300",
            "--num-threads",
            "2",
            "--device",
            "cpu",
            "--output",
            str(out),
            "--no-progress",
        ]
    )
    m = json.loads(out.read_text())["methods"]["disk:disk_depth"]
    db = Path(m["path"]) / "database.db"
    kpts = db_keypoints(db)
    names = sorted(p.name for p in IMAGES.glob("*.jpg"))[:3]
    assert sorted(kpts) == names
    model, _ = build_backbone_disk()
    dets = {}
    for name in names:
        full = read_image(IMAGES / name)
        small = resize_pair(full, np.eye(3), 200)[0]
        dets[name] = detect(model, small, 300)
        expect = expected_colmap_keypoints(dets[name].kpts.numpy(), full, small)
        np.testing.assert_allclose(kpts[name], expect, atol=1e-3)
    with pycolmap.Database.open(db) as handle:
        ids = {im.name: im.image_id for im in handle.read_all_images()}
        stored = np.asarray(handle.read_matches(ids[names[0]], ids[names[1]]))
    # Mutual nearest neighbours by plain numpy on the descriptors.
    d0 = dets[names[0]].desc.numpy().astype(np.float64)
    d1 = dets[names[1]].desc.numpy().astype(np.float64)
    dist = ((d0[:, None] - d1[None]) ** 2).sum(-1)  # (N, M)
    nn01, nn10 = dist.argmin(1), dist.argmin(0)
    mnn = np.array([(i, j) for i, j in enumerate(nn01) if nn10[j] == i])
    np.testing.assert_array_equal(stored, mnn)
    assert m["pairs"] == 3 and m["keypoints"] == pytest.approx(
        np.mean([len(d) for d in dets.values()])
    )
    if m["model"] is not None:  # three small images may or may not map
        assert pycolmap.Reconstruction(m["model"]).num_reg_images() == m["registered"]
    else:
        assert m["registered"] == 0 and m["track_length"] is None


def test_unrelated_images_give_no_model_as_a_value(tmp_path):
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(folder / f"{k}.png"), rng.integers(0, 256, (160, 200, 3)))
    out = tmp_path / "n.json"
    cli_main(
        [
            "eval-sfm",
            "--images",
            str(folder),
            "--features",
            "rootsift",
            "--output",
            str(out),
            "--no-progress",
            "--num-threads",
            "1",
        ]
    )
    m = json.loads(out.read_text())["methods"]["rootsift"]
    assert m["model"] is None and m["models"] == 0
    assert m["registered"] == 0 and m["points3D"] == 0
    assert m["track_length"] is None and m["reprojection_error"] is None
    assert "| rootsift | 2 | 0 | 0 | 0 | - | - |" in out.with_suffix(".md").read_text()


def test_yi_prior_carries_the_scene_calibration(tmp_path):
    cfg = SfmEvalConfig(images=str(SCENE), features=("rootsift",), max_images=3)
    image_dir, names, Ks = image_list(cfg)
    assert image_dir == SCENE and names[0].startswith("images/") and len(Ks) == 3
    db = tmp_path / "yi.db"
    ids = sfm.create_database(db, image_dir, names)
    sfm.set_pinhole_priors(db, {ids[n]: K for n, K in Ks.items()})
    cams = sfm.database_cameras(db)
    cal_files = (SCENE / "calibration.txt").read_text().split()
    for k, name in enumerate(names):
        with h5py.File(SCENE / cal_files[k], "r") as f:
            K = np.asarray(f["K"][()], dtype=np.float64)
            W, H = np.asarray(f["imsize"][()]).reshape(-1)
        model, params = cams[ids[name]]
        assert model == "PINHOLE"
        # Stored relative to the image centre; COLMAP's origin is the corner.
        expect = [K[0, 0], K[1, 1], K[0, 2] + W / 2, K[1, 2] + H / 2]
        np.testing.assert_allclose(params, expect, rtol=1e-12)

    # A plain image folder: COLMAP's prior, 1.2 max(W, H) and the centre.
    plain = SfmEvalConfig(images=str(IMAGES), features=("rootsift",), max_images=2)
    image_dir, names, Ks = image_list(plain)
    assert Ks == {} and image_dir == IMAGES
    ids = sfm.create_database(tmp_path / "plain.db", image_dir, names)
    for name in names:
        model, params = sfm.database_cameras(tmp_path / "plain.db")[ids[name]]
        H, W = cv2.imread(str(IMAGES / name)).shape[:2]
        assert model == "SIMPLE_RADIAL"
        np.testing.assert_allclose(params, [1.2 * max(W, H), W / 2, H / 2, 0.0])
    with pytest.raises(BadInputError, match="calibration.txt"):
        image_list(SfmEvalConfig(images=str(IMAGES), camera="yi"))
    with pytest.raises(FileExistsError):
        sfm.create_database(tmp_path / "plain.db", image_dir, names)


def test_colmap_keypoints_by_hand():
    kpts = np.array([[0.0, 0.0], [10.0, 5.0]])
    out = sfm.colmap_keypoints(kpts, (1.5, 2.0))
    np.testing.assert_allclose(out, [[0.75, 1.0], [15.75, 11.0]])
    assert out.dtype == np.float32


def test_rerun_replaces_the_method_folder(tmp_path):
    folder = tmp_path / "two"
    folder.mkdir()
    for path in sorted(IMAGES.glob("*.jpg"))[:2]:
        shutil.copy(path, folder / path.name)
    args = [
        "eval-sfm",
        "--images",
        str(folder),
        "--features",
        "rootsift",
        "--max-image-dim",
        "240",
        "--max-keypoints",
        "300",
        "--output",
        str(tmp_path / "r.json"),
        "--no-progress",
        "--num-threads",
        "1",
    ]
    cli_main(args)
    first = json.loads((tmp_path / "r.json").read_text())["methods"]["rootsift"]
    cli_main(args)
    second = json.loads((tmp_path / "r.json").read_text())["methods"]["rootsift"]
    with pycolmap.Database.open(Path(second["path"]) / "database.db") as db:
        assert db.num_images() == 2  # not 4: the old database was replaced
    assert first["keypoints"] == second["keypoints"]
    assert first["matches"] == second["matches"]
