"""Paired bootstrap against a case small enough to enumerate."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common.bootstrap import (
    MEAN,
    MultisetStatistic,
    auc_differences,
    bootstrap_distribution,
    bootstrap_statistic,
    image_rows,
    network_distribution,
    paired_bootstrap,
    percentile_interval,
)
from common.metrics import auc_exact, auc_exact_weighted


def test_two_pairs_enumerated():
    """Differences 0 and 1 under the mean: a resample of the two pairs has mean
    difference 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4."""
    a, b = [0.0, 0.0], [0.0, 1.0]
    dist = bootstrap_distribution(a, b, np.mean, resamples=40_000, seed=1)
    for value, p in ((0.0, 0.25), (0.5, 0.5), (1.0, 0.25)):
        freq = np.mean(np.isclose(dist, value))
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / len(dist))
    r = paired_bootstrap(a, b, np.mean, resamples=40_000, seed=1)
    assert r["diff"] == 0.5
    assert (r["lo"], r["hi"]) == (0.0, 1.0)


def test_a_constant_shift_has_a_point_interval():
    a = np.array([1.0, 4.0, 2.5, 9.0])
    r = paired_bootstrap(a, a + 3.0, np.mean, resamples=500)
    assert r["diff"] == pytest.approx(3.0)
    assert r["lo"] == pytest.approx(3.0) and r["hi"] == pytest.approx(3.0)


def test_pairing_matters():
    """The same two samples, paired or not: pairing removes the pairs' shared
    spread, so the paired interval is narrower than a shuffled pairing's."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 30, 200)
    b = a * 0.9
    paired = paired_bootstrap(a, b, np.mean, resamples=2000)
    unpaired = paired_bootstrap(a, rng.permutation(b), np.mean, resamples=2000)
    assert paired["hi"] - paired["lo"] < 0.2 * (unpaired["hi"] - unpaired["lo"])
    assert paired["hi"] < 0


def test_auc_differences_keys_and_values():
    a = [1.0, 12.0, 3.0, 180.0, 7.0]
    b = [0.5, 6.0, 3.0, 15.0, 7.0]
    out = auc_differences(a, b, resamples=200)
    assert set(out) == {f"{f}@{t}" for f in ("auc", "auc_yi") for t in (5, 10, 20)}
    assert out["auc@10"]["diff"] == pytest.approx(
        auc_exact(b, (10,))["10"] - auc_exact(a, (10,))["10"]
    )
    assert out["auc@20"]["lo"] <= out["auc@20"]["diff"] <= out["auc@20"]["hi"]


def test_unpaired_lengths_fail():
    with pytest.raises(ValueError, match="paired"):
        bootstrap_distribution([1.0], [1.0, 2.0], np.mean)
    with pytest.raises(ValueError, match="one n"):
        bootstrap_distribution(np.zeros((2, 3)), np.zeros((3, 3)), np.mean)
    with pytest.raises(ValueError, match="paired"):
        paired_bootstrap([1.0], [1.0, 2.0], np.mean)
    with pytest.raises(ValueError, match="paired"):
        auc_differences([], [])


def test_unequal_seed_counts_resample_each_pair_with_all_its_values():
    """a under one seed, b under three: of the resampled pair multisets {0, 0},
    {0, 1}, {1, 1} (probabilities 1/4, 1/2, 1/4), mean(b) - mean(a) is
    1 - 0, (3 + 6) / 6 - 1 and 2 - 2 (worked by hand)."""
    a = np.array([[0.0], [2.0]])
    b = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 6.0]])
    dist = bootstrap_distribution(a, b, np.mean, resamples=40_000, seed=3)
    assert set(np.round(dist, 6)) == {1.0, 0.5, 0.0}
    for value, p in ((1.0, 0.25), (0.5, 0.5), (0.0, 0.25)):
        freq = np.mean(np.isclose(dist, value))
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / len(dist))
    # (n,) is one seed: the same draws as (n, 1).
    flat = bootstrap_distribution(a[:, 0], b, np.mean, resamples=500, seed=3)
    np.testing.assert_array_equal(
        flat, bootstrap_distribution(a, b, np.mean, resamples=500, seed=3)
    )


def test_one_sample_bootstrap_of_the_median_matches_enumerated_resamples():
    # n = 4: all 4^4 resamples are equally likely; the bootstrap's quantiles must
    # agree with those of the enumerated distribution of medians (the bench's use).
    values = [1.0, 2.0, 4.0, 8.0]
    exact = [np.median(c) for c in itertools.product(values, repeat=4)]
    dist = bootstrap_statistic(values, np.median, resamples=20000)
    lo, hi = percentile_interval(dist, level=0.5)
    assert lo == pytest.approx(np.quantile(exact, 0.25), abs=0.3)
    assert hi == pytest.approx(np.quantile(exact, 0.75), abs=0.3)
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_statistic([], np.median)


