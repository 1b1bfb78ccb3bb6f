"""The reward's variance components of ``rfp diagnose --what reward``: a
hand-worked set, unbiasedness on a simulated nested model against its known
variances and a second estimator, and the measurement end to end on pairs whose
repeat 0 must be training's own runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.config import load_config
from common.data import build_dataset
from learner.diagnose import DiagnoseConfig, main, spread_pairs
from learner.measuring import measuring
from learner.reward_noise import (
    measure,
    paired_ratios,
    pooled,
    repeat_seed,
    variance_components,
)
from tests.helpers.configs import FAST


def test_components_hand_worked():
    # Two key-point samples x two match samples x two RANSAC runs. Cells (mean,
    # var): (2, 2), (2, 0), (4, 0), (7, 2), so RANSAC 1; match means' variances
    # 0 and 4.5 -> 2.25 - 1/2 = 1.75; key-point means 2 and 5.5 -> 6.125 - 2.25/2.
    L = np.array([[[1, 3], [2, 2]], [[4, 4], [6, 8]]], float)[None]
    c = variance_components(L)
    assert c["ransac"][0] == pytest.approx(1.0)
    assert c["matches"][0] == pytest.approx(1.75)
    assert c["keypoints"][0] == pytest.approx(5.0)
    assert c["kpt_mean"][0] == pytest.approx(5.0 + (1.75 + 1.0) / 2)


def test_components_are_unbiased_on_a_simulated_nested_model():
    rng = np.random.default_rng(3)
    P, X, M, R = 4000, 3, 2, 2
    sa2, sb2, se2 = 4.0, 1.0, 9.0
    a = rng.normal(0, np.sqrt(sa2), (P, X, 1, 1))
    b = rng.normal(0, np.sqrt(sb2), (P, X, M, 1))
    e = rng.normal(0, np.sqrt(se2), (P, X, M, R))
    L = 10.0 + a + b + e
    c = variance_components(L)
    for key, truth in (("keypoints", sa2), ("matches", sb2), ("ransac", se2)):
        se = c[key].std(ddof=1) / np.sqrt(P)
        assert abs(c[key].mean() - truth) < 4 * se, key
    # A second estimator of the key-point term's variance: the spread of the
    # key-point samples' means of their M runs under a single RANSAC seed.
    direct = L[..., 0].mean(axis=2).var(axis=1, ddof=1)
    truth = sa2 + (sb2 + se2) / M
    assert c["kpt_mean"].mean() == pytest.approx(truth, rel=0.05)
    assert direct.mean() == pytest.approx(truth, rel=0.05)


def test_pooled_shares_and_ransacs_part_of_the_key_point_term():
    comp = {
        "keypoints": np.array([1.0, 3.0]),
        "matches": np.array([2.0, 2.0]),
        "ransac": np.array([5.0, 7.0]),
        "kpt_mean": np.array([4.0, 6.0]),
    }
    r = pooled(comp, M=2, resamples=200)
    assert r["total"]["value"] == pytest.approx(10.0)
    assert r["share_ransac"]["value"] == pytest.approx(0.6)
    shares = [r[f"share_{k}"]["value"] for k in ("keypoints", "matches", "ransac")]
    assert sum(shares) == pytest.approx(1.0)
    assert r["ransac_in_kpt_mean"]["value"] == pytest.approx(3.0 / 5.0)
    for v in r.values():
        assert v["low"] <= v["value"] <= v["high"]


def _rows(names, **cols):
    return [
        {"pair": n, **{k: float(v[i]) for k, v in cols.items()}}
        for i, n in enumerate(names)
    ]


def test_paired_ratios_resample_a_pairs_two_rows_together():
    names = ["s/0-1", "s/1-2", "t/0-1"]
    a = _rows(
        names,
        keypoints=[1, 2, 3],
        matches=[1, 1, 1],
        ransac=[1, 3, 8],
        kpt_mean=[2, 2, 2],
    )
    b = _rows(
        names,
        keypoints=[2, 4, 6],
        matches=[3, 0, 0],
        ransac=[1, 3, 8],
        kpt_mean=[1, 1, 1],
    )
    r = paired_ratios(a, b, resamples=300)
    # b = 2a pair by pair: every resample gives 2 exactly.
    assert (r["keypoints"]["value"], r["keypoints"]["low"], r["keypoints"]["high"]) == (
        2.0,
        2.0,
        2.0,
    )
    assert r["ransac"]["value"] == 1.0 and r["kpt_mean"]["value"] == 0.5
    assert r["matches"]["value"] == pytest.approx(1.0)
    assert r["matches"]["low"] < 1.0 < r["matches"]["high"]


def test_paired_ratios_refuse_other_pairs_and_name_the_file():
    a = _rows(
        ["s/0-1", "s/1-2"],
        keypoints=[1, 1],
        matches=[1, 1],
        ransac=[1, 1],
        kpt_mean=[1, 1],
    )
    b = _rows(
        ["s/0-1", "s/2-3"],
        keypoints=[1, 1],
        matches=[1, 1],
        ransac=[1, 1],
        kpt_mean=[1, 1],
    )
    with pytest.raises(ValueError, match=r"ref/reward.json: per_pair: .*s/1-2"):
        paired_ratios(a, b, "ref/reward.json")


def test_repeat_zero_keeps_trainings_seed_and_the_others_differ():
    seeds = [repeat_seed(12345, r) for r in range(5)]
    assert seeds[0] == 12345 and len(set(seeds)) == 5


def test_variance_components_need_two_of_each_level():
    with pytest.raises(ValueError, match="X, M, R >= 2"):
        variance_components(np.zeros((3, 2, 2, 1)))


def test_repeat_zero_is_trainings_run_and_the_cap_holds(tmp_path):
    overrides = (*FAST, "sampling.keypoint_samples=2", "sampling.loss_cap=30")
    config = load_config(None, overrides)
    pairs = spread_pairs(build_dataset(config.data, "train"), 2)
    torch.manual_seed(0)
    m = measure(config, pairs, estimates=1, repeats=3, first_step=5)
    got = m["losses"]
    assert got.shape == (2, 2, config.sampling.match_samples, 3)
    assert got.max() <= 30.0 and max(m["err_R"].max(), m["err_t"].max()) <= 30.0
    # Training's own runs of the same steps (their order and draws; these easy
    # pairs give every RANSAC seed one loss, so the seed is repeat_seed's test).
    # A learner and black box of their own (the measurement's set-up; the
    # drawing, ordering and capping below are this test's).
    torch.manual_seed(0)
    with measuring(config) as (learner, box):
        for p, pair in enumerate(pairs):
            _, tasks = learner.sample([pair], [0], graph=False, step=5 + p)
            results = sorted(box.run(tasks), key=lambda r: r.run_id)
            for key, name in (
                ("losses", "loss"),
                ("err_R", "err_R"),
                ("err_t", "err_t"),
            ):
                want = np.minimum([getattr(r, name) for r in results], 30.0)
                np.testing.assert_allclose(m[key][p, :, :, 0].reshape(-1), want)


def _reward(out, **kw):
    """``rfp diagnose --what reward`` on 3 synthetic pairs (2 of a split's
    key-point samples, 2 repeats), into ``out``."""
    kw = {"pairs": 3, **kw}
    return main(
        DiagnoseConfig(
            what="reward",
            overrides=(*FAST, "sampling.keypoint_samples=2"),
            estimates=1,
            repeats=2,
            output=str(out),
            **kw,
        )
    )


def test_diagnose_reward_writes_the_table(tmp_path):
    out = tmp_path / "reward"
    path = _reward(out)
    result = json.loads(path.read_text())
    split = result["splits"]["train"]
    assert split["pairs"] == 3 and len(split["per_pair"]) == 3
    mean = np.mean([row["ransac"] for row in split["per_pair"]])
    assert split["pooled"]["ransac"]["value"] == pytest.approx(mean)
    table = (out / "reward.md").read_text()
    assert "| train | 3 |" in table and "| train, translation error | 3 |" in table
    assert set(split["errors"]) == {"rotation", "translation"}
    # The same setting again, against the first: the same draws and seeds, so
    # every pair's components are equal and the ratios 1.
    again = _reward(tmp_path / "again", against=str(path))
    ratio = json.loads(again.read_text())["splits"]["train"]["against"]
    assert ratio["kpt_mean"]["value"] == pytest.approx(1.0)
    assert ratio["path"] == str(path)
    assert "train: ratio to" in (tmp_path / "again" / "reward.md").read_text()
    with pytest.raises(ValueError, match="splits: no 'val' split"):
        _reward(tmp_path / "val", split="val", pairs=2, against=str(path))
