"""Host side of the joints: validate a Newton model's joints and upload the modeled ones.

Every :class:`newton.JointType` is either modeled (:mod:`newton_vbd.rigid.joints`) or rejected
with a ``ValueError`` that says what to do:

* FIXED, BALL, REVOLUTE, PRISMATIC, DISTANCE, ROD: modeled; D6: any mix of free linear axes
  (orthogonal) and free angular axes (orthogonal, 0 … 3 of them).
* FREE: nothing to model (a free body).
* Limits, drives and passive springs (:mod:`newton_vbd.rigid.joint_axes`) on every PRISMATIC,
  REVOLUTE and D6 DOF (a D6's 2–3 free angular axes by Newton's successive-axis coordinates); set
  on a BALL or FREE DOF they are rejected rather than silently ignored. ROD joints read
  ``joint_target_ke/kd`` as their material instead.
* ``Control.joint_f`` on every DOF but FIXED's (:func:`newton_vbd.rigid.joint_axes.joint_force_wrenches`).
* Not modeled, and not rejected: ``joint_friction``, ``joint_armature``, effort and velocity limits.
* ``joint_enabled``: every modeled joint is uploaded; the kernels read the model's array each step,
  so a joint switched off at run time exerts nothing (:func:`newton_vbd.rigid.joints.joint_block`).
* A world joint locking all rotation takes its relative rotation in ``model.body_q`` as rest
  (:func:`_welded_at_rest`), as Newton's SolverVBD does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from newton import MAXVAL, JointTargetMode, JointType, Model

from .joint_axes import AXIS_EULER, AXIS_HINGE, AXIS_LINEAR
from .joints import JOINT_BALL, JOINT_DISTANCE, JOINT_FIXED, JOINT_GENERIC, JOINT_REVOLUTE, JOINT_ROD, JointData

_KINDS = {
    int(JointType.BALL): JOINT_BALL,
    int(JointType.REVOLUTE): JOINT_REVOLUTE,
    int(JointType.FIXED): JOINT_FIXED,
    int(JointType.PRISMATIC): JOINT_GENERIC,
    int(JointType.D6): JOINT_GENERIC,
    int(JointType.DISTANCE): JOINT_DISTANCE,
    int(JointType.ROD): JOINT_ROD,
}
_DRIVEN = (int(JointTargetMode.POSITION), int(JointTargetMode.VELOCITY), int(JointTargetMode.POSITION_VELOCITY))
_ORTHOGONAL = 1.0e-4  # |cos| between D6 axes below which they count as orthogonal (float32 authoring)


def _name(t: int) -> str:
    return JointType(t).name if t in set(int(v) for v in JointType) else str(t)


class _ModelJoints:
    """NumPy views of the model's joint arrays, read once."""

    def __init__(self, model: Model):
        n = model.joint_count
        self.count = n
        self.labels = list(getattr(model, "joint_label", [])) or [""] * n
        read = (lambda a: a.numpy()) if n else (lambda a: np.zeros(0))
        self.type = read(model.joint_type).astype(np.int64)
        self.parent, self.child = read(model.joint_parent), read(model.joint_child)
        self.enabled = read(model.joint_enabled)
        self.dof_dim = model.joint_dof_dim.numpy() if n else np.zeros((0, 2), np.int32)
        self.q_start, self.qd_start = read(model.joint_q_start), read(model.joint_qd_start)
        dofs = model.joint_dof_count
        dof = (lambda a: a.numpy()) if dofs else (lambda a: np.zeros(0))
        self.axis = model.joint_axis.numpy().astype(np.float64) if dofs else np.zeros((0, 3))
        self.lower, self.upper = dof(model.joint_limit_lower), dof(model.joint_limit_upper)
        self.limit_ke, self.limit_kd = dof(model.joint_limit_ke), dof(model.joint_limit_kd)
        self.mode = dof(model.joint_target_mode).astype(np.int64)
        self.rest_q = model.joint_rest_q.numpy() if model.joint_coord_count else np.zeros(0)
        self.joint_q = model.joint_q.numpy() if model.joint_coord_count else np.zeros(0)
        self.target_ke, self.target_kd = dof(model.joint_target_ke), dof(model.joint_target_kd)
        self.stiffness, self.damping = dof(model.joint_stiffness), dof(model.joint_damping)

    def where(self, j: int) -> str:
        return f"{_name(int(self.type[j]))} joint {j} {self.labels[j]!r}"

    def has_limit(self, dof: int) -> bool:
        return self.limit_ke[dof] > 0.0 and (self.lower[dof] > -MAXVAL or self.upper[dof] < MAXVAL)

    def has_drive(self, dof: int) -> bool:
        return int(self.mode[dof]) in _DRIVEN and (self.target_ke[dof] > 0.0 or self.target_kd[dof] > 0.0)

    def has_passive(self, dof: int) -> bool:
        return self.stiffness[dof] > 0.0 or self.damping[dof] > 0.0

    def acts(self, dof: int) -> bool:
        """A limit, drive or passive spring is set on ``dof``."""
        return self.has_limit(dof) or self.has_drive(dof) or self.has_passive(dof)


