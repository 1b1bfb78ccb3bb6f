"""Resource limits: a run that asks for more actors than the Ray instance holds
(CPUs, a custom resource, memory) stops at the start with a message that says
what is missing, instead of actors that wait forever to be placed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ConfigError, load_config
from learner import train
from rollout.ray_session import check_resources
from rollout.resources import ACTOR_MB, machine_mb
from tests.helpers.configs import FAST

ROOT = Path(__file__).resolve().parents[2]


def test_more_actors_than_the_cluster_has_cpus_is_an_error_at_once(ray_local, tmp_path):
    # The session's instance has 3 CPUs: 2 actors + the evaluator fit, 3 do not.
    check_resources(2, True, None)
    with pytest.raises(ConfigError) as e:
        check_resources(3, True, None)
    assert "train.workers=3 needs 3 rollout actors + 1 evaluator" in str(e.value)
    assert "lacks CPU 4 (the cluster has 3)" in str(e.value)
    with pytest.raises(ConfigError, match=r"lacks rollout 2 \(the cluster has 0\)"):
        check_resources(2, False, "rollout")
    # Through the trainer: it fails before it makes an actor, and leaves the
    # session's instance running.
    cfg = load_config(None, [*FAST, f"run_dir={tmp_path / 'run'}", "train.workers=5"])
    with pytest.raises(ConfigError, match="lacks CPU 5"):
        train.main(cfg)
    assert ray_local.is_initialized()
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_actors_that_need_more_memory_than_the_machine_has(tmp_path):
    """80 actors of ACTOR_MB each need more than this machine's memory: the run
    stops with the numbers before a local Ray instance starts."""
    import psutil

    workers = 80
    assert machine_mb() == psutil.virtual_memory().total / 2**20
    assert workers * ACTOR_MB > machine_mb()
    temp = tmp_path / "tmp"
    temp.mkdir()
    args = [a for kv in FAST for a in ("--set", kv)]
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "learner",
            "train",
            *args,
            "--workers",
            str(workers),
            "--wandb",
            "disabled",
            "--run-dir",
            str(tmp_path / "run"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, TMPDIR=str(temp)),
    )
    assert out.returncode == 2, out.stderr
    assert f"train.workers={workers}: {workers} rollout actors need about" in out.stderr
    assert "but this machine has" in out.stderr
    assert not list(temp.iterdir()), "Ray was started"
