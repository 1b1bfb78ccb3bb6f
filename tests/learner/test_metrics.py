"""The logged names and values of a step's runs and of a validation, against
hand-worked examples."""

from __future__ import annotations

import math

import numpy as np

from learner.metrics import flat_metrics, plain, step_metrics
from tests.helpers.scenes import result


def test_step_metrics_hand_computed():
    runs = [result(1.0, 2.0), result(3.0, 180.0, True, "no-model: none")]
    runs[0].inliers, runs[0].num_inliers = np.ones(40, bool), 10  # 10 of 40
    runs[1].inliers, runs[1].num_inliers = np.zeros(0, bool), 0  # none at all
    runs[1].gt_inlier_ratio, runs[1].time_s = 0.25, 0.3
    m = step_metrics(runs)
    assert m["rollout/runs"] == 2.0
    assert m["rollout/failures/no-model"] == 1.0
    assert math.isclose(m["rollout/inlier_ratio"], (10 / 40 + 0 / 1) / 2)
    assert math.isclose(m["rollout/gt_inlier_ratio"], (0.5 + 0.25) / 2)
    assert math.isclose(m["rollout/blackbox_time_mean"], (0.1 + 0.3) / 2)
    assert m["train/loss_mean"] == 2.0 and m["train/failure_rate"] == 0.5
    assert m["train/err_mean"] == (2.0 + 180.0) / 2  # max(e_R, e_t) per run
    assert "train/runs" not in m and "train/failure_reasons" not in m
    assert all(k.split("/")[0] in ("train", "rollout") for k in m)


def test_flat_metrics_names_every_scalar_of_a_validation():
    part = {
        "pairs": 4,
        "failures": 1,
        "auc": {"5": 0.1, "10": 0.2},
        "auc_yi": {"5": 0.3},
        "stats": {"matches": 50.0},
    }
    summary = {**part, "version": 7, "ngransac_version": -1}
    assert flat_metrics(summary) == {
        "eval/version": 7.0,
        "eval/pairs": 4,
        "eval/failures": 1.0,
        "eval/auc@5": 0.1,
        "eval/auc@10": 0.2,
        "eval/auc_yi@5": 0.3,
        "eval/matches": 50.0,
    }
    guided = flat_metrics({**summary, "ngransac_version": 7, "uniform": part})
    assert guided["eval/ngransac_version"] == 7.0
    assert guided["eval/uniform/auc@10"] == 0.2 and len(guided) == 3 + 2 * 5


def test_plain_gives_python_floats():
    out = plain({"a": np.float32(0.5), "b": 3})
    assert out == {"a": 0.5, "b": 3.0}
    assert all(type(v) is float for v in out.values())
