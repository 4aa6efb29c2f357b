"""The 6-DoF rigid-body variant (newton_vbd.rigid.system): closed-form physics, contact scenes, joints,
coloring, soft–rigid coupling hook, initial guesses, validation and graph capture.

Scenes run at 60 Hz frames with a few substeps, collision detection once per frame with
Newton's CollisionPipeline, and the rigid phases driven by ``RigidSystem.step``.
"""

import math
import time

import newton
import numpy as np
import pytest
import warp as wp
from graphs import GraphLoop

from newton_vbd.apps import scenes
from newton_vbd.config import RigidConfig, VBDConfig
from newton_vbd.coupling import body_add_point_force
from newton_vbd.rigid.coloring import UNSOLVED
from newton_vbd.rigid.system import RigidSystem
from newton_vbd.types import BodyCoupling

FPS = 60
G = 9.81
BOX = 0.1  # [m] half extent of the test boxes
CONTACT_KE = 1.0e5  # [N/m] per contact point: ~1 mm penetration under a 5-box stack of 8 kg boxes
SHAPE = newton.ModelBuilder.ShapeConfig(ke=CONTACT_KE, kd=100.0, mu=0.5)


def _simulate(model, system, seconds, substeps=2, iterations=10, state=None, collide=True, on_frame=None):
    """Run ``seconds`` of 60 Hz frames, replayed from CPU graphs (``graphs.GraphLoop``); returns (body_q
    per frame (frames, n, 7), final state, wall time)."""
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    dt = 1.0 / FPS / substeps

    def frame_unit(s0, s1):
        if collide:
            pipeline.collide(s0, contacts)
        for _ in range(substeps):
            system.step(s0, s1, contacts, dt, iterations)
            s0, s1 = s1, s0
        return s0, s1

    loop = GraphLoop(frame_unit, state if state is not None else model.state(), model.state())
    frames = []
    start = time.perf_counter()
    for frame in range(int(round(seconds * FPS))):
        loop.run()
        frames.append(loop.s0.body_q.numpy().copy())
        if on_frame is not None:
            on_frame(frame, loop.s0)
    return np.array(frames), loop.s0, time.perf_counter() - start


def _box_scene(positions, rotations=None, half=BOX):
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=SHAPE)
    for k, p in enumerate(positions):
        q = rotations[k] if rotations is not None else wp.quat_identity()
        body = b.add_body(xform=wp.transform(wp.vec3(*p), q))
        b.add_shape_box(body, hx=half, hy=half, hz=half, cfg=SHAPE)
    return b.finalize("cpu")


def _rotation_matrix(q):
    return np.array(wp.quat_to_matrix(wp.quat(*q))).reshape(3, 3)


def _world_points(poses, local):
    """World position of the body-frame point ``local`` for each pose (x, y, z, qx, qy, qz, qw)."""
    R = np.array([_rotation_matrix(pose[3:]) for pose in poses])
    return poses[:, :3] + R @ np.asarray(local, dtype=np.float64)


def _angle(q_a, q_b):
    """Rotation angle [rad] between two quaternions (x, y, z, w)."""
    return 2.0 * np.arccos(min(1.0, abs(float(np.dot(q_a, q_b)))))


def _assert_proper_coloring(system):
    """No contact or joint edge joins two bodies of one parallel color."""
    color = system.coloring.color.numpy()
    edges = system.coloring.edges.numpy()
    edges = edges[edges[:, 0] >= 0]
    serial = system.coloring.serial
    assert (color[system.bodies.solved.numpy() == 0] == UNSOLVED).all()
    same = (color[edges[:, 0]] == color[edges[:, 1]]) & (color[edges[:, 0]] != serial)
    assert not same.any(), edges[same]
    return len(edges)


# ------------------------------------------------------------------ free body


ANGULAR_MOMENTUM_TOLERANCE = 0.01  # the bound: 1 % over 1 s


def test_free_spin_keeps_angular_momentum(record_property):
    """An asymmetric body tumbling in zero gravity (ω off every principal axis) keeps L = I ω over 1 s."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()))
    b.add_shape_box(body, hx=0.3, hy=0.1, hz=0.05)
    model = b.finalize("cpu")
    state = model.state()
    state.body_qd.assign(np.array([[0.1, 0.0, 0.0, 1.0, 2.0, 3.0]], np.float32))
    inertia = model.body_inertia.numpy()[0].astype(np.float64)

    def momentum(s):
        R = _rotation_matrix(s.body_q.numpy()[0, 3:])
        return R @ inertia @ R.T @ s.body_qd.numpy()[0, 3:]

    L0 = momentum(state)
    system = RigidSystem(model)
    trajectory, final, _ = _simulate(model, system, 1.0, substeps=1, iterations=5, state=state, collide=False)
    drift = np.linalg.norm(momentum(final) - L0) / np.linalg.norm(L0)
    record_property("angular_momentum_drift", drift)
    print(f"free spin: |ΔL|/|L| = {drift:.2e} over 1 s")
    assert drift < ANGULAR_MOMENTUM_TOLERANCE
    # It did tumble (not a spin about a fixed axis), and drifts at its linear velocity.
    assert _angle(trajectory[0, 0, 3:], trajectory[-1, 0, 3:]) > 1.0
    np.testing.assert_allclose(final.body_q.numpy()[0, :3], [0.1, 0.0, 1.0], atol=1e-5)


# ------------------------------------------------------------------ contacts and friction


REST_JITTER = 1.0e-6  # [m] peak-to-peak height after settling; float32 spacing at 0.1 m is ~1e-8
REST_DRIFT = 1.0e-6  # [m] horizontal drift over 2 s: no tangential load, so friction must not creep
REST_ROTATION = 1.0e-5  # [rad] orientation change over 2 s


def test_box_rests_without_drift_or_jitter(record_property):
    """A box resting on the ground stays put for 2 s; it sinks to the penalty equilibrium mg/(4 k_e)."""
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=SHAPE)
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.07), wp.quat_from_axis_angle(wp.vec3(0, 0, 1), 0.3)))
    b.add_shape_box(body, hx=BOX, hy=0.5 * BOX, hz=0.7 * BOX, cfg=SHAPE)
    model = b.finalize("cpu")
    system = RigidSystem(model)
    q, _, wall = _simulate(model, system, 2.0)
    settled = q[FPS // 2 :, 0]
    jitter = settled[:, 2].max() - settled[:, 2].min()
    drift = np.abs(q[-1, 0, :2] - q[0, 0, :2]).max()
    rotation = _angle(q[0, 0, 3:], q[-1, 0, 3:])
    penetration = 0.07 - q[-1, 0, 2]
    expected = model.body_mass.numpy()[0] * G / (4 * CONTACT_KE)
    for name, value in (("jitter_m", jitter), ("drift_m", drift), ("rotation_rad", rotation)):
        record_property(name, value)
    print(
        f"resting box: jitter {jitter:.1e} m, drift {drift:.1e} m, rotation {rotation:.1e} rad, "
        f"penetration {penetration:.3e} m (mg/4k = {expected:.3e}), {wall:.1f} s"
    )
    assert jitter < REST_JITTER and drift < REST_DRIFT and rotation < REST_ROTATION
    assert penetration == pytest.approx(expected, rel=0.01)


MU = 0.5
INCLINE_ACCELERATION_TOLERANCE = 0.10  # the bound: 10 % of g(sin θ − μ cos θ)


def _incline(theta_deg):
    """A box on the ground under gravity tilted by θ: an incline of angle θ seen in its own frame."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=CONTACT_KE, kd=100.0, mu=MU)
    b.add_ground_plane(cfg=cfg)
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, BOX), wp.quat_identity()))
    b.add_shape_box(body, hx=BOX, hy=BOX, hz=BOX, cfg=cfg)
    model = b.finalize("cpu")
    theta = np.radians(theta_deg)
    model.gravity.assign(np.array([[G * np.sin(theta), 0.0, -G * np.cos(theta)]], np.float32))
    return model, theta


