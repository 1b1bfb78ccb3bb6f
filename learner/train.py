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
from common.data.errors import BadInputError
from common.models.registry import build_backbone, export_backbone
from common.types import Pair, RolloutResult
from learner.blackbox import BlackBox, make_blackbox, peak_rss_mb
from learner.learner import Learner, flush_denormals, resolve_device
from rollout.worker import summarize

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


class PairStream:
    """Deterministic, resumable stream of training pairs; bad pairs are skipped.

    The order is a fresh permutation per epoch from ``(seed, epoch)``, so the
    position in the stream (``cursor``) is all a checkpoint needs to continue it.
    """

    def __init__(self, dataset, seed: int, cursor: int = 0) -> None:
        if len(dataset) == 0:
            raise ValueError("the training dataset has no pairs")
        self.dataset = dataset
        self.seed = seed
        self.cursor = cursor
        self.skipped = 0
        self.skip_reasons: list[str] = []

    def _index(self, position: int) -> int:
        n = len(self.dataset)
        epoch, offset = divmod(position, n)
        perm = np.random.default_rng([self.seed, epoch]).permutation(n)
        return int(perm[offset])

    def next_batch(self, batch_size: int) -> tuple[list[Pair], list[int]]:
        pairs, ids = [], []
        misses = 0
        while len(pairs) < batch_size:
            idx = self._index(self.cursor)
            self.cursor += 1
            try:
                pairs.append(self.dataset[idx])
                ids.append(idx)
                misses = 0
            except BadInputError as e:
                # A bad pair costs that pair only: count it, say why, keep training.
                self.skipped += 1
                self.skip_reasons.append(str(e))
                misses += 1
                if misses >= len(self.dataset):
                    raise ValueError(
                        f"every training pair is unreadable; last error: {e}"
                    ) from e
        return pairs, ids


def step_metrics(results: list[RolloutResult]) -> dict[str, float]:
    """Scalars of one step's runs (names namespaced for the dashboards)."""
    summary = summarize(results)
    reasons = summary.pop("failure_reasons", {})
    out = {f"train/{k}": v for k, v in summary.items() if k != "runs"}
    # One scalar per failure reason, so dashboards can plot why runs fail.
    out.update({f"rollout/failures/{k}": float(v) for k, v in reasons.items()})
    out["rollout/runs"] = float(len(results))
    out["rollout/inlier_ratio"] = float(
        np.mean([r.num_inliers / max(len(r.inliers), 1) for r in results])
    )
    out["rollout/gt_inlier_ratio"] = float(
        np.mean([r.gt_inlier_ratio for r in results])
    )
    out["rollout/blackbox_time_mean"] = float(np.mean([r.time_s for r in results]))
    return out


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
            import ray

            ray.shutdown()


def main(
    config: Config, resume: bool = False, blackbox: BlackBox | None = None
) -> Path:
    """Train; returns the run directory. ``resume`` continues from its checkpoint."""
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


def train_step(
    config: Config,
    learner: Learner,
    stream: PairStream,
    blackbox,
    errors: list[float] | None = None,
):
    """One optimiser step over ``batch_size`` pairs in micro-batches; ``errors``
    (if given) receives each run's pose error (for the dashboard's histograms).

    Each micro-batch's runs go to the black box as soon as it is sampled, so the
    actors work while the next one is forwarded; each is backpropagated when its
    runs are back and its graph freed, and the optimiser steps once, after all of
    them (no graph is ever held across ``optimizer.step()``).
    """
    tc = config.train
    t0 = time.perf_counter()
    pairs, ids = stream.next_batch(tc.batch_size)
    t1 = time.perf_counter()
    learner.zero_grad()
    inflight, forward, sampling_time = [], 0.0, 0.0
    for i in range(0, len(pairs), tc.micro_batch_size):
        samples, tasks = learner.sample(
            pairs[i : i + tc.micro_batch_size], ids[i : i + tc.micro_batch_size]
        )
        forward += learner.timings["forward"]
        sampling_time += learner.timings["sampling"]
        inflight.append((samples, blackbox.submit(tasks)))
    t2 = time.perf_counter()
    results_all, wait, backward, parts = [], 0.0, 0.0, []
    for samples, handle in inflight:
        tw = time.perf_counter()
        results = blackbox.gather(handle)
        tb = time.perf_counter()
        parts.append(learner.backward(samples, results))
        backward += time.perf_counter() - tb
        wait += tb - tw
        results_all.extend(results)
    if errors is not None:
        errors.extend(max(r.err_R, r.err_t) for r in results_all)
    version = learner.policy_version
    tb = time.perf_counter()
    metrics = learner.optimizer_step()
    t4 = time.perf_counter()
    for key in parts[0]:
        metrics[key] = float(np.mean([p[key] for p in parts]))
    metrics.update(step_metrics(results_all))
    metrics["rollout/staleness_max"] = float(
        max(version - r.policy_version for r in results_all)
    )
    metrics.update(
        {
            "system/data_time": t1 - t0,
            "system/forward_sampling_time": t2 - t1,
            "system/forward_time": forward,
            "system/sampling_time": sampling_time,
            "system/wait_time": wait,
            "system/backward_time": backward + (t4 - tb),
            "system/step_time": t4 - t0,
            "system/runs_per_s": len(results_all) / max(t4 - t0, 1e-9),
            "system/pairs_per_s": len(pairs) / max(t4 - t0, 1e-9),
            "train/skipped_pairs": float(stream.skipped),
            "learner/policy_version": float(learner.policy_version),
            "system/learner_peak_rss_mb": peak_rss_mb(),
        }
    )
    stats = getattr(blackbox, "stats", None)
    if stats is not None:
        metrics["rollout/actor_restarts"] = float(stats.restarts)
        metrics["rollout/resubmitted_runs"] = float(stats.resubmitted)
        if stats.busy_s and wait > 0:
            # Busy time of each actor over the step's wall time since dispatch.
            span = t4 - t1
            metrics["rollout/actor_utilisation"] = float(np.mean(stats.busy_s) / span)
    return metrics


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
                bar.write(
                    f"validation (policy version {summary['version']}): "
                    f"AUC@10 {summary['auc']['10']:.3f}"
                )

        while learner.step < tc.iterations:
            errors: list[float] = []
            metrics = train_step(config, learner, stream, runtime.blackbox, errors)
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
                from rollout.evaluator import numpy_state_dict

                validator.submit(
                    numpy_state_dict(learner.model), learner.policy_version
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
