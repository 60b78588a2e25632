"""The house's figures for docs/architecture.md, measured from the source tree (no imports of the project).

    python scripts/architecture_figures.py [--root DIR] [--option NAME ...] [--option-commit SHA ...]

- the largest module of the shipped code (the service, the model, the protocol, the SDK) and of the test
  harness, and how many lines each room holds;
- imports inside functions, per room (a lazy import is sometimes right; 148 of them were how the tree hid
  the line between the shared protocol and the server);
- import names shipped by more than one distribution (every ``pyproject.toml`` of the tree, read with
  setuptools' own package finder);
- cycles between sub-packages, and shared code that imports what it must not: the protocol (or the ROS glue,
  where the model held it) the SDK, the model or the service; the model (but its command line) the SDK;
- ``--option NAME``: the files of the shipped code that mention a request option;
- ``--option-commit SHA``: the files and the edits (diff hunks) a commit that added an option made.

It reads whatever layout it finds, so the same script measures the tree before and after a move
(``git worktree add /tmp/before 40558e7 && python scripts/architecture_figures.py --root /tmp/before``).
"""

from __future__ import annotations

import argparse
import ast
import collections
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

#: the rooms whose code ships (a service image or the robot's wheels), wherever this tree keeps them
SHIPPED = ("silica_core", "app", "silica_client", "silica_protocol")
#: the test harness (tests, benches and scripts share it), wherever this tree keeps it
HARNESS = ("app/testing", "harness/silica_harness")


def _package_dirs(root: Path) -> dict[str, Path]:
    """Import name -> its folder, for the shipped top-level packages of this tree."""
    out = {}
    for name in SHIPPED:
        for where in (root / name, root / "clients" / name, root / "protocol" / name):
            if (where / "__init__.py").exists():
                out[name] = where
    return out


def _modules(folder: Path, skip: tuple[Path, ...] = ()) -> list[Path]:
    return sorted(p for p in folder.rglob("*.py") if not any(p.is_relative_to(s) for s in skip))


