"""A training run's checkpoint: where it lives in the run directory, how it is
written (atomically) and what ``--resume`` restores from it (after checking that
it is one: a truncated file or another program's ``.pt`` is rejected, naming it)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from common.atomic import save_atomic
from common.config import Config, to_dict

#: The checkpoint inside a run directory.
CHECKPOINT = "checkpoints/last.pt"
#: What every checkpoint holds (older ones lack ``bad_pairs`` only).
KEYS = ("learner", "data_cursor", "skipped_pairs", "config", "torch_rng")


class CheckpointError(ValueError):
    """A checkpoint that cannot be written or read; the message names the file."""


def truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after the checkpoint so a resumed run has no duplicates
    (and a last line a kill left half written)."""
    if not path.exists():
        return
    keep = []
    for ln in path.read_text().splitlines():
        try:
            record = json.loads(ln)
        except json.JSONDecodeError:
            continue  # torn by a kill mid-write
        if record["step"] <= step:
            keep.append(ln)
    path.write_text("".join(ln + "\n" for ln in keep))


def save_checkpoint(learner, stream, config: Config, run_dir: Path) -> None:
    """The learner (models, optimisers, step), the data cursor, the bad pairs met
    so far and torch's RNG, written atomically: a write that fails midway (a full
    disk, a folder made read-only) leaves the previous checkpoint as it was and
    raises :class:`CheckpointError`."""
    path = run_dir / CHECKPOINT
    try:
        save_atomic(
            {
                "learner": learner.state_dict(),
                "data_cursor": stream.cursor,
                "skipped_pairs": stream.skipped,
                "bad_pairs": stream.bad,
                "config": to_dict(config),
                "torch_rng": torch.get_rng_state(),
            },
            path,
        )
    except (OSError, RuntimeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise CheckpointError(f"{path}: writing the checkpoint failed: {reason}") from e


def read_checkpoint(path: Path, device="cpu") -> dict:
    """The content of a checkpoint :func:`save_checkpoint` wrote, or a
    :class:`CheckpointError` naming ``path`` (missing, truncated, not ours)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint to resume from")
    try:
        # weights_only: a foreign pickle is refused rather than executed.
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated, damaged or not written "
            f"by rfp train): {type(e).__name__}: {first}"
        ) from None
    missing = [k for k in KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: not a checkpoint of rfp train (it lacks {', '.join(missing)})"
        )
    return state


def load_checkpoint(run_dir: Path, learner, stream, device, config: Config) -> None:
    """Restore what :func:`save_checkpoint` wrote into ``learner`` and ``stream``;
    a checkpoint of another model is rejected, naming the file and the field."""
    path = run_dir / CHECKPOINT
    state = read_checkpoint(path, device)
    saved = state["config"].get("model", {}).get("backbone")
    if saved != config.model.backbone:
        raise CheckpointError(
            f"{path}: field config.model.backbone: the checkpoint is of {saved!r}, "
            f"the run trains {config.model.backbone!r}"
        )
    try:
        learner.load_state_dict(state["learner"])
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(
            f"{path}: field learner: does not fit this run's networks: {first}"
        ) from None
    stream.cursor = state["data_cursor"]
    stream.skipped = state.get("skipped_pairs", 0)
    stream.bad = dict(state.get("bad_pairs", {}))
