"""Float64 reference of a rigid step on hard joints with drives: the gradient oracle of
:mod:`newton_vbd.adjoint.rigid` (issue 31, item 7).

The same converged step as the solver's (its KKT point, :mod:`newton_vbd.adjoint.rigid`'s
docstring), re-implemented in NumPy float64 and solved by Newton's method to round-off: the
inertial targets of :func:`~newton_vbd.rigid.bodies.predict_bodies`, the drives' and passive
springs' energies of :mod:`newton_vbd.rigid.joint_axes`, the joints' locked rows C − αC₀. Every
derivative is a central difference of these functions (coordinates s(x), locked rows ρ(x), the
Newton Jacobian), not the adjoint's closed forms: the two meet only through the physics.
:class:`RigidRollout` runs steps from the solver's joint description (frames and axes as uploaded)
with the parameters passed to it, so a finite difference of any of them is a rollout away.
"""

from __future__ import annotations

import math

import numpy as np

GYRO_ITERATIONS = 8
EPS_TANGENT = 1.0e-6  # [m, rad] central differences of s(x), ρ(x) and the Newton Jacobian
NEWTON_TOLERANCE = 1.0e-12  # [m, rad] the last Newton step (central differences floor it near 1e-13)
JOINT_BALL, JOINT_REVOLUTE, JOINT_FIXED, JOINT_GENERIC = 0, 1, 2, 3
AXIS_LINEAR, AXIS_HINGE = 0, 1
MODE_POSITION, MODE_VELOCITY, MODE_POSITION_VELOCITY = 1, 2, 3  # checked against newton.JointTargetMode below


# ---------------------------------------------------------------- rotations (x, y, z, w)


