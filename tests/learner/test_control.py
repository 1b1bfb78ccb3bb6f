"""The shuffled-loss control permutes losses and nothing else."""

from __future__ import annotations

import numpy as np

from common.types import RolloutResult
from learner.control import shuffle_losses


def _result(i: int) -> RolloutResult:
    return RolloutResult(
        pair_id=0,
        run_id=i,
        loss=float(i * i),
        err_R=float(i),
        err_t=float(i),
        failed=False,
        reason="",
        num_inliers=i,
        inliers=np.zeros(3, bool),
        gt_inlier_ratio=0.5,
        policy_version=0,
    )


def test_losses_are_permuted_and_the_rest_stays():
    results = [_result(i) for i in range(9)]
    out = shuffle_losses(results, seed=0, step=3, chunk=0)
    assert sorted(r.loss for r in out) == sorted(r.loss for r in results)
    assert [r.loss for r in out] != [r.loss for r in results]
    assert [(r.run_id, r.err_R) for r in out] == [(r.run_id, r.err_R) for r in results]
    again = shuffle_losses(results, seed=0, step=3, chunk=0)
    assert [r.loss for r in again] == [r.loss for r in out]
    other = shuffle_losses(results, seed=0, step=4, chunk=0)
    assert [r.loss for r in other] != [r.loss for r in out]
