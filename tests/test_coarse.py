"""Coarse levels (VBDConfig.coarse_levels): same answer, descent kept, fixed vertices, worlds, capture."""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import coarse, reference
from newton_vbd.apps import scenes

F32_STEP_ERROR = 1.0e-5
"""Relative position error of a converged float32 step: the float32 floor of the small stretched beam
is 1.9e-6 (fine-only and with coarse levels alike); 5× that leaves room for summation order."""

F32_SPACING = 2.0**-23
"""Relative spacing of float32 numbers."""

ENERGY_NOISE = 1.0e-6
"""Relative float32 noise allowed in a rise of G (the elastic energy is a sum of large terms)."""


@pytest.fixture(scope="module")
def beam():
    """The 8×2×2-cell stretched beam (81 vertices), its start state and float64 step solution."""
    scene = scenes.stretched_beam(cells=2)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    return model, start, problem, reference.solve(problem), scene.dt


def _step(model, start, dt, **config):
    solver = newton_vbd.SolverVBD(model, **config)
    out = model.state()
    solver.step(start, out, None, None, dt)
    return solver, out.particle_q.numpy().astype(np.float64)


def _error(problem, start, x, x_star):
    return reference.position_error(problem, x, start.particle_q.numpy().astype(np.float64), x_star)


def test_converged_step_equals_fine_only_and_reference(beam):
    model, start, problem, solution, dt = beam
    _, fine = _step(model, start, dt, iterations=400)
    solver, multi = _step(model, start, dt, iterations=200, coarse_levels=2)
    assert solver.particles.coarse.dof_counts == [6, 1]
    assert _error(problem, start, multi, solution.x) < F32_STEP_ERROR
    assert _error(problem, start, fine, solution.x) < F32_STEP_ERROR
    assert _error(problem, start, multi, fine) < F32_STEP_ERROR
    # And the levels do their work: at 40 sweeps fine-only is 27x farther (measured 5.9e-2 vs 2.2e-3).
    _, fine_40 = _step(model, start, dt, iterations=40)
    _, multi_40 = _step(model, start, dt, iterations=40, coarse_levels=2)
    assert _error(problem, start, multi_40, solution.x) < 0.1 * _error(problem, start, fine_40, solution.x)


def test_coarse_moves_never_raise_G(beam):
    """Each level's sweep, alone, lowers the float64 G of the iterate (or keeps it)."""
    model, start, problem, solution, dt = beam
    solver = newton_vbd.SolverVBD(model, iterations=1, coarse_levels=2)
    particles, out = solver.particles, model.state()
    particles.initialize(start, out, None, dt)
    g_star = problem.energy(solution.x)
    decreases = []
    for sweep in range(6):
        for index in range(len(particles.coarse.levels)):
            before = problem.energy(out.particle_q.numpy().astype(np.float64))
            particles.coarse.order = [index]
            particles.coarse.sweep(particles, start, out, dt)
            after = problem.energy(out.particle_q.numpy().astype(np.float64))
            assert after <= before + ENERGY_NOISE * abs(before), (sweep, index, before, after)
            decreases.append((before - after) / (before - g_star))
        for color in range(len(particles.color_groups)):  # a fine sweep between, as in the solve
            particles._solve_color(color, start, out, dt)
    assert max(decreases) > 0.05, decreases  # the moves are accepted, not all rejected


def test_G_record_is_monotone_with_coarse_levels(beam):
    model, start, problem, solution, dt = beam
    solver, _ = _step(model, start, dt, iterations=30, coarse_levels=2, track_convergence=True)
    energy = solver.convergence()[:, 0]
    rises = np.diff(energy)
    assert np.all(rises <= ENERGY_NOISE * np.abs(energy[1:])), rises.max()


