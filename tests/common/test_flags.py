"""One way between a config dataclass and flags: types read from the hints,
values converted the same way for YAML, --set and flags, and every stage's flags
giving back its config's defaults when none is passed."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from dataclasses import dataclass

import pytest

from common.flags import (
    add_arguments,
    field_docs,
    field_type,
    from_namespace,
    parse_value,
)


@dataclass(frozen=True)
class Small:
    count: int = 3
    """How many."""
    scale: float | None = None
    """A scale; None: none."""
    names: tuple[str, ...] = ("a",)
    """Names, comma-separated."""
    sizes: tuple[int, ...] = ()
    """Sizes, repeated."""
    fast: bool = False
    """Go fast."""
    either: str | int = "x"
    """An int when it reads as one."""


@dataclass(frozen=True)
class Larger(Small):
    extra: int = 1
    """One more."""


def _parse(*argv: str) -> Small:
    parser = argparse.ArgumentParser(prog="small")
    add_arguments(parser, Small, repeat=("sizes",))
    return from_namespace(Small, parser.parse_args(list(argv)))


def test_field_types_from_the_hints():
    assert field_type(int).members == (int,) and not field_type(int).optional
    ft = field_type(float | None)
    assert ft.members == (float,) and ft.optional and ft.name == "float | None"
    ft = field_type(tuple[int, ...] | None)
    assert ft.members == (tuple,) and ft.item is int and ft.optional
    assert field_type(str | int).members == (int, str)  # int tried first
    assert field_type(bool).name == "bool"


def test_parse_value_converts_and_names_what_it_expected():
    assert parse_value("4", int) == 4 and parse_value(4.0, int) == 4
    assert parse_value("1e-3", float) == 1e-3
    assert parse_value("3,4,", tuple[int, ...]) == (3, 4)
    assert parse_value(["a", 1], tuple[str, ...]) == ("a", "1")
    assert parse_value("yes", bool) is True and parse_value(0, bool) is False
    assert parse_value("7", str | int) == 7 and parse_value("x", str | int) == "x"
    assert parse_value(None, int | None) is None
    with pytest.raises(ValueError, match="expected an integer"):
        parse_value("none", int | None)  # YAML and --set: only null is None
    assert parse_value("None", int | None, ("none",)) is None
    for value, hint, message in [
        (4.5, int, "expected an integer, got 4.5"),
        ("x", float, "expected a number"),
        ("maybe", bool, "expected true/false"),
        (None, int, "null is not allowed \\(type int\\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_value(value, hint)


def test_flags_round_trip_a_dataclass():
    assert _parse() == Small()
    got = _parse(
        "--count", "5", "--scale", "0.5", "--names", "p,q", "--sizes", "1",
        "--sizes", "2", "--fast", "--either", "9",
    )  # fmt: skip
    assert got == Small(5, 0.5, ("p", "q"), (1, 2), True, 9)
    assert _parse("--scale", "none", "--no-fast").scale is None


def test_a_bad_flag_value_names_the_flag(capsys):
    with pytest.raises(SystemExit) as e:
        _parse("--count", "many")
    assert e.value.code == 2
    assert "--count" in capsys.readouterr().err


STAGES = {
    "learner.eval.pose": ("EvalConfig", "common.eval_spec"),
    "learner.eval.viz": ("VizConfig", None),
    "learner.eval.homography": ("HomographyEvalConfig", None),
    "learner.eval.sfm": ("SfmEvalConfig", None),
    "learner.reconstruct": ("ReconstructConfig", None),
    "learner.bench.bench": ("BenchConfig", "learner.bench.config"),
    "learner.ngransac.init": ("NGRansacInitConfig", "learner.ngransac.config"),
    "learner.diagnose": ("DiagnoseConfig", None),
    "learner.eval.compare": ("CompareConfig", None),
}
#: Flags a stage requires, with a value.
REQUIRED = {
    "learner.eval.viz": ["--data", "d"],
    "learner.eval.homography": ["--images", "d"],
    "learner.eval.sfm": ["--images", "d"],
    "learner.reconstruct": ["--images", "d", "--output", "o"],
    "learner.diagnose": ["--what", "snr"],
    "learner.eval.compare": ["--a", "x", "--b", "y"],
}


@pytest.mark.parametrize("name", sorted(STAGES))
def test_every_stage_takes_its_defaults_from_its_dataclass(name):
    module = importlib.import_module(name)
    cls_name, home = STAGES[name]
    cls = getattr(importlib.import_module(home or name), cls_name)
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    argv = REQUIRED.get(name, [])
    got = from_namespace(cls, parser.parse_args(argv))
    given = {argv[i][2:].replace("-", "_"): argv[i + 1] for i in range(0, len(argv), 2)}
    # A repeated flag given once is a one-item tuple.
    tuples = {f.name for f in dataclasses.fields(cls) if f.default == ()}
    given = {k: (v,) if k in tuples else v for k, v in given.items()}
    assert got == cls(**given)


def test_an_inherited_field_keeps_its_docstring_as_help(capsys):
    assert field_docs(Larger) == {**field_docs(Small), "extra": "One more."}
    assert field_docs(Larger)["count"] == "How many."
    parser = argparse.ArgumentParser(prog="larger")
    add_arguments(parser, Larger)
    text = " ".join(parser.format_help().split())
    assert "--count COUNT How many. (default: 3)" in text
    assert "--extra EXTRA One more. (default: 1)" in text
    assert from_namespace(Larger, parser.parse_args(["--count", "5"])) == Larger(
        count=5
    )
