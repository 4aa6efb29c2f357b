"""The implicit adjoint of a rigid step: dynamic bodies on joints with drives (issue 31, item 1).

What a converged rigid step satisfies. With ``RigidConfig.joint_augmented_lagrangian`` (the
default) each joint's multiplier update λ ← λ + K (C − αC₀) stops moving only where C(x*) = αC₀,
so the step's limit is the KKT point of the bodies' implicit-Euler objective (paper Sec. 6.2, the
terms of :mod:`newton_vbd.rigid.system`) under hard joints, whatever the stiffness K, its cap, its
growth and the multipliers' warm start were:

    f_b(x*) − Σ_j J_jᵀ λ_j = 0     (every solved body b: its force and torque, 6 rows)
    ρ_j(x*) = 0                   (every joint j: its locked rows, ≤ 6)

f_b = m/h² (c̃ − c) and −Ĩ log(q q̃⁻¹)/h² (the inertia, with the targets c̃, q̃ of gravity, xᵗ, vᵗ,
``state.body_f`` and ``Control.joint_f``, :func:`~newton_vbd.rigid.bodies.predict_bodies`), plus
−e'(s) ∂s of every drive and passive spring on a free axis (:func:`~newton_vbd.rigid.joint_axes.axis_energy`).
The joints' structural damper acts along the locked directions only, which the multiplier absorbs:
it does not move x*. The locked rows ρ_j are the forward's own residuals C − αC₀
(:func:`~newton_vbd.rigid.joints.locked_frame_residual`, C₀ at the step start), in the components
that are independent: all three of the point's d = o_c − o_p and of the weld's mismatch (world); of
a prismatic's P d and of a hinge's a_p × a_c, those along the parent frame's two locked axes
(the third component is identically zero, as in the forward).

The backward differentiates that system implicitly. With z = (δ, λ) (δ: each body's tangent
(Δc, δθ) at x*, ``q = exp(δθ) q*``), F(z; θ) = 0 the rows above and y the step's outputs
(``body_q``, ``body_qd = ((c − cᵗ)/h, log(q qᵗ⁻¹)/h)``):

    Mᵀ μ = (∂y/∂δ)ᵀ ȳ,    M = ∂F/∂z at (0, λ*)       (dense, float64, on the device)
    θ̄ += (∂y/∂θ)ᵀ ȳ − (∂F/∂θ)ᵀ μ

Row k of M is Warp's adjoint of the residual kernel's copy k of the system (N = 6 × bodies + 6 ×
joints copies), seeded with the unit row k, run only over the terms that write row k (a static
row → terms table for the joints and axes, each body's contact list; the inertia blocks in closed
form, :func:`kkt_inertia_blocks`); λ* is the least-squares multiplier of the body rows at x* (the
forward's multipliers measure the same forces in other components). Unused rows (a hinge's
third, a free joint's, a body not solved) are identity rows, so M is square and regular. θ: the
step-start ``body_q`` / ``body_qd`` / ``body_f``, ``body_mass``, ``body_inertia`` and
``body_inv_inertia`` (the forward reads both), ``gravity``, ``Control.joint_target_q`` /
``joint_target_qd`` / ``joint_f``, the drive gains ``joint_target_ke`` / ``joint_target_kd``, and
the contacts' ``shape_material_mu`` / ``_ke`` / ``_kd``.

Kinematic and massless bodies move with their velocity over the step (their rows are identity
rows; their step-start pose and velocity reach the loss through the joints): a pose written into
such a body's ``body_q`` between steps is differentiated as its step-start pose, not as the motion
the forward makes of it. Scope (:meth:`RigidStepAdjoint.unsupported` names the rest): REVOLUTE,
PRISMATIC, BALL, FIXED and D6 joints with at most one free angular axis, drives, passive
springs and limits (a limit that pushes at x* is the material spring ke (s − b) + kd ṡ its
multiplier converges to; which limits push is held at x*), ``Control.joint_f``, and body–shape
and body–body contacts with friction (the forward's penalty forces, the contact set, normals and
body-frame points held at the step start, the step-start penetration and anchors recomputed from
the step-start poses; the materials from the shapes', so ``shape_material_*`` get gradients); no
mimics, no particles. The dense solve costs O(N³) on one device thread over the unknowns that joints and
contacts couple (a body that touches nothing this step is solved as its own 6×6 block): small
articulations only (a gripper, an arm), a block-sparse solve is the way to more.
Graph capture: the record copies (allocations) and the backward only launches kernels.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from newton import JointType

from ..rigid.bodies import kinematic_pose
from ..rigid.contacts import RigidContactData, contact_side_block
from ..rigid.joint_axes import (
    AXIS_EULER,
    AXIS_HINGE,
    axis_coordinate,
    axis_energy,
    joint_force_inputs,
    joint_force_wrench,
    unwind,
)
from ..rigid.joints import (
    JOINT_DISTANCE,
    JOINT_FIXED,
    JOINT_GENERIC,
    JOINT_REVOLUTE,
    JOINT_ROD,
    JointData,
    fixed_mismatch,
    locked_frame_residual,
)
from ..rigid.math import body_com_world, quat_exp, quat_log, world_inertia
from ..types import world_gravity
from .step import _copy_struct, _empty_struct, read_stats

wp.set_module_options({"enable_backward": True})

_GYRO_ITERATIONS = 8  # as newton_vbd.rigid.bodies: the targets are recomputed with the forward's arithmetic
ROWS = 6  # unknowns per body (Δc, δθ) and constraint slots per joint (linear 3, angular 3)
MAX_UNKNOWNS = 600
"""The largest KKT system the backward solves (N = 6 × (bodies + joints)): its dense matrices take
~30 N² bytes and its one-thread LU N³/3 operations (600: ~10 MB, ~0.1 s a step on a CPU core)."""


# ---------------------------------------------------------------- the step's targets (differentiable)


@wp.kernel
def joint_f_wrenches(
    # Model:
    joint_type: wp.array[wp.int32],
    joint_enabled: wp.array[wp.bool],
    joint_parent: wp.array[wp.int32],
    joint_child: wp.array[wp.int32],
    joint_X_p: wp.array[wp.transform],
    joint_X_c: wp.array[wp.transform],
    joint_qd_start: wp.array[wp.int32],
    joint_dof_dim: wp.array2d[wp.int32],
    joint_axis: wp.array[wp.vec3],
    body_com: wp.array[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
    joint_f: wp.array[float],
    # Out:
    body_f_out: wp.array[wp.spatial_vector],
):
    """The forward's ``joint_force_wrenches``, in this module so it has an adjoint."""
    joint_force_wrench(
        wp.tid(),
        joint_type,
        joint_enabled,
        joint_parent,
        joint_child,
        joint_X_p,
        joint_X_c,
        joint_qd_start,
        joint_dof_dim,
        joint_axis,
        body_com,
        body_q,
        joint_f,
        body_f_out,
    )


