"""The Ray session: start a local instance on the loopback interface with a token
of its own, or attach to a cluster; check that it can hold the run's actors; stop
it. With :mod:`rollout.actor` the only modules that import Ray.
"""

from __future__ import annotations

import os
import secrets
import shutil
import tempfile
from pathlib import Path

import ray

from common.config import ConfigError
from rollout.resources import check_memory

#: Set for a single-node instance: Ray then binds and advertises 127.0.0.1 instead of
#: the machine's outward address. Never set when attaching to a cluster.
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"

#: The variables through which Ray finds its authentication mode and token.
AUTH_ENV = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")


def start_ray(address: str | None, num_cpus: int) -> bool:
    """Attach to a cluster or start a local instance on the loopback interface.

    ``address`` None: attach when ``RAY_ADDRESS`` is set (``ray job submit`` sets it),
    else start a local instance with ``num_cpus`` logical CPUs bound to 127.0.0.1.
    Returns True when this call started or attached Ray (the caller then calls
    :func:`stop_ray`).

    A local instance runs with token authentication on and a token of its own,
    written into the instance's temporary folder (never ``~/.ray``) and removed
    with it by :func:`stop_ray`. Attaching uses the token the environment gives
    (``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token``), as a
    job driver inherits it from its cluster.
    """
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS")
    if address and address != "local":
        try:
            ray.init(address=address)
        except ray.exceptions.AuthenticationError as e:
            raise RuntimeError(
                f"the Ray cluster at {address} refused this process's token: set "
                "RAY_AUTH_TOKEN_PATH to a file holding the cluster's token (on the "
                "head: ray get-auth-token), or RAY_AUTH_TOKEN to the token itself"
            ) from e
        return True
    os.environ[LOOPBACK_ENV] = "0"
    folder = _local_auth()
    try:
        ray.init(
            # "local" always starts a new instance, even if `ray start` left a
            # head address behind for this machine.
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            _temp_dir=str(folder),
            configure_logging=False,
            log_to_driver=False,
            # Ray starts its workers at niceness 15. On a machine shared with
            # other work that starved the actors (a run took 4x its in-process
            # time, 2 actors ran slower than 1: rfp bench, issue 18) while the
            # learner and everything else ran at 0; the actors are the training.
            _system_config={"worker_niceness": 0},
        )
    except BaseException:
        _release_local_auth()
        raise
    return True


def check_resources(workers: int, evaluator: bool, resource: str | None) -> None:
    """A clear error at the start, instead of actors that never start, when the
    Ray instance or cluster cannot hold ``workers`` rollout actors (and the
    evaluator): CPUs, the custom ``resource``, memory."""
    need = {"CPU": float(workers + evaluator)}
    if resource:
        need[resource] = float(workers)
    have = ray.cluster_resources()
    actors = f"{workers} rollout actors" + (" + 1 evaluator" if evaluator else "")
    lack = shortfall(need)
    if lack:
        raise ConfigError(
            f"train.workers={workers} needs {actors}, but the Ray cluster lacks "
            f"{lack}: lower train.workers or add nodes"
        )
    check_memory(workers, evaluator, have.get("memory", 0.0) / 2**20, "the Ray cluster")


def free_cpus() -> float | None:
    """Logical CPUs free in the Ray instance this process is connected to; None
    when it is connected to none."""
    if not ray.is_initialized():
        return None
    return ray.available_resources().get("CPU", 0)


def stop_ray() -> None:
    """Shut down the Ray session :func:`start_ray` opened; for a local instance
    also delete its folder (with the token) and restore the auth environment."""
    ray.shutdown()
    _release_local_auth()


#: The local instance this process started: its folder and the ``RAY_AUTH_*``
#: environment it replaced (restored when it stops).
_LOCAL: dict = {}


def _local_auth() -> Path:
    """A fresh folder holding a new token (mode 0600), and the environment that
    makes Ray use it: every process of the instance inherits it from here."""
    folder = Path(tempfile.mkdtemp(prefix="rfp-ray-"))
    token = folder / "auth_token"
    fd = os.open(token, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32))
    _LOCAL["folder"] = folder
    _LOCAL["env"] = {k: os.environ.get(k) for k in AUTH_ENV}
    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    # RAY_AUTH_TOKEN outranks the path: a user's cluster token must not be used
    # for (or leak into) this instance.
    os.environ.pop("RAY_AUTH_TOKEN", None)
    _reset_token_cache()
    return folder


def _release_local_auth() -> None:
    folder = _LOCAL.pop("folder", None)
    if folder is None:
        return
    for k, v in _LOCAL.pop("env").items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    _reset_token_cache()
    shutil.rmtree(folder, ignore_errors=True)


def _reset_token_cache() -> None:
    # Ray's C++ loader caches the first token it reads for the whole process; a
    # second instance started by this process has another token.
    try:
        from ray._raylet import AuthenticationTokenLoader
    except ImportError:  # Ray before 2.52 has no token authentication
        return
    AuthenticationTokenLoader.instance().reset_cache()


def shortfall(demand: dict[str, float]) -> str | None:
    """What the live nodes of the cluster lack, in total, for ``demand``
    (resource -> amount), in words; None when they have it all."""
    have = ray.cluster_resources()
    lack = [
        f"{name} {need:g} (the cluster has {have.get(name, 0.0):g})"
        for name, need in demand.items()
        if have.get(name, 0.0) < need
    ]
    return ", ".join(lack) or None
