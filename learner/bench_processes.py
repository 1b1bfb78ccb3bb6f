"""What the hardware gives parallel black-box work, without Ray (``rfp bench`` §2).

Plain OS processes (spawned, one OpenCV/torch/BLAS thread each, as in an actor) run
the same tasks as the rollout actors, each a contiguous chunk. Their speed-up over
one process is the machine's ceiling for the actors: on a VM whose cores slow each
other down (shared caches, frequency, a busy host) two processes do not give 2x,
and no scheduling of actors can beat that. The actors' speed-up over this one is
what Ray and our pool cost.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

from common.config import EstimatorConfig
from common.types import RolloutTask

_WORKER = None


def _init(cfg: EstimatorConfig) -> None:
    global _WORKER
    from rollout.worker import RolloutWorker

    _WORKER = RolloutWorker(cfg, limit_threads=True)


def _run_chunk(tasks: list[RolloutTask], start_at: float) -> tuple[int, float, float]:
    # Start together: the first process would otherwise run alone while the
    # second is still being handed its chunk.
    while time.time() < start_at:
        time.sleep(0.001)
    t0 = time.time()
    for task in tasks:
        _WORKER.run_one(task)
    return os.getpid(), t0, time.time()


class ProcessPool:
    """``n`` plain processes that run a task list split into ``n`` chunks.

    Args:
        cfg: the estimator, as the actors have it.
        n: processes.
    """

    def __init__(self, cfg: EstimatorConfig, n: int) -> None:
        self.n = n
        self.executor = ProcessPoolExecutor(
            n,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init,
            initargs=(cfg,),
        )

    def run(self, tasks: list[RolloutTask]) -> float:
        """Wall seconds from the first chunk's start to the last chunk's end.

        Raises RuntimeError when two chunks ran in the same process (then the
        figure would not be ``n`` processes' work).
        """
        size = -(-len(tasks) // self.n)
        chunks = [tasks[i : i + size] for i in range(0, len(tasks), size)]
        start_at = time.time() + 0.2
        futures = [self.executor.submit(_run_chunk, c, start_at) for c in chunks]
        done = [f.result() for f in futures]
        if len({pid for pid, _, _ in done}) != len(chunks):
            raise RuntimeError("bench: two chunks ran in the same process")
        return max(end for _, _, end in done) - min(start for _, start, _ in done)

    def close(self) -> None:
        self.executor.shutdown()