def cross(a, b):
    """a × b of 3-vectors (np.cross is ~10× slower on one pair, and this reference calls it a lot)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def qmul(a, b):
    ax, ay, az, aw = (float(v) for v in a)
    bx, by, bz, bw = (float(v) for v in b)
    return np.array(
        [
            aw * bx + bw * ax + ay * bz - az * by,
            aw * by + bw * ay + az * bx - ax * bz,
            aw * bz + bw * az + ax * by - ay * bx,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def qconj(q):
    return np.array([-q[0], -q[1], -q[2], q[3]])


def qmat(q):
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def qexp(theta):
    angle = np.linalg.norm(theta)
    if angle < 1e-12:
        q = np.concatenate([0.5 * theta, [1.0]])
        return q / np.linalg.norm(q)
    return np.concatenate([np.sin(0.5 * angle) * theta / angle, [np.cos(0.5 * angle)]])


def qlog(q):
    v, w = q[:3], q[3]
    if w < 0.0:
        v, w = -v, -w
    s = np.linalg.norm(v)
    if s < 1e-15:
        return 2.0 * v
    return v * (2.0 * np.arctan2(s, w) / s)


def tmul(A, B):
    """Transforms (p, q) as 7-vectors: A ∘ B."""
    return np.concatenate([A[:3] + qmat(A[3:]) @ B[:3], qmul(A[3:], B[3:])])


def moved(X, com, d):
    """Pose X (7) moved by the tangent d = (Δc, δθ): the COM shifts, q ← exp(δθ) q."""
    q = qmul(qexp(d[3:]), X[3:])
    c = X[:3] + qmat(X[3:]) @ com + d[:3]
    return np.concatenate([c - qmat(q) @ com, q])


# ---------------------------------------------------------------- the scene


class RigidScene:
    """The solver's bodies and joints as float64 NumPy (host reads of ``solver.rigid``, once)."""

    def __init__(self, solver, contacts=None):
        import newton

        assert (MODE_POSITION, MODE_VELOCITY, MODE_POSITION_VELOCITY) == (
            int(newton.JointTargetMode.POSITION),
            int(newton.JointTargetMode.VELOCITY),
            int(newton.JointTargetMode.POSITION_VELOCITY),
        )
        rigid, model = solver.rigid, solver.model
        f64 = lambda a: a.numpy().astype(np.float64)  # noqa: E731
        self.com = f64(model.body_com)
        self.world = model.body_world.numpy()
        self.nb = model.body_count
        self.solved = rigid.bodies.solved.numpy() != 0  # the others move with their velocity
        self.alpha = float(rigid.joints.data.stabilization)
        d = rigid.joints.data
        self.nj = rigid.joints.count
        if self.nj:
            self.parent, self.child, self.kind = d.parent.numpy(), d.child.numpy(), d.kind.numpy()
            self.X_p, self.X_c = f64(d.X_p), f64(d.X_c)
            self.axis, self.lin_free, self.lin_axes = f64(d.axis), d.lin_free.numpy(), f64(d.lin_axes)
            self.ang_free, self.ang_axes = d.ang_free.numpy(), f64(d.ang_axes)
            self.axis_offsets = d.axis_offsets.numpy()
        self.na = rigid.joints.axis_count
        if self.na:
            self.axis_joint = rigid.joints.axis_joint.numpy()
            self.axis_dir, self.axis_perp = f64(d.axis_dir), f64(d.axis_perp)
            self.axis_angular, self.axis_mode = d.axis_angular.numpy(), d.axis_mode.numpy()
            self.axis_q_index, self.axis_qd_index = d.axis_q_index.numpy(), d.axis_qd_index.numpy()
            self.axis_passive = f64(d.axis_passive)
            self.axis_limit = f64(d.axis_limit)
            self.axis_rest = f64(d.axis_rest)
        self.joint_type = model.joint_type.numpy()
        self.joint_parent, self.joint_child = model.joint_parent.numpy(), model.joint_child.numpy()
        self.joint_X_p, self.joint_X_c = f64(model.joint_X_p), f64(model.joint_X_c)
        self.joint_qd_start, self.joint_dof_dim = model.joint_qd_start.numpy(), model.joint_dof_dim.numpy()
        self.joint_axis = f64(model.joint_axis)
        # The rigid contacts of the solver's last step (its set, points, normals, materials held; the
        # step-start quantities are recomputed from each step's start).
        self.friction_epsilon = float(rigid.friction_epsilon)
        c = rigid.contacts
        body = c.body.numpy() if rigid.contact_capacity else np.zeros((0, 2), np.int32)
        live = np.flatnonzero((body[:, 0] >= 0) | (body[:, 1] >= 0)) if len(body) else np.zeros(0, int)
        self.contact_body = body[live]
        self.contact = (
            {
                name: f64(getattr(c, name))[live]
                for name in ("point0", "point1", "anchor0", "anchor1", "normal", "margin", "material")
            }
            if len(live)
            else {}
        )
        # The shapes of each contact (``contacts``: the Newton Contacts the steps took), so the
        # materials follow the parameters' shape_ke / shape_kd / shape_mu; without: as the solver had them.
        self.contact_shapes = None
        if contacts is not None and len(live):
            self.contact_shapes = np.stack(
                [contacts.rigid_contact_shape0.numpy()[live], contacts.rigid_contact_shape1.numpy()[live]], axis=1
            )
        self.default_ke = float(solver.config.rigid.contact_stiffness)


def default_params(solver, control=None) -> dict:
    """The parameters of a step as float64 copies: the model's and ``control``'s (None: the model's targets)."""
    model = solver.model
    f64 = lambda a: a.numpy().astype(np.float64)  # noqa: E731
    target_q = getattr(control, "joint_target_q", None)
    target_qd = getattr(control, "joint_target_qd", None)
    joint_f = getattr(control, "joint_f", None)
    return {
        "mass": f64(model.body_mass),
        "inertia": f64(model.body_inertia),
        "gravity": f64(model.gravity),
        "ke": f64(model.joint_target_ke),
        "kd": f64(model.joint_target_kd),
        "target_q": f64(target_q if target_q is not None else model.joint_target_q),
        "target_qd": f64(target_qd if target_qd is not None else model.joint_target_qd),
        "joint_f": f64(joint_f) if joint_f is not None else np.zeros(model.joint_dof_count),
        "shape_ke": f64(model.shape_material_ke),
        "shape_kd": f64(model.shape_material_kd),
        "shape_mu": f64(model.shape_material_mu),
    }


