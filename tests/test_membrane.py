"""The triangle membrane models (``VBDConfig.membrane``): a solved step against the float64 reference
of the same model, and Newton's SolverVBD (whose cloth is the Neo-Hookean membrane) against ours.

The scene is a small version of Newton's cloth_stiff_material_stretch: a sheet pinned on two
opposite edges, released stretched 1.5× between them (no gravity), with ν = 0.1 as its softest
sheet. One step contracts it sideways by up to 15 mm, and the Neo-Hookean and StVK steps differ
by 9 mm. Each solver is run far past convergence, so what is left is float32 rounding.
"""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import reference

DT = 1.0 / 60.0
STRETCH = 1.5
POISSON = 0.1  # cloth_stiff_material_stretch's softest sheet: tri_ka = 2 ke ν / (1 − ν)
ITERATIONS = 256  # converged: both solvers reach the same error at 64 already (1.5e-6)
FLOOR = 1.0e-5  # position error of float32 iterates; measured 1.0–1.5e-6 (NH, both solvers), 3.9e-6 (StVK)
OTHER_MODEL = 0.5  # the other membrane's minimizer is 1.8 (relative) away: a mismatch cannot pass
RECORD_RTOL = 1.0e-4  # the device record sums float32 element energies in float64 (as for tets)


def _stretched_sheet(cells: int = 6):
    """A 0.3 m sheet of cells × cells, pinned at x = 0 and x = 0.3 m, released stretched along x."""
    b = newton.ModelBuilder()
    ke = 1.0e3
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=cells,
        dim_y=cells,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        fix_left=True,
        fix_right=True,
        tri_ke=ke,
        tri_ka=2.0 * ke * POISSON / (1.0 - POISSON),
        tri_kd=1.0e-2,
        edge_ke=1.0,
        edge_kd=0.0,
    )
    newton_vbd.color(b)  # Newton's SolverVBD needs the model's coloring
    model = b.finalize("cpu")
    model.set_gravity((0.0, 0.0, 0.0))
    state = model.state()
    q = state.particle_q.numpy()
    q[:, 0] *= STRETCH
    state.particle_q.assign(q)
    return model, state


def _step(solver, model, state) -> np.ndarray:
    start = model.state()  # Newton's SolverVBD writes to state_in: each solver gets its own copy
    start.particle_q.assign(state.particle_q)
    out = model.state()
    solver.step(start, out, model.control(), None, DT)
    return out.particle_q.numpy().astype(np.float64)


def test_neo_hookean_step_matches_newtons_solver_and_the_reference():
    """Ours (the default membrane) and Newton's SolverVBD solve to the float64 Neo-Hookean minimizer,
    not to the StVK one; the convergence record counts the Neo-Hookean energy."""
    model, state = _stretched_sheet()
    x0 = state.particle_q.numpy().astype(np.float64)
    problem, exact = reference.reference_step(model, state, DT)
    stvk, stvk_exact = reference.reference_step(model, state, DT, membrane="stvk")
    solver = newton_vbd.SolverVBD(model, iterations=ITERATIONS, track_convergence=True)
    ours = _step(solver, model, state)
    theirs = _step(newton.solvers.SolverVBD(model, iterations=ITERATIONS), model, state)
    errors = {
        name: (reference.position_error(problem, x, x0, exact.x), reference.position_error(stvk, x, x0, stvk_exact.x))
        for name, x in (("ours", ours), ("Newton's", theirs))
    }
    print(f"position error vs the Neo-Hookean / StVK minimizer after {ITERATIONS} iterations: {errors}")
    for nh_error, stvk_error in errors.values():
        assert nh_error < FLOOR
        assert stvk_error > OTHER_MODEL
    assert solver.convergence()[-1, 0] == pytest.approx(problem.energy(ours), rel=RECORD_RTOL)


def test_stvk_step_matches_the_reference():
    """membrane="stvk" solves to the float64 StVK minimizer (the paper's cloth model)."""
    model, state = _stretched_sheet()
    x0 = state.particle_q.numpy().astype(np.float64)
    problem, exact = reference.reference_step(model, state, DT, membrane="stvk")
    nh, nh_exact = reference.reference_step(model, state, DT)
    x = _step(newton_vbd.SolverVBD(model, iterations=ITERATIONS, membrane="stvk"), model, state)
    assert reference.position_error(problem, x, x0, exact.x) < FLOOR
    assert reference.position_error(nh, x, x0, nh_exact.x) > OTHER_MODEL


def test_unknown_membrane_raises():
    with pytest.raises(ValueError, match="VBDConfig.membrane"):
        newton_vbd.VBDConfig(membrane="neo-hookean")
    model, state = _stretched_sheet(cells=1)
    with pytest.raises(ValueError, match="membrane"):
        reference.StepProblem.from_model(model, state, DT, membrane="corotated")
