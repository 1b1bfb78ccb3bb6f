"""What a run's actors need from the machine or cluster, checked before they
start (no Ray here: the local check runs before a Ray instance exists)."""

from __future__ import annotations

import os

from common.config import ConfigError

#: Memory one actor process is counted with, MB, when a run checks that the
#: machine or cluster can hold its actors: the tests' SuperPoint runs measured a
#: rollout actor's peak RSS at 364 MB and the evaluator's at 458 MB
#: (``system/*_peak_rss_mb_max``). The check catches a run asking for several
#: times what there is, not a few per cent.
ACTOR_MB = 400


def check_memory(workers: int, evaluator: bool, have_mb: float, where: str) -> None:
    """A ConfigError when ``workers`` rollout actors (and the evaluator) need more
    than ``have_mb`` of memory (0: unknown, no check)."""
    need_mb = (workers + evaluator) * ACTOR_MB
    if have_mb and need_mb > have_mb:
        actors = f"{workers} rollout actors" + (" + 1 evaluator" if evaluator else "")
        raise ConfigError(
            f"train.workers={workers}: {actors} need about {need_mb / 1024:.1f} GiB "
            f"({ACTOR_MB} MB each) but {where} has {have_mb / 1024:.1f} GiB of "
            "memory: lower train.workers"
        )


def machine_mb() -> float:
    """This machine's physical memory, MB (0 where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20
    except (ValueError, OSError, AttributeError):
        return 0.0
