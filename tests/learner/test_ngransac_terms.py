"""NG-RANSAC's terms in the learner: which runs get a log weight and a pool term."""

import numpy as np
import torch

from common.models.ngransac import NGRansacNet
from common.types import Pair, RolloutResult
from learner import ngransac_terms


def _pair() -> Pair:
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    img = np.zeros((80, 100, 3), np.uint8)
    return Pair(img, img, K, K, np.eye(4))


def _run(counts) -> RolloutResult:
    return RolloutResult(0, 0, 1.0, 0, 0, False, "", 0, np.zeros(0), 0.0, 0, counts)


def test_log_weights_need_a_net_and_two_draws():
    pair, rng = _pair(), np.random.default_rng(0)
    m0, m1 = rng.uniform(0, 80, (6, 2)), rng.uniform(0, 80, (6, 2))
    ratio = rng.uniform(0.5, 1, 6)
    draws = np.array([[0, 2, 4], [1, 3, 5]])
    net = NGRansacNet(blocks=1)
    assert ngransac_terms.log_weights(None, pair, m0, m1, ratio, draws, True) is None
    one = draws[:, :1]
    assert ngransac_terms.log_weights(net, pair, m0, m1, ratio, one, True) is None
    lw = ngransac_terms.log_weights(net, pair, m0, m1, ratio, draws, False)
    assert lw.shape == (2, 3) and not net.training


def test_pool_term_is_counts_times_weights_and_zero_without_them():
    lw = torch.tensor([[-1.0, -2.0, -0.5], [-0.1, -0.2, -0.3]])
    runs = [_run(np.array([2, 0, 1])), _run(None), _run(np.array([1, 1]))]
    out = ngransac_terms.hypothesis_log_probs(
        [lw[0], None, lw[1], lw[1]],
        [runs[0], runs[0], runs[1], runs[2]],
        (2, 2),
        torch.device("cpu"),
    )
    # Run 0: 2 x -1 + 1 x -0.5; no weights; no counts; counts of the wrong length.
    assert torch.allclose(out, torch.tensor([[-2.5, 0.0], [0.0, 0.0]]))
