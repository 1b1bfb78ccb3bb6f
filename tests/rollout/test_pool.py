"""Where a step's runs execute: the in-process pool against the worker it wraps,
the Runtime of ``workers = 0`` (no Ray loaded), and the pair evaluation loop. The
Ray pool's own tests are in test_actor.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from common.config import EstimatorConfig, load_config
from rollout.pool import InProcessPool, make_pool
from rollout.worker import RolloutWorker
from tests.helpers.configs import FAST
from tests.helpers.scenes import make_scene, task_from

ROOT = Path(__file__).resolve().parents[2]


def test_in_process_pool_gives_the_workers_results_in_task_order():
    scenes = [make_scene(seed=s) for s in range(3)]
    tasks = [task_from(sc, seed=k, pair_id=k, run_id=0) for k, sc in enumerate(scenes)]
    cfg = EstimatorConfig(name="opencv-ransac")
    pool = make_pool(load_config(None, [*FAST, "estimator.name=opencv-ransac"]))
    assert isinstance(pool, InProcessPool)
    direct = RolloutWorker(cfg, limit_threads=False).run(tasks)
    handle = pool.submit(tasks)
    got = pool.gather(handle)
    assert [r.pair_id for r in got] == [0, 1, 2]
    for a, b in zip(got, direct, strict=True):
        same = (a.loss, a.err_R, a.err_t, a.failed, a.reason)
        assert same == (b.loss, b.err_R, b.err_t, b.failed, b.reason)
        np.testing.assert_array_equal(a.inliers, b.inliers)
    assert [r.loss for r in pool.run(tasks)] == [r.loss for r in direct]
    pool.close()


RUNTIME = """
import sys, torch
from common.config import load_config
from rollout.pool import InProcessPool, Runtime
from rollout.evaluator import InlineValidator
threads = torch.get_num_threads()
config = load_config(None, {overrides!r})
runtime = Runtime(config)
print(type(runtime.blackbox).__name__, type(runtime.validator).__name__,
      runtime.started_ray, "ray" in sys.modules)
runtime.close()
print(torch.get_num_threads() == threads)
"""


def test_in_process_runtime_never_loads_ray():
    overrides = [*FAST, "train.val_every=2"]
    out = subprocess.run(
        [sys.executable, "-c", RUNTIME.format(overrides=overrides)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [
        "InProcessPool", "InlineValidator", "False", "False", "True",
    ]  # fmt: skip
