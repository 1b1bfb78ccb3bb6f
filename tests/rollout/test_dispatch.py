"""The pool's bookkeeping without Ray: chunks, and when a wait stops the run."""

from __future__ import annotations

import time

import pytest

from common.errors import RunStopped
from rollout.dispatch import Stall, split_chunks


def test_split_chunks_covers_everything_once():
    assert split_chunks(10, 3) == [(0, 3), (3, 7), (7, 10)]
    assert split_chunks(2, 4) == [(0, 1), (1, 2)]
    assert split_chunks(0, 2) == []


def test_a_wait_stops_only_after_the_cluster_lacks_the_actors_for_the_timeout(capsys):
    lack = ["CPU 2 (the cluster has 1)"]
    stall = Stall(lambda: lack[0], timeout_s=0.2, what="a step's")
    stall.check()  # first sight of the shortfall: said once, the clock starts
    assert "it lacks CPU 2 (the cluster has 1)" in capsys.readouterr().err
    stall.check()
    # The node is back: a slow wait, not a stuck one, so the clock stops.
    lack[0] = None
    time.sleep(0.25)
    stall.check()
    assert stall.since is None
    lack[0] = "rollout 2 (the cluster has 0)"
    stall.check()
    time.sleep(0.1)
    stall.check()  # 0.1 s of 0.2: still waiting
    time.sleep(0.15)
    with pytest.raises(RunStopped, match=r"lacks rollout 2 .*node_timeout_s=0.2\)"):
        stall.check()


def test_progress_resets_the_clock():
    stall = Stall(lambda: "CPU 1 (the cluster has 0)", timeout_s=0.1, what="x")
    stall.check()
    time.sleep(0.15)
    stall.reset()  # a result arrived
    stall.check()
    stall.check()  # 0 s since the reset: no stop
    assert stall.waited_s < 0.1