@pytest.mark.parametrize("theta_deg", [15.0, 20.0])
def test_incline_sticks_below_friction_angle(theta_deg, record_property):
    """Below atan μ = 26.6° the box holds; smoothed friction lets it creep at most at ε_v."""
    model, _ = _incline(theta_deg)
    q, _, _ = _simulate(model, RigidSystem(model), 1.5)
    slip = q[-1, 0, 0] - q[0, 0, 0]
    record_property("slip_m", slip)
    print(f"incline {theta_deg}°: slip {slip:.2e} m in 1.5 s (bound ε_v t = {VBDConfig.friction_epsilon * 1.5:.1e} m)")
    assert 0.0 <= slip < VBDConfig.friction_epsilon * 1.5


@pytest.mark.parametrize("theta_deg", [40.0, 60.0])
def test_incline_slides_with_coulomb_acceleration(theta_deg, record_property):
    """Above the friction angle the box slides with a = g (sin θ − μ cos θ)."""
    model, theta = _incline(theta_deg)
    q, _, _ = _simulate(model, RigidSystem(model), 1.0)
    t = np.arange(1, len(q) + 1) / FPS
    fit = t > 0.25  # after the contact has settled
    basis = np.stack([np.ones(fit.sum()), t[fit], 0.5 * t[fit] ** 2], axis=1)
    acceleration = np.linalg.lstsq(basis, q[fit, 0, 0], rcond=None)[0][2]
    expected = G * (np.sin(theta) - MU * np.cos(theta))
    record_property("acceleration_relative_error", acceleration / expected - 1)
    print(f"incline {theta_deg}°: a = {acceleration:.4f} m/s², expected {expected:.4f}")
    assert acceleration == pytest.approx(expected, rel=INCLINE_ACCELERATION_TOLERANCE)


STACK_SHIFT = 0.1 * BOX  # [m] how far a box may move on the one below; toppling moves it by ~BOX


def test_stack_of_five_boxes_stands(record_property):
    """Five boxes, stacked with small random offsets and yaws, stand for 5 s."""
    rng = np.random.default_rng(0)
    positions = [(rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), BOX + 2 * BOX * k + 0.002 * k) for k in range(5)]
    rotations = [wp.quat_from_axis_angle(wp.vec3(0, 0, 1), float(rng.uniform(-0.2, 0.2))) for _ in range(5)]
    model = _box_scene(positions, rotations)
    system = RigidSystem(model)
    q, _, wall = _simulate(model, system, 5.0)
    final = q[-1]
    offsets = np.linalg.norm(np.diff(final[:, :2], axis=0), axis=1)
    initial_offsets = np.linalg.norm(np.diff(q[0][:, :2], axis=0), axis=1)
    report = system.color_report()
    record_property("colors", report["max_colors"])
    print(
        f"stack: heights {final[:, 2].round(4)}, max offset change {np.abs(offsets - initial_offsets).max():.1e} m, "
        f"colors {report}, {wall:.1f} s"
    )
    assert np.isfinite(q).all()
    assert (np.abs(final[:, 2] - (BOX + 2 * BOX * np.arange(5))) < 0.01).all()
    assert (np.abs(offsets - initial_offsets) < STACK_SHIFT).all()
    assert report["max_serial"] == 0


REST_SPEED = 0.01  # [m/s] "at rest": 10 ε_v, where ε_v bounds the creep of smoothed static friction
REST_SPIN = 0.1  # [rad/s] likewise for 12 cm boxes: 0.1 rad/s × 6 cm = 6 mm/s at a corner


def _container_scene(count=20, seed=0):
    rng = np.random.default_rng(seed)
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=SHAPE)
    half, wall, height = 0.35, 0.02, 0.3
    for x, y, hx, hy in (
        (half + wall, 0, wall, half + 2 * wall),
        (-half - wall, 0, wall, half + 2 * wall),
        (0, half + wall, half, wall),
        (0, -half - wall, half, wall),
    ):
        b.add_shape_box(
            -1, xform=wp.transform(wp.vec3(x, y, height), wp.quat_identity()), hx=hx, hy=hy, hz=height, cfg=SHAPE
        )
    size = 0.06
    for k in range(count):
        layer, i, j = k // 9, (k % 9) // 3, k % 3
        axis = rng.normal(size=3)
        rot = wp.quat_from_axis_angle(wp.vec3(*(axis / np.linalg.norm(axis))), float(rng.uniform(0, np.pi)))
        pos = wp.vec3(
            -0.2 + 0.2 * i + rng.uniform(-0.03, 0.03), -0.2 + 0.2 * j + rng.uniform(-0.03, 0.03), 0.15 + 0.18 * layer
        )
        body = b.add_body(xform=wp.transform(pos, rot))
        b.add_shape_box(body, hx=size, hy=size, hz=size, cfg=SHAPE)
    return b.finalize("cpu"), half


