"""Coarse levels (issue 18): sweeps and CPU wall time to a position error of 1e-2 / 1e-3.

    python benchmarks/coarse.py                 # the table of benchmarks/RESULTS.md
    python benchmarks/coarse.py --scenes soft   # one scene
    python benchmarks/coarse.py --device cuda:0 --timing-only --scenes "large soft,large stiff"


One 33 ms step of ``scenes.stretched_beam`` (12×3×3 cells, the x = 0 face fixed, no gravity,
released from 30 % stretch; μ 1e5 / λ 1e6 Pa, and 10× stiffer) and the same beam refined to
24×6×6 cells; issue 18's 64×64 cloth (``stretched_cloth``: fixed along one edge, released from
10 % stretch under gravity, one 1/60 s step). The error after n iterations is
‖x⁽ⁿ⁾ − x*‖_M / ‖x⁽⁰⁾ − x*‖_M against the float64 step minimizer x*
(:func:`newton_vbd.reference.position_error`), read after each iteration of one run (the
iterations are those of a step with that many sweeps: Chebyshev's ωₙ depend on n only), up to
600 iterations with coarse levels and 4000 without. "it to 1e-3" is the first n from which the
error stays below. ms per iteration: a captured CPU graph of a step with 20 iterations, the
fastest of 5 batches, the configurations interleaved so a load change on the (shared) machine
hits all of them; "ms to 1e-3" is their product. ``--device cuda:0`` times CUDA graphs on the
card; ``--timing-only`` skips the error curves (iterations then come from a CPU run of the same
scene). "large soft/stiff": the beam at 56×14×14 cells, 12,825 vertices (issue 18's ≥ 10k).
"""

from __future__ import annotations

import argparse
import time

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

wp.config.quiet = True

TOLERANCES = (1.0e-2, 1.0e-3)
TIMED_ITERATIONS = 20

CONFIGS = {
    "fine only": {},
    "fine + Chebyshev 0.9": {"chebyshev_rho": 0.9},
    "1 level": {"coarse_levels": 1},
    "2 levels": {"coarse_levels": 2},
    "2 levels + Chebyshev 0.9": {"coarse_levels": 2, "chebyshev_rho": 0.9},
    "3 levels": {"coarse_levels": 3},
    "2 levels constant": {"coarse_levels": 2, "coarse_interpolation": "constant"},
    "2 levels every 2nd + Chebyshev 0.9": {"coarse_levels": 2, "coarse_interval": 2, "chebyshev_rho": 0.9},
    "2 levels every 4th + Chebyshev 0.9": {"coarse_levels": 2, "coarse_interval": 4, "chebyshev_rho": 0.9},
    "3 levels every 4th + Chebyshev 0.9": {"coarse_levels": 3, "coarse_interval": 4, "chebyshev_rho": 0.9},
    "2 levels, one thread per DOF": {"coarse_levels": 2, "block_lanes": 0},
}


def stretched_cloth(cells: int = 64, stretch: float = 1.1) -> scenes.Scene:
    """Issue 18's cloth: 1 m square of cells × cells StVK triangles (μ = λ = 1e3, bending 10), 0.2 kg,
    its x = 0 edge fixed, released from ``stretch`` along x under gravity: one step h = 1/60 s."""
    builder = newton.ModelBuilder()
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 2.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=cells,
        dim_y=cells,
        cell_x=1.0 / cells,
        cell_y=1.0 / cells,
        mass=0.2 / (cells + 1) ** 2,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=0.0,
        edge_ke=10.0,
        edge_kd=0.0,
    )

    def prepare(model, state):
        q = model.particle_q.numpy()
        q[:, 0] *= stretch
        state.particle_q.assign(q.astype(np.float32))

    return scenes.Scene("stretched_cloth", builder, dt=1.0 / 60.0, prepare_state=prepare)


SCENES = {
    "soft": lambda: scenes.stretched_beam(3),
    "stiff": lambda: scenes.stretched_beam(3, 10.0),
    "refined soft": lambda: scenes.stretched_beam(6),
    "refined stiff": lambda: scenes.stretched_beam(6, 10.0),
    "cloth 64×64": stretched_cloth,
    "large soft": lambda: scenes.stretched_beam(14),
    "large stiff": lambda: scenes.stretched_beam(14, 10.0),
}


