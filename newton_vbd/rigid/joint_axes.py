"""Limits, drives and passive springs on a joint's free axes: scalar potentials of its coordinate s.

An axis of a PRISMATIC, REVOLUTE or D6 joint with a finite limit (``joint_limit_lower/upper``,
``joint_limit_ke`` > 0), a drive (``joint_target_mode`` POSITION, VELOCITY or POSITION_VELOCITY)
or a passive spring (``joint_stiffness``, ``joint_damping`` about ``joint_rest_q``) adds, with s_t
its coordinate at the step start, s* and v* the targets of ``Control`` this step:

    e_limit   = ½ ke (s − clamp(s, lower, upper))² + kd/(2h) (s − s_t)²   (the second only while outside)
    e_drive   = ½ ke (s − s*)² + kd/(2h) (s − s_t − h v*)²                 (no ke term in VELOCITY mode)
    e_passive = ½ k (s − s_rest)² + d/(2h) (s − s_t)²

kd/(2h)(s − s_t − h v*)² is implicit Euler's damper: its force −kd (ṡ − v*) with ṡ = (s − s_t)/h.
The coordinate (Newton's ``joint_q`` convention, frames F_p, F_c of :mod:`newton_vbd.rigid.joints`):

    linear:  s = u · d,  u = R_p u_joint, d = o_c − o_p;  ∂s/∂(c_c, θ_c) = (u, r_c × u),
             ∂s/∂(c_p, θ_p) = (−u, −(o_c − c_p) × u)   (the rail turns with the parent)
    angular: s = atan2(b_c · t_p, b_c · b_p), b ⊥ a, t_p = a_p × b_p: the angle of the child's b in the
             parent's plane ⊥ a, in (−π, π]; ∂s/∂θ_c = b_c × (x t_p − y b_p)/(x² + y²) = −∂s/∂θ_p

(exact derivatives; = a_p when the hinge holds). The Hessian is e'' (∂s)(∂s)ᵀ (Gauss–Newton, PSD).
Angular differences are wrapped to (−π, π], so a target beyond ±π is reached the short way.
"""

from __future__ import annotations

import warp as wp
from newton import JointTargetMode

wp.set_module_options({"enable_backward": False})

MODE_POSITION = wp.constant(int(JointTargetMode.POSITION))
MODE_VELOCITY = wp.constant(int(JointTargetMode.VELOCITY))
MODE_POSITION_VELOCITY = wp.constant(int(JointTargetMode.POSITION_VELOCITY))


@wp.func
def _wrap(angle: float) -> float:
    return wp.atan2(wp.sin(angle), wp.cos(angle))


@wp.func
def axis_coordinate(
    side: int,
    F_p: wp.transform,
    F_c: wp.transform,
    c_p: wp.vec3,
    c_c: wp.vec3,
    u_joint: wp.vec3,
    perp_joint: wp.vec3,
    angular: int,
):
    """(s, ∂s/∂c, ∂s/∂θ) of one axis on ``side`` (module docstring)."""
    q_p = wp.transform_get_rotation(F_p)
    o_c = wp.transform_get_translation(F_c)
    u = wp.quat_rotate(q_p, u_joint)
    if angular == 0:
        s = wp.dot(u, o_c - wp.transform_get_translation(F_p))
        if side == 0:
            return s, -u, -wp.cross(o_c - c_p, u)
        return s, u, wp.cross(o_c - c_c, u)
    b_p = wp.quat_rotate(q_p, perp_joint)
    t_p = wp.cross(u, b_p)
    b_c = wp.quat_rotate(wp.transform_get_rotation(F_c), perp_joint)
    x = wp.dot(b_c, b_p)
    y = wp.dot(b_c, t_p)
    w = wp.cross(b_c, x * t_p - y * b_p) / wp.max(x * x + y * y, 1.0e-12)
    if side == 0:
        w = -w
    return wp.atan2(y, x), wp.vec3(0.0), w


