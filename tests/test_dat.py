"""Divide and Truncate (newton_vbd.dat; Newton's ``rigid_soft_enable_dat``): particle–shape contact
that no particle crosses. Oracle: the closed-form signed distance of every particle centre to the
box or sphere, after every step. Measured numbers are printed (``pytest -s``)."""

import newton
import numpy as np
import pytest
import warp as wp
from graphs import stepping

import newton_vbd

DT = 1.0 / 120.0
RADIUS = 0.01  # [m] particle radius
GAP = 0.05  # [m] CollisionPipeline(soft_contact_gap=...): the detection reach beyond the contact distance
SOFT_KE = 50.0  # [N/m] contact stiffness far too low to stop the cloth: penalty contact alone tunnels
BAND_TOL = 1.0e-6  # [m] the DAT band ε: a particle stays ε beyond its plane, the plane beyond the surface
TUNNELED = -0.05  # [m] without DAT the cloth ends this far inside the shape or deeper


def _box_sdf(q, center, half):
    e = np.abs(q - center) - half
    return np.linalg.norm(np.maximum(e, 0.0), axis=1) + np.minimum(e.max(axis=1), 0.0)


def _cloth(builder, z, vel, pinned=False, res=8, cell=0.05):
    builder.add_cloth_grid(
        pos=wp.vec3(-0.5 * res * cell, -0.5 * res * cell, z),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, vel),
        dim_x=res,
        dim_y=res,
        cell_x=cell,
        cell_y=cell,
        mass=0.01,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=0.0,
        particle_radius=RADIUS,
        fix_left=pinned,
        fix_right=pinned,
        fix_top=pinned,
        fix_bottom=pinned,
    )


def _finalize(builder, ke):
    newton_vbd.color(builder)
    model = builder.finalize()
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = ke, 0.0, 0.0
    return model


def _box_scene(vel=-4.0, ke=SOFT_KE):
    """A cloth thrown at a static box (top face at z = 0.1)."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=ke, kd=0.0, mu=0.0)
    b.add_shape_box(body=-1, xform=wp.transform_identity(), hx=0.5, hy=0.5, hz=0.1, cfg=cfg)
    _cloth(b, 0.2, vel)
    return _finalize(b, ke)


def _solver(model, dat, full_surface=False, matching="disabled", **kw):
    pipeline = newton.CollisionPipeline(
        model, soft_contact_gap=GAP, enable_rigid_soft_full_surface_contact=full_surface, contact_matching=matching
    )
    return newton_vbd.SolverVBD(model, iterations=10, rigid_soft_enable_dat=dat, collision_pipeline=pipeline, **kw)


def _run(model, solver, steps, measure):
    loop = stepping(lambda a, b: solver.step(a, b, None, None, DT), model.state(), model.state())
    worst = np.inf
    for _ in range(steps):
        loop.run()
        worst = min(worst, measure(loop.s0))
    return worst, loop.s0


def _particle_energy(model, state):
    """Kinetic plus gravitational energy [J] of the particles."""
    m = model.particle_mass.numpy()
    v = state.particle_qd.numpy()
    return float(0.5 * (m * (v * v).sum(axis=1)).sum() + 9.81 * (m * state.particle_q.numpy()[:, 2]).sum())


@pytest.mark.parametrize("full_surface", [False, True], ids=["particles", "full_surface"])
def test_cloth_thrown_at_a_static_box_never_crosses_its_surface(full_surface):
    """Particle records, or with full-surface contact also edge and face records (every corner of a
    record is truncated against its plane)."""
    box = lambda s: _box_sdf(s.particle_q.numpy(), np.zeros(3), np.array([0.5, 0.5, 0.1])).min()  # noqa: E731
    model = _box_scene()
    penalty, _ = _run(model, _solver(model, False, full_surface), 60, box)
    truncated, state = _run(model, _solver(model, True, full_surface), 60, box)
    z = state.particle_q.numpy()[:, 2]
    print(f"\nleast signed distance to the box: penalty {penalty:.4f} m, DAT {truncated:.2e} m; rest z {z.mean():.4f}")
    assert penalty < TUNNELED
    assert truncated >= -BAND_TOL
    # It landed (from 0.1 m above the face), not held in the air: every particle within twice the
    # contact distance of the face (penalty rest: 2 mm inside it with full-surface records).
    assert np.isfinite(z).all() and z.max() < 0.1 + 2.0 * RADIUS
    # Truncation only takes motion away: the cloth ends with less energy than it was thrown with.
    assert _particle_energy(model, state) < _particle_energy(model, model.state())


def _sphere_scene(ke=SOFT_KE):
    """A heavy (10 kg) sphere of radius 0.1 m dropped at 4 m/s onto a cloth pinned at its edges."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=ke, kd=0.0, mu=0.0)
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.25), wp.quat_identity()), mass=10.0)
    b.add_shape_sphere(body=body, radius=0.1, cfg=cfg)
    _cloth(b, 0.0, 0.0, pinned=True, res=12)
    model = _finalize(b, ke)
    qd = model.body_qd.numpy()
    qd[0, 2] = -4.0
    model.body_qd.assign(qd)
    return model


