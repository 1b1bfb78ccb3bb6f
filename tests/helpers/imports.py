"""The project's import graph from its source: an AST scan of every ``import``
statement, function-level and ``TYPE_CHECKING`` ones included (they run, or are
read, all the same), with relative imports resolved. No module is imported."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Import:
    source: str  # the importing module
    target: str  # the project module imported, or the external top-level name
    line: int
    local: bool  # inside a function (or a class body's method)
    external: bool


def find_modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """``{dotted name: path}`` of every ``.py`` file under ``root/PACKAGE``."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a project module."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _absolute(module: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = module.split(".")
    if path.name != "__init__.py":
        package = package[:-1]  # a module's relative imports start at its package
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _local_lines(tree: ast.AST) -> set[int]:
    """Line numbers of import statements inside a function body."""
    lines: set[int] = set()
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import | ast.ImportFrom):
                    lines.add(node.lineno)
    return lines


def scan(root: Path, packages: tuple[str, ...]) -> tuple[list[str], list[Import]]:
    """The modules of ``packages`` under ``root`` and every import they make."""
    modules = find_modules(root, packages)
    found: list[Import] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        local = _local_lines(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _absolute(name, path, node)
                # `from pkg import sub` imports the module pkg.sub; a name that is
                # no module is an attribute of pkg.
                subs = [f"{base}.{a.name}" for a in node.names]
                targets = [s for s in subs if s in modules]
                if len(targets) < len(subs):
                    targets.append(base)
            else:
                continue
            for t in targets:
                project = _resolve(t, modules)
                ext = project is None
                target = t.split(".")[0] if ext else project
                if target != name:
                    found.append(
                        Import(name, target, node.lineno, node.lineno in local, ext)
                    )
    return sorted(modules), found


def cycles(modules: list[str], imports: list[Import]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for i in imports:
        if not i.external:
            graph[i.source].add(i.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in modules:
        if v not in index:
            visit(v)
    return sorted(out)


def violations(
    modules: list[str],
    imports: list[Import],
    ray_allowed: frozenset[str],
    wandb_allowed: frozenset[str],
    cli: str,
    cli_allowed: frozenset[str],
) -> list[str]:
    """Every break of the layering rule, one line each (empty: none)."""
    rank = {"common": 0, "rollout": 1, "learner": 2}
    out = [f"cycle: {' <-> '.join(c)}" for c in cycles(modules, imports)]
    for i in imports:
        where = f"{i.source}:{i.line} imports {i.target}"
        if i.external:
            if i.target == "ray" and i.source not in ray_allowed:
                out.append(f"ray outside {sorted(ray_allowed)}: {where}")
            if i.target == "wandb" and i.source not in wandb_allowed:
                out.append(f"wandb outside {sorted(wandb_allowed)}: {where}")
            continue
        a, b = i.source.split(".")[0], i.target.split(".")[0]
        if a in rank and b in rank and rank[b] > rank[a]:
            out.append(f"{a} must not import {b}: {where}")
        if i.target == cli and i.source not in cli_allowed:
            out.append(f"only {sorted(cli_allowed)} may import the CLI: {where}")
    return out
