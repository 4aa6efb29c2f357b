"""Limits, drives and passive springs on a joint's free axes: scalar potentials of its coordinate s.

An axis of a PRISMATIC, REVOLUTE or D6 joint with a finite limit (``joint_limit_lower/upper``,
``joint_limit_ke`` > 0), a drive (``joint_target_mode`` POSITION, VELOCITY or POSITION_VELOCITY)
or a passive spring (``joint_stiffness``, ``joint_damping`` about ``joint_rest_q``) adds, with s_t
its coordinate at the step start, s* and v* the targets of ``Control`` this step:

    e_limit   = max(0, σ F)² / (2k),  F = k e + a μ                        (the nearest bound's row)
    e_drive   = ½ ke (s − s*)² + kd/(2h) (s − s_t − h v*)²                 (no ke term in VELOCITY mode)
    e_passive = ½ k (s − s_rest)² + d/(2h) (s − s_t)²

kd/(2h)(s − s_t − h v*)² is implicit Euler's damper: its force −kd (ṡ − v*) with ṡ = (s − s_t)/h.
A limited axis's position target s* is clamped into [lower, upper] (as Newton's compliant path
does), so a drive aimed past its limit pulls to the limit instead of pressing into it.

The limit is a one-sided row with a multiplier μ (Newton's compliant augmented Lagrangian): b the
nearer bound (σ = +1 upper, −1 lower), e = (ke (s − b) + kd (s − s_t)/h)/K its residual,
K = ke + kd/h, ρ = κ/(h² w) with w = ∂s M⁻¹ ∂sᵀ the axis's inverse inertia (κ =
:data:`LIMIT_SUPPORT_SCALE`), k = K/(1 + K/ρ), a = (K/ρ)/(1 + K/ρ). It pushes only into its
bound's side: force F and stiffness k while σF > 0, nothing otherwise (also inside the range while
μ holds a load there). After every sweep μ ← a μ + k e, kept with σ μ ≥ 0 (cleared once the body
leaves the bound), carried across steps as the joints' λ (``RigidConfig.joint_multiplier_warm_start``).
Its fixed point μ = K e gives the material force F = ke (s − b) + kd ṡ: a loaded limit rests at
b + load/ke, however large ke is, without the primal step ever seeing more than k ≤ ρ. Without
``joint_augmented_lagrangian`` ρ = ∞: μ = 0, k = K, the penalty ½ ke (s − b)² + kd/(2h)(s − s_t)²
while it pushes.

The coordinate (Newton's ``joint_q`` convention, frames F_p, F_c of :mod:`newton_vbd.rigid.joints`):

    linear:  s = u · d,  u = R_p u_joint, d = o_c − o_p;  ∂s/∂(c_c, θ_c) = (u, r_c × u),
             ∂s/∂(c_p, θ_p) = (−u, −(o_c − c_p) × u)   (the rail turns with the parent)
    hinge:   s = atan2(b_c · t_p, b_c · b_p) + 2π n, b ⊥ a, t_p = a_p × b_p: the angle of the child's b
             in the parent's plane ⊥ a, unwound (:func:`unwind`) to the turn n nearest the step start's
             coordinate s_t, which is itself unwound nearest the last step's (from ``joint_q`` at
             construction and after ``reset``), so the coordinate keeps its turns as Newton's joint_q
             does (limits and targets beyond ±π; less than π per step);
             ∂s/∂θ_c = b_c × (x t_p − y b_p)/(x² + y²) = −∂s/∂θ_p
             (REVOLUTE, and a D6 with one free angular axis a)
    Euler:   a D6 with 2 or 3 free angular axes a₀, a₁ (, a₂): Newton's successive-axis coordinates,
             R_pᵀ R_c = R_a₀(q₀) R_a₁(q₁) R_a₂(q₂) (3 axes; q₁ ∈ [−π/2, π/2]) or
             R_a₀(q₀) R_m(q_m) R_a₁(q₁), m = a₀ × a₁ the locked axis (2 axes: q₀, q₁ over the full
             turn). Both are the angles x of R_pᵀ R_c = R_b₀(x₀) R_b₁(x₁) R_b₂(x₂) in a right-handed
             orthonormal basis (b₀, b₁, b₂ = b₀ × b₁): 3 axes b = (a₀, a₁, a₀ × a₁), q = (x₀, x₁, σ x₂),
             σ = a₂ · b₂ = ±1 (the (X, Z, Y) order of nv_humanoid's hips is left-handed); 2 axes
             b = (a₀, m, −a₁), q = (x₀, −x₂). Each row stores s = w · x. With B the basis matrix
             and M = Bᵀ R_pᵀ R_c B = R_x(x₀) R_y(x₁) R_z(x₂):
             x₀ = atan2(−M₁₂, M₂₂), x₁ = atan2(M₀₂, √(M₁₂² + M₂₂²)), x₂ = atan2(−M₀₁, M₀₀).
             The world rotation axes of the chain are A₀ = R_p b₀, A₁ = R_p R_b₀(x₀) b₁, A₂ = R_c b₂,
             ω_c − ω_p = Σ ẋ_k A_k, so ∂x_k/∂θ_c = −∂x_k/∂θ_p is the dual basis (A_{k+1} × A_{k+2})/det,
             det = A₀ · (A₁ × A₂) = cos x₁ (bounded below by GIMBAL_FLOOR)

(exact derivatives; = a_p when the hinge holds). The Hessian is e'' (∂s)(∂s)ᵀ (Gauss–Newton, PSD).
Differences of Euler angles are wrapped to (−π, π] (a target beyond ±π is reached the short way);
those of hinge coordinates are not (a target two turns away is turned to).

``Control.joint_f`` (:func:`joint_force_wrenches`): a generalized force f on a coordinate s acts
as the body wrenches f ∂s/∂(c, θ) on both ends, taken at the step-start poses and added to
``state.body_f`` for the step's inertial targets, as in Newton's SolverVBD (PRISMATIC, REVOLUTE
and D6 DOFs by the coordinates above, with the hinge's ∂s = a_p; FREE, DISTANCE and ROD DOFs as a
world wrench at the child's COM and its reaction on the parent; BALL as a world torque).
"""

