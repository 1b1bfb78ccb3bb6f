"""One training step (``train_step``) and what it draws on: the resumable pair
stream, the pipeline of ``train.max_staleness = 1`` and the step's metrics. No Ray
here: the black box is whatever ``submit``/``gather`` object it is given."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.config import Config
from common.data.errors import BadInputError
from common.system import peak_rss_mb
from common.types import Pair
from learner.control import shuffle_losses
from learner.learner import Learner
from learner.metrics import step_metrics
from learner.samples import PairSample


class PairStream:
    """Deterministic, resumable stream of training pairs; bad pairs are skipped.

    The order is a fresh permutation per epoch from ``(seed, epoch)``, so the
    position in the stream (``cursor``) is all a checkpoint needs to continue it.
    With ``pairs_per_scene`` an epoch holds at most that many pairs of each scene
    (the folders of a multi-folder dataset), a fresh random subset each epoch, so
    a scene with many pairs does not outweigh the others. ``augment(pair, rng)``
    (e.g. :func:`common.data.augment.augment_pair`) changes each pair read, with a
    generator seeded by ``(seed, position)``: a resumed run sees the same images,
    and a pair met again in a later epoch is changed differently.
    """

    def __init__(
        self,
        dataset,
        seed: int,
        cursor: int = 0,
        pairs_per_scene: int | None = None,
        augment: Callable[[Pair, np.random.Generator], Pair] | None = None,
    ) -> None:
        if len(dataset) == 0:
            raise ValueError("the training dataset has no pairs")
        if pairs_per_scene is not None and pairs_per_scene < 1:
            raise ValueError(f"pairs_per_scene: at least 1, got {pairs_per_scene}")
        self.dataset = dataset
        self.seed = seed
        self.cursor = cursor
        self.pairs_per_scene = pairs_per_scene
        self.augment = augment
        starts = list(getattr(dataset, "starts", [0, len(dataset)]))
        # [(start, stop)] per scene
        self.scenes = list(zip(starts[:-1], starts[1:], strict=True))
        cap = pairs_per_scene or len(dataset)
        self.epoch_length = sum(min(cap, b - a) for a, b in self.scenes)
        self._order: tuple[int, np.ndarray] | None = None  # (epoch, its order)
        self.skipped = 0
        self.skip_reasons: list[str] = []
        #: Each bad pair met, as its error message (file, line, field, reason),
        #: with the times it was skipped (once per epoch): the run's summary.
        self.bad: dict[str, int] = {}

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The dataset indices of ``epoch``, in the order they are drawn."""
        rng = np.random.default_rng([self.seed, epoch])
        if self.pairs_per_scene is None:
            return rng.permutation(len(self.dataset))
        subsets = [
            a + rng.choice(b - a, size=min(self.pairs_per_scene, b - a), replace=False)
            for a, b in self.scenes
        ]
        return rng.permutation(np.concatenate(subsets))

    def _index(self, position: int) -> int:
        epoch, offset = divmod(position, self.epoch_length)
        if self._order is None or self._order[0] != epoch:
            self._order = (epoch, self.epoch_order(epoch))
        return int(self._order[1][offset])

    def next_batch(self, batch_size: int) -> tuple[list[Pair], list[int]]:
        pairs, ids = [], []
        # The distinct pairs missed since the last good one: only when that is all
        # of them is nothing readable (a run of misses can repeat a pair across an
        # epoch boundary, or across epochs' subsets with pairs_per_scene).
        missed: set[int] = set()
        while len(pairs) < batch_size:
            position, idx = self.cursor, self._index(self.cursor)
            self.cursor += 1
            try:
                pair = self.dataset[idx]
                if self.augment is not None:
                    # The 1 keeps these seeds apart from epoch_order's (seed, epoch).
                    rng = np.random.default_rng([self.seed, 1, position])
                    pair = self.augment(pair, rng)
                pairs.append(pair)
                ids.append(idx)
                missed.clear()
            except BadInputError as e:
                # A bad pair costs that pair only: count it, say why, keep training.
                self.skipped += 1
                self.skip_reasons.append(str(e))
                self.bad[str(e)] = self.bad.get(str(e), 0) + 1
                missed.add(idx)
                if len(missed) == len(self.dataset):
                    raise ValueError(
                        f"every training pair is unreadable; last error: {e}"
                    ) from e
        return pairs, ids


