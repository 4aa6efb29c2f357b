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


TRIAL_SUM_NOISE = 3.0e-5
"""Relative (to G) float32 noise of the line search's device sums of per-element energy changes
against the float64 change (measured ≤ 1.3e-5 on the soft cube drop)."""


def _cube_drop_in_contact():
    """The soft cube drop at its first step with ground contacts (step 9), initialized."""
    from newton_vbd.apps import tolerance as study

    scene = scenes.soft_cube_drop()
    model, pipeline, contacts = study.build(scene)
    solver = newton_vbd.SolverVBD(model, iterations=scene.iterations, multilevel=True)
    s0, s1 = scene.initial_state(model), model.state()
    for _ in range(9):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
    pipeline.collide(s0, contacts)
    solver.particles.initialize(s0, s1, contacts, scene.dt)
    return scene, model, pipeline, contacts, solver, s0, s1


def _inverted_tets(model, q):
    tets = model.tet_indices.numpy()
    e = q[tets[:, 1:]] - q[tets[:, :1]]
    return int(np.sum(np.linalg.det(e) <= 0.0))


def test_contact_terms_are_in_the_correction_and_the_drop_stays_sound():
    """Particle–shape contact vertices move in a correction (their contact block in H, force in f,
    energy in the line search: newton_vbd.multilevel_contacts); each correction still never raises
    G (float64, friction's λ lagged at the iterate as the force lags it), its line search's trial
    sums are the float64 change of G, contact energy included, and no correction inverts a tet."""
    from newton_vbd import multilevel as ml

    scene, model, pipeline, contacts, solver, s0, s1 = _cube_drop_in_contact()
    particles, dt = solver.particles, scene.dt
    in_contact = particles.contacts.vertex_contacts.numpy() > 0
    assert in_contact.any()
    shapes = reference.ShapeContacts.from_solver(solver)
    x_prev = s0.particle_q.numpy().astype(np.float64)
    moved = 0.0
    for n in range(6):
        for color in range(len(particles.color_groups)):
            particles._solve_color(color, s0, s1, dt)
        before = s1.particle_q.numpy().astype(np.float64)
        problem = reference.StepProblem.from_model(model, s0, dt, contacts=shapes.lagged(before, x_prev, dt))
        particles.multilevel.correct(particles, s0, s1, dt, n)
        after = s1.particle_q.numpy().astype(np.float64)
        scale = abs(problem.energy(before))
        assert problem.energy_difference(after, before) <= ENERGY_NOISE * scale, n
        assert _inverted_tets(model, after) == 0, n
        moved = max(moved, float(np.abs(after - before)[in_contact].max()))
        # The line search's first trial x + α₀ d against float64: the sum holds the contact energy.
        trial = particles.multilevel.x_trials.numpy()[0].astype(np.float64)
        expected = problem.energy_difference(trial, before)
        contact_part = problem.energy_terms(trial)["contacts"] - problem.energy_terms(before)["contacts"]
        got = particles.multilevel.scalars.numpy()[ml._TRIAL]
        assert abs(got - expected) <= TRIAL_SUM_NOISE * scale, (n, got, expected)
        if n == 0:
            assert abs(contact_part) > 100.0 * TRIAL_SUM_NOISE * scale  # omitting it would fail above
    assert moved > 1.0e-3  # [m]: the first correction moves the contact layer (2.1 mm measured)
    for step in range(9, 24):
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        assert np.all(np.isfinite(q))
        assert _inverted_tets(model, q) == 0, f"inverted tet at step {step}"
        assert q[:, 2].min() > -0.01
        pipeline.collide(s0, contacts)


