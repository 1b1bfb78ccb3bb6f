"""Joint training of the feature network and NG-RANSAC (``estimator.name=ngransac``).

In-process (``workers = 0``) on tiny synthetic pairs with the real DISK weights, the
real guided estimator and the public NG-RANSAC weights:

- the NG-RANSAC term reaches its network: its gradient equals the gradient of the
  REINFORCE term written out here from the returned counts and losses;
- the flags freeze a network bit for bit and the optimisers hold exactly their
  network's parameters at their own learning rates (Adam's first step moves every
  parameter with a gradient by the learning rate, so the step size tells which
  rate was applied);
- the runs return the draw counts of their hypothesis pools;
- the hypothesis-pool REINFORCE estimate is unbiased: its Monte-Carlo mean over
  pools drawn with the estimator's own sampler matches the exact gradient of the
  expected loss by enumeration (the pattern and tolerance of test_reinforce.py);
- ``rfp train --set estimator.name=ngransac`` runs end to end and exports both
  networks.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, with_overrides
from common.data import build_dataset
from common.guided_ransac import (
    MIN_SET,
    draw_minimal_sets,
    hypothesis_pool_log_prob,
    sampling_probabilities,
)
from common.models.ngransac import load_ngransac
from common.models.registry import build_backbone
from learner.cli import main as cli_main
from learner.learner import Learner
from learner.reinforce import reinforce_surrogate
from rollout.pool import InProcessPool

WEIGHTS = Path(__file__).resolve().parents[2] / ".." / "shared" / "weights"
DISK = WEIGHTS / "disk_depth.pth"
PUBLIC_NET = WEIGHTS / "ngransac_weights_e2e_E_rs_r0.80_.net"
LR_FEATURES, LR_NGRANSAC = 1e-5, 1e-4
HYPOTHESES = 16


# Two shared cores: torch's thread pool fighting other processes is 10x slower.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def config(**train) -> Config:
    return with_overrides(
        Config(),
        data=dict(image_height=96, image_width=128, synthetic_pairs=2),
        model=dict(backbone="disk", weights=str(DISK)),
        sampling=dict(num_keypoints=200),
        estimator=dict(
            name="ngransac", hypotheses=HYPOTHESES, ngransac_weights=str(PUBLIC_NET)
        ),
        train=dict(
            lr_features=LR_FEATURES,
            lr_ngransac=LR_NGRANSAC,
            device="cpu",
            workers=0,
            seed=0,
            val_every=0,
            **train,
        ),
    )


@pytest.fixture(scope="module")
def pair():
    return build_dataset(config().data, "train")[0]


def make_learner(cfg: Config) -> Learner:
    model, _ = build_backbone(cfg.model)
    return Learner(cfg, model, "cpu", ngransac=load_ngransac(PUBLIC_NET))


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def one_step(learner: Learner, pair):
    samples, tasks = learner.sample([pair], [0])
    results = InProcessPool(learner.config.estimator).run(tasks)
    return samples, tasks, results


def max_change(before: dict, module: torch.nn.Module) -> float:
    after = {k: v.detach() for k, v in module.named_parameters()}
    return max(float((after[k] - before[k]).abs().max()) for k in after)


def assert_adam_first_step(before: dict, module: torch.nn.Module, lr: float):
    """Adam's first update is ``lr * g / (|g| + eps)``: ``lr`` for every entry
    with a gradient well above eps, 0 where the gradient is 0."""
    for name, p in module.named_parameters():
        g = p.grad
        assert g is not None, name
        step = (p.detach() - before[name]).abs()
        big = g.abs() > 1e-6
        assert torch.allclose(step[big], torch.full_like(step[big], lr), rtol=1e-2)
        assert torch.all(step[g == 0] == 0)
    assert max_change(before, module) == pytest.approx(lr, rel=1e-2)


def test_both_networks_step_at_their_own_learning_rates(pair):
    learner = make_learner(config())
    feats, guide = snapshot(learner.model), snapshot(learner.ngransac)
    opt_f, opt_n = learner.opt_features, learner.opt_ngransac
    assert [g["lr"] for g in opt_f.param_groups] == [LR_FEATURES]
    assert [g["lr"] for g in opt_n.param_groups] == [LR_NGRANSAC]
    ids = lambda params: {id(p) for p in params}  # noqa: E731
    assert ids(opt_f.param_groups[0]["params"]) == ids(learner.model.parameters())
    assert ids(opt_n.param_groups[0]["params"]) == ids(learner.ngransac.parameters())
    samples, tasks, results = one_step(learner, pair)
    metrics = learner.update(samples, results)
    assert metrics["learner/lr_features"] == LR_FEATURES
    assert metrics["learner/lr_ngransac"] == LR_NGRANSAC
    assert metrics["learner/grad_norm_ngransac"] > 0
    assert_adam_first_step(guide, learner.ngransac, LR_NGRANSAC)
    # Features: some parameters get no gradient at all from the sampled maps, but
    # every one that moved moved by lr_features.
    assert max_change(feats, learner.model) == pytest.approx(LR_FEATURES, rel=2e-2)


def test_ngransac_term_reaches_the_network_and_counts_come_back(pair):
    cfg = config(train_features=False)
    learner = make_learner(cfg)
    assert learner.opt_features is None
    feats, guide = snapshot(learner.model), snapshot(learner.ngransac)
    samples, tasks, results = one_step(learner, pair)
    (s,) = samples
    assert len(results) == len(tasks) == 9 == len(s.log_weights)
    drawn = 0
    for task, r, lw in zip(tasks, results, s.log_weights, strict=True):
        assert r.counts is not None and r.counts.shape == (len(task.kpts0),)
        # Every accepted run drew 5 * S indices; a run rejected before drawing
        # (too few distinct matches) reports zeros.
        assert r.counts.sum() in (0, MIN_SET * HYPOTHESES)
        if r.counts.sum() > 0:
            drawn += 1
            # They are the counts of the pool drawn from the task's weights with
            # the task's seed (the worker's generator), by the estimator's sampler.
            p = sampling_probabilities(task.log_weights, len(task.kpts0))
            sets = draw_minimal_sets(p, HYPOTHESES, np.random.default_rng(task.seed))
            np.testing.assert_array_equal(
                r.counts, np.bincount(sets.ravel(), minlength=len(p))
            )
        np.testing.assert_allclose(task.log_weights, lw.detach().numpy(), rtol=1e-6)
        assert np.exp(task.log_weights).sum() == pytest.approx(1.0, abs=1e-5)
    assert drawn >= 7
    # The term written out: mean over runs of (loss - mean loss) * counts . lw.
    losses = torch.tensor([r.loss for r in results])
    adv = losses - losses.mean()
    term = sum(
        a * (torch.as_tensor(r.counts, dtype=torch.float32) * lw).sum()
        for a, r, lw in zip(adv, results, s.log_weights, strict=True)
    ) / len(results)
    params = list(learner.ngransac.parameters())
    expected = torch.autograd.grad(term, params, retain_graph=True)
    learner.zero_grad()
    learner.backward(samples, results)
    for p, g in zip(params, expected, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-9)
    assert max(float(g.abs().max()) for g in expected) > 0
    learner.optimizer_step()
    assert_adam_first_step(guide, learner.ngransac, LR_NGRANSAC)
    after = learner.model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in feats.items())


def test_frozen_ngransac_stays_bit_identical_and_still_guides(pair):
    learner = make_learner(config(train_ngransac=False))
    assert learner.opt_ngransac is None
    feats, guide = snapshot(learner.model), snapshot(learner.ngransac)
    samples, tasks, results = one_step(learner, pair)
    assert all(t.log_weights is not None for t in tasks)
    learner.update(samples, results)
    after = learner.ngransac.state_dict()  # parameters and BatchNorm buffers
    assert all(torch.equal(after[k], v) for k, v in guide.items())
    assert max_change(feats, learner.model) == pytest.approx(LR_FEATURES, rel=2e-2)


# ------------------------------------------------- the hypothesis-pool estimator
K_CORR = 3
NX, NM = 3, 3


def _pool_problem(S: int):
    g = torch.Generator().manual_seed(S)
    theta = torch.randn(K_CORR, generator=g)  # learnable log weights (unnormalised)
    n = MIN_SET * S  # indices drawn per pool
    table = torch.rand(n + 1, n + 1, generator=g) * 40.0  # loss of counts (c0, c1)
    return theta, table


def _exact_gradient(theta, table, S):
    """Gradient of E[L] = sum over count vectors c of (multinomial coefficient) *
    P(one ordered pool with counts c) * L(c), by enumeration."""
    th = theta.clone().requires_grad_(True)
    log_w = torch.log_softmax(th, 0)
    n = MIN_SET * S
    expected, total_p = 0.0, 0.0
    for c0, c1 in itertools.product(range(n + 1), repeat=2):
        if c0 + c1 > n:
            continue
        c = np.array([c0, c1, n - c0 - c1])
        orderings = math.factorial(n) / np.prod([math.factorial(int(x)) for x in c])
        p = orderings * hypothesis_pool_log_prob(log_w, c).exp()
        expected = expected + p * table[c0, c1]
        total_p = total_p + p
    assert float(total_p.detach()) == pytest.approx(1.0, abs=1e-6)
    expected.backward()
    return th.grad.clone()


def _monte_carlo(theta, table, S, baseline, trials, chunks, seed):
    rng = np.random.default_rng(seed)
    grads = []
    for _ in range(chunks):
        th = theta.clone().requires_grad_(True)
        log_w = torch.log_softmax(th, 0)
        p = sampling_probabilities(log_w.detach().double().numpy(), K_CORR)
        # One pool per run: S minimal sets of 5, drawn by the estimator's sampler.
        sets = draw_minimal_sets(p, trials * NX * NM * S, rng)  # (T*9*S, 5)
        pools = sets.reshape(trials * NX * NM, S * MIN_SET)  # (T*9, 5 S)
        counts = (pools[..., None] == np.arange(K_CORR)).sum(1)  # (T*9, K)
        logp_hyps = hypothesis_pool_log_prob(log_w, counts)  # (T*9,)
        c = torch.from_numpy(counts)
        losses = table[c[:, 0], c[:, 1]]  # (T*9,)
        surrogate = reinforce_surrogate(
            losses.view(trials, NX, NM),
            torch.zeros(trials, NX),
            torch.zeros(trials, NX, NM),
            logp_hyps.view(trials, NX, NM),
            baseline,
        )  # (T,)
        surrogate.mean().backward()
        grads.append(th.grad.clone())
    g = torch.stack(grads)
    return g.mean(0), g.std(0) / chunks**0.5


@pytest.mark.parametrize(
    "S, baseline, scale",
    [
        (1, "loo", 1.0),
        (2, "loo", 1.0),
        # The mean baseline holds the run's own loss: (1 - 1/9) of the gradient
        # (independent pools; see learner/reinforce.py).
        (1, "mean", 1 - 1 / 9),
    ],
)
def test_hypothesis_term_expectation_matches_enumeration(S, baseline, scale):
    theta, table = _pool_problem(S)
    exact = _exact_gradient(theta, table, S)
    mean, se = _monte_carlo(theta, table, S, baseline, trials=20000, chunks=20, seed=1)
    # Tolerance as in test_reinforce.py: 4.5 standard errors of the Monte-Carlo
    # mean (20 independent chunks of 20k pairs) plus a small absolute floor.
    tol = 4.5 * se + 1e-3
    assert torch.all((mean - scale * exact).abs() < tol)
    assert exact.abs().max() > 10 * tol.max()  # the check has power


# ------------------------------------------------------------------- rfp train
def test_rfp_train_with_ngransac_end_to_end(tmp_path):
    run_dir = tmp_path / "run"
    sets = [
        "estimator.name=ngransac",
        f"estimator.ngransac_weights={PUBLIC_NET}",
        f"estimator.hypotheses={HYPOTHESES}",
        "model.backbone=disk",
        f"model.weights={DISK}",
        "data.image_height=96",
        "data.image_width=128",
        "data.synthetic_pairs=2",
        "sampling.num_keypoints=150",
        "sampling.keypoint_samples=2",
        "sampling.match_samples=2",
        "train.train_features=false",
        f"train.lr_ngransac={LR_NGRANSAC}",
        "train.val_every=0",
    ]
    argv = ["train", "--iterations=2", "--workers=0", "--device=cpu"]
    argv += [f"--run-dir={run_dir}", "--wandb=disabled"]
    out = cli_main(argv + [x for s in sets for x in ("--set", s)])
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [ln for ln in lines if "learner/lr_ngransac" in ln]
    assert [ln["step"] for ln in steps] == [1, 2]
    assert all(ln["learner/lr_ngransac"] == LR_NGRANSAC for ln in steps)
    # A step whose runs all reach the loss clamp (or fail) has zero advantages and
    # no gradient, which a 2-pair run at 96x128 can draw; the net must move anyway.
    assert any(ln["learner/grad_norm_ngransac"] > 0 for ln in steps)
    exported = load_ngransac(out / "weights" / "ngransac.net").state_dict()
    public = load_ngransac(PUBLIC_NET).state_dict()
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert all(torch.equal(ckpt["learner"]["ngransac"][k], exported[k]) for k in public)
    moved = max(
        float((exported[k] - public[k]).abs().max()) for k in public if "weight" in k
    )
    # Two Adam steps: each parameter moves by at most 2 lr.
    assert 0 < moved <= 2 * LR_NGRANSAC * 1.01
