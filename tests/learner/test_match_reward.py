"""DISK's ground-truth match reward (``sampling.reward=matches``), checked against
hand-worked numbers and an independent recomputation of the learner's draws."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from common import sampling
from common.config import Config, ConfigError, with_overrides
from common.config_check import check_config
from common.data import build_dataset
from common.metrics import GT_INLIER_THRESHOLD_SQ
from common.models.registry import build_backbone
from common.types import Pair
from learner import match_reward
from learner.learner import Learner
from tests.helpers.epipolar import sampson_sq
from tests.helpers.scenes import result

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PENALTY = 0.25


def _pair() -> Pair:
    K = np.array([[100.0, 0, 48], [0, 100.0, 32], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1.0  # sideways: epipolar lines are the image rows
    image = np.zeros((64, 96, 3), np.uint8)
    return Pair(image, image, K, K, T)


def test_match_losses_follow_the_epipolar_geometry():
    """Points at depth 5 seen from two cameras 1 apart sideways: a true match moves
    by 20 px along its row; the same with 3 px across the row is false."""
    pair = _pair()
    X = np.array([[0.0, 0.0, 5.0], [1.0, -0.5, 5.0], [-1.0, 0.4, 5.0]])
    m0 = (pair.K0 @ X.T).T
    m1 = (pair.K1 @ (X + pair.T_0to1[:3, 3]).T).T
    m0, m1 = m0[:, :2] / m0[:, 2:], m1[:, :2] / m1[:, 2:]
    assert np.allclose(m1 - m0, [20.0, 0.0])
    m1[2, 1] += 3.0
    losses = match_reward.match_losses(pair, m0, m1, PENALTY)
    assert losses.tolist() == [-1.0, -1.0, PENALTY]


def test_point_losses_and_leave_one_out_by_hand():
    losses = torch.tensor([-1.0, PENALTY])
    points = match_reward.point_losses(5, torch.tensor([3, 0]), losses)
    assert points.tolist() == [PENALTY, 0.0, 0.0, -1.0, 0.0]
    adv = match_reward.loo_advantages(torch.tensor([[1.0, 2.0], [3.0, 6.0]]))
    # each entry minus the mean of the other three
    expected = [[1 - 11 / 3, 2 - 10 / 3], [3 - 9 / 3, 6 - 6 / 3]]
    assert torch.allclose(adv, torch.tensor(expected))
    assert match_reward.loo_advantages(torch.tensor([4.0])).tolist() == [0.0]


def _config(**train) -> Config:
    return with_overrides(
        Config(),
        model=dict(backbone="xfeat"),
        data=dict(image_height=96, image_width=128, synthetic_pairs=1),
        sampling=dict(
            num_keypoints=200,
            keypoint_samples=3,
            match_samples=2,
            reward="matches",
            false_match_penalty=PENALTY,
        ),
        estimator=dict(name="poselib"),
        train=dict(device="cpu", workers=0, val_every=0, **train),
    )


def _sample(cfg: Config, graph: bool, leaves: bool = False):
    """One pair's sample from a fresh learner (the same draws for the same seed)."""
    model, _ = build_backbone(cfg.model)
    learner = Learner(cfg, model, "cpu")
    if leaves:
        learner.policy.logit_leaves = []
    pair = build_dataset(cfg.data, "train")[0]
    samples, tasks = learner.sample([pair], graph=graph)
    return learner, pair, samples[0], tasks


