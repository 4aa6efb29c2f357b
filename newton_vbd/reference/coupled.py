"""Float64 reference of a coupled soft–rigid step: particles softly attached to dynamic bodies
(issue 31, items 1–2, "stage B"): the oracle a coupled adjoint is measured against.

What the solver's coupled step converges to (:mod:`newton_vbd.coupling`): the soft attachment's
energy E_a = ½ k ‖C‖² + k_d/(2h) ‖C − C₀‖² reads the particle and the anchor P = X_b p_local only
through their offset C = x_p − P (C₀ = x_pᵗ − Pᵗ at the step start), and the forward applies its
gradient g_a = k C + k_d/h (C − C₀) to the particle (−g_a) and its reaction to the body (+g_a at P,
torque (P − c_b) × g_a). So the converged step is the root of

    ∇ₓ G(x; P(X)) = 0                       (the particle step, :class:`~.problem.StepProblem`,
                                            its soft attachments anchored at the bodies' end poses)
    f_b(X) + Σ_{a on b} (g_a, (P_a − c_b) × g_a) = 0   (every solved body: the inertia rows of
                                            :func:`newton_vbd.reference.rigid.step`, plus the reactions)

over the free particles' x and every solved body's tangent (Δc, δθ), ``q = exp(δθ) q``. This module
solves it by Newton's method to round-off in float64, with a backtracking line search on the
residual: the particle block is :meth:`StepProblem.hessian` (unprojected), the bodies' columns and
the contacting particles' (friction's λ = k_c d(x) couples them) central differences of the whole
residual, the bodies' rows in the other particles' columns the attachments' (k + k_d/h)(I, [P − c]×).
It shares no arithmetic with the solver: the two meet only through the physics, so a test of the
solver's converged step against it checks the claim above.

Body–particle contacts take the same path (``contacts``: each step's :class:`BodyContacts`, as the
solver detected them): a contact on a solved body has its shape point P = X p_local carried by the
body's end pose (the step-start point Xᵗ p_local, the normal turned with Xᵗ, both held over the step),
its particle gets the contact force of :class:`~.contacts.ShapeContacts` (friction's normal force
λ = k_c d(x) at x: the converged fixed point) and the body its reaction at P.

Joints take :func:`newton_vbd.reference.rigid.step`'s rows, stacked the same way: the body rows get
the drives', springs' and limits' −e'(s) ∂s and −Jᵀλ, and the unknowns the multipliers λ of the
locked rows ρ = C − αC₀ = 0 (J = ∂ρ/∂tangent by central differences; ``Control.joint_target_q`` /
``_qd`` / ``joint_f`` and the gains are :attr:`CoupledRollout.parameters`).

Hard attachments (k = +inf) hold their free particle on the body: x_p = P(X) is no unknown, its
row of ∇ₓG (the hard attachment aside) R_p is the multiplier the solver's augmented Lagrangian
converges to, and the body takes the force −R_p at P (torque (P − c_b) × (−R_p)) in its rows. The
Newton Jacobian's body rows read the held rows of the Hessian over the free and held particles.

Scope: soft and hard attachments (a hard one holding a free particle of its own) and body–particle
contacts on dynamic bodies, free or on joints, without rigid contacts (:class:`CoupledRollout` raises
otherwise). ``tet_materials`` and the attachments' body points are parameters too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import VBDConfig
from .attachments import SoftAttachments
from .contacts import ShapeContacts, box_closest_point
from .problem import StepProblem
from .rigid import (
    EPS_TANGENT,
    RigidScene,
    _drive_slope,
    _locked,
    _tangent_gradient,
    axis_coordinate,
    constraint_rows,
    cross,
    default_params,
    inertia_forces,
    joint_f_wrenches,
    moved,
    qconj,
    qlog,
    qmat,
    qmul,
    targets,
)
from .sensitivity import _element_rows

NEWTON_TOLERANCE = 1.0e-12  # [m, rad] the last Newton step
MATERIAL_FAMILIES = ("shape_material_ke", "shape_material_kd", "shape_material_mu")
"""The rollout's parameters that are the shapes' contact materials (body–particle contacts)."""
RIGID_FAMILIES = {
    "joint_target_q": "target_q",
    "joint_target_qd": "target_qd",
    "joint_target_ke": "ke",
    "joint_target_kd": "kd",
    "joint_f": "joint_f",
}
"""The rollout's parameters that are the rigid reference's (:func:`~.rigid.default_params` keys)."""


def _np64(a, shape):
    return np.asarray(a.numpy(), dtype=np.float64).reshape(shape)


@dataclasses.dataclass(frozen=True)
class BodyContacts:
    """One step's particle–shape contacts (:class:`ShapeContacts`, particle records) and, for those on
    bodies, the point and normal in the body frame."""

    contacts: ShapeContacts
    local: np.ndarray
    """(m, 3) the shape point in its body's frame [m] (unused on static shapes)."""
    normal_local: np.ndarray
    """(m, 3) the normal in its body's frame at the step start."""

    @classmethod
    def from_solver(cls, solver, body_q_start: np.ndarray) -> BodyContacts | None:
        """The contacts of the solver's last step, which started at body poses ``body_q_start`` (nb, 7)."""
        contacts = ShapeContacts.from_solver(solver)
        if contacts is None or not contacts.count:
            return None
        data = solver.particles.contacts.data.shapes
        cap = int(data.capacity)
        count = np.minimum(data.count.numpy(), cap)
        slots = (np.arange(count.size)[:, None] * cap + np.arange(cap)[None, :])[
            np.arange(cap)[None, :] < count[:, None]
        ]
        if (contacts.corners[:, 1:] >= 0).any():
            raise ValueError("BodyContacts models particle records only, not edge or face records")
        local = _np64(data.local, (-1, 3))[slots]
        body = contacts.body
        normal_local = contacts.normal.copy()
        for m in np.flatnonzero(body >= 0):
            normal_local[m] = qmat(body_q_start[body[m], 3:]).T @ contacts.normal[m]
        return cls(contacts, local, normal_local)

    def redetected_on_boxes(self, x: np.ndarray, X: np.ndarray, half) -> BodyContacts:
        """These contacts (particle records on boxes centred on their dynamic bodies' origins) detected again
        from positions ``x`` (N, 3) and body poses ``X`` (nb, 7) (:func:`~.contacts.box_closest_point`, half
        extents ``half``): the body-frame points and normals a forward that collides before the step has."""
        c = self.contacts
        if (c.body < 0).any():
            raise ValueError("BodyContacts.redetected_on_boxes: contacts on bodies' boxes only")
        R = np.array([qmat(X[b, 3:]) for b in c.body]).reshape(-1, 3, 3)
        local = np.einsum("mji,mj->mi", R, x[c.corners[:, 0]] - X[c.body, :3])
        point, normal = box_closest_point(local, half)
        return dataclasses.replace(self, local=point, normal_local=normal)