# ---------------------------------------------------------------- the step's pieces


def _frames(S: RigidScene, j: int, X: np.ndarray):
    """(F_p, F_c, c_p, c_c) of kept joint j at body poses X (nb, 7)."""
    p = S.parent[j]
    Xp = X[p] if p >= 0 else np.array([0, 0, 0, 0, 0, 0, 1.0])
    F_p = tmul(Xp, S.X_p[j])
    c_p = Xp[:3] + qmat(Xp[3:]) @ S.com[p] if p >= 0 else F_p[:3]
    Xc = X[S.child[j]]
    return F_p, tmul(Xc, S.X_c[j]), c_p, Xc[:3] + qmat(Xc[3:]) @ S.com[S.child[j]]


def _ang_mode(S, j):
    if S.kind[j] == JOINT_GENERIC:
        return int(S.ang_free[j])
    return {JOINT_FIXED: 0, JOINT_REVOLUTE: 1}.get(int(S.kind[j]), 3)


def _locked(S, j, X):
    """The forward's locked residuals (C_lin, C_ang) of joint j (world)."""
    F_p, F_c, _, _ = _frames(S, j, X)
    Rp, Rc = qmat(F_p[3:]), qmat(F_c[3:])
    d = F_c[:3] - F_p[:3]
    if S.kind[j] == JOINT_GENERIC:
        u = Rp @ S.lin_axes[j][: S.lin_free[j]].T
        d = d - u @ (u.T @ d)
    mode = _ang_mode(S, j)
    if mode == 0:
        return d, 0.5 * sum(cross(Rp[:, i], Rc[:, i]) for i in range(3))
    if mode == 1:
        a = S.ang_axes[j][0] if S.kind[j] == JOINT_GENERIC else S.axis[j]
        return d, cross(Rp @ a, Rc @ a)
    return d, np.zeros(3)


