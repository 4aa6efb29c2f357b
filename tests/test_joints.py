"""Joint potentials (newton_vbd.rigid.joints, joint_axes) against float64 finite differences.

For each joint kind a float64 NumPy oracle evaluates the potential of the module docstrings from
the two body poses; the kernel's wrench (f, τ) of each side must be −∂E/∂(Δc, δθ) of that body
(δθ a world rotation applied on the left, as the body solve steps) and its 6×6 block
[[A, B], [Bᵀ, C]] the FD Hessian where the joint holds (there Gauss–Newton is exact: the dropped
curvature terms multiply the residual). The stiffness cap is switched off (κ = 10³⁰) so that the
float32 K is k I, the oracle's stiffness.
"""

import math

import newton
import numpy as np
import pytest
import warp as wp
from graphs import stepping
from newton import JointTargetMode
from scipy.spatial.transform import Rotation

from newton_vbd.config import RigidConfig
from newton_vbd.rigid.joints import JointData, joint_block
from newton_vbd.rigid.system import RigidSystem

K_LIN, K_ANG = 1.0e3, 2.0e2  # [N/m], [N·m/rad]: moderate, so float32 forces keep ~6 digits
DT = 1.0 / 60.0
FD_STEP = 1.0e-6  # [m, rad] gradient: truncation ~1e-12, rounding ~1e-10 relative
FD_STEP_HESSIAN = 1.0e-4  # second differences: truncation ~1e-8, rounding ~1e-8 relative
FORCE_RTOL = 2.0e-4  # float32 kernel vs float64 oracle, relative to the largest wrench entry
HESSIAN_RTOL = 1.0e-3
# [m] past the bound in the Hessian test: Gauss–Newton drops k·excess/ℓ ≈ 2e-4 k, relative to the
# largest block entry (float32, second differences)
DISTANCE_EXCESS = 5.0e-5
NO_CAP = RigidConfig(joint_linear_stiffness=K_LIN, joint_angular_stiffness=K_ANG, joint_stiffness_cap=1.0e30)
DOF = newton.ModelBuilder.JointDofConfig

# ------------------------------------------------------------------ float64 rotation helpers


def _qmul(a, b):
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _qexp(theta):
    angle = np.linalg.norm(theta)
    if angle < 1e-300:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([np.sin(0.5 * angle) * theta / angle, [np.cos(0.5 * angle)]])


def _rot(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _compose(a, b):
    """Transform product a · b of (p, q) pairs."""
    return a[0] + _rot(a[1]) @ b[0], _qmul(a[1], b[1])


def _inverse(a):
    q_inv = np.array([-a[1][0], -a[1][1], -a[1][2], a[1][3]])
    return -(_rot(q_inv) @ a[0]), q_inv


def _random_rotation(rng, scale=np.pi):
    return _qexp(rng.uniform(-1, 1, 3) * scale / np.sqrt(3))


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def _qlog(q):
    v, w = (q[:3], q[3]) if q[3] >= 0 else (-q[:3], -q[3])
    s = np.linalg.norm(v)
    return 2.0 * v if s < 1e-300 else v * (2.0 * np.arctan2(s, w) / s)


def _qinv(q):
    return np.array([-q[0], -q[1], -q[2], q[3]])


# ------------------------------------------------------------------ scenes


class Case:
    """A two-body scene with one joint, its free-axis motion and the oracle's description."""

    def __init__(self, name, add_joint, lin=(), ang=(), distance=None, rows=(), rod=None, dahl=None):
        self.name, self.add_joint, self.lin, self.ang, self.distance, self.rows = (
            name,
            add_joint,
            lin,
            ang,
            distance,
            rows,
        )
        self.rod = rod  # (ke (6,), kd (6,), rest quaternion)
        self.dahl = dahl  # ROD: ((ε_max, τ), stress σ (3,), last increment Δφ (3,)) set before the step


def _axis(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


AX_U = _axis([1.0, 2.0, 0.5])
AX_V = _axis(np.cross(AX_U, [0.0, 0.0, 1.0]))
AX_W = np.cross(AX_U, AX_V)
ROD_KE = np.array([800.0, 900.0, 1200.0, 30.0, 40.0, 20.0])  # shear, shear, stretch [N/m]; bend, bend, twist [N·m/rad]
ROD_KD = np.array([5.0, 6.0, 7.0, 0.5, 0.6, 0.4])
ROD_REST = _qexp(np.array([0.3, -0.2, 0.5]))

CASES = [
    Case(
        "prismatic",
        lambda b, p, c, xp, xc: b.add_joint_prismatic(p, c, parent_xform=xp, child_xform=xc, axis=tuple(AX_U)),
        lin=[AX_U],
    ),
    Case(
        "d6_planar",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p, c, parent_xform=xp, child_xform=xc, linear_axes=[DOF(axis=tuple(AX_U)), DOF(axis=tuple(AX_V))]
        ),
        lin=[AX_U, AX_V],
    ),
    Case(
        "d6_hinge",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p, c, parent_xform=xp, child_xform=xc, angular_axes=[DOF(axis=tuple(AX_V))]
        ),
        ang=[AX_V],
    ),
    Case(
        "d6_universal_slider",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            linear_axes=[DOF(axis=tuple(AX_W))],
            angular_axes=[DOF(axis=tuple(AX_U)), DOF(axis=tuple(AX_V))],
        ),
        lin=[AX_W],
        ang=[AX_U, AX_V],
    ),
    Case("d6_weld", lambda b, p, c, xp, xc: b.add_joint_d6(p, c, parent_xform=xp, child_xform=xc)),
    Case(
        "distance",
        lambda b, p, c, xp, xc: b.add_joint_distance(
            p, c, parent_xform=xp, child_xform=xc, min_distance=0.2, max_distance=0.3
        ),
        distance=(0.2, 0.3),
    ),
    Case(
        "rod",
        lambda b, p, c, xp, xc: b.add_joint_rod(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            rest_rotation=wp.quat(*ROD_REST),
            stretch_stiffness=ROD_KE[2],
            stretch_damping=ROD_KD[2],
            shear_stiffness=ROD_KE[0],
            shear_damping=ROD_KD[0],
            bend_stiffness=ROD_KE[3],
            bend_damping=ROD_KD[3],
            twist_stiffness=ROD_KE[5],
            twist_damping=ROD_KD[5],
        ),
        rod=(ROD_KE[[0, 0, 2, 3, 3, 5]], ROD_KD[[0, 0, 2, 3, 3, 5]], ROD_REST),
    ),
    Case(
        "rod_dahl",
        lambda b, p, c, xp, xc: b.add_joint_rod(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            rest_rotation=wp.quat(*ROD_REST),
            stretch_stiffness=ROD_KE[2],
            stretch_damping=ROD_KD[2],
            shear_stiffness=ROD_KE[0],
            shear_damping=ROD_KD[0],
            bend_stiffness=ROD_KE[3],
            bend_damping=ROD_KD[3],
            twist_stiffness=ROD_KE[5],
            twist_damping=ROD_KD[5],
        ),
        rod=(ROD_KE[[0, 0, 2, 3, 3, 5]], ROD_KD[[0, 0, 2, 3, 3, 5]], ROD_REST),
        # Dahl friction mid-hysteresis: σ of both signs, the last step moving up, down and not at all
        dahl=((0.3, 0.05), np.array([4.0, -6.0, 1.5]), np.array([0.02, -0.004, 0.0])),
    ),
    # limits, drives, passive springs: (axis index in lin + ang, lower, upper, limit ke, limit kd, mode,
    # target ke, kd, joint_stiffness, joint_damping, joint_rest_q)
    Case(
        "prismatic_limit_drive",
        lambda b, p, c, xp, xc: b.add_joint_prismatic(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            axis=tuple(AX_U),
            limit_lower=-0.1,
            limit_upper=0.2,
            limit_ke=3.0e3,
            limit_kd=20.0,
            target_ke=500.0,
            target_kd=8.0,
        ),
        lin=[AX_U],
        rows=[(0, -0.1, 0.2, 3.0e3, 20.0, JointTargetMode.POSITION, 500.0, 8.0, 0.0, 0.0, 0.0)],
    ),
    Case(
        "revolute_limit_drive",
        lambda b, p, c, xp, xc: b.add_joint_revolute(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            axis=tuple(AX_V),
            limit_lower=-0.5,
            limit_upper=0.4,
            limit_ke=300.0,
            limit_kd=2.0,
            target_ke=50.0,
            target_kd=3.0,
        ),
        ang=[AX_V],
        rows=[(0, -0.5, 0.4, 300.0, 2.0, JointTargetMode.POSITION, 50.0, 3.0, 0.0, 0.0, 0.0)],
    ),
    Case(
        "d6_velocity_drive",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            linear_axes=[DOF(axis=tuple(AX_W))],
            angular_axes=[DOF(axis=tuple(AX_U), target_kd=4.0, actuator_mode=JointTargetMode.VELOCITY)],
        ),
        lin=[AX_W],
        ang=[AX_U],
        rows=[(1, -1e10, 1e10, 0.0, 0.0, JointTargetMode.VELOCITY, 0.0, 4.0, 0.0, 0.0, 0.0)],
    ),
    Case(
        "revolute_passive_spring",
        lambda b, p, c, xp, xc: b.add_joint_revolute(
            p, c, parent_xform=xp, child_xform=xc, axis=tuple(AX_W), stiffness=40.0, damping=2.0, rest_q=0.3
        ),
        ang=[AX_W],
        rows=[(0, -1e10, 1e10, 0.0, 0.0, JointTargetMode.NONE, 0.0, 0.0, 40.0, 2.0, 0.3)],
    ),
    # D6 with 3 free angular axes in a left-handed order, as nv_humanoid's (X, Z, Y) hips: a limit and a
    # position drive, a passive spring and a velocity drive on Newton's successive-axis coordinates
    Case(
        "d6_ball_limit_spring_drives",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            angular_axes=[
                DOF(
                    axis=tuple(AX_U),
                    limit_lower=-0.1,
                    limit_upper=0.2,
                    limit_ke=300.0,
                    limit_kd=2.0,
                    target_ke=50.0,
                    target_kd=3.0,
                    actuator_mode=JointTargetMode.POSITION,
                ),
                DOF(axis=tuple(AX_W), stiffness=40.0, damping=2.0, rest_q=0.3),
                DOF(axis=tuple(AX_V), target_kd=4.0, actuator_mode=JointTargetMode.VELOCITY),
            ],
        ),
        ang=[AX_U, AX_W, AX_V],
        rows=[
            (0, -0.1, 0.2, 300.0, 2.0, JointTargetMode.POSITION, 50.0, 3.0, 0.0, 0.0, 0.0),
            (1, -1e10, 1e10, 0.0, 0.0, JointTargetMode.NONE, 0.0, 0.0, 40.0, 2.0, 0.3),
            (2, -1e10, 1e10, 0.0, 0.0, JointTargetMode.VELOCITY, 0.0, 4.0, 0.0, 0.0, 0.0),
        ],
    ),
    # D6 with a slider and 2 free angular axes (the universal): a limited position-velocity drive and a
    # passive spring on the two angular coordinates
    Case(
        "d6_universal_slider_drives",
        lambda b, p, c, xp, xc: b.add_joint_d6(
            p,
            c,
            parent_xform=xp,
            child_xform=xc,
            linear_axes=[DOF(axis=tuple(AX_W))],
            angular_axes=[
                DOF(
                    axis=tuple(AX_U),
                    limit_lower=-0.7,
                    limit_upper=0.7,
                    limit_ke=200.0,
                    limit_kd=1.0,
                    target_ke=60.0,
                    target_kd=2.0,
                    actuator_mode=JointTargetMode.POSITION_VELOCITY,
                ),
                DOF(axis=tuple(AX_V), stiffness=30.0, damping=1.0, rest_q=-0.2),
            ],
        ),
        lin=[AX_W],
        ang=[AX_U, AX_V],
        rows=[
            (1, -0.7, 0.7, 200.0, 1.0, JointTargetMode.POSITION_VELOCITY, 60.0, 2.0, 0.0, 0.0, 0.0),
            (2, -1e10, 1e10, 0.0, 0.0, JointTargetMode.NONE, 0.0, 0.0, 30.0, 1.0, -0.2),
        ],
    ),
]


