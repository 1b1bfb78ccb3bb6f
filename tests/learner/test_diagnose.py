"""``rfp diagnose --what snr``'s per-pair noise: which pairs and scenes the
gradient's noise comes from."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_config
from common.data import build_dataset
from learner.diagnose import measure_snr, scene_table
from learner.snr import snr_from_samples
from tests.helpers.configs import FAST


def test_within_per_pair_is_each_pairs_trace_hand_worked():
    # Variances (ddof 1) of [0, 2] and [4, 8]: 2 and 8; within is their mean.
    r = snr_from_samples([[np.array([0.0]), np.array([2.0])], [[4.0], [8.0]]])
    assert r["within_per_pair"] == pytest.approx([2.0, 8.0])
    assert r["within"] == pytest.approx(5.0)


def test_scene_table_sums_the_noise_per_scene_hand_worked():
    result = {
        "pairs": ["fox/0001-0046", "fox/0001-0008", "castle_p30/0000-0002"],
        "per_pair": [
            {"noise": 900.0, "loss_mean": 40.0, "loss_std": 12.0},
            {"noise": 60.0, "loss_mean": 2.0, "loss_std": 0.5},
            {"noise": 40.0, "loss_mean": 1.0, "loss_std": 0.25},
        ],
    }
    rows = scene_table(result).splitlines()[2:]
    # fox: 2 pairs, mean loss 21, mean spread 6.25, mean noise 480, 960 of 1000.
    assert rows == [
        "| fox | 2 | 21.00 | 6.25 | 480 | 0.96 |",
        "| castle_p30 | 1 | 1.00 | 0.25 | 40 | 0.04 |",
    ]


def test_measure_snr_reports_each_pairs_noise_and_run_losses():
    config = load_config(None, [*FAST, "sampling.keypoint_samples=2"])
    dataset = build_dataset(config.data, "train")
    pairs = [dataset[i] for i in range(3)]
    result = measure_snr(config, pairs, estimates=2)
    per_pair = result["per_pair"]
    assert len(per_pair) == 3
    noise = [r["noise"] for r in per_pair]
    assert np.mean(noise) == pytest.approx(result["groups"]["all"]["within"])
    for r in per_pair:
        # 2 estimates x 2 key-point samples x n_M match samples, every run's loss.
        assert r["runs"] == 2 * 2 * config.sampling.match_samples
        assert r["noise"] >= 0 and r["loss_std"] >= 0
        assert 0 <= r["loss_mean"] <= np.sqrt(25 * 75)  # the loss's clamp
