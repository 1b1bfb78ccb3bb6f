"""Ray at the edge: every Ray class (the rollout actors around the plain
``RolloutWorker`` and their pool, the validation and pair-evaluation actors). With
:mod:`rollout.ray_session` (start, check, stop) the only modules that import Ray;
:mod:`rollout.pool` chooses between it and the in-process pool.

One Ray call per actor per dispatch (a chunk of runs), not one per run: a black-box
run takes milliseconds to a few hundred, and a Ray call costs about a millisecond.
"""

from __future__ import annotations

import os
import time

import ray
import torch

from common.config import Config, EstimatorConfig
from common.eval_spec import EvalConfig
from common.system import SINGLE_THREAD_ENV, peak_rss_mb
from common.types import RolloutResult, RolloutTask
from rollout.dispatch import PoolStats, Stall, split_chunks
from rollout.evaluator import PairEvaluator, ValidationWorker
from rollout.ray_session import shortfall, start_ray, stop_ray
from rollout.worker import RolloutWorker


@ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)
class RolloutActor:
    """A Ray actor running :class:`rollout.worker.RolloutWorker` on chunks of tasks.

    ``max_restarts``/``max_task_retries`` make Ray restart a dead actor and re-run
    its unfinished calls; the pool notices the restart from the changed pid.
    """

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.worker = RolloutWorker(cfg)
        self.busy_s = 0.0

    def run(self, tasks: list[RolloutTask]) -> tuple[int, float, list[RolloutResult]]:
        """Results of ``tasks`` in order, with this process's pid and busy seconds."""
        t0 = time.perf_counter()
        results = self.worker.run(tasks)
        dt = time.perf_counter() - t0
        self.busy_s += dt
        return os.getpid(), dt, results

    def info(self) -> dict[str, float]:
        return {"pid": os.getpid(), "peak_rss_mb": peak_rss_mb(), "busy_s": self.busy_s}


@ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)
class EvaluatorActor:
    """Validation with the latest broadcast weights, off the learner's critical path
    (wraps :class:`rollout.evaluator.ValidationWorker`)."""

    def __init__(self, config: Config) -> None:
        # Forward passes only; DISK's large logits leave denormal floats, which
        # CPUs handle far slower than normal ones.
        torch.set_flush_denormal(True)
        self.worker = ValidationWorker(config, limit_threads=True)

    def evaluate(self, state: dict, version: int) -> dict:
        return self.worker.evaluate(state, version)

    def info(self) -> dict[str, float]:
        return {"pid": os.getpid(), "peak_rss_mb": peak_rss_mb()}


@ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)
class PairEvalActor:
    """``rfp eval --workers N``: one :class:`rollout.evaluator.PairEvaluator` per
    actor (its own copy of the networks), one pair per call."""

    def __init__(self, cfg: EvalConfig) -> None:
        torch.set_num_threads(1)
        self.evaluator = PairEvaluator(cfg, quiet=True)

    def evaluate(self, d: int, i: int, index: int, call: str, args: tuple) -> dict:
        return getattr(self.evaluator, call)(d, i, index, *args)


def evaluate_on_actors(
    cfg,
    items: list,
    num_actors: int,
    on_done=None,
    call: str = "evaluate",
    args: tuple = (),
) -> list[dict]:
    """Records of ``items`` ``(dataset, pair, index)`` in order, on Ray actors:
    each actor's :class:`PairEvaluator` method ``call`` with ``args`` after the
    item (``evaluate_variants`` for ``rfp headroom``).

    Pairs are handed out one at a time as actors free up (pairs differ in cost);
    order-independent seeds make the result equal to the in-process one.
    """
    started = start_ray(None, num_cpus=num_actors)
    try:
        actors = [
            PairEvalActor.options(runtime_env={"env_vars": SINGLE_THREAD_ENV}).remote(
                cfg
            )
            for _ in range(num_actors)
        ]
        out: list[dict | None] = [None] * len(items)
        todo = list(enumerate(items))
        running = {}
        for actor in actors:
            if todo:
                k, it = todo.pop(0)
                running[actor.evaluate.remote(*it, call, args)] = (k, actor)
        while running:
            (ref,), _ = ray.wait(list(running), num_returns=1)
            k, actor = running.pop(ref)
            out[k] = ray.get(ref)
            if on_done is not None:
                on_done()
            if todo:
                k2, it = todo.pop(0)
                running[actor.evaluate.remote(*it, call, args)] = (k2, actor)
        for actor in actors:
            ray.kill(actor)
        return out  # type: ignore[return-value]
    finally:
        if started:
            stop_ray()


