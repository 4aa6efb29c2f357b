"""Particle–body attachments (Newton's ``add_attachment_particle_body``, :mod:`newton_vbd.energies.attachment`)
against closed forms: a particle hanging from a body point, a body hanging from a pinned particle,
the momentum of a free particle–body pair. Measured numbers are printed (``pytest -s``).

All scenes are bare particles and bodies (no elements, no shapes), so they share one block-solve
specialization (``particles`` with ``attachments``).
"""

import math

import newton
import numpy as np
import pytest
import warp as wp
from graphs import GraphLoop, stepping

import newton_vbd

G = 9.81
MASS = 0.1  # [kg] the hanging particle
K = 100.0  # [N/m] soft attachment: sag m g / k = 9.81 mm
KD = 2.0 * math.sqrt(K * MASS)  # [N·s/m] critical damping: the transient is gone long before the end
DT = 1.0 / 60.0
ANCHOR_TOL = 1.0e-6  # [m] ~8 float32 ulps of a coordinate of 1 m: the sag is exact at rest up to rounding
VELOCITY_TOL = 5.0e-5  # [m/s] (x − xᵗ)/h in float32 at 1 m: one ulp / h = 7e-6 m/s, a few ulps
MULTIPLIER_RTOL = 1.0e-4  # λ = ρ-weighted float32 gap: ρ · ulp(1 m) = 360 N/m · 1.2e-7 m = 4e-5 N of m g = 0.98 N


def _hanging_particle(stiffness: float, kinematic: bool, velocity=(0.0, 0.0, 0.0)):
    """A particle attached at a body point off the body origin, the body rotated 90° about z: kinematic
    (moving with ``velocity``) or dynamic of mass 0 (fixed, as in Newton)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), 0.5 * math.pi)
    body = b.add_body(
        xform=wp.transform((0.2, -0.1, 1.0), rot),
        mass=1.0 if kinematic else 0.0,
        inertia=wp.mat33(np.eye(3) if kinematic else np.zeros((3, 3))),
        lock_inertia=True,
        is_kinematic=kinematic,
    )
    b.body_qd[body] = (*velocity, 0.0, 0.0, 0.0)
    local = (0.1, 0.0, 0.0)  # the anchor in the body frame: world (0.2, 0.0, 1.0) at the start
    p = b.add_particle(pos=(0.2, 0.0, 1.0), vel=velocity, mass=MASS, radius=0.0)
    b.add_attachment_particle_body(p, body, body_point=local, stiffness=stiffness, damping=KD)
    b.color()
    return b.finalize(device="cpu"), local


def _run(model, steps: int, iterations: int, dt: float = DT, **config):
    solver = newton_vbd.SolverVBD(model, iterations=iterations, **config)

    def step(s0, s1):
        s0.clear_forces()
        solver.step(s0, s1, None, None, dt)
        return s1, s0

    loop = GraphLoop(step, model.state(), model.state())
    loop.run(steps)
    return solver, loop.s0


def _anchor(body_q: np.ndarray, local) -> np.ndarray:
    return np.asarray(wp.transform_point(wp.transform(*np.split(body_q, [3])), wp.vec3(*local)))


@pytest.mark.parametrize("kinematic", [False, True], ids=["fixed_body", "kinematic_body"])
@pytest.mark.parametrize("stiffness", [K, math.inf], ids=["soft", "hard"])
def test_hanging_particle_sits_m_g_over_k_below_its_anchor(stiffness, kinematic):
    """At rest (or moving with a kinematic body at constant velocity) a soft attachment hangs m g / k
    below its anchor (step-end pose), exactly: the damping term vanishes at zero gap rate; a hard one
    sits on the anchor with λ = −m g ẑ, the particle's weight on the body."""
    velocity = (0.5, 0.0, 0.25) if kinematic else (0.0, 0.0, 0.0)
    model, local = _hanging_particle(stiffness, kinematic, velocity)
    solver, state = _run(model, steps=60, iterations=10)
    x = state.particle_q.numpy()[0]
    gap = x - _anchor(state.body_q.numpy()[0], local)
    sag = MASS * G / stiffness
    print(f"gap {gap} m, expected (0, 0, {-sag:.6g}); v {state.particle_qd.numpy()[0]}")
    np.testing.assert_allclose(gap, [0.0, 0.0, -sag], atol=ANCHOR_TOL)
    np.testing.assert_allclose(state.particle_qd.numpy()[0], velocity, atol=VELOCITY_TOL)
    multiplier = solver.attachment_multipliers.numpy()[0]
    expected = [0.0, 0.0, -MASS * G] if math.isinf(stiffness) else [0.0, 0.0, 0.0]
    print(f"lambda {multiplier} N")
    np.testing.assert_allclose(multiplier, expected, atol=MULTIPLIER_RTOL * MASS * G)


