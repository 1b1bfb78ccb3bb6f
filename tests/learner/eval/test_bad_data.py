"""Bad input reported whole: ``rfp eval`` checks every entry of the data before it
evaluates anything and reports each bad one (file, line, field, reason) at once;
``--skip-bad`` evaluates the rest and records what it skipped. Training on the
same folder skips and counts the bad pairs, and its summary lists them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from common.config import load_config
from learner import train
from learner.cli import main as cli_main
from tests.conftest import SHARED
from tests.helpers.configs import FAST

TUM = SHARED / "data" / "tum_fr3_office"

#: Line number -> (field, words of the reason) of each bad line written below,
#: worked out by hand from the change made to a good line.
BAD_LINES = {
    3: ("fields", "expected 38 fields, got 37"),
    4: ("K1", "not a number: 'x1.5'"),
    5: ("K0", "non-finite value"),
    6: ("K0", "singular matrix"),
    7: ("T_0to1", "R is not a rotation matrix"),
    8: ("rot0", "EXIF rotation 90 is not supported"),
    9: ("T_0to1", "not a number: 'abc'"),
    10: ("T_0to1", "zero translation (no baseline)"),
    11: ("K1", "last row must be (0, 0, 1)"),
    12: ("rot1", "not a number: 'r'"),
}
#: Image entries that are bad: (image name, reason).
BAD_IMAGES = [("missing.png", "file not found"), ("garbage.png", "not a readable")]


@pytest.fixture
def bad_folder(tmp_path) -> Path:
    """Two good TUM pairs, then ten malformed lines and two bad images."""
    root = tmp_path / "tum_bad"
    (root / "images").mkdir(parents=True)
    good = [
        ln.split() for ln in (TUM / "pairs_with_gt.txt").read_text().splitlines()[:2]
    ]
    for tokens in good:
        for name in tokens[:2]:
            shutil.copy(TUM / "images" / name, root / "images" / name)
    (root / "images" / "garbage.png").write_bytes(b"\x89PNG not really")

    def variant(**changes) -> str:
        tokens = list(good[0])
        for index, value in changes.items():
            tokens[int(index[1:])] = value
        return " ".join(tokens)

    lines = [
        " ".join(good[0]),  # 1
        " ".join(good[1]),  # 2
        " ".join(good[0][:-1]),  # 3: a field short
        variant(f14="x1.5"),  # 4
        variant(f4="nan"),  # 5
        variant(f4="0", f8="0"),  # 6
        variant(f22="2.0"),  # 7
        variant(f2="90"),  # 8
        variant(f30="abc"),  # 9
        variant(f25="0", f29="0", f33="0"),  # 10: t = 0
        variant(f19="1"),  # 11: K1 last row (1, 0, 1)
        variant(f3="r"),  # 12
        variant(f1="missing.png"),  # 13
        variant(f0="garbage.png"),  # 14
        "# a comment",
    ]
    (root / "pairs_with_gt.txt").write_text("\n".join(lines) + "\n")
    return root


def _eval(folder: Path, out: Path, *extra: str):
    return cli_main(
        [
            "eval",
            "--data",
            f"indoor:{folder}",
            "--features",
            "rootsift",
            "--max-image-dim",
            "96",
            "--max-keypoints",
            "200",
            "--no-progress",
            "--output",
            str(out),
            *extra,
        ]
    )


def _expected(folder: Path) -> set[tuple]:
    listing = str(folder / "pairs_with_gt.txt")
    out = {(listing, line, field) for line, (field, _) in BAD_LINES.items()}
    out |= {(str(folder / "images" / name), None, "image") for name, _ in BAD_IMAGES}
    return out


def test_eval_reports_every_bad_entry_before_evaluating(bad_folder, tmp_path, capsys):
    out = tmp_path / "results.json"
    with pytest.raises(SystemExit) as e:
        _eval(bad_folder, out)
    assert e.value.code == 2
    err = capsys.readouterr().err
    print(err)  # the closing note of issue 17 quotes it
    assert "12 bad entries in the data; nothing was evaluated" in err
    listing = bad_folder / "pairs_with_gt.txt"
    for line, (field, reason) in BAD_LINES.items():
        assert f"{listing}:{line}: field {field}: {reason}" in err, (line, err)
    for name, reason in BAD_IMAGES:
        assert f"{bad_folder / 'images' / name}: field image: {reason}" in err
    assert not out.exists()  # stopped before any evaluation


def test_skip_bad_evaluates_the_rest_and_records_what_it_skipped(bad_folder, tmp_path):
    out = Path(_eval(bad_folder, tmp_path / "results.json", "--skip-bad"))
    results = json.loads(out.read_text())
    skipped = results["skipped"]
    assert {(b["file"], b["line"], b["field"]) for b in skipped} == _expected(
        bad_folder
    )
    # Pairs 0 and 1 (lines 1 and 2) are the only ones evaluated.
    assert sorted(b["pair"] for b in skipped) == list(range(2, 14))
    assert results["scenes"]["tum_bad"]["pairs"] == 2
    table = out.with_suffix(".md").read_text()
    assert "Skipped 12 bad entries (--skip-bad)" in table
    assert f"| {bad_folder / 'pairs_with_gt.txt'} | 10 | T_0to1 |" in table


def test_training_skips_counts_and_lists_the_bad_pairs(bad_folder, tmp_path):
    cfg = load_config(
        None,
        [
            *FAST,
            f"run_dir={tmp_path / 'run'}",
            "data.source=pairs",
            f"data.path={bad_folder}",
            "data.max_image_dim=96",
            # Two good pairs in 14: six steps of one pair read three epochs,
            # so every bad entry is met at least twice.
            "train.iterations=6",
        ],
    )
    run_dir = train.main(cfg)
    summary = json.loads((run_dir / "summary.json").read_text())
    listing = bad_folder / "pairs_with_gt.txt"
    expected = {
        f"{listing}:{line}: field {f}: {r}" for line, (f, r) in BAD_LINES.items()
    }
    expected |= {
        f"{bad_folder / 'images' / n}: field image: {r}" for n, r in BAD_IMAGES
    }
    errors = {b["error"] for b in summary["bad_pairs"]}
    # Each distinct error once, with the reason as the reader words it.
    assert len(errors) == len(summary["bad_pairs"]) == 12
    for want in expected:
        assert any(e.startswith(want) for e in errors), want
    assert summary["skipped_pairs"] == sum(b["times"] for b in summary["bad_pairs"])
    assert all(b["times"] >= 2 for b in summary["bad_pairs"])
    last = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert last[-1]["train/skipped_pairs"] == summary["skipped_pairs"]
