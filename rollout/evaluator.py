"""Validation off the learner's critical path: a plain class (no Ray) holding its own
copies of the networks, which the Ray evaluator actor wraps.

It applies a broadcast (:func:`broadcast_state`: the feature network and, with
``estimator.name=ngransac``, the NG-RANSAC network) only if its version is newer
than the one it holds, then runs the deterministic test procedure (DESIGN.md §2)
on held-out pairs. With NG-RANSAC it validates twice on the same matches and
seeds: guided by the broadcast network (``eval/...``) and with uniform sampling
(``eval/uniform/...``), so the dashboard shows what the network itself adds.
"""

from __future__ import annotations

import numpy as np
import torch

from common.config import Config
from common.data import build_dataset
from common.data.errors import BadInputError
from common.data.multi import spread_indices
from common.evaluation import (
    NetworkMethod,
    eval_estimator_config,
    evaluate_matches,
    json_record,
    pair_rng,
)
from common.metrics import scene_summary
from common.models.registry import build_backbone


def numpy_state_dict(module: torch.nn.Module) -> dict[str, np.ndarray]:
    """A CPU numpy copy of a state dict: what goes into Ray's object store once."""
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def broadcast_state(
    model: torch.nn.Module, ngransac: torch.nn.Module | None = None
) -> dict[str, dict[str, np.ndarray] | None]:
    """What the learner broadcasts: every network an evaluator runs (DESIGN.md §3),
    ``{"model": ..., "ngransac": ... or None}`` as numpy state dicts."""
    return {
        "model": numpy_state_dict(model),
        "ngransac": numpy_state_dict(ngransac) if ngransac is not None else None,
    }


def _torch_state(state: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.asarray(v)) for k, v in state.items()}


class ValidationWorker:
    """Validates broadcast weights on the held-out split of ``config.data``."""

    def __init__(self, config: Config, limit_threads: bool = False) -> None:
        # Only the actor owns its process; in-process (InlineValidator) the
        # learner's thread count must stay as it is.
        if limit_threads:
            torch.set_num_threads(1)
        self.config = config
        model, _ = build_backbone(config.model)
        self.model = model.eval()
        self.method = NetworkMethod(self.model, config.model.backbone)
        self.estimator = eval_estimator_config(config.estimator)
        self.ngransac = None
        if config.estimator.name == "ngransac":
            from common.models.ngransac import NGRansacNet

            # Its weights always come with the first broadcast.
            self.ngransac = NGRansacNet().eval()
        dataset = build_dataset(config.data, "val")
        self.pairs, self.skipped = [], 0
        for i in spread_indices(len(dataset), config.data.val_max_pairs):
            try:
                self.pairs.append(dataset[i])
            except BadInputError:
                self.skipped += 1  # counted, not fatal: validation uses the rest
        self.version = -1
        self.ngransac_version = -1

    def load(self, state: dict, version: int) -> bool:
        """Apply a :func:`broadcast_state` if ``version`` is newer than the weights
        held."""
        if version <= self.version:
            return False
        self.model.load_state_dict(_torch_state(state["model"]))
        self.version = version
        if self.ngransac is not None and state.get("ngransac") is not None:
            self.ngransac.load_state_dict(_torch_state(state["ngransac"]))
            self.ngransac_version = version
        return True

    def evaluate(self, state: dict | None, version: int) -> dict:
        """Validation AUCs and statistics, tagged with the versions of the networks
        they were computed with (the newest seen, if ``state`` was older);
        ``uniform`` holds the same validation with uniform NG-RANSAC weights."""
        if state is not None:
            self.load(state, version)
        guided, uniform = [], []
        seed = self.config.train.seed
        with torch.no_grad():
            for index, pair in enumerate(self.pairs):
                matches = self.method.match(pair)
                rec = evaluate_matches(
                    pair, matches, self.estimator, pair_rng(seed, index), self.ngransac
                )
                guided.append(json_record(rec))
                if self.ngransac is not None:
                    rec = evaluate_matches(
                        pair, matches, self.estimator, pair_rng(seed, index), None
                    )
                    uniform.append(json_record(rec))
        summary = _summary(guided)
        summary["version"] = self.version
        summary["ngransac_version"] = self.ngransac_version
        summary["skipped_pairs"] = self.skipped
        if uniform:
            summary["uniform"] = _summary(uniform)
        return summary


def _summary(records: list[dict]) -> dict:
    summary = scene_summary(records)
    summary["errors"] = [r["error"] for r in records]
    by_scene: dict[str, list[dict]] = {}
    for r in records:
        by_scene.setdefault(r["scene"], []).append(r)
    summary["scenes"] = {
        s: {**scene_summary(rs), "errors": [r["error"] for r in rs]}
        for s, rs in by_scene.items()
    }
    return summary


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


class InlineValidator:
    """The validator of ``workers = 0``: evaluates in the learner's process at once."""

    def __init__(self, config: Config) -> None:
        self.worker = ValidationWorker(config)
        self.done: list[dict] = []

    def submit(self, state: dict, version: int) -> None:
        self.done.append(self.worker.evaluate(state, version))

    def poll(self, wait: bool = False) -> list[dict]:
        out, self.done = self.done, []
        return out

    def close(self) -> None:
        pass
