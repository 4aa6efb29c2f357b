"""GPU benchmark: newton_vbd against Newton's SolverVBD and SolverXPBD, in one process on one card.

    python benchmarks/benchmark.py                  # on cuda:0, results into $OUT (or benchmarks/out)
    python benchmarks/benchmark.py --small          # CPU smoke test: tiny scenes, a minute or two
    python benchmarks/benchmark.py --budget-s 450 --only timing

Two parts, in this order, each flushed to disk after every measurement:

1. **Speed** (``timing``): the same scenes from ~10k to ~1M vertices, tets (the medium beam)
   and cloth (hanging cloth with springs: XPBD has no membrane), each solver at
   ``--iterations`` per step. The large sizes are copies of the 10k-vertex body, one Newton
   world each (``scenes.replicate``): the kernels see the same work as one big body, and the
   model builds in seconds instead of minutes. Timing: color, finalize on the device, one
   warm-up step (compiles), capture steps in a CUDA graph, replay until a batch lasts
   ``--min-time``, synchronize around the clock, best of three batches.
2. **Accuracy at equal time** (``accuracy``): the speed–accuracy study of
   :mod:`newton_vbd.apps.tradeoff` on stretch-and-release (soft and 10× stiffer) and the three
   beams, at sizes the float64 reference solves in seconds; for each solver configuration the
   time per step it needs to reach position error 1e-2 and 1e-3, and, for fixed time budgets
   (what ours takes at 8, 32 and 128 iterations), the iterations each one affords and the error
   it reaches there.

A configuration that fails (e.g. out of memory) or would overrun the budget is skipped and
recorded as such; at ``--budget-s`` the run stops, and what it has is on disk:
``benchmark.json`` (every measurement, the accuracy rows included), ``benchmark.md`` (the
tables for RESULTS.md) and one PNG per accuracy scene (``--study-files``: also its CSV and
Markdown; left out by default to keep the run's output to seven files).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
import traceback

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes, tradeoff
from newton_vbd.apps.tradeoff import Runner, Study, Variant

SOLVERS = tradeoff.SOLVERS

SPEED_SCENES = {
    "tets": ("beam_medium", 6),  # 61×13×13 = 10,309 vertices, 43,200 tets per copy
    "cloth": ("hanging_cloth_springs", 9),  # 145×73 = 10,585 vertices, 20,736 triangles per copy
}
"""Speed scenes: preset and base size of one ~10k-vertex copy."""

COPIES = (1, 10, 100)
"""Copies per speed scene: ~10k, ~100k, ~1M vertices."""

ACCURACY_SCENES = {
    "stretch_release": (5, 0),  # (size, start step): 21×11×11 = 2,541 vertices, released at rest
    "stretch_release_x10": (5, 0),
    "beam_soft": (3, 5),  # 31×7×7 = 1,519 vertices, the step after 5 steps of sagging
    "beam_medium": (3, 5),
    "beam_stiff": (3, 5),
}

ACCURACY_ITERATIONS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768)
ACCURACY_VARIANTS = (
    Variant("newton_vbd", 1, "adaptive", None),
    Variant("newton_vbd", 1, "adaptive", 0.9),
    Variant("newton.vbd", 1),
    Variant("newton.xpbd", 1),
    Variant("newton.xpbd", 8),  # XPBD as it is usually run: small substeps
)
BUDGET_ITERATIONS = (8, 32, 128)
"""Equal-time budgets: what ours (adaptive, no Chebyshev) takes per step at these iteration counts."""

TOLERANCES = (1.0e-2, 1.0e-3)

SMALL = {
    "speed": {"tets": ("beam_medium", 1), "cloth": ("hanging_cloth_springs", 1)},
    "copies": (1, 4),
    "accuracy": {"stretch_release": (1, 0), "beam_stiff": (1, 3)},
    "iterations": (1, 4, 16, 64),
    "converged": 256,
}
"""``--small``: the same pipeline on scenes a CPU runs in seconds."""

RESERVE_S = 15.0
"""Budget kept back at the end for writing results; nothing new starts inside it."""

HARD_KILL_GRACE_S = 45.0
"""After the budget plus this, a watchdog writes what there is and exits (a call stuck in C)."""


class BudgetExceeded(BaseException):
    """Raised by SIGALRM when a configuration runs past its time; a BaseException, so that no
    ``except Exception`` on the way (e.g. a graph capture's fallback) swallows it."""


class Results:
    """Everything measured, flushed (atomically) to JSON and Markdown after each addition."""

    def __init__(self, out_dir: str, meta: dict):
        self.out_dir, self.lock = out_dir, threading.RLock()
        self.data = {**meta, "timing": [], "accuracy": {}, "skipped": [], "notes": []}
        os.makedirs(out_dir, exist_ok=True)

    def add_timing(self, row: dict) -> None:
        with self.lock:
            self.data["timing"].append(row)
        self.flush()

    def skip(self, what: str, why: str) -> None:
        print(f"  skipped {what}: {why}", flush=True)
        with self.lock:
            self.data["skipped"].append({"what": what, "why": why})
        self.flush()

    def flush(self, final: bool = False) -> None:
        with self.lock:
            self.data["elapsed_s"] = round(time.perf_counter() - self.data["_t0"], 1)
            self.data["complete"] = final
            snapshot = json.dumps(
                {k: v for k, v in self.data.items() if not k.startswith("_")}, indent=1, default=_json_default
            )
            markdown = render_markdown(json.loads(snapshot))
        tradeoff.write_atomic(os.path.join(self.out_dir, "benchmark.json"), snapshot + "\n")
        tradeoff.write_atomic(os.path.join(self.out_dir, "benchmark.md"), markdown)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)