def test_body_hanging_from_a_pinned_particle_swings_with_the_physical_pendulum_period():
    """A body hanging by a hard attachment at a point L above its COM from a pinned particle (mass 0)
    is a physical pendulum: T = 2π √((I + M L²)/(M g L)) (1 + θ₀²/16)."""
    M, L, I_c, theta0, dt = 2.0, 0.25, 0.02, 0.05, 1.0 / 240.0
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    pivot = np.array([0.0, 0.0, 1.0])
    com = pivot + L * np.array([math.sin(theta0), 0.0, -math.cos(theta0)])
    rot = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), -theta0)  # the body's +z points to the pivot
    body = b.add_body(
        xform=wp.transform(wp.vec3(*com), rot), mass=M, inertia=wp.mat33(np.eye(3) * I_c), lock_inertia=True
    )
    p = b.add_particle(pos=wp.vec3(*pivot), vel=(0.0, 0.0, 0.0), mass=0.0, radius=0.0)
    b.add_attachment_particle_body(p, body, body_point=(0.0, 0.0, L), stiffness=math.inf)
    b.color()
    model = b.finalize(device="cpu")
    solver = newton_vbd.SolverVBD(model, iterations=10)
    loop = stepping(lambda a, b: solver.step(a, b, None, None, dt), model.state(), model.state())
    xs, gaps = [], []
    for _ in range(400):  # 1.67 s: the crossings at T/4 and 5T/4
        loop.run()
        s0 = loop.s0
        q = s0.body_q.numpy()[0]
        xs.append(q[0])
        gaps.append(np.linalg.norm(_anchor(q, (0.0, 0.0, L)) - pivot))
    xs = np.asarray(xs)
    # Downward zero crossings of the COM's x (it starts at x > 0), linearly interpolated: one per period.
    k = np.flatnonzero((xs[:-1] > 0.0) & (xs[1:] <= 0.0))
    crossings = (k + xs[k] / (xs[k] - xs[k + 1])) * dt
    period = float(np.mean(np.diff(crossings)))
    expected = 2.0 * math.pi * math.sqrt((I_c + M * L * L) / (M * G * L)) * (1.0 + theta0**2 / 16.0)
    print(f"period {period:.5f} s, closed form {expected:.5f} s ({period / expected - 1:+.2e})")
    print(f"largest gap {max(gaps):.2e} m")
    assert len(crossings) >= 2
    # Implicit Euler lengthens a period by (ωh)²/3 = 2.0e-4 here (measured +2.3e-4); the interpolated
    # crossings are good to ~1e-5 s.
    assert abs(period / expected - 1.0) < 5.0e-4
    assert max(gaps) < 1.0e-5  # the pinned point stays on the pivot (float32 of the pose at 1 m: ~1e-7)


