"""Joints as stiff elastic potentials between bodies (paper Sec. 6.2, Fig. 23).

A joint j with parent body P (or the world) and child body C has world anchor frames
F_p = X_P · joint_X_p and F_c = X_C · joint_X_c, which coincide when the joint is satisfied.
Its potential, with the stiffnesses of :class:`newton_vbd.config.RigidConfig`:

    E_lin = ½ k_lin ‖o_c − o_p‖²                          (o: frame origins; every kind)
    E_ang = ½ k_ang ‖R_c a − R_p a‖²                      REVOLUTE, a = joint_axis (joint frame)
    E_ang = ¼ k_ang Σ_i ‖R_c e_i − R_p e_i‖²              FIXED, e_i the frame axes

(R: rotations of F_c, F_p), so E_ang ≈ ½ k_ang ‖φ_⊥‖² for REVOLUTE and ½ k_ang ‖φ‖² for FIXED
at a small relative rotation φ; BALL has E_lin only.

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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from newton import JointType, Model

from .math import body_com_world, point_block, world_inertia

wp.set_module_options({"enable_backward": False})

JOINT_BALL, JOINT_REVOLUTE, JOINT_FIXED = 0, 1, 2
_KINDS = {int(JointType.BALL): JOINT_BALL, int(JointType.REVOLUTE): JOINT_REVOLUTE, int(JointType.FIXED): JOINT_FIXED}
SUPPORTED_JOINTS = ("FIXED", "BALL", "REVOLUTE", "FREE")


@wp.struct
class JointData:
    """The modeled joints (FIXED, BALL, REVOLUTE with a dynamic end) and each body's CSR list of them."""

    parent: wp.array[wp.int32]  # −1: the world
    child: wp.array[wp.int32]
    kind: wp.array[wp.int32]  # JOINT_BALL / JOINT_REVOLUTE / JOINT_FIXED
    X_p: wp.array[wp.transform]  # anchor frame in the parent's body frame (world if parent = −1)
    X_c: wp.array[wp.transform]  # anchor frame in the child's body frame
    axis: wp.array[wp.vec3]  # unit hinge axis in the joint frame (REVOLUTE)
    stiffness_linear: wp.array[wp.mat33]  # K_lin of this step, world [N/m]
    stiffness_angular: wp.array[wp.mat33]  # K_ang of this step, world [N·m/rad]
    body_offsets: wp.array[wp.int32]  # CSR, body_count + 1
    body_entries: wp.array[wp.int32]  # joint * 2 + side (0: parent, 1: child)


