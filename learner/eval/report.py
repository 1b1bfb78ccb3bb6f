"""The outputs of ``rfp eval``: per-method summaries, the markdown table, the error
curves' panels, results.json written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.atomic import write_text_atomic
from common.metrics import mean_summary, scene_summary

KINDS = ("outdoor", "indoor")


def summarize(records: dict[str, list[dict]], kinds: dict[str, str]) -> dict:
    """Per-scene summaries and the outdoor / indoor / all means of one method."""
    scenes = {}
    for scene, recs in records.items():
        scenes[scene] = {"kind": kinds.get(scene, ""), **scene_summary(recs)}
    mean = {}
    for kind in (*KINDS, "all"):
        group = [s for s in scenes.values() if kind == "all" or s["kind"] == kind]
        mean[kind] = mean_summary(group)
    return {"scenes": scenes, "mean": mean, "pairs": records}


def markdown_table(results: dict) -> str:
    """The paper's Table 1 columns plus both AUCs, methods side by side per scene."""
    head = (
        "| Scene | Method | Pairs | Fail | KPs | Matches | Inl. ratio | GT inl. ratio "
        "| AUC@5 Yi | AUC@10 Yi | AUC@20 Yi | AUC@5 | AUC@10 | AUC@20 |"
    )
    rows = [head, "|" + "---|" * 14]
    methods = results["methods"]
    first = next(iter(methods.values()))
    groups = [(scene, lambda m, s=scene: m["scenes"][s]) for scene in first["scenes"]]
    for kind in (*KINDS, "all"):
        if first["mean"][kind]["scenes"]:
            groups.append((f"**mean {kind}**", lambda m, k=kind: m["mean"][k]))
    for name, get in groups:
        for label, m in methods.items():
            s = get(m)
            st, a, y = s["stats"], s["auc"], s["auc_yi"]
            rows.append(
                f"| {name} | {label} | {s['pairs']} | {s['failures']} "
                f"| {st['keypoints']:.0f} | {st['matches']:.0f} "
                f"| {st['inlier_ratio']:.3f} | {st['gt_inlier_ratio']:.3f} "
                f"| {y['5']:.3f} | {y['10']:.3f} | {y['20']:.3f} "
                f"| {a['5']:.3f} | {a['10']:.3f} | {a['20']:.3f} |"
            )
    return "\n".join(rows) + "\n"


def error_panels(results: dict) -> dict[str, dict[str, list[float]]]:
    """Per-pair errors pooled by kind (outdoor, indoor, all) and method."""
    panels: dict[str, dict[str, list[float]]] = {}
    for kind in (*KINDS, "all"):
        group = {}
        for label, m in results["methods"].items():
            errs = [
                r["error"]
                for scene, recs in m["pairs"].items()
                if kind == "all" or m["scenes"][scene]["kind"] == kind
                for r in recs
            ]
            if errs:
                group[label] = errs
        if group:
            panels[kind] = group
    return panels


def write_report(path: Path, results: dict, table: str) -> None:
    """``results`` as JSON at ``path`` and the markdown ``table`` beside it
    (``.md``), which is also printed: what every ``rfp eval*`` stage writes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, results)
    path.with_suffix(".md").write_text(table)
    print(table)


def feature_flags(extra_help: str = "") -> dict[str, dict]:
    """The methods flags of the evaluation stages, as :func:`common.flags.add_arguments`
    customs: ``--features`` (alias ``--method``, repeatable ``NAME[:WEIGHTS]``)."""
    return {
        "features": {
            "names": ["--features", "--method"],
            "metavar": "NAME[:WEIGHTS]",
            "help_extra": extra_help,
        }
    }


def write_json(path: Path, results: dict) -> None:
    """results.json via a temporary file and a rename (never half written)."""
    write_text_atomic(path, json.dumps(results, indent=1, default=_json_default))


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def bad_input_report(bad: list[dict]) -> str:
    """Every bad data entry, one line each: ``FILE[:LINE]: field FIELD: REASON``
    and the pair (or frame) it spoils."""
    lines = []
    for b in bad:
        where = b["file"] if b["line"] is None else f"{b['file']}:{b['line']}"
        what = f" (pair {b['pair']} {b['name']})" if b["pair"] is not None else ""
        if b["pair"] is None and b["name"]:
            what = f" ({b['name']})"
        elif b["pair"] is None:
            what = " (the whole folder)"
        lines.append(f"{where}: field {b['field']}: {b['reason']}{what}")
    return "\n".join(lines)


def skipped_table(bad: list[dict]) -> str:
    """The markdown section of the skipped entries (empty when there are none)."""
    if not bad:
        return ""
    rows = ["", f"Skipped {len(bad)} bad entries (--skip-bad):", ""]
    rows += ["| Data | Pair | File | Line | Field | Reason |", "|" + "---|" * 6]
    for b in bad:
        pair = "" if b["pair"] is None else f"{b['pair']} {b['name']}"
        if b["pair"] is None and b["name"]:
            pair = b["name"]
        line = "" if b["line"] is None else b["line"]
        rows.append(
            f"| {b['data']} | {pair} | {b['file']} | {line} | {b['field']} "
            f"| {b['reason']} |"
        )
    return "\n".join(rows) + "\n"