def test_fixed_vertices_never_move(beam):
    model, start, problem, solution, dt = beam
    solver = newton_vbd.SolverVBD(model, iterations=10, coarse_levels=2)
    fixed = model.particle_mass.numpy() == 0.0
    assert fixed.any()
    for weights in solver.particles.coarse.weights:
        assert weights[np.flatnonzero(fixed)].nnz == 0
    # A vertex fixed after construction (ACTIVE cleared) is held out of coarse moves at run time.
    flags = model.particle_flags.numpy()
    pinned = int(np.argmax(model.particle_q.numpy()[:, 0]))
    flags[pinned] = flags[pinned] & ~int(newton.ParticleFlags.ACTIVE)
    model.particle_flags.assign(flags)
    try:
        out = model.state()
        solver.step(start, out, None, None, dt)
    finally:
        flags[pinned] = flags[pinned] | int(newton.ParticleFlags.ACTIVE)
        model.particle_flags.assign(flags)
    q0, q1 = start.particle_q.numpy(), out.particle_q.numpy()
    np.testing.assert_array_equal(q1[fixed], q0[fixed])
    np.testing.assert_array_equal(q1[pinned], q0[pinned])
    assert np.abs(q1 - q0).max() > 1e-2  # the rest recoils


def test_no_coarse_dof_spans_two_worlds():
    scene = scenes.replicate(scenes.stretched_beam(cells=2), 3)
    model = scene.finalize("cpu")
    space = newton_vbd.SolverVBD(model, iterations=1, coarse_levels=2).particles.coarse
    world = model.particle_world.numpy()
    assert len(np.unique(world)) == 3
    for weights in space.weights:
        by_dof = weights.tocsc()
        for c in range(by_dof.shape[1]):
            rows = by_dof.indices[by_dof.indptr[c] : by_dof.indptr[c + 1]]
            assert len(np.unique(world[rows])) == 1
    assert space.dof_counts == [18, 3]  # each world's 6 + 1 of the single beam


def test_graph_capture_matches_direct_launch(beam):
    model, start, problem, solution, dt = beam
    config = newton_vbd.VBDConfig(iterations=5, coarse_levels=2)
    direct, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
    out_direct, out_graph = model.state(), model.state()
    direct.step(start, out_direct, None, None, dt)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(start, out_graph, None, None, dt)
    out_graph.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())


def test_aggregation_covers_free_vertices_once():
    """Piecewise-constant weights: every free vertex of a connected mesh is in one aggregate."""
    scene = scenes.stretched_beam(cells=2)
    model = scene.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=1, coarse_levels=1, coarse_interpolation="constant")
    weights = solver.particles.coarse.weights[0].toarray()
    free = model.particle_mass.numpy() > 0.0
    np.testing.assert_array_equal(weights[free].sum(axis=1), 1.0)
    np.testing.assert_array_equal(np.count_nonzero(weights[free], axis=1), 1)
    assert coarse.level_order(3, "finest_first") == [0, 1, 2]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"coarse_levels": -1}, "coarse_levels must be an int >= 0"),
        ({"coarse_levels": 1.5}, "coarse_levels must be an int >= 0"),
        ({"coarse_interpolation": "linear"}, "coarse_interpolation must be one of"),
        ({"coarse_interval": 0}, "coarse_interval must be an int >= 1"),
        ({"coarse_interval": True}, "coarse_interval must be an int >= 1"),
    ],
)
def test_bad_coarse_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        newton_vbd.VBDConfig(**overrides)


def test_coarse_interval_sweeps_the_levels_every_kth_iteration(beam):
    """coarse_interval=3: iterations 1–2 are fine sweeps only, the third is followed by the levels,
    and the step reaches the float64 minimizer all the same."""
    model, start, problem, solution, dt = beam
    for iterations in (1, 2):
        _, fine = _step(model, start, dt, iterations=iterations)
        _, every_third = _step(model, start, dt, iterations=iterations, coarse_levels=2, coarse_interval=3)
        np.testing.assert_array_equal(every_third, fine)
    _, fine = _step(model, start, dt, iterations=3)
    _, every_third = _step(model, start, dt, iterations=3, coarse_levels=2, coarse_interval=3)
    _, every = _step(model, start, dt, iterations=3, coarse_levels=2)
    assert not np.array_equal(every_third, fine)
    assert _error(problem, start, every_third, solution.x) < _error(problem, start, fine, solution.x)
    assert not np.array_equal(every_third, every)
    _, converged = _step(model, start, dt, iterations=300, coarse_levels=2, coarse_interval=3)
    assert _error(problem, start, converged, solution.x) < F32_STEP_ERROR