def _perpendicular(a):
    e = np.array([0.0, 1.0, 0.0]) if abs(a[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    b = cross(a, e)
    return b / np.linalg.norm(b)


def _locked_axes(axes, free):
    """The orthonormal complement (joint frame) of a joint's ``free`` axes (rows of ``axes``)."""
    if free == 0:
        return list(np.eye(3))
    if free == 1:
        b1 = _perpendicular(axes[0])
        return [b1, cross(axes[0], b1)]
    if free == 2:
        b = cross(axes[0], axes[1])
        return [b / np.linalg.norm(b)]
    return []


def constraint_rows(S: RigidScene, X: np.ndarray, C0: list, joints=None) -> np.ndarray:
    """ρ(x): every joint's independent locked rows of C − αC₀ (6 slots a joint, unused ones NaN);
    ``joints``: only those (the other slots NaN)."""
    rho = np.full(6 * S.nj, np.nan)
    for j in range(S.nj) if joints is None else joints:
        F_p, _, _, _ = _frames(S, j, X)
        Rp = qmat(F_p[3:])
        C_lin, C_ang = _locked(S, j, X)
        e_lin = C_lin - S.alpha * C0[j][0]
        e_ang = C_ang - S.alpha * C0[j][1]
        if S.kind[j] == JOINT_GENERIC:
            for i, w in enumerate(_locked_axes(S.lin_axes[j], S.lin_free[j])):
                rho[6 * j + S.lin_free[j] + i] = (Rp @ w) @ e_lin
        else:
            rho[6 * j : 6 * j + 3] = e_lin
        mode = _ang_mode(S, j)
        if mode == 0:
            rho[6 * j + 3 : 6 * j + 6] = e_ang
        elif mode == 1:
            a = S.ang_axes[j][0] if S.kind[j] == JOINT_GENERIC else S.axis[j]
            b1, b2 = _locked_axes(a[None, :], 1)
            rho[6 * j + 4] = (Rp @ b1) @ e_ang
            rho[6 * j + 5] = (Rp @ b2) @ e_ang
    return rho


def _wrap_to(angle, reference):
    return angle + 2 * np.pi * np.round((reference - angle) / (2 * np.pi))


def axis_coordinate(S: RigidScene, a: int, X: np.ndarray, reference: float) -> float:
    j = S.axis_joint[a]
    F_p, F_c, _, _ = _frames(S, j, X)
    Rp, Rc = qmat(F_p[3:]), qmat(F_c[3:])
    u = Rp @ S.axis_dir[a]
    if S.axis_angular[a] == AXIS_LINEAR:
        return float(u @ (F_c[:3] - F_p[:3]))
    b_p = Rp @ S.axis_perp[a]
    b_c = Rc @ S.axis_perp[a]
    s = np.arctan2(b_c @ cross(u, b_p), b_c @ b_p)
    return float(_wrap_to(s, reference))


def _drive_slope(S, a, s, start, P, dt):
    """e'(s) of axis a: passive spring and damper, limit (where it pushes), position and velocity drive."""
    dof = S.axis_qd_index[a]
    stiff, damp, rest = S.axis_passive[a]
    g = stiff * (s - rest) + damp / dt * (s - start)
    lower, upper, limit_ke, limit_kd = S.axis_limit[a]
    target = P["target_q"][S.axis_q_index[a]]
    if limit_ke > 0.0:  # the material force of a limit that pushes into its side; the target clamped
        target = min(max(target, lower), upper)
        sigma, bound = (-1.0, lower) if s - lower <= upper - s else (1.0, upper)
        force = limit_ke * (s - bound) + limit_kd / dt * (s - start)
        if sigma * force > 0.0:
            g += force
    mode = S.axis_mode[a]
    if mode in (MODE_POSITION, MODE_VELOCITY, MODE_POSITION_VELOCITY):
        if mode != MODE_VELOCITY:
            g += P["ke"][dof] * (s - target)
        g += P["kd"][dof] / dt * (s - start - dt * P["target_qd"][dof])
    return g


def _tangent_gradient(fn, X, com, nb, bodies=None):
    """∂fn/∂(tangent of every body) by central differences: (6 nb, ...) rows; only those of ``bodies``
    (None: all) are differentiated, the others are zero (fn does not read those bodies)."""
    rows = []
    zero = None
    for b in range(nb):
        if bodies is not None and b not in bodies:
            if zero is None:
                zero = np.zeros_like(np.asarray(fn(X)), dtype=np.float64)
            rows += [zero] * 6
            continue
        for i in range(6):
            d = np.zeros(6)
            d[i] = EPS_TANGENT
            Xp, Xm = X.copy(), X.copy()
            Xp[b] = moved(X[b], com[b], d)
            Xm[b] = moved(X[b], com[b], -d)
            rows.append((np.asarray(fn(Xp)) - np.asarray(fn(Xm))) / (2 * EPS_TANGENT))
    return np.array(rows)


def _point(X, b, p):
    """World point of body-frame point p on body b (p is world for b = −1)."""
    return p if b < 0 else X[b, :3] + qmat(X[b, 3:]) @ p


def _penetrations(S: RigidScene, X: np.ndarray) -> np.ndarray:
    C = S.contact
    return np.array(
        [
            C["margin"][i] - C["normal"][i] @ (_point(X, b1, C["point1"][i]) - _point(X, b0, C["point0"][i]))
            for i, (b0, b1) in enumerate(S.contact_body)
        ]
    )


def contact_materials(S: RigidScene, P) -> np.ndarray:
    """(k_e, k_d, μ) per contact: the shapes' means (k_e ≤ 0: RigidConfig.contact_stiffness), μ their
    geometric mean, as prepare_contacts averages them."""
    if S.contact_shapes is None:
        return S.contact["material"]
    s0, s1 = S.contact_shapes[:, 0], S.contact_shapes[:, 1]
    ke = np.where(P["shape_ke"] <= 0.0, S.default_ke, P["shape_ke"])
    mu = np.sqrt(np.maximum(P["shape_mu"][s0], 0.0) * np.maximum(P["shape_mu"][s1], 0.0))
    kd = np.maximum(0.5 * (P["shape_kd"][s0] + P["shape_kd"][s1]), 0.0)
    return np.stack([0.5 * (ke[s0] + ke[s1]), kd, mu], axis=1)


def contact_wrenches(S: RigidScene, X, start, dt, materials):
    """(nb, 6) contact wrenches and the Gauss–Newton blocks (6nb, 6nb) of the penalty contacts at X
    (rigid/contacts.py's model): normal force k_e d + k_d/h (d − dᵗ)⁺ at the support points, smoothed
    Coulomb friction μ k_e d f₁(‖u‖) u/‖u‖ at the anchors; ``start`` = (dᵗ, a₀ᵗ, a₁ᵗ) per contact."""
    C, nb = S.contact, S.nb
    W = np.zeros((nb, 6))
    H = np.zeros((6 * nb, 6 * nb))
    if not len(S.contact_body):
        return W, H
    eps_u = S.friction_epsilon * dt
    pen = _penetrations(S, X)
    for i, (b0, b1) in enumerate(S.contact_body):
        if pen[i] <= 0.0:
            continue
        ke, kd, mu = materials[i]
        n = C["normal"][i]
        normal, k_n = ke * pen[i], ke
        if pen[i] - start[0][i] > 0.0:
            normal += kd / dt * (pen[i] - start[0][i])
            k_n += kd / dt
        a0, a1 = _point(X, b0, C["anchor0"][i]), _point(X, b1, C["anchor1"][i])
        rel = (a1 - start[2][i]) - (a0 - start[1][i])
        u = rel - (n @ rel) * n
        y = np.linalg.norm(u)
        friction, k_f = np.zeros(3), 0.0
        if mu > 0.0 and ke * pen[i] > 0.0:
            f1_y = 1.0 / y if y >= eps_u else (2.0 - y / eps_u) / eps_u
            k_f = mu * ke * pen[i] * f1_y
            friction = -k_f * u
        for side, b, sign, point, anchor in ((0, b0, -1.0, C["point0"][i], a0), (1, b1, 1.0, C["point1"][i], a1)):
            if b < 0 or not S.solved[b]:
                continue
            c = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
            for force, at, K in (
                (sign * normal * n, _point(X, b, point), k_n * np.outer(n, n)),
                (sign * friction, anchor, k_f * (np.eye(3) - np.outer(n, n))),
            ):
                r = at - c
                W[b, :3] += force
                W[b, 3:] += cross(r, force)
                Jp = np.hstack([np.eye(3), -np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])])
                H[6 * b : 6 * b + 6, 6 * b : 6 * b + 6] += Jp.T @ K @ Jp
    return W, H


