"""The training stage end to end: run directory, resume, bad pairs, CLI, Ray mode."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from common.config import load_config
from learner import train
from learner.cli import main as cli_main
from tests.conftest import SHARED
from tests.helpers.configs import FAST

ROOT = Path(__file__).resolve().parents[2]


def _config(tmp_path: Path, *extra: str, name: str = "run"):
    return load_config(None, [*FAST, f"run_dir={tmp_path / name}", *extra])


def _lines(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_run_directory_contents(tmp_path):
    run_dir = train.main(
        _config(
            tmp_path, "train.iterations=3", "train.val_every=3", "train.batch_size=2"
        )
    )
    assert (run_dir / "config.yaml").is_file()
    assert load_config(run_dir / "config.yaml").train.iterations == 3
    lines = _lines(run_dir)
    steps = [x["step"] for x in lines if "train/loss_mean" in x]
    assert steps == [1, 2, 3]
    first = next(x for x in lines if "train/loss_mean" in x)
    for key in (
        "train/loss_q50",
        "train/failure_rate",
        "train/keypoints",
        "train/matches",
        "system/step_time",
        "rollout/staleness_max",
    ):
        assert key in first, key
    # With replacement (the default) a pixel can come twice: at most the draws.
    assert 0 < first["train/distinct_keypoints"] <= first["train/keypoints"]
    # 2 pairs x 9 runs per step.
    assert first["rollout/runs"] == 18
    assert first["rollout/staleness_max"] == 0
    evals = [x for x in lines if "eval/auc@10" in x]
    assert evals and evals[0]["eval/version"] == 3
    state = torch.load(run_dir / train.CHECKPOINT, weights_only=False)
    assert state["learner"]["step"] == 3
    assert (run_dir / "weights" / "superpoint.pth").is_file()
    with pytest.raises(FileExistsError, match="--resume"):
        train.main(_config(tmp_path, "train.iterations=3"))


def _weights(run_dir: Path) -> dict:
    return torch.load(run_dir / "weights" / "superpoint.pth", weights_only=True)


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    """4 steps straight == 2 steps, stop, resume to 4: same weights, same metrics."""
    straight = train.main(_config(tmp_path, "train.iterations=4", name="straight"))
    split = train.main(_config(tmp_path, "train.iterations=2", name="split"))
    state = torch.load(split / train.CHECKPOINT, weights_only=False)
    assert state["learner"]["step"] == 2
    # Resume as the CLI does: the run's own config.yaml, then the new iterations.
    cfg = load_config(split / "config.yaml", ["train.iterations=4"])
    train.main(cfg, resume=True)
    a, b = _weights(straight), _weights(split)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la = [x["train/loss_mean"] for x in _lines(straight)]
    lb = [x["train/loss_mean"] for x in _lines(split)]
    assert la == lb
    assert [x["step"] for x in _lines(split)] == [1, 2, 3, 4]
    final = torch.load(split / train.CHECKPOINT, weights_only=False)["learner"]
    assert final["opt_features"]["state"][0]["step"].item() == 4


def test_resume_drops_metrics_logged_after_the_checkpoint(tmp_path):
    run_dir = train.main(
        _config(tmp_path, "train.iterations=3", "train.checkpoint_every=2")
    )
    # Pretend the job was killed after step 3 was logged but before its checkpoint.
    state = torch.load(run_dir / train.CHECKPOINT, weights_only=False)
    state["learner"]["step"] = 2
    state["learner"]["policy_version"] = 2
    torch.save(state, run_dir / train.CHECKPOINT)
    train.main(load_config(run_dir / "config.yaml"), resume=True)
    assert [x["step"] for x in _lines(run_dir)] == [1, 2, 3]


def test_bad_pair_is_skipped_and_counted(tmp_path):
    src = SHARED / "data" / "tum_fr3_office"
    data = tmp_path / "tum"
    (data / "images").mkdir(parents=True)
    lines = (src / "pairs_with_gt.txt").read_text().splitlines()[:3]
    for line in lines:
        for name in line.split()[:2]:
            shutil.copy(src / "images" / name, data / "images" / name)
    # An image used by exactly one of the pairs is gone: that pair is skipped, the
    # others train.
    names = [n for line in lines for n in line.split()[:2]]
    (data / "images" / next(n for n in names if names.count(n) == 1)).unlink()
    (data / "pairs_with_gt.txt").write_text("\n".join(lines) + "\n")
    cfg = _config(
        tmp_path,
        "data.source=pairs",
        f"data.path={data}",
        "data.max_image_dim=96",
        "train.iterations=3",
    )
    run_dir = train.main(cfg)
    lines_out = _lines(run_dir)
    assert len(lines_out) == 3
    assert lines_out[-1]["train/skipped_pairs"] >= 1
    assert all(x["rollout/runs"] == 9 for x in lines_out)


def test_cli_errors_and_help(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["train", "--set", "train.nope=1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown config key train.nope" in err and "train.iterations" in err
    with pytest.raises(SystemExit) as e:
        cli_main(["train", "--resume", str(tmp_path / "missing")])
    assert e.value.code == 2
    assert "config.yaml" in capsys.readouterr().err
    out = subprocess.run(
        [sys.executable, "-m", "learner", "train", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0
    assert "--resume" in out.stdout and "train.lr_features" in out.stdout


def test_cli_train_runs_with_flags(tmp_path):
    run_dir = cli_main(
        [
            "train",
            "--iterations",
            "2",
            "--run-dir",
            str(tmp_path / "cli"),
            "--wandb",
            "disabled",
            "--workers",
            "0",
            "--seed",
            "3",
            *[a for kv in FAST for a in ("--set", kv)],
        ]
    )
    cfg = load_config(Path(run_dir) / "config.yaml")
    assert cfg.train.iterations == 2 and cfg.train.seed == 3
    assert cfg.wandb.mode == "disabled"


@pytest.mark.slow
@pytest.mark.parametrize("staleness", [0, 1])
def test_distributed_run_with_two_actors(tmp_path, ray_local, staleness):
    run_dir = train.main(
        _config(
            tmp_path,
            "train.workers=2",
            "train.iterations=3",
            "train.val_every=3",
            "train.checkpoint_every=3",
            "train.batch_size=2",
            f"train.max_staleness={staleness}",
        )
    )
    lines = _lines(run_dir)
    steps = [x for x in lines if "train/loss_mean" in x]
    assert [x["step"] for x in steps] == [1, 2, 3]
    assert all(x["rollout/runs"] == 18 for x in steps)
    # Pipelined: steps 2 and 3 were sampled while the step before ran.
    expected = [0, 1, 1] if staleness else [0, 0, 0]
    assert [x["rollout/staleness_max"] for x in steps] == expected
    assert all(x["rollout/actor_restarts"] == 0 for x in steps)
    evals = [x for x in lines if "eval/auc@10" in x]
    assert evals and evals[-1]["eval/version"] == 3
    assert ray_local.is_initialized()  # the session's instance was reused, not stopped


def test_installed_rfp_script_exits_zero(tmp_path):
    """The console script returns status 0 on success (a returned path must not
    reach sys.exit, which would print it and exit 1)."""
    rfp = Path(sys.executable).with_name("rfp")
    assert rfp.exists(), "the project is not installed (pip install -e .)"
    args = [a for kv in FAST for a in ("--set", kv)]
    out = subprocess.run(
        [
            str(rfp),
            "train",
            "--iterations",
            "1",
            "--wandb",
            "disabled",
            "--run-dir",
            str(tmp_path / "script"),
            *args,
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "script" / "checkpoints" / "last.pt").is_file()


def _denormals_flushed() -> bool:
    # 1e-40 is below float32's smallest normal number (1.2e-38).
    return float(torch.tensor(1e-40) * 1.0) == 0.0


def test_training_leaves_the_process_thread_settings_alone(tmp_path):
    """In-process validation must not pin the learner's process to one thread (its
    worker used to), and the denormal flush is on only while training."""
    threads = max(2, torch.get_num_threads())
    torch.set_num_threads(threads)
    seen = {}
    original = train._loop

    def spy(*args, **kwargs):
        seen["flushed"] = _denormals_flushed()
        original(*args, **kwargs)
        seen["threads"] = torch.get_num_threads()

    train._loop = spy
    try:
        train.main(_config(tmp_path, "train.iterations=2", "train.val_every=1"))
    finally:
        train._loop = original
    assert seen == {"flushed": True, "threads": threads}
    assert torch.get_num_threads() == threads
    assert not _denormals_flushed()