@pytest.mark.parametrize("max_colors", [16, 2])
def test_twenty_boxes_in_container_come_to_rest(max_colors, record_property):
    """20 tumbling boxes dropped into a box come to rest inside it; the per-step coloring is proper.

    With ``max_colors=2`` most bodies fall into the serial color, which must give a valid result too.
    """
    model, half = _container_scene()
    system = RigidSystem(model, RigidConfig(max_colors=max_colors))
    edge_counts = []
    q, final, wall = _simulate(
        model, system, 3.0, on_frame=lambda frame, state: edge_counts.append(_assert_proper_coloring(system))
    )
    qd = final.body_qd.numpy()
    report = system.color_report()
    record_property("max_colors_used", report["max_colors"])
    record_property("max_serial_bodies", report["max_serial"])
    print(
        f"container (max_colors={max_colors}): max speed {np.abs(qd[:, :3]).max():.1e} m/s, "
        f"max spin {np.abs(qd[:, 3:]).max():.1e} rad/s, colors {report}, "
        f"graph edges up to {max(edge_counts)}, {wall:.1f} s"
    )
    assert np.isfinite(q).all()
    assert np.linalg.norm(qd[:, :3], axis=1).max() < REST_SPEED
    assert np.linalg.norm(qd[:, 3:], axis=1).max() < REST_SPIN
    assert (np.abs(final.body_q.numpy()[:, :2]) < half).all() and (final.body_q.numpy()[:, 2] > 0.0).all()
    if max_colors == 2:
        assert report["max_serial"] > 0  # the fallback was exercised
    else:
        assert report["max_serial"] == 0


# ------------------------------------------------------------------ the paper's Fig. 22: a chain of rings

RING_RADIUS, RING_TUBE, RING_SEGMENTS = 0.08, 0.01, 8  # [m], [m], capsules per ring


def _add_ring(b, body, center, plane):
    """A ring of capsules in the xz (plane 0) or yz (plane 1) plane, flat segments at top and bottom."""
    mid = RING_RADIUS * np.cos(np.pi / RING_SEGMENTS)
    length = 2 * RING_RADIUS * np.sin(np.pi / RING_SEGMENTS)
    cfg = newton.ModelBuilder.ShapeConfig(ke=1.0e4, kd=10.0, mu=0.3)
    for i in range(RING_SEGMENTS):
        phi = 2 * np.pi * i / RING_SEGMENTS
        u, w, du, dw = mid * np.cos(phi), mid * np.sin(phi), -np.sin(phi), np.cos(phi)
        offset, tangent = (
            (np.array([u, 0, w]), np.array([du, 0, dw])) if plane == 0 else (np.array([0, u, w]), np.array([0, du, dw]))
        )
        axis = np.cross([0.0, 0.0, 1.0], tangent)
        angle = np.arctan2(np.linalg.norm(axis), tangent[2])
        axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else np.array([1.0, 0.0, 0.0])
        p = offset if body >= 0 else center + offset
        rot = wp.quat_from_axis_angle(wp.vec3(*axis), float(angle))
        b.add_shape_capsule(
            body, xform=wp.transform(wp.vec3(*p), rot), radius=RING_TUBE, half_height=0.5 * length, cfg=cfg
        )
    return mid


def test_ring_chain_hangs_through_contact_only(record_property):
    """Paper Fig. 22: five rings linked through contact alone hang from a fixed ring, connected and finite."""
    b = newton.ModelBuilder()
    top = np.array([0.0, 0.0, 1.0])
    mid = _add_ring(b, -1, top, 0)  # the fixed ring: static shapes
    centers = [top]
    for k in range(1, 6):
        center = centers[-1] - [0.0, 0.0, 2 * mid - 2 * RING_TUBE - 0.003]  # interlinked, 3 mm apart
        body = b.add_body(xform=wp.transform(wp.vec3(*center), wp.quat_identity()))
        _add_ring(b, body, center, k % 2)
        centers.append(center)
    model = b.finalize("cpu")
    state = model.state()
    qd = state.body_qd.numpy()
    qd[:, 0] = 0.2  # a sideways push, so the chain swings
    state.body_qd.assign(qd)
    system = RigidSystem(model)
    q, _, wall = _simulate(model, system, 2.0, state=state)
    chain = np.concatenate([np.broadcast_to(top, (len(q), 1, 3)), q[:, :, :3]], axis=1)
    links = np.linalg.norm(np.diff(chain, axis=1), axis=2)
    report = system.color_report()
    record_property("colors", report["max_colors"])
    print(
        f"ring chain: link distance {links.min():.4f}…{links.max():.4f} m (hanging {2 * mid - 2 * RING_TUBE:.4f}, "
        f"apart > {2 * mid:.4f}), lowest ring z {q[-1, -1, 2]:.3f}, colors {report}, {wall:.1f} s"
    )
    assert np.isfinite(q).all()
    assert links.max() < 2 * mid  # still linked: a ring that slipped out would be > 2·mid from its neighbour
    assert links.min() > 2 * mid - 4 * RING_TUBE  # tubes do not pass through each other


# ------------------------------------------------------------------ joints


PERIOD_TOLERANCE = 0.05  # the bound: 5 % of the small-angle period
LINK_LENGTH, LINK_HALF_WIDTH = 0.4, 0.02  # [m]