@pytest.mark.parametrize("stiffness", [50.0, math.inf], ids=["soft", "hard"])
def test_free_pair_conserves_linear_momentum(stiffness):
    """No gravity: a particle and a body attached off the body's COM, thrown at each other. The
    attachment's forces on the two ends are equal and opposite, so the pair's linear momentum stays
    its initial value; the body spins up (the offset carries a torque)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    M, m = 1.0, 0.25
    body = b.add_body(xform=wp.transform_identity(), mass=M, inertia=wp.mat33(np.eye(3) * 0.05))
    b.body_qd[body] = (0.0, -0.4, 0.0, 0.0, 0.0, 0.0)
    p = b.add_particle(pos=(0.3, 0.2, 0.0), vel=(1.0, 0.5, 0.0), mass=m, radius=0.0)
    b.add_attachment_particle_body(p, body, body_point=(0.2, 0.0, 0.0), stiffness=stiffness)
    b.color()
    model = b.finalize(device="cpu")
    momentum0 = m * np.array([1.0, 0.5, 0.0]) + M * np.array([0.0, -0.4, 0.0])
    _solver, state = _run(model, steps=60, iterations=40)
    momentum = m * state.particle_qd.numpy()[0] + M * state.body_qd.numpy()[0, :3]
    spin = state.body_qd.numpy()[0, 3:]
    print(f"momentum {momentum} vs {momentum0} (|Δ| {np.linalg.norm(momentum - momentum0):.2e}); spin {spin}")
    # Velocities are (x − xᵗ)/h of float32 positions of ≲ 1 m: one ulp / h = 7e-6 m/s; 3 of them on 1.25 kg.
    np.testing.assert_allclose(momentum, momentum0, atol=3.0e-5)
    assert abs(spin[2]) > 0.1


def test_light_body_between_a_pin_and_a_heavy_particle_holds():
    """A 0.01 kg body (inertia 1e-6 kg·m²) hangs from a pinned particle and carries a swinging 1 kg
    particle, both hard: ρ of the pairwise masses is the light body's at both attachments, the
    multipliers wind up and the chain diverges (gaps of 3e4 m after 2 s without the penalty growth,
    ``VBDConfig.attachment_penalty_growth = 0``; 7e12 m with Newton's SolverVBD); with it both gaps
    stay under a millimetre (measured 0.27 mm)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    body = b.add_body(
        xform=wp.transform((0.0, 0.0, 0.9), wp.quat_identity()),
        mass=0.01,
        inertia=wp.mat33(np.eye(3) * 1.0e-6),
        lock_inertia=True,
    )
    pin = b.add_particle(pos=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0), mass=0.0, radius=0.0)
    load = b.add_particle(pos=(0.05, 0.0, 0.8), vel=(0.3, 0.0, 0.0), mass=1.0, radius=0.0)
    points = ((0.0, 0.0, 0.1), (0.05, 0.0, -0.1))
    for particle, point in zip((pin, load), points):
        b.add_attachment_particle_body(particle, body, body_point=point, stiffness=math.inf)
    b.color()
    model = b.finalize(device="cpu")
    solver = newton_vbd.SolverVBD(model, iterations=10)
    loop = stepping(lambda a, b: solver.step(a, b, None, None, 1.0 / 120.0), model.state(), model.state())
    worst = 0.0
    for _ in range(240):  # 2 s
        loop.run()
        s0 = loop.s0
        q, x = s0.body_q.numpy()[0], s0.particle_q.numpy()
        worst = max(worst, *(np.linalg.norm(_anchor(q, point) - x[i]) for i, point in enumerate(points)))
    print(f"largest gap {worst:.2e} m, load at {s0.particle_q.numpy()[load]}")
    assert worst < 1.0e-3