def joint_f_wrenches(S: RigidScene, X: np.ndarray, joint_f: np.ndarray) -> np.ndarray:
    """(nb, 6) world wrenches of ``Control.joint_f`` at poses X (the forward's joint_force_wrenches)."""
    import newton

    W = np.zeros((S.nb, 6))
    for j in range(len(S.joint_type)):
        t = int(S.joint_type[j])
        p, c = S.joint_parent[j], S.joint_child[j]
        Xp = X[p] if p >= 0 else np.array([0, 0, 0, 0, 0, 0, 1.0])
        F_p = tmul(Xp, S.joint_X_p[j])
        F_c = tmul(X[c], S.joint_X_c[j])
        c_p = Xp[:3] + qmat(Xp[3:]) @ S.com[p] if p >= 0 else F_p[:3]
        c_c = X[c][:3] + qmat(X[c][3:]) @ S.com[c]
        start = S.joint_qd_start[j]
        n_lin, n_ang = S.joint_dof_dim[j]

        if t == int(newton.JointType.FREE):
            f, tq = joint_f[start : start + 3], joint_f[start + 3 : start + 6]
            W[c] += np.concatenate([f, tq])
            if p >= 0:
                W[p] -= np.concatenate([f, tq + cross(c_c - c_p, f)])
            continue
        if t == int(newton.JointType.FIXED) or n_lin + n_ang == 0:
            continue
        if t == int(newton.JointType.BALL):  # a world torque on the child, its reaction on the parent
            W[c, 3:] += joint_f[start : start + 3]
            if p >= 0:
                W[p, 3:] -= joint_f[start : start + 3]
            continue
        if n_ang > 1:
            raise NotImplementedError("the reference's Control.joint_f covers D6 joints with at most one free angle")
        Rp = qmat(F_p[3:])
        force = sum(
            (
                joint_f[start + i] * Rp @ (S.joint_axis[start + i] / np.linalg.norm(S.joint_axis[start + i]))
                for i in range(n_lin)
            ),
            np.zeros(3),
        )
        torque = np.zeros(3)
        if n_ang == 1:
            a = S.joint_axis[start + n_lin]
            torque = joint_f[start + n_lin] * Rp @ (a / np.linalg.norm(a))
        o_c = F_c[:3]
        W[c] += np.concatenate([force, torque + cross(o_c - c_c, force)])
        if p >= 0:
            W[p] -= np.concatenate([force, torque + cross(o_c - c_p, force)])
    return W