def _pendulum(links):
    """``links`` boxes hanging end to end on REVOLUTE joints (axis y), the first from the world."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(density=1000.0, has_shape_collision=False)
    pivot = np.array([0.0, 0.0, 2.0])
    bodies, joints = [], []
    for k in range(links):
        body = b.add_link(xform=wp.transform(wp.vec3(*(pivot - [0, 0, LINK_LENGTH * (k + 0.5)])), wp.quat_identity()))
        b.add_shape_box(body, hx=LINK_HALF_WIDTH, hy=LINK_HALF_WIDTH, hz=0.5 * LINK_LENGTH, cfg=cfg)
        anchor = wp.vec3(0, 0, -0.5 * LINK_LENGTH) if bodies else wp.vec3(*pivot)
        child_anchor = wp.vec3(0, 0, 0.5 * LINK_LENGTH)
        joints.append(
            b.add_joint_revolute(
                bodies[-1] if bodies else -1,
                body,
                axis=(0.0, 1.0, 0.0),
                parent_xform=wp.transform(anchor, wp.quat_identity()),
                child_xform=wp.transform(child_anchor, wp.quat_identity()),
            )
        )
        bodies.append(body)
    b.add_articulation(joints)
    return b.finalize("cpu"), pivot


def _pendulum_mode(model, links):
    """Lowest small-angle mode of a chain of identical links: K v = ω² M v with absolute link angles θ."""
    mass = float(model.body_mass.numpy()[0])
    inertia = float(model.body_inertia.numpy()[0][1, 1])
    A = np.tril(np.full((links, links), LINK_LENGTH), -1) + np.eye(links) * 0.5 * LINK_LENGTH  # COM x = A θ
    M = mass * A.T @ A + inertia * np.eye(links)
    K = np.diag([mass * G * (0.5 * LINK_LENGTH + LINK_LENGTH * (links - 1 - j)) for j in range(links)])
    w2, V = np.linalg.eig(np.linalg.solve(M, K))
    k = np.argmin(w2.real)
    return 2 * np.pi / np.sqrt(w2[k].real), V[:, k].real / V[0, k].real


def _pendulum_poses(pivot, angles):
    q = np.zeros((len(angles), 7), np.float32)
    p = pivot.copy()
    for k, angle in enumerate(angles):
        rot = wp.quat_from_axis_angle(wp.vec3(0, 1, 0), float(angle))
        down = np.array(wp.quat_rotate(rot, wp.vec3(0, 0, -1)))
        q[k, :3], q[k, 3:] = p + 0.5 * LINK_LENGTH * down, np.array(rot)
        p = p + LINK_LENGTH * down
    return q


@pytest.mark.parametrize("links", [1, 2])
def test_revolute_pendulum_period(links, record_property):
    """A chain of links on REVOLUTE joints started in its lowest mode (3°) swings with that mode's period."""
    model, pivot = _pendulum(links)
    period, mode = _pendulum_mode(model, links)
    state = model.state()
    state.body_q.assign(_pendulum_poses(pivot, np.radians(3.0) * mode))
    q, _, wall = _simulate(model, RigidSystem(model), 4.0, state=state, collide=False)
    angle = 2 * np.arctan2(q[:, 0, 4], q[:, 0, 6])  # rotation of the first link about y
    t = np.arange(1, len(q) + 1) / FPS
    up = [
        t[i] - angle[i] * (t[i + 1] - t[i]) / (angle[i + 1] - angle[i])
        for i in range(len(angle) - 1)
        if angle[i] < 0.0 <= angle[i + 1]
    ]
    measured = float(np.diff(up).mean())
    gap = np.linalg.norm(_world_points(q[:, 0], (0, 0, 0.5 * LINK_LENGTH)) - pivot, axis=1).max()
    record_property("period_relative_error", measured / period - 1)
    print(
        f"pendulum of {links}: period {measured:.4f} s, expected {period:.4f} s, "
        f"world-joint gap {gap:.1e} m, {wall:.1f} s"
    )
    assert len(up) >= 2
    assert measured == pytest.approx(period, rel=PERIOD_TOLERANCE)
    assert gap < 0.005  # [m] capped joint: stretch ≈ load·h²/(κ m_eff), here ~1 mm


JOINT_GAP = 0.005  # [m] anchor separation bound for the capped joints of test_ball_and_fixed_joints_hold (~1 mm)
JOINT_TWIST = 0.02  # [rad] relative rotation bound for the FIXED joint


def test_ball_and_fixed_joints_hold(record_property):
    """A body swinging on a BALL joint from the world, with a second body welded (FIXED) to it."""
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(density=1000.0, has_shape_collision=False)
    a = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()))
    b.add_shape_box(a, hx=0.05, hy=0.05, hz=0.15, cfg=cfg)
    c = b.add_link(xform=wp.transform(wp.vec3(0.1, 0.0, 0.85), wp.quat_identity()))
    b.add_shape_box(c, hx=0.1, hy=0.03, hz=0.03, cfg=cfg)
    j0 = b.add_joint_ball(
        -1,
        a,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.15), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(0.0, 0.0, 0.15), wp.quat_identity()),
    )
    j1 = b.add_joint_fixed(
        a,
        c,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, -0.15), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(-0.1, 0.0, 0.0), wp.quat_identity()),
    )
    b.add_articulation([j0, j1])
    model = b.finalize("cpu")
    state = model.state()
    state.body_qd.assign(np.array([[1.0, 0.5, 0.0, 0.0, 0.0, 2.0], [1.0, 0.5, 0.0, 0.0, 0.0, 2.0]], np.float32))
    q, _, _ = _simulate(model, RigidSystem(model), 1.0, state=state, collide=False)
    ball = _world_points(q[:, 0], (0, 0, 0.15)) - [0, 0, 1.15]
    weld_a = _world_points(q[:, 0], (0, 0, -0.15))
    weld_c = _world_points(q[:, 1], (-0.1, 0, 0))
    twist = max(_angle(qa, qc) for qa, qc in zip(q[:, 0, 3:], q[:, 1, 3:]))
    gaps = np.linalg.norm(ball, axis=1).max(), np.linalg.norm(weld_a - weld_c, axis=1).max()
    record_property("ball_gap_m", gaps[0])
    record_property("fixed_gap_m", gaps[1])
    print(
        f"ball gap {gaps[0]:.1e} m, fixed gap {gaps[1]:.1e} m, fixed twist {twist:.1e} rad, "
        f"swing {np.abs(q[:, 0, 0]).max():.3f} m"
    )
    assert np.isfinite(q).all()
    assert max(gaps) < JOINT_GAP and twist < JOINT_TWIST
    assert np.abs(q[:, 0, 0]).max() > 0.05  # it did swing


@pytest.mark.parametrize("kind", ["d6_skew", "ball_limit"])
def test_unmodeled_joint_raises(kind):
    """A D6 with skew axes, or a limit on a DOF newton_vbd cannot limit, raises and says what to do."""
    b = newton.ModelBuilder()
    body = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), label="slider")
    b.add_shape_box(body, hx=0.1, hy=0.1, hz=0.1)
    dof = newton.ModelBuilder.JointDofConfig
    if kind == "d6_skew":
        joint = b.add_joint_d6(
            -1, body, label="rail", linear_axes=[dof(axis=(1.0, 0.0, 0.0)), dof(axis=(1.0, 1.0, 0.0))]
        )
        message = r"D6 joint 0 'rail' has non-orthogonal axes.*author them orthogonal"
    else:
        joint = b.add_joint(
            newton.JointType.BALL,
            -1,
            body,
            label="rail",
            angular_axes=[dof(axis=a, limit_lower=-0.5, limit_upper=0.5) for a in newton.Axis],
        )
        message = r"BALL joint 0 'rail' has a limit, drive or passive spring on DOF 0.*PRISMATIC, REVOLUTE and D6"
    b.add_articulation([joint])
    model = b.finalize("cpu")
    with pytest.raises(ValueError, match=message):
        RigidSystem(model)


def test_bad_bodies_and_config_raise():
    b = newton.ModelBuilder()
    b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), label="ghost")
    ghost = b.finalize("cpu")
    ghost.body_mass.assign(np.array([-1.0], dtype=np.float32))
    with pytest.raises(ValueError, match=r"body 0 'ghost' is dynamic but has mass -1"):
        RigidSystem(ghost)
    with pytest.raises(ValueError, match="max_colors"):
        RigidConfig(max_colors=33)
    with pytest.raises(ValueError, match="friction_epsilon"):
        RigidSystem(_box_scene([(0, 0, BOX)]), friction_epsilon=0.0)
    with pytest.raises(ValueError, match="joint_linear_stiffness"):
        RigidConfig(joint_linear_stiffness=-1.0)
    for name, bad in (("joint_linear_damping", -1.0), ("joint_angular_damping", math.nan)):
        with pytest.raises(ValueError, match=f"RigidConfig.{name}"):
            RigidConfig(**{name: bad})
    with pytest.raises(ValueError, match="unknown RigidConfig field"):
        RigidConfig().replace(stiffness=1.0)
    with pytest.raises(ValueError, match="initialization"):
        RigidSystem(_box_scene([(0, 0, BOX)]), initialization="guess")


