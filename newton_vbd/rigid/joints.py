"""Joints as stiff elastic potentials between bodies (paper Sec. 6.2, Fig. 23): the device side.

A joint j with parent body P (or the world) and child body C has world anchor frames
F_p = X_P · joint_X_p and F_c = X_C · joint_X_c, which coincide when the joint is satisfied.
Its potential, with the stiffnesses of :class:`newton_vbd.config.RigidConfig` (d = o_c − o_p,
o: frame origins, R: rotations of F_c, F_p):

    E_lin = ½ k_lin ‖d‖²                        BALL, REVOLUTE, FIXED, D6 with no free linear axis
    E_lin = ½ k_lin ‖P d‖²,  P = I − Σ u uᵀ     PRISMATIC, D6: u = R_p u_joint its free linear axes
    E_ang = ½ k_ang ‖R_c a − R_p a‖²            REVOLUTE, D6 with one free angular axis a
    E_ang = ¼ k_ang Σ_i ‖R_c e_i − R_p e_i‖²    FIXED, PRISMATIC, D6 with no free angular axis
    E_ang = ½ k_ang ((R_p a₀)·(R_c a₁))²        D6 with two free angular axes a₀ ⊥ a₁ (Newton's
                                                 order: rot = R_a₀(q₀) R_a₁(q₁) keeps R_c a₁ ⊥ R_p a₀;
                                                 = ½ k_ang sin² q_m of the locked Euler angle q_m)
    E_dist = ½ k_lin (‖d‖ − clamp(‖d‖, lo, hi))²  DISTANCE (bounds < 0: none)
    E_rod = ½ Σ ke_i y_i² + ½ Σ ke_i φ_i²         ROD: y = R_pᵀ d (shear, shear, stretch), φ = log(q_rest⁻¹
                                                 q_p⁻¹ q_c) (bend, bend, twist), Newton's material
                                                 joint_target_ke/kd (uncapped: they are the material)

so E_ang ≈ ½ k_ang ‖φ_locked‖² at a small relative rotation φ; BALL and D6 with three free angular
axes have no E_ang. With ``RigidConfig.joint_linear_damping`` / ``_angular`` c > 0 (Newton's
``rigid_joint_*_kd``) every joint but DISTANCE and ROD also carries implicit Euler's damper
c/(2h) ‖C − C_t‖² on its locked residuals C (those of the augmented Lagrangian below, C_t at the
step start; :func:`_structural_damper`): the force −c Ċ, uncapped, Gauss–Newton blocks Jᵀ (c/h) J.
The free axes' limits, drives and passive springs are scalar potentials of the
joint coordinate (:mod:`newton_vbd.rigid.joint_axes`). Host side (validation, upload):
:mod:`newton_vbd.rigid.joint_model`.

Stiffness cap: block Gauss–Seidel over bodies resolves a joint only as fast as k h²/m_eff lets it
(m_eff: the effective mass of the anchors), so a joint much stiffer than its bodies' inertia over
one step converges so slowly that a chain swings visibly too slowly. Each step the joint therefore
acts with the 3×3 stiffness matrices (world frame, from the step-start poses)

    K_lin = (I/k_lin + h²/κ · W_lin)⁻¹,   W_lin = Σ_ends (I/m + [r]× I_w⁻¹ [r]×ᵀ)
    K_ang = (I/k_ang + h²/κ · W_ang)⁻¹,   W_ang = Σ_ends I_w⁻¹

(W: the Delassus operator of the anchors, r an anchor's offset from its body's COM, I_w the world
inertia; kinematic and world ends contribute 0), i.e. k in series with κ m_eff/h² in every
direction: k where the bodies are heavy enough, κ times their inertia over a step where they are
not. A capped joint stretches under a load F by ≈ h²/κ · W F (its constraint acceleration times
h²/κ). With K, the forces and torques above read −K_lin (o_c − o_p) and K_ang applied to
½ Σ_i R_c e_i × R_p e_i (FIXED) or, projected off the hinge axis, to R_c a × R_p a (REVOLUTE).
The scalar terms (universal, distance) use the mean stiffness tr(K)/3.

Augmented Lagrangian (``RigidConfig.joint_augmented_lagrangian``, AVBD's dual ascent, Giles et
al. 2025): each joint also carries multipliers λ_lin, λ_ang (world) on its locked residual C (P d,
and the weld's rotation vector, the hinge's a_p × a_c, the universal's scalar), and its potential
becomes ½ (C − αC₀)ᵀ K (C − αC₀) + λᵀ(C − αC₀), C₀ the residual at the step start. After every sweep
λ ← λ + K (C − αC₀); λ is kept across steps (``joint_multiplier_warm_start``) until a reset
(:func:`reset_joint_history`). The multiplier
carries the load, so a capped joint no longer stretches by h²/κ · W F: an error left at a step's
end decays by α per step. Two details keep it stable: α > 0 (stabilization, as AVBD's α): at
α = 0 a warm-started λ integrates the step-end error like an integral controller and a hanging
chain winds up and diverges; and the anchor of a loaded joint adds the tension stiffness
(F·r)(I − r̂r̂ᵀ) to its body's rotation block (:func:`tension_stiffness`), without which a light
link carrying a multiplier's load overshoots its rotation step and the chain explodes once it swings.

Growing penalty (AVBD's ramp, Giles et al. 2025): after each multiplier update the joint's K grows
by β ‖C − αC₀‖ (``RigidConfig.joint_penalty_growth_linear`` / ``_angular``, at most to k_lin /
k_ang; residuals below GROWTH_FLOOR, float32 rounding of the poses, do not count), and each step
keeps ``joint_penalty_decay`` γ of what it grew. A joint whose residual
persists stiffens, so the capped K need not be reached through the multiplier alone. That is what
a joint between two links of near-zero inertia needs: its cap κ m_eff/h² is then near zero, the
multiplier is the only thing holding it, and as an integral controller without a proportional
part it winds up. Measured: a gripper finger (0.22 kg) hanging from two 0.01 kg gantry links of
inertia 1e-6 kg·m² (Newton's vbd_gripper examples) swung out to 0.93 rad within 1 s without the
growth and holds at 0 with it; joints that are satisfied do not grow (two-link pendulum period,
the driven arm's float32 jitter unchanged).
"""

