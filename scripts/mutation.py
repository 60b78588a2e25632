"""Mutation testing of the core maths, codecs, wire, scheduler, stream session and the SDK's retry and
stream logic (issue 17): ``make mutation`` or ``python scripts/mutation.py [--module PATH ...]``.

For each module of scripts/mutation.toml, in order: a snapshot directory ``.mutation/<module>/`` (links
to the packages and tests, and a pyproject.toml with a ``[tool.mutmut]`` table for that module alone),
then ``mutmut run`` there (mutmut copies the code into ``mutants/`` at its start, so later edits of the
checkout do not change a run under way), under ``nice``. The mutated module is imported from that
copy (``mutants/`` leads ``sys.path``; the SDK is linked there as ``silica_client/``). Torch runs single-threaded in the runs:
mutmut forks each mutant from a process that ran the tests, and an OpenMP thread team does not survive
a fork.

Writes the per-module table to bench/results/mutation.json (merged with what is there when only some
modules are run) and prints it as Markdown: mutants, killed (a failing test, or a timeout: the mutant
made a test hang), survived, not covered by the selected tests, equivalent (listed in mutation.toml with
the reason, matched on the function and the mutated line), and the score ``killed / (mutants -
equivalent)``. Not part of CI.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "scripts" / "mutation.toml"
WORK = REPO / ".mutation"
#: what a snapshot links to in the checkout: the packages at the top (the SDK too: mutmut names a mutant after
#: its file's path, which must be the module's import path) and the tests
LINKED = {"silica_core": "silica_core", "app": "app", "silica_client": "clients/silica_client",
          "silica_protocol": "protocol/silica_protocol", "silica_harness": "harness/silica_harness", "tests": "tests",
          "docs": "docs", "bench": "bench",
          "configs": "configs", "README.md": "README.md"}
#: copied beside the code for the tests that read them (a test's REPO is mutants/ in a run)
ALSO_COPY = ("docs", "bench", "configs", "README.md")


def mutmut_path(path: str) -> str:
    """A module's path in the snapshot: ``clients/silica_client/x.py`` -> ``silica_client/x.py`` (and
    ``protocol/silica_protocol/x.py`` -> ``silica_protocol/x.py``)."""
    return path.removeprefix("clients/").removeprefix("protocol/")

#: mutmut's exit codes -> the columns of the table
KILLED, TIMEOUT, SURVIVED, NO_TESTS = "killed", "timeout", "survived", "no tests"

_DIFFS = r"""
import json, sys
from mutmut.mutation.diff_apply import get_diff_for_mutant
out = {}
for name in sys.argv[1:]:
    lines = get_diff_for_mutant(name).splitlines()
    out[name] = {"removed": [l[1:] for l in lines if l.startswith("-") and not l.startswith("---")],
                 "added": [l[1:] for l in lines if l.startswith("+") and not l.startswith("+++")]}
