"""Evaluation as plain classes (no Ray), which the Ray actors wrap: validation off
the learner's critical path (:class:`ValidationWorker`, with its own copies of the
networks) and the pair evaluator of ``rfp eval`` (:class:`PairEvaluator`).

It applies a broadcast (:func:`broadcast_state`: the feature network and, with
``estimator.name=ngransac``, the NG-RANSAC network) only if its version is newer
than the one it holds, then runs the deterministic test procedure (DESIGN.md §2)
on held-out pairs. With NG-RANSAC it validates twice on the same matches and
seeds: guided by the broadcast network (``eval/...``) and with uniform sampling
(``eval/uniform/...``), so the dashboard shows what the network itself adds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from common.config import Config, EstimatorConfig
from common.data import build_dataset
from common.data.errors import BadInputError
from common.data.multi import spread_indices
from common.eval_spec import EvalConfig, open_dataset, parse_data, parse_methods
from common.evaluation import (
    FeatureMethod,
    NetworkMethod,
    build_method,
    drop_matches,
    eval_estimator_config,
    evaluate_matches,
    evaluate_pair,
    json_record,
    pair_rng,
)
from common.metrics import pair_gt_inlier_mask, scene_summary
from common.models.ngransac import NGRansacNet, load_ngransac
from common.models.registry import build_backbone
from common.system import resolve_device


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


class InlineValidator:
    """The validator of ``workers = 0``: evaluates in the learner's process at once."""

    def __init__(self, config: Config) -> None:
        self.worker = ValidationWorker(config)
        self.done: list[dict] = []
        self.lost: list[dict] = []  # in-process, nothing is ever lost

    def submit(self, state: dict, version: int) -> None:
        self.done.append(self.worker.evaluate(state, version))

    def poll(self, wait: bool = False) -> list[dict]:
        out, self.done = self.done, []
        return out

    def close(self) -> None:
        pass