# ------------------------------------------------------------------ initial guesses


def test_initial_guess_modes():
    """After initialize(): previous = xᵗ, inertia = xᵗ + h vᵗ, inertia_acceleration = y; adaptive = y on a
    fresh body, and ≈ xᵗ + h vᵗ for a body that felt no acceleration last step (resting on the ground)."""
    model = _box_scene([(0.0, 0.0, BOX + 0.5)])  # in the air
    dt = 1.0 / 120.0
    v0 = np.array([0.3, -0.2, 1.0], np.float32)
    c0 = model.body_q.numpy()[0, :3]
    y = c0 + dt * v0 + dt * dt * np.array([0, 0, -G])
    expected = {"previous": c0, "inertia": c0 + dt * v0, "inertia_acceleration": y, "adaptive": y}
    for mode, position in expected.items():
        state, out = model.state(), model.state()
        state.body_qd.assign(np.concatenate([v0, [0.0, 0.0, 0.0]])[None].astype(np.float32))
        system = RigidSystem(model, initialization=mode)
        system.initialize(state, out, None, dt)
        np.testing.assert_allclose(out.body_q.numpy()[0, :3], position, atol=1e-6, err_msg=mode)
        np.testing.assert_allclose(system.target_com.numpy()[0], y, atol=1e-6)
    # A resting box: the adaptive guess leaves out gravity (ã ≈ 0), the full guess does not.
    model = _box_scene([(0.0, 0.0, BOX)])
    system = RigidSystem(model, initialization="adaptive")
    _, state, _ = _simulate(model, system, 0.5)
    out = model.state()
    system.initialize(state, out, None, 1.0 / FPS / 2)
    sink = state.body_q.numpy()[0, 2] - out.body_q.numpy()[0, 2]
    assert abs(sink) < 0.05 * G * (1.0 / FPS / 2) ** 2


# ------------------------------------------------------------------ soft–rigid coupling hook


@wp.kernel
def _synthetic_particle_contact(
    coupling: BodyCoupling,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    body: int,
    particle: wp.vec3,
    material_point: wp.vec3,
    stiffness: float,
    constant_force: wp.vec3,
):
    """What the particle contact code does per particle–body contact: a spring between a fixed particle
    and a material point of the body, plus a constant push, handed to the body through the hook."""
    p = wp.transform_point(body_q[body], material_point)
    force = stiffness * (particle - p) + constant_force
    body_add_point_force(coupling, body_q, body_com, body, p, force, stiffness * wp.identity(n=3, dtype=float))


def _step_with_synthetic_contact(model, system, state, steps, dt, iterations, particle, point, stiffness, force):
    s0, s1 = state, model.state()
    for _ in range(steps):
        system.initialize(s0, s1, None, dt)
        for _ in range(iterations):
            system.clear_coupling(s1)
            wp.launch(
                _synthetic_particle_contact,
                dim=1,
                inputs=[
                    system.coupling,
                    s1.body_q,
                    model.body_com,
                    0,
                    wp.vec3(*particle),
                    wp.vec3(*point),
                    stiffness,
                    wp.vec3(*force),
                ],
                device=model.device,
            )
            system.iterate(s0, s1, None, dt)
        system.finalize(s0, s1, dt)
        s0, s1 = s1, s0
    return s0


HOOK_IMPULSE_TOLERANCE = 1e-4  # relative: float32 iterates, an exact one-step impulse otherwise
HOOK_ANGULAR_TOLERANCE = 1e-3  # relative: the rotational inertia term is first order in the step's rotation


