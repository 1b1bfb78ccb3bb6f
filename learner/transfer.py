"""Does the reward's gradient on the training pairs point where it points on
held-out pairs? (``rfp diagnose --what transfer``, issue 15)

With ``mu_A`` the mean REINFORCE gradient of the expected pose loss over the
training pairs and ``mu_B`` over the held-out ones, a step ``-lr mu_A`` lowers the
training loss by ``lr ||mu_A||^2`` and the held-out loss by ``lr mu_A . mu_B`` (to
first order). Their quotient, the **transfer ratio** ``mu_A . mu_B / ||mu_A||^2``,
is what the held-out pairs gain per unit the training pairs gain: 1 when they move
together, 0 when the training gradient is orthogonal to what the held-out pairs
ask for, below 0 when it hurts them. It is what a run in the paper's regime (a
small learning rate over many pairs, the update noise averaged out) follows, so
it says whether that regime can help before any such run is paid for.

From ``K`` estimates on each pair, only the pairs' mean gradients ``x_p`` enter:

- ``mean_A . mean_B`` is unbiased for ``mu_A . mu_B``: the two sets' draws and
  pairs are independent;
- ``||mean||^2 - tr Var(x_p) / P`` is unbiased for ``||mu||^2`` (as in
  :func:`learner.snr.snr_from_samples`; ``Var`` over the pairs, ddof 1, so the
  spread between pairs counts as noise and ``mu`` is the population's mean).

Intervals: a bootstrap over pairs, each set resampled on its own, computed from
the pairs' Gram matrices (so a resample costs ``P^2``, not ``P D``). They are
conservative where the noise dominates, as a resampled product carries the noise
of both plug-in means (98-100 % coverage in the tests' simulations). Memory: the
pairs' means, ``(P + Q) D`` float64 per group and again for ``all``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from common.bootstrap import percentile_interval
from common.config import Config
from learner.measuring import measuring, scene_indices
from learner.snr import collect_grads


def pair_means(samples: Iterable[Iterable[np.ndarray]]) -> np.ndarray:
    """``(P, D)``: each pair's mean of its flat gradient estimates."""
    return np.stack(
        [np.mean(np.stack([np.asarray(g, np.float64) for g in s]), 0) for s in samples]
    )


