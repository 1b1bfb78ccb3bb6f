"""Where the learner's tasks run: in-process (``workers = 0``) or on Ray actors.

Both expose ``run(tasks) -> results`` (results in task order) and ``close()``; the
training loop does not know which one it has.
"""

from __future__ import annotations

import resource
from typing import Protocol

from common.config import Config, EstimatorConfig
from common.types import RolloutResult, RolloutTask
from rollout.worker import RolloutWorker


class BlackBox(Protocol):
    def run(self, tasks: list[RolloutTask]) -> list[RolloutResult]: ...

    def submit(self, tasks: list[RolloutTask]) -> object:
        """Start the runs; a handle for :meth:`gather`."""

    def gather(self, handle: object) -> list[RolloutResult]:
        """Wait for a handle's runs; results in task order."""

    def close(self) -> None: ...


class InProcessBlackBox:
    """The black box in the learner's own process (debugging, unit tests)."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.worker = RolloutWorker(cfg, limit_threads=False)

    def run(self, tasks: list[RolloutTask]) -> list[RolloutResult]:
        return self.worker.run(tasks)

    def submit(self, tasks: list[RolloutTask]) -> list[RolloutResult]:
        # In-process there is nothing to overlap with: run now, hand back later.
        return self.worker.run(tasks)

    def gather(self, handle: list[RolloutResult]) -> list[RolloutResult]:
        return handle

    def close(self) -> None:
        pass


def make_blackbox(config: Config) -> BlackBox:
    if config.train.workers == 0:
        return InProcessBlackBox(config.estimator)
    from rollout.actor import RolloutPool  # Ray only at the edge

    return RolloutPool.from_config(config)


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