@dataclass(frozen=True)
class JointSet:
    """Host side of the joints: validated, uploaded, with the coloring edges they impose."""

    data: JointData
    count: int
    edges: np.ndarray  # (k, 2) int32: joints whose both ends are solved bodies

    @classmethod
    def from_model(cls, model: Model, body_solved: np.ndarray) -> JointSet:
        """Validate ``model``'s joints and upload the ones that act on a solved (dynamic) body.

        Raises:
            ValueError: a joint type other than FIXED, BALL, REVOLUTE or FREE, or a malformed
                REVOLUTE joint (not exactly one angular axis, or a zero axis).
        """
        n = model.joint_count
        types = model.joint_type.numpy() if n else np.zeros(0, np.int32)
        labels = list(getattr(model, "joint_label", [])) or [""] * n
        for j, t in enumerate(types):
            if int(t) not in _KINDS and int(t) != int(JointType.FREE):
                name = JointType(int(t)).name if int(t) in set(JointType) else str(int(t))
                raise ValueError(
                    f"joint {j} {labels[j]!r} is a {name} joint; newton_vbd models {', '.join(SUPPORTED_JOINTS)} "
                    f"joints only: rebuild it as FIXED, BALL or REVOLUTE (or a FREE body), "
                    f"or simulate the model with newton.solvers.SolverVBD"
                )
        parent = model.joint_parent.numpy() if n else np.zeros(0, np.int32)
        child = model.joint_child.numpy() if n else np.zeros(0, np.int32)
        enabled = model.joint_enabled.numpy() if n else np.zeros(0, bool)
        keep = []
        for j in range(n):
            if int(types[j]) not in _KINDS or not enabled[j]:
                continue
            if parent[j] == child[j]:
                raise ValueError(f"joint {j} {labels[j]!r} connects body {child[j]} to itself; remove it")
            solved = [b >= 0 and bool(body_solved[b]) for b in (parent[j], child[j])]
            if any(solved):
                keep.append(j)
        keep = np.array(keep, dtype=np.int64)
        axes = cls._hinge_axes(model, keep, types, labels)

        def gather(array, dtype):
            values = array.numpy()[keep] if len(keep) else np.zeros((0,) + array.shape[1:], array.numpy().dtype)
            return wp.array(values, dtype=dtype, device=model.device)

        data = JointData()
        data.parent = wp.array(parent[keep].astype(np.int32), dtype=wp.int32, device=model.device)
        data.child = wp.array(child[keep].astype(np.int32), dtype=wp.int32, device=model.device)
        kinds = np.array([_KINDS[int(types[j])] for j in keep], np.int32)
        data.kind = wp.array(kinds, dtype=wp.int32, device=model.device)
        if n:
            data.X_p = gather(model.joint_X_p, wp.transform)
            data.X_c = gather(model.joint_X_c, wp.transform)
        else:
            data.X_p = wp.zeros(0, dtype=wp.transform, device=model.device)
            data.X_c = wp.zeros(0, dtype=wp.transform, device=model.device)
        data.axis = wp.array(axes, dtype=wp.vec3, device=model.device)
        data.stiffness_linear = wp.zeros(len(keep), dtype=wp.mat33, device=model.device)
        data.stiffness_angular = wp.zeros(len(keep), dtype=wp.mat33, device=model.device)

        # Per-body CSR of (joint, side) for the solved ends.
        ends = [(b, 2 * k + side) for k, j in enumerate(keep) for side, b in enumerate((parent[j], child[j]))
                if b >= 0 and body_solved[b]]
        counts = np.zeros(model.body_count + 1, np.int32)
        for b, _ in ends:
            counts[b + 1] += 1
        offsets = np.cumsum(counts).astype(np.int32)
        entries = np.array([e for _, e in sorted(ends, key=lambda item: item[0])], np.int32)
        data.body_offsets = wp.array(offsets, dtype=wp.int32, device=model.device)
        data.body_entries = wp.array(entries, dtype=wp.int32, device=model.device)

        edges = [(parent[j], child[j]) for j in keep
                 if parent[j] >= 0 and body_solved[parent[j]] and body_solved[child[j]]]
        return cls(data=data, count=len(keep), edges=np.array(edges, np.int32).reshape(-1, 2))

    @staticmethod
    def _hinge_axes(model: Model, keep: np.ndarray, types: np.ndarray, labels: list[str]) -> np.ndarray:
        axes = np.zeros((len(keep), 3), np.float32)
        if not len(keep):
            return axes
        qd_start = model.joint_qd_start.numpy()
        dof_dim = model.joint_dof_dim.numpy()
        joint_axis = model.joint_axis.numpy()
        for k, j in enumerate(keep):
            if int(types[j]) != int(JointType.REVOLUTE):
                continue
            if tuple(dof_dim[j]) != (0, 1):
                raise ValueError(
                    f"REVOLUTE joint {j} {labels[j]!r} has dof_dim {tuple(dof_dim[j])}, expected (0, 1); "
                    "add it with ModelBuilder.add_joint_revolute"
                )
            axis = joint_axis[qd_start[j]].astype(np.float64)
            norm = np.linalg.norm(axis)
            if not np.isfinite(norm) or norm < 1e-9:
                raise ValueError(f"REVOLUTE joint {j} {labels[j]!r} has a zero or non-finite axis {axis.tolist()}")
            axes[k] = axis / norm
        return axes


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
    # State in:
    body_q: wp.array[wp.transform],
    dt: float,
):
    """K_lin and K_ang of every joint for this step (module docstring), into ``joints``."""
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
    joints.stiffness_linear[j] = _series_stiffness(linear_stiffness, W_lin, inv_cap)
    joints.stiffness_angular[j] = _series_stiffness(angular_stiffness, W_ang, inv_cap)


@wp.func
def _hinge(r_self: wp.vec3, r_other: wp.vec3, K: wp.mat33):
    """Torque and Hessian aligning the unit vector r_self with r_other, off the r_self axis."""
    P = wp.identity(n=3, dtype=float) - wp.outer(r_self, r_self)
    K_perp = P * K * P
    return K_perp * wp.cross(r_self, r_other), K_perp


@wp.func
def joint_block(
    entry: int,
    joints: JointData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
):
    """(f, τ, A, B, C) of joint ``entry >> 1`` on its parent (side 0) or child (side 1)."""
    j = entry >> 1
    side = entry & 1
    parent = joints.parent[j]
    child = joints.child[j]
    X_parent = wp.transform_identity()
    if parent >= 0:
        X_parent = body_q[parent]
    X_child = body_q[child]
    F_p = X_parent * joints.X_p[j]
    F_c = X_child * joints.X_c[j]
    o_p = wp.transform_get_translation(F_p)
    o_c = wp.transform_get_translation(F_c)
    q_p = wp.transform_get_rotation(F_p)
    q_c = wp.transform_get_rotation(F_c)
    K_lin = joints.stiffness_linear[j]
    K_ang = joints.stiffness_angular[j]

    # Linear part at this side's anchor: the force pulls it toward the other anchor.
    pull = K_lin * (o_c - o_p)
    if side == 0:
        f, tau, A, B, C = point_block(o_p - body_com_world(X_parent, body_com[parent]), pull, K_lin)
    else:
        f, tau, A, B, C = point_block(o_c - body_com_world(X_child, body_com[child]), -pull, K_lin)

    kind = joints.kind[j]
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
    return f, tau, A, B, C