class Deadline:
    """The run's time budget: per-configuration alarms and a hard watchdog."""

    def __init__(self, budget_s: float, results: Results):
        self.end = time.perf_counter() + budget_s
        self.results = results
        signal.signal(signal.SIGALRM, self._alarm)
        watchdog = threading.Timer(budget_s + HARD_KILL_GRACE_S, self._hard_stop)
        watchdog.daemon = True
        watchdog.start()

    @staticmethod
    def _alarm(signum, frame):
        raise BudgetExceeded("time limit")

    def _hard_stop(self):
        # The files on disk are valid as of the last flush; add the note only if the main
        # thread is not inside a flush itself.
        if self.results.lock.acquire(timeout=10.0):
            try:
                self.results.data["notes"].append(
                    "stopped by the watchdog at the budget + grace: a call did not return"
                )
                self.results.flush()
            finally:
                self.results.lock.release()
        print("benchmark: watchdog stop (budget exceeded), partial results written", file=sys.stderr, flush=True)
        os._exit(124)

    def remaining(self) -> float:
        return self.end - time.perf_counter() - RESERVE_S

    def arm(self, cap_s: float) -> bool:
        """Start a configuration allowed ``min(cap_s, remaining)`` seconds; False if none remain."""
        left = min(cap_s, self.remaining())
        if left < 1.0:
            return False
        signal.setitimer(signal.ITIMER_REAL, left)
        return True

    @staticmethod
    def disarm() -> None:
        signal.setitimer(signal.ITIMER_REAL, 0.0)


def _release_memory(device) -> None:
    gc.collect()
    try:
        wp.synchronize_device(device)
    except Exception:  # noqa: BLE001 (after an error the device may refuse; nothing to do)
        pass


def _error_text(error: BaseException) -> str:
    text = f"{type(error).__name__}: {error}".strip()
    first = text.splitlines()[0] if text else type(error).__name__
    return first[:300]


# ---------------------------------------------------------------------------------------
# 1. Speed
# ---------------------------------------------------------------------------------------


