"""Chaos kept as a test: rollout actors and the evaluator SIGKILLed during a real
distributed run change no number. The run is compared with an undisturbed run of
the same seed: every step's metrics and the final weights bit-identical, no run
lost or duplicated (counted by a recorder around the pool, not by the pool), and
validation reported for every broadcast version."""

from __future__ import annotations

import json

import pytest

from common.config import load_config
from learner import train
from rollout.actor import RolloutPool
from tests.helpers.chaos import (
    Chaos,
    Recorder,
    differing_steps,
    differing_weights,
    metric_lines,
    timed,
)
from tests.helpers.configs import FAST

pytestmark = pytest.mark.slow

ITERATIONS = 6


def _run(tmp_path, name: str, on_submit=None):
    config = load_config(
        None,
        [
            *FAST,
            f"run_dir={tmp_path / name}",
            "train.workers=2",
            f"train.iterations={ITERATIONS}",
            "train.batch_size=2",
            "train.val_every=2",
            "train.checkpoint_every=3",
        ],
    )
    recorder = Recorder(RolloutPool.from_config(config), on_submit)
    try:
        run_dir, seconds = timed(train.main, config, blackbox=recorder)
    finally:
        recorder.close()
    return run_dir, recorder, seconds


def test_killed_actors_and_evaluator_change_no_number(tmp_path, ray_local):
    calm, calm_rec, calm_s = _run(tmp_path, "calm")
    # Two dispatches per step (micro-batches of one pair): a rollout actor every
    # fourth dispatch, the evaluator at step 3's first, while it validates the
    # weights broadcast after step 2.
    chaos = Chaos(ray_local, every=4, evaluator_at=5, seed=1)
    wild, wild_rec, wild_s = _run(tmp_path, "chaos", chaos)

    assert chaos.rollout_kills == 3 and chaos.evaluator_kills == 1
    assert len(wild_rec.dispatched) == len(calm_rec.dispatched) == 2 * ITERATIONS
    assert wild_rec.lost_and_duplicated() == (0, 0)
    assert calm_rec.lost_and_duplicated() == (0, 0)
    # The same runs (ids and seeds), in the same dispatches.
    assert wild_rec.dispatched == calm_rec.dispatched
    # Ray restarted each killed actor and re-ran its calls; the pool saw them.
    assert wild_rec.stats.restarts >= 1
    assert calm_rec.stats.restarts == 0

    calm_steps, calm_evals = metric_lines(calm)
    wild_steps, wild_evals = metric_lines(wild)
    assert sorted(calm_steps) == list(range(1, ITERATIONS + 1))
    assert differing_steps(calm, wild) == {}
    assert all(s["rollout/runs"] == 18 for s in wild_steps.values())
    # Validation of every broadcast version (2, 4, 6), the killed one included,
    # with the numbers of the undisturbed run.
    assert sorted(wild_evals) == sorted(calm_evals) == [2, 4, 6]
    assert wild_evals == calm_evals
    assert differing_weights(calm, wild) == []
    summary = json.loads((wild / "summary.json").read_text())
    assert summary["validation_gaps"] == []
    assert summary["actor_restarts"] == wild_rec.stats.restarts
    print(
        f"chaos: {chaos.rollout_kills} rollout + {chaos.evaluator_kills} evaluator "
        f"kills, {wild_rec.stats.restarts} restarts seen, "
        f"{wild_rec.stats.resubmitted} runs re-run; {calm_s:.1f} s undisturbed, "
        f"{wild_s:.1f} s with chaos"
    )