def test_holding_contacts_out_leaves_them_in_place(monkeypatch):
    """With the contact terms off (multilevel_contacts.SHAPE_CONTACTS_IN_COARSE) the vertices in
    contact are held: a correction moves none of them (rows of P are 0)."""
    from newton_vbd import multilevel_contacts

    monkeypatch.setattr(multilevel_contacts, "SHAPE_CONTACTS_IN_COARSE", False)
    scene, model, pipeline, contacts, solver, s0, s1 = _cube_drop_in_contact()
    particles = solver.particles
    in_contact = particles.contacts.vertex_contacts.numpy() > 0
    before = s1.particle_q.numpy().copy()
    particles.multilevel.correct(particles, s0, s1, scene.dt, 0)
    after = s1.particle_q.numpy()
    np.testing.assert_array_equal(after[in_contact], before[in_contact])
    assert np.abs(after - before).max() > 0.0  # the others moved


def test_a_step_starts_with_a_correction_before_its_first_sweep(bar, monkeypatch):
    """Iteration 0 runs a coarse correction on the initial guess before any sweep (then the cycle),
    later iterations only the cycle's: sweep, correction, sweep (RESULTS.md, the bunny)."""
    model, start, problem, x_star, dt = bar
    solver = newton_vbd.SolverVBD(model, iterations=2, multilevel=True)
    particles, out = solver.particles, model.state()
    calls = []
    correct, solve = particles.multilevel.correct, particles._solve_color
    monkeypatch.setattr(particles.multilevel, "correct", lambda *a: calls.append("c") or correct(*a))
    monkeypatch.setattr(particles, "_solve_color", lambda *a, **k: calls.append("s") or solve(*a, **k))
    particles.initialize(start, out, None, dt)
    sweep = "s" * len(particles.color_groups)
    for n in range(2):
        calls.clear()
        particles.iterate(n, start, out, dt)
        assert "".join(calls) == ("c" if n == 0 else "") + sweep + "c" + sweep, n


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"multilevel": 1}, "multilevel must be True or False"), ({"multilevel": True, "coarse_levels": 2}, "choose")],
)
def test_bad_multilevel_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        newton_vbd.VBDConfig(**overrides)


def test_a_model_without_elements_is_refused():
    import newton

    builder = newton.ModelBuilder()
    for i in range(3):
        builder.add_particle(pos=(float(i), 0.0, 1.0), vel=(0.0, 0.0, 0.0), mass=1.0)
    model = builder.finalize("cpu")
    with pytest.raises(ValueError, match="multilevel coarsens tets, springs, triangles and bending"):
        newton_vbd.SolverVBD(model, multilevel=True)


# ---------------------------------------------------------------------------------------
# Cloth: triangles and bending in H (their pair_hessian blocks), one tiny cloth
# ---------------------------------------------------------------------------------------


def _cloth(cells=4, bump=0.0):
    """Issue 30's stretched cloth (one edge fixed, 10 % in-plane stretch), ``cells`` × ``cells``."""
    scene = scenes.stretched_cloth(cells, bump=bump)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    return scene, model


def _assembled_hessian(ml, particles, x_prev_state, state, x, dt, free):
    """H (dense, free DoFs) assembled at x."""
    state.particle_q.assign(x.astype(np.float32))
    ml.rebuild(particles, x_prev_state, state, dt)
    H = np.zeros((3 * ml.n, 3 * ml.n))
    for k, block in enumerate(ml.H.values.numpy()):
        r, c = ml.H.rows[k], ml.H.cols[k]
        H[3 * r : 3 * r + 3, 3 * c : 3 * c + 3] = block
    return H[np.ix_(free, free)]


def _rolled(model, scale, radius):
    """The cloth's rest grid scaled by ``scale`` and rolled onto a cylinder of ``radius`` about an axis
    along y, isometrically per triangle (neighbours along x a chord of the scaled spacing apart)."""
    rest = model.particle_q.numpy().astype(np.float64)
    xs = np.unique(np.round(rest[:, 0], 9))
    column = np.searchsorted(xs, np.round(rest[:, 0], 9))
    spacing = scale * (xs[1] - xs[0])
    phi = 2.0 * np.arcsin(spacing / (2.0 * radius)) * column
    x = rest.copy()
    x[:, 0] = radius * np.sin(phi)
    x[:, 1] = scale * rest[:, 1]
    x[:, 2] = rest[:, 2] + radius * (1.0 - np.cos(phi))
    return x