def _build(case, rng):
    """The model (two dynamic bodies, COMs off their origins) and the joint frames (float64)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    bodies = []
    for i in range(2):
        inertia = np.diag(rng.uniform(0.02, 0.05, 3))
        xform = wp.transform(wp.vec3(*rng.uniform(-1, 1, 3)), wp.quat(*_random_rotation(rng)))
        bodies.append(
            b.add_link(
                xform=xform,
                com=wp.vec3(*rng.uniform(-0.1, 0.1, 3)),
                mass=float(rng.uniform(1, 2)),
                inertia=wp.mat33(*inertia.flatten()),
            )
        )
    frames = [(rng.uniform(-0.2, 0.2, 3), _random_rotation(rng)) for _ in range(2)]
    xp, xc = (wp.transform(wp.vec3(*p), wp.quat(*q)) for p, q in frames)
    b.add_articulation([case.add_joint(b, bodies[0], bodies[1], xp, xc)])
    return b.finalize("cpu"), frames


def _joint_motion(case, amounts):
    """The child anchor frame relative to the parent's for free-axis coordinates ``amounts``."""
    n_lin = len(case.lin)
    p = sum((a * s for a, s in zip(case.lin, amounts[:n_lin])), np.zeros(3))
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for a, s in zip(case.ang, amounts[n_lin:]):
        q = _qmul(q, _qexp(a * s))  # Newton's D6 order: rot = R_a₀(q₀) R_a₁(q₁)
    if case.distance is not None:
        p = np.array([0.3 + amounts[0], 0.0, 0.0])
    if case.rod is not None:
        q = case.rod[2]
    return p, q


def _satisfied_poses(model, case, frames, amounts):
    """Body origins (n, 7) with the parent as built and the child placed by the free-axis motion."""
    q = model.body_q.numpy().astype(np.float64)
    parent = (q[0, :3], q[0, 3:])
    F_c = _compose(_compose(parent, frames[0]), _joint_motion(case, amounts))
    child = _compose(F_c, _inverse(frames[1]))
    q[1, :3], q[1, 3:] = child
    return q


# ------------------------------------------------------------------ the oracle


def _euler_coordinates(axes, R_rel):
    """Newton's D6 coordinates of 2 or 3 angular axes from R_rel = R_pᵀ R_c, by SciPy's intrinsic XYZ
    decomposition in a right-handed basis: 3 axes R_rel = R_a₀(q₀) R_a₁(q₁) R_a₂(q₂) (basis a₀, a₁,
    a₀ × a₁), 2 axes R_rel = R_a₀(q₀) R_m(q_m) R_a₁(q₁), m = a₀ × a₁ (basis a₀, m, −a₁)."""
    a0, a1 = axes[0], axes[1]
    m = np.cross(a0, a1)
    B = np.column_stack([a0, a1, m] if len(axes) == 3 else [a0, m, -a1])
    x = Rotation.from_matrix(B.T @ R_rel @ B).as_euler("XYZ")
    if len(axes) == 2:
        return np.array([x[0], -x[2]])
    return np.array([x[0], x[1], np.sign(np.dot(m, axes[2])) * x[2]])


def _oracle_energy(case, frames, com, poses, start, targets):
    """E of the joint at body origins ``poses`` (float64), the module docstrings' formulas."""
    bodies = [(poses[i, :3], poses[i, 3:]) for i in range(2)]
    F_p, F_c = _compose(bodies[0], frames[0]), _compose(bodies[1], frames[1])
    R_p, R_c = _rot(F_p[1]), _rot(F_c[1])
    d = F_c[0] - F_p[0]
    if case.rod is not None:
        ke, kd, rest = case.rod
        strain = np.concatenate([R_p.T @ d, _qlog(_qmul(_qinv(rest), _qmul(_qinv(F_p[1]), F_c[1])))])
        energy = 0.5 * np.sum(ke * strain**2) + 0.5 * np.sum(kd / DT * (strain - start) ** 2)
        if case.dahl is not None:  # σ (φ − φ_t) + ½ C (φ − φ_t)², C the secant of the Dahl curve
            (eps_max, tau), sigma, last = case.dahl
            sigma_max = ke[3:] * eps_max
            a = np.abs(last)
            secant = np.where(a > 1e-6 * tau, (1.0 - np.exp(-a / tau)) / np.maximum(a, 1e-300), 1.0 / tau)
            C = np.maximum(sigma_max - np.sign(last) * sigma, 0.0) * secant
            dphi = strain[3:] - start[3:]
            energy += np.sum(sigma * dphi + 0.5 * C * dphi**2)
        return energy
    if case.distance is not None:
        length = np.linalg.norm(d)
        return 0.5 * K_LIN * (length - np.clip(length, *case.distance)) ** 2
    P = np.eye(3) - sum((np.outer(R_p @ u, R_p @ u) for u in case.lin), np.zeros((3, 3)))
    energy = 0.5 * K_LIN * np.sum((P @ d) ** 2)
    if not case.ang:
        energy += 0.25 * K_ANG * np.sum((R_c - R_p) ** 2)
    elif len(case.ang) == 1:
        energy += 0.5 * K_ANG * np.sum((R_c @ case.ang[0] - R_p @ case.ang[0]) ** 2)
    elif len(case.ang) == 2:
        energy += 0.5 * K_ANG * np.dot(R_p @ case.ang[0], R_c @ case.ang[1]) ** 2
    axes = list(case.lin) + list(case.ang)
    for r, (index, lower, upper, lke, lkd, mode, ke, kd, pk, pd, rest) in enumerate(case.rows):
        angular = index >= len(case.lin)
        if angular and len(case.ang) > 1:
            s = _euler_coordinates(case.ang, R_p.T @ R_c)[index - len(case.lin)]
        elif angular:
            a = axes[index]
            b_ = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
            b_ /= np.linalg.norm(b_)
            b_p, b_c = R_p @ b_, R_c @ b_
            s = np.arctan2(np.dot(b_c, np.cross(R_p @ a, b_p)), np.dot(b_c, b_p))
        else:
            s = np.dot(R_p @ axes[index], d)
        moved = _wrap(s - start[r]) if angular else s - start[r]
        if lke > 0.0:  # the nearest bound's row, pushing into its side only (μ = 0, ρ → ∞ without the cap)
            sigma, bound = (-1.0, lower) if s - lower <= upper - s else (1.0, upper)
            force = lke * (s - bound) + lkd / DT * moved
            energy += max(sigma * force, 0.0) ** 2 / (2.0 * (lke + lkd / DT))
        if mode in (JointTargetMode.POSITION, JointTargetMode.POSITION_VELOCITY):
            error = _wrap(s - targets[r, 0]) if angular else s - targets[r, 0]
            energy += 0.5 * ke * error**2
        if mode != JointTargetMode.NONE:
            energy += 0.5 * kd / DT * (moved - DT * targets[r, 1]) ** 2
        stretch = _wrap(s - rest) if angular else s - rest
        energy += 0.5 * pk * stretch**2 + 0.5 * pd / DT * moved**2
    return energy