class AsyncValidator:
    """Sends broadcast weights to an :class:`EvaluatorActor` and collects results
    when they are ready, without blocking the learner.

    Ray restarts a killed evaluator and re-runs its calls; should a call still
    fail (Ray gave up on it), it is sent once more, and a second failure is
    reported as a gap (``lost``: version and reason) instead of stopping training.
    """

    def __init__(self, config: Config) -> None:
        self.actor = EvaluatorActor.remote(config)
        self.pending: dict = {}  # ref -> (state ref, version, tries)
        self.lost: list[dict] = []

    def submit(self, state: dict, version: int) -> None:
        # ray.put once: the actor (and any other consumer) reads the same object.
        ref = ray.put(state)
        self.pending[self.actor.evaluate.remote(ref, version)] = (ref, version, 1)

    def poll(self, wait: bool = False) -> list[dict]:
        out = []
        while self.pending:
            timeout = None if wait else 0
            ready, _ = ray.wait(
                list(self.pending), num_returns=len(self.pending), timeout=timeout
            )
            if not ready:
                break
            for ref in ready:
                state, version, tries = self.pending.pop(ref)
                try:
                    out.append(ray.get(ref))
                except ray.exceptions.RayError as e:
                    if tries < 2:
                        call = self.actor.evaluate.remote(state, version)
                        self.pending[call] = (state, version, tries + 1)
                    else:
                        reason = f"{type(e).__name__}: {str(e).splitlines()[0]}"
                        self.lost.append({"version": version, "reason": reason})
            if not wait:
                break
        return out

    def info(self) -> dict[str, float]:
        return ray.get(self.actor.info.remote())

    def close(self) -> None:
        ray.kill(self.actor)


#: Seconds a wait for actors lasts before the pool checks whether the cluster can
#: still place them (a chunk of runs takes well under this).
POLL_S = 5.0


