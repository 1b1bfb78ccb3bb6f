"""``rfp compare``: the AUC difference between two methods of ``rfp eval`` results
on the same pairs, with a paired bootstrap interval over pairs.

``--a LABEL`` and ``--b LABEL`` name methods of one ``results.json`` (evaluated
side by side, so each pair had the same estimator seed for both), or
``--a FILE:LABEL`` / ``--b FILE:LABEL`` of two files (then the seeds may differ:
that is how RANSAC's own noise is measured, one network under two seeds), each
repeated once per seed when the two networks were evaluated separately (the
i-th ``--a`` and the i-th ``--b`` under one seed).
``--results`` given several times: repeated evaluations of the same pairs under
different ``--seed``s; each resampled pair carries its errors from every file,
so RANSAC's randomness, a large part of the interval on a few hundred pairs,
averages out over the seeds while the interval stays one over pairs. Per
scene, and pooled over every pair (``all``), for the exact and the binned (Yi)
AUC at 5/10/20 degrees: ``b - a`` and its 95 % percentile interval. Also the
behaviour statistics of both (key points per image, matches, inlier ratios).
Writes ``--output`` (JSON) and the markdown table beside it.

Several networks on one side (their files name different weights, or, where
they name none, the LABELs differ) are taken as networks of one recipe (training
seeds), each under its RANSAC seeds: the table then adds a second interval
that resamples the networks as well as the pairs
(:func:`common.bootstrap.network_distribution`), the one a claim about the
recipe needs; the first stays the interval of these particular networks.

Where the pairs' images are known (``images`` in the results, or pair names of
the readers' ``STEM0-STEM1`` form), every metric also gets an interval over
images (:func:`common.bootstrap.image_rows`): pairs that share an image move
together, and an interval over pairs alone is too narrow when a few images make
many pairs.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import flags
from common.bootstrap import auc_differences, image_rows
from common.metrics import scene_summary


@dataclass(frozen=True)
class CompareConfig:
    a: tuple[str, ...] = ()
    """Reference method: LABEL (of --results) or FILE:LABEL; FILE:LABEL repeated
    for evaluations of the same pairs under different seeds (pooled per pair; as
    many or as few as --b's: a reference under more seeds brings less of its own
    RANSAC luck into the difference)."""
    b: tuple[str, ...] = ()
    """Compared method: LABEL (of --results) or FILE:LABEL, repeated as --a."""
    results: tuple[str, ...] = ()
    """results.json holding both methods (or give FILE:LABEL); repeat the flag for
    evaluations of the same pairs under different seeds (pooled per pair)."""
    resamples: int = 10_000
    """Bootstrap resamples."""
    seed: int = 0
    """Seed of the resampling."""
    output: str = "compare.json"
    """Output JSON; the markdown table goes beside it."""


def load_method(spec: str, default_file: str | None) -> tuple[str, dict]:
    """``[FILE:]LABEL`` to ``(label, {scene: [records]})``."""
    label, method = _method(spec, default_file)
    return label, method["pairs"]


def network_of(method: dict, label: str) -> str:
    """The network a method's results come from: its weights file where the
    results name one (files evaluated under different labels stay one network),
    else its label."""
    weights = method.get("weights")
    return f"{method.get('features', label)}:{weights}" if weights else label


def _method(spec: str, default_file: str | None) -> tuple[str, dict]:
    """``[FILE:]LABEL`` to ``(label, method)``, the method's entry of the file."""
    # Labels may hold colons themselves (``xfeat:main``): the file ends at .json.
    head, sep, tail = spec.partition(".json:")
    if sep:
        path, label = head + ".json", tail
    else:
        path, label = default_file, spec
    if path is None:
        raise ValueError(f"{spec}: give FILE:LABEL or --results FILE")
    results = json.loads(Path(path).read_text())
    methods = results["methods"]
    if label not in methods:
        raise ValueError(f"{path}: no method {label!r}; methods: {', '.join(methods)}")
    return label, methods[label]


Runs = dict[str, list[dict]]


def _errors(runs: list[list[dict]]) -> np.ndarray:
    """Errors ``(n, S)`` of n pairs under S seeds."""
    return np.array([[r["error"] for r in records] for records in runs]).T


