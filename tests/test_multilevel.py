"""The multilevel accuracy mode (VBDConfig.multilevel): the float64 step, descent, worlds, capture, contacts, and
the rest of the solver with it (issue 30 item 5: substeps, tearing, self-contact, bodies, gradients, Chebyshev)."""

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


def test_chebyshev_on_the_cycle_converges_to_the_float64_minimizer(bar):
    """Chebyshev over multilevel iterations (VBDConfig.chebyshev_rho, documented there: the cycle's
    contraction is far below a sweep's, so ρ ≈ 0.5, not 0.9) still reaches the float64 step."""
    model, start, problem, x_star, dt = bar
    _, x = _step(model, start, dt, iterations=40, multilevel=True, chebyshev_rho=0.5)
    assert _error(problem, start, x, x_star) < F32_STEP_ERROR


def _corrections_never_raise_G(model, start, problem, dt, iterations, torn_tets=None):
    """G (float64) right before and after each coarse correction of a multilevel solve (of a solver
    with ``torn_tets`` torn after a first step, when given: the hierarchy is kept)."""
    solver = newton_vbd.SolverVBD(model, iterations=1, multilevel=True)
    if torn_tets is not None:
        solver.step(start, model.state(), None, None, dt)
        solver.tear(tets=torn_tets)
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
    """Both residuals stop the cycle early; the sweep's (of the iterate each iteration starts from)
    stops later, so at least as accurately (measured: 14 iterations, 3.2e-5 against 15, 1.7e-5; RESULTS.md,
    "Item 5": why "iterate" stays the default)."""
    model, start, problem, x_star, dt = bar
    results = {}
    for residual in ("iterate", "sweep"):
        config = dict(iterations=60, multilevel=True, tolerance=1.0e-5, tolerance_residual=residual)
        solver, x = _step(model, start, dt, **config)
        results[residual] = (solver.solve_stats()["iterations"], _error(problem, start, x, x_star))
        assert results[residual][0] < 60, results
        assert results[residual][1] < 1.0e-3, results
    assert results["sweep"][0] >= results["iterate"][0]
    assert results["sweep"][1] <= results["iterate"][1]


def test_adaptive_substeps_redo_the_step_as_fresh_multilevel_substeps(bar):
    """A step that misses the tolerance is redone as 2, then 4 substeps (max_substeps): each substep
    rebuilds the hierarchy for its h/m, so the kept level is bitwise the step of a fresh solver taking
    those substeps one by one (measured: 4 of 4 iterations at h, 2 × 4 at h/2, 4 × 4 at h/4), and a
    captured step replays it."""
    model, start, problem, x_star, dt = bar
    config = dict(iterations=4, tolerance=1.0e-4, multilevel=True)
    adaptive, out = newton_vbd.SolverVBD(model, max_substeps=4, **config), model.state()
    adaptive.step(start, out, None, None, dt)
    stats = adaptive.solve_stats()
    assert stats["substeps"] == 4 and stats["total_iterations"] == 28, stats
    fresh = newton_vbd.SolverVBD(model, **config)
    a, b, spare = start, model.state(), model.state()
    for j in range(4):
        fresh.step(a, b, None, None, dt / 4)
        a, b = b, (spare if j == 0 else a)  # start is never written
    np.testing.assert_array_equal(a.particle_q.numpy(), out.particle_q.numpy())
    with wp.ScopedCapture(device="cpu") as capture:  # the levels' conditional nodes around the cycles
        adaptive.step(start, out, None, None, dt)
    out.particle_q.zero_()
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(a.particle_q.numpy(), out.particle_q.numpy())


def _cut_bar(model):
    """The tets of the bar's fifth cell layer along x (between its vertex planes 4 and 5): torn, they
    cut the bar in two."""
    q, tets = model.particle_q.numpy(), model.tet_indices.numpy()
    planes = np.unique(q[:, 0])
    centre = q[tets].mean(axis=1)[:, 0]
    cut = np.flatnonzero((centre > planes[4]) & (centre < planes[5]))
    return cut, q[:, 0] <= planes[4] + 0.5 * (planes[5] - planes[4])


