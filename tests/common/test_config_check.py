"""The whole configuration checked when it is loaded: every problem named with
the valid choices, and a bad value stops ``rfp train`` before the run directory
or Ray exists."""

from __future__ import annotations

import sys

import pytest

from common.config import (
    Config,
    ConfigError,
    load_config,
    preset_path,
    with_overrides,
)
from common.config_check import check_config, config_problems
from learner import train
from tests.conftest import DISK_WEIGHTS


def test_the_defaults_and_every_preset_pass():
    assert config_problems(Config()) == []
    for name in ("default", "local", "paper"):
        assert config_problems(load_config(preset_path(name))) == [], name


def test_every_problem_is_named_with_its_choices(tmp_path):
    bad = with_overrides(
        Config(),
        model=dict(backbone="vgg", weights=str(tmp_path / "none.pth")),
        sampling=dict(
            baseline="median",
            match_fraction=0.0,
            advantage_std_floor=0,
            spread=-1,
            loss_cap=0,
        ),
        estimator=dict(name="magsac"),
        train=dict(max_staleness=2, workers=-1, device="gpu", batch_size=0),
        wandb=dict(mode="on"),
        data=dict(
            source="pairs", pairs_per_scene=0, augment_scale=0, augment_photometric=2
        ),
    )
    problems = config_problems(bad)
    expected = [
        "model.backbone: 'vgg' is not one of disk, superpoint, xfeat",
        "sampling.baseline: 'median' is not one of loo, mean",
        "estimator.name: 'magsac' is not one of ngransac, opencv-magsac, "
        "opencv-ransac, poselib",
        "wandb.mode: 'on' is not one of auto, disabled, offline, online",
        "train.max_staleness: 0 or 1, got 2",
        "train.device: 'gpu' is not auto, cpu, cuda or cuda:N",
        "train.batch_size: must be at least 1, got 0",
        "train.workers: must be at least 0, got -1",
        "data.pairs_per_scene: at least 1 or null, got 0",
        "data.augment_scale: in (0, 1], got 0",
        "data.augment_photometric: in [0, 1], got 2",
        "sampling.advantage_std_floor: above 0 or null, got 0",
        "sampling.spread: above 0 or null, got -1",
        "sampling.loss_cap: above 0 or null, got 0",
        "sampling.match_fraction: in (0, 1], got 0.0",
        "data.path: required for data.source=pairs",
        f"model.weights: {tmp_path / 'none.pth'} does not exist",
    ]
    assert problems == expected
    with pytest.raises(ConfigError) as e:
        check_config(bad)
    assert str(e.value) == "; ".join(expected)
    disk = dict(backbone="disk", weights=str(DISK_WEIGHTS))
    fine = with_overrides(Config(), model=disk)
    assert check_config(fine) is fine


def test_lists_of_data_folders_are_checked_folder_by_folder(tmp_path):
    # data.source=multi and validation lists: [FORMAT:]PATH entries, commas between.
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    fine = with_overrides(
        Config(),
        data=dict(
            source="multi", path=f"pairs:{a},colmap:{b}", val_path=f"{a},nerf:{b}"
        ),
    )
    assert config_problems(fine) == []
    bad = with_overrides(
        Config(),
        data=dict(
            source="multi", path=f"pairs:{a},colmap:{tmp_path / 'c'}", val_path=f"{a},"
        ),
    )
    assert config_problems(bad) == [
        f"data.path: {tmp_path / 'c'} does not exist",
        f"data.val_path: {str(a) + ','!r}: an empty entry in the list of data folders",
    ]


def test_a_bad_value_stops_training_before_ray_and_the_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    config = load_config(
        None, ["train.workers=2", "estimator.name=magsac", f"run_dir={run_dir}"]
    )
    ray_before = "ray" in sys.modules and sys.modules["ray"].is_initialized()
    with pytest.raises(ConfigError, match="estimator.name: 'magsac'"):
        train.main(config)
    assert not run_dir.exists()
    if "ray" in sys.modules:  # the session's instance, if a Ray test started it
        assert sys.modules["ray"].is_initialized() == ray_before