# ------------------------------------------------------------------ with the rest of the solver


def test_chebyshev_and_tolerance_reach_the_same_answer(beam):
    model, start, problem, solution, dt = beam
    _, cheb = _step(model, start, dt, iterations=200, coarse_levels=2, chebyshev_rho=0.9)
    assert _error(problem, start, cheb, solution.x) < F32_STEP_ERROR
    fine = newton_vbd.SolverVBD(model, iterations=400, tolerance=TOLERANCE)
    multi = newton_vbd.SolverVBD(model, iterations=400, tolerance=TOLERANCE, coarse_levels=2)
    for solver in (fine, multi):
        out = model.state()
        solver.step(start, out, None, None, dt)
        assert _error(problem, start, out.particle_q.numpy().astype(np.float64), solution.x) < TOLERANCE_ERROR
    # Measured: 90 fine sweeps, 41 with two levels.
    assert multi.solve_stats()["iterations"] < 0.6 * fine.solve_stats()["iterations"]


def test_adaptive_substeps_with_coarse_levels(beam):
    """A capped tolerance step is redone as substeps, coarse levels and all (h/2, h/4: new blocks)."""
    model, start, problem, solution, dt = beam
    solver = newton_vbd.SolverVBD(model, iterations=8, tolerance=1.0e-3, max_substeps=4, coarse_levels=2)
    out = model.state()
    solver.step(start, out, None, None, dt)
    assert solver.solve_stats()["substeps"] > 1
    q = out.particle_q.numpy()
    fixed = model.particle_mass.numpy() == 0.0
    assert np.isfinite(q).all()
    np.testing.assert_array_equal(q[fixed], start.particle_q.numpy()[fixed])


TOLERANCE = 1.0e-4
TOLERANCE_ERROR = 5.0e-3
"""Position error bound at relative residual 1e-4 on the small stretched beam (measured 2.7e-3 fine-only,
2.0e-3 with two levels: the residual tolerance bounds the error only up to the conditioning)."""


def test_cloth_with_coarse_levels_is_the_float64_minimizer():
    """Triangles and bending: one frame of the hanging cloth converges to the reference, G monotone."""
    scene = scenes.hanging_cloth()
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start, dt = model.state(), 1.0 / 60.0
    problem = reference.StepProblem.from_model(model, start, dt)
    solution = reference.solve(problem)
    solver, x = _step(model, start, dt, iterations=CLOTH_ITERATIONS, coarse_levels=2, track_convergence=True)
    assert len(solver.particles.coarse.levels) == 2
    assert _error(problem, start, x, solution.x) < CLOTH_ERROR
    energy = solver.convergence()[:, 0]
    assert np.all(np.diff(energy) <= ENERGY_NOISE * np.abs(energy[1:]))


CLOTH_ITERATIONS = 100
CLOTH_ERROR = 1.0e-4
"""The hanging cloth's frame after 100 iterations with two levels (measured 4.3e-5, fine-only 4.1e-5:
this soft cloth converges fast either way; the test is of the triangle and bending coarse terms)."""


def test_cloth_in_a_wind_with_coarse_levels_is_the_float64_minimizer():
    """Aerodynamic drag and lift on the coarse levels: a coarse move that translates an element changes
    its drag (unlike an elastic energy's), so none is skipped; the step converges to the reference and
    G (which includes the drag potential) never rises."""
    b = newton.ModelBuilder()
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(1.0, 0.5, -2.0),
        dim_x=8,
        dim_y=8,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-3,
        tri_drag=20.0,
        tri_lift=20.0,
    )
    newton_vbd.color(b)
    model = b.finalize("cpu")
    start, dt = model.state(), 1.0 / 60.0
    problem = reference.StepProblem.from_model(model, start, dt)
    solution = reference.solve(problem)
    solver, x = _step(model, start, dt, iterations=WIND_ITERATIONS, coarse_levels=1, track_convergence=True)
    assert solver.particles.flags.aero
    assert _error(problem, start, x, solution.x) < CLOTH_ERROR
    energy = solver.convergence()[:, 0]
    assert np.all(np.diff(energy) <= ENERGY_NOISE * np.abs(energy[1:]))


