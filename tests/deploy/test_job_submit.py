"""`ray job submit` against a head started here on loopback, as on a cluster.

The test starts its own head (`ray start --head --block`, 2 CPUs, 127.0.0.1 only) in
a new process group and stops exactly that group in a ``finally``: `ray stop` would
also stop the session's other Ray instance. The head runs with token authentication
and a token made for it (in its temp dir, as `ray get-auth-token --generate` would
on a cluster); jobs go in through ``deploy/submit.sh`` with ``RAY_AUTH_TOKEN_PATH``,
the way a user submits to a cluster. A W&B key sits in the head's environment and
in the submitting shell: none of the job's metadata, logs or files may hold it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from tests.helpers.wandb_file import wandb_history

pytestmark = [pytest.mark.ray, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
RAY = str(Path(sys.executable).with_name("ray"))
SUBMIT = ROOT / "deploy" / "submit.sh"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Head:
    address: str
    token_path: Path
    wandb_key: str
    home: Path

    def env(self, **extra: str) -> dict:
        """A client's environment: the cluster's token by path, an empty home."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
        env.pop("RAY_ADDRESS", None)
        env.update(
            # submit.sh calls `ray` by name: this interpreter's.
            PATH=f"{Path(RAY).parent}{os.pathsep}{env.get('PATH', '')}",
            RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
            WANDB_MODE="disabled",
            HOME=str(self.home),
            RAY_AUTH_MODE="token",
            RAY_AUTH_TOKEN_PATH=str(self.token_path),
        )
        env.update(extra)
        return env

    def ray(self, *args: str, timeout: float = 300, **extra: str):
        return subprocess.run(
            [RAY, *args],
            env=self.env(**extra),
            capture_output=True,
            text=True,
            timeout=timeout,
        )


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """One head for the module's tests (starting one takes a minute here)."""
    tmp_path = tmp_path_factory.mktemp("head")
    port, dash, agent = _free_port(), _free_port(), _free_port()
    temp = Path(f"/tmp/rfp-ray-{os.getpid()}-{port}")
    temp.mkdir(mode=0o700)
    token_path = temp / "auth_token"
    token_path.write_text(secrets.token_hex(32))
    token_path.chmod(0o600)
    home = tmp_path / "home"
    home.mkdir()
    h = Head(f"http://127.0.0.1:{dash}", token_path, secrets.token_hex(20), home)
    # The key in the head node's environment, as deploy/README.md sets it up: the
    # job's driver inherits it from the node, nothing carries it in the job.
    node_env = h.env(WANDB_API_KEY=h.wandb_key)
    proc = subprocess.Popen(
        [
            RAY,
            "start",
            "--head",
            "--block",
            "--num-cpus",
            "2",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(port),
            "--dashboard-host",
            "127.0.0.1",
            "--dashboard-port",
            str(dash),
            # The job agent's HTTP port is 52365 unless told: any other Ray instance
            # on the machine holding it leaves this head with "No available agent
            # to submit job".
            "--dashboard-agent-listen-port",
            str(agent),
            "--temp-dir",
            str(temp),
            "--disable-usage-stats",
        ],
        env=node_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            if h.ray("job", "list", "--address", h.address, timeout=60).returncode == 0:
                break
            assert proc.poll() is None, "ray start --head exited"
            time.sleep(2)
        else:
            raise TimeoutError("the Ray head did not come up")
        yield h
    finally:
        # Stop the head this test started, and only it: its whole process group.
        # SIGINT, as Ctrl-C would: `ray start --block` then stops its processes
        # in about 4 s; after a SIGTERM to the group it hung past 60 s.
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGKILL)
        time.sleep(1)
        left = subprocess.run(
            ["pgrep", "-f", str(temp)], capture_output=True, text=True
        )
        for pid in left.stdout.split():
            os.kill(int(pid), signal.SIGKILL)
        assert not left.stdout.strip(), (
            f"Ray processes outlived their head: {left.stdout}"
        )
        token_path.unlink(missing_ok=True)
        # Nothing made a token in the (empty) home: the one given was used.
        assert not (home / ".ray").exists(), list(home.rglob("*"))


ARGS = [
    "--workers",
    "2",
    "--set",
    "model.backbone=superpoint",
    "--set",
    "data.image_height=64",
    "--set",
    "data.image_width=96",
    "--set",
    "sampling.num_keypoints=150",
    "--set",
    "estimator.name=poselib",
    "--set",
    "train.val_every=0",
    "--set",
    "train.lr_features=1e-3",
]


def _until_agent(cmd: list[str], env: dict) -> subprocess.CompletedProcess:
    """Run a job submission, again while the head says its job agent is not up
    (a fresh head answers before it; a loaded 2-core machine has taken over two
    minutes)."""
    deadline = time.time() + 300
    while True:
        out = subprocess.run(
            cmd, env=env, capture_output=True, text=True, timeout=600, cwd=ROOT
        )
        if "No available agent" not in out.stderr or time.time() > deadline:
            return out
        time.sleep(3)