from __future__ import annotations

import warp as wp
from newton import JointTargetMode, JointType

wp.set_module_options({"enable_backward": False})

MODE_POSITION = wp.constant(int(JointTargetMode.POSITION))
MODE_VELOCITY = wp.constant(int(JointTargetMode.VELOCITY))
MODE_POSITION_VELOCITY = wp.constant(int(JointTargetMode.POSITION_VELOCITY))
_TYPE_FIXED = wp.constant(int(JointType.FIXED))
_TYPE_FREE = wp.constant(int(JointType.FREE))
_TYPE_DISTANCE = wp.constant(int(JointType.DISTANCE))
_TYPE_ROD = wp.constant(int(JointType.ROD))
_TYPE_BALL = wp.constant(int(JointType.BALL))


@wp.func
def _wrap(angle: float) -> float:
    return wp.atan2(wp.sin(angle), wp.cos(angle))


AXIS_LINEAR, AXIS_HINGE, AXIS_EULER = 0, 1, 2
"""``JointData.axis_angular`` of a row: its coordinate (module docstring)."""

LIMIT_SUPPORT_SCALE = 1.0
"""κ of the limit rows' ρ = κ/(h² w) (w = ∂s M⁻¹ ∂sᵀ): at 1, ρ is the axis's inertia over a step, so
the multiplier step k e from a sweep that ended past the bound with the row off is at most the load
that pushed it there (Newton's choice). At the joints' κ = 20 a loaded slider's limit switched on and
off every sweep, the multiplier 10× too large and then cleared, and the body slid through its limit."""

GIMBAL_FLOOR = wp.constant(1.0e-4)
"""|cos x₁| below which the Euler covectors stop growing: a 3-axis D6 at gimbal lock (x₁ = ±π/2)."""


