"""A training run's checkpoint: where it lives in the run directory, how it is
written (atomically) and what ``--resume`` restores from it."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from common.atomic import save_atomic
from common.config import Config, to_dict

#: The checkpoint inside a run directory.
CHECKPOINT = "checkpoints/last.pt"


def truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after the checkpoint so a resumed run has no duplicates."""
    if not path.exists():
        return
    keep = [
        ln for ln in path.read_text().splitlines() if json.loads(ln)["step"] <= step
    ]
    path.write_text("".join(ln + "\n" for ln in keep))


def save_checkpoint(learner, stream, config: Config, run_dir: Path) -> None:
    """The learner (models, optimisers, step), the data cursor and torch's RNG."""
    save_atomic(
        {
            "learner": learner.state_dict(),
            "data_cursor": stream.cursor,
            "skipped_pairs": stream.skipped,
            "config": to_dict(config),
            "torch_rng": torch.get_rng_state(),
        },
        run_dir / CHECKPOINT,
    )


def load_checkpoint(run_dir: Path, learner, stream, device) -> None:
    """Restore what :func:`save_checkpoint` wrote into ``learner`` and ``stream``."""
    state = torch.load(run_dir / CHECKPOINT, map_location=device, weights_only=False)
    learner.load_state_dict(state["learner"])
    stream.cursor = state["data_cursor"]
    stream.skipped = state.get("skipped_pairs", 0)
