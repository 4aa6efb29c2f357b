"""Accuracy on demand (issue 14): tolerance-driven sweeps, adaptive substeps, contact energies
in the convergence record and in the float64 reference. Small CPU scenes."""

import dataclasses

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes
from newton_vbd.apps import tolerance as study

DROP_TOLERANCE = 1.0e-3
"""Relative residual of the drop study; its worst step error (2.7e-4 m) lies between fixed 8
sweeps' (6.8e-4 m) and 16 sweeps' (1.7e-5 m)."""

SAVING = 2.0
"""The issue's bar: the tolerance mode needs at least this many times fewer sweeps."""

CAP = 100
"""Sweeps per (sub)step at most in tolerance mode."""


def _drop():
    scene = scenes.soft_cube_drop()
    return scene, study.build(scene)


def test_config_validation():
    with pytest.raises(ValueError, match="tolerance must be None or a number in"):
        newton_vbd.VBDConfig(tolerance=0.0)
    with pytest.raises(ValueError, match="tolerance_measure must be one of"):
        newton_vbd.VBDConfig(tolerance=1e-3, tolerance_measure="energy")
    with pytest.raises(ValueError, match="set tolerance too"):
        newton_vbd.VBDConfig(max_substeps=4)
    with pytest.raises(ValueError, match="max_substeps must be an int >= 1"):
        newton_vbd.VBDConfig(tolerance=1e-3, max_substeps=0)


def test_tolerance_stops_when_solved_and_reports_it():
    """At rest a step is solved in one sweep; the record and solve_stats say how many were used."""
    scene, (model, pipeline, contacts) = _drop()
    solver = newton_vbd.SolverVBD(model, iterations=CAP, tolerance=DROP_TOLERANCE, track_convergence=True)
    s0, s1 = model.state(), model.state()
    used = []
    for _ in range(12):  # the impact is at step 8
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
        used.append(solver.solve_stats()["iterations"])
    record = solver.convergence()
    assert record.shape == (used[-1] + 1, 2)
    residual = record[:, 1]
    assert residual[-1] <= DROP_TOLERANCE * residual[0] or used[-1] < CAP
    assert min(used) == 1 and max(used) > 4  # free fall: one sweep; impact: many
    stats = solver.solve_stats()
    assert stats["steps"] == 12 and stats["total_iterations"] == sum(used) and stats["unconverged_steps"] == 0


def test_contact_energy_in_record_matches_reference():
    """G of the record (float64 sums of float32 terms) equals the float64 reference's G with the
    solver's contacts, in contact: penalty, damping and lagged friction included."""
    scene, (model, pipeline, contacts) = _drop()
    solver = newton_vbd.SolverVBD(model, iterations=4, track_convergence=True)
    s0, s1 = model.state(), model.state()
    for _ in range(10):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
    pipeline.collide(s0, contacts)
    solver.step(s0, s1, None, contacts, scene.dt)
    shape = reference.ShapeContacts.from_solver(solver)
    problem = reference.StepProblem.from_model(model, s0, scene.dt, contacts=shape)
    x = s1.particle_q.numpy().astype(np.float64)
    problem = dataclasses.replace(problem, contacts=shape.lagged(x, problem.x_prev, problem.dt))
    terms = problem.energy_terms(x)
    assert shape.count > 0 and terms["contacts"] > 0.0
    energy = solver.convergence()[-1, 0]
    assert energy == pytest.approx(sum(terms.values()), rel=1e-4)
    assert np.linalg.norm(problem.gradient(x)) == pytest.approx(solver.convergence()[-1, 1], rel=1e-2)


def test_drop_tolerance_needs_half_the_sweeps_of_fixed_count(record_property):
    """Drop–impact–rest, 2 s at 60 Hz: the tolerance run is as accurate (worst step vs the float64
    reference) as the smallest fixed count that is, with >= 2x fewer sweeps."""
    scene, built = _drop()
    tol = study.run(scene, study.Mode(CAP, DROP_TOLERANCE), built=built)
    fixed = {n: study.run(scene, study.Mode(n), built=built) for n in (8, 16)}
    assert fixed[8].worst_error > tol.worst_error  # 8 sweeps (or fewer) are not enough ...
    assert fixed[16].worst_error <= tol.worst_error  # ... 16 are: the smallest power of 2 that meets it
    ratio = fixed[16].total_iterations / tol.total_iterations
    record_property("sweeps_fixed", fixed[16].total_iterations)
    record_property("sweeps_tolerance", tol.total_iterations)
    print(
        f"drop: tolerance {DROP_TOLERANCE:g}: worst {tol.worst_error:.2e} m in {tol.total_iterations} sweeps; "
        f"fixed 16: worst {fixed[16].worst_error:.2e} m in {fixed[16].total_iterations} sweeps ({ratio:.1f}x); "
        f"fixed 8: worst {fixed[8].worst_error:.2e} m"
    )
    assert ratio >= SAVING


