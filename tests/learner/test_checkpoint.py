"""The metrics lines a resumed run drops (the atomic write: test_atomic.py)."""

from __future__ import annotations

import json

from learner.checkpoint import truncate_metrics


def test_truncate_metrics_keeps_lines_up_to_the_checkpoints_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    truncate_metrics(path, 3)  # no file yet: nothing to do
    assert not path.exists()
    steps = [1, 2, 2, 3, 4, 5]  # a validation line shares its step
    lines = [json.dumps({"step": s, "x": i}) + "\n" for i, s in enumerate(steps)]
    path.write_text("".join(lines))
    truncate_metrics(path, 2)
    kept = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert [(r["step"], r["x"]) for r in kept] == [(1, 0), (2, 1), (2, 2)]
