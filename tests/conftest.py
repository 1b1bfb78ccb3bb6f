"""Shared fixtures: one local Ray instance on the loopback interface per session."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

#: Caches and settings that wandb and matplotlib would put into the home directory
#: go to a folder of this session (inherited by Ray's and the tests' subprocesses).
_SESSION_DIR = Path(tempfile.mkdtemp(prefix="rfp-tests-"))
for _var, _sub in (
    ("MPLCONFIGDIR", "matplotlib"),
    ("WANDB_CONFIG_DIR", "wandb-config"),
    ("WANDB_CACHE_DIR", "wandb-cache"),
    ("WANDB_DATA_DIR", "wandb-data"),
):
    os.environ[_var] = str(_SESSION_DIR / _sub)

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"
DISK_WEIGHTS = SHARED / "weights" / "disk_depth.pth"


def pytest_collection_modifyitems(config, items):
    """Every test that uses the session's Ray instance is a ``ray`` test."""
    for item in items:
        if "ray_local" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ray)


@pytest.fixture(scope="session")
def ray_local():
    """A local Ray instance with 3 logical CPUs bound to 127.0.0.1, shut down at the
    end of the session."""
    import ray

    from rollout.ray_session import start_ray, stop_ray

    started = start_ray("local", num_cpus=3)
    yield ray
    if started:
        stop_ray()


@pytest.fixture
def one_torch_thread():
    """Torch on one thread for the test, restored after (modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


#: What the tests could write into the home directory: Ray's default token file,
#: wandb's and matplotlib's caches and settings. Any of them appearing fails the
#: session, since a result must not depend on what the user's home holds.
HOME_PATHS = [
    Path.home() / p
    for p in (
        ".ray/auth_token",
        ".cache/wandb",
        ".config/wandb",
        ".local/share/wandb",
        ".cache/matplotlib",
        ".config/matplotlib",
        ".netrc",
    )
]
_HOME_BEFORE = {p for p in HOME_PATHS if p.exists()}


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_SESSION_DIR, ignore_errors=True)
    written = [p for p in HOME_PATHS if p.exists() and p not in _HOME_BEFORE]
    if written:
        session.config.get_terminal_writer().line(
            f"FAILED: the tests wrote into the home directory: {written}", red=True
        )
        session.exitstatus = 1
