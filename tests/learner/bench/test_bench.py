"""``rfp bench`` on a tiny configuration: the report's structure and the consistency
of its figures (behaviour, not speed: no timing is asserted against a target)."""

from __future__ import annotations

import dataclasses as dc
import json
import math
import os

import numpy as np
import pytest
import torch

from common.config import load_config
from common.data import build_dataset
from common.geometry import essential_from_pose
from learner.bench.bench import BenchConfig, actor_counts, resolve
from learner.bench.parts import (
    LEARNER_STAGES,
    learner_cost,
    stats_ms,
    synthetic_correspondences,
)
from learner.cli import main as cli_main
from tests.helpers.configs import FAST

# Seconds, not minutes: random SuperPoint at 64x96, PoseLib's RANSAC, one repeat.
TINY = [
    "--estimators=poselib,opencv-magsac",
    "--correspondences=300",
    "--outlier-ratios=0.5",
    "--blackbox-repeats=2",
    "--max-actors=2",
    "--throughput-estimator=poselib",
    "--runs-per-actor=2",
    "--throughput-repeats=2",
    "--overhead-calls=3",
    "--backbones=superpoint",
    "--resolutions=64x96",
    "--learner-repeats=1",
    "--step-image-size=64x96",
    "--step-backbone=superpoint",
    "--step-batch=2",
    "--step-repeats=2",
    "--num-keypoints=150",
    "--step-estimator=poselib",
    "--step-device=cpu",
    "--torch-threads=1",
    "--no-progress",
]


def _positive(x) -> bool:
    return isinstance(x, float | int) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def report(tmp_path_factory, ray_local):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    path = cli_main(["bench", "--output", str(out), *TINY])
    assert path == out
    return json.loads(out.read_text()), out


@pytest.mark.slow
def test_report_has_every_section_and_headline(report):
    data, out = report
    for key in ("meta", "blackbox", "rollout", "learner", "step", "reference"):
        assert key in data
    for key in (
        "speedup_2_over_1",
        "ratio_vs_reference_loop",
        "ratio_vs_reference_loop_per_pair",
        "step_over_bound",
    ):
        assert _positive(data[key]), key
    assert data["meta"]["actor_counts"] == [1, 2]
    assert data["meta"]["config"]["torch_threads"] == 1
    text = out.with_suffix(".md").read_text()
    for heading in ("## 1.", "## 2.", "## 3.", "## 4.", "## 5.", "## Headline"):
        assert heading in text
    assert f"{data['speedup_2_over_1']:.2f}" in text


@pytest.mark.slow
def test_blackbox_rows_cover_the_grid_with_ordered_statistics(report):
    rows = report[0]["blackbox"]
    assert [(r["estimator"], r["correspondences"]) for r in rows] == [
        ("poselib", 300),
        ("opencv-magsac", 300),
    ]
    for r in rows:
        assert 0 < r["min_ms"] <= r["q25_ms"] <= r["median_ms"] <= r["q75_ms"]
        assert r["q75_ms"] <= r["max_ms"]
        # A 50 % outlier scene is well posed: no run may fail.
        assert r["failure_rate"] == 0.0


