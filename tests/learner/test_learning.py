"""Learning works (issue 2): a short in-process run repairs a damaged DISK.

The experiment, run once for the module (two arms in two processes, about a minute
and a half on two cores):

- the real DISK weights on synthetic 128x160 scenes: 8 training pairs, 8 held-out
  pairs from the disjoint validation seeds; PoseLib's RANSAC as the black box;
- the damage (damage.py): DISK's key-point distribution tilted towards the
  repetitive texture by ``exp(beta * mask)`` with ``beta = BETA_DAMAGED``, so that
  most key points sit on tiles whose matches are ambiguous;
- training: ``STEPS`` REINFORCE steps of the learner (its pair stream, sampler,
  surrogate and Adam) on the one parameter ``beta``;
- the control: the same run with each step's losses shuffled among its runs (same
  optimiser, same loss values, no information about which sample earned which).
  It is needed: Adam turns skewed zero-mean gradient noise into a drift, so the
  control's ``beta`` wanders by about a unit in 60 steps (down for seed 0, up
  for seed 1);
- every loss is measured apart from training: fixed samples of every pair (their own
  generator and task seeds, the same for every model) through the same black box,
  64 runs a pair.

Run with ``pytest -s`` to see the numbers.
"""

from __future__ import annotations

import pytest

from tests.conftest import DISK_WEIGHTS
from tests.helpers.damage import run_arm, run_both_arms

pytestmark = pytest.mark.slow

#: Most key points on the tiles: their share of the key-point mass goes from
#: about 0.3 (DISK) to 0.8.
BETA_DAMAGED = 3.0
STEPS = 60
EVAL_SEED = 1234
OVERRIDES = [
    "model.backbone=disk",
    f"model.weights={DISK_WEIGHTS}",
    "data.image_height=128",
    "data.image_width=160",
    "data.synthetic_pairs=8",
    "data.synthetic_val_pairs=8",
    "sampling.num_keypoints=300",
    # Many key-point samples per pair, one match sample each: the key-point term
    # carries the gradient, and its noise falls with the number of samples.
    "sampling.keypoint_samples=32",
    "sampling.match_samples=1",
    # 0.004 in normalised units is about 0.5 px at these focal lengths (110-140 px):
    # the paper's 0.001 is meant for full-size images and would be 0.14 px here,
    # below the rounding of integer key points. 250 iterations suffice for the
    # inlier ratios here and make a run 3x cheaper.
    "estimator.name=poselib",
    "estimator.threshold=0.004",
    "estimator.max_iterations=250",
    # Adam moves beta by at most about lr a step: 60 steps can undo 3 units twice.
    "train.lr_features=0.1",
    "train.batch_size=4",
    "train.seed=0",
    "train.device=cpu",
    "train.workers=0",
]
EVAL_SAMPLING = dict(keypoint_samples=16, match_samples=4)


@pytest.fixture(scope="module")
def experiment() -> dict:
    args = (OVERRIDES, EVAL_SAMPLING, BETA_DAMAGED, STEPS, EVAL_SEED)
    out = run_both_arms(run_arm, *args, parameter="beta")
    ctrl = out["control"]
    lines = ["", "learning experiment (mean task loss over fixed samples):"]
    for (name, split), ev in out["eval"].items():
        lines.append(
            f"  {name:9s} {split:5s} loss {ev['loss']:6.2f}  texture mass "
            f"{ev['texture_mass']:.3f}  entropy {ev['entropy']:5.2f} nats  "
            f"failures {ev['failure_rate']:.3f}  beta {out['beta'][name]:+.3f}  "
            f"({ev['runs']} runs)"
        )
    for name, arm in (("trained", out), ("control", ctrl)):
        history = arm["history"]
        lines.append(
            f"  {name} runs' own mean loss: first 10 steps "
            f"{sum(history[:10]) / 10:.2f}, last 10 steps {sum(history[-10:]) / 10:.2f}"
        )
    print("\n".join(lines))
    return out


def _loss(experiment: dict, name: str, split: str) -> float:
    return experiment["eval"][name, split]["loss"]


def test_the_model_is_disk_and_only_beta_trains(experiment):
    assert experiment["is_disk"]
    assert experiment["mask_pixels"] > 0
    for arm in (experiment, experiment["control"]):
        assert arm["parameters"] == ["beta"]
        assert arm["disk_unchanged"]
        assert len(arm["history"]) == STEPS


@pytest.mark.parametrize("split", ["train", "val"])
def test_damage_raises_the_loss(experiment, split):
    undamaged = experiment["eval"]["undamaged", split]
    damaged = experiment["eval"]["damaged", split]
    assert experiment["beta"]["damaged"] == BETA_DAMAGED
    assert damaged["texture_mass"] > undamaged["texture_mass"] + 0.3
    assert damaged["loss"] > 1.3 * undamaged["loss"]


@pytest.mark.parametrize("split", ["train", "val"])
def test_training_lowers_the_loss(experiment, split):
    damaged = experiment["eval"]["damaged", split]
    trained = experiment["eval"]["trained", split]
    assert trained["loss"] < 0.75 * damaged["loss"]
    assert trained["texture_mass"] < damaged["texture_mass"] - 0.2


@pytest.mark.parametrize("split", ["train", "val"])
def test_training_beats_the_shuffled_loss_control(experiment, split):
    assert _loss(experiment, "trained", split) < _loss(experiment, "control", split) - 2
    assert experiment["beta"]["trained"] < experiment["beta"]["control"] - 0.5
