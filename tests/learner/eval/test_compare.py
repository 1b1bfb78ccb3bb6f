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


def test_the_command_line_writes_the_json_and_the_table(tmp_path, capsys):
    from learner.cli import main

    path = tmp_path / "r.json"
    a = _records([1.0, 30.0, 4.0], ["p", "q", "r"])
    b = _records([0.5, 8.0, 4.0], ["p", "q", "r"])
    methods = {"xfeat": {"pairs": {"s": a}}, "xfeat:rfp": {"pairs": {"s": b}}}
    path.write_text(json.dumps({"methods": methods}))
    out = tmp_path / "cmp.json"
    argv = ["compare", "--results", str(path), "--a", "xfeat", "--b", "xfeat:rfp"]
    assert main([*argv, "--resamples", "50", "--output", str(out)]) == out
    saved = json.loads(out.read_text())
    want = auc_exact([0.5, 8.0, 4.0], (10,))["10"] - auc_exact([1, 30, 4], (10,))["10"]
    assert saved["scenes"]["all"]["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert "| all |" in out.with_suffix(".md").read_text()
    with pytest.raises(SystemExit):
        main(["compare", "--a", "xfeat"])
    assert "--b" in capsys.readouterr().err
