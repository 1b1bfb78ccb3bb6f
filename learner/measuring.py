"""The set-up the measurements of ``rfp diagnose`` share."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from common.config import Config
from common.models.base import FeatureNet
from common.models.registry import build_backbone
from learner.learner import Learner
from rollout.pool import BlackBox, make_pool


@contextmanager
def measuring(config: Config) -> Iterator[tuple[Learner, BlackBox]]:
    """The configured network's :class:`Learner` on the CPU and the configured
    black box, closed on the way out: what the measurements of ``rfp diagnose``
    (``snr``, ``transfer``, ``reward``) draw and score with."""
    model, _ = build_backbone(config.model)
    learner = Learner(config, model, "cpu")
    blackbox = make_pool(config)
    try:
        yield learner, blackbox
    finally:
        blackbox.close()


def weights_networks(config: Config, specs: tuple[str, ...]) -> dict[str, FeatureNet]:
    """The configured backbone under each ``--weights`` file, ``[NAME=]PATH``
    (named by the file's stem when no NAME is given): the networks that ``shift``
    and ``objective`` set against the configured one. A name given twice is
    refused, since the second network would silently replace the first."""
    models: dict[str, FeatureNet] = {}
    for spec in specs:
        name, _, path = spec.rpartition("=")
        name = name or Path(path).stem
        if name in models:
            raise ValueError(f"--weights {spec!r}: the name {name!r} is taken")
        model_cfg = dataclasses.replace(config.model, weights=path)
        models[name], _ = build_backbone(model_cfg)
    return models


def scene_indices(scenes: Sequence[str]) -> dict[str, np.ndarray]:
    """Each scene's pair indices into ``scenes`` (one name per pair), the scenes
    in the order they first appear: the per-scene rows of the measurements."""
    names = np.asarray(scenes)
    return {s: np.flatnonzero(names == s) for s in dict.fromkeys(scenes)}