@wp.func
def euler_coordinates(q_p: wp.quat, q_c: wp.quat, b0: wp.vec3, b1: wp.vec3):
    """(x, D): the angles x of R_pᵀ R_c = R_b₀(x₀) R_b₁(x₁) R_b₂(x₂), b₂ = b₀ × b₁ (joint frame,
    orthonormal), and D with rows ∂x_k/∂θ_c (world), = −∂x_k/∂θ_p (module docstring)."""
    b2 = wp.cross(b0, b1)
    B = wp.matrix_from_cols(b0, b1, b2)
    M = wp.transpose(B) * wp.quat_to_matrix(wp.quat_inverse(q_p) * q_c) * B
    x0 = wp.atan2(-M[1, 2], M[2, 2])
    x1 = wp.atan2(M[0, 2], wp.sqrt(M[1, 2] * M[1, 2] + M[2, 2] * M[2, 2]))
    x2 = wp.atan2(-M[0, 1], M[0, 0])
    A0 = wp.quat_rotate(q_p, b0)
    A1 = wp.quat_rotate(q_p * wp.quat_from_axis_angle(b0, x0), b1)
    A2 = wp.quat_rotate(q_c, b2)
    det = wp.dot(A0, wp.cross(A1, A2))
    inv_det = 1.0 / wp.max(wp.abs(det), GIMBAL_FLOOR)
    if det < 0.0:
        inv_det = -inv_det
    D = wp.matrix_from_rows(wp.cross(A1, A2), wp.cross(A2, A0), wp.cross(A0, A1)) * inv_det
    return wp.vec3(x0, x1, x2), D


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
    euler: wp.vec3,
):
    """(s, ∂s/∂c, ∂s/∂θ) of one axis on ``side`` (module docstring). AXIS_EULER rows: ``u_joint`` and
    ``perp_joint`` are b₀, b₁, and s = ``euler`` · x."""
    q_p = wp.transform_get_rotation(F_p)
    o_c = wp.transform_get_translation(F_c)
    if angular == AXIS_EULER:
        angles, D = euler_coordinates(q_p, wp.transform_get_rotation(F_c), u_joint, perp_joint)
        w_e = wp.transpose(D) * euler
        if side == 0:
            w_e = -w_e
        return wp.dot(euler, angles), wp.vec3(0.0), w_e
    u = wp.quat_rotate(q_p, u_joint)
    if angular == AXIS_LINEAR:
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
def unwind(angle: float, reference: float) -> float:
    """The angle ≡ ``angle`` (mod 2π) nearest ``reference``: a hinge coordinate that keeps its turns."""
    return angle + 2.0 * wp.pi * wp.round((reference - angle) / (2.0 * wp.pi))


@wp.func
def axis_motion(s: float, start: float, angular: int) -> float:
    """s − s_t: the motion over the step so far (Euler angles wrapped; hinge coordinates are unwound)."""
    if angular == AXIS_EULER:
        return _wrap(s - start)
    return s - start


@wp.func
def limit_row(s: float, moved: float, limit: wp.vec4, compliance: float, dt: float):
    """(σ, e, k, a) of the limit row at s (module docstring): σ = ±1 for the nearest bound b (upper: +1),
    e = (ke (s − b) + kd (s − s_t)/h)/K its residual (``moved`` = s − s_t), K = ke + kd/h,
    k = K/(1 + K/ρ) its stiffness and a = (K/ρ)/(1 + K/ρ) the share of μ it applies (1/ρ = ``compliance``)."""
    sigma = float(1.0)
    bound = limit[1]
    if s - limit[0] <= limit[1] - s:
        sigma = -1.0
        bound = limit[0]
    K = limit[2] + limit[3] / dt
    residual = (limit[2] * (s - bound) + limit[3] / dt * moved) / K
    ratio = K * compliance
    return sigma, residual, K / (1.0 + ratio), ratio / (1.0 + ratio)


