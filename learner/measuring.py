"""The set-up the measurements of ``rfp diagnose`` share."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from common.config import Config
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
