"""Paired, interleaved measurement for ``rfp bench`` (DESIGN.md §5, issue 18).

On a shared machine the host's speed drifts by up to 2x between sections, so a ratio
of two medians taken minutes apart measures the drift as much as the code. Here the
two sides of every ratio run in short repetitions one after the other (A B A B ...,
the order reversed on every other repetition so that a steady drift hits both
alike), each repetition gives one ratio, and the figure is the median of those
ratios with a bootstrap interval and the load average seen during the pairs.

The bootstrap is the evaluation's (:mod:`common.bootstrap`): there it resamples
pairs of errors for an AUC difference, here repetitions for the median of a ratio.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from common.bootstrap import bootstrap_statistic, percentile_interval

#: Half-width (relative to the median) above which a ratio is flagged unstable:
#: the bench says so instead of printing one bare number (issue 18's ±10 %).
STABLE_WITHIN = 0.10
#: Resamples of a ratio's median (a few repetitions; more resamples change nothing).
BOOTSTRAP_RESAMPLES = 2000


def load_average() -> float:
    """The host's 1-minute load average (runnable processes, all CPUs together)."""
    return float(os.getloadavg()[0])


def paired_ratio(
    numerator: Sequence[float],
    denominator: Sequence[float],
    loads: Sequence[float] = (),
    within: float = STABLE_WITHIN,
    seed: int = 0,
) -> dict:
    """The median of ``numerator[i] / denominator[i]`` over repetitions ``i``, its
    bootstrap interval, whether that interval lies within ``±within`` of the median
    (``stable``), and the load averages read during the repetitions.

    Returns ``{"median", "lo", "hi", "ratios", "repeats", "stable", "load"}`` where
    ``load`` is ``{"median", "min", "max"}`` (None without readings).
    """
    a = np.asarray(numerator, dtype=np.float64)
    b = np.asarray(denominator, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(
            "paired_ratio: one value per repetition on each side, got "
            f"{a.shape} and {b.shape}"
        )
    if np.any(b <= 0) or np.any(a < 0):
        raise ValueError("paired_ratio: times must be positive")
    ratios = a / b
    median = float(np.median(ratios))
    lo, hi = percentile_interval(
        bootstrap_statistic(ratios, np.median, BOOTSTRAP_RESAMPLES, seed)
    )
    stable = bool(hi <= median * (1 + within) and lo >= median * (1 - within))
    return {
        "median": median,
        "lo": lo,
        "hi": hi,
        "ratios": [float(r) for r in ratios],
        "repeats": len(ratios),
        "stable": stable,
        "load": _load_summary(loads),
    }


def _load_summary(loads: Sequence[float]) -> dict | None:
    if len(loads) == 0:
        return None
    v = np.asarray(loads, dtype=np.float64)
    return {
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def interleave(
    arms: dict[str, Callable[[], object]],
    repeats: int,
    on_repeat: Callable[[int], None] | None = None,
) -> tuple[dict[str, list], list[float]]:
    """Run every arm once per repetition, in the given order on even repetitions and
    reversed on odd ones (A B, B A, ...); returns each arm's results in repetition
    order and the load average read after each repetition."""
    names = list(arms)
    results: dict[str, list] = {n: [] for n in names}
    loads = []
    for rep in range(repeats):
        for name in names if rep % 2 == 0 else names[::-1]:
            results[name].append(arms[name]())
        loads.append(load_average())
        if on_repeat is not None:
            on_repeat(rep)
    return results, loads