def _unit_axes(mj: _ModelJoints, j: int, first: int, count: int) -> np.ndarray:
    """The ``count`` joint axes from DOF ``first``, normalized; raises unless finite, nonzero, orthogonal."""
    axes = mj.axis[first : first + count].copy()
    for i, a in enumerate(axes):
        norm = np.linalg.norm(a)
        if not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"{mj.where(j)} has a zero or non-finite axis {a.tolist()}")
        axes[i] = a / norm
    gram = np.abs(axes @ axes.T - np.eye(count))
    if count > 1 and gram.max() > _ORTHOGONAL:
        raise ValueError(
            f"{mj.where(j)} has non-orthogonal axes {axes.tolist()}; newton_vbd models "
            "orthogonal D6 axes only: author them orthogonal"
        )
    return axes


def _perpendicular(a: np.ndarray) -> np.ndarray:
    b = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
    return b / np.linalg.norm(b)


def _hinge_row(a: np.ndarray) -> tuple:
    return a, _perpendicular(a), AXIS_HINGE, np.zeros(3)


def _euler_rows(ang: np.ndarray) -> list[tuple]:
    """The AXIS_EULER rows of a D6's 2 or 3 orthonormal angular axes (the basis and weights of
    :mod:`newton_vbd.rigid.joint_axes`; its ``euler_basis`` is the device twin)."""
    a0, a1 = ang[0], ang[1]
    eye = np.eye(3)
    if len(ang) == 2:  # b = (a₀, a₀ × a₁, −a₁): q₀ = x₀, q₁ = −x₂
        b1 = np.cross(a0, a1)
        return [(a0, b1, AXIS_EULER, eye[0]), (a0, b1, AXIS_EULER, -eye[2])]
    sigma = 1.0 if np.dot(np.cross(a0, a1), ang[2]) >= 0.0 else -1.0  # left-handed triples: q₂ = −x₂
    return [(a0, a1, AXIS_EULER, eye[0]), (a0, a1, AXIS_EULER, eye[1]), (a0, a1, AXIS_EULER, sigma * eye[2])]


@dataclass
class _Joint:
    """One modeled joint's device fields."""

    kind: int
    axis: np.ndarray  # REVOLUTE hinge
    lin_free: int
    lin_axes: np.ndarray  # (3, 3) rows
    ang_free: int
    ang_axes: np.ndarray
    distance: tuple[float, float]
    rod: np.ndarray  # (2, 6): ke, kd of (shear x, shear y, stretch z, bend x, bend y, twist z)
    rod_rest: np.ndarray
    # (local dof, axis row: (dir, perp, joint_axes.AXIS_*, Euler weight w) or None where not a row)
    modeled_dofs: list[tuple[int, tuple | None]]


def _dahl_parameters(model: Model, mj: _ModelJoints, keep: list[int]) -> list[tuple[float, float]]:
    """(ε_max, τ) of each kept joint: Newton's ``vbd:dahl_eps_max`` / ``vbd:dahl_tau`` on ROD joints
    where both are authored > 0 (Dahl friction on; see :mod:`newton_vbd.rigid.joints`), else (0, 0)."""
    vbd = getattr(model, "vbd", None)
    arrays = [getattr(vbd, name, None) for name in ("dahl_eps_max", "dahl_tau")]
    if any(a is None or len(a) != mj.count for a in arrays):
        return [(0.0, 0.0)] * len(keep)
    eps_max, tau = (np.asarray(a.numpy(), dtype=np.float64) for a in arrays)
    for name, values in (("dahl_eps_max", eps_max), ("dahl_tau", tau)):
        bad = np.flatnonzero(~np.isfinite(values) | (values < 0.0))
        if bad.size:
            raise ValueError(
                f"model.vbd.{name}[{bad[0]}] = {float(values[bad[0]])!r} (joint {mj.labels[bad[0]]!r}): Dahl friction "
                "parameters must be finite and >= 0 (0: no friction)"
            )
    rod = int(JointType.ROD)
    return [
        (float(eps_max[j]), float(tau[j]))
        if int(mj.type[j]) == rod and eps_max[j] > 0.0 and tau[j] > 0.0
        else (0.0, 0.0)
        for j in keep
    ]


