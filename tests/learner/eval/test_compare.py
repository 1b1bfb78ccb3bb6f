"""rfp compare: the difference of two methods on the same pairs."""

from __future__ import annotations

import json

import pytest

from common.metrics import auc_exact
from learner.eval.compare import compare, load_method


def _records(errors, names):
    return [
        {
            "name": n,
            "error": e,
            "keypoints0": 10,
            "keypoints1": 12,
            "matches": 5,
            "inliers": 4,
            "gt_inliers": 3,
            "failed": e >= 180,
        }
        for n, e in zip(names, errors, strict=True)
    ]


def test_compare_per_scene_and_pooled(tmp_path):
    a = {"s1": _records([1.0, 30.0], ["p", "q"]), "s2": _records([4.0], ["r"])}
    b = {"s1": _records([0.5, 8.0], ["p", "q"]), "s2": _records([4.0], ["r"])}
    out = compare(a, b, resamples=300)
    assert set(out) == {"s1", "s2", "all"}
    assert out["all"]["pairs"] == 3
    want = auc_exact([0.5, 8.0, 4.0], (10,))["10"] - auc_exact([1, 30, 4], (10,))["10"]
    assert out["all"]["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert out["s2"]["auc"]["auc@10"]["diff"] == 0.0
    assert out["s1"]["stats_a"]["keypoints"] == 11


def test_different_pairs_are_refused():
    a = {"s": _records([1.0], ["p"])}
    b = {"s": _records([1.0], ["x"])}
    with pytest.raises(ValueError, match="different pairs"):
        compare(a, b, resamples=10)


def test_load_method_names_the_missing_label(tmp_path):
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"methods": {"xfeat": {"pairs": {}}}}))
    assert load_method(f"{path}:xfeat", None) == ("xfeat", {})
    path.write_text(json.dumps({"methods": {"xfeat:main": {"pairs": {"s": []}}}}))
    assert load_method(f"{path}:xfeat:main", None) == ("xfeat:main", {"s": []})
    assert load_method("xfeat:main", str(path)) == ("xfeat:main", {"s": []})
    with pytest.raises(ValueError, match="methods: xfeat:main"):
        load_method(f"{path}:disk", None)
