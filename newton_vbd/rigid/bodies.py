"""Per-body kernels of the rigid block descent (:mod:`newton_vbd.rigid.system` drives them).

:class:`BodyModel` (the solved bodies' mass, inertia and flags on the device), the prediction of
each body's inertial target and initial guess (:func:`predict_bodies`), the 6×6 Newton step of one
body on its local objective (:func:`solve_body`, launched per color by :func:`solve_color` and for
the bodies left uncolored by :func:`solve_serial`), velocities at the end of a step
(:func:`finalize_bodies`), the reset of the pose history, and the host-side validation of the
model's bodies (:func:`validate_bodies`). The objective and its conventions are in
:mod:`newton_vbd.rigid.system`'s docstring.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from newton import BodyFlags, Model

from ..config import INITIALIZATIONS
from ..types import BodyCoupling, world_gravity
from .contacts import RigidContactData, contact_block
from .joints import JointData, joint_block
from .math import body_com_world, quat_exp, quat_log, solve_block6, world_inertia
from .mimic import MimicData, mimic_block

wp.set_module_options({"enable_backward": False})

INIT_PREVIOUS, INIT_INERTIA, INIT_INERTIA_ACCELERATION, INIT_ADAPTIVE = range(4)
_INIT_MODE = {name: index for index, name in enumerate(INITIALIZATIONS)}

HOLD_PENDING, HOLD_STEP = 1, 2
"""``RigidSystem`` turned-kinematic flags: switched from solved at the last refresh; holding this step."""

_GYRO_ITERATIONS = 8  # fixed-point sweeps of the momentum-conserving rotation; error ~ (h|ω|)^8


@wp.struct
class BodyModel:
    mass: wp.array[float]  # [kg]
    inertia: wp.array[wp.mat33]  # about the COM, body frame [kg·m²]
    inv_inertia: wp.array[wp.mat33]
    com: wp.array[wp.vec3]  # COM in the body frame [m]
    world: wp.array[wp.int32]
    solved: wp.array[wp.int32]  # 1: dynamic block; 0: kinematic, moves with its velocity
    # Accumulated iterates (1 in scenes with ROD joints, see RigidSystem._accumulates): a step's
    # pose is (c₀ + Σ Δc, exp(Σ Δθ) q₀) from its initial guess, not the sweep-by-sweep product.
    accumulate: int
    guess: wp.array[wp.transform]  # (c₀, q₀): the COM and rotation of the initial guess
    offset: wp.array[wp.spatial_vector]  # (Σ Δc, Σ Δθ) of this step's sweeps [m, rad], world
    remainder: wp.array[wp.spatial_vector]  # what rounding the last written pose dropped [m, rad], world


# ---------------------------------------------------------------- kernels


@wp.func
def _pose_from_com(c: wp.vec3, q: wp.quat, com: wp.vec3) -> wp.transform:
    return wp.transform(c - wp.quat_rotate(q, com), q)


@wp.func
def kinematic_motion(c: wp.vec3, q: wp.quat, v: wp.vec3, omega: wp.vec3, dt: float):
    """(COM, rotation) of a body moving with its velocity (v, ω) over a step of ``dt`` from (c, q)."""
    return c + dt * v, wp.normalize(quat_exp(dt * omega) * q)


@wp.func
def kinematic_pose(X: wp.transform, com: wp.vec3, twist: wp.spatial_vector, dt: float) -> wp.transform:
    """The pose :func:`kinematic_motion` reaches from pose X (the kinematic step, differentiable)."""
    c, q = kinematic_motion(
        body_com_world(X, com), wp.transform_get_rotation(X), wp.spatial_top(twist), wp.spatial_bottom(twist), dt
    )
    return _pose_from_com(c, q, com)


@wp.kernel
def predict_bodies(
    # Model:
    bodies: BodyModel,
    gravity: wp.array[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    body_f: wp.array[wp.spatial_vector],
    history_valid: wp.array[wp.int32],
    body_q_end: wp.array[wp.transform],  # the poses at the end of the last step
    body_qd_end: wp.array[wp.spatial_vector],  # the velocities the last step wrote
    dt: float,
    mode: int,
    # Out:
    turned_kinematic: wp.array[wp.int32],  # in: HOLD_PENDING since it stopped being solved; out: HOLD_STEP
    target_com_out: wp.array[wp.vec3],
    target_rot_out: wp.array[wp.quat],
    body_q_out: wp.array[wp.transform],
    v_history: wp.array[wp.vec3],  # in: vᵗ⁻¹, out: vᵗ
    body_q_start_out: wp.array[wp.transform],
):
    """Inertial target (c̃, q̃) and the initial guess of every body (paper Sec. 3.7 per body), and
    the step-start poses the rate terms measure from (:meth:`RigidSystem.initialize`)."""
    b = wp.tid()
    X = body_q[b]
    body_q_start_out[b] = X
    q = wp.transform_get_rotation(X)
    com = bodies.com[b]
    c = body_com_world(X, com)
    v = wp.spatial_top(body_qd[b])
    omega = wp.spatial_bottom(body_qd[b])
    v_before = v_history[b]
    v_history[b] = v
    if bodies.solved[b] == 0:
        # Kinematic: the prescribed motion over the step is its target and its pose. The step starts
        # where the last one ended: a pose assigned since then is this step's motion.
        if history_valid[b] != 0:
            body_q_start_out[b] = body_q_end[b]
        if turned_kinematic[b] == HOLD_PENDING:
            # It was solved until now: a body_qd still the one the last step wrote is its dynamic
            # velocity, not a prescribed one, so it holds its pose (this step's output velocity is 0).
            turned_kinematic[b] = 0
            if wp.length_sq(body_qd[b] - body_qd_end[b]) == 0.0:
                turned_kinematic[b] = HOLD_STEP
                v = wp.vec3(0.0)
                omega = wp.vec3(0.0)
        c_kin, q_kin = kinematic_motion(c, q, v, omega, dt)
        target_com_out[b] = c_kin
        target_rot_out[b] = q_kin
        body_q_out[b] = _pose_from_com(c_kin, q_kin, com)
        return
    m = bodies.mass[b]
    a_ext = world_gravity(bodies.world[b], gravity) + wp.spatial_top(body_f[b]) / m
    # Free rotation conserving the world angular momentum L = I(q) ω over the step.
    momentum = world_inertia(q, bodies.inertia[b]) * omega
    w_free = omega
    for _ in range(_GYRO_ITERATIONS):
        w_free = world_inertia(quat_exp(dt * w_free) * q, bodies.inv_inertia[b]) * momentum
    q_free = wp.normalize(quat_exp(dt * w_free) * q)
    alpha = world_inertia(q_free, bodies.inv_inertia[b]) * wp.spatial_bottom(body_f[b])  # torque / I [rad/s²]
    c_inertia = c + dt * v
    target_com_out[b] = c_inertia + (dt * dt) * a_ext
    target_rot_out[b] = wp.normalize(quat_exp((dt * dt) * alpha) * q_free)

    ratio = float(1.0)  # the share of the external acceleration in the initial guess
    if mode == INIT_PREVIOUS:
        body_q_out[b] = X
        return
    elif mode == INIT_INERTIA:
        ratio = 0.0
    elif mode == INIT_ADAPTIVE:
        # ã = clamp(aᵗ · a_ext / ‖a_ext‖², 0, 1), aᵗ = (vᵗ − vᵗ⁻¹)/h: ≈1 in free flight, ≈0 resting.
        a_sq = wp.length_sq(a_ext)
        if history_valid[b] != 0 and a_sq > 0.0:
            ratio = wp.clamp(wp.dot((v - v_before) / dt, a_ext) / a_sq, 0.0, 1.0)
    c0 = c_inertia + (dt * dt * ratio) * a_ext
    q0 = wp.normalize(quat_exp((dt * dt * ratio) * alpha) * q_free)
    body_q_out[b] = _pose_from_com(c0, q0, com)


@wp.func
def _two_sum(a: float, b: float):
    """(s, e): s = fl(a + b) and its exact rounding error e = a + b − s (Knuth)."""
    total = a + b
    b_virtual = total - a
    return total, (a - (total - b_virtual)) + (b - b_virtual)


@wp.func
def _write_accumulated(
    b: int, bodies: BodyModel, step_c: wp.vec3, step_theta: wp.vec3, com: wp.vec3, body_q: wp.array[wp.transform]
):
    """body_q[b] = (c₀ + Σ Δc, exp(Σ Δθ) q₀), compensated: a float32 quaternion resolves ~1e-7 rad,
    and a sweep's or a step's rotation near a stiffly damped rod's equilibrium (Δθ ≈ τ h / kd) is
    smaller, so rounded into the pose it would be dropped every time and the rod would stop short of
    its equilibrium. The sum is kept in a vec3 near zero instead, and what rounding the written pose
    drops (two-sum, per component) is carried into the next step's sum: on average, nothing is lost."""
    offset = bodies.offset[b] + wp.spatial_vector(step_c, step_theta)
    bodies.offset[b] = offset
    X0 = bodies.guess[b]
    q0 = wp.transform_get_rotation(X0)
    c0 = wp.transform_get_translation(X0)
    theta = wp.spatial_bottom(offset)
    angle = wp.length(theta)
    # exp(θ) − 1 without cancellation: (sin(a/2) θ/a, −2 sin²(a/4))
    half_sin = 0.5
    if angle > 1.0e-4:
        half_sin = wp.sin(0.5 * angle) / angle
    quarter = wp.sin(0.25 * angle)
    d = wp.quat(half_sin * theta[0], half_sin * theta[1], half_sin * theta[2], -2.0 * quarter * quarter)
    dq = d * q0
    q = wp.quat(0.0, 0.0, 0.0, 0.0)
    q_error = wp.quat(0.0, 0.0, 0.0, 0.0)
    c = wp.vec3(0.0)
    c_error = wp.vec3(0.0)
    dc = wp.spatial_top(offset)
    for i in range(4):
        qi, ei = _two_sum(q0[i], dq[i])
        q[i] = qi
        q_error[i] = ei
    for i in range(3):
        ci, ei = _two_sum(c0[i], dc[i])
        c[i] = ci
        c_error[i] = ei
    # q_exact = q + ε = (1 + ε q⁻¹) q: a world rotation by 2 vec(ε q*) to first order
    r = q_error * wp.quat_inverse(q)
    bodies.remainder[b] = wp.spatial_vector(c_error, 2.0 * wp.vec3(r[0], r[1], r[2]))
    body_q[b] = _pose_from_com(c, q, com)