def _perturbed(poses, com, body, step):
    """``poses`` with ``body``'s COM moved by step[:3] and turned by exp(step[3:]) about it."""
    out = poses.copy()
    R = _rot(poses[body, 3:])
    c = poses[body, :3] + R @ com[body]
    q = _qmul(_qexp(step[3:]), poses[body, 3:])
    out[body, :3] = c + step[:3] - _rot(q) @ com[body]
    out[body, 3:] = q
    return out


def _fd_gradient(energy, poses, com, body):
    g = np.zeros(6)
    for i in range(6):
        e = np.zeros(6)
        e[i] = FD_STEP
        g[i] = (energy(_perturbed(poses, com, body, e)) - energy(_perturbed(poses, com, body, -e))) / (2 * FD_STEP)
    return g


def _fd_hessian(energy, poses, com, body, h):
    H = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            ei, ej = np.eye(6)[i] * h, np.eye(6)[j] * h
            H[i, j] = (
                energy(_perturbed(poses, com, body, ei + ej))
                - energy(_perturbed(poses, com, body, ei - ej))
                - energy(_perturbed(poses, com, body, ej - ei))
                + energy(_perturbed(poses, com, body, -ei - ej))
            ) / (4 * h * h)
    return 0.5 * (H + H.T)


# ------------------------------------------------------------------ the kernel side


@wp.kernel
def _blocks(
    joints: JointData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    dt: float,
    wrench_out: wp.array2d[float],
    hessian_out: wp.array3d[float],
):
    side = wp.tid()
    f, tau, A, B, C = joint_block(side, joints, body_q, body_com, dt)
    for i in range(3):
        wrench_out[side, i] = f[i]
        wrench_out[side, 3 + i] = tau[i]
        for k in range(3):
            hessian_out[side, i, k] = A[i, k]
            hessian_out[side, i, 3 + k] = B[i, k]
            hessian_out[side, 3 + i, k] = B[k, i]
            hessian_out[side, 3 + i, 3 + k] = C[i, k]


def _kernel_blocks(system, poses):
    body_q = wp.array(poses.astype(np.float32), dtype=wp.transform)
    wrench = wp.full((2, 6), np.nan, dtype=float)
    hessian = wp.full((2, 6, 6), np.nan, dtype=float)
    wp.launch(_blocks, dim=2, inputs=[system.joints.data, body_q, system.model.body_com, DT], outputs=[wrench, hessian])
    return wrench.numpy().astype(np.float64), hessian.numpy().astype(np.float64)


def _setup(case, seed):
    """(system, oracle energy, com, satisfied start poses, free-axis amounts) with the axes' step start
    at the satisfied poses and drive targets there (so the satisfied poses are the minimum)."""
    rng = np.random.default_rng(seed)
    model, frames = _build(case, rng)
    # distance: just beyond its upper bound, where the one-sided term is active (GN gap ~ excess/ℓ)
    amounts = rng.uniform(-0.6, 0.6, len(case.lin) + len(case.ang)) if case.distance is None else [DISTANCE_EXCESS]
    amounts = np.asarray(amounts, np.float64)
    if case.rows:
        amounts[0] = 0.05  # inside the limits of the limit cases
    for row in case.rows:
        if row[8] > 0.0:
            amounts[row[0]] = row[10]  # a passive spring at rest: the satisfied pose is a minimum
    start_poses = _satisfied_poses(model, case, frames, amounts)
    control = model.control()
    targets = np.zeros((len(case.rows), 2))
    q_target, q_start = control.joint_target_q.numpy(), int(model.joint_q_start.numpy()[0])
    for r, row in enumerate(case.rows):
        targets[r, 0] = amounts[row[0]]
        q_target[q_start + row[0]] = amounts[row[0]]
    control.joint_target_q.assign(q_target)
    system = RigidSystem(model, NO_CAP)
    if case.dahl is not None:
        data = system.joints.data
        data.dahl.assign(np.array([case.dahl[0]], np.float32))
        data.dahl_stress.assign(case.dahl[1][None].astype(np.float32))
        data.dahl_last.assign(case.dahl[2][None].astype(np.float32))
    state = model.state()
    state.body_q.assign(start_poses.astype(np.float32))
    system._prepare_joints(state.body_q, control, DT)
    start = system.joints.data.axis_start.numpy().astype(np.float64)
    np.testing.assert_allclose(start, [amounts[row[0]] for row in case.rows], atol=1e-5)
    if case.rod is not None:
        start = system.joints.data.rod_start.numpy()[0].astype(np.float64)  # (y, φ) at rest: 0
        np.testing.assert_allclose(start, 0.0, atol=1e-5)
    com = model.body_com.numpy().astype(np.float64)

    def energy(poses):
        return _oracle_energy(case, frames, com, poses, start, targets)

    return system, energy, com, start_poses, rng


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_force_is_minus_gradient(case):
    """Off the joint's manifold (violated, off the drive targets, outside limits): f, τ = −∂E."""
    system, energy, com, start_poses, rng = _setup(case, seed=1)
    noise = 0.08 if case.distance is None else 0.3  # distance: far enough to leave [lo, hi]
    active = 0
    for trial in range(3):
        poses = _perturbed(start_poses, com, 1, rng.normal(0.0, noise, 6))
        wrench, _ = _kernel_blocks(system, poses)
        active += np.abs(wrench).max() > 1.0
        for body in range(2):
            expected = -_fd_gradient(energy, poses, com, body)
            scale = max(np.abs(expected).max(), 1e-3)
            np.testing.assert_allclose(
                wrench[body], expected, atol=FORCE_RTOL * scale, err_msg=f"{case.name} body {body}"
            )
    assert active >= 2  # the term acted in most trials


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hessian_where_the_joint_holds(case):
    """On the manifold (moved along the free axes only) the Gauss–Newton block is the FD Hessian."""
    system, energy, com, poses, _ = _setup(case, seed=2)
    wrench, hessian = _kernel_blocks(system, poses)
    step = FD_STEP_HESSIAN if case.distance is None else 0.1 * DISTANCE_EXCESS  # the stencil stays past the kink
    for body in range(2):
        expected = _fd_hessian(energy, poses, com, body, step)
        scale = np.abs(expected).max()
        np.testing.assert_allclose(
            hessian[body], expected, atol=HESSIAN_RTOL * scale, err_msg=f"{case.name} body {body}"
        )
        assert np.linalg.eigvalsh(0.5 * (hessian[body] + hessian[body].T)).min() > -HESSIAN_RTOL * scale


# ------------------------------------------------------------------ scenes: limits and drives

G = 9.81
CLOSED_FORM_RTOL = 0.01  # the bound on the slide against implicit Euler's closed form
LIMIT_TOLERANCE = 2.0e-3  # [m] rest at the limit: penetration m a / limit_ke ≈ 5e-5 m, plus the joint sag
DRIVE_RTOL = 0.01  # of the target, after ~10 time constants of a critically damped drive
LIMIT_EQUILIBRIUM_ATOL = 1.0e-6  # [m] ~16 float32 ulps of a 1 m coordinate