@pytest.mark.slow
def test_rollout_throughput_is_consistent_with_its_wall_times(report):
    ro = report[0]["rollout"]
    by_n = {r["actors"]: r for r in ro["by_actors"]}
    assert sorted(by_n) == [1, 2]
    assert ro["runs_per_set"] == 2 * 2
    for n, r in by_n.items():
        # runs / median wall time, recomputed from the raw times.
        assert r["runs_per_s"] == pytest.approx(
            ro["runs_per_set"] / np.median(r["wall_s"])
        )
        assert r["efficiency"] == pytest.approx(r["speedup"] / n)
        assert _positive(r["run_median_ms"])
        assert r["cores_used"] is None or 0 < r["cores_used"] <= n + 0.5
        if r["cores_used"] is not None:
            base = by_n[1]
            per_core = (r["runs_per_s"] / r["cores_used"]) / (
                base["runs_per_s"] / base["cores_used"]
            )
            assert r["efficiency_per_core"] == pytest.approx(per_core)
    assert by_n[1]["speedup"] == pytest.approx(1.0)
    plain = {r["processes"]: r for r in ro["plain_processes"]}
    assert sorted(plain) == [1, 2]
    for r in plain.values():
        assert len(r["wall_s"]) == len(by_n[1]["wall_s"])
        assert r["runs_per_s"] == pytest.approx(
            ro["runs_per_set"] / np.median(r["wall_s"])
        )
    assert plain[2]["speedup"] == pytest.approx(
        plain[2]["runs_per_s"] / plain[1]["runs_per_s"]
    )
    assert _positive(ro["run_median_ms"]) and ro["ray_overhead_ms_per_call"] > 0


@pytest.mark.slow
def test_learner_stages_add_up(report):
    (row,) = report[0]["learner"]
    assert (row["backbone"], row["height"], row["width"]) == ("superpoint", 64, 96)
    stages = ["forward", "keypoints", "mnn", "matches", "backward"]
    for s in stages:
        assert _positive(row[f"{s}_ms"]), s
    # One repeat: the median total is exactly the sum of its stages.
    assert row["total_ms"] == pytest.approx(sum(row[f"{s}_ms"] for s in stages))


def _reps(row, key):
    return np.array([r[key] for r in row["repetitions"]])


@pytest.mark.slow
def test_steps_sit_near_their_bound(report):
    data = report[0]
    rows = {r["arm"]: r for r in data["step"]}
    assert set(rows) == {
        "in_process_B",
        "ours_1",
        "ours_B",
        "ours_B_1actor",
        "pipelined_B",
    }
    alone = rows["in_process_B"]
    for name, r in rows.items():
        B = r["batch_size"]
        assert B == (1 if name == "ours_1" else 2)
        assert r["actors"] == (1 if name in ("in_process_B", "ours_B_1actor") else 2)
        assert len(r["repetitions"]) == 2
        for key in ("step_s", "blackbox_run_ms", "learner_s", "bound_s"):
            assert _positive(r[key]), (name, key)
        own = 9 * B * r["blackbox_run_ms"] / 1e3 / r["actors"] + r["learner_s"]
        assert r["bound_own_s"] == pytest.approx(own)
        # The bound 9 B t_bb / A + B t_L takes its parts from the in-process step
        # of each repetition (t_L per pair: its learner time over its 2 pairs).
        expected = (
            9 * B * _reps(alone, "bb") / r["actors"] + B * _reps(alone, "learner") / 2
        )
        assert r["bound_s"] == pytest.approx(float(np.median(expected)))
        assert r["per_pair_s"] == pytest.approx(r["step_s"] / B)
        assert r["backbone"] == "superpoint"
        assert r["learner_share"] == pytest.approx(r["learner_s"] / r["step_s"])
        # Micro-batches (and the pipeline) overlap the learner with the actors, so
        # a step can beat the no-overlap bound, but never its floor: the learner's
        # own time, or all runs spread over the actors.
        floor = max(
            9 * B * alone["blackbox_run_ms"] / 1e3 / r["actors"],
            alone["learner_s"] * B / 2,
        )
        assert r["step_s"] >= 0.5 * floor, name
    # Everything in sequence in-process: the step is its parts.
    assert alone["step_over_bound_own"] == pytest.approx(1.0, abs=0.1)
    assert data["learner_share"] == rows["ours_B"]["learner_share"]
    ours = rows["ours_B"]
    text = report[1].with_suffix(".md").read_text()
    # The default step's split, as the issue asks: learner and waiting.
    assert (
        f"{ours['step_s']:.2f} s, of which the learner {ours['learner_s']:.2f} s"
        in text
    )
    assert f"waiting for the actors {ours['split_s']['wait']:.2f} s" in text


