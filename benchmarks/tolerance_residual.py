"""Cost of the tolerance stop test (issue 18, item 5): residual of the iterate vs summed in the sweep.

    python benchmarks/tolerance_residual.py

One step of the 10× stiffer ``scenes.stretched_beam`` (12×3×3 cells, CPU): ``iterations=CAP``
fixed sweeps, and ``tolerance=1e-4`` with ``tolerance_residual="iterate"`` (‖∇G‖ of the iterate
evaluated after each sweep) and ``"sweep"`` (summed inside the block solve). Captured CPU
graphs, interleaved, fastest of 7 batches; ms per sweep = ms per step / sweeps used; error:
position error against the float64 step minimizer.
"""

import time

import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

wp.config.quiet = True
CAP = 2000
TOLERANCE = 1.0e-4


def main() -> None:
    scene = scenes.stretched_beam(3, 10.0)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    x_star = reference.solve(problem).x
    x0 = start.particle_q.numpy().astype(np.float64)
    configs = {
        f"fixed {CAP}": {},
        "tolerance, iterate residual": {"tolerance": TOLERANCE, "tolerance_residual": "iterate"},
        "tolerance, sweep residual": {"tolerance": TOLERANCE, "tolerance_residual": "sweep"},
    }
    runs = {}
    for name, config in configs.items():
        solver = newton_vbd.SolverVBD(model, iterations=CAP, **config)
        out = model.state()
        solver.step(start, out, None, None, scene.dt)
        error = reference.position_error(problem, out.particle_q.numpy().astype(np.float64), x0, x_star)
        sweeps = solver.solve_stats()["iterations"] if "tolerance" in config else CAP
        with wp.ScopedCapture(device="cpu") as capture:
            solver.step(start, out, None, None, scene.dt)
        runs[name] = [capture.graph, float("inf"), sweeps, error]
    for _ in range(7):
        for run in runs.values():
            begin = time.perf_counter()
            for _ in range(3):
                wp.capture_launch(run[0])
            run[1] = min(run[1], (time.perf_counter() - begin) / 3)
    print("| configuration | sweeps | ms per step | ms per sweep | position error |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, (_, seconds, sweeps, error) in runs.items():
        ms = 1.0e3 * seconds
        print(f"| {name} | {sweeps} | {ms:.1f} | {ms / sweeps:.3f} | {error:.1e} |")


if __name__ == "__main__":
    main()
