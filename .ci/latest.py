"""Helpers of ``.ci/run --latest``: the project's dependencies without their
version bounds, and what the newest releases changed against constraints.txt.

    python .ci/latest.py requirements       names (with extras) to pip install
    python .ci/latest.py compare FILE       installed versions that differ from FILE
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parent.parent
#: Kept pinned: the CPU build on this disk (an unpinned torch is a CUDA build).
PINNED = {"torch"}


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~;\s]", requirement, maxsplit=1)[0]


def requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = project["dependencies"] + project["optional-dependencies"]["test"]
    return [_name(r) for r in reqs if _name(r).split("[")[0] not in PINNED]


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def compare(path: Path) -> list[str]:
    pinned = {}
    for line in path.read_text().splitlines():
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            pinned[_canon(name)] = version
    out = []
    for dist in metadata.distributions():
        name = _canon(dist.metadata["Name"])
        old = pinned.get(name)
        if old is None:
            out.append(f"{name}: new, {dist.version}")
        elif old != dist.version.split("+")[0]:
            out.append(f"{name}: {old} -> {dist.version}")
    return sorted(set(out))


if __name__ == "__main__":
    if sys.argv[1:2] == ["requirements"]:
        print(" ".join(requirements()))
    elif sys.argv[1:2] == ["compare"]:
        changed = compare(Path(sys.argv[2]))
        print("newest releases against constraints.txt:")
        print("\n".join(f"  {c}" for c in changed) or "  no change")
    else:
        sys.exit(__doc__)
