"""wandb, in the driver only: the scalars of metrics.jsonl, pictures, tables, curves.

``wandb.mode``: ``online``, ``offline``, ``disabled``, or ``auto`` (online when an
API key is configured and the server accepts it, else offline). A run never blocks
on the network: the API key is checked before ``wandb.init`` with a short timeout
(``WANDB_HTTP_TIMEOUT`` seconds, default :data:`VERIFY_TIMEOUT_S`); ``online``
with a missing or rejected key fails at once with :class:`WandbLoginError`, ``auto``
falls back to offline (``wandb sync`` uploads such a run later). The run id is kept
in ``RUN_DIR/wandb_id.txt``, so ``--resume`` continues the same wandb run.

:func:`read_wandb_file` reads a run's ``.wandb`` transaction log back with wandb's
own protobuf records (:func:`finish` waits for its exit record; the tests' history
reader, :mod:`tests.helpers.wandb_file`, builds on it).
"""

from __future__ import annotations

import os
import struct
import sys
import threading
import time
import uuid
import zlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from common.config import WANDB_MODES, Config, ConfigError, WandbConfig, to_dict
from common.metrics import cumulative_curve
from common.viz import plot_cumulative_errors
from learner.eval.report import error_panels

MODES = WANDB_MODES
#: Seconds to wait for the server to accept the API key (``WANDB_HTTP_TIMEOUT``
#: overrides it): long enough for a slow link, short enough not to stall a job.
VERIFY_TIMEOUT_S = 5
ID_FILE = "wandb_id.txt"


class WandbLoginError(ValueError):
    """Online mode without usable credentials (the message says what to do)."""


def verify_timeout() -> int:
    return int(os.environ.get("WANDB_HTTP_TIMEOUT", VERIFY_TIMEOUT_S))


def check_credentials(timeout_s: float | None = None) -> str | None:
    """Why online logging cannot work now, or None if the server accepted the key.

    Finds the credentials as wandb does (``WANDB_API_KEY``, the netrc file, wandb's
    settings, an identity token file) without prompting, checks the key's format,
    then asks the server, giving up after ``timeout_s`` seconds (no network, a
    firewall that drops packets, a server that does not answer).
    """
    from wandb.errors import AuthenticationError
    from wandb.sdk import wandb_setup
    from wandb.sdk.lib import wbauth

    settings = wandb_setup.singleton().settings
    host = wbauth.HostUrl(settings.base_url, app_url=settings.app_url)
    try:
        auth = wbauth.authenticate_session(
            host=host, source="rfp", prompt=False, update_session=False
        )
    except AuthenticationError as e:
        return f"the configured W&B API key is invalid: {e}"
    if auth is None:
        return (
            f"no W&B API key is configured for {host.url} (set WANDB_API_KEY, or run "
            "`wandb login`)"
        )
    ident = (host.url, getattr(auth, "api_key", None) or repr(auth))
    if ident in _VERIFIED:
        return None
    timeout_s = verify_timeout() if timeout_s is None else timeout_s
    box: list[Exception | None] = []

    def verify() -> None:
        try:
            auth.verify()
            box.append(None)
        except Exception as e:  # reported by the caller, never raised here
            box.append(e)

    # wandb's request honours WANDB_HTTP_TIMEOUT; the thread's deadline also bounds
    # starting wandb's service process.
    old = os.environ.get("WANDB_HTTP_TIMEOUT")
    os.environ["WANDB_HTTP_TIMEOUT"] = str(max(1, int(np.ceil(timeout_s))))
    try:
        thread = threading.Thread(target=verify, daemon=True)
        thread.start()
        thread.join(timeout_s + 5.0)
    finally:
        if old is None:
            os.environ.pop("WANDB_HTTP_TIMEOUT", None)
        else:
            os.environ["WANDB_HTTP_TIMEOUT"] = old
    if not box:
        return f"{host.url} did not answer within {timeout_s:.0f} s"
    if box[0] is not None:
        return f"the W&B API key could not be verified: {box[0]}"
    _VERIFIED.add(ident)
    return None


#: Credentials the server accepted in this process (checked once per process).
_VERIFIED: set = set()


def load_api_key(wc: WandbConfig) -> None:
    """Read ``wandb.api_key_file`` into this process's ``WANDB_API_KEY`` (unless the
    environment already has a key): the driver's process only; Ray's actors are
    started by their node, not by the driver, and never see it.

    Raises:
        WandbLoginError: the file cannot be read or is empty.
    """
    if not wc.api_key_file or os.environ.get("WANDB_API_KEY"):
        return
    path = Path(wc.api_key_file).expanduser()
    try:
        key = path.read_text().strip()
    except OSError as e:
        raise WandbLoginError(
            f"wandb.api_key_file: cannot read {path}: {e.strerror}"
        ) from None
    if not key:
        raise WandbLoginError(f"wandb.api_key_file: {path} is empty")
    os.environ["WANDB_API_KEY"] = key


