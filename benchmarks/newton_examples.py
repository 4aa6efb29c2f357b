"""Newton's installed examples that construct SolverVBD, run with Newton's solver and with ours swapped in.

    python benchmarks/newton_examples.py [--out benchmarks/newton_examples.md] [--timeout 300] [--ours-only] [NAME ...]

Each example runs ``--viewer null --test`` at the frame count Newton's own test harness
(``newton/tests/test_examples.py``) uses for it on the CPU (its ``test_options_cpu``, else
``test_options``, else the example's default), in a fresh process per run, once with Newton's
SolverVBD and once with ours (``newton-vbd newton-example --solver ...``). The table records pass
or the first line of the failure, and ms per frame of both. Written atomically after each example:
the rows of the examples run replace theirs in the table of ``--out``, the other rows and the
text around the table stay. ``--ours-only`` runs ours alone and keeps Newton's columns of the
table (Newton's solver does not change between our runs).
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
import time
from pathlib import Path

import newton

from newton_vbd.apps.files import write_atomic
from newton_vbd.apps.newton_example import examples_using_solver

MS = re.compile(r"(\d+(?:\.\d+)?) ms/frame")


def _literal(node: ast.AST):
    """``ast.literal_eval`` that also multiplies and adds numbers (the harness writes ``2 * 36``)."""
    if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mult, ast.Add)):
        left, right = _literal(node.left), _literal(node.right)
        if not all(isinstance(v, int | float) for v in (left, right)):
            raise ValueError("not a number")
        return left * right if isinstance(node.op, ast.Mult) else left + right
    if isinstance(node, ast.Dict):
        return {_literal(k): _literal(v) for k, v in zip(node.keys, node.values, strict=True)}
    return ast.literal_eval(node)


def harness_options() -> dict[str, dict]:
    """Example name → the CPU test options of Newton's test harness."""
    source = Path(newton.__file__).parent / "tests" / "test_examples.py"
    tree = ast.parse(source.read_text())
    options = {}
    for node in ast.walk(tree):
        if not (
            isinstance(node, ast.Call)
            and getattr(node.func, "id", "") in ("add_example_test", "add_example_batch", "add_diffsim_example_test")
        ):
            continue
        kw = {k.arg: k.value for k in node.keywords}
        if not isinstance(kw.get("name"), ast.Constant):
            continue  # a name built at run time (a loop over examples): not one of these
        name = kw["name"].value.split(".")[-1].removeprefix("example_")
        variants = [kw]
        if isinstance(kw.get("variants"), ast.List):  # several runs: take the one that picks the VBD solver
            dicts = [
                {key.value: value for key, value in zip(d.keys, d.values, strict=True) if isinstance(key, ast.Constant)}
                for d in kw["variants"].elts
                if isinstance(d, ast.Dict)
            ]
            vbd = [d for d in dicts if "vbd" in ast.unparse(d.get("test_options", ast.Constant(""))).lower()]
            variants = vbd[:1] or dicts[:1] or [{}]
        chosen = {}
        for key in ("test_options", "test_options_cpu"):
            if key in variants[0]:
                try:
                    chosen.update(_literal(variants[0][key]))
                except ValueError:
                    pass
        options.setdefault(name, chosen)
    return options


def run(name: str, solver: str, args: list[str], timeout: float) -> tuple[str, float | None]:
    cmd = [sys.executable, "-m", "newton_vbd.apps.cli", "newton-example", "--solver", solver, name, *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"timeout {timeout:.0f} s", None
    text = done.stdout + done.stderr
    ms = MS.findall(text)
    if done.returncode == 0:
        return "pass", float(ms[-1]) if ms else None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith(("Module ", "Warp", "   "))]
    return "fail: " + (lines[-1][:160] if lines else f"exit {done.returncode}"), float(ms[-1]) if ms else None


HEADER = [
    "| example | frames | Newton's SolverVBD | ours | ms/frame Newton | ms/frame ours |",
    "|---|---:|---|---|---:|---:|",
]


def read_table(path: Path) -> tuple[list[str], dict[str, list[str]], list[str]]:
    """(text before the table, example → its row's cells, text after) of a table written here."""
    lines = path.read_text().splitlines() if path.exists() else []
    start = next((i for i, line in enumerate(lines) if line.startswith("| example |")), len(lines))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    rows = {}
    for line in lines[start + 2 : end]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows.setdefault(cells[0], cells)
    return lines[:start], rows, lines[end:]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*")
    parser.add_argument("--out", default=str(Path(__file__).parent / "newton_examples.md"))
    parser.add_argument("--timeout", type=float, default=300.0)
    parser.add_argument("--ours-only", action="store_true", help="run ours alone; keep Newton's columns of --out")
    args = parser.parse_args()
    options = harness_options()
    names = args.names or examples_using_solver()
    out = Path(args.out)
    head, rows, tail = read_table(out)
    for name in names:
        opts = dict(options.get(name, {}))
        extra = ["--viewer", "null", "--test"]
        for key, value in opts.items():
            extra += [f"--{key.replace('_', '-')}"] + ([] if value is True else [str(value)])
        t0 = time.perf_counter()
        fmt = lambda v: "" if v is None else f"{v:.1f}"  # noqa: E731
        old = rows.get(name, [name, "", "", "", "", ""])
        if args.ours_only:
            theirs, ms_theirs = old[2], old[4]
        else:
            theirs, ms_theirs = run(name, "newton", extra, args.timeout)
            ms_theirs = fmt(ms_theirs)
        ours, ms_ours = run(name, "newton_vbd", extra, args.timeout)
        frames = opts.get("num-frames", "default")
        rows[name] = [name, str(frames), theirs, ours, ms_theirs, fmt(ms_ours)]
        print("| " + " | ".join(rows[name]) + " |", f"({time.perf_counter() - t0:.0f} s)", flush=True)
        table = HEADER + ["| " + " | ".join(cells) + " |" for cells in rows.values()]
        write_atomic(out, "\n".join(head + table + tail) + "\n")


if __name__ == "__main__":
    main()
