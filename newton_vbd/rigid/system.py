"""The 6-DoF rigid-body variant of VBD (paper Sec. 6.2): one 6×6 Newton step per body.

Every dynamic body is a block with the unknowns (c, q): center of mass and orientation
(conventions in :mod:`newton_vbd.rigid.math`). Its local objective, with all other bodies
fixed, is the variational implicit-Euler rigid-body energy plus the potentials it takes part in:

    G_b(c, q) = m/(2h²) ‖c − c̃‖² + 1/(2h²) φᵀ Ĩ φ + Σ contacts + Σ joints + particle coupling,
    φ = log(q q̃⁻¹),  Ĩ = R̃ I_body R̃ᵀ,

with the inertial target c̃ = cᵗ + h vᵗ + h² (g + f/m) and q̃ the free rotation over the step
conserving the world angular momentum Lᵗ = Iᵗ ωᵗ (gyroscopic motion: ω̃ solves
I(exp(hω̃) qᵗ) ω̃ = Lᵗ by fixed-point iteration), turned further by the external torque
(h² Ĩ⁻¹ τ). The torque of the rotational term is −Ĩφ/h² (first order in |φ|), its
Hessian Ĩ/h². Each iteration sweeps the body colors; a body takes one Newton step
``[[A, B], [Bᵀ, C]] (Δc, δθ) = (f, τ)`` (SPD: the inertia blocks are SPD and every potential
adds a Gauss–Newton PSD block) and updates ``c += Δc``, ``q ← normalize(exp(δθ) q)``, so q
stays a unit quaternion. Velocities are v = (c − cᵗ)/h and ω = log(q qᵗ⁻¹)/h: with no torque
the next step's I ω equals Lᵗ, so a free body keeps its angular momentum.

Contacts: :mod:`newton_vbd.rigid.contacts`. Joints: :mod:`newton_vbd.rigid.joints`. Coloring:
:mod:`newton_vbd.rigid.coloring`. Settings: :class:`newton_vbd.config.RigidConfig`.

How ``SolverVBD.step`` calls it (``self.rigid = RigidSystem(model, config.rigid,
config.initialization)`` when ``model.body_count > 0``; bodies and joints are validated here)::

    rigid.initialize(state_in, state_out, contacts, dt, control)  # targets, guesses (kinematic bodies:
                                            # their end pose), contacts, joint stiffness, drive targets
                                            # (control.joint_target_q/qd; None: the model's), colors
    particles.initialize(...)                             # newton_vbd.particles
    for n in range(iterations):
        coupling.follow_bodies(...)                       # newton_vbd.coupling (with particle–body contacts)
        particles.iterate(n, ...)                         # particle colors, bodies held at state_out.body_q
        coupling.push_to_bodies(...)                      # rigid.clear_coupling + body_add_point_force each
        rigid.iterate(state_in, state_out, contacts, dt)  # one sweep over the body colors (no Chebyshev)
    particles.finalize(...)
    rigid.finalize(state_in, state_out, dt)               # body velocities

Every phase only launches kernels into buffers sized at construction (contacts: by
``rigid_contact_max``, see :class:`RigidSystem`), so a step can be captured in a graph.

Soft–rigid coupling (the accumulator :attr:`RigidSystem.coupling` that the body solve reads, and
what fills it): :mod:`newton_vbd.coupling`.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp
from newton import BodyFlags, Contacts, Control, Model, State

from .._newton_private import estimated_rigid_contact_max
from ..config import INITIALIZATIONS, RigidConfig, VBDConfig
from ..coupling import body_coupling, clear_body_coupling
from ..types import BodyCoupling
from .coloring import BodyColoring
from .contacts import RigidContactData, contact_block, contact_wrenches, fill_body_contacts, prepare_contacts
from .joint_axes import axis_step_start
from .joint_model import JointSet
from .joints import JOINT_ROD, JointData, joint_block, joint_stiffness, update_joint_duals, update_rod_friction
from .math import body_com_world, quat_exp, quat_log, solve_block6, world_inertia

wp.set_module_options({"enable_backward": False})

INIT_PREVIOUS, INIT_INERTIA, INIT_INERTIA_ACCELERATION, INIT_ADAPTIVE = range(4)
_INIT_MODE = {name: index for index, name in enumerate(INITIALIZATIONS)}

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
    dt: float,
    mode: int,
    # Out:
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
        q_kin = wp.normalize(quat_exp(dt * omega) * q)
        c_kin = c + dt * v
        target_com_out[b] = c_kin
        target_rot_out[b] = q_kin
        body_q_out[b] = _pose_from_com(c_kin, q_kin, com)
        return
    world = bodies.world[b]
    if world < 0:
        world = gravity.shape[0] - 1  # the global world's entry is the last (Model.gravity)
    m = bodies.mass[b]
    a_ext = gravity[world] + wp.spatial_top(body_f[b]) / m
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
    solve_body(b, bodies, target_com, target_rot, contacts, joints, coupling, dt, friction_epsilon, body_q)


@wp.kernel
def solve_serial(
    # Model:
    color: int,
    body_color: wp.array[wp.int32],
    color_report: wp.array[wp.int32],  # [1]: bodies in the serial color this step
    bodies: BodyModel,
    contacts: RigidContactData,
    joints: JointData,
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
            solve_body(b, bodies, target_com, target_rot, contacts, joints, coupling, dt, friction_epsilon, body_q)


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
):
    """v = (c − cᵗ)/h, ω = log(q qᵗ⁻¹)/h (implicit Euler); kinematic bodies keep their velocity."""
    b = wp.tid()
    history_valid[b] = 1
    if bodies.solved[b] == 0:
        body_qd_out[b] = body_qd_prev[b]
        return
    X0 = body_q_prev[b]
    X1 = body_q[b]
    com = bodies.com[b]
    v = (body_com_world(X1, com) - body_com_world(X0, com)) / dt
    omega = quat_log(wp.transform_get_rotation(X1) * wp.quat_inverse(wp.transform_get_rotation(X0))) / dt
    body_qd_out[b] = wp.spatial_vector(v, omega)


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


class RigidSystem:
    """The rigid-body half of a VBD step: bodies, their contacts and joints (module docstring).

    Args:
        model: a finalized :class:`newton.Model` (its particles are ignored here).
        config: the :class:`RigidConfig`; ``None`` uses the defaults.
        initialization: the initial guess, one of ``newton_vbd.config.INITIALIZATIONS``.
        friction_epsilon: ε_v [m/s] of the smoothed contact friction (``VBDConfig.friction_epsilon``).
        rigid_contact_max: contact capacity; ``None`` takes ``model.rigid_contact_max``, which a
            :class:`newton.CollisionPipeline` built on the model before this publishes, or else the
            capacity such a pipeline will choose by default. Contacts with a larger
            ``rigid_contact_max`` grow the buffers at the first :meth:`initialize` (host work,
            refused inside a graph capture).

    Raises:
        ValueError: a dynamic body without mass or a valid inertia, an unsupported joint type
            (see :mod:`newton_vbd.rigid.joints`), or an unknown initialization.
    """

    def __init__(
        self,
        model: Model,
        config: RigidConfig | None = None,
        initialization: str = "adaptive",
        rigid_contact_max: int | None = None,
        friction_epsilon: float = VBDConfig.friction_epsilon,
    ):
        if initialization not in _INIT_MODE:
            raise ValueError(f"initialization must be one of {INITIALIZATIONS}, got {initialization!r}")
        self.model = model
        self.config = config if config is not None else RigidConfig()
        if not (math.isfinite(friction_epsilon) and friction_epsilon > 0.0):
            raise ValueError(f"friction_epsilon must be finite and > 0, got {friction_epsilon!r}")
        self.friction_epsilon = float(friction_epsilon)
        self.device = model.device
        self._init_mode = _INIT_MODE[initialization]
        solved = validate_bodies(model)
        self.body_count = n = model.body_count
        self.solved_count = int(solved.sum())
        self.joints = JointSet.from_model(
            model, solved, dual=self.config.joint_augmented_lagrangian, stabilization=self.config.joint_stabilization
        )

        device = self.device
        self.bodies = BodyModel()
        self.bodies.mass = model.body_mass
        self.bodies.inertia = model.body_inertia
        self.bodies.inv_inertia = model.body_inv_inertia
        self.bodies.com = model.body_com
        self.bodies.world = model.body_world
        self.bodies.solved = wp.array(solved, dtype=wp.int32, device=device)
        self.bodies.accumulate = int(self._accumulates(model))
        self.bodies.guess = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.transform, device=device)
        self.bodies.offset = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.spatial_vector, device=device)
        self.bodies.remainder = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.spatial_vector, device=device)

        self.target_com = wp.zeros(n, dtype=wp.vec3, device=device)
        self.target_rot = wp.zeros(n, dtype=wp.quat, device=device)
        self._v_history = wp.zeros(n, dtype=wp.vec3, device=device)
        self._history_valid = wp.zeros(n, dtype=wp.int32, device=device)
        self._body_q_end = wp.zeros(n, dtype=wp.transform, device=device)  # state_out.body_q of the last step
        self.body_q_start = wp.zeros(n, dtype=wp.transform, device=device)
        self.coupling = body_coupling(n, device)
        # Dahl rod friction at the last step end, by model joint (Newton's SolverVBD names): the
        # stress σ [N·m] and the strain φ [rad] (bend x, bend y, twist z); zero elsewhere.
        self.joint_sigma_prev = wp.zeros(model.joint_count, dtype=wp.vec3, device=device)
        self.joint_kappa_prev = wp.zeros(model.joint_count, dtype=wp.vec3, device=device)
        # Colors tried per sweep: a proper greedy coloring never needs more than the solved bodies.
        self._color_launches = min(self.config.max_colors, self.solved_count)

        self.contact_capacity = -1
        if rigid_contact_max is None:
            rigid_contact_max = model.rigid_contact_max
        if rigid_contact_max is None:  # no pipeline yet: size for the one Newton will build by default
            rigid_contact_max = estimated_rigid_contact_max(model)
        self._allocate_contacts(rigid_contact_max)

    def _accumulates(self, model: Model) -> bool:
        """Whether sweeps sum their steps (BodyModel.accumulate): in scenes with a kept ROD joint only.
        Rods are where damping far above a link's inertia makes a sweep's rotation step round away;
        the other scenes keep the sweep-by-sweep update, bit for bit (tests/test_golden.py)."""
        return bool(self.joints.count) and bool(np.any(self.joints.data.kind.numpy() == JOINT_ROD))

    def _allocate_contacts(self, capacity: int) -> None:
        n, device = self.body_count, self.device
        data = RigidContactData()
        data.body = wp.full(capacity, wp.vec2i(-1, -1), dtype=wp.vec2i, device=device)
        for name in ("point0", "point1", "anchor0", "anchor1", "normal", "anchor0_start", "anchor1_start"):
            setattr(data, name, wp.zeros(capacity, dtype=wp.vec3, device=device))
        data.margin = wp.zeros(capacity, dtype=float, device=device)
        data.penetration_start = wp.zeros(capacity, dtype=float, device=device)
        data.material = wp.zeros(capacity, dtype=wp.vec3, device=device)
        data.body_offsets = wp.zeros(n, dtype=wp.int32, device=device)
        data.body_counts = wp.zeros(n, dtype=wp.int32, device=device)
        data.body_entries = wp.zeros(2 * capacity, dtype=wp.int32, device=device)
        self.contacts = data
        self._cursor = wp.zeros(n, dtype=wp.int32, device=device)
        self.coloring = BodyColoring(
            self.bodies.solved, self.joints.edges, capacity, self.config.max_colors, self.config.coloring_rounds
        )
        self.contact_capacity = capacity

    # ---------------------------------------------------------------- phases

    def refresh_bodies(self) -> None:
        """Re-read which bodies are solved after the model's body flags or masses changed (e.g. a body
        switched between kinematic and dynamic): host work, outside a captured step."""
        solved = validate_bodies(self.model)
        self.solved_count = int(solved.sum())
        self.joints = JointSet.from_model(
            self.model,
            solved,
            dual=self.config.joint_augmented_lagrangian,
            stabilization=self.config.joint_stabilization,
        )
        self.bodies.solved.assign(solved)
        self._history_valid.zero_()
        self._color_launches = min(self.config.max_colors, self.solved_count)
        self._allocate_contacts(self.contact_capacity)  # the coloring follows the new joint edges

    def initialize(
        self, state_in: State, state_out: State, contacts: Contacts | None, dt: float, control: Control | None = None
    ) -> None:
        """Inertial targets and initial guesses into ``state_out.body_q``, the step-start poses
        :attr:`body_q_start`, this step's contacts, joint stiffnesses and drive targets
        (``control.joint_target_q/qd``; ``None``: the model's), coloring.

        The terms that see the motion over the step (contact damping and friction, the joints'
        dampers and the multipliers' C₀) measure it from :attr:`body_q_start`: ``state_in.body_q``,
        except for a body that is not solved (kinematic or massless) and has a last step: it starts
        where that step ended. A pose assigned to such a body between steps (driving it by writing
        its ``body_q``, as Newton's examples drive rod ends and pulleys) is then its motion over this
        step; measured from ``state_in`` it would be a jump before the step, which no damper or
        friction resists. Otherwise the two are the same poses."""
        if self.body_count == 0:
            return
        if contacts is not None and contacts.rigid_contact_max > self.contact_capacity:
            if wp.get_device(self.device).is_capturing:
                raise RuntimeError(
                    f"newton_vbd.SolverVBD holds {self.contact_capacity} rigid contacts but the Contacts hold "
                    f"rigid_contact_max={contacts.rigid_contact_max}: it would allocate inside this graph capture. "
                    "Build the CollisionPipeline before the solver, or run one step before capturing"
                )
            self._allocate_contacts(contacts.rigid_contact_max)  # host allocation: first step only
        model = self.model
        wp.launch(
            predict_bodies,
            dim=self.body_count,
            inputs=[
                self.bodies,
                model.gravity,
                state_in.body_q,
                state_in.body_qd,
                state_in.body_f,
                self._history_valid,
                self._body_q_end,
                dt,
                self._init_mode,
            ],
            outputs=[self.target_com, self.target_rot, state_out.body_q, self._v_history, self.body_q_start],
            device=self.device,
        )
        if self.bodies.accumulate:
            wp.launch(
                begin_accumulation, dim=self.body_count, inputs=[self.bodies, state_out.body_q], device=self.device
            )
        self._prepare_contacts(self.body_q_start, contacts)
        self._prepare_joints(self.body_q_start, control, dt)
        self.coloring.color_bodies()
        wp.launch(
            clear_body_coupling,
            dim=self.body_count,
            inputs=[state_out.body_q],
            outputs=[self.coupling],
            device=self.device,
        )

    def _prepare_joints(self, body_q_start: wp.array, control: Control | None, dt: float) -> None:
        """This step's joint stiffnesses (and warm-started multipliers), the axes' start coordinates and
        targets, from the step-start poses ``body_q_start``."""
        joints, model, cfg = self.joints, self.model, self.config
        if joints.count:
            wp.launch(
                joint_stiffness,
                dim=joints.count,
                inputs=[
                    joints.data,
                    model.body_mass,
                    model.body_inv_inertia,
                    model.body_com,
                    self.bodies.solved,
                    cfg.joint_linear_stiffness,
                    cfg.joint_angular_stiffness,
                    cfg.joint_stiffness_cap,
                    cfg.joint_multiplier_warm_start,
                    cfg.joint_penalty_decay,
                    body_q_start,
                    dt,
                ],
                device=self.device,
            )
        if joints.axis_count:
            target_q = getattr(control, "joint_target_q", None)
            target_qd = getattr(control, "joint_target_qd", None)
            data = joints.data
            wp.launch(
                axis_step_start,
                dim=joints.axis_count,
                inputs=[
                    joints.axis_joint,
                    data.parent,
                    data.child,
                    data.X_p,
                    data.X_c,
                    data.axis_dir,
                    data.axis_perp,
                    data.axis_angular,
                    data.axis_q_index,
                    data.axis_qd_index,
                    body_q_start,
                    target_q if target_q is not None else model.joint_target_q,
                    target_qd if target_qd is not None else model.joint_target_qd,
                ],
                outputs=[data.axis_start, data.axis_target],
                device=self.device,
            )

    def _prepare_contacts(self, body_q_start: wp.array, contacts: Contacts | None) -> None:
        data, model, device = self.contacts, self.model, self.device
        data.body_counts.zero_()
        self._cursor.zero_()
        if self.contact_capacity == 0:
            return
        if contacts is None:
            data.body.fill_(wp.vec2i(-1, -1))
            self.coloring.edges[self.coloring.static_edge_count :].fill_(wp.vec2i(-1, -1))
            data.body_offsets.zero_()
            return
        wp.launch(
            prepare_contacts,
            dim=self.contact_capacity,
            inputs=[
                contacts.rigid_contact_count,
                contacts.rigid_contact_max,
                contacts.rigid_contact_shape0,
                contacts.rigid_contact_shape1,
                contacts.rigid_contact_point0,
                contacts.rigid_contact_point1,
                contacts.rigid_contact_offset0,
                contacts.rigid_contact_offset1,
                contacts.rigid_contact_normal,
                contacts.rigid_contact_margin0,
                contacts.rigid_contact_margin1,
                model.shape_body,
                model.shape_material_ke,
                model.shape_material_kd,
                model.shape_material_mu,
                self.config.contact_stiffness,
                self.bodies.solved,
                body_q_start,
                self.coloring.static_edge_count,
            ],
            outputs=[data, self.coloring.edges],
            device=device,
        )
        wp.utils.array_scan(data.body_counts, data.body_offsets, inclusive=False)
        wp.launch(
            fill_body_contacts,
            dim=self.contact_capacity,
            inputs=[self.bodies.solved, data],
            outputs=[self._cursor],
            device=device,
        )

    def clear_coupling(self, state_out: State) -> None:
        """Zero the particle-coupling accumulators and record the current poses as their linearization point."""
        if self.body_count:
            wp.launch(
                clear_body_coupling,
                dim=self.body_count,
                inputs=[state_out.body_q],
                outputs=[self.coupling],
                device=self.device,
            )

    def iterate(self, state_in: State, state_out: State, contacts: Contacts | None, dt: float) -> None:
        """One Gauss–Seidel sweep over the body colors of this step: a 6×6 Newton step per body.

        ``contacts`` is the object given to :meth:`initialize` this step; its contacts were
        taken there (with the step-start data friction and damping need), so it is not read again.
        """
        if self.solved_count == 0:
            return
        args = [
            self.bodies,
            self.contacts,
            self.joints.data,
            self.coupling,
            self.target_com,
            self.target_rot,
            dt,
            self.friction_epsilon,
        ]
        color = self.coloring.color
        for c in range(self._color_launches):
            wp.launch(
                solve_color,
                dim=self.body_count,
                inputs=[c, color, *args],
                outputs=[state_out.body_q],
                device=self.device,
            )
        wp.launch(
            solve_serial,
            dim=1,
            inputs=[self.coloring.serial, color, self.coloring.report, *args],
            outputs=[state_out.body_q],
            device=self.device,
        )
        if self.joints.data.dual and self.joints.count:  # multiplier ascent after the sweep
            cfg = self.config
            wp.launch(
                update_joint_duals,
                dim=self.joints.count,
                inputs=[
                    self.joints.data,
                    self.model.body_com,
                    wp.vec2(cfg.joint_penalty_growth_linear, cfg.joint_penalty_growth_angular),
                    wp.vec2(cfg.joint_linear_stiffness, cfg.joint_angular_stiffness),
                    state_out.body_q,
                ],
                device=self.device,
            )

    def contact_wrenches(self, state_out: State, contacts: Contacts, dt: float, wrench_out: wp.array) -> None:
        """One wrench per rigid contact of ``contacts`` at the poses of ``state_out`` (Newton's
        ``contact_f`` rows ``[0, rigid_contact_max)``), see :func:`newton_vbd.rigid.contacts.contact_wrenches`."""
        rows = min(self.contact_capacity, contacts.rigid_contact_max)
        if rows <= 0:
            return
        wp.launch(
            contact_wrenches,
            dim=rows,
            inputs=[
                contacts.rigid_contact_count,
                self.contacts,
                state_out.body_q,
                self.model.body_com,
                dt,
                self.friction_epsilon,
            ],
            outputs=[wrench_out],
            device=self.device,
        )

    def finalize(self, state_in: State, state_out: State, dt: float) -> None:
        """Body velocities from the step's poses (implicit Euler) into ``state_out.body_qd``."""
        if self.body_count == 0:
            return
        wp.launch(
            finalize_bodies,
            dim=self.body_count,
            inputs=[self.bodies, state_in.body_q, state_in.body_qd, state_out.body_q, dt],
            outputs=[state_out.body_qd, self._history_valid],
            device=self.device,
        )
        if self.bodies.accumulate:  # kept ROD joints: strains and Dahl stresses at the step end
            wp.launch(
                update_rod_friction,
                dim=self.joints.count,
                inputs=[self.joints.data, self.model.body_com, state_out.body_q],
                outputs=[self.joint_sigma_prev, self.joint_kappa_prev],
                device=self.device,
            )
        wp.copy(self._body_q_end, state_out.body_q)

    def step(
        self,
        state_in: State,
        state_out: State,
        contacts: Contacts | None,
        dt: float,
        iterations: int,
        control: Control | None = None,
    ) -> None:
        """A rigid-only step: :meth:`initialize`, ``iterations`` × :meth:`iterate`, :meth:`finalize`."""
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        self.initialize(state_in, state_out, contacts, dt, control)
        for _ in range(iterations):
            self.iterate(state_in, state_out, contacts, dt)
        self.finalize(state_in, state_out, dt)

    def reset_history(
        self,
        world_mask: wp.array | None = None,
        state: State | None = None,
        copy_q: bool = False,
        copy_qd: bool = False,
    ) -> None:
        """Forget the adaptive guess's velocity history (per world; ``None``: all) and, into
        ``state``, copy ``model.body_q`` / ``body_qd`` where asked. Graph-capturable."""
        if self.body_count:
            model = self.model
            q_out = state.body_q if copy_q and state is not None and state.body_q is not None else None
            qd_out = state.body_qd if copy_qd and state is not None and state.body_qd is not None else None
            wp.launch(
                reset_history_kernel,
                dim=self.body_count,
                inputs=[
                    model.body_world,
                    model.body_q,
                    model.body_qd,
                    world_mask,
                    int(model.world_count),
                    int(q_out is not None),
                    int(qd_out is not None),
                ],
                outputs=[self._history_valid, q_out, qd_out],
                device=self.device,
            )

    # ---------------------------------------------------------------- reports

    def color_report(self) -> dict[str, int]:
        """Body coloring of the last step and the maxima since construction (reads the device).

        ``colors``: parallel colors used; ``serial``: bodies swept in the serial color.
        """
        r = self.coloring.report.numpy()
        return {"colors": int(r[0]), "serial": int(r[1]), "max_colors": int(r[2]), "max_serial": int(r[3])}
