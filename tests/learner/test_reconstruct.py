"""``rfp reconstruct`` on Strecha fountain_p11 from its images alone, against the
scene's ground-truth relative poses; the output read back as ``colmap:DATA``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.data import ColmapDataset, PairsDataset, open_folder
from common.geometry import rotation_angle_deg
from learner.cli import main as cli
from learner.reconstruct import ReconstructConfig, main

FOUNTAIN = (
    Path(__file__).resolve().parents[3]
    / "shared"
    / "data"
    / "train"
    / "strecha"
    / "fountain_p11"
)


@pytest.fixture(scope="module")
def fountain(tmp_path_factory) -> Path:
    """11 images, SIFT at 512 px, one camera: about 15 s on 2 cores."""
    out = tmp_path_factory.mktemp("reconstruct") / "fountain"
    cfg = ReconstructConfig(
        images=str(FOUNTAIN / "images"),
        output=str(out),
        single_camera=True,
        max_image_dim=512,
        num_threads=2,
        progress=False,
    )
    assert main(cfg) == out
    return out


def _direction_error_deg(t: np.ndarray, t_gt: np.ndarray) -> float:
    c = t @ t_gt / (np.linalg.norm(t) * np.linalg.norm(t_gt))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def test_relative_poses_match_ground_truth(fountain):
    """Measured: median eR 0.15, et 0.28 degrees (max 0.29, 0.49) over 29 pairs."""
    rec = open_folder(fountain)  # what --data colmap:DATA opens
    assert isinstance(rec, ColmapDataset) and rec.model.binary
    assert len(rec.images) == 11
    gt = PairsDataset(FOUNTAIN)
    eR, et = [], []
    for k in range(len(gt)):
        name0, name1, _, _, T_gt = gt.parse(k)
        T = rec.relative_pose(name0, name1)
        eR.append(rotation_angle_deg(T[:3, :3] @ T_gt[:3, :3].T))
        et.append(_direction_error_deg(T[:3, 3], T_gt[:3, 3]))
    assert len(eR) == 29
    assert np.median(eR) < 1.0 and max(eR) < 3.0, eR
    assert np.median(et) < 2.0 and max(et) < 6.0, et
    # Self-calibrated focal length (bundle adjustment from 1.2 max(W, H)) against
    # the calibrated one.
    K = rec.camera(0)[1]
    assert K[0, 0] == pytest.approx(gt.parse(0)[2][0, 0], rel=0.02)


def test_output_trains_as_colmap_data(fountain):
    import json

    summary = json.loads((fountain / "reconstruction.json").read_text())
    assert summary["registered"] == 11 and summary["unregistered"] == []
    assert summary["reprojection_error"] < 1.0
    ds = open_folder(fountain, max_image_dim=256)
    assert len(ds) > 0
    pair = ds[0]
    assert max(pair.image0.shape[:2]) == 256 and pair.scene == "fountain"


def test_cli_refuses_bad_input(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("something")
    with pytest.raises(SystemExit):
        cli(
            [
                "reconstruct",
                "--images",
                str(FOUNTAIN / "images"),
                "--output",
                str(tmp_path / "full"),
            ]
        )
    assert "not empty (--overwrite replaces it)" in capsys.readouterr().err
    one = tmp_path / "one"
    one.mkdir()
    (one / "a.jpg").write_bytes((FOUNTAIN / "images" / "0000.jpg").read_bytes())
    with pytest.raises(SystemExit):
        cli(["reconstruct", "--images", str(one), "--output", str(tmp_path / "o")])
    assert "need 2 images, got 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli(
            [
                "reconstruct",
                "--images",
                str(tmp_path / "nowhere"),
                "--output",
                str(tmp_path / "o"),
            ]
        )
    assert "folder not found" in capsys.readouterr().err
