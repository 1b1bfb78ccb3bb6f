"""Where the reward's noise comes from (``rfp diagnose --what reward``, issue 15).

Within a pair, one run's training loss ``L_xmr`` (the key-point sample ``x``, the
match sample ``m`` drawn given it, RANSAC's randomness ``r`` given the matches)
splits as a nested model

    L_xmr = mu + a_x + b_xm + e_xmr,

with variances ``sa2`` (the key-point draw), ``sb2`` (the match draw) and ``se2``
(RANSAC). Only ``a_x`` can carry the key-point term's signal: that term weighs
``log P(X)`` by the mean of its ``n_M`` runs, whose variance over key-point samples
is ``sa2 + (sb2 + se2) / n_M``; ``b`` and ``e`` enter it as noise. The match term
sees ``b`` as signal and ``e`` as noise. So the shares say which remedy can cut the
noise: more RANSAC effort (``e``), more match samples (``b``, ``e``), or more
key-point samples (all of it).

The measurement draws the pair's samples as training does and runs each black-box
task ``R`` times: repeat 0 with training's own seed, the others with seeds derived
from it. Per pair the components are the balanced nested ANOVA's unbiased
estimators (:func:`variance_components`); pooled over pairs by their means, with
bootstrap intervals over pairs.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from common.bootstrap import percentile_interval
from common.config import Config
from common.types import RolloutTask
from learner.measuring import measuring, scene_indices

COMPONENTS = ("keypoints", "matches", "ransac")


def variance_components(losses: np.ndarray) -> dict[str, np.ndarray]:
    """Unbiased nested-ANOVA variances per pair from losses ``(P, X, M, R)``
    (``X`` key-point samples, ``M`` match samples each, ``R`` RANSAC runs each;
    all at least 2).

    ``ransac``: the mean within-task variance (ddof 1); ``matches``: the variance
    of a task's mean over the match samples of one key-point sample, less its
    RANSAC part ``se2 / R``; ``keypoints``: that of a key-point sample's mean, less
    ``(sb2 + se2 / R) / M``. Also ``kpt_mean``: the variance over key-point samples
    of the mean of ``M`` single runs, as training's key-point term sees it,
    ``sa2 + (sb2 + se2) / M``. Each ``(P,)``.
    """
    L = np.asarray(losses, np.float64)
    if L.ndim != 4 or min(L.shape[1:]) < 2:
        raise ValueError(f"need losses (P, X, M, R) with X, M, R >= 2, got {L.shape}")
    _, _, M, R = L.shape
    cell = L.mean(axis=3)  # (P, X, M)
    se2 = L.var(axis=3, ddof=1).mean(axis=(1, 2))
    v_b = cell.var(axis=2, ddof=1).mean(axis=1)  # E: sb2 + se2 / R
    v_a = cell.mean(axis=2).var(axis=1, ddof=1)  # E: sa2 + (sb2 + se2 / R) / M
    sb2 = v_b - se2 / R
    sa2 = v_a - v_b / M
    return {
        "keypoints": sa2,
        "matches": sb2,
        "ransac": se2,
        "kpt_mean": sa2 + (sb2 + se2) / M,
    }


def pooled(comp: dict[str, np.ndarray], M: int, resamples: int = 2000) -> dict:
    """Means over pairs of each component, each one's share of a single run's
    variance, and ``ransac_in_kpt_mean``: RANSAC's share ``(se2 / M) / kpt_mean``
    of the key-point term's loss variance (what a RANSAC without randomness would
    remove from it). Shares are ratios of the means, so a pair weighs by its
    variance, as its noise does in a gradient summed over pairs. Each ``{"value",
    "low", "high"}``, a percentile bootstrap over pairs (95 %)."""
    P = len(comp["ransac"])
    rows = np.stack([comp[k] for k in (*COMPONENTS, "kpt_mean")], 1)  # (P, 4)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, P, size=(resamples, P))

    def stats(means: np.ndarray) -> dict[str, np.ndarray]:
        # means (..., 4): keypoints, matches, ransac, kpt_mean
        total = means[..., :3].sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = {k: means[..., i] for i, k in enumerate(COMPONENTS)}
            out["total"] = total
            for i, k in enumerate(COMPONENTS):
                out[f"share_{k}"] = means[..., i] / total
            out["kpt_mean"] = means[..., 3]
            out["ransac_in_kpt_mean"] = means[..., 2] / M / means[..., 3]
        return out

    point = stats(rows.mean(0))
    boot = stats(rows[idx].mean(1))  # (resamples,) each
    out = {}
    for k, v in point.items():
        low, high = percentile_interval(boot[k])
        out[k] = {"value": float(v), "low": low, "high": high}
    return out


def repeat_seed(seed: int, r: int) -> int:
    """RANSAC seed of repeat ``r`` of a task: training's own for ``r = 0``."""
    if r == 0:
        return seed
    return int(np.random.SeedSequence([seed, r]).generate_state(1)[0])


