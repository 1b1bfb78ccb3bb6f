"""The learner's bookkeeping: every sample of a step gets its own runs back."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from common.config import Config, with_overrides
from common.data import build_dataset
from common.models.registry import build_backbone
from common.types import RolloutResult
from learner.learner import Learner
from learner.step import PairStream, train_step
from rollout.pool import InProcessPool
from tests.helpers.scenes import result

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


class RecordingBlackBox(InProcessPool):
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


def test_ngransac_side_information_ignores_repeated_keypoints():
    """The ratio the learner gives NG-RANSAC, recomputed from the model's own
    descriptors: the second neighbour is the nearest key point of image 1 more
    than 4 px (Chebyshev) from the first one, never a copy of the same pixel."""
    import torch

    from common import sampling
    from common.detection import image_to_tensor
    from common.models.ngransac import NGRansacNet

    cfg = with_overrides(_config(), estimator=dict(name="ngransac"))
    cfg = with_overrides(cfg, sampling=dict(num_keypoints=300))
    model, _ = build_backbone(cfg.model)
    learner = Learner(cfg, model, "cpu", ngransac=NGRansacNet())
    pair = build_dataset(cfg.data, "train")[0]
    (sample,), _ = learner.sample([pair], graph=False)
    r = sample.replay
    W = pair.image1.shape[1]
    with torch.no_grad():
        _, dmap0 = model(image_to_tensor(pair.image0))
        _, dmap1 = model(image_to_tensor(pair.image1))
    repeated = 0
    for x, ((i0, i1), (_, _, ratio)) in enumerate(
        zip(r.mnn, r.ngransac_inputs, strict=True)
    ):
        k0 = sampling.index_to_pixel(r.kpt_idx[0][x], W)
        k1 = sampling.index_to_pixel(r.kpt_idx[1][x], W)
        with torch.no_grad():
            d0 = model.describe(dmap0, k0[None])[0]
            d1 = model.describe(dmap1, k1[None])[0]
            dist = sampling.descriptor_distances(d0, d1)  # (N, M)
        for j, (a, b) in enumerate(zip(i0.tolist(), i1.tolist(), strict=True)):
            near = (k1 - k1[b]).abs().max(dim=1).values <= 4
            repeated += int(near.sum()) > 1
            expected = dist[a, b] / dist[a][~near].min()
            assert ratio[j] == pytest.approx(float(expected), rel=1e-5), (x, j)
    assert repeated > 5  # the draws did put several key points in one window


def _results(tasks, losses) -> list[RolloutResult]:
    """Black-box results of ``tasks`` with the given losses (a successful run)."""
    return [
        dataclasses.replace(result(float(v), 0.0), pair_id=t.pair_id, run_id=t.run_id)
        for t, v in zip(tasks, losses, strict=True)
    ]


def _gradient(learner, samples, results) -> torch.Tensor:
    """The learner's whole gradient for ``samples``, flattened."""
    learner.zero_grad()
    learner.backward(samples, results)
    params = learner.model.parameters()
    return torch.cat([p.grad.flatten() for p in params if p.grad is not None])


def _plain_and(**sampling_overrides):
    """A plain learner, one with ``sampling_overrides`` on the same model, and the
    plain one's draws for one pair: ``(plain, other, samples, tasks)``."""
    plain_cfg = _config()
    other_cfg = with_overrides(plain_cfg, sampling=sampling_overrides)
    model, _ = build_backbone(plain_cfg.model)
    plain, other = Learner(plain_cfg, model, "cpu"), Learner(other_cfg, model, "cpu")
    pair = build_dataset(plain_cfg.data, "train")[0]
    samples, tasks = plain.sample([pair], [0], graph=False)
    return plain, other, samples, tasks


def test_advantage_std_floor_reaches_the_gradient():
    """sampling.advantage_std_floor: the learner's gradient for one pair is the
    plain one divided by the spread of the pair's losses + the floor (the same
    draws, the same model, losses chosen here)."""
    floor = 2.0
    plain, floored, samples, tasks = _plain_and(advantage_std_floor=floor)
    losses = np.linspace(1.0, 17.0, len(tasks))
    results = _results(tasks, losses)
    grads = [_gradient(learner, samples, results) for learner in (plain, floored)]
    spread = losses.std() + floor
    assert grads[0].abs().max() > 0
    expected = grads[0] / spread
    # float32 sums over the network: compare against the largest component
    err = (grads[1] - expected).abs().max() / expected.abs().max()
    assert err < 1e-4