@pytest.mark.slow
def test_every_headline_ratio_is_the_median_of_its_paired_repetitions(report):
    data = report[0]
    rows = {r["arm"]: r for r in data["step"]}
    ref = np.array(data["reference"]["step_times_s"])
    alone = rows["in_process_B"]
    bound = 9 * 2 * _reps(alone, "bb") / 2 + _reps(alone, "learner")
    plain = data["paired_steps"]["plain_s"]
    speedup = _reps(rows["ours_B_1actor"], "step") / _reps(rows["ours_B"], "step")
    ro = data["rollout"]
    walls = {r["actors"]: np.array(r["wall_s"]) for r in ro["by_actors"]}
    plain_walls = {r["processes"]: np.array(r["wall_s"]) for r in ro["plain_processes"]}
    # Each ratio recomputed from the raw per-repetition times of its two sides.
    expected = {
        "speedup_2_over_1": walls[1] / walls[2],
        "hardware_speedup_2_over_1": plain_walls[1] / plain_walls[2],
        "speedup_over_hardware": (walls[1] / walls[2])
        / (plain_walls[1] / plain_walls[2]),
        "ratio_vs_reference_loop": ref / _reps(rows["ours_1"], "step"),
        "ratio_vs_reference_loop_per_pair": ref / (_reps(rows["ours_B"], "step") / 2),
        "ratio_vs_reference_loop_per_pair_pipelined": ref
        / (_reps(rows["pipelined_B"], "step") / 2),
        "step_over_bound": _reps(rows["ours_B"], "step") / bound,
        "pipelined_step_over_bound": _reps(rows["pipelined_B"], "step") / bound,
        "pipelined_over_synchronous": _reps(rows["pipelined_B"], "step")
        / _reps(rows["ours_B"], "step"),
        "step_speedup_actors_over_1": speedup,
        "step_hardware_speedup_actors_over_1": np.divide(
            plain["plain_1"], plain["plain_A"]
        ),
        "step_speedup_over_ceiling": speedup
        / np.divide(plain["plain_1"], plain["plain_A"]),
        # The bound with the runs at the speed-up 2 plain processes got.
        "step_over_bound_at_ceiling": _reps(rows["ours_B"], "step")
        / (
            9 * 2 * _reps(alone, "bb") / np.divide(plain["plain_1"], plain["plain_A"])
            + _reps(alone, "learner")
        ),
        # Amdahl: the in-process step's learner time in series with the runs.
        "step_speedup_over_serial_ceiling": speedup
        / (
            (_reps(alone, "learner") + plain["plain_1"])
            / (_reps(alone, "learner") + plain["plain_A"])
        ),
    }
    ratios = data["ratios"]
    assert set(expected) <= set(ratios)
    for key, values in expected.items():
        r = ratios[key]
        assert r["ratios"] == pytest.approx(list(values)), key
        assert r["median"] == pytest.approx(float(np.median(values))), key
        assert data[key] == r["median"]
        assert r["lo"] <= r["median"] <= r["hi"], key
        assert r["repeats"] == 2
        load = r["load"]
        assert 0 <= load["min"] <= load["median"] <= load["max"]
        half = max(r["hi"] / r["median"] - 1, 1 - r["lo"] / r["median"])
        assert r["stable"] == (half <= 0.10 + 1e-12), key
    assert data["unstable"] == sorted(k for k, v in ratios.items() if not v["stable"])
    text = report[1].with_suffix(".md").read_text()
    # The markdown says which ratios are not one number here.
    assert text.count("UNSTABLE (") == len(data["unstable"])


@pytest.mark.slow
def test_reference_loop_stages_fit_in_its_step(report):
    stages = report[0]["reference"]["stages_s"]
    for s in ("forward", "keypoints", "matching", "blackbox", "backward"):
        assert _positive(stages[s]), s
    # The stage timers cover disjoint parts of the step (medians of 2 repetitions:
    # each a mean of two, so the bound holds for the sums as well).
    assert sum(stages.values()) <= max(report[0]["reference"]["step_times_s"]) * 1.001