@wp.kernel
def body_targets(
    # Model:
    body_mass: wp.array[float],
    body_inertia: wp.array[wp.mat33],
    body_inv_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_world: wp.array[wp.int32],
    body_solved: wp.array[wp.int32],
    gravity: wp.array[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    body_f: wp.array[wp.spatial_vector],
    dt: float,
    # Out:
    target_com_out: wp.array[wp.vec3],
    target_rot_out: wp.array[wp.quat],
):
    """(c̃, q̃) of every solved body, the arithmetic of :func:`~newton_vbd.rigid.bodies.predict_bodies`
    (the others' are unused: their step is their prescribed motion, :func:`_pose`)."""
    b = wp.tid()
    X = body_q[b]
    q = wp.transform_get_rotation(X)
    c = body_com_world(X, body_com[b])
    if body_solved[b] == 0:
        target_com_out[b] = c
        target_rot_out[b] = q
        return
    v = wp.spatial_top(body_qd[b])
    omega = wp.spatial_bottom(body_qd[b])
    a_ext = world_gravity(body_world[b], gravity) + wp.spatial_top(body_f[b]) / body_mass[b]
    momentum = world_inertia(q, body_inertia[b]) * omega
    w_free = omega
    for _ in range(_GYRO_ITERATIONS):
        w_free = world_inertia(quat_exp(dt * w_free) * q, body_inv_inertia[b]) * momentum
    q_free = wp.normalize(quat_exp(dt * w_free) * q)
    alpha = world_inertia(q_free, body_inv_inertia[b]) * wp.spatial_bottom(body_f[b])
    target_com_out[b] = c + dt * v + (dt * dt) * a_ext
    target_rot_out[b] = wp.normalize(quat_exp((dt * dt) * alpha) * q_free)


# ---------------------------------------------------------------- the KKT rows


@wp.func
def _moved(X: wp.transform, com: wp.vec3, d: wp.spatial_vector) -> wp.transform:
    """Pose X moved by the tangent d = (Δc, δθ) (COM shift, world rotation on the left; first order in δθ)."""
    q = wp.transform_get_rotation(X)
    theta = 0.5 * wp.spatial_bottom(d)
    q_new = wp.normalize(wp.quat(theta[0], theta[1], theta[2], 1.0) * q)
    c_new = body_com_world(X, com) + wp.spatial_top(d)
    return wp.transform(c_new - wp.quat_rotate(q_new, com), q_new)


@wp.struct
class StepStart:
    """What the rows read of the step start: poses, velocities, which bodies are solved."""

    body_q: wp.array[wp.transform]
    body_qd: wp.array[wp.spatial_vector]
    solved: wp.array[wp.int32]
    dt: float


@wp.func
def _pose(
    k: int,
    b: int,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    delta: wp.array2d[wp.spatial_vector],
    start: StepStart,
):
    """Body b's pose in copy k: x* moved by δ (solved), or its prescribed motion over the step from the
    step start (kinematic and massless bodies, :func:`~newton_vbd.rigid.bodies.kinematic_pose`)."""
    if start.solved[b] == 0:
        return kinematic_pose(start.body_q[b], body_com[b], start.body_qd[b], start.dt)
    return _moved(body_q[b], body_com[b], delta[k, b])


@wp.func
def _anchor_frames(
    k: int,
    j: int,
    joints: JointData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    delta: wp.array2d[wp.spatial_vector],
    start: StepStart,
):
    """(F_p, F_c, c_p, c_c) of joint j at the moved poses of copy k (c_p = F_p's origin for the world)."""
    parent = joints.parent[j]
    child = joints.child[j]
    X_parent = wp.transform_identity()
    if parent >= 0:
        X_parent = _pose(k, parent, body_q, body_com, delta, start)
    F_p = X_parent * joints.X_p[j]
    c_p = wp.transform_get_translation(F_p)
    if parent >= 0:
        c_p = body_com_world(X_parent, body_com[parent])
    X_child = _pose(k, child, body_q, body_com, delta, start)
    return F_p, X_child * joints.X_c[j], c_p, body_com_world(X_child, body_com[child])


@wp.func
def _start_frames(j: int, joints: JointData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    parent = joints.parent[j]
    X_parent = wp.transform_identity()
    c_p = wp.vec3(0.0)
    if parent >= 0:
        X_parent = body_q[parent]
    F_p = X_parent * joints.X_p[j]
    c_p = wp.transform_get_translation(F_p)
    if parent >= 0:
        c_p = body_com_world(X_parent, body_com[parent])
    X_child = body_q[joints.child[j]]
    return F_p, X_child * joints.X_c[j], c_p, body_com_world(X_child, body_com[joints.child[j]])


@wp.func
def _add_wrench(F: wp.array2d[float], k: int, b: int, f: wp.vec3, t: wp.vec3, solved: wp.array[wp.int32]):
    """F[k]'s rows of body b += (f, t); none for the world and for bodies not solved (their rows are
    identity rows: nothing else reads their δ, and their λ* must not fit forces they do not balance)."""
    if b >= 0 and solved[b] != 0:
        for i in range(3):
            wp.atomic_add(F, k, ROWS * b + i, f[i])
            wp.atomic_add(F, k, ROWS * b + 3 + i, t[i])


@wp.func
def _perpendicular(a: wp.vec3) -> wp.vec3:
    e = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(a[0]) > 0.9:
        e = wp.vec3(0.0, 1.0, 0.0)
    return wp.normalize(wp.cross(a, e))


@wp.func
def _locked_axis(axes: wp.mat33, free: int, i: int) -> wp.vec3:
    """The i-th locked direction (free ≤ i < 3) of a joint whose first ``free`` rows of ``axes`` are its
    free axes (joint frame): the orthonormal complement, constant in the joint frame."""
    e = wp.vec3(0.0)
    e[i] = 1.0
    if free == 1:
        b1 = _perpendicular(axes[0])
        e = b1
        if i == 2:
            e = wp.cross(axes[0], b1)
    elif free == 2:
        e = wp.normalize(wp.cross(axes[0], axes[1]))
    return e


@wp.func
def _angular_mode(j: int, joints: JointData) -> int:
    """0: weld (3 rows), 1: hinge (2 rows), 3: none (BALL; D6 with 3 free axes)."""
    kind = joints.kind[j]
    if kind == JOINT_GENERIC:
        return joints.ang_free[j]
    if kind == JOINT_FIXED:
        return 0
    if kind == JOINT_REVOLUTE:
        return 1
    return 3


@wp.func
def _joint_rows(
    k: int,
    j: int,
    row0: int,
    joints: JointData,
    enabled: wp.array[wp.bool],
    body_q: wp.array[wp.transform],
    start: StepStart,
    body_com: wp.array[wp.vec3],
    delta: wp.array2d[wp.spatial_vector],
    lam: wp.array2d[float],
    F: wp.array2d[float],
):
    """Joint j's six slots ρ (identity rows λ where unused) and its −Jᵀλ on both bodies (exact J)."""
    slot = ROWS * j
    if not enabled[joints.model_joint[j]]:
        for i in range(ROWS):
            wp.atomic_add(F, k, row0 + slot + i, lam[k, slot + i])
        return
    F_p, F_c, c_p, c_c = _anchor_frames(k, j, joints, body_q, body_com, delta, start)
    # The step-start residual αC₀ (the forward's residual0), from the step-start poses.
    S_p, S_c, s_cp, s_cc = _start_frames(j, joints, start.body_q, body_com)
    C0_lin, C0_ang = locked_frame_residual(j, joints, S_p, S_c)
    alpha = joints.stabilization
    q_p = wp.transform_get_rotation(F_p)
    q_c = wp.transform_get_rotation(F_c)
    o_p = wp.transform_get_translation(F_p)
    o_c = wp.transform_get_translation(F_c)
    r_p = o_p - c_p
    r_c = o_c - c_c
    e = o_c - o_p - alpha * C0_lin
    f_c = wp.vec3(0.0)
    t_c = wp.vec3(0.0)
    f_p = wp.vec3(0.0)
    t_p = wp.vec3(0.0)
    kind = joints.kind[j]
    generic = kind == JOINT_GENERIC
    for i in range(3):
        li = lam[k, slot + i]
        active = True
        w = wp.vec3(0.0)
        w[i] = 1.0
        if generic:
            active = i >= joints.lin_free[j]
            w = wp.quat_rotate(q_p, _locked_axis(joints.lin_axes[j], joints.lin_free[j], i))
        if active:
            wp.atomic_add(F, k, row0 + slot + i, wp.dot(w, e))
            f_c -= li * w
            t_c -= li * wp.cross(r_c, w)
            f_p += li * w
            t_p += li * wp.cross(r_p, w)
            if generic:  # the rail turns with the parent: ∂(w · e)/∂θ_p ∋ w × e
                t_p -= li * wp.cross(w, e)
        else:
            wp.atomic_add(F, k, row0 + slot + i, li)
    mode = _angular_mode(j, joints)
    if mode == 0:
        C = fixed_mismatch(q_p, q_c) - alpha * C0_ang
        lam_ang = wp.vec3(lam[k, slot + 3], lam[k, slot + 4], lam[k, slot + 5])
        J_p = wp.mat33(0.0)
        J_c = wp.mat33(0.0)
        for i in range(3):
            ei = wp.vec3(0.0)
            ei[i] = 1.0
            p = wp.skew(wp.quat_rotate(q_p, ei))
            c = wp.skew(wp.quat_rotate(q_c, ei))
            J_p += 0.5 * (c * p)
            J_c -= 0.5 * (p * c)
            wp.atomic_add(F, k, row0 + slot + 3 + i, C[i])
        t_p -= wp.transpose(J_p) * lam_ang
        t_c -= wp.transpose(J_c) * lam_ang
    elif mode == 1:
        a = joints.axis[j]
        b1 = _perpendicular(a)
        b2 = wp.cross(a, b1)
        if generic:
            a = joints.ang_axes[j][0]
            b1 = _perpendicular(a)
            b2 = wp.cross(a, b1)
        a_p = wp.quat_rotate(q_p, a)
        a_c = wp.quat_rotate(q_c, a)
        C = wp.cross(a_p, a_c) - alpha * C0_ang
        J_p = wp.skew(a_c) * wp.skew(a_p)
        J_c = -(wp.skew(a_p) * wp.skew(a_c))
        wp.atomic_add(F, k, row0 + slot + 3, lam[k, slot + 3])
        for i in range(2):
            t = wp.quat_rotate(q_p, b1)
            if i == 1:
                t = wp.quat_rotate(q_p, b2)
            li = lam[k, slot + 4 + i]
            wp.atomic_add(F, k, row0 + slot + 4 + i, wp.dot(t, C))
            t_p -= li * (wp.transpose(J_p) * t + wp.cross(t, C))
            t_c -= li * (wp.transpose(J_c) * t)
    else:
        for i in range(3):
            wp.atomic_add(F, k, row0 + slot + 3 + i, lam[k, slot + 3 + i])
    _add_wrench(F, k, joints.child[j], f_c, t_c, start.solved)
    _add_wrench(F, k, joints.parent[j], f_p, t_p, start.solved)


@wp.func
def _limit_force(s: float, moved: float, limit: wp.vec4, dt: float) -> float:
    """The converged limit row's force: its multiplier's fixed point μ = K e makes it the material's,
    ke (s − b) + kd (s − s_t)/h (:func:`~newton_vbd.rigid.joint_axes.limit_row`), where it pushes into
    its bound's side at x* (the active set held there, as the contact set is)."""
    if limit[2] <= 0.0:
        return 0.0
    sigma = float(1.0)
    bound = limit[1]
    if s - limit[0] <= limit[1] - s:
        sigma = -1.0
        bound = limit[0]
    force = limit[2] * (s - bound) + limit[3] / dt * moved
    if sigma * force > 0.0:
        return force
    return 0.0


@wp.struct
class ContactShapes:
    """The two shapes of each contact slot (Newton's ``rigid_contact_shape0/1`` of the step) and the
    model's materials, so the contacts' (k_e, k_d, μ) carry adjoints to ``shape_material_*``."""

    shape0: wp.array[wp.int32]
    shape1: wp.array[wp.int32]
    ke: wp.array[float]
    kd: wp.array[float]
    mu: wp.array[float]
    default_ke: float  # RigidConfig.contact_stiffness, for a shape with k_e ≤ 0


@wp.func
def _material(i: int, shapes: ContactShapes) -> wp.vec3:
    """(k_e, k_d, μ) of contact slot i, the averaging of :func:`~newton_vbd.rigid.contacts.prepare_contacts`."""
    s0 = shapes.shape0[i]
    s1 = shapes.shape1[i]
    ke0 = shapes.ke[s0]
    ke1 = shapes.ke[s1]
    if ke0 <= 0.0:
        ke0 = shapes.default_ke
    if ke1 <= 0.0:
        ke1 = shapes.default_ke
    mu = wp.sqrt(wp.max(shapes.mu[s0], 0.0) * wp.max(shapes.mu[s1], 0.0))
    kd = wp.max(0.5 * (shapes.kd[s0] + shapes.kd[s1]), 0.0)
    return wp.vec3(0.5 * (ke0 + ke1), kd, mu)


@wp.func
def _contact_rows(
    k: int,
    b: int,
    contacts: RigidContactData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    delta: wp.array2d[wp.spatial_vector],
    start: StepStart,
    friction_epsilon: float,
    shapes: ContactShapes,
    scale: float,
    F: wp.array2d[float],
):
    """The force and torque on body b of each contact in its list (the forward's contact_block, one side
    each: every solved side of a contact is in its body's list once), the step-start penetration and
    anchors recomputed from the step-start poses (so they carry their adjoints)."""
    first = contacts.body_offsets[b]
    for e in range(first, first + contacts.body_counts[b]):
        entry = contacts.body_entries[e]
        i = entry // 2
        side = entry - 2 * i
        pair = contacts.body[i]
        X0 = wp.transform_identity()
        X1 = wp.transform_identity()
        S0 = wp.transform_identity()
        S1 = wp.transform_identity()
        if pair[0] >= 0:
            X0 = _pose(k, pair[0], body_q, body_com, delta, start)
            S0 = start.body_q[pair[0]]
        if pair[1] >= 0:
            X1 = _pose(k, pair[1], body_q, body_com, delta, start)
            S1 = start.body_q[pair[1]]
        p0 = wp.transform_point(S0, contacts.point0[i])
        p1 = wp.transform_point(S1, contacts.point1[i])
        penetration_start = wp.max(contacts.margin[i] - wp.dot(contacts.normal[i], p1 - p0), 0.0)
        a0 = wp.transform_point(S0, contacts.anchor0[i])
        a1 = wp.transform_point(S1, contacts.anchor1[i])
        f, tau, A, B, C = contact_side_block(
            i,
            side,
            contacts,
            X0,
            X1,
            a0,
            a1,
            penetration_start,
            _material(i, shapes),
            body_com[b],
            start.dt,
            friction_epsilon,
        )
        _add_wrench(F, k, b, scale * f, scale * tau, start.solved)


@wp.func
def _inertia_rows(
    k: int,
    b: int,
    body_mass: wp.array[float],
    body_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    start: StepStart,
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    dt: float,
    scales: wp.array[float],
    body_q: wp.array[wp.transform],
    delta: wp.array2d[wp.spatial_vector],
    F: wp.array2d[float],
):
    """Body b's inertia rows in copy k (identity rows for a body not solved)."""
    if body_solved[b] == 0:
        for i in range(ROWS):
            wp.atomic_add(F, k, ROWS * b + i, delta[k, b][i])
        return
    X = _pose(k, b, body_q, body_com, delta, start)
    q = wp.transform_get_rotation(X)
    inv_h2 = 1.0 / (dt * dt)
    f = (body_mass[b] * inv_h2) * (target_com[b] - body_com_world(X, body_com[b]))
    q_target = target_rot[b]
    tau = -((world_inertia(q_target, body_inertia[b]) * inv_h2) * quat_log(q * wp.quat_inverse(q_target)))
    _add_wrench(F, k, b, scales[0] * f, scales[0] * tau, start.solved)


@wp.func
def _log_jacobian_inverse(phi: wp.vec3) -> wp.mat33:
    """∂ log(exp(δ) r)/∂δ at δ = 0 for the rotation r = exp(φ): SO(3)'s inverse left Jacobian
    J_l⁻¹(φ) = I − ½[φ]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [φ]×², θ = |φ| (the last factor → 1/12)."""
    theta = wp.length(phi)
    P = wp.skew(phi)
    c = 1.0 / 12.0 + theta * theta / 720.0
    if theta > 1.0e-2:
        c = 1.0 / (theta * theta) - (1.0 + wp.cos(theta)) / (2.0 * theta * wp.sin(theta))
    return wp.identity(3, float) - 0.5 * P + c * (P * P)


@wp.kernel(enable_backward=False)
def kkt_inertia_blocks(
    body_mass: wp.array[float],
    body_inertia: wp.array[wp.mat33],
    body_solved: wp.array[wp.int32],
    target_rot: wp.array[wp.quat],
    body_q: wp.array[wp.transform],  # x*
    dt: float,
    scales: wp.array[float],
    # Out:
    adj_delta: wp.array2d[wp.spatial_vector],  # M's rows by copy (as the Jacobian's adjoint passes leave them)
):
    """The Jacobian's inertia terms, each body's 6×6 block of M = ∂F/∂δ at δ = 0 in closed form:
    ∂f/∂Δc = −m/h² I, ∂τ/∂δθ = −Ĩ/h² J_l⁻¹(log(q* q̃⁻¹)) (:func:`_inertia_rows`; identity rows for a
    body not solved), added into the rows k = 6b … 6b + 5 of body b's column block."""
    b = wp.tid()
    r0 = ROWS * b
    if body_solved[b] == 0:
        for i in range(ROWS):
            e = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0))
            e[i] = 1.0
            adj_delta[r0 + i, b] = adj_delta[r0 + i, b] + e
        return
    inv_h2 = scales[0] / (dt * dt)
    q_target = target_rot[b]
    q = wp.transform_get_rotation(body_q[b])
    T = -(world_inertia(q_target, body_inertia[b]) * inv_h2) * _log_jacobian_inverse(
        quat_log(q * wp.quat_inverse(q_target))
    )
    for i in range(3):
        e = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0))
        e[i] = -body_mass[b] * inv_h2
        adj_delta[r0 + i, b] = adj_delta[r0 + i, b] + e
        t = wp.spatial_vector(wp.vec3(0.0), wp.vec3(T[i, 0], T[i, 1], T[i, 2]))
        adj_delta[r0 + 3 + i, b] = adj_delta[r0 + 3 + i, b] + t


