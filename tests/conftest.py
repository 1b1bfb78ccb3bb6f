"""Shared fixtures: one local Ray instance on the loopback interface per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"
DISK_WEIGHTS = SHARED / "weights" / "disk_depth.pth"


@pytest.fixture(scope="session")
def ray_local():
    """A local Ray instance with 3 logical CPUs bound to 127.0.0.1, shut down at the
    end of the session."""
    import ray

    from rollout.actor import start_ray, stop_ray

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


#: Ray's default token file: a local instance or test writing there would make the
#: suite's result depend on what the user's home directory holds.
HOME_TOKEN = Path.home() / ".ray" / "auth_token"
_HOME_TOKEN_BEFORE = HOME_TOKEN.exists()


def pytest_sessionfinish(session, exitstatus):
    if HOME_TOKEN.exists() and not _HOME_TOKEN_BEFORE:
        session.config.get_terminal_writer().line(
            f"FAILED: the tests wrote a Ray token into {HOME_TOKEN}", red=True
        )
        session.exitstatus = 1
