"""The shuffled-loss control (``train.shuffle_losses``): a run trained exactly as
the real one, with each micro-batch's losses permuted among its runs before the
update. It keeps the draws, the optimiser, the learning rate and the loss values
(so the size of every update), and removes the information about which sample
earned which loss: a gain the real run shows and the control does not comes from
the reward, not from the updates' noise or size."""

from __future__ import annotations

import dataclasses

import numpy as np

from common.types import RolloutResult


def shuffle_losses(
    results: list[RolloutResult], seed: int, step: int, chunk: int
) -> list[RolloutResult]:
    """``results`` with their losses permuted by a generator of ``(seed, step,
    chunk)`` (everything else, pose errors included, stays with its run)."""
    rng = np.random.default_rng([seed, step, chunk, 0x5EED])
    order = rng.permutation(len(results))
    return [
        dataclasses.replace(r, loss=results[j].loss)
        for r, j in zip(results, order, strict=True)
    ]
