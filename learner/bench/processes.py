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

from common.config import EstimatorConfig
from common.types import RolloutTask
from rollout.worker import RolloutWorker


def _serve(cfg: EstimatorConfig, inbox, outbox) -> None:
    worker = RolloutWorker(cfg, limit_threads=True)
    for tasks, start_at in iter(inbox.get, None):
        # Start together: the first process would otherwise run alone while the
        # second is still being handed its chunk.
        while time.time() < start_at:
            time.sleep(0.001)
        t0 = time.time()
        for task in tasks:
            worker.run_one(task)
        outbox.put((os.getpid(), t0, time.time()))


class ProcessPool:
    """``n`` plain processes, each with its own inbox, that run a task list split
    into ``n`` chunks (chunk ``i`` in process ``i``).

    Args:
        cfg: the estimator, as the actors have it.
        n: processes.
    """

    def __init__(self, cfg: EstimatorConfig, n: int) -> None:
        context = multiprocessing.get_context("spawn")
        self.outbox = context.Queue()
        self.inboxes = [context.Queue() for _ in range(n)]
        self.processes = [
            context.Process(target=_serve, args=(cfg, q, self.outbox), daemon=True)
            for q in self.inboxes
        ]
        for p in self.processes:
            p.start()

    def run(self, tasks: list[RolloutTask]) -> float:
        """Wall seconds from the first chunk's start to the last chunk's end."""
        size = -(-len(tasks) // len(self.inboxes))
        chunks = [tasks[i : i + size] for i in range(0, len(tasks), size)]
        start_at = time.time() + 0.2
        for inbox, chunk in zip(self.inboxes, chunks, strict=False):
            inbox.put((chunk, start_at))
        done = [self.outbox.get(timeout=600) for _ in chunks]
        return max(end for _, _, end in done) - min(start for _, start, _ in done)

    def close(self) -> None:
        for inbox in self.inboxes:
            inbox.put(None)
        for p in self.processes:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