def speed(args, device, results: Results, deadline: Deadline) -> None:
    speed_scenes = SMALL["speed"] if args.small else SPEED_SCENES
    copies_list = SMALL["copies"] if args.small else COPIES
    for copies in copies_list:
        for kind, (preset, size) in speed_scenes.items():
            what = f"speed {kind} {preset} size {size} × {copies}"
            if not deadline.arm(args.config_cap_s):
                results.skip(what, "budget")
                continue
            model = None
            try:
                t0 = time.perf_counter()
                scene = scenes.replicate(scenes.preset(preset, size), copies)
                model = scene.finalize(device)
                tradeoff.elasticity_only(model)
                build_s = time.perf_counter() - t0
                print(
                    f"{what}: {model.particle_count:,} vertices, {model.tet_count:,} tets, "
                    f"{model.tri_count:,} triangles, {model.spring_count:,} springs (built in {build_s:.1f} s)",
                    flush=True,
                )
                for name in SOLVERS:
                    results.add_timing(_time_solver(name, kind, preset, size, copies, scene, model, build_s, args))
                    _release_memory(device)
            except BudgetExceeded:
                results.skip(what, "time limit (configuration cap or budget)")
            except Exception as error:  # noqa: BLE001 (record and go on: out of memory, a solver's limits)
                results.skip(what, _error_text(error))
            finally:
                deadline.disarm()
                del model
                _release_memory(device)


def _time_solver(name, kind, preset, size, copies, scene, model, build_s, args) -> dict:
    row = {
        "kind": kind,
        "scene": preset,
        "base_size": size,
        "copies": copies,
        "vertices": int(model.particle_count),
        "tets": int(model.tet_count),
        "triangles": int(model.tri_count),
        "springs": int(model.spring_count),
        "solver": name,
        "iterations": args.iterations,
        "dt": scene.dt,
        "build_s": round(build_s, 2),
    }
    try:
        t0 = time.perf_counter()
        solver = newton_vbd.make_solver(name, model, iterations=args.iterations)
        runner = Runner(model, solver, scene.dt, 1)
        state = scene.initial_state(model)
        runner.load(state.particle_q.numpy(), state.particle_qd.numpy())
        row["setup_s"] = round(time.perf_counter() - t0, 2)
        t0 = time.perf_counter()
        runner.step()  # compile outside the clock
        wp.synchronize_device(model.device)
        row["first_step_s"] = round(time.perf_counter() - t0, 2)
        ms, graph = runner.time_step(args.min_time, graph=True)
        q = runner.state.particle_q.numpy()
        row.update(
            ms_per_step=ms,
            graph=graph,
            finite=bool(np.isfinite(q).all()),
            ns_per_vertex_iteration=ms * 1.0e6 / (model.particle_count * args.iterations),
            status="ok",
        )
        print(
            f"  {name:12s} {ms:9.3f} ms/step  {row['ns_per_vertex_iteration']:8.3f} ns/(vertex·iteration)"
            f"  graph={graph} finite={row['finite']}",
            flush=True,
        )
    except Exception as error:  # noqa: BLE001 (one solver failing must not stop the others; not BudgetExceeded)
        row["status"] = "skipped: " + _error_text(error)
        print(f"  {name:12s} {row['status']}", flush=True)
    return row


# ---------------------------------------------------------------------------------------
# 2. Accuracy at equal time
# ---------------------------------------------------------------------------------------


