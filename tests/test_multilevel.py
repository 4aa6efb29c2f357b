"""The multilevel accuracy mode (VBDConfig.multilevel): the float64 step, descent, worlds, capture, contacts."""

import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

F32_STEP_ERROR = 1.0e-5
"""Relative position error of a converged float32 step (the small beam's float32 floor is ~2e-6)."""

ENERGY_NOISE = 1.0e-6
"""Relative float32 noise allowed in a rise of G (the elastic energy is a sum of large terms)."""

ITERATIONS_TO_1E4 = 20
"""The small stiff bar reaches 1e-4 within this many multilevel iterations (measured 9; fine sweeps
with Chebyshev 0.9 need about 100)."""


@pytest.fixture(scope="module")
def bar():
    """Issue 30's bar at n = 2 (8×2×2 cells of 4×1×1 m, μ 1e6 / λ 1e7 Pa, 81 vertices) and its float64 step."""
    scene = scenes.stretched_beam(2, 10.0, side=1.0)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    return model, start, problem, reference.solve(problem).x, scene.dt


def _error(problem, start, x, x_star):
    return reference.position_error(problem, x, start.particle_q.numpy().astype(np.float64), x_star)


def _step(model, start, dt, **config):
    solver = newton_vbd.SolverVBD(model, **config)
    out = model.state()
    solver.step(start, out, None, None, dt)
    return solver, out.particle_q.numpy().astype(np.float64)


def test_step_converges_to_the_float64_minimizer(bar):
    model, start, problem, x_star, dt = bar
    _, x = _step(model, start, dt, iterations=40, multilevel=True)
    assert _error(problem, start, x, x_star) < F32_STEP_ERROR
    _, x = _step(model, start, dt, iterations=ITERATIONS_TO_1E4, multilevel=True)
    assert _error(problem, start, x, x_star) < 1.0e-4
    _, fine = _step(model, start, dt, iterations=ITERATIONS_TO_1E4, chebyshev_rho=0.9)
    assert _error(problem, start, fine, x_star) > 1.0e-2  # the same count of fine sweeps is far off


def _corrections_never_raise_G(model, start, problem, dt, iterations):
    """G (float64) right before and after each coarse correction of a multilevel solve."""
    solver = newton_vbd.SolverVBD(model, iterations=1, multilevel=True)
    particles, out = solver.particles, model.state()
    particles.initialize(start, out, None, dt)
    drops = []
    for n in range(iterations):
        for color in range(len(particles.color_groups)):
            particles._solve_color(color, start, out, dt)
        before = out.particle_q.numpy().astype(np.float64)
        particles.multilevel.correct(particles, start, out, dt, n)
        after = out.particle_q.numpy().astype(np.float64)
        change = problem.energy_difference(after, before)
        assert change <= ENERGY_NOISE * abs(problem.energy(before)), (n, change)
        drops.append(-change)
        for color in range(len(particles.color_groups)):
            particles._solve_color(color, start, out, dt)
    return np.array(drops)


def test_corrections_never_raise_G_on_the_stiff_bar(bar):
    model, start, problem, x_star, dt = bar
    drops = _corrections_never_raise_G(model, start, problem, dt, 8)
    assert drops[0] > 0.0  # the first correction is taken, not rejected


def test_heavy_chain_1_to_1000_descends_and_converges():
    """Springs, 1:1000 mass ratio: collinear aggregates (a rotation about the chain moves nothing)."""
    scene = scenes.heavy_chain()
    model = scene.finalize("cpu")
    start = model.state()
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    x_star = reference.solve(problem).x
    _corrections_never_raise_G(model, start, problem, scene.dt, 8)
    _, x = _step(model, start, scene.dt, iterations=40, multilevel=True)
    assert _error(problem, start, x, x_star) < CHAIN_ERROR


CHAIN_ERROR = 1.0e-3
"""The heavy chain after 40 multilevel iterations (fine sweeps: 0.75 after 100; two coarse_levels 9.6e-4 after 100)."""


def test_graph_capture_replays_the_direct_step(bar):
    model, start, problem, x_star, dt = bar
    solver = newton_vbd.SolverVBD(model, iterations=6, multilevel=True)
    out = model.state()
    solver.step(start, out, None, None, dt)
    direct = out.particle_q.numpy().copy()
    with wp.ScopedCapture(device="cpu") as capture:
        solver.step(start, out, None, None, dt)
    out.particle_q.zero_()
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out.particle_q.numpy(), direct)


def test_worlds_are_never_joined_and_solve_alike():
    scene = scenes.replicate(scenes.stretched_beam(2, 10.0, side=1.0), 3)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    solver, x = _step(model, start, scene.dt, iterations=12, multilevel=True)
    ml = solver.particles.multilevel
    world = model.particle_world.numpy()
    agg = ml.aggs[0]
    for a in range(agg.max() + 1):
        assert np.unique(world[agg == a]).size == 1
    assert ml.world_count == 3
    per_world = x.reshape(3, -1, 3)
    offsets = per_world - per_world[:, :1]
    np.testing.assert_allclose(offsets[1], offsets[0], atol=1.0e-5)
    np.testing.assert_allclose(offsets[2], offsets[0], atol=1.0e-5)


def test_tolerance_stop_with_multilevel(bar):
    model, start, problem, x_star, dt = bar
    solver, x = _step(model, start, dt, iterations=60, multilevel=True, tolerance=1.0e-5, tolerance_residual="sweep")
    used = solver.solve_stats()["iterations"]
    assert used < 60
    assert _error(problem, start, x, x_star) < 1.0e-3


def test_contact_vertices_stay_put_in_a_correction_and_the_drop_stays_sound():
    from newton_vbd.apps import tolerance as study

    scene = scenes.soft_cube_drop()
    model, pipeline, contacts = study.build(scene)
    solver = newton_vbd.SolverVBD(model, iterations=scene.iterations, multilevel=True)
    s0, s1 = scene.initial_state(model), model.state()
    checked = False
    for step in range(24):
        pipeline.collide(s0, contacts)
        particles = solver.particles
        if step >= 9 and not checked:
            particles.initialize(s0, s1, contacts, scene.dt)
            in_contact = particles.contacts.vertex_contacts.numpy() > 0
            if in_contact.any():
                before = s1.particle_q.numpy().copy()
                particles.multilevel.correct(particles, s0, s1, scene.dt, 0)
                np.testing.assert_array_equal(s1.particle_q.numpy()[in_contact], before[in_contact])
                checked = True
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        assert np.all(np.isfinite(q))
        tets = model.tet_indices.numpy()
        e = q[tets[:, 1:]] - q[tets[:, :1]]
        assert np.all(np.linalg.det(e) > 0.0), f"inverted tet at step {step}"
        assert q[:, 2].min() > -0.01
    assert checked


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"multilevel": 1}, "multilevel must be True or False"), ({"multilevel": True, "coarse_levels": 2}, "choose")],
)
def test_bad_multilevel_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        newton_vbd.VBDConfig(**overrides)


def test_a_model_without_tets_or_springs_is_refused():
    scene = scenes.hanging_cloth()
    model = scene.finalize("cpu")
    with pytest.raises(ValueError, match="multilevel coarsens tets and springs"):
        newton_vbd.SolverVBD(model, multilevel=True)
