"""``rfp eval`` end to end on a few real pairs; results.json checked against an
independent implementation of the protocol's AUCs and means.

:func:`check_results` also serves as a script for a full run:
``python -c "from tests.learner.eval.test_pose import check_results; check_results(P)"``
with P the path of results.json.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.config import EstimatorConfig
from common.eval_spec import EvalConfig, open_dataset, parse_data
from common.evaluation import (
    build_method,
    eval_estimator_config,
    evaluate_pair,
    pair_rng,
)
from common.viz import match_caption, matches_picture
from learner.dashboard_media import eval_match_pictures
from learner.eval.pose import add_arguments, config_from_args, main, run
from tests.conftest import SHARED

REICHSTAG = SHARED / "data/reichstag/test"
TUM = SHARED / "data/tum_fr3_office"
DISK = SHARED / "weights/disk_depth.pth"


def independent_auc_yi(errors, T):
    """Plain loops: mean over t = 5, 10, ..., T of the fraction of errors < t."""
    steps = list(range(5, T + 1, 5))
    return sum(sum(1 for e in errors if e < t) / len(errors) for t in steps) / len(
        steps
    )


def independent_auc_exact(errors, T, n_grid=20000):
    """Midpoint-rule integral of SuperGlue's recall curve (linear between sorted
    errors below T from (0, 0), flat after the last one), divided by T."""
    e = sorted(errors)
    n = len(e)
    knots = [(0.0, 0.0)] + [(x, (i + 1) / n) for i, x in enumerate(e) if x < T]
    total, k = 0.0, 0
    for j in range(n_grid):
        x = (j + 0.5) * T / n_grid
        while k + 1 < len(knots) and knots[k + 1][0] <= x:
            k += 1
        if k + 1 < len(knots):
            (x0, y0), (x1, y1) = knots[k], knots[k + 1]
            y = y0 + (x - x0) / (x1 - x0) * (y1 - y0)
        else:
            y = knots[k][1]
        total += y * T / n_grid
    return total / T


def check_results(path, tol_yi=1e-12, tol_exact=1e-3) -> float:
    """Recompute every scene's and mean's AUCs (both forms), failure counts and
    statistics from the per-pair records of a results.json; returns the largest
    deviation of the exact AUC (the Yi form must agree to rounding)."""
    results = json.loads(Path(path).read_text())
    worst = 0.0
    for m in results["methods"].values():
        for scene, recs in m["pairs"].items():
            s = m["scenes"][scene]
            errors = [r["error"] for r in recs]
            assert s["pairs"] == len(recs)
            assert s["failures"] == sum(r["failed"] for r in recs)
            assert all(r["error"] == 180.0 for r in recs if r["failed"])
            for T in (5, 10, 20):
                assert (
                    abs(s["auc_yi"][str(T)] - independent_auc_yi(errors, T)) <= tol_yi
                )
                d = abs(s["auc"][str(T)] - independent_auc_exact(errors, T))
                worst = max(worst, d)
                assert d <= tol_exact
            kp = [r["keypoints0"] for r in recs] + [r["keypoints1"] for r in recs]
            assert math.isclose(s["stats"]["keypoints"], sum(kp) / len(kp))
            ratios = [
                r["gt_inliers"] / r["matches"] if r["matches"] else 0 for r in recs
            ]
            assert math.isclose(s["stats"]["gt_inlier_ratio"], sum(ratios) / len(recs))
        for kind in ("outdoor", "indoor", "all"):
            group = [
                s for s in m["scenes"].values() if kind == "all" or s["kind"] == kind
            ]
            mean = m["mean"][kind]
            assert mean["scenes"] == len(group)
            if not group:
                assert mean["auc"] is None
                continue
            for T in ("5", "10", "20"):
                expected = sum(s["auc"][T] for s in group) / len(group)
                assert math.isclose(mean["auc"][T], expected, abs_tol=1e-12)
    return worst


def _args(*argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_arguments_and_validation():
    cfg = config_from_args(
        _args(
            "--data", f"outdoor:{REICHSTAG}", "--data", f"indoor:{TUM}",
            "--features", "rootsift", "--method", f"disk:{DISK}",
            "--max-image-dim", "320", "--max-pairs", "2", "--output", "/tmp/r.json",
        )
    )  # fmt: skip
    assert cfg.data == (f"outdoor:{REICHSTAG}", f"indoor:{TUM}")
    assert cfg.features == ("rootsift", f"disk:{DISK}")
    assert cfg.max_image_dim == 320 and cfg.max_pairs == 2 and cfg.workers == 0
    assert cfg.estimator == "opencv-ransac" and cfg.vis_threshold == 0.05
    assert cfg.detection == "paper"
    native = config_from_args(
        _args("--data", str(TUM), "--features", "xfeat", "--features", "rootsift",
              "--detection", "native")
    )  # fmt: skip
    assert native.detection == "native"
    bad = [
        (("--features", "rootsift", "--workers", "-1"), "Ray actors"),
        (("--features", "rootsift", "--estimator", "ngransac"), "ngransac-weights"),
        (("--features", "rootsift", "--estimator", "magsac"), "choices"),
        (("--features", "disk", "--features", "rootsift", "--weights", "w"), "single"),
        (("--features", "disk", "--detection", "native"), "XFeat's own detection"),
    ]
    for extra, message in bad:
        with pytest.raises(ValueError, match=message):
            config_from_args(_args("--data", str(TUM), *extra))
    with pytest.raises(ValueError, match="--data"):
        config_from_args(_args("--features", "rootsift"))


def test_eval_rootsift_end_to_end(tmp_path):
    cfg = EvalConfig(
        data=(f"outdoor:{REICHSTAG}", f"indoor:{TUM}"),
        features=("rootsift",),
        max_image_dim=320,
        max_pairs=2,
        output=str(tmp_path / "out" / "results.json"),
        progress=False,
    )
    path = main(cfg)
    results = json.loads(path.read_text())
    assert set(results["methods"]) == {"rootsift"}
    assert set(results["scenes"]) == {"reichstag", "tum_fr3_office"}
    assert results["scenes"]["reichstag"]["kind"] == "outdoor"
    assert results["mean"]["indoor"]["scenes"] == 1
    assert results["mean"]["all"]["pairs"] == 4
    assert [len(v) for v in results["pairs"].values()] == [2, 2]
    # Each record names its two images (rfp compare's interval over images),
    # the files its pair name was made from.
    for recs in results["pairs"].values():
        for rec in recs:
            assert "-".join(Path(x).stem for x in rec["images"]) == rec["name"]
    assert set(results["scenes"]["reichstag"]) >= {
        "pairs", "failures", "auc_yi", "auc", "stats",
    }  # fmt: skip
    assert check_results(path) < 1e-3
    table = path.with_suffix(".md").read_text()
    assert table.count("| rootsift |") == 5  # 2 scenes + 3 means
    png = cv2.imread(str(path.with_suffix(".png")))
    assert png is not None and png.shape[1] > 3 * png.shape[0] / 2  # three panels


def test_eval_two_methods_side_by_side(tmp_path):
    cfg = EvalConfig(
        data=(f"indoor:{TUM}",),
        features=("rootsift", f"disk:{DISK}"),
        max_image_dim=160,
        max_pairs=1,
        output=str(tmp_path / "results.json"),
        progress=False,
    )
    results = json.loads(main(cfg).read_text())
    assert list(results["methods"]) == ["rootsift", "disk:disk_depth"]
    assert "scenes" not in results  # several methods: only under "methods"
    for m in results["methods"].values():
        assert m["scenes"]["tum_fr3_office"]["pairs"] == 1
        assert m["mean"]["outdoor"]["scenes"] == 0
    disk = results["methods"]["disk:disk_depth"]
    assert disk["features"] == "disk" and disk["weights"] == str(DISK)
    rows = (tmp_path / "results.md").read_text().splitlines()
    scene_rows = [r for r in rows if r.startswith("| tum_fr3_office |")]
    assert [r.split("|")[2].strip() for r in scene_rows] == [
        "rootsift",
        "disk:disk_depth",
    ]
    check_results(tmp_path / "results.json")


def test_eval_synthetic_scene(tmp_path):
    cfg = EvalConfig(
        data=("synthetic",),
        format="synthetic",
        synthetic_pairs=1,
        features=("rootsift",),
        output=str(tmp_path / "results.json"),
        progress=False,
    )
    results = json.loads(main(cfg).read_text())
    scene = results["scenes"]["synthetic"]
    assert scene["pairs"] == 1 and scene["kind"] == ""
    # Untagged: in "all" only. Exact ground truth, textured planes: an easy pair.
    assert results["mean"]["outdoor"]["scenes"] == 0
    assert results["mean"]["all"]["scenes"] == 1
    assert results["pairs"]["synthetic"][0]["error"] < 5.0


@pytest.mark.slow
def test_ray_workers_give_the_same_numbers(tmp_path, ray_local):
    """--workers 2 (Ray actors, one pair per call) == --workers 0, pair by pair."""
    kw = dict(
        data=(f"outdoor:{REICHSTAG}", f"indoor:{TUM}"),
        features=("rootsift", f"disk:{DISK}"),
        max_image_dim=160,
        max_pairs=2,
        progress=False,
    )
    serial = run(EvalConfig(**kw, output=str(tmp_path / "a.json")))
    parallel = run(EvalConfig(**kw, workers=2, output=str(tmp_path / "b.json")))
    assert parallel["methods"].keys() == serial["methods"].keys()

    def untimed(pairs: dict) -> dict:
        return {
            scene: [
                {k: v for k, v in r.items() if not k.startswith("time")} for r in rs
            ]
            for scene, rs in pairs.items()
        }

    for label, res in serial["methods"].items():
        other = parallel["methods"][label]
        assert untimed(other["pairs"]) == untimed(res["pairs"])
        assert other["scenes"] == res["scenes"]
        assert other["mean"] == res["mean"]
    assert ray_local.is_initialized()


def test_eval_pictures_use_the_evaluation_s_detection():
    """``rfp eval``'s match pictures come from the evaluation's own methods: under
    ``--detection native``, XFeat's native detection (they were once rebuilt with
    the paper's whatever the flag said). Checked against pictures drawn from
    records computed here, under each detection."""
    cfg = EvalConfig(
        data=(f"indoor:{TUM}",),
        features=("xfeat",),
        detection="native",
        max_image_dim=160,
        max_pairs=1,
        progress=False,
    )
    pictures = eval_match_pictures(cfg)
    pair = open_dataset(parse_data(cfg.data[0]), cfg)[0]
    estimator = eval_estimator_config(EstimatorConfig(name=cfg.estimator))
    drawn = {}
    for detection in ("native", "paper"):
        method = build_method("xfeat", label="xfeat", detection_name=detection)
        rec = evaluate_pair(pair, method, estimator, pair_rng(cfg.seed, 0))
        title = match_caption(pair, rec, "xfeat")
        drawn[detection] = matches_picture(pair, rec, title)
    (key,) = pictures
    assert key == f"tum_fr3_office/{pair.name}/xfeat"
    assert np.array_equal(pictures[key], drawn["native"])
    assert not np.array_equal(drawn["native"], drawn["paper"])
