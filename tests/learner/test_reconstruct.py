"""``rfp reconstruct`` on Strecha fountain_p11 from its images alone, against the
scene's ground-truth relative poses; the output read back as ``colmap:DATA``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.data import ColmapDataset, PairsDataset, open_folder
from learner.cli import main as cli
from learner.reconstruct import ReconstructConfig, main
from tests.helpers.reconstruct_check import pose_errors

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


def test_relative_poses_match_ground_truth(fountain):
    """Measured: median eR 0.15, et 0.28 degrees (max 0.29, 0.49) over 29 pairs."""
    rec = open_folder(fountain)  # what --data colmap:DATA opens
    assert isinstance(rec, ColmapDataset) and rec.model.binary
    assert len(rec.images) == 11
    gt = PairsDataset(FOUNTAIN)
    eR, et = pose_errors(rec, gt)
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


class _Model:
    def __init__(self, images: int, points: int) -> None:
        self.images, self.points = images, points

    def num_reg_images(self) -> int:
        return self.images

    def num_points3D(self) -> int:
        return self.points


def test_largest_model_becomes_sparse_0(tmp_path):
    from learner.reconstruct import largest_first

    for k in range(3):
        (tmp_path / str(k)).mkdir()
        (tmp_path / str(k) / "tag").write_text(str(k))
    models = {0: _Model(5, 100), 1: _Model(9, 10), 2: _Model(9, 5)}
    assert largest_first(tmp_path, models) == 1
    tags = [(tmp_path / str(k) / "tag").read_text() for k in range(3)]
    assert tags == ["1", "0", "2"]
    assert largest_first(tmp_path, {0: _Model(9, 1)}) == 0
    assert largest_first(tmp_path, {}) is None