@dataclass
class Prefetch:
    """The next step's micro-batches: sampled without a graph, one update early,
    and in flight on the black box (``train.max_staleness = 1``)."""

    pairs: list[Pair]
    inflight: list[tuple[list[PairSample], object]]


class Pipeline:
    """Holds the prefetched step between calls of :func:`train_step`.

    ``allow`` is set by the loop before each step: no prefetch in a step that ends
    with a checkpoint or the run, so a checkpoint never has runs in flight and
    ``--resume`` continues exactly as an uninterrupted run does.
    """

    def __init__(self) -> None:
        self.pending: Prefetch | None = None
        self.allow = True


def _dispatch(config, learner, blackbox, pairs, graph: bool, step=None):
    """Sample micro-batches and submit each one's runs as soon as it is drawn;
    returns ``(inflight, forward_s, sampling_s)``.

    A sample's id is its position in the step, not its dataset index: a step
    whose batch crosses an epoch boundary can hold one index twice, and results
    (and RANSAC seeds) are keyed by id.
    """
    mb = config.train.micro_batch_size
    inflight, forward, sampling_time = [], 0.0, 0.0
    for i in range(0, len(pairs), mb):
        chunk = pairs[i : i + mb]
        ids = list(range(i, i + len(chunk)))
        samples, tasks = learner.sample(chunk, ids, graph=graph, step=step)
        forward += learner.timings["forward"]
        sampling_time += learner.timings["sampling"]
        inflight.append((samples, blackbox.submit(tasks)))
    return inflight, forward, sampling_time


def train_step(
    config: Config,
    learner: Learner,
    stream: PairStream,
    blackbox,
    errors: list[float] | None = None,
    pipeline: Pipeline | None = None,
):
    """One optimiser step over ``batch_size`` pairs in micro-batches; ``errors``
    (if given) receives each run's pose error (for the dashboard's histograms).

    Each micro-batch's runs go to the black box as soon as it is sampled, so the
    actors work while the next one is forwarded; each is backpropagated when its
    runs are back and its graph freed, and the optimiser steps once, after all of
    them (no graph is ever held across ``optimizer.step()``). With a ``pipeline``
    (``max_staleness = 1``) the step uses the pairs prefetched by the step before,
    and, while its own runs are in flight, prefetches the next step's.
    """
    tc = config.train
    stats = getattr(blackbox, "stats", None)
    busy_before = list(getattr(stats, "busy_total_s", None) or [])
    t0 = time.perf_counter()
    learner.zero_grad()
    data, forward, sampling_time = 0.0, 0.0, 0.0
    if pipeline is not None and pipeline.pending is not None:
        pairs, inflight = pipeline.pending.pairs, pipeline.pending.inflight
        pipeline.pending = None
    else:
        pairs, _ = stream.next_batch(tc.batch_size)
        data = time.perf_counter() - t0
        inflight, forward, sampling_time = _dispatch(
            config, learner, blackbox, pairs, graph=True
        )
    t1 = t0 + data
    if pipeline is not None and pipeline.allow:
        tp = time.perf_counter()
        next_pairs, _ = stream.next_batch(tc.batch_size)
        data += time.perf_counter() - tp
        # Drawn with the weights before this step's update, for the next step.
        next_inflight, f, s = _dispatch(
            config, learner, blackbox, next_pairs, False, learner.step + 1
        )
        forward, sampling_time = forward + f, sampling_time + s
        pipeline.pending = Prefetch(next_pairs, next_inflight)
    t2 = time.perf_counter()
    results_all, wait, backward, parts = [], 0.0, 0.0, []
    for chunk, (samples, handle) in enumerate(inflight):
        tw = time.perf_counter()
        results = blackbox.gather(handle)
        tb = time.perf_counter()
        if tc.shuffle_losses:
            shuffled = shuffle_losses(results, tc.seed, learner.step, chunk)
            parts.append(learner.backward(samples, shuffled))
        else:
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
            "system/data_time": data,
            "system/forward_sampling_time": t2 - t0 - data,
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
    if stats is not None:
        metrics["rollout/actor_restarts"] = float(stats.restarts)
        metrics["rollout/resubmitted_runs"] = float(stats.resubmitted)
        busy = np.subtract(stats.busy_total_s, busy_before or 0.0)
        if busy.size and wait > 0:
            # Busy time of each actor in all of the step's gathers (one per
            # micro-batch), over the step's wall time since dispatch.
            span = t4 - t1
            metrics["rollout/actor_utilisation"] = float(np.mean(busy) / span)
    return metrics