@wp.func
def solve_body(
    b: int,
    bodies: BodyModel,
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    contacts: RigidContactData,
    joints: JointData,
    mimics: MimicData,
    coupling: BodyCoupling,
    dt: float,
    friction_epsilon: float,
    body_q: wp.array[wp.transform],
):
    """One Newton step on G_b (module docstring), written to ``body_q[b]`` in place."""
    X = body_q[b]
    q = wp.transform_get_rotation(X)
    com = bodies.com[b]
    c = body_com_world(X, com)
    inv_h2 = 1.0 / (dt * dt)

    # Inertia: translational m/(2h²)‖c − c̃‖², rotational 1/(2h²) φᵀĨφ.
    w = bodies.mass[b] * inv_h2
    f = w * (target_com[b] - c)
    A = w * wp.identity(n=3, dtype=float)
    B = wp.mat33(0.0)
    q_target = target_rot[b]
    I_t = world_inertia(q_target, bodies.inertia[b]) * inv_h2
    tau = -(I_t * quat_log(q * wp.quat_inverse(q_target)))
    C = I_t

    # Particle coupling, linearized about the poses of clear_coupling().
    X_lin = coupling.pose[b]
    dc = c - body_com_world(X_lin, com)
    dth = quat_log(q * wp.quat_inverse(wp.transform_get_rotation(X_lin)))
    h_xx = coupling.h_xx[b]
    h_xt = coupling.h_xt[b]
    h_tt = coupling.h_tt[b]
    wrench = coupling.wrench[b]
    f += wp.spatial_top(wrench) - (h_xx * dc + h_xt * dth)
    tau += wp.spatial_bottom(wrench) - (wp.transpose(h_xt) * dc + h_tt * dth)
    A += h_xx
    B += h_xt
    C += h_tt

    start = contacts.body_offsets[b]
    for k in range(start, start + contacts.body_counts[b]):
        fe, te, Ae, Be, Ce = contact_block(contacts.body_entries[k], contacts, body_q, bodies.com, dt, friction_epsilon)
        f += fe
        tau += te
        A += Ae
        B += Be
        C += Ce
    for k in range(joints.body_offsets[b], joints.body_offsets[b + 1]):
        fe, te, Ae, Be, Ce = joint_block(joints.body_entries[k], joints, body_q, bodies.com, dt)
        f += fe
        tau += te
        A += Ae
        B += Be
        C += Ce
    for k in range(mimics.body_offsets[b], mimics.body_offsets[b + 1]):
        fe, te, Ae, Be, Ce = mimic_block(mimics.body_entries[k], b, mimics, body_q, bodies.com)
        f += fe
        tau += te
        A += Ae
        B += Be
        C += Ce

    step_c, step_theta = solve_block6(A, B, C, f, tau)
    if bodies.accumulate != 0:
        _write_accumulated(b, bodies, step_c, step_theta, com, body_q)
        return
    q_new = wp.normalize(quat_exp(step_theta) * q)
    body_q[b] = _pose_from_com(c + step_c, q_new, com)