def _describe(mj: _ModelJoints, j: int) -> _Joint:
    """The device fields of joint ``j`` (modeled type), validated."""
    t, (n_lin, n_ang), start = int(mj.type[j]), (int(x) for x in mj.dof_dim[j]), int(mj.qd_start[j])
    zero = np.zeros((3, 3))
    joint = _Joint(
        _KINDS[t],
        np.zeros(3),
        0,
        zero.copy(),
        0,
        zero.copy(),
        (-1.0, -1.0),
        np.zeros((2, 6)),
        np.array([0.0, 0.0, 0.0, 1.0]),
        [],
    )
    expected = {int(JointType.REVOLUTE): (0, 1), int(JointType.PRISMATIC): (1, 0), int(JointType.ROD): (3, 3)}.get(t)
    if expected is not None and (n_lin, n_ang) != expected:
        raise ValueError(
            f"{mj.where(j)} has dof_dim {(n_lin, n_ang)}, expected {expected}; "
            f"add it with ModelBuilder.add_joint_{_name(t).lower()}"
        )
    if t == int(JointType.REVOLUTE):
        joint.axis = _unit_axes(mj, j, start, 1)[0]
        joint.modeled_dofs = [(0, _hinge_row(joint.axis))]
    elif t in (int(JointType.PRISMATIC), int(JointType.D6)):
        lin = _unit_axes(mj, j, start, n_lin) if n_lin else np.zeros((0, 3))
        ang = _unit_axes(mj, j, start + n_lin, n_ang) if n_ang else np.zeros((0, 3))
        joint.lin_free, joint.ang_free = n_lin, n_ang
        joint.lin_axes[:n_lin], joint.ang_axes[:n_ang] = lin, ang
        zero = np.zeros(3)
        joint.modeled_dofs = [(i, (lin[i], zero, AXIS_LINEAR, zero)) for i in range(n_lin)]
        if n_ang == 1:
            joint.modeled_dofs.append((n_lin, _hinge_row(ang[0])))
        elif n_ang > 1:
            joint.modeled_dofs += [(n_lin + k, row) for k, row in enumerate(_euler_rows(ang))]
    elif t == int(JointType.ROD):
        joint.rod = np.stack([mj.target_ke[start : start + 6], mj.target_kd[start : start + 6]])
        rest = mj.rest_q[int(mj.q_start[j]) + 3 : int(mj.q_start[j]) + 7].astype(np.float64)
        joint.rod_rest = rest / np.linalg.norm(rest)
        joint.modeled_dofs = [(i, None) for i in range(6)]  # the material, used above
    elif t == int(JointType.DISTANCE):
        joint.distance = (float(mj.lower[start]), float(mj.upper[start]))
        joint.modeled_dofs = [(0, None)]  # the distance bounds: its "limit", used above
    return joint


def dof_rows(model: Model):
    """``rows(j)``: joint j's DOF axis rows (dir, perp, ``joint_axes.AXIS_*``, Euler weight) in DOF order,
    for PRISMATIC, REVOLUTE and D6 joints (the coordinates :mod:`newton_vbd.rigid.mimic` reads)."""
    mj = _ModelJoints(model)
    return lambda j: [row for _, row in sorted(_describe(mj, j).modeled_dofs, key=lambda item: item[0])]


def _check_unmodeled_dofs(mj: _ModelJoints, j: int, modeled: set[int]) -> None:
    """Raise if a DOF that newton_vbd cannot limit or drive has a limit or a drive set."""
    start, end = int(mj.qd_start[j]), int(mj.qd_start[j + 1])
    for dof in range(start, end):
        if dof - start in modeled:
            continue
        if mj.acts(dof):
            raise ValueError(
                f"{mj.where(j)} has a limit, drive or passive spring on DOF {dof - start}; newton_vbd models them "
                "on PRISMATIC, REVOLUTE and D6 DOFs only (not on BALL or FREE joints): "
                "remove them (joint_limit_ke = 0, JointTargetMode.NONE, joint_stiffness = joint_damping = 0), "
                "use one of those joints, or simulate the model with newton.solvers.SolverVBD"
            )


