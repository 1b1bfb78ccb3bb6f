"""Learning works through the descriptors, with all of XFeat training (issue 15).

test_learning.py repairs a key-point damage on one parameter, so a wrong-direction
descriptor or match gradient would pass it. Here the damage sits on the descriptor
path (tests/helpers/descriptor_damage.py): pretrained XFeat's dense descriptors are
blended with a fixed random field per image, ``gamma = GAMMA_DAMAGED``, which only
the match term can undo; every one of XFeat's 1.55 M parameters trains beside
``gamma`` (Adam, XFeat at ``train.lr_features``). The experiment, once for the
module (two arms in two processes, under a minute on two cores):

- synthetic 128x160 scenes: 8 training pairs, 8 held-out pairs from the disjoint
  validation seeds; PoseLib's RANSAC as the black box;
- ``STEPS`` REINFORCE steps of the learner on 4 pairs, 4 key-point x 8 match
  samples each;
- the control: the same run with each step's losses shuffled among its runs;
- every loss is measured apart from training: fixed samples of every pair through
  the same black box, 64 runs a pair.

Measured while writing it, on the held-out pairs: undamaged 27.3, damaged 35.5,
trained 26.8 (gamma -0.005), control 33.2 (gamma +0.42); on today's code (session
25): 26.8, 35.1, 29.0 (gamma -0.12) and 39.9 (gamma +0.75). With the match term's
sign flipped in ``reinforce_surrogate``, gamma rose to 1.16 and the loss to 42.4:
four of these tests fail on a wrong-direction descriptor or match gradient.
Run with ``pytest -s`` to see the numbers.
"""

from __future__ import annotations

import pytest

from tests.helpers.damage import run_both_arms
from tests.helpers.descriptor_damage import run_arm

pytestmark = pytest.mark.slow

#: The field as long as the descriptor: about a third of the true matches' GT
#: inlier share is lost and the loss rises by a third.
GAMMA_DAMAGED = 0.5
STEPS = 60
EVAL_SEED = 1234
#: Adam moves gamma by at most about this a step: 60 steps can undo 0.5 twice.
LR_GAMMA = 0.02
OVERRIDES = [
    "model.backbone=xfeat",
    "data.image_height=128",
    "data.image_width=160",
    "data.synthetic_pairs=8",
    "data.synthetic_val_pairs=8",
    "sampling.num_keypoints=300",
    # Several key-point samples: the match term's signal along gamma was 0.2 per
    # pair with 4 x 8 runs and not distinguishable from 0 with 1 x 32.
    "sampling.keypoint_samples=4",
    "sampling.match_samples=8",
    # As in test_learning.py: 0.004 is about 0.5 px at these focal lengths.
    "estimator.name=poselib",
    "estimator.threshold=0.004",
    "estimator.max_iterations=250",
    # XFeat's own rate: small enough that 60 steps of its gradient noise do not
    # damage the network, large enough that every layer moves.
    "train.lr_features=1e-5",
    "train.batch_size=4",
    "train.seed=0",
    "train.device=cpu",
    "train.workers=0",
]
EVAL_SAMPLING = dict(keypoint_samples=8, match_samples=8)
#: Groups of XFeat that the dense interface does not use: no gradient reaches them.
UNUSED_GROUPS = {"fine_matcher"}


@pytest.fixture(scope="module")
def experiment() -> dict:
    args = (OVERRIDES, EVAL_SAMPLING, GAMMA_DAMAGED, STEPS, EVAL_SEED, LR_GAMMA)
    out = run_both_arms(run_arm, *args, parameter="gamma")
    lines = ["", "descriptor learning experiment (mean task loss, fixed samples):"]
    for (name, split), ev in out["eval"].items():
        lines.append(
            f"  {name:9s} {split:5s} loss {ev['loss']:6.2f}  GT inliers "
            f"{ev['gt_inlier_ratio']:.3f}  failures {ev['failure_rate']:.3f}  "
            f"gamma {out['gamma'][name]:+.3f}  ({ev['runs']} runs)"
        )
    print("\n".join(lines))
    return out


def _loss(experiment: dict, name: str, split: str) -> float:
    return experiment["eval"][name, split]["loss"]


def test_every_xfeat_parameter_trains(experiment):
    for arm in (experiment, experiment["control"]):
        assert arm["xfeat_parameters"] > 1_500_000
        assert arm["trainable"] == arm["xfeat_parameters"] + 1  # and gamma
        assert len(arm["history"]) == STEPS
        moved = {g for g, change in arm["moved"].items() if change > 0}
        assert moved == set(arm["moved"]) - UNUSED_GROUPS


@pytest.mark.parametrize("split", ["train", "val"])
def test_damage_raises_the_loss(experiment, split):
    undamaged = experiment["eval"]["undamaged", split]
    damaged = experiment["eval"]["damaged", split]
    assert experiment["gamma"]["damaged"] == GAMMA_DAMAGED
    assert damaged["loss"] > undamaged["loss"] + 5
    assert damaged["gt_inlier_ratio"] < 0.8 * undamaged["gt_inlier_ratio"]


@pytest.mark.parametrize("split", ["train", "val"])
def test_training_repairs_the_descriptors(experiment, split):
    damaged = experiment["eval"]["damaged", split]
    trained = experiment["eval"]["trained", split]
    assert experiment["gamma"]["trained"] < 0.2
    assert trained["loss"] < damaged["loss"] - 4
    assert trained["gt_inlier_ratio"] > damaged["gt_inlier_ratio"] + 0.02


@pytest.mark.parametrize("split", ["train", "val"])
def test_training_beats_the_shuffled_loss_control(experiment, split):
    assert _loss(experiment, "trained", split) < _loss(experiment, "control", split) - 3
    assert experiment["gamma"]["trained"] < experiment["gamma"]["control"] - 0.3
