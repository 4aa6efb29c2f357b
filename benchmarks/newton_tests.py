"""Newton's installed test files that construct SolverVBD, run as they are with ours swapped in.

    python benchmarks/newton_tests.py [--solver newton_vbd|newton|both] [--timeout 900] [--out FILE] [FILE ...]

Each file of ``newton/tests`` whose code names ``SolverVBD`` (:func:`files_constructing_solver_vbd`)
runs under pytest in a fresh process (CPU), once with ``newton.solvers.SolverVBD`` replaced by
newton_vbd's class before the file is imported (the plugin :mod:`newton_tests_swap` beside this script), and, with
``--solver both``, once with Newton's own. Per file the table has the counts of passed, failed,
errors and skipped tests and the names of the failing ones, from pytest's JUnit XML; it is written
atomically after each file (``--out``, default ``benchmarks/newton_tests.md``), so an interrupted
run keeps what it measured. ``--keep`` keeps the rows of ``--out`` for the files not run now, so
the table can be filled file by file.

Tests of Newton's deprecated legacy path (``rigid_compliant_alm=False`` in the test's body, or
failing with newton_vbd's ValueError for it) are counted apart: the drop-in promise excludes them
(``newton_vbd.newton_compat``).
"""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import newton

from newton_vbd.apps.files import write_atomic

HERE = Path(__file__).resolve().parent
TESTS = Path(newton.__file__).parent / "tests"
LEGACY = "rigid_compliant_alm=False"
NOT_A_TEST = ("fixture 'test' not found", "fixture 'self' not found")
"""pytest's errors for Newton's module-level helpers named ``test_*(test, device)``: counted as errors
with both solvers, left out of the failing names."""
LEGACY_ERROR = "does not model rigid_compliant_alm=False"
"""newton_vbd's ValueError for the legacy path: a test failing with it (through a helper) is a legacy test too."""


def files_constructing_solver_vbd() -> list[Path]:
    """Newton's test files whose code names ``SolverVBD`` (a call ``SolverVBD(...)`` or
    ``<x>.SolverVBD(...)``, or the class passed on: ``for solver_type in (..., SolverVBD)``,
    ``Entry(solver=SolverVBD)``); imports and docstrings do not count."""
    found = []
    for path in sorted(TESTS.glob("test_*.py")):
        source = path.read_text()
        if "SolverVBD" not in source:
            continue
        for node in ast.walk(ast.parse(source)):
            if (isinstance(node, ast.Name) and node.id == "SolverVBD") or (
                isinstance(node, ast.Attribute) and node.attr == "SolverVBD"
            ):
                found.append(path)
                break
    return found


def legacy_tests(path: Path) -> set[str]:
    """Names of the test functions in ``path`` whose body passes ``rigid_compliant_alm=False``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef) and LEGACY in ast.unparse(node).replace(" ", ""):
            names.add(node.name.removeprefix("_"))
    return names


def run_file(path: Path, solver: str, timeout: float, log: Path | None = None) -> dict:
    """One pytest process over ``path``; counts and failing test names from its JUnit XML.

    With ``log``, pytest's verbose output goes to ``log/<file>.<solver>.log`` as it runs.
    """
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--junitxml", str(xml), str(path)]
        if solver == "newton_vbd":
            cmd[3:3] = ["-p", "newton_tests_swap"]
        if log is not None:
            log.mkdir(parents=True, exist_ok=True)
            cmd[3:3] = ["-v", "-rfE"]
        start = time.perf_counter()
        try:
            if log is None:
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=tmp)
                output = proc.stdout + proc.stderr
            else:
                out = log / f"{path.name}.{solver}.log"
                with out.open("w") as f:
                    subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, timeout=timeout, cwd=tmp)
                output = out.read_text()
            tail = output.strip().splitlines()[-1:] or [""]
        except subprocess.TimeoutExpired:
            return dict(file=path.name, solver=solver, status=f"timeout after {timeout:.0f} s", seconds=timeout)
        seconds = time.perf_counter() - start
        if not xml.exists():
            return dict(file=path.name, solver=solver, status=f"no report: {tail[0][:120]}", seconds=seconds)
        counts = dict(passed=0, failed=0, errors=0, skipped=0)
        failing = []
        legacy = legacy_tests(path)
        legacy_failing = 0
        for case in ET.parse(xml).getroot().iter("testcase"):
            outcome = next((child.tag for child in case if child.tag in ("failure", "error", "skipped")), "passed")
            key = {"failure": "failed", "error": "errors", "skipped": "skipped"}.get(outcome, "passed")
            counts[key] += 1
            if key in ("failed", "errors"):
                name = case.get("name", "")
                report = " ".join((child.get("message") or "") + (child.text or "") for child in case)
                if any(text in report for text in NOT_A_TEST):
                    continue
                if LEGACY_ERROR in report or any(name.startswith(f"test_{n}") or name.startswith(n) for n in legacy):
                    legacy_failing += 1
                else:
                    failing.append(name)
        return dict(
            file=path.name,
            solver=solver,
            status="ok",
            seconds=seconds,
            legacy_failing=legacy_failing,
            failing=failing,
            **counts,
        )


COLUMNS = ("file", "solver", "passed", "failed", "errors", "skipped", "legacy_failing", "seconds", "failing")


def read_rows(path: Path) -> list[dict]:
    """The rows of an earlier table at ``path``: counts parsed, each row's text kept as it was."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("| test_") or len(cells) != len(COLUMNS):
            continue
        row = dict(zip(COLUMNS, cells), line=line)
        row["status"] = "ok" if row["passed"] else row["failing"]
        for key in COLUMNS[2:7]:
            row[key] = int(row[key] or 0)
        rows.append(row)
    return rows