CHAIN_RATIO = 2000.0
"""Twice the heavy chain's mass ratio of paper Fig. 21."""

CHAIN_CAP = 20
"""Sweeps per (sub)step: too few for one step of the 2000:1 chain, enough for h/16."""

CHAIN_FINE = 16
"""The truth: the float64 implicit-Euler trajectory at h/16."""

CHAIN_BOUND = 5.0e-3
"""[m] error of the heavy end against the truth: 5 % of a link (the converged h-step is 2.9 mm off)."""


def _chain_error(model, scene, truth, **config):
    solver = newton_vbd.SolverVBD(model, **config)
    s0, s1 = model.state(), model.state()
    worst = 0.0
    for x_true in truth:
        solver.step(s0, s1, None, None, scene.dt)
        s0, s1 = s1, s0
        worst = max(worst, float(np.linalg.norm(s0.particle_q.numpy()[-1] - x_true[-1])))
    return worst, solver


def test_adaptive_substeps_hold_heavy_chain_within_bound(record_property):
    """The heavy chain at 2x its mass ratio leaves the bound at one step of 20 sweeps; split steps hold it."""
    scene = scenes.heavy_chain(links=20, mass_ratio=CHAIN_RATIO)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    steps = 30
    fine = reference.step_trajectory(model, model.state(), scene.dt / CHAIN_FINE, steps * CHAIN_FINE)
    truth = fine[CHAIN_FINE - 1 :: CHAIN_FINE]
    fixed, _ = _chain_error(model, scene, truth, iterations=CHAIN_CAP)
    adaptive, solver = _chain_error(model, scene, truth, iterations=CHAIN_CAP, tolerance=1e-3, max_substeps=16)
    stats = solver.solve_stats()
    record_property("fixed_error_m", fixed)
    record_property("adaptive_error_m", adaptive)
    print(
        f"heavy chain x{CHAIN_RATIO:g}: fixed {CHAIN_CAP} sweeps: {fixed:.3e} m ({CHAIN_CAP * steps} sweeps); "
        f"adaptive substeps: {adaptive:.3e} m, {stats}"
    )
    assert fixed > CHAIN_BOUND
    assert adaptive < CHAIN_BOUND
    assert stats["total_substeps"] > steps and stats["unconverged_steps"] == 0  # it split, and each split converged


def _conveyor():
    """A box on a kinematic conveyor (1 m/s, friction), a pendulum on a revolute joint, and a small
    cloth far away (the tolerance measures the particles' step)."""
    b = newton.ModelBuilder()
    b.add_cloth_grid(
        pos=wp.vec3(5.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=2,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.01,
    )
    shape = newton.ModelBuilder.ShapeConfig(mu=0.8)
    belt = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.1), wp.quat_identity()))
    b.add_shape_box(belt, hx=0.5, hy=0.5, hz=0.1, cfg=shape)
    b.body_flags[belt] = int(newton.BodyFlags.KINEMATIC)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.249), wp.quat_identity()))
    b.add_shape_box(box, hx=0.05, hy=0.05, hz=0.05, cfg=shape)
    bob = b.add_link(xform=wp.transform(wp.vec3(-2.3, 0.0, 1.0), wp.quat_identity()))
    b.add_shape_sphere(bob, radius=0.05)
    b.add_articulation(
        [
            b.add_joint_revolute(
                -1,
                bob,
                parent_xform=wp.transform(wp.vec3(-2.0, 0.0, 1.0), wp.quat_identity()),
                child_xform=wp.transform(wp.vec3(0.3, 0.0, 0.0), wp.quat_identity()),
                axis=newton.Axis.Y,
            )
        ]
    )
    b.color()
    return b.finalize("cpu")


def test_redone_level_is_the_same_substeps_taken_fresh():
    """A step that never meets its tolerance is redone as 2, then 4 substeps; the kept level must equal
    4 plain steps of h/4 bit for bit: a redone level starts from what the first try started from (a
    kinematic body's step-start pose and the joints' multipliers kept across steps among them; with
    the first try's left in place the box on the belt was carried 3.8 mm instead of 6.2 mm)."""
    dt, steps = 0.01, 4
    runs = []
    for adaptive in (True, False):
        model = _conveyor()
        pipeline = newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
        extra = {"tolerance": 1e-12, "max_substeps": 4} if adaptive else {}
        solver = newton_vbd.SolverVBD(model, newton_vbd.VBDConfig(iterations=3, initialization="inertia", **extra))
        s0, s1 = model.state(), model.state()
        s0.body_qd.assign(np.array([[1.0, 0, 0, 0, 0, 0], [0] * 6, [0] * 6], np.float32))
        for _ in range(steps):
            pipeline.collide(s0, contacts)
            for _ in range(1 if adaptive else 4):
                solver.step(s0, s1, None, contacts, dt if adaptive else dt / 4)
                s0, s1 = s1, s0
        runs.append(s0.body_q.numpy())
        if adaptive:
            stats = solver.solve_stats()
            assert stats["total_substeps"] == 4 * steps and stats["unconverged_steps"] == steps  # every step redone
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0][1, 0] > 5e-3  # the belt carried the box


