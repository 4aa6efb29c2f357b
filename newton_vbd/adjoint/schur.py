"""The coupled adjoint's solve past the dense path's size: the Schur complement onto the body unknowns.

:mod:`.coupled` differentiates a step of particles coupled to dynamic bodies by solving Mᵀ μ = b with

    M = [[A, Bc], [C, D]],   A = ∂R/∂x,  Bc = ∂R/∂P ∂P/∂δ + ∂R/∂v ∂v/∂δ,  C = ∂G/∂x,  D = M_rigid + ∂G/∂δ

(particles x, the bodies' moves and the joints' multipliers δ). Its dense path assembles all of M;
this one never forms A. With held particles folded (below), Mᵀ μ = b is

    (Dᵀ − Bcᵀ A⁻ᵀ Cᵀ) μ_δ = b_δ − Bcᵀ A⁻ᵀ b_x,     μ_x = A⁻ᵀ b_x − (A⁻ᵀ Cᵀ) μ_δ,

then (:data:`REFINEMENTS`) one pass of iterative refinement: μ += the same solve of b − Mᵀ μ, its
residual from the exact matrix-free products. So a backward step costs one Krylov solve of the particle
adjoint's (Aᵀ y = c: its CG or BiCGSTAB and block-Jacobi preconditioner, :class:`~.step.StepAdjoint`)
per body row that couples to particles (6 per body with an attachment or a shape:
:func:`coupled_bodies`), one for b_x and one per refinement, and the small dense Schur complement
(6 × (bodies + joints) ≤ ``MAX_UNKNOWNS``) one float64 LU on one device thread per pass. A body that
touches no particle in a step has zero rows of C: its solves stop at once. With several solves of one
operator per step, its 3×3 blocks are assembled once (:mod:`.assembled`: 3 matrix-free products per
distance-2 color, 81 on a tet pad) and the solves iterate on them (``VBDConfig.adjoint_assemble=False``:
matrix-free): a 1,922-particle pad's 290 iterations 1.9 s → 0.6 s a step on the CPU
(benchmarks/RESULTS.md).

The pieces, each as the dense path builds its part of M:

- a row of C (a body row's particle columns) from the attachments' closed form and the contacts'
  wrench adjoint (:func:`~.coupled._contact_wrenches` seeded with the unit row), D's body block as the
  rigid Jacobian plus the same two sources' body columns;
- Bcᵀ y is one residual-adjoint launch seeded with y, its anchor and slot-velocity adjoints chained to
  the bodies' (Δc, δθ) (:func:`_body_columns`).

Hard-held particles (x_p = X p_local: no unknowns of their own) are fixed rows of the Krylov solves, and
the dense path's folds become, with T = ∂x_H/∂δ = (I, −[r]×) per held particle and the held set H:
``Bc ← Bc + A[:, H] T`` (their x-slot adjoint through T, in :func:`_body_columns`), ``C ← C − Tᵀ A[H, :]``
(the residual adjoint seeded with Tᵀ's row: :func:`_held_seed_row`), ``D ← D + C[:, H] T − Tᵀ Bc[H, :] −
Tᵀ A[H, H] T + [f]×[r]×`` (the last the lever's turn, f = −R_p). Graph capture: launches only; every
buffer is allocated here.
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp
from newton import ParticleFlags

from ..rigid.math import body_com_world
from ..types import MODULE_OPTIONS, AttachmentData, ShapeContactData, is_free
from .assembled import AssembledOperator, assembly_supported
from .coupled import (
    _attachment_blocks,
    _coupled,
    _dynamic_slot,
    _held,
    _lever,
    _skew,
    _unit_row,
    add_attachment_body_block,
)
from .rigid import ROWS, _lu_solve
from .step import STAT_NAMES, _account, read_stats

wp.set_module_options(MODULE_OPTIONS)

REFINEMENTS = 1
"""Passes of iterative refinement after the Schur solve (each one more particle solve): the complement's
columns A⁻ᵀ c_k are the particle solves' to ``adjoint_tolerance``, and where the bodies' block nearly cancels
against Bcᵀ A⁻ᵀ Cᵀ (a light finger pressed by stiff contacts) that error is amplified: the 6³-cell
gripper's gradients 2.2e-4 off the dense solve's without, ≤ 7e-5 with one pass (≤ 5e-5 with two; as with
the column solves to 1e-8 instead, which cost 27 % more iterations and need float32 CG to reach 1e-8)."""


@wp.kernel
def _krylov_flags(flags: wp.array[wp.int32], held: wp.array[wp.int32], out: wp.array[wp.int32]):
    """The Krylov solves' flags: the record's, a held particle fixed (ACTIVE cleared)."""
    i = wp.tid()
    f = flags[i]
    if held[i] != 0:
        f = f - (f & ParticleFlags.ACTIVE)
    out[i] = f


@wp.kernel
def _attachment_rows(
    mass: wp.array[float],
    flags: wp.array[wp.int32],
    att: AttachmentData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    first_row: wp.array[wp.int32],  # by body: its first row of C (−1: not a coupled body)
    # In and out:
    C: wp.array2d[wp.vec3],
    D: wp.array2d[wp.float64],
):
    """The soft attachments' G blocks (one thread, as :func:`~.coupled._coupling_blocks`): their
    particle columns into the rows of C, their body columns into D."""
    for a in range(att.particle.shape[0]):
        if not _coupled(a, att, solved):
            continue
        p, b = att.particle[a], att.body[a]
        s, R, T = _attachment_blocks(a, att, body_q, body_com, x, x_prev, dt)
        row, k = ROWS * b, first_row[b]
        if is_free(p, mass, flags) and k >= 0:
            for i in range(3):
                C[k + i, p] = C[k + i, p] + s * wp.vec3(float(i == 0), float(i == 1), float(i == 2))
                C[k + 3 + i, p] = C[k + 3 + i, p] + s * wp.vec3(R[i, 0], R[i, 1], R[i, 2])
        add_attachment_body_block(D, row, s, R, T)


@wp.kernel
def _add_row(
    k: int,
    row: int,
    sign: float,
    x_columns: wp.array[wp.vec3],
    body_columns: wp.array[wp.spatial_vector],
    mass: wp.array[float],
    flags: wp.array[wp.int32],
    # In and out:
    C: wp.array2d[wp.vec3],
    D: wp.array2d[wp.float64],
):
    """Body row ``row`` (C's row k) += sign × a row: its particle columns into C (the free particles'),
    its body columns into D. The contacts' G row (sign 1: ∂G_row/∂x, ∂G_row/∂δ) and the held rows'
    fold (sign −1: Tᵀ ∂R_H/∂x, and Tᵀ Bc_H + Tᵀ A_HH T with the Krylov flags, held particles fixed)."""
    j = wp.tid()
    n = x_columns.shape[0]
    if j < n:
        if is_free(j, mass, flags):
            C[k, j] = C[k, j] + sign * x_columns[j]
        return
    b = j - n
    for i in range(ROWS):
        D[row, ROWS * b + i] = D[row, ROWS * b + i] + wp.float64(sign * body_columns[b][i])


@wp.kernel
def _fold_held_columns(
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    rows: wp.array[wp.int32],  # by row of C: its row of M's body block
    # In and out:
    C: wp.array2d[wp.vec3],
    D: wp.array2d[wp.float64],
):
    """Row k of C (one thread): a held particle's column g goes to its body's, (g, r × g) (C_·H T)."""
    k = wp.tid()
    row = rows[k]
    for a in range(att.particle.shape[0]):
        if not _held(a, att, held):
            continue
        p, b = att.particle[a], att.body[a]
        g = C[k, p]
        t = wp.cross(_lever(a, att, body_q, body_com), g)
        for i in range(3):
            D[row, ROWS * b + i] = D[row, ROWS * b + i] + wp.float64(g[i])
            D[row, ROWS * b + 3 + i] = D[row, ROWS * b + 3 + i] + wp.float64(t[i])
        C[k, p] = wp.vec3(0.0)


@wp.kernel
def _held_seed_row(
    row: int,
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    # Out:
    u: wp.array[wp.vec3],  # zero before
):
    """u = row ``row`` of Tᵀ over the held particles: (I; [r]×) of those its body holds."""
    a = wp.tid()
    if not _held(a, att, held) or att.body[a] != row // ROWS:
        return
    i = row % ROWS
    v = wp.vec3(0.0)
    if i < 3:
        v[i] = 1.0
    else:
        S = _skew(_lever(a, att, body_q, body_com))
        v = wp.vec3(S[i - 3, 0], S[i - 3, 1], S[i - 3, 2])
    u[att.particle[a]] = v


@wp.kernel
def _lever_turn(
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    residual: wp.array[wp.vec3],  # R at x*: a held particle's force on its body is −R_p
    # In and out:
    D: wp.array2d[wp.float64],
):
    """The lever r = P − c of a held particle's force f = −R_p turns with its body: ∂(r × f)/∂δθ =
    [f]×[r]× in the torque rows (one thread)."""
    for a in range(att.particle.shape[0]):
        if not _held(a, att, held):
            continue
        row = ROWS * att.body[a] + 3
        T = _skew(-residual[att.particle[a]]) * _skew(_lever(a, att, body_q, body_com))
        for i in range(3):
            for j in range(3):
                D[row + i, row + j] = D[row + i, row + j] + wp.float64(T[i, j])


@wp.kernel
def _body_columns(
    hp: wp.array[wp.vec3],  # the seed's x-slot adjoint (read at the held particles)
    adj_anchor: wp.array[wp.vec3],
    adj_velocity: wp.array[wp.vec3],
    dt: float,
    shapes: ShapeContactData,
    att: AttachmentData,
    solved: wp.array[wp.int32],
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    # Out:
    w: wp.array[wp.spatial_vector],
):
    """w_b = Bcᵀ y at body b (one thread a body) for the residual adjoint seeded with y: the anchors'
    and slot velocities' adjoints through ∂P/∂(Δc, δθ) = (I, −[r]×) (a velocity's over h), and the held
    particles' x-slot adjoint through T (as :func:`~.coupled._particle_row`'s body columns)."""
    b = wp.tid()
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    if solved[b] != 0:
        X = body_q[b]
        c = body_com_world(X, body_com[b])
        for a in range(att.particle.shape[0]):
            if att.body[a] != b:
                continue
            g = wp.vec3(0.0)
            if _coupled(a, att, solved):
                g = adj_anchor[a]
            elif _held(a, att, held):
                g = hp[att.particle[a]]
            else:
                continue
            f += g
            t += wp.cross(wp.transform_point(X, att.local[a]) - c, g)
        for slot in range(adj_velocity.shape[0]):
            if not _dynamic_slot(slot, shapes, solved) or shapes.body[slot] != b:
                continue
            g = adj_velocity[slot] / dt
            f += g
            t += wp.cross(wp.transform_point(X, shapes.local[slot]) - c, g)
    w[b] = wp.spatial_vector(f, t)


@wp.kernel
def _transpose(D: wp.array2d[wp.float64], S: wp.array2d[wp.float64]):
    i, j = wp.tid()
    S[i, j] = D[j, i]


@wp.kernel
def _complement_column(row: int, w: wp.array[wp.spatial_vector], S: wp.array2d[wp.float64]):
    """S[:, row] −= Bcᵀ y_row (the body rows; the joints' rows are not Bc's)."""
    i = wp.tid()
    S[i, row] = S[i, row] - wp.float64(w[i // ROWS][i % ROWS])


@wp.kernel
def _body_rhs(seed: wp.array[wp.spatial_vector], r: wp.array[wp.float64]):
    """r_δ = b_δ: the bodies' seeds, the joints' rows 0."""
    i = wp.tid()
    r[i] = wp.float64(0.0)
    if i < seed.shape[0] * ROWS:
        r[i] = wp.float64(seed[i // ROWS][i % ROWS])


@wp.kernel
def _residual_x(
    b: wp.array[wp.vec3],
    hp: wp.array[wp.vec3],  # Aᵀ μ_x (the residual adjoint seeded with μ_x)
    C: wp.array2d[wp.vec3],
    rows: wp.array[wp.int32],
    count: int,  # rows of C in use
    x: wp.array[wp.float64],  # μ_δ
    mass: wp.array[float],
    free: wp.array[wp.int32],  # the Krylov flags
    # Out:
    r: wp.array[wp.vec3],
):
    """r_x = b_x − Aᵀ μ_x − Cᵀ μ_δ on the Krylov's free rows (0 elsewhere)."""
    p = wp.tid()
    total = wp.vec3(0.0)
    if is_free(p, mass, free):
        acc = wp.vec3d(wp.float64(b[p][0] - hp[p][0]), wp.float64(b[p][1] - hp[p][1]), wp.float64(b[p][2] - hp[p][2]))
        for k in range(count):
            c = C[k, p]
            acc -= x[rows[k]] * wp.vec3d(wp.float64(c[0]), wp.float64(c[1]), wp.float64(c[2]))
        total = wp.vec3(float(acc[0]), float(acc[1]), float(acc[2]))
    r[p] = total