@wp.kernel
def begin_accumulation(
    # Model:
    bodies: BodyModel,
    # State in:
    body_q: wp.array[wp.transform],
):
    """(c₀, q₀) of every body's initial guess, Σ Δ = what the last step's rounding dropped: the start
    of a step's accumulated iterates."""
    b = wp.tid()
    X = body_q[b]
    bodies.guess[b] = wp.transform(body_com_world(X, bodies.com[b]), wp.transform_get_rotation(X))
    bodies.offset[b] = bodies.remainder[b]


@wp.kernel
def solve_color(
    # Model:
    color: int,
    body_color: wp.array[wp.int32],
    bodies: BodyModel,
    contacts: RigidContactData,
    joints: JointData,
    mimics: MimicData,
    coupling: BodyCoupling,
    # State in:
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    dt: float,
    friction_epsilon: float,
    # Out (read and written in place):
    body_q: wp.array[wp.transform],
):
    """One thread per body; the bodies of ``color`` share no contact or joint, so they update in place."""
    b = wp.tid()
    if body_color[b] != color:
        return
    solve_body(b, bodies, target_com, target_rot, contacts, joints, mimics, coupling, dt, friction_epsilon, body_q)


@wp.kernel
def solve_serial(
    # Model:
    color: int,
    body_color: wp.array[wp.int32],
    color_report: wp.array[wp.int32],  # [1]: bodies in the serial color this step
    bodies: BodyModel,
    contacts: RigidContactData,
    joints: JointData,
    mimics: MimicData,
    coupling: BodyCoupling,
    # State in:
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    dt: float,
    friction_epsilon: float,
    # Out (read and written in place):
    body_q: wp.array[wp.transform],
):
    """One thread: the bodies of the serial color, one after another (Gauss–Seidel)."""
    if color_report[1] == 0:
        return
    for b in range(body_color.shape[0]):
        if body_color[b] == color:
            solve_body(
                b, bodies, target_com, target_rot, contacts, joints, mimics, coupling, dt, friction_epsilon, body_q
            )