WIND_ITERATIONS = 400
"""The thrown cloth's step after 400 iterations with one level: 8.8e-6 of its move off the reference
(measured; fine sweeps alone are 0.19 off: this stiff light cloth needs the coarse level)."""


def test_heavy_chain_springs_with_coarse_levels():
    """Springs, 1:1000 mass ratio (a stress scene): the step is the reference's, G monotone."""
    scene = scenes.heavy_chain()
    model = scene.finalize("cpu")
    start = model.state()
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    solution = reference.solve(problem)
    solver, x = _step(model, start, scene.dt, iterations=100, coarse_levels=2, track_convergence=True)
    energy = solver.convergence()[:, 0]
    # Near the solution a float32 rounding δ of the positions changes G by ½ k δ² per spring (∇G ≈ 0):
    # δ = 2⁻²³ · 3 m at the chain's height, k = 1e8 N/m; twice that per spring as headroom.
    noise = 2.0 * model.spring_count * 0.5 * 1.0e8 * (F32_SPACING * 3.0) ** 2
    assert np.all(np.diff(energy) <= noise), np.diff(energy).max()
    assert _error(problem, start, x, solution.x) < CHAIN_ERROR


CHAIN_ERROR = 3.0e-3
"""The heavy chain after 100 iterations with two levels (measured 9.6e-4; fine-only 100 sweeps: 0.75)."""


def test_contact_vertices_are_held_out_and_the_drop_stays_sound():
    """Soft cube dropped on the ground: coarse moves never move a vertex in contact; no inverted tet,
    no deeper penetration than the fine-only solve."""
    from newton_vbd.apps import tolerance as study

    scene = scenes.soft_cube_drop()
    model, pipeline, contacts = study.build(scene)
    depth = {}
    for levels in (0, 1):
        solver = newton_vbd.SolverVBD(model, iterations=scene.iterations, coarse_levels=levels)
        s0, s1 = scene.initial_state(model), model.state()
        deepest = 0.0
        for step in range(DROP_STEPS):
            pipeline.collide(s0, contacts)
            if levels and step == IMPACT_STEP:
                # One coarse sweep alone from the initial guess: contact vertices stay put.
                particles = solver.particles
                particles.initialize(s0, s1, contacts, scene.dt)
                in_contact = particles.contacts.vertex_contacts.numpy() > 0
                before = s1.particle_q.numpy().copy()
                particles.coarse.sweep(particles, s0, s1, scene.dt)
                after = s1.particle_q.numpy()
                assert in_contact.any() and (~in_contact).any()
                np.testing.assert_array_equal(after[in_contact], before[in_contact])
                assert np.abs(after - before)[~in_contact].max() > 0.0
            solver.step(s0, s1, None, contacts, scene.dt)
            s0, s1 = s1, s0
            q = s0.particle_q.numpy()
            deepest = max(deepest, -float(q[:, 2].min()))
            tets = model.tet_indices.numpy()
            e = q[tets[:, 1:]] - q[tets[:, :1]]
            assert np.all(np.linalg.det(e) > 0.0), f"inverted tet at step {step}"
        depth[levels] = deepest
    assert depth[1] <= depth[0] + PENETRATION_SLACK


DROP_STEPS = 40
IMPACT_STEP = 9  # the cube (0.1 m up, 60 Hz) touches the ground around step 8
PENETRATION_SLACK = 1.0e-4
"""[m] allowed beyond the fine-only penetration: 2 % of the 5 mm particle radius."""


