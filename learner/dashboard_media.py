"""What the training dashboard shows besides scalars (no wandb here: pictures are
arrays, written as PNGs to ``RUN_DIR/images/`` and handed to the dashboard).

Every ``wandb.image_every`` steps and at step 0, on a fixed validation pair (the
first readable one): the matches of the test procedure, ground-truth inliers green
and outliers red; the key-point distribution ``P(x)`` of both images; its change
since step 0 (kept in ``images/heatmap_step0.npz``, so a resumed run compares with
the same start); a histogram of the pose errors of the training runs since the last
pictures. Each validation result: a per-scene table, cumulative error curves (the
AUC curves: AUC@T is the area under them up to T) and a histogram of its errors.

PNG names: ``step_SSSSSS_{matches,heatmap,heatmap_change,train_errors}.png`` and
``eval_step_SSSSSS_{cumulative_errors,errors}.png``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from common.config import Config
from common.data import build_dataset
from common.data.errors import BadInputError
from common.evaluation import (
    NetworkMethod,
    eval_estimator_config,
    evaluate_pair,
    pair_rng,
)
from common.metrics import cumulative_curve
from common.viz import (
    heatmap_difference,
    keypoint_distribution,
    match_caption,
    matches_picture,
    plot_cumulative_errors,
    save_png,
    side_by_side,
)
from learner.dashboard import Curves, Dashboard
from rollout.evaluator import PairEvaluator

SCENE_COLUMNS = [
    "scene", "pairs", "failures", "auc@5", "auc@10", "auc@20",
    "auc_yi@5", "auc_yi@10", "auc_yi@20",
    "keypoints", "matches", "inlier_ratio", "gt_inlier_ratio",
]  # fmt: skip


def caption(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` with a white bar of ``text`` on top."""
    bar = np.full((22, image.shape[1], 3), 255, dtype=np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.45
    # Shrink a long caption to the picture's width instead of cutting it off.
    while (
        scale > 0.2 and cv2.getTextSize(text, font, scale, 1)[0][0] > image.shape[1] - 8
    ):
        scale *= 0.9
    cv2.putText(bar, text, (4, 15), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def render_heatmap(image: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """``P(x)`` ``(H, W)`` over the greyed image, on a log scale (the distribution
    spans orders of magnitude; a linear scale shows only its top peaks)."""
    logp = np.log(np.maximum(np.asarray(prob, np.float64), 1e-300))
    lo, hi = np.percentile(logp, [5.0, 99.9])
    v = np.clip((logp - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    colour = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    colour = cv2.cvtColor(colour, cv2.COLOR_BGR2RGB).astype(np.float32)
    grey = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2GRAY)
    grey = np.repeat(grey[..., None], 3, axis=2).astype(np.float32)
    return (0.35 * grey + 0.65 * colour).clip(0, 255).astype(np.uint8)


def histogram_picture(
    errors, title: str, max_deg: float = 180.0, bins: int = 36
) -> np.ndarray:
    """Histogram of pose errors (degrees; failures at 180) as an RGB image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    counts, edges = error_histogram(errors, bins, max_deg)
    fig = Figure(figsize=(4.5, 3.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.stairs(counts, edges, fill=True, color="tab:blue")
    ax.set_xlabel("pose error max(e_R, e_t) [deg]")
    ax.set_ylabel("runs")
    median = float(np.median(errors)) if len(errors) else float("nan")
    ax.set_title(f"{title} (n={counts.sum()}, median {median:.1f})", fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    return np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])


def error_histogram(errors, bins: int = 36, max_deg: float = 180.0):
    """``(counts, edges)`` of pose errors on fixed 5-degree bins over [0, 180]."""
    e = np.clip(np.asarray(errors, np.float64), 0.0, max_deg)
    return np.histogram(e, bins=bins, range=(0.0, max_deg))


def scene_rows(summary: dict) -> list[list]:
    """The rows of the per-scene validation table (:data:`SCENE_COLUMNS`): the
    scenes of ``summary["scenes"]``, then ``all`` if there are several."""
    scenes = dict(summary.get("scenes") or {})
    if len(scenes) != 1:  # one scene: "all" would repeat it
        scenes["all"] = summary
    rows = []
    for name, s in scenes.items():
        a, y, st = s["auc"], s["auc_yi"], s["stats"]
        rows.append(
            [name, int(s["pairs"]), int(s["failures"])]
            + [float(a[t]) for t in ("5", "10", "20")]
            + [float(y[t]) for t in ("5", "10", "20")]
            + [float(st[k]) for k in SCENE_COLUMNS[9:]]
        )
    return rows


def scene_errors(summary: dict) -> dict[str, list[float]]:
    """Per-pair errors by scene, then ``all`` if there are several."""
    out = {n: list(s["errors"]) for n, s in (summary.get("scenes") or {}).items()}
    if len(out) != 1:
        out["all"] = list(summary["errors"])
    return out


class TrainingMedia:
    """The training loop's pictures and validation tables (see the module doc)."""

    def __init__(self, config: Config, run_dir: Path, dashboard: Dashboard) -> None:
        self.config = config
        self.every = int(config.wandb.image_every)
        self.dir = Path(run_dir) / "images"
        self.dashboard = dashboard
        self.errors: list[float] = []
        self.since = 1  # first step of the runs in ``errors``
        self.pair = self._fixed_pair(config) if self.every > 0 else None
        self.estimator = eval_estimator_config(config.estimator)

    @staticmethod
    def _fixed_pair(config: Config):
        dataset = build_dataset(config.data, "val")
        for i in range(len(dataset)):
            try:
                return dataset[i]
            except BadInputError:
                continue  # the next readable pair is as good
        print("dashboard: no readable validation pair; no pictures")
        return None

    def begin(self, step: int, model, ngransac=None) -> None:
        """Before the first step (of the run or of a resumed job): the step-0
        pictures, which hold the baseline heat maps."""
        self.since = step + 1
        if step == 0:
            self.on_step(0, model, ngransac)

    def due(self, step: int) -> bool:
        return self.pair is not None and step % self.every == 0

    def add_errors(self, errors) -> None:
        """Pose errors of training runs, for the next histogram."""
        if self.every > 0:
            self.errors.extend(float(e) for e in errors)

    def on_step(self, step: int, model, ngransac=None) -> dict[str, np.ndarray]:
        """Pictures at ``step`` if it is due: written, logged and returned."""
        if not self.due(step):
            return {}
        pictures = self.pair_pictures(step, model, ngransac)
        images = {f"eval/pair_{k}": v for k, v in pictures.items()}
        histograms = {}
        if self.errors:
            pictures["train_errors"] = histogram_picture(
                self.errors, f"training runs, steps {self.since}..{step}"
            )
            images["train/err_hist_picture"] = pictures["train_errors"]
            histograms["train/err_hist"] = error_histogram(self.errors)
        for name, pic in pictures.items():
            save_png(self.dir / f"step_{step:06d}_{name}.png", pic)
        self.dashboard.log_media(step, images=images, histograms=histograms)
        self.errors, self.since = [], step + 1
        return pictures

    def pair_pictures(self, step: int, model, ngransac=None) -> dict[str, np.ndarray]:
        """Matches, heat map and heat-map change of the fixed pair under ``model``."""
        pair = self.pair
        nets = [m for m in (model, ngransac) if m is not None]
        modes = [m.training for m in nets]
        for m in nets:
            m.eval()  # no batch-norm statistics move, no dropout in the pictures
        try:
            with torch.no_grad():
                heat = [
                    keypoint_distribution(model, im)
                    for im in (pair.image0, pair.image1)
                ]
                method = NetworkMethod(model, self.config.model.backbone)
                record = evaluate_pair(
                    pair, method, self.estimator, pair_rng(self.config.train.seed, 0),
                    ngransac,
                )  # fmt: skip
        finally:
            for m, mode in zip(nets, modes, strict=True):
                m.train(mode)
        base_step, base = self._baseline(step, heat)
        images = (pair.image0, pair.image1)
        return {
            "matches": matches_picture(
                pair, record, match_caption(pair, record, f"step {step}") + " (green)"
            ),
            "heatmap": caption(
                side_by_side(
                    *(render_heatmap(i, h) for i, h in zip(images, heat, strict=True))
                ),
                f"step {step}: key-point distribution P(x), log scale",
            ),
            "heatmap_change": caption(
                side_by_side(
                    *(
                        heatmap_difference(i, b, h)
                        for i, b, h in zip(images, base, heat, strict=True)
                    )
                ),
                f"change of P(x) from step {base_step} to step {step}",
            ),
        }

    def _baseline(self, step: int, heat: list[np.ndarray]):
        """The step-0 heat maps (the current ones if none were saved yet)."""
        path = self.dir / "heatmap_step0.npz"
        if path.exists():
            z = np.load(path)
            return int(z["step"]), [z["heat0"], z["heat1"]]
        self.dir.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, step=step, heat0=heat[0], heat1=heat[1])
        return step, heat

    def on_validation(self, summary: dict, step: int) -> dict[str, np.ndarray]:
        """A validation result: the per-scene table, the cumulative error curves and
        an error histogram (PNGs and wandb), logged at ``step``."""
        errors = scene_errors(summary)
        version = summary["version"]
        pictures = {
            "cumulative_errors": plot_cumulative_errors(
                errors, title=f"validation, policy version {version}"
            ),
            "errors": histogram_picture(
                summary["errors"], f"validation, policy version {version}"
            ),
        }
        for name, pic in pictures.items():
            save_png(self.dir / f"eval_step_{step:06d}_{name}.png", pic)
        x = np.linspace(0.0, 30.0, 61)
        curves = {
            name: cumulative_curve(e, 30.0, len(x))[1] for name, e in errors.items()
        }
        self.dashboard.log_media(
            step,
            images={f"eval/{k}": v for k, v in pictures.items()},
            histograms={"eval/err_hist": error_histogram(summary["errors"])},
            tables={"eval/scenes": (SCENE_COLUMNS, scene_rows(summary))},
            curves={
                "eval/auc_curve": Curves(x, curves, "P(error <= x)", "error [deg]")
            },
        )
        return pictures


def actor_memory(*parts) -> dict[str, float]:
    """Peak resident memory of the Ray actors behind ``parts`` (a rollout pool, an
    async validator: anything with ``info()``); in-process parts have none."""
    out: dict[str, float] = {}
    for name, part in zip(("rollout", "evaluator"), parts, strict=False):
        info = getattr(part, "info", None)
        if info is None:
            continue
        got = info()
        got = got if isinstance(got, list) else [got]
        rss = [float(g["peak_rss_mb"]) for g in got]
        out[f"system/{name}_peak_rss_mb_max"] = max(rss)
    return out


def eval_match_pictures(cfg, pairs_per_folder: int = 1) -> dict[str, np.ndarray]:
    """Match pictures of ``rfp eval`` (a :class:`common.eval_spec.EvalConfig`): the
    first pairs of each ``--data`` folder under each method, ground-truth inliers
    green, keyed ``SCENE/PAIR/LABEL``. The methods, estimator and seeds are those
    of the evaluation (:class:`rollout.evaluator.PairEvaluator`, ``--detection``
    included), so the caption's error is the one in results.json. A pair that
    cannot be read gets no picture; the evaluation reports it."""
    ev = PairEvaluator(cfg, quiet=True)
    out: dict[str, np.ndarray] = {}
    for d, i, index in ev.items():
        if i >= pairs_per_folder:
            continue
        ds = ev.datasets[d][1]
        try:
            pair = ds[i]
        except BadInputError:
            continue
        for m in ev.methods:
            with torch.no_grad():
                rec = evaluate_pair(
                    pair, m, ev.est_cfg, pair_rng(ev.seed, index), ev.ngransac
                )
            title = match_caption(pair, rec, m.label)
            key, k = f"{ds.scene}/{pair.name}/{m.label}", 1
            while key in out:  # the same folder or scene name given twice
                k += 1
                key = f"{ds.scene}#{k}/{pair.name}/{m.label}"
            out[key] = matches_picture(pair, rec, title)
    return out