class RolloutPool:
    """Rollout actors behind the black-box interface ``run(tasks) -> results``.

    :meth:`submit` sends one chunk per actor and returns a handle; :meth:`gather`
    waits with ``ray.wait`` and returns the results in task order. If an actor dies
    for good (Ray gave up on it), its chunk is resubmitted to another actor, so a
    step never loses runs. ``resource``: a custom Ray resource each actor takes
    one unit of (places them on the nodes that offer it). A wait that the cluster
    cannot end (it lacks the actors' resources: a lost node) stops the run after
    ``node_timeout_s`` (:class:`Stall`).
    """

    def __init__(
        self,
        cfg: EstimatorConfig,
        num_actors: int,
        resource: str | None = None,
        node_timeout_s: float = 300.0,
    ) -> None:
        if num_actors < 1:
            raise ValueError("a rollout pool needs at least one actor")
        self.cfg = cfg
        options: dict = {"runtime_env": {"env_vars": SINGLE_THREAD_ENV}}
        self.demand = {"CPU": float(num_actors)}
        if resource:
            options["resources"] = {resource: 1}
            self.demand[resource] = float(num_actors)
        self.stall = Stall(self._lacking, node_timeout_s, "a step's")
        self.actors = [
            RolloutActor.options(**options).remote(cfg) for _ in range(num_actors)
        ]
        self.pids = [int(p["pid"]) for p in self._get_all(self.info_refs(), "start")]
        self.stats = PoolStats()
        # First actor of the next dispatch: micro-batches with fewer chunks than
        # actors take turns instead of all queueing on actor 0.
        self._next = 0

    @classmethod
    def from_config(cls, config: Config) -> RolloutPool:
        tc = config.train
        return cls(config.estimator, tc.workers, tc.rollout_resource, tc.node_timeout_s)

    def info_refs(self) -> list:
        return [a.info.remote() for a in self.actors]

    def _lacking(self) -> str | None:
        return shortfall(self.demand)

    def _get_all(self, refs: list, what: str) -> list:
        """``ray.get(refs)``, checking the cluster can place the actors meanwhile."""
        stall = Stall(self._lacking, self.stall.timeout_s, f"the pool's {what}:")
        left = list(refs)
        while left:
            _, left = ray.wait(left, num_returns=len(left), timeout=POLL_S)
            if left:
                stall.check()
        return ray.get(refs)

    def submit(self, tasks: list[RolloutTask]) -> list:
        """Dispatch ``tasks`` as one chunk per actor; a handle for :meth:`gather`."""
        pending = []
        for a, b in split_chunks(len(tasks), len(self.actors)):
            i = self._next
            self._next = (i + 1) % len(self.actors)
            ref = self.actors[i].run.remote(tasks[a:b])
            pending.append((ref, i, a, b, tasks[a:b]))
            self.stats.calls += 1
            self.stats.dispatched += b - a
        return pending

    def gather(self, pending: list) -> list[RolloutResult]:
        """Wait for a handle's chunks; results in task order."""
        n = sum(b - a for _, _, a, b, _ in pending)
        out: list[RolloutResult | None] = [None] * n
        busy = [0.0] * len(self.actors)
        todo = {ref: item for ref, *item in pending}
        self.stall.reset()
        while todo:
            ready, _ = ray.wait(list(todo), num_returns=1, timeout=POLL_S)
            if not ready:
                self.stall.check()
                continue
            self.stall.reset()
            ref = ready[0]
            i, a, b, chunk = todo.pop(ref)
            try:
                pid, dt, results = ray.get(ref)
            except ray.exceptions.OutOfMemoryError:
                # Ray's memory monitor killed the worker mid-call: an actor death
                # like any other, the same runs again once Ray restarted it.
                self.stats.oom_kills += 1
                self.stats.restarts += 1
                self.stats.resubmitted += len(chunk)
                todo[self.actors[i].run.remote(chunk)] = (i, a, b, chunk)
                continue
            except (ray.exceptions.RayActorError, ray.exceptions.ActorDiedError):
                # Ray could not re-run the call (actor gone for good): send the same
                # runs to the next actor, which is what keeps the step complete.
                self.stats.restarts += 1
                self.stats.resubmitted += len(chunk)
                j = (i + 1) % len(self.actors)
                todo[self.actors[j].run.remote(chunk)] = (j, a, b, chunk)
                continue
            if pid != self.pids[i]:
                # The actor was restarted by Ray mid-call and the call re-run there.
                self.stats.restarts += 1
                self.stats.resubmitted += len(chunk)
                self.pids[i] = pid
            got = [(r.pair_id, r.run_id) for r in results]
            if got != [(t.pair_id, t.run_id) for t in chunk]:
                raise RuntimeError(f"actor {i} returned the runs {got} for others")
            busy[i] += dt
            out[a:b] = results
            self.stats.returned += len(results)
        self.stats.busy_s = busy
        total = self.stats.busy_total_s or [0.0] * len(busy)
        self.stats.busy_total_s = [t + b for t, b in zip(total, busy, strict=True)]
        assert all(r is not None for r in out)
        return out  # type: ignore[return-value]

    def run(self, tasks: list[RolloutTask]) -> list[RolloutResult]:
        return self.gather(self.submit(tasks))

    def info(self) -> list[dict[str, float]]:
        return self._get_all(self.info_refs(), "info")

    def close(self) -> None:
        for a in self.actors:
            ray.kill(a)
        self.actors = []