@pytest.mark.parametrize("membrane", ["neo_hookean", "stvk"])
def test_cloth_hessian_is_the_float64_hessian_where_nothing_is_clamped(membrane):
    """Triangles and bending in H with their off-diagonal corner blocks. On the rest grid rolled
    isometrically onto a cylinder, scaled where the membrane drops or clamps nothing (Neo-Hookean:
    by α^½, J = α, the area term's stress s = 0; StVK: by 1.1, its stress S ≻ 0), with the bending
    rest angles set to the rolled ones and xᵗ = x (no bending or damping stress: Gauss–Newton is
    exact), H is the float64 Hessian of G, every block. Where terms are dropped or clamped
    (Neo-Hookean rolled at 1.3×, s > 0: its in-plane part of s ∂²J dropped; StVK rolled at 0.9×:
    S ≺ 0) H is still symmetric and PSD, and so at the step's start (flat, 10 % stretch, xᵗ = x),
    where the Neo-Hookean membrane's normal part is exact (s < 0, its coefficient K ≻ 0: H's z rows
    and columns are the float64 Hessian's)."""
    scene, model = _cloth()
    if membrane == "neo_hookean":
        mu, lam = model.tri_materials.numpy()[0, :2]
        clean, clamped = (1.0 + mu / (lam + mu)) ** 0.5, 1.3
    else:
        clean, clamped = 1.1, 0.9
    x = _rolled(model, clean, 0.4)
    rows = model.edge_indices.numpy()
    pair = (rows[:, 0] >= 0) & (rows[:, 1] >= 0)
    angles = model.edge_rest_angle.numpy()
    angles[pair] = reference.dihedral_angle(x[rows[pair]])
    model.edge_rest_angle.assign(angles)
    rolled = model.state()
    rolled.particle_q.assign(x.astype(np.float32))
    solver = newton_vbd.SolverVBD(model, iterations=1, multilevel=True, membrane=membrane)
    particles, out = solver.particles, model.state()
    particles.initialize(rolled, out, None, scene.dt)
    ml = particles.multilevel
    problem = reference.StepProblem.from_model(model, rolled, scene.dt, membrane=membrane)
    free = np.flatnonzero(np.repeat(problem.free, 3))
    assert {"triangles", "bending"} <= {kind.name for kind in ml.assembled}
    exact = problem.hessian(x, project=False).toarray()
    H = _assembled_hessian(ml, particles, rolled, out, x, scene.dt, free)
    bending = problem.element_hessians(x, "bending")
    assert np.abs(bending).max() > 1.0e-3 * np.abs(exact).max()  # curved: bending is in the comparison
    assert np.abs(H - exact).max() < 1.0e-5 * np.abs(exact).max()
    start = scene.initial_state(model)
    for state, x in ((start, start.particle_q.numpy()), (rolled, _rolled(model, clamped, 0.4))):
        H = _assembled_hessian(ml, particles, state, out, x.astype(np.float64), scene.dt, free)
        np.testing.assert_allclose(H, H.T, rtol=0, atol=1.0e-6 * np.abs(H).max())
        assert np.linalg.eigvalsh(0.5 * (H + H.T)).min() > -1.0e-6 * np.abs(H).max()
        exact = reference.StepProblem.from_model(model, state, scene.dt, membrane=membrane).hessian(x, project=False)
        exact = exact.toarray()
        if state is rolled:
            assert np.abs(H - exact).max() > 1.0e-3 * np.abs(H).max()  # something is dropped there
        elif membrane == "neo_hookean":
            z = slice(2, None, 3)
            assert np.abs(H[z, z] - exact[z, z]).max() < 1.0e-5 * np.abs(exact[z, z]).max()


CLOTH_ITERATIONS_TO_1E3 = 20
"""The bumped 8×8 cloth reaches 1e-3 within this many multilevel iterations (measured 3.6e-4 after
20; fine sweeps with Chebyshev 0.9: 3.4e-2 after 20, 3.6e-3 after 40)."""


