"""Issue 30: iterations and wall time to 1e-3 / 1e-4 on the stiff bar, every size, baseline beside.

    python benchmarks/multilevel.py                          # n = 3, 6, 12 (the RESULTS.md table)
    python benchmarks/multilevel.py --sizes 24 --max-fine 4096
    python benchmarks/multilevel.py --device cuda:0          # CUDA graphs (error curves on the device too)
    python benchmarks/multilevel.py --sizes 6,12 --stiffer 20 # the same bar 20× stiffer
    python benchmarks/multilevel.py --sizes "" --bunnies 0.036,0.0167  # the bunny drop, ~10k and ~100k tets
    python benchmarks/multilevel.py --sizes "" --cloths 64,128,256 --configs "fine + Chebyshev 0.9,multilevel"
    python benchmarks/multilevel.py --configs multilevel --cg-cap 2 --cg-tol 0  # level-1 CG: 2 fixed steps

The bunny (:func:`multilevel_reference.bunny`, the ``scenes`` extra tetrahedralizes it): Newton's
``bunny.usd`` through fTetWild, the bar's material, falling into the ground at 2 m/s, one 33 ms step
with gravity and its ground contacts (from one collision pass at the step's start, held over the
step, in the solver and in the float64 reference alike).

One 33 ms step of issue 30's bar (:func:`multilevel_reference.bar`: 4n × n × n cells of 4 × 1 × 1 m,
μ 1e6 / λ 1e7 Pa, density 1000 kg/m³, the x = 0 end fixed, released from 30 % stretch, no gravity).
Error after k iterations: ‖x⁽ᵏ⁾ − x*‖_M / ‖x⁽⁰⁾ − x*‖_M against the float64 step x*
(:func:`newton_vbd.reference.position_error`, x* cached by ``multilevel_reference.py``), read after
each iteration of one run (Chebyshev's ωₖ depend on k only, so iteration k of a longer step is the
same iterate). "it": the first k from which the error stays below the tolerance. Time: a captured
graph of one step with exactly that many iterations, the fastest of 3 (when that is predicted under
``--max-seconds``; else ms per iteration of a 32-iteration step times the count, marked ≈).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import newton  # noqa: E402
from multilevel_reference import bar, bar_reference, bunny, cloth  # noqa: E402

wp.config.quiet = True

TOLERANCES = (1.0e-3, 1.0e-4)
BASELINE = "fine + Chebyshev 0.9"
CONFIGS = {
    BASELINE: {"chebyshev_rho": 0.9},
    "2 levels": {"coarse_levels": 2},
    "3 levels": {"coarse_levels": 3},
    "3 levels every 4th + Chebyshev 0.9": {"coarse_levels": 3, "coarse_interval": 4, "chebyshev_rho": 0.9},
    "multilevel": {"multilevel": True},
}
EXTRA_CONFIGS = {  # not run by default: --configs names them (issue 30 item 5, Chebyshev with multilevel)
    "multilevel + Chebyshev 0.9": {"multilevel": True, "chebyshev_rho": 0.9},
    "multilevel + Chebyshev 0.5": {"multilevel": True, "chebyshev_rho": 0.5},
    "multilevel + Chebyshev 0.2": {"multilevel": True, "chebyshev_rho": 0.2},
}
TIMED_ITERATIONS = 32
STAY_BELOW = 16
"""The error curve stops once the error has stayed below the smallest tolerance this many iterations."""


def error_curve(model, start, problem, x_star, dt, config: dict, cap: int, device, contacts=None) -> np.ndarray:
    solver = newton_vbd.SolverVBD(model, iterations=cap, **config)
    particles, out = solver.particles, model.state()
    x0 = start.particle_q.numpy().astype(np.float64)
    particles.initialize(start, out, contacts, dt)
    errors, below = [], 0
    for k in range(cap):
        particles.iterate(k, start, out, dt)
        errors.append(reference.position_error(problem, out.particle_q.numpy().astype(np.float64), x0, x_star))
        below = below + 1 if errors[-1] <= min(TOLERANCES) else 0
        if below >= STAY_BELOW:
            break
    return np.array(errors), len(errors) == cap


def reached(errors: np.ndarray, tolerance: float, capped: bool) -> int | None:
    above = np.flatnonzero(errors > tolerance)
    if above.size == 0:
        return 1
    return int(above[-1]) + 2 if above[-1] + 1 < errors.size or not capped else None


def step_seconds(model, start, dt, config: dict, iterations: int, device, repeats: int = 3, contacts=None) -> float:
    """Wall time of one captured step with ``iterations`` iterations (fastest of ``repeats``)."""
    solver = newton_vbd.SolverVBD(model, iterations=iterations, **config)
    out = model.state()
    solver.step(start, out, None, contacts, dt)  # compile and load outside the capture
    with wp.ScopedCapture(device=device) as capture:
        solver.step(start, out, None, contacts, dt)
    best = float("inf")
    for _ in range(repeats):
        wp.synchronize_device(device)
        begin = time.perf_counter()
        wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - begin)
    return best


def _contacts(scene, model):
    """The step-start contacts of a contact scene (one collision pass), or ``None``."""
    if scene.soft_contact is None:
        return None
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    pipeline.collide(scene.initial_state(model), contacts)
    return contacts


def study(
    n: int, configs: dict[str, dict], caps: dict[str, int], device, max_seconds: float, stiffer: float = 1.0, scene=None
) -> list[dict]:
    """One bar (``n``, ``stiffer``), or ``scene`` (a contact scene: the bunny)."""
    name = scene.name if scene is not None else ""
    scene = scene if scene is not None else bar(n, stiffer)
    newton_vbd.color(scene.builder)
    model = scene.finalize(device)
    start = scene.initial_state(model)
    contacts = _contacts(scene, model)
    cpu = scene.finalize("cpu")
    cpu_start, shapes = scene.initial_state(cpu), None
    if scene.soft_contact is not None:  # the contacts the solver gathers at the step's start, for the reference
        probe = newton_vbd.SolverVBD(cpu, iterations=1)
        probe.particles.initialize(cpu_start, cpu.state(), _contacts(scene, cpu), scene.dt)
        shapes = reference.ShapeContacts.from_solver(probe)
    problem, x_star = bar_reference(n, cpu, cpu_start, scene.dt, stiffer, contacts=shapes, name=name)
    rows = []
    for name, config in configs.items():
        errors, capped = error_curve(model, start, problem, x_star, scene.dt, config, caps[name], device, contacts)
        per_it = step_seconds(model, start, scene.dt, config, TIMED_ITERATIONS, device, contacts=contacts)
        per_it /= TIMED_ITERATIONS
        row = {"n": n, "vertices": model.particle_count, "config": name, "cap": caps[name], "ms_per_it": 1e3 * per_it}
        row["scene"] = scene.name
        for tol in TOLERANCES:
            it = reached(errors, tol, capped)
            row[f"it {tol:g}"] = it
            if it is None:
                row[f"s {tol:g}"], row[f"exact {tol:g}"] = None, False
            elif it * per_it <= max_seconds:
                repeats = 3 if it * per_it < 5.0 else 1
                seconds = step_seconds(model, start, scene.dt, config, it, device, repeats, contacts)
                row[f"s {tol:g}"], row[f"exact {tol:g}"] = seconds, True
            else:
                row[f"s {tol:g}"], row[f"exact {tol:g}"] = it * per_it, False
        rows.append(row)
        print(format_row(row, rows[0]), flush=True)
    return rows


def _time(seconds: float | None, exact: bool) -> str:
    if seconds is None:
        return "—"
    text = f"{seconds * 1e3:.0f} ms" if seconds < 1.0 else f"{seconds:.2f} s"
    return text if exact else "≈ " + text


def format_row(row: dict, baseline: dict) -> str:
    cells = [f"{row['scene']}: {row['vertices']:,}", row["config"], f"{row['ms_per_it']:.2f}"]
    for tol in TOLERANCES:
        it = row[f"it {tol:g}"]
        cells.append(f"> {row['cap']}" if it is None else str(it))
        cells.append(_time(row[f"s {tol:g}"], row[f"exact {tol:g}"]))
    base, own = baseline["s 0.001"], row["s 0.001"]
    if row is baseline or own is None:
        cells.append("1" if row is baseline else "—")
    elif base is None:
        cells.append(f"< {own / (baseline['cap'] * baseline['ms_per_it'] * 1e-3):.3f}")
    else:
        cells.append(f"{own / base:.3f}")
    return "| " + " | ".join(cells) + " |"


HEADER = (
    "| scene: vertices | configuration | ms / iteration | it to 1e-3 | time to 1e-3 | it to 1e-4 | time to 1e-4 | "
    f"time to 1e-3 / {BASELINE}'s |\n| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="3,6,12", help="comma-separated n (4n×n×n cells): 3, 6, 12, 24")
    named = ", ".join({**CONFIGS, **EXTRA_CONFIGS})
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated: " + named)
    parser.add_argument("--max-fine", type=int, default=8192, help="iteration cap without coarse corrections")
    parser.add_argument("--max-coarse", type=int, default=1024, help="iteration cap with coarse_levels")
    parser.add_argument("--max-multilevel", type=int, default=128, help="iteration cap with multilevel")
    parser.add_argument("--max-seconds", type=float, default=20.0, help="longest step timed directly")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:0")
    parser.add_argument("--stiffer", type=float, default=1.0, help="the bar's moduli times this")
    parser.add_argument("--bunnies", default="", help="comma-separated fTetWild edge-length factors of bunny drops")
    parser.add_argument("--cloths", default="", help="comma-separated cells per side of the cloth family: 64,128,256")
    parser.add_argument("--cloth-bump", type=float, default=0.0, help="[m] the cloths lifted out of their plane too")
    parser.add_argument("--cg-cap", type=int, default=None, help="multilevel.LEVEL1_CG_ITERATIONS for this run")
    parser.add_argument("--cg-tol", type=float, default=None, help="multilevel.LEVEL1_CG_TOLERANCE for this run")
    args = parser.parse_args()
    from newton_vbd import multilevel

    if args.cg_cap is not None:
        multilevel.LEVEL1_CG_ITERATIONS = args.cg_cap
    if args.cg_tol is not None:
        multilevel.LEVEL1_CG_TOLERANCE = args.cg_tol
    print(f"level-1 CG: cap {multilevel.LEVEL1_CG_ITERATIONS}, tolerance {multilevel.LEVEL1_CG_TOLERANCE}")
    configs = {name: {**CONFIGS, **EXTRA_CONFIGS}[name] for name in args.configs.split(",")}
    caps = {
        name: args.max_multilevel
        if c.get("multilevel")
        else (args.max_coarse if c.get("coarse_levels") else args.max_fine)
        for name, c in configs.items()
    }
    print(f"device: {wp.get_device(args.device).name}")
    print(HEADER)
    for n in (int(v) for v in args.sizes.split(",") if v):
        study(n, configs, caps, args.device, args.max_seconds, args.stiffer)
    for fac in (float(v) for v in args.bunnies.split(",") if v):
        study(0, configs, caps, args.device, args.max_seconds, scene=bunny(fac))
    for cells in (int(v) for v in args.cloths.split(",") if v):
        study(0, configs, caps, args.device, args.max_seconds, scene=cloth(cells, args.cloth_bump))


if __name__ == "__main__":
    main()