def test_a_torn_bar_is_the_float64_minimizer_of_the_torn_energy(bar):
    """Tearing (solver.tear) zeroes the torn tets' materials in the arrays the cycle reads: the Hessian
    (the hierarchy sees a torn tet as no energy), the force and the line search. Torn after the first
    step, the hierarchy is kept and an aggregate spans the cut (its rigid modes move both pieces: still
    a descent direction, line-searched): every correction lowers the torn G, and the step converges to
    the torn bar's float64 minimizer (measured 1.3e-6 at 40 iterations; the untorn one is 0.96 away).
    Torn before the first step, the hierarchy is built again without the torn tets: no aggregate spans
    the cut, and 12 iterations are within 1e-4 (measured 8 / 11 to 1e-3 / 1e-4, 16 / 24 with the spanning
    aggregate)."""
    model, start, problem, x_star, dt = bar
    cut, left = _cut_bar(model)
    untorn = model.tet_materials.numpy().copy()  # (a CPU array's numpy() is a view)
    torn = untorn.copy()
    torn[cut] = 0.0
    model.tet_materials.assign(torn)  # the float64 problem of the torn bar (the solver tears its own copy)
    try:
        torn_problem = reference.StepProblem.from_model(model, start, dt)
    finally:
        model.tet_materials.assign(untorn)
    torn_star = reference.solve(torn_problem).x

    def spans(solver):
        agg = solver.particles.multilevel.aggs[0]
        return any(left[agg == a].any() and not left[agg == a].all() for a in range(agg.max() + 1))

    assert _error(torn_problem, start, x_star, torn_star) > 0.5  # tearing matters
    drops = _corrections_never_raise_G(model, start, torn_problem, dt, 6, torn_tets=cut)
    assert drops[0] > 0.0
    solver, out = newton_vbd.SolverVBD(model, iterations=40, multilevel=True), model.state()
    solver.step(start, out, None, None, dt)
    assert spans(solver)  # the untorn bar's aggregates
    solver.tear(tets=cut)
    assert spans(solver)  # kept after the first step
    solver.step(start, out, None, None, dt)
    assert _error(torn_problem, start, out.particle_q.numpy().astype(np.float64), torn_star) < F32_STEP_ERROR
    # The hierarchy's H is the torn bar's float64 Hessian where nothing is clamped (no torn-tet block in it).
    particles = solver.particles
    H, x = _assembled_hessian(particles, start, out, dt, _unclamped(model, start, torn_problem))
    exact = torn_problem.hessian(x, project=False).toarray()
    assert np.abs(H - exact).max() < 1.0e-5 * np.abs(exact).max()

    early = newton_vbd.SolverVBD(model, iterations=12, multilevel=True)
    early.tear(tets=cut)
    assert not spans(early)
    early.step(start, out, None, None, dt)
    assert _error(torn_problem, start, out.particle_q.numpy().astype(np.float64), torn_star) < 1.0e-4


SOFT_ON_BOX_DRIFT = 2.0e-4
"""[m] The soft cube on the dynamic box after 30 steps of 10 multilevel iterations against the recorded
10 fine sweeps (measured 5.7e-5 m: neither is converged; 4 % of the particle radius)."""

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
    lowest = np.inf
    for step in range(9, DROP_STEPS):  # the soft cube drop's stress criteria (tests/test_coarse.py)
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        assert np.all(np.isfinite(q))
        assert _inverted_tets(model, q) == 0, f"inverted tet at step {step}"
        lowest = min(lowest, float(q[:, 2].min()))
        pipeline.collide(s0, contacts)
    fine = newton_vbd.SolverVBD(model, iterations=scene.iterations)
    s0, s1, fine_lowest = scene.initial_state(model), model.state(), np.inf
    for _ in range(DROP_STEPS):
        pipeline.collide(s0, contacts)
        fine.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
        fine_lowest = min(fine_lowest, float(s0.particle_q.numpy()[:, 2].min()))
    assert lowest >= fine_lowest - PENETRATION_SLACK  # no deeper than fine sweeps (measured 1.900 mm both)


