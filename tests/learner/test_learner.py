"""The learner's bookkeeping: every sample of a step gets its own runs back."""

from __future__ import annotations

import pytest

from common.config import Config, with_overrides
from common.data import build_dataset
from common.models.registry import build_backbone
from learner.blackbox import InProcessBlackBox
from learner.learner import Learner
from learner.step import PairStream, train_step

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config(**train) -> Config:
    return with_overrides(
        Config(),
        model=dict(backbone="superpoint"),
        data=dict(image_height=64, image_width=96, synthetic_pairs=1),
        sampling=dict(num_keypoints=100),
        estimator=dict(name="poselib"),
        train=dict(device="cpu", workers=0, val_every=0, **train),
    )


class RecordingBlackBox(InProcessBlackBox):
    """The real in-process black box, keeping every task it was given."""

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        self.tasks = []

    def submit(self, tasks):
        self.tasks.extend(tasks)
        return super().submit(tasks)


@pytest.mark.parametrize("micro_batch_size", [1, 2])
def test_a_step_holding_one_pair_twice_keeps_both_samples_apart(micro_batch_size):
    """batch_size > len(dataset): the step holds dataset index 0 twice. Each sample
    must get its own runs (keys unique within the step) and its own RANSAC seeds;
    keyed by dataset index, the two collide and one sample's losses go to both."""
    cfg = _config(batch_size=2, micro_batch_size=micro_batch_size)
    dataset = build_dataset(cfg.data, "train")
    assert len(dataset) == 1
    model, _ = build_backbone(cfg.model)
    learner = Learner(cfg, model, "cpu")
    blackbox = RecordingBlackBox(cfg.estimator)
    train_step(cfg, learner, PairStream(dataset, 0), blackbox)
    keys = [(t.pair_id, t.run_id) for t in blackbox.tasks]
    assert len(keys) == 18
    assert len(set(keys)) == 18, "two samples share (pair_id, run_id) keys"
    assert len({t.seed for t in blackbox.tasks}) == 18, "runs share RANSAC seeds"


def test_duplicate_ids_in_one_call_are_an_error():
    cfg = _config()
    model, _ = build_backbone(cfg.model)
    learner = Learner(cfg, model, "cpu")
    pair = build_dataset(cfg.data, "train")[0]
    with pytest.raises(ValueError, match="unique"):
        learner.sample([pair, pair], [3, 3])
