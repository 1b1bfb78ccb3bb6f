"""``rfp headroom`` on a few real pairs: the untouched matches against ``rfp
eval``'s own records, the removed counts against the ground-truth mask, the AUCs
against an independent integral, Ray actors against this process. The removal
itself is worked out by hand in tests/common/test_evaluation.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from learner.cli import main as cli
from learner.eval.headroom import (
    NONE,
    HeadroomConfig,
    check_headroom,
    headroom_runs,
)
from learner.eval.pose import run
from tests.conftest import SHARED
from tests.learner.eval.test_pose import independent_auc_exact

TEMPLE = f"pairs:{SHARED}/data/train/temple_ring"
BASE = dict(
    features=("xfeat",),
    data=(TEMPLE,),
    max_pairs=4,
    max_image_dim=320,
    progress=False,
)


@pytest.fixture(scope="module")
def runs():
    cfg = HeadroomConfig(**BASE, drop_false=(0.5, 1.0), drop_true=(1.0,), repeats=2)
    return headroom_runs(cfg)[0]["xfeat"]


@pytest.fixture(scope="module")
def evaluated():
    """``rfp eval``'s records of the pairs, under seeds 0 and 1."""
    return [run(HeadroomConfig(**BASE, seed=s))["pairs"]["temple_ring"] for s in (0, 1)]


def _untimed(record: dict) -> dict:
    """A record without its timings, which differ run to run."""
    return {k: v for k, v in record.items() if not k.startswith("time")}


def test_untouched_matches_give_rfp_evals_records(runs, evaluated):
    for s in (0, 1):
        ours, theirs = runs[NONE][s]["temple_ring"], evaluated[s]
        assert len(ours) == len(theirs) == 4
        for a, b in zip(ours, theirs, strict=True):
            assert _untimed(a) == _untimed(b)


def test_removed_counts_follow_the_ground_truth_mask(runs):
    for s in (0, 1):
        none = runs[NONE][s]["temple_ring"]
        half = runs["false-0.5"][s]["temple_ring"]
        clean = runs["false-1"][s]["temple_ring"]
        no_true = runs["true-1"][s]["temple_ring"]
        for n, h, c, t in zip(none, half, clean, no_true, strict=True):
            false = n["matches"] - n["gt_inliers"]
            assert false > 0 and n["gt_inliers"] > 0
            assert h["gt_inliers"] == c["gt_inliers"] == n["gt_inliers"]
            assert h["matches"] == n["matches"] - round(0.5 * false)
            assert c["matches"] == n["gt_inliers"]
            assert t["gt_inliers"] == 0 and t["matches"] == false


def test_stage_writes_the_comparison_and_checks_its_flags(tmp_path, capsys, evaluated):
    out = tmp_path / "h.json"
    data = ["--features", "xfeat", "--data", TEMPLE, "--max-pairs", "4"]
    args = [*data, "--max-image-dim", "320", "--no-progress", "--resamples", "100"]
    cli(
        [
            "headroom",
            *args,
            "--drop-false",
            "1",
            "--drop-true",
            "1",
            "--repeats",
            "1",
            "--output",
            str(out),
        ]
    )
    result = json.loads(out.read_text())["headroom"]["xfeat"]
    assert set(result) == {"false-1", "true-1"}
    auc = result["false-1"]["all"]["auc"]["auc@10"]
    expected = independent_auc_exact([r["error"] for r in evaluated[0]], 10)
    assert auc["a"] == pytest.approx(expected, abs=1e-4)
    assert auc["diff"] == pytest.approx(auc["b"] - auc["a"])
    assert result["false-1"]["all"]["stats_b"]["gt_inlier_ratio"] == 1.0
    true = np.mean([r["gt_inliers"] for r in evaluated[0]])
    assert result["false-1"]["all"]["true_a"] == pytest.approx(true)
    assert result["false-1"]["all"]["true_b"] == pytest.approx(true)
    assert result["true-1"]["temple_ring"]["true_b"] == 0
    table = out.with_suffix(".md").read_text()
    assert table.count("| xfeat |") == 6  # none and two variants, each scene and all

    for bad, field in (
        (["--drop-false", "1.5"], "--drop-false"),
        (["--repeats", "0"], "--repeats"),
        (["--workers", "-1"], "--workers"),
    ):
        with pytest.raises(SystemExit) as e:
            cli(["headroom", *data, *bad, "--output", str(tmp_path / "x.json")])
        assert e.value.code == 2
        assert field in capsys.readouterr().err
    with pytest.raises(ValueError, match="--drop-true"):
        check_headroom(HeadroomConfig(**BASE, drop_true=(-0.1,)))


def test_ray_workers_give_the_same_records(runs, ray_local):
    cfg = HeadroomConfig(
        **BASE, drop_false=(0.5, 1.0), drop_true=(1.0,), repeats=2, workers=2
    )
    parallel = headroom_runs(cfg)[0]["xfeat"]

    def untimed(by_variant: dict) -> dict:
        return {
            name: [
                _untimed(r)
                for run_ in by_seed
                for records in run_.values()
                for r in records
            ]
            for name, by_seed in by_variant.items()
        }

    assert untimed(parallel) == untimed(runs)