def _sphere_distance(state):
    center = state.body_q.numpy()[0, :3]
    return (np.linalg.norm(state.particle_q.numpy() - center, axis=1) - 0.1).min()


def test_heavy_sphere_on_a_pinned_cloth_stays_outside_of_it():
    model = _sphere_scene()
    penalty, _ = _run(model, _solver(model, False), 40, _sphere_distance)
    truncated, state = _run(model, _solver(model, True), 40, _sphere_distance)
    sphere_z = state.body_q.numpy()[0, 2]
    print(f"\nleast distance to the sphere: penalty {penalty:.4f} m, DAT {truncated:.2e} m; sphere z {sphere_z:.3f}")
    assert penalty < TUNNELED
    assert truncated >= -BAND_TOL
    assert np.isfinite(state.body_q.numpy()).all()
    assert sphere_z < 0.25 - 0.05  # it fell onto the cloth (the two sides move; neither is frozen)


def test_dat_changes_nothing_where_no_side_reaches_its_plane():
    """A slow cloth held by a stiff penalty: every truncation is 1, and the trajectory is bitwise
    that of the solver without DAT."""
    model = _box_scene(vel=-0.2, ke=1.0e4)
    runs = [_run(model, _solver(model, dat), 30, lambda s: 0.0)[1].particle_q.numpy() for dat in (False, True)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0][:, 2].min() < 0.1 + RADIUS + 0.005  # it reached the box: contacts and planes were there


def _direct_and_captured_step(model, steps, **options):
    """Two DAT solvers stepped alike for ``steps`` (the same history: the adaptive guess), then one
    more step each: launched directly, and captured into a CPU graph replayed into an output
    overwritten first (NaN particles, identity bodies). Returns (the direct solver, its output, the
    replay's output)."""
    direct, captured = _solver(model, True, **options), _solver(model, True, **options)
    s0 = model.state()
    for _ in range(steps):
        s1 = model.state()
        direct.step(s0, s1, None, None, DT)
        captured.step(s0, model.state(), None, None, DT)
        s0 = s1
    out_direct, out_graph = model.state(), model.state()
    direct.step(s0, out_direct, None, None, DT)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(s0, out_graph, None, None, DT)
    out_graph.particle_q.fill_(np.nan)
    if model.body_count:
        out_graph.body_q.fill_(wp.transform_identity())
    wp.capture_launch(capture.graph)
    return direct, out_direct, out_graph


