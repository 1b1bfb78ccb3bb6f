"""``rfp``: the command table, and that only the chosen command's module is
imported (fresh processes: this one has imported everything)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from learner.cli import COMMANDS, _chosen

ROOT = Path(__file__).resolve().parents[2]

IMPORTED = """
import sys
from learner.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print(sorted(m for m in sys.modules if m.startswith("learner.")))
"""


def _imported(*argv: str) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", IMPORTED.format(argv=list(argv))],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    return eval(out.stdout.strip().splitlines()[-1])


def test_chosen_is_the_first_word_that_names_a_command():
    assert _chosen(["eval", "--data", "train"]) == "eval"
    assert _chosen(["--help"]) is None
    assert _chosen(["bogus", "train"]) is None
    assert set(COMMANDS) >= {"train", "eval", "bench", "ngransac-init", "viz"}


def test_help_imports_no_stage_and_a_command_only_its_own():
    assert _imported("--help") == ["learner.cli"]
    got = _imported("eval", "--help")
    assert "learner.eval.pose" in got
    assert not {"learner.train", "learner.bench.bench", "learner.plot"} & set(got)
    assert "learner.train" in _imported("train", "--help")


def test_python_dash_m_learner_is_rfp():
    def run(*cmd: str) -> subprocess.CompletedProcess:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)

    a = run(sys.executable, "-m", "learner", "plot", "--help")
    rfp = "from learner.cli import main; main()"
    b = run(sys.executable, "-c", rfp, "plot", "--help")
    assert a.returncode == b.returncode == 0, a.stderr
    assert a.stdout == b.stdout and a.stdout.startswith("usage: rfp plot")