def resolve_mode(mode: str, timeout_s: float | None = None) -> str:
    """``online``, ``offline`` or ``disabled`` for a configured ``wandb.mode``.

    Raises:
        ConfigError: an unknown mode.
        WandbLoginError: ``online`` without credentials the server accepts.
    """
    if mode not in MODES:
        raise ConfigError(f"wandb.mode: unknown mode {mode!r}; choices: {MODES}")
    if mode == "auto" and os.environ.get("WANDB_MODE") in ("disabled", "offline"):
        return os.environ["WANDB_MODE"]
    if mode in ("offline", "disabled"):
        return mode
    problem = check_credentials(timeout_s)
    if problem is not None:
        problem = problem.rstrip(".")
    if problem is None:
        return "online"
    if mode == "online":
        raise WandbLoginError(
            f"wandb.mode=online: {problem}. Use --wandb offline (upload later with "
            "`wandb sync RUN_DIR/wandb/offline-run-*`) or --wandb disabled."
        )
    print(f"wandb: {problem}; logging offline", file=sys.stderr)
    return "offline"


class Dashboard:
    """One wandb run per run directory (a no-op when disabled).

    :meth:`log` takes scalars; :meth:`log_media` pictures (RGB ``uint8`` arrays),
    histograms, tables and line charts. Steps older than the resumed wandb run's
    last step are dropped quietly (a resumed job repeats the steps after its
    checkpoint, which wandb already holds).
    """

    def __init__(
        self, config: Config, run_dir: Path, timeout_s: float | None = None
    ) -> None:
        if config.wandb.mode in ("online", "auto"):
            load_api_key(config.wandb)
        self.mode = resolve_mode(config.wandb.mode, timeout_s)
        self.run = None
        self.first_step = 0
        if self.mode == "disabled":
            return
        import wandb  # the driver is the only place wandb is imported

        self.wandb = wandb
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        id_file = run_dir / ID_FILE
        if not id_file.exists():
            id_file.write_text(uuid.uuid4().hex[:12])
        wc = config.wandb
        self.run = wandb.init(
            project=wc.project,
            entity=wc.entity,
            name=wc.name or run_dir.name,
            group=wc.group,
            tags=list(wc.tags),
            config=to_dict(config),
            dir=str(run_dir),
            mode=self.mode,
            id=id_file.read_text().strip(),
            resume="allow",
            settings=wandb.Settings(init_timeout=60, silent=True),
        )
        self.first_step = int(self.run.step)

    @property
    def run_id(self) -> str | None:
        return self.run.id if self.run is not None else None

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        if self.run is not None and step >= self.first_step:
            self.run.log(dict(metrics), step=step)

    def log_media(
        self,
        step: int,
        images: Mapping[str, np.ndarray] | None = None,
        histograms: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
        tables: Mapping[str, tuple[list[str], list[list]]] | None = None,
        curves: Mapping[str, Curves] | None = None,
    ) -> None:
        """Pictures ``(H, W, 3)`` ``uint8``, histograms ``(counts, edges)`` (as
        ``np.histogram`` gives them: fixed bins compare across steps), tables
        ``(columns, rows)`` and line charts (:class:`Curves`) at ``step``."""
        if self.run is None or step < self.first_step:
            return
        wb = self.wandb
        out: dict = {}
        for key, image in (images or {}).items():
            out[key] = wb.Image(np.ascontiguousarray(image), caption=f"step {step}")
        for key, (counts, edges) in (histograms or {}).items():
            hist = (np.asarray(counts), np.asarray(edges))
            out[key] = wb.Histogram(np_histogram=hist)
        for key, (columns, rows) in (tables or {}).items():
            out[key] = wb.Table(columns=list(columns), data=[list(r) for r in rows])
        for key, c in (curves or {}).items():
            out[key] = wb.plot.line_series(
                xs=[float(x) for x in c.x],
                ys=[[float(y) for y in ys] for ys in c.ys.values()],
                keys=list(c.ys),
                title=c.title,
                xname=c.xname,
            )
        if out:
            self.run.log(out, step=step)

    def close(self) -> None:
        if self.run is not None:
            finish(self.run)
            self.run = None


def finish(run, timeout_s: float = 10.0) -> None:
    """``run.finish()``, then wait (at most ``timeout_s``) until wandb's service has
    written the run's ``.wandb`` file to its end: finish returns before that, so a
    reader in the same process (a test, ``wandb sync``) would see it cut short."""
    path = Path(run.settings.sync_file)
    run.finish()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if any(r.HasField("exit") for r in read_wandb_file(path)):
                return
        except (OSError, ValueError):
            pass  # not there yet, or a chunk still being written
        time.sleep(0.05)


class Curves:
    """Line chart data: ``x`` ``(P,)`` and one ``(P,)`` series per label."""

    def __init__(
        self, x: Sequence[float], ys: Mapping[str, Sequence[float]], title: str, xname
    ) -> None:
        self.x, self.ys, self.title, self.xname = x, dict(ys), title, xname


