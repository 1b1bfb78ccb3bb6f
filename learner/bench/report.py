"""The markdown table of an ``rfp bench`` report (the JSON's figures, rounded)."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import platform
import time

import numpy as np
import torch

from learner.bench.paired import STABLE_WITHIN


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(header: list[str], rows: list[list]) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows)]


def _f(value, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _loads(meta: dict) -> str:
    loads = meta.get("load_by_section", {})
    return ", ".join(f"{k} {v:.1f}" for k, v in loads.items()) or "n/a"


def markdown(report: dict) -> str:
    """All five sections and the headline figures as one markdown document."""
    meta = report["meta"]
    out = [
        "# rfp bench",
        "",
        f"{meta['created']} on {meta['host']}: {meta['usable_cpus']} usable CPUs, "
        f"GPU {meta['gpu'] or 'none'}, torch {meta['versions']['torch']}, "
        f"OpenCV {meta['versions']['opencv']}, Ray {meta['versions']['ray']}; "
        f"load average {meta['load_before']:.1f} before, "
        f"{meta.get('load_after', float('nan')):.1f} after "
        f"(1-minute load per section: {_loads(meta)})"
        f"{' (quick mode)' if meta['config']['quick'] else ''}.",
        "",
        "## Headline",
        "",
        "Every ratio is paired: its two sides ran one after the other in each of "
        "several short repetitions on the same inputs (the order reversed every "
        "other repetition); the figure is the median of the per-repetition ratios, "
        "with a 95 % bootstrap interval and the 1-minute load average read during "
        f"the repetitions. A ratio whose interval reaches beyond ±{STABLE_WITHIN:.0%} "
        "of its median is marked UNSTABLE: on this machine, now, it is not one "
        "number.",
        "",
        *_table(
            ["figure", "median", "95 % interval", "repetitions", "load", "stability"],
            [
                [label, *_ratio_cells(report["ratios"].get(key))]
                for key, label in HEADLINE
                if key in report["ratios"]
            ],
        ),
        "",
        f"Absolute (the reference loop's own median): "
        f"{_f(report['reference_step_s'], 2)} s per step; the paper's: 1.5-2.1 s "
        "per step (K80 GPU).",
        "",
        _default_step(report),
    ]
    out += ["", "## 1. Black-box cost per run (one thread)", ""]
    out += _table(
        ["estimator", "corr.", "outliers", "median ms", "IQR ms", "min-max ms", "fail"],
        [
            [
                r["estimator"],
                r["correspondences"],
                f"{r['outlier_ratio']:.0%}",
                _f(r["median_ms"]),
                f"{r['q25_ms']:.1f}-{r['q75_ms']:.1f}",
                f"{r['min_ms']:.1f}-{r['max_ms']:.1f}",
                f"{r['failure_rate']:.0%}",
            ]
            for r in report["blackbox"]
        ],
    )
    ro = report["rollout"]
    out += [
        "",
        "## 2. Rollout throughput (absolute; ratios paired in the headline)",
        "",
        f"{ro['estimator']}, {ro['correspondences']} correspondences at "
        f"{ro['outlier_ratio']:.0%} outliers, {ro['runs_per_set']} runs per call set, "
        f"median run {ro['run_median_ms']:.1f} ms in a lone actor. Cores obtained: "
        "the actors' CPU seconds over the wall time; below the actor count, other "
        "load on the machine capped the speed-up.",
        "",
    ]
    out += _table(
        [
            "actors",
            "runs/s (median)",
            "runs/s (best)",
            "speed-up",
            "efficiency",
            "ms/run in actor",
            "cores obtained",
            "efficiency per core obtained",
        ],
        [
            [
                r["actors"],
                _f(r["runs_per_s"], 2),
                _f(r["best_runs_per_s"], 2),
                _f(r["speedup"], 2),
                f"{r['efficiency']:.0%}",
                _f(r["run_median_ms"]),
                _f(r["cores_used"], 2),
                "n/a"
                if r["efficiency_per_core"] is None
                else f"{r['efficiency_per_core']:.0%}",
            ]
            for r in ro["by_actors"]
        ],
    )
    out += [
        "",
        "The same runs in plain processes (no Ray, one thread each), timed right "
        "after each actor set: "
        + ", ".join(
            f"{r['processes']} process(es) {r['runs_per_s']:.2f} runs/s "
            f"(speed-up {r['speedup']:.2f})"
            for r in ro["plain_processes"]
        )
        + ". Their speed-up is what this machine gives parallel work; the actors' "
        "is measured against it.",
        "",
        f"Ray overhead per call: {ro['ray_overhead_ms_per_call']:.2f} ms "
        f"({ro['ray_overhead_fraction_of_run']:.2%} of one run, "
        f"{ro['ray_overhead_fraction_of_step_chunk']:.2%} of a paper step's chunk "
        f"per actor); {ro['ray_overhead_ms_per_call_in_sets']:.2f} ms per call "
        "within the throughput sets. Peak memory: actors "
        + ", ".join(f"{m:.0f}" for m in ro.get("actor_peak_rss_mb", []))
        + f" MiB, learner process {meta.get('learner_peak_rss_mb', 0):.0f} MiB.",
        "",
        "## 3. Learner cost per pair (absolute ms)",
        "",
    ]
    out += _table(
        [
            "backbone",
            "device",
            "size",
            "forward",
            "key points",
            "MNN",
            "matches",
            "backward",
            "total",
            "MNN size",
        ],
        [
            [
                r["backbone"],
                r["device"],
                f"{r['height']}x{r['width']}",
                _f(r["forward_ms"]),
                _f(r["keypoints_ms"]),
                _f(r["mnn_ms"]),
                _f(r["matches_ms"]),
                _f(r["backward_ms"]),
                _f(r["total_ms"]),
                _f(r["num_mnn"], 0),
            ]
            for r in report["learner"]
        ],
    )
    out += [
        "",
        "## 4. Training step at paper settings (absolute; interleaved with section 5)",
        "",
        "Each row: the median over the repetitions of that arm alone (absolute "
        "times, not paired; the headline's ratios are).",
        "",
    ]
    out += _table(
        [
            "mode",
            "B",
            "actors",
            "s/step",
            "s/pair",
            "black box ms/run",
            "learner s",
            "learner share",
            "forward / sampling / wait / backward s",
            "bound s",
            "step/bound (parts as run)",
            "GT inliers",
        ],
        [
            [
                r["mode"],
                r["batch_size"],
                r["actors"],
                _f(r["step_s"], 2),
                _f(r["per_pair_s"], 2),
                _f(r["blackbox_run_ms"]),
                _f(r["learner_s"], 2),
                f"{r['learner_share']:.0%}",
                " / ".join(
                    _f(r["split_s"][k], 2)
                    for k in ("forward", "sampling", "wait", "backward")
                ),
                _f(r["bound_s"], 2),
                _f(r["step_over_bound_own"], 2),
                f"{r['gt_inlier_ratio']:.0%}",
            ]
            for r in report["step"]
        ],
    )
    ref = report["reference"]
    stages = ", ".join(f"{k} {v:.2f}" for k, v in ref["stages_s"].items())
    backbone = report["step"][0].get("backbone", "superpoint")
    weights_note = (
        "Random SuperPoint weights: the sampled matches are nearly all outliers, "
        "so RANSAC runs its 1000 iterations (its slowest case)."
        if backbone == "superpoint"
        else f"Backbone {backbone} as rfp train builds it (model.weights or the "
        "packaged weights)."
    )
    out += [
        "",
        "Bound: 9 B t_bb / A + B t_L, with the black-box time per run t_bb and "
        "the learner's time per pair t_L (data, forward, sampling, backward, Adam) "
        "of the in-process B-pair step of the same repetition (each part alone); "
        "'parts as run' takes both from the step itself (slowed where the actors "
        "and the learner share cores). Learner share: the learner's own time "
        "over the step; the rest is waiting for the black box. " + weights_note,
        "",
        "## 5. Paper's sequential loop (absolute; interleaved with section 4)",
        "",
        f"{ref['step_s']:.2f} s per step (one pair, 9 sequential runs); "
        f"seconds per stage: {stages}.",
        "",
    ]
    return "\n".join(out)


#: Headline ratios in the order shown, with their labels (``ratios`` keys).
HEADLINE = (
    ("speedup_2_over_1", "black-box calls: 2 rollout actors over 1 (speed-up)"),
    (
        "hardware_speedup_2_over_1",
        "black-box calls: 2 plain processes over 1 (no Ray: the machine's ceiling)",
    ),
    ("speedup_over_hardware", "black-box calls: actors' speed-up over the ceiling"),
    (
        "step_speedup_actors_over_1",
        "whole steps (B pairs): A actors over 1 (speed-up)",
    ),
    (
        "step_hardware_speedup_actors_over_1",
        "the step's runs: A plain processes over 1 (the machine's ceiling)",
    ),
    ("step_speedup_over_ceiling", "whole steps: speed-up over the ceiling"),
    (
        "step_speedup_over_serial_ceiling",
        "whole steps: speed-up over the ceiling with the learner in series",
    ),
    ("ratio_vs_reference_loop", "reference loop s/step over ours (B=1, actors)"),
    (
        "ratio_vs_reference_loop_per_pair",
        "reference loop s/pair over ours (B pairs, actors)",
    ),
    (
        "ratio_vs_reference_loop_per_pair_pipelined",
        "reference loop s/pair over ours pipelined (max_staleness 1, B pairs)",
    ),
    ("step_over_bound", "our step (B pairs, actors) over its bound"),
    (
        "step_over_bound_at_ceiling",
        "our step over its bound with the black box at the ceiling's speed-up",
    ),
    ("pipelined_step_over_bound", "pipelined step (B pairs) over the bound"),
    ("pipelined_over_synchronous", "pipelined step over the synchronous step"),
)


def _default_step(report: dict) -> str:
    """The split of the step ``rfp train`` runs by default (B pairs, A actors)."""
    r = next(r for r in report["step"] if r["arm"] == "ours_B")
    return (
        f"The default training step ({r['backbone']}, B={r['batch_size']}, "
        f"{r['actors']} actors; absolute medians): {_f(r['step_s'], 2)} s, of which "
        f"the learner {_f(r['learner_s'], 2)} s ({r['learner_share']:.0%}) and "
        f"waiting for the actors {_f(r['split_s']['wait'], 2)} s; a black-box run "
        f"{_f(r['blackbox_run_ms'], 0)} ms in an actor."
    )


def _ratio_cells(r: dict | None) -> list[str]:
    if r is None:
        return ["n/a"] * 5
    load = r["load"]
    load_text = (
        "n/a"
        if load is None
        else f"{load['median']:.1f} ({load['min']:.1f}-{load['max']:.1f})"
    )
    half = max(r["hi"] / r["median"] - 1, 1 - r["lo"] / r["median"])
    stability = f"±{half:.0%}" if r["stable"] else f"UNSTABLE (±{half:.0%})"
    return [
        _f(r["median"], 2),
        f"{r['lo']:.2f}-{r['hi']:.2f}",
        str(r["repeats"]),
        load_text,
        stability,
    ]


def headline(report: dict, counts: list[int], paper_step_s) -> dict:
    """The headline: every paired ratio (``ratios``: median, interval, stability,
    load) and, flat, each one's median under its own key."""
    ratios = {
        **report["rollout"].get("paired", {}),
        **report["paired_steps"]["ratios"],
    }
    ours_b = next(r for r in report["step"] if r["arm"] == "ours_B")
    return {
        "ratios": ratios,
        **{k: v["median"] for k, v in ratios.items()},
        "unstable": sorted(k for k, v in ratios.items() if not v["stable"]),
        "step_backbone": ours_b.get("backbone"),
        "learner_share": ours_b["learner_share"],
        "reference_step_s": report["reference"]["step_s"],
        "paper_step_s": list(paper_step_s),
        "actors": counts[-1],
    }


def meta(cfg, counts: list[int], load: float) -> dict:
    """Machine, versions, load and configuration of a run."""
    import cv2

    return {
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)),
        "load_before": load,
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "torch_threads": torch.get_num_threads(),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "opencv": cv2.__version__,
            "ray": importlib.metadata.version("ray"),
            "numpy": np.__version__,
        },
        "actor_counts": counts,
        "config": dataclasses.asdict(cfg),
    }