class PairEvaluator:
    """Everything one process needs to evaluate pairs: the methods, the estimator,
    NG-RANSAC's network and the opened datasets. Built in the driver for
    ``--workers 0`` and once per Ray actor otherwise; both give the same records,
    since each pair's estimator seed depends on its running index only."""

    def __init__(self, cfg: EvalConfig, quiet: bool = False) -> None:
        device = resolve_device(cfg.device)
        self.specs = parse_methods(cfg.features, cfg.weights)
        self.methods: list[FeatureMethod] = []
        for s in self.specs:
            m = build_method(
                s.features,
                s.weights,
                s.label,
                device,
                cfg.max_keypoints,
                cfg.nms_radius,
                cfg.detection if s.features == "xfeat" else "paper",
            )
            if m.source and not quiet:
                print(f"{s.label}: {m.source}", file=sys.stderr)
            self.methods.append(m)
        self.est_cfg = eval_estimator_config(
            EstimatorConfig(name=cfg.estimator, ngransac_weights=cfg.ngransac_weights)
        )
        self.ngransac = None
        if cfg.estimator == "ngransac":
            self.ngransac = load_ngransac(cfg.ngransac_weights).to(device).eval()
        self.datasets = []
        #: Folders that could not be opened (their listing is bad): index -> error.
        self.open_errors: dict[int, BadInputError] = {}
        for d, text in enumerate(cfg.data):
            spec = parse_data(text)
            try:
                ds = open_dataset(spec, cfg)
            except BadInputError as e:
                self.open_errors[d] = e
                ds = _Unreadable(spec.path)
            n = len(ds) if cfg.max_pairs is None else min(len(ds), cfg.max_pairs)
            self.datasets.append((spec, ds, n))
        self.seed = cfg.seed

    def items(self) -> list[tuple[int, int, int]]:
        """``(dataset, pair, running index)`` of every pair to evaluate."""
        out, index = [], 0
        for d, (_, _, n) in enumerate(self.datasets):
            for i in range(n):
                out.append((d, i, index))
                index += 1
        return out

    def bad_entries(self) -> list[dict]:
        """Every bad entry of every folder, found by reading each pair once before
        anything is evaluated: ``{"data", "pair", "name", "file", "line",
        "field", "reason"}`` (``pair`` None for a folder that cannot be opened or
        a frame its reader dropped)."""
        out = []
        for d, (spec, ds, n) in enumerate(self.datasets):
            if d in self.open_errors:
                out.append(_entry(spec.path, None, None, self.open_errors[d]))
                continue
            for name, error in getattr(ds, "bad_frames", {}).items():
                out.append(_entry(spec.path, None, f"frame {name}", error))
            for i in range(n):
                try:
                    ds[i]
                except BadInputError as e:
                    name = ds.pair_name(i) if hasattr(ds, "pair_name") else str(i)
                    out.append(_entry(spec.path, i, name, e))
        return out

    def evaluate(self, d: int, i: int, index: int) -> dict[str, dict]:
        """Records of one pair, per method label."""
        ds = self.datasets[d][1]
        pair = ds[i]
        images = _images(ds, i)
        with torch.no_grad():
            out = {
                m.label: json_record(
                    evaluate_pair(
                        pair, m, self.est_cfg, pair_rng(self.seed, index), self.ngransac
                    )
                )
                for m in self.methods
            }
        if images is not None:
            for record in out.values():
                record["images"] = images
        return out

    def evaluate_variants(
        self,
        d: int,
        i: int,
        index: int,
        variants: dict[str, tuple[bool, float]],
        seeds: list[int],
    ) -> dict[str, dict[str, list[dict]]]:
        """``rfp headroom``'s records of one pair: ``{method label: {variant:
        [record per seed]}}``. Each network matches the pair once; a variant
        ``(true, fraction)`` is :func:`common.evaluation.drop_matches` of those
        matches, estimated under each seed with ``rfp eval``'s generator of that
        seed, so ``(False, 0.0)`` gives ``evaluate``'s records under it."""
        ds = self.datasets[d][1]
        pair = ds[i]
        images = _images(ds, i)
        out: dict[str, dict[str, list[dict]]] = {}
        for method in self.methods:
            with torch.no_grad():
                matches = method.match(pair)
            m0, m1 = matches.kpts0[matches.idx0], matches.kpts1[matches.idx1]
            gt = pair_gt_inlier_mask(pair, m0, m1)  # (K,)
            out[method.label] = {name: [] for name in variants}
            for s in seeds:
                # A removal order per seed: which matches go moves the AUC by
                # points at small fractions, and the seeds average it with
                # RANSAC's luck. Within a seed the variants nest. Its own stream
                # (the trailing 1): pair_rng(s, index) is RANSAC's.
                rng = np.random.default_rng([s, index, 1])
                order = rng.permutation(len(gt))
                for name, (true, fraction) in variants.items():
                    kept = drop_matches(matches, gt, true, fraction, order)
                    rec = json_record(
                        evaluate_matches(
                            pair, kept, self.est_cfg, pair_rng(s, index), self.ngransac
                        )
                    )
                    if images is not None:
                        rec["images"] = images
                    out[method.label][name].append(rec)
        return out


def _images(ds, i: int) -> list[str] | None:
    """The pair's two images, for rfp compare's interval over images (pairs
    sharing an image are not independent); the readers all name them."""
    return list(ds.pair_images(i)) if hasattr(ds, "pair_images") else None


class _Unreadable:
    """The empty dataset of a folder whose listing is bad (reported, not read)."""

    def __init__(self, path: str) -> None:
        self.scene = Path(path).resolve().name

    def __len__(self) -> int:
        return 0


def _entry(data: str, pair: int | None, name: str | None, e: BadInputError) -> dict:
    return {
        "data": data,
        "pair": pair,
        "name": name,
        "file": e.file,
        "line": e.line,
        "field": e.field,
        "reason": e.reason,
    }