def _submit(head: Head, args: list[str], wait: bool = True) -> str:
    """``deploy/submit.sh ARGS`` from a shell that holds the W&B key too."""
    env = head.env(RAY_ADDRESS=head.address, WANDB_API_KEY=head.wandb_key)
    flags = [] if wait else ["--no-wait"]
    out = _until_agent(["bash", str(SUBMIT), *flags, *args], env)
    assert out.returncode == 0, out.stdout + out.stderr
    for line in (out.stdout + out.stderr).splitlines():
        if "submitted successfully" in line and "'" in line:
            return line.split("'")[1]
    raise AssertionError(out.stdout + out.stderr)


def _status(head: Head, job: str) -> str:
    out = head.ray("job", "status", "--address", head.address, job, timeout=60)
    # The CLI prints "Job '...' succeeded" or "Status for job '...': RUNNING".
    text = (out.stdout + out.stderr).lower()
    for s in ("succeeded", "failed", "stopped", "running", "pending"):
        if s in text:
            return s.upper()
    return f"UNKNOWN: {text}"


def _steps(run_dir: Path) -> list[int]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(x)["step"] for x in lines]


def _job_logs(head: Head, job: str) -> str:
    out = head.ray("job", "logs", "--address", head.address, job, timeout=60)
    return out.stdout + out.stderr


def test_job_submit_trains_and_resumes_after_a_kill(head, tmp_path):
    run_dir = tmp_path / "job"
    # A job killed as a whole after its first checkpoint (logging to wandb
    # offline, with the W&B key in its node's environment) ...
    job = _submit(
        head,
        [
            *ARGS,
            "--wandb",
            "offline",
            "--iterations",
            "200",
            "--run-dir",
            str(run_dir),
            "--set",
            "train.checkpoint_every=2",
        ],
        wait=False,
    )
    ckpt = run_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and time.time() < deadline:
        assert _status(head, job) in ("PENDING", "RUNNING"), _job_logs(head, job)
        time.sleep(1)
    assert ckpt.exists()
    assert head.ray("job", "stop", "--address", head.address, job).returncode == 0
    deadline = time.time() + 120
    while _status(head, job) not in ("STOPPED", "FAILED") and time.time() < deadline:
        time.sleep(1)
    saved = torch.load(ckpt, weights_only=False)["learner"]
    step = saved["step"]
    assert step >= 2 and step % 2 == 0
    # ... resumes from that checkpoint with the same step counter and optimiser.
    job2 = _submit(
        head,
        [*ARGS, "--wandb", "offline", "--resume", str(run_dir)]
        + ["--iterations", str(step + 2)],
    )
    assert _status(head, job2) == "SUCCEEDED"
    steps = _steps(run_dir)
    assert steps == list(range(1, step + 3)), steps
    final = torch.load(ckpt, weights_only=False)["learner"]
    assert final["step"] == step + 2
    assert final["opt_features"]["state"][0]["step"].item() == step + 2
    assert (run_dir / "weights" / "superpoint.pth").is_file()

    # No secret in what anyone who can reach the cluster sees, nor in the run.
    listing = head.ray("job", "list", "--address", head.address, timeout=60)
    assert listing.returncode == 0, listing.stderr
    print(listing.stdout)  # the closing note of issue 12 quotes it
    token = head.token_path.read_text()
    for secret in (head.wandb_key, token):
        assert secret not in listing.stdout + listing.stderr
        for j in (job, job2):
            assert secret not in _job_logs(head, j)
    # wandb's saved config (offline runs keep it in their .wandb logs) is ours.
    logs = sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(logs) == 2, sorted(str(p) for p in run_dir.rglob("*"))
    # The killed job's log may end before its config record was flushed.
    configs = [wandb_history(log)[1] for log in logs]
    assert configs[-1]["model"]["backbone"] == "superpoint"
    assert all(head.wandb_key not in json.dumps(c) for c in configs)
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    for path in files:
        data = path.read_bytes()
        assert head.wandb_key.encode() not in data, path
        assert token.encode() not in data, path


def test_job_driver_reads_the_key_from_its_node_and_clients_need_the_token(head):
    # The driver inherits the key from the head node's environment; the check
    # compares digests, so the entrypoint (which `ray job list` shows) holds none.
    digest = hashlib.sha256(head.wandb_key.encode()).hexdigest()
    check = (
        "import hashlib, os, sys; k = os.environ.get('WANDB_API_KEY', ''); "
        f"sys.exit(hashlib.sha256(k.encode()).hexdigest() != '{digest}')"
    )
    out = _until_agent(
        [RAY, "job", "submit", "--address", head.address, "--", "python", "-c", check],
        head.env(),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "succeeded" in (out.stdout + out.stderr).lower()
    # Without the token, the head refuses a client ...
    env = head.env(RAY_ADDRESS=head.address)
    env.pop("RAY_AUTH_TOKEN_PATH")
    refused = subprocess.run(
        [RAY, "job", "list", "--address", head.address],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode != 0
    assert "token" in (refused.stdout + refused.stderr).lower()
    # ... and submit.sh says what is missing before asking the cluster.
    out = subprocess.run(
        ["bash", str(SUBMIT)], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2
    assert "RAY_AUTH_TOKEN_PATH" in out.stderr
