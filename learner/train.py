"""The training stage: ``main(config) -> run_dir`` and ``python -m learner.train``.

Run directory layout::

    RUN_DIR/config.yaml          the resolved configuration
    RUN_DIR/metrics.jsonl        one JSON line per logged step
    RUN_DIR/checkpoints/last.pt  models, optimisers, step, RNG states (atomic)
    RUN_DIR/weights/             the trained weights in their input formats
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.config import Config, save_config, to_dict
from common.data import build_dataset
from common.models.registry import build_backbone, export_backbone
from learner.blackbox import BlackBox, make_blackbox
from learner.device import flush_denormals, resolve_device
from learner.learner import Learner
from learner.step import PairStream, Pipeline, step_metrics, train_step

__all__ = ["PairStream", "Pipeline", "main", "step_metrics", "train_step"]

CHECKPOINT = "checkpoints/last.pt"


def make_run_dir(config: Config) -> Path:
    if config.run_dir:
        return Path(config.run_dir)
    return Path("runs") / time.strftime("%Y%m%d-%H%M%S")


def atomic_save(obj: object, path: Path) -> None:
    """Write to a temporary file, then rename: a kill never leaves half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after the checkpoint so a resumed run has no duplicates."""
    if not path.exists():
        return
    keep = [
        ln for ln in path.read_text().splitlines() if json.loads(ln)["step"] <= step
    ]
    path.write_text("".join(ln + "\n" for ln in keep))


def build_ngransac(config: Config):
    if config.estimator.name != "ngransac":
        return None
    from common.models.ngransac import NGRansacNet, load_ngransac

    if config.estimator.ngransac_weights:
        return load_ngransac(config.estimator.ngransac_weights)
    print(
        "NG-RANSAC: no estimator.ngransac_weights given, starting from random weights"
    )
    return NGRansacNet()


def _attached(tc) -> bool:
    """True when training attaches to a cluster rather than a local instance."""
    address = tc.ray_address or os.environ.get("RAY_ADDRESS")
    return bool(address) and address != "local"


class Runtime:
    """Where the black box and the validation run: in-process for ``workers = 0``,
    else Ray actors (a local instance on 127.0.0.1, or the cluster attached to)."""

    def __init__(self, config: Config, blackbox: BlackBox | None = None) -> None:
        tc = config.train
        self.started_ray = False
        self.validator = None
        self.torch_threads = torch.get_num_threads()
        if tc.workers > 0:
            from rollout.actor import start_ray  # Ray only at the edge

            # +1 logical CPU for the evaluator actor, which works only every
            # val_every steps.
            self.started_ray = start_ray(tc.ray_address, num_cpus=tc.workers + 1)
            if self.started_ray and tc.device != "cuda" and not _attached(tc):
                # Local instance: the actors share this machine's cores with the
                # learner; torch's pool collapses when its threads are preempted
                # (measured by rfp bench), so leave the actors their cores.
                torch.set_num_threads(max(1, (os.cpu_count() or 1) - tc.workers))
        self.own_blackbox = blackbox is None
        self.blackbox = blackbox or make_blackbox(config)
        if tc.val_every > 0:
            if tc.workers > 0:
                from rollout.actor import AsyncValidator

                self.validator = AsyncValidator(config)
            else:
                from rollout.evaluator import InlineValidator

                self.validator = InlineValidator(config)

    def close(self) -> None:
        if self.validator is not None:
            self.validator.close()
        if self.own_blackbox:
            self.blackbox.close()
        torch.set_num_threads(self.torch_threads)
        if self.started_ray:
            from rollout.actor import stop_ray

            stop_ray()


def main(
    config: Config, resume: bool = False, blackbox: BlackBox | None = None
) -> Path:
    """Train; returns the run directory. ``resume`` continues from its checkpoint."""
    if config.train.max_staleness not in (0, 1):
        raise ValueError(
            f"train.max_staleness: 0 or 1, got {config.train.max_staleness}"
        )
    run_dir = make_run_dir(config)
    ckpt_path = run_dir / CHECKPOINT
    if resume and not ckpt_path.exists():
        raise FileNotFoundError(f"{ckpt_path}: no checkpoint to resume from")
    if not resume and ckpt_path.exists():
        raise FileExistsError(
            f"{run_dir} already holds a run; pass --resume {run_dir} to continue it"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, run_dir / "config.yaml")
    tc = config.train
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed % 2**32)

    device = resolve_device(tc.device)
    model, message = build_backbone(config.model)
    print(message)
    learner = Learner(config, model, device, ngransac=build_ngransac(config))
    stream = PairStream(build_dataset(config.data, "train"), tc.seed)
    metrics_path = run_dir / "metrics.jsonl"
    if resume:
        state = torch.load(ckpt_path, map_location=device, weights_only=False)
        learner.load_state_dict(state["learner"])
        stream.cursor = state["data_cursor"]
        stream.skipped = state.get("skipped_pairs", 0)
        _truncate_metrics(metrics_path, learner.step)
        print(f"resumed {run_dir} at step {learner.step}")

    from learner.dashboard import Dashboard

    dashboard = Dashboard(config, run_dir)
    runtime = Runtime(config, blackbox)
    try:
        with flush_denormals():
            _loop(config, learner, stream, runtime, run_dir, metrics_path, dashboard)
    finally:
        runtime.close()
        dashboard.close()
    export_backbone(learner.model, run_dir / "weights" / f"{config.model.backbone}.pth")
    if learner.ngransac is not None:
        from common.models.ngransac import save_ngransac

        save_ngransac(learner.ngransac, run_dir / "weights" / "ngransac.net")
    return run_dir


def _checkpoint(learner: Learner, stream: PairStream, config: Config, run_dir: Path):
    atomic_save(
        {
            "learner": learner.state_dict(),
            "data_cursor": stream.cursor,
            "skipped_pairs": stream.skipped,
            "config": to_dict(config),
            "torch_rng": torch.get_rng_state(),
        },
        run_dir / CHECKPOINT,
    )


def _loop(config, learner, stream, runtime, run_dir, metrics_path, dashboard) -> None:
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
    from learner.dashboard_media import TrainingMedia, actor_memory

    media = TrainingMedia(config, run_dir, dashboard)
    media.begin(learner.step, learner.model, learner.ngransac)
    with metrics_path.open("a") as log:

        def write(step: int, metrics: dict) -> None:
            log.write(json.dumps({"step": step, **_plain(metrics)}) + "\n")
            log.flush()
            dashboard.log(_plain(metrics), step)

        def collect(wait: bool = False) -> None:
            if validator is None:
                return
            from rollout.evaluator import flat_metrics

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
                _checkpoint(learner, stream, config, run_dir)
            if validator is not None and (
                step % tc.val_every == 0 or step == tc.iterations
            ):
                from rollout.evaluator import broadcast_state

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


def _plain(metrics: dict) -> dict:
    return {k: float(v) for k, v in metrics.items()}


def cli(argv: list[str] | None = None) -> Path:
    from learner.cli import main as cli_main

    return cli_main(["train", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    cli()
