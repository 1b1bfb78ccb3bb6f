"""Holding out images of one scene (``data.split_images``, ``rfp eval
--split-images``): the sides against hand-worked and independently built
datasets on the shared temple (pairs layout) and room (COLMAP) scenes."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.config_check import config_problems
from common.data import ColmapDataset, PairsDataset, build_dataset
from common.data.split import ImageSplit, split_names
from common.eval_spec import DataSpec, EvalConfig, check_config, open_dataset
from tests.conftest import SHARED

TRAIN = SHARED / "data" / "train"
TEMPLE = TRAIN / "temple_ring"
ROOM = TRAIN / "room"


def test_split_names_deals_every_nth_sorted_name_to_training():
    sides = split_names(["c", "a", "b", "e", "d", "a"], 2)
    assert sides == {"a": "train", "b": "val", "c": "train", "d": "val", "e": "train"}
    assert split_names(["x", "y", "z", "w"], 3) == {
        "w": "train",
        "x": "val",
        "y": "val",
        "z": "train",
    }
    with pytest.raises(ValueError, match="at least 2"):
        split_names(["a"], 1)


def _temple_lines() -> list[list[str]]:
    text = (TEMPLE / "pairs_with_gt.txt").read_text().splitlines()
    return [line.split() for line in text if line.strip()]


def test_pairs_layout_sides_hold_the_pairs_of_their_own_images():
    lines = _temple_lines()
    names = sorted({t for tokens in lines for t in tokens[:2]})
    train = set(names[0::3])
    expected = {
        "train": [k for k, t in enumerate(lines) if {t[0], t[1]} <= train],
        "val": [k for k, t in enumerate(lines) if not {t[0], t[1]} & train],
    }
    full = PairsDataset(TEMPLE)
    for side in ("train", "val"):
        split = ImageSplit(full, 3, side)
        assert split.indices == expected[side]
        assert len(split) == len(expected[side]) > 0
    # Pairs across the sides are read by neither.
    assert len(expected["train"]) + len(expected["val"]) < len(lines)
    item = ImageSplit(full, 3, "val")[0]
    ref = full[expected["val"][0]]
    np.testing.assert_array_equal(item.T_0to1, ref.T_0to1)
    assert ImageSplit(full, 3, "val").pair_name(0) == full.pair_name(expected["val"][0])


def _sub_model(root: Path, keep: set[str]) -> Path:
    """A copy of the room model holding only the images in ``keep``."""
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    src = ROOM / "sparse" / "0"
    for name in ("cameras.txt", "points3D.txt"):
        os.symlink(src / name, model / name)
    os.symlink(ROOM / "images", root / "images")
    lines = (src / "images.txt").read_text().splitlines()
    head = [line for line in lines if line.startswith("#")]
    body = [line for line in lines if not line.startswith("#")]
    kept = []
    for meta, points in zip(body[0::2], body[1::2], strict=True):
        if meta.split()[9] in keep:
            kept += [meta, points]
    (model / "images.txt").write_text("\n".join(head + kept) + "\n")
    return root


def test_colmap_sides_equal_the_pairs_of_a_model_without_the_other_images(tmp_path):
    """Pair selection reads only the two images' points, so the training side must
    equal the pairs of a model that never held the held-out images."""
    full = ColmapDataset(ROOM)
    names = sorted(im.name for im in full.images)
    train = set(names[0::3])
    for side, keep in (("train", train), ("val", set(names) - train)):
        split = ImageSplit(full, 3, side)
        sub = ColmapDataset(_sub_model(tmp_path / side, keep), scene="room")
        got = {split.pair_name(k) for k in range(len(split))}
        assert got == {sub.pair_name(k) for k in range(len(sub))}
        assert len(got) > 20
    k = 0
    a, b = ImageSplit(full, 3, "val")[k], full[ImageSplit(full, 3, "val").indices[k]]
    np.testing.assert_array_equal(a.K0, b.K0)


def _config(tmp_path, **data):
    path = tmp_path / "c.yaml"
    path.write_text("data:\n" + "".join(f"  {k}: {v}\n" for k, v in data.items()))
    return load_config(path)


def test_build_dataset_reads_the_sides_and_validates_on_path_by_default(tmp_path):
    cfg = _config(tmp_path, source="pairs", path=str(TEMPLE), split_images=3)
    full = PairsDataset(TEMPLE)
    train, val = build_dataset(cfg.data, "train"), build_dataset(cfg.data, "val")
    assert train.indices == ImageSplit(full, 3, "train").indices
    assert val.indices == ImageSplit(full, 3, "val").indices
    fountain = TRAIN / "strecha" / "fountain_p11"
    cfg = _config(
        tmp_path,
        source="pairs",
        path=str(TEMPLE),
        val_path=str(fountain),
        split_images=2,
    )
    val = build_dataset(cfg.data, "val")
    assert val.indices == ImageSplit(PairsDataset(fountain), 2, "val").indices


def test_bad_split_settings_are_named(tmp_path):
    cfg = _config(tmp_path, source="pairs", path=str(TEMPLE), split_images=1)
    assert any("data.split_images" in e for e in config_problems(cfg))
    cfg = _config(tmp_path, split_images=3)
    assert any("synthetic" in e for e in config_problems(cfg))
    with pytest.raises(ValueError, match="--split-images"):
        check_config(EvalConfig(data=(str(TEMPLE),), split_images=1))
    spec = DataSpec(kind="", path="synthetic", format="synthetic")
    with pytest.raises(ValueError, match="--split-images"):
        open_dataset(spec, EvalConfig(data=("synthetic",), split_images=3))
    with pytest.raises(ConfigError, match="unknown config key data.split_image"):
        _config(tmp_path, split_image=3)


def test_eval_reads_the_held_out_side_only():
    spec = DataSpec(kind="", path=str(TEMPLE))
    ds = open_dataset(spec, EvalConfig(data=(str(TEMPLE),), split_images=3))
    assert ds.indices == ImageSplit(PairsDataset(TEMPLE), 3, "val").indices


def test_a_line_without_two_names_is_left_out_and_reported(tmp_path):
    lines = (TEMPLE / "pairs_with_gt.txt").read_text().splitlines()[:6]
    (tmp_path / "pairs_with_gt.txt").write_text("\n".join(lines + ["lonely.png"]))
    os.symlink(TEMPLE / "images", tmp_path / "images")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        split = ImageSplit(PairsDataset(tmp_path), 2, "train")
    assert len(split.bad_lines) == 1 and split.bad_lines[0].line == 7
    assert any("without two image names" in str(w.message) for w in caught)


@pytest.mark.parametrize("layout", ["yi", "nerf"])
def test_yi_and_nerf_readers_name_the_images_of_their_pairs(layout):
    from common.data import NerfDataset, YiDataset

    if layout == "yi":
        full = YiDataset(SHARED / "data" / "reichstag" / "test", 0.05)
    else:
        full = NerfDataset(TRAIN / "fox")
    pairs = [full.pair_images(k) for k in range(len(full))]
    for k, (a, b) in enumerate(pairs):
        assert full.pair_name(k).split("-") == [Path(a).stem, Path(b).stem]
    names = sorted({n for pair in pairs for n in pair})
    train = set(names[0::2])
    split = ImageSplit(full, 2, "train")
    assert [pairs[k] for k in split.indices] == [p for p in pairs if set(p) <= train]