def pair_images(records: list[dict]) -> tuple[list[str], list[str]] | None:
    """The two images of every record: its ``images`` entry (``rfp eval`` writes
    it), else its name split at its one ``-`` (the readers name a pair
    ``STEM0-STEM1``: results written before ``images`` existed); None when a
    record has neither."""
    out0, out1 = [], []
    for r in records:
        images = r.get("images")
        if images is None:
            parts = str(r.get("name", "")).split("-")
            if len(parts) != 2 or not all(parts):
                return None
            images = parts
        out0.append(images[0])
        out1.append(images[1])
    return out0, out1


def compare(
    a: Runs | list[Runs],
    b: Runs | list[Runs],
    resamples: int = 10_000,
    seed: int = 0,
    networks: tuple[list[str], list[str]] | None = None,
) -> dict:
    """Per scene and ``all``: AUC differences ``b - a`` with intervals and both
    methods' statistics. The pairs must be the same, in the same order. A list
    holds evaluations under several seeds; the AUC and the statistics are then
    those of all the seeds' estimates together. ``networks`` names the network
    of each evaluation of a and of b; where a side has more than one, each
    metric also gets ``networks_lo``/``networks_hi``."""
    a_runs, b_runs = (x if isinstance(x, list) else [x] for x in (a, b))
    if networks is not None:
        if [len(n) for n in networks] != [len(a_runs), len(b_runs)]:
            raise ValueError(
                f"networks: one name per evaluation needed, got "
                f"{[len(n) for n in networks]} for {[len(a_runs), len(b_runs)]}"
            )
        if all(len(set(n)) == 1 for n in networks):
            networks = None
    runs = a_runs + b_runs
    for run in runs[1:]:
        if list(run) != list(runs[0]):
            raise ValueError(f"different scenes: {list(runs[0])} and {list(run)}")
    out = {}
    scenes = list(runs[0])
    for name in [*scenes, "all"]:
        names = [name] if name != "all" else scenes
        recs = [[r for s in names for r in run[s]] for run in runs]  # per run
        pairs = [r.get("name") for r in recs[0]]
        if any([r.get("name") for r in rec] != pairs for rec in recs[1:]):
            raise ValueError(f"{name}: the two methods saw different pairs")
        ra, rb = recs[: len(a_runs)], recs[len(a_runs) :]
        images = pair_images(recs[0])
        rows, n_images = None, None
        if images is not None:
            scene_of = [r.get("scene", name) for r in recs[0]]
            rows = image_rows(*images, scene_of)
            n_images = len(
                {*zip(scene_of, images[0], strict=True)}
                | {*zip(scene_of, images[1], strict=True)}
            )
        out[name] = {
            "pairs": len(pairs),
            "seeds": [len(ra), len(rb)],
            "networks": [len(set(n)) for n in networks] if networks else [1, 1],
            "images": n_images,
            "auc": auc_differences(
                _errors(ra),
                _errors(rb),
                resamples=resamples,
                seed=seed,
                networks=networks,
                images=rows,
            ),
            "stats_a": scene_summary([r for rec in ra for r in rec])["stats"],
            "stats_b": scene_summary([r for rec in rb for r in rec])["stats"],
        }
    return out