class CoupledRollout:
    """``steps`` converged coupled steps of ``model`` from ``state`` (host reads, once), with the
    parameters of :meth:`run` so a finite difference of any of them is a rollout away.

    Args:
        solver: the :class:`newton_vbd.SolverVBD` of ``model`` (its bodies' description is read).
        state: the step-0 :class:`newton.State` (its ``body_f`` held over the rollout).
        dt: step size h [s].
        steps: K.
        contacts: ``None`` or one :class:`BodyContacts` (or ``None``) per step, as the solver detected them.
        membrane: the triangles' model (the solver's ``config.membrane``).
        control: the steps' :class:`newton.Control` (its joint targets and forces; None: the model's).
        detect: ``None`` (each step's ``contacts`` held as detected), or ``detect(k, x, X) -> BodyContacts``:
            step k's contacts from its start positions ``x`` (N, 3) and body poses ``X`` (nb, 7), a forward
            that collides before every step (e.g. :meth:`BodyContacts.redetected_on_boxes`).
    """

    def __init__(
        self,
        solver,
        state,
        dt: float,
        steps: int,
        contacts=None,
        membrane: str = VBDConfig.membrane,
        control=None,
        detect=None,
    ):
        model = solver.model
        self.dt, self.steps = float(dt), int(steps)
        self.detect = detect
        self.scene = S = RigidScene(solver)
        if len(S.contact_body):
            raise ValueError("CoupledRollout models dynamic bodies without rigid contacts")
        self.contacts = list(contacts) if contacts is not None else [None] * self.steps
        if len(self.contacts) != self.steps:
            raise ValueError(f"contacts: one BodyContacts (or None) per step, got {len(self.contacts)}")
        for c in self.contacts:
            if c is not None and ((c.contacts.body >= 0) & ~S.solved[np.maximum(c.contacts.body, 0)]).any():
                raise ValueError("contacts: static shapes and dynamic bodies are modelled, not kinematic ones")
        count = int(getattr(model, "attachment_particle_body_count", 0) or 0)
        enabled = model.attachment_particle_body_enabled.numpy().astype(bool) if count else np.zeros(0, dtype=bool)
        particle = model.attachment_particle_body_particle.numpy().astype(np.int64) if count else np.zeros(0, int)
        body = model.attachment_particle_body_body.numpy().astype(np.int64) if count else particle
        hard = np.isinf(model.attachment_particle_body_stiffness.numpy()) if count else enabled
        self.soft, self.hard = enabled & ~hard, enabled & hard
        """(count,) bool: the enabled soft and the enabled hard attachments."""
        self.particle, self.body = particle[self.soft], body[self.soft]
        self.held, self.held_body = particle[self.hard], body[self.hard]
        """The particles the hard attachments hold and their bodies."""
        self.base = StepProblem.from_model(model, state, dt, membrane=membrane)
        if not S.solved[self.held_body].all():
            raise ValueError("CoupledRollout models hard attachments to dynamic bodies only")
        if (~self.base.free[self.held]).any() or len(np.unique(self.held)) < len(self.held):
            raise ValueError("CoupledRollout models hard attachments that each hold a free particle of their own")
        self._rows = _element_rows(model)
        self.rigid_params = default_params(solver, control)
        self.body_f = (
            _np64(state.body_f, (model.body_count, 6)).copy()
            if state.body_f is not None
            else np.zeros((model.body_count, 6))
        )
        """(nb, 6) ``state.body_f`` (force, torque at the COM [N, N·m], world), held over the rollout."""
        nb = model.body_count
        self.parameters = {
            "particle_q": self.base.x_prev.copy(),
            "particle_qd": self.base.v.copy(),
            "body_q": _np64(state.body_q, (nb, 7)).copy(),
            "body_qd": _np64(state.body_qd, (nb, 6)).copy(),
            "attachment_particle_body_stiffness": (
                _np64(model.attachment_particle_body_stiffness, (count,)).copy() if count else np.zeros(0)
            ),
            "attachment_particle_body_damping": (
                _np64(model.attachment_particle_body_damping, (count,)).copy() if count else np.zeros(0)
            ),
            "attachment_particle_body_body_point": (
                _np64(model.attachment_particle_body_body_point, (count, 3)).copy() if count else np.zeros((0, 3))
            ),
            "tet_materials": _np64(model.tet_materials, (model.tet_count, 3)).copy(),
        }
        for name, key in RIGID_FAMILIES.items():  # the joints' drives (Control's targets, the model's gains)
            self.parameters[name] = self.rigid_params[key].copy()
        # The shapes' contact materials: each contact's pair material recombined from them
        # (ShapeContacts.with_materials) where its shape is known.
        self.soft_material = (float(model.soft_contact_ke), float(model.soft_contact_kd), float(model.soft_contact_mu))
        for name in MATERIAL_FAMILIES:
            self.parameters[name] = _np64(getattr(model, name), (model.shape_count,)).copy()
        self.last_newton_iterations: list[int] = []
        self._warm = None

    # ---------------------------------------------------------------- one step

    @staticmethod
    def _points(X: np.ndarray, body: np.ndarray, local: np.ndarray) -> np.ndarray:
        """The body points ``local`` (m, 3) of ``body`` (m,) at poses X, world."""
        return np.array([X[b, :3] + qmat(X[b, 3:]) @ p for b, p in zip(body, local, strict=True)]).reshape(-1, 3)

    def _with_materials(self, tet_materials: np.ndarray) -> StepProblem:
        """The base problem with the tets' μ, λ, k_d of ``tet_materials`` (T, 3)."""
        block = self.base.elements["tets"]
        if not block.count:
            return self.base
        rows = self._rows["tets"]
        data = {**block.data, "mu": tet_materials[rows, 0], "lam": tet_materials[rows, 1]}
        data["damping"] = tet_materials[rows, 2]
        elements = {**self.base.elements, "tets": dataclasses.replace(block, data=data)}
        return dataclasses.replace(self.base, elements=elements)

    def _start_contacts(self, c: BodyContacts | None, X0: np.ndarray):
        """The step's contacts with the body ones' points and normals at the step-start poses X0."""
        if c is None:
            return None
        on_body = np.flatnonzero(c.contacts.body >= 0)
        point, normal = c.contacts.point.copy(), c.contacts.normal.copy()
        for m in on_body:
            b = c.contacts.body[m]
            R = qmat(X0[b, 3:])
            point[m] = X0[b, :3] + R @ c.local[m]
            normal[m] = R @ c.normal_local[m]
        return dataclasses.replace(c.contacts, point=point, normal=normal), on_body

    def step(
        self,
        x_prev,
        v_prev,
        X0,
        V0,
        k,
        kd,
        contacts: BodyContacts | None = None,
        guess=None,
        P=None,
        reference=None,
        local=None,
        base=None,
    ):
        """One converged step: (x, v, X, V, axis_start) at its end (Newton from ``guess`` (x, X), else the
        inertial targets; ``P`` the rigid parameters, ``reference`` the axes' unwrapping references,
        ``local`` the attachments' body points, ``base`` the step problem's elements)."""
        S, dt = self.scene, self.dt
        P = self.rigid_params if P is None else P
        local = self.parameters["attachment_particle_body_body_point"] if local is None else local
        soft_local, held_local = local[self.soft], local[self.hard]
        nb, nj = S.nb, S.nj
        # A held particle rides its body (x_p = X p_local): no unknown; its row R_p (the step's gradient
        # there, the hard attachment aside) is the force −R_p its attachment passes to the body.
        whole = dataclasses.replace(self.base if base is None else base, x_prev=x_prev, v=v_prev)
        free = whole.free.copy()
        free[self.held] = False
        problem = dataclasses.replace(whole, free=free)
        held = self.held

        def hold(x, X):
            x = x.copy()
            x[held] = self._points(X, self.held_body, held_local)
            return x

        def anchors(X):
            return self._points(X, self.body, soft_local)

        nf = int(free.sum())
        solved = [b for b in range(nb) if S.solved[b]]
        wrench = self.body_f + joint_f_wrenches(S, X0, P["joint_f"]) if nj else self.body_f
        c_tgt, q_tgt = targets(S, X0, V0, wrench, P, dt)
        # The joints (reference.rigid's rows): locked rows ρ = C − αC₀ with multipliers, the axes' drives.
        C0 = [_locked(S, j, X0) for j in range(nj)]
        reference = S.axis_rest.copy() if reference is None else reference
        starts = np.array([axis_coordinate(S, a, X0, reference[a]) for a in range(S.na)])
        axis_bodies = [{S.parent[S.axis_joint[a]], S.child[S.axis_joint[a]]} & set(solved) for a in range(S.na)]
        body_rows = [6 * b + i for b in solved for i in range(6)]

        memo = {}  # the last X's joint terms: the particles' difference columns reread them at one X

        def joint_terms(X):
            """(−Σ e'(s) ∂s (6 nb), ρ (active rows), J = ∂ρ/∂tangent (6 nb × active)) at X."""
            key = X.tobytes()
            if key not in memo:
                memo.clear()
                memo[key] = _joint_terms(X)
            return memo[key]

        def _joint_terms(X):
            F = np.zeros(6 * nb)
            for a in range(S.na):
                ds = _tangent_gradient(lambda Y, a=a: axis_coordinate(S, a, Y, starts[a]), X, S.com, nb, axis_bodies[a])
                F -= _drive_slope(S, a, axis_coordinate(S, a, X, starts[a]), starts[a], P, dt) * ds
            if nj == 0:
                return F, np.zeros(0), np.zeros((6 * nb, 0))
            rho = constraint_rows(S, X, C0)
            active = ~np.isnan(rho)
            J = np.zeros((6 * nb, 6 * nj))
            for j in range(nj):
                ends = {S.parent[j], S.child[j]} & set(solved)
                J += _tangent_gradient(lambda Y, j=j: np.nan_to_num(constraint_rows(S, Y, C0, [j])), X, S.com, nb, ends)
            return F, rho[active], J[:, active]

        n_active = len(joint_terms(X0)[1])
        anchor_start = anchors(X0)
        k, kd = k[self.soft], kd[self.soft]

        start = self._start_contacts(contacts, X0)

        def attached(X, x=None, pr=problem):
            """The step's problem (``pr``) with the bodies at X (attachments anchored, body contacts carried;
            with ``x``: friction's normal force λ = k_c d(x))."""
            pr = dataclasses.replace(pr, attachments=SoftAttachments(self.particle, anchors(X), anchor_start, k, kd))
            if start is None:
                return pr
            shape, on_body = start
            velocity = shape.velocity.copy()
            for m in on_body:
                b = shape.body[m]
                velocity[m] = (X[b, :3] + qmat(X[b, 3:]) @ contacts.local[m] - shape.point[m]) / dt
            shape = dataclasses.replace(shape, velocity=velocity)
            if x is not None:
                shape = shape.lagged(x, x_prev, dt)
            return dataclasses.replace(pr, contacts=shape)

        def residual(x, X, lam=None):
            x = hold(x, X)
            pr = attached(X, x, whole)
            g = pr.gradient(x)
            gx = g[free].ravel()
            _, g_a, _, _ = pr.attachments.terms(x, x_prev, dt)
            points, bodies = pr.attachments.anchor, self.body
            if start is not None:  # the body contacts' reactions: +∂E/∂c at the carried point
                on_body = start[1]
                g_c = pr.contacts.terms(x, x_prev, dt)[1][on_body]
                carried = pr.contacts.point[on_body] + dt * pr.contacts.velocity[on_body]
                g_a = np.concatenate([g_a, g_c])
                points = np.concatenate([points, carried])
                bodies = np.concatenate([bodies, pr.contacts.body[on_body]])
            if len(held):  # the held particles' forces −R_p at their points
                g_a = np.concatenate([g_a, -g[held]])
                points = np.concatenate([points, x[held]])
                bodies = np.concatenate([bodies, self.held_body])
            F = np.zeros(6 * nb)
            c = inertia_forces(X, solved, S.com, P, c_tgt, q_tgt, dt, F)
            for b in solved:
                for a in np.flatnonzero(bodies == b):
                    F[6 * b : 6 * b + 3] += g_a[a]
                    F[6 * b + 3 : 6 * b + 6] += cross(points[a] - c[b], g_a[a])
            if nj == 0 and S.na == 0:
                return np.concatenate([gx, -F[body_rows]])
            F_joints, rho, J = joint_terms(X)
            F = F + F_joints - J @ (np.zeros(n_active) if lam is None else lam)
            return np.concatenate([gx, -F[body_rows], rho])

        x = problem.constrain(problem.y)
        X = X0.copy()
        for b in solved:  # start from the inertial targets
            X[b] = np.concatenate([c_tgt[b] - qmat(q_tgt[b]) @ S.com[b], q_tgt[b]])
        if guess is not None:
            x, X = problem.constrain(guess[0]), guess[1].copy()
        x = hold(x, X)
        free_index = problem.free_index
        n_moves = 3 * nf + 6 * len(solved)
        n_unknowns = n_moves + n_active
        lam = np.zeros(n_active)
        for it in range(200):
            R = residual(x, X, lam)
            J = np.zeros((n_unknowns, n_unknowns))
            if n_active:  # the multipliers' columns: +J in the body rows (−(F − Jᵀλ))
                J[3 * nf : n_moves, n_moves:] = joint_terms(X)[2][body_rows]
            x = hold(x, X)
            # G's Hessian over the free and the held particles: the free block, and the held rows, whose
            # forces −R_p on their bodies read the free particles (∂R_p/∂x, the residual's rows +R_p, r × R_p)
            H = attached(X, x, whole).hessian(x, project=False).toarray()
            dofs = (3 * whole.free_index[free][:, None] + np.arange(3)).ravel()
            J[: 3 * nf, : 3 * nf] = H[np.ix_(dofs, dofs)]
            for p, b in zip(held, self.held_body, strict=True):
                rows = 3 * whole.free_index[p] + np.arange(3)
                H_p = H[np.ix_(rows, dofs)]
                j = solved.index(b)
                r = x[p] - (X[b, :3] + qmat(X[b, 3:]) @ S.com[b])
                J[3 * nf + 6 * j : 3 * nf + 6 * j + 3, : 3 * nf] += H_p
                J[3 * nf + 6 * j + 3 : 3 * nf + 6 * j + 6, : 3 * nf] += np.cross(r, H_p.T).T
            for j, b in enumerate(solved):  # the bodies' columns: central differences of the whole residual
                for i in range(6):
                    d = np.zeros(6)
                    d[i] = EPS_TANGENT
                    Xp, Xm = X.copy(), X.copy()
                    Xp[b], Xm[b] = moved(X[b], S.com[b], d), moved(X[b], S.com[b], -d)
                    J[:, 3 * nf + 6 * j + i] = (residual(x, Xp, lam) - residual(x, Xm, lam)) / (2 * EPS_TANGENT)
            at = anchors(X)
            for a, (p, b) in enumerate(zip(self.particle, self.body, strict=True)):
                if free_index[p] < 0 or b not in solved:
                    continue
                j = solved.index(b)
                c = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
                r = at[a] - c
                s = k[a] + kd[a] / dt
                rx = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
                cols = slice(3 * free_index[p], 3 * free_index[p] + 3)
                J[3 * nf + 6 * j : 3 * nf + 6 * j + 3, cols] -= s * np.eye(3)
                J[3 * nf + 6 * j + 3 : 3 * nf + 6 * j + 6, cols] -= s * rx
            if (
                start is not None
            ):  # friction's λ = k_c d(x) couples the rows: contacting particles' columns by differences
                touching = np.unique(start[0].corners[:, 0])
                for p in touching[free_index[touching] >= 0]:
                    for axis in range(3):
                        xp, xm = x.copy(), x.copy()
                        xp[p, axis] += EPS_TANGENT
                        xm[p, axis] -= EPS_TANGENT
                        J[:, 3 * free_index[p] + axis] = (residual(xp, X, lam) - residual(xm, X, lam)) / (
                            2 * EPS_TANGENT
                        )
            dz = -np.linalg.solve(J, R)

            def trial(dz, x=x, X=X, lam=lam):
                x = x.copy()
                x[free] += dz[: 3 * nf].reshape(nf, 3)
                X = X.copy()
                for j, b in enumerate(solved):
                    X[b] = moved(X[b], S.com[b], dz[3 * nf + 6 * j : 3 * nf + 6 * j + 6])
                return x, X, lam + dz[n_moves:]

            merit = np.linalg.norm(R)
            for _ in range(30):  # contacts switch on and off: halve the step until the residual decreases
                x_t, X_t, lam_t = trial(dz)
                if merit < 1e-9 or np.linalg.norm(residual(x_t, X_t, lam_t)) < merit:
                    break
                dz = 0.5 * dz
            x, X, lam = x_t, X_t, lam_t
            if np.abs(dz[:n_moves]).max() < NEWTON_TOLERANCE:
                break
        else:
            raise RuntimeError(
                f"the coupled reference step did not converge (last step {np.abs(dz[:n_moves]).max():.2e})"
            )
        self.last_newton_iterations.append(it + 1)
        x = hold(x, X)
        V = V0.copy()
        for b in solved:
            c1 = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
            c0 = X0[b, :3] + qmat(X0[b, 3:]) @ S.com[b]
            V[b, :3] = (c1 - c0) / dt
            V[b, 3:] = qlog(qmul(X[b, 3:], qconj(X0[b, 3:]))) / dt
        return x, (x - x_prev) / dt, X, V, starts

    # ---------------------------------------------------------------- the rollout

    def run(self, **overrides: np.ndarray):
        """The trajectory [(x, v, X, V) per step] with ``overrides`` of :attr:`parameters`."""
        p = {**self.parameters, **{name: np.asarray(v, np.float64) for name, v in overrides.items()}}
        x, v, X, V = p["particle_q"], p["particle_qd"], p["body_q"], p["body_qd"]
        P = {**self.rigid_params, **{key: p[name] for name, key in RIGID_FAMILIES.items()}}
        reference = self.scene.axis_rest.copy() if self.scene.na else np.zeros(0)
        base = self._with_materials(p["tet_materials"]) if "tet_materials" in overrides else self.base
        local = p["attachment_particle_body_body_point"]
        trajectory = []
        for step in range(self.steps):
            k, kd = p["attachment_particle_body_stiffness"], p["attachment_particle_body_damping"]
            guess = (self._warm[step][0], self._warm[step][2]) if self._warm is not None else None
            contacts = self.contacts[step]
            if contacts is not None and self.detect is not None:
                contacts = self.detect(step, x, X)
            if contacts is not None and contacts.contacts.shape is not None:
                materials = [p[name] for name in MATERIAL_FAMILIES]
                contacts = dataclasses.replace(
                    contacts, contacts=contacts.contacts.with_materials(self.soft_material, *materials)
                )
            x, v, X, V, reference = self.step(x, v, X, V, k, kd, contacts, guess, P, reference, local=local, base=base)
            trajectory.append((x, v, X, V))
        if not overrides:  # the unperturbed rollout: its steps start the perturbed ones' Newton
            self._warm = trajectory
        return trajectory

    def start_from(self, guesses) -> None:
        """Start each step's Newton from ``guesses`` [(x, X) per step] (e.g. the solver's forward) until
        the unperturbed rollout has run; the root is the same, Newton only gets there sooner."""
        self._warm = [(np.asarray(x, np.float64), None, np.asarray(X, np.float64), None) for x, X in guesses]

    def directional(self, loss, family: str, direction: np.ndarray, t: float) -> float:
        """d loss(trajectory[-1]) / dε along ``direction`` of ``family``, by central differences of step t."""
        theta = self.parameters[family]
        plus = loss(self.run(**{family: theta + t * direction})[-1])
        minus = loss(self.run(**{family: theta - t * direction})[-1])
        return (plus - minus) / (2 * t)
