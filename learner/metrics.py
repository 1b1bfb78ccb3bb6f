"""The names of every scalar the training run logs: ``train/``, ``rollout/``,
``system/`` and ``learner/`` of a step (:func:`step_metrics`, plus the timings
:func:`learner.step.train_step` adds) and ``eval/`` of a validation
(:func:`flat_metrics`)."""

from __future__ import annotations

import numpy as np

from common.types import RolloutResult
from rollout.worker import summarize


def step_metrics(results: list[RolloutResult]) -> dict[str, float]:
    """Scalars of one step's runs (names namespaced for the dashboards)."""
    summary = summarize(results)
    reasons = summary.pop("failure_reasons", {})
    out = {f"train/{k}": v for k, v in summary.items() if k != "runs"}
    # One scalar per failure reason, so dashboards can plot why runs fail.
    out.update({f"rollout/failures/{k}": float(v) for k, v in reasons.items()})
    out["rollout/runs"] = float(len(results))
    out["rollout/inlier_ratio"] = float(
        np.mean([r.num_inliers / max(len(r.inliers), 1) for r in results])
    )
    out["rollout/gt_inlier_ratio"] = float(
        np.mean([r.gt_inlier_ratio for r in results])
    )
    out["rollout/blackbox_time_mean"] = float(np.mean([r.time_s for r in results]))
    return out


def flat_metrics(summary: dict) -> dict[str, float]:
    """``eval/`` scalars of a validation summary (``eval/uniform/`` for the
    uniform-weights control of NG-RANSAC)."""
    out = {"eval/version": float(summary["version"]), "eval/pairs": summary["pairs"]}
    if summary.get("ngransac_version", -1) >= 0:
        out["eval/ngransac_version"] = float(summary["ngransac_version"])
    out.update(_scalars(summary, "eval/"))
    if "uniform" in summary:
        out.update(_scalars(summary["uniform"], "eval/uniform/"))
    return out


def _scalars(summary: dict, prefix: str) -> dict[str, float]:
    out = {f"{prefix}failures": float(summary["failures"])}
    for form in ("auc", "auc_yi"):
        for t, v in summary[form].items():
            out[f"{prefix}{form}@{t}"] = float(v)
    for k, v in summary["stats"].items():
        out[f"{prefix}{k}"] = float(v)
    return out


def plain(metrics: dict) -> dict:
    """Metrics as Python floats (what metrics.jsonl and the dashboard take)."""
    return {k: float(v) for k, v in metrics.items()}