def test_repeated_measurements_resample_with_their_pair():
    """(n, S): a pair's S values stay together. Two pairs, two seeds each: the
    mean of a resample's four differences takes 0, 0.5 or 1 as for two values
    with probabilities 1/4, 1/2, 1/4 (the pairs, not the eight values, are
    drawn; drawn value by value it would take five values)."""
    a = np.zeros((2, 2))
    b = np.array([[0.0, 0.0], [1.0, 1.0]])
    dist = bootstrap_distribution(a, b, np.mean, resamples=40_000, seed=1)
    assert set(np.round(dist, 6)) == {0.0, 0.5, 1.0}
    for value, p in ((0.0, 0.25), (0.5, 0.5), (1.0, 0.25)):
        freq = np.mean(np.isclose(dist, value))
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / len(dist))
    # The point estimate pools the seeds; seeds of one value equal one seed.
    e_a = np.array([[1.0, 3.0], [12.0, 8.0], [180.0, 20.0]])
    e_b = np.array([[0.5, 0.7], [6.0, 9.0], [15.0, np.nan]])  # NaN: a failure
    out = auc_differences(e_a, e_b, resamples=200)
    pooled_b = [0.5, 0.7, 6.0, 9.0, 15.0, 180.0]
    want = auc_exact(pooled_b, (10,))["10"] - auc_exact(e_a.ravel(), (10,))["10"]
    assert out["auc@10"]["diff"] == pytest.approx(want)
    # With the mean (unlike the AUC, whose curve interpolates between sorted
    # errors) S copies of one seed give exactly the one-seed interval.
    x, y = e_a[:, 0], e_b[:, 0] / 2
    single = paired_bootstrap(x, y, np.mean, resamples=300, seed=4)
    copies = paired_bootstrap(
        np.repeat(x[:, None], 3, axis=1),
        np.repeat(y[:, None], 3, axis=1),
        np.mean,
        resamples=300,
        seed=4,
    )
    assert copies == pytest.approx(single)


def test_networks_are_resampled_with_the_pairs():
    """b is two networks x and y (one seed each) on two pairs, b = [[0, 0], [0, 2]]
    by (pair, network); a is 0. Worked by hand over the pair multisets {0, 0},
    {0, 1}, {1, 1} (1/4, 1/2, 1/4) and the network draws xx, xy or yx, yy (1/4,
    1/2, 1/4): the mean takes 0 with 1/4 + 1/2 * 1/4 + 1/4 * 1/4 = 7/16, 0.5 with
    1/2 * 1/2, 1 with 1/2 * 1/4 + 1/4 * 1/2 and 2 with 1/4 * 1/4. The pairs alone
    (both networks always) would give 0, 0.5 and 1 only."""
    a = np.zeros((2, 1))
    b = np.array([[0.0, 0.0], [0.0, 2.0]])
    dist = network_distribution(
        a, b, ["p"], ["x", "y"], np.mean, resamples=16_000, seed=2
    )
    assert set(np.round(dist, 6)) == {0.0, 0.5, 1.0, 2.0}
    for value, p in ((0.0, 7 / 16), (0.5, 1 / 4), (1.0, 1 / 4), (2.0, 1 / 16)):
        freq = np.mean(np.isclose(dist, value))
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / len(dist))
    # A network's seeds come together: x under two seeds [0, 0] per pair is x.
    b3 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    dist3 = network_distribution(
        a, b3, ["p"], ["x", "x", "y"], np.mean, resamples=4000, seed=2
    )
    # xx (1/4) is 0, and yy (1/4) is b's y column; xy is now 1/3 of y's values.
    assert set(np.round(dist3, 6)) == {0.0, round(1 / 3, 6), round(2 / 3, 6), 1.0, 2.0}
    # One network a side is the pair bootstrap, draw for draw.
    np.testing.assert_array_equal(
        network_distribution(a, b, ["p"], ["x", "x"], np.mean, 300, 5),
        bootstrap_distribution(a, b, np.mean, 300, 5),
    )
    with pytest.raises(ValueError, match="one name per column"):
        network_distribution(a, b, ["p"], ["x"], np.mean)


def test_images_are_drawn_and_each_pair_follows_both_its_images():
    """One scene, images A, B, C, pairs AB, AC, BC. Three draws with replacement
    are 27 equally likely sequences; pair XY then appears m_X * m_Y times, and
    the three sequences of one image alone hold no pair and are drawn again.
    Enumerated over the 24 others, against the sampler's frequencies."""
    draw = image_rows(["A", "A", "B"], ["B", "C", "C"], ["s"] * 3)
    want = {}
    for seq in itertools.product(range(3), repeat=3):
        m = np.bincount(seq, minlength=3)
        counts = (m[0] * m[1], m[0] * m[2], m[1] * m[2])
        if sum(counts):
            want[counts] = want.get(counts, 0) + 1 / 24
    rng = np.random.default_rng(3)
    draws = 24_000
    seen = {}
    for _ in range(draws):
        counts = tuple(int(c) for c in draw(rng))
        seen[counts] = seen.get(counts, 0) + 1
    assert set(seen) == set(want)
    for counts, p in want.items():
        assert abs(seen[counts] / draws - p) < 4 * np.sqrt(p * (1 - p) / draws)


