"""Several data folders as one dataset (``data.source=multi``, lists in
``data.val_path``)."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.data import PairsDataset, build_dataset
from common.data.multi import ConcatDataset, split_entries
from tests.conftest import SHARED

TRAIN = SHARED / "data" / "train"
FOUNTAIN = TRAIN / "strecha" / "fountain_p11"
DDAD = TRAIN / "ddad_scene_02"


def test_split_entries_reads_formats():
    assert split_entries("a, pairs:b ,colmap:/c/d") == [
        (None, "a"),
        ("pairs", "b"),
        ("colmap", "/c/d"),
    ]
    # A colon that is not a format is part of the path.
    assert split_entries("x:y") == [(None, "x:y")]
    with pytest.raises(ValueError, match="empty entry"):
        split_entries("a,,b")


def test_concat_follows_its_folders():
    one, two = PairsDataset(FOUNTAIN), PairsDataset(DDAD)
    both = ConcatDataset([one, two])
    assert len(both) == len(one) + len(two) == 29 + 18
    for i, (d, j) in {0: (one, 0), 28: (one, 28), 29: (two, 0), 46: (two, 17)}.items():
        got, want = both[i], d[j]
        assert (got.scene, got.name) == (want.scene, want.name)
        assert np.array_equal(got.T_0to1, want.T_0to1)
    with pytest.raises(IndexError):
        both[47]


def test_build_dataset_multi_and_val_lists():
    config = load_config(
        None,
        [
            "data.source=multi",
            f"data.path=pairs:{FOUNTAIN},{DDAD}",
            f"data.val_path={DDAD}",
            "data.max_image_dim=320",
        ],
    )
    train = build_dataset(config.data, "train")
    assert len(train) == 47
    assert {train[0].scene, train[46].scene} == {"fountain_p11", "ddad_scene_02"}
    assert max(train[46].image0.shape[:2]) == 320
    val = build_dataset(config.data, "val")
    assert len(val) == 18 and val[0].scene == "ddad_scene_02"


def test_a_wrong_layout_is_named():
    config = load_config(None, ["data.source=colmap", f"data.path={FOUNTAIN}"])
    with pytest.raises(ConfigError, match="pairs layout"):
        build_dataset(config.data, "train")


def test_spread_indices():
    from common.data.multi import spread_indices

    assert spread_indices(10, None) == list(range(10))
    assert spread_indices(10, 20) == list(range(10))
    assert spread_indices(10, 4) == [0, 2, 5, 7]
    assert spread_indices(97, 97) == list(range(97))
    with pytest.raises(ValueError):
        spread_indices(5, 0)
