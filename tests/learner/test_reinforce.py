"""The REINFORCE estimator against the exact gradient of the expected loss.

A problem small enough to enumerate: a 2x2 heat map (4 pixels) from which N = 2 key
points are drawn with replacement (16 ordered samples X); the candidate matches are
the two drawn key points, with "distances" ``theta_d[pixel]`` (learnable), from which
k = 2 matches are drawn with replacement (4 ordered samples M); the loss is a fixed
table indexed by the two matched pixels. The expected loss

    E(theta) = sum_X P(X) sum_M P(M | X) L(X, M)

is computed exactly by enumeration through the project's own log-prob functions, and
autograd gives its exact gradient. The Monte-Carlo mean of the estimator (n_X = 3 key
point samples x n_M = 3 match samples per "pair", as in training) must agree with it.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from common import sampling
from learner.reinforce import reinforce_surrogate

N_PIX, N_KPTS, N_DRAWS = 4, 2, 2
NX, NM = 3, 3


def _problem():
    g = torch.Generator().manual_seed(0)
    theta_h = torch.randn(2, 2, generator=g)  # heat-map logits
    theta_d = torch.rand(N_PIX, generator=g) * 2.0  # per-pixel match "distance"
    table = torch.rand(N_PIX, N_PIX, generator=g) * 40.0  # loss of matched pixels
    return theta_h, theta_d, table


def _loss(table, X, M):
    """Loss of runs: X ``(..., 2)`` pixels, M ``(..., 2)`` indices into X."""
    matched = X.gather(-1, M)  # (..., 2) matched pixels
    return table[matched[..., 0], matched[..., 1]]


def _exact_gradient(theta_h, theta_d, table):
    th = theta_h.clone().requires_grad_(True)
    td = theta_d.clone().requires_grad_(True)
    log_density = sampling.keypoint_log_density(th.view(1, 2, 2))  # (1, 4)
    X = torch.tensor(list(itertools.product(range(N_PIX), repeat=N_KPTS)))  # (16, 2)
    M = torch.tensor(list(itertools.product(range(N_KPTS), repeat=N_DRAWS)))  # (4, 2)
    logp_X = sampling.keypoint_log_prob(log_density, X.unsqueeze(0))[0]  # (16,)
    dist = td[X]  # (16, 2)
    logp_M = sampling.match_log_prob(dist, M.unsqueeze(0).expand(len(X), -1, -1))
    assert torch.allclose(logp_X.exp().sum(), torch.tensor(1.0))
    assert torch.allclose(logp_M.exp().sum(-1), torch.ones(len(X)))
    Xr = X.unsqueeze(1).expand(-1, len(M), -1)  # (16, 4, 2)
    Mr = M.unsqueeze(0).expand(len(X), -1, -1)
    L = _loss(table, Xr, Mr)  # (16, 4)
    expected = (logp_X.exp().unsqueeze(1) * logp_M.exp() * L).sum()
    expected.backward()
    return th.grad.clone(), td.grad.clone()


def _monte_carlo(theta_h, theta_d, table, baseline, trials, chunks, seed):
    """Mean and standard error of the estimator over ``trials`` simulated pairs."""
    g = torch.Generator().manual_seed(seed)
    grads_h, grads_d = [], []
    for _ in range(chunks):
        th = theta_h.clone().requires_grad_(True)
        td = theta_d.clone().requires_grad_(True)
        log_density = sampling.keypoint_log_density(th.view(1, 2, 2))  # (1, 4)
        idx = sampling.sample_keypoints(log_density, trials * NX, N_KPTS, g)
        logp_X = sampling.keypoint_log_prob(log_density, idx)[0]  # (T * NX,)
        X = idx[0]  # (T * NX, 2)
        dist = td[X]  # (T * NX, 2)
        M = sampling.sample_matches(dist, NM, N_DRAWS, g)  # (T * NX, NM, 2)
        logp_M = sampling.match_log_prob(dist, M)  # (T * NX, NM)
        L = _loss(table, X.unsqueeze(1).expand(-1, NM, -1), M)  # (T * NX, NM)
        surrogate = reinforce_surrogate(
            L.view(trials, NX, NM),
            logp_X.view(trials, NX),
            logp_M.view(trials, NX, NM),
            baseline=baseline,
        )  # (T,)
        surrogate.mean().backward()
        grads_h.append(th.grad.clone())
        grads_d.append(td.grad.clone())
    gh, gd = torch.stack(grads_h), torch.stack(grads_d)
    se = lambda g: g.std(0) / chunks**0.5  # noqa: E731
    return gh.mean(0), se(gh), gd.mean(0), se(gd)


@pytest.mark.parametrize(
    "baseline, scale_h, scale_d",
    [
        # Leave-one-out baselines: unbiased.
        ("loo", 1.0, 1.0),
        # The paper's mean baseline includes each run's own loss: with n = 9 runs,
        # E[g] = (1 - 1/n) G - (n_M - 1)/n G_X, i.e. 6/9 of the key-point part and
        # 8/9 of the match part (derivation in learner/reinforce.py).
        ("mean", 1 - 1 / 9 - 2 / 9, 1 - 1 / 9),
    ],
)
def test_estimator_expectation_matches_enumeration(baseline, scale_h, scale_d):
    theta_h, theta_d, table = _problem()
    exact_h, exact_d = _exact_gradient(theta_h, theta_d, table)
    mean_h, se_h, mean_d, se_d = _monte_carlo(
        theta_h, theta_d, table, baseline, trials=20000, chunks=20, seed=1
    )
    # Tolerance: 4.5 standard errors of the Monte-Carlo mean (from the spread of 20
    # independent chunks of 20k pairs each) plus a small absolute floor.
    tol_h = 4.5 * se_h + 1e-3
    tol_d = 4.5 * se_d + 1e-3
    assert torch.all(
        (mean_h.flatten() - scale_h * exact_h.flatten()).abs() < tol_h.flatten()
    )
    assert torch.all((mean_d - scale_d * exact_d).abs() < tol_d)
    # The check has power: the exact gradient is far from zero relative to the noise.
    assert exact_h.abs().max() > 10 * tol_h.max()
    assert exact_d.abs().max() > 10 * tol_d.max()


def test_mean_baseline_is_distinguishably_biased():
    """The bias formula is not an artefact of loose tolerances: the unscaled exact
    gradient is rejected for the mean baseline."""
    theta_h, theta_d, table = _problem()
    exact_h, _ = _exact_gradient(theta_h, theta_d, table)
    mean_h, se_h, _, _ = _monte_carlo(
        theta_h, theta_d, table, "mean", trials=20000, chunks=20, seed=2
    )
    assert (mean_h - exact_h).abs().max() > 4.5 * se_h.max()


def test_surrogate_without_variation_has_no_gradient():
    """Equal losses: every advantage is zero under both baselines."""
    logp_k = torch.randn(NX, requires_grad=True)
    logp_m = torch.randn(NX, NM, requires_grad=True)
    for baseline in ("mean", "loo"):
        s = reinforce_surrogate(
            torch.full((NX, NM), 7.0), logp_k, logp_m, None, baseline
        )
        g_k, g_m = torch.autograd.grad(s, (logp_k, logp_m))
        assert torch.allclose(g_k, torch.zeros(NX)) and torch.allclose(
            g_m, torch.zeros(NX, NM)
        )


def test_baselines_by_hand():
    losses = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    s = reinforce_surrogate(
        losses, torch.zeros(2, requires_grad=True), torch.zeros(2, 3), baseline="mean"
    )
    assert s.item() == 0.0
    from learner.reinforce import baselines

    b_k, b_m = baselines(losses, "loo")
    # run (0, 0): other key-point sample's runs (4, 5, 6) -> 5; same X, other M -> 2.5
    assert b_k[0, 0].item() == pytest.approx(5.0)
    assert b_m[0, 0].item() == pytest.approx(2.5)
    assert b_k[1, 2].item() == pytest.approx(2.0)
    assert b_m[1, 2].item() == pytest.approx(4.5)
    with pytest.raises(ValueError, match="loo"):
        baselines(losses, "median")


def test_std_floor_by_hand():
    """losses 0, 2, 4, 6: mean 3, population std sqrt(5); floor 1 divides every
    advantage by 1 + sqrt(5). With the mean baseline and n = 4 runs the gradient on
    log P(X = x) is sum_m (L - 3) / 4 / (1 + sqrt 5): (-1, +1) / 3.236."""
    losses = torch.tensor([[0.0, 2.0], [4.0, 6.0]])
    logp_k = torch.zeros(2, requires_grad=True)
    logp_m = torch.zeros(2, 2, requires_grad=True)
    s = reinforce_surrogate(losses, logp_k, logp_m, baseline="mean", std_floor=1.0)
    g_k, g_m = torch.autograd.grad(s, (logp_k, logp_m))
    scale = 1.0 + 5.0**0.5
    assert g_k.tolist() == pytest.approx([-1.0 / scale, 1.0 / scale])
    expected_m = [[-3 / 4 / scale, -1 / 4 / scale], [1 / 4 / scale, 3 / 4 / scale]]
    assert g_m.tolist() == [pytest.approx(row) for row in expected_m]


def test_std_floor_scales_each_pair_by_its_own_spread():
    """Two pairs, batched: each one's estimate is the unnormalised one divided by
    its own spread + floor, whatever order its losses are in (so the shuffled-loss
    control, which permutes them within a pair, gets updates of the same size)."""
    g = torch.Generator().manual_seed(3)
    losses = torch.stack(
        [torch.rand(NX, NM, generator=g), 30 * torch.rand(NX, NM, generator=g)]
    )
    logp_k = torch.randn(2, NX, generator=g)
    logp_m = torch.randn(2, NX, NM, generator=g)
    plain = reinforce_surrogate(losses, logp_k, logp_m, baseline="loo")
    floored = reinforce_surrogate(losses, logp_k, logp_m, baseline="loo", std_floor=0.5)
    for p in range(2):
        spread = float(losses[p].flatten().std(correction=0)) + 0.5
        assert floored[p].item() == pytest.approx(plain[p].item() / spread, rel=1e-5)
        perm = losses[p].flatten()[torch.randperm(NX * NM, generator=g)].view(NX, NM)
        shuffled = reinforce_surrogate(
            perm, logp_k[p], logp_m[p], baseline="loo", std_floor=0.5
        )
        unscaled = reinforce_surrogate(perm, logp_k[p], logp_m[p], baseline="loo")
        assert shuffled.item() == pytest.approx(unscaled.item() / spread, rel=1e-5)