def test_cloth_step_descends_and_converges_to_the_float64_minimizer():
    """The 8×8 stretched cloth with an out-of-plane bump (5 cm; bending and the membrane's normal
    terms act): every correction lowers G (float64), the step reaches the float64 minimizer."""
    scene, model = _cloth(8, bump=0.05)
    start = scene.initial_state(model)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    x_star = reference.solve(problem).x
    drops = _corrections_never_raise_G(model, start, problem, scene.dt, 8)
    assert drops[0] > 0.0
    _, x = _step(model, start, scene.dt, iterations=60, multilevel=True)
    assert _error(problem, start, x, x_star) < F32_STEP_ERROR
    _, x = _step(model, start, scene.dt, iterations=CLOTH_ITERATIONS_TO_1E3, multilevel=True)
    assert _error(problem, start, x, x_star) < 1.0e-3
    _, fine = _step(model, start, scene.dt, iterations=CLOTH_ITERATIONS_TO_1E3, chebyshev_rho=0.9)
    assert _error(problem, start, fine, x_star) > 1.0e-2


# ---------------------------------------------------------------------------------------
# The GPU-shaped kernels against float64 NumPy, on tiny random systems. ``cpu_blocks``: Warp's
# cooperative CPU fibers, so a block of lanes runs as on a GPU (without it a CPU block is one lane).
# ---------------------------------------------------------------------------------------

F32_ROUNDING = 1.0e-6
"""Relative error of a float32 sum of tens of products against its float64 value."""


@pytest.fixture(params=[False, True], ids=["one_lane", "cpu_blocks"])
def cpu_blocks(request):
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = request.param
    yield request.param
    wp.config.enable_cpu_blocks = previous


def _random_bsr(rng, rows, cols, per_row, symmetric=False):
    from newton_vbd import multilevel as ml

    pairs = {(r, c) for r in range(rows) for c in rng.choice(cols, size=per_row, replace=False)}
    if symmetric:
        pairs |= {(c, r) for r, c in pairs} | {(r, r) for r in range(rows)}
    r, c = np.array(sorted(pairs)).T
    B = ml._Bsr((rows, cols), (6, 6), r, c, "cpu")
    values = rng.standard_normal((B.nnz, 6, 6)).astype(np.float32)
    B.values.assign(values)
    dense = np.zeros((6 * rows, 6 * cols))
    for k in range(B.nnz):
        dense[6 * B.rows[k] : 6 * B.rows[k] + 6, 6 * B.cols[k] : 6 * B.cols[k] + 6] = values[k]
    return B, dense


def test_lane_mat_vec_equals_the_serial_one_and_float64(cpu_blocks):
    """Rows of 10 blocks (lanes: ≥ MV_LANES_MIN_BLOCKS): y = α B x + β y_in, Bᵀ x, and the fused x·y."""
    from newton_vbd import multilevel as ml

    rng = np.random.default_rng(3)
    B, dense = _random_bsr(rng, 12, 12, 10, symmetric=True)
    assert B.lanes(False) and B.lanes(True)
    x = rng.standard_normal((12, 6)).astype(np.float32)
    y_in = rng.standard_normal((12, 6)).astype(np.float32)
    xs, ys_in = wp.array(x, dtype=ml.vec6), wp.array(y_in, dtype=ml.vec6)
    scalars = wp.zeros(2, dtype=wp.float64)
    y, yt = wp.zeros_like(xs), wp.zeros_like(xs)
    B.mv(xs, y, alpha=-1.0, beta=1.0, y_in=ys_in, dot=(1, scalars))
    B.mv(xs, yt, transpose=True)
    expect = -dense @ x.reshape(-1).astype(np.float64) + y_in.reshape(-1)
    scale = np.abs(dense).sum(axis=1).max() * np.abs(x).max()
    np.testing.assert_allclose(y.numpy().reshape(-1), expect, rtol=0, atol=F32_ROUNDING * scale)
    np.testing.assert_allclose(yt.numpy().reshape(-1), dense.T @ x.reshape(-1), rtol=0, atol=F32_ROUNDING * scale)
    products = x.reshape(-1).astype(np.float64) * y.numpy().reshape(-1)  # each row's x·y is a float32 sum
    assert abs(scalars.numpy()[1] - products.sum()) <= F32_ROUNDING * np.abs(products).sum()
    if not cpu_blocks:  # one lane: the lane kernel sums in the serial kernel's order, bitwise
        serial = wp.zeros_like(xs)
        key = (B.dtype, ml.vec6, ml.vec6, False)
        wp.launch(
            ml._mv_kernel(*key, False),
            dim=12,
            inputs=[B._d_offsets, B._d_blocks, B._d_cols, B.values, xs, -1.0, 1.0, ys_in, -1, scalars, 0]
            + [B._no_blocks, 0.0],
            outputs=[serial, serial],
        )
        np.testing.assert_array_equal(serial.numpy(), y.numpy())


