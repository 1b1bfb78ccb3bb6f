"""The rollout pool's bookkeeping, without Ray: how a dispatch is split into
chunks, what the pool counts, and when a wait that the cluster cannot end stops
the run. :mod:`rollout.actor` uses them around its Ray calls; tests build them
directly."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.errors import RunStopped


def split_chunks(n: int, parts: int) -> list[tuple[int, int]]:
    """Contiguous ``[start, stop)`` ranges of ``n`` items over ``parts`` actors."""
    bounds = np.linspace(0, n, parts + 1).round().astype(int)
    return [
        (int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a
    ]


class Stall:
    """Time since a wait stopped making progress while the cluster could not place
    the actors waited for; past ``timeout_s`` the run stops (:class:`RunStopped`).

    Ray keeps the calls of an actor whose node died and re-creates the actor as
    soon as some node offers its resources: a node that comes back in time costs
    the wait only, and the results are the ones an undisturbed run gets.

    Args:
        lacking: what the live cluster lacks for the actors waited for, in words,
            or None when it can place them all (asked at every check).
        timeout_s: how long a wait may go without progress while something lacks.
        what: the wait, for the messages.
    """

    def __init__(
        self, lacking: Callable[[], str | None], timeout_s: float, what: str
    ) -> None:
        self.lacking, self.timeout_s, self.what = lacking, timeout_s, what
        self.since: float | None = None
        self.waited_s = 0.0

    def check(self) -> None:
        lack = self.lacking()
        now = time.monotonic()
        if lack is None:
            self.since = None  # slow, not stuck: every actor can be placed
            return
        if self.since is None:
            self.since = now
            print(
                f"rollout: {self.what} wait for actors the cluster cannot place: "
                f"it lacks {lack} (a node lost?); waiting up to "
                f"{self.timeout_s:g} s for it to come back",
                file=sys.stderr,
                flush=True,
            )
            return
        self.waited_s = now - self.since
        if self.waited_s > self.timeout_s:
            raise RunStopped(
                f"the rollout actors are lost and the Ray cluster cannot re-create "
                f"them: it lacks {lack} for {self.waited_s:.0f} s "
                f"(train.node_timeout_s={self.timeout_s:g}); their node is gone. "
                "Start a node that offers these resources, then resume the run"
            )

    def reset(self) -> None:
        self.since = None


@dataclass
class PoolStats:
    calls: int = 0
    restarts: int = 0
    resubmitted: int = 0
    #: Calls that Ray's memory monitor killed (also counted in ``restarts``).
    oom_kills: int = 0
    #: Results received, and tasks dispatched, over every gather so far.
    returned: int = 0
    dispatched: int = 0
    #: Busy seconds of each actor in the last :meth:`RolloutPool.gather`.
    busy_s: list[float] = field(default_factory=list)
    #: Busy seconds of each actor over every gather so far (a training step has
    #: one gather per micro-batch: its utilisation is the difference).
    busy_total_s: list[float] = field(default_factory=list)