def test_coupling_hook_applies_force_and_torque():
    """A constant contact force F at an offset point for one step changes p by F h and L by (r × F) h."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = b.add_body(xform=wp.transform_identity())  # at the origin: the 9 µm step is far above float32 spacing
    b.add_shape_box(body, hx=0.2, hy=0.1, hz=0.05)
    model = b.finalize("cpu")
    dt, force, point = 1.0 / 120.0, np.array([0.0, 3.0, 1.0]), np.array([0.2, 0.0, 0.05])
    system = RigidSystem(model)
    final = _step_with_synthetic_contact(model, system, model.state(), 1, dt, 4, point, point, 0.0, force)
    mass = model.body_mass.numpy()[0]
    qd = final.body_qd.numpy()[0]
    R = _rotation_matrix(final.body_q.numpy()[0, 3:])
    L = R @ model.body_inertia.numpy()[0] @ R.T @ qd[3:]
    angular_impulse = np.cross(point, force) * dt
    linear_error = np.linalg.norm(mass * qd[:3] - force * dt) / np.linalg.norm(force * dt)
    angular_error = np.linalg.norm(L - angular_impulse) / np.linalg.norm(angular_impulse)
    print(f"hook impulse: linear error {linear_error:.1e}, angular error {angular_error:.1e}")
    assert linear_error < HOOK_IMPULSE_TOLERANCE
    assert angular_error < HOOK_ANGULAR_TOLERANCE


def test_coupling_hook_two_way_spring_and_kinematic_one_way():
    """A stiff synthetic particle spring pulls a body's material point onto the particle (two-way: the
    body moves); the same contact on a kinematic body leaves it on its prescribed path (one-way)."""
    particle, point = np.array([0.05, -0.03, 1.04]), np.array([0.1, 0.0, 0.0])
    for kinematic in (False, True):
        b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), is_kinematic=kinematic)
        b.add_shape_box(body, hx=0.1, hy=0.1, hz=0.1)
        model = b.finalize("cpu")
        state = model.state()
        velocity = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.5] if kinematic else [0.0] * 6, np.float32)
        state.body_qd.assign(velocity[None])
        system = RigidSystem(model)
        steps, dt = 120, 1.0 / 120.0
        final = _step_with_synthetic_contact(model, system, state, steps, dt, 5, particle, point, 2.0e4, (0, 0, 0))
        X = final.body_q.numpy()[0]
        attached = X[:3] + np.array(wp.quat_rotate(wp.quat(*X[3:]), wp.vec3(*point)))
        if not kinematic:
            assert np.linalg.norm(attached - particle) < 1e-4  # [m] settled onto the particle
        else:
            np.testing.assert_allclose(X[:3], [0.1 * steps * dt, 0.0, 1.0], atol=1e-5)
            np.testing.assert_allclose(final.body_qd.numpy()[0], velocity, atol=1e-6)
            assert _angle(X[3:], np.array(wp.quat_from_axis_angle(wp.vec3(0, 0, 1), 0.5 * steps * dt))) < 1e-4


def _platform_and_box():
    """A kinematic 4 m × 1 m platform on the ground and a box resting on it: (model, platform, box)."""
    b = newton.ModelBuilder()
    platform = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.05), wp.quat_identity()), is_kinematic=True)
    b.add_shape_box(platform, hx=2.0, hy=0.5, hz=0.05, cfg=SHAPE)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.1 + BOX), wp.quat_identity()))
    b.add_shape_box(box, hx=BOX, hy=BOX, hz=BOX, cfg=SHAPE)
    return b.finalize("cpu"), platform, box


def test_kinematic_platform_drags_box_one_way():
    """A kinematic platform sliding at 0.5 m/s carries a box along by friction and keeps its own velocity."""
    model, platform, box = _platform_and_box()
    state = model.state()
    qd = state.body_qd.numpy()
    qd[platform] = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    state.body_qd.assign(qd)
    _, final, _ = _simulate(model, RigidSystem(model), 1.0, state=state)
    qd = final.body_qd.numpy()
    np.testing.assert_allclose(qd[platform], [0.5, 0, 0, 0, 0, 0], atol=1e-6)
    assert qd[box, 0] == pytest.approx(0.5, abs=0.01)  # caught up (μ g = 4.9 m/s² needs ~0.1 s)
    assert abs(final.body_q.numpy()[box, 2] - (0.1 + BOX)) < 1e-3


def test_platform_driven_by_its_pose_drags_box():
    """A kinematic platform driven by writing its pose each step (body_qd = 0, as Newton's examples
    drive pulleys and rod ends) carries the box by friction just as one moving with its velocity:
    the pose written since the last step is its motion over this step (RigidSystem.initialize)."""
    model, platform, box = _platform_and_box()
    speed, substeps = 0.5, 2
    step = [0]

    def drive(state):  # the platform's pose at the end of the coming step
        q = state.body_q.numpy()
        step[0] += 1
        q[platform, 0] = speed * step[0] / (FPS * substeps)
        state.body_q.assign(q)

    system = RigidSystem(model)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    start = float(s0.body_q.numpy()[box, 0])
    for _ in range(FPS):  # 1 s: μ g = 4.9 m/s² catches up in ~0.1 s
        pipeline.collide(s0, contacts)
        for _ in range(substeps):
            drive(s0)
            system.step(s0, s1, contacts, 1.0 / (FPS * substeps), 10)
            s0, s1 = s1, s0
    moved = float(s0.body_q.numpy()[box, 0]) - start
    print(f"pose-driven platform moved {speed:.3f} m, the box {moved:.4f} m")
    assert s0.body_qd.numpy()[box, 0] == pytest.approx(speed, abs=0.01)
    assert moved == pytest.approx(speed - 0.5 * speed * speed / (0.5 * G), abs=0.01)  # slips while catching up


# ------------------------------------------------------------------ capture


def test_graph_capture_matches_direct_launch():
    """A rigid step with contacts, joints and coloring, captured in a graph, equals the direct launch."""
    positions = [(0.01 * k, 0.0, BOX + 0.205 * k) for k in range(3)]
    rotations = [wp.quat_from_axis_angle(wp.vec3(0, 0, 1), 0.1 * k) for k in range(3)]
    model = _box_scene(positions, rotations)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    state.body_qd.assign(np.tile(np.array([0.1, 0, -0.2, 0.3, 0, 0.5], np.float32), (3, 1)))
    pipeline.collide(state, contacts)
    direct, captured = RigidSystem(model), RigidSystem(model)
    out_direct, out_graph = model.state(), model.state()
    direct.step(state, out_direct, contacts, 1.0 / 120.0, 5)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(state, out_graph, contacts, 1.0 / 120.0, 5)
    out_graph.body_q.fill_(np.nan)
    out_graph.body_qd.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.body_q.numpy(), out_direct.body_q.numpy())
    np.testing.assert_array_equal(out_graph.body_qd.numpy(), out_direct.body_qd.numpy())


# ------------------------------------------------------------------ soft on rigid


@pytest.mark.parametrize("coarse_levels", [0, 1])
def test_soft_cube_rests_on_dynamic_box(coarse_levels):
    """A soft cube resting on a dynamic box resting on the ground: both at rest, no interpenetration;
    with a coarse level too (the rigid half beside coarse moves of the soft body, issue 18)."""
    import newton_vbd

    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=SHAPE)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, BOX), wp.quat_identity()))
    b.add_shape_box(box, hx=BOX, hy=BOX, hz=BOX, cfg=SHAPE)
    radius = 0.005
    scenes.add_soft_cube(
        b, (-0.05, -0.05, 2 * BOX + 0.01), 0.099, 3, density=500.0, k_mu=2e4, k_lambda=5e4, k_damp=0.0, radius=radius
    )
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd = 1.0e4, 10.0  # ~0.5 mm particle penetration under 1.15 kg
    solver = newton_vbd.SolverVBD(model, iterations=10, coarse_levels=coarse_levels)
    assert (solver.particles.coarse is not None) == bool(coarse_levels)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()

    def frame(s0, s1):
        pipeline.collide(s0, contacts)
        for _ in range(2):
            solver.step(s0, s1, None, contacts, 1.0 / FPS / 2)
            s0, s1 = s1, s0
        return s0, s1

    loop = GraphLoop(frame, model.state(), model.state())
    loop.run(2 * FPS)
    s0 = loop.s0
    x = s0.particle_q.numpy()
    box_top = s0.body_q.numpy()[box, 2] + BOX
    assert np.isfinite(x).all() and np.isfinite(s0.body_q.numpy()).all()
    assert x[:, 2].min() > box_top  # particle centers above the box's top face (within their radius)
    assert abs(s0.body_q.numpy()[box, 2] - BOX) < 1e-3  # the box rests on the ground under the cube's weight
    assert np.abs(s0.particle_qd.numpy()).max() < REST_SPEED
    assert np.abs(s0.body_qd.numpy()).max() < REST_SPEED


SHEET_RADIUS, SHEET_BOX_MARGIN, SHEET_BOX = scenes.SHEET_RADIUS, scenes.SHEET_BOX_MARGIN, scenes.SHEET_BOX


def test_box_on_pinned_sheet_comes_to_rest_as_a_drop_in():
    """A 6.4 g box dropped on a cloth sheet pinned along its border (Newton's vbd_soft_rigid_mix_contact
    materials and step: 15 sweeps, 5 substeps at 60 Hz), the solver built with Newton's keywords:
    Newton's initial guess, and the box comes to rest on the sheet. Under the adaptive guess it
    kept jittering at 0.16–0.32 m/s (Newton's solver: rest within 0.001 m/s in 0.7 s)."""
    import newton_vbd

    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    (box,) = scenes.add_boxes_on_pinned_sheet(b, resolution=12)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scenes.SHEET_SOFT_CONTACT
    solver = newton_vbd.SolverVBD(model, iterations=15, rigid_body_particle_contact_buffer_size=256)
    assert solver.config.initialization == "inertia_acceleration"
    pipeline = newton.CollisionPipeline(model, broad_phase="nxn", soft_contact_gap=0.01)
    contacts = pipeline.contacts()

    def step(s0, s1):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, 1.0 / FPS / 5)
        return s1, s0

    loop = GraphLoop(step, model.state(), model.state())
    speeds = []
    for _ in range(40):
        loop.run(5)
        speeds.append(np.abs(loop.s0.body_qd.numpy()).max())
    s0 = loop.s0
    q, x = s0.body_q.numpy()[box], s0.particle_q.numpy()
    assert max(speeds[-5:]) < REST_SPEED, speeds[-10:]
    # On the sheet, not through it: the particles under the box's bottom face are at least the
    # contact distance r + margin below it, less the deepest a contact can press, m g / k (the
    # whole weight on one contact, k = ½ (1e3 + 1e3) N/m), and the sheet is in reach (gap < 1 cm).
    under = (np.abs(x[:, 0] - q[0]) < SHEET_BOX) & (np.abs(x[:, 1] - q[1]) < SHEET_BOX)
    gap = (q[2] - SHEET_BOX) - x[under, 2].max()
    weight = model.body_mass.numpy()[box] * G
    assert SHEET_RADIUS + SHEET_BOX_MARGIN - weight / 1e3 <= gap < 0.01