DROP_STEPS = 40
PENETRATION_SLACK = 1.0e-4
"""[m] allowed below the fine-only solve's lowest vertex: 2 % of the 5 mm particle radius (as tests/test_coarse.py)."""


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
    correct, sweep_ = particles.multilevel.correct, particles._sweep
    monkeypatch.setattr(particles.multilevel, "correct", lambda *a: calls.append("c") or correct(*a))
    monkeypatch.setattr(particles, "_sweep", lambda *a, **k: calls.append("s") or sweep_(*a, **k))
    particles.initialize(start, out, None, dt)
    sweep = "s"  # a sweep over every color
    for n in range(2):
        calls.clear()
        particles.iterate(n, start, out, dt)
        assert "".join(calls) == ("c" if n == 0 else "") + sweep + "c" + sweep, n


def test_level1_cg_stops_on_the_device_and_its_skipped_steps_change_nothing(bar, monkeypatch):
    """Level 1's CG stops where rᵀz ≤ tol² r₀ᵀz₀, tested by the kernels themselves: the steps after it
    write nothing (their pᵀAp and rᵀz slots stay 0) and leave e and (Pᵀf)·e bitwise those of a solve
    capped at the steps taken; the capped solve replays bitwise from a captured graph (no host read)."""
    from newton_vbd import multilevel as ml

    model, start, problem, x_star, dt = bar
    monkeypatch.setattr(ml, "COARSEST_DOFS", 24)  # the 81-vertex bar on two levels: a level-1 CG
    monkeypatch.setattr(ml, "LEVEL1_CG_ITERATIONS", 8)
    solver, _ = _step(model, start, dt, iterations=1, multilevel=True)
    h = solver.particles.multilevel
    assert len(h.levels) >= 2 and h.cg_cap == 8
    b = wp.clone(h.rhs)  # the last correction's Pᵀf

    def solve():
        h.scalars.zero_()
        return h._level1_solve(b).numpy().copy(), h.scalars.numpy().copy()

    h.cg_tol2 = 1.0e-2**2
    e, scalars = solve()
    rz, pap = scalars[ml._RZ : h.pap], scalars[h.pap : h.pap + h.cg_cap + 1]
    taken = int(np.count_nonzero(pap))
    assert 2 <= taken <= h.cg_cap, taken  # stopped before the cap's cap + 1 steps
    assert np.all(pap[:taken] > 0.0) and np.all(rz[: taken + 1] != 0.0)
    assert np.all(pap[taken:] == 0.0) and np.all(rz[taken + 1 :] == 0.0)  # the skipped launches wrote nothing
    assert np.all(rz[1:taken] > h.cg_tol2 * rz[0]) and rz[taken] <= h.cg_tol2 * rz[0]
    with wp.ScopedCapture(device="cpu") as capture:
        h._level1_solve(b)
    h.scalars.zero_()
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(h.cg["x"].numpy(), e)
    np.testing.assert_array_equal(h.scalars.numpy(), scalars)

    h.cg_cap, h.cg_tol2 = taken - 1, 0.0  # no stop, as many steps as were taken (the scalars array is longer)
    h.pap = ml._RZ + h.cg_cap + 1
    capped, capped_scalars = solve()
    np.testing.assert_array_equal(capped, e)
    assert capped_scalars[ml._RE] == scalars[ml._RE] != 0.0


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
    assert {"triangles", "bending"} <= {kind.name for kind in ml.assembled}
    exact = problem.hessian(x, project=False).toarray()
    H, _ = _assembled_hessian(particles, rolled, out, scene.dt, x, problem)
    bending = problem.element_hessians(x, "bending")
    assert np.abs(bending).max() > 1.0e-3 * np.abs(exact).max()  # curved: bending is in the comparison
    assert np.abs(H - exact).max() < 1.0e-5 * np.abs(exact).max()
    start = scene.initial_state(model)
    for state, x in ((start, start.particle_q.numpy()), (rolled, _rolled(model, clamped, 0.4))):
        H, _ = _assembled_hessian(particles, state, out, scene.dt, x.astype(np.float64), problem)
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
            + [B._no_blocks, 0.0, -1, 0.0],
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
        inputs += [wp.array(z, dtype=ml.vec6), wp.array(p_old, dtype=ml.vec6), 2, -1, 0.0]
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
    args += [wp.array(v, dtype=ml.vec6) for v in (zt, zc, b)]
    args += [wp.array(inv_diag, dtype=ml.mat66), 0.7, 0, scalars, -1, 0.0]  # no CG gate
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
    inputs += [wp.zeros(1, dtype=wp.float64), -1, 0.0]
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
    H, x = _assembled_hessian(particles, start, out, scene.dt, _unclamped(model, start, problem), problem)
    exact = problem.hessian(x, project=False).toarray()
    assert np.abs(H - exact).max() < 1.0e-5 * np.abs(exact).max()
    H, _ = _assembled_hessian(particles, start, out, scene.dt, start.particle_q.numpy().astype(np.float64), problem)
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1.0e-6 * np.abs(H).max())
    assert np.linalg.eigvalsh(0.5 * (H + H.T)).min() > -1.0e-6 * np.abs(H).max()


