"""The Ray rollout pool on a real local instance (loopback only)."""

from __future__ import annotations

import time

import numpy as np
import psutil
import pytest

from common.config import EstimatorConfig
from rollout.actor import RolloutPool
from rollout.worker import RolloutWorker
from tests.helpers.processes import is_loopback, with_descendants
from tests.helpers.scenes import make_scene, task_from


def _tasks(n: int, num: int = 300) -> list:
    tasks = []
    for i in range(n):
        t = task_from(make_scene(num=num, seed=i % 5), seed=i)
        t.pair_id, t.run_id = i // 9, i % 9
        tasks.append(t)
    return tasks


def test_pool_matches_in_process_results_in_order(ray_local):
    cfg = EstimatorConfig(name="opencv-ransac")
    tasks = _tasks(18)
    expected = RolloutWorker(cfg, limit_threads=False).run(tasks)
    pool = RolloutPool(cfg, 2)
    try:
        calls_before = pool.stats.calls
        results = pool.run(tasks)
        # One Ray call per actor per dispatch, not one per run.
        assert pool.stats.calls - calls_before == 2
    finally:
        pool.close()
    assert [(r.pair_id, r.run_id) for r in results] == [
        (t.pair_id, t.run_id) for t in tasks
    ]
    for r, e in zip(results, expected, strict=True):
        assert r.failed == e.failed
        assert r.loss == pytest.approx(e.loss, abs=1e-9)


def test_actors_run_at_the_drivers_priority(ray_local):
    """Ray's default niceness of 15 starves the actors behind any other work on a
    shared machine; the local instance starts them at the driver's."""
    pool = RolloutPool(EstimatorConfig(name="opencv-ransac"), 1)
    try:
        nice = [psutil.Process(pid).nice() for pid in pool.pids]
    finally:
        pool.close()
    assert nice == [psutil.Process().nice()]


def test_busy_time_adds_up_over_the_gathers_of_a_step(ray_local):
    """A step gathers once per micro-batch: its busy time is all of them, as each
    actor counts its own (utilisation read from the last gather alone was half
    the truth with two micro-batches)."""
    pool = RolloutPool(EstimatorConfig(name="opencv-ransac"), 2)
    try:
        before = [i["busy_s"] for i in pool.info()]
        assert before == [0.0, 0.0]
        per_gather = []
        for chunk in (_tasks(4), _tasks(6)):
            pool.run(chunk)
            per_gather.append(pool.stats.busy_s)
        own = [i["busy_s"] for i in pool.info()]
    finally:
        pool.close()
    assert pool.stats.busy_total_s == pytest.approx(own, rel=1e-9)
    assert pool.stats.busy_total_s == pytest.approx(np.sum(per_gather, axis=0))
    assert pool.stats.busy_total_s[0] > max(per_gather[0][0], per_gather[1][0])


@pytest.mark.slow
def test_actor_killed_mid_step_loses_no_runs(ray_local):
    """Kill one actor while its chunk is running: Ray restarts it and re-runs the
    call; the step gets every run, the restart is counted, the next step works."""
    ray = ray_local
    cfg = EstimatorConfig(name="opencv-ransac")
    tasks = _tasks(36, num=1000)
    expected = RolloutWorker(cfg, limit_threads=False).run(tasks)
    pool = RolloutPool(cfg, 2)
    try:
        handle = pool.submit(tasks)
        time.sleep(0.3)  # the chunks are running now
        ray.kill(pool.actors[0], no_restart=False)
        results = pool.gather(handle)
        assert len(results) == len(tasks)
        assert [(r.pair_id, r.run_id) for r in results] == [
            (t.pair_id, t.run_id) for t in tasks
        ]
        assert pool.stats.restarts >= 1
        assert pool.stats.resubmitted >= 1
        for r, e in zip(results, expected, strict=True):
            assert r.loss == pytest.approx(e.loss, abs=1e-9)
        again = pool.run(tasks[:9])
        assert len(again) == 9 and all(np.isfinite(r.loss) for r in again)
    finally:
        pool.close()


def _ray_processes(ray) -> list[psutil.Process]:
    """The processes of this session's Ray instance: those naming its session
    directory (GCS, raylet, dashboard, monitors) and all their descendants (the
    actor workers), nothing else on the machine."""
    session = ray._private.worker._global_node.session_name
    roots = [
        p
        for p in psutil.process_iter(["cmdline"])
        if session in " ".join(p.info["cmdline"] or [])
    ]
    return with_descendants(roots)


def test_ray_listens_on_loopback_only(ray_local):
    pool = RolloutPool(EstimatorConfig(), 1)  # make sure workers exist
    try:
        procs = _ray_processes(ray_local)
        assert len(procs) >= 3, "no Ray processes found"
        names = " ".join(" ".join(p.cmdline()) for p in procs)
        assert "gcs_server" in names and "raylet" in names
        listening = []
        for p in procs:
            try:
                conns = p.net_connections(kind="inet")
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            listening += [c for c in conns if c.status == psutil.CONN_LISTEN]
        assert listening, "Ray listens nowhere? the check would prove nothing"
        for c in listening:
            assert is_loopback(c.laddr.ip), c
        node_ips = {n["NodeManagerAddress"] for n in ray_local.nodes()}
        assert node_ips == {"127.0.0.1"}
    finally:
        pool.close()


def test_small_dispatches_take_turns_across_actors(ray_local):
    """Micro-batches with fewer chunks than actors must not all queue on actor 0
    (they would run one after the other while the other actors idle)."""
    pool = RolloutPool(EstimatorConfig(name="poselib"), 2)
    try:
        handles = [pool.submit([t]) for t in _tasks(2)]
        used = []
        for h in handles:
            pool.gather(h)
            used.append([b > 0 for b in pool.stats.busy_s])
        assert used == [[True, False], [False, True]]
    finally:
        pool.close()