def test_massless_dynamic_body_holds_its_pose_like_newtons():
    """A dynamic body of mass 0 (no shape density) is not solved, as in Newton's SolverVBD (inverse mass
    0): it stays where it is, and a box dropped on it comes to rest on top of it."""
    b = newton.ModelBuilder()
    shelf = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.5), wp.quat_identity()), label="shelf")
    b.add_shape_box(
        shelf,
        hx=0.3,
        hy=0.3,
        hz=0.05,
        cfg=newton.ModelBuilder.ShapeConfig(density=0.0, ke=CONTACT_KE, kd=100.0, mu=0.5),
    )
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.5 + 0.05 + BOX + 0.02), wp.quat_identity()))
    b.add_shape_box(box, hx=BOX, hy=BOX, hz=BOX, cfg=SHAPE)
    model = b.finalize("cpu")
    assert model.body_mass.numpy()[shelf] == 0.0
    system = RigidSystem(model)
    assert system.bodies.solved.numpy().tolist() == [0, 1]
    q, _, _ = _simulate(model, system, 1.0)
    assert np.abs(q[:, shelf] - model.body_q.numpy()[shelf]).max() == 0.0  # the shelf never moves
    assert abs(q[-1, box, 2] - (0.5 + 0.05 + BOX)) < 2e-3  # the box rests on it (within contact compliance)


