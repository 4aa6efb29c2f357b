"""Newton's diffsim examples with newton_vbd's SolverVBD in place of SolverSemiImplicit (issue 31 item 6).

    python benchmarks/diffsim.py [--frames 2,harness] [--timeout 1800] [--solvers newton,newton_vbd] [NAME ...]

Each example of ``newton/examples/diffsim/`` that constructs SolverSemiImplicit runs unchanged,
``--viewer null --test --num-frames N``, in a fresh process per run, with Newton's solver and with
ours swapped in (``newton-vbd newton-example --in-place-of SolverSemiImplicit [--solver newton]``):
N = 2 (what issue 31 measured: one training iteration) and the CPU options of Newton's own test
harness (``newton/tests/test_examples.py``: a diffsim example's frames are its training iterations
times its rendered frames per iteration; its other options, diffsim_bear's ``--sim-steps 10``, hold
for both). One markdown row per run: the status (pass, or the last line of the
failure), the losses of the first and last training iteration, the run's wall time inside the process
(construction and graph capture, the training iterations, ``test_final``) and the whole process's
(imports and kernel loading too), and the command.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time

from newton_vbd.apps.newton_example import examples_using_solver

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from newton_examples import harness_options  # noqa: E402

REPLACED = "SolverSemiImplicit"
SUMMARY = re.compile(
    r"\[(newton_vbd|newton)\]: (?:failed after )?(\d+) frames.*?([\d.]+) s in all(?:, loss (\S+) -> (\S+))?"
)


def command(name: str, solver: str, frames: list[str]) -> list[str]:
    cmd = ["newton-vbd", "newton-example", "--in-place-of", REPLACED]
    if solver == "newton":
        cmd += ["--solver", "newton"]
    return [*cmd, name, "--viewer", "null", "--test", *frames]


def run(name: str, solver: str, frames: list[str], timeout: float) -> dict:
    """One run in a fresh process: status, losses, the in-process and the process wall time [s]."""
    cmd = command(name, solver, frames)
    argv = [sys.executable, "-m", "newton_vbd.apps.cli", *cmd[1:]]
    start = time.perf_counter()
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"status": f"timeout {timeout:.0f} s", "cmd": " ".join(cmd), "wall": time.perf_counter() - start}
    wall = time.perf_counter() - start
    text = done.stdout + done.stderr
    found = SUMMARY.search(text)
    raw = text.splitlines()
    lines = [ln.strip() for ln in raw if ln.strip() and not ln.startswith(("Module ", "Warp", "   "))]
    failure = next(
        (ln for ln in reversed(lines) if re.match(r"^\w*(Error|Exception)\b", ln)), lines[-1] if lines else ""
    )
    if failure == "AssertionError" and failure in raw:  # a bare assert: its source line says which
        at = len(raw) - 1 - raw[::-1].index(failure)
        if at and raw[at - 1].startswith("    "):
            failure = f"AssertionError: {raw[at - 1].strip()}"
    return {
        "status": "pass" if done.returncode == 0 else "fail: " + failure[:200],
        "loss": f"{found.group(4)} → {found.group(5)}" if found and found.group(4) else "",
        "run": float(found.group(3)) if found else None,
        "wall": wall,
        "cmd": " ".join(cmd),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*")
    parser.add_argument("--frames", default="2,harness", help="comma list: frame counts and/or 'harness'")
    parser.add_argument("--solvers", default="newton,newton_vbd")
    parser.add_argument("--timeout", type=float, default=1800.0)
    args = parser.parse_args()
    names = args.names or [n for n in examples_using_solver(REPLACED) if n.startswith("diffsim_")]
    options = harness_options()
    print("| example | frames | solver | status | loss: first → last iteration | run s | process s | command |")
    print("|---|---|---|---|---|---:|---:|---|")
    for name in names:
        for frames in args.frames.split(","):
            extra = [] if frames == "harness" else ["--num-frames", frames]
            for key, value in options.get(name, {}).items():
                # usd_required: a condition of the harness, not an option of the example; the harness's
                # other options (diffsim_bear's --sim-steps 10) hold for both frame counts
                if key != "usd_required" and not (key == "num-frames" and frames != "harness"):
                    extra += [f"--{key}", str(value)]
            label = " ".join(extra)
            for solver in args.solvers.split(","):
                r = run(name, solver, extra, args.timeout)
                run_s = "" if r.get("run") is None else f"{r['run']:.1f}"
                print(
                    f"| {name} | {label} | {solver} | {r['status']} | {r.get('loss', '')} | {run_s} | "
                    f"{r['wall']:.1f} | `{r['cmd']}` |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