def test_lane_galerkin_product_equals_float64(cpu_blocks):
    """Z = Xᵀ Y on its fixed pattern, blocks of ≥ PRODUCT_LANES_MIN_PAIRS pairs on lanes."""
    from newton_vbd import multilevel as ml

    rng = np.random.default_rng(6)
    X, dense_x = _random_bsr(rng, 12, 4, 3)
    Y, dense_y = _random_bsr(rng, 12, 4, 4)
    product = ml._Product(X, Y, transpose_x=True)
    assert product.lanes
    product.run()
    Z = product.z
    dense = np.zeros((6 * Z.shape[0], 6 * Z.shape[1]))
    for k, block in enumerate(Z.values.numpy()):
        dense[6 * Z.rows[k] : 6 * Z.rows[k] + 6, 6 * Z.cols[k] : 6 * Z.cols[k] + 6] = block
    expect = dense_x.T @ dense_y
    np.testing.assert_allclose(dense, expect, rtol=0, atol=F32_ROUNDING * np.abs(dense_x).T.dot(np.abs(dense_y)).max())


def test_cg_direction_and_its_product_in_one_pass_equal_float64(cpu_blocks):
    """p = z + β p_old (β = rz_new / rz_old from the scalars), Ap and p · Ap; the first step p = z."""
    from newton_vbd import multilevel as ml

    rng = np.random.default_rng(7)
    A, dense = _random_bsr(rng, 12, 12, 10, symmetric=True)
    z, p_old = (rng.standard_normal((12, 6)).astype(np.float32) for _ in range(2))
    for first in (1, 0):
        scalars = wp.array(np.array([2.0, 3.0, 0.0]), dtype=wp.float64)  # rz_old, rz_new, pAp
        p, ap = wp.zeros(12, dtype=ml.vec6), wp.zeros(12, dtype=ml.vec6)
        inputs = [A._d_offsets, A._d_blocks, A._d_cols, A.values, scalars, 1, first]
        inputs += [wp.array(z, dtype=ml.vec6), wp.array(p_old, dtype=ml.vec6), 2]
        wp.launch_tiled(
            ml._direction_product_kernel(True), dim=[12], block_dim=ml.MV_LANES, inputs=inputs, outputs=[p, ap]
        )
        expect_p = z.astype(np.float64) if first else z + np.float32(1.5) * p_old
        np.testing.assert_allclose(p.numpy(), expect_p, rtol=0, atol=1e-6)
        expect_ap = dense @ p.numpy().reshape(-1).astype(np.float64)
        scale = np.abs(dense).sum(axis=1).max() * np.abs(expect_p).max()
        np.testing.assert_allclose(ap.numpy().reshape(-1), expect_ap, rtol=0, atol=F32_ROUNDING * scale)
        products = p.numpy().reshape(-1).astype(np.float64) * ap.numpy().reshape(-1)
        assert abs(scalars.numpy()[2] - products.sum()) <= F32_ROUNDING * np.abs(products).sum()


