"""A lost node: a two-node Ray cluster on this machine, the rollout actors on the
second node (a custom resource only it offers), the second node's processes
killed in the middle of a run.

What Ray gives: the actors' calls stay pending and Ray waits to re-create the
actors on a node that offers their resource, without end and without a word (no
other node has it). What the trainer does: it sees that the cluster lacks what
its actors need, says so, and after ``train.node_timeout_s`` stops with a
message naming the checkpoint; with the node back, ``--resume`` gives the final
weights and every step's metrics of an undisturbed run, bit for bit.

Every process of both nodes is on the loopback interface, which Ray does not
do by itself for a node that joins a cluster: ``ray start --address`` refuses to
run with ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` and, without it, rewrites
``127.0.0.1`` into the machine's outward address; a node whose address is not
127.0.0.1 (127.0.0.2, say) listens on all interfaces. So both nodes have the
address 127.0.0.1 and the single-node switch, and the second is started through
Ray's own ``ray start`` with those two checks lifted (:data:`JOIN`); the test
checks every socket of both nodes. Both run with token authentication, the
second with the head's token, and are stopped by process group.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import torch

from tests.helpers.chaos import differing_steps, differing_weights
from tests.helpers.configs import FAST
from tests.helpers.processes import is_loopback, with_descendants

pytestmark = [pytest.mark.slow, pytest.mark.ray]

ROOT = Path(__file__).resolve().parents[2]
RAY = str(Path(sys.executable).with_name("ray"))
HEAD_IP = "127.0.0.1"
#: ``ray start`` for a node joining the cluster on 127.0.0.1 (module docstring).
JOIN = (
    "import sys\n"
    "from ray._private import ray_constants, services\n"
    "ray_constants.ENABLE_RAY_CLUSTER = True\n"
    "services.resolve_ip_for_localhost = lambda host: host\n"
    "from ray.scripts.scripts import main\n"
    "sys.argv[0] = 'ray'\n"
    "main()\n"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HEAD_IP, 0))
        return s.getsockname()[1]


class Cluster:
    def __init__(self, tmp_path: Path) -> None:
        self.port = _free_port()
        self.address = f"{HEAD_IP}:{self.port}"
        self.temp = Path(f"/tmp/rfp-ray-{os.getpid()}-{self.port}")
        self.temp.mkdir(mode=0o700)
        self.token = self.temp / "auth_token"
        self.token.write_text(secrets.token_hex(32))
        self.token.chmod(0o600)
        self.home = tmp_path / "home"
        self.home.mkdir()
        self.head: subprocess.Popen | None = None
        self.node: subprocess.Popen | None = None

    def env(self, **extra: str) -> dict:
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
        env.pop("RAY_ADDRESS", None)
        env.update(
            HOME=str(self.home),
            RAY_AUTH_MODE="token",
            RAY_AUTH_TOKEN_PATH=str(self.token),
            RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
            # A loaded 2-core machine: a node's agents take long to come up.
            RAY_agent_register_timeout_ms="300000",
            WANDB_MODE="disabled",
        )
        env.update(extra)
        return env

    def _start(self, args: list[str], join: bool = False) -> subprocess.Popen:
        ray = [sys.executable, "-c", JOIN] if join else [RAY]
        return subprocess.Popen(
            [
                *ray,
                "start",
                "--block",
                "--disable-usage-stats",
                # Each node's agent on a free port: another Ray instance on the
                # machine may hold the default 52365.
                "--dashboard-agent-listen-port",
                str(_free_port()),
                *args,
            ],
            env=self.env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    def start_head(self) -> None:
        self.head = self._start(
            [
                "--head",
                "--node-ip-address",
                HEAD_IP,
                "--port",
                str(self.port),
                "--num-cpus",
                "1",
                "--temp-dir",
                str(self.temp),
                "--include-dashboard=false",
            ]
        )

    def start_node(self) -> None:
        self.node = self._start(
            [
                "--address",
                self.address,
                "--node-ip-address",
                HEAD_IP,
                "--num-cpus",
                "2",
                "--resources",
                json.dumps({"rollout": 2}),
            ],
            join=True,
        )

    def wait_for(self, resource: str, amount: float, timeout: float = 300) -> None:
        """Until the cluster offers ``amount`` of ``resource`` (a client process:
        this test process may hold the session's local instance)."""
        code = (
            "import sys, time, ray\n"
            f"ray.init(address='{self.address}', configure_logging=False,"
            " log_to_driver=False)\n"
            f"t = time.time() + {timeout}\n"
            f"while ray.cluster_resources().get('{resource}', 0) < {amount}:\n"
            "    assert time.time() < t, ray.cluster_resources()\n"
            "    time.sleep(1)\n"
        )
        deadline = time.time() + timeout
        while True:
            out = subprocess.run(
                [sys.executable, "-c", code],
                env=self.env(),
                capture_output=True,
                text=True,
                timeout=timeout + 60,
            )
            if out.returncode == 0:
                return
            assert time.time() < deadline, out.stderr[-3000:]
            time.sleep(2)

    def processes(self, root: subprocess.Popen | None = None) -> list[psutil.Process]:
        """The live processes of the cluster (naming its temp dir, in a node's
        process group, and their descendants); with ``root``, of that node."""
        roots = []
        for p in psutil.process_iter(["cmdline", "status"]):
            if p.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            try:
                group = os.getpgid(p.pid)
            except ProcessLookupError:
                continue
            if root is not None:
                if group == root.pid:
                    roots.append(p)
                continue
            cmd = " ".join(p.info["cmdline"] or [])
            nodes = [n.pid for n in (self.head, self.node) if n is not None]
            if str(self.temp) in cmd or group in nodes:
                roots.append(p)
        return [p for p in with_descendants(roots) if _alive(p)]

    def kill_node(self) -> int:
        """SIGKILL every process of the second node: its group and the rest."""
        procs = self.processes(self.node)
        os.killpg(self.node.pid, signal.SIGKILL)
        for p in procs:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        self.node.wait(timeout=60)
        return len(procs)

    def stop(self) -> None:
        for proc in (self.node, self.head):
            if proc is None:
                continue
            # SIGINT, as Ctrl-C would: `ray start --block` stops its processes
            # in seconds; after a SIGTERM to the group it hung past 30 s.
            try:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(timeout=60)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        time.sleep(1)
        left = self.processes()
        for p in left:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        self.token.unlink(missing_ok=True)
        assert not left, f"Ray processes outlived their nodes: {left}"
        assert not (self.home / ".ray").exists()


def _alive(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.start_head()
        c.start_node()
        c.wait_for("rollout", 2)
        yield c
    finally:
        c.stop()


def _loopback_only(procs: list[psutil.Process]) -> int:
    """Assert every socket of ``procs`` is on the loopback interface, both ends;
    returns how many sockets were checked."""
    checked = 0
    for p in procs:
        try:
            conns = p.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        for c in conns:
            for addr in (c.laddr, c.raddr):
                if not addr:
                    continue
                assert is_loopback(addr.ip), (p, c)
                checked += 1
    return checked


def _train(cluster: Cluster, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "learner", "train", *args],
        cwd=ROOT,
        env=cluster.env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


ITERATIONS = 6


def _args(cluster: Cluster, run_dir: Path) -> list[str]:
    sets = [
        *FAST,
        f"train.ray_address={cluster.address}",
        "train.rollout_resource=rollout",
        "train.node_timeout_s=5",
        "train.workers=2",
        "train.batch_size=2",
    ]
    return [a for kv in sets for a in ("--set", kv)] + [
        "--iterations",
        str(ITERATIONS),
        "--wandb",
        "disabled",
        "--run-dir",
        str(run_dir),
    ]


def _logged(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    return len(path.read_text().splitlines()) if path.exists() else 0


def test_lost_node_stops_with_a_message_and_resumes_exactly(cluster, tmp_path):
    calm = tmp_path / "calm"
    t_calm = time.time()
    p = _train(cluster, *_args(cluster, calm))
    assert p.wait(timeout=600) == 0, p.stderr.read()
    calm_s = time.time() - t_calm

    lost = tmp_path / "lost"
    t_lost = time.time()
    p = _train(cluster, *_args(cluster, lost))
    deadline = time.time() + 600
    while _logged(lost) < 3:  # the checkpoint of step 2 is written
        assert p.poll() is None, p.stderr.read()
        assert time.time() < deadline
        time.sleep(0.05)
    # Both nodes and their actors are up: every socket on loopback.
    assert _loopback_only(cluster.processes()) > 10
    t0 = time.time()
    killed = cluster.kill_node()
    assert killed >= 3  # raylet, agents, the two actors
    assert p.wait(timeout=300) == 3
    stopped_after = time.time() - t0
    err = p.stderr.read()
    assert "the rollout actors are lost and the Ray cluster cannot re-create" in err
    assert "rollout 2 (the cluster has 0)" in err
    assert f"rfp train --resume {lost}" in err
    state = torch.load(lost / "checkpoints" / "last.pt", weights_only=True)
    saved = state["learner"]["step"]
    assert saved >= 2 and saved % 2 == 0

    cluster.start_node()
    cluster.wait_for("rollout", 2)
    p = _train(cluster, "--resume", str(lost), "--wandb", "disabled")
    assert p.wait(timeout=600) == 0, p.stderr.read()
    lost_s = time.time() - t_lost
    assert differing_steps(calm, lost) == {}
    assert differing_weights(calm, lost) == []
    print(
        f"lost node: {killed} processes killed, the run stopped "
        f"{stopped_after:.0f} s later at its checkpoint of step {saved}; resumed "
        f"with the node back; {calm_s:.0f} s undisturbed, {lost_s:.0f} s from "
        "start to the resumed run's end (node restart included)"
    )