def targets(S: RigidScene, X, V, body_f, P, dt):
    """(c̃, q̃) of every body (predict_bodies in float64)."""
    c_t, q_t = [], []
    g = P["gravity"]
    for b in range(S.nb):
        q = X[b, 3:]
        c = X[b, :3] + qmat(q) @ S.com[b]
        v, w = V[b, :3], V[b, 3:]
        if not S.solved[b]:  # prescribed motion (kinematic_motion)
            c_t.append(c + dt * v)
            qk = qmul(qexp(dt * w), q)
            q_t.append(qk / np.linalg.norm(qk))
            continue
        inertia = P["inertia"][b]
        I_inv = np.linalg.inv(inertia)
        world = S.world[b]
        a_ext = (g[world] if world >= 0 else g[-1]) + body_f[b, :3] / P["mass"][b]
        L = qmat(q) @ inertia @ qmat(q).T @ w
        w_free = w
        for _ in range(GYRO_ITERATIONS):
            R = qmat(qmul(qexp(dt * w_free), q))
            w_free = R @ I_inv @ R.T @ L
        q_free = qmul(qexp(dt * w_free), q)
        q_free /= np.linalg.norm(q_free)
        R = qmat(q_free)
        alpha = R @ I_inv @ R.T @ body_f[b, 3:]
        c_t.append(c + dt * v + dt * dt * a_ext)
        qt = qmul(qexp(dt * dt * alpha), q_free)
        q_t.append(qt / np.linalg.norm(qt))
    return np.array(c_t), np.array(q_t)


# ---------------------------------------------------------------- the solve


def inertia_forces(X, bodies, com, P, c_tgt, q_tgt, dt, F) -> dict:
    """The inertia rows of −∇G (6 a body: force, torque) of ``bodies`` at poses X into F, toward the
    step's targets (COM ``c_tgt``, rotation ``q_tgt``); returns each body's world COM there."""
    c = {}
    for b in bodies:
        q = X[b, 3:]
        c[b] = X[b, :3] + qmat(q) @ com[b]
        F[6 * b : 6 * b + 3] = P["mass"][b] / dt**2 * (c_tgt[b] - c[b])
        Rt = qmat(q_tgt[b])
        F[6 * b + 3 : 6 * b + 6] = -(Rt @ P["inertia"][b] @ Rt.T / dt**2) @ qlog(qmul(q, qconj(q_tgt[b])))
    return c