def accuracy(args, device, results: Results, deadline: Deadline) -> None:
    accuracy_scenes = SMALL["accuracy"] if args.small else ACCURACY_SCENES
    iterations = SMALL["iterations"] if args.small else ACCURACY_ITERATIONS
    converged = SMALL["converged"] if args.small else args.converged_iterations
    for preset, (size, start_step) in accuracy_scenes.items():
        what = f"accuracy {preset} size {size}"
        entry = {"size": size, "start_step": start_step, "rows": [], "status": "running"}
        with results.lock:
            results.data["accuracy"][preset] = entry
        if not deadline.arm(args.config_cap_s):
            entry["status"] = "skipped: budget"
            results.skip(what, "budget")
            continue
        stem = os.path.join(results.out_dir, f"tradeoff_{preset}")
        t_scene = time.perf_counter()
        try:
            t0 = time.perf_counter()
            study = Study(
                scenes.preset(preset, size),
                device,
                start_step=start_step,
                converged_iterations=converged,
                min_time_s=args.min_time / 2,
                graph=True,
            )
            for substeps in sorted({v.substeps for v in ACCURACY_VARIANTS}):
                study.reference(substeps)
            entry.update(particles=study.particles, dt=study.dt, reference_s=round(time.perf_counter() - t0, 1))
            print(f"{what}: {study.particles:,} vertices, float64 reference in {entry['reference_s']} s", flush=True)
            for variant in ACCURACY_VARIANTS:
                for n in iterations:
                    row = study.run(variant, n)
                    with results.lock:
                        entry["rows"].append(row)
                    if args.study_files:
                        tradeoff.write_atomic(stem + ".csv", tradeoff.csv_text(entry["rows"]))
                    results.flush()
                print(f"  {variant.label()}: done", flush=True)
            entry["status"] = "ok"
        except BudgetExceeded:
            entry["status"] = "partial: time limit"
            results.skip(what, f"time limit after {len(entry['rows'])} runs (kept)")
        except Exception as error:  # noqa: BLE001
            entry["status"] = "partial: " + _error_text(error)
            results.skip(what, entry["status"])
            traceback.print_exc()
        finally:
            deadline.disarm()
        entry["elapsed_s"] = round(time.perf_counter() - t_scene, 1)
        title = (
            f"{preset} (size {size}, {entry.get('particles', '?')} vertices, start step {start_step}, "
            f"{device.name}{'' if entry['status'] == 'ok' else ', ' + entry['status']})"
        )
        _summarize_accuracy(entry, stem, title, args.study_files)
        results.flush()
        _release_memory(device)


def _summarize_accuracy(entry: dict, stem: str, title: str, study_files: bool) -> None:
    rows = entry["rows"]
    if not rows:
        return
    groups = tradeoff.series(rows)
    reach = {}
    for (solver, settings), group in groups.items():
        label = f"{solver} {settings}"
        reach[label] = {"error_basis": group[-1].get("error_basis", ""), "energy": group[-1].get("energy", "")}
        for metric in ("error", "relative_loss"):
            for tol in TOLERANCES:
                hit = tradeoff.reaches(group, metric, tol)
                reach[label][f"{metric}<={tol:g}"] = (
                    None if hit is None else {"ms_per_step": hit["ms_per_step"], "iterations": hit["iterations"]}
                )
    entry["reach"] = reach
    ours = groups.get(("newton_vbd", Variant("newton_vbd", 1, "adaptive", None).settings()), [])
    # The measured count nearest each budget's (the --small grid has other counts).
    nearest = [min(ours, key=lambda r: abs(np.log(r["iterations"] / n))) for n in BUDGET_ITERATIONS] if ours else []
    budgets = sorted({r["ms_per_step"] for r in nearest})
    equal = []
    for budget in budgets:
        for (solver, settings), group in groups.items():
            hit = tradeoff.within_budget(group, budget) or {}
            basis = group[-1].get("error_basis", "")
            equal.append(
                {
                    "budget_ms": budget,
                    "solver": solver,
                    "settings": settings,
                    "iterations": hit.get("iterations"),
                    # An error against an own result that did not converge means nothing.
                    "error": None if "not converged" in basis else hit.get("error"),
                    "position_error": hit.get("position_error"),
                    "error_basis": basis,
                }
            )
    entry["equal_time"] = equal
    if study_files:
        tradeoff.write_atomic(stem + ".csv", tradeoff.csv_text(rows))
        tradeoff.write_atomic(stem + ".md", tradeoff.summary_markdown(rows, TOLERANCES, title))
    try:
        from newton_vbd.apps.plots import plot_tradeoff  # noqa: PLC0415 (matplotlib is optional here)

        plot_tradeoff(rows, stem + ".png", title)
    except Exception as error:  # noqa: BLE001 (no matplotlib on the host: tables still stand)
        entry.setdefault("notes", []).append(f"no plot: {_error_text(error)}")


