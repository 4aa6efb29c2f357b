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
solves it by Newton's method to round-off in float64: the particle block is
:meth:`StepProblem.hessian` (unprojected), the bodies' columns central differences of the whole
residual, the bodies' rows in the particles' columns the attachments' (k + k_d/h)(I, [P − c]×)
(the only particle terms they read). It shares no arithmetic with the solver: the two meet only
through the physics, so a test of the solver's converged step against it checks the claim above.

Scope: soft attachments (finite stiffness) to free dynamic bodies without joints or rigid contacts,
no particle–shape contacts (:class:`CoupledRollout` raises otherwise). Hard attachments, joints and
body–particle contacts are the next pieces (their rows are the rigid reference's and the contact
reference's, stacked the same way).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import VBDConfig
from .attachments import SoftAttachments
from .problem import StepProblem
from .rigid import EPS_TANGENT, RigidScene, cross, default_params, moved, qconj, qlog, qmat, qmul, targets

NEWTON_TOLERANCE = 1.0e-12  # [m, rad] the last Newton step


def _np64(a, shape):
    return np.asarray(a.numpy(), dtype=np.float64).reshape(shape)


class CoupledRollout:
    """``steps`` converged coupled steps of ``model`` from ``state`` (host reads, once), with the
    parameters of :meth:`run` so a finite difference of any of them is a rollout away.

    Args:
        solver: the :class:`newton_vbd.SolverVBD` of ``model`` (its bodies' description is read).
        state: the step-0 :class:`newton.State`.
        dt: step size h [s].
        steps: K.
        membrane: the triangles' model (the solver's ``config.membrane``).
    """

    def __init__(self, solver, state, dt: float, steps: int, membrane: str = VBDConfig.membrane):
        model = solver.model
        self.dt, self.steps = float(dt), int(steps)
        self.scene = S = RigidScene(solver)
        if S.nj or len(S.contact_body):
            raise ValueError("CoupledRollout models free bodies: no joints and no rigid contacts")
        count = int(getattr(model, "attachment_particle_body_count", 0) or 0)
        if not count:
            raise ValueError("CoupledRollout needs particle–body attachments")
        enabled = model.attachment_particle_body_enabled.numpy().astype(bool)
        self.particle = model.attachment_particle_body_particle.numpy().astype(np.int64)[enabled]
        self.body = model.attachment_particle_body_body.numpy().astype(np.int64)[enabled]
        self.local = _np64(model.attachment_particle_body_body_point, (count, 3))[enabled]
        self.enabled = enabled
        self.base = StepProblem.from_model(model, state, dt, membrane=membrane)
        self.rigid_params = default_params(solver)
        nb = model.body_count
        self.parameters = {
            "particle_q": self.base.x_prev.copy(),
            "particle_qd": self.base.v.copy(),
            "body_q": _np64(state.body_q, (nb, 7)).copy(),
            "body_qd": _np64(state.body_qd, (nb, 6)).copy(),
            "attachment_particle_body_stiffness": _np64(model.attachment_particle_body_stiffness, (count,)).copy(),
            "attachment_particle_body_damping": _np64(model.attachment_particle_body_damping, (count,)).copy(),
        }
        if not np.isfinite(self.parameters["attachment_particle_body_stiffness"][enabled]).all():
            raise ValueError("CoupledRollout models soft attachments only (finite stiffness)")
        self.last_newton_iterations: list[int] = []

    # ---------------------------------------------------------------- one step

    def _anchors(self, X: np.ndarray) -> np.ndarray:
        return np.array([X[b, :3] + qmat(X[b, 3:]) @ p for b, p in zip(self.body, self.local, strict=True)])

    def step(self, x_prev, v_prev, X0, V0, k, kd):
        """One converged step: (x, v, X, V) at its end."""
        S, dt, P = self.scene, self.dt, self.rigid_params
        nb = S.nb
        problem = dataclasses.replace(self.base, x_prev=x_prev, v=v_prev)
        free = problem.free
        nf = int(free.sum())
        solved = [b for b in range(nb) if S.solved[b]]
        c_tgt, q_tgt = targets(S, X0, V0, np.zeros((nb, 6)), P, dt)
        anchor_start = self._anchors(X0)
        k, kd = k[self.enabled], kd[self.enabled]

        def attached(X):
            return dataclasses.replace(
                problem, attachments=SoftAttachments(self.particle, self._anchors(X), anchor_start, k, kd)
            )

        def residual(x, X):
            pr = attached(X)
            gx = pr.gradient(x)[free].ravel()
            _, g_a, _, _ = pr.attachments.terms(x, x_prev, dt)
            anchors = pr.attachments.anchor
            F = np.zeros(6 * nb)
            for b in solved:
                q = X[b, 3:]
                c = X[b, :3] + qmat(q) @ S.com[b]
                F[6 * b : 6 * b + 3] = P["mass"][b] / dt**2 * (c_tgt[b] - c)
                Rt = qmat(q_tgt[b])
                F[6 * b + 3 : 6 * b + 6] = -(Rt @ P["inertia"][b] @ Rt.T / dt**2) @ qlog(qmul(q, qconj(q_tgt[b])))
                for a in np.flatnonzero(self.body == b):
                    F[6 * b : 6 * b + 3] += g_a[a]
                    F[6 * b + 3 : 6 * b + 6] += cross(anchors[a] - c, g_a[a])
            return np.concatenate([gx, -F[[6 * b + i for b in solved for i in range(6)]]])

        x = problem.constrain(problem.y)
        X = X0.copy()
        for b in solved:  # start from the inertial targets
            X[b] = np.concatenate([c_tgt[b] - qmat(q_tgt[b]) @ S.com[b], q_tgt[b]])
        free_index = problem.free_index
        n_unknowns = 3 * nf + 6 * len(solved)
        for it in range(100):
            R = residual(x, X)
            J = np.zeros((n_unknowns, n_unknowns))
            J[: 3 * nf, : 3 * nf] = attached(X).hessian(x, project=False).toarray()
            for j, b in enumerate(solved):  # the bodies' columns: central differences of the whole residual
                for i in range(6):
                    d = np.zeros(6)
                    d[i] = EPS_TANGENT
                    Xp, Xm = X.copy(), X.copy()
                    Xp[b], Xm[b] = moved(X[b], S.com[b], d), moved(X[b], S.com[b], -d)
                    J[:, 3 * nf + 6 * j + i] = (residual(x, Xp) - residual(x, Xm)) / (2 * EPS_TANGENT)
            anchors = self._anchors(X)
            for a, (p, b) in enumerate(zip(self.particle, self.body, strict=True)):
                if free_index[p] < 0 or b not in solved:
                    continue
                j = solved.index(b)
                c = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
                r = anchors[a] - c
                s = k[a] + kd[a] / dt
                rx = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
                cols = slice(3 * free_index[p], 3 * free_index[p] + 3)
                J[3 * nf + 6 * j : 3 * nf + 6 * j + 3, cols] -= s * np.eye(3)
                J[3 * nf + 6 * j + 3 : 3 * nf + 6 * j + 6, cols] -= s * rx
            dz = -np.linalg.solve(J, R)
            x = x.copy()
            x[free] += dz[: 3 * nf].reshape(nf, 3)
            for j, b in enumerate(solved):
                X[b] = moved(X[b], S.com[b], dz[3 * nf + 6 * j : 3 * nf + 6 * j + 6])
            if np.abs(dz).max() < NEWTON_TOLERANCE:
                break
        else:
            raise RuntimeError(f"the coupled reference step did not converge (last step {np.abs(dz).max():.2e})")
        self.last_newton_iterations.append(it + 1)
        V = V0.copy()
        for b in solved:
            c1 = X[b, :3] + qmat(X[b, 3:]) @ S.com[b]
            c0 = X0[b, :3] + qmat(X0[b, 3:]) @ S.com[b]
            V[b, :3] = (c1 - c0) / dt
            V[b, 3:] = qlog(qmul(X[b, 3:], qconj(X0[b, 3:]))) / dt
        return x, (x - x_prev) / dt, X, V

    # ---------------------------------------------------------------- the rollout

    def run(self, **overrides: np.ndarray):
        """The trajectory [(x, v, X, V) per step] with ``overrides`` of :attr:`parameters`."""
        p = {**self.parameters, **{name: np.asarray(v, np.float64) for name, v in overrides.items()}}
        x, v, X, V = p["particle_q"], p["particle_qd"], p["body_q"], p["body_qd"]
        trajectory = []
        for _ in range(self.steps):
            k, kd = p["attachment_particle_body_stiffness"], p["attachment_particle_body_damping"]
            x, v, X, V = self.step(x, v, X, V, k, kd)
            trajectory.append((x, v, X, V))
        return trajectory

    def directional(self, loss, family: str, direction: np.ndarray, t: float) -> float:
        """d loss(trajectory[-1]) / dε along ``direction`` of ``family``, by central differences of step t."""
        theta = self.parameters[family]
        plus = loss(self.run(**{family: theta + t * direction})[-1])
        minus = loss(self.run(**{family: theta - t * direction})[-1])
        return (plus - minus) / (2 * t)