@wp.kernel
def finalize_bodies(
    # Model:
    bodies: BodyModel,
    # State in:
    body_q_prev: wp.array[wp.transform],
    body_qd_prev: wp.array[wp.spatial_vector],
    body_q: wp.array[wp.transform],
    dt: float,
    # Out:
    body_qd_out: wp.array[wp.spatial_vector],
    history_valid: wp.array[wp.int32],
    turned_kinematic: wp.array[wp.int32],
    body_qd_end: wp.array[wp.spatial_vector],
):
    """v = (c − cᵗ)/h, ω = log(q qᵗ⁻¹)/h (implicit Euler); kinematic bodies keep their velocity
    (one that held its pose on its first step as such: 0)."""
    b = wp.tid()
    history_valid[b] = 1
    if bodies.solved[b] == 0:
        qd = body_qd_prev[b]
        if turned_kinematic[b] == HOLD_STEP:
            turned_kinematic[b] = 0
            qd = wp.spatial_vector()
        body_qd_out[b] = qd
        body_qd_end[b] = qd
        return
    X0 = body_q_prev[b]
    X1 = body_q[b]
    com = bodies.com[b]
    v = (body_com_world(X1, com) - body_com_world(X0, com)) / dt
    omega = quat_log(wp.transform_get_rotation(X1) * wp.quat_inverse(wp.transform_get_rotation(X0))) / dt
    body_qd_out[b] = wp.spatial_vector(v, omega)
    body_qd_end[b] = wp.spatial_vector(v, omega)


