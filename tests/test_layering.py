"""The core imports without Ray and wandb: Ray lives at the edge (rollout/actor.py,
the driver, deploy/), wandb in the driver only."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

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
