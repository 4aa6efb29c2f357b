"""Accuracy past the float32 spacing of absolute positions: the iteration accumulates displacements.

Stretch-and-release (paper Fig. 17) at 637 vertices, one 33 ms step, solved far past convergence:
the position error against the float64 minimizer is what float32 arithmetic leaves. Measured on
the CPU: ours 8.4e-7 (5.5e-6 before the displacements had their own array), Newton's SolverVBD
7.8e-7 at the same 1024 iterations.
"""

import newton
import numpy as np

from newton_vbd import SolverVBD, color, reference
from newton_vbd.apps import scenes

ITERATIONS = 1024  # converged: at 4096 the error is the same to two digits
FLOOR = 2.0e-6  # well below the 5.5e-6 that absolute-position updates reached
VS_NEWTON = 1.5  # the two floors are rounding noise of the same size; ours must not be worse beyond it


def _one_step_error(solver_class, model, scene, problem, ref) -> float:
    state = scene.initial_state(model)
    x0 = state.particle_q.numpy().astype(np.float64)
    solver = solver_class(model, iterations=ITERATIONS)
    out = model.state()
    solver.step(state, out, model.control(), None, scene.dt)
    return reference.position_error(problem, out.particle_q.numpy().astype(np.float64), x0, ref.x)


def test_position_error_floor_matches_newtons():
    scene = scenes.stretch_release(3)
    color(scene.builder)  # Newton's SolverVBD needs a coloring on the model
    model = scene.finalize("cpu")
    problem, ref = reference.reference_step(model, scene.initial_state(model), scene.dt)  # one minimizer for both
    ours = _one_step_error(SolverVBD, model, scene, problem, ref)
    theirs = _one_step_error(newton.solvers.SolverVBD, model, scene, problem, ref)
    print(f"position error after {ITERATIONS} iterations: ours {ours:.3g}, Newton's SolverVBD {theirs:.3g}")
    assert ours < FLOOR
    assert ours < VS_NEWTON * theirs