def step(S: RigidScene, X0, V0, P, dt, axis_reference, body_f=None, guess=None):
    """One converged step: (X, V, axis_start) at its end. X (nb, 7), V (nb, 6), float64. Newton starts the
    solved bodies from ``guess`` (nb, 7) where given (e.g. the unperturbed step's root, for a finite difference),
    else from the inertial targets: the same root (to ``NEWTON_TOLERANCE``), in fewer iterations."""
    nb, nj = S.nb, S.nj
    body_f = np.zeros((nb, 6)) if body_f is None else body_f
    wrench = body_f + joint_f_wrenches(S, X0, P["joint_f"])
    c_tgt, q_tgt = targets(S, X0, V0, wrench, P, dt)
    C0 = [_locked(S, j, X0) for j in range(nj)]
    starts = np.array([axis_coordinate(S, a, X0, axis_reference[a]) for a in range(S.na)])
    materials = contact_materials(S, P) if len(S.contact_body) else None
    contact_start = (
        np.maximum(_penetrations(S, X0), 0.0) if len(S.contact_body) else np.zeros(0),
        [_point(X0, b0, S.contact["anchor0"][i]) for i, (b0, _) in enumerate(S.contact_body)],
        [_point(X0, b1, S.contact["anchor1"][i]) for i, (_, b1) in enumerate(S.contact_body)],
    )
    rows = 6 * nb
    solved = {b for b in range(nb) if S.solved[b]}  # the unknowns: the others hold their prescribed pose
    axis_bodies = [{S.parent[S.axis_joint[a]], S.child[S.axis_joint[a]]} & solved for a in range(S.na)]

    def coordinate_gradients(X):
        return [
            _tangent_gradient(lambda Y, a=a: axis_coordinate(S, a, Y, starts[a]), X, S.com, nb, axis_bodies[a])
            for a in range(S.na)
        ]

    def body_forces(X, ds_all):
        F = np.zeros(rows)
        inertia_forces(X, solved, S.com, P, c_tgt, q_tgt, dt, F)
        for a in range(S.na):
            s = axis_coordinate(S, a, X, starts[a])
            F -= _drive_slope(S, a, s, starts[a], P, dt) * ds_all[a]
        F += contact_wrenches(S, X, contact_start, dt, materials)[0].ravel()
        return F

    def residual(X, lam, ds_all):
        """(body rows, locked rows, J): F = f − Jᵀλ and ρ at X, J = ∂ρ/∂tangent (central differences)."""
        F = body_forces(X, ds_all)
        if nj == 0:
            return F, np.zeros(0), np.zeros((rows, 0))
        rho = constraint_rows(S, X, C0)
        active = ~np.isnan(rho)
        J = np.zeros((rows, 6 * nj))
        for j in range(nj):  # joint by joint: each reads its two bodies only
            ends = {S.parent[j], S.child[j]} & solved
            J += _tangent_gradient(lambda Y, j=j: np.nan_to_num(constraint_rows(S, Y, C0, [j])), X, S.com, nb, ends)
        J = J[:, active]
        return F - J @ lam, rho[active], J

    def approximate_hessian(X, ds_all):
        """Inertia and the drives' Gauss–Newton blocks: the Newton matrix's main part (the iteration
        converges to the residual's root whatever the matrix; its neglected terms only slow it)."""
        H = np.zeros((rows, rows))
        for b in range(nb):
            if b not in solved:
                H[6 * b : 6 * b + 6, 6 * b : 6 * b + 6] = np.eye(6)
                continue
            H[6 * b : 6 * b + 3, 6 * b : 6 * b + 3] = np.eye(3) * P["mass"][b] / dt**2
            Rt = qmat(q_tgt[b])
            H[6 * b + 3 : 6 * b + 6, 6 * b + 3 : 6 * b + 6] = Rt @ P["inertia"][b] @ Rt.T / dt**2
        for a in range(S.na):
            dof = S.axis_qd_index[a]
            k = S.axis_passive[a][0] + S.axis_passive[a][1] / dt + P["ke"][dof] + P["kd"][dof] / dt
            lower, upper, limit_ke, limit_kd = S.axis_limit[a]
            s = axis_coordinate(S, a, X, starts[a])
            sigma, bound = (-1.0, lower) if s - lower <= upper - s else (1.0, upper)
            if limit_ke > 0.0 and sigma * (limit_ke * (s - bound) + limit_kd / dt * (s - starts[a])) > 0.0:
                k += limit_ke + limit_kd / dt
            H += k * np.outer(ds_all[a], ds_all[a])
        return H + contact_wrenches(S, X, contact_start, dt, materials)[1]

    X = X0.copy()
    for b in range(nb):  # start from the inertial targets (a prescribed body: its pose), or a solved body's guess
        X[b] = np.concatenate([c_tgt[b] - qmat(q_tgt[b]) @ S.com[b], q_tgt[b]])
        if guess is not None and b in solved:
            X[b] = guess[b]
    n_active = int(np.sum(~np.isnan(constraint_rows(S, X, C0)))) if nj else 0
    lam = np.zeros(n_active)
    for _ in range(200):
        ds_all = coordinate_gradients(X)
        F, rho, J = residual(X, lam, ds_all)
        if nj == 0:  # no joint rows to difference: the exact Newton matrix, by central differences
            H = -_tangent_gradient(lambda Y: body_forces(Y, coordinate_gradients(Y)), X, S.com, nb, solved).T
            for b in set(range(nb)) - solved:
                H[6 * b : 6 * b + 6, 6 * b : 6 * b + 6] = np.eye(6)
        else:
            H = approximate_hessian(X, ds_all)
        M = np.block([[H, J], [J.T, np.zeros((n_active, n_active))]])
        dz = np.linalg.solve(M, np.concatenate([F, -rho]))
        if nj == 0:  # contacts switch on and off: halve the step until the force residual decreases
            merit = np.linalg.norm(F)
            for _ in range(30):
                trial = np.array([moved(X[b], S.com[b], dz[6 * b : 6 * b + 6]) for b in range(nb)])
                if np.linalg.norm(body_forces(trial, coordinate_gradients(trial))) < merit or merit < 1e-9:
                    break
                dz = 0.5 * dz
        for b in range(nb):
            X[b] = moved(X[b], S.com[b], dz[6 * b : 6 * b + 6])
        lam = lam + dz[rows:]
        if np.abs(dz[:rows]).max() < NEWTON_TOLERANCE:
            break
    else:
        raise RuntimeError(f"the reference rigid step did not converge (last step {np.abs(dz[:rows]).max():.2e})")
    V = np.zeros((nb, 6))
    for b in range(nb):
        if b not in solved:
            V[b] = V0[b]
            continue
        c1 = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
        c0 = X0[b, :3] + qmat(X0[b, 3:]) @ S.com[b]
        V[b, :3] = (c1 - c0) / dt
        V[b, 3:] = qlog(qmul(X[b, 3:], qconj(X0[b, 3:]))) / dt
    return X, V, starts


class RigidRollout:
    """``steps`` converged steps of the scene from (X0, V0) with parameters P: the final (X, V)."""

    def __init__(self, solver, dt: float, steps: int, contacts=None):
        self.scene = RigidScene(solver, contacts)
        self.dt, self.steps = float(dt), int(steps)

    def run(self, X0, V0, P, body_f=None, guesses=None):
        """The final (X, V) and the trajectory [(X, V) per step]; ``guesses``: a trajectory (e.g. the unperturbed
        rollout's, for finite differences) whose step k's poses start step k's Newton (the ``guess`` of
        :func:`newton_vbd.reference.rigid.step`)."""
        S = self.scene
        X, V = np.asarray(X0, np.float64).copy(), np.asarray(V0, np.float64).copy()
        reference = S.axis_rest.copy() if S.na else np.zeros(0)
        trajectory = []
        for k in range(self.steps):
            guess = None if guesses is None else guesses[k][0]
            X, V, reference = step(S, X, V, P, self.dt, reference, body_f, guess)
            trajectory.append((X.copy(), V.copy()))
        return X, V, trajectory