def test_tolerance_driven_step_closes_hard_attachments():
    """With ``VBDConfig.tolerance`` the stop test counts a hard attachment's gap (its pending multiplier
    step ρ C): a particle thrown at 1 m/s off a fixed anchor is pulled back onto it, not released after
    the first sweep (which solves the particle against the current λ exactly: an 8 mm gap was left)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    body = b.add_body(xform=wp.transform((0.0, 0.0, 1.0), wp.quat_identity()), mass=0.0)
    p = b.add_particle(pos=(0.0, 0.0, 1.0), vel=(1.0, 0.0, 0.0), mass=MASS, radius=0.0)
    b.add_attachment_particle_body(p, body, stiffness=math.inf)
    b.color()
    model = b.finalize(device="cpu")
    solver = newton_vbd.SolverVBD(model, iterations=20, tolerance=1.0e-3)
    s0, s1 = model.state(), model.state()
    solver.step(s0, s1, None, None, DT)
    gap = np.linalg.norm(s1.particle_q.numpy()[0] - [0.0, 0.0, 1.0])
    print(f"gap {gap:.2e} m after {solver.solve_stats()['iterations']} iterations")
    # Solved: ρ ‖C‖ ≤ 1e-3 of the initial residual ρ h v, so ‖C‖ ≤ 1e-3 h v = 1.7e-5 m.
    assert gap < 1.0e-3 * DT * 1.0


def test_enable_reset_and_validation():
    """``enabled`` is read every step (a disabled hard attachment lets its particle go and forgets λ),
    ``reset`` clears λ per world, another rigid solver raises (taped steps: tests/test_gradients.py,
    tests/test_adjoint_api.py)."""
    template = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    body = template.add_body(mass=0.0)
    particle = template.add_particle(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), mass=MASS, radius=0.0)
    template.add_attachment_particle_body(particle, body, stiffness=math.inf)
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_world(template)
    b.add_world(template, xform=wp.transform((1.0, 0.0, 0.0), wp.quat_identity()))
    b.color()
    model = b.finalize(device="cpu")
    solver, state = _run(model, steps=5, iterations=10)
    lam = solver.attachment_multipliers.numpy()
    np.testing.assert_allclose(lam[:, 2], -MASS * G, rtol=MULTIPLIER_RTOL)
    solver.reset(state, world_mask=wp.array([False, True, False], dtype=wp.bool), flags=0)
    np.testing.assert_array_equal(solver._attachment_particle_body_lambda.numpy(), [lam[0], [0.0, 0.0, 0.0]])

    model.attachment_particle_body_enabled.assign([True, False])
    out = model.state()
    solver.step(state, out, None, None, DT)
    x = out.particle_q.numpy()
    np.testing.assert_allclose(x[0], [0.0, 0.0, 0.0], atol=ANCHOR_TOL)
    assert x[1, 2] == pytest.approx(-G * DT * DT, rel=1.0e-4)  # falls freely from rest
    np.testing.assert_array_equal(solver.attachment_multipliers.numpy()[1], [0.0, 0.0, 0.0])

    with pytest.raises(ValueError, match="integrate both endpoints"):
        newton_vbd.SolverVBD(model, integrate_with_external_rigid_solver=True)


def test_restarted_coupler_pass_repeats_the_first_pass_bitwise():
    """A coupler solving a step again from the same input (Newton's ``iteration_restart``) starts the
    hard attachments from the multipliers the first pass started with, so the passes agree bitwise."""
    model, _local = _hanging_particle(math.inf, kinematic=False)
    solver = newton_vbd.SolverVBD(model, iterations=2)  # few iterations: λ still moves within a step
    solver.coupling_notify_iteration_restarts(True)
    s0, s1 = model.state(), model.state()
    solver.step(s0, s1, None, None, DT)
    s0.assign(s1)
    results = []
    for restart in (False, True, True):
        solver.coupling_notify_input_state_update(s0, newton.StateFlags.PARTICLE_Q, iteration_restart=restart, dt=DT)
        solver.step(s0, s1, None, None, DT)
        results.append((s1.particle_q.numpy().copy(), solver.attachment_multipliers.numpy().copy()))
    assert np.any(results[0][1] != 0.0)  # the particle's weight: restoring λ matters (without it: 3 of 3 differ)
    for x, lam in results[1:]:
        np.testing.assert_array_equal(x, results[0][0])
        np.testing.assert_array_equal(lam, results[0][1])


def test_graph_capture_matches_direct_launch():
    """A step with attachments only launches kernels: replayed from a CPU graph it gives the direct
    step's particles, bodies and multipliers bitwise."""
    model, _local = _hanging_particle(math.inf, kinematic=True, velocity=(0.5, 0.0, 0.0))
    direct, captured = newton_vbd.SolverVBD(model, iterations=4), newton_vbd.SolverVBD(model, iterations=4)
    start, out_direct, out_graph = model.state(), model.state(), model.state()
    direct.step(start, out_direct, None, None, DT)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(start, out_graph, None, None, DT)
    out_graph.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    np.testing.assert_array_equal(out_graph.body_q.numpy(), out_direct.body_q.numpy())
    np.testing.assert_array_equal(captured.attachment_multipliers.numpy(), direct.attachment_multipliers.numpy())
