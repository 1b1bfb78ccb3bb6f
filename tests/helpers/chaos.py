"""Fault injection for the fault tests: a recording black box (every run
dispatched and every result gathered, to count lost and duplicated runs without
trusting the pool's own counters) that SIGKILLs actor processes on a schedule,
and the comparison of two runs' metrics."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import psutil


def actor_processes(ray, name: str) -> list[psutil.Process]:
    """The live worker processes of this session's Ray instance that run an actor
    of class ``name`` (Ray titles them ``ray::NAME`` or ``ray::NAME.method``)."""
    session = ray._private.worker._global_node.session_name
    out = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if cmd.startswith(f"ray::{name}"):
            try:
                env_ok = session in " ".join(p.parent().cmdline())
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if env_ok:
                out.append(p)
    return out


def sigkill(procs: list[psutil.Process]) -> int:
    killed = 0
    for p in procs:
        try:
            os.kill(p.pid, signal.SIGKILL)
            killed += 1
        except ProcessLookupError:
            pass
    return killed


class Recorder:
    """The black-box interface around a real pool: records what it dispatched
    and what came back, and calls ``on_submit(n)`` after its ``n``-th dispatch
    (while that dispatch's runs are in flight)."""

    def __init__(self, pool, on_submit=None) -> None:
        self.pool = pool
        self.stats = pool.stats
        self.on_submit = on_submit
        self.dispatched: list[list[tuple]] = []
        self.returned: dict[int, list[list[tuple]]] = {}

    def submit(self, tasks):
        handle = self.pool.submit(tasks)
        k = len(self.dispatched)
        self.dispatched.append([(t.pair_id, t.run_id, t.seed) for t in tasks])
        if self.on_submit is not None:
            self.on_submit(k + 1)
        return k, handle

    def gather(self, handle):
        k, inner = handle
        results = self.pool.gather(inner)
        ids = [(r.pair_id, r.run_id) for r in results]
        self.returned.setdefault(k, []).append(ids)
        return results

    def run(self, tasks):
        return self.gather(self.submit(tasks))

    def close(self) -> None:
        self.pool.close()

    def lost_and_duplicated(self) -> tuple[int, int]:
        """Runs dispatched but never returned, and runs returned more than once
        (or returned for a dispatch other than theirs)."""
        lost = dup = 0
        for k, sent in enumerate(self.dispatched):
            want = [(p, r) for p, r, _ in sent]
            got = self.returned.get(k, [])
            if not got:
                lost += len(want)
                continue
            flat = [x for ids in got for x in ids]
            lost += len(set(want) - set(flat))
            dup += len(flat) - len(set(flat)) + len(set(flat) - set(want))
        return lost, dup


class Chaos:
    """``on_submit`` for :class:`Recorder`: SIGKILL one random rollout actor every
    ``every`` dispatches, and the evaluator once, at dispatch ``evaluator_at``."""

    def __init__(self, ray, every: int, evaluator_at: int | None, seed: int = 0):
        self.ray, self.every, self.evaluator_at = ray, every, evaluator_at
        self.rng = np.random.default_rng(seed)
        self.rollout_kills = 0
        self.evaluator_kills = 0

    def __call__(self, n: int) -> None:
        if n % self.every == 0:
            procs = actor_processes(self.ray, "RolloutActor")
            if procs:
                pick = procs[int(self.rng.integers(len(procs)))]
                self.rollout_kills += sigkill([pick])
        if n == self.evaluator_at:
            self.evaluator_kills += sigkill(actor_processes(self.ray, "EvaluatorActor"))


#: Metrics that measure time, memory or the faults themselves: the only ones an
#: interrupted run may differ in.
VARYING = (
    "system/",
    "rollout/actor_",
    "rollout/resubmitted",
    "rollout/blackbox_time",
    "train/time_",
)


def metric_lines(run_dir: Path) -> tuple[dict[int, dict], dict[int, dict]]:
    """Training lines by step and validation lines by policy version, without
    the varying metrics (validation lines are logged when they arrive, so their
    step is not compared)."""
    steps, evals = {}, {}
    for ln in (run_dir / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(ln)
        kept = {k: v for k, v in rec.items() if not k.startswith(VARYING)}
        if "eval/version" in rec:
            kept.pop("step")
            evals[int(rec["eval/version"])] = kept
        else:
            steps[rec["step"]] = kept
    return steps, evals


#: ``learner/surrogate`` is a sum of advantage x log-probability whose terms are
#: float32 sums of a few hundred log-densities (about 1e3, an ulp of 1.2e-4) that
#: nearly cancel: a fresh process may round such a sum one ulp apart (a
#: resumed run's first step did, by 1.1e-4, with bit-identical losses, gradient
#: norm and weights). It is compared to this absolute tolerance; every other
#: number exactly.
SURROGATE_ATOL = 1e-3


def differing_steps(a: Path, b: Path) -> dict[int, list[str]]:
    """Steps whose (non-varying) metrics are not exactly equal between two runs
    (``learner/surrogate``: within :data:`SURROGATE_ATOL`), with those keys."""
    sa, _ = metric_lines(a)
    sb, _ = metric_lines(b)
    out = {}
    for s in sorted(set(sa) | set(sb)):
        x, y = dict(sa.get(s, {})), dict(sb.get(s, {}))
        keys = []
        u, v = x.pop("learner/surrogate", None), y.pop("learner/surrogate", None)
        if (u is None) != (v is None) or (
            u is not None and abs(u - v) > SURROGATE_ATOL
        ):
            keys.append("learner/surrogate")
        keys += sorted(k for k in set(x) | set(y) if x.get(k) != y.get(k))
        if keys:
            out[s] = keys
    return out


def differing_weights(a: Path, b: Path, name: str = "superpoint.pth") -> list[str]:
    """The tensors of two runs' final weights (``weights/<name>``) that are not
    bit-identical (a key present in one run only counts as differing)."""
    import torch  # the helpers above are used by tests that never load torch

    wa = torch.load(a / "weights" / name, weights_only=True)
    wb = torch.load(b / "weights" / name, weights_only=True)
    return sorted(
        k
        for k in wa.keys() | wb.keys()
        if k not in wa or k not in wb or not torch.equal(wa[k], wb[k])
    )


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0