def _unclamped(model, start, problem):
    """The bar at F = α^⅓ I (J = α = 1 + μ/λ'): every mode of its ∂²Ψ/∂F² ≥ 0, nothing projected."""
    mu, lam = model.tet_materials.numpy()[0, :2]
    rest = model.particle_q.numpy().astype(np.float64)
    rest[:, 0] /= 1.3  # the model holds the bar stretched; its rest shape is 4×1×1 m
    return rest * (1.0 + mu / (lam + mu)) ** (1.0 / 3.0)


def _assembled_hessian(particles, start, out, dt, x, problem=None):
    """The multilevel hierarchy's fine H rebuilt at x, dense over the free DOFs; and x."""
    ml = particles.multilevel
    problem = problem or reference.StepProblem.from_model(particles.model, start, dt)
    free = np.flatnonzero(np.repeat(problem.free, 3))
    out.particle_q.assign(x.astype(np.float32))
    ml.rebuild(particles, start, out, dt)
    H = np.zeros((3 * ml.n, 3 * ml.n))
    for k, block in enumerate(ml.H.values.numpy()):
        r, c = ml.H.rows[k], ml.H.cols[k]
        H[3 * r : 3 * r + 3, 3 * c : 3 * c + 3] = block
    return H[np.ix_(free, free)], x