def _independent_advantages(pair: Pair, replay, width: int, credit: str = "own"):
    """The advantages recomputed from the draws with loops: Sampson errors from
    E, point losses by hand (``sample``: each sample's summed loss), each entry
    minus the mean of all the others."""
    Kinv = [np.linalg.inv(pair.K0), np.linalg.inv(pair.K1)]
    point_losses = [[], []]
    match_adv, totals = [], []
    for x, ((i0, i1), draws) in enumerate(zip(replay.mnn, replay.draws, strict=True)):
        pix = [
            np.stack([idx[x].numpy() % width, idx[x].numpy() // width], 1)
            for idx in replay.kpt_idx
        ]
        norm = [
            (np.c_[p, np.ones(len(p))] @ k.T)[:, :2]
            for p, k in zip(pix, Kinv, strict=True)
        ]
        sq = sampson_sq(norm[0][i0.numpy()], norm[1][i1.numpy()], pair.T_0to1)
        losses = np.where(sq < 1e-6, -1.0, PENALTY)
        for side, matched in enumerate((i0.numpy(), i1.numpy())):
            row = np.zeros(len(pix[side]))
            for m, i in enumerate(matched):
                row[i] = losses[m]
            point_losses[side].append(row)
        drawn = losses[draws.numpy()]
        match_adv.append(_loo(drawn))
        totals.append(losses.sum())
    if credit == "sample":
        per_sample = _loo(np.array(totals))
        return [
            np.repeat(per_sample[:, None], len(p[0]), 1) for p in point_losses
        ], match_adv
    return [_loo(np.stack(p)) for p in point_losses], match_adv


def _loo(values: np.ndarray) -> np.ndarray:
    flat = values.ravel()
    out = [v - (flat.sum() - v) / (flat.size - 1) for v in flat]
    return np.array(out).reshape(values.shape)


def test_advantages_match_an_independent_recomputation():
    cfg = _config()
    _, pair, s, _ = _sample(cfg, graph=False)
    kpt_adv, match_adv = s.replay.advantages
    ref_kpts, ref_matches = _independent_advantages(pair, s.replay, 128)
    assert any((a > 0).any() for a in ref_kpts), "no true match to test with"
    for got, ref in zip(kpt_adv + match_adv, ref_kpts + ref_matches, strict=True):
        assert got.shape == ref.shape
        assert np.allclose(got.numpy(), ref, atol=1e-6)


def test_sample_credit_gives_every_point_its_samples_whole_loss():
    """``keypoint_credit=sample``: the same draws and match advantages as
    ``own``; each point's advantage is its sample's summed match loss minus the
    mean of the other samples' sums, recomputed by hand."""
    cfg = _config()
    own = _sample(cfg, graph=False)[2]
    sample_cfg = with_overrides(cfg, sampling=dict(keypoint_credit="sample"))
    _, pair, s, _ = _sample(sample_cfg, graph=False)
    for a, b in zip(own.replay.kpt_idx, s.replay.kpt_idx, strict=True):
        assert torch.equal(a, b)
    kpt_adv, match_adv = s.replay.advantages
    ref_kpts, ref_matches = _independent_advantages(pair, s.replay, 128, "sample")
    for got, ref in zip(match_adv, own.replay.advantages[1], strict=True):
        assert torch.equal(got, ref)
    for got, ref in zip(kpt_adv + match_adv, ref_kpts + ref_matches, strict=True):
        assert got.shape == ref.shape
        assert np.allclose(got.numpy(), ref, atol=1e-5)
    # Not the own-match credit in disguise, and a zero-sum baseline over samples.
    assert not np.allclose(kpt_adv[0].numpy(), own.replay.advantages[0][0].numpy())
    assert abs(float(kpt_adv[0][:, 0].sum())) < 1e-3 * kpt_adv[0].abs().max()


def test_keypoint_gradient_is_each_points_advantage_on_its_own_term():
    """With i.i.d. draws over the whole image, the surrogate's gradient with
    respect to pixel p's log-score is ``(1/n_X) sum_x [sum_i a_xi 1(x_i = p) -
    (sum_i a_xi) P(p)]``, from ``log P(x) = L(x) - logsumexp(L)``."""
    cfg = _config()
    _, pair, replayed, _ = _sample(cfg, graph=False)
    learner, _, s, _ = _sample(cfg, graph=True, leaves=True)
    kpt_adv, _ = _independent_advantages(pair, replayed.replay, 128)
    s.reward_surrogate.backward()
    nX = cfg.sampling.keypoint_samples
    for side in range(2):
        leaf = learner.policy.logit_leaves[side]  # (1, H, W)
        P = torch.softmax(leaf.detach().flatten(), 0).numpy()
        idx = replayed.replay.kpt_idx[side].numpy()  # (n_X, N)
        expected = np.zeros_like(P, dtype=np.float64)
        for x in range(nX):
            np.add.at(expected, idx[x], kpt_adv[side][x])
            expected -= kpt_adv[side][x].sum() * P
        got = leaf.grad.flatten().numpy()
        assert np.allclose(got, expected / nX, atol=1e-5)


def test_replay_rebuilds_the_same_surrogate():
    """A sample drawn without a graph (``max_staleness=1``) rebuilds the surrogate
    of the same draws under unchanged weights."""
    cfg = _config()
    learner, _, replayed, _ = _sample(cfg, graph=False)
    _, _, s, _ = _sample(cfg, graph=True)
    rebuilt = learner.rebuild(replayed)
    assert torch.allclose(rebuilt.reward_surrogate, s.reward_surrogate, atol=1e-5)


def test_the_pose_losses_leave_the_feature_terms_alone():
    """Under reward=matches the black box's losses train NG-RANSAC only: the
    feature network's gradient is that of the ground-truth term, whatever the
    pose losses are."""
    cfg = _config()
    grads = []
    for loss in (0.0, 30.0):
        learner, _, s, tasks = _sample(cfg, graph=True)
        results = [
            dataclasses.replace(
                result(loss + i, loss + i), pair_id=t.pair_id, run_id=t.run_id
            )
            for i, t in enumerate(tasks)
        ]
        learner.backward([s], results)
        grads.append(_grads(learner.model))
    reference = _sample(cfg, graph=True)
    reference[2].reward_surrogate.backward()
    assert grads[0].abs().sum() > 0
    assert torch.equal(grads[0], grads[1])
    assert torch.allclose(grads[0], _grads(reference[0].model))


def _grads(model: torch.nn.Module) -> torch.Tensor:
    """Every gradient of ``model`` in one vector, zeros for parameters without."""
    return torch.cat(
        [
            (p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
            for p in model.parameters()
        ]
    )


def test_the_control_permutes_the_advantages():
    cfg = _config()
    _, _, real, _ = _sample(cfg, graph=False)
    _, _, ctrl, _ = _sample(with_overrides(cfg, train=dict(shuffle_losses=True)), False)
    for a, b in zip(*(s.replay.advantages[0] for s in (real, ctrl)), strict=True):
        assert torch.equal(a.flatten().sort().values, b.flatten().sort().values)
        assert not torch.equal(a, b)


def test_unknown_reward_is_refused_with_the_choices():
    bad = with_overrides(Config(), sampling=dict(reward="inliers"))
    message = "sampling.reward: 'inliers' is not one of matches, pose"
    with pytest.raises(ConfigError, match=message):
        check_config(bad)


def test_unknown_keypoint_credit_is_refused_with_the_choices():
    bad = with_overrides(Config(), sampling=dict(keypoint_credit="mine"))
    with pytest.raises(ConfigError, match="sampling.keypoint_credit: 'mine'"):
        check_config(bad)


def test_monitor_samples_runs_the_first_samples_and_keeps_the_gradient():
    """``monitor_samples=1`` of 3: only key-point sample 0's match samples go to
    the black box (run ids 0 and 1), and the feature gradient from those runs is
    the one the full set of runs gives, from the same draws."""
    full, monitored = _config(), _config()
    monitored = with_overrides(monitored, sampling=dict(monitor_samples=1))
    grads = []
    for cfg in (full, monitored):
        learner, _, s, tasks = _sample(cfg, graph=True)
        grads.append((learner, s, tasks))
    (_, s_full, t_full), (_, s_mon, t_mon) = grads
    assert [t.run_id for t in t_full] == list(range(6))
    assert [t.run_id for t in t_mon] == [0, 1]
    for a, b in zip(t_full[:2], t_mon, strict=True):
        np.testing.assert_array_equal(a.kpts0, b.kpts0)
        np.testing.assert_array_equal(a.kpts1, b.kpts1)
    out = []
    for learner, s, tasks in grads:
        results = [
            dataclasses.replace(result(1.0, 2.0), pair_id=t.pair_id, run_id=t.run_id)
            for t in tasks
        ]
        learner.backward([s], results)
        out.append(_grads(learner.model))
    assert out[0].abs().sum() > 0
    assert torch.equal(out[0], out[1])


@pytest.mark.parametrize(
    ("sampling", "message"),
    [
        (dict(monitor_samples=1), "only with sampling.reward=matches"),
        (dict(reward="matches", monitor_samples=4), r"in \[1, sampling.keypoint"),
        (dict(reward="matches", monitor_samples=0), r"in \[1, sampling.keypoint"),
    ],
)
def test_monitor_samples_out_of_place_is_refused(sampling, message):
    bad = with_overrides(Config(), sampling=sampling)
    with pytest.raises(ConfigError, match=f"sampling.monitor_samples: {message}"):
        check_config(bad)


def _summed_loss(pair, d0, d1, k0, k1) -> float:
    """L(X): the summed match loss of MNN on these draws, from scratch."""
    if len(d0) == 0 or len(d1) == 0:
        return 0.0
    mnn = sampling.mutual_nearest_neighbours(d0, d1, ratio=False)
    m0, m1 = k0[mnn.idx0].numpy(), k1[mnn.idx1].numpy()
    return float(match_reward.match_losses(pair, m0, m1, PENALTY).sum())


def _marginals(pair, d0, d1, k0, k1, shared=False):
    """``shared``: the matching's similarities handed on, as the learner does."""
    near = sampling.nearest(d0, d1) if shared and len(d0) and len(d1) else None
    mnn = sampling.mutual_nearest_neighbours(d0, d1, ratio=False, near=near)
    losses = torch.as_tensor(
        match_reward.match_losses(
            pair, k0[mnn.idx0].numpy(), k1[mnn.idx1].numpy(), PENALTY
        ),
        dtype=d0.dtype,
    )
    threshold = math.sqrt(GT_INLIER_THRESHOLD_SQ)
    return match_reward.marginal_losses(
        pair, (d0, d1), (k0, k1), mnn, losses, PENALTY, threshold, near
    )


def test_marginal_losses_equal_the_loss_recomputed_without_each_point():
    """On random draws with copies of pixels, each point's marginal equals
    L(X) - L(X without it), MNN and losses recomputed from scratch."""
    pair = _pair()
    g = torch.Generator().manual_seed(5)
    checked = 0
    for _ in range(20):
        n0, n1 = 14, 11
        base0 = torch.nn.functional.normalize(torch.randn(8, 3, generator=g), dim=1)
        base1 = torch.nn.functional.normalize(
            base0[torch.randint(0, 8, (6,), generator=g)]
            + 0.3 * torch.randn(6, 3, generator=g),
            dim=1,
        )
        # Image 1's points on image 0's rows or 3 px off them (false).
        pix0 = torch.rand(8, 2, generator=g) * torch.tensor([60.0, 40.0]) + 10
        pix1 = pix0[:6] + torch.tensor([20.0, 0.0])
        pix1[::2, 1] += 3.0
        i0 = torch.randint(0, 8, (n0,), generator=g)  # copies of pixels
        i1 = torch.randint(0, 6, (n1,), generator=g)
        d0, d1, k0, k1 = base0[i0], base1[i1], pix0[i0], pix1[i1]
        marg = _marginals(pair, d0, d1, k0, k1)
        shared = _marginals(pair, d0, d1, k0, k1, shared=True)
        for side in (0, 1):
            assert torch.equal(shared[side], marg[side])
        full = _summed_loss(pair, d0, d1, k0, k1)
        for side, n in enumerate((n0, n1)):
            for j in range(n):
                keep = torch.arange(n) != j
                parts = [d0, d1, k0, k1]
                parts[side], parts[side + 2] = parts[side][keep], parts[side + 2][keep]
                without = _summed_loss(pair, *parts)
                assert marg[side][j].item() == pytest.approx(full - without)
                checked += marg[side][j].item() != 0
    assert checked > 20  # most points change something


def test_marginal_credit_is_unbiased_and_own_credit_is_not():
    """Two images of 3 candidate pixels, 2 i.i.d. draws each: over all 81 draw
    sets, the expectation of sum_j grad log p(x_j) * marginal_j is the exact
    gradient of the expected loss; the own match's loss in its place is not."""
    pair = _pair()
    pix0 = torch.tensor([[10.0, 5.0], [30.0, 20.0], [50.0, 40.0]])
    pix1 = torch.tensor([[30.0, 5.0], [50.0, 20.0], [70.0, 41.0]])  # third false
    d0 = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0.1], [0.6, 0.8], [0.0, 1.0]]), dim=1
    )
    d1 = torch.nn.functional.normalize(
        torch.tensor([[0.9, 0.5], [0.8, 0.6], [0.1, 1.0]]), dim=1
    )
    theta = torch.tensor([[0.3, -0.4, 0.2], [0.1, 0.5, -0.6]], dtype=torch.float64)
    theta.requires_grad_(True)
    logp = torch.log_softmax(theta, dim=1)  # (2 images, 3 pixels)
    exact, marginal, own = 0.0, torch.zeros(2, 3, dtype=torch.float64), None
    own = torch.zeros(2, 3, dtype=torch.float64)
    for x0 in itertools.product(range(3), repeat=2):
        for x1 in itertools.product(range(3), repeat=2):
            a, b = list(x0), list(x1)
            p = logp[0, a].sum() + logp[1, b].sum()
            args = (d0[a], d1[b], pix0[a], pix1[b])
            loss = _summed_loss(pair, *args)
            exact = exact + p.exp() * loss
            marg = _marginals(pair, *args)
            mnn = sampling.mutual_nearest_neighbours(d0[a], d1[b], ratio=False)
            losses = torch.as_tensor(
                match_reward.match_losses(
                    pair, pix0[a][mnn.idx0].numpy(), pix1[b][mnn.idx1].numpy(), PENALTY
                )
            )
            owns = (
                match_reward.point_losses(2, mnn.idx0, losses),
                match_reward.point_losses(2, mnn.idx1, losses),
            )
            w = p.exp().detach()
            for side, drawn in enumerate((a, b)):
                for j, pixel in enumerate(drawn):
                    marginal[side, pixel] += w * marg[side][j].double()
                    own[side, pixel] += w * owns[side][j].double()
    (grad,) = torch.autograd.grad(exact, theta)
    # E[sum_j c_j grad log p(x_j)] with grad log p(x) = e_x - softmax: per image,
    # the expected credit at each pixel minus softmax times its total.
    probs = logp.exp().detach()

    def expected(credit):
        return credit - probs * credit.sum(1, keepdim=True)

    torch.testing.assert_close(expected(marginal), grad)
    assert (expected(own) - grad).abs().max() > 0.01


