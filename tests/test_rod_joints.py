"""Round shapes on a plane, world joints and switched-off joints (issue 22: Newton's cable tests).

Oracles: conservation (a frictionless capsule's axial spin), the converged block step (sweeps that
stop moving), closed form (free fall of a body whose joint is off, a weld that holds its rest).
"""

import math

import newton
import numpy as np
import warp as wp

from newton_vbd.rigid.system import RigidSystem

G = 9.81
DT = 1.0 / 800.0
RADIUS, HALF = 0.005, 0.0132  # [m] one link of Newton's yawed-cable test
SPIN_RTOL = 1.0e-4  # axial angular velocity kept by a frictionless capsule (float32 integration)
SWEEP_ATOL = 1.0e-7  # [m] a converged landing step: one more sweep moves the body by rounding only
JOINT_DT = 1.0 / 120.0  # [s] the joint scenes: a step moves ~1e-3 m, far above float32 rounding at 0.5 m
FALL_RTOL = 1.0e-4  # implicit-Euler free fall of a single body (float32 positions)
WELD_ATOL = 1.0e-3  # [rad] a world weld at its rest rotation under gravity (finite stiffness)


def _capsule_on_plane(yaw_deg=10.0, height=0.055, spin=0.0):
    """A frictionless capsule lying horizontal (axis yawed in the xy plane) at ``height``, spinning
    about its own axis at ``spin`` rad/s; its shape material is the one of Newton's test."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G), up_axis=newton.Axis.Z)
    cfg = newton.ModelBuilder.ShapeConfig(density=100.0, mu=0.0, ke=1.0e3, kd=1.0, kf=0.0)
    b.add_shape_plane(body=-1, cfg=cfg)
    yaw = math.radians(yaw_deg)
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    tilt = np.cross([0.0, 0.0, 1.0], axis)
    q = wp.quat_from_axis_angle(wp.vec3(*(tilt / np.linalg.norm(tilt))), 0.5 * math.pi)  # body +Z → axis
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, height), q))
    b.add_shape_capsule(body, radius=RADIUS, half_height=HALF, cfg=cfg)
    model = b.finalize("cpu")
    state = model.state()
    state.body_qd.assign(np.array([[0.0, 0.0, 0.0, *(spin * axis)]], np.float32))
    return model, state, axis


def _run(model, state, steps, iterations=10, system=None, dt=DT):
    system = system or RigidSystem(model)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = state, model.state()
    for _ in range(steps):
        pipeline.collide(s0, contacts)
        system.step(s0, s1, contacts, dt, iterations)
        s0, s1 = s1, s0
    return s0, system, pipeline, contacts


def test_frictionless_capsule_keeps_its_axial_spin():
    """Resting on a frictionless plane, no force has a moment about the capsule's axis (the normal
    force acts through the axis), so its axial angular velocity is conserved. At the surface anchor's
    lever the normal force torqued it about its axis once it had turned: the spin fed itself (a
    yawed rod cable spun up to 2400 rad/s and flew off)."""
    spin = 20.0
    model, state, axis = _capsule_on_plane(height=RADIUS - 1.0e-5, spin=spin)
    state, *_ = _run(model, state, 200)
    axial = float(state.body_qd.numpy()[0, 3:] @ axis)
    print(f"axial spin after 0.25 s: {axial:.6f} rad/s (start {spin})")
    assert abs(axial / spin - 1.0) < SPIN_RTOL


def test_capsule_landing_step_converges():
    """The step where the falling capsule closes its contacts: the block step converges (one sweep
    more moves it by rounding only) and it lands without a bounce. Counting the damper's approach
    from a negative step-start penetration made its force jump where the contact closes; the minimum
    sat on the jump and the sweeps alternated between two poses 1 mm apart."""
    model, state, _ = _capsule_on_plane(height=RADIUS + 3.3e-4)
    state.body_qd.assign(np.array([[0.0, 0.0, -0.99, 0.0, 0.0, 0.0]], np.float32))
    poses = []
    for iterations in (9, 10):
        s, *_ = _run(model, _copy(model, state), 1, iterations)
        poses.append(s.body_q.numpy()[0, :3].astype(np.float64))
    moved = float(np.abs(poses[1] - poses[0]).max())
    s, *_ = _run(model, _copy(model, state), 200)
    top = float(s.body_q.numpy()[0, 2])
    print(f"landing step: the 10th sweep moves {moved:.2e} m; after 0.25 s z = {top:.6f} m")
    assert moved < SWEEP_ATOL
    assert abs(top - RADIUS) < 1.0e-4  # resting on the plane (penetration m g / k_e ~ 2e-6 m)


def _copy(model, state):
    out = model.state()
    out.body_q.assign(state.body_q)
    out.body_qd.assign(state.body_qd)
    return out


def _pendulum(kind):
    """A 1 kg box hanging 0.2 m below a world joint of ``kind`` (a BALL at its top, or a FIXED weld
    whose world frame is the identity while the box is turned 90° about x)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G), up_axis=newton.Axis.Z)
    turn = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), 0.5 * math.pi)
    body = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 0.5), turn if kind == "fixed" else wp.quat_identity()))
    b.add_shape_box(body, hx=0.05, hy=0.05, hz=0.05, cfg=newton.ModelBuilder.ShapeConfig(density=1000.0))
    anchor = wp.transform(wp.vec3(0.0, 0.0, 0.7), wp.quat_identity())
    child = wp.transform(wp.vec3(0.0, 0.0, 0.2), wp.quat_identity())
    if kind == "fixed":
        joint = b.add_joint_fixed(-1, body, parent_xform=anchor, child_xform=wp.transform(wp.vec3(0.0, 0.2, 0.0)))
    else:
        joint = b.add_joint_ball(-1, body, parent_xform=anchor, child_xform=child)
    b.add_articulation([joint])
    return b.finalize("cpu"), joint