def log_eval_results(
    results: dict,
    out_path: str | Path,
    mode: str = "auto",
    pictures: Mapping[str, np.ndarray] | None = None,
    project: str = WandbConfig.project,
    entity: str | None = None,
    name: str | None = None,
) -> str | None:
    """Log an ``rfp eval`` (its results.json content) to a new wandb run of job type
    ``eval``: the per-scene table (every method, scene and mean), the cumulative
    error curves (picture and line chart, per kind), the mean AUCs as summary
    values and the match ``pictures`` (``{key: (H, W, 3) uint8}``).

    The wandb files go beside ``out_path``. Returns the run id (None if disabled).
    """
    mode = resolve_mode(mode)
    if mode == "disabled":
        return None
    import wandb

    out_path = Path(out_path)
    run = wandb.init(
        project=project,
        entity=entity,
        name=name or f"eval-{out_path.parent.name or out_path.stem}",
        job_type="eval",
        config=results.get("config", {}),
        dir=str(out_path.parent),
        mode=mode,
        settings=wandb.Settings(init_timeout=60, silent=True),
    )
    try:
        rows = []
        for label, m in results["methods"].items():
            groups = [(s, v["kind"], v) for s, v in m["scenes"].items()]
            groups += [(f"mean {k}", k, v) for k, v in m["mean"].items() if v["scenes"]]
            for scene, kind, v in groups:
                a, y, st = v["auc"], v["auc_yi"], v["stats"]
                rows.append(
                    [scene, kind, label, v["pairs"], v["failures"]]
                    + [a[t] for t in ("5", "10", "20")]
                    + [y[t] for t in ("5", "10", "20")]
                    + [st[k] for k in EVAL_STATS]
                )
            for kind, v in m["mean"].items():
                if v["scenes"]:
                    for t, auc in v["auc"].items():
                        run.summary[f"eval/{label}/{kind}/auc@{t}"] = auc
        out: dict = {"eval/results": wandb.Table(columns=EVAL_COLUMNS, data=rows)}
        panels = error_panels(results)
        out["eval/cumulative_errors"] = wandb.Image(
            plot_cumulative_errors({}, panels=panels)
        )
        x = np.linspace(0.0, 30.0, 61)
        for kind, group in panels.items():
            ys = [_cdf(errors, x) for errors in group.values()]
            out[f"eval/auc_curve/{kind}"] = wandb.plot.line_series(
                xs=x.tolist(), ys=ys, keys=list(group), title=kind, xname="error [deg]"
            )
        for key, image in (pictures or {}).items():
            out[f"eval/matches/{key}"] = wandb.Image(image, caption=key)
        run.log(out)
        return run.id
    finally:
        finish(run)


EVAL_STATS = ("keypoints", "matches", "inlier_ratio", "gt_inlier_ratio")
EVAL_COLUMNS = [
    "scene", "kind", "method", "pairs", "failures", "auc@5", "auc@10", "auc@20",
    "auc_yi@5", "auc_yi@10", "auc_yi@20", *EVAL_STATS,
]  # fmt: skip


def _cdf(errors, x: np.ndarray) -> list[float]:
    return cumulative_curve(errors, float(x[-1]), len(x))[1].tolist()


# ------------------------------------------------------------ reading it back
_HEADER = b":W&B"
_BLOCK = 32768  # leveldb log format: records never straddle a 32 KiB block
_FULL, _FIRST, _MIDDLE, _LAST = 1, 2, 3, 4


def read_wandb_file(path: str | Path) -> Iterator:
    """The records (``wandb_internal_pb2.Record``) of a ``.wandb`` file in order.

    The file is a leveldb-style log: a 7-byte header (``:W&B``, magic, version),
    then 32 KiB blocks of chunks, each ``crc32 (4) | length (2) | type (1) | data``,
    a record split over blocks as FIRST, MIDDLE..., LAST chunks.
    """
    from wandb.proto import wandb_internal_pb2 as pb

    path = Path(path)
    data = path.read_bytes()
    if data[:4] != _HEADER:
        raise ValueError(f"{path}: not a .wandb file (no {_HEADER!r} header)")
    pos, parts = 7, []
    while pos + 7 <= len(data):
        left = _BLOCK - pos % _BLOCK
        if left < 7:  # block trailer padding
            pos += left
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        chunk = data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 0 and length == 0:
            break  # preallocated zeros: the end of what was written
        if zlib.crc32(bytes([kind]) + chunk) & 0xFFFFFFFF != crc:
            raise ValueError(f"{path}: corrupt chunk at byte {pos - 7 - length}")
        parts.append(chunk)
        if kind in (_FULL, _LAST):
            record = pb.Record()
            record.ParseFromString(b"".join(parts))
            parts = []
            yield record
