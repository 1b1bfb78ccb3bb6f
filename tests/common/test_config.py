from __future__ import annotations

import dataclasses

import pytest

from common.config import (
    Config,
    ConfigError,
    field_docs,
    flat_keys,
    load_config,
    preset_path,
    save_config,
)


def test_defaults_and_overrides():
    c = load_config(
        None,
        [
            "train.iterations=7",
            "sampling.match_fraction=0.25",
            "wandb.tags=a,b",
            "model.weights=null",
            "train.train_features=false",
        ],
    )
    assert c.train.iterations == 7
    assert c.sampling.match_fraction == 0.25
    assert c.wandb.tags == ("a", "b")
    assert c.model.weights is None
    assert c.train.train_features is False
    assert Config().sampling.num_keypoints == 600


def test_unknown_key_fails_and_lists_valid_ones(tmp_path):
    with pytest.raises(ConfigError, match="train.foo.*train.iterations"):
        load_config(None, ["train.foo=1"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  itrations: 3\n")
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    assert "bad.yaml" in str(e.value) and "train.itrations" in str(e.value)
    assert "train.iterations" in str(e.value)


def test_bad_values_name_the_key():
    with pytest.raises(ConfigError, match="train.iterations"):
        load_config(None, ["train.iterations=many"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["train.iterations"])


def test_frozen_and_documented():
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.train.iterations = 3  # type: ignore[misc]
    for key, (_, doc) in flat_keys().items():
        assert doc, f"{key} has no docstring"
    assert "Optimiser steps" in field_docs(type(c.train))["iterations"]


def test_presets_load_and_round_trip(tmp_path):
    for name in ("default", "paper"):
        c = load_config(preset_path(name))
        path = tmp_path / f"{name}.yaml"
        save_config(c, path)
        assert load_config(path) == c
    paper = load_config(preset_path("paper"))
    assert paper.train.lr_features == 1e-7
    assert paper.sampling.keypoint_samples * paper.sampling.match_samples == 9
    assert paper.train.iterations == 150000
    assert paper.model.backbone == "superpoint"
    # A fresh install fine-tunes pretrained XFeat (issue 14), in code and presets.
    assert Config().model.backbone == "xfeat"
    for name in ("default", "local"):
        assert load_config(preset_path(name)).model.backbone == "xfeat"