def test_an_image_is_one_of_its_scene():
    """Two scenes whose files share the names A and B: each draws its own two
    images, so each scene's pair appears once with probability 1/2 (one A and
    one B drawn), independently. Taken as one scene the two pairs would always
    appear together."""
    draw = image_rows(["A", "A"], ["B", "B"], ["s1", "s2"])
    rng = np.random.default_rng(4)
    counts = np.array([draw(rng) for _ in range(8000)])
    assert set(np.unique(counts)) == {0, 1}
    # Neither appears in 1/4 of the draws, which are drawn again: 1/3 each.
    for outcome in ((1, 0), (0, 1), (1, 1)):
        freq = np.mean((counts == outcome).all(axis=1))
        assert abs(freq - 1 / 3) < 4 * np.sqrt(2 / 9 / len(counts))
    with pytest.raises(ValueError, match="one image pair and scene per pair"):
        image_rows(["A"], ["B", "C"], ["s"])


def test_the_interval_over_images_widens_where_pairs_share_an_image():
    """Images A, B, C: b is better than a by 1 on the two pairs of image A (AB,
    AC) and worse by 2 on BC, under the mean. Over pairs the mean difference
    is 0 at the point estimate. Over images the resample keeps A's pairs out
    whenever A is not drawn (6 of the 24 non-empty sequences: BC alone, -2)
    and keeps BC out whenever B or C is missing with A drawn (12 of 24: +1):
    the 95 % interval runs from -2 to +1 exactly."""
    a = np.zeros(3)
    b = np.array([1.0, 1.0, -2.0])
    rows = image_rows(["A", "A", "B"], ["B", "C", "C"], ["s"] * 3)
    r = paired_bootstrap(a, b, np.mean, resamples=4000, seed=5, images=rows)
    assert r["diff"] == 0.0
    assert (r["images_lo"], r["images_hi"]) == (-2.0, 1.0)
    dist = network_distribution(
        a[:, None], b[:, None], ["a"], ["b"], np.mean, 4000, 5, rows=rows
    )
    assert np.mean(dist == -2.0) == pytest.approx(6 / 24, abs=0.03)
    assert np.mean(dist == 1.0) == pytest.approx(12 / 24, abs=0.03)


def _auc10(errors):
    return auc_exact(errors, (10,))["10"]


AUC10 = MultisetStatistic(_auc10, lambda e, counts: auc_exact_weighted(e, counts, 10))


def test_the_resamples_are_the_generators_index_draws():
    """The pair bootstrap, computed here without the module: the generator's
    ``(R, n)`` indices, each resample's errors gathered and their AUC taken,
    one resample at a time. The module reads the same draws as counts."""
    rng = np.random.default_rng(0)
    a = rng.exponential(10.0, size=(30, 2))
    b = rng.exponential(8.0, size=(30, 3))
    b[rng.random(b.shape) < 0.1] = 180.0
    idx = np.random.default_rng(7).integers(0, 30, size=(500, 30))
    want = [_auc10(b[i].ravel()) - _auc10(a[i].ravel()) for i in idx]
    for statistic in (AUC10, _auc10):
        got = bootstrap_distribution(a, b, statistic, resamples=500, seed=7)
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_counts_and_one_call_per_resample_give_the_same_intervals():
    """Every interval (pairs, networks, images, both) of an AUC read from the
    resamples' counts at once equals the one of the plain function called on
    each resample's repeated values; the mean likewise."""
    rng = np.random.default_rng(1)
    a = rng.exponential(10.0, size=(12, 2))
    b = rng.exponential(8.0, size=(12, 4))
    networks = (["p", "p"], ["x", "x", "y", "y"])
    # Two scenes: s's pairs among images A-D, t's among D-F.
    images = image_rows(
        list("AABBCCABDDEF"), list("BCCDDAEEEFFE"), [*"s" * 8, *"t" * 4]
    )
    keys = {"a", "b", "diff", "lo", "hi"} | {
        f"{kind}_{end}"
        for kind in ("networks", "images", "networks_images")
        for end in ("lo", "hi")
    }
    for fast, slow in ((AUC10, _auc10), (MEAN, np.mean)):
        args = dict(resamples=300, seed=3, networks=networks, images=images)
        got = paired_bootstrap(a, b, fast, **args)
        want = paired_bootstrap(a, b, slow, **args)
        assert set(got) == set(want) == keys
        assert got == pytest.approx(want, abs=1e-12)