def test_loss_cap_clamps_the_losses_of_the_gradient():
    """sampling.loss_cap=C: the learner's gradient is the plain one for the
    losses min(l, C), taken here; a pair whose runs all lie beyond C gives none."""
    cap = 20.0
    plain, capped, samples, tasks = _plain_and(loss_cap=cap)
    losses = np.linspace(2.0, 40.0, len(tasks))
    got = _gradient(capped, samples, _results(tasks, losses))
    want = _gradient(plain, samples, _results(tasks, np.minimum(losses, cap)))
    assert not torch.allclose(
        want, _gradient(plain, samples, _results(tasks, losses)), rtol=1e-3
    )
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-9)
    beyond = _gradient(capped, samples, _results(tasks, losses + 25.0))
    assert beyond.abs().max() == 0


def test_freeze_spread_keeps_the_draws_and_changes_the_gradient():
    """sampling.freeze_spread reaches the learner: the same draws with the same
    log-probabilities (the values are unchanged), a different key-point gradient."""
    plain_cfg = _config()
    frozen_cfg = with_overrides(plain_cfg, sampling=dict(freeze_spread=True))
    model, _ = build_backbone(plain_cfg.model)
    pair = build_dataset(plain_cfg.data, "train")[0]
    grads, logps = [], []
    for cfg in (plain_cfg, frozen_cfg):
        learner = Learner(cfg, model, "cpu")
        samples, tasks = learner.sample([pair], [0], graph=False)
        rebuilt = learner.rebuild(samples[0])
        logps.append(rebuilt.logp_kpts.detach())
        results = _results(tasks, [i % 5 for i in range(len(tasks))])
        grads.append(_gradient(learner, samples, results))
    assert torch.allclose(logps[0], logps[1], rtol=1e-5)
    assert grads[0].abs().max() > 0
    assert not torch.allclose(grads[0], grads[1], rtol=1e-3, atol=1e-9)


def test_spread_sets_the_density_the_learner_draws_from():
    """sampling.spread=T reaches the learner: over the same support, its
    log-density is log_softmax(T z) of the plain learner's, standardised here."""
    T = 0.6
    plain_cfg = with_overrides(
        _config(), sampling=dict(candidates="rank", num_candidates=80)
    )
    spread_cfg = with_overrides(plain_cfg, sampling=dict(spread=T))
    model, _ = build_backbone(plain_cfg.model)
    pair = build_dataset(plain_cfg.data, "train")[0]
    plain, spread = Learner(plain_cfg, model, "cpu"), Learner(spread_cfg, model, "cpu")
    with torch.no_grad():
        ld_plain, _, support = plain.policy.forward(pair.image0)
        ld_spread, _, _ = spread.policy.forward(pair.image0, support)
    keep = support.flatten()
    v = ld_plain[0, keep].double()
    z = T * (v - v.mean()) / v.std(correction=0)
    torch.testing.assert_close(
        ld_spread[0, keep].double(), z.log_softmax(0), atol=1e-5, rtol=0
    )
    assert float(ld_spread[0, keep].std(correction=0)) == pytest.approx(T, rel=1e-4)
    assert float(v.std(correction=0)) != pytest.approx(T, rel=0.05)


def test_rank_candidates_are_the_strongest_nms_maxima():
    """sampling.candidates=rank: the support holds num_candidates pixels and every
    draw lies in it (its invariance to the scores' level: test_detection)."""
    cfg = with_overrides(_config(), sampling=dict(candidates="rank", num_candidates=50))
    model, _ = build_backbone(cfg.model)
    learner = Learner(cfg, model, "cpu")
    pair = build_dataset(cfg.data, "train")[0]
    samples, _ = learner.sample([pair], [0], graph=False)
    support = samples[0].replay.support[0]
    assert int(support.sum()) == 50
    idx = samples[0].replay.kpt_idx[0]
    assert bool(support.flatten()[idx.flatten()].all())