@wp.func
def limit_multiplier(s: float, moved: float, limit: wp.vec4, mu: float, compliance: float, dt: float) -> float:
    """μ after a sweep: μ ← a μ + k e (= a (μ + ρ e)), kept on its bound's side (σ μ ≥ 0); 0 without a
    limit. Its fixed point μ = K e makes the row's force the material's, ke (s − b) + kd ṡ."""
    if limit[2] <= 0.0:
        return 0.0
    sigma, residual, k, a = limit_row(s, moved, limit, compliance, dt)
    return sigma * wp.max(sigma * (a * mu + k * residual), 0.0)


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
    mu: float,
    compliance: float,
    dt: float,
):
    """(e'(s), e''(s)) of the axis's limit, drive and passive spring (module docstring)."""
    moved = axis_motion(s, start, angular)
    rest = s - passive[2]
    if angular == AXIS_EULER:  # hinge coordinates are unwound: their differences keep the turns
        rest = _wrap(rest)
    g = passive[0] * rest + passive[1] / dt * moved
    k = passive[0] + passive[1] / dt
    if limit[2] > 0.0:
        sigma, residual, k_row, a = limit_row(s, moved, limit, compliance, dt)
        force = k_row * residual + a * mu
        if sigma * force > 0.0:  # pushes into the bound's side only
            g += force
            k += k_row
    if mode == MODE_POSITION or mode == MODE_VELOCITY or mode == MODE_POSITION_VELOCITY:
        if mode != MODE_VELOCITY:
            error = s - target[0]
            if angular == AXIS_EULER:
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
    axis_euler: wp.array[wp.vec3],
    axis_limit: wp.array[wp.vec4],
    axis_mode: wp.array[wp.int32],
    axis_gain: wp.array[wp.vec2],
    axis_start: wp.array[float],
    axis_target: wp.array[wp.vec2],
    axis_passive: wp.array[wp.vec3],
    axis_lambda: wp.array[float],
    axis_compliance: wp.array[float],
    dt: float,
):
    """(f, τ, A, B, C) of axis ``k`` on ``side``: −e' ∂s and e'' ∂s ∂sᵀ in blocks."""
    angular = axis_angular[k]
    s, j_lin, j_ang = axis_coordinate(side, F_p, F_c, c_p, c_c, axis_dir[k], axis_perp[k], angular, axis_euler[k])
    start = axis_start[k]
    if angular == AXIS_HINGE:
        s = unwind(s, start)
    g, kk = axis_energy(
        s,
        start,
        angular,
        axis_limit[k],
        axis_mode[k],
        axis_gain[k],
        axis_target[k],
        axis_passive[k],
        axis_lambda[k],
        axis_compliance[k],
        dt,
    )
    return -g * j_lin, -g * j_ang, kk * wp.outer(j_lin, j_lin), kk * wp.outer(j_lin, j_ang), kk * wp.outer(j_ang, j_ang)


@wp.func
def _frames(
    parent: int,
    child: int,
    X_p: wp.transform,
    X_c: wp.transform,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
):
    """(F_p, F_c, c_p, c_c): the world anchor frames and the two COMs (c_p = F_p's origin for the world)."""
    X_parent = wp.transform_identity()
    if parent >= 0:
        X_parent = body_q[parent]
    F_p = X_parent * X_p
    c_p = wp.transform_get_translation(F_p)
    if parent >= 0:
        c_p = wp.transform_point(body_q[parent], body_com[parent])
    return F_p, body_q[child] * X_c, c_p, wp.transform_point(body_q[child], body_com[child])


