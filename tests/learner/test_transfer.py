"""The transfer ratio of ``rfp diagnose --what transfer``: hand-worked values,
unbiasedness and interval coverage on gradients of known means, and the
measurement end to end on real pairs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import load_config
from common.data import build_dataset
from learner.diagnose import DiagnoseConfig, main
from learner.measuring import measuring
from learner.snr import collect_grads
from learner.transfer import by_scene, pair_means, transfer, transfer_table
from tests.helpers.configs import FAST


def test_transfer_hand_worked():
    # Training pair means 1 and 3, held-out 2 and 4 (D = 1): mean_A . mean_B =
    # 2 * 3 = 6; ||mu_A||^2 = 4 - Var(1, 3) / 2 = 4 - 2 / 2 = 3 and
    # ||mu_B||^2 = 9 - 2 / 2 = 8; cosine 6 / sqrt(24), ratio 6 / 3.
    r = transfer(np.array([[1.0], [3.0]]), np.array([[2.0], [4.0]]), resamples=50)
    assert r["cross"]["value"] == pytest.approx(6.0)
    assert r["signal_a"]["value"] == pytest.approx(3.0)
    assert r["signal_b"]["value"] == pytest.approx(8.0)
    assert r["cos"]["value"] == pytest.approx(6.0 / np.sqrt(24.0))
    assert r["ratio"]["value"] == pytest.approx(2.0)
    # Var(1, 3) = Var(2, 4) = 2 (ddof 1).
    assert (r["noise_a"], r["noise_b"]) == pytest.approx((2.0, 2.0))


def test_pair_means_average_each_pairs_estimates():
    means = pair_means([[np.array([0.0, 2.0]), np.array([2.0, 4.0])], [[5.0, 5.0]] * 3])
    assert means == pytest.approx(np.array([[1.0, 3.0], [5.0, 5.0]]))


def _sets(rng, mu_a, mu_b, P, between=1.0, within=4.0, K=2):
    """Pair means of P pairs per set: each pair's true gradient is the set's mean
    plus a spread between pairs, each estimate adds sampling noise."""
    D = len(mu_a)
    out = []
    for mu in (mu_a, mu_b):
        true = mu + np.sqrt(between) * rng.standard_normal((P, D))
        est = true[:, None] + np.sqrt(within) * rng.standard_normal((P, K, D))
        out.append(est.mean(axis=1))
    return out


def _axis(D: int, i: int, length: float = 1.0) -> np.ndarray:
    out = np.zeros(D)
    out[i] = length
    return out


def test_estimates_are_unbiased_and_intervals_cover_known_means():
    rng = np.random.default_rng(0)
    u, v = _axis(16, 0), _axis(16, 1)
    # ||mu_A|| = 0.6, mu_B at 60 degrees to it: cross 0.6 * 0.5 * 0.5 = 0.15,
    # ||mu_A||^2 = 0.36, ||mu_B||^2 = 0.25, ratio 0.15 / 0.36.
    mu_a = 0.6 * u
    mu_b = 0.5 * (0.5 * u + np.sqrt(0.75) * v)
    truth = {"cross": 0.15, "signal_a": 0.36, "signal_b": 0.25}
    reps = [
        transfer(*_sets(rng, mu_a, mu_b, P=40), resamples=400, seed=i)
        for i in range(120)
    ]
    for key, value in truth.items():
        est = np.array([r[key]["value"] for r in reps])
        # The mean of 120 replications within 4 of its standard errors.
        assert abs(est.mean() - value) < 4 * est.std() / np.sqrt(len(est))
        covered = np.mean([r[key]["low"] <= value <= r[key]["high"] for r in reps])
        assert 0.85 <= covered <= 1.0, (key, covered)


def test_no_transfer_when_the_held_out_mean_is_orthogonal():
    rng = np.random.default_rng(1)
    mu_a, mu_b = _axis(8, 0, 2.0), _axis(8, 1, 2.0)
    r = transfer(*_sets(rng, mu_a, mu_b, P=200), resamples=500)
    assert r["ratio"]["low"] < 0.0 < r["ratio"]["high"]
    r = transfer(*_sets(rng, mu_a, mu_a, P=200), resamples=500)
    assert r["ratio"]["low"] > 0.8 and r["cos"]["low"] > 0.8


def test_by_scene_takes_each_scenes_rows_and_skips_single_pairs():
    a = np.array([[1.0], [3.0], [10.0], [-10.0], [7.0]])
    b = np.array([[2.0], [4.0]])
    out = by_scene(a, ["x", "x", "y", "y", "z"], b, ["u", "u"], resamples=20)
    assert set(out) == {"train x", "train y", "held out u"}
    assert out["train x"]["cross"]["value"] == pytest.approx(6.0)  # hand-worked
    assert out["train y"]["cross"]["value"] == pytest.approx(0.0)
    # All five training pairs (mean 2.2) against both held-out ones (mean 3).
    assert out["held out u"]["cross"]["value"] == pytest.approx(6.6)


def test_diagnose_transfer_writes_the_table_from_both_splits(tmp_path):
    # Synthetic training and validation pairs, 2 estimates each; the extra
    # group is one tensor of SuperPoint's detector head (65 biases).
    out = tmp_path / "transfer"
    overrides = (*FAST, "sampling.keypoint_samples=2", "data.synthetic_val_pairs=3")
    path = main(
        DiagnoseConfig(
            what="transfer",
            overrides=overrides,
            pairs=3,
            estimates=2,
            groups=("convPb.bias",),
            output=str(out),
        )
    )
    result = json.loads(path.read_text())
    assert len(result["pairs"]["train"]) == 3 and len(result["pairs"]["held_out"]) == 3
    assert result["pairs"]["train"] != result["pairs"]["held_out"]
    r = result["groups"]["all"]
    assert (r["pairs_a"], r["pairs_b"]) == (3, 3)
    for key in ("cross", "signal_a", "signal_b"):
        assert r[key]["low"] <= r[key]["high"]
    assert result["groups"]["convPb.bias"]["parameters"] == 65
    assert result["groups"]["convPb"]["parameters"] == 16640 + 65
    assert "| all | 3, 3 |" in (out / "transfer.md").read_text()
    table = transfer_table(result).splitlines()
    (row,) = [line for line in table if line.startswith("| all |")]
    assert row.endswith(f"| {r['noise_a']:.3g}, {r['noise_b']:.3g} |")
    # The saved pair means give the table's numbers again.
    means = np.load(out / "transfer_means.npz")
    again = transfer(means["all/train"], means["all/held_out"], resamples=10)
    assert again["cross"]["value"] == pytest.approx(r["cross"]["value"])
    assert means["convPb.bias/train"].shape == (3, 65)


def test_table_leaves_ratio_and_cosine_out_while_a_signal_is_unresolved():
    def est(v, lo, hi):
        return {"value": v, "low": lo, "high": hi}

    r = {
        "cross": est(1.0, -1.0, 3.0),
        "signal_a": est(2.0, -1.0, 5.0),
        "signal_b": est(4.0, 1.0, 7.0),
        "cos": est(0.35, -1.0, 2.0),
        "ratio": est(0.5, -1.0, 2.0),
        "pairs_a": 5,
        "pairs_b": 6,
        "noise_a": 10.0,
        "noise_b": 20.0,
    }
    row = transfer_table({"groups": {"g": r}}).splitlines()[2]
    assert row == (
        "| g | 5, 6 | not resolved | not resolved | 1 [-1, 3] | 2 [-1, 5] "
        "| 4 [1, 7] | 10, 20 |"
    )
    r["signal_a"] = est(2.0, 0.5, 5.0)
    row = transfer_table({"groups": {"g": r}}).splitlines()[2]
    assert row.startswith("| g | 5, 6 | 0.5 [-1, 2] | 0.35 [-1, 2] |")


def test_means_only_keeps_the_mean_of_the_same_estimates():
    # The same network (SuperPoint's random weights, seeded) and draws both ways.
    overrides = [*FAST, "sampling.keypoint_samples=2", "train.train_groups=[convPb]"]
    config = load_config(None, overrides)
    pairs = [build_dataset(config.data, "train")[i] for i in range(2)]
    out = []
    for means_only in (False, True):
        torch.manual_seed(0)
        with measuring(config) as (learner, blackbox):
            # convPb named again as an extra: "all" must still hold it once.
            extra = ("convPb.bias", "convPb")
            grads, _ = collect_grads(
                learner, blackbox, pairs, 2, extra, means_only=means_only
            )
        out.append(grads)
    full, means = out
    assert all(len(row) == 1 for row in means["all"])
    # Only convPb trains: "all" is its weights and biases, once.
    assert pair_means(means["all"]).shape == (2, 16640 + 65)
    for group in ("all", "convPb.bias"):
        expect = pair_means(full[group])
        assert np.abs(expect).max() > 0
        assert pair_means(means[group]) == pytest.approx(expect, rel=1e-5, abs=1e-9)


def test_pool_weights_replicates_by_their_estimates(tmp_path):
    overrides = (*FAST, "sampling.keypoint_samples=2", "data.synthetic_val_pairs=3")
    folders = []
    for seed, estimates in ((0, 2), (1, 1)):
        folders.append(str(tmp_path / f"seed{seed}"))
        main(
            DiagnoseConfig(
                what="transfer",
                overrides=(*overrides, f"train.seed={seed}"),
                pairs=3,
                estimates=estimates,
                output=folders[-1],
            )
        )
    out = tmp_path / "pooled"
    path = main(DiagnoseConfig(what="transfer", pool=tuple(folders), output=str(out)))
    result = json.loads(path.read_text())
    assert result["estimates"] == 3 and result["pooled_from"] == folders
    m0, m1 = (np.load(f"{f}/transfer_means.npz") for f in folders)
    pooled = np.load(out / "transfer_means.npz")
    for key in ("all/train", "all/held_out"):
        np.testing.assert_allclose(pooled[key], (2 * m0[key] + m1[key]) / 3)
    again = transfer(pooled["all/train"], pooled["all/held_out"], resamples=10)
    assert result["groups"]["all"]["cross"]["value"] == pytest.approx(
        again["cross"]["value"]
    )
    with pytest.raises(ValueError, match="the same draws as"):
        main(DiagnoseConfig(what="transfer", pool=(folders[0],) * 2, output=str(out)))
    old = json.loads(Path(folders[1], "transfer.json").read_text())
    del old["estimates"]
    Path(folders[1], "transfer.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"seed1/transfer.json: estimates: missing"):
        main(DiagnoseConfig(what="transfer", pool=tuple(folders), output=str(out)))
    with pytest.raises(ValueError, match="--pool: only with --what transfer"):
        main(DiagnoseConfig(what="snr", pool=tuple(folders), output=str(out)))
