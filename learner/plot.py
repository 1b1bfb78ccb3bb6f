"""``rfp plot RUN_DIR``: the training curves from ``RUN_DIR/metrics.jsonl`` as PNGs,
no wandb needed.

Writes to ``RUN_DIR/plots/`` (or ``--output``):

- ``loss.png``: the task loss per step, mean and the 10-90 % band of the runs;
- ``pose_error.png``: the runs' pose error (median, 10-90 % band), the failure
  rate, and the validation AUC@5/10/20 when the run validated;
- ``throughput.png``: runs and pairs per second, and the step time split into
  data, forward + sampling, waiting for the black box and backward.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: Step-time parts of ``train_step`` (seconds), stacked in this order.
TIME_PARTS = {
    "system/data_time": "data",
    "system/forward_sampling_time": "forward + sampling",
    "system/wait_time": "wait for black box",
    "system/backward_time": "backward + optimiser",
}


def read_metrics(path: str | Path) -> list[dict]:
    """The JSON lines of a metrics file (a torn last line, from a killed job, is
    ignored; any other bad line is an error naming the file and the line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics file")
    lines = path.read_text().splitlines()
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines):
                break
            raise ValueError(f"{path}, line {i}: not JSON ({e.msg})") from None
        if not isinstance(row, dict) or "step" not in row:
            raise ValueError(f"{path}, line {i}: no 'step' field")
        out.append(row)
    return out


def series(rows: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of the rows that have ``key``, in file order."""
    pts = [(r["step"], r[key]) for r in rows if r.get(key) is not None]
    if not pts:
        return np.zeros(0), np.zeros(0)
    steps, values = zip(*pts, strict=True)
    return np.asarray(steps, np.float64), np.asarray(values, np.float64)


def _figure(panels: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0 * panels, 3.6), dpi=100)
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, panels, i + 1) for i in range(panels)]


def _band(ax, rows, prefix: str, label: str, centre: str) -> None:
    x, mid = series(rows, f"{prefix}_{centre}")
    _, lo = series(rows, f"{prefix}_q10")
    _, hi = series(rows, f"{prefix}_q90")
    if len(x):
        ax.plot(x, mid, label=f"{label} {centre}")
    if len(lo) == len(x) == len(hi) and len(x):
        ax.fill_between(x, lo, hi, alpha=0.25, label="10-90 % of runs")


def _finish(fig, axes, path: Path) -> Path:
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def plot_loss(rows: list[dict], path: Path) -> Path:
    fig, (ax,) = _figure(1)
    _band(ax, rows, "train/loss", "loss", "mean")
    ax.set_ylabel("task loss")
    ax.set_title("training loss")
    return _finish(fig, [ax], path)


def plot_pose_error(rows: list[dict], path: Path) -> Path:
    val = any("eval/auc@10" in r for r in rows)
    fig, axes = _figure(3 if val else 2)
    _band(axes[0], rows, "train/err", "pose error", "q50")
    axes[0].set_ylabel("max(e_R, e_t) [deg]")
    axes[0].set_title("pose error of the training runs")
    axes[1].plot(*series(rows, "train/failure_rate"), label="failure rate")
    axes[1].set_ylim(-0.02, 1.02)
    axes[1].set_title("failed runs")
    if val:
        for t in ("5", "10", "20"):
            axes[2].plot(*series(rows, f"eval/auc@{t}"), marker="o", label=f"AUC@{t}")
        axes[2].set_ylim(-0.02, 1.02)
        axes[2].set_title("validation")
    return _finish(fig, axes, path)


def plot_throughput(rows: list[dict], path: Path) -> Path:
    fig, axes = _figure(2)
    axes[0].plot(*series(rows, "system/runs_per_s"), label="runs / s")
    axes[0].plot(*series(rows, "system/pairs_per_s"), label="pairs / s")
    axes[0].set_title("throughput")
    parts = [(name, *series(rows, key)) for key, name in TIME_PARTS.items()]
    parts = [p for p in parts if len(p[1])]
    if parts and all(len(p[1]) == len(parts[0][1]) for p in parts):
        axes[1].stackplot(
            parts[0][1], *[p[2] for p in parts], labels=[p[0] for p in parts]
        )
    axes[1].set_ylabel("seconds")
    axes[1].set_title("step time")
    return _finish(fig, axes, path)


def main(run_dir: str | Path, output: str | Path | None = None) -> Path:
    """Write the three PNGs of ``run_dir``; returns the folder they are in."""
    run_dir = Path(run_dir)
    rows = read_metrics(run_dir / "metrics.jsonl")
    if not any("train/loss_mean" in r for r in rows):
        raise ValueError(f"{run_dir / 'metrics.jsonl'}: no training steps logged yet")
    out = Path(output) if output is not None else run_dir / "plots"
    out.mkdir(parents=True, exist_ok=True)
    plot_loss(rows, out / "loss.png")
    plot_pose_error(rows, out / "pose_error.png")
    plot_throughput(rows, out / "throughput.png")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a training run directory")
    parser.add_argument(
        "--output", help="folder for the PNGs (default RUN_DIR/plots)", default=None
    )


def run(args: argparse.Namespace) -> Path:
    return main(args.run_dir, args.output)
