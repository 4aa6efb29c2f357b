"""Joint-owned mimics (``ModelBuilder.set_joint_mimic``): a joint's coordinates follow another's.

A follower joint F mimics a reference joint R (both PRISMATIC, REVOLUTE or D6 with the same DOF
counts) by ``q_F,i = c₀ + c₁ q_R,i`` on every DOF i (``model.joint_mimic_joint`` /
``joint_mimic_coeffs``). Newton's SolverVBD projects the relation after each iteration (an
XPBD-style correction, not an energy). Here each DOF row is one more potential of the bodies at
the two joints' ends,

    E_m = ½ K C² + λ C,   C = s_F − c₀ − c₁ s_R,

with s the joint coordinates of :mod:`newton_vbd.rigid.joint_axes` (``axis_coordinate``: the
linear coordinate along the rail, the hinge angle in (−π, π], a D6's successive-axis angles), so
every local solve still decreases the step's objective. Its block on a body b is
−(K C + λ) ∂C/∂b and the Gauss–Newton K ∂C/∂b ∂C/∂bᵀ, ∂C/∂b = ∂s_F/∂b − c₁ ∂s_R/∂b (a body can be
an end of both joints). K is the joints' capped stiffness (:mod:`newton_vbd.rigid.joints`): the
uncapped k (``RigidConfig.joint_linear_stiffness`` for a linear follower DOF,
``joint_angular_stiffness`` for an angular one) in series with κ/(h² W), W = Σ_b ∂C/∂bᵀ M_b⁻¹ ∂C/∂b
the inverse effective mass of the row at the step start (κ = ``joint_stiffness_cap``). The
multiplier λ starts each step at 0 and takes λ ← λ + K C after every sweep (augmented Lagrangian
within the step; not carried across steps, so nothing winds up), so the sweeps drive C to 0
rather than to the penalty's C₀/(1 + κ), and the converged step is the inertia-weighted
projection onto the relation (``tests/test_mimic.py``). The follower's and the reference's solved
bodies are colored apart.

Hinge coordinates keep their turns as the joints' axes do (:func:`newton_vbd.rigid.joint_axes.unwind`):
each is unwound nearest its step-start value, itself unwound nearest the last step's, from
``joint_q`` at construction and after ``reset``. A row acts while both its joints are enabled: ``model.joint_enabled``
is read every step, as Newton's projection reads it. Not modeled: Newton's deprecated sparse mimic
constraints (``model.constraint_mimic_*``; they raise in
:func:`newton_vbd.newton_compat.check_scene`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp
from newton import JointType, Model

from .joint_axes import AXIS_HINGE, AXIS_LINEAR, axis_coordinate, unwind
from .joints import scalar_block
from .math import body_com_world, world_inertia

wp.set_module_options({"enable_backward": False})

_SUPPORTED = (int(JointType.PRISMATIC), int(JointType.REVOLUTE), int(JointType.D6))


@wp.struct
class MimicData:
    """One row per follower DOF; the joint fields are indexed 2 r (follower) and 2 r + 1 (reference)."""

    parent: wp.array[wp.int32]  # −1: the world
    child: wp.array[wp.int32]
    X_p: wp.array[wp.transform]
    X_c: wp.array[wp.transform]
    axis_dir: wp.array[wp.vec3]  # the DOF's axis row (joint_axes.axis_coordinate)
    axis_perp: wp.array[wp.vec3]
    axis_angular: wp.array[wp.int32]
    axis_euler: wp.array[wp.vec3]
    coeffs: wp.array[wp.vec2]  # c₀ [m or rad], c₁
    k: wp.array[float]  # uncapped stiffness [N/m or N·m/rad]
    stiffness: wp.array[float]  # K of this step
    multiplier: wp.array[float]  # λ of this step [N or N·m]
    start: wp.array[float]  # per joint field: its coordinate at the step start (hinges: the winding reference)
    rest: wp.array[float]  # per joint field: its joint_q at construction (the winding after reset)
    world: wp.array[wp.int32]  # per row: the follower joint's world
    joint: wp.array[wp.int32]  # per joint field: its model joint
    enabled: wp.array[wp.bool]  # the model's joint_enabled, read each step: a row acts while both joints are on
    body_offsets: wp.array[wp.int32]  # CSR, body_count + 1
    body_entries: wp.array[wp.int32]  # rows


@wp.func
def _coordinate(i: int, b: int, data: MimicData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    """(s, ∂s/∂c_b, ∂s/∂θ_b) of joint field ``i``'s DOF; zero derivatives where b is not an end."""
    parent = data.parent[i]
    child = data.child[i]
    X_parent = wp.transform_identity()
    c_p = wp.vec3(0.0)
    if parent >= 0:
        X_parent = body_q[parent]
        c_p = body_com_world(X_parent, body_com[parent])
    X_child = body_q[child]
    side = int(1)
    if b == parent:
        side = 0
    s, j_lin, j_ang = axis_coordinate(
        side,
        X_parent * data.X_p[i],
        X_child * data.X_c[i],
        c_p,
        body_com_world(X_child, body_com[child]),
        data.axis_dir[i],
        data.axis_perp[i],
        data.axis_angular[i],
        data.axis_euler[i],
    )
    if data.axis_angular[i] == AXIS_HINGE:
        s = unwind(s, data.start[i])
    if b != parent and b != child:
        return s, wp.vec3(0.0), wp.vec3(0.0)
    return s, j_lin, j_ang


