"""The gradient's signal-to-noise ratio per parameter group (issue 15, item 2).

A REINFORCE step's gradient ``g`` is an estimate of the true gradient ``mu`` with
noise of covariance ``Sigma``. Per group of parameters (a top-level module of the
network: XFeat's ``block1`` ... ``block5``, ``block_fusion`` (descriptors),
``keypoint_head``, ``heatmap_head`` (reliability)) the ratio reported is the power
ratio of one step's estimate,

    snr = ||mu||^2 / tr(Sigma),

so ``1 / snr`` steps (or pairs, when the noise is independent between pairs) are
needed before the gradient's mean stands out of its noise. Why it matters: Adam
divides every coordinate by its own noise, so where ``snr << 1`` each step moves
each coordinate by about ``lr`` in a random direction, a random walk of
``sqrt(steps) * lr`` whatever the reward says.

Two estimators, one formula for the bias of ``||mean||^2``:

- :class:`RunningSNR`, during training (``learner/snr/<group>`` on the dashboard):
  a bias-corrected exponential average of the steps' gradients and of their
  squares (the noise then includes the changes between pairs and steps);
- :func:`snr_from_samples`, for the measurement of ``rfp diagnose`` on fixed pairs:
  ``K`` independent estimates on each of ``P`` pairs, split into the noise of the
  sampling within a pair and the spread between pairs.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable

import numpy as np
import torch

from learner.control import shuffle_losses


def unwrapped_name(param_name: str, wrappers: tuple[str, ...] = ("net",)) -> str:
    """A parameter's name without the leading wrapper modules (XFeat keeps its
    layers in ``net``): ``net.heatmap_head.2.bias`` -> ``heatmap_head.2.bias``."""
    parts = param_name.split(".")
    while len(parts) > 1 and parts[0] in wrappers:
        parts = parts[1:]
    return ".".join(parts)


def within_group(short_name: str, group: str) -> bool:
    """Whether the unwrapped parameter name ``short_name`` lies in ``group``, a
    top-level module or a module or parameter below one by its dotted path
    (``heatmap_head.2`` holds ``heatmap_head.2.weight``, not ``heatmap_head.20.0``)."""
    return short_name == group or short_name.startswith(group + ".")


def group_name(param_name: str, wrappers: tuple[str, ...] = ("net",)) -> str:
    """The group of a parameter: the first component of its name that is not a
    wrapper module: ``net.block1.0.layer.0.weight`` -> ``block1``."""
    return unwrapped_name(param_name, wrappers).split(".")[0]


def parameter_groups(
    model: torch.nn.Module, trainable_only: bool = True
) -> dict[str, list[tuple[str, torch.nn.Parameter]]]:
    """Named parameters by group, in the model's order."""
    out: dict[str, list[tuple[str, torch.nn.Parameter]]] = {}
    for name, p in model.named_parameters():
        if trainable_only and not p.requires_grad:
            continue
        out.setdefault(group_name(name), []).append((name, p))
    return out


def flat_group_grads(
    model: torch.nn.Module, extra: tuple[str, ...] = ()
) -> dict[str, torch.Tensor]:
    """Each group's gradient as one flat float64 CPU vector (groups without any
    gradient left out; a parameter without a gradient counts as zeros). ``extra``:
    dotted modules or parameters below a group (:func:`within_group`) reported as
    groups of their own as well."""
    base = parameter_groups(model)
    groups = dict(base)
    for name in extra:
        groups[name] = [
            (n, p)
            for ps in base.values()
            for n, p in ps
            if within_group(unwrapped_name(n), name)
        ]
        if not groups[name]:
            raise ValueError(
                f"group {name!r}: no trained parameter of the model lies in it; "
                f"trained groups: {', '.join(base)} (or a module or parameter "
                "below one by its dotted path)"
            )
    out = {}
    for group, params in groups.items():
        if all(p.grad is None for _, p in params):
            continue
        parts = [
            (p.grad if p.grad is not None else torch.zeros_like(p)).detach().flatten()
            for _, p in params
        ]
        out[group] = torch.cat(parts).double().cpu()
    return out


class RunningSNR:
    """Exponentially weighted mean ``m`` and mean square ``v`` of each step's
    gradient, per coordinate, bias-corrected for the number of steps seen.

    With normalised weights ``w_k`` (``sum w = 1``, ``s2 = sum w^2``):
    ``E ||m||^2 = ||mu||^2 + s2 tr(Sigma)`` and ``E sum(v - m^2) = (1 - s2)
    tr(Sigma)``, so both are solved for exactly (for gradients independent between
    steps around a fixed mean). ``beta = 0.99``: about 200 steps in the average.
    """

    def __init__(self, beta: float = 0.99) -> None:
        if not 0.0 < beta < 1.0:
            raise ValueError(f"beta must be in (0, 1), got {beta}")
        self.beta = beta
        self.steps = 0
        self.mean: dict[str, torch.Tensor] = {}
        self.square: dict[str, torch.Tensor] = {}

    def update(self, grads: dict[str, torch.Tensor]) -> None:
        """Add one step's flat gradients (:func:`flat_group_grads`)."""
        b = self.beta
        for group, g in grads.items():
            if group not in self.mean:
                self.mean[group] = torch.zeros_like(g)
                self.square[group] = torch.zeros_like(g)
            self.mean[group].mul_(b).add_(g, alpha=1 - b)
            self.square[group].mul_(b).addcmul_(g, g, value=1 - b)
        self.steps += 1

    def state_dict(self) -> dict:
        # In the checkpoint, so that a resumed run logs the same numbers as an
        # uninterrupted one (the fault tests compare every logged value).
        return {"steps": self.steps, "mean": self.mean, "square": self.square}

    def load_state_dict(self, state: dict) -> None:
        self.steps = int(state["steps"])
        self.mean = {k: v.clone() for k, v in state["mean"].items()}
        self.square = {k: v.clone() for k, v in state["square"].items()}

    def _weights(self) -> tuple[float, float]:
        """``(1 - beta^t, s2)``: the bias correction and the sum of squared
        normalised weights after ``t`` steps."""
        b, t = self.beta, self.steps
        corr = 1.0 - b**t
        s2 = (1 - b) ** 2 * (1 - b ** (2 * t)) / ((1 - b * b) * corr * corr)
        return corr, s2

    def ratios(self) -> dict[str, float]:
        """``||mu||^2 / tr(Sigma)`` per group (none before two steps)."""
        if self.steps < 2:
            return {}
        corr, s2 = self._weights()
        out = {}
        for group, m in self.mean.items():
            m = m / corr
            v = self.square[group] / corr
            noise = float((v - m * m).sum()) / (1.0 - s2)
            signal = float((m * m).sum()) - s2 * noise
            out[group] = signal / noise if noise > 0 else math.nan
        return out

    def metrics(self, prefix: str = "learner/snr/") -> dict[str, float]:
        return {f"{prefix}{g}": v for g, v in self.ratios().items()}


