"""The ground-truth match reward (``sampling.reward=matches``) repairs the damaged
DISK of ``test_learning.py``, and its shuffled control does not.

The same damage, data, black box and measurement as there (``damage.py``): key
points tilted onto the repetitive tiles, whose mutual nearest neighbours are
often wrong matches. Here each key point is credited with its own match's
ground-truth status instead of a RANSAC run's pose loss, so far fewer draws and
steps repair it: 8 key-point samples of one match sample a pair, 15 steps. The
control permutes each image's key-point advantages and each sample's match
advantages before the update (``train.shuffle_losses``). The pose loss, which
this arm never trains on, is what is measured.

The threshold is the test's estimator's, 0.004 (about 0.5 px here). At the
default 0.001 (0.14 px, below the rounding of integer key points) only 16 of the
51 MNN matches that are right by the renderer's depth (2 px) counted, at the
undamaged weights, and 20 steps tilted the key points further onto the tiles
(beta 3.0 to 4.7, pose loss 28.6 to 33.1, control 30.1): a tile point in a
match scored better than an off-tile one, and the key-point term's
approximation cannot see that more tile points make each other's matches
ambiguous.

Run with ``pytest -s`` to see the numbers.
"""

from __future__ import annotations

import pytest

from tests.helpers.damage import run_arm, run_both_arms
from tests.learner.test_learning import BETA_DAMAGED, EVAL_SEED
from tests.learner.test_learning import OVERRIDES as POSE_OVERRIDES

pytestmark = pytest.mark.slow

STEPS = 15
#: Half the pose test's fixed samples: the margins here are several degrees.
EVAL_SAMPLING = dict(keypoint_samples=8, match_samples=4)
OVERRIDES = [
    *POSE_OVERRIDES,
    "sampling.reward=matches",
    "sampling.keypoint_samples=8",
    "sampling.match_threshold=0.004",
]


@pytest.fixture(scope="module")
def experiment() -> dict:
    args = (OVERRIDES, EVAL_SAMPLING, BETA_DAMAGED, STEPS, EVAL_SEED)
    out = run_both_arms(run_arm, *args, parameter="beta")
    lines = ["", "match-reward experiment (mean task loss over fixed samples):"]
    for (name, split), ev in out["eval"].items():
        lines.append(
            f"  {name:9s} {split:5s} loss {ev['loss']:6.2f}  texture mass "
            f"{ev['texture_mass']:.3f}  beta {out['beta'][name]:+.3f}"
        )
    print("\n".join(lines))
    return out


@pytest.mark.parametrize("split", ["train", "val"])
def test_the_match_reward_repairs_the_damage(experiment, split):
    damaged = experiment["eval"]["damaged", split]
    trained = experiment["eval"]["trained", split]
    assert trained["loss"] < 0.75 * damaged["loss"]
    assert trained["texture_mass"] < damaged["texture_mass"] - 0.2


@pytest.mark.parametrize("split", ["train", "val"])
def test_the_match_reward_beats_its_shuffled_control(experiment, split):
    trained = experiment["eval"]["trained", split]
    control = experiment["eval"]["control", split]
    assert trained["loss"] < control["loss"] - 2
    assert experiment["beta"]["trained"] < experiment["beta"]["control"] - 0.5
    assert len(experiment["history"]) == STEPS
