"""The layering rule, enforced from the code: ``common`` <- ``rollout`` <-
``learner`` with no cycle, ``import ray`` only in ``rollout/actor.py`` and
``rollout/ray_session.py``, wandb only in the driver's dashboard, no module
importing the CLI (an AST scan of every import, :mod:`tests.helpers.imports`); and
the core importing with Ray and wandb blocked."""

from __future__ import annotations

import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

from tests.helpers.imports import cycles, scan, violations

ROOT = Path(__file__).resolve().parent.parent

BLOCKER = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('ray', 'wandb'):
            raise ImportError(f'blocked import of {name}')
        return None
sys.meta_path.insert(0, Block())
"""


def _core_modules() -> list[str]:
    import common

    names = [m.name for m in pkgutil.walk_packages(common.__path__, "common.")]
    return sorted(names) + ["rollout.worker", "learner.learner", "learner.reinforce"]


def test_core_imports_with_ray_and_wandb_blocked():
    modules = _core_modules()
    assert "common.sampling" in modules and len(modules) > 8
    code = BLOCKER + "".join(f"import {m}\n" for m in modules) + "print('ok')"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_blocker_really_blocks():
    code = BLOCKER + "import ray\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0 and "blocked import of ray" in out.stderr


def test_model_files_import_torch_only():
    """Model files: torch (and kornia for DISK), no cv2, Ray, wandb or downloads;
    packaged weights are found by path, their packages never imported."""
    for path in (ROOT / "common" / "models").glob("*.py"):
        text = path.read_text()
        for banned in (
            "import cv2",
            "import ray",
            "import wandb",
            "urllib",
            "requests",
            "load_state_dict_from_url",
            "hub.",
            "import scm_",
            "from scm_",
        ):
            assert banned not in text, f"{path.name} contains {banned!r}"
    xfeat = (ROOT / "common" / "models" / "xfeat.py").read_text()
    assert "import kornia" not in xfeat  # XFeat: torch alone


# ------------------------------------------------- the rule, from the source
PACKAGES = ("common", "rollout", "learner", "deploy")
RULE = dict(
    # Ray at the edge: its actors and session; everything else goes through them.
    ray_allowed=frozenset({"rollout.actor", "rollout.ray_session"}),
    # wandb in the driver only.
    wandb_allowed=frozenset({"learner.dashboard"}),
    cli="learner.cli",
    # `python -m learner CMD` is the CLI's own entry point.
    cli_allowed=frozenset({"learner.__main__"}),
)


def test_the_project_keeps_the_layering_rule():
    modules, imports = scan(ROOT, PACKAGES)
    assert "rollout.pool" in modules and "learner.eval.pose" in modules
    assert any(i.local for i in imports)  # function-level imports are scanned
    assert cycles(modules, imports) == []
    assert violations(modules, imports, **RULE) == []


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_scanner_finds_every_kind_of_violation(tmp_path):
    """A small synthetic project with one violation of each kind, the cycle and the
    wrong-way import made at function level, the CLI import relative."""
    _write(
        tmp_path,
        {
            "common/__init__.py": "",
            "common/a.py": "import numpy\n",
            "common/b.py": "from common import a\n",
            "rollout/__init__.py": "",
            "rollout/worker.py": (
                "from common.b import thing\n"
                "def f():\n    from learner.step import g\n    import ray\n"
            ),
            "rollout/actor.py": "import ray\n",
            "learner/__init__.py": "",
            "learner/__main__.py": "from learner.cli import main\n",
            "learner/step.py": "from . import cli\nimport wandb\n",
            "learner/cli.py": (
                "def main():\n    from learner.step import g\n"
                "    from rollout import worker\n"
            ),
        },
    )
    modules, imports = scan(tmp_path, ("common", "rollout", "learner"))
    assert modules == [
        "common", "common.a", "common.b", "learner", "learner.__main__",
        "learner.cli", "learner.step", "rollout", "rollout.actor", "rollout.worker",
    ]  # fmt: skip
    edges = {(i.source, i.target, i.local) for i in imports if not i.external}
    assert ("common.b", "common.a", False) in edges  # `from pkg import module`
    assert ("learner.step", "learner.cli", False) in edges  # relative
    assert ("rollout.worker", "learner.step", True) in edges  # function level
    assert ("rollout.worker", "common.b", False) in edges  # `thing` is no module
    # cli -> rollout.worker -> learner.step -> cli, two of them at function level
    three = ["learner.cli", "learner.step", "rollout.worker"]
    assert cycles(modules, imports) == [three]
    found = violations(modules, imports, **RULE)
    assert sorted(found) == [
        "cycle: learner.cli <-> learner.step <-> rollout.worker",
        "only ['learner.__main__'] may import the CLI: learner.step:1 imports "
        "learner.cli",
        "ray outside ['rollout.actor', 'rollout.ray_session']: rollout.worker:4 "
        "imports ray",
        "rollout must not import learner: rollout.worker:3 imports learner.step",
        "wandb outside ['learner.dashboard']: learner.step:2 imports wandb",
    ]


def test_a_bad_import_in_a_copy_of_the_project_fails_the_rule(tmp_path):
    """The real tree, copied, with one function-level import that closes a cycle
    and breaks the direction: the rule that passes on the tree catches it."""
    for pkg in PACKAGES:
        skip = shutil.ignore_patterns("__pycache__")
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=skip)
    worker = tmp_path / "rollout" / "worker.py"
    bad = "\n\ndef _bad():\n    from learner.step import train_step\n"
    worker.write_text(worker.read_text() + bad)
    modules, imports = scan(tmp_path, PACKAGES)
    found = violations(modules, imports, **RULE)
    wrong_way = "rollout must not import learner: rollout.worker:"
    assert any(v.startswith(wrong_way) for v in found), found
    cyc = cycles(modules, imports)
    assert len(cyc) == 1 and {"rollout.worker", "learner.step"} <= set(cyc[0])