def test_the_learner_weights_each_point_by_its_marginal_over_other_samples():
    """``keypoint_credit=marginal``: the same draws as ``own``; each point's
    advantage is L(X) - L(X without it), recomputed from scratch on the
    learner's descriptors, minus the mean of the image's other samples."""
    cfg = with_overrides(
        _config(), sampling=dict(keypoint_credit="marginal", replacement=True)
    )
    learner, pair, s, _ = _sample(cfg, graph=False)
    own = _sample(with_overrides(cfg, sampling=dict(keypoint_credit="own")), False)
    for a, b in zip(own[2].replay.kpt_idx, s.replay.kpt_idx, strict=True):
        assert torch.equal(a, b)
    kpt_adv, _ = s.replay.advantages
    images = (pair.image0, pair.image1)
    descs, pixels = [], []
    for image, idx, support in zip(
        images, s.replay.kpt_idx, s.replay.support, strict=True
    ):
        _, desc = learner.policy.redraw(image, idx, support)  # (S, N, D)
        descs.append(desc.detach())
        pixels.append(sampling.index_to_pixel(idx, image.shape[1]))  # (S, N, 2)
    nX = cfg.sampling.keypoint_samples
    marg = np.zeros((2, nX, cfg.sampling.num_keypoints))
    for x in range(nX):
        args = [descs[0][x], descs[1][x], pixels[0][x], pixels[1][x]]
        full = _summed_loss(pair, *args)
        for side in (0, 1):
            for j in range(args[side].shape[0]):
                keep = torch.arange(args[side].shape[0]) != j
                parts = list(args)
                parts[side], parts[side + 2] = parts[side][keep], parts[side + 2][keep]
                marg[side, x, j] = full - _summed_loss(pair, *parts)
    assert np.abs(marg).sum() > 0, "no point changes anything"
    for side in (0, 1):
        means = marg[side].mean(1)
        others = (means.sum() - means) / (nX - 1)
        expected = marg[side] - others[:, None]
        assert np.allclose(kpt_adv[side].numpy(), expected, atol=1e-5)


def test_marginal_credit_without_replacement_is_refused():
    bad = with_overrides(
        Config(), sampling=dict(keypoint_credit="marginal", replacement=False)
    )
    with pytest.raises(ConfigError, match="marginal needs sampling.replacement"):
        check_config(bad)