def error_curve(model, start, problem, x_star, dt, config: dict, iterations: int) -> np.ndarray:
    """Position error after each of ``iterations`` iterations of one step."""
    solver = newton_vbd.SolverVBD(model, iterations=iterations, **config)
    particles, out = solver.particles, model.state()
    x0 = start.particle_q.numpy().astype(np.float64)
    particles.initialize(start, out, None, dt)
    errors = []
    for n in range(iterations):
        particles.iterate(n, start, out, dt)
        errors.append(reference.position_error(problem, out.particle_q.numpy().astype(np.float64), x0, x_star))
    return np.array(errors)


def reached(errors: np.ndarray, tolerance: float) -> int | None:
    """First iteration count from which the error stays ≤ tolerance (None: not within the curve)."""
    above = np.flatnonzero(errors > tolerance)
    if above.size == 0:
        return 1
    return int(above[-1]) + 2 if above[-1] + 1 < errors.size else None


def time_per_iteration(model, start, dt, configs: dict[str, dict], rounds: int = 5, device="cpu") -> dict[str, float]:
    """ms per iteration of each configuration (captured graphs, interleaved, fastest batch)."""
    graphs = {}
    for name, config in configs.items():
        solver = newton_vbd.SolverVBD(model, iterations=TIMED_ITERATIONS, **config)
        out = model.state()
        solver.step(start, out, None, None, dt)  # compile and load outside the capture
        with wp.ScopedCapture(device=device) as capture:
            solver.step(start, out, None, None, dt)
        graphs[name] = (solver, capture.graph)
    best = dict.fromkeys(configs, float("inf"))
    for _ in range(rounds):
        for name, (_, graph) in graphs.items():
            wp.synchronize_device(device)
            begin = time.perf_counter()
            for _ in range(5):
                wp.capture_launch(graph)
            wp.synchronize_device(device)
            best[name] = min(best[name], (time.perf_counter() - begin) / 5)
    return {name: 1.0e3 * t / TIMED_ITERATIONS for name, t in best.items()}


def study(
    label: str,
    scene,
    configs: dict[str, dict],
    max_iterations: int,
    max_fine: int,
    device: str = "cpu",
    timing_only: bool = False,
) -> list[str]:
    newton_vbd.color(scene.builder)
    model = scene.finalize(device)
    start = scene.initial_state(model)
    ms = time_per_iteration(model, start, scene.dt, configs, device=device)
    lines = []
    if timing_only:
        for name in configs:
            ratio = ms[name] / ms["fine only"] if "fine only" in ms else float("nan")
            lines.append(
                f"| {label} ({model.particle_count} v) | {name} | (timing only) | {ms[name]:.3f} ({ratio:.1f}×) | |"
            )
            print(lines[-1], flush=True)
        return lines
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    x_star = reference.solve(problem).x
    for name, config in configs.items():
        cap = max_iterations if config.get("coarse_levels") else max_fine
        errors = error_curve(model, start, problem, x_star, scene.dt, config, cap)
        hits = [reached(errors, t) for t in TOLERANCES]
        its = " / ".join("—" if h is None else str(h) for h in hits)
        to_3 = "—" if hits[-1] is None else f"{hits[-1] * ms[name]:.1f}"
        ratio = ms[name] / ms["fine only"] if "fine only" in ms else float("nan")
        lines.append(
            f"| {label} ({model.particle_count} v) | {name} | {its} | {ms[name]:.3f} ({ratio:.1f}×) | {to_3} |"
        )
        print(lines[-1], flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated: " + ", ".join(SCENES))
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated: " + ", ".join(CONFIGS))
    parser.add_argument("--max-iterations", type=int, default=600, help="iterations measured with coarse levels")
    parser.add_argument("--max-fine", type=int, default=4000, help="iterations measured without coarse levels")
    parser.add_argument("--device", default="cpu", help="cpu or cuda:0 (timings in CUDA graphs)")
    parser.add_argument("--timing-only", action="store_true", help="ms per iteration only, no error curves")
    args = parser.parse_args()
    if args.device != "cpu":
        print(f"device: {wp.get_device(args.device).name}")
    configs = {name: CONFIGS[name] for name in args.configs.split(",")}
    print("| beam | configuration | iterations to 1e-2 / 1e-3 | ms per iteration (× fine) | ms to 1e-3 |")
    print("| --- | --- | --- | --- | --- |")
    for label in args.scenes.split(","):
        study(label, SCENES[label](), configs, args.max_iterations, args.max_fine, args.device, args.timing_only)


if __name__ == "__main__":
    main()
