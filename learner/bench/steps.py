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
from learner.bench.paired import interleave, paired_ratio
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


class Recorder:
    """A black box that keeps the tasks it is given (the plain processes then run
    exactly a step's runs)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.stats = getattr(inner, "stats", None)
        self.tasks: list = []

    def submit(self, tasks):
        self.tasks.extend(tasks)
        return self.inner.submit(tasks)

    def gather(self, handle):
        return self.inner.gather(handle)


SPLIT = ("data", "forward", "sampling", "wait", "backward")


class StepArm:
    """One configuration of ``train_step`` (its own learner and pair stream), one
    timed step per call: ``{"step", "bb", "learner", "gt", *SPLIT}`` in seconds.

    Call ``i`` steps on the pairs at stream position ``(i + 1) * stride`` (the same
    pairs for every arm of a repetition; ``stride`` is the largest batch).
    Pipelined (``max_staleness = 1``): an untimed step on the batch before fills
    the pipeline, so the timed one gathers runs dispatched a step earlier and
    dispatches the next step's, as in training; those are drained afterwards
    (untimed), so that the next arm of the interleaving finds the actors idle.
    """

    def __init__(
        self, cfg: BenchConfig, config: Config, dataset, blackbox, actors, stride
    ):
        self.config = config
        self.blackbox = blackbox
        self.actors = actors
        self.stride = stride
        self.calls = 0
        device = resolve_device(config.train.device)
        self.learner = Learner(config, build_backbone(config.model)[0], device)
        self.stream = PairStream(dataset, cfg.seed)
        self.pipeline = Pipeline() if config.train.max_staleness else None

    def _step(self) -> dict:
        return train_step(
            self.config,
            self.learner,
            self.stream,
            self.blackbox,
            pipeline=self.pipeline,
        )

    def __call__(self) -> dict:
        self.calls += 1
        self.stream.cursor = self.calls * self.stride
        if self.pipeline is not None:
            self.stream.cursor -= self.config.train.batch_size
            self._step()
        m = self._step()
        if self.pipeline is not None and self.pipeline.pending is not None:
            for _, handle in self.pipeline.pending.inflight:
                self.blackbox.gather(handle)
            self.pipeline.pending = None
        parts = {k: m[f"system/{k}_time"] for k in SPLIT}
        # The learner's own time; in-process the runs happen while it submits,
        # outside these parts, and a distributed step's submit (serialisation)
        # is Ray's cost, not the learner's.
        learner_s = sum(v for k, v in parts.items() if k != "wait")
        return {
            "step": m["system/step_time"],
            "bb": m["rollout/blackbox_time_mean"],
            "learner": learner_s,
            "gt": m["rollout/gt_inlier_ratio"],
            **parts,
        }


def step_arms(cfg: BenchConfig, pools: dict, plain: dict, dataset) -> dict:
    """The arms of the interleaved step section.

    ``reference``: the paper's loop, one pair; ``ours_1``: our step on the A actors,
    one pair; ``ours_B`` the same with B pairs; ``ours_B_1actor``: B pairs on one
    actor; ``in_process_B``: B pairs, the black box in the learner's process (the
    bound's parts, each alone); ``pipelined_B``: B pairs, max_staleness 1;
    ``plain_1``/``plain_A``: one B-pair step's runs in 1 and A plain processes
    (the machine's ceiling for the actors).
    """
    A, B = max(pools), cfg.step_batch
    step = dict(
        ours_1=(1, A, 0),
        ours_B=(B, A, 0),
        in_process_B=(B, 0, 0),
        pipelined_B=(B, A, 1),
    )
    if A > 1:
        step["ours_B_1actor"] = (B, 1, 0)
    arms: dict = {}
    recorder = None
    for name, (batch, workers, staleness) in step.items():
        config = step_config(cfg, batch, workers, staleness)
        if workers == 0:
            blackbox = InProcessPool(config.estimator)
        else:
            blackbox = pools[workers]
        if name == "ours_B":
            blackbox = recorder = Recorder(blackbox)
        arms[name] = StepArm(cfg, config, dataset, blackbox, max(workers, 1), B)
    # One untimed step pays the process's one-off costs (allocator, kernels; the
    # pools and plain processes had their first calls in section 2) and gives
    # the runs of one B-pair step for the plain processes.
    arms["ours_B"]()
    arms["ours_B"].calls = 0
    tasks = list(recorder.tasks)
    arms["ours_B"].blackbox = recorder.inner
    config = step_config(cfg, 1, 0)
    loop = ReferenceLoop(
        config, build_backbone(config.model)[0], resolve_device(config.train.device)
    )
    stream = PairStream(dataset, cfg.seed)

    calls = [0]

    def reference() -> dict:
        # The first pair of the repetition's batch, as ``ours_1`` steps on.
        calls[0] += 1
        stream.cursor = calls[0] * B
        (pair,), _ = stream.next_batch(1)
        out = loop.step(pair)
        return {"step": out.pop("step"), **out}

    arms["reference"] = reference
    if A > 1:
        for n in (1, A):
            arms[f"plain_{'A' if n == A else 1}"] = lambda p=plain[n]: {
                "step": p.run(tasks)
            }
    return arms


def step_section(cfg: BenchConfig, pools: dict, plain: dict, dataset, bar) -> dict:
    """Sections 4-5, interleaved: every arm of :func:`step_arms` once per
    repetition (the order reversed every other one); per-arm medians for the
    tables (absolute times) and the paired ratios of the headline."""
    bar.set_description("4-5 steps: warm-up")
    arms = step_arms(cfg, pools, plain, dataset)
    A, B = max(pools), cfg.step_batch

    def tick(rep: int) -> None:
        bar.set_description(f"4-5 steps: repetition {rep + 1}/{cfg.step_repeats}")
        bar.update(1)

    res, loads = interleave(arms, cfg.step_repeats, tick)
    step = {k: [r["step"] for r in v] for k, v in res.items()}
    alone = res["in_process_B"]
    # The bound 9 B t_bb / A + B t_L of each repetition, from the in-process step
    # of the same repetition (black box and learner each alone).
    t_bb = np.array([r["bb"] for r in alone])
    t_L = np.array([r["learner"] for r in alone]) / B

    def bound(batch: int, actors: int) -> np.ndarray:
        return 9 * batch * t_bb / actors + batch * t_L

    per_pair = np.asarray(step["ours_B"]) / B
    ratios = {
        "ratio_vs_reference_loop": paired_ratio(
            step["reference"], step["ours_1"], loads
        ),
        "ratio_vs_reference_loop_per_pair": paired_ratio(
            step["reference"], per_pair, loads
        ),
        "ratio_vs_reference_loop_per_pair_pipelined": paired_ratio(
            step["reference"], np.asarray(step["pipelined_B"]) / B, loads
        ),
        "step_over_bound": paired_ratio(step["ours_B"], bound(B, A), loads),
        "pipelined_step_over_bound": paired_ratio(
            step["pipelined_B"], bound(B, A), loads
        ),
        "pipelined_over_synchronous": paired_ratio(
            step["pipelined_B"], step["ours_B"], loads
        ),
    }
    if A > 1:
        speedup = np.asarray(step["ours_B_1actor"]) / np.asarray(step["ours_B"])
        ceiling = np.asarray(step["plain_1"]) / np.asarray(step["plain_A"])
        # With the learner in series with the runs (no overlap), the best a step
        # can gain from A processes: Amdahl's law with this repetition's parts.
        serial = B * t_L
        amdahl = (serial + np.asarray(step["plain_1"])) / (
            serial + np.asarray(step["plain_A"])
        )
        ratios["step_speedup_actors_over_1"] = paired_ratio(
            step["ours_B_1actor"], step["ours_B"], loads
        )
        ratios["step_hardware_speedup_actors_over_1"] = paired_ratio(
            step["plain_1"], step["plain_A"], loads
        )
        ratios["step_speedup_over_ceiling"] = paired_ratio(speedup, ceiling, loads)
        # The bound with the black box at the speed A processes really get here
        # (``ceiling`` x, not A x): the bound's ``/ A`` assumes cores that do not
        # slow each other down, which a small VM does not give.
        at_ceiling = 9 * B * t_bb / ceiling + B * t_L
        ratios["step_over_bound_at_ceiling"] = paired_ratio(
            step["ours_B"], at_ceiling, loads
        )
        ratios["step_speedup_over_serial_ceiling"] = paired_ratio(
            speedup, amdahl, loads
        )
    rows = []
    modes = dict(
        in_process_B=("in-process", B, 1),
        ours_1=("distributed", 1, A),
        ours_B=("distributed", B, A),
        ours_B_1actor=("distributed", B, 1),
        pipelined_B=("distributed, pipelined", B, A),
    )
    for name, (mode, batch, actors) in modes.items():
        if name in res:
            row = _row(mode, batch, actors, res[name], bound(batch, actors))
            rows.append({"arm": name, "backbone": cfg.step_backbone, **row})
    ref = res["reference"]
    stages = sorted({k for s in ref for k in s} - {"step", "loss_mean"})
    reference = {
        "step_s": float(np.median(step["reference"])),
        "step_times_s": step["reference"],
        "stages_s": {k: float(np.median([s.get(k, 0.0) for s in ref])) for k in stages},
    }
    # Absolute wall seconds of one B-pair step's runs in 1 and A plain processes.
    plain_rows = {k: step[k] for k in ("plain_1", "plain_A") if k in step}
    return {
        "rows": rows,
        "reference": reference,
        "ratios": ratios,
        "plain_s": plain_rows,
        "runs_per_step": 9 * B,
        "load": loads,
    }


def _row(mode, batch, actors, runs: list[dict], bound: np.ndarray) -> dict:
    """One table row: per-arm medians (absolute seconds, each arm's own)."""
    med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    bound_own = 9 * batch * med["bb"] / actors + med["learner"]
    return {
        "mode": mode,
        "batch_size": batch,
        "actors": actors,
        "step_s": med["step"],
        "step_times_s": [r["step"] for r in runs],
        # Per repetition, for the paired ratios (and their check).
        "repetitions": [{k: r[k] for k in ("step", "bb", "learner")} for r in runs],
        "per_pair_s": med["step"] / batch,
        "blackbox_run_ms": med["bb"] * 1e3,
        "learner_s": med["learner"],
        # What the issue asks of the default step: is it black-box bound? The
        # learner's own share of the step; the rest is waiting for the actors.
        "learner_share": med["learner"] / med["step"],
        "split_s": {k: med[k] for k in SPLIT},
        "bound_s": float(np.median(bound)),
        "bound_own_s": bound_own,
        "step_over_bound_own": med["step"] / bound_own,
        "gt_inlier_ratio": med["gt"],
    }
