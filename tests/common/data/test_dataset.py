"""build_dataset, detect_layout, open_folder."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError, DataConfig
from common.data import (
    BadInputError,
    PairDataset,
    PairsDataset,
    SyntheticDataset,
    YiDataset,
    build_dataset,
    detect_layout,
    open_folder,
)

SHARED = Path(__file__).resolve().parents[3].parent / "shared" / "data"
REICHSTAG = SHARED / "reichstag" / "test"
TUM = SHARED / "tum_fr3_office"
SHARED_TRAIN = SHARED / "train"


def test_detect_layout(tmp_path):
    assert detect_layout(REICHSTAG) == "yi"
    assert detect_layout(TUM) == "pairs"
    with pytest.raises(BadInputError) as e:
        detect_layout(tmp_path)
    assert e.value.field == "layout" and "images.txt" in str(e.value)
    assert "pairs_with_gt.txt" in str(e.value)
    with pytest.raises(BadInputError) as e:
        detect_layout(tmp_path / "nowhere")
    assert e.value.field == "path"


def test_open_folder():
    yi = open_folder(REICHSTAG, vis_threshold=0.5)
    assert isinstance(yi, YiDataset) and yi.vis_threshold == 0.5
    pairs = open_folder(TUM, max_image_dim=320)
    assert isinstance(pairs, PairsDataset)
    assert pairs[0].image0.shape == (240, 320, 3)


def test_synthetic_train_and_val_are_disjoint_and_sized():
    cfg = DataConfig(
        synthetic_pairs=5,
        synthetic_val_pairs=3,
        image_height=60,
        image_width=80,
        seed=2,
    )
    train, val = build_dataset(cfg, "train"), build_dataset(cfg, "val")
    assert isinstance(train, SyntheticDataset) and isinstance(train, PairDataset)
    assert (len(train), len(val)) == (5, 3)
    seeds_train = {train.seed(i) for i in range(len(train))}
    seeds_val = {val.seed(i) for i in range(len(val))}
    assert not seeds_train & seeds_val
    other = build_dataset(DataConfig(synthetic_pairs=5, seed=3), "train")
    assert not seeds_train & {other.seed(i) for i in range(len(other))}
    assert train[0].image0.shape == (60, 80, 3)
    assert not np.array_equal(train[0].image0, val[0].image0)
    resized = build_dataset(DataConfig(synthetic_pairs=2, max_image_dim=160), "train")
    assert resized[0].image0.shape == (120, 160, 3)


def test_real_sources_and_val_path():
    cfg = DataConfig(source="yi", path=str(REICHSTAG), max_image_dim=320)
    train = build_dataset(cfg, "train")
    assert isinstance(train, YiDataset) and len(train) == 45
    assert max(train[0].image0.shape[:2]) == 320
    # No val_path: synthetic validation pairs.
    assert isinstance(build_dataset(cfg, "val"), SyntheticDataset)
    cfg = DataConfig(source="yi", path=str(REICHSTAG), val_path=str(TUM))
    assert isinstance(build_dataset(cfg, "val"), PairsDataset)
    cfg = DataConfig(source="pairs", path=str(TUM))
    assert isinstance(build_dataset(cfg, "train"), PairsDataset)


def test_config_errors():
    with pytest.raises(ConfigError) as e:
        build_dataset(DataConfig(source="megadepth"), "train")
    assert "synthetic, yi, pairs" in str(e.value)
    with pytest.raises(ConfigError, match="data.path"):
        build_dataset(DataConfig(source="yi"), "train")
    with pytest.raises(ConfigError, match="pairs layout"):
        build_dataset(DataConfig(source="yi", path=str(TUM)), "train")
    with pytest.raises(ValueError, match="train, val"):
        build_dataset(DataConfig(), "test")


def test_colmap_and_nerf_layouts(tmp_path):
    import warnings

    from common.data import ColmapDataset, NerfDataset

    room = SHARED_TRAIN / "room"
    fox = SHARED_TRAIN / "fox"
    assert detect_layout(room) == "colmap" and detect_layout(fox) == "nerf"
    assert detect_layout(room / "sparse" / "0") == "colmap"
    ds = build_dataset(DataConfig(source="colmap", path=str(room)), "train")
    assert isinstance(ds, ColmapDataset) and len(ds) == 239
    # Config fields override the reader's defaults one by one.
    cfg = DataConfig(source="colmap", path=str(room), max_angle=20.0)
    assert ds.bounds.max_angle == 40.0
    narrow = build_dataset(cfg, "train")
    assert narrow.bounds.max_angle == 20.0 and narrow.bounds.min_overlap == 0.1
    assert 0 < len(narrow) < len(ds)
    # A validation folder keeps the reader's defaults: the pairs rfp eval reads.
    held = build_dataset(replace(cfg, path=str(fox), val_path=str(room)), "val")
    assert held.bounds.max_angle == 40.0 and len(held) == 239
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = build_dataset(
            DataConfig(source="colmap", path=str(room), val_path=str(fox)), "val"
        )
    assert isinstance(ds, NerfDataset) and ds.bounds.min_overlap == 0.3
    with pytest.raises(ConfigError, match="holds the colmap layout"):
        build_dataset(DataConfig(source="nerf", path=str(room)), "train")
