"""The float64 step of issue 30's bar (``scenes.stretched_beam(3 n, 10, side=1)``), cached on disk.

    python benchmarks/multilevel_reference.py 24     # solve and cache n = 24 (60,625 vertices)

:func:`bar_reference` is what ``benchmarks/multilevel.py`` reads: the minimizer x* of the step
(``reference.solve``, projected Newton to ‖∇G‖ ≤ 1e-10 ‖∇G(y)‖), kept in
``~/.cache/newton_vbd/multilevel`` by n, since it costs 0.2 s / 1 s / 28 s at n = 3 / 6 / 12 on
this CPU and minutes at n = 24.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

CACHE = os.path.join(os.path.expanduser("~"), ".cache", "newton_vbd", "multilevel")


def bar(n: int) -> scenes.Scene:
    """Issue 30's bar: 4n × n × n cells of 4 × 1 × 1 m, μ 1e6 / λ 1e7 Pa, x = 0 end fixed, 30 % stretch."""
    return scenes.stretched_beam(n, 10.0, side=1.0)


def bar_reference(n: int, model, start, dt: float) -> tuple[reference.StepProblem, np.ndarray]:
    """(problem, x*) of one step of the bar at ``n`` from ``start`` (cached by n)."""
    problem = reference.StepProblem.from_model(model, start, dt)
    path = os.path.join(CACHE, f"bar_n{n}.npz")
    x0 = start.particle_q.numpy().astype(np.float64)
    if os.path.exists(path):
        data = np.load(path)
        if data["x0"].shape == x0.shape and np.array_equal(data["x0"], x0):
            return problem, data["x"]
    begin = time.perf_counter()
    result = reference.solve(problem)
    print(f"reference n={n}: {result.iterations} Newton iterations, {time.perf_counter() - begin:.1f} s", flush=True)
    os.makedirs(CACHE, exist_ok=True)
    np.savez(path, x=result.x, x0=x0)
    return problem, result.x


if __name__ == "__main__":
    wp.config.quiet = True
    for arg in sys.argv[1:]:
        scene = bar(int(arg))
        newton_vbd.color(scene.builder)
        model = scene.finalize("cpu")
        bar_reference(int(arg), model, scene.initial_state(model), scene.dt)