def markdown(result: dict, label_a: str, label_b: str) -> str:
    s_a, s_b = next(iter(result.values()))["seeds"]
    pooled = ""
    if s_a == s_b > 1:
        pooled = f", each pair under {s_a} seeds"
    elif s_a != s_b:
        pooled = f", each pair under {s_a} seeds for a and {s_b} for b"
    first = next(iter(result.values()))
    g_a, g_b = first.get("networks", [1, 1])
    # The intervals every metric has, in the order of the columns.
    columns = [
        (key, head)
        for key, head in (
            ("", "pairs"),
            ("networks_", "networks and pairs"),
            ("images_", "images"),
            ("networks_images_", "networks and images"),
        )
        if f"{key}lo" in next(iter(first["auc"].values()))
    ]
    lines = [
        f"b = {label_b}, a = {label_a}; differences b - a with 95 % paired "
        f"bootstrap intervals over pairs{pooled}",
        "",
        "| scene | pairs | metric | a | b | b - a | "
        + " | ".join(head for _, head in columns)
        + " |",
        "|---|---|---|---|---|---|" + "---|" * len(columns),
    ]
    if g_a > 1 or g_b > 1:
        lines[0] += (
            f"; the networks columns resample a's {g_a} and b's {g_b} networks too "
            "(the recipe's interval; with a few networks a lower bound on it)"
        )
    if any(key.endswith("images_") for key, _ in columns):
        lines[0] += (
            "; the images columns resample each scene's images, a pair as often as "
            "both its images are drawn (pairs sharing an image are not independent)"
        )
    for scene, r in result.items():
        for metric, d in r["auc"].items():
            lines.append(
                f"| {scene} | {r['pairs']} | {metric} | {d['a']:.3f} | {d['b']:.3f} "
                f"| {d['diff']:+.3f} | "
                + " | ".join(
                    f"[{d[key + 'lo']:+.3f}, {d[key + 'hi']:+.3f}]"
                    for key, _ in columns
                )
                + " |"
            )
    lines += [
        "",
        "| scene | method | key points | matches | inlier ratio | GT inlier ratio |",
        "|---|---|---|---|---|---|",
    ]
    for scene, r in result.items():
        for tag, label in (("stats_a", label_a), ("stats_b", label_b)):
            st = r[tag]
            lines.append(
                f"| {scene} | {label} | {st['keypoints']:.0f} | {st['matches']:.0f} "
                f"| {st['inlier_ratio']:.3f} | {st['gt_inlier_ratio']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def _runs(
    cfg: CompareConfig,
) -> tuple[list[Runs], list[Runs], tuple[list[str], list[str]]]:
    """Each method's evaluations, one per seed, and the network of each
    (:func:`network_of`)."""
    if not cfg.a or not cfg.b:
        raise ValueError("a and b: both methods are needed (LABEL or FILE:LABEL)")
    if len(cfg.a) > 1 or len(cfg.b) > 1:
        specs = cfg.a + cfg.b
        if cfg.results or any(".json:" not in s for s in specs):
            raise ValueError(
                "a, b: repeated, each is FILE:LABEL (one per seed) and no "
                f"--results (got --a {', '.join(cfg.a)}; "
                f"--b {', '.join(cfg.b)})"
            )
        a = [_method(s, None) for s in cfg.a]
        b = [_method(s, None) for s in cfg.b]
        networks = tuple([network_of(m, label) for label, m in x] for x in (a, b))
        return [m["pairs"] for _, m in a], [m["pairs"] for _, m in b], networks
    files = list(cfg.results) or [None]
    (a,), (b,) = cfg.a, cfg.b
    if len(files) > 1 and ".json:" in a + b:
        raise ValueError(
            "results: several files (seeds) compare methods by LABEL only, "
            f"not FILE:LABEL (got --a {a}, --b {b})"
        )
    one = ([a] * len(files), [b] * len(files))
    return (
        [load_method(a, f)[1] for f in files],
        [load_method(b, f)[1] for f in files],
        one,
    )


def main(cfg: CompareConfig) -> Path:
    """Run ``rfp compare``; returns the JSON path (the table beside it)."""
    a, b, networks = _runs(cfg)
    result = compare(a, b, cfg.resamples, cfg.seed, networks)
    out = Path(cfg.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    label_a, label_b = (", ".join(dict.fromkeys(n)) for n in networks)
    if not any(len(set(n)) > 1 for n in networks):
        label_a, label_b = cfg.a[0], cfg.b[0]
    out.write_text(json.dumps({"a": label_a, "b": label_b, "scenes": result}, indent=1))
    table = markdown(result, label_a, label_b)
    out.with_suffix(".md").write_text(table)
    print(table)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp compare`` flags: one per config field."""
    flags.add_arguments(
        parser,
        CompareConfig,
        repeat=("results", "a", "b"),
        custom={
            "a": {"required": True, "metavar": "[FILE:]LABEL"},
            "b": {"required": True, "metavar": "[FILE:]LABEL"},
        },
    )


def config_from_args(args: argparse.Namespace) -> CompareConfig:
    return flags.from_namespace(CompareConfig, args)
