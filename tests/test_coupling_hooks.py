"""Newton's coupling surface of SolverVBD (the hooks its coupled solvers call), against closed forms."""

import newton
import numpy as np
import warp as wp

import newton_vbd

RADIUS, DEPTH, DT = 0.05, 0.01, 1.0 / 60.0
HZ = 0.1  # [m] half height of the plate


def _particles_on_plate(count: int, gravity: float = 0.0, plate_speed: float = 0.0):
    """``count`` particles pressing DEPTH into the top of a heavy dynamic plate (moving up at ``plate_speed``)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, gravity))
    plate = b.add_body(mass=1.0e3, inertia=wp.mat33(np.eye(3) * 1.0e3))
    b.add_shape_box(plate, hx=0.5, hy=0.5, hz=HZ, cfg=newton.ModelBuilder.ShapeConfig(kd=0.0, mu=0.0))
    b.body_qd[plate] = (0.0, 0.0, plate_speed, 0.0, 0.0, 0.0)
    for i in range(count):
        b.add_particle(pos=(0.2 * (i - 1), 0.0, HZ + RADIUS - DEPTH), vel=(0.0, 0.0, 0.0), mass=1.0, radius=RADIUS)
    model = b.finalize("cpu")
    model.soft_contact_kd, model.soft_contact_mu = 0.0, 0.0
    return model


def _step(model, solver):
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    pipeline.collide(s0, contacts)
    solver.step(s0, s1, None, contacts, DT)
    return s0, s1, contacts


def test_body_particle_contact_overflow_max_is_newtons_diagnostic():
    """Newton's ``body_particle_contact_overflow_max``: the largest per-body count past its list length
    (``rigid_body_particle_contact_buffer_size``), 0 when none is; ours drops none, so the step is the same."""
    model = _particles_on_plate(3)
    results = []
    for capacity, overflow in ((2, 3), (3, 0)):
        solver = newton_vbd.SolverVBD(model, iterations=2, rigid_body_particle_contact_buffer_size=capacity)
        assert solver.body_particle_contact_overflow_max.numpy().tolist() == [0]  # before any step
        _s0, s1, _contacts = _step(model, solver)
        assert solver.body_particle_contact_counts.numpy().tolist() == [3]
        assert solver.body_particle_contact_overflow_max.numpy().tolist() == [overflow]
        results.append((s1.particle_q.numpy(), s1.body_q.numpy()))
    for a, b in zip(*results, strict=True):
        np.testing.assert_array_equal(a, b)


def test_proxy_particle_harvest_is_the_contact_force_at_the_solved_pose():
    """Newton's proxy-particle harvest: the contact force on a proxy particle from a dynamic body, by the
    force law at ``state_out`` (k_c d n, no damping or friction here), not the particle's momentum change;
    a particle that is not a proxy, or not mapped, gets nothing."""
    model = _particles_on_plate(2, plate_speed=1.0)
    flags = model.particle_flags.numpy()
    flags[0] |= int(newton.ParticleFlags.PROXY)
    model.particle_flags.assign(flags)
    solver = newton_vbd.SolverVBD(model, iterations=4)
    s0, s1, contacts = _step(model, solver)
    out = wp.full(2, wp.vec3(np.nan, np.nan, np.nan), dtype=wp.vec3, device="cpu")
    solver.coupling_harvest_proxy_particle_forces(
        wp.array([1, 0], dtype=int, device="cpu"),  # particle 0 → proxy 1, particle 1 → proxy 0 (not a proxy)
        out,
        particle_qd_before=s0.particle_qd,
        state=s0,
        state_out=s1,
        contacts=contacts,
        dt=DT,
    )
    ke = 0.5 * (model.soft_contact_ke + float(model.shape_material_ke.numpy()[0]))
    top = float(s1.body_q.numpy()[0, 2]) + HZ
    depth = RADIUS + float(model.shape_margin.numpy()[0]) - (float(s1.particle_q.numpy()[0, 2]) - top)
    assert depth > 0.0
    harvested = out.numpy()
    np.testing.assert_allclose(harvested[1], [0.0, 0.0, ke * depth], rtol=1e-4)
    np.testing.assert_array_equal(harvested[0], [0.0, 0.0, 0.0])


def test_restarted_pass_repeats_the_first_pass_bitwise():
    """A coupler that solves a step again from the same input (ADMM's outer loop: Newton's
    ``iteration_restart``) gets the first pass's result: the adaptive guess reads the history the
    step started with, not the one the first pass left."""
    model = _particles_on_plate(3, gravity=-9.81)
    solver = newton_vbd.SolverVBD(model, iterations=2)
    solver.coupling_notify_iteration_restarts(True)
    s0, s1, contacts = _step(model, solver)  # a first step: a velocity history to read
    s0.assign(s1)
    results = []
    for restart in (False, True, True):
        solver.coupling_notify_input_state_update(s0, newton.StateFlags.PARTICLE_Q, iteration_restart=restart, dt=DT)
        solver.step(s0, s1, None, contacts, DT)
        results.append(s1.particle_q.numpy().copy())
    np.testing.assert_array_equal(results[1], results[0])
    np.testing.assert_array_equal(results[2], results[0])


BALL_RADIUS, POKE = 0.1, 0.005  # [m] a sphere whose top pokes POKE through the triangle's plane
TRIANGLE = ((-0.3, -0.2, 0.0), (0.3, -0.2, 0.0), (0.0, 0.3, 0.0))
BALL_XY = (0.02, 0.01)  # [m] under the face, 0.2 m or more from every corner and edge: one face record


def test_proxy_particle_harvest_shares_a_face_record_by_its_barycentric_weights():
    """With full-surface contact a sphere poking through a triangle's face is one face record; the solve
    pushes each corner with its barycentric share b_k of the record's force k_c d n, and so does the
    harvest (Newton's raises NotImplementedError for such contacts). Oracle, closed form at ``state_out``:
    b from the triangle and the sphere's position, n = +z, d = (body z + R) − Σ b_k z_k."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    ball = b.add_body(
        xform=wp.transform((*BALL_XY, POKE - BALL_RADIUS), wp.quat_identity()),
        mass=1.0e3,
        inertia=wp.mat33(np.eye(3) * 1.0e3),
    )
    b.add_shape_sphere(ball, radius=BALL_RADIUS, cfg=newton.ModelBuilder.ShapeConfig(kd=0.0, mu=0.0))
    corners = [b.add_particle(pos=wp.vec3(*p), vel=wp.vec3(0.0), mass=1.0, radius=0.0) for p in TRIANGLE]
    b.add_triangle(*corners)
    newton_vbd.color(b)
    model = b.finalize("cpu")
    model.soft_contact_kd, model.soft_contact_mu = 0.0, 0.0
    model.particle_flags.assign(model.particle_flags.numpy() | int(newton.ParticleFlags.PROXY))
    pipeline = newton.CollisionPipeline(
        model, broad_phase="nxn", soft_contact_gap=0.02, enable_rigid_soft_full_surface_contact=True
    )
    contacts = pipeline.contacts()
    solver = newton_vbd.SolverVBD(model, iterations=4)
    s0, s1 = model.state(), model.state()
    pipeline.collide(s0, contacts)
    assert contacts.soft_contact_count.numpy()[0] == 1 and (contacts.soft_contact_indices.numpy()[0] >= 0).all()
    solver.step(s0, s1, None, contacts, DT)
    out = wp.full(3, wp.vec3(np.nan, np.nan, np.nan), dtype=wp.vec3, device="cpu")
    solver.coupling_harvest_proxy_particle_forces(
        wp.array([2, 0, 1], dtype=int, device="cpu"),
        out,
        particle_qd_before=s0.particle_qd,
        state=s0,
        state_out=s1,
        contacts=contacts,
        dt=DT,
    )
    # The sphere's top, straight above its centre, is the face point Σ b_k x_k with Σ b_k = 1.
    weights = np.linalg.solve(np.vstack([np.array(TRIANGLE)[:, :2].T, np.ones(3)]), [*BALL_XY, 1.0])
    ke = 0.5 * (model.soft_contact_ke + float(model.shape_material_ke.numpy()[0]))
    depth = float(s1.body_q.numpy()[0, 2]) + BALL_RADIUS - weights @ s1.particle_q.numpy()[:, 2]
    assert 0.5 * POKE < depth < POKE  # the face was pushed up, not off
    expected = np.zeros((3, 3))
    expected[[2, 0, 1], 2] = weights * ke * depth
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-4, atol=1e-4 * ke * depth)