def _validate_types(mj: _ModelJoints) -> None:
    for j in range(mj.count):
        t = int(mj.type[j])
        if t not in _KINDS and t != int(JointType.FREE):
            raise ValueError(
                f"{mj.where(j)} has an unknown joint type {t}; newton_vbd models "
                f"{', '.join(_name(k) for k in _KINDS)} and FREE joints"
            )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions, rows broadcast."""
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, -1, keepdims=True)], -1)


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.concatenate([-q[..., :3], q[..., 3:]], -1)


_REST_WELD_ANGLE = 1.0e-5  # [rad] rest mismatches below this are float32 authoring rounding: X_c kept bit for bit


def _welded_at_rest(model: Model, mj: _ModelJoints, keep: list[int], described: list[_Joint]) -> np.ndarray:
    """joint_X_c of the kept joints, with the child anchor of every world joint that locks all
    rotation (FIXED, PRISMATIC, D6 without free angular axes) turned so that its rotation in
    ``model.body_q`` is the rest: Newton's SolverVBD takes ``model.body_q`` as a joint's structural
    rest pose, so a weld authored between frames that do not coincide (a FIXED world joint on a rod's
    end, whose capsule lies along x while the world frame's z is up) holds that relative rotation
    instead of turning the body by it: X_c ← X_c · (q_p⁻¹ q_c)⁻¹ at rest. Joints between two bodies
    keep their authored frames (the model's absolute convention, which tests/test_joints.py's
    oracles use)."""
    X_c = model.joint_X_c.numpy()[keep].astype(np.float64) if mj.count else np.zeros((0, 7))
    if not len(keep):
        return X_c
    body_q = model.body_q.numpy().astype(np.float64)
    X_p = model.joint_X_p.numpy()[keep].astype(np.float64)
    for k, (j, joint) in enumerate(zip(keep, described)):
        if joint.kind not in (JOINT_FIXED, JOINT_GENERIC) or joint.ang_free != 0 or mj.parent[j] >= 0:
            continue
        q_p = X_p[k, 3:]
        q_c = _quat_mul(body_q[mj.child[j], 3:], X_c[k, 3:])
        rest = _quat_mul(_quat_conj(q_p), q_c)
        rest /= np.linalg.norm(rest)
        if 2.0 * np.arccos(min(1.0, abs(rest[3]))) > _REST_WELD_ANGLE:
            X_c[k, 3:] = _quat_mul(X_c[k, 3:], _quat_conj(rest))
    return X_c


@dataclass(frozen=True)
class JointSet:
    """Host side of the joints: validated, uploaded, with the coloring edges they impose."""

    data: JointData
    count: int
    edges: np.ndarray  # (k, 2) int32: joints whose both ends are solved bodies
    axis_count: int
    axis_joint: wp.array  # [axis_count] int32: the (kept) joint of each limit/drive axis
    dahl: bool = False  # some ROD joint has Dahl friction (its stress is advanced at each step end)

    @classmethod
    def from_model(
        cls,
        model: Model,
        body_solved: np.ndarray,
        dual: bool = False,
        stabilization: float = 0.0,
        damping: tuple[float, float] = (0.0, 0.0),
    ) -> JointSet:
        """Validate ``model``'s joints and upload the ones that act on a solved (dynamic) body.

        Raises:
            ValueError: an unknown joint type, a joint on one body, a malformed joint (wrong
                dof_dim, zero or non-orthogonal axes), or a limit/drive newton_vbd cannot model.
        """
        mj = _ModelJoints(model)
        _validate_types(mj)
        keep, described = [], []
        for j in range(mj.count):
            t = int(mj.type[j])
            if t not in _KINDS:
                continue
            if mj.parent[j] == mj.child[j]:
                raise ValueError(f"joint {j} {mj.labels[j]!r} connects body {mj.child[j]} to itself; remove it")
            joint = _describe(mj, j)
            _check_unmodeled_dofs(mj, j, {dof for dof, _ in joint.modeled_dofs})
            if t == int(JointType.DISTANCE) and max(joint.distance) < 0.0:
                continue  # no bound: no constraint
            if any(b >= 0 and bool(body_solved[b]) for b in (mj.parent[j], mj.child[j])):
                keep.append(j)
                described.append(joint)
        for j in range(mj.count):  # FREE joints and disabled ones: nothing to drive either
            if int(mj.type[j]) == int(JointType.FREE) and mj.enabled[j]:
                _check_unmodeled_dofs(mj, j, set())
        return cls._upload(model, mj, keep, described, body_solved, dual, stabilization, damping)

    @classmethod
    def _upload(cls, model, mj, keep, described, body_solved, dual, stabilization, damping) -> JointSet:
        device = model.device
        keep = np.array(keep, dtype=np.int64)

        def upload(values, dtype, shape=()):
            values = np.asarray(values, dtype=np.float32 if dtype not in (wp.int32,) else np.int32)
            return wp.array(
                values.reshape((len(values),) + shape) if len(values) else np.zeros((0,) + shape),
                dtype=dtype,
                device=device,
            )

        data = JointData()
        data.parent = upload(mj.parent[keep], wp.int32)
        data.child = upload(mj.child[keep], wp.int32)
        data.kind = upload([d.kind for d in described], wp.int32)
        transforms = (lambda a: a.numpy()[keep]) if mj.count else (lambda a: np.zeros((0, 7)))
        data.X_p = upload(transforms(model.joint_X_p), wp.transform, (7,))
        data.X_c = upload(_welded_at_rest(model, mj, keep, described), wp.transform, (7,))
        data.axis = upload([d.axis for d in described], wp.vec3, (3,))
        data.lin_free = upload([d.lin_free for d in described], wp.int32)
        data.lin_axes = upload([d.lin_axes for d in described], wp.mat33, (3, 3))
        data.ang_free = upload([d.ang_free for d in described], wp.int32)
        data.ang_axes = upload([d.ang_axes for d in described], wp.mat33, (3, 3))
        data.distance = upload([d.distance for d in described], wp.vec2, (2,))
        data.rod_ke = upload([d.rod[0] for d in described], wp.spatial_vector, (6,))
        data.rod_kd = upload([d.rod[1] for d in described], wp.spatial_vector, (6,))
        data.rod_rest = upload([d.rod_rest for d in described], wp.quat, (4,))
        data.rod_start = wp.zeros(len(keep), dtype=wp.spatial_vector, device=device)
        dahl = _dahl_parameters(model, mj, keep)
        data.dahl = upload(dahl, wp.vec2, (2,))
        data.dahl_stress = wp.zeros(len(keep), dtype=wp.vec3, device=device)
        data.dahl_last = wp.zeros(len(keep), dtype=wp.vec3, device=device)
        data.dahl_tangent = wp.zeros(len(keep), dtype=wp.vec3, device=device)
        data.model_joint = wp.array(np.array(keep, np.int32), dtype=wp.int32, device=device)
        data.enabled = (
            model.joint_enabled if mj.count else wp.zeros(1, dtype=wp.bool, device=device)
        )  # the model's array: joint_enabled assigned at run time switches a joint off and on
        data.stiffness_linear = wp.zeros(len(keep), dtype=wp.mat33, device=device)
        data.stiffness_angular = wp.zeros(len(keep), dtype=wp.mat33, device=device)
        data.dual = int(dual)
        data.stabilization = float(stabilization)
        data.growth = wp.zeros(len(keep), dtype=wp.vec2, device=device)
        data.damping = wp.vec2(float(damping[0]), float(damping[1]))
        data.damper_start_lin = wp.zeros(len(keep), dtype=wp.vec3, device=device)
        data.damper_start_ang = wp.zeros(len(keep), dtype=wp.vec3, device=device)
        for name in ("lambda_lin", "lambda_ang", "residual0_lin", "residual0_ang", "bias_lin", "bias_ang"):
            setattr(data, name, wp.zeros(len(keep), dtype=wp.vec3, device=device))
        cls._upload_body_lists(data, model, mj, keep, body_solved)
        axis_joint = cls._upload_axes(data, mj, keep, described, device)
        edges = [
            (mj.parent[j], mj.child[j])
            for j in keep
            if mj.parent[j] >= 0 and body_solved[mj.parent[j]] and body_solved[mj.child[j]]
        ]
        return cls(
            data=data,
            count=len(keep),
            edges=np.array(edges, np.int32).reshape(-1, 2),
            axis_count=len(axis_joint),
            axis_joint=wp.array(np.array(axis_joint, np.int32), dtype=wp.int32, device=device),
            dahl=any(eps > 0.0 for eps, _ in dahl),
        )

    @staticmethod
    def _upload_body_lists(data, model, mj, keep, body_solved) -> None:
        """Per-body CSR of (joint, side) for the solved ends."""
        ends = [
            (b, 2 * k + side)
            for k, j in enumerate(keep)
            for side, b in enumerate((mj.parent[j], mj.child[j]))
            if b >= 0 and body_solved[b]
        ]
        counts = np.zeros(model.body_count + 1, np.int32)
        for b, _ in ends:
            counts[b + 1] += 1
        entries = np.array([e for _, e in sorted(ends, key=lambda item: item[0])], np.int32)
        data.body_offsets = wp.array(np.cumsum(counts).astype(np.int32), dtype=wp.int32, device=model.device)
        data.body_entries = wp.array(entries, dtype=wp.int32, device=model.device)

    @staticmethod
    def _upload_axes(data, mj, keep, described, device) -> list[int]:
        """The limit/drive axes of the kept joints (CSR by joint); returns each axis's joint."""
        rows, offsets = [], [0]
        for k, (j, joint) in enumerate(zip(keep, described)):
            if joint.kind not in (JOINT_DISTANCE, JOINT_ROD):
                for local, row in joint.modeled_dofs:
                    dof = int(mj.qd_start[j]) + local
                    if mj.acts(dof):
                        rows.append((k, dof, int(mj.q_start[j]) + local, *row))
            offsets.append(len(rows))
        n = len(rows)
        dofs = np.array([r[1] for r in rows], np.int64)

        def per_dof(values):
            return values[dofs] if n else np.zeros(0)

        drive = np.isin(per_dof(mj.mode), _DRIVEN) if n else np.zeros(0, bool)
        limit = np.array([mj.has_limit(d) for d in dofs], bool)
        data.axis_offsets = wp.array(np.array(offsets, np.int32), dtype=wp.int32, device=device)
        data.axis_dir = wp.array(np.array([r[3] for r in rows]).reshape(n, 3), dtype=wp.vec3, device=device)
        data.axis_perp = wp.array(np.array([r[4] for r in rows]).reshape(n, 3), dtype=wp.vec3, device=device)
        data.axis_angular = wp.array(np.array([r[5] for r in rows], np.int32), dtype=wp.int32, device=device)
        data.axis_euler = wp.array(np.array([r[6] for r in rows]).reshape(n, 3), dtype=wp.vec3, device=device)
        lim = np.stack(
            [per_dof(mj.lower), per_dof(mj.upper), per_dof(mj.limit_ke) * limit, per_dof(mj.limit_kd) * limit], axis=-1
        ).reshape(n, 4)
        data.axis_limit = wp.array(lim, dtype=wp.vec4, device=device)
        data.axis_mode = wp.array(np.where(drive, per_dof(mj.mode), 0).astype(np.int32), dtype=wp.int32, device=device)
        gains = np.stack([per_dof(mj.target_ke), per_dof(mj.target_kd)], axis=-1).reshape(n, 2)
        data.axis_gain = wp.array(gains, dtype=wp.vec2, device=device)
        data.axis_q_index = wp.array(np.array([r[2] for r in rows], np.int32), dtype=wp.int32, device=device)
        data.axis_qd_index = wp.array(dofs.astype(np.int32), dtype=wp.int32, device=device)
        rest = mj.rest_q[np.array([r[2] for r in rows], np.int64)] if n else np.zeros(0)
        passive = np.stack([per_dof(mj.stiffness), per_dof(mj.damping), rest], axis=-1).reshape(n, 3)
        data.axis_passive = wp.array(passive, dtype=wp.vec3, device=device)
        # hinge rows unwrap their coordinate nearest the last step's (Newton's joint_q winding), from joint_q
        rest_q = mj.joint_q[np.array([r[2] for r in rows], np.int64)] if n else np.zeros(0)
        data.axis_rest = wp.array(np.asarray(rest_q, np.float32), dtype=float, device=device)
        data.axis_start = wp.clone(data.axis_rest)
        data.axis_lambda = wp.zeros(n, dtype=float, device=device)
        data.axis_compliance = wp.zeros(n, dtype=float, device=device)
        data.axis_target = wp.zeros(n, dtype=wp.vec2, device=device)
        return [r[0] for r in rows]