print(json.dumps(out))
"""


def shared_data() -> str:
    return os.environ.get("SILICA_SHARED_DATA") or str(REPO.parent / "shared" / "data")


def slug(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", path.removesuffix(".py")).strip("_")


def git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def source_state(path: str) -> dict:
    """Which version of the module was measured: its hash, HEAD, and whether the checkout differs from HEAD."""
    data = (REPO / path).read_bytes()
    changed = bool(git("status", "--porcelain", "--", path))
    return {"sha256": hashlib.sha256(data).hexdigest()[:16], "head": git("rev-parse", "--short", "HEAD"),
            "last_commit": git("log", "-1", "--format=%h %s", "--", path),
            "uncommitted_changes": changed}


def toml_list(items) -> str:
    return "[" + ", ".join(json.dumps(str(i)) for i in items) + "]"


def prepare(module: dict, run: dict, tests_from: Path, work_root: Path) -> Path:
    work = work_root / slug(module["path"])
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for name, target in LINKED.items():
        (work / name).symlink_to(tests_from if name == "tests" else REPO / target)
    tests = [t for t in module["tests"] if (tests_from.parent / t.split("::")[0]).exists()]  # files or node ids
    missing = sorted(set(module["tests"]) - set(tests))
    if missing:
        print(f"  (no such test files yet, skipped: {', '.join(missing)})")
    table = "\n".join([
        "", "[tool.mutmut]",
        f"source_paths = {toml_list(['silica_protocol', 'silica_core', 'app', 'silica_client'])}",
        f"only_mutate = {toml_list([mutmut_path(module['path'])])}",
        f"also_copy = {toml_list(ALSO_COPY)}",
        f"pytest_add_cli_args_test_selection = {toml_list(tests)}",
        'pytest_add_cli_args = ["-p", "no:cacheprovider"]',
        f"timeout_multiplier = {float(run['timeout_multiplier'])}",
        f"timeout_constant = {float(run['timeout_constant'])}",
        "use_git_change_detection = false",
        "",
    ])
    (work / "pyproject.toml").write_text((REPO / "pyproject.toml").read_text() + table)
    module["_tests"] = tests
    return work


def run_mutmut(work: Path, run: dict) -> tuple[int, float]:
    env = {**os.environ, "SILICA_SHARED_DATA": shared_data(), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = ["nice", "-n", str(run["nice"]), sys.executable, "-m", "mutmut", "run",
           "--max-children", str(run["max_children"])]
    t0 = time.monotonic()
    with open(work / "mutmut.log", "w") as log:
        rc = subprocess.run(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    return rc, time.monotonic() - t0


def function_of(name: str) -> str:
    """``app.scheduler.xǁBatchSchedulerǁsubmit__mutmut_3`` -> ``BatchScheduler.submit``."""
    key = name.rsplit(".", 1)[-1].rsplit("__mutmut_", 1)[0]
    if key.startswith("xǁ"):
        return ".".join(p for p in key[2:].split("ǁ") if p)
    return key[2:] if key.startswith("x_") else key


def collect(module: dict, work: Path, rc: int, wall_s: float) -> dict:
    from mutmut.stats import status_by_exit_code

    meta = json.loads((work / "mutants" / (mutmut_path(module["path"]) + ".meta")).read_text())
    status = {k: status_by_exit_code[v] for k, v in meta["exit_code_by_key"].items()}
    odd = sorted(n for n, s in status.items() if s not in (KILLED, TIMEOUT, SURVIVED, NO_TESTS))
    left = sorted(n for n, s in status.items() if s in (SURVIVED, NO_TESTS)) + odd
    diffs = {}
    if left:
        out = subprocess.run([sys.executable, "-c", _DIFFS, *left], cwd=work, capture_output=True, text=True,
                             env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
        diffs = json.loads(out.stdout) if out.returncode == 0 else {}
    survivors = []
    for name in left:
        d = diffs.get(name, {"removed": [], "added": []})
        survivors.append({"name": name, "function": function_of(name), "status": status[name],
                          "original": " / ".join(s.strip() for s in d["removed"]),
                          "mutant": " / ".join(s.strip() for s in d["added"])})
    counts = {s: sum(1 for v in status.values() if v == s) for s in (KILLED, TIMEOUT, SURVIVED, NO_TESTS)}
    row = {
        "path": module["path"], "tests": module["_tests"], "source": source_state(module["path"]),
        "mutmut_exit_code": rc, "wall_s": round(wall_s, 1),
        "mutants": len(status), "killed": counts[KILLED] + counts[TIMEOUT], "of_which_timeouts": counts[TIMEOUT],
        "survived": counts[SURVIVED], "not_covered": counts[NO_TESTS], "other": len(odd),
        "survivors": survivors,
    }
    return score(row, module.get("equivalent", []))


def score(row: dict, equivalents: list[dict]) -> dict:
    """Mark the survivors mutation.toml lists as equivalent (same function, same mutated line) and score."""
    for entry in row["survivors"]:
        entry.pop("equivalent", None)
        for eq in equivalents:
            if eq["function"] == entry["function"] and eq["mutant"].strip() == entry["mutant"]:
                entry["equivalent"] = eq["reason"]
                break
    n_eq = sum(1 for s in row["survivors"] if "equivalent" in s)
    row["equivalent"] = n_eq
    row["score_pct"] = round(100.0 * row["killed"] / max(1, row["mutants"] - n_eq), 1)
    row["raw_score_pct"] = round(100.0 * row["killed"] / max(1, row["mutants"]), 1)
    return row


def markdown(rows: list[dict]) -> str:
    lines = ["| module | mutants | killed (timeouts) | survived | not covered | equivalent | score | run |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    tot = {k: 0 for k in ("mutants", "killed", "of_which_timeouts", "survived", "not_covered", "equivalent")}
    for r in rows:
        lines.append(f"| `{r['path']}` | {r['mutants']} | {r['killed']} ({r['of_which_timeouts']}) | {r['survived']} | "
                     f"{r['not_covered']} | {r['equivalent']} | {r['score_pct']} % | {r['wall_s'] / 60:.1f} min |")
        for k in tot:
            tot[k] += r[k]
    score = 100.0 * tot["killed"] / max(1, tot["mutants"] - tot["equivalent"])
    lines.append(f"| all | {tot['mutants']} | {tot['killed']} ({tot['of_which_timeouts']}) | {tot['survived']} | "
                 f"{tot['not_covered']} | {tot['equivalent']} | {score:.1f} % | "
                 f"{sum(r['wall_s'] for r in rows) / 60:.1f} min |")
    return "\n".join(lines)


def write(out: Path, rows: dict, cfg: dict, run: dict, wall_s: float) -> list[dict]:
    order = [m["path"] for m in cfg["module"]]
    ordered = sorted(rows.values(), key=lambda r: order.index(r["path"]) if r["path"] in order else len(order))
    doc = {"tool": run["tool"], "command": "make mutation  (python scripts/mutation.py)",
           "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "machine": f"{os.cpu_count()} CPUs, nice {run['nice']}, {run['max_children']} mutants in parallel",
           "last_run_wall_s": round(wall_s, 1), "modules": ordered}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    return ordered


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", action="append", help="only this module (a path of mutation.toml); repeatable")
    ap.add_argument("--out", help="results JSON (default: mutation.toml's [run] results)")
    ap.add_argument("--keep", action="store_true", help="keep .mutation/<module>/ (mutmut browse, mutmut show)")
    ap.add_argument("--work", type=Path, default=WORK, help="where the snapshots go (default .mutation/)")
    ap.add_argument("--rescore", action="store_true",
                    help="run nothing: apply mutation.toml's equivalent list to the results JSON again")
    ap.add_argument("--tests-from", type=Path, default=REPO / "tests",
                    help="a copy of tests/ to run instead of the checkout's (e.g. a snapshot, to score old tests)")
    args = ap.parse_args(argv)
    work_root = args.work.resolve()
    cfg = tomllib.loads(CONFIG.read_text())
    run = cfg["run"]
    modules = [m for m in cfg["module"] if not args.module or m["path"] in args.module]
    unknown = set(args.module or ()) - {m["path"] for m in modules}
    if unknown:
        ap.error(f"not in {CONFIG.name}: {', '.join(sorted(unknown))}")
    out = REPO / (args.out or run["results"])
    doc = json.loads(out.read_text()) if out.exists() and (args.module or args.rescore) else {}
    rows = {r["path"]: r for r in doc.get("modules", [])}
    if args.rescore:
        for m in modules:
            if m["path"] in rows:
                score(rows[m["path"]], m.get("equivalent", []))
        doc["modules"] = [rows[r["path"]] for r in doc.get("modules", [])]
        out.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
        print(markdown(doc["modules"]))
        return 0
    t_all = time.monotonic()
    for m in modules:
        print(f"{m['path']}: mutmut in {work_root / slug(m['path'])}", flush=True)
        work = prepare(m, run, args.tests_from.resolve(), work_root)
        rc, wall = run_mutmut(work, run)
        try:
            row = collect(m, work, rc, wall)
        except FileNotFoundError:
            print(f"  mutmut failed (exit {rc}); see {work / 'mutmut.log'}")
            return 1
        if args.module and out.exists():  # the other modules' rows as they are now: a run beside this one may
            rows = {r["path"]: r for r in json.loads(out.read_text()).get("modules", [])}  # have written its own
        rows[m["path"]] = row
        print(f"  {row['killed']}/{row['mutants']} killed, {row['survived']} survived, {row['not_covered']} not covered,"
              f" {row['equivalent']} equivalent: {row['score_pct']} % in {wall / 60:.1f} min", flush=True)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        ordered = write(out, rows, cfg, run, time.monotonic() - t_all)  # after each module: a long run is not lost
    print(markdown(ordered))
    print(f"-> {out.relative_to(REPO) if out.is_relative_to(REPO) else out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