from __future__ import annotations

import warp as wp

from .joint_axes import AXIS_HINGE, axis_block, axis_coordinate, axis_motion, limit_multiplier, unwind
from .math import body_com_world, point_block, quat_log, world_inertia

wp.set_module_options({"enable_backward": False})

JOINT_BALL, JOINT_REVOLUTE, JOINT_FIXED, JOINT_GENERIC, JOINT_DISTANCE, JOINT_ROD = range(6)

GROWTH_FLOOR = wp.constant(1.0e-6)
"""[m or rad] a joint residual below which its penalty does not grow: ~10 float32 ulps of a pose at 1 m."""
"""Device kinds: GENERIC is PRISMATIC and D6 (free axes in ``lin_axes`` / ``ang_axes``)."""


@wp.struct
class JointData:
    """The modeled joints with a dynamic end, each body's CSR list of them, and their limit/drive axes."""

    parent: wp.array[wp.int32]  # −1: the world
    child: wp.array[wp.int32]
    kind: wp.array[wp.int32]  # JOINT_*
    X_p: wp.array[wp.transform]  # anchor frame in the parent's body frame (world if parent = −1)
    X_c: wp.array[wp.transform]  # anchor frame in the child's body frame
    axis: wp.array[wp.vec3]  # unit hinge axis in the joint frame (REVOLUTE)
    lin_free: wp.array[wp.int32]  # GENERIC: free linear axes, rows 0 … lin_free − 1 of lin_axes
    lin_axes: wp.array[wp.mat33]  # orthonormal rows, joint frame
    ang_free: wp.array[wp.int32]  # GENERIC: free angular axes, rows of ang_axes
    ang_axes: wp.array[wp.mat33]
    distance: wp.array[wp.vec2]  # DISTANCE: [lo, hi] of ‖d‖ [m], < 0: no bound
    rod_ke: wp.array[wp.spatial_vector]  # ROD: shear x, y, stretch z [N/m]; bend x, y, twist z [N·m/rad]
    rod_kd: wp.array[wp.spatial_vector]  # ROD: their dampings [N·s/m], [N·m·s/rad]
    rod_rest: wp.array[wp.quat]  # ROD: the child anchor's rotation relative to the parent's at rest
    rod_start: wp.array[wp.spatial_vector]  # ROD: (y, φ) at the step start
    dahl: wp.array[wp.vec2]  # ROD: Dahl friction (ε_max, τ [rad]); (0, 0): none
    dahl_stress: wp.array[wp.vec3]  # ROD: the friction stress σ [N·m] (bend x, y, twist z) at the step start
    dahl_last: wp.array[wp.vec3]  # ROD: the last step's strain increment Δφ [rad]
    dahl_tangent: wp.array[wp.vec3]  # ROD: this step's friction stiffness C [N·m/rad]
    model_joint: wp.array[wp.int32]  # the joint's index in the model
    enabled: wp.array[wp.bool]  # the model's joint_enabled (by model joint), read each step: a disabled joint acts not
    stiffness_linear: wp.array[wp.mat33]  # K_lin of this step, world [N/m]
    stiffness_angular: wp.array[wp.mat33]  # K_ang of this step, world [N·m/rad]
    dual: int  # 1: augmented Lagrangian (module docstring)
    stabilization: float  # α: the share of the step-start residual C₀ a step leaves in place
    lambda_lin: wp.array[wp.vec3]  # λ [N], world
    lambda_ang: wp.array[wp.vec3]  # λ [N·m], world
    residual0_lin: wp.array[wp.vec3]  # α C₀, world
    residual0_ang: wp.array[wp.vec3]
    bias_lin: wp.array[wp.vec3]  # λ − K α C₀: what the potential adds to K C (zero without the dual)
    bias_ang: wp.array[wp.vec3]
    growth: wp.array[wp.vec2]  # the penalty grown on a persistent residual: + linear [N/m], angular [N·m/rad]
    damping: wp.vec2  # c_lin [N·s/m], c_ang [N·m·s/rad] of the structural damper (RigidConfig); 0: none
    damper_start_lin: wp.array[wp.vec3]  # C_lin at the step start, world (with damping only)
    damper_start_ang: wp.array[wp.vec3]  # C_ang at the step start
    body_offsets: wp.array[wp.int32]  # CSR, body_count + 1
    body_entries: wp.array[wp.int32]  # joint * 2 + side (0: parent, 1: child)
    # Limit / drive axes (joint_axes.py), CSR by joint:
    axis_offsets: wp.array[wp.int32]  # joint_count + 1
    axis_dir: wp.array[wp.vec3]  # the free axis, joint frame
    axis_perp: wp.array[wp.vec3]  # hinge: a unit vector ⊥ axis_dir (measures the angle); Euler: b₁
    axis_angular: wp.array[wp.int32]  # joint_axes.AXIS_LINEAR, AXIS_HINGE, AXIS_EULER
    axis_euler: wp.array[wp.vec3]  # AXIS_EULER: s = w · x of the Euler angles x in (axis_dir, axis_perp)
    axis_limit: wp.array[wp.vec4]  # lower, upper [m or rad], ke, kd
    axis_mode: wp.array[wp.int32]  # newton.JointTargetMode
    axis_gain: wp.array[wp.vec2]  # target ke, kd
    axis_q_index: wp.array[wp.int32]  # into joint_target_q
    axis_qd_index: wp.array[wp.int32]  # into joint_target_qd
    axis_start: wp.array[float]  # the coordinate at the step start
    axis_target: wp.array[wp.vec2]  # this step's (position, velocity) target
    axis_passive: wp.array[wp.vec3]  # joint_stiffness, joint_damping, joint_rest_q
    axis_rest: wp.array[float]  # hinge rows: the winding reference after construction and reset (joint_q)
    axis_lambda: wp.array[float]  # limit rows: the multiplier μ [N or N·m] (joint_axes.py), kept across steps
    axis_compliance: wp.array[float]  # limit rows: 1/ρ = h² w/κ of this step [m/N or rad/(N·m)]; 0: pure penalty