@wp.kernel
def kkt_inertia_rows(
    body_mass: wp.array[float],
    body_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    start: StepStart,
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    dt: float,
    scales: wp.array[float],
    body_q: wp.array[wp.transform],
    delta: wp.array2d[wp.spatial_vector],
    # Out:
    F: wp.array2d[float],
):
    """The inertia terms of copy 0, thread b (the residual and the contraction; kkt_residual has the
    others, kkt_inertia_blocks their Jacobian)."""
    b = wp.tid()
    _inertia_rows(
        0,
        b,
        body_mass,
        body_inertia,
        body_com,
        body_solved,
        start,
        target_com,
        target_rot,
        dt,
        scales,
        body_q,
        delta,
        F,
    )


@wp.kernel
def kkt_contact_rows(
    body_com: wp.array[wp.vec3],
    start: StepStart,
    contacts: RigidContactData,
    friction_epsilon: float,
    shapes: ContactShapes,
    scales: wp.array[float],
    body_q: wp.array[wp.transform],
    delta: wp.array2d[wp.spatial_vector],
    # Out:
    F: wp.array2d[float],
):
    """The Jacobian's contact terms: thread k (a body row), copy k, the contacts of the row's body."""
    k = wp.tid()
    _contact_rows(k, k // ROWS, contacts, body_q, body_com, delta, start, friction_epsilon, shapes, scales[3], F)


@wp.kernel
def kkt_residual(
    # Model:
    body_mass: wp.array[float],
    body_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    joints: JointData,
    enabled: wp.array[wp.bool],
    axis_joint: wp.array[wp.int32],
    target_ke: wp.array[float],  # model.joint_target_ke (by DOF)
    target_kd: wp.array[float],
    # State in:
    start: StepStart,
    target_com: wp.array[wp.vec3],
    target_rot: wp.array[wp.quat],
    axis_reference: wp.array[float],  # the forward's axis_start of this step (hinge winding)
    target_q: wp.array[float],
    target_qd: wp.array[float],
    contacts: RigidContactData,  # the step's rigid contacts (set, normals, points: held)
    friction_epsilon: float,
    shapes: ContactShapes,
    dt: float,
    scales: wp.array[float],  # [inertia, drives, limits, contacts]: 1, or 0 where a test drops it (.drop)
    # The linearization point x* and the unknowns of each copy k:
    body_q: wp.array[wp.transform],
    delta: wp.array2d[wp.spatial_vector],
    lam: wp.array2d[float],
    row_terms: wp.array2d[wp.int32],  # thread (k, s) runs term row_terms[k, s] of copy k (-1: none)
    # Out:
    F: wp.array2d[float],
):
    """F[k] += one term's rows (module docstring): thread (k, t), t over bodies, joints, axes, then each
    body's contacts. The Jacobian's launch, thread (k, s), runs copy k's s-th term that writes row k
    (copy k is seeded with the unit row k only: the terms that do not write it have no adjoint there)."""
    k, t = wp.tid()
    nb = body_q.shape[0]
    nj = joints.parent.shape[0]
    na = axis_joint.shape[0]
    t = row_terms[k, t]
    if t < 0:
        return
    if t >= nb + nj + na:
        _contact_rows(
            k, t - nb - nj - na, contacts, body_q, body_com, delta, start, friction_epsilon, shapes, scales[3], F
        )
        return
    row0 = ROWS * nb
    if t < nb:  # the inertia terms: kkt_inertia_rows, kkt_inertia_blocks
        return
    if t < nb + nj:
        _joint_rows(k, t - nb, row0, joints, enabled, body_q, start, body_com, delta, lam, F)
        return
    a = t - nb - nj
    j = axis_joint[a]
    if not enabled[joints.model_joint[j]]:
        return
    F_p, F_c, c_p, c_c = _anchor_frames(k, j, joints, body_q, body_com, delta, start)
    S_p, S_c, s_cp, s_cc = _start_frames(j, joints, start.body_q, body_com)
    angular = joints.axis_angular[a]
    u = joints.axis_dir[a]
    perp = joints.axis_perp[a]
    euler = joints.axis_euler[a]
    s_t, sl, sa = axis_coordinate(1, S_p, S_c, s_cp, s_cc, u, perp, angular, euler)
    s, jl_c, ja_c = axis_coordinate(1, F_p, F_c, c_p, c_c, u, perp, angular, euler)
    s_p, jl_p, ja_p = axis_coordinate(0, F_p, F_c, c_p, c_c, u, perp, angular, euler)
    if angular == AXIS_HINGE:
        s_t = unwind(s_t, axis_reference[a])
        s = unwind(s, s_t)
    dof = joints.axis_qd_index[a]
    limit = joints.axis_limit[a]
    target = target_q[joints.axis_q_index[a]]
    if limit[2] > 0.0:  # as axis_step_start: a limited axis's target is clamped into its range
        target = wp.clamp(target, limit[0], limit[1])
    g, kk = axis_energy(
        s,
        s_t,
        angular,
        wp.vec4(0.0),
        joints.axis_mode[a],
        wp.vec2(target_ke[dof], target_kd[dof]),
        wp.vec2(target, target_qd[dof]),
        joints.axis_passive[a],
        0.0,
        0.0,
        dt,
    )
    g += scales[2] * _limit_force(s, s - s_t, limit, dt)
    g *= scales[1]
    _add_wrench(F, k, joints.child[j], -g * jl_c, -g * ja_c, start.solved)
    _add_wrench(F, k, joints.parent[j], -g * jl_p, -g * ja_p, start.solved)


@wp.kernel
def step_outputs(
    # Model:
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    # State in:
    body_q_start: wp.array[wp.transform],
    body_qd_start: wp.array[wp.spatial_vector],
    body_q: wp.array[wp.transform],  # x*
    delta: wp.array[wp.spatial_vector],
    dt: float,
    # Out:
    body_q_out: wp.array[wp.transform],
    body_qd_out: wp.array[wp.spatial_vector],
):
    """The step's outputs at x* moved by δ: its poses and :func:`~newton_vbd.rigid.bodies.finalize_bodies`'s
    velocities; a body not solved moves with its velocity, which it keeps."""
    b = wp.tid()
    com = body_com[b]
    if body_solved[b] == 0:
        body_q_out[b] = kinematic_pose(body_q_start[b], com, body_qd_start[b], dt)
        body_qd_out[b] = body_qd_start[b]
        return
    X = _moved(body_q[b], com, delta[b])
    X0 = body_q_start[b]
    v = (body_com_world(X, com) - body_com_world(X0, com)) / dt
    omega = quat_log(wp.transform_get_rotation(X) * wp.quat_inverse(wp.transform_get_rotation(X0))) / dt
    body_q_out[b] = X
    body_qd_out[b] = wp.spatial_vector(v, omega)


# ---------------------------------------------------------------- the dense solves


@wp.func
def _entry(adj_delta: wp.array2d[wp.spatial_vector], adj_lam: wp.array2d[float], k: int, col: int):
    """M[k, col] = ∂F_k/∂z_col: the adjoint of copy k (seeded with the unit row k) in column col."""
    nd = adj_delta.shape[1] * ROWS
    if col < nd:
        return wp.float64(adj_delta[k, col // ROWS][col % ROWS])
    return wp.float64(adj_lam[k, col - nd])


@wp.kernel(enable_backward=False)
def _gather_rows(
    adj_delta: wp.array2d[wp.spatial_vector],
    adj_lam: wp.array2d[float],
    # Out:
    M: wp.array2d[wp.float64],
):
    """Row k of M = ∂F_k/∂z: the adjoint of copy k seeded with the unit row k."""
    k, col = wp.tid()
    M[k, col] = _entry(adj_delta, adj_lam, k, col)


@wp.func
def _lu_solve(A: wp.array2d[wp.float64], x: wp.array[wp.float64], n: int):
    """Solve A x = x in place (Gaussian elimination, partial pivoting; A is overwritten)."""
    for c in range(n):
        p = c
        best = wp.abs(A[c, c])
        for r in range(c + 1, n):
            if wp.abs(A[r, c]) > best:
                best = wp.abs(A[r, c])
                p = r
        if p != c:
            for cc in range(n):
                tmp = A[c, cc]
                A[c, cc] = A[p, cc]
                A[p, cc] = tmp
            tmp = x[c]
            x[c] = x[p]
            x[p] = tmp
        pivot = A[c, c]
        for r in range(c + 1, n):
            factor = A[r, c] / pivot
            if factor != wp.float64(0.0):
                for cc in range(c, n):
                    A[r, cc] = A[r, cc] - factor * A[c, cc]
                x[r] = x[r] - factor * x[c]
    for i in range(n):
        c = n - 1 - i
        total = x[c]
        for cc in range(c + 1, n):
            total = total - A[c, cc] * x[cc]
        x[c] = total / A[c, c]


@wp.kernel(enable_backward=False)
def _solve_multipliers(
    M: wp.array2d[wp.float64],
    F0: wp.array2d[float],
    body_rows: int,
    # Scratch:
    A: wp.array2d[wp.float64],
    x: wp.array[wp.float64],
    # Out:
    lam: wp.array2d[float],
):
    """λ* = argmin ‖f₀ − Jᵀλ‖ (normal equations J Jᵀ λ = J f₀; Jᵀ = −M[body rows, λ columns]); unused
    slots (no body row reads them) get λ = 0. One thread; lam's rows all get λ*."""
    n = M.shape[0]
    nc = n - body_rows
    for a in range(nc):
        x[a] = wp.float64(0.0)
        for r in range(body_rows):
            x[a] = x[a] - M[r, body_rows + a] * wp.float64(F0[0, r])
        for c in range(nc):
            total = wp.float64(0.0)
            for r in range(body_rows):
                total = total + M[r, body_rows + a] * M[r, body_rows + c]
            A[a, c] = total
        if A[a, a] == wp.float64(0.0):
            A[a, a] = wp.float64(1.0)
    _lu_solve(A, x, nc)
    for k in range(lam.shape[0]):
        for a in range(nc):
            lam[k, a] = float(x[a])


@wp.func
def _isolated(b: int, jointless: wp.array[wp.int32], solved: wp.array[wp.int32], contact_counts: wp.array[wp.int32]):
    """Body b's rows and columns of M meet no other unknown's this step: it is not solved (identity
    rows), or it has no joint and no contact."""
    if solved[b] == 0:
        return True
    return jointless[b] != 0 and contact_counts[b] == 0


@wp.kernel(enable_backward=False)
def _solve_adjoint(
    adj_delta: wp.array2d[wp.spatial_vector],  # M's rows, as the Jacobian's copies left them (_entry)
    adj_lam: wp.array2d[float],
    seed: wp.array[wp.spatial_vector],  # (∂y/∂δ)ᵀ ȳ by body
    jointless: wp.array[wp.int32],  # by body: no joint (or axis) term reads it
    solved: wp.array[wp.int32],
    contact_counts: wp.array[wp.int32],  # by body: its contacts this step
    # Scratch:
    A: wp.array2d[wp.float64],
    x: wp.array[wp.float64],
    order: wp.array[wp.int32],
    # Out:
    neg_mu: wp.array2d[float],  # [1, N]: −μ, the seed of the contraction
):
    """Mᵀ μ = (seed, 0), one thread: each isolated body's 6×6 block alone (:func:`_isolated`), the
    unknowns coupled by joints and contacts as one dense system (the rows and columns between the two
    groups are zero, so this is the same solve)."""
    n = adj_delta.shape[0]
    nb = seed.shape[0]
    nd = nb * ROWS
    m = int(0)
    for r in range(n):
        coupled = True
        if r < nd:
            coupled = not _isolated(r // ROWS, jointless, solved, contact_counts)
        if coupled:
            order[m] = r
            m += 1
    for i in range(m):
        ri = order[i]
        for j in range(m):
            A[i, j] = _entry(adj_delta, adj_lam, order[j], ri)
        x[i] = wp.float64(0.0)
        if ri < nd:
            x[i] = wp.float64(seed[ri // ROWS][ri % ROWS])
    _lu_solve(A, x, m)
    for i in range(m):
        neg_mu[0, order[i]] = -float(x[i])
    for b in range(nb):
        if _isolated(b, jointless, solved, contact_counts):
            r0 = ROWS * b
            for i in range(ROWS):
                for j in range(ROWS):
                    A[i, j] = _entry(adj_delta, adj_lam, r0 + j, r0 + i)
                x[i] = wp.float64(seed[b][i])
            _lu_solve(A, x, ROWS)
            for i in range(ROWS):
                neg_mu[0, r0 + i] = -float(x[i])


STAT_NAMES = ("steps", "iterations", "max_relative_residual", "unconverged", "diverged")
"""Entries of :attr:`RigidStepAdjoint.stats`, as the particle adjoint's (a direct solve: no iterations)."""


@wp.kernel(enable_backward=False)
def _account(neg_mu: wp.array2d[float], stats: wp.array[wp.float64]):
    """Count one backward step; a solve whose μ is not finite (a singular M) diverged."""
    stats[0] += wp.float64(1.0)
    for r in range(neg_mu.shape[1]):
        if not wp.isfinite(neg_mu[0, r]):
            stats[4] += wp.float64(1.0)
            return


# ---------------------------------------------------------------- host side


def _grad_or(array, scratch):
    if array is not None and array.requires_grad and array.grad is not None:
        return array.grad
    return scratch


class _Record:
    """Copies of what one step's backward reads: allocated first (:meth:`__init__`, shaped as the step's
    ``state``, ``control`` and ``contacts``), then filled by :meth:`fill` once the step has run (a
    substepped step allocates all its substeps' records before its conditional levels, which allocate
    nothing, and fills each inside as it ends)."""

    def __init__(self, adjoint, state, control, contacts):
        model, rigid = adjoint.model, adjoint.rigid
        self.state_in = self.state_out = None
        self.control, self.dt = control, 0.0
        empty = lambda a: wp.empty_like(a, requires_grad=False)  # noqa: E731
        self.body_q_start = empty(state.body_q)
        self.body_qd_start = empty(state.body_qd)
        self.body_f = empty(state.body_qd)  # state_in.body_f, or zero
        self.body_q = empty(state.body_q)
        # the step's targets (c̃, q̃) as the forward's predict_bodies computed them (the arithmetic of
        # body_targets, whose adjoint carries them back to the step inputs)
        self.target_com = empty(rigid.target_com)
        self.target_rot = empty(rigid.target_rot)
        target_q = getattr(control, "joint_target_q", None)
        target_qd = getattr(control, "joint_target_qd", None)
        self.target_q_src = target_q if target_q is not None else model.joint_target_q
        self.target_qd_src = target_qd if target_qd is not None else model.joint_target_qd
        self.target_q = empty(self.target_q_src)
        self.target_qd = empty(self.target_qd_src)
        joint_f = getattr(control, "joint_f", None)
        self.joint_f_src = joint_f
        self.joint_f = empty(joint_f) if joint_f is not None else None
        self.axis_reference = empty(rigid.joints.data.axis_start) if rigid.joints.axis_count else adjoint._no_axes
        # this step's contact set, normals, points, materials (none: a step without Contacts has none)
        self.has_contacts = contacts is not None and rigid.contact_capacity > 0
        self.contacts = _empty_struct(rigid.contacts) if self.has_contacts else adjoint._no_contacts
        self.single_terms = adjoint._single_terms if self.has_contacts else adjoint._single_terms_nc
        self.pairs = adjoint._allocate_pairs() if self.has_contacts else adjoint._no_pairs
        self.shapes_scratch, self.shapes = adjoint._shapes_of(self.pairs)

    def fill(self, adjoint, state_in, state_out, contacts, dt) -> None:
        """Copy in what the step that just ran (``state_in`` → ``state_out`` over ``dt``) leaves."""
        rigid = adjoint.rigid
        self.state_in, self.state_out, self.dt = state_in, state_out, float(dt)
        wp.copy(self.body_q_start, state_in.body_q)
        wp.copy(self.body_qd_start, state_in.body_qd)
        if state_in.body_f is not None:
            wp.copy(self.body_f, state_in.body_f)
        else:
            self.body_f.zero_()
        wp.copy(self.body_q, state_out.body_q)
        wp.copy(self.target_com, rigid.target_com)
        wp.copy(self.target_rot, rigid.target_rot)
        wp.copy(self.target_q, self.target_q_src)
        wp.copy(self.target_qd, self.target_qd_src)
        if self.joint_f is not None:
            wp.copy(self.joint_f, self.joint_f_src)
        if rigid.joints.axis_count:
            wp.copy(self.axis_reference, rigid.joints.data.axis_start)
        if self.has_contacts:
            _copy_struct(self.contacts, rigid.contacts)
            adjoint._copy_pairs(self.pairs, contacts)
        s = adjoint._scratch
        # The step start as the rows read it: views whose adjoints go to scratch (the Jacobian passes)
        # and to the inputs' .grad (the contraction; Warp adds a struct's array adjoints to their .grad).
        self.start_scratch = _step_start(self, rigid, s["q_start"], s["qd_start"])
        self.start = _step_start(
            self, rigid, _grad_or(state_in.body_q, s["q_start"]), _grad_or(state_in.body_qd, s["qd_start"])
        )


def _view(array, grad):
    """``array`` without a copy, its adjoint accumulated into ``grad``."""
    if array.size == 0:
        return grad
    view = wp.array(ptr=array.ptr, dtype=array.dtype, shape=array.shape, device=array.device)
    view.grad = grad
    return view


def _step_start(rec, rigid, adj_q, adj_qd) -> StepStart:
    start = StepStart()
    start.body_q = _view(rec.body_q_start, adj_q)
    start.body_qd = _view(rec.body_qd_start, adj_qd)
    start.solved = rigid.bodies.solved
    start.dt = rec.dt
    return start


class RigidStepAdjoint:
    """The backward of taped steps of a model with dynamic rigid bodies and no particles (module docstring)."""

    def __init__(self, rigid, config):
        self.rigid, self.config = rigid, config
        self.model = model = rigid.model
        self.device = dev = rigid.device
        self.nb = nb = model.body_count
        self.nj = nj = rigid.joints.count
        self.na = rigid.joints.axis_count
        self.n = n = ROWS * (nb + nj)
        self.terms = nb + nj + self.na + nb  # the last nb: each body's contacts
        row_terms = self._terms_by_row(rigid)
        self._row_terms = wp.array(row_terms, dtype=wp.int32, device=dev)
        # by body: only its inertia and contact terms write its rows
        jointless = (row_terms[: ROWS * nb : ROWS] < 0).all(axis=1) if nb else np.zeros(0, bool)
        self._jointless = wp.array(jointless.astype(np.int32), dtype=wp.int32, device=dev)
        # copy 0's terms (joints, axes, each body's contacts; or without the contacts)
        single = np.arange(nb, self.terms, dtype=np.int32)[None, :]
        self._single_terms = wp.array(single, dtype=wp.int32, device=dev)
        self._single_terms_nc = wp.array(single[:, : nj + self.na].copy(), dtype=wp.int32, device=dev)
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._order = z(n, wp.int32)
        nl = max(ROWS * nj, 1)  # λ columns (one unused where there are no joints)
        self._delta_n = z((n, nb), wp.spatial_vector)
        self._adj_delta_n = z((n, nb), wp.spatial_vector)
        self._lam_n = z((n, nl), float)
        self._adj_lam_n = z((n, nl), float)
        self._F_n = z((n, n), float)
        # the Jacobian pass's seeds (uploaded, not launched: building the solver compiles nothing)
        self._identity = wp.array(np.eye(n, dtype=np.float32), dtype=float, device=dev)
        self._delta_1 = z((1, nb), wp.spatial_vector)
        self._adj_delta_1 = z((1, nb), wp.spatial_vector)
        self._lam_1 = z((1, nl), float)
        self._adj_lam_1 = z((1, nl), float)
        self._F_1 = z((1, n), float)
        self._neg_mu = z((1, n), float)
        self._M = z((n, n), wp.float64)
        self._A = z((n, n), wp.float64)
        self._x = z(n, wp.float64)
        self._delta = z(nb, wp.spatial_vector)
        self._seed = z(nb, wp.spatial_vector)
        self._q_out = z(nb, wp.transform)
        self._qd_out = z(nb, wp.spatial_vector)
        self._target_com = wp.zeros(nb, dtype=wp.vec3, device=dev, requires_grad=True)
        self._target_rot = wp.zeros(nb, dtype=wp.quat, device=dev, requires_grad=True)
        self._wrench = wp.zeros(nb, dtype=wp.spatial_vector, device=dev, requires_grad=True)
        self._no_axes = z(0, float)
        self._axis_joint = rigid.joints.axis_joint if self.na else z(0, wp.int32)
        self._joints = _detached_joints(rigid.joints.data)
        self._no_adj_joints = JointData()
        self._no_adj_start = StepStart()
        self._no_adj_contacts = RigidContactData()
        self._no_adj_shapes = ContactShapes()
        # Adjoint slots nobody reads (the backward allocates nothing).
        self._scratch = {
            "mass": z(nb, float),
            "inertia": z(nb, wp.mat33),
            "inv_inertia": z(nb, wp.mat33),
            "com": z(nb, wp.vec3),
            "gravity": z(model.gravity.shape[0], wp.vec3),
            "q_start": z(nb, wp.transform),
            "qd_start": z(nb, wp.spatial_vector),
            "body_f": z(nb, wp.spatial_vector),
            "body_q": z(nb, wp.transform),
            "target_com": z(nb, wp.vec3),
            "target_rot": z(nb, wp.quat),
            "ke": z(model.joint_dof_count, float),
            "kd": z(model.joint_dof_count, float),
            "target_q": z(model.joint_coord_count, float),
            "target_qd": z(model.joint_dof_count, float),
            "joint_f": z(model.joint_dof_count, float),
            "axis_reference": z(self.na, float),
            **{
                name: z(model.shape_count, float)
                for name in ("shape_material_ke", "shape_material_kd", "shape_material_mu")
            },
        }
        # A step without Contacts: every body's contact list empty (the other arrays are never read).
        self._no_contacts = _empty_struct(rigid.contacts)
        self._no_contacts.body_counts.zero_()
        self._no_contacts.body_offsets.zero_()
        self._no_contacts.body.fill_(wp.vec2i(-1, -1))
        self._no_pairs = [z(rigid.contact_capacity, wp.int32) for _ in range(2)]
        self._stats = z(len(STAT_NAMES), wp.float64)
        self._scales = wp.ones(4, dtype=float, device=dev)
        self.dropped: set[str] = set()
        self.last_record_nbytes = 0

    def _terms_by_row(self, rigid) -> np.ndarray:
        """[n, most terms of a row]: the joint and axis terms of kkt_residual that write each row (-1 pads):
        a body row's, its joints' and their axes'; a joint slot's, its joint's (a body row's inertia and
        contacts: kkt_inertia_blocks, kkt_contact_rows)."""
        nb, nj, na = self.nb, self.nj, self.na
        by_body = [[b] for b in range(nb)]
        incident = []
        if nj:
            parent = rigid.joints.data.parent.numpy()
            child = rigid.joints.data.child.numpy()
            incident = [(nb + j, parent[j], child[j]) for j in range(nj)]
            axis_joint = rigid.joints.axis_joint.numpy() if na else np.zeros(0, np.int32)
            incident += [(nb + nj + a, parent[axis_joint[a]], child[axis_joint[a]]) for a in range(na)]
        for t, p, c in incident:
            for b in {int(p), int(c)}:
                if b >= 0:
                    by_body[b].append(t)
        rows = [by_body[k // ROWS][1:] for k in range(ROWS * nb)] + [[nb + k // ROWS] for k in range(ROWS * nj)]
        table = np.full((self.n, max([len(r) for r in rows] + [0])), -1, np.int32)
        for k, terms in enumerate(rows):
            table[k, : len(terms)] = terms
        return table

    @property
    def stats(self) -> dict[str, float]:
        """Counters since construction (or :meth:`reset_stats`), on the device: ``steps`` and ``diverged``
        (a non-finite solve); the direct solve has no iterations or residual to report."""
        return read_stats(self._stats, STAT_NAMES)

    def reset_stats(self) -> None:
        self._stats.zero_()

    TERMS = ("inertia", "drives", "limits", "contacts", "multipliers", "targets", "outputs")
    """The backward's terms a test can drop (:meth:`drop`): the inertia rows, the drives' and passive
    springs', the limits', the contacts' (in M and ∂F/∂θ), the multipliers' curvature Σ λ ∂²ρ (λ* = 0 in M), the
    targets' chain to the step inputs and the model (c̃, q̃, joint_f), the outputs' direct dependence
    on the step start (v = (c − cᵗ)/h)."""

    def drop(self, term: str, dropped: bool = True) -> None:
        """Test hook: leave ``term`` (one of :attr:`TERMS`) out of the backward (or put it back)."""
        if term not in self.TERMS:
            raise ValueError(f"unknown rigid adjoint term {term!r}; the terms are {self.TERMS}")
        (self.dropped.add if dropped else self.dropped.discard)(term)
        kept = [t not in self.dropped for t in ("inertia", "drives", "limits", "contacts")]
        self._scales.assign(np.array(kept, np.float32))

    # ---------------------------------------------------------------- what is supported

    @staticmethod
    def unsupported(rigid, config) -> list[str]:
        """What a taped rigid-only step cannot differentiate yet (host reads; at construction)."""
        named = []
        model = rigid.model
        unknowns = ROWS * (rigid.body_count + rigid.joints.count)
        if unknowns > MAX_UNKNOWNS:
            named.append(
                f"{rigid.body_count} bodies and {rigid.joints.count} joints ({unknowns} KKT unknowns > {MAX_UNKNOWNS}: "
                "the backward's dense solve; worlds are not split into blocks yet)"
            )
        if not config.rigid.joint_augmented_lagrangian:
            named.append("penalty joints (RigidConfig.joint_augmented_lagrangian=False)")
        if rigid.mimics.count:
            named.append("mimic constraints")
        if rigid.joints.count:
            data = rigid.joints.data
            kind = data.kind.numpy()
            ang_free = data.ang_free.numpy()
            if np.any(np.isin(kind, (JOINT_DISTANCE, JOINT_ROD))):
                named.append("DISTANCE or ROD joints")
            if np.any((kind == JOINT_GENERIC) & (ang_free == 2)):
                named.append("D6 joints with two free angular axes")
            if rigid.joints.axis_count:
                if np.any(data.axis_angular.numpy() == AXIS_EULER):
                    named.append("drives or springs on D6 axes with several free angles (Euler coordinates)")
        if model.joint_count:
            types = model.joint_type.numpy()
            dims = model.joint_dof_dim.numpy()
            euler = (np.isin(types, (int(JointType.D6),))) & (dims[:, 1] > 1)
            if np.any(euler):
                named.append("Control.joint_f on D6 joints with several free angles")
        return named

    # ---------------------------------------------------------------- recording

    def record(self, state_in, state_out, control, contacts, dt: float):
        rec, arrays = self.record_step(state_in, state_out, control, contacts, dt)
        return (lambda: self.backward(rec)), arrays

    def record_step(self, state_in, state_out, control, contacts, dt: float):
        """(record, arrays) of the step that just ran: the copies its backward reads, the arrays it
        writes adjoints into."""
        rec = self.allocate(state_in, control, contacts)
        self.fill(rec, state_in, state_out, contacts, dt)
        return rec, self.tape_arrays(state_in, state_out, rec)

    def allocate(self, state, control, contacts) -> _Record:
        """An empty record of a step from a state shaped as ``state`` with ``control`` and ``contacts``."""
        return _Record(self, state, control, contacts)

    def fill(self, rec: _Record, state_in, state_out, contacts, dt: float) -> None:
        """Copy the step (or substep) that just ran into ``rec``."""
        rec.fill(self, state_in, state_out, contacts, dt)
        kept = (rec.body_q_start, rec.body_qd_start, rec.body_f, rec.body_q, rec.target_q, rec.target_qd, rec.joint_f)
        self.last_record_nbytes = int(sum(a.capacity for a in kept if a is not None))

    def tape_arrays(self, state_in, state_out, rec: _Record) -> list[wp.array]:
        """The arrays a recorded step writes adjoints into (``tape.zero()`` clears them)."""
        arrays = [a for a in (state_in.body_q, state_in.body_qd, state_in.body_f, state_out.body_q, state_out.body_qd)]
        arrays += [rec.target_q_src, rec.target_qd_src, rec.joint_f_src]
        model = self.model
        arrays += [model.body_mass, model.body_inertia, model.body_inv_inertia, model.gravity]
        arrays += [model.joint_target_ke, model.joint_target_kd]
        arrays += [model.shape_material_ke, model.shape_material_kd, model.shape_material_mu]
        return [a for a in arrays if a is not None and a.requires_grad and a.grad is not None and a.size]

    def _allocate_pairs(self):
        """A record's copy of the step's shape pairs (the pipeline rewrites them)."""
        return [wp.zeros(self.rigid.contact_capacity, dtype=wp.int32, device=self.device) for _ in range(2)]

    def _copy_pairs(self, pairs, contacts) -> None:
        cap = self.rigid.contact_capacity
        for pair, name in zip(pairs, ("rigid_contact_shape0", "rigid_contact_shape1"), strict=True):
            source = getattr(contacts, name, None) if contacts is not None else None
            if source is not None and cap:  # else slot body (-1, -1), never read
                wp.copy(pair, source, count=min(cap, source.shape[0]))

    def _shapes_of(self, pairs):
        """(scratch, live) ContactShapes over the shape ``pairs``: the model's materials as views whose
        adjoints go to scratch (the Jacobian passes) or to ``shape_material_*.grad`` (the contraction)."""
        model = self.model
        out = []
        for live in (False, True):
            shapes = ContactShapes()
            shapes.shape0, shapes.shape1 = pairs
            for field, name in (("ke", "shape_material_ke"), ("kd", "shape_material_kd"), ("mu", "shape_material_mu")):
                array = getattr(model, name)
                grad = _grad_or(array, self._scratch[name]) if live else self._scratch[name]
                setattr(shapes, field, _view(array, grad))
            shapes.default_ke = float(self.config.rigid.contact_stiffness)
            out.append(shapes)
        return out

    # ---------------------------------------------------------------- backward

    def _residual_args(self, rec, delta, lam, F, start=None, shapes=None, jacobian=False):
        model, rigid = self.model, self.rigid
        return [
            model.body_mass,
            model.body_inertia,
            model.body_com,
            rigid.bodies.solved,
            self._joints,
            model.joint_enabled,
            self._axis_joint,
            model.joint_target_ke,
            model.joint_target_kd,
            start if start is not None else rec.start_scratch,
            rec.target_com,
            rec.target_rot,
            rec.axis_reference,
            rec.target_q,
            rec.target_qd,
            rec.contacts,
            self.rigid.friction_epsilon,
            shapes if shapes is not None else rec.shapes_scratch,
            rec.dt,
            self._scales,
            rec.body_q,
            delta,
            lam,
            self._row_terms if jacobian else rec.single_terms,
        ], [F]

    def backward(self, rec) -> None:
        self._seed_outputs(rec)
        self._solve(rec)
        self._contract(rec)

    def _seed_outputs(self, rec) -> None:
        """b = (∂y/∂δ)ᵀ ȳ into ``self._seed``, and the outputs' direct share of x̄ᵗ."""
        model, dev, s = self.model, self.device, self._scratch
        inp, out = rec.state_in, rec.state_out
        nb = self.nb
        adj_q_start = _grad_or(inp.body_q, s["q_start"])
        adj_qd_start = _grad_or(inp.body_qd, s["qd_start"])
        # b = (∂y/∂δ)ᵀ ȳ, and the outputs' direct share of x̄ᵗ.
        self._seed.zero_()
        adj_q_out = _grad_or(out.body_q, None)
        adj_qd_out = _grad_or(out.body_qd, None)
        if adj_q_out is not None or adj_qd_out is not None:
            wp.launch(
                step_outputs,
                dim=nb,
                inputs=[
                    model.body_com,
                    self.rigid.bodies.solved,
                    rec.body_q_start,
                    rec.body_qd_start,
                    rec.body_q,
                    self._delta,
                    rec.dt,
                ],
                outputs=[self._q_out, self._qd_out],
                adj_inputs=[
                    s["com"],
                    None,
                    s["q_start"] if "outputs" in self.dropped else adj_q_start,
                    s["qd_start"] if "outputs" in self.dropped else adj_qd_start,
                    s["body_q"],
                    self._seed,
                    0.0,
                ],
                adj_outputs=[
                    adj_q_out if adj_q_out is not None else self._q_out_zero(),
                    adj_qd_out if adj_qd_out is not None else self._qd_out_zero(),
                ],
                adjoint=True,
                device=dev,
            )

    def _solve(self, rec) -> None:
        """−μ of Mᵀ μ = (b, 0) into ``self._neg_mu``."""
        dev, nb = self.device, self.nb
        # λ*: the body rows' multipliers at x* (M's λ columns do not depend on λ).
        self._lam_1.zero_()
        self._lam_n.zero_()
        if self.nj:  # (no joints: no multipliers)
            self._F_1.zero_()
            wp.launch(
                kkt_inertia_rows,
                dim=nb,
                inputs=self._inertia_args(rec, rec.start_scratch),
                outputs=[self._F_1],
                device=dev,
            )
            inputs, outputs = self._residual_args(rec, self._delta_1, self._lam_1, self._F_1)
            wp.launch(kkt_residual, dim=rec.single_terms.shape, inputs=inputs, outputs=outputs, device=dev)
            self._jacobian(rec)
            wp.launch(
                _solve_multipliers,
                dim=1,
                inputs=[self._M, self._F_1, ROWS * nb, self._A, self._x],
                outputs=[self._lam_n],
                device=dev,
            )
            if "multipliers" in self.dropped:
                self._lam_n.zero_()
        self._jacobian(rec, gather=False)  # M at (0, λ*), read by _solve_adjoint from the copies
        wp.launch(
            _solve_adjoint,
            dim=1,
            inputs=[
                self._adj_delta_n,
                self._adj_lam_n,
                self._seed,
                self._jointless,
                self.rigid.bodies.solved,
                rec.contacts.body_counts,
                self._A,
                self._x,
                self._order,
            ],
            outputs=[self._neg_mu],
            device=dev,
        )
        wp.launch(_account, dim=1, inputs=[self._neg_mu], outputs=[self._stats], device=dev)
        if not wp.get_device(dev).is_capturing and not np.isfinite(self._neg_mu.numpy()).all():
            raise FloatingPointError(
                "the adjoint solve of a rigid VBD step is singular or not finite; check that the step converged "
                "(raise VBDConfig.iterations) and that the state has no NaN"
            )

    def _contract(self, rec) -> None:
        """θ̄ += −(∂F/∂θ)ᵀ μ, μ from ``self._neg_mu`` (and λ* from ``self._lam_n``)."""
        model, dev, s = self.model, self.device, self._scratch
        nb = self.nb
        wp.copy(self._lam_1, self._lam_n, count=self._lam_1.size)
        self._target_com.grad.zero_()
        self._target_rot.grad.zero_()
        wp.launch(
            kkt_inertia_rows,
            dim=nb,
            inputs=self._inertia_args(rec, rec.start),
            outputs=[self._F_1],
            adj_inputs=[
                _grad_or(model.body_mass, s["mass"]),
                _grad_or(model.body_inertia, s["inertia"]),
                s["com"],
                None,
                self._no_adj_start,
                self._target_com.grad,
                self._target_rot.grad,
                0.0,
                None,
                s["body_q"],
                self._adj_delta_1,
            ],
            adj_outputs=[self._neg_mu],
            adjoint=True,
            device=dev,
        )
        if rec.single_terms.shape[1]:
            self._contract_terms(rec)
        if "targets" not in self.dropped:
            self._targets_adjoint(rec)

    def _inertia_args(self, rec, start):
        model = self.model
        return [
            model.body_mass,
            model.body_inertia,
            model.body_com,
            self.rigid.bodies.solved,
            start,
            rec.target_com,
            rec.target_rot,
            rec.dt,
            self._scales,
            rec.body_q,
            self._delta_1,
        ]

    def _contract_terms(self, rec) -> None:
        """θ̄ −= (∂F/∂θ)ᵀ μ of the joints', axes' and contacts' terms."""
        model, dev, s = self.model, self.device, self._scratch
        inputs, outputs = self._residual_args(rec, self._delta_1, self._lam_1, self._F_1, rec.start, rec.shapes)
        wp.launch(
            kkt_residual,
            dim=rec.single_terms.shape,
            inputs=inputs,
            outputs=outputs,
            adj_inputs=[
                _grad_or(model.body_mass, s["mass"]),
                _grad_or(model.body_inertia, s["inertia"]),
                s["com"],
                None,
                self._no_adj_joints,
                None,
                None,
                _grad_or(model.joint_target_ke, s["ke"]),
                _grad_or(model.joint_target_kd, s["kd"]),
                self._no_adj_start,
                self._target_com.grad,
                self._target_rot.grad,
                s["axis_reference"],
                _grad_or(rec.target_q_src, s["target_q"]),
                _grad_or(rec.target_qd_src, s["target_qd"]),
                self._no_adj_contacts,
                0.0,
                self._no_adj_shapes,
                0.0,
                None,
                s["body_q"],
                self._adj_delta_1,
                self._adj_lam_1,
                None,
            ],
            adj_outputs=[self._neg_mu],
            adjoint=True,
            device=dev,
        )

    def _q_out_zero(self):
        self._q_out.zero_()
        return self._q_out

    def _qd_out_zero(self):
        self._qd_out.zero_()
        return self._qd_out

    def _jacobian(self, rec, gather: bool = True) -> None:
        """M = ∂F/∂z at (0, λ of self._lam_n): N copies, copy k seeded with the unit row k."""
        dev, s = self.device, self._scratch
        self._adj_delta_n.zero_()
        self._adj_lam_n.zero_()
        nd, model, rigid = ROWS * self.nb, self.model, self.rigid
        wp.launch(
            kkt_inertia_blocks,
            dim=self.nb,
            inputs=[
                model.body_mass,
                model.body_inertia,
                rigid.bodies.solved,
                rec.target_rot,
                rec.body_q,
                rec.dt,
                self._scales,
            ],
            outputs=[self._adj_delta_n],
            device=dev,
        )
        if rec.has_contacts:
            wp.launch(
                kkt_contact_rows,
                dim=nd,
                inputs=[
                    model.body_com,
                    rec.start_scratch,
                    rec.contacts,
                    rigid.friction_epsilon,
                    rec.shapes_scratch,
                    self._scales,
                    rec.body_q,
                    self._delta_n,
                ],
                outputs=[self._F_n],
                adj_inputs=[
                    s["com"],
                    self._no_adj_start,
                    self._no_adj_contacts,
                    0.0,
                    self._no_adj_shapes,
                    None,
                    s["body_q"],
                    self._adj_delta_n,
                ],
                adj_outputs=[self._identity],
                adjoint=True,
                device=dev,
            )
        if self._row_terms.shape[1] == 0:  # no joints
            if gather:
                self._gather(rec)
            return
        inputs, outputs = self._residual_args(rec, self._delta_n, self._lam_n, self._F_n, jacobian=True)
        wp.launch(
            kkt_residual,
            dim=self._row_terms.shape,
            inputs=inputs,
            outputs=outputs,
            adj_inputs=[
                s["mass"],
                s["inertia"],
                s["com"],
                None,
                self._no_adj_joints,
                None,
                None,
                s["ke"],
                s["kd"],
                self._no_adj_start,
                s["target_com"],
                s["target_rot"],
                s["axis_reference"],
                s["target_q"],
                s["target_qd"],
                self._no_adj_contacts,
                0.0,
                self._no_adj_shapes,
                0.0,
                None,
                s["body_q"],
                self._adj_delta_n,
                self._adj_lam_n,
                None,
            ],
            adj_outputs=[self._identity],
            adjoint=True,
            device=dev,
        )
        if gather:
            self._gather(rec)

    def _gather(self, rec) -> None:
        wp.launch(
            _gather_rows,
            dim=(self.n, self.n),
            inputs=[self._adj_delta_n, self._adj_lam_n],
            outputs=[self._M],
            device=self.device,
        )

    def _targets_adjoint(self, rec) -> None:
        """The wrenches of body_f and joint_f and the targets (c̃, q̃), backward from the targets' ``.grad``
        into the step inputs and the model."""
        model, dev, s = self.model, self.device, self._scratch
        inp = rec.state_in
        wp.copy(self._wrench, rec.body_f)
        joint_inputs = None
        if rec.joint_f is not None and model.joint_count:
            joint_inputs = joint_force_inputs(model, rec.body_q_start, rec.joint_f)
            wp.launch(joint_f_wrenches, dim=model.joint_count, inputs=joint_inputs, outputs=[self._wrench], device=dev)
        target_inputs = [
            model.body_mass,
            model.body_inertia,
            model.body_inv_inertia,
            model.body_com,
            model.body_world,
            self.rigid.bodies.solved,
            model.gravity,
            rec.body_q_start,
            rec.body_qd_start,
            self._wrench,
            rec.dt,
        ]
        self._wrench.grad.zero_()
        adj_q_start = _grad_or(inp.body_q, s["q_start"])
        wp.launch(
            body_targets,
            dim=self.nb,
            inputs=target_inputs,
            outputs=[self._target_com, self._target_rot],
            adj_inputs=[
                _grad_or(model.body_mass, s["mass"]),
                _grad_or(model.body_inertia, s["inertia"]),
                _grad_or(model.body_inv_inertia, s["inv_inertia"]),
                s["com"],
                None,
                None,
                _grad_or(model.gravity, s["gravity"]),
                adj_q_start,
                _grad_or(inp.body_qd, s["qd_start"]),
                self._wrench.grad,
                0.0,
            ],
            adj_outputs=[self._target_com.grad, self._target_rot.grad],
            adjoint=True,
            device=dev,
        )
        if inp.body_f is not None and inp.body_f.requires_grad:
            wp.launch(_accumulate, dim=self.nb, inputs=[self._wrench.grad], outputs=[inp.body_f.grad], device=dev)
        if joint_inputs is not None:
            wp.launch(
                joint_f_wrenches,
                dim=model.joint_count,
                inputs=joint_inputs,
                outputs=[self._wrench],
                adj_inputs=[None] * 10 + [adj_q_start, _grad_or(rec.joint_f_src, s["joint_f"])],
                adj_outputs=[self._wrench.grad],
                adjoint=True,
                device=dev,
            )


@wp.kernel(enable_backward=False)
def _accumulate(a: wp.array[wp.spatial_vector], out: wp.array[wp.spatial_vector]):
    i = wp.tid()
    out[i] = out[i] + a[i]


def _detached_joints(data):
    """The joints' struct over views without gradients (adjoint launches leave their arrays alone)."""
    copy = JointData()
    for name in data._cls.vars:
        value = getattr(data, name)
        if isinstance(value, wp.array) and value.ptr is not None:
            value = wp.array(
                ptr=value.ptr, dtype=value.dtype, shape=value.shape, strides=value.strides, device=value.device
            )
        setattr(copy, name, value)
    return copy