def test_post_smoothing_pass_equals_its_three_steps_in_float64(cpu_blocks):
    """z = z₂ + ω D⁻¹ (b − A z₂), z₂ = zt + P z_c with P one block a row, and the fused b · z."""
    from newton_vbd import multilevel as ml

    rng = np.random.default_rng(4)
    m, mc = 12, 3
    A, dense = _random_bsr(rng, m, m, 10, symmetric=True)
    parent = rng.integers(0, mc, size=m)
    P = ml._Bsr((m, mc), (6, 6), np.arange(m), parent, "cpu")
    p_blocks = rng.standard_normal((m, 6, 6)).astype(np.float32)
    P.values.assign(p_blocks)
    inv_diag = rng.standard_normal((m, 6, 6)).astype(np.float32)
    zt, zc, b = (rng.standard_normal((k, 6)).astype(np.float32) for k in (m, mc, m))
    scalars = wp.zeros(1, dtype=wp.float64)
    z = wp.zeros(m, dtype=ml.vec6)
    args = [A._d_offsets, A._d_blocks, A._d_cols, A.values, P.values, wp.array(parent.astype(np.int32))]
    args += [wp.array(v, dtype=ml.vec6) for v in (zt, zc, b)] + [wp.array(inv_diag, dtype=ml.mat66), 0.7, 0, scalars]
    wp.launch_tiled(ml._post_smooth_kernel(True), dim=[m], block_dim=ml.MV_LANES, inputs=args, outputs=[z])
    z2 = zt.astype(np.float64) + np.einsum("kij,kj->ki", p_blocks, zc[parent])
    r = b.reshape(-1) - dense @ z2.reshape(-1)
    expect = z2 + 0.7 * np.einsum("kij,kj->ki", inv_diag, r.reshape(m, 6))
    scale = np.abs(expect).max() * 10.0
    np.testing.assert_allclose(z.numpy(), expect, rtol=0, atol=F32_ROUNDING * scale)
    products = b.reshape(-1).astype(np.float64) * z.numpy().reshape(-1)
    assert abs(scalars.numpy()[0] - products.sum()) <= F32_ROUNDING * np.abs(products).sum()


def _coarsest_inverse_and_solve(blocks, sizes, b):
    from newton_vbd import multilevel as ml

    offsets = np.array([0, sizes[0] ** 2], np.int32)
    dense = wp.array(np.concatenate([a.reshape(-1) for a in blocks]), dtype=wp.float64)
    world_offset, world_size = wp.array(offsets), wp.array(np.array(sizes, np.int32))
    wp.launch_tiled(ml.invert_worlds, dim=[2], block_dim=ml.COARSEST_LANES, inputs=[world_offset, world_size, dense])
    # nodes 0–1 world 0, nodes 2–4 world 1; the dense order of world 1 lists its nodes as 4, 2, 3
    world_nodes = np.array([1, 0, 4, 2, 3], np.int32)
    node_local = np.empty(5, np.int32)
    node_local[world_nodes[:2]] = [0, 1]
    node_local[world_nodes[2:]] = [0, 1, 2]
    z = wp.zeros(5, dtype=ml.vec6)
    inputs = [world_offset, world_size, wp.array(np.array([0, 2, 5], np.int32)), wp.array(world_nodes)]
    inputs += [wp.array(np.array([0, 0, 1, 1, 1], np.int32)), wp.array(node_local), dense, wp.array(b, dtype=ml.vec6)]
    wp.launch_tiled(ml.coarsest_solve, dim=[5], block_dim=ml.COARSEST_LANES, inputs=inputs, outputs=[z])
    inverses = dense.numpy()
    return [inverses[o : o + n * n].reshape(n, n) for o, n in zip(offsets, sizes)], z.numpy(), world_nodes


