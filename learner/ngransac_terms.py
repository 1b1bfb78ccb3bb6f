"""NG-RANSAC's sampled quantities as seen by the learner: the log weights of one
key-point sample's runs and the log-probability of each run's hypothesis pool."""

from __future__ import annotations

import numpy as np
import torch

from common.geometry import normalize_points
from common.guided_ransac import hypothesis_pool_log_prob
from common.models.ngransac import ngransac_inputs
from common.types import Pair, RolloutResult


def log_weights(
    net: torch.nn.Module | None,
    pair: Pair,
    m0: np.ndarray,
    m1: np.ndarray,
    ratio: np.ndarray | None,
    draws: np.ndarray,
    train: bool,
) -> torch.Tensor | None:
    """NG-RANSAC log weights ``(n_M, k)`` for one key-point sample's runs, one
    batched forward (all its runs have the same k); None without NG-RANSAC.

    Args:
        net: the NG-RANSAC network (None: not used).
        m0, m1: the MNN list's pixels ``(K, 2)``; ``ratio`` ``(K,)`` its ratios.
        draws: ``(n_M, k)`` indices into the list.
        train: the network's mode (train while its optimiser runs).

    Also None for k < 2, which the network's instance norm cannot take: such a
    run samples uniformly and fails on the count anyway (5 are needed).
    """
    if net is None or draws.shape[1] < 2:
        return None
    p0 = normalize_points(m0, pair.K0)[draws]  # (n_M, k, 2)
    p1 = normalize_points(m1, pair.K1)[draws]
    r = ratio[draws]  # (n_M, k)
    device = next(net.parameters()).device
    inputs = ngransac_inputs(p0, p1, r).to(device)  # (n_M, 5, k, 1)
    net.train(train)
    return net(inputs)  # (n_M, k)


def hypothesis_log_probs(
    weights: list[torch.Tensor | None],
    runs: list[RolloutResult],
    shape: tuple[int, int],
    device: torch.device,
) -> torch.Tensor:
    """``(n_X, n_M)`` log-probability of each run's hypothesis pool under its log
    weights; 0 for a run without weights or counts (nothing to credit)."""
    values = []
    for lw, r in zip(weights, runs, strict=True):
        if lw is None or r.counts is None or len(r.counts) != len(lw):
            values.append(torch.zeros((), device=device))
            continue
        # The numpy counts go in as they are: hypothesis_pool_log_prob moves them
        # to lw's device (np.asarray of a CUDA tensor would raise).
        values.append(hypothesis_pool_log_prob(lw, r.counts))
    return torch.stack(values).view(*shape)