def snr_from_samples(samples: Iterable[Iterable[np.ndarray]]) -> dict:
    """The ratio of one pair's one-step estimate from ``K >= 2`` independent
    estimates on each of ``P >= 2`` pairs (``samples[p][k]``: flat vectors of one
    group).

    Returns ``signal`` (unbiased ``||mu||^2``, ``mu`` the mean over the pairs),
    ``within`` (mean over pairs of ``tr Sigma_p``, the sampling noise),
    ``between`` (``tr`` of the covariance of the pairs' true gradients), ``snr``
    ``= signal / (within + between)`` and ``snr_within = signal / within`` (the
    ratio if every step saw the same pair), and ``z3``: the share of coordinates
    whose mean is more than 3 standard errors from 0 (0.0027 by chance).
    ``within_per_pair`` lists each pair's ``tr Sigma_p``: which pairs the noise is.
    """
    per_pair = [np.stack([np.asarray(g, np.float64) for g in s]) for s in samples]
    P = len(per_pair)
    Ks = {len(s) for s in per_pair}
    if P < 2 or min(Ks) < 2 or len(Ks) != 1:
        raise ValueError("need K >= 2 estimates on each of P >= 2 pairs, K the same")
    K = Ks.pop()
    means = np.stack([s.mean(axis=0) for s in per_pair])  # (P, D)
    within_per_pair = [float(s.var(axis=0, ddof=1).sum()) for s in per_pair]
    within = float(np.mean(within_per_pair))
    mu = means.mean(axis=0)  # (D,)
    spread = float(means.var(axis=0, ddof=1).sum())  # tr Var(pair means)
    signal = float(mu @ mu) - spread / P
    between = spread - within / K
    all_g = np.concatenate(per_pair)  # (P K, D)
    se = all_g.std(axis=0, ddof=1) / math.sqrt(P * K)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.abs(all_g.mean(axis=0)) / se
    z3 = float(np.mean(np.nan_to_num(z, nan=0.0) > 3.0))
    total = within + max(between, 0.0)
    return {
        "signal": signal,
        "within": within,
        "between": between,
        "snr": signal / total if total > 0 else math.nan,
        "snr_within": signal / within if within > 0 else math.nan,
        "z3": z3,
        "pairs": P,
        "estimates_per_pair": K,
        "within_per_pair": within_per_pair,
    }


def collect_grads(
    learner,
    blackbox,
    pairs: list,
    estimates: int,
    extra: tuple[str, ...] = (),
    first_step: int = 0,
    label: str = "snr",
    means_only: bool = False,
) -> tuple[dict[str, list[list[np.ndarray]]], list[list[float]]]:
    """``estimates`` one-pair REINFORCE estimates on each pair: per group (and
    ``all``, and each of ``extra``) ``grads[group][pair][k]`` and each pair's runs'
    losses. Estimate ``k`` of pair ``p`` draws as step ``first_step + p K + k``.
    Under ``train.shuffle_losses`` the losses are permuted as in the control run
    before the backward: the control's gradients, whose mean is zero.
    ``means_only``: keep each pair's mean alone (``grads[group][pair] ==
    [mean]``), ``K`` times less memory."""
    tc = learner.config.train
    # "all" is the model's own groups: an extra may name one of them again.
    tops = list(parameter_groups(learner.model))
    grads: dict[str, list[list[np.ndarray]]] = {}
    losses: list[list[float]] = []
    for p, pair in enumerate(pairs):
        for g in grads.values():
            g.append([])
        losses.append([])
        for k in range(estimates):
            step = first_step + p * estimates + k
            samples, tasks = learner.sample([pair], [0], step=step)
            results = blackbox.run(tasks)
            losses[p] += [r.loss for r in results]
            if tc.shuffle_losses:
                results = shuffle_losses(results, tc.seed, step, 0)
            learner.zero_grad()
            learner.backward(samples, results)
            flat = flat_group_grads(learner.model, extra)
            flat["all"] = torch.cat([flat[n] for n in tops if n in flat])
            for name, vec in flat.items():
                grads.setdefault(name, [[] for _ in range(p + 1)])
                if means_only and grads[name][p]:
                    grads[name][p][0] += vec.numpy() / estimates
                elif means_only:
                    grads[name][p].append(vec.numpy() / estimates)
                else:
                    grads[name][p].append(vec.float().numpy())
        print(f"{label}: pair {p + 1}/{len(pairs)}", file=sys.stderr)
    return grads, losses