def markdown(rows: list[dict], command: str) -> str:
    lines = [
        "# Newton's SolverVBD test files, run as they are",
        "",
        "`python benchmarks/newton_tests.py` (CPU). `legacy` counts failing tests of Newton's deprecated",
        "`rigid_compliant_alm=False` path, which the drop-in promise excludes. `errors` are, but for the",
        "failing names listed, Newton's module-level helpers named `test_*(test, device)` that pytest collects",
        "and cannot call (`fixture 'test' not found`), with either solver.",
        f"Last update: `{command}`.",
        "",
        "| file | solver | passed | failed | errors | skipped | legacy | s | failing (not legacy) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if "line" in r:
            lines.append(r["line"])
            continue
        if r["status"] != "ok":
            lines.append(f"| {r['file']} | {r['solver']} | | | | | | {r['seconds']:.0f} | {r['status']} |")
            continue
        failing = ", ".join(r["failing"][:12]) + (" …" if len(r["failing"]) > 12 else "")
        lines.append(
            f"| {r['file']} | {r['solver']} | {r['passed']} | {r['failed']} | {r['errors']} | {r['skipped']} | "
            f"{r['legacy_failing']} | {r['seconds']:.0f} | {failing} |"
        )
    totals = {}
    for r in rows:
        if r["status"] == "ok":
            t = totals.setdefault(r["solver"], dict(passed=0, failed=0, errors=0, legacy_failing=0))
            for key in t:
                t[key] += r[key]
    lines.append("")
    for solver, t in totals.items():
        lines.append(
            f"- **{solver}**: {t['passed']} passed, {t['failed']} failed, {t['errors']} errors "
            f"({t['legacy_failing']} of the failures on the legacy path)"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="*", help="test file names (default: every file that constructs SolverVBD)")
    parser.add_argument("--solver", choices=("newton_vbd", "newton", "both"), default="newton_vbd")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per file and solver")
    parser.add_argument("--out", default=str(HERE / "newton_tests.md"))
    parser.add_argument("--log", type=Path, help="folder for each run's verbose pytest output, written as it runs")
    parser.add_argument("--keep", action="store_true", help="keep the rows of --out for files not run now")
    parser.add_argument("--list", action="store_true", help="list the files and exit")
    args = parser.parse_args()
    files = files_constructing_solver_vbd()
    if args.list:
        print("\n".join(p.name for p in files))
        return 0
    if args.files:
        wanted = {f if f.endswith(".py") else f + ".py" for f in args.files}
        unknown = wanted - {p.name for p in files}
        if unknown:
            parser.error(f"not a Newton test file that constructs SolverVBD: {sorted(unknown)} (see --list)")
        files = [p for p in files if p.name in wanted]
    solvers = ("newton", "newton_vbd") if args.solver == "both" else (args.solver,)
    names = {p.name for p in files}
    kept = [r for r in read_rows(Path(args.out)) if r["file"] not in names] if args.keep else []
    command = "python benchmarks/newton_tests.py " + " ".join(sys.argv[1:])
    rows = []
    for path in files:
        for solver in solvers:
            row = run_file(path, solver, args.timeout, args.log)
            rows.append(row)
            counts = " ".join(f"{k}={row.get(k, '')}" for k in ("passed", "failed", "errors"))
            print(f"{row['file']} [{solver}]: {row['status']} {counts}", flush=True)
            write_atomic(args.out, markdown(sorted(kept + rows, key=lambda r: (r["file"], r["solver"])), command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
