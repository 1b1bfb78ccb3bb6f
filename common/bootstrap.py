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
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.metrics import AUC_THRESHOLDS, auc_exact, auc_yi, clean_errors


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
    carries all of its values, and the statistic reads each method's flattened.
    The counts may differ: a reference measured under more seeds brings less of
    its own RANSAC luck into every comparison against it."""
    a, b = (np.asarray(x, np.float64) for x in (a, b))
    if a.ndim not in (1, 2) or b.ndim not in (1, 2) or len(a) != len(b) or not len(a):
        raise ValueError(
            f"paired samples of shapes (n,) or (n, S) with one n needed, got "
            f"{a.shape} and {b.shape}"
        )
    a2, b2 = a.reshape(len(a), -1), b.reshape(len(b), -1)  # (n, S_a), (n, S_b)
    s_a = a2.shape[1]

    def diff(ab: np.ndarray) -> float:  # ab (n, S_a + S_b): one row per pair
        return statistic(ab[:, s_a:].reshape(-1)) - statistic(ab[:, :s_a].reshape(-1))

    return bootstrap_statistic(np.concatenate([a2, b2], axis=1), diff, resamples, seed)


Rows = Callable[[np.random.Generator], np.ndarray]


def image_rows(
    images0: Sequence[str], images1: Sequence[str], scenes: Sequence[str]
) -> Rows:
    """A sampler of resampled pair rows: each scene's images drawn with
    replacement (as many as it has), and pair ``p`` repeated ``m[images0[p]] *
    m[images1[p]]`` times for ``m`` the draws of each image, ``(n_resampled,)``
    indices into the ``n`` pairs. An image is one per scene: two scenes may use
    the same file names. A draw that holds no pair is drawn again (it says
    nothing about a difference; with a few images per scene it is common)."""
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
    rows = np.arange(len(scenes))

    def draw(rng: np.random.Generator) -> np.ndarray:
        while True:
            m = np.zeros(len(keys), dtype=np.int64)
            for members in strata:
                picked = rng.integers(0, len(members), size=len(members))
                m[members] = np.bincount(picked, minlength=len(members))
            idx = np.repeat(rows, m[i0] * m[i1])
            if len(idx):
                return idx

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
    (or the rows ``rows(rng)`` gives, :func:`image_rows`), each side's networks
    with replacement, ``(resamples,)``.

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
    sides = []
    for x, names in ((a, networks_a), (b, networks_b)):
        if len(names) != x.shape[1]:
            raise ValueError(
                f"networks: one name per column needed, got {len(names)} names "
                f"for {x.shape[1]} columns"
            )
        sides.append(
            [np.flatnonzero(np.asarray(names) == g) for g in dict.fromkeys(names)]
        )
    single = all(len(cols) == 1 for cols in sides)
    if single and rows is None:
        return bootstrap_distribution(a, b, statistic, resamples, seed)
    rng = np.random.default_rng(seed)
    n = len(a)
    out = np.empty(resamples)
    for r in range(resamples):
        idx = rng.integers(0, n, size=n) if rows is None else rows(rng)  # (n',)
        value = []
        for x, cols in zip((a, b), sides, strict=True):
            if single:
                picked = np.arange(x.shape[1])
            else:
                drawn = rng.integers(0, len(cols), size=len(cols))
                picked = np.concatenate([cols[g] for g in drawn])
            value.append(statistic(x[np.ix_(idx, picked)].reshape(-1)))
        out[r] = value[1] - value[0]
    return out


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
    dist = bootstrap_distribution(a, b, statistic, resamples, seed)
    lo, hi = percentile_interval(dist, level)
    sa = statistic(np.asarray(a, np.float64).reshape(-1))
    sb = statistic(np.asarray(b, np.float64).reshape(-1))
    out = {"a": float(sa), "b": float(sb), "diff": float(sb - sa), "lo": lo, "hi": hi}
    a2 = np.asarray(a, np.float64).reshape(len(a), -1)  # (n, S_a)
    b2 = np.asarray(b, np.float64).reshape(len(b), -1)  # (n, S_b)
    # Each further interval: the networks drawn (or one a side) and the rows.
    one = (["a"] * a2.shape[1], ["b"] * b2.shape[1])
    for key, names, rows in (
        ("networks", networks, None),
        ("images", one if images is not None else None, images),
        ("networks_images", networks if images is not None else None, images),
    ):
        if names is not None:
            dist = network_distribution(
                a2, b2, *names, statistic, resamples, seed, rows=rows
            )
            out[f"{key}_lo"], out[f"{key}_hi"] = percentile_interval(dist, level)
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
    out = {}
    for T in thresholds:
        for name, fn in (("auc", auc_exact), ("auc_yi", auc_yi)):
            key = str(int(T)) if float(T).is_integer() else str(T)

            def stat(e, fn=fn, T=T, key=key):
                return fn(e, (T,))[key]

            out[f"{name}@{key}"] = paired_bootstrap(
                a, b, stat, resamples, seed=seed, networks=networks, images=images
            )
    return out
