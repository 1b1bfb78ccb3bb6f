"""Sections 3-5 of ``rfp bench`` without Ray: the learner's cost per pair at several
sizes, full training steps on a given black box (in-process or the actor pool that
``learner.bench.bench`` passes in) with their bound, and the paper's reference loop."""

from __future__ import annotations

import numpy as np
import torch

from common.config import (
    Config,
    DataConfig,
    EstimatorConfig,
    ModelConfig,
    SamplingConfig,
    TrainConfig,
)
from common.data import render_pair
from common.data.synthetic import SyntheticDataset
from common.models.registry import build_backbone
from common.system import resolve_device
from learner.bench.config import BenchConfig
from learner.bench.parts import learner_cost, parse_size
from learner.bench.reference import ReferenceLoop
from learner.learner import Learner
from learner.step import PairStream, Pipeline, train_step
from rollout.pool import InProcessPool


def learner_section(cfg: BenchConfig, sizes, bar) -> list[dict]:
    """Section 3: rows per backbone, device and size (sizes vary fastest)."""
    sc = SamplingConfig(num_keypoints=cfg.num_keypoints)
    pairs = [render_pair(cfg.seed, H, W) for H, W in sizes]
    rows = []
    for backbone in cfg.backbones:
        for dev in cfg.devices:
            bar.set_description(f"3 learner: {backbone} on {dev}")
            device = torch.device(dev)
            rows += learner_cost(backbone, device, pairs, sc, cfg.learner_repeats)
            bar.update(len(pairs))
    return rows


# ------------------------------------------------------------------ section 4
def step_config(
    cfg: BenchConfig, batch: int, workers: int, staleness: int = 0
) -> Config:
    """The paper's settings (600 key points, 3 x 3 runs, its RANSAC, lr 1e-7)."""
    H, W = parse_size(cfg.step_image_size)
    return Config(
        data=DataConfig(source="synthetic", image_height=H, image_width=W),
        model=ModelConfig(backbone=cfg.step_backbone, weights=cfg.step_weights),
        sampling=SamplingConfig(num_keypoints=cfg.num_keypoints),
        estimator=EstimatorConfig(name=cfg.step_estimator),
        train=TrainConfig(
            batch_size=batch,
            micro_batch_size=1,
            workers=workers,
            device=cfg.step_device,
            val_every=0,
            seed=cfg.seed,
            max_staleness=staleness,
        ),
    )


def step_pairs(cfg: BenchConfig):
    """A few synthetic pairs, rendered before any timing (the data loader's
    prefetch is not what is measured)."""
    H, W = parse_size(cfg.step_image_size)
    dataset = SyntheticDataset(num_pairs=4, first_seed=cfg.seed, height=H, width=W)
    for i in range(len(dataset)):
        dataset[i]
    return dataset


def measure_steps(
    cfg: BenchConfig, config: Config, dataset, blackbox, actors: int, warmup: bool
):
    """Median of timed ``train_step`` calls, with the bound. ``warmup``: one
    untimed step first (once per process is enough: the one-off costs are the
    allocator's and the kernels', not the learner object's)."""
    device = resolve_device(config.train.device)
    learner = Learner(config, build_backbone(config.model)[0], device)
    stream = PairStream(dataset, cfg.seed)
    pipeline = Pipeline() if config.train.max_staleness else None
    if warmup or pipeline is not None:
        # Pipelined: the untimed step also fills the pipeline (steady state).
        train_step(config, learner, stream, blackbox, pipeline=pipeline)
    steps = [
        train_step(config, learner, stream, blackbox, pipeline=pipeline)
        for _ in range(cfg.step_repeats)
    ]
    if pipeline is not None and pipeline.pending is not None:
        for _, handle in pipeline.pending.inflight:
            blackbox.gather(handle)  # nothing left on the actors for the next row
    B = config.train.batch_size
    runs = 9 * B  # n_X * n_M at the paper's settings
    in_process = config.train.workers == 0
    split = ("data", "forward", "sampling", "wait", "backward")
    rows = []
    for m in steps:
        parts = {k: m[f"system/{k}_time"] for k in split}
        # The learner's own time; in-process the runs happen while it submits,
        # outside these parts, and a distributed step's submit (serialisation)
        # is Ray's cost, not the learner's.
        learner_s = sum(v for k, v in parts.items() if k != "wait")
        rows.append(
            {
                "step": m["system/step_time"],
                "bb": m["rollout/blackbox_time_mean"],
                "learner": learner_s,
                "gt": m["rollout/gt_inlier_ratio"],
                **parts,
            }
        )
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    # With the parts as they ran in this step (slowed by sharing the cores).
    bound_own = runs * med["bb"] / actors + med["learner"]
    mode = "in-process" if in_process else "distributed"
    return {
        "mode": mode + (", pipelined" if pipeline is not None else ""),
        "backbone": config.model.backbone,
        "batch_size": B,
        "actors": actors,
        "step_s": med["step"],
        "step_times_s": [r["step"] for r in rows],
        "per_pair_s": med["step"] / B,
        "blackbox_run_ms": med["bb"] * 1e3,
        "learner_s": med["learner"],
        # What the issue asks of the default step: is it black-box bound? The
        # learner's own share of the step; the rest is waiting for the actors.
        "learner_share": med["learner"] / med["step"],
        "split_s": {k: med[k] for k in split},
        "bound_own_s": bound_own,
        "step_over_bound_own": med["step"] / bound_own,
        "gt_inlier_ratio": med["gt"],
    }


def step_section(cfg: BenchConfig, pool, actors: int, dataset, bar) -> list[dict]:
    """In-process and distributed steps for B = 1 and ``cfg.step_batch``.

    The bound of both rows of a batch size is ``9 B t_bb / actors + t_learner``
    with the parts measured alone: black-box time per run and learner time of the
    in-process step (nothing else runs then).
    """
    rows = []
    for batch in sorted({1, cfg.step_batch}):
        alone = None
        for workers, staleness in ((0, 0), (actors, 0), (actors, 1)):
            mode = "in-process" if workers == 0 else f"{actors} actors"
            mode += ", pipelined" if staleness else ""
            bar.set_description(f"4 step: B={batch}, {mode}")
            config = step_config(cfg, batch, workers, staleness)
            blackbox = InProcessPool(config.estimator) if workers == 0 else pool
            row = measure_steps(
                cfg, config, dataset, blackbox, max(workers, 1), warmup=not rows
            )
            alone = alone or row
            row["bound_s"] = (
                9 * batch * alone["blackbox_run_ms"] / 1e3 / row["actors"]
                + alone["learner_s"]
            )
            row["step_over_bound"] = row["step_s"] / row["bound_s"]
            rows.append(row)
            bar.update(1)
    return rows


def reference_section(cfg: BenchConfig, dataset, bar) -> dict:
    bar.set_description("5 reference loop")
    config = step_config(cfg, 1, 0)
    device = resolve_device(config.train.device)
    loop = ReferenceLoop(config, build_backbone(config.model)[0], device)
    loop.step(dataset[0])  # warm-up
    steps = [
        loop.step(dataset[(i + 1) % len(dataset)]) for i in range(cfg.step_repeats)
    ]
    bar.update(1)
    stages = sorted({k for s in steps for k in s} - {"step", "loss_mean"})
    return {
        "step_s": float(np.median([s["step"] for s in steps])),
        "step_times_s": [s["step"] for s in steps],
        "stages_s": {
            k: float(np.median([s.get(k, 0.0) for s in steps])) for k in stages
        },
    }