@wp.func
def _series_stiffness(k: float, W: wp.mat33, inv_cap: float) -> wp.mat33:
    """(I/k + inv_cap · W)⁻¹; k ≤ 0 switches the term off."""
    if k <= 0.0:
        return wp.mat33(0.0)
    return wp.inverse(wp.identity(n=3, dtype=float) * (1.0 / k) + W * inv_cap)


@wp.kernel
def joint_stiffness(
    # Model:
    joints: JointData,
    body_mass: wp.array[float],
    body_inv_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    linear_stiffness: float,
    angular_stiffness: float,
    stiffness_cap: float,
    dual_keep: float,
    growth_keep: float,
    # State in:
    body_q: wp.array[wp.transform],
    dt: float,
):
    """K_lin and K_ang of every joint for this step (module docstring), into ``joints``; the
    multipliers keep ``dual_keep`` of their last value (warm start), the grown penalty ``growth_keep``."""
    j = wp.tid()
    W_lin = wp.mat33(0.0)
    W_ang = wp.mat33(0.0)
    for side in range(2):
        b = joints.parent[j]
        X_anchor = joints.X_p[j]
        if side == 1:
            b = joints.child[j]
            X_anchor = joints.X_c[j]
        if b >= 0:
            if body_solved[b] != 0:
                X = body_q[b]
                inv_inertia = world_inertia(wp.transform_get_rotation(X), body_inv_inertia[b])
                r = wp.transform_get_translation(X * X_anchor) - body_com_world(X, body_com[b])
                rx = wp.skew(r)
                W_lin += wp.identity(n=3, dtype=float) * (1.0 / body_mass[b]) + rx * inv_inertia * wp.transpose(rx)
                W_ang += inv_inertia
    inv_cap = dt * dt / stiffness_cap
    K_lin = _series_stiffness(linear_stiffness, W_lin, inv_cap)
    K_ang = _series_stiffness(angular_stiffness, W_ang, inv_cap)
    if joints.dual != 0:
        growth = joints.growth[j] * growth_keep
        joints.growth[j] = growth
        K_lin += wp.identity(n=3, dtype=float) * growth[0]
        K_ang += wp.identity(n=3, dtype=float) * growth[1]
    joints.stiffness_linear[j] = K_lin
    joints.stiffness_angular[j] = K_ang
    if joints.kind[j] == JOINT_ROD:
        F_p, F_c, c_p, c_c = joint_frames(j, joints, body_q, body_com)
        y, phi = rod_strains(F_p, F_c, joints.rod_rest[j])
        joints.rod_start[j] = wp.spatial_vector(y, phi)
        dahl = joints.dahl[j]
        if dahl[0] > 0.0:
            joints.dahl_tangent[j] = dahl_tangent(
                wp.spatial_bottom(joints.rod_ke[j]), dahl, joints.dahl_stress[j], joints.dahl_last[j]
            )
    if joints.damping[0] > 0.0 or joints.damping[1] > 0.0:
        C_lin, C_ang = locked_residual(j, joints, body_q, body_com)
        joints.damper_start_lin[j] = C_lin
        joints.damper_start_ang[j] = C_ang
    if joints.dual != 0:
        if not joints.enabled[joints.model_joint[j]]:  # switched off: re-enabled, it starts unloaded
            dual_keep = 0.0
            joints.growth[j] = wp.vec2(0.0)
        joints.lambda_lin[j] = joints.lambda_lin[j] * dual_keep
        joints.lambda_ang[j] = joints.lambda_ang[j] * dual_keep
        C_lin, C_ang = locked_residual(j, joints, body_q, body_com)
        joints.residual0_lin[j] = joints.stabilization * C_lin
        joints.residual0_ang[j] = joints.stabilization * C_ang
        _update_bias(j, joints)


# ---------------------------------------------------------------- geometry and wrench helpers