@wp.func
def mimic_jacobian(r: int, b: int, data: MimicData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    """(C, ∂C/∂c_b, ∂C/∂θ_b) of row ``r``."""
    s_f, l_f, a_f = _coordinate(2 * r, b, data, body_q, body_com)
    s_r, l_r, a_r = _coordinate(2 * r + 1, b, data, body_q, body_com)
    c = data.coeffs[r]
    return s_f - c[0] - c[1] * s_r, l_f - c[1] * l_r, a_f - c[1] * a_r


@wp.func
def mimic_block(r: int, b: int, data: MimicData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]):
    """(f, τ, A, B, C) of row ``r`` on body ``b`` (module docstring)."""
    C, j_lin, j_ang = mimic_jacobian(r, b, data, body_q, body_com)
    K = data.stiffness[r]
    return scalar_block(j_lin, j_ang, K * C + data.multiplier[r], K)


@wp.kernel
def mimic_stiffness(
    # Model:
    data: MimicData,
    body_mass: wp.array[float],
    body_inv_inertia: wp.array[wp.mat33],
    body_com: wp.array[wp.vec3],
    body_solved: wp.array[wp.int32],
    stiffness_cap: float,
    # State in:
    body_q: wp.array[wp.transform],
    dt: float,
):
    """K of every row for this step, from the step-start poses ``body_q`` (module docstring)."""
    r = wp.tid()
    for i in range(2 * r, 2 * r + 2):  # the winding: each hinge nearest its last step-start value
        s, j_lin, j_ang = _coordinate(i, -1, data, body_q, body_com)
        data.start[i] = s
    W = float(0.0)
    for e in range(4):
        b = data.child[2 * r + e // 2]
        if e % 2 == 0:
            b = data.parent[2 * r + e // 2]
        seen = False  # a body at two ends counts once, with its combined derivative
        for o in range(e):
            other = data.child[2 * r + o // 2]
            if o % 2 == 0:
                other = data.parent[2 * r + o // 2]
            if other == b:
                seen = True
        if b >= 0 and not seen:
            if body_solved[b] != 0:
                C, j_lin, j_ang = mimic_jacobian(r, b, data, body_q, body_com)
                inv_inertia = world_inertia(wp.transform_get_rotation(body_q[b]), body_inv_inertia[b])
                W += wp.dot(j_lin, j_lin) / body_mass[b] + wp.dot(j_ang, inv_inertia * j_ang)
    k = data.k[r]
    data.stiffness[r] = 1.0 / (1.0 / k + dt * dt / stiffness_cap * W)
    if not (data.enabled[data.joint[2 * r]] and data.enabled[data.joint[2 * r + 1]]):
        data.stiffness[r] = 0.0  # switched off: no force, no Hessian, its multiplier stays 0
    data.multiplier[r] = 0.0


@wp.kernel
def update_mimic_multipliers(
    # Model:
    data: MimicData,
    body_com: wp.array[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
):
    """λ ← λ + K C after a sweep (module docstring)."""
    r = wp.tid()
    C, j_lin, j_ang = mimic_jacobian(r, -1, data, body_q, body_com)
    data.multiplier[r] = data.multiplier[r] + data.stiffness[r] * C


@wp.kernel
def reset_mimic_winding(
    # Model:
    data: MimicData,
    world_mask: wp.array[wp.bool],
    world_count: int,
):
    """Rows of the selected worlds unwind their hinges from ``joint_q`` at construction again."""
    r = wp.tid()
    if world_mask:
        w = data.world[r]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    data.start[2 * r] = data.rest[2 * r]
    data.start[2 * r + 1] = data.rest[2 * r + 1]


@dataclass(frozen=True)
class MimicSet:
    """Host side: the model's supported mimics with a solved body, uploaded, and their coloring edges."""

    data: MimicData
    count: int  # rows
    edges: np.ndarray  # (k, 2) int32: solved bodies a row couples

    @classmethod
    def from_model(
        cls, model: Model, body_solved: np.ndarray, describe, linear_stiffness: float, angular_stiffness: float
    ) -> MimicSet:
        """``describe(j)``: joint j's DOF axis rows (``joint_model.dof_rows``). Followers or references
        that are not PRISMATIC, REVOLUTE or D6 are ignored with a warning, as Newton's SolverVBD does."""
        n = model.joint_count
        mimic = model.joint_mimic_joint.numpy() if n else np.zeros(0, np.int32)
        coeffs = model.joint_mimic_coeffs.numpy() if n else np.zeros((0, 2))
        types = model.joint_type.numpy() if n else np.zeros(0)
        parent = model.joint_parent.numpy() if n else np.zeros(0)
        child = model.joint_child.numpy() if n else np.zeros(0)
        X_p = model.joint_X_p.numpy() if n else np.zeros((0, 7))
        X_c = model.joint_X_c.numpy() if n else np.zeros((0, 7))
        q_start = model.joint_q_start.numpy() if n else np.zeros(1, np.int32)
        joint_q = model.joint_q.numpy() if model.joint_coord_count else np.zeros(0)
        joint_world = model.joint_world.numpy() if n else np.zeros(0, np.int32)
        fields, row_coeffs, row_k, row_world, edges, ends_of = [], [], [], [], set(), []
        unsupported = []
        for f, ref in enumerate(mimic):
            if ref < 0:
                continue
            if int(types[f]) not in _SUPPORTED or int(types[ref]) not in _SUPPORTED:
                unsupported.append(f)
                continue
            ends = [int(b) for b in (parent[f], child[f], parent[ref], child[ref]) if b >= 0 and body_solved[b]]
            if not ends:
                continue
            rows_f, rows_r = describe(f), describe(ref)
            if len(rows_f) != len(rows_r):
                raise ValueError(
                    f"model.joint_mimic_joint[{f}] = {ref}: joint {f} has {len(rows_f)} DOFs, its reference "
                    f"{len(rows_r)}; a mimic needs matching DOF counts (ModelBuilder.set_joint_mimic checks this)"
                )
            for i, (row_f, row_r) in enumerate(zip(rows_f, rows_r)):
                for j, row in ((f, row_f), (ref, row_r)):
                    fields.append((parent[j], child[j], X_p[j], X_c[j], *row, joint_q[q_start[j] + i], j))
                row_coeffs.append(coeffs[f])
                row_world.append(joint_world[f])
                row_k.append(linear_stiffness if row_f[2] == AXIS_LINEAR else angular_stiffness)
                ends_of.append(sorted(set(ends)))
            edges.update((a, b) for a in ends for b in ends if a < b)
        if unsupported:
            warnings.warn(
                f"newton_vbd.SolverVBD ignores joint mimics unless both joints are PRISMATIC, REVOLUTE or D6; "
                f"unsupported follower joints: {unsupported[:10]}",
                UserWarning,
                stacklevel=4,
            )
        return cls._upload(model, fields, row_coeffs, row_k, row_world, ends_of, edges)

    @classmethod
    def _upload(cls, model, fields, row_coeffs, row_k, row_world, ends_of, edges) -> MimicSet:
        device, rows = model.device, len(row_coeffs)

        def upload(values, dtype, width=0):
            shape = (len(values), width) if width else (len(values),)
            array = np.asarray(values, np.int32 if dtype == wp.int32 else np.float32).reshape(shape)
            return wp.array(array, dtype=dtype, device=device)

        data = MimicData()
        data.parent = upload([f[0] for f in fields], wp.int32)
        data.child = upload([f[1] for f in fields], wp.int32)
        data.X_p = upload([f[2] for f in fields], wp.transform, 7)
        data.X_c = upload([f[3] for f in fields], wp.transform, 7)
        data.axis_dir = upload([f[4] for f in fields], wp.vec3, 3)
        data.axis_perp = upload([f[5] for f in fields], wp.vec3, 3)
        data.axis_angular = upload([f[6] for f in fields], wp.int32)
        data.axis_euler = upload([f[7] for f in fields], wp.vec3, 3)
        data.coeffs = upload(row_coeffs, wp.vec2, 2)
        data.k = upload(row_k, float)
        data.stiffness = wp.zeros(rows, dtype=float, device=device)
        data.multiplier = wp.zeros(rows, dtype=float, device=device)
        data.rest = upload([f[8] for f in fields], float)
        data.start = wp.clone(data.rest)
        data.world = upload(row_world, wp.int32)
        data.joint = upload([f[9] for f in fields], wp.int32)
        data.enabled = model.joint_enabled if model.joint_count else wp.zeros(1, dtype=wp.bool, device=device)
        counts = np.zeros(model.body_count + 1, np.int32)
        entries = sorted((b, r) for r, ends in enumerate(ends_of) for b in ends)
        for b, _ in entries:
            counts[b + 1] += 1
        data.body_offsets = wp.array(np.cumsum(counts).astype(np.int32), dtype=wp.int32, device=device)
        data.body_entries = upload([r for _, r in entries], wp.int32)
        return cls(data=data, count=rows, edges=np.array(sorted(edges), np.int32).reshape(-1, 2))
