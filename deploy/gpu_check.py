"""``deploy/gpu-check.sh``: the figures of deploy/README.md's scaling model, measured
on a machine with CUDA in one short run (a few minutes), written as one JSON.

1. The learner's cost per pair (``learner.bench.parts.learner_cost``: forward, key
   points, MNN, match sampling, backward) for XFeat, DISK and SuperPoint at 480x640
   and 768x1024 on the GPU (DISK and SuperPoint with the weights ``rfp train``
   would use, random when none are installed: the cost is the network's).
2. A short ``rfp train`` (synthetic pairs, 480x640, the default XFeat) with the
   learner on CUDA and the rollout actors on the CPUs: seconds per step and its
   split into the learner's own time and the wait for the actors.

Without CUDA it stops at once with exit status 2 and says so; ``--dry-run`` takes the
same path on the CPU at a tiny size (what the tests run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

SIZES = ("480x640", "768x1024")
BACKBONES = ("xfeat", "disk", "superpoint")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="deploy/gpu-check.sh",
        description="Learner cost per pair on CUDA (XFeat, DISK, SuperPoint at "
        "480x640 and 768x1024) and a short training run with the learner on CUDA "
        "and the actors on the CPUs; writes one JSON.",
    )
    p.add_argument("--output", default="gpu-check.json", help="JSON report path")
    p.add_argument("--steps", type=int, default=20, help="training steps (20)")
    p.add_argument(
        "--repeats", type=int, default=5, help="timed pairs per learner cell (5)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="rollout actors of the training run (default: usable CPUs - 1)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="the same path on the CPU at 64x96 with 2 steps (no CUDA needed)",
    )
    args = p.parse_args(argv)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name}: at least 1, got {getattr(args, name)}")
    if args.workers is not None and args.workers < 1:
        p.error(f"--workers: at least 1, got {args.workers}")
    return args


def learner_rows(device: torch.device, sizes, repeats: int, num_keypoints: int):
    from common.config import SamplingConfig
    from common.data import render_pair
    from learner.bench.parts import learner_cost, parse_size

    pairs = [render_pair(0, *parse_size(s)) for s in sizes]
    sc = SamplingConfig(num_keypoints=num_keypoints)
    rows = []
    for backbone in BACKBONES:
        t0 = time.perf_counter()
        rows += learner_cost(backbone, device, pairs, sc, repeats)
        print(f"learner {backbone}: {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


def training(args, device: str, size: str, num_keypoints: int) -> dict:
    """``rfp train`` for ``args.steps`` steps; the step split from metrics.jsonl
    (the first step, which pays the one-off costs, left out of the medians)."""
    from learner import train
    from learner.bench.parts import parse_size

    H, W = parse_size(size)
    workers = args.workers or max(1, len(os.sched_getaffinity(0)) - 1)
    with tempfile.TemporaryDirectory(prefix="rfp-gpu-check-") as tmp:
        run_dir = Path(tmp) / "train"
        flags = [
            "--workers",
            str(workers),
            "--iterations",
            str(args.steps),
            "--seed",
            "0",
            "--wandb",
            "disabled",
            "--run-dir",
            str(run_dir),
            "--set",
            f"train.device={device}",
            "--set",
            "train.val_every=0",
            "--set",
            f"train.checkpoint_every={args.steps}",
            "--set",
            f"data.image_height={H}",
            "--set",
            f"data.image_width={W}",
            "--set",
            f"sampling.num_keypoints={num_keypoints}",
        ]
        t0 = time.perf_counter()
        # rfp train's own flags and stage (the CLI module is the entry point's).
        parser = argparse.ArgumentParser(prog="rfp train")
        train.add_arguments(parser)
        train.run(parser.parse_args(flags))
        wall = time.perf_counter() - t0
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        rows = [json.loads(line) for line in lines if line.strip()]
    steps = [r for r in rows if "system/step_time" in r]
    timed = steps[1:] or steps

    def med(key: str) -> float:
        return float(np.median([r[key] for r in timed]))

    learner = [
        sum(r[f"system/{k}_time"] for k in ("data", "forward", "sampling", "backward"))
        for r in timed
    ]
    step = med("system/step_time")
    return {
        "workers": workers,
        "image_size": size,
        "steps": len(steps),
        "wall_s": wall,
        "step_s": step,
        "step_times_s": [r["system/step_time"] for r in steps],
        "learner_s": float(np.median(learner)),
        "wait_s": med("system/wait_time"),
        "learner_share": float(np.median(learner)) / step,
        "blackbox_run_ms": med("rollout/blackbox_time_mean") * 1e3,
    }


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    if not args.dry_run and not torch.cuda.is_available():
        print(
            f"gpu-check: CUDA is not available here (torch {torch.__version__}, "
            f"built for CUDA {torch.version.cuda}); run it on a machine with an "
            "NVIDIA GPU, or pass --dry-run for the CPU path",
            file=sys.stderr,
        )
        raise SystemExit(2)
    device = "cpu" if args.dry_run else "cuda"
    sizes = ("64x96",) if args.dry_run else SIZES
    steps = 2 if args.dry_run else args.steps
    args.steps = steps
    keypoints = 150 if args.dry_run else 600
    t0 = time.perf_counter()
    report = {
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "host": platform.node(),
        "dry_run": args.dry_run,
        "gpu": torch.cuda.get_device_name(0) if device == "cuda" else None,
        "cpus": len(os.sched_getaffinity(0)),
        "torch": torch.__version__,
        "num_keypoints": keypoints,
        "learner": learner_rows(torch.device(device), sizes, args.repeats, keypoints),
    }
    report["train"] = training(args, device, sizes[0], keypoints)
    report["wall_s"] = time.perf_counter() - t0
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"gpu-check: {out} ({report['wall_s']:.0f} s)")
    return out


if __name__ == "__main__":
    main()
