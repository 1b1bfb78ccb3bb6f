"""Paired bootstrap intervals over pairs: is method B better than method A on the
same pairs?

Resampling the pairs (with replacement) keeps each pair's two errors together, so
the difference's interval reflects what the pairs share (a hard pair is hard for
both methods). Percentile intervals; the resampled indices come from one seeded
generator, so an interval is reproducible.

A method may be several networks trained by one recipe (training seeds), each
under several RANSAC seeds: :func:`network_distribution` resamples the networks
as well as the pairs, so the interval is one about the recipe, not about the
networks that happened to come out of it.

Pairs that share an image are not independent: a network that finds better key
points in one image changes every pair the image is in (336 held-out pairs of
issue 15 come from 63 images). :func:`image_rows` resamples the images instead,
within each scene, and a pair enters as often as the product of its two images'
draws (the vertex bootstrap of dyadic data: Snijders and Borgatti 1999); its
intervals are the ones to trust where pairs are built from a few images.

A resample is a multiset of the pairs, so it is kept as counts ``(R, n)``; a
:class:`MultisetStatistic` (the AUCs of :mod:`common.metrics`, :data:`MEAN`)
reads every resample's counts at once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.metrics import (
    AUC_THRESHOLDS,
    auc_exact,
    auc_exact_weighted,
    auc_yi,
    auc_yi_weighted,
    clean_errors,
    threshold_key,
)


def bootstrap_statistic(
    samples: Sequence[float] | np.ndarray,
    statistic: Callable[[np.ndarray], float],
    resamples: int = 10_000,
    seed: int = 0,
) -> np.ndarray:
    """``statistic(samples[idx])`` for ``resamples`` index vectors ``idx`` drawn with
    replacement from the ``n`` rows of ``samples`` ``(n, ...)``, ``(resamples,)``.

    The one bootstrap of the project: a paired bootstrap resamples rows that hold
    both methods' values (:func:`bootstrap_distribution`), the bench resamples its
    repetitions' ratios (``learner.bench.paired``)."""
    s = np.asarray(samples, np.float64)
    if s.ndim == 0 or len(s) == 0:
        raise ValueError(f"bootstrap: a non-empty sample needed, got {s.shape}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(s), size=(resamples, len(s)))  # (R, n)
    return np.array([statistic(s[i]) for i in idx])


def percentile_interval(dist: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` interval of a bootstrap distribution."""
    alpha = (1.0 - level) / 2.0
    return float(np.quantile(dist, alpha)), float(np.quantile(dist, 1.0 - alpha))


class MultisetStatistic:
    """A statistic of a multiset of values (an AUC, a mean: the order of the
    values does not matter) in two forms: ``statistic(values)`` of the values
    ``(N,)``, and ``statistic.of_counts(values, counts)`` of the ``R`` multisets
    that hold value ``i`` ``counts[r, i]`` times, ``(R,)``. A bootstrap
    resample is such a multiset, so the second form reads all of them in one
    pass; a plain callable is called once per resample instead (on ``rfp
    compare``'s 336 pairs x 4 seeds at 10,000 resamples, 55 s against 4.5 s,
    with the draws shared by the six AUCs)."""

    def __init__(
        self,
        of_values: Callable[[np.ndarray], float],
        of_counts: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> None:
        self.of_values, self.of_counts = of_values, of_counts

    def __call__(self, values: np.ndarray) -> float:
        return self.of_values(values)


def _mean_of_counts(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    return (counts @ values) / counts.sum(axis=1)


#: The mean as a :class:`MultisetStatistic`.
MEAN = MultisetStatistic(np.mean, _mean_of_counts)

#: Counts of a resample's multisets held in memory at once: ``(R', N)`` float64
#: rows of at most this many entries (32 MB).
_CHUNK = 1 << 22


def _statistics_of_resamples(
    x: np.ndarray,
    rows: np.ndarray,
    columns: np.ndarray | None,
    statistics: dict[str, Callable[[np.ndarray], float]],
) -> dict[str, np.ndarray]:
    """Each statistic of every resample of ``x`` ``(n, S)``: resample ``r``
    holds value ``x[p, c]`` ``rows[r, p] * columns[r, c]`` times (``columns``
    ``(R, S)``, all ones if None), ``rows`` ``(R, n)``; ``(R,)`` a statistic."""
    n, S = x.shape
    R = len(rows)
    flat = x.reshape(-1)  # (n S,)
    out = {name: np.empty(R) for name in statistics}
    step = max(1, _CHUNK // (n * S))
    ones = np.ones((1, 1, S))
    for lo in range(0, R, step):
        m = rows[lo : lo + step, :, None].astype(np.float64)  # (R', n, 1)
        k = ones if columns is None else columns[lo : lo + step, None, :]  # (R', 1, S)
        counts = (m * k).reshape(len(m), n * S)  # (R', n S)
        for name, statistic in statistics.items():
            if isinstance(statistic, MultisetStatistic):
                value = statistic.of_counts(flat, counts)
            else:
                value = [statistic(np.repeat(flat, c)) for c in counts.astype(int)]
            out[name][lo : lo + len(m)] = value
    return out


def _distributions(
    a: np.ndarray,
    b: np.ndarray,
    statistics: dict[str, Callable[[np.ndarray], float]],
    resamples: int,
    seed: int,
    networks: tuple[Sequence[str], Sequence[str]] | None = None,
    rows: Rows | None = None,
) -> dict[str, np.ndarray]:
    """``b - a`` of each statistic over the same resamples, ``(resamples,)`` a
    statistic; ``a`` ``(n, S_a)``, ``b`` ``(n, S_b)``. The pairs are drawn
    (or ``rows`` gives their counts), and with ``networks`` each side's
    networks too (:func:`network_distribution`). The statistics share the
    draws: ``rfp compare`` reads six AUCs from each."""
    sides = []
    one = ([0] * a.shape[1], [0] * b.shape[1])  # one network a side
    for x, names in zip((a, b), networks or one, strict=True):
        if len(names) != x.shape[1]:
            raise ValueError(
                f"networks: one name per column needed, got {len(names)} names "
                f"for {x.shape[1]} columns"
            )
        sides.append(
            [np.flatnonzero(np.asarray(names) == g) for g in dict.fromkeys(names)]
        )
    single = all(len(cols) == 1 for cols in sides)
    rng = np.random.default_rng(seed)
    n = len(a)
    column_counts: list[np.ndarray | None] = [None, None]
    if single and rows is None:
        idx = rng.integers(0, n, size=(resamples, n))  # (R, n)
        flat = (idx + n * np.arange(resamples)[:, None]).reshape(-1)  # (R n,)
        pair_counts = np.bincount(flat, minlength=resamples * n).reshape(-1, n)
    else:
        # One resample after another: the generator's order fixes the numbers.
        pair_counts = np.empty((resamples, n), dtype=np.int64)
        if not single:
            column_counts = [np.empty((resamples, x.shape[1]), int) for x in (a, b)]
        for r in range(resamples):
            if rows is None:
                pair_counts[r] = np.bincount(rng.integers(0, n, size=n), minlength=n)
            else:
                pair_counts[r] = rows(rng)
            if single:
                continue
            for x, cols, counts in zip((a, b), sides, column_counts, strict=True):
                drawn = rng.integers(0, len(cols), size=len(cols))
                picked = np.concatenate([cols[g] for g in drawn])
                counts[r] = np.bincount(picked, minlength=x.shape[1])
    va, vb = (
        _statistics_of_resamples(x, pair_counts, counts, statistics)
        for x, counts in zip((a, b), column_counts, strict=True)
    )
    return {name: vb[name] - va[name] for name in statistics}


def _paired(a: Sequence[float], b: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` as ``(n, S_a)`` and ``(n, S_b)`` float64, from ``(n,)`` or
    ``(n, S)`` each with one ``n > 0``; otherwise a ValueError naming the shapes."""
    a, b = (np.asarray(x, np.float64) for x in (a, b))
    if a.ndim not in (1, 2) or b.ndim not in (1, 2) or len(a) != len(b) or not len(a):
        raise ValueError(
            f"paired samples of shapes (n,) or (n, S) with one n needed, got "
            f"{a.shape} and {b.shape}"
        )
    return a.reshape(len(a), -1), b.reshape(len(b), -1)


def bootstrap_distribution(
    a: Sequence[float],
    b: Sequence[float],
    statistic: Callable[[np.ndarray], float],
    resamples: int = 10_000,
    seed: int = 0,
) -> np.ndarray:
    """``statistic(b[idx]) - statistic(a[idx])`` for ``resamples`` index vectors
    ``idx`` drawn with replacement from the ``n`` pairs, ``(resamples,)``.

    ``a`` and ``b`` are ``(n,)``, or ``(n, S_a)`` and ``(n, S_b)`` for repeated
    measurements of each pair (RANSAC under several seeds): a resampled pair
    carries all of its values, and the statistic reads each method's flattened
    (a statistic of the multiset: the order is not kept). The counts may
    differ: a reference measured under more seeds brings less of its own
    RANSAC luck into every comparison against it."""
    a2, b2 = _paired(a, b)
    return _distributions(a2, b2, {"": statistic}, resamples, seed)[""]


Rows = Callable[[np.random.Generator], np.ndarray]


def image_rows(
    images0: Sequence[str], images1: Sequence[str], scenes: Sequence[str]
) -> Rows:
    """A sampler of resampled pairs: each scene's images drawn with replacement
    (as many as it has), and pair ``p`` taken ``m[images0[p]] * m[images1[p]]``
    times for ``m`` the draws of each image; it returns those counts,
    ``(n,)``. An image is one per scene: two scenes may use the same file
    names. A draw that holds no pair is drawn again (it says nothing about a
    difference; with a few images per scene it is common)."""
    if not len(images0) == len(images1) == len(scenes) or not len(scenes):
        raise ValueError(
            f"image_rows: one image pair and scene per pair needed, got "
            f"{len(images0)}, {len(images1)} and {len(scenes)}"
        )
    keys: dict[tuple[str, str], int] = {}
    i0, i1 = (
        np.array([keys.setdefault(k, len(keys)) for k in zip(scenes, x, strict=True)])
        for x in (images0, images1)
    )
    strata = [
        np.array([k for (s, _), k in keys.items() if s == scene])
        for scene in dict.fromkeys(scenes)
    ]

    def draw(rng: np.random.Generator) -> np.ndarray:
        while True:
            m = np.zeros(len(keys), dtype=np.int64)
            for members in strata:
                picked = rng.integers(0, len(members), size=len(members))
                m[members] = np.bincount(picked, minlength=len(members))
            counts = m[i0] * m[i1]  # (n,)
            if counts.any():
                return counts

    return draw


def network_distribution(
    a: np.ndarray,
    b: np.ndarray,
    networks_a: Sequence[str],
    networks_b: Sequence[str],
    statistic: Callable[[np.ndarray], float],
    resamples: int = 10_000,
    seed: int = 0,
    rows: Rows | None = None,
) -> np.ndarray:
    """:func:`bootstrap_distribution` whose resamples draw, besides the ``n`` pairs
    (or the pairs' counts ``rows(rng)`` gives, :func:`image_rows`), each side's
    networks with replacement, ``(resamples,)``.

    ``a`` ``(n, S_a)`` and ``b`` ``(n, S_b)``; ``networks_a`` ``(S_a,)`` and
    ``networks_b`` ``(S_b,)`` name the network of every column (its RANSAC
    seeds share the name). A side of G networks draws G of them, and a drawn
    network brings all its columns. One network on both sides gives
    :func:`bootstrap_distribution`'s distribution. With few networks the
    bootstrap keeps only ``(G - 1) / G`` of the variance between them (its
    variance of a mean of G draws), so two or three networks give a lower
    bound on the recipe's uncertainty, not its size."""
    a, b = (np.asarray(x, np.float64) for x in (a, b))
    if a.ndim != 2 or b.ndim != 2 or len(a) != len(b) or not len(a):
        raise ValueError(
            f"paired samples of shapes (n, S) with one n needed, got "
            f"{a.shape} and {b.shape}"
        )
    networks = (networks_a, networks_b)
    return _distributions(a, b, {"": statistic}, resamples, seed, networks, rows)[""]


def paired_bootstrap(
    a: Sequence[float],
    b: Sequence[float],
    statistic: Callable[[np.ndarray], float],
    resamples: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
    networks: tuple[Sequence[str], Sequence[str]] | None = None,
    images: Rows | None = None,
) -> dict[str, float]:
    """``{"a", "b", "diff", "lo", "hi"}``: the statistic of each, their difference
    ``b - a`` and its percentile interval at ``level``. With ``networks`` (the
    network of each column of ``a`` and of ``b``, see
    :func:`network_distribution`), also ``networks_lo`` and ``networks_hi``:
    the interval when the networks are resampled with the pairs. With
    ``images`` (:func:`image_rows`), also ``images_lo``/``images_hi``, the
    interval over images, and with both, ``networks_images_lo``/``_hi``."""
    out = _paired_bootstraps(
        a, b, {"": statistic}, resamples, level, seed, networks, images
    )
    return out[""]


def _paired_bootstraps(
    a: Sequence[float],
    b: Sequence[float],
    statistics: dict[str, Callable[[np.ndarray], float]],
    resamples: int,
    level: float,
    seed: int,
    networks: tuple[Sequence[str], Sequence[str]] | None,
    images: Rows | None,
) -> dict[str, dict[str, float]]:
    """:func:`paired_bootstrap` of each statistic, over shared resamples."""
    a2, b2 = _paired(a, b)
    out = {}
    pairs = _distributions(a2, b2, statistics, resamples, seed)
    for name, statistic in statistics.items():
        sa, sb = statistic(a2.reshape(-1)), statistic(b2.reshape(-1))
        lo, hi = percentile_interval(pairs[name], level)
        out[name] = {"a": float(sa), "b": float(sb), "diff": float(sb - sa)}
        out[name].update(lo=lo, hi=hi)
    # Each further interval: the networks drawn (or one a side) and the rows.
    for key, names, rows, wanted in (
        ("networks", networks, None, networks is not None),
        ("images", None, images, images is not None),
        ("networks_images", networks, images, None not in (networks, images)),
    ):
        if not wanted:
            continue
        dists = _distributions(a2, b2, statistics, resamples, seed, names, rows)
        for name in statistics:
            lo, hi = percentile_interval(dists[name], level)
            out[name][f"{key}_lo"], out[name][f"{key}_hi"] = lo, hi
    return out


def auc_differences(
    errors_a: Sequence[float],
    errors_b: Sequence[float],
    thresholds: Sequence[float] = AUC_THRESHOLDS,
    resamples: int = 10_000,
    seed: int = 0,
    networks: tuple[Sequence[str], Sequence[str]] | None = None,
    images: Rows | None = None,
) -> dict[str, dict[str, float]]:
    """Paired bootstrap of the AUC difference ``b - a`` per form and threshold:
    keys ``auc@10`` (exact) and ``auc_yi@10`` (the paper's binned form), ...
    Errors ``(n,)``, or ``(n, S)`` for S seeds per pair (see
    :func:`bootstrap_distribution`); ``networks`` names each column's network
    and ``images`` resamples images (:func:`paired_bootstrap`). Failures are 180
    degrees (:func:`common.metrics.clean_errors`)."""
    shape_a, shape_b = np.shape(errors_a), np.shape(errors_b)
    a = clean_errors(np.ravel(errors_a)).reshape(shape_a)
    b = clean_errors(np.ravel(errors_b)).reshape(shape_b)
    stats = {}
    for T in thresholds:
        key = threshold_key(T)
        for name, of_values, of_counts in (
            ("auc", auc_exact, auc_exact_weighted),
            ("auc_yi", auc_yi, auc_yi_weighted),
        ):
            stats[f"{name}@{key}"] = MultisetStatistic(
                lambda e, f=of_values, T=T, key=key: f(e, (T,))[key],
                lambda e, counts, f=of_counts, T=T: f(e, counts, T),
            )
    return _paired_bootstraps(a, b, stats, resamples, 0.95, seed, networks, images)