def test_disabled_joint_lets_its_body_fall_freely_and_reenabled_pulls_it_back():
    """joint_enabled assigned at run time: off, the joint exerts nothing and the body falls as implicit
    Euler does from rest, Σ g h² k = g h² n(n + 1)/2 after n steps; on again, it pulls the body back."""
    model, joint = _pendulum("ball")
    system = RigidSystem(model)
    state, *_ = _run(model, model.state(), 20, system=system, dt=JOINT_DT)
    z0 = float(state.body_q.numpy()[0, 2])
    enabled = model.joint_enabled.numpy()
    enabled[joint] = False
    model.joint_enabled.assign(enabled)
    state.body_qd.zero_()
    n = 20
    state, *_ = _run(model, state, n, system=system, dt=JOINT_DT)
    fall = z0 - float(state.body_q.numpy()[0, 2])
    closed = G * JOINT_DT * JOINT_DT * n * (n + 1) / 2
    enabled[joint] = True
    model.joint_enabled.assign(enabled)
    back, *_ = _run(model, state, 20, system=system, dt=JOINT_DT)
    gap = 0.5 - float(back.body_q.numpy()[0, 2])
    print(f"disabled: fell {fall:.6e} m (closed form {closed:.6e}); re-enabled: {gap:.2e} m below its rest")
    assert abs(fall / closed - 1.0) < FALL_RTOL
    assert gap < fall  # pulled back towards the anchor (Newton's test: the error decreases)


def test_world_weld_holds_its_rest_rotation():
    """A FIXED world joint authored between frames that do not coincide (the world frame upright, the
    box turned 90°) holds the rest pose of model.body_q, as Newton's SolverVBD does: under gravity the
    box keeps its rotation (it was turned back by 90° before)."""
    model, _ = _pendulum("fixed")
    rest = model.body_q.numpy()[0].astype(np.float64)
    state, *_ = _run(model, model.state(), 60, dt=JOINT_DT)
    q = state.body_q.numpy()[0].astype(np.float64)
    angle = 2.0 * math.acos(min(1.0, abs(float(np.dot(q[3:], rest[3:])))))
    print(f"world weld: {angle:.2e} rad from its rest rotation, {np.linalg.norm(q[:3] - rest[:3]):.2e} m")
    assert angle < WELD_ATOL
    assert np.linalg.norm(q[:3] - rest[:3]) < 1.0e-3