def measure(
    config: Config, pairs: list, estimates: int, repeats: int, first_step: int = 0
) -> dict:
    """Per pair, ``estimates`` one-step samples (``n_X`` key-point x ``n_M`` match
    draws) and each task's black box ``repeats`` times; losses capped as in
    training (``sampling.loss_cap``). Sample ``e`` of pair ``p`` draws as step
    ``first_step + p E + e``. Returns ``losses``, ``err_R`` and ``err_t`` (the
    rotation and translation-direction errors, degrees, capped as the loss), each
    ``(P, E n_X, n_M, R)``, and the seconds spent drawing and in the black box."""
    sc = config.sampling
    nX, nM = sc.keypoint_samples, sc.match_samples
    shape = (len(pairs), estimates * nX, nM, repeats)
    out = {k: np.zeros(shape) for k in ("losses", "err_R", "err_t")}
    t_draw = t_box = 0.0
    with measuring(config) as (learner, blackbox):
        for p, pair in enumerate(pairs):
            for e in range(estimates):
                t0 = time.perf_counter()
                _, tasks = learner.sample(
                    [pair], [0], graph=False, step=first_step + p * estimates + e
                )
                t1 = time.perf_counter()
                tasks = sorted(tasks, key=lambda t: t.run_id)  # x n_M + m
                reps: list[RolloutTask] = [
                    dataclasses.replace(t, seed=repeat_seed(t.seed, r))
                    for r in range(repeats)
                    for t in tasks
                ]
                results = blackbox.run(reps)  # in task order: repeat-major
                t_box += time.perf_counter() - t1
                t_draw += t1 - t0
                for key, arr in out.items():
                    name = "loss" if key == "losses" else key
                    v = np.array([getattr(res, name) for res in results])
                    # (R, n_X n_M) -> (n_X, n_M, R); run_id = x n_M + m
                    v = v.reshape(repeats, nX, nM).transpose(1, 2, 0)
                    arr[p, e * nX : (e + 1) * nX] = v
            print(f"reward: pair {p + 1}/{len(pairs)}", file=sys.stderr)
    if sc.loss_cap is not None:
        # The errors too: the loss is linear in max(e_R, e_t) below the cap.
        out = {k: np.minimum(v, sc.loss_cap) for k, v in out.items()}
    samples = max(1, len(pairs) * estimates)
    return {
        **out,
        "seconds_per_sample": t_draw / samples,
        "seconds_per_run": t_box / (samples * nX * nM * repeats),
    }


def scene_rows(comp: dict[str, np.ndarray], scenes: list[str], M: int) -> dict:
    """:func:`pooled` over each scene's pairs (scenes of one pair left out)."""
    out = {}
    for s, idx in scene_indices(scenes).items():
        if len(idx) > 1:
            sub = {k: v[idx] for k, v in comp.items()}
            out[s] = {"pairs": len(idx), **pooled(sub, M)}
    return out


def same_pairs(rows: list[dict], names: list[str], source: str) -> None:
    """Raise unless the ``per_pair`` ``rows`` read from ``source`` are of the
    pairs ``names``, in order."""
    theirs = [r["pair"] for r in rows]
    if theirs != names:
        differ = [x for x, y in zip(theirs, names, strict=False) if x != y]
        raise ValueError(
            f"{source}: per_pair: not this run's pairs ({len(theirs)} against "
            f"{len(names)}; the first that differs: {(differ or ['-'])[0]}); "
            "measure both with the same --split, --pairs and data"
        )


def paired_ratios(
    rows_a: list[dict], rows_b: list[dict], source: str = "", resamples: int = 2000
) -> dict:
    """Per component (and ``kpt_mean``), the ratio ``mean_b / mean_a`` over the
    same pairs: ``per_pair`` rows of another setting ``a`` (read from ``source``)
    and of this one ``b``. Percentile bootstrap over pairs (95 %), a pair's two
    rows resampled together."""
    same_pairs(rows_a, [r["pair"] for r in rows_b], source)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(rows_a), size=(resamples, len(rows_a)))
    out = {}
    for k in (*COMPONENTS, "kpt_mean"):
        a = np.array([r[k] for r in rows_a])
        b = np.array([r[k] for r in rows_b])
        with np.errstate(divide="ignore", invalid="ignore"):
            boot = b[idx].mean(1) / a[idx].mean(1)
        low, high = percentile_interval(boot)
        out[k] = {"value": float(b.mean() / a.mean()), "low": low, "high": high}
    return out