def test_soft_cube_on_a_dynamic_box_and_a_body_attachment():
    """The rigid half and the coupling: the golden scene of a soft cube dropped on a dynamic box
    (particle–body contacts, two-way) stays sound with the multilevel cycle and ends within
    SOFT_ON_BOX_DRIFT of the recorded fine-only trajectory; a vertex attached to a dynamic body is
    held out of every correction (its attachment is not in the coarse problem)."""
    import golden
    import newton

    shape = newton.ModelBuilder.ShapeConfig(ke=1.0e5, kd=100.0, mu=0.5)
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=shape)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.1), wp.quat_identity()))
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.1, cfg=shape)
    scenes.add_soft_cube(b, (-0.05, -0.05, 0.21), 0.099, 3, density=500.0, k_mu=2e4, k_lambda=5e4, k_damp=0.0)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd = 1.0e4, 10.0
    solver = newton_vbd.SolverVBD(model, iterations=10, multilevel=True)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    for step in range(30):  # the golden case's steps
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, 1.0 / 120.0)
        s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        assert np.all(np.isfinite(q)) and _inverted_tets(model, q) == 0, step
    recorded = golden.load()[0]
    drift = np.abs(q - recorded["soft_on_dynamic_box/particle_q"]).max()
    print(f"soft cube on a dynamic box, multilevel against the recorded fine solve: {drift:.2e} m")
    assert drift < SOFT_ON_BOX_DRIFT
    box_top = s0.body_q.numpy()[box, 2] + 0.1
    assert box_top < q[:, 2].min() < box_top + 2.0 * 0.005  # resting on the box, a particle radius up

    # A 2×1×1-cell bar hanging by its x = 0 face from a free dynamic body (soft attachments), falling.
    b = newton.ModelBuilder()
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=1,
        dim_z=1,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=1000.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=0.0,
    )
    body = b.add_body(xform=wp.transform((0.0, 0.05, 1.05), wp.quat_identity()), mass=1.0, inertia=wp.mat33(np.eye(3)))
    q = np.array(b.particle_q)
    attached = np.flatnonzero(q[:, 0] < 1e-6)
    for p in attached:
        b.add_attachment_particle_body(int(p), body, body_point=(q[p] - (0.0, 0.05, 1.05)).tolist(), stiffness=1.0e3)
    newton_vbd.color(b)
    model = b.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=4, multilevel=True)
    s0, s1 = model.state(), model.state()
    for _ in range(6):
        solver.step(s0, s1, None, None, 1.0 / 60.0)
        s0, s1 = s1, s0
    particles = solver.particles
    particles.initialize(s0, s1, None, 1.0 / 60.0)
    for color in range(len(particles.color_groups)):
        particles._solve_color(color, s0, s1, 1.0 / 60.0)
    before = s1.particle_q.numpy().copy()
    particles.multilevel.correct(particles, s0, s1, 1.0 / 60.0, 0)
    after = s1.particle_q.numpy()
    held = np.zeros(model.particle_count, dtype=bool)
    held[attached] = True
    np.testing.assert_array_equal(after[held], before[held])
    assert np.abs(after - before)[~held].max() > 0.0
    assert np.all(np.isfinite(after)) and _inverted_tets(model, after) == 0


TRUNCATION_ROUNDING = 1.0e-6
"""[m] What the DAT bound may still change at a sweep's start: float32 rounding (measured 1.5e-8 m; a
correction left unbounded: 7.3e-3 m against the 4.25 mm bound)."""