@wp.func
def _axis_inverse_mass(
    b: int,
    j_lin: wp.vec3,
    j_ang: wp.vec3,
    body_q: wp.array[wp.transform],
    body_mass: wp.array[float],
    body_inv_inertia: wp.array[wp.mat33],
    body_solved: wp.array[wp.int32],
) -> float:
    """∂s M⁻¹ ∂sᵀ of body ``b`` (0 for the world and bodies not solved)."""
    if b < 0:
        return 0.0
    if body_solved[b] == 0:
        return 0.0
    R = wp.quat_to_matrix(wp.transform_get_rotation(body_q[b]))
    inv_inertia = R * body_inv_inertia[b] * wp.transpose(R)
    return wp.dot(j_lin, j_lin) / body_mass[b] + wp.dot(j_ang, inv_inertia * j_ang)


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
    axis_euler: wp.array[wp.vec3],
    axis_q_index: wp.array[wp.int32],
    axis_qd_index: wp.array[wp.int32],
    axis_limit: wp.array[wp.vec4],
    body_mass: wp.array[float],
    body_inv_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    limit_cap: float,  # κ of the limit rows' ρ = κ/(h² w) (LIMIT_SUPPORT_SCALE); 0: pure penalty (no multiplier)
    dual_keep: float,  # the share of μ a step starts with
    # State in:
    body_q: wp.array[wp.transform],
    target_q: wp.array[float],  # Control.joint_target_q (or the model's)
    target_qd: wp.array[float],  # Control.joint_target_qd (or the model's)
    dt: float,
    # In/out:
    axis_start_out: wp.array[float],  # in: the last step's start (hinge rows: the winding reference)
    axis_lambda_out: wp.array[float],
    # Out:
    axis_target_out: wp.array[wp.vec2],
    axis_compliance_out: wp.array[float],
):
    """Each axis's coordinate at the step start (hinge rows unwound nearest the last step's), this
    step's targets (a limited axis's position target clamped to its limits, as Newton's compliant
    path does, so a drive never pushes against its own limit) and its limit row's 1/ρ (read on the device)."""
    k = wp.tid()
    j = axis_joint[k]
    parent = joint_parent[j]
    child = joint_child[j]
    F_p, F_c, c_p, c_c = _frames(parent, child, joint_X_p[j], joint_X_c[j], body_q, body_com)
    angular = axis_angular[k]
    s, jl_c, ja_c = axis_coordinate(1, F_p, F_c, c_p, c_c, axis_dir[k], axis_perp[k], angular, axis_euler[k])
    if angular == AXIS_HINGE:
        s = unwind(s, axis_start_out[k])
    axis_start_out[k] = s
    limit = axis_limit[k]
    target = target_q[axis_q_index[k]]
    compliance = float(0.0)
    if limit[2] > 0.0:
        target = wp.clamp(target, limit[0], limit[1])
        if limit_cap > 0.0:
            s_p, jl_p, ja_p = axis_coordinate(0, F_p, F_c, c_p, c_c, axis_dir[k], axis_perp[k], angular, axis_euler[k])
            w = _axis_inverse_mass(parent, jl_p, ja_p, body_q, body_mass, body_inv_inertia, body_solved)
            w += _axis_inverse_mass(child, jl_c, ja_c, body_q, body_mass, body_inv_inertia, body_solved)
            compliance = dt * dt * w / limit_cap
    axis_target_out[k] = wp.vec2(target, target_qd[axis_qd_index[k]])
    axis_compliance_out[k] = compliance
    axis_lambda_out[k] = axis_lambda_out[k] * dual_keep * float(compliance > 0.0)


@wp.kernel
def reset_axis_winding(
    # Model:
    axis_joint: wp.array[wp.int32],
    model_joint: wp.array[wp.int32],
    joint_world: wp.array[wp.int32],
    axis_rest: wp.array[float],
    world_mask: wp.array[wp.bool],
    world_count: int,
    # Out:
    axis_start_out: wp.array[float],
):
    """Hinge rows of the selected worlds unwind from their construction coordinate (``joint_q``) again."""
    k = wp.tid()
    if world_mask:
        w = joint_world[model_joint[axis_joint[k]]]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    axis_start_out[k] = axis_rest[k]


@wp.func
def euler_basis(a0: wp.vec3, a1: wp.vec3, a2: wp.vec3, count: int):
    """(b₀, b₁, σ) of a D6's ``count`` (2 or 3) orthogonal angular axes (module docstring): 3 axes
    b = (a₀, a₁), σ = sign(a₂ · (a₀ × a₁)); 2 axes b = (a₀, a₀ × a₁), σ = −1 (q₁ = −x₂)."""
    b0 = wp.normalize(a0)
    b1 = wp.normalize(a1)
    if count == 2:
        return b0, wp.normalize(wp.cross(b0, b1)), -1.0
    sigma = float(1.0)
    if wp.dot(wp.cross(b0, b1), a2) < 0.0:
        sigma = -1.0
    return b0, b1, sigma


@wp.func
def _add_wrenches(
    parent: int,
    child: int,
    f_c: wp.vec3,
    t_c: wp.vec3,
    f_p: wp.vec3,
    t_p: wp.vec3,
    body_f: wp.array[wp.spatial_vector],
):
    wp.atomic_add(body_f, child, wp.spatial_vector(f_c, t_c))
    if parent >= 0:
        wp.atomic_add(body_f, parent, wp.spatial_vector(f_p, t_p))


