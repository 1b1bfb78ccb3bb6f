"""The training stage: ``main(config) -> run_dir`` (``rfp train``).

Run directory layout::

    RUN_DIR/config.yaml          the resolved configuration
    RUN_DIR/metrics.jsonl        one JSON line per logged step
    RUN_DIR/checkpoints/last.pt  models, optimisers, step, RNG states (atomic)
    RUN_DIR/weights/             the trained weights in their input formats
    RUN_DIR/summary.json         steps, bad pairs skipped (each with its reason),
                                 actor restarts, validation gaps

A run that cannot go on (a lost node, a checkpoint that cannot be written) stops
with :class:`common.errors.RunStopped`, naming the last checkpoint that
``--resume`` continues from.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.config import (
    Config,
    ConfigError,
    help_text,
    load_config,
    preset_path,
    save_config,
)
from common.config_check import check_config
from common.data import build_dataset
from common.data.augment import pair_augmentation
from common.errors import RunStopped
from common.models.ngransac import NGRansacNet, load_ngransac, save_ngransac
from common.models.registry import build_backbone, export_backbone
from common.system import flush_denormals, resolve_device
from learner.checkpoint import (
    CHECKPOINT,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    truncate_metrics,
)
from learner.dashboard import Dashboard
from learner.dashboard_media import TrainingMedia, actor_memory
from learner.learner import Learner
from learner.metrics import flat_metrics, plain
from learner.step import PairStream, Pipeline, train_step
from rollout.evaluator import broadcast_state
from rollout.pool import BlackBox, Runtime


def make_run_dir(config: Config) -> Path:
    if config.run_dir:
        return Path(config.run_dir)
    return Path("runs") / time.strftime("%Y%m%d-%H%M%S")


def build_ngransac(config: Config):
    if config.estimator.name != "ngransac":
        return None
    if config.estimator.ngransac_weights:
        return load_ngransac(config.estimator.ngransac_weights)
    print(
        "NG-RANSAC: no estimator.ngransac_weights given, starting from random weights"
    )
    return NGRansacNet()


def main(
    config: Config, resume: bool = False, blackbox: BlackBox | None = None
) -> Path:
    """Train; returns the run directory. ``resume`` continues from its checkpoint."""
    # Every value checked before a run directory is made or Ray starts.
    check_config(config)
    run_dir = make_run_dir(config)
    ckpt_path = run_dir / CHECKPOINT
    if resume and not ckpt_path.exists():
        raise FileNotFoundError(f"{ckpt_path}: no checkpoint to resume from")
    if not resume and ckpt_path.exists():
        raise FileExistsError(
            f"{run_dir} already holds a run; pass --resume {run_dir} to continue it"
        )
    writable_run_dir(run_dir)
    save_config(config, run_dir / "config.yaml")
    tc = config.train
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed % 2**32)

    device = resolve_device(tc.device)
    model, message = build_backbone(config.model)
    print(message)
    learner = Learner(config, model, device, ngransac=build_ngransac(config))
    stream = PairStream(
        build_dataset(config.data, "train"),
        tc.seed,
        pairs_per_scene=config.data.pairs_per_scene,
        augment=pair_augmentation(config.data),
    )
    metrics_path = run_dir / "metrics.jsonl"
    saved = {"step": None}  # the step of the last checkpoint written or loaded
    if resume:
        load_checkpoint(run_dir, learner, stream, device, config)
        truncate_metrics(metrics_path, learner.step)
        saved["step"] = learner.step
        print(f"resumed {run_dir} at step {learner.step}")

    dashboard = Dashboard(config, run_dir)
    summary: dict = {}
    try:
        runtime = Runtime(config, blackbox)
        try:
            with flush_denormals():
                _loop(
                    config,
                    learner,
                    stream,
                    runtime,
                    run_dir,
                    metrics_path,
                    dashboard,
                    saved,
                )
        finally:
            summary = run_summary(learner, stream, runtime)
            runtime.close()
    except RunStopped as e:
        where = (
            f"the checkpoint of step {saved['step']} ({run_dir / CHECKPOINT}) is "
            f"intact: rfp train --resume {run_dir} continues from it"
            if saved["step"] is not None
            else "no checkpoint was written yet: start the run again"
        )
        raise RunStopped(f"{e}\nstopped at step {learner.step}; {where}") from e
    finally:
        dashboard.close()
    write_summary(run_dir, summary)
    export_backbone(learner.model, run_dir / "weights" / f"{config.model.backbone}.pth")
    if learner.ngransac is not None:
        save_ngransac(learner.ngransac, run_dir / "weights" / "ngransac.net")
    return run_dir


def writable_run_dir(run_dir: Path) -> None:
    """Create ``run_dir`` and write a file in it, or fail naming it: before the
    model is built or Ray starts, not at the first checkpoint."""
    probe = run_dir / f".write-test-{os.getpid()}"
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise RunStopped(
            f"run directory {run_dir}: cannot write there ({e.strerror or e}); "
            "give --run-dir a writable folder"
        ) from None


def run_summary(learner, stream, runtime) -> dict:
    """What a run met besides its numbers: bad pairs (each error once, with how
    often it was skipped), actor restarts and OOM kills, validation gaps."""
    stats = getattr(runtime.blackbox, "stats", None)
    lost = getattr(runtime.validator, "lost", None) or []
    return {
        "steps": learner.step,
        "skipped_pairs": stream.skipped,
        "bad_pairs": [{"error": k, "times": v} for k, v in stream.bad.items()],
        "actor_restarts": getattr(stats, "restarts", 0),
        "resubmitted_runs": getattr(stats, "resubmitted", 0),
        "oom_kills": getattr(stats, "oom_kills", 0),
        "validation_gaps": list(lost),
    }


def write_summary(run_dir: Path, summary: dict) -> None:
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    if summary["bad_pairs"]:
        print(
            f"skipped {summary['skipped_pairs']} bad pair(s), "
            f"{len(summary['bad_pairs'])} distinct:",
            file=sys.stderr,
        )
        for bad in summary["bad_pairs"]:
            print(f"  {bad['error']} (x{bad['times']})", file=sys.stderr)
    for gap in summary["validation_gaps"]:
        print(
            f"validation of policy version {gap['version']} lost: {gap['reason']}",
            file=sys.stderr,
        )


def _loop(
    config, learner, stream, runtime, run_dir, metrics_path, dashboard, saved
) -> None:
    tc = config.train
    bar = tqdm(
        total=tc.iterations,
        initial=learner.step,
        desc="train",
        unit="step",
        disable=None,
        file=sys.stderr,
    )
    validator = runtime.validator
    media = TrainingMedia(config, run_dir, dashboard)
    media.begin(learner.step, learner.model, learner.ngransac)
    with metrics_path.open("a") as log:

        def write(step: int, metrics: dict) -> None:
            log.write(json.dumps({"step": step, **plain(metrics)}) + "\n")
            log.flush()
            dashboard.log(plain(metrics), step)

        def collect(wait: bool = False) -> None:
            if validator is None:
                return
            for summary in validator.poll(wait):
                # Logged when it arrives, tagged with the version it evaluated.
                write(learner.step, flat_metrics(summary))
                media.on_validation(summary, learner.step)
                line = (
                    f"validation (policy version {summary['version']}): "
                    f"AUC@10 {summary['auc']['10']:.3f}"
                )
                if "uniform" in summary:
                    line += (
                        f" (NG-RANSAC version {summary['ngransac_version']}; "
                        f"uniform weights {summary['uniform']['auc']['10']:.3f})"
                    )
                bar.write(line)

        pipeline = Pipeline() if tc.max_staleness == 1 else None
        while learner.step < tc.iterations:
            errors: list[float] = []
            if pipeline is not None:
                coming = learner.step + 1
                pipeline.allow = coming % tc.checkpoint_every != 0 and (
                    coming < tc.iterations
                )
            metrics = train_step(
                config, learner, stream, runtime.blackbox, errors, pipeline
            )
            step = learner.step
            media.add_errors(errors)
            if media.due(step):
                metrics.update(actor_memory(runtime.blackbox, validator))
            if step % tc.log_every == 0 or step == tc.iterations:
                write(step, metrics)
            media.on_step(step, learner.model, learner.ngransac)
            if step % tc.checkpoint_every == 0 or step == tc.iterations:
                try:
                    save_checkpoint(learner, stream, config, run_dir)
                except CheckpointError as e:
                    raise RunStopped(
                        f"{e}; free space or fix the folder's permissions"
                    ) from e
                saved["step"] = step
            if validator is not None and (
                step % tc.val_every == 0 or step == tc.iterations
            ):
                # Both networks: validation with NG-RANSAC runs the learner's one.
                validator.submit(
                    broadcast_state(learner.model, learner.ngransac),
                    learner.policy_version,
                )
            collect()
            bar.update(1)
            bar.set_postfix(
                loss=f"{metrics['train/loss_mean']:.2f}",
                fail=f"{metrics['train/failure_rate']:.2f}",
            )
        collect(wait=True)
    bar.close()


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp train`` flags: --config, --set and the shortcuts of common keys."""
    parser.description = (
        "Train on the configured data (default: synthetic scenes). "
        "Configuration: defaults, then --config YAML, then --set overrides, then "
        "the shortcut flags."
    )
    parser.epilog = "configuration keys (for --set key=value):\n" + help_text()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    p = parser
    p.add_argument(
        "--config",
        help="YAML file or preset name in deploy/configs (default, paper, local)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one configuration key, e.g. --set train.lr_features=1e-6",
    )
    p.add_argument("--workers", type=int, help="rollout actors (0: in-process)")
    p.add_argument("--iterations", type=int, help="optimiser steps")
    p.add_argument("--run-dir", help="run directory (default runs/<time>)")
    p.add_argument(
        "--wandb", choices=["online", "offline", "disabled", "auto"], help="wandb mode"
    )
    p.add_argument("--device", help="auto, cpu or cuda")
    p.add_argument("--seed", type=int, help="seed of sampling and data order")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its last checkpoint "
        "(its config.yaml, then any flags given here)",
    )


def _config_from_args(args: argparse.Namespace) -> Config:
    # Not config_from_args: the CLI then calls run(args), which passes --resume.
    overrides = list(args.overrides)
    shortcut = {
        "train.workers": args.workers,
        "train.iterations": args.iterations,
        "run_dir": args.run_dir,
        "wandb.mode": args.wandb,
        "train.device": args.device,
        "train.seed": args.seed,
    }
    if args.resume:
        shortcut["run_dir"] = args.resume
        path = Path(args.resume) / "config.yaml"
        if args.config:
            raise ConfigError("--resume takes its run's config.yaml; drop --config")
    else:
        path = preset_path(args.config) if args.config else None
    overrides += [f"{k}={v}" for k, v in shortcut.items() if v is not None]
    return load_config(path, overrides)


def run(args: argparse.Namespace) -> Path:
    """``rfp train``: the configuration of ``args``, trained (resumed with
    ``--resume``); returns the run directory."""
    return main(_config_from_args(args), resume=bool(args.resume))