def _slider(theta, upper, limit_ke=1.0e5):
    """A 1 kg box on a PRISMATIC rail from the world, the rail tilted θ below the horizontal (x–z plane)."""
    b = newton.ModelBuilder()
    inertia = wp.mat33(*np.diag([0.01, 0.01, 0.01]).flatten())
    body = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia)
    axis = (np.cos(theta), 0.0, -np.sin(theta))  # down the incline
    joint = b.add_joint_prismatic(
        -1,
        body,
        axis=axis,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        limit_lower=-1.0,
        limit_upper=upper,
        limit_ke=limit_ke,
        limit_kd=10.0,
    )
    b.add_articulation([joint])
    return b.finalize("cpu"), np.array(axis)


@pytest.mark.parametrize("limit_ke", [1.0e5, 1.0e12])
def test_slider_follows_implicit_euler_and_stops_at_limit(limit_ke, record_property):
    """Frictionless slide down a 30° rail: x_N = a h² N(N+1)/2 (a = g sin θ) until the limit at 1 m holds
    it at its material equilibrium 1 m + m a/ke (the limit's multiplier carries the load, so a limit of
    ke = 1e12 N/m holds too)."""
    theta, h, limit = np.radians(30.0), 1.0 / 60.0, 1.0
    model, axis = _slider(theta, limit, limit_ke)
    system = RigidSystem(model)
    s0, s1 = model.state(), model.state()
    start = s0.body_q.numpy()[0, :3].astype(np.float64)
    slide = []
    for _ in range(120):
        system.step(s0, s1, None, h, 10)
        s0, s1 = s1, s0
        slide.append(float(np.dot(s0.body_q.numpy()[0, :3] - start, axis)))
    slide = np.array(slide)
    steps = np.arange(1, len(slide) + 1)
    closed_form = G * np.sin(theta) * h * h * steps * (steps + 1) / 2
    free = closed_form < 0.9 * limit  # before the limit
    error = np.abs(slide[free] / closed_form[free] - 1).max()
    rest = slide[-20:]
    record_property("closed_form_relative_error", error)
    record_property("limit_rest_m", float(rest.mean()))
    print(f"slider: max relative error {error:.2e} over {free.sum()} steps; rest {rest.mean():.5f} m (limit {limit} m)")
    assert error < CLOSED_FORM_RTOL
    assert np.abs(rest - limit).max() < LIMIT_TOLERANCE
    assert np.abs(np.diff(rest)).max() < 1e-4  # at rest, not bouncing
    np.testing.assert_allclose(rest, limit + G * np.sin(theta) / limit_ke, atol=LIMIT_EQUILIBRIUM_ATOL)


@pytest.mark.parametrize("kind", ["prismatic", "revolute"])
def test_position_drive_reaches_control_targets(kind, record_property):
    """A critically damped position drive reaches joint_target_q, read from Control in a captured step."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    inertia = wp.mat33(*np.diag([0.1, 0.1, 0.1]).flatten())
    body = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia)
    inertia_axis = 1.0 if kind == "prismatic" else 0.1  # [kg] or [kg·m²] along the driven axis
    ke = 100.0
    gains = dict(target_ke=ke, target_kd=2.0 * np.sqrt(ke * inertia_axis))  # critical damping
    parent_xform = wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity())
    if kind == "prismatic":
        joint = b.add_joint_prismatic(-1, body, axis=(1.0, 0.0, 0.0), parent_xform=parent_xform, **gains)
    else:
        joint = b.add_joint_revolute(-1, body, axis=(0.0, 0.0, 1.0), parent_xform=parent_xform, **gains)
    b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    control = model.control()
    s0, s1 = model.state(), model.state()
    h = 1.0 / 60.0
    with wp.ScopedCapture(device="cpu") as capture:  # two steps, so s0 is the state again after each launch
        system.step(s0, s1, None, h, 10, control)
        system.step(s1, s0, None, h, 10, control)

    def coordinate():
        q = s0.body_q.numpy()[0]
        return float(q[0]) if kind == "prismatic" else float(2.0 * np.arctan2(q[5], q[6]))

    reached = []
    for target in (0.3, -0.2):
        control.joint_target_q.assign(np.array([target], np.float32))
        for _ in range(90):  # 3 s ≈ 30 time constants of 1/ω = 0.1 s
            wp.capture_launch(capture.graph)
        reached.append(coordinate())
        assert coordinate() == pytest.approx(target, rel=DRIVE_RTOL)
    record_property("reached", reached)
    print(f"{kind} drive reached {reached} for targets (0.3, -0.2)")


UNIVERSAL_ANGLE_ATOL = 1.0e-5  # [rad] settled vs the torque balance: float32 poses, the joint's sag (measured 2.5e-7)


def _universal_equilibrium(targets, ke, mgl):
    """(q₀, q₁) of a pendulum of moment m g L on a D6 (x, y) driven to ``targets``: the COM at
    R_x(q₀) R_y(q₁) (0, 0, −L) has height −L cos q₀ cos q₁, so the drive torques ke (q − q*) balance
    −∂V/∂q = −m g L (sin q₀ cos q₁, cos q₀ sin q₁); float64 Newton iteration on those two equations."""
    q = np.array(targets, np.float64)
    for _ in range(50):
        s0, c0, s1, c1 = np.sin(q[0]), np.cos(q[0]), np.sin(q[1]), np.cos(q[1])
        r = ke * (q - targets) + mgl * np.array([s0 * c1, c0 * s1])
        J = ke * np.eye(2) + mgl * np.array([[c0 * c1, -s0 * s1], [-s0 * s1, c0 * c1]])
        q -= np.linalg.solve(J, r)
    return q


def test_d6_universal_drives_settle_at_the_gravity_torque_balance(record_property):
    """A pendulum on a D6 with 2 free angular axes, both driven to targets under gravity, settles where
    the drive torques balance gravity's generalized forces (Newton's D6 coordinates, read by eval_ik)."""
    L, m, ke = 0.5, 1.0, 20.0  # [m], [kg], [N·m/rad]: gravity moves the angles ~0.07 rad off the targets
    targets = np.array([0.3, -0.2])
    b = newton.ModelBuilder()
    inertia = wp.mat33(*np.diag([0.01, 0.01, 0.01]).flatten())
    body = b.add_link(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0 - L), wp.quat_identity()), mass=m, inertia=inertia)
    kd = 2.0 * np.sqrt(ke * m * L * L)  # critical damping about the anchor
    joint = b.add_joint_d6(
        -1,
        body,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(0.0, 0.0, L), wp.quat_identity()),
        angular_axes=[
            DOF(axis=axis, target_ke=ke, target_kd=kd, actuator_mode=JointTargetMode.POSITION_VELOCITY)
            for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        ],
    )
    b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    control = model.control()
    control.joint_target_q.assign(targets.astype(np.float32))
    s0, s1 = model.state(), model.state()
    for _ in range(120):  # 4 s ≈ 20 time constants of √(m L²/ke) ≈ 0.11 s
        system.step(s0, s1, None, 1.0 / 30.0, 10, control)
        s0, s1 = s1, s0
    newton.eval_ik(model, s0, s0.joint_q, s0.joint_qd)
    settled = s0.joint_q.numpy().astype(np.float64)
    expected = _universal_equilibrium(targets, ke, m * G * L)
    record_property("settled", settled.tolist())
    record_property("expected", expected.tolist())
    print(f"D6 universal settled at {settled} rad, torque balance {expected} rad, targets {targets}")
    assert np.abs(expected - targets).min() > 0.03  # gravity moves the balance well off the targets
    np.testing.assert_allclose(settled, expected, atol=UNIVERSAL_ANGLE_ATOL)
    assert np.abs(s0.body_qd.numpy()).max() < 1e-3  # at rest


JOINT_F_RTOL = 1.0e-3  # float32 velocities after 10 steps of a constant generalized force


@pytest.mark.parametrize("kind", ["prismatic", "d6_ball"])
def test_joint_f_accelerates_its_coordinate(kind):
    """Control.joint_f on one coordinate of a body at its COM: q̇ = f t / (its mass or principal
    inertia), the other coordinates at rest (D6: the left-handed (x, z, y) order, force on the last)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    inertia = np.diag([0.1, 0.2, 0.15])
    body = b.add_link(mass=2.0, inertia=wp.mat33(*inertia.flatten()))
    if kind == "prismatic":
        joint = b.add_joint_prismatic(-1, body, axis=(0.0, 1.0, 0.0))
        force, expected = [3.0], [3.0 / 2.0]
    else:
        axes = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
        joint = b.add_joint_d6(-1, body, angular_axes=[DOF(axis=a) for a in axes])
        force, expected = [0.0, 0.0, 0.6], [0.0, 0.0, 0.6 / inertia[1, 1]]
    b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    control = model.control()
    control.joint_f.assign(np.array(force, np.float32))
    s0, s1 = model.state(), model.state()
    steps, h = 10, 1.0e-3
    for _ in range(steps):
        system.step(s0, s1, None, h, 10, control)
        s0, s1 = s1, s0
    newton.eval_ik(model, s0, s0.joint_q, s0.joint_qd)
    expected = np.array(expected) * steps * h
    np.testing.assert_allclose(s0.joint_qd.numpy(), expected, atol=JOINT_F_RTOL * np.abs(expected).max())


