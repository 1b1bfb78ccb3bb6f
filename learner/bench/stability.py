"""Do several ``rfp bench`` runs agree? ``python -m learner.bench.stability A.json
B.json C.json`` prints, per headline ratio, each run's median with its interval and
load, and whether all runs lie within ±10 % of their median (issue 18's check: three
``rfp bench --quick`` runs back to back)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from learner.bench.paired import STABLE_WITHIN
from learner.bench.report import HEADLINE


def agreement(values: list[float], within: float = STABLE_WITHIN) -> dict:
    """``{"median", "spread", "agree"}``: the runs' median, the largest relative
    distance of a run from it, and whether that is at most ``within``."""
    v = np.asarray(values, dtype=np.float64)
    med = float(np.median(v))
    spread = float(np.max(np.abs(v / med - 1.0)))
    return {"median": med, "spread": spread, "agree": bool(spread <= within)}


def compare(reports: list[dict]) -> list[dict]:
    """One row per headline ratio present in every report."""
    rows = []
    for key, label in HEADLINE:
        if not all(key in r.get("ratios", {}) for r in reports):
            continue
        runs = [r["ratios"][key] for r in reports]
        rows.append(
            {
                "key": key,
                "label": label,
                "runs": runs,
                **agreement([x["median"] for x in runs]),
            }
        )
    return rows


def markdown(rows: list[dict]) -> str:
    n = len(rows[0]["runs"]) if rows else 0
    head = ["figure", *(f"run {i + 1}: median [interval] (load)" for i in range(n))]
    lines = [
        "| " + " | ".join([*head, "across runs"]) + " |",
        "| " + " | ".join(["---"] * (len(head) + 1)) + " |",
    ]
    for row in rows:
        cells = [
            f"{x['median']:.2f} [{x['lo']:.2f}-{x['hi']:.2f}]"
            + ("" if x["stable"] else " UNSTABLE")
            + (f" ({x['load']['median']:.1f})" if x["load"] else "")
            for x in row["runs"]
        ]
        verdict = ("within" if row["agree"] else "NOT within") + (
            f" ±{STABLE_WITHIN:.0%} (±{row['spread']:.0%})"
        )
        lines.append("| " + " | ".join([row["label"], *cells, verdict]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    paths = [Path(p) for p in (sys.argv[1:] if argv is None else argv)]
    if len(paths) < 2:
        print("usage: python -m learner.bench.stability A.json B.json [...]")
        return 2
    reports = [json.loads(p.read_text()) for p in paths]
    rows = compare(reports)
    print(markdown(rows))
    return 0 if all(r["agree"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