def test_actor_counts_go_in_powers_of_two_up_to_the_cpus():
    assert actor_counts(1) == [1]
    assert actor_counts(2) == [1, 2]
    assert actor_counts(6) == [1, 2, 4, 6]
    assert actor_counts(8) == [1, 2, 4, 8]


def test_quick_mode_fills_its_preset_and_keeps_explicit_values():
    quick = resolve(BenchConfig(quick=True))
    assert quick.resolutions == ("240x320", "480x640")
    # The default training step is rfp train's: pretrained XFeat.
    assert quick.backbones == ("superpoint", "xfeat")
    assert quick.step_backbone == "xfeat" and quick.step_weights is None
    assert quick.step_batch == 2
    # Torch threads as rfp train leaves the learner beside its local actors.
    assert quick.torch_threads == max(1, os.cpu_count() - quick.max_actors)
    assert resolve(BenchConfig(torch_threads=3)).torch_threads == 3
    full = resolve(BenchConfig(learner_repeats=1))
    assert "768x1024" in full.resolutions and full.learner_repeats == 1
    with pytest.raises(ValueError, match="image size '12'"):
        resolve(BenchConfig(step_image_size="12"))
    with pytest.raises(ValueError, match="step_repeats"):
        resolve(BenchConfig(step_repeats=0))
    with pytest.raises(ValueError, match="estimators: unknown estimator 'ransac'"):
        resolve(BenchConfig(estimators=("poselib", "ransac")))
    with pytest.raises(ValueError, match="step_backbone: unknown backbone"):
        resolve(BenchConfig(step_backbone="sift"))


def test_cli_reports_bad_values_by_flag(capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["bench", "--quick", "--throughput-estimator", "ransac"])
    assert e.value.code == 2
    assert "throughput_estimator: unknown estimator 'ransac'" in capsys.readouterr().err


def test_synthetic_correspondences_inliers_fit_and_outliers_do_not():
    scene = synthetic_correspondences(400, 0.25, noise_px=0.0, seed=3)
    T = scene["T_0to1"]
    E = essential_from_pose(T[:3, :3], T[:3, 3])
    F = np.linalg.inv(scene["K1"]).T @ E @ np.linalg.inv(scene["K0"])
    x0 = np.c_[scene["kpts0"], np.ones(400)]
    x1 = np.c_[scene["kpts1"], np.ones(400)]
    lines = x0 @ F.T  # (K, 3) epipolar lines in image 1
    dist = np.abs(np.sum(lines * x1, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert np.all(dist[:100] > 10.0)  # the first 25 % are outliers
    assert np.all(dist[100:] < 1e-6)
    assert np.all((scene["kpts1"] >= 0) & (scene["kpts1"] < [1024, 768]))


def test_stats_ms_by_hand():
    s = stats_ms([0.001, 0.002, 0.003, 0.004, 0.010])
    assert s["median_ms"] == pytest.approx(3.0)
    assert s["q25_ms"] == pytest.approx(2.0) and s["q75_ms"] == pytest.approx(4.0)
    assert (s["min_ms"], s["max_ms"]) == pytest.approx((1.0, 10.0))


@pytest.mark.parametrize("replacement", [True, False])
def test_learner_cost_times_the_training_draw_scheme(replacement):
    """The learner's stages are timed under the draw scheme training uses; a tiny
    random SuperPoint's support (every pixel here) is larger than N."""
    cfg = load_config(None, FAST)
    pair = build_dataset(cfg.data, "train")[0]
    sc = dc.replace(cfg.sampling, replacement=replacement)
    (row,) = learner_cost("superpoint", torch.device("cpu"), [pair], sc, repeats=1)
    assert all(_positive(row[f"{s}_ms"]) for s in LEARNER_STAGES)
    assert row["num_mnn"] > 0
