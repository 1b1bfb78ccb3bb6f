"""Storage faults: a run directory that cannot be made or written fails before
Ray starts, naming it; a checkpoint write that fails midway (a full disk: a small
tmpfs) leaves the previous checkpoint loadable and stops with a clear message; a
truncated or foreign checkpoint given to --resume is rejected, naming the file.

The tests run as root here, where permission bits do not stop writes: the full
and the read-only file systems are real tmpfs mounts in a private mount
namespace (``unshare -rm``), which vanish with the command."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from common.config import load_config
from learner import train
from learner.checkpoint import CheckpointError, read_checkpoint
from tests.helpers.configs import FAST

ROOT = Path(__file__).resolve().parents[2]
ARGS = [a for kv in FAST for a in ("--set", kv)] + ["--wandb", "disabled"]


def _cli(args: list[str], env: dict | None = None, prefix: str = ""):
    cmd = " ".join(
        [sys.executable, "-m", "learner", "train", *(f"'{a}'" for a in args)]
    )
    return subprocess.run(
        ["sh", "-c", prefix + cmd],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


def _can_unshare() -> bool:
    if shutil.which("unshare") is None:
        return False
    out = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"],
        capture_output=True,
    )
    return out.returncode == 0


needs_unshare = pytest.mark.skipif(
    not _can_unshare(), reason="needs unshare -rm (user and mount namespaces)"
)


def _tmpfs(mnt: Path, options: str) -> str:
    """A shell prefix mounting a tmpfs with ``options`` on ``mnt`` (private to the
    command's mount namespace)."""
    return f"mount -t tmpfs -o {options} tmpfs {mnt} && "


def test_uncreatable_run_dir_fails_before_ray_naming_it(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    temp = tmp_path / "tmp"
    temp.mkdir()
    # TMPDIR: a local Ray instance would leave its rfp-ray-* folder there.
    env = dict(os.environ, TMPDIR=str(temp))
    out = _cli([*ARGS, "--workers", "2", "--run-dir", str(blocker / "run")], env)
    assert out.returncode == 3, out.stderr
    assert f"run directory {blocker / 'run'}: cannot write there" in out.stderr
    assert "Not a directory" in out.stderr
    assert not list(temp.iterdir()), "Ray was started"


@needs_unshare
def test_read_only_run_dir_fails_before_ray_naming_it(tmp_path):
    mnt = tmp_path / "ro"
    mnt.mkdir()
    temp = tmp_path / "tmp"
    temp.mkdir()
    env = dict(os.environ, TMPDIR=str(temp))
    prefix = "unshare -rm sh -c '" + _tmpfs(mnt, "ro,size=1m").replace("'", "")
    cmd = [*ARGS, "--workers", "2", "--run-dir", str(mnt / "run")]
    inner = " ".join([sys.executable, "-m", "learner", "train", *cmd])
    out = subprocess.run(
        ["sh", "-c", prefix + inner + "'"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 3, out.stderr
    assert f"run directory {mnt / 'run'}: cannot write there" in out.stderr
    assert "Read-only file system" in out.stderr
    assert not list(temp.iterdir()), "Ray was started"


@needs_unshare
def test_full_disk_at_a_checkpoint_keeps_the_previous_one(tmp_path):
    # The size of this run's checkpoint, measured: the tmpfs holds one and a
    # half, so the first checkpoint fits and the second's write fails midway.
    probe = train.main(
        load_config(
            None, [*FAST, f"run_dir={tmp_path / 'probe'}", "train.iterations=2"]
        )
    )
    size = (probe / "checkpoints" / "last.pt").stat().st_size
    mnt = tmp_path / "small"
    mnt.mkdir()
    run, out_dir = mnt / "run", tmp_path / "copied"
    args = " ".join([*ARGS, "--iterations", "6", "--run-dir", str(run)])
    script = (
        f"{_tmpfs(mnt, f'size={size * 3 // 2 + 65536}')}"
        f"{sys.executable} -m learner train {args}; echo rc=$?; "
        f"ls {run / 'checkpoints'}; cp -r {run} {out_dir}"
    )
    out = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "rc=3" in out.stdout, out.stdout + out.stderr
    ckpt = run / "checkpoints" / "last.pt"
    assert f"{ckpt}: writing the checkpoint failed: " in out.stderr
    assert "No space left on device" in out.stderr, out.stderr
    assert "stopped at step 4; the checkpoint of step 2" in out.stderr
    assert f"rfp train --resume {run}" in out.stderr
    # No half-written file beside it, and the previous checkpoint loads.
    assert sorted(p.name for p in (out_dir / "checkpoints").iterdir()) == ["last.pt"]
    state = read_checkpoint(out_dir / "checkpoints" / "last.pt")
    assert state["learner"]["step"] == 2


def _two_steps(tmp_path, name="run"):
    cfg = load_config(None, [*FAST, f"run_dir={tmp_path / name}", "train.iterations=2"])
    return cfg, train.main(cfg)


def test_truncated_and_foreign_checkpoints_are_rejected_naming_the_file(tmp_path):
    cfg, run_dir = _two_steps(tmp_path)
    ckpt = run_dir / "checkpoints" / "last.pt"
    good = ckpt.read_bytes()
    resume = load_config(run_dir / "config.yaml", ["train.iterations=4"])

    ckpt.write_bytes(good[: len(good) // 2])  # truncated by a crash or a copy
    with pytest.raises(CheckpointError) as e:
        train.main(resume, resume=True)
    assert str(e.value).startswith(f"{ckpt}: not a readable checkpoint")

    # Foreign: the exported weights, a pickle of some other program, and a
    # checkpoint of another model.
    shutil.copy(run_dir / "weights" / "superpoint.pth", ckpt)
    with pytest.raises(CheckpointError) as e:
        train.main(resume, resume=True)
    assert str(e.value).startswith(f"{ckpt}: not a checkpoint of rfp train")
    assert "learner" in str(e.value)

    torch.save({"learner": Path("x")}, ckpt)  # an object torch will not unpickle
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        train.main(resume, resume=True)

    state = torch.load(io.BytesIO(good), weights_only=True)
    state["config"]["model"]["backbone"] = "disk"
    torch.save(state, ckpt)
    with pytest.raises(CheckpointError) as e:
        train.main(resume, resume=True)
    assert str(e.value).startswith(f"{ckpt}: field config.model.backbone")

    # The CLI says the same and exits 2.
    out = _cli(["--resume", str(run_dir), "--wandb", "disabled"])
    assert out.returncode == 2 and str(ckpt) in out.stderr, out.stderr
    ckpt.write_bytes(good)  # the real one still resumes
    train.main(resume, resume=True)
    assert read_checkpoint(ckpt)["learner"]["step"] == 4
