"""One training step and what it draws on: the resumable pair stream (every pair
once per epoch, or a per-scene subset; bad pairs skipped and counted) and a real
step's bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import load_config
from common.data import build_dataset
from common.data.errors import BadInputError
from common.data.multi import ConcatDataset
from common.models.registry import build_backbone
from learner.learner import Learner
from learner.step import PairStream, train_step
from rollout.pool import InProcessPool
from tests.helpers.configs import FAST


class Pairs:
    """Indexable stand-in for a dataset whose items are their own indices; the
    indices in ``bad`` raise the error a dataset raises for an unreadable pair."""

    def __init__(self, n: int, bad: frozenset[int] = frozenset()) -> None:
        self.n, self.bad = n, bad

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> int:
        if i in self.bad:
            raise BadInputError(f"pair{i}.jpg", "image", "unreadable")
        return i


def test_each_epoch_visits_every_pair_once_and_resumes_at_the_cursor():
    stream = PairStream(Pairs(5), seed=3)
    epochs = [stream.next_batch(5)[0] for _ in range(3)]
    assert all(sorted(e) == list(range(5)) for e in epochs)
    assert len({tuple(e) for e in epochs}) > 1  # a fresh order per epoch
    again = PairStream(Pairs(5), seed=3)
    first, _ = again.next_batch(7)  # crosses the epoch boundary
    resumed = PairStream(Pairs(5), seed=3, cursor=again.cursor)
    assert first == epochs[0] + epochs[1][:2]
    assert resumed.next_batch(8)[0] == epochs[1][2:] + epochs[2]


def test_bad_pairs_are_skipped_counted_and_all_bad_is_an_error():
    stream = PairStream(Pairs(4, frozenset({1, 2})), seed=0)
    pairs, ids = stream.next_batch(4)
    assert pairs == ids and set(pairs) == {0, 3}
    assert stream.skipped >= 2 and "unreadable" in stream.skip_reasons[0]
    with pytest.raises(ValueError, match="every training pair is unreadable"):
        PairStream(Pairs(3, frozenset({0, 1, 2})), seed=0).next_batch(1)
    with pytest.raises(ValueError, match="no pairs"):
        PairStream(Pairs(0), seed=0)


def test_the_default_order_is_a_permutation_per_seed_and_epoch():
    # The order of every run made before pairs_per_scene existed: resuming one
    # must draw what it drew.
    stream = PairStream(Pairs(6), seed=11)
    drawn = stream.next_batch(18)[0]
    expected = [np.random.default_rng([11, e]).permutation(6) for e in range(3)]
    assert drawn == np.concatenate(expected).tolist()


def test_pairs_per_scene_caps_each_scene_with_a_fresh_subset_per_epoch():
    scenes = ConcatDataset([Pairs(5), Pairs(2), Pairs(1)])  # global ids 0-4, 5-6, 7
    stream = PairStream(scenes, seed=4, pairs_per_scene=2)
    assert stream.epoch_length == 2 + 2 + 1
    epochs = 2000
    counts = np.zeros(8)
    for _ in range(epochs):
        ids = stream.next_batch(5)[1]
        assert len(set(ids)) == 5  # no pair twice within an epoch
        assert sum(i < 5 for i in ids) == 2 and {5, 6, 7} <= set(ids)
        np.add.at(counts, ids, 1)
    # A uniform 2-of-5 subset: each pair of the big scene in 2/5 of the epochs
    # (binomial sd 21.9 over 2000 epochs); the small scenes in every epoch.
    assert np.all(np.abs(counts[:5] - epochs * 2 / 5) < 5 * 21.9)
    assert np.all(counts[5:] == epochs)
    again = PairStream(scenes, seed=4, pairs_per_scene=2)
    first = again.next_batch(7)[1]  # crosses the epoch boundary
    resumed = PairStream(scenes, seed=4, cursor=again.cursor, pairs_per_scene=2)
    fresh = PairStream(scenes, seed=4, pairs_per_scene=2)
    assert first + resumed.next_batch(6)[1] == fresh.next_batch(13)[1]


def test_pairs_per_scene_with_every_pair_bad_is_an_error_and_needs_one():
    scenes = ConcatDataset(
        [Pairs(3, frozenset({0, 1, 2})), Pairs(2, frozenset({0, 1}))]
    )
    with pytest.raises(ValueError, match="every training pair is unreadable"):
        PairStream(scenes, seed=0, pairs_per_scene=1).next_batch(1)
    with pytest.raises(ValueError, match="pairs_per_scene"):
        PairStream(scenes, seed=0, pairs_per_scene=0)


def test_a_step_runs_every_sample_once_and_steps_the_optimiser_once():
    config = load_config(None, [*FAST, "train.batch_size=2"])
    model, _ = build_backbone(config.model)
    learner = Learner(config, model, torch.device("cpu"))
    stream = PairStream(build_dataset(config.data, "train"), config.train.seed)
    pool = InProcessPool(config.estimator)
    errors: list[float] = []
    m = train_step(config, learner, stream, pool, errors)
    sc = config.sampling
    runs = 2 * sc.keypoint_samples * sc.match_samples
    assert m["rollout/runs"] == runs and len(errors) == runs
    assert learner.step == 1 and m["learner/policy_version"] == 1.0
    assert m["rollout/staleness_max"] == 0.0  # no pipeline: the current weights
    assert stream.cursor == 2
    assert "rollout/actor_utilisation" not in m  # in-process: no actors