def _inner_imports(path: Path) -> collections.Counter:
    """Import statements inside a function (each counted once, however deep): ``own`` of the project's own
    packages (a lazy import of a room that the module could import at the top is a line hidden in code),
    ``third_party`` of the others (torch, diffusers, optional extras: often right to defer)."""
    n: collections.Counter = collections.Counter()

    def visit(node, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if inside and isinstance(child, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in child.names] if isinstance(child, ast.Import) else [child.module or ""]
                own = child.level > 0 if isinstance(child, ast.ImportFrom) else False
                own = own or any(name.split(".")[0] in SHIPPED + ("silica_harness",) for name in names)
                n["own" if own else "third_party"] += 1
            visit(child, inside or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(path.read_text()), False)
    return n


def _imports(path: Path, module: str) -> set[str]:
    """The modules ``path`` (module ``module``) imports, anywhere in it, absolute."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: -node.level] if path.name != "__init__.py" else \
                    module.split(".")[: len(module.split(".")) - node.level + 1]
                if node.module:
                    out.add(".".join(base + [node.module]))
                else:
                    out.update(".".join(base + [a.name]) for a in node.names)
            elif node.module:
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _module_name(path: Path, package_dir: Path, name: str) -> str:
    rel = path.relative_to(package_dir).with_suffix("")
    parts = [name, *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _distributions(root: Path) -> dict[str, list[str]]:
    """Import name (top-level package or sub-package) -> the distributions that ship it."""
    from setuptools import find_packages

    ships: dict[str, list[str]] = collections.defaultdict(list)
    for pyproject in sorted(root.glob("**/pyproject.toml")):
        if any(part in (".venv", "build", "node_modules", ".mutation") for part in pyproject.parts):
            continue
        doc = tomllib.loads(pyproject.read_text())
        name = doc.get("project", {}).get("name")
        find = doc.get("tool", {}).get("setuptools", {}).get("packages", {}).get("find")
        if not name or find is None:
            continue
        for where in find.get("where", ["."]):
            for pkg in find_packages(where=str(pyproject.parent / where), include=find.get("include", ["*"]),
                                     exclude=find.get("exclude", ())):
                ships[pkg].append(name)
    return {pkg: dists for pkg, dists in ships.items() if len(dists) > 1}


def _room(module: str, packages: dict[str, Path]) -> str:
    """A module's room: its sub-package (``silica_core.training``), or the top-level package for the
    modules directly in it."""
    parts = module.split(".")
    if len(parts) > 1 and parts[0] in packages and (packages[parts[0]] / parts[1]).is_dir():
        return ".".join(parts[:2])
    return parts[0]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Cycles of two sibling sub-packages (``silica_core.training`` <-> ``silica_core.evaluation``: the ones a
    review meets first) in an import graph."""
    return sorted({tuple(sorted((a, b))) for a, outs in graph.items() for b in outs
                   if a in graph.get(b, ()) and "." in a and "." in b})


def measure(root: Path, options: tuple[str, ...] = ()) -> dict:
    packages = _package_dirs(root)
    harness = [root / h for h in HARNESS if (root / h).exists()]
    lines, inner, largest = {}, {}, []
    graph: dict[str, set[str]] = collections.defaultdict(set)
    sdk_importers = []
    for name, folder in packages.items():
        mods = _modules(folder, tuple(harness))
        lines[name] = sum(len(p.read_text().splitlines()) for p in mods)
        counts = sum((_inner_imports(p) for p in mods), collections.Counter())
        inner[name] = {"own": counts["own"], "third_party": counts["third_party"]}
        for p in mods:
            largest.append((len(p.read_text().splitlines()), str(p.relative_to(root))))
            module = _module_name(p, folder, name)
            targets = _imports(p, module)
            for t in targets:
                if t.split(".")[0] in packages and _room(t, packages) != _room(module, packages):
                    graph[_room(module, packages)].add(_room(t, packages))
            # the shared protocol may import neither the SDK nor the model (nor the service); the model (all of
            # silica_core but its command line, the composition root) not the SDK
            banned = {"silica_core", "silica_client", "app"} if name == "silica_protocol" else \
                {"silica_client"} if name == "silica_core" and not module.startswith("silica_core.cli") else set()
            ros_in_core = module.startswith("silica_core.ros")  # before issue 28 the ROS glue was the model's
            if ros_in_core:
                banned = {"silica_client"}
            if any(t.split(".")[0] in banned for t in targets):
                sdk_importers.append(str(p.relative_to(root)))
    harness_mods = [p for h in harness for p in _modules(h)]
    harness_largest = max(((len(p.read_text().splitlines()), str(p.relative_to(root))) for p in harness_mods),
                          default=(0, None))
    out = {
        "largest_shipped_module": {"path": max(largest)[1], "lines": max(largest)[0]},
        "largest_module_per_package": {name: max((n, path) for n, path in largest if path.startswith(
            str(folder.relative_to(root)) + "/"))[::-1] for name, folder in packages.items()},
        "largest_harness_module": {"path": harness_largest[1], "lines": harness_largest[0]},
        "lines": lines,
        "harness_lines": sum(len(p.read_text().splitlines()) for p in harness_mods),
        "harness_in_app": any(h.is_relative_to(root / "app") for h in harness),
        "inner_imports": inner,
        "inner_imports_total": sum(v["own"] + v["third_party"] for v in inner.values()),
        "inner_imports_of_own_packages": sum(v["own"] for v in inner.values()),
        "import_names_in_several_distributions": _distributions(root),
        "subpackage_cycles": [list(c) for c in _cycles(graph)],
        "shared_code_importing_what_it_must_not": sorted(sdk_importers),
    }
    for option in options:
        word = re.compile(rf"\b{re.escape(option)}\b")
        out[f"files_mentioning_{option}"] = sorted(
            str(p.relative_to(root)) for folder in packages.values() for p in _modules(folder, tuple(harness))
            if word.search(p.read_text()))
    return out


def commit_edits(root: Path, sha: str) -> dict:
    """Files and diff hunks of one commit, split into code, docs, tests and tooling (scripts/, bench/)."""
    diff = subprocess.run(["git", "-C", str(root), "show", "--format=", "-U0", sha], capture_output=True, text=True,
                          check=True).stdout
    files: dict[str, int] = {}
    current = None
    for line in diff.splitlines():
        if line.startswith("+++ "):
            current = line[6:] if line.startswith("+++ b/") else None
            if current:
                files[current] = 0
        elif line.startswith("@@") and current:
            files[current] += 1

    def kind(path: str) -> str:
        if path.startswith("tests/"):
            return "tests"
        if path.endswith(".md"):
            return "docs"
        return "tooling" if path.startswith(("scripts/", "bench/")) else "code"

    by = collections.defaultdict(dict)
    for path, hunks in files.items():
        by[kind(path)][path] = hunks
    return {"commit": sha, **{k: {"files": len(v), "edits": sum(v.values()), "by_file": v} for k, v in by.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    p.add_argument("--option", action="append", default=[], help="a request option to count files for")
    p.add_argument("--option-commit", action="append", default=[], help="a commit that added an option")
    args = p.parse_args(argv)
    doc = measure(args.root.resolve(), tuple(args.option))
    doc["option_commits"] = [commit_edits(args.root, sha) for sha in args.option_commit]
    json.dump(doc, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