def test_graph_capture_with_tolerance_and_substeps_matches_direct():
    """A tolerance step that splits (contacts, Chebyshev) replays from a CPU graph bit for bit."""
    scene, (model, pipeline, contacts) = _drop()
    config = newton_vbd.VBDConfig(iterations=6, tolerance=1e-4, max_substeps=4, chebyshev_rho=0.7)
    direct, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
    state = model.state()
    q = state.particle_q.numpy()
    q[:, 2] -= q[:, 2].min() - 0.004  # resting on the ground, slightly pressed in: the step has contacts
    state.particle_q.assign(q)
    state.particle_qd.fill_(wp.vec3(0.0, 0.0, -1.0))
    pipeline.collide(state, contacts)
    out_direct, out_graph = model.state(), model.state()
    direct.step(state, out_direct, None, contacts, scene.dt)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(state, out_graph, None, contacts, scene.dt)
    out_graph.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    np.testing.assert_array_equal(out_graph.particle_qd.numpy(), out_direct.particle_qd.numpy())
    stats = direct.solve_stats()
    assert stats["substeps"] > 1 and 0 < stats["iterations"]  # the step split and stopped early on the device
    assert captured.solve_stats()["substeps"] == stats["substeps"]
    assert captured.solve_stats()["iterations"] == stats["iterations"]


def test_tradeoff_tolerance_outputs(tmp_path):
    """The --tolerance study's CSV and plot, on a short squeeze (kinematic boxes, friction): 2 steps, each
    run 5 times a mode (warm-up, 3 timed, 1 checked against the reference), enough for a row a mode."""
    from newton_vbd.apps import plots

    scene = study.dataclass_replace_steps(scenes.squeeze(), 2)
    results = study.study(scene, [study.Mode(2), study.Mode(CAP, 1e-2)])
    table = study.rows(scene, int(scene.builder.particle_count), results)
    study.write_csv(tmp_path / "tolerance_squeeze.csv", table)
    plots.tolerance_plot(
        str(tmp_path / "tolerance_squeeze.png"), scene.name, study.read_csv(tmp_path / "tolerance_squeeze.csv")
    )
    text = (tmp_path / "tolerance_squeeze.csv").read_text().splitlines()
    assert text[0].split(",") == list(study.FIELDS) and len(text) == 3
    assert (tmp_path / "tolerance_squeeze.png").stat().st_size > 0
    assert all(np.isfinite(r.worst_error) and r.total_iterations > 0 for r in results)


SWEEP_EXTRA = 1.25
"""The residual summed inside the sweeps is that of the iterates as the sweep visits them, which on
the stretched beam sits above the iterate's: measured 97 against 90 sweeps at 1e-4."""


def test_sweep_residual_stops_like_the_iterate_residual():
    """tolerance_residual='sweep' (issue 18, item 5): the block solve sums the residual, no extra force
    pass; the stop comes a few sweeps later, with no larger error, and the step stays capturable."""
    scene = scenes.stretched_beam(cells=2)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    x_star = reference.solve(problem).x
    x0 = start.particle_q.numpy().astype(np.float64)
    used, error, solvers = {}, {}, {}
    for mode in ("iterate", "sweep"):
        solver = newton_vbd.SolverVBD(model, iterations=400, tolerance=1.0e-4, tolerance_residual=mode)
        out = model.state()
        solver.step(start, out, None, None, scene.dt)
        used[mode] = solver.solve_stats()["iterations"]
        error[mode] = reference.position_error(problem, out.particle_q.numpy().astype(np.float64), x0, x_star)
        solvers[mode] = (solver, out)
    assert used["iterate"] <= used["sweep"] <= SWEEP_EXTRA * used["iterate"] < 400
    assert error["sweep"] <= error["iterate"]
    solver, direct = solvers["sweep"]
    graph_out = model.state()
    with wp.ScopedCapture(device="cpu") as capture:
        solver.step(start, graph_out, None, None, scene.dt)
    graph_out.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(graph_out.particle_q.numpy(), direct.particle_q.numpy())
    assert solver.solve_stats()["iterations"] == used["sweep"]


def test_sweep_residual_needs_the_residual_measure_and_no_record():
    with pytest.raises(ValueError, match="tolerance_residual must be one of"):
        newton_vbd.VBDConfig(tolerance=1e-3, tolerance_residual="both")
    with pytest.raises(ValueError, match="tolerance_residual='sweep'"):
        newton_vbd.VBDConfig(tolerance=1e-3, tolerance_residual="sweep", track_convergence=True)
    with pytest.raises(ValueError, match="tolerance_residual='sweep'"):
        newton_vbd.VBDConfig(tolerance=1e-3, tolerance_residual="sweep", tolerance_measure="loss")