def _stats(w_a, w_b, gaa, gbb, gab, spread=None) -> dict[str, np.ndarray]:
    """Cross product, both signals, cosine and ratio for weight rows ``w_a (R, P)``
    and ``w_b (R, Q)`` (each row sums to 1) on the Gram matrices. ``spread``: for
    bootstrap rows, the full sets' ``(c_A, c_B)``, ``c = mean ||x_p||^2 -
    ||mean||^2``."""
    p, q = w_a.shape[1], w_b.shape[1]
    cross = np.einsum("rp,pq,rq->r", w_a, gab, w_b)
    norm_a = np.einsum("rp,pq,rq->r", w_a, gaa, w_a)  # ||mean_A||^2
    norm_b = np.einsum("rp,pq,rq->r", w_b, gbb, w_b)
    if spread is None:
        # tr Var(x_p) / P = c / (P - 1)
        sig_a = norm_a - (w_a @ np.diag(gaa) - norm_a) / (p - 1)
        sig_b = norm_b - (w_b @ np.diag(gbb) - norm_b) / (q - 1)
    else:
        # A resample's ||mean*||^2 exceeds ||mean||^2 by c / P on average: taken
        # off as well, so the draws centre on the estimate (a percentile interval
        # of the uncorrected draws covered the truth 2 times in 3).
        c_a, c_b = spread
        sig_a = norm_a - c_a / p - c_a / (p - 1)
        sig_b = norm_b - c_b / q - c_b / (q - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.where(
            (sig_a > 0) & (sig_b > 0), cross / np.sqrt(sig_a * sig_b), np.nan
        )
        ratio = np.where(sig_a > 0, cross / sig_a, np.nan)
    return {
        "cross": cross,
        "signal_a": sig_a,
        "signal_b": sig_b,
        "cos": cos,
        "ratio": ratio,
    }


def transfer(
    means_a: np.ndarray, means_b: np.ndarray, resamples: int = 2000, seed: int = 0
) -> dict:
    """The estimates of the module docstring from pair means ``(P, D)`` and
    ``(Q, D)`` (``P, Q >= 2``), each with a 95 % percentile interval over
    ``resamples`` bootstrap draws of the pairs (NaN draws, where a signal is not
    positive, left out of the cosine's and ratio's)."""
    a, b = np.asarray(means_a, np.float64), np.asarray(means_b, np.float64)
    P, Q = len(a), len(b)
    if P < 2 or Q < 2 or a.shape[1] != b.shape[1]:
        raise ValueError("need >= 2 pairs in each set, gradients of one size")
    gaa, gbb, gab = a @ a.T, b @ b.T, a @ b.T
    point = _stats(np.full((1, P), 1 / P), np.full((1, Q), 1 / Q), gaa, gbb, gab)
    spread = (
        float(np.mean(np.diag(gaa)) - gaa.mean()),
        float(np.mean(np.diag(gbb)) - gbb.mean()),
    )
    rng = np.random.default_rng(seed)
    w_a = _counts(rng.integers(0, P, (resamples, P)), P)
    w_b = _counts(rng.integers(0, Q, (resamples, Q)), Q)
    boot = _stats(w_a, w_b, gaa, gbb, gab, spread)
    out = {}
    for key, value in point.items():
        draws = boot[key][np.isfinite(boot[key])]
        lo, hi = percentile_interval(draws) if len(draws) else (math.nan, math.nan)
        out[key] = {
            "value": float(value[0]),
            "low": float(lo),
            "high": float(hi),
            "finite_draws": int(len(draws)),
        }
    out["pairs_a"], out["pairs_b"] = P, Q
    # tr Var(x_p), ddof 1: one pair's noise around the mean (sampling and the
    # spread between pairs); noise / ||mu||^2 pairs make the mean stand out.
    out["noise_a"], out["noise_b"] = spread[0] * P / (P - 1), spread[1] * Q / (Q - 1)
    return out


def _counts(idx: np.ndarray, n: int) -> np.ndarray:
    """``(R, n)`` bootstrap weights (counts / n) from ``(R, n)`` drawn indices."""
    w = np.zeros((len(idx), n))
    np.add.at(w, (np.arange(len(idx))[:, None], idx), 1.0)
    return w / n


def by_scene(
    means_a: np.ndarray,
    scenes_a: Sequence[str],
    means_b: np.ndarray,
    scenes_b: Sequence[str] = (),
    **kw,
) -> dict[str, dict]:
    """:func:`transfer` of each training scene's pairs (those with >= 2) against
    all held-out pairs (``train NAME``): which scenes' gradients point where the
    held-out ones' do; with ``scenes_b``, also of all training pairs against each
    held-out scene's (``held out NAME``): which held-out scenes they help."""
    out = {}
    for name, rows in scene_indices(scenes_a).items():
        if len(rows) >= 2:
            out[f"train {name}"] = transfer(means_a[rows], means_b, **kw)
    for name, rows in scene_indices(scenes_b).items():
        if len(rows) >= 2:
            out[f"held out {name}"] = transfer(means_a, means_b[rows], **kw)
    return out


def transfer_table(result: dict) -> str:
    """Markdown: per group (and per scene of ``all``), each estimate with its
    interval, and one pair's noise. The ratio and cosine divide by the signals:
    where a signal's interval reaches 0 they are shown as not resolved."""
    keys = ("ratio", "cos", "cross", "signal_a", "signal_b")
    head = (
        "| group | pairs (train, held out) | transfer ratio | cosine "
        "| mu_A . mu_B | mu_A . mu_A | mu_B . mu_B | noise per pair (train, held out) |"
    )
    lines = [head, "|---" * 8 + "|"]

    def cell(r, k):
        resolved = {
            "ratio": r["signal_a"]["low"] > 0,
            "cos": r["signal_a"]["low"] > 0 and r["signal_b"]["low"] > 0,
        }
        if not resolved.get(k, True):
            return "not resolved"
        return f"{r[k]['value']:.3g} [{r[k]['low']:.3g}, {r[k]['high']:.3g}]"

    def row(name, r):
        cells = [cell(r, k) for k in keys]
        noise = f"{r['noise_a']:.3g}, {r['noise_b']:.3g}"
        return (
            f"| {name} | {r['pairs_a']}, {r['pairs_b']} | "
            + " | ".join(cells)
            + f" | {noise} |"
        )

    for name, r in result["groups"].items():
        lines.append(row(name, r))
    for scene, r in result.get("scenes", {}).items():
        lines.append(row(f"{result['scene_group']}, {scene}", r))
    return "\n".join(lines)


def summarise(
    means: dict[str, tuple[np.ndarray, np.ndarray]],
    scenes_a: list[str],
    scenes_b: list[str],
) -> dict:
    """From each group's pair means ``(P, D)`` and ``(Q, D)``: :func:`transfer`
    per group (with its parameter count) and, for ``all``, per scene of either
    split (:func:`by_scene`)."""
    groups = {n: transfer(a, b) for n, (a, b) in means.items()}
    for n in groups:
        groups[n]["parameters"] = int(means[n][0].shape[1])
    a, b = means["all"]
    return {
        "groups": groups,
        "scene_group": "all",
        "scenes": by_scene(a, scenes_a, b, scenes_b),
    }


def measure(
    config: Config,
    pairs_a: list,
    pairs_b: list,
    estimates: int,
    extra: tuple[str, ...] = (),
) -> tuple[dict, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """:func:`transfer` per group of the training pairs' (``pairs_a``) mean
    gradient against the held-out pairs' (``pairs_b``), and per scene of either
    for ``all`` (:func:`by_scene`); the draws of the two sets never overlap. Also
    returns each group's pair means, ``(P, D)`` and ``(Q, D)``."""
    t0 = time.perf_counter()
    with measuring(config) as (learner, blackbox):
        ga, la = collect_grads(
            learner,
            blackbox,
            pairs_a,
            estimates,
            extra,
            label="transfer, train",
            means_only=True,
        )
        gb, lb = collect_grads(
            learner,
            blackbox,
            pairs_b,
            estimates,
            extra,
            first_step=len(pairs_a) * estimates,
            label="transfer, held out",
            means_only=True,
        )
    seconds = (time.perf_counter() - t0) / max(
        1, (len(pairs_a) + len(pairs_b)) * estimates
    )
    means = {n: (pair_means(ga[n]), pair_means(gb[n])) for n in ga}
    scenes_a, scenes_b = [p.scene for p in pairs_a], [p.scene for p in pairs_b]
    return {
        **summarise(means, scenes_a, scenes_b),
        "loss_mean": {
            "train": float(np.mean(sum(la, []))),
            "held_out": float(np.mean(sum(lb, []))),
        },
        "seconds_per_estimate": seconds,
    }, means


def run(
    config: Config,
    pairs_a: list,
    pairs_b: list,
    estimates: int,
    extra: tuple[str, ...],
    out: Path,
    meta: dict,
) -> Path:
    """``rfp diagnose --what transfer``: writes ``transfer.json``,
    ``transfer.md`` and the pair means (``transfer_means.npz``: ``GROUP/train``,
    ``GROUP/held_out``, rows in the order of the JSON's pairs, for other splits of
    the pairs and :func:`pool` afterwards) into ``out``; returns the JSON path."""
    result, means = measure(config, pairs_a, pairs_b, estimates, extra)
    result["config"] = meta
    result["estimates"] = estimates
    result["pairs"] = {
        "train": [f"{p.scene}/{p.name}" for p in pairs_a],
        "held_out": [f"{p.scene}/{p.name}" for p in pairs_b],
    }
    return _write(result, means, out)


def pool(folders: Sequence[str], out: Path) -> Path:
    """``rfp diagnose --what transfer --pool DIR ...``: replicates of the same
    pairs (each its own ``train.seed``, so its own draws), their pair means
    averaged pair by pair, weighted by each one's estimates per pair, then
    :func:`transfer` on them as if one run had taken all the estimates. Writes
    what :func:`run` writes; returns the JSON path."""
    runs = []
    for folder in folders:
        path = Path(folder) / "transfer.json"
        result = json.loads(path.read_text())
        if "estimates" not in result:
            raise ValueError(
                f"{path}: estimates: missing (a measurement written "
                "before pooling existed); measure it again"
            )
        runs.append((path, result, dict(np.load(Path(folder) / "transfer_means.npz"))))
    first_path, first, first_means = runs[0]
    for i, (path, result, means) in enumerate(runs):
        if result["pairs"] != first["pairs"]:
            raise ValueError(f"{path}: pairs: not those of {first_path}")
        if set(means) != set(first_means):
            raise ValueError(
                f"{path}: groups: {sorted(means)} against "
                f"{first_path}'s {sorted(first_means)}"
            )
        for other_path, _, other in runs[:i]:
            if np.array_equal(means["all/train"], other["all/train"]):
                # The same seed draws the same samples: pooled, they would count
                # as independent estimates and shrink the intervals falsely.
                raise ValueError(
                    f"{path}: the same draws as {other_path} (the same "
                    "train.seed?); each replicate needs its own"
                )
    total = sum(r["estimates"] for _, r, _ in runs)
    names = dict.fromkeys(key.rsplit("/", 1)[0] for key in first_means)
    means = {
        n: tuple(
            sum(r["estimates"] * m[f"{n}/{side}"] for _, r, m in runs) / total
            for side in ("train", "held_out")
        )
        for n in names
    }
    scenes = {k: [p.rsplit("/", 1)[0] for p in v] for k, v in first["pairs"].items()}
    result = {
        **summarise(means, scenes["train"], scenes["held_out"]),
        "config": first["config"],
        "estimates": total,
        "pooled_from": [str(f) for f in folders],
        "pairs": first["pairs"],
    }
    return _write(result, means, out)


def _write(result: dict, means: dict, out: Path) -> Path:
    arrays = {
        f"{n}/{side}": m
        for n, ab in means.items()
        for side, m in zip(("train", "held_out"), ab, strict=True)
    }
    # Uncompressed: gradient means hardly compress (XFeat's 127 MB to 77 MB) and
    # zlib took 14 s a write; the file is read back only by --pool.
    np.savez(out / "transfer_means.npz", **arrays)
    (out / "transfer.json").write_text(json.dumps(result, indent=1))
    table = transfer_table(result)
    (out / "transfer.md").write_text(table + "\n")
    print(table)
    return out / "transfer.json"
