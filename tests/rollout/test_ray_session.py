"""Token authentication of the Ray instances the project starts (rollout.ray_session).

Every local instance runs with ``RAY_AUTH_MODE=token`` and a token of its own in its
temporary folder; nothing goes into the home directory, and a client without the
token is refused.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ray

ROOT = Path(__file__).resolve().parents[2]

CONNECT = """
import sys, ray
try:
    ray.init(address=sys.argv[1], configure_logging=False, log_to_driver=False)
except Exception as e:
    print("REFUSED", type(e).__name__, e)
    sys.exit(3)
print("CONNECTED", ray.cluster_resources().get("CPU"))
ray.shutdown()
"""


def _client(address: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", CONNECT, address],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
    )


def _clean_env(home: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env.pop("RAY_ADDRESS", None)
    env["HOME"] = str(home)
    return env


def test_local_instance_has_its_own_token_outside_home(ray_local, tmp_path):
    ray = ray_local
    assert os.environ["RAY_AUTH_MODE"] == "token"
    token = Path(os.environ["RAY_AUTH_TOKEN_PATH"])
    node = ray._private.worker.global_worker.node
    # The token lives in the instance's own temporary folder, readable by us only.
    temp_root = Path(node.get_temp_dir_path()).resolve()
    assert token.resolve().parent == temp_root, (token, temp_root)
    assert not token.resolve().is_relative_to(Path.home().resolve())
    assert stat.S_IMODE(token.stat().st_mode) == 0o600
    assert len(token.read_text()) == 64

    address = node.address
    empty_home = tmp_path / "home"
    empty_home.mkdir()
    # A client with no token (and an empty home) is refused ...
    out = _client(address, _clean_env(empty_home))
    assert out.returncode == 3, out.stdout + out.stderr
    assert "REFUSED" in out.stdout
    # ... one with a wrong token too ...
    wrong = tmp_path / "wrong_token"
    wrong.write_text("0" * 64)
    env = _clean_env(empty_home) | {
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN_PATH": str(wrong),
    }
    out = _client(address, env)
    assert out.returncode == 3, out.stdout + out.stderr
    # ... and one given the instance's token gets in.
    env["RAY_AUTH_TOKEN_PATH"] = str(token)
    out = _client(address, env)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "CONNECTED 3.0" in out.stdout
    assert not any(empty_home.iterdir()), list(empty_home.rglob("*"))


SESSIONS = """
import os, json, sys
from pathlib import Path
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_AUTH_TOKEN"] = "users-own-cluster-token"
import ray
from rollout.ray_session import start_ray, stop_ray

@ray.remote(num_cpus=1)
def token_path():
    return os.environ.get("RAY_AUTH_TOKEN_PATH")

seen = []
for _ in range(2):
    assert start_ray("local", num_cpus=1)
    path = os.environ["RAY_AUTH_TOKEN_PATH"]
    seen.append({
        "path": path,
        "worker_path": ray.get(token_path.remote()),
        "env_token": os.environ.get("RAY_AUTH_TOKEN"),
    })
    stop_ray()
    seen[-1]["exists_after"] = Path(path).exists()
    seen[-1]["folder_after"] = Path(path).parent.exists()
    seen[-1]["restored_token"] = os.environ.get("RAY_AUTH_TOKEN")
    seen[-1]["restored_path"] = os.environ.get("RAY_AUTH_TOKEN_PATH")
print(json.dumps(seen))
"""


@pytest.mark.slow
def test_two_instances_in_turn_each_get_a_token_removed_with_them(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    out = subprocess.run(
        [sys.executable, "-c", SESSIONS],
        env=_clean_env(home),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    import json

    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(seen) == 2
    assert seen[0]["path"] != seen[1]["path"]
    for s in seen:
        # The workers of the instance read the same token file as the driver.
        assert s["worker_path"] == s["path"]
        # A user's RAY_AUTH_TOKEN (it outranks the path) is hidden while the
        # local instance runs, and given back after.
        assert s["env_token"] is None
        assert not s["exists_after"] and not s["folder_after"]
        assert s["restored_token"] == "users-own-cluster-token"
        assert s["restored_path"] is None
    assert not any(home.iterdir()), list(home.rglob("*"))