def test_body_switched_kinematic_dynamic_kinematic_falls_then_stops():
    """notify_model_changed(BODY_PROPERTIES) after a body's flag changes: a kinematic box held in the air
    becomes dynamic and falls as implicit Euler says (Newton's contract for run-time flag changes), and
    switched back to kinematic it stops where it is (its last velocity was its own, not prescribed),
    then moves with a velocity written into its body_qd."""
    import newton_vbd

    b = newton.ModelBuilder()
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 2.0), wp.quat_identity()), is_kinematic=True)
    b.add_shape_box(box, hx=BOX, hy=BOX, hz=BOX, cfg=SHAPE)
    model = b.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=4)
    s0, s1 = model.state(), model.state()
    dt = 1.0 / 60.0
    for _ in range(10):
        solver.step(s0, s1, None, None, dt)
        s0, s1 = s1, s0
    assert s0.body_q.numpy()[box, 2] == pytest.approx(2.0)  # kinematic: held
    flags = model.body_flags.numpy()
    flags[box] = int(newton.BodyFlags.DYNAMIC)
    model.body_flags.assign(flags)
    solver.notify_model_changed(newton.ModelFlags.BODY_PROPERTIES)
    steps = 30
    for _ in range(steps):
        solver.step(s0, s1, None, None, dt)
        s0, s1 = s1, s0
    drop = 2.0 - float(s0.body_q.numpy()[box, 2])
    expected = G * dt * dt * steps * (steps + 1) / 2  # implicit Euler from rest: x_N = g h² N(N+1)/2
    assert drop == pytest.approx(expected, rel=1e-3)
    flags[box] = int(newton.BodyFlags.KINEMATIC)
    model.body_flags.assign(flags)
    solver.notify_model_changed(newton.ModelFlags.BODY_PROPERTIES)
    stopped = s0.body_q.numpy()[box].copy()
    for _ in range(5):
        solver.step(s0, s1, None, None, dt)
        s0, s1 = s1, s0
    assert np.array_equal(s0.body_q.numpy()[box], stopped)  # held exactly, though it fell at 4.9 m/s
    assert not np.any(s0.body_qd.numpy()[box])
    s0.body_qd.assign(np.array([[0.5, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32))  # prescribed: it moves with it
    for _ in range(6):
        solver.step(s0, s1, None, None, dt)
        s0, s1 = s1, s0
    assert s0.body_q.numpy()[box, 0] - stopped[0] == pytest.approx(0.5 * 6 * dt, rel=1e-5)


def _limited_chains(worlds: int = 2):
    """Per world a two-link chain on revolute joints about y from the world, released horizontal onto
    limits of ±0.05 rad: the joints carry multipliers, their limit rows too."""
    template = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    parent, joints = -1, []
    for i in range(2):
        link = template.add_link(
            xform=wp.transform(wp.vec3(0.2 * i + 0.1, 0.0, 1.0), wp.quat_identity()),
            mass=0.5,
            inertia=wp.mat33(np.eye(3) * 1.0e-3),
        )
        anchor = wp.vec3(0.0, 0.0, 1.0) if parent < 0 else wp.vec3(0.1, 0.0, 0.0)
        joints.append(
            template.add_joint_revolute(
                parent,
                link,
                axis=(0.0, 1.0, 0.0),
                parent_xform=wp.transform(anchor, wp.quat_identity()),
                child_xform=wp.transform(wp.vec3(-0.1, 0.0, 0.0), wp.quat_identity()),
                limit_lower=-0.05,
                limit_upper=0.05,
                limit_ke=1.0e3,
                limit_kd=1.0,
            )
        )
        parent = link
    template.add_articulation(joints)
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    for w in range(worlds):
        b.add_world(template, xform=wp.transform((float(w), 0.0, 0.0), wp.quat_identity()))
    return b.finalize(device="cpu")


def test_reset_forgets_what_the_joints_carry():
    """``reset`` clears what a joint carries from step to step (multipliers, grown penalty, limit
    multipliers, Dahl stress and strain increment, the step-end σ and φ) in the selected worlds only,
    so a rollout after a reset is a new solver's bit for bit (a captured rollout then replays the same
    each time: tests/test_adjoint_api.py). Kept by reset, as they were, the limit rows' 1.1 to 4.8 N·m
    moved the second rollout's links 5.3e-3 m off the first's (10 sweeps, measured)."""
    import newton_vbd  # noqa: PLC0415

    model = _limited_chains()

    def rollout(solver):
        s0, s1 = model.state(), model.state()
        solver.reset(s0)
        for _ in range(6):
            solver.step(s0, s1, None, None, 1.0 / FPS)
            s0, s1 = s1, s0
        return s0.body_q.numpy(), s0.body_qd.numpy()

    fresh = rollout(newton_vbd.SolverVBD(model, iterations=10))
    solver = newton_vbd.SolverVBD(model, iterations=10)
    rollout(solver)
    data, rigid = solver.rigid.joints.data, solver.rigid
    world = model.joint_world.numpy()[data.model_joint.numpy()]  # of each joint (one axis each)
    assert np.all(np.abs(data.lambda_lin.numpy()).max(axis=1) > 0.0)
    assert np.all(np.abs(data.axis_lambda.numpy()) > 0.0)  # both limits pressed, in both worlds
    carried = [data.lambda_lin, data.lambda_ang, data.growth, data.axis_lambda, data.dahl_stress, data.dahl_last]
    carried += [rigid.joint_sigma_prev, rigid.joint_kappa_prev]  # by model joint: the same order here
    for a in carried:  # every field nonzero (the rods' fields too: the kernel clears what it is given)
        a.assign(np.full(a.numpy().shape, 0.5, np.float32))
    solver.reset(model.state(), world_mask=wp.array([True, False, False], dtype=wp.bool), flags=0)
    for a in carried:
        values = a.numpy().reshape(a.shape[0], -1)
        np.testing.assert_array_equal(values[world == 0], 0.0)
        np.testing.assert_array_equal(values[world == 1], 0.5)
    again = rollout(solver)
    np.testing.assert_array_equal(again[0], fresh[0])
    np.testing.assert_array_equal(again[1], fresh[1])


def test_coupler_pose_update_is_motion_until_reset():
    """Newton's coupling_notify_input_state_update: a pose a coupler writes for a body with a last step
    is motion of the next step (the body restarts where that step ended, with the velocity reaching the
    written pose over dt); a restarted pass measures from the first pass's history; after reset() the
    written pose is a new start."""
    import newton_vbd

    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = b.add_body(mass=1.0, inertia=wp.mat33(np.eye(3) * 0.1), com=wp.vec3(0.1, 0.0, 0.0))
    model = b.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=0)
    s0, s1 = model.state(), model.state()
    dt, shift = 0.01, np.array([1.0, 0.0, 0.0])
    solver.coupling_notify_input_state_update(s0, newton.StateFlags.BODY_Q, dt=dt)  # no last step: kept
    solver.step(s0, s1, None, None, dt)
    end = s1.body_q.numpy()[body].copy()
    for restart in (False, True):  # the coupler's first pass, then the same step solved again
        q = s1.body_q.numpy()
        q[body, :3] = end[:3] + shift
        s0.body_q.assign(q)
        s0.body_qd.zero_()
        solver.coupling_notify_input_state_update(s0, newton.StateFlags.BODY_Q, iteration_restart=restart, dt=dt)
        np.testing.assert_allclose(s0.body_q.numpy()[body], end, atol=1e-6)
        np.testing.assert_allclose(s0.body_qd.numpy()[body, :3], shift / dt, rtol=1e-5)
        solver.step(s0, s1, None, None, dt)
        np.testing.assert_allclose(s1.body_q.numpy()[body, :3], end[:3] + shift, atol=1e-5)
    solver.reset(s1, flags=0)
    moved = s1.body_q.numpy().copy()
    moved[body, :3] += shift
    s1.body_q.assign(moved)
    s1.body_qd.zero_()
    solver.coupling_notify_input_state_update(s1, newton.StateFlags.BODY_Q, dt=dt)
    np.testing.assert_array_equal(s1.body_q.numpy(), moved)  # a new start: nothing to convert
    assert not np.any(s1.body_qd.numpy())


def test_solver_built_before_its_pipeline_captures_a_graph():
    """A solver built before its CollisionPipeline (as Newton's examples do) sizes its body contacts
    for the pipeline Newton builds by default, so the first step can be graph-captured: a captured
    box drop equals the direct one. A pipeline asking for more contacts is refused inside a capture."""
    import newton_vbd  # noqa: PLC0415

    def drop(capture: bool):
        model = _box_scene([(0.0, 0.0, 0.3)])
        solver = newton_vbd.SolverVBD(model, iterations=5)  # model.rigid_contact_max is still unset
        pipeline = newton.CollisionPipeline(model)
        assert solver.rigid.contact_capacity == pipeline.rigid_contact_max > 0
        contacts = pipeline.contacts()
        s0, s1 = model.state(), model.state()

        def simulate():
            for _ in range(2):
                pipeline.collide(s0, contacts)
                solver.step(s0, s1, None, contacts, 1.0 / 120.0)
                wp.copy(s0.body_q, s1.body_q)
                wp.copy(s0.body_qd, s1.body_qd)

        if not capture:
            for _ in range(30):
                simulate()
            return s0.body_q.numpy()
        with wp.ScopedCapture(device="cpu") as cap:
            simulate()
        for _ in range(30):
            wp.capture_launch(cap.graph)
        return s0.body_q.numpy()

    direct, captured = drop(False), drop(True)
    assert captured[0, 2] < 0.3 - 0.05  # it fell
    np.testing.assert_array_equal(captured, direct)

    model = _box_scene([(0.0, 0.0, 0.3)])
    solver = newton_vbd.SolverVBD(model, iterations=5)
    pipeline = newton.CollisionPipeline(model, rigid_contact_max=4 * solver.rigid.contact_capacity)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    with pytest.raises(RuntimeError, match="Build the CollisionPipeline before the solver"):
        with wp.ScopedCapture(device="cpu"):
            solver.step(s0, s1, None, contacts, 1.0 / 120.0)
