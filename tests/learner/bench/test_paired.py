"""Paired-ratio statistics against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from learner.bench.paired import interleave, paired_ratio


def test_paired_ratio_of_three_repetitions_by_hand():
    # Ratios 2/1, 6/2, 4/1 = 2, 3, 4: median 3. A resample of three has its median
    # at the smallest value whenever two of its draws are that value:
    # P = 3 (1/3)^2 (2/3) + (1/3)^3 = 7/27 > 2.5 %, likewise the largest, so the
    # 95 % interval is exactly [2, 4], 33 % either side: flagged unstable.
    r = paired_ratio([2.0, 6.0, 4.0], [1.0, 2.0, 1.0], loads=[3.0, 5.0, 4.0])
    assert r["ratios"] == [2.0, 3.0, 4.0]
    assert r["median"] == 3.0
    assert (r["lo"], r["hi"]) == (2.0, 4.0)
    assert r["stable"] is False
    assert r["repeats"] == 3
    assert r["load"] == {"median": 4.0, "min": 3.0, "max": 5.0}


def test_paired_ratio_is_stable_when_repetitions_agree_within_the_tolerance():
    # Ratios 1.00, 1.05, 0.95, 1.02, 0.98: every resampled median lies in
    # [0.95, 1.05], within 10 % of the median 1.00.
    r = paired_ratio([1.0, 1.05, 0.95, 1.02, 0.98], [1.0] * 5)
    assert r["median"] == pytest.approx(1.0)
    assert 0.95 <= r["lo"] <= 1.0 <= r["hi"] <= 1.05
    assert r["stable"] is True
    assert r["load"] is None
    # A tighter tolerance flags the same figures.
    assert (
        paired_ratio([1.0, 1.05, 0.95, 1.02, 0.98], [1.0] * 5, within=0.01)["stable"]
        is False
    )


def test_pairing_cancels_a_drift_that_hits_both_sides():
    # The machine slows down 3x over the run; B is always half of A's time.
    drift = np.array([1.0, 1.5, 2.0, 2.5, 3.0])
    r = paired_ratio(2.0 * drift, drift)
    assert r["median"] == 2.0 and (r["lo"], r["hi"]) == (2.0, 2.0)
    assert r["stable"] is True


def test_paired_ratio_rejects_unpaired_or_empty_input():
    with pytest.raises(ValueError, match="one value per repetition"):
        paired_ratio([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="one value per repetition"):
        paired_ratio([], [])
    with pytest.raises(ValueError, match="positive"):
        paired_ratio([1.0], [0.0])


def test_interleave_alternates_the_order_and_reads_the_load():
    calls = []
    arms = {"a": lambda: calls.append("a") or 1, "b": lambda: calls.append("b") or 2}
    results, loads = interleave(arms, 3)
    assert calls == ["a", "b", "b", "a", "a", "b"]
    assert results == {"a": [1, 1, 1], "b": [2, 2, 2]}
    assert len(loads) == 3 and all(x >= 0 for x in loads)


def _report(**medians):
    return {
        "ratios": {
            k: {
                "median": v,
                "lo": v * 0.95,
                "hi": v * 1.05,
                "stable": True,
                "load": {"median": 2.0, "min": 1.0, "max": 3.0},
            }
            for k, v in medians.items()
        }
    }


def test_stability_compares_runs_against_their_median(tmp_path, capsys):
    from learner.bench.stability import agreement, compare, main

    # Median 2.0; 1.8 and 2.3 lie 10 % and 15 % from it.
    assert agreement([2.0, 1.8, 2.3]) == pytest.approx(
        {"median": 2.0, "spread": 0.15, "agree": False}
    )
    assert agreement([2.0, 1.9, 2.1])["agree"] is True
    runs = [
        _report(speedup_2_over_1=1.9, step_over_bound=1.0),
        _report(speedup_2_over_1=1.8, step_over_bound=1.3),
        _report(speedup_2_over_1=1.85),
    ]
    rows = compare(runs)
    # Only the ratios every run reports.
    assert [r["key"] for r in rows] == ["speedup_2_over_1"]
    assert rows[0]["agree"] is True
    paths = []
    for i, r in enumerate(runs[:2]):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(__import__("json").dumps(r))
    # step_over_bound: 1.0 and 1.3 around their median 1.15, 13 % off: not within.
    assert main([str(p) for p in paths]) == 1
    out = capsys.readouterr().out
    assert "NOT within ±10% (±13%)" in out and "| 1.90 [" in out and "(2.0)" in out
