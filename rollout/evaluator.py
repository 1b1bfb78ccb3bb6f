"""Validation off the learner's critical path: a plain class (no Ray) holding its own
copy of the feature network, which the Ray evaluator actor wraps.

It applies a broadcast state dict only if its version is newer than the one it
holds, then runs the deterministic test procedure (DESIGN.md §2) on held-out pairs.
"""

from __future__ import annotations

import numpy as np
import torch

from common.config import Config
from common.data import build_dataset
from common.data.errors import BadInputError
from common.evaluation import NetworkMethod, eval_estimator_config, evaluate_pairs
from common.metrics import scene_summary
from common.models.registry import build_backbone


def numpy_state_dict(module: torch.nn.Module) -> dict[str, np.ndarray]:
    """A CPU numpy copy of a state dict: what goes into Ray's object store once."""
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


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
        dataset = build_dataset(config.data, "val")
        self.pairs, self.skipped = [], 0
        for i in range(len(dataset)):
            try:
                self.pairs.append(dataset[i])
            except BadInputError:
                self.skipped += 1  # counted, not fatal: validation uses the rest
        self.version = -1

    def load(self, state: dict[str, np.ndarray], version: int) -> bool:
        """Apply ``state`` if ``version`` is newer than the weights held."""
        if version <= self.version:
            return False
        self.model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
        self.version = version
        return True

    def evaluate(self, state: dict[str, np.ndarray] | None, version: int) -> dict:
        """Validation AUCs and statistics, tagged with the version they were computed
        with (the newest seen, if ``state`` was older)."""
        if state is not None:
            self.load(state, version)
        with torch.no_grad():
            records = evaluate_pairs(
                self.pairs, [self.method], self.estimator, seed=self.config.train.seed
            )[self.method.label]
        summary = scene_summary(records)
        summary["version"] = self.version
        summary["skipped_pairs"] = self.skipped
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
    """``eval/`` scalars of a validation summary."""
    out = {"eval/version": float(summary["version"]), "eval/pairs": summary["pairs"]}
    out["eval/failures"] = float(summary["failures"])
    for form in ("auc", "auc_yi"):
        for t, v in summary[form].items():
            out[f"eval/{form}@{t}"] = float(v)
    for k, v in summary["stats"].items():
        out[f"eval/{k}"] = float(v)
    return out


class InlineValidator:
    """The validator of ``workers = 0``: evaluates in the learner's process at once."""

    def __init__(self, config: Config) -> None:
        self.worker = ValidationWorker(config)
        self.done: list[dict] = []

    def submit(self, state: dict[str, np.ndarray], version: int) -> None:
        self.done.append(self.worker.evaluate(state, version))

    def poll(self, wait: bool = False) -> list[dict]:
        out, self.done = self.done, []
        return out

    def close(self) -> None:
        pass