@wp.kernel
def _residual_delta(
    seed: wp.array[wp.spatial_vector],
    w: wp.array[wp.spatial_vector],  # Bcᵀ μ_x
    D: wp.array2d[wp.float64],
    x: wp.array[wp.float64],  # μ_δ
    # Out:
    r: wp.array[wp.float64],
):
    """r_δ = b_δ − Bcᵀ μ_x − Dᵀ μ_δ."""
    i = wp.tid()
    total = wp.float64(0.0)
    if i < seed.shape[0] * ROWS:
        total = wp.float64(seed[i // ROWS][i % ROWS]) - wp.float64(w[i // ROWS][i % ROWS])
    for j in range(x.shape[0]):
        total -= D[j, i] * x[j]
    r[i] = total


@wp.kernel
def _correct_bodies(
    r: wp.array[wp.float64],  # r_δ
    w: wp.array[wp.spatial_vector],  # Bcᵀ A⁻ᵀ r_x
    complement: int,  # 0: the correction left out (a test's drop)
    # Scratch (S overwritten, dx the step):
    S: wp.array2d[wp.float64],
    dx: wp.array[wp.float64],
    # In and out:
    x: wp.array[wp.float64],  # μ_δ
    # Out:
    neg_mu: wp.array2d[float],  # [1, rigid unknowns]: −μ_δ
):
    """(Dᵀ − Bcᵀ A⁻ᵀ Cᵀ) Δ = r_δ − Bcᵀ A⁻ᵀ r_x, one thread, float64 LU; μ_δ += Δ."""
    n = S.shape[0]
    nd = w.shape[0] * ROWS
    for i in range(n):
        dx[i] = r[i]
        if complement != 0 and i < nd:
            dx[i] = dx[i] - wp.float64(w[i // ROWS][i % ROWS])
    _lu_solve(S, dx, n)
    for i in range(n):
        x[i] = x[i] + dx[i]
        neg_mu[0, i] = -float(x[i])


@wp.kernel
def _correct_particles(
    y: wp.array[wp.vec3],  # A⁻ᵀ r_x
    Y: wp.array2d[wp.vec3],
    rows: wp.array[wp.int32],
    count: int,  # rows of Y in use
    dx: wp.array[wp.float64],  # the bodies' step Δ
    # In and out:
    lam: wp.array[wp.vec3],  # μ_x
):
    """μ_x += A⁻ᵀ r_x − Σ_k Δ[row k] A⁻ᵀ c_k."""
    p = wp.tid()
    total = wp.vec3d(wp.float64(y[p][0]), wp.float64(y[p][1]), wp.float64(y[p][2]))
    for k in range(count):
        v = Y[k, p]
        total -= dx[rows[k]] * wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))
    lam[p] = lam[p] + wp.vec3(float(total[0]), float(total[1]), float(total[2]))


def coupled_bodies(solver, shapes: bool) -> np.ndarray:
    """The solved bodies whose rows may couple to particles (host reads, at construction): those with a
    particle–body attachment, and (``shapes``: the scene has particle–shape contacts) those with a shape."""
    model = solver.model
    solved = solver.rigid._solved_host.astype(bool)
    mask = np.zeros(model.body_count, bool)
    bodies = [model.attachment_particle_body_body.numpy()] if model.attachment_particle_body_count else []
    if shapes and model.shape_count:
        bodies.append(model.shape_body.numpy())
    for body in bodies:
        mask[body[body >= 0]] = True
    return np.flatnonzero(mask & solved)


class SchurSolve:
    """Mᵀ μ = b of a coupled step by the Schur complement onto the body unknowns (module docstring);
    :meth:`solve` fills the coupled adjoint's particle multipliers and the rigid adjoint's −μ."""

    def __init__(self, coupled, bodies: np.ndarray):
        self.coupled = coupled
        R, dev = coupled.rigid, coupled.device
        n, nb = coupled.model.particle_count, coupled.model.body_count
        self.bodies = np.asarray(bodies, np.int64)
        rows = (ROWS * self.bodies[:, None] + np.arange(ROWS)).ravel().astype(np.int32)
        self.rows = [int(r) for r in rows]
        first = np.full(nb, -1, np.int32)
        first[self.bodies] = ROWS * np.arange(len(self.bodies), dtype=np.int32)
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._rows = wp.array(rows, dtype=wp.int32, device=dev)
        self._first_row = wp.array(first, dtype=wp.int32, device=dev)
        m = max(len(rows), 1)
        self._C = z((m, n), wp.vec3)  # rows of C (their Krylov right-hand sides)
        self._Y = z((m, n), wp.vec3)  # A⁻ᵀ c_k
        self._C_rows = [self._C[k] for k in range(len(rows))]
        self._Y_rows = [self._Y[k] for k in range(len(rows))]
        self._y_b = z(n, wp.vec3)
        self._u = z(n, wp.vec3)
        self._D = z((R.n, R.n), wp.float64)
        self._S = z((R.n, R.n), wp.float64)
        self._S0 = z((R.n, R.n), wp.float64)  # the complement (its LU overwrites a copy, ``_S``)
        self._x = z(R.n, wp.float64)  # μ_δ
        self._dx = z(R.n, wp.float64)
        self._r_delta = z(R.n, wp.float64)
        self._r_x = z(n, wp.vec3)
        self._w = z(nb, wp.spatial_vector)
        self._w_b = z(nb, wp.spatial_vector)
        self._flags = z(n, wp.int32)
        self._stats = z(len(STAT_NAMES), wp.float64)  # per Krylov solve (``steps``: solves)
        self._last = z(len(STAT_NAMES), wp.float64)  # this backward step's solves (checked uncaptured)
        P = coupled.particles
        self.assembled = None
        """The particle operator's blocks (:mod:`.assembled`) the solves iterate on, assembled once per
        backward step (3 products per distance-2 color), or None: matrix-free."""
        if P.config.adjoint_assemble is not False and assembly_supported(P.particles.contact_flags):
            self.assembled = P.assembled if P.assembled is not None else AssembledOperator(coupled.model, dev)
        self.hard = bool(
            coupled.model.attachment_particle_body_count
            and np.isinf(coupled.model.attachment_particle_body_stiffness.numpy()).any()
        )

    def solve(self, rec, contacts, adj_inputs) -> None:
        """−μ_δ into the rigid adjoint's ``_neg_mu``, μ_x into the coupled adjoint's ``_lam``; ``contacts``
        the record's with the anchors' and slot velocities' adjoints kept, ``adj_inputs`` the residual
        adjoint's slots (its x slot the coupled adjoint's ``_hp``)."""
        K, P, R = self.coupled, self.coupled.particles, self.coupled.rigid
        rec_p, rec_r = rec.p, rec.r
        model, dev = K.model, K.device
        n, nb = model.particle_count, model.body_count
        solved = R.rigid.bodies.solved
        att = rec_p.contacts.attachments
        held = rec_p.held_dynamic
        body = [rec_r.body_q, model.body_com]
        slots = K._velocity_grad.shape[0]
        shapes = rec_p.contacts_detached.shapes

        def columns(seed, w):  # w = Bcᵀ seed (its x-slot adjoint left in K._hp)
            K._hp.zero_()
            K._anchor_grad.zero_()
            K._velocity_grad.zero_()
            P._launch_adjoint(rec_p, P._elements_detached, contacts, seed, adj_inputs)
            wp.launch(
                _body_columns,
                dim=nb,
                inputs=[K._hp, K._anchor_grad, K._velocity_grad, rec_p.dt, shapes, att, solved, held, *body],
                outputs=[w],
                device=dev,
            )

        # D: the rigid Jacobian, the soft attachments' and the contacts' body columns; C's rows.
        wp.copy(self._D, R._M)
        self._C.zero_()
        if att.particle is not None and att.particle.shape[0]:
            wp.launch(
                _attachment_rows,
                dim=1,
                inputs=[model.particle_mass, rec_p.flags, att, solved, *body, rec_p.x, rec_p.x_prev, rec_p.dt]
                + [self._first_row],
                outputs=[self._C, self._D],
                device=dev,
            )
        if slots:
            for k, row in enumerate(self.rows):
                wp.launch(_unit_row, dim=ROWS * nb, inputs=[row], outputs=[K._seed_F], device=dev)
                K._adj_x.zero_()
                K._adj_delta.zero_()
                K._contact_wrenches(rec_p, rec_r, rec_p.contacts_detached, K._adj_x, P._scratch["x_prev"])
                wp.launch(
                    _add_row,
                    dim=n + nb,
                    inputs=[k, row, 1.0, K._adj_x, K._adj_delta, model.particle_mass, rec_p.flags],
                    outputs=[self._C, self._D],
                    device=dev,
                )
        wp.launch(_krylov_flags, dim=n, inputs=[rec_p.flags, held], outputs=[self._flags], device=dev)
        if self.hard:  # the held particles: their columns and rows folded into their bodies'
            wp.launch(
                _fold_held_columns,
                dim=len(self.rows),
                inputs=[att, held, *body, self._rows],
                outputs=[self._C, self._D],
                device=dev,
            )
            for k, row in enumerate(self.rows):
                self._u.zero_()
                wp.launch(
                    _held_seed_row,
                    dim=att.particle.shape[0],
                    inputs=[row, att, held, *body],
                    outputs=[self._u],
                    device=dev,
                )
                columns(self._u, self._w)
                wp.launch(
                    _add_row,
                    dim=n + nb,
                    inputs=[k, row, -1.0, K._hp, self._w, model.particle_mass, self._flags],
                    outputs=[self._C, self._D],
                    device=dev,
                )
            if "turn" not in K.dropped:
                wp.launch(_lever_turn, dim=1, inputs=[att, held, *body, K._residual], outputs=[self._D], device=dev)
        wp.launch(_transpose, dim=self._S0.shape, inputs=[self._D], outputs=[self._S0], device=dev)
        # The particle solves: A⁻ᵀ c_k for each coupled body row (the complement), then A⁻ᵀ r_x per pass.
        mass, flags = model.particle_mass, self._flags
        block = P.diagonal_blocks(rec_p)
        product = lambda p, hp: P._hessian_product(rec_p, p, hp)  # noqa: E731
        operator, preconditioner = product, P.preconditioner  # (the particle adjoint's block Jacobi)
        P.preconditioner.setup(block, mass, flags, product, rec_p.dt)
        if self.assembled is not None:
            self.assembled.assemble(product)
            operator = self.assembled.multiply
        self._last.zero_()
        tolerance, cap = float(P.config.adjoint_tolerance), int(P.config.adjoint_max_iterations)
        complement = "complement" not in K.dropped

        def krylov(b, y):
            lam = P.cg.solve(operator, preconditioner, b, mass, flags, tolerance, cap)
            wp.copy(y, lam)
            for stats in (self._stats, self._last):
                wp.launch(
                    _account,
                    dim=1,
                    inputs=[P.cg.result, P._no_truncation, wp.float64(tolerance)],
                    outputs=[stats],
                    device=dev,
                )

        for k, row in enumerate(self.rows):
            krylov(self._C_rows[k], self._Y_rows[k])
            if complement:
                columns(self._Y_rows[k], self._w)
                wp.launch(_complement_column, dim=ROWS * nb, inputs=[row, self._w], outputs=[self._S0], device=dev)
        # μ = 0, then passes of μ += Schur⁻¹ (b − Mᵀ μ): the first solves, the others refine (the complement's
        # columns are the particle solves' to their tolerance; the residual is the exact operator's).
        self._x.zero_()
        K._lam.zero_()
        wp.launch(_body_rhs, dim=R.n, inputs=[R._seed], outputs=[self._r_delta], device=dev)
        rows = [self._rows, len(self.rows)]
        for refinement in range(1 + (REFINEMENTS if complement else 0)):
            if refinement:  # r = b − Mᵀ μ: Aᵀ μ_x and Bcᵀ μ_x by the residual's adjoint, Cᵀ μ_δ, Dᵀ μ_δ by C and D
                columns(K._lam, self._w)
                wp.launch(
                    _residual_x,
                    dim=n,
                    inputs=[P._b, K._hp, self._C, *rows, self._x, mass, flags],
                    outputs=[self._r_x],
                    device=dev,
                )
                wp.launch(
                    _residual_delta,
                    dim=R.n,
                    inputs=[R._seed, self._w, self._D, self._x],
                    outputs=[self._r_delta],
                    device=dev,
                )
            krylov(self._r_x if refinement else P._b, self._y_b)
            columns(self._y_b, self._w_b)
            wp.copy(self._S, self._S0)
            wp.launch(
                _correct_bodies,
                dim=1,
                inputs=[self._r_delta, self._w_b, int(complement), self._S, self._dx],
                outputs=[self._x, R._neg_mu],
                device=dev,
            )
            wp.launch(
                _correct_particles, dim=n, inputs=[self._y_b, self._Y, *rows, self._dx], outputs=[K._lam], device=dev
            )

    def check(self) -> None:
        """Raise for a diverged particle solve, warn for one cut short (reads this step's counters;
        outside a capture)."""
        last = read_stats(self._last, STAT_NAMES)
        config = self.coupled.particles.config
        if last["diverged"]:
            raise FloatingPointError(
                "a particle solve of the coupled adjoint's Schur complement diverged (non-finite residual); check "
                "that the step converged (raise VBDConfig.iterations) and that the state has no NaN"
            )
        if last["unconverged"]:
            warnings.warn(
                f"{last['unconverged']} of the coupled adjoint's {last['steps']} particle solves stopped at "
                f"VBDConfig.adjoint_max_iterations={config.adjoint_max_iterations} with relative residual up to "
                f"{last['max_relative_residual']:.2e} > adjoint_tolerance={config.adjoint_tolerance:g}; the "
                "gradient is that inexact (raise adjoint_max_iterations)",
                RuntimeWarning,
                stacklevel=4,
            )
