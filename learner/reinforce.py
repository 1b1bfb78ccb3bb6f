"""The REINFORCE surrogate of one pair's runs.

The gradient of the returned scalar is the score-function estimate of the gradient of
the expected task loss. Losses come from the black box (constants); the log-probs are
the differentiable outputs of ``common.sampling`` (and NG-RANSAC's hypothesis pool).

Baselines (``SamplingConfig.baseline``):

- ``mean`` (the paper's, the default): the mean loss over all ``n_X * n_M`` runs of the
  pair, for the key-point and the match term alike. It includes each run's own loss,
  so its expectation is not exactly the gradient: with ``n = n_X n_M`` runs it is
  ``(1 - 1/n) G - (n_M - 1)/n * G_X`` (``G_X`` the key-point part), i.e. the key-point
  term is damped a little more than the match term. tests/learner/test_reinforce.py
  checks this formula by enumeration.
- ``loo`` (leave-one-out, unbiased): the key-point term of run (x, m) uses the mean of
  the runs with other key-point samples, the match term the mean of the other match
  samples of the same key-point sample (a baseline may depend on X there, since the
  match score has zero mean given X).

``SamplingConfig.advantage_std_floor`` divides a pair's advantages by the spread of
its runs' losses plus the floor. The spread is that of all the pair's runs, so it is
the same whatever order the losses are in: the shuffled-loss control (which permutes
the losses within a micro-batch, one pair by default) gets updates of the same size.
"""

from __future__ import annotations

import torch

from common.config import BASELINES


def baselines(losses: torch.Tensor, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Baselines ``(b_kpts, b_matches)`` for losses ``(..., n_X, n_M)``, same shape.

    With a single sample on a level, ``loo`` has nothing to leave out and uses 0 there
    (still unbiased, only noisier).
    """
    nX, nM = losses.shape[-2:]
    if kind == "mean":
        b = losses.mean(dim=(-2, -1), keepdim=True).expand_as(losses)
        return b, b
    if kind != "loo":
        raise ValueError(f"unknown baseline {kind!r}; choices: {', '.join(BASELINES)}")
    total = losses.sum(dim=(-2, -1), keepdim=True)  # (..., 1, 1)
    row = losses.sum(dim=-1, keepdim=True)  # (..., n_X, 1)
    if nX > 1:
        b_kpts = ((total - row) / ((nX - 1) * nM)).expand_as(losses)
    else:
        b_kpts = torch.zeros_like(losses)
    b_matches = (row - losses) / (nM - 1) if nM > 1 else torch.zeros_like(losses)
    return b_kpts, b_matches


def reinforce_surrogate(
    losses: torch.Tensor,
    logp_kpts: torch.Tensor,
    logp_matches: torch.Tensor,
    logp_hyps: torch.Tensor | None = None,
    baseline: str = "mean",
    std_floor: float | None = None,
) -> torch.Tensor:
    """Surrogates whose gradients are per-pair REINFORCE estimates (mean over runs).

    Args:
        losses: ``(..., n_X, n_M)`` task losses of the runs (no gradient).
        logp_kpts: ``(..., n_X)`` ``log P(X)`` of both images' key-point samples.
        logp_matches: ``(..., n_X, n_M)`` ``log P(M | X)``.
        logp_hyps: optional ``(..., n_X, n_M)`` NG-RANSAC ``log P(H)`` of each run's
            hypothesis pool (uses the key-point baseline, the mean for ``mean``).
        baseline: ``mean`` or ``loo``.
        std_floor: when set, the advantages are divided by ``std + std_floor``, the
            standard deviation (population form) of the pair's ``n_X * n_M`` losses.

    Returns:
        ``(...)``: one surrogate per pair.
    """
    losses = losses.detach()
    b_kpts, b_matches = baselines(losses, baseline)
    # Advantages are constants: the baseline must not be differentiated.
    adv_kpts = losses - b_kpts
    adv_matches = losses - b_matches
    if std_floor is not None:
        # A per-pair weight, not a baseline: computed from the constants, it adds
        # no gradient of its own; it only rescales the pair's estimate.
        spread = losses.flatten(-2).std(dim=-1, correction=0) + std_floor  # (...)
        scale = spread[..., None, None]  # (..., 1, 1)
        adv_kpts, adv_matches = adv_kpts / scale, adv_matches / scale
    surrogate = adv_kpts * logp_kpts.unsqueeze(-1) + adv_matches * logp_matches
    if logp_hyps is not None:
        surrogate = surrogate + adv_kpts * logp_hyps
    return surrogate.mean(dim=(-2, -1))
