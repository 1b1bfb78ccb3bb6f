"""What the learner keeps of a pair between drawing its samples and receiving
their black-box losses (:class:`PairSample`), and what a sample drawn without a
graph needs to be rebuilt with newer weights (:class:`Replay`); the black-box task
of one sampled match set (:func:`make_task`) and a step's sample counts
(:func:`sample_metrics`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from common.types import Pair, RolloutTask


@dataclass
class PairSample:
    """One pair's samples with their graph, waiting for the black-box losses.

    ``logp_kpts`` ``(n_X,)``, ``logp_matches`` ``(n_X, n_M)``; ``num_distinct``
    the distinct key points per image of each key-point sample; ``log_weights`` holds
    NG-RANSAC's per-run log weights ``(k,)`` (differentiable) when it is used;
    ``reward_surrogate`` the pair's ground-truth reward term under
    ``sampling.reward=matches`` (a scalar with graph; None otherwise).
    """

    pair_id: int
    logp_kpts: torch.Tensor
    logp_matches: torch.Tensor
    num_mnn: list[int]
    num_drawn: list[int]
    num_distinct: list[float] = field(default_factory=list)
    log_weights: list[torch.Tensor | None] = field(default_factory=list)
    replay: Replay | None = None
    reward_surrogate: torch.Tensor | None = None


@dataclass
class Replay:
    """What a sample drawn without a graph drew, so that :meth:`Learner.rebuild`
    can compute its log-probabilities with the weights of the step that uses it
    (``train.max_staleness = 1``: drawn one update earlier)."""

    pair: Pair
    kpt_idx: list[torch.Tensor]  # per image: flat pixel indices (S, N)
    mnn: list[tuple[torch.Tensor, torch.Tensor]]  # per key-point sample: idx0, idx1
    draws: list[torch.Tensor]  # per key-point sample: (n_M, k) into its MNN list
    # per key-point sample: NG-RANSAC's inputs m0 (K, 2), m1 (K, 2), ratio (K,)
    # (None without NG-RANSAC, which alone reads it)
    ngransac_inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]
    # per image: the support (1, H, W) the key points were drawn from (None: all)
    support: list[torch.Tensor | None]
    # reward=matches: the advantages of each image's key-point draws (S, N) and of
    # each key-point sample's match draws (n_M, k), fixed when drawn
    advantages: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None


def make_task(
    pair: Pair,
    key: tuple[int, int],
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    log_weights: torch.Tensor | None,
    seed: int,
    version: int,
) -> RolloutTask:
    """The black-box run of the matches ``kpts0``/``kpts1`` ``(K, 2)`` drawn for
    ``pair``; ``key`` is ``(pair_id, run_id)``, ``version`` the policy version that
    drew them. NG-RANSAC's ``log_weights`` ``(K,)`` travel detached, as float64."""
    return RolloutTask(
        pair_id=key[0],
        run_id=key[1],
        kpts0=kpts0.astype(np.float64),
        kpts1=kpts1.astype(np.float64),
        K0=pair.K0,
        K1=pair.K1,
        T_0to1=pair.T_0to1,
        policy_version=version,
        log_weights=(
            log_weights.detach().cpu().numpy().astype(np.float64)
            if log_weights is not None
            else None
        ),
        seed=seed,
    )


def sample_metrics(samples: list[PairSample], num_keypoints: int) -> dict[str, float]:
    """A step's means over its pairs: key points drawn and distinct per image,
    MNN matches and matches drawn per key-point sample."""

    def mean(name: str) -> float:
        return float(np.mean([np.mean(getattr(s, name)) for s in samples]))

    return {
        "train/keypoints": float(num_keypoints),
        "train/distinct_keypoints": mean("num_distinct"),
        "train/mnn": mean("num_mnn"),
        "train/matches": mean("num_drawn"),
    }
