"""A run's history read back from its ``.wandb`` transaction log (what an offline
run wrote): only the tests need it. The record reader itself stays in
:mod:`learner.dashboard`, whose ``finish`` waits for the file's exit record."""

from __future__ import annotations

import json
from pathlib import Path

from learner.dashboard import read_wandb_file

__all__ = ["read_wandb_file", "wandb_history"]


def wandb_history(path: str | Path) -> tuple[str, dict, list[dict]]:
    """``(run id, config, history rows)`` of a ``.wandb`` file; a row maps each
    logged key to its value (media as wandb's JSON description, with ``_type``)."""
    run_id, config, rows = "", {}, []
    for r in read_wandb_file(path):
        kind = r.WhichOneof("record_type")
        if kind == "run":
            run_id = r.run.run_id
            _merge(config, r.run.config.update)
        elif kind == "config":
            _merge(config, r.config.update)
        elif kind == "history":
            rows.append(_merge({}, r.history.item))
    return run_id, config, rows


def _merge(out: dict, items) -> dict:
    """Set ``out[k1][k2]... = value`` for wandb's (nested) key / JSON value items."""
    for item in items:
        keys = list(item.nested_key) or [item.key]
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = json.loads(item.value_json)
    return out
