"""Where a step's runs execute: in-process (``train.workers = 0``) or on Ray actors,
behind one interface, and the :class:`Runtime` that chooses them from the config.

Both pools expose ``submit(tasks) -> handle``, ``gather(handle) -> results``
(results in task order), ``run(tasks)`` and ``close()``; the training loop does not
know which one it has. Ray is imported only when a configuration asks for actors:
an in-process run never loads it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Protocol

import torch

from common.config import Config, EstimatorConfig
from common.types import RolloutResult, RolloutTask
from rollout.evaluator import InlineValidator, PairEvaluator
from rollout.resources import check_memory, machine_mb
from rollout.worker import RolloutWorker


class BlackBox(Protocol):
    def run(self, tasks: list[RolloutTask]) -> list[RolloutResult]: ...

    def submit(self, tasks: list[RolloutTask]) -> object:
        """Start the runs; a handle for :meth:`gather`."""

    def gather(self, handle: object) -> list[RolloutResult]:
        """Wait for a handle's runs; results in task order."""

    def close(self) -> None: ...


class InProcessPool:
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


def make_pool(config: Config) -> BlackBox:
    """The pool ``config.train.workers`` asks for (0: in-process)."""
    if config.train.workers == 0:
        return InProcessPool(config.estimator)
    from rollout.actor import RolloutPool  # Ray only when actors are asked for

    return RolloutPool.from_config(config)


def _attached(tc) -> bool:
    """True when training attaches to a cluster rather than a local instance."""
    address = tc.ray_address or os.environ.get("RAY_ADDRESS")
    return bool(address) and address != "local"


class Runtime:
    """Where the black box and the validation run: in-process for ``workers = 0``,
    else Ray actors (a local instance on 127.0.0.1, or the cluster attached to).

    A cluster that cannot hold the actors is an error here, before any actor
    starts (``rollout.ray_session.check_resources``), not a run that waits forever.
    """

    def __init__(self, config: Config, blackbox: BlackBox | None = None) -> None:
        self.started_ray = False
        self.validator = None
        self.torch_threads = torch.get_num_threads()
        self.own_blackbox = blackbox is None
        self.blackbox = blackbox
        try:
            self._start(config, blackbox)
        except BaseException:
            self.close()
            raise

    def _start(self, config: Config, blackbox: BlackBox | None) -> None:
        tc = config.train
        if tc.workers > 0:
            from rollout.ray_session import check_resources, start_ray

            cores = os.cpu_count() or 1
            if not _attached(tc):
                # Before a local instance starts its workers, not after.
                check_memory(tc.workers, tc.val_every > 0, machine_mb(), "this machine")
                if tc.workers > cores:
                    print(
                        f"train.workers={tc.workers} on a machine with {cores} "
                        "CPUs: the actors share cores (each step takes longer; "
                        "the results are the same)",
                        file=sys.stderr,
                    )
            # +1 logical CPU for the evaluator actor, which works only every
            # val_every steps.
            self.started_ray = start_ray(tc.ray_address, num_cpus=tc.workers + 1)
            check_resources(tc.workers, tc.val_every > 0, tc.rollout_resource)
            if self.started_ray and tc.device != "cuda" and not _attached(tc):
                # Local instance: the actors share this machine's cores with the
                # learner; torch's pool collapses when its threads are preempted
                # (measured by rfp bench), so leave the actors their cores.
                torch.set_num_threads(max(1, (os.cpu_count() or 1) - tc.workers))
        self.blackbox = blackbox or make_pool(config)
        if tc.val_every > 0:
            if tc.workers > 0:
                from rollout.actor import AsyncValidator

                self.validator = AsyncValidator(config)
            else:
                self.validator = InlineValidator(config)

    def close(self) -> None:
        if self.validator is not None:
            self.validator.close()
            self.validator = None
        if self.own_blackbox and self.blackbox is not None:
            self.blackbox.close()
            self.blackbox = None
        torch.set_num_threads(self.torch_threads)
        if self.started_ray:
            from rollout.ray_session import stop_ray

            stop_ray()
            self.started_ray = False


def evaluate_pairs(
    cfg,
    evaluator: PairEvaluator,
    items: list[tuple[int, int, int]],
    on_done: Callable[[], None] | None = None,
    call: str = "evaluate",
    args: tuple = (),
) -> list[dict]:
    """Records of ``items`` ``(dataset, pair, index)`` in order: in this process
    with ``evaluator`` for ``cfg.workers = 0``, else on ``cfg.workers`` Ray actors
    (one :class:`PairEvaluator` each; the same records, since each pair's seed
    depends on its index only). ``call`` names the evaluator's method, given the
    item and then ``args``."""
    if cfg.workers > 0:
        from rollout.actor import evaluate_on_actors  # Ray only when asked for

        return evaluate_on_actors(cfg, items, cfg.workers, on_done, call, args)
    out = []
    for d, i, index in items:
        out.append(getattr(evaluator, call)(d, i, index, *args))
        if on_done is not None:
            on_done()
    return out
