"""A training driver SIGKILLed at a random point inside a step, then resumed with
``--resume``: the final weights and every step's metrics are bit-identical to an
uninterrupted run with the same seed (both runs are subprocesses of the same
command line, so they run with the same threads and environment)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.chaos import differing_steps, differing_weights
from tests.helpers.configs import FAST

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
ITERATIONS = 7
ARGS = [a for kv in FAST for a in ("--set", kv)] + [
    "--set",
    "train.checkpoint_every=3",
    "--iterations",
    str(ITERATIONS),
    "--wandb",
    "disabled",
]


def _train(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "learner", "train", *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _steps(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    out = []
    for ln in path.read_text().splitlines():
        try:
            out.append(json.loads(ln))
        except json.JSONDecodeError:
            pass  # a line being written
    return out


def test_driver_killed_inside_a_step_resumes_bit_identically(tmp_path):
    straight = tmp_path / "straight"
    t0 = time.perf_counter()
    p = _train(*ARGS, "--run-dir", str(straight))
    assert p.wait(timeout=600) == 0, p.stderr.read()
    straight_s = time.perf_counter() - t0
    step_s = float(np.median([r["system/step_time"] for r in _steps(straight)]))

    # Killed after step 4 was logged (the checkpoint is step 3's), at a random
    # fraction of a step later: inside step 5, or 6 if step 5 was quick.
    seed = int(time.time())
    delay = float(np.random.default_rng(seed).uniform(0.05, 0.95)) * step_s
    killed = tmp_path / "killed"
    t0 = time.perf_counter()
    p = _train(*ARGS, "--run-dir", str(killed))
    deadline = time.time() + 600
    while len(_steps(killed)) < 4:
        assert p.poll() is None, p.stderr.read()
        assert time.time() < deadline
        time.sleep(0.01)
    # The delay comes from the straight run's step time; on a machine whose load
    # changes between the runs it may span several steps of this one, so step 5
    # being logged ends it early (the kill is then inside step 6, still before
    # step 6's checkpoint).
    end = time.perf_counter() + delay
    while time.perf_counter() < end and len(_steps(killed)) < 5:
        time.sleep(0.01)
    assert p.poll() is None, "the run ended before the kill"
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=60)
    logged = len(_steps(killed))
    state = torch.load(killed / "checkpoints" / "last.pt", weights_only=True)
    assert state["learner"]["step"] == 3 and logged < ITERATIONS, (seed, logged)
    assert not (killed / "weights").exists()

    p = _train("--resume", str(killed), "--wandb", "disabled")
    assert p.wait(timeout=600) == 0, p.stderr.read()
    killed_s = time.perf_counter() - t0
    assert [r["step"] for r in _steps(killed)] == list(range(1, ITERATIONS + 1))
    assert differing_steps(straight, killed) == {}, seed
    assert differing_weights(straight, killed) == []
    print(
        f"killed {delay:.2f} s ({delay / step_s:.0%} of a step) after step 4 "
        f"(seed {seed}); {logged} steps logged at the kill, resumed from step 3; "
        f"{straight_s:.1f} s straight, {killed_s:.1f} s killed + resumed"
    )