def test_graph_capture_of_a_dat_step_matches_direct_launch():
    model = _sphere_scene()
    direct, out_direct, out_graph = _direct_and_captured_step(model, 8)  # into contact
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    np.testing.assert_array_equal(out_graph.body_q.numpy(), out_direct.body_q.numpy())
    assert direct.contacts.soft_contact_count.numpy()[0] > 0  # the step had division planes


# ------------------------------------------------------------------ in-step detection renews the reference

G = 9.81  # [m/s²] ModelBuilder's default gravity, along −z
DROP_Z = 1.0  # [m] the particle's start height, 0.9 m above the box's top face (z = 0.1)
DROP_SPEED = 8.0  # [m/s] downwards: 6.7 cm per step, 2.6 times the 2.55 cm budget ½ γ (GAP + RADIUS)


def _drop_scene(z=DROP_Z):
    """A particle (10 g, radius RADIUS) thrown down at DROP_SPEED from height ``z`` onto the static box of
    ``_box_scene``."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=SOFT_KE, kd=0.0, mu=0.0)
    b.add_shape_box(body=-1, xform=wp.transform_identity(), hx=0.5, hy=0.5, hz=0.1, cfg=cfg)
    b.add_particle(wp.vec3(0.0, 0.0, z), wp.vec3(0.0, 0.0, -DROP_SPEED), mass=0.01, radius=RADIUS)
    return _finalize(b, SOFT_KE)


def _budgeted_fall(steps, budget):
    """Closed form (float64) of a free particle whose step displacement is cut to ``budget``: heights
    after each step, x' = x + max(h v − g h², −budget), v' = (x' − x) / h (implicit Euler's free fall
    x' = x + h v − g h², its step solved exactly, then the isotropic truncation along the fall)."""
    z, v, heights = DROP_Z, -DROP_SPEED, []
    for _ in range(steps):
        move = max(DT * v - G * DT * DT, -budget)
        z, v = z + move, move / DT
        heights.append(z)
    return np.array(heights)


@pytest.mark.parametrize(
    ("kind", "intervals"),
    [("PRE_INIT", 1), ("PRE_POST_INIT", 2), ("ITERATIONS", 11)],  # detections per step: ITERATIONS k = 1, 10 its
)
def test_each_in_step_detection_renews_the_motion_budget(kind, intervals):
    """Newton's rule: the reference of the planes and of the budget ½ γ R is reset at every rigid
    detection, so a step moves at most ``intervals`` budgets far from any shape it did not touch.
    Oracle: the closed-form budgeted fall (:func:`_budgeted_fall`) until the particle nears the box;
    with RIGID = ITERATIONS (k = 1) that is the free fall, and the particle then lands on the box
    without crossing into it (every step, the centre's signed distance to the box ≥ −ε)."""
    slot, frequency = newton.solvers.SolverBase.CollisionSlot, newton.solvers.SolverBase.CollisionFrequencyType
    model = _drop_scene()
    solver = _solver(
        model,
        True,
        matching="latest",  # Newton's rule for ITERATIONS
        collision_frequency={slot.RIGID: 1},
        collision_frequency_type={slot.RIGID: frequency[kind]},
    )
    budget = solver.dat.budget
    free = _budgeted_fall(20, np.inf)
    expected = _budgeted_fall(20, intervals * budget)
    s0, s1 = model.state(), model.state()
    heights, distances = [], []
    for _ in range(20 if kind == "ITERATIONS" else 12):
        solver.step(s0, s1, None, None, DT)
        s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        heights.append(q[0, 2])
        distances.append(_box_sdf(q, np.zeros(3), np.array([0.5, 0.5, 0.1]))[0])
    heights = np.array(heights)
    far = expected[: len(heights)] > 0.1 + RADIUS + GAP  # no detection reaches the box over the step
    assert far.sum() >= 10
    np.testing.assert_allclose(heights[far], expected[: len(heights)][far], atol=2.0e-6)
    kept = (DROP_Z - heights[far][-1]) / (DROP_Z - free[: len(heights)][far][-1])
    print(f"\n{kind}: {kept:.4f} of the free fall's displacement kept over {far.sum()} steps; budget {budget:.4f} m")
    if kind == "ITERATIONS":
        assert kept >= 0.9  # it is the free fall (1.0000)
        assert min(distances) >= -BAND_TOL
        assert heights.min() < 0.1 + RADIUS  # it landed (penalty alone: it falls through the box)
    else:
        assert kept < 0.9  # throttled: 1 or 2 budgets per step are less than the fall's 6.7 cm


STEPS_TO_THE_BOX = 2  # from z = 0.3 the third step reaches the box, and its planes cut (t = 0.14)


def test_graph_capture_of_a_dat_step_with_in_step_detection_matches_direct_launch():
    """The re-based reference is copied by kernels only: a captured RIGID = ITERATIONS step with
    DAT in contact replays the direct one bitwise."""
    slot, frequency = newton.solvers.SolverBase.CollisionSlot, newton.solvers.SolverBase.CollisionFrequencyType
    model = _drop_scene(z=0.3)
    schedule = {
        "matching": "latest",
        "collision_frequency": {slot.RIGID: 2},
        "collision_frequency_type": {slot.RIGID: frequency.ITERATIONS},
    }
    direct, out_direct, out_graph = _direct_and_captured_step(model, STEPS_TO_THE_BOX, **schedule)  # planes cut
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    assert direct.contacts.soft_contact_count.numpy()[0] > 0  # the step had division planes
    assert direct.dat.particle_t.numpy()[0] < 1.0  # and they cut


# ------------------------------------------------------------------ certified rigid arcs (dat_certify_rigid)

ARC_OFFSET, ARC_RADIUS = 1.0, 0.01  # [m] a sphere 1 m from its body's COM
ARC_ANGLE = 0.5 * np.pi * 16.0 / 8.5  # [rad] about −y: the sphere's height sin(τ Θ) peaks between samples 8 and 9
ARC_PLANE = 0.998 + ARC_RADIUS  # [m] below the peak (1 + r), above both samples (0.99564 + r)


@wp.kernel
def _arc_truncations(dc: wp.vec3, theta: wp.vec3, plane: float, gamma: float, reach: float, t_out: wp.array[float]):
    X_bs = wp.transform(wp.vec3(ARC_OFFSET, 0.0, 0.0), wp.quat_identity())
    n, c0, com, q0 = wp.vec3(0.0, 0.0, 1.0), wp.vec3(0.0), wp.vec3(0.0), wp.quat_identity()
    scale, kind = wp.vec3(ARC_RADIUS, 0.0, 0.0), int(newton.GeoType.SPHERE)
    t_out[0] = newton_vbd.dat.curved_truncation(n, plane, kind, scale, X_bs, c0, c0, dc, theta, q0, com, gamma)
    t_out[1] = newton_vbd.dat.certified_curved_truncation(
        n, plane, kind, scale, X_bs, c0, c0, dc, theta, q0, com, reach, gamma
    )


def _arc(dc, theta, plane):
    t = wp.zeros(2, dtype=float, device="cpu")
    wp.launch(_arc_truncations, dim=1, inputs=[dc, theta, plane, 0.85, ARC_OFFSET + ARC_RADIUS, t], device="cpu")
    return t.numpy()


def test_certified_rigid_arc_catches_a_crossing_between_samples():
    """A sphere swung on a 1 m arm rises through a plane and back between two of the 16 samples: the
    sampled truncation lets the whole arc through, the certified one stops before it crosses. Oracle,
    closed form: the sphere's highest point over τ ∈ [0, t] is sin(min(t, τ*) Θ) + r, τ* = π / (2 Θ)."""
    sampled, certified = _arc(wp.vec3(0.0), wp.vec3(0.0, -ARC_ANGLE, 0.0), ARC_PLANE)
    highest = lambda t: np.sin(min(t, 0.5 * np.pi / ARC_ANGLE) * ARC_ANGLE) + ARC_RADIUS  # noqa: E731
    print(
        f"\nsampled t {sampled:.4f} (top {highest(sampled):.5f} m), certified t {certified:.4f} "
        f"(top {highest(certified):.5f} m); plane {ARC_PLANE:.5f} m"
    )
    assert sampled == 1.0 and highest(sampled) > ARC_PLANE  # the miss that certification exists for
    assert highest(certified) <= ARC_PLANE
    assert certified > 0.3  # not frozen: most of the way to the crossing (τ = 0.51)
    # A pure translation rises at exactly the bound: certification takes the sampled truncation.
    sampled, certified = _arc(wp.vec3(0.0, 0.0, 0.5), wp.vec3(0.0), 0.2 + ARC_RADIUS)
    assert certified == pytest.approx(sampled, abs=1e-5) and sampled == pytest.approx(0.85 * 0.4, abs=1e-5)
    # From beyond the plane a body may leave only where the bound proves it never rises.
    assert _arc(wp.vec3(0.0, 0.0, -0.5), wp.vec3(0.0), -0.1)[1] == 1.0
    assert _arc(wp.vec3(0.0, 0.0, -0.5), wp.vec3(0.0, -ARC_ANGLE, 0.0), -0.1)[1] == 0.0


def test_interval_arithmetic_keyword_certifies_and_the_sphere_stays_outside():
    """Newton's ``rigid_soft_dat_use_interval_arithmetic=True`` is ``dat_certify_rigid``; the heavy
    sphere dropped on the pinned cloth stays outside with it too (oracle as above)."""
    model = _sphere_scene()
    solver = _solver(model, True, rigid_soft_dat_use_interval_arithmetic=True)
    assert solver.config.dat_certify_rigid
    truncated, state = _run(model, solver, 20, _sphere_distance)
    assert truncated >= -BAND_TOL
    assert state.body_q.numpy()[0, 2] < 0.25 - 0.05


# ------------------------------------------------------------------ validation (Newton's rules)


def test_dat_needs_an_owned_pipeline():
    model = _box_scene()
    with pytest.raises(ValueError, match="requires a solver-owned collision pipeline.*collision_pipeline="):
        newton_vbd.SolverVBD(model, rigid_soft_enable_dat=True)


def test_dat_refuses_an_external_rigid_solver():
    model = _sphere_scene()
    with pytest.raises(ValueError, match="not supported with an external rigid solver"):
        _solver(model, True, integrate_with_external_rigid_solver=True)


def test_dat_refuses_a_disabled_rigid_schedule():
    model = _box_scene()
    frequency = newton.solvers.SolverBase.CollisionFrequencyType
    slot = newton.solvers.SolverBase.CollisionSlot
    solver = _solver(model, True, collision_frequency_type={slot.RIGID: frequency.NONE})
    with pytest.raises(ValueError, match="requires an active rigid collision schedule.*not NONE"):
        solver.step(model.state(), model.state(), None, None, DT)


def test_dat_relaxation_translates_and_is_checked():
    model = _box_scene()
    assert _solver(model, True, dat_conservative_bound_relaxation=0.5).config.dat_relaxation == 0.5
    with pytest.warns(newton.NewtonDeprecationWarning, match="particle_conservative_bound_relaxation is deprecated"):
        solver = _solver(model, True, particle_conservative_bound_relaxation=0.6, dat_conservative_bound_relaxation=0.5)
    assert solver.config.dat_relaxation == 0.6  # the deprecated name wins, as in Newton
    assert solver.dat.budget == pytest.approx(0.5 * 0.6 * (GAP + RADIUS))  # ½ γ R; the box has no margin
    with pytest.raises(ValueError, match=r"dat_conservative_bound_relaxation must be in \(0, 1\)"):
        _solver(model, True, dat_conservative_bound_relaxation=1.0)