@wp.func
def axis_energy(
    s: float,
    start: float,
    angular: int,
    limit: wp.vec4,
    mode: int,
    gain: wp.vec2,
    target: wp.vec2,
    passive: wp.vec3,
    dt: float,
):
    """(e'(s), e''(s)) of the axis's limit, drive and passive spring (module docstring)."""
    moved = s - start
    rest = s - passive[2]
    if angular != 0:
        moved = _wrap(moved)
        rest = _wrap(rest)
    g = passive[0] * rest + passive[1] / dt * moved
    k = passive[0] + passive[1] / dt
    outside = float(0.0)
    if s < limit[0]:
        outside = s - limit[0]
    elif s > limit[1]:
        outside = s - limit[1]
    if outside != 0.0 and limit[2] > 0.0:
        g += limit[2] * outside + limit[3] / dt * moved
        k += limit[2] + limit[3] / dt
    if mode == MODE_POSITION or mode == MODE_VELOCITY or mode == MODE_POSITION_VELOCITY:
        if mode != MODE_VELOCITY:
            error = s - target[0]
            if angular != 0:
                error = _wrap(error)
            g += gain[0] * error
            k += gain[0]
        g += gain[1] / dt * (moved - dt * target[1])
        k += gain[1] / dt
    return g, k


@wp.func
def axis_block(
    k: int,
    side: int,
    F_p: wp.transform,
    F_c: wp.transform,
    c_p: wp.vec3,
    c_c: wp.vec3,
    axis_dir: wp.array[wp.vec3],
    axis_perp: wp.array[wp.vec3],
    axis_angular: wp.array[wp.int32],
    axis_limit: wp.array[wp.vec4],
    axis_mode: wp.array[wp.int32],
    axis_gain: wp.array[wp.vec2],
    axis_start: wp.array[float],
    axis_target: wp.array[wp.vec2],
    axis_passive: wp.array[wp.vec3],
    dt: float,
):
    """(f, τ, A, B, C) of axis ``k`` on ``side``: −e' ∂s and e'' ∂s ∂sᵀ in blocks."""
    angular = axis_angular[k]
    s, j_lin, j_ang = axis_coordinate(side, F_p, F_c, c_p, c_c, axis_dir[k], axis_perp[k], angular)
    g, kk = axis_energy(
        s, axis_start[k], angular, axis_limit[k], axis_mode[k], axis_gain[k], axis_target[k], axis_passive[k], dt
    )
    return -g * j_lin, -g * j_ang, kk * wp.outer(j_lin, j_lin), kk * wp.outer(j_lin, j_ang), kk * wp.outer(j_ang, j_ang)


@wp.func
def _frames(parent: int, child: int, X_p: wp.transform, X_c: wp.transform, body_q: wp.array[wp.transform]):
    X_parent = wp.transform_identity()
    if parent >= 0:
        X_parent = body_q[parent]
    return X_parent * X_p, body_q[child] * X_c


@wp.kernel
def axis_step_start(
    # Model:
    axis_joint: wp.array[wp.int32],
    joint_parent: wp.array[wp.int32],
    joint_child: wp.array[wp.int32],
    joint_X_p: wp.array[wp.transform],
    joint_X_c: wp.array[wp.transform],
    axis_dir: wp.array[wp.vec3],
    axis_perp: wp.array[wp.vec3],
    axis_angular: wp.array[wp.int32],
    axis_q_index: wp.array[wp.int32],
    axis_qd_index: wp.array[wp.int32],
    # State in:
    body_q: wp.array[wp.transform],
    target_q: wp.array[float],  # Control.joint_target_q (or the model's)
    target_qd: wp.array[float],  # Control.joint_target_qd (or the model's)
    # Out:
    axis_start_out: wp.array[float],
    axis_target_out: wp.array[wp.vec2],
):
    """Each axis's coordinate at the step start and this step's targets (read on the device)."""
    k = wp.tid()
    j = axis_joint[k]
    F_p, F_c = _frames(joint_parent[j], joint_child[j], joint_X_p[j], joint_X_c[j], body_q)
    zero = wp.vec3(0.0)
    s, j_lin, j_ang = axis_coordinate(1, F_p, F_c, zero, zero, axis_dir[k], axis_perp[k], axis_angular[k])
    axis_start_out[k] = s
    axis_target_out[k] = wp.vec2(target_q[axis_q_index[k]], target_qd[axis_qd_index[k]])