@wp.kernel
def absorb_pose_updates(
    # Model:
    bodies: BodyModel,
    history_valid: wp.array[wp.int32],
    body_q_end: wp.array[wp.transform],  # the poses at the end of the last step
    dt: float,
    # State in (updated in place):
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
):
    """A coupler's pose update of a solved body with a last step becomes motion of the coming step, as
    in Newton's SolverVBD: the body restarts where that step ended with the velocity that reaches the
    written pose over ``dt`` added (linear: of the COM)."""
    b = wp.tid()
    if bodies.solved[b] == 0 or history_valid[b] == 0:
        return
    X_end = body_q_end[b]
    X = body_q[b]
    com = bodies.com[b]
    dv = (body_com_world(X, com) - body_com_world(X_end, com)) / dt
    dw = quat_log(wp.transform_get_rotation(X) * wp.quat_inverse(wp.transform_get_rotation(X_end))) / dt
    body_qd[b] = body_qd[b] + wp.spatial_vector(dv, dw)
    body_q[b] = X_end


@wp.kernel
def reset_history_kernel(
    # Model:
    body_world: wp.array[wp.int32],
    model_q: wp.array[wp.transform],
    model_qd: wp.array[wp.spatial_vector],
    world_mask: wp.array[wp.bool],
    world_count: int,
    copy_q: int,
    copy_qd: int,
    # Out:
    history_valid: wp.array[wp.int32],
    q_out: wp.array[wp.transform],
    qd_out: wp.array[wp.spatial_vector],
):
    """Forget the velocity history (and restore the model's body state) in the selected worlds."""
    b = wp.tid()
    if world_mask:
        w = body_world[b]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    history_valid[b] = 0
    if copy_q != 0:
        q_out[b] = model_q[b]
    if copy_qd != 0:
        qd_out[b] = model_qd[b]


# ---------------------------------------------------------------- host side


def validate_bodies(model: Model) -> np.ndarray:
    """The solved-body mask of ``model`` (dynamic with mass > 0, not kinematic); raises ``ValueError`` on bad bodies."""
    n = model.body_count
    if n == 0:
        return np.zeros(0, np.int32)
    labels = list(getattr(model, "body_label", [])) or [""] * n
    flags = model.body_flags.numpy()
    mass = model.body_mass.numpy()
    inertia = model.body_inertia.numpy().astype(np.float64)
    q = model.body_q.numpy()
    kinematic = (flags & int(BodyFlags.KINEMATIC)) != 0
    dynamic = ((flags & int(BodyFlags.DYNAMIC)) != 0) & ~kinematic
    # A dynamic body of mass 0 is not solved, as in Newton's SolverVBD (inverse mass 0): it holds its
    # pose (moving with its body_qd, like a kinematic body) and the others collide against it.
    solved = dynamic & (mass != 0.0)
    for b in range(n):
        if not np.isfinite(q[b]).all() or abs(np.linalg.norm(q[b, 3:]) - 1.0) > 1e-3:
            raise ValueError(f"body {b} {labels[b]!r} has a non-finite pose or a non-unit quaternion: {q[b].tolist()}")
        if not dynamic[b]:
            continue
        if not (np.isfinite(mass[b]) and mass[b] >= 0.0):
            raise ValueError(
                f"body {b} {labels[b]!r} is dynamic but has mass {mass[b]}: add shapes with density > 0 or pass "
                "mass= and inertia= to add_body/add_link (mass 0 holds the body in place, as in Newton), "
                "or make it kinematic (is_kinematic=True)"
            )
        if not solved[b]:
            continue
        inertia_b = inertia[b]
        if (
            not np.isfinite(inertia_b).all()
            or np.abs(inertia_b - inertia_b.T).max() > 1e-6 * max(np.abs(inertia_b).max(), 1e-30)
            or np.linalg.eigvalsh(0.5 * (inertia_b + inertia_b.T)).min() <= 0.0
        ):
            raise ValueError(
                f"body {b} {labels[b]!r} has an inertia that is not symmetric positive definite "
                f"({inertia_b.tolist()}): give it shapes with volume or pass a valid inertia="
            )
    return solved.astype(np.int32)