@wp.func
def joint_frames(j: int, joints: JointData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    """(F_p, F_c, c_p, c_c): world anchor frames and the two COMs (c_p = o_p for the world)."""
    parent = joints.parent[j]
    child = joints.child[j]
    X_parent = wp.transform_identity()
    c_p = wp.vec3(0.0)
    if parent >= 0:
        X_parent = body_q[parent]
        c_p = body_com_world(X_parent, body_com[parent])
    F_p = X_parent * joints.X_p[j]
    if parent < 0:
        c_p = wp.transform_get_translation(F_p)
    X_child = body_q[child]
    return F_p, X_child * joints.X_c[j], c_p, body_com_world(X_child, body_com[child])


@wp.func
def vector_block(J_lin: wp.mat33, J_ang: wp.mat33, gradient: wp.vec3, K: wp.mat33):
    """(f, τ, A, B, C) of a potential of y with ∂y/∂(c, θ) = [J_lin, J_ang], ∂E/∂y = ``gradient``,
    Gauss–Newton Hessian Jᵀ K J (PSD; drops the curvature of y, which vanishes with the residual)."""
    Jl = wp.transpose(J_lin)
    Ja = wp.transpose(J_ang)
    return -(Jl * gradient), -(Ja * gradient), Jl * K * J_lin, Jl * K * J_ang, Ja * K * J_ang


@wp.func
def scalar_block(j_lin: wp.vec3, j_ang: wp.vec3, gradient: float, k: float):
    """(f, τ, A, B, C) of a potential e(s) with ∂s/∂(c, θ) = (j_lin, j_ang), e' = gradient, e'' ≈ k."""
    return (
        -gradient * j_lin,
        -gradient * j_ang,
        k * wp.outer(j_lin, j_lin),
        k * wp.outer(j_lin, j_ang),
        k * wp.outer(j_ang, j_ang),
    )


@wp.func
def tension_stiffness(r: wp.vec3, force: wp.vec3) -> wp.mat33:
    """The PSD part of the curvature of −force·(R r) in θ: (F·r)(I − r̂ r̂ᵀ) while F pulls the anchor
    away from the COM (exact for F ∥ r). Gauss–Newton drops it; an anchor carrying a multiplier's
    load on a light body needs it, or the body's rotation step overshoots."""
    tension = wp.dot(force, r)
    length_sq = wp.length_sq(r)
    if tension <= 0.0 or length_sq < 1.0e-12:
        return wp.mat33(0.0)
    return tension * (wp.identity(n=3, dtype=float) - wp.outer(r, r) / length_sq)


@wp.func
def _mean(K: wp.mat33) -> float:
    return (K[0, 0] + K[1, 1] + K[2, 2]) / 3.0


@wp.func
def _hinge(r_self: wp.vec3, r_other: wp.vec3, K: wp.mat33):
    """Torque and Hessian aligning the unit vector r_self with r_other, off the r_self axis."""
    P = wp.identity(n=3, dtype=float) - wp.outer(r_self, r_self)
    K_perp = P * K * P
    return K_perp * wp.cross(r_self, r_other), K_perp


@wp.func
def locked_projector(q_p: wp.quat, axes: wp.mat33, free: int) -> wp.mat33:
    """P = I − Σ u uᵀ over the first ``free`` rows of ``axes`` rotated by q_p (world)."""
    P = wp.identity(n=3, dtype=float)
    for i in range(free):
        u = wp.quat_rotate(q_p, axes[i])
        P -= wp.outer(u, u)
    return P


@wp.func
def fixed_mismatch(q_p: wp.quat, q_c: wp.quat) -> wp.vec3:
    """½ Σ_i R_p e_i × R_c e_i: the rotation vector of R_c R_pᵀ to first order."""
    mismatch = wp.vec3(0.0)
    for i in range(3):
        e = wp.vec3(0.0)
        e[i] = 1.0
        mismatch += 0.5 * wp.cross(wp.quat_rotate(q_p, e), wp.quat_rotate(q_c, e))
    return mismatch


# ---------------------------------------------------------------- rods


@wp.func
def right_jacobian_inverse(phi: wp.vec3) -> wp.mat33:
    """J_r⁻¹(φ) of SO(3): log(exp(φ) exp(w)) = φ + J_r⁻¹(φ) w + O(w²)."""
    angle = wp.length(phi)
    X = wp.skew(phi)
    coefficient = 1.0 / 12.0 + angle * angle / 720.0  # the series below ~1e-2 rad (float32 cancellation)
    if angle > 1.0e-2:
        coefficient = 1.0 / (angle * angle) - (1.0 + wp.cos(angle)) / (2.0 * angle * wp.sin(angle))
    return wp.identity(n=3, dtype=float) + 0.5 * X + coefficient * (X * X)


@wp.func
def dahl_tangent(k: wp.vec3, dahl: wp.vec2, stress: wp.vec3, last: wp.vec3) -> wp.vec3:
    """C_i [N·m/rad]: the slope of the Dahl curve dσ/dφ = (σ_max − s σ)/τ (σ_max = k_i ε_max, s the
    direction of motion) for this step, taken as the last step's direction and its secant over the
    last increment a = |Δφ_i|: (σ_max − s σ)(1 − e^(−a/τ))/a; after no motion (a = 0) s = 0, the
    mean of both directions' slopes."""
    tau = dahl[1]
    out = wp.vec3(0.0)
    for i in range(3):
        sigma_max = k[i] * dahl[0]
        a = wp.abs(last[i])
        s = float(0.0)  # at rest: the mean of the two directions' slopes, σ_max/τ
        if last[i] > 0.0:
            s = 1.0
        elif last[i] < 0.0:
            s = -1.0
        slope = 1.0 / tau
        if a > 1.0e-6 * tau:
            slope = (1.0 - wp.exp(-a / tau)) / a
        out[i] = wp.max(sigma_max - s * stress[i], 0.0) * slope
    return out


@wp.func
def dahl_advance(k: wp.vec3, dahl: wp.vec2, stress: wp.vec3, delta: wp.vec3) -> wp.vec3:
    """σ after a strain increment Δφ (per axis): the exact solution of dσ/dφ = (σ_max − s σ)/τ with
    s = sign(Δφ_i), σ = s σ_max − (s σ_max − σ₀) e^(−|Δφ_i|/τ); unchanged where Δφ_i = 0."""
    out = stress
    for i in range(3):
        if delta[i] != 0.0:
            target = wp.sign(delta[i]) * k[i] * dahl[0]
            out[i] = target - (target - stress[i]) * wp.exp(-wp.abs(delta[i]) / dahl[1])
    return out


@wp.kernel
def update_rod_friction(
    # Model:
    joints: JointData,
    body_com: wp.array[wp.vec3],
    # State out:
    body_q: wp.array[wp.transform],
    # Out (by model joint, Newton's SolverVBD.joint_sigma_prev / joint_kappa_prev):
    stress_out: wp.array[wp.vec3],
    strain_out: wp.array[wp.vec3],
):
    """At the step end: each rod's strain, and each Dahl rod's friction stress advanced over the
    step's strain increment."""
    j = wp.tid()
    if joints.kind[j] != JOINT_ROD:
        return
    F_p, F_c, c_p, c_c = joint_frames(j, joints, body_q, body_com)
    y, phi = rod_strains(F_p, F_c, joints.rod_rest[j])
    strain_out[joints.model_joint[j]] = phi
    dahl = joints.dahl[j]
    if dahl[0] <= 0.0:
        return
    delta = phi - wp.spatial_bottom(joints.rod_start[j])
    stress = dahl_advance(wp.spatial_bottom(joints.rod_ke[j]), dahl, joints.dahl_stress[j], delta)
    joints.dahl_stress[j] = stress
    joints.dahl_last[j] = delta
    stress_out[joints.model_joint[j]] = stress


@wp.kernel
def reset_joint_history(
    # Model:
    joints: JointData,
    joint_world: wp.array[wp.int32],
    world_mask: wp.array[wp.bool],
    world_count: int,
    # Out (by model joint, Newton's SolverVBD.joint_sigma_prev / joint_kappa_prev):
    stress_out: wp.array[wp.vec3],
    strain_out: wp.array[wp.vec3],
):
    """What the joints of the selected worlds (a null mask: all) carry from step to step, back to its
    value at construction: the multipliers λ_lin, λ_ang, the grown penalties, the limit rows' μ, the
    Dahl stresses and strain increments (and the step-end σ, φ reported by model joint). A step after
    the reset then starts as a new solver's first step does."""
    j = wp.tid()
    m = joints.model_joint[j]
    if world_mask:
        w = joint_world[m]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    joints.lambda_lin[j] = wp.vec3(0.0)
    joints.lambda_ang[j] = wp.vec3(0.0)
    joints.growth[j] = wp.vec2(0.0)
    joints.dahl_stress[j] = wp.vec3(0.0)
    joints.dahl_last[j] = wp.vec3(0.0)
    for k in range(joints.axis_offsets[j], joints.axis_offsets[j + 1]):
        joints.axis_lambda[k] = 0.0
    stress_out[m] = wp.vec3(0.0)
    strain_out[m] = wp.vec3(0.0)


@wp.func
def rod_strains(F_p: wp.transform, F_c: wp.transform, rest: wp.quat):
    """(y, φ): y = R_pᵀ d (shear x, y, stretch z in the parent anchor frame), φ = log(q_rest⁻¹ q_p⁻¹ q_c)
    (bend x, y, twist z in the child anchor frame; 0 at structural rest)."""
    q_p = wp.transform_get_rotation(F_p)
    y = wp.quat_rotate_inv(q_p, wp.transform_get_translation(F_c) - wp.transform_get_translation(F_p))
    e = wp.quat_inverse(rest) * wp.quat_inverse(q_p) * wp.transform_get_rotation(F_c)
    return y, quat_log(e)


@wp.func
def _rod(
    side: int, j: int, joints: JointData, F_p: wp.transform, F_c: wp.transform, c_p: wp.vec3, c_c: wp.vec3, dt: float
):
    """E = ½ Σ ke_i y_i² + ½ Σ ke_i φ_i² plus the dampers kd_i/(2h) (· − ·_t)², diagonal in (y, φ):
    ∂y/∂(c_p, θ_p) = (−R_pᵀ, R_pᵀ[o_c − c_p]×), ∂y/∂(c_c, θ_c) = (R_pᵀ, −R_pᵀ[r_c]×) and
    ∂φ/∂θ_c = J_r⁻¹(φ) R_cᵀ = −∂φ/∂θ_p (right and left perturbations of q_rest⁻¹ q_p⁻¹ q_c)."""
    y, phi = rod_strains(F_p, F_c, joints.rod_rest[j])
    ke = joints.rod_ke[j]
    kd = joints.rod_kd[j] / dt
    start = joints.rod_start[j]
    k_lin = wp.spatial_top(ke) + wp.spatial_top(kd)
    g_lin = wp.cw_mul(wp.spatial_top(ke), y) + wp.cw_mul(wp.spatial_top(kd), y - wp.spatial_top(start))
    k_ang = wp.spatial_bottom(ke) + wp.spatial_bottom(kd)
    g_ang = wp.cw_mul(wp.spatial_bottom(ke), phi) + wp.cw_mul(wp.spatial_bottom(kd), phi - wp.spatial_bottom(start))
    if joints.dahl[j][0] > 0.0:  # Dahl friction: σ + C (φ − φ_t), linearized over the step
        tangent = joints.dahl_tangent[j]
        k_ang += tangent
        g_ang += joints.dahl_stress[j] + wp.cw_mul(tangent, phi - wp.spatial_bottom(start))
    Rt = wp.transpose(wp.quat_to_matrix(wp.transform_get_rotation(F_p)))
    o_c = wp.transform_get_translation(F_c)
    J_ang = right_jacobian_inverse(phi) * wp.transpose(wp.quat_to_matrix(wp.transform_get_rotation(F_c)))
    if side == 0:
        f, tau, A, B, C = vector_block(-Rt, Rt * wp.skew(o_c - c_p), g_lin, wp.diag(k_lin))
        J_ang = -J_ang
    else:
        f, tau, A, B, C = vector_block(Rt, -(Rt * wp.skew(o_c - c_c)), g_lin, wp.diag(k_lin))
    fa, ta, Aa, Ba, Ca = vector_block(wp.mat33(0.0), J_ang, g_ang, wp.diag(k_ang))
    return f, tau + ta, A, B, C + Ca


# ---------------------------------------------------------------- structural terms


@wp.func
def _projected_linear(
    side: int, F_p: wp.transform, F_c: wp.transform, c_p: wp.vec3, c_c: wp.vec3, P: wp.mat33, K: wp.mat33, lam: wp.vec3
):
    """E = ½ yᵀ K y + λᵀ y, y = P d with P turning with the parent: ∂y/∂θ_p = P[o_c − c_p]× − [y]×."""
    o_c = wp.transform_get_translation(F_c)
    y = P * (o_c - wp.transform_get_translation(F_p))
    gradient = K * y + P * lam
    if side == 0:
        return vector_block(-P, P * wp.skew(o_c - c_p) - wp.skew(y), gradient, K)
    return vector_block(P, -(P * wp.skew(o_c - c_c)), gradient, K)


@wp.func
def _universal(side: int, q_p: wp.quat, q_c: wp.quat, axes: wp.mat33, K: wp.mat33, lam: float):
    """E = ½ k C² + λ C, C = (R_p a₀)·(R_c a₁): ∂C/∂θ_p = R_p a₀ × R_c a₁ = −∂C/∂θ_c."""
    a0 = wp.quat_rotate(q_p, axes[0])
    a1 = wp.quat_rotate(q_c, axes[1])
    k = _mean(K)
    j = wp.cross(a0, a1)
    if side == 1:
        j = -j
    return scalar_block(wp.vec3(0.0), j, k * wp.dot(a0, a1) + lam, k)


@wp.func
def _distance(
    side: int, F_p: wp.transform, F_c: wp.transform, c_p: wp.vec3, c_c: wp.vec3, bounds: wp.vec2, K: wp.mat33
):
    """E = ½ k (ℓ − clamp(ℓ, lo, hi))², ℓ = ‖d‖: ∂ℓ/∂(c, θ) = ±(n, r × n), n = d/ℓ."""
    o_p = wp.transform_get_translation(F_p)
    o_c = wp.transform_get_translation(F_c)
    d = o_c - o_p
    length = wp.length(d)
    zero = wp.mat33(0.0)
    excess = float(0.0)
    if bounds[1] >= 0.0 and length > bounds[1]:
        excess = length - bounds[1]
    if bounds[0] >= 0.0 and length < bounds[0]:
        excess = length - bounds[0]
    if excess == 0.0 or length < 1.0e-9:
        return wp.vec3(0.0), wp.vec3(0.0), zero, zero, zero
    n = d / length
    k = _mean(K)
    if side == 0:
        return scalar_block(-n, -wp.cross(o_p - c_p, n), k * excess, k)
    return scalar_block(n, wp.cross(o_c - c_c, n), k * excess, k)


@wp.func
def _angular_generic(side: int, j: int, joints: JointData, q_p: wp.quat, q_c: wp.quat, K: wp.mat33):
    """The E_ang of a GENERIC joint by its free angular axes: 0 weld, 1 hinge, 2 universal, 3 none."""
    free = joints.ang_free[j]
    tau = wp.vec3(0.0)
    zero = wp.mat33(0.0)
    C = zero
    lam = joints.bias_ang[j]
    sign = 1.0 - 2.0 * float(side)  # λ acts with +1 on the parent, −1 on the child
    if free == 0:
        tau = sign * (K * fixed_mismatch(q_p, q_c) + lam)
        C = K
    elif free == 1:
        a = joints.ang_axes[j][0]
        a_p = wp.quat_rotate(q_p, a)
        a_c = wp.quat_rotate(q_c, a)
        if side == 0:
            tau, C = _hinge(a_p, a_c, K)
            tau += lam - wp.dot(lam, a_p) * a_p
        else:
            tau, C = _hinge(a_c, a_p, K)
            tau -= lam - wp.dot(lam, a_c) * a_c
    elif free == 2:
        f, tau, A, B, C = _universal(side, q_p, q_c, joints.ang_axes[j], K, lam[0])
    return tau, C


@wp.func
def _structural_block(
    side: int, j: int, joints: JointData, F_p: wp.transform, F_c: wp.transform, c_p: wp.vec3, c_c: wp.vec3, dt: float
):
    """(f, τ, A, B, C) of the joint's own potential (module docstring) on one side."""
    o_p = wp.transform_get_translation(F_p)
    o_c = wp.transform_get_translation(F_c)
    q_p = wp.transform_get_rotation(F_p)
    q_c = wp.transform_get_rotation(F_c)
    K_lin = joints.stiffness_linear[j]
    K_ang = joints.stiffness_angular[j]
    kind = joints.kind[j]
    if kind == JOINT_DISTANCE:
        return _distance(side, F_p, F_c, c_p, c_c, joints.distance[j], K_lin)
    if kind == JOINT_ROD:
        return _rod(side, j, joints, F_p, F_c, c_p, c_c, dt)
    if kind == JOINT_GENERIC:
        if joints.lin_free[j] > 0:
            P = locked_projector(q_p, joints.lin_axes[j], joints.lin_free[j])
            f, tau, A, B, C = _projected_linear(side, F_p, F_c, c_p, c_c, P, K_lin, joints.bias_lin[j])
        else:
            pull = K_lin * (o_c - o_p) + joints.bias_lin[j]
            r = o_c - c_c
            if side == 0:
                r = o_p - c_p
                pull = -pull
            f, tau, A, B, C = point_block(r, -pull, K_lin)
            if joints.dual != 0:
                C += tension_stiffness(r, f)
        t, h = _angular_generic(side, j, joints, q_p, q_c, K_ang)
        return f, tau + t, A, B, C + h

    # BALL, REVOLUTE, FIXED: the original arithmetic, kept bit for bit (tests/test_golden.py).
    pull = K_lin * (o_c - o_p)
    if joints.dual != 0:
        pull += joints.bias_lin[j]
    if side == 0:
        f, tau, A, B, C = point_block(o_p - c_p, pull, K_lin)
    else:
        f, tau, A, B, C = point_block(o_c - c_c, -pull, K_lin)
    if joints.dual != 0:
        r = o_p - c_p
        if side == 1:
            r = o_c - c_c
        C += tension_stiffness(r, f)
    if kind == JOINT_REVOLUTE:
        a = joints.axis[j]
        a_p = wp.quat_rotate(q_p, a)
        a_c = wp.quat_rotate(q_c, a)
        if side == 0:
            t, h = _hinge(a_p, a_c, K_ang)
        else:
            t, h = _hinge(a_c, a_p, K_ang)
        tau += t
        C += h
        if joints.dual != 0:
            lam = joints.bias_ang[j]
            if side == 0:
                tau += lam - wp.dot(lam, a_p) * a_p
            else:
                tau -= lam - wp.dot(lam, a_c) * a_c
    elif kind == JOINT_FIXED:
        # ½ Σ_i R_self e_i × R_other e_i = −φ_self to first order: the torque K_ang applies to it.
        mismatch = wp.vec3(0.0)
        for i in range(3):
            e = wp.vec3(0.0)
            e[i] = 1.0
            if side == 0:
                mismatch += 0.5 * wp.cross(wp.quat_rotate(q_p, e), wp.quat_rotate(q_c, e))
            else:
                mismatch += 0.5 * wp.cross(wp.quat_rotate(q_c, e), wp.quat_rotate(q_p, e))
        tau += K_ang * mismatch
        C += K_ang
        if joints.dual != 0:
            if side == 0:
                tau += joints.bias_ang[j]
            else:
                tau -= joints.bias_ang[j]
    return f, tau, A, B, C


@wp.func
def _locked_angular_jacobian(side: int, j: int, joints: JointData, q_p: wp.quat, q_c: wp.quat) -> wp.mat33:
    """∂C_ang/∂θ of ``side`` for the locked angular residual of :func:`locked_residual` (rows; zero
    where a joint locks no rotation): weld C = ½ Σ p_i × c_i (p_i = R_p e_i, c_i = R_c e_i):
    ∂C/∂θ_p = ½ Σ [c_i]×[p_i]×, ∂C/∂θ_c = −½ Σ [p_i]×[c_i]×; hinge C = a_p × a_c: [a_c]×[a_p]×,
    −[a_p]×[a_c]×; universal C = (a₀_p · a₁_c, 0, 0): first row ±(a₀_p × a₁_c)."""
    kind = joints.kind[j]
    free = joints.ang_free[j]
    if kind != JOINT_GENERIC:
        free = 3 - 3 * int(kind == JOINT_FIXED) - 2 * int(kind == JOINT_REVOLUTE)  # BALL 3, REVOLUTE 1, FIXED 0
    J = wp.mat33(0.0)
    if free == 0:
        for i in range(3):
            e = wp.vec3(0.0)
            e[i] = 1.0
            p = wp.skew(wp.quat_rotate(q_p, e))
            c = wp.skew(wp.quat_rotate(q_c, e))
            if side == 0:
                J += 0.5 * (c * p)
            else:
                J -= 0.5 * (p * c)
    elif free == 1:
        a = joints.axis[j]
        if kind == JOINT_GENERIC:
            a = joints.ang_axes[j][0]
        p = wp.skew(wp.quat_rotate(q_p, a))
        c = wp.skew(wp.quat_rotate(q_c, a))
        J = c * p
        if side == 1:
            J = -(p * c)
    elif free == 2:
        row = wp.cross(wp.quat_rotate(q_p, joints.ang_axes[j][0]), wp.quat_rotate(q_c, joints.ang_axes[j][1]))
        if side == 1:
            row = -row
        J = wp.matrix_from_rows(row, wp.vec3(0.0), wp.vec3(0.0))
    return J


@wp.func
def _structural_damper(
    side: int, j: int, joints: JointData, F_p: wp.transform, F_c: wp.transform, c_p: wp.vec3, c_c: wp.vec3, dt: float
):
    """(f, τ, A, B, C) of the structural damper c_lin/(2h) ‖C_lin − C_lin,t‖² + c_ang/(2h) ‖C_ang − C_ang,t‖²
    (``RigidConfig.joint_linear_damping`` / ``_angular``; C the locked residuals of :func:`locked_residual`,
    C_t at the step start): implicit Euler's damper −c Ċ on the joint's locked directions, Newton's
    ``rigid_joint_*_kd``. Gauss–Newton blocks Jᵀ (c/h) J (PSD); DISTANCE and ROD joints have none."""
    zero = wp.mat33(0.0)
    kind = joints.kind[j]
    if kind == JOINT_DISTANCE or kind == JOINT_ROD:
        return wp.vec3(0.0), wp.vec3(0.0), zero, zero, zero
    q_p = wp.transform_get_rotation(F_p)
    C_lin, C_ang = locked_frame_residual(j, joints, F_p, F_c)
    rate = joints.damping / dt
    o_c = wp.transform_get_translation(F_c)
    P = wp.identity(n=3, dtype=float)
    if kind == JOINT_GENERIC:
        P = locked_projector(q_p, joints.lin_axes[j], joints.lin_free[j])
    gradient = rate[0] * (C_lin - joints.damper_start_lin[j])
    K = wp.identity(n=3, dtype=float) * rate[0]
    if side == 0:  # ∂(P d)/∂θ_p = P[o_c − c_p]× − [P d]× (P turns with the parent), as in _projected_linear
        f, tau, A, B, C = vector_block(-P, P * wp.skew(o_c - c_p) - wp.skew(C_lin), gradient, K)
    else:
        f, tau, A, B, C = vector_block(P, -(P * wp.skew(o_c - c_c)), gradient, K)
    J_ang = _locked_angular_jacobian(side, j, joints, q_p, wp.transform_get_rotation(F_c))
    gradient = rate[1] * (C_ang - joints.damper_start_ang[j])
    fa, ta, Aa, Ba, Ca = vector_block(zero, J_ang, gradient, wp.identity(n=3, dtype=float) * rate[1])
    return f, tau + ta, A, B, C + Ca


@wp.func
def joint_block(
    entry: int,
    joints: JointData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    dt: float,
):
    """(f, τ, A, B, C) of joint ``entry >> 1`` on its parent (side 0) or child (side 1):
    its own potential plus its limit and drive axes."""
    j = entry >> 1
    side = entry & 1
    if not joints.enabled[joints.model_joint[j]]:
        zero = wp.mat33(0.0)
        return wp.vec3(0.0), wp.vec3(0.0), zero, zero, zero
    F_p, F_c, c_p, c_c = joint_frames(j, joints, body_q, body_com)
    f, tau, A, B, C = _structural_block(side, j, joints, F_p, F_c, c_p, c_c, dt)
    if joints.damping[0] > 0.0 or joints.damping[1] > 0.0:
        fd, td, Ad, Bd, Cd = _structural_damper(side, j, joints, F_p, F_c, c_p, c_c, dt)
        f += fd
        tau += td
        A += Ad
        B += Bd
        C += Cd
    for k in range(joints.axis_offsets[j], joints.axis_offsets[j + 1]):
        fa, ta, Aa, Ba, Ca = axis_block(
            k,
            side,
            F_p,
            F_c,
            c_p,
            c_c,
            joints.axis_dir,
            joints.axis_perp,
            joints.axis_angular,
            joints.axis_euler,
            joints.axis_limit,
            joints.axis_mode,
            joints.axis_gain,
            joints.axis_start,
            joints.axis_target,
            joints.axis_passive,
            joints.axis_lambda,
            joints.axis_compliance,
            dt,
        )
        f += fa
        tau += ta
        A += Aa
        B += Ba
        C += Ca
    return f, tau, A, B, C


# ---------------------------------------------------------------- augmented Lagrangian


@wp.func
def locked_residual(j: int, joints: JointData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    """(C_lin, C_ang), world: the violation of the joint's locked directions (the y of its potentials:
    P d; the weld's rotation vector, the hinge's a_p × a_c, the universal's (C, 0, 0)); DISTANCE: none."""
    F_p, F_c, c_p, c_c = joint_frames(j, joints, body_q, body_com)
    return locked_frame_residual(j, joints, F_p, F_c)


@wp.func
def locked_frame_residual(j: int, joints: JointData, F_p: wp.transform, F_c: wp.transform):
    """:func:`locked_residual` from the world anchor frames."""
    q_p = wp.transform_get_rotation(F_p)
    q_c = wp.transform_get_rotation(F_c)
    kind = joints.kind[j]
    zero = wp.vec3(0.0)
    if kind == JOINT_DISTANCE or kind == JOINT_ROD:
        return zero, zero
    d = wp.transform_get_translation(F_c) - wp.transform_get_translation(F_p)
    free = joints.ang_free[j]
    if kind == JOINT_GENERIC:
        d = locked_projector(q_p, joints.lin_axes[j], joints.lin_free[j]) * d
    else:
        free = 3 - 3 * int(kind == JOINT_FIXED) - 2 * int(kind == JOINT_REVOLUTE)  # BALL 3, REVOLUTE 1, FIXED 0
    if free == 0:
        return d, fixed_mismatch(q_p, q_c)
    if free == 1:
        a = joints.axis[j]
        if kind == JOINT_GENERIC:
            a = joints.ang_axes[j][0]
        return d, wp.cross(wp.quat_rotate(q_p, a), wp.quat_rotate(q_c, a))
    if free == 2:
        C = wp.dot(wp.quat_rotate(q_p, joints.ang_axes[j][0]), wp.quat_rotate(q_c, joints.ang_axes[j][1]))
        return d, wp.vec3(C, 0.0, 0.0)
    return d, zero


@wp.func
def _update_bias(j: int, joints: JointData):
    joints.bias_lin[j] = joints.lambda_lin[j] - joints.stiffness_linear[j] * joints.residual0_lin[j]
    if joints.kind[j] == JOINT_GENERIC and joints.ang_free[j] == 2:  # scalar row: its stiffness is tr(K)/3
        joints.bias_ang[j] = joints.lambda_ang[j] - _mean(joints.stiffness_angular[j]) * joints.residual0_ang[j]
    else:
        joints.bias_ang[j] = joints.lambda_ang[j] - joints.stiffness_angular[j] * joints.residual0_ang[j]


@wp.kernel
def update_joint_duals(
    # Model:
    joints: JointData,
    body_com: wp.array[wp.vec3],
    growth_rate: wp.vec2,  # β_lin [N/m per m], β_ang [N·m/rad per rad]
    growth_max: wp.vec2,  # k_lin [N/m], k_ang [N·m/rad]: the grown penalty stays below them
    # State in:
    body_q: wp.array[wp.transform],
    dt: float,
):
    """λ ← λ + K (C − α C₀) after a sweep, then K grows by β ‖C − α C₀‖ (module docstring), and
    the bias the potentials read; the limit rows' multipliers μ (:func:`update_limit_multipliers`)."""
    j = wp.tid()
    if not joints.enabled[joints.model_joint[j]]:
        return
    update_limit_multipliers(j, joints, body_q, body_com, dt)
    C_lin, C_ang = locked_residual(j, joints, body_q, body_com)
    r_lin = C_lin - joints.residual0_lin[j]
    r_ang = C_ang - joints.residual0_ang[j]
    joints.lambda_lin[j] = joints.lambda_lin[j] + joints.stiffness_linear[j] * r_lin
    K_ang = joints.stiffness_angular[j]
    if joints.kind[j] == JOINT_GENERIC and joints.ang_free[j] == 2:
        K_ang = wp.identity(n=3, dtype=float) * _mean(K_ang)
    joints.lambda_ang[j] = joints.lambda_ang[j] + K_ang * r_ang
    growth = joints.growth[j]
    # Residuals below GROWTH_FLOOR are float32 rounding of the poses, not a joint coming apart: no growth.
    grown = wp.vec2(
        wp.min(growth[0] + growth_rate[0] * wp.max(wp.length(r_lin) - GROWTH_FLOOR, 0.0), growth_max[0]),
        wp.min(growth[1] + growth_rate[1] * wp.max(wp.length(r_ang) - GROWTH_FLOOR, 0.0), growth_max[1]),
    )
    joints.growth[j] = grown
    joints.stiffness_linear[j] = joints.stiffness_linear[j] + wp.identity(n=3, dtype=float) * (grown[0] - growth[0])
    joints.stiffness_angular[j] = joints.stiffness_angular[j] + wp.identity(n=3, dtype=float) * (grown[1] - growth[1])
    _update_bias(j, joints)


@wp.func
def update_limit_multipliers(
    j: int, joints: JointData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3], dt: float
):
    """μ of each limit row of joint j after a sweep (:func:`newton_vbd.rigid.joint_axes.limit_multiplier`)."""
    first = joints.axis_offsets[j]
    last = joints.axis_offsets[j + 1]
    if first == last:
        return
    F_p, F_c, c_p, c_c = joint_frames(j, joints, body_q, body_com)
    for k in range(first, last):
        limit = joints.axis_limit[k]
        if limit[2] > 0.0:
            angular = joints.axis_angular[k]
            s, j_lin, j_ang = axis_coordinate(
                1, F_p, F_c, c_p, c_c, joints.axis_dir[k], joints.axis_perp[k], angular, joints.axis_euler[k]
            )
            start = joints.axis_start[k]
            if angular == AXIS_HINGE:
                s = unwind(s, start)
            moved = axis_motion(s, start, angular)
            joints.axis_lambda[k] = limit_multiplier(
                s, moved, limit, joints.axis_lambda[k], joints.axis_compliance[k], dt
            )