def test_corrections_hold_redetected_self_contact_and_are_truncated(monkeypatch):
    """Two cubes on the ground, the upper one falling at 5 m/s (2 cm a step) onto the lower one, self-contact
    re-detected every 2nd iteration (between the hierarchy's rebuilds, every 4th): a correction moves no
    vertex of a pair detected since the last rebuild either (multilevel.hold_direction; measured before:
    up to 2.4e-5 m at 2 m/s); and with Newton's DAT bound (self_contact_dat) a correction is truncated as
    every update of the iterate is (ParticleSystem.iterate): a sweep never starts from a state the bound
    would change. A captured first step replays the direct one bitwise."""
    import newton

    builder = newton.ModelBuilder()
    cfg = builder.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    builder.add_ground_plane(cfg=cfg)
    soft = {"density": 1000.0, "k_mu": 1.0e5, "k_lambda": 1.0e5, "k_damp": 1.0e-2}
    scenes.add_soft_cube(builder, (0.0, 0.0, 0.005), 0.1, 2, **soft)
    scenes.add_soft_cube(builder, (0.02, 0.0, 0.109), 0.1, 2, **soft)
    model = builder.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 10.0, 0.5
    config = newton_vbd.VBDConfig(
        iterations=4, self_contact=True, collision_interval=2, self_contact_dat=True, multilevel=True
    )
    solver, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
    particles = solver.particles
    solve, worst = particles._solve_color, [0.0]

    def checked(color, state_in, state_out, dt, **kwargs):
        x, d = state_out.particle_q, particles._d
        saved_x, saved_d = x.numpy().copy(), d.numpy().copy()
        particles.truncation.apply_since_rebase(state_in.particle_q, x, d)
        worst[0] = max(worst[0], float(np.abs(x.numpy() - saved_x).max()))
        x.assign(saved_x)
        d.assign(saved_d)
        return solve(color, state_in, state_out, dt, **kwargs)

    monkeypatch.setattr(particles, "_solve_color", checked)
    correct, held_moves = particles.multilevel.correct, []

    def held_still(system, state_in, state_out, dt, iteration):
        surface = particles.contacts.surface.data
        counts = (surface.vt_count, surface.corner_count, surface.endpoint_count)
        held = np.logical_or.reduce([c.numpy() > 0 for c in counts])
        before = state_out.particle_q.numpy().copy()
        correct(system, state_in, state_out, dt, iteration)
        if held.any():
            held_moves.append((iteration, float(np.abs(state_out.particle_q.numpy() - before)[held].max())))

    monkeypatch.setattr(particles.multilevel, "correct", held_still)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    qd = s0.particle_qd.numpy()
    qd[model.particle_count // 2 :, 2] = -5.0
    s0.particle_qd.assign(qd)
    pipeline.collide(s0, contacts)
    with wp.ScopedCapture(device="cpu") as capture:  # the first step, captured: replays the direct one
        captured.step(s0, s1, None, contacts, 1.0 / 240.0)
    s1.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    replayed = s1.particle_q.numpy().copy()
    for step in range(10):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, 1.0 / 240.0)
        if step == 0:
            np.testing.assert_array_equal(s1.particle_q.numpy(), replayed)
        s0, s1 = s1, s0
    assert particles.contacts.surface.data.vt_count.numpy().sum() > 0  # in contact
    assert np.all(np.isfinite(s0.particle_q.numpy()))
    assert worst[0] < TRUNCATION_ROUNDING
    assert any(iteration % 4 for iteration, _ in held_moves)  # pairs held between rebuilds were seen
    assert max(move for _, move in held_moves) == 0.0, held_moves


@wp.kernel(enable_backward=True)  # the suite compiles without backward (compile_settings.py); the loss needs it
def _loss(q: wp.array[wp.vec3], loss: wp.array[float]):
    i = wp.tid()
    wp.atomic_add(loss, 0, q[i][0] * q[i][0] + q[i][1])


GRADIENT_RTOL = 1.0e-4
"""A taped multilevel step's gradients against the converged fine step's (measured ≤ 1.5e-6 relative)."""


def test_gradients_through_a_multilevel_step_are_the_converged_steps():
    """A step inside wp.Tape runs its forward unrecorded and differentiates the converged step
    implicitly (newton_vbd.adjoint): with multilevel on, dL/dx⁰, dL/dv⁰ and dL/d(materials) are those of
    400 fine sweeps (whose gradients tests/test_gradients.py checks against finite differences)."""
    grads = []
    for config in ({"iterations": 400}, {"iterations": 40, "multilevel": True}):
        scene = scenes.stretched_beam(2, 10.0, side=1.0)
        newton_vbd.color(scene.builder)
        model = scene.builder.finalize(device="cpu", requires_grad=True)
        s0, s1 = model.state(requires_grad=True), model.state(requires_grad=True)
        scene.prepare_state(model, s0)
        solver = newton_vbd.SolverVBD(model, **config)
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        with tape:
            solver.step(s0, s1, None, None, scene.dt)
            wp.launch(_loss, dim=model.particle_count, inputs=[s1.particle_q], outputs=[loss])
        tape.backward(loss)
        grads.append([a.grad.numpy().copy() for a in (s0.particle_q, s0.particle_qd, model.tet_materials)])
    for fine, multi in zip(*grads):
        assert np.abs(fine).max() > 0.0
        np.testing.assert_allclose(multi, fine, rtol=0, atol=GRADIENT_RTOL * np.abs(fine).max())
