"""``rfp viz`` writes the pictures for a pair and two checkpoints."""

from __future__ import annotations

import argparse

import cv2
import pytest
import torch

from learner.eval.viz import VizConfig, add_arguments, config_from_args, main
from tests.conftest import SHARED

TUM = SHARED / "data/tum_fr3_office"
DISK = SHARED / "weights/disk_depth.pth"


@pytest.fixture(scope="module")
def perturbed_disk(tmp_path_factory):
    """A second DISK checkpoint: the depth weights with 5% noise."""
    ckpt = torch.load(DISK, map_location="cpu", weights_only=True)
    g = torch.Generator().manual_seed(0)
    state = {
        k: v + 0.05 * v.std() * torch.randn(v.shape, generator=g)
        if v.is_floating_point() and v.numel() > 1
        else v
        for k, v in ckpt["extractor"].items()
    }
    path = tmp_path_factory.mktemp("ckpt") / "noisy.pth"
    torch.save({"extractor": state}, path)
    return path


@pytest.mark.slow
def test_viz_two_checkpoints(tmp_path, perturbed_disk):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            "--data", str(TUM), "--features", f"disk:{DISK}",
            "--features", f"disk:{perturbed_disk}", "--max-image-dim", "128",
            "--pair", "1", "--output", str(tmp_path / "viz"),
        ]
    )  # fmt: skip
    cfg = config_from_args(args)
    assert cfg.pairs == (1,) and len(cfg.features) == 2
    out = main(cfg)
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "001_heatmap_difference.png",
        "001_keypoint_change.png",
        "001_match_probability_change.png",
        "001_matches_disk_disk_depth.png",
        "001_matches_disk_noisy.png",
    ]
    pic = cv2.imread(str(out / "001_matches_disk_disk_depth.png"))
    assert pic.shape[1] > 2 * 128 and pic.shape[0] > 24  # side by side plus caption


def test_viz_rootsift_only_and_bad_index(tmp_path):
    cfg = VizConfig(
        data=f"indoor:{TUM}",
        features=("rootsift",),
        pairs=(0,),
        max_image_dim=160,
        output=str(tmp_path),
    )
    assert [p.name for p in main(cfg).iterdir()] == ["000_matches_rootsift.png"]
    with pytest.raises(ValueError, match="has 42 pairs"):
        main(VizConfig(data=str(TUM), features=("rootsift",), pairs=(99,), output="x"))