@wp.func
def joint_force_wrench(
    j: int,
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
    body_q: wp.array[wp.transform],
    joint_f: wp.array[float],
    body_f_out: wp.array[wp.spatial_vector],
):
    """Joint ``j``'s generalized forces ``joint_f`` as world wrenches about its bodies' COMs, added to
    ``body_f_out`` (:func:`joint_force_wrenches`; differentiable, :mod:`newton_vbd.adjoint.rigid`)."""
    kind = joint_type[j]
    if not joint_enabled[j] or kind == _TYPE_FIXED:
        return
    parent = joint_parent[j]
    child = joint_child[j]
    F_p, F_c, c_p, c_c = _frames(parent, child, joint_X_p[j], joint_X_c[j], body_q, body_com)
    start = joint_qd_start[j]
    zero = wp.vec3(0.0)
    if kind == _TYPE_FREE or kind == _TYPE_DISTANCE or kind == _TYPE_ROD:
        f = wp.vec3(joint_f[start], joint_f[start + 1], joint_f[start + 2])
        t = wp.vec3(joint_f[start + 3], joint_f[start + 4], joint_f[start + 5])
        _add_wrenches(parent, child, f, t, -f, -(t + wp.cross(c_c - c_p, f)), body_f_out)
        return
    if kind == _TYPE_BALL:
        t = wp.vec3(joint_f[start], joint_f[start + 1], joint_f[start + 2])
        _add_wrenches(parent, child, zero, t, zero, -t, body_f_out)
        return
    n_lin = joint_dof_dim[j, 0]
    n_ang = joint_dof_dim[j, 1]
    q_p = wp.transform_get_rotation(F_p)
    o_c = wp.transform_get_translation(F_c)
    force = wp.vec3(0.0)
    for i in range(3):  # a constant bound (unrolled): Warp differentiates it (newton_vbd.adjoint.rigid)
        if i < n_lin:
            force += joint_f[start + i] * wp.quat_rotate(q_p, wp.normalize(joint_axis[start + i]))
    torque = wp.vec3(0.0)
    first = start + n_lin
    if n_ang == 1:
        torque = joint_f[first] * wp.quat_rotate(q_p, wp.normalize(joint_axis[first]))
    elif n_ang > 1:
        last = first + n_ang - 1
        b0, b1, sigma = euler_basis(joint_axis[first], joint_axis[first + 1], joint_axis[last], n_ang)
        angles, D = euler_coordinates(q_p, wp.transform_get_rotation(F_c), b0, b1)
        weights = wp.vec3(joint_f[first], joint_f[first + 1], 0.0)  # Σ f_k w_k
        if n_ang == 2:
            weights = wp.vec3(joint_f[first], 0.0, -joint_f[first + 1])
        else:
            weights[2] = sigma * joint_f[first + 2]
        torque = wp.transpose(D) * weights
    # the force acts between the child's anchor and the rail point at it (turning with the parent)
    _add_wrenches(
        parent,
        child,
        force,
        torque + wp.cross(o_c - c_c, force),
        -force,
        -(torque + wp.cross(o_c - c_p, force)),
        body_f_out,
    )


def joint_force_inputs(model, body_q: wp.array, joint_f: wp.array) -> list:
    """The inputs of :func:`joint_force_wrenches` (and of its differentiable twin in
    :mod:`newton_vbd.adjoint.rigid`): the model's joint arrays, the bodies' poses and ``joint_f``."""
    return [
        model.joint_type,
        model.joint_enabled,
        model.joint_parent,
        model.joint_child,
        model.joint_X_p,
        model.joint_X_c,
        model.joint_qd_start,
        model.joint_dof_dim,
        model.joint_axis,
        model.body_com,
        body_q,
        joint_f,
    ]


@wp.kernel
def joint_force_wrenches(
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
    joint_f: wp.array[float],  # Control.joint_f
    # Out (accumulated into a copy of state.body_f):
    body_f_out: wp.array[wp.spatial_vector],
):
    """Each joint's generalized forces ``joint_f`` as world wrenches about its bodies' COMs (module
    docstring), at the poses ``body_q``."""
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