def test_tearing_takes_the_coarse_levels_along():
    """A fully torn cloth falls freely with coarse levels on: torn elements carry no coarse energy either."""
    scene = scenes.hanging_cloth()
    model = scene.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=3, initialization="inertia_acceleration", coarse_levels=1)
    solver.tear(triangles=np.arange(model.tri_count))
    out, dt = model.state(), 1.0 / 600.0
    solver.step(model.state(), out, None, None, dt)
    free = model.particle_mass.numpy() > 0.0
    gravity = model.gravity.numpy()[0]
    expected = model.particle_q.numpy() + np.where(free[:, None], gravity * dt * dt, 0.0)
    np.testing.assert_allclose(out.particle_q.numpy(), expected, atol=1e-6)


def test_tradeoff_draws_a_curve_per_coarse_level_count(tmp_path):
    from newton_vbd.apps import cli, tradeoff

    argv = "tradeoff --scene stretch_release --solvers newton_vbd --iterations 8 --init adaptive --chebyshev off"
    argv = argv.split() + ["--coarse", "0,1", "--converged-iterations", "64", "--min-time", "0.005"]
    assert cli.main(argv + ["--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    rows = tradeoff.read_csv(str(tmp_path / "tradeoff_stretch_release.csv"))
    assert [r["coarse_levels"] for r in rows] == [0, 1]
    assert "coarse=1" in rows[1]["settings"] and "coarse" not in rows[0]["settings"]
    assert rows[1]["error"] < rows[0]["error"]


def test_self_contact_vertices_are_held_out_and_capture_matches():
    """Two cubes about to touch, on the ground, with self-contact: a captured step with coarse levels
    equals the direct one, and a coarse sweep leaves every vertex of a contact pair where it is."""
    builder = newton.ModelBuilder()
    cfg = builder.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    builder.add_ground_plane(cfg=cfg)
    soft = {"density": 1000.0, "k_mu": 1.0e5, "k_lambda": 1.0e5, "k_damp": 1.0e-2}
    scenes.add_soft_cube(builder, (0.0, 0.0, 0.005), 0.1, 2, **soft)
    scenes.add_soft_cube(builder, (0.02, 0.0, 0.109), 0.1, 2, **soft)
    model = builder.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 10.0, 0.5
    config = newton_vbd.VBDConfig(iterations=4, self_contact=True, collision_interval=2, coarse_levels=1)
    direct, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    qd = state.particle_qd.numpy()
    qd[model.particle_count // 2 :, 2] = -0.5
    state.particle_qd.assign(qd)
    pipeline.collide(state, contacts)
    dt = 1.0 / 240.0
    out_direct, out_graph = model.state(), model.state()
    direct.step(state, out_direct, None, contacts, dt)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(state, out_graph, None, contacts, dt)
    out_graph.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    particles = direct.particles
    assert particles.contacts.surface.data.vt_count.numpy().sum() > 0
    particles.initialize(state, out_direct, contacts, dt)
    held = particles.contacts.vertex_contacts.numpy() > 0
    before = out_direct.particle_q.numpy().copy()
    particles.coarse.sweep(particles, state, out_direct, dt)
    after = out_direct.particle_q.numpy()
    np.testing.assert_array_equal(after[held], before[held])
    assert np.abs(after - before)[~held].max() > 0.0


DRAG_SPEED = 3.0  # [m/s] of the fixed face: 5 cm a frame, a third of a cell
DRAG_FRAMES = 60


@pytest.mark.parametrize(
    "config", [{"coarse_levels": 0}, {"coarse_levels": 2}, {"multilevel": True}], ids=["0", "2", "multilevel"]
)
def test_one_iteration_per_frame_drag_keeps_descent(config):
    """The fixed face of the beam dragged fast with one iteration per frame (a stress scene): every
    frame lowers G from its initial guess, no tet inverts, and the beam follows the face (with coarse
    levels and with the multilevel cycle, issue 30 item 5)."""
    scene = scenes.stretched_beam(cells=2, stretch=1.0)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    dt = 1.0 / 60.0
    solver = newton_vbd.SolverVBD(model, iterations=1, track_convergence=True, **config)
    fixed = model.particle_mass.numpy() == 0.0
    tets = model.tet_indices.numpy()
    s0, s1 = model.state(), model.state()
    for _ in range(DRAG_FRAMES):
        q = s0.particle_q.numpy()
        q[fixed, 1] += DRAG_SPEED * dt  # sideways: the beam bends behind its face
        s0.particle_q.assign(q)
        solver.step(s0, s1, None, None, dt)
        s0, s1 = s1, s0
        energy = solver.convergence()[:, 0]
        assert energy[1] <= energy[0] * (1.0 + ENERGY_NOISE), energy
        x = s0.particle_q.numpy()
        assert np.isfinite(x).all()
        e = x[tets[:, 1:]] - x[tets[:, :1]]
        assert np.all(np.linalg.det(e) > 0.0)
    travel = DRAG_SPEED * dt * DRAG_FRAMES
    assert 0.8 * travel < x[~fixed, 1].mean() < travel  # it follows (measured 0.91, 0.93, 0.94), lagging behind


def test_lane_solve_equals_the_serial_solve_on_cpu(beam):
    """The GPU's lane-parallel coarse solve, run on the CPU (one lane per block), moves every vertex
    bitwise as the one-thread-per-DOF solve does; and the lanes' shares of every sum add up to the
    whole (four lanes, each share gathered alone)."""
    model, start, problem, solution, dt = beam
    solver = newton_vbd.SolverVBD(model, iterations=2, coarse_levels=2)
    particles, out = solver.particles, model.state()
    particles.initialize(start, out, None, dt)
    particles.iterate(0, start, out, dt)  # a fine sweep first: an iterate with some of everything
    q, d = out.particle_q.numpy().copy(), particles._d.numpy().copy()  # (CPU arrays: numpy() is a view)
    results = []
    for lanes in (0, coarse.COARSE_LANES):
        out.particle_q.assign(q)
        particles._d.assign(d)
        particles.coarse.sweep(particles, start, out, dt, lanes=lanes)
        results.append(out.particle_q.numpy().copy())
    np.testing.assert_array_equal(results[1], results[0])
    assert not np.array_equal(results[0], q)  # the levels moved it

    out.particle_q.assign(q)
    particles._d.assign(d)
    level = particles.coarse.levels[0]
    dofs = level.support_offsets.shape[0] - 1
    shares = wp.zeros((5, dofs, SHARE_COLUMNS), dtype=float)  # (one lane, lanes 0–3 of 4) × sums
    wp.launch(
        _lane_shares,
        dim=dofs,
        inputs=[level, particles.stage(start, out, dt)],
        outputs=[shares],
    )
    s = shares.numpy()
    assert np.abs(s[0]).max() > 0.0
    np.testing.assert_allclose(s[1:].sum(axis=0), s[0], rtol=1.0e-5, atol=1.0e-6 * np.abs(s[0]).max())


_TETS = next(kind for kind in newton_vbd.energies.KINDS if kind.name == "tets")
_tet_force_hessian, _tet_energy = coarse._sum_terms((_TETS,))
SHARE_COLUMNS = 19  # f (3), H (9), g0, g(u), inertia f (3), inertia scale, held count


@wp.kernel
def _lane_shares(level: newton_vbd.types.CoarseLevel, stage: newton_vbd.types.SweepStage, out: wp.array3d[float]):
    """Row 0: DOF c's sums gathered by one lane; rows 1–4: the shares of lanes 0–3 of 4."""
    c = wp.tid()
    u = wp.vec3(1.0e-3, -2.0e-3, 5.0e-4)
    for row in range(5):
        lane = wp.max(row - 1, 0)
        lanes = wp.where(row == 0, 1, 4)
        f_in, m_in, held = coarse.gather_inertia(c, lane, lanes, level, stage)
        walk = coarse.coarse_walk(c, lane, lanes, held > 0)
        f, h, g0 = _tet_force_hessian(walk, level, stage, wp.vec3(0.0), wp.mat33(0.0), 0.0)
        g = _tet_energy(walk, u, level, stage, 0.0)
        for a in range(3):
            out[row, c, a] = f[a]
            out[row, c, 14 + a] = f_in[a]
            for b in range(3):
                out[row, c, 3 + 3 * a + b] = h[a, b]
        out[row, c, 12] = g0
        out[row, c, 13] = g
        out[row, c, 17] = m_in
        out[row, c, 18] = float(held)
