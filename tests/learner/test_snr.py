"""The gradient SNR estimators against hand-worked values and known noise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.snr import (
    RunningSNR,
    flat_group_grads,
    group_name,
    parameter_groups,
    snr_from_samples,
    unwrapped_name,
)


def test_group_name_skips_the_wrapper():
    assert group_name("net.block1.0.layer.0.weight") == "block1"
    assert group_name("net.keypoint_head.3.bias") == "keypoint_head"
    assert group_name("beta") == "beta"
    assert group_name("conv.weight") == "conv"
    assert unwrapped_name("net.heatmap_head.2.bias") == "heatmap_head.2.bias"
    assert unwrapped_name("net") == "net"


def test_parameter_groups_leave_out_frozen_parameters():
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    model[0].weight.requires_grad_(False)
    groups = parameter_groups(model)
    assert [n for n, _ in groups["0"]] == ["0.bias"]
    assert [n for n, _ in groups["1"]] == ["1.weight", "1.bias"]


def test_snr_from_samples_hand_worked():
    # Pair means 1 and 5, within-pair variances 2 and 2 (ddof 1): within = 2;
    # mean 3, variance of the pair means 8: signal = 9 - 8 / 2 = 5,
    # between = 8 - 2 / 2 = 7, snr = 5 / (2 + 7).
    r = snr_from_samples([[np.array([0.0]), np.array([2.0])], [[4.0], [6.0]]])
    assert r["within"] == pytest.approx(2.0)
    assert r["signal"] == pytest.approx(5.0)
    assert r["between"] == pytest.approx(7.0)
    assert r["snr"] == pytest.approx(5.0 / 9.0)
    assert r["snr_within"] == pytest.approx(5.0 / 2.0)


def test_snr_from_samples_recovers_known_noise():
    rng = np.random.default_rng(0)
    D, P, K = 50, 40, 30
    mu = np.full(D, 0.2)  # ||mu||^2 = 2
    sigma, spread = 1.0, 0.5  # tr: within 50, between 12.5
    samples = []
    for _ in range(P):
        centre = mu + spread * rng.standard_normal(D)
        samples.append([centre + sigma * rng.standard_normal(D) for _ in range(K)])
    r = snr_from_samples(samples)
    assert r["within"] == pytest.approx(D * sigma**2, rel=0.05)
    assert r["between"] == pytest.approx(D * spread**2, rel=0.35)
    assert r["signal"] == pytest.approx(2.0, abs=0.5)
    assert r["snr"] == pytest.approx(2.0 / 62.5, abs=0.01)


def test_snr_from_samples_needs_two_by_two():
    with pytest.raises(ValueError, match="K >= 2"):
        snr_from_samples([[np.zeros(3), np.zeros(3)]])


@pytest.mark.parametrize("steps", [30, 3000])
def test_running_snr_recovers_known_ratio(steps):
    """Independent gradients around a fixed mean: the bias-corrected average gives
    ||mu||^2 / tr(Sigma) whether the average has filled its horizon or not."""
    torch.manual_seed(0)
    D = 400
    mu = torch.full((D,), 0.5, dtype=torch.float64)  # ||mu||^2 = 100
    ratios = []
    for _ in range(20 if steps == 30 else 2):
        run = RunningSNR(beta=0.99)
        for _ in range(steps):
            run.update({"g": mu + torch.randn(D, dtype=torch.float64)})
        ratios.append(run.ratios()["g"])
    assert np.mean(ratios) == pytest.approx(100.0 / D, abs=0.03)


def test_running_snr_is_silent_before_two_steps():
    run = RunningSNR()
    assert run.metrics() == {}
    run.update({"g": torch.ones(3, dtype=torch.float64)})
    assert run.metrics() == {}
    run.update({"g": torch.zeros(3, dtype=torch.float64)})
    assert set(run.metrics()) == {"learner/snr/g"}


def test_running_snr_resumes_from_its_state():
    """A resumed run logs what an uninterrupted one would: the state round-trips
    through a checkpoint-style save and load."""
    g = torch.Generator().manual_seed(0)
    steps = [{"a": torch.randn(5, generator=g) + 1.0} for _ in range(6)]
    straight = RunningSNR(0.9)
    for s in steps:
        straight.update(s)
    first = RunningSNR(0.9)
    for s in steps[:3]:
        first.update(s)
    resumed = RunningSNR(0.9)
    resumed.load_state_dict({k: v for k, v in first.state_dict().items()})
    for s in steps[3:]:
        resumed.update(s)
    assert resumed.steps == 6
    assert resumed.ratios() == straight.ratios()
    assert RunningSNR(0.9).ratios() == {}


def test_flat_group_grads_reports_a_dotted_group_of_its_own():
    # head.2 is one module of a 21-layer head: it must not take head.20's.
    model = torch.nn.Module()
    model.head = torch.nn.Sequential(*[torch.nn.Linear(1, 1) for _ in range(21)])
    model.head(torch.ones(1, 1)).sum().backward()
    flat = flat_group_grads(model, extra=("head.2", "head.20.bias"))
    assert flat["head"].numel() == 42
    assert torch.equal(
        flat["head.2"],
        torch.cat(
            [model.head[2].weight.grad.flatten(), model.head[2].bias.grad]
        ).double(),
    )
    assert torch.equal(flat["head.20.bias"], model.head[20].bias.grad.double())
    # A group with no trained parameter in it is an error that names it.
    model.head[5].weight.requires_grad_(False)
    with pytest.raises(ValueError, match="'head.5.weight'.*trained groups: head"):
        flat_group_grads(model, extra=("head.5.weight",))
    with pytest.raises(ValueError, match="'heads'"):
        flat_group_grads(model, extra=("heads",))
