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


def test_seeds_pool_per_pair(tmp_path, capsys):
    """Two evaluations of the same pairs under two seeds: the AUCs are those of
    all four estimates of each method, the statistics their means, and the
    files come in through --results given twice."""
    from learner.cli import main

    names = ["p", "q"]
    runs_a = [{"s1": _records(e, names)} for e in ([1.0, 30.0], [3.0, 180.0])]
    runs_b = [{"s1": _records(e, names)} for e in ([0.5, 8.0], [2.0, 12.0])]
    runs_b[1]["s1"][0]["keypoints0"] = 30  # (30 + 12 + 3 * (10 + 12)) / 8
    out = compare(runs_a, runs_b, resamples=300)
    want = (
        auc_exact([0.5, 8.0, 2.0, 12.0], (10,))["10"]
        - auc_exact([1.0, 30.0, 3.0, 180.0], (10,))["10"]
    )
    assert out["all"]["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert out["all"]["pairs"] == 2 and out["all"]["seeds"] == [2, 2]
    assert out["s1"]["stats_b"]["keypoints"] == pytest.approx(13.5)
    files = []
    for seed, (ra, rb) in enumerate(zip(runs_a, runs_b, strict=True)):
        methods = {"x": {"pairs": ra}, "y": {"pairs": rb}}
        files += ["--results", str(tmp_path / f"r{seed}.json")]
        (tmp_path / f"r{seed}.json").write_text(json.dumps({"methods": methods}))
    saved = main(
        [
            "compare",
            *files,
            "--a",
            "x",
            "--b",
            "y",
            "--resamples",
            "50",
            "--output",
            str(tmp_path / "c.json"),
        ]
    )
    scenes = json.loads(saved.read_text())["scenes"]
    assert scenes["all"]["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert "under 2 seeds" in saved.with_suffix(".md").read_text()
    with pytest.raises(SystemExit):
        main(["compare", *files, "--a", f"{tmp_path / 'r0.json'}:x", "--b", "y"])
    assert "LABEL only" in capsys.readouterr().err
    swapped = [{"s1": _records([1.0, 30.0], ["q", "p"])}]
    with pytest.raises(ValueError, match="different pairs"):
        compare(runs_a, swapped + runs_b[1:], resamples=10)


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


def test_separately_evaluated_methods_pool_their_seeds(tmp_path, capsys):
    """--a FILE:LABEL and --b FILE:LABEL repeated once per seed (each network in
    its own files) give the same difference as the pooled AUCs computed here,
    with equal or unequal counts; a bare label or --results beside them are
    refused."""
    from learner.cli import main

    names = ["p", "q", "r"]
    errors_a = ([1.0, 30.0, 4.0], [3.0, 180.0, 6.0])
    errors_b = ([0.5, 8.0, 4.0], [2.0, 12.0, 9.0])
    flags = []
    for tag, runs in (("a", errors_a), ("b", errors_b)):
        for seed, errors in enumerate(runs):
            path = tmp_path / f"{tag}{seed}.json"
            methods = {"xfeat": {"pairs": {"s": _records(errors, names)}}}
            path.write_text(json.dumps({"methods": methods}))
            flags += [f"--{tag}", f"{path}:xfeat"]
    out = tmp_path / "c.json"
    main(["compare", *flags, "--resamples", "50", "--output", str(out)])
    saved = json.loads(out.read_text())["scenes"]["all"]
    want = (
        auc_exact([*errors_b[0], *errors_b[1]], (10,))["10"]
        - auc_exact([*errors_a[0], *errors_a[1]], (10,))["10"]
    )
    assert saved["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert saved["seeds"] == [2, 2] and saved["pairs"] == 3
    # Unequal counts pool each method's own seeds: b's first seed alone here.
    main(["compare", *flags[:-2], "--resamples", "50", "--output", str(out)])
    saved = json.loads(out.read_text())["scenes"]["all"]
    want = (
        auc_exact(errors_b[0], (10,))["10"]
        - auc_exact([*errors_a[0], *errors_a[1]], (10,))["10"]
    )
    assert saved["auc"]["auc@10"]["diff"] == pytest.approx(want)
    assert saved["seeds"] == [2, 1]
    assert "2 seeds for a and 1 for b" in out.with_suffix(".md").read_text()
    with pytest.raises(SystemExit):
        main(["compare", *flags[:2], "--a", "xfeat", *flags[4:], "--output", str(out)])
    assert "one per seed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compare", *flags, "--results", str(tmp_path / "a0.json")])
    assert "no --results" in capsys.readouterr().err


def test_several_networks_get_an_interval_over_networks_and_pairs(tmp_path):
    """--b of two networks (labels x and y), each under two RANSAC seeds, against
    one reference a: every pair's error is 5 under a, 1 under x and 180 under
    y. The pairs are alike, so resampling them alone leaves b - a (x and y
    pooled) a point. Resampling the networks too draws xx, xy or yx, yy with
    1/4, 1/2, 1/4, so the 95 % interval runs from yy's difference to xx's."""
    from learner.cli import main

    names = ["p", "q", "r"]
    flags = []
    for tag, label, error, seeds in (("a", "pre", 5.0, 2), ("b", "x", 1.0, 2)) + (
        ("b", "y", 180.0, 2),
    ):
        for seed in range(seeds):
            path = tmp_path / f"{label}{seed}.json"
            methods = {label: {"pairs": {"s": _records([error] * 3, names)}}}
            path.write_text(json.dumps({"methods": methods}))
            flags += [f"--{tag}", f"{path}:{label}"]
    out = tmp_path / "c.json"
    main(["compare", *flags, "--resamples", "400", "--output", str(out)])
    saved = json.loads(out.read_text())
    d = saved["scenes"]["all"]["auc"]["auc@10"]
    ref = auc_exact([5.0] * 6, (10,))["10"]
    xy = auc_exact([1.0] * 6 + [180.0] * 6, (10,))["10"] - ref
    xx, yy = auc_exact([1.0] * 12, (10,))["10"] - ref, -ref
    assert d["diff"] == pytest.approx(xy)
    assert (d["lo"], d["hi"]) == pytest.approx((xy, xy))
    assert (d["networks_lo"], d["networks_hi"]) == pytest.approx((yy, xx))
    assert saved["scenes"]["all"]["networks"] == [1, 2]
    assert saved["b"] == "x, y"
    table = out.with_suffix(".md").read_text()
    assert "a's 1 and b's 2 networks" in table
    # The table prints the saved bounds (checked against yy and xx above): xx's
    # 0.3625 sits on a rounding boundary that float sums may take either way.
    assert f"[{d['networks_lo']:+.3f}, {d['networks_hi']:+.3f}] |" in table
    # Evaluations under one label stay one network: no second interval.
    main(["compare", *flags[:6], "--resamples", "50", "--output", str(out)])
    saved = json.loads(out.read_text())["scenes"]["all"]
    assert "networks_lo" not in saved["auc"]["auc@10"] and saved["networks"] == [1, 1]


def test_a_network_is_its_weights_file_where_the_results_name_one():
    """K8's files labelled differently under two seeds are one network; two
    networks labelled alike are two; without weights the label decides."""
    from learner.eval.compare import network_of

    k8 = {"features": "xfeat", "weights": "w/K8.pt"}
    assert network_of(k8, "xfeat:K8_cal") == network_of(k8, "K8") == "xfeat:w/K8.pt"
    assert network_of({**k8, "weights": "w/K8s1.pt"}, "K8") != network_of(k8, "K8")
    assert network_of({"features": "xfeat", "weights": None}, "pre") == "pre"


def test_pairs_sharing_an_image_get_an_interval_over_images(tmp_path):
    """Images A, B, C of one scene, pairs A-B, A-C, B-C: a's error is 5 on all,
    b's 1 on A's two pairs and 180 on B-C. Over images (see
    tests/common/test_bootstrap.py) a resample without A (1/4 of them) draws
    B and C as 2 + 1 and holds B-C twice, b - a = -AUC(5, 5); one with A and
    without B or C (1/2) holds one of A's pairs twice, AUC(1, 1) - AUC(5, 5):
    the interval runs between the two exactly. (The trapezoid AUC depends on
    how many errors tie, so the counts matter.) The
    images come from the names, or from a record's ``images`` where it has them
    (they win over its name)."""
    from learner.eval.compare import pair_images

    names = ["A-B", "A-C", "B-C"]
    a = {"s": _records([5.0] * 3, names)}
    b = {"s": _records([1.0, 1.0, 180.0], names)}
    out = compare(a, b, resamples=2000)
    d = out["all"]["auc"]["auc@10"]
    auc5, auc1 = (auc_exact([e, e], (10,))["10"] for e in (5.0, 1.0))
    assert (d["images_lo"], d["images_hi"]) == pytest.approx((-auc5, auc1 - auc5))
    assert out["all"]["images"] == 3
    # Records naming their images: the same pairs under other names.
    images = (["A", "B"], ["A", "C"], ["B", "C"])
    for side in (a, b):
        for k, (r, pair) in enumerate(zip(side["s"], images, strict=True)):
            r["name"], r["images"] = f"p{k}-x-y", pair
    again = compare(a, b, resamples=2000)["all"]["auc"]["auc@10"]
    assert (again["images_lo"], again["images_hi"]) == (d["images_lo"], d["images_hi"])
    # Names not of the STEM0-STEM1 form and no images: no interval over images.
    assert pair_images(_records([1.0], ["p"])) is None
    assert pair_images(_records([1.0], ["a-b-c"])) is None
    plain = compare({"s": _records([5.0], ["p"])}, {"s": _records([1.0], ["p"])}, 50)
    assert "images_lo" not in plain["all"]["auc"]["auc@10"]
    assert plain["all"]["images"] is None


def test_the_table_gives_each_interval_a_column(tmp_path):
    from learner.eval.compare import markdown

    names = ["A-B", "A-C", "B-C"]
    a = {"s": _records([5.0] * 3, names)}
    b = {"s": _records([1.0, 1.0, 180.0], names)}
    table = markdown(compare(a, b, resamples=200), "pre", "new")
    assert "| b - a | pairs | images |" in table
    assert "pairs sharing an image are not independent" in table
    row = next(line for line in table.splitlines() if "| all | 3 | auc@10 |" in line)
    assert row.count("[") == 2