def test_drive_target_beyond_the_limit_is_clamped_to_it(record_property):
    """A position drive aimed past its axis's limit pulls to the limit (Newton's compliant path clamps the
    target into the limits): the slider rests at the limit, not at the drive–limit balance
    (ke_d t + ke_l u)/(ke_d + ke_l) = 0.203 m."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = b.add_link(mass=1.0, inertia=wp.mat33(*np.diag([0.01, 0.01, 0.01]).flatten()))
    gains = dict(target_ke=100.0, target_kd=20.0)  # critical damping of 1 kg
    joint = b.add_joint_prismatic(
        -1, body, axis=(1.0, 0.0, 0.0), limit_lower=-0.2, limit_upper=0.2, limit_ke=1.0e4, limit_kd=1.0, **gains
    )
    b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    control = model.control()
    control.joint_target_q.assign(np.array([0.5], np.float32))
    s0, s1 = model.state(), model.state()
    for _ in range(120):  # 2 s = 20 time constants
        system.step(s0, s1, None, 1.0 / 60.0, 10, control)
        s0, s1 = s1, s0
    rest = float(s0.body_q.numpy()[0, 0])
    record_property("rest_m", rest)
    assert rest == pytest.approx(0.2, abs=LIMIT_EQUILIBRIUM_ATOL)


# ------------------------------------------------------------------ multi-turn hinges

WINDING_ATOL = 1.0e-4  # [rad] at rest after 2 s: the drive's or limit's equilibrium, float32 angles ~5e-7


def _z_angles(body_q, angles):
    """Accumulated rotation angles about z (each step's increment taken the short way), the oracle of
    a coordinate that keeps its turns."""
    samples = 2.0 * np.arctan2(body_q[:, 5], body_q[:, 6]).astype(np.float64)
    return angles + _wrap(samples - angles)


def test_hinge_limits_and_drive_beyond_a_turn(record_property):
    """REVOLUTE coordinates keep their turns (Newton's joint_q): a torque ±τ winds one hinge onto its
    limit at 7 rad or −8 rad (beyond ±2π), where it rests at the limit + τ/ke; a position drive turns
    another to ∓(2π + 1) the long way round. ``reset_history`` between the two (the bodies back at
    θ = 0) restarts the winding from joint_q."""
    inertia, tau, limit_ke, drive_ke = 0.1, 1.0, 1.0e3, 20.0  # [kg·m²], [N·m], [N·m/rad], [N·m/rad]
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    for i in range(2):
        body = b.add_link(
            xform=wp.transform(wp.vec3(float(i), 0.0, 0.0), wp.quat_identity()),
            mass=1.0,
            inertia=wp.mat33(*(inertia * np.eye(3)).flatten()),
        )
        axis = dict(parent_xform=wp.transform(wp.vec3(float(i), 0.0, 0.0), wp.quat_identity()), axis=(0.0, 0.0, 1.0))
        if i == 0:
            joint = b.add_joint_revolute(
                -1, body, limit_lower=-8.0, limit_upper=7.0, limit_ke=limit_ke, limit_kd=10.0, **axis
            )
        else:  # critically damped
            joint = b.add_joint_revolute(
                -1, body, target_ke=drive_ke, target_kd=2.0 * np.sqrt(drive_ke * inertia), **axis
            )
        b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    control = model.control()
    s0, s1 = model.state(), model.state()
    reached = []
    for sign in (1.0, -1.0):
        control.joint_f.assign(np.array([sign * tau, 0.0], np.float32))
        control.joint_target_q.assign(np.array([0.0, -sign * (2.0 * np.pi + 1.0)], np.float32))
        system.reset_history(state=s0, copy_q=True, copy_qd=True)
        angles = np.zeros(2)
        for _ in range(120):  # 2 s; at most ~0.6 rad per step
            system.step(s0, s1, None, 1.0 / 60.0, 10, control)
            s0, s1 = s1, s0
            angles = _z_angles(s0.body_q.numpy(), angles)
        reached.append(angles.tolist())
    record_property("reached", reached)
    print(f"hinges: {reached} rad (limits 7, -8 + τ/ke; drive ∓(2π + 1))")
    expected = [[7.0 + tau / limit_ke, -2.0 * np.pi - 1.0], [-8.0 - tau / limit_ke, 2.0 * np.pi + 1.0]]
    np.testing.assert_allclose(reached, expected, atol=WINDING_ATOL)


# ------------------------------------------------------------------ structural damping

C_LIN, C_ANG = 50.0, 5.0  # [N·s/m], [N·m·s/rad]: c/h = 3000, 300, comparable to K_LIN, K_ANG
DAMPED = RigidConfig(
    joint_linear_stiffness=0.0,
    joint_angular_stiffness=0.0,
    joint_stiffness_cap=1.0e30,
    joint_linear_damping=C_LIN,
    joint_angular_damping=C_ANG,
)
DAMPED_CASES = [  # (case, its locked angular residual: "weld", "hinge", "universal" or None)
    (Case("ball", lambda b, p, c, xp, xc: b.add_joint_ball(p, c, parent_xform=xp, child_xform=xc)), None),
    (
        Case(
            "revolute",
            lambda b, p, c, xp, xc: b.add_joint_revolute(p, c, parent_xform=xp, child_xform=xc, axis=tuple(AX_V)),
            ang=[AX_V],
        ),
        "hinge",
    ),
    (Case("fixed", lambda b, p, c, xp, xc: b.add_joint_fixed(p, c, parent_xform=xp, child_xform=xc)), "weld"),
    (CASES[0], "weld"),  # prismatic
    (CASES[2], "hinge"),  # d6_hinge
    (CASES[3], "universal"),  # d6_universal_slider
]


def _locked_residuals(case, locked, frames, poses):
    """(C_lin, C_ang) of joints.locked_residual in float64: P d, and the weld's ½ Σ R_p e_i × R_c e_i,
    the hinge's R_p a × R_c a or the universal's (R_p a₀ · R_c a₁, 0, 0)."""
    F_p = _compose((poses[0, :3], poses[0, 3:]), frames[0])
    F_c = _compose((poses[1, :3], poses[1, 3:]), frames[1])
    R_p, R_c = _rot(F_p[1]), _rot(F_c[1])
    P = np.eye(3) - sum((np.outer(R_p @ u, R_p @ u) for u in case.lin), np.zeros((3, 3)))
    C_ang = np.zeros(3)
    if locked == "weld":
        C_ang = 0.5 * sum(np.cross(R_p[:, i], R_c[:, i]) for i in range(3))
    elif locked == "hinge":
        C_ang = np.cross(R_p @ case.ang[0], R_c @ case.ang[0])
    elif locked == "universal":
        C_ang[0] = np.dot(R_p @ case.ang[0], R_c @ case.ang[1])
    return P @ (F_c[0] - F_p[0]), C_ang


@pytest.mark.parametrize(("case", "locked"), DAMPED_CASES, ids=[c.name for c, _ in DAMPED_CASES])
def test_structural_damper_is_minus_gradient(case, locked):
    """The joint damper c/(2h) ‖C − C_t‖² on the locked residuals (C_t at a violated step start, no
    stiffness): f, τ = −∂E off the start, and the Gauss–Newton block the FD Hessian at it (exact there)."""
    rng = np.random.default_rng(3)
    model, frames = _build(case, rng)
    system = RigidSystem(model, DAMPED)
    start = model.body_q.numpy().astype(np.float64)  # random poses: the joint is violated
    system._prepare_joints(model.body_q, None, DT)
    com = model.body_com.numpy().astype(np.float64)
    C_t = _locked_residuals(case, locked, frames, start)

    def energy(poses):
        C = _locked_residuals(case, locked, frames, poses)
        return sum(0.5 * c / DT * np.sum((C[i] - C_t[i]) ** 2) for i, c in enumerate((C_LIN, C_ANG)))

    for _ in range(2):
        poses = _perturbed(start, com, 1, rng.normal(0.0, 0.05, 6))
        wrench, _ = _kernel_blocks(system, poses)
        for body in range(2):
            expected = -_fd_gradient(energy, poses, com, body)
            scale = np.abs(expected).max()
            assert scale > 1.0  # the damper acts
            np.testing.assert_allclose(wrench[body], expected, atol=FORCE_RTOL * scale, err_msg=f"{case.name} {body}")
    wrench, hessian = _kernel_blocks(system, start)
    assert np.abs(wrench).max() < 1e-3 * C_LIN  # no motion, no force
    for body in range(2):
        expected = _fd_hessian(energy, start, com, body, FD_STEP_HESSIAN)
        scale = np.abs(expected).max()
        np.testing.assert_allclose(hessian[body], expected, atol=HESSIAN_RTOL * scale, err_msg=f"{case.name} {body}")


DECAY_RTOL = 1.0e-4  # float32 poses: a step's motion of ~5 mm or ~30 mrad to ~6e-8 absolute


def test_structural_damper_decays_like_implicit_euler(record_property):
    """Bodies held only by joint dampers (stiffness 0, no gravity): a BALL's linear damper slows a sliding
    body as implicit Euler does, v_{n+1} = v_n / (1 + c h/m), and a FIXED joint's angular damper a
    spinning one as the float64 minimizer of I/(2h²)(θ − θ_n − h ω_n)² + c/(2h)(sin θ − sin θ_n)² (its
    locked residual about the spin axis is sin θ)."""
    mass, inertia, v0, w0 = 2.0, 0.1, 0.3, 2.0  # [kg], [kg·m²], [m/s], [rad/s]
    c_lin, c_ang, h, steps = 6.0, 0.2, 1.0 / 60.0, 30
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    slider = b.add_link(mass=mass, inertia=wp.mat33(*(inertia * np.eye(3)).flatten()))
    spinner = b.add_link(
        xform=wp.transform(wp.vec3(1.0, 0.0, 0.0), wp.quat_identity()),
        mass=mass,
        inertia=wp.mat33(*(inertia * np.eye(3)).flatten()),
    )
    b.add_articulation([b.add_joint_ball(-1, slider)])
    b.add_articulation(
        [b.add_joint_fixed(-1, spinner, parent_xform=wp.transform(wp.vec3(1.0, 0.0, 0.0), wp.quat_identity()))]
    )
    model = b.finalize("cpu")
    config = RigidConfig(
        joint_linear_stiffness=0.0,
        joint_angular_stiffness=0.0,
        joint_linear_damping=c_lin,
        joint_angular_damping=c_ang,
    )
    system = RigidSystem(model, config)
    s0, s1 = model.state(), model.state()
    s0.body_qd.assign(np.array([[0.0, v0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, w0]], np.float32))
    v, w = [], []
    for _ in range(steps):
        system.step(s0, s1, None, h, 10)
        s0, s1 = s1, s0
        qd = s0.body_qd.numpy().astype(np.float64)
        v.append(qd[0, 1])
        w.append(qd[1, 5])
    expected_v = v0 / (1.0 + c_lin * h / mass) ** np.arange(1, steps + 1)
    theta, omega, expected_w = 0.0, w0, []
    for _ in range(steps):
        x = theta + h * omega  # Newton's method on the step's 1-D objective, float64
        for _ in range(50):
            g = inertia / h**2 * (x - theta - h * omega) + c_ang / h * (np.sin(x) - np.sin(theta)) * np.cos(x)
            H = inertia / h**2 + c_ang / h * (np.cos(x) ** 2 - (np.sin(x) - np.sin(theta)) * np.sin(x))
            x -= g / H
        theta, omega = x, (x - theta) / h
        expected_w.append(omega)
    record_property("v_final", v[-1])
    record_property("w_final", w[-1])
    print(
        f"damped: v {v[-1]:.6f} m/s (closed form {expected_v[-1]:.6f}), "
        f"ω {w[-1]:.6f} rad/s (oracle {expected_w[-1]:.6f})"
    )
    assert expected_v[-1] < 0.5 * v0 and expected_w[-1] < 0.5 * w0  # the dampers acted
    np.testing.assert_allclose(v, expected_v, rtol=DECAY_RTOL)
    np.testing.assert_allclose(w, expected_w, rtol=DECAY_RTOL)


# ------------------------------------------------------------------ stiff joints under load

CHAIN_LINK = 0.1  # [m]
AL_FINAL_GAP = 1.5e-3  # [m] the target (Newton's SolverVBD: ~1.5 mm on this scene)
AL_MAX_GAP = 0.01  # [m] while the multipliers pick up the load in the first steps (measured 1.1 mm)


def hanging_chain(links=5, link_mass=0.1, end_mass=10.0, tilt=0.0):
    """``links`` light links on REVOLUTE joints (axis y) from the world, a heavy end body on the last,
    all in a straight line tilted ``tilt`` [rad] from the vertical (a consistent, joint-satisfying pose)."""
    b = newton.ModelBuilder()
    top = np.array([0.0, 0.0, 2.0])
    down = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    rotation = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), float(-tilt))
    joints, parent = [], -1
    for i in range(links + 1):
        end = i == links
        mass, half = (end_mass, 0.05) if end else (link_mass, 0.5 * CHAIN_LINK)
        inertia = (
            0.4 * mass * half**2 * np.eye(3)
            if end
            else mass / 12 * np.diag([CHAIN_LINK**2 + 4e-4, CHAIN_LINK**2 + 4e-4, 8e-4])
        )
        center = top + (CHAIN_LINK * i + half) * down
        body = b.add_link(
            xform=wp.transform(wp.vec3(*center), rotation), mass=mass, inertia=wp.mat33(*inertia.flatten())
        )
        anchor = wp.vec3(*top) if parent < 0 else wp.vec3(0.0, 0.0, -0.5 * CHAIN_LINK)
        joints.append(
            b.add_joint_revolute(
                parent,
                body,
                axis=(0.0, 1.0, 0.0),
                parent_xform=wp.transform(anchor, rotation if parent < 0 else wp.quat_identity()),
                child_xform=wp.transform(wp.vec3(0.0, 0.0, half), wp.quat_identity()),
            )
        )
        parent = body
    b.add_articulation(joints)
    b.color()  # for newton.solvers.SolverVBD (tests/compare_joint_chain.py)
    return b.finalize("cpu")


def anchor_separation(model, body_q):
    """The largest ‖o_c − o_p‖ [m] over the joints at body poses ``body_q`` (n, 7)."""
    X_p, X_c = model.joint_X_p.numpy().astype(np.float64), model.joint_X_c.numpy().astype(np.float64)
    parent, child = model.joint_parent.numpy(), model.joint_child.numpy()
    poses = body_q.astype(np.float64)

    def world(body, local):
        return local if body < 0 else poses[body, :3] + _rot(poses[body, 3:]) @ local

    return max(np.linalg.norm(world(child[j], X_c[j, :3]) - world(parent[j], X_p[j, :3])) for j in range(len(parent)))


def simulate_chain(model, solver, seconds=2.0, iterations=10):
    """(largest, final) anchor separation [m] over ``seconds`` at 60 Hz; ``solver`` is a RigidSystem
    or a Newton solver."""
    control = model.control()
    h, worst = 1.0 / 60.0, 0.0
    if isinstance(solver, RigidSystem):
        loop = stepping(lambda a, b: solver.step(a, b, None, h, iterations, control), model.state(), model.state())
    else:
        loop = stepping(lambda a, b: solver.step(a, b, control, None, h), model.state(), model.state())
    for _ in range(int(round(seconds * 60))):
        loop.run()
        worst = max(worst, anchor_separation(model, loop.s0.body_q.numpy()))
    return worst, anchor_separation(model, loop.s0.body_q.numpy())


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_augmented_lagrangian_holds_a_heavy_chain(tilt_deg, record_property):
    """Five 0.1 kg links under 10 kg (60 Hz, 10 iterations, 2 s): the multipliers hold the anchors
    within the issue's 1.5 mm where the capped penalty stretches by ~33 mm."""
    model = hanging_chain(tilt=np.radians(tilt_deg))
    penalty = simulate_chain(model, RigidSystem(model, RigidConfig(joint_augmented_lagrangian=False)))
    dual = simulate_chain(model, RigidSystem(model))  # the default
    theirs = simulate_chain(model, newton.solvers.SolverVBD(model, iterations=10))
    record_property("penalty_final_gap_m", penalty[1])
    record_property("al_final_gap_m", dual[1])
    record_property("newton_final_gap_m", theirs[1])
    print(
        f"tilt {tilt_deg}°: penalty max {penalty[0] * 1e3:.2f} / final {penalty[1] * 1e3:.2f} mm, "
        f"augmented Lagrangian max {dual[0] * 1e3:.2f} / final {dual[1] * 1e3:.2f} mm, "
        f"Newton's SolverVBD max {theirs[0] * 1e3:.2f} / final {theirs[1] * 1e3:.2f} mm"
    )
    assert dual[1] < AL_FINAL_GAP and dual[0] < AL_MAX_GAP
    assert dual[1] <= theirs[1]  # the issue: not worse than Newton's SolverVBD on the same scene
    assert penalty[1] > 10 * dual[1]  # the scene does load the joints


# ------------------------------------------------------------------ scenes: near-massless links

GANTRY_MASS, GANTRY_INERTIA = 0.01, 1.0e-6  # [kg], [kg·m²]: Newton's vbd_gripper gantry links
FINGER_OFFSET = 0.09  # [m] the finger's COM below its joint anchor


def gantry_finger(light_links=2):
    """A 6 cm, 0.216 kg finger on a PRISMATIC (y) drive, hanging FINGER_OFFSET below a gantry of
    ``light_links`` near-massless links on PRISMATIC (z, x) drives from the world (Newton's
    vbd_gripper examples without the soft mesh). Returns (model, finger body)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    inertia = wp.mat33(*(GANTRY_INERTIA * np.eye(3)).flatten())
    z, parent, joints = 0.3, -1, []
    for k, axis in enumerate(((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))[:light_links]):
        body = b.add_link(xform=wp.transform((0.0, 0.0, z), wp.quat_identity()), mass=GANTRY_MASS, inertia=inertia)
        joints.append(
            b.add_joint_prismatic(parent, body, axis=axis, target_ke=5.0e4, target_kd=5.0e3, target_q=z * (k == 0))
        )
        parent = body
    finger = b.add_link(xform=wp.transform((0.0, 0.075, z - FINGER_OFFSET), wp.quat_identity()))
    cfg = newton.ModelBuilder.ShapeConfig(density=1000.0, has_shape_collision=False)
    b.add_shape_box(finger, hx=0.03, hy=0.03, hz=0.03, cfg=cfg)
    anchor = wp.transform((0.0, 0.0, FINGER_OFFSET), wp.quat_identity())
    joints.append(
        b.add_joint_prismatic(parent, finger, axis=(0.0, 1.0, 0.0), child_xform=anchor, target_ke=1e5, target_kd=1e2)
    )
    b.add_articulation(joints)
    b.joint_q[0], b.joint_q[-1] = z, 0.075
    for k in range(len(joints)):
        b.joint_target_q[k] = b.joint_q[k]
    return b.finalize("cpu"), finger


@pytest.mark.parametrize("growth", [True, False])
def test_finger_on_near_massless_gantry_holds_still(growth, record_property):
    """The finger hangs at rest below its gantry (closed form: it stays upright, the drives at
    their targets) for 1 s at 1200 Hz, 5 iterations, as in Newton's vbd_gripper examples. With
    two near-massless links the cap leaves their joint almost no stiffness and the multipliers
    alone wind up (the finger swings out); the growing penalty holds it."""
    model, finger = gantry_finger()
    config = RigidConfig() if growth else RigidConfig(joint_penalty_growth_linear=0.0, joint_penalty_growth_angular=0.0)
    system = RigidSystem(model, config)
    s0, s1, control = model.state(), model.state(), model.control()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    tilt = []
    loop = stepping(lambda a, b: system.step(a, b, None, 1.0 / 1200.0, 5, control), s0, s1)
    for _ in range(1200):
        loop.run()
        s0 = loop.s0
        q = s0.body_q.numpy()[finger]
        tilt.append(2.0 * np.arccos(min(1.0, abs(float(q[6])))))  # rotation angle from upright
    worst, settled = max(tilt), max(tilt[600:])
    record_property("finger_tilt_rad", worst)
    print(f"finger below a near-massless gantry, growth {growth}: tilt {worst:.2e} rad, {settled:.2e} after 0.5 s")
    if growth:
        assert worst < 5e-3 and settled < 1e-4  # a transient while the penalty grows, then upright
        np.testing.assert_allclose(s0.body_q.numpy()[finger, :3], [0.0, 0.075, 0.3 - FINGER_OFFSET], atol=1e-3)
    else:
        assert worst > 0.05  # the scene does need it


# ------------------------------------------------------------------ scenes: a rod joint

ROD_ANGLE_RTOL = 0.01  # static deflection against its torque balance


def test_rod_cantilever_bends_to_its_torque_balance(record_property):
    """A 1 kg, 0.5 m segment on a ROD joint to the world, horizontal at rest, sags to k φ = m g (L/2) cos φ."""
    mass, length, k_bend = 1.0, 0.5, 10.0
    b = newton.ModelBuilder()
    tangent_x = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), 0.5 * np.pi)  # anchor +Z (the tangent) → world x
    inertia = mass / 12.0 * np.diag([1e-4, length**2, length**2])
    body = b.add_link(
        xform=wp.transform(wp.vec3(0.5 * length, 0.0, 1.0), wp.quat_identity()),
        mass=mass,
        inertia=wp.mat33(*inertia.flatten()),
    )
    joint = b.add_joint_rod(
        -1,
        body,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), tangent_x),
        child_xform=wp.transform(wp.vec3(-0.5 * length, 0.0, 0.0), tangent_x),
        stretch_stiffness=1.0e6,
        bend_stiffness=k_bend,
        bend_damping=1.0,
    )
    b.add_articulation([joint])
    model = b.finalize("cpu")
    system = RigidSystem(model)
    s0, s1 = model.state(), model.state()
    for _ in range(180):
        system.step(s0, s1, None, 1.0 / 60.0, 10)
        s0, s1 = s1, s0
    q = s0.body_q.numpy()[0].astype(np.float64)
    sag = float(2.0 * np.arctan2(q[4], q[6]))  # rotation about +y: positive tips the free end down
    phi = 0.2
    for _ in range(50):  # k φ = m g (L/2) cos φ by fixed point
        phi = mass * G * 0.5 * length * np.cos(phi) / k_bend
    record_property("rod_sag_relative_error", sag / phi - 1)
    print(f"rod cantilever: sag {sag:.5f} rad, torque balance {phi:.5f} rad")
    assert sag == pytest.approx(phi, rel=ROD_ANGLE_RTOL)
    assert np.abs(s0.body_qd.numpy()).max() < 1e-3  # settled


ROD_CHAIN_RTOL = 0.02  # tip deflection against the small-angle closed form (float32, 6 time constants)


def _rod_cantilever(k_bend, kd_bend, segments=6, segment=0.1, force=0.5):
    """A straight rod along world x (rotated anchor frames: ~0.7 quaternion components) from a
    kinematic root segment, a transverse force −z on the tip segment's COM, no gravity."""
    bodies, model = _straight_rod(
        segments, segment, [0], bend_stiffness=k_bend, bend_damping=kd_bend, twist_stiffness=k_bend
    )
    return model, bodies[-1]


def _straight_rod(segments, segment, massless, **rod):
    """(bodies, model): ``segments`` rod segments of ``segment`` m along world x from the origin, no
    gravity, stretch 1e6 N/m, Newton's ``add_rod`` keywords ``rod``; the bodies at the indices
    ``massless`` made massless (kinematic ends)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    shape = newton.Rod.create_straight(
        start=wp.vec3(0.0, 0.0, 0.0),
        direction=wp.vec3(1.0, 0.0, 0.0),
        length=segments * segment,
        segment_count=segments,
        radius=0.01,
    )
    bodies, _ = b.add_rod(rod=shape, stretch_stiffness=1.0e6, **rod)
    for end in (bodies[k] for k in massless):
        b.body_mass[end], b.body_inv_mass[end] = 0.0, 0.0
        b.body_inertia[end], b.body_inv_inertia[end] = wp.mat33(0.0), wp.mat33(0.0)
    return bodies, b.finalize("cpu")


@pytest.mark.parametrize("k_bend, kd_bend", [(100.0, 5.0), (900.0, 45.0), (2700.0, 900.0)])
def test_rod_cantilever_chain_deflection_times_stiffness_is_the_closed_form(k_bend, kd_bend, record_property):
    """δ k_bend = F Σ_j (x_F − x_j)² + k_bend (n − 1) F / k_shear (joints j at the segment ends, x_F the
    tip COM): linear in 1/k_bend and independent of the damping, which only sets the settling time
    kd/k (kd > 0: the undamped chain rings for seconds under implicit Euler). Stiff damping
    (kd/h ≈ 5e5 N·m/rad against a link's inertia/h² ≈ 10) makes a sweep's rotation step ~1e-8 rad
    and a step's near equilibrium ~1e-7 rad: rounded into a float32 quaternion (components ~0.7)
    they were dropped, and the rod stopped at a third of its deflection (Newton's
    cable_bend_stiffness example: the stiffest cable never bent)."""
    segments, segment, force, dt = 6, 0.1, 0.5, 1.0 / 600.0
    model, tip = _rod_cantilever(k_bend, kd_bend, segments, segment, force)
    system = RigidSystem(model)
    s0, s1 = model.state(), model.state()
    wrench = np.zeros((model.body_count, 6), np.float32)
    wrench[tip, 2] = -force
    z0 = float(s0.body_q.numpy()[tip][2])
    seconds = 0.3 + 6.0 * kd_bend / k_bend
    loop = stepping(lambda a, b: system.step(a, b, None, dt, 10), s0, s1)
    for _ in range(int(seconds / dt)):
        loop.s0.body_f.assign(wrench)
        loop.run()
    s0 = loop.s0
    lever = (segments - 0.5) * segment - segment * np.arange(1, segments)  # x_F − x_j
    closed = force * np.sum(lever**2) + k_bend * (segments - 1) * force / 1.0e6
    measured = (z0 - float(s0.body_q.numpy()[tip][2])) * k_bend
    record_property("rod_chain_relative_error", measured / closed - 1)
    print(f"rod chain k={k_bend} kd={kd_bend}: delta*k {measured:.5f}, closed form {closed:.5f}")
    assert measured == pytest.approx(closed, rel=ROD_CHAIN_RTOL)


ROD_TWIST_PROFILE_ATOL = (
    2.0e-4  # [rad] vs the uniform profile (tip 0.5 rad): the links' inertia, float32 (measured 3e-5)
)


def test_rod_twisted_by_its_driven_end_twists_uniformly(record_property):
    """Both ends of a straight rod are massless; the tip is driven by writing its pose each step (as
    Newton's cable examples drive it), twisting at 2 rad/s about the rod axis. With damping
    proportional to stiffness (kd/ke = 4 s, far above the links' inertia) and the tip's motion in the
    dampers, each interior joint obeys (ke + kd d/dt)(φ_i − φ_i+1) = 0 from a uniform start, so the
    twist stays uniform at all times: θ_i = i/(n − 1) θ_tip (the oracle, not a settled state). Read
    from the step start instead, the tip's motion was a jump the dampers never saw: the last joint
    took it and relaxed at ke/kd (Newton's cable_torsion_material_mapping: 8.7° RMS off linear)."""
    segments, segment, k_twist, dt, rate, seconds = 6, 0.1, 50.0, 1.0 / 600.0, 2.0, 0.25
    bodies, model = _straight_rod(
        segments,
        segment,
        [0, -1],
        bend_stiffness=4.0 * k_twist,
        bend_damping=16.0 * k_twist,
        twist_stiffness=k_twist,
        twist_damping=4.0 * k_twist,
    )
    system = RigidSystem(model)
    s0, s1 = model.state(), model.state()
    rest = s0.body_q.numpy().astype(np.float64)
    tip = bodies[-1]
    steps = int(round(seconds / dt))
    for n in range(steps + 1):  # the first step holds still: it has no last step to measure motion from
        q = s0.body_q.numpy()
        q[tip, 3:] = _qmul(_qexp(np.array([rate * n * dt, 0.0, 0.0])), rest[tip, 3:])
        s0.body_q.assign(q)
        system.step(s0, s1, None, dt, 10)
        s0, s1 = s1, s0
    q = s0.body_q.numpy().astype(np.float64)
    twist = np.array([_qlog(_qmul(q[k, 3:], _qinv(rest[k, 3:])))[0] for k in bodies])
    uniform = np.linspace(0.0, rate * steps * dt, segments)
    error = float(np.abs(twist - uniform).max())
    record_property("rod_twist_profile_error_rad", error)
    print(f"rod twist: {np.round(twist, 5)}, uniform {np.round(uniform, 5)}, max error {error:.2e} rad")
    assert error < ROD_TWIST_PROFILE_ATOL


# ------------------------------------------------------------------ scenes: Dahl friction on a rod

DAHL_K, DAHL_EPS_MAX, DAHL_TAU = 10.0, 0.3, 0.05  # [N·m/rad], σ_max = 3 N·m, [rad]
DAHL_TORQUE, DAHL_PERIOD = 5.0, 10.0  # [N·m] peak of τ(t) = τ_max sin²(π t / T), [s]


def _dahl_cantilever(dahl: bool):
    """A 1 kg, 0.5 m segment on a ROD joint to the world along x, no gravity, bend stiffness DAHL_K,
    with (or without) Newton's vbd:dahl_eps_max / vbd:dahl_tau on the joint."""
    import newton_vbd  # noqa: PLC0415

    mass, length = 1.0, 0.5
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    newton_vbd.SolverVBD.register_custom_attributes(b)
    tangent_x = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), 0.5 * np.pi)
    body = b.add_link(
        xform=wp.transform(wp.vec3(0.5 * length, 0.0, 1.0), wp.quat_identity()),
        mass=mass,
        inertia=wp.mat33(*(mass / 12.0 * np.diag([1e-4, length**2, length**2])).flatten()),
    )
    joint = b.add_joint_rod(
        -1,
        body,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), tangent_x),
        child_xform=wp.transform(wp.vec3(-0.5 * length, 0.0, 0.0), tangent_x),
        stretch_stiffness=1.0e6,
        bend_stiffness=DAHL_K,
        bend_damping=0.1,  # its torque lags the quasi-static loop by ~kd φ̇ ≈ 0.01 N·m
    )
    b.add_articulation([joint])
    model = b.finalize("cpu")
    if dahl:
        model.vbd.dahl_eps_max.fill_(DAHL_EPS_MAX)
        model.vbd.dahl_tau.fill_(DAHL_TAU)
    return model


def _dahl_quasi_static(times):
    """Float64 oracle: the bend angle φ(t) with τ(t) = k φ + σ, σ following dσ/dφ = (σ_max − s σ)/τ_D
    along φ's own path (fine steps, each solved for φ by Newton's method kept inside a bisection
    bracket: k φ + σ(φ) increases with φ, so the root is unique; the same angles as 60 bisections
    to 2e-15 rad, in a twentieth of their time)."""
    sigma_max, phi, sigma, out = DAHL_K * DAHL_EPS_MAX, 0.0, 0.0, []
    fine = np.linspace(0.0, times[-1], 200 * len(times) + 1)

    def stress(p):
        """σ after moving from φ to p, and dσ/dp (≥ 0)."""
        d = p - phi
        if d == 0.0:
            return sigma, 0.0
        target = math.copysign(sigma_max, d)
        decay = math.exp(-abs(d) / DAHL_TAU)
        return target - (target - sigma) * decay, abs(target - sigma) * decay / DAHL_TAU

    for t in fine.tolist():
        torque = DAHL_TORQUE * math.sin(math.pi * min(t, DAHL_PERIOD) / DAHL_PERIOD) ** 2
        lo, hi, p = -2.0, 2.0, phi
        for _ in range(60):  # from the last angle; a Newton step leaving [lo, hi] is a bisection
            s, ds = stress(p)
            residual = DAHL_K * p + s - torque
            if residual == 0.0:
                break
            lo, hi = (p, hi) if residual < 0.0 else (lo, p)
            step = p - residual / (DAHL_K + ds)
            step = step if lo < step < hi else 0.5 * (lo + hi)
            if step == p:
                break
            p = step
        sigma, phi = stress(p)[0], p
        out.append(phi)
    return np.interp(times, fine, out)


@pytest.mark.parametrize("dahl", [True, False])
def test_rod_dahl_friction_follows_the_quasi_static_loop(dahl, record_property):
    """A slow bending torque cycle (up to 5 N·m and back to 0 over 10 s, then 2 s at 0) on a Dahl
    rod: the angle follows the float64 quasi-static loop of k φ + σ_Dahl(φ) = τ, with its
    permanent set at the end; without Dahl it returns to 0 (φ = τ/k)."""
    model = _dahl_cantilever(dahl)
    system = RigidSystem(model)
    dt, times, angles = 1.0 / 120.0, [], []
    loop = stepping(lambda a, b: system.step(a, b, None, dt, 10), model.state(), model.state())
    for step in range(int(round((DAHL_PERIOD + 2.0) / dt))):
        t = (step + 1) * dt
        torque = DAHL_TORQUE * np.sin(np.pi * min(t, DAHL_PERIOD) / DAHL_PERIOD) ** 2
        loop.s0.body_f.assign(np.array([[0.0, 0.0, 0.0, 0.0, -torque, 0.0]], np.float32))  # tips the free end up
        loop.run()
        q = loop.s0.body_q.numpy()[0].astype(np.float64)
        times.append(t)
        angles.append(-2.0 * np.arctan2(q[4], q[6]))
    times, angles = np.array(times), np.array(angles)
    expected = (
        _dahl_quasi_static(times)
        if dahl
        else DAHL_TORQUE * np.sin(np.pi * np.minimum(times, DAHL_PERIOD) / DAHL_PERIOD) ** 2 / DAHL_K
    )
    error = np.abs(angles - expected).max()
    peak, final = angles.max(), angles[-1]
    record_property("dahl_max_error_rad", float(error))
    print(
        f"Dahl {dahl}: peak {peak:.4f} rad, final {final:.4f} rad (oracle {expected[-1]:.4f}), max |error| {error:.2e}"
    )
    assert error < 0.01 * peak  # measured 0.3 % (Dahl), 0.4 % (elastic: the damper and the inertia)
    if dahl:
        assert final > 0.1 * peak  # a permanent set ...
        assert peak < 0.9 * DAHL_TORQUE / DAHL_K  # ... and friction took part of the load
    else:
        assert abs(final) < 1e-3 * peak
