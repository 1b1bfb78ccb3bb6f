"""The whole training configuration checked at once, when it is loaded: names
against the registries (estimators, backbones, data sources, baselines, wandb
modes), counts and ranges, and that every given path exists. A bad value fails
here, before a run directory is made or Ray starts, with the valid choices."""

from __future__ import annotations

import re
from pathlib import Path

from common.config import (
    BASELINES,
    CANDIDATES,
    KEYPOINT_CREDITS,
    REWARDS,
    WANDB_MODES,
    Config,
    ConfigError,
)
from common.data import SOURCES
from common.data.multi import split_entries
from common.estimators import estimator_names
from common.models.registry import BACKBONES

#: ``train.device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def _choice(key: str, value: str, choices) -> str | None:
    if value in choices:
        return None
    return f"{key}: {value!r} is not one of {', '.join(sorted(choices))}"


def config_problems(config: Config) -> list[str]:
    """Every problem of ``config``, one line each (empty: none)."""
    d, m, s, e, t, w = (
        config.data,
        config.model,
        config.sampling,
        config.estimator,
        config.train,
        config.wandb,
    )
    out = [
        _choice("data.source", d.source, SOURCES),
        _choice("model.backbone", m.backbone, BACKBONES),
        _choice("sampling.baseline", s.baseline, BASELINES),
        _choice("sampling.candidates", s.candidates, CANDIDATES),
        _choice("sampling.reward", s.reward, REWARDS),
        _choice("sampling.keypoint_credit", s.keypoint_credit, KEYPOINT_CREDITS),
        _choice("estimator.name", e.name, estimator_names()),
        _choice("wandb.mode", w.mode, WANDB_MODES),
    ]
    if t.max_staleness not in (0, 1):
        out.append(f"train.max_staleness: 0 or 1, got {t.max_staleness}")
    if not DEVICE.fullmatch(t.device):
        out.append(f"train.device: {t.device!r} is not auto, cpu, cuda or cuda:N")
    positive = {
        "sampling.num_keypoints": s.num_keypoints,
        "sampling.keypoint_samples": s.keypoint_samples,
        "sampling.match_samples": s.match_samples,
        "sampling.num_candidates": s.num_candidates,
        "estimator.max_iterations": e.max_iterations,
        "estimator.hypotheses": e.hypotheses,
        "train.iterations": t.iterations,
        "train.batch_size": t.batch_size,
        "train.micro_batch_size": t.micro_batch_size,
        "train.checkpoint_every": t.checkpoint_every,
        "train.log_every": t.log_every,
    }
    out += [f"{k}: must be at least 1, got {v}" for k, v in positive.items() if v < 1]
    non_negative = {
        "train.workers": t.workers,
        "train.val_every": t.val_every,
        "wandb.image_every": w.image_every,
    }
    out += [
        f"{k}: must be at least 0, got {v}" for k, v in non_negative.items() if v < 0
    ]
    if d.pairs_per_scene is not None and d.pairs_per_scene < 1:
        out.append(f"data.pairs_per_scene: at least 1 or null, got {d.pairs_per_scene}")
    if d.split_images is not None and d.split_images < 2:
        out.append(f"data.split_images: at least 2 or null, got {d.split_images}")
    if d.split_images is not None and d.source == "synthetic":
        out.append("data.split_images: needs real folders (data.source is synthetic)")
    if not 0.0 < d.augment_scale <= 1.0:
        out.append(f"data.augment_scale: in (0, 1], got {d.augment_scale}")
    if not 0.0 <= d.augment_photometric <= 1.0:
        out.append(f"data.augment_photometric: in [0, 1], got {d.augment_photometric}")
    for key, value in (
        ("sampling.advantage_std_floor", s.advantage_std_floor),
        ("sampling.spread", s.spread),
        ("sampling.loss_cap", s.loss_cap),
        ("sampling.match_threshold", s.match_threshold),
    ):
        if value is not None and not value > 0:
            out.append(f"{key}: above 0 or null, got {value}")
    if s.false_match_penalty < 0:
        out.append(
            f"sampling.false_match_penalty: at least 0, got {s.false_match_penalty}"
        )
    if s.keypoint_credit == "marginal" and not s.replacement:
        out.append(
            "sampling.keypoint_credit: marginal needs sampling.replacement=true "
            "(without replacement a draw's absence changes the others' odds)"
        )
    if s.monitor_samples is not None:
        if s.reward != "matches" or t.train_ngransac:
            out.append(
                "sampling.monitor_samples: only with sampling.reward=matches and "
                "train.train_ngransac=false (every other run's loss trains)"
            )
        if not 1 <= s.monitor_samples <= s.keypoint_samples:
            out.append(
                "sampling.monitor_samples: in [1, sampling.keypoint_samples="
                f"{s.keypoint_samples}] or null, got {s.monitor_samples}"
            )
    if not 0 < s.match_fraction <= 1:
        out.append(f"sampling.match_fraction: in (0, 1], got {s.match_fraction}")
    if d.source != "synthetic" and d.path is None:
        out.append(f"data.path: required for data.source={d.source}")
    paths = {
        "model.weights": m.weights,
        "estimator.ngransac_weights": e.ngransac_weights,
    }
    for key, path in paths.items():
        if path is not None and not Path(path).exists():
            out.append(f"{key}: {path} does not exist")
    for key, text in (("data.path", d.path), ("data.val_path", d.val_path)):
        out += _data_path_problems(key, text)
    return [p for p in out if p]


def _data_path_problems(key: str, text: str | None) -> list[str]:
    """Each folder of a data path (a comma-separated ``[FORMAT:]PATH`` list, as
    ``data.source=multi`` and validation lists read it) that does not exist."""
    if text is None:
        return []
    try:
        entries = split_entries(text)
    except ValueError as e:
        return [f"{key}: {e}"]
    return [
        f"{key}: {path} does not exist"
        for _, path in entries
        if not Path(path).exists()
    ]


def check_config(config: Config) -> Config:
    """``config`` if it has no problem, else a ConfigError listing them all."""
    problems = config_problems(config)
    if problems:
        raise ConfigError("; ".join(problems))
    return config