def _fmt(v: dict, digits: str = ".3g") -> str:
    return f"{v['value']:{digits}} [{v['low']:{digits}}, {v['high']:{digits}}]"


def reward_table(result: dict) -> str:
    """Per split and scene: the components (squared degrees), the shares of a single
    run's variance and RANSAC's share of the key-point term's loss variance; then
    the same for the split's rotation and translation errors alone."""
    lines = [
        "| pairs | n | key-point draw | match draw | RANSAC | share key points "
        "| share matches | share RANSAC | RANSAC in the key-point term |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for split, res in result["splits"].items():
        rows = [(split, res["pairs"], res["pooled"])]
        rows += [(f"{split} {s}", r["pairs"], r) for s, r in res["scenes"].items()]
        rows += [
            (f"{split}, {name} error", res["pairs"], r)
            for name, r in res["errors"].items()
        ]
        for name, n, r in rows:
            cells = [_fmt(r[k]) for k in COMPONENTS]
            cells += [_fmt(r[f"share_{k}"], ".2f") for k in COMPONENTS]
            cells.append(_fmt(r["ransac_in_kpt_mean"], ".2f"))
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    for split, res in result["splits"].items():
        if "against" in res:
            r = res["against"]
            lines += [
                "",
                f"{split}: ratio to {r['path']} (the same pairs)",
                "",
                "| key-point draw | match draw | RANSAC | key-point term |",
                "|---|---|---|---|",
                "| "
                + " | ".join(_fmt(r[k], ".2f") for k in (*COMPONENTS, "kpt_mean"))
                + " |",
            ]
    return "\n".join(lines)


def run(
    config: Config,
    splits: dict[str, list],
    estimates: int,
    repeats: int,
    out: Path,
    meta: dict,
    against: str | None = None,
) -> Path:
    """``rfp diagnose --what reward`` on each split's pairs: writes ``reward.json``
    (with each pair's components) and ``reward.md``; returns the JSON path.
    ``against``: another setting's ``reward.json`` of the same pairs, each
    component's ratio to it (:func:`paired_ratios`)."""
    reference = json.loads(Path(against).read_text()) if against else None
    # Checked before anything is measured, not after an hour of it.
    for split, pairs in splits.items():
        if reference is None:
            break
        if split not in reference["splits"]:
            raise ValueError(
                f"{against}: splits: no {split!r} split "
                f"(it has {', '.join(reference['splits'])})"
            )
        names = [f"{p.scene}/{p.name}" for p in pairs]
        same_pairs(reference["splits"][split]["per_pair"], names, str(against))
    M = config.sampling.match_samples
    result: dict = {
        "config": meta,
        "estimates": estimates,
        "repeats": repeats,
        "splits": {},
    }
    first_step = 0
    for split, pairs in splits.items():
        # Each split its own steps, so no two splits' pairs share draws' seeds.
        m = measure(config, pairs, estimates, repeats, first_step)
        first_step += len(pairs) * estimates
        comp = variance_components(m["losses"])
        scenes = [p.scene for p in pairs]
        result["splits"][split] = {
            "pairs": len(pairs),
            "pooled": pooled(comp, M),
            "scenes": scene_rows(comp, scenes, M),
            # Which error carries RANSAC's part: the loss is max(e_R, e_t).
            "errors": {
                name: pooled(variance_components(m[key]), M)
                for name, key in (("rotation", "err_R"), ("translation", "err_t"))
            },
            "loss_mean": float(m["losses"].mean()),
            "seconds_per_sample": m["seconds_per_sample"],
            "seconds_per_run": m["seconds_per_run"],
            "per_pair": [
                {
                    "pair": f"{p.scene}/{p.name}",
                    **{k: float(v[i]) for k, v in comp.items()},
                }
                for i, p in enumerate(pairs)
            ],
        }
        if reference is not None:
            rows = reference["splits"][split]["per_pair"]
            here = result["splits"][split]
            ratios = paired_ratios(rows, here["per_pair"], str(against))
            here["against"] = {"path": str(against), **ratios}
    (out / "reward.json").write_text(json.dumps(result, indent=1))
    table = reward_table(result)
    (out / "reward.md").write_text(table + "\n")
    print(table)
    return out / "reward.json"