# ---------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------


def _ms(value) -> str:
    return "–" if value is None else f"{value:.3g}"


def _sci(value) -> str:
    return "–" if value is None else f"{value:.2e}"


def render_markdown(data: dict) -> str:
    lines = [
        f"# newton_vbd benchmark on {data.get('device_name', '?')}",
        "",
        f"warp {data.get('warp')}, newton {data.get('newton')}, newton_vbd {data.get('newton_vbd')} "
        f"(commit {data.get('commit', '?')}), {data.get('iterations')} iterations per step for speed; "
        f"command `{data.get('command')}`; elapsed {data.get('elapsed_s')} s"
        + ("" if data.get("complete") else " (**incomplete: partial results**)"),
        "",
    ]
    timing = [r for r in data.get("timing", [])]
    if timing:
        lines += [
            "## Speed (CUDA graph replay, one step = one dt)"
            if "cuda" in str(data.get("device"))
            else "## Speed (graph replay, one step = one dt)",
            "",
            "| scene | vertices | solver | ms/step | ns/(vertex·iteration) | vs newton_vbd |",
            "| --- | ---: | --- | ---: | ---: | ---: |",
        ]
        ours = {(r["kind"], r["copies"]): r.get("ms_per_step") for r in timing if r["solver"] == "newton_vbd"}
        for r in timing:
            ms = r.get("ms_per_step")
            base = ours.get((r["kind"], r["copies"]))
            ratio = f"{ms / base:.2f}×" if ms and base else "–"
            if r.get("status", "ok") != "ok":
                lines.append(
                    f"| {r['kind']} ({r['scene']} ×{r['copies']}) | {r['vertices']:,} | {r['solver']} | "
                    f"{r['status']} | | |"
                )
                continue
            flag = "" if r.get("finite", True) else " (non-finite!)"
            lines.append(
                f"| {r['kind']} ({r['scene']} ×{r['copies']}) | {r['vertices']:,} | {r['solver']} | "
                f"{ms:.3f}{flag} | {r['ns_per_vertex_iteration']:.3f} | {ratio} |"
            )
        lines.append("")
    for preset, entry in data.get("accuracy", {}).items():
        if not entry.get("rows"):
            continue
        lines += [
            f"## Accuracy: {preset} (size {entry['size']}, {entry.get('particles', '?'):,} vertices, "
            f"dt {entry.get('dt', 0):.4g} s, start step {entry['start_step']}; {entry['status']})",
            "",
            "Time per step to reach the error (position error vs the float64 reference where the solver "
            "minimizes our energy, else vs its own converged result) and our relative loss:",
            "",
            "| solver | settings | error basis | "
            + " | ".join([f"error ≤ {t:g}" for t in TOLERANCES] + [f"rel. loss ≤ {t:g}" for t in TOLERANCES])
            + " |",
            "| --- | --- | --- |" + " --- |" * (2 * len(TOLERANCES)),
        ]
        for label, reach in entry.get("reach", {}).items():
            solver, _, settings = label.partition(" ")
            cells = []
            for metric in ("error", "relative_loss"):
                for tol in TOLERANCES:
                    hit = reach.get(f"{metric}<={tol:g}")
                    if metric == "relative_loss" and reach.get("energy") != "reference":
                        cells.append("n/a")
                    else:
                        cells.append(
                            "not reached" if hit is None else f"{_ms(hit['ms_per_step'])} ms ({hit['iterations']} it)"
                        )
            lines.append(f"| {solver} | {settings} | {reach['error_basis']} | " + " | ".join(cells) + " |")
        if entry.get("equal_time"):
            lines += [
                "",
                "At equal time per step (budgets: ours, adaptive, no Chebyshev, at about "
                f"{', '.join(str(n) for n in BUDGET_ITERATIONS)} iterations):",
                "",
                "| budget ms/step | solver | settings | iterations afforded | error reached "
                "| position error vs float64 |",
                "| ---: | --- | --- | ---: | ---: | ---: |",
            ]
            for e in entry["equal_time"]:
                its = "none fits" if e["iterations"] is None else e["iterations"]
                err = "no converged result" if "not converged" in e["error_basis"] else _sci(e["error"])
                lines.append(
                    f"| {e['budget_ms']:.3g} | {e['solver']} | {e['settings']} | {its} | {err} "
                    f"| {_sci(e.get('position_error'))} |"
                )
        lines.append("")
    if data.get("skipped"):
        lines += ["## Skipped", ""] + [f"- {s['what']}: {s['why']}" for s in data["skipped"]] + [""]
    if data.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in data["notes"]] + [""]
    return "\n".join(lines)


