"""deploy/gpu-check.sh: a clear stop without CUDA, its argument checks, and its whole
path on the CPU (``--dry-run``) with the report's figures checked for consistency."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from deploy.gpu_check import BACKBONES, main, parse_args

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "gpu-check.sh"


def test_without_cuda_it_stops_at_once_and_says_why(tmp_path):
    out = tmp_path / "gpu.json"
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # no GPU, even on a GPU host
    proc = subprocess.run(
        [str(SCRIPT), "--output", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "CUDA is not available" in proc.stderr and "--dry-run" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--steps", "0"], "--steps: at least 1"),
        (["--repeats", "-1"], "--repeats: at least 1"),
        (["--workers", "0"], "--workers: at least 1"),
    ],
)
def test_bad_arguments_name_the_flag(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_dry_run_measures_every_backbone_and_a_short_training(tmp_path, ray_local):
    out = main(
        [
            "--dry-run",
            "--workers",
            "1",
            "--repeats",
            "1",
            "--output",
            str(tmp_path / "g.json"),
        ]
    )
    report = json.loads(Path(out).read_text())
    assert report["dry_run"] is True and report["gpu"] is None
    rows = report["learner"]
    assert [(r["backbone"], r["height"], r["width"]) for r in rows] == [
        (b, 64, 96) for b in BACKBONES
    ]
    stages = ("forward", "keypoints", "mnn", "matches", "backward")
    for r in rows:
        assert r["device"] == "cpu"
        # One repeat: the total is exactly its stages.
        assert r["total_ms"] == pytest.approx(sum(r[f"{s}_ms"] for s in stages))
    train = report["train"]
    assert train["steps"] == 2 and train["workers"] == 1
    assert len(train["step_times_s"]) == 2
    # The step's parts are disjoint: learner and waiting fit in the step.
    assert 0 < train["learner_s"] and 0 <= train["wait_s"]
    assert train["learner_s"] + train["wait_s"] <= train["step_s"] * 1.001
    assert train["learner_share"] == pytest.approx(train["learner_s"] / train["step_s"])
