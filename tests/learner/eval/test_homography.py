"""``rfp eval-homography`` end to end on two small real images: generated
sequences, DISK and RootSIFT side by side, the summaries recomputed from the
per-pair records, and the saved sequences re-read through ``--hpatches`` giving
the same per-pair accuracies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.data.io import read_image, resize_pair
from common.homography import generate_sequence, write_sequence
from learner.cli import main as cli_main
from tests.conftest import SHARED

IMAGES = SHARED / "data/reichstag/test/images"
DISK = SHARED / "weights/disk_depth.pth"


def image_folder(tmp_path: Path, n: int = 2) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    for path in sorted(IMAGES.glob("*.jpg"))[:n]:
        shutil.copy(path, folder / path.name)
    return folder


def check_summaries(method: dict, n_pairs: int) -> list[float]:
    """Plain-loop MMA, AUC and mean counts from the per-pair records."""
    recs = method["pairs"]
    g = method["groups"]["all"]
    assert len(recs) == g["pairs"] == n_pairs
    mma = []
    for k in range(10):
        mma.append(sum(r["accuracy"][k] for r in recs) / len(recs))
        assert g["mma"][k] == pytest.approx(mma[k], abs=1e-12)
    assert g["auc"] == pytest.approx(sum(mma) / 10, abs=1e-12)
    assert g["matches"] == pytest.approx(sum(r["matches"] for r in recs) / len(recs))
    per_image = {}
    for r in recs:
        per_image[(r["sequence"], 1)] = r["keypoints0"]
        per_image[(r["sequence"], r["target"])] = r["keypoints1"]
    assert g["keypoints"] == pytest.approx(sum(per_image.values()) / len(per_image))
    assert all(a <= b + 1e-12 for a, b in zip(mma, mma[1:], strict=False))
    return mma


@pytest.mark.slow
def test_cli_end_to_end_and_hpatches_round_trip(tmp_path):
    images = image_folder(tmp_path)
    out = tmp_path / "res" / "mma.json"
    common = ["--max-keypoints", "300", "--no-progress", "--device", "cpu"]
    path = cli_main(
        [
            "eval-homography",
            "--images",
            str(images),
            "--features",
            f"disk:{DISK}",
            "--features",
            "rootsift",
            "--max-image-dim",
            "160",
            "--output",
            str(out),
            "--save-sequences",
            str(tmp_path / "seqs"),
            *common,
        ]
    )
    assert path == out
    results = json.loads(out.read_text())
    assert results["source"] == "generated"
    assert results["thresholds"] == list(range(1, 11))
    assert list(results["methods"]) == ["disk:disk_depth", "rootsift"]
    for m in results["methods"].values():
        mma = check_summaries(m, n_pairs=10)
        assert list(m["groups"]) == ["all"]
        # Generated warps of real photographs are easy at 10 px for both.
        assert mma[-1] > 0.5
    table = out.with_suffix(".md").read_text()
    assert "MMA@10" in table and "| all | disk:disk_depth |" in table
    png = cv2.imread(str(out.with_suffix(".png")))
    assert png is not None and png.shape[0] > 100

    # The saved sequences are HPatches folders (names neither i_ nor v_): reading
    # them back gives the same pairs and, PPM being lossless, the same accuracies.
    assert sorted(p.name for p in (tmp_path / "seqs").iterdir()) == sorted(
        p.stem for p in images.iterdir()
    )
    out2 = tmp_path / "res" / "hp.json"
    cli_main(
        [
            "eval-homography",
            "--hpatches",
            str(tmp_path / "seqs"),
            "--features",
            "rootsift",
            "--output",
            str(out2),
            *common,
        ]
    )
    again = json.loads(out2.read_text())
    assert again["source"] == "hpatches"
    first = results["methods"]["rootsift"]["pairs"]
    second = again["methods"]["rootsift"]["pairs"]
    assert [(r["sequence"], r["target"]) for r in first] == [
        (r["sequence"], r["target"]) for r in second
    ]
    for a, b in zip(first, second, strict=True):
        assert a["matches"] == b["matches"]
        assert a["accuracy"] == pytest.approx(b["accuracy"], abs=1e-12)


def test_hpatches_groups_by_sequence_kind(tmp_path):
    files = sorted(IMAGES.glob("*.jpg"))[:2]
    for name, path in zip(("i_a", "v_b"), files, strict=True):
        image = resize_pair(read_image(path), np.eye(3), 120)[0]
        write_sequence(generate_sequence(image, [1, 0], name), tmp_path / "hp" / name)
    out = tmp_path / "g.json"
    cli_main(
        [
            "eval-homography",
            "--hpatches",
            str(tmp_path / "hp"),
            "--features",
            "rootsift",
            "--output",
            str(out),
            "--no-progress",
        ]
    )
    m = json.loads(out.read_text())["methods"]["rootsift"]
    assert list(m["groups"]) == ["all", "illumination", "viewpoint"]
    assert (
        m["groups"]["illumination"]["pairs"] == m["groups"]["viewpoint"]["pairs"] == 5
    )
    for k in range(10):
        both = (
            m["groups"]["illumination"]["mma"][k] + m["groups"]["viewpoint"]["mma"][k]
        )
        assert m["groups"]["all"]["mma"][k] == pytest.approx(both / 2, abs=1e-12)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--features", "rootsift"], "one of the arguments --images --hpatches"),
        (["--images", "/nonexistent", "--features", "rootsift"], "/nonexistent"),
        (["--images", str(IMAGES), "--features", "sift"], "unknown features"),
        (
            [
                "--hpatches",
                str(IMAGES),
                "--features",
                "rootsift",
                "--save-sequences",
                "x",
            ],
            "--save-sequences",
        ),
    ],
)
def test_bad_arguments_are_clear_errors(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        cli_main(["eval-homography", *args, "--output", str(tmp_path / "o.json")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