def _commit() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(
            ["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except Exception:  # noqa: BLE001 (no git on the host)
        return "unknown"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="Warp device (default: Warp's default, cuda:0 on a GPU host)")
    parser.add_argument(
        "--out",
        default=os.environ.get("OUT") or os.path.join(os.path.dirname(__file__), "out"),
        help="output directory (default: $OUT, else benchmarks/out)",
    )
    parser.add_argument("--budget-s", type=float, default=470.0, help="total time limit [s], compiles included")
    parser.add_argument("--config-cap-s", type=float, default=150.0, help="time limit of one configuration [s]")
    parser.add_argument("--iterations", type=int, default=10, help="iterations per step for the speed part")
    parser.add_argument(
        "--converged-iterations",
        type=int,
        default=1000,
        help="iterations of a solver's own converged result (accuracy part)",
    )
    parser.add_argument("--min-time", type=float, default=0.2, help="seconds per timing batch")
    parser.add_argument("--only", choices=("timing", "accuracy"), default=None, help="run one part only")
    parser.add_argument("--small", action="store_true", help="tiny scenes: a CPU smoke test of the whole pipeline")
    parser.add_argument(
        "--study-files",
        action="store_true",
        help="also write each accuracy study's CSV and Markdown (all rows are in benchmark.json)",
    )
    parser.add_argument("--commit", default=None, help="commit to record (default: git rev-parse, if there is git)")
    args = parser.parse_args(argv)

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    results = Results(
        args.out,
        {
            "_t0": time.perf_counter(),
            "device": str(device),
            "device_name": device.name,
            "warp": wp.__version__,
            "newton": newton.__version__,
            "newton_vbd": newton_vbd.__version__,
            "commit": args.commit or _commit(),
            "python": platform.python_version(),
            "iterations": args.iterations,
            "budget_s": args.budget_s,
            "small": args.small,
            "command": " ".join(["python"] + sys.argv),
        },
    )
    print(
        f"device: {device.name} ({device}); warp {wp.__version__}, newton {newton.__version__}; "
        f"budget {args.budget_s:.0f} s; results in {os.path.abspath(args.out)}",
        flush=True,
    )
    deadline = Deadline(args.budget_s, results)
    for part, run in (("timing", speed), ("accuracy", accuracy)):
        if args.only in (None, part):
            t0 = time.perf_counter()
            run(args, device, results, deadline)
            with results.lock:
                results.data[f"{part}_elapsed_s"] = round(time.perf_counter() - t0, 1)
    results.flush(final=True)
    print(
        render_markdown(
            json.loads(
                json.dumps({k: v for k, v in results.data.items() if not k.startswith("_")}, default=_json_default)
            )
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
