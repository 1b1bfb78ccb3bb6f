"""``rfp bench``: where a training step's time goes, against the paper's loop and
the physical bound, on this machine (a benchmark, not a test).

Sections (DESIGN.md §5, issue 7), measured in one run, written as JSON and as a
markdown table beside it:

1. black-box cost per run, per estimator, at several correspondence counts and
   outlier ratios (one OpenCV thread, as in an actor): median and spread;
2. rollout throughput with 1, 2, ... actors up to the CPUs available, parallel
   efficiency, and the Ray overhead per call (one local Ray instance on 127.0.0.1);
3. the learner's cost per pair (forward, key points, MNN, match sampling,
   backward) at several image sizes, on the CPU and on the GPU when present;
4. full training steps (``learner.step.train_step``) at paper settings with 1 and B
   pairs, in-process, on 1 and A actors and pipelined, next to the bound
   ``9 B t_bb / A + B t_L`` and the machine's ceiling (plain processes on a step's
   runs);
5. the paper's sequential loop (``learner.bench.reference``) on the same pairs,
   interleaved with section 4.

Every ratio is paired (``learner.bench.paired``): its two sides alternate in short
repetitions, and the headline gives the median of the per-repetition ratios with
a bootstrap interval, the load average and a flag where the interval is wider than
±10 %. The tables' times are absolute.

Ray lives here and in ``rollout/actor.py`` and ``rollout/ray_session.py`` only;
the Ray-free parts are in ``learner.bench.parts`` and ``learner.bench.reference``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common import flags
from common.config import EstimatorConfig
from common.system import flush_denormals, peak_rss_mb
from learner.bench.config import BenchConfig, resolve
from learner.bench.paired import load_average, paired_ratio
from learner.bench.parts import (
    blackbox_cost,
    correspondence_task,
    parse_size,
    synthetic_correspondences,
)
from learner.bench.processes import ProcessPool
from learner.bench.report import headline, markdown, meta
from learner.bench.steps import learner_section, step_pairs, step_section
from rollout.actor import RolloutPool
from rollout.ray_session import free_cpus, start_ray, stop_ray

#: The paper's seconds per step (one pair, 9 sequential runs, a K80 GPU).
PAPER_STEP_S = (1.5, 2.1)


def actor_counts(max_actors: int) -> list[int]:
    """1, 2, 4, ... below ``max_actors``, then ``max_actors``."""
    counts, n = [], 1
    while n < max_actors:
        counts.append(n)
        n *= 2
    return [*counts, max_actors]


# ------------------------------------------------------------------ section 2
def rollout_section(
    cfg: BenchConfig, counts: list[int], bar
) -> tuple[dict, dict, dict]:
    """Throughput per actor count and of plain processes (all pools alive together,
    timed call sets interleaved) and the Ray overhead per call; returns the actor
    pools and the plain-process pools for sections 4-5 (the caller closes both)."""
    ecfg = EstimatorConfig(name=cfg.throughput_estimator)
    pools = {n: RolloutPool(ecfg, n) for n in counts}
    runs = cfg.runs_per_actor * max(counts)
    tasks = [
        correspondence_task(
            synthetic_correspondences(
                cfg.throughput_correspondences,
                cfg.throughput_outlier_ratio,
                seed=cfg.seed + i,
            ),
            seed=i,
            pair_id=i // 9,
            run_id=i % 9,
        )
        for i in range(runs)
    ]
    for n, pool in pools.items():
        pool.run(tasks[:n])  # imports and first calls, untimed
    plain = {n: ProcessPool(ecfg, n) for n in counts}
    for n, pool in plain.items():
        pool.run(tasks[:n])
    return _timed_sets(cfg, counts, pools, plain, tasks, bar), pools, plain


def _timed_sets(cfg, counts, pools, plain, tasks, bar) -> tuple[dict, dict]:
    runs = len(tasks)
    plain_walls = {n: [] for n in counts}
    walls = {n: [] for n in counts}
    cores = {n: [] for n in counts}
    run_times: dict[int, list[float]] = {n: [] for n in counts}
    overhead_in_sets = []
    loads = []
    for rep in range(cfg.throughput_repeats):
        for n in counts if rep % 2 == 0 else counts[::-1]:
            bar.set_description(f"2 rollout: {n} actor(s)")
            cpu0 = _cpu_seconds(pools[n].pids)
            t0 = time.perf_counter()
            results = pools[n].run(tasks)
            wall = time.perf_counter() - t0
            cpu1 = _cpu_seconds(pools[n].pids)
            walls[n].append(wall)
            if cpu0 is not None and cpu1 is not None:
                cores[n].append((cpu1 - cpu0) / wall)
            run_times[n].extend(r.time_s for r in results)
            if n == 1:
                overhead_in_sets.append(wall - pools[n].stats.busy_s[0])
            # The same runs in plain processes right after: the hardware's share.
            plain_walls[n].append(plain[n].run(tasks))
            bar.update(1)
        loads.append(load_average())
    plain_base = runs / float(np.median(plain_walls[counts[0]]))
    plain_rows = [
        {
            "processes": n,
            "runs_per_s": runs / float(np.median(plain_walls[n])),
            "speedup": runs / float(np.median(plain_walls[n])) / plain_base,
            "wall_s": plain_walls[n],
        }
        for n in counts
    ]
    rows = []
    base = runs / float(np.median(walls[counts[0]]))
    core1 = float(np.median(cores[counts[0]])) if cores[counts[0]] else None
    for n in counts:
        rate = runs / float(np.median(walls[n]))
        core = float(np.median(cores[n])) if cores[n] else None
        rows.append(
            {
                "actors": n,
                "runs_per_s": rate,
                "best_runs_per_s": runs / min(walls[n]),
                "speedup": rate / base,
                "efficiency": rate / base / n,
                "wall_s": walls[n],
                "run_median_ms": float(np.median(run_times[n]) * 1e3),
                # CPU the actors got over the wall time: below n, the machine did
                # not give them n cores (other load), which caps the speed-up.
                "cores_used": core,
                # Runs per CPU-second obtained, relative to one actor: 1 means the
                # pool loses nothing; the speed-up is this times the cores obtained.
                "efficiency_per_core": (rate / core) / (base / core1)
                if core and core1
                else None,
            }
        )
    # Overhead: a call whose run fails its input check at once (4 points), so
    # the round trip minus the actor's own time is Ray's share.
    tiny = correspondence_task(synthetic_correspondences(4, 0.0, seed=1), seed=0)
    per_call = []
    bar.set_description("2 rollout: Ray overhead")
    for _ in range(cfg.overhead_calls):
        t0 = time.perf_counter()
        pools[counts[0]].run([tiny])
        per_call.append(time.perf_counter() - t0 - pools[counts[0]].stats.busy_s[0])
    bar.update(1)
    run_ms = float(np.median(run_times[counts[0]]) * 1e3)
    overhead_ms = float(np.median(per_call) * 1e3)
    # A paper step gives each of the n actors one chunk of 9 / n runs.
    chunk_ms = 9.0 / max(counts) * run_ms
    out = {
        "estimator": cfg.throughput_estimator,
        "correspondences": cfg.throughput_correspondences,
        "outlier_ratio": cfg.throughput_outlier_ratio,
        "runs_per_set": runs,
        "run_median_ms": run_ms,
        "by_actors": rows,
        "plain_processes": plain_rows,
        "ray_overhead_ms_per_call": overhead_ms,
        "ray_overhead_ms_per_call_in_sets": float(np.median(overhead_in_sets) * 1e3),
        "ray_overhead_fraction_of_run": overhead_ms / run_ms,
        "ray_overhead_fraction_of_step_chunk": overhead_ms / chunk_ms,
        "load": loads,
    }
    if 2 in walls:
        # Paired per call set: 1 and 2 actors (and processes) ran one right after
        # the other on the same runs.
        actors = paired_ratio(walls[1], walls[2], loads)
        machine = paired_ratio(plain_walls[1], plain_walls[2], loads)
        out["paired"] = {
            "speedup_2_over_1": actors,
            "hardware_speedup_2_over_1": machine,
            "speedup_over_hardware": paired_ratio(
                np.divide(walls[1], walls[2]),
                np.divide(plain_walls[1], plain_walls[2]),
                loads,
            ),
        }
    return out


def _cpu_seconds(pids: list[int]) -> float | None:
    """User + system CPU seconds of local processes; None if unreadable (actors on
    another node, or no psutil)."""
    try:
        import psutil

        return sum(sum(psutil.Process(p).cpu_times()[:2]) for p in pids)
    except Exception:  # a benchmark diagnostic, never a reason to fail
        return None


# ----------------------------------------------------------------------- main
def main(cfg: BenchConfig) -> Path:
    """Run all sections; write ``cfg.output`` (JSON) and its ``.md``; returns the
    JSON path."""
    cfg = resolve(cfg)
    out_path = Path(cfg.output)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    counts = actor_counts(cfg.max_actors)
    sizes = [parse_size(s) for s in cfg.resolutions]
    cells = len(cfg.estimators) * len(cfg.correspondences) * len(cfg.outlier_ratios)
    total = (
        cells
        + cfg.throughput_repeats * len(counts)
        + 1
        + len(cfg.backbones) * len(sizes) * len(cfg.devices)
        + cfg.step_repeats
    )
    threads = torch.get_num_threads()
    if cfg.torch_threads is not None:
        torch.set_num_threads(cfg.torch_threads)
    try:
        with flush_denormals():
            return _run(cfg, out_path, counts, sizes, total)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: BenchConfig, out_path: Path, counts, sizes, total: int) -> Path:
    report: dict = {"meta": meta(cfg, counts, load_average())}
    timing: dict[str, float] = {}
    loads: dict[str, float] = {}
    bar = tqdm(total=total, file=sys.stderr, disable=not cfg.progress, unit="item")
    t0 = time.perf_counter()
    bar.set_description("1 black box")
    report["blackbox"] = []
    for name in cfg.estimators:
        for num in cfg.correspondences:
            for ratio in cfg.outlier_ratios:
                bar.set_description(f"1 black box: {name} {num} @{ratio:.0%} outliers")
                report["blackbox"].append(
                    blackbox_cost(name, num, ratio, cfg.blackbox_repeats)
                )
                bar.update(1)
    timing["blackbox"] = time.perf_counter() - t0
    loads["blackbox"] = load_average()

    t0 = time.perf_counter()
    report["learner"] = learner_section(cfg, sizes, bar)
    timing["learner"] = time.perf_counter() - t0
    loads["learner"] = load_average()

    free = free_cpus()
    if free is not None:
        if free < sum(counts):
            raise ValueError(
                f"rfp bench needs {sum(counts)} free logical CPUs in the running Ray "
                f"instance for its pools, it has {free}; shut it down or lower "
                "--max-actors"
            )
    # Logical CPUs for all pools at once (only one pool works at a time), so that
    # actor counts can be interleaved; the physical cores are counts[-1].
    started = start_ray("local", num_cpus=sum(counts))
    pools, plain = {}, {}
    try:
        t0 = time.perf_counter()
        report["rollout"], pools, plain = rollout_section(cfg, counts, bar)
        timing["rollout"] = time.perf_counter() - t0
        loads["rollout"] = load_average()

        t0 = time.perf_counter()
        steps = step_section(cfg, pools, plain, step_pairs(cfg), bar)
        report["step"] = steps.pop("rows")
        report["reference"] = steps.pop("reference")
        report["paired_steps"] = steps
        # Sizing figures for deploy/README.md: memory per actor after real steps.
        report["rollout"]["actor_peak_rss_mb"] = [
            float(i["peak_rss_mb"]) for i in pools[counts[-1]].info()
        ]
        timing["step"] = time.perf_counter() - t0
        loads["step"] = load_average()
    finally:
        for pool in [*plain.values(), *pools.values()]:
            pool.close()
        if started:
            stop_ray()
    bar.close()
    report["meta"]["section_seconds"] = timing
    report["meta"]["load_by_section"] = loads
    report["meta"]["learner_peak_rss_mb"] = peak_rss_mb()
    report["meta"]["load_after"] = load_average()
    report.update(headline(report, counts, PAPER_STEP_S))
    out_path.write_text(json.dumps(report, indent=1))
    out_path.with_suffix(".md").write_text(markdown(report))
    return out_path


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`BenchConfig` field (``--max-actors`` for
    ``max_actors``; tuples comma-separated), help from the field docstrings."""
    flags.add_arguments(parser, BenchConfig)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    return flags.from_namespace(BenchConfig, args)


__all__ = [
    "BenchConfig",
    "actor_counts",
    "add_arguments",
    "config_from_args",
    "main",
    "resolve",
]