def test_coarsest_inverse_and_solve_per_world_equal_numpy():
    """Two worlds of 2 and 3 nodes (12 and 18 DOFs), each SPD block inverted in place by
    Gauss–Jordan (with the relative REGULARIZATION shift) and applied to b node by node; the lanes
    of a block (CPU fibers) update every entry as one lane does, so the two are bitwise equal (a
    lane reading an entry before its barrier would show here)."""
    from newton_vbd import multilevel as ml

    rng = np.random.default_rng(5)
    sizes = [12, 18]
    blocks = []
    for n in sizes:
        X = rng.standard_normal((n, n))
        blocks.append(X @ X.T + 0.1 * np.eye(n))
    b = rng.standard_normal((5, 6)).astype(np.float32)
    previous = wp.config.enable_cpu_blocks
    try:
        wp.config.enable_cpu_blocks = False
        one = _coarsest_inverse_and_solve(blocks, sizes, b)
        wp.config.enable_cpu_blocks = True
        lanes = _coarsest_inverse_and_solve(blocks, sizes, b)
    finally:
        wp.config.enable_cpu_blocks = previous
    for a, c in zip(one[0], lanes[0]):
        np.testing.assert_array_equal(a, c)
    np.testing.assert_allclose(lanes[1], one[1], rtol=1e-6, atol=1e-6 * np.abs(one[1]).max())  # the tile sum's order
    shifted = [a + (ml.REGULARIZATION * np.trace(a) / a.shape[0] + 1e-30) * np.eye(a.shape[0]) for a in blocks]
    for a, inverse in zip(shifted, one[0]):
        exact = np.linalg.inv(a)
        assert np.abs(inverse - exact).max() <= 1e-13 * np.linalg.cond(a) * np.abs(exact).max()
    world_nodes = one[2]
    for w, nodes in ((0, world_nodes[:2]), (1, world_nodes[2:])):
        expect = np.linalg.solve(shifted[w], b[nodes].reshape(-1).astype(np.float64)).reshape(-1, 6)
        np.testing.assert_allclose(one[1][nodes], expect, rtol=0, atol=1e-6 * np.abs(expect).max())


def test_assembled_hessian_is_the_float64_hessian_where_nothing_is_clamped():
    """At F = α^⅓ I (J = α: the ∂²J/∂F² term vanishes, every mode of ∂²Ψ/∂F² is ≥ 0) the projected
    Hessian is the exact one: H against the reference's float64 Hessian of G; at the bar's 30 %
    stretch (modes clamped) H is still symmetric and PSD."""
    scene = scenes.stretched_beam(2, 10.0, side=1.0)
    newton_vbd.color(scene.builder)
    model = scene.finalize("cpu")
    start = scene.initial_state(model)
    solver = newton_vbd.SolverVBD(model, iterations=1, multilevel=True)
    particles, out = solver.particles, model.state()
    particles.initialize(start, out, None, scene.dt)
    problem = reference.StepProblem.from_model(model, start, scene.dt)
    ml = particles.multilevel
    mu, lam = model.tet_materials.numpy()[0, :2]
    rest = model.particle_q.numpy().astype(np.float64)
    rest[:, 0] /= 1.3  # the model holds the bar stretched; its rest shape is 4×1×1 m
    free = np.flatnonzero(np.repeat(problem.free, 3))

    def assembled(x):
        out.particle_q.assign(x.astype(np.float32))
        ml.rebuild(particles, start, out, scene.dt)
        H = np.zeros((3 * ml.n, 3 * ml.n))
        for k, block in enumerate(ml.H.values.numpy()):
            r, c = ml.H.rows[k], ml.H.cols[k]
            H[3 * r : 3 * r + 3, 3 * c : 3 * c + 3] = block
        return H[np.ix_(free, free)]

    x = rest * (1.0 + mu / (lam + mu)) ** (1.0 / 3.0)
    exact = problem.hessian(x, project=False).toarray()
    H = assembled(x)
    assert np.abs(H - exact).max() < 1.0e-5 * np.abs(exact).max()
    H = assembled(start.particle_q.numpy().astype(np.float64))
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1.0e-6 * np.abs(H).max())
    assert np.linalg.eigvalsh(0.5 * (H + H.T)).min() > -1.0e-6 * np.abs(H).max()
