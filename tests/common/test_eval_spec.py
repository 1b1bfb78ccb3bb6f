"""The evaluation protocol's specs: ``--features`` and ``--data`` entries read,
layouts detected and datasets opened from real folders."""

from __future__ import annotations

import pytest

from common.eval_spec import (
    DataSpec,
    EvalConfig,
    detect_format,
    open_dataset,
    parse_data,
    parse_methods,
)
from tests.conftest import SHARED

REICHSTAG = SHARED / "data/reichstag/test"
TUM = SHARED / "data/tum_fr3_office"


def test_parse_methods_labels_and_errors():
    specs = parse_methods(("disk:/a/init.pth", "disk:/b/final.pth", "rootsift"), None)
    assert [s.label for s in specs] == ["disk:init", "disk:final", "rootsift"]
    assert specs[0].weights == "/a/init.pth" and specs[2].weights is None
    assert [s.label for s in parse_methods(("rootsift", "rootsift"), None)] == [
        "rootsift",
        "rootsift#2",
    ]
    assert parse_methods(("disk",), "/w.pth")[0].weights == "/w.pth"
    with pytest.raises(ValueError, match="unknown features 'sift'"):
        parse_methods(("sift",), None)
    with pytest.raises(ValueError, match="single --features"):
        parse_methods(("disk", "rootsift"), "/w.pth")
    with pytest.raises(ValueError, match="rootsift takes no weights"):
        parse_methods(("rootsift:/x.pth",), None)
    with pytest.raises(ValueError, match="at least one"):
        parse_methods((), None)


def test_parse_methods_takes_labels_before_an_equals_sign():
    specs = parse_methods(
        ("tuned=xfeat:/r/weights/xfeat.pth", "xfeat:/k/a=b.pt", "xfeat", "xfeat"),
        None,
    )
    assert [(s.label, s.features, s.weights) for s in specs] == [
        ("tuned", "xfeat", "/r/weights/xfeat.pth"),
        ("xfeat:a=b", "xfeat", "/k/a=b.pt"),  # "=" inside the path: no label
        ("xfeat", "xfeat", None),
        ("xfeat#2", "xfeat", None),
    ]
    # An automatic label steps around a given one; --weights keeps the label.
    auto = parse_methods(("xfeat=disk", "xfeat"), None)
    assert [s.label for s in auto] == ["xfeat", "xfeat#2"]
    assert [s.features for s in auto] == ["disk", "xfeat"]
    only = parse_methods(("pre=xfeat",), "/w.pth")[0]
    assert (only.label, only.weights) == ("pre", "/w.pth")
    with pytest.raises(ValueError, match="'a' is given twice"):
        parse_methods(("a=xfeat", "a=disk"), None)
    with pytest.raises(ValueError, match="empty label"):
        parse_methods(("=xfeat",), None)
    with pytest.raises(ValueError, match="unknown features 'xfet'"):
        parse_methods(("a=xfet",), None)


def test_parse_data_and_layout(tmp_path):
    assert parse_data("outdoor:/x/y") == parse_data("outdoor:/x/y")
    assert parse_data("indoor:/x").kind == "indoor"
    assert parse_data("/x").kind == "" and parse_data("/x").path == "/x"
    assert parse_data("/x").format is None
    spec = parse_data("indoor:colmap:/a:b")
    assert (spec.kind, spec.format, spec.path) == ("indoor", "colmap", "/a:b")
    assert parse_data("nerf:/f") == DataSpec("", "/f", "nerf")
    assert parse_data("synthetic:/f").path == "synthetic:/f"  # not a folder format
    with pytest.raises(ValueError, match="empty path"):
        parse_data("outdoor:colmap:")
    assert detect_format(REICHSTAG) == "yi"
    assert detect_format(TUM) == "pairs"
    with pytest.raises(ValueError, match=str(tmp_path)):
        detect_format(tmp_path)


def test_open_dataset_takes_the_format_prefix():
    room = SHARED / "data/train/room"
    cfg = EvalConfig(data=(f"indoor:colmap:{room}",), max_image_dim=320)
    ds = open_dataset(parse_data(cfg.data[0]), cfg)
    assert ds.scene == "room" and len(ds) == 239
    assert max(ds[0].image0.shape[:2]) == 320
    with pytest.raises(ValueError, match="transforms.json: field file"):
        open_dataset(parse_data(f"nerf:{room}"), cfg)
