"""The implicit adjoint of a coupled step: particles attached (softly or hard) to dynamic rigid bodies
and in contact with their shapes (issue 31, items 1–2, "stage B").

What the converged step satisfies. A soft attachment's energy reads the particle x_p and its anchor
P = X_b p_local only through C = x_p − P, and the forward (:mod:`newton_vbd.coupling`) applies its
gradient g = k C + k_d/h (C − C₀) to the particle (−g) and its reaction to the body (+g at P, torque
r × g, r = P − c_b): action and reaction of one potential. A body–particle contact alike: its shape
point P = X p_local rides on the body's iterate (the slot's velocity (P − point)/h, the normal held at
the step start), the particle feels the contact force f and the body −f at P. (p_local and the normal
are the step's input state's functions where the pipeline detected them from it: their adjoints, the
contraction's, go on to x_t and X_t through :mod:`.records`.) So the step's limit is
the root of the particle step's residual R(x; P(X)) (:mod:`.step`, its anchors at the bodies' end
poses) stacked with the rigid step's rows F(δ) + G(x, δ) (:mod:`newton_vbd.adjoint.rigid`; G the
attachments' wrenches on the bodies), as :mod:`newton_vbd.reference.coupled` solves it in float64 (and
the forward meets it to float32 round-off: ``tests/test_coupled_gradients.py``).

The backward differentiates that system implicitly (unknowns z = (x, δ, λ), N = 3 × particles +
6 × (bodies + joints)):

    M = [[∂R/∂x, ∂R/∂P ∂P/∂δ], [∂G/∂x, M_rigid + ∂G/∂δ]],   Mᵀ μ = (b_particles, b_bodies)

solved densely in float64 on one device thread, as :mod:`newton_vbd.adjoint.rigid` does (below), or past
:data:`DENSE_AUTO_MAX` unknowns by the Schur complement onto the body unknowns (:mod:`.schur`: one
particle Krylov solve per row of a body that may touch particles, plus one; the same blocks, never the
particle block densely; ``VBDConfig.adjoint_coupled_solve``). The dense assembly:

Row k of ∂R/∂x, ∂R/∂P and ∂R/∂v (the contact slots' velocities) come from the particle residual's
Warp adjoint seeded with the unit row k (3 × particles launches: the particle adjoint's Hessian
products, their anchor and slot-velocity adjoints kept); M_rigid from
``RigidStepAdjoint._jacobian``; the attachments' G, its blocks and parameter derivatives in
closed form (:func:`_coupling_blocks`, :func:`_coupling_contract`); the contacts' G by the Warp
adjoint of :func:`_contact_wrenches` (6 × bodies launches for its rows, one for its contraction: the
friction's λ = k_c d(x) differentiated, as the particle contacts'). Then μ's particle part goes through the
particle adjoint's contraction and its body part through the rigid adjoint's, so every parameter
either of them differentiates gets its gradient, and the attachments' stiffness, damping and body
points theirs from both sides. Graph capture: the record copies, the backward only launches.

Joints (and their drives, springs and limits) are the rigid Jacobian's: its λ rows and columns sit in
M's body block as they are (the locked rows ρ read the bodies only), and the rows' multipliers λ*,
at which M_rigid is taken (the curvature Σ λ ∂²ρ), are the least-squares fit of the body rows with
the coupling wrenches among their forces, min ‖(F + G)(x*) − Jᵀλ‖ (:meth:`CoupledStepAdjoint._multipliers`,
:func:`_coupling_wrenches`): the joints carry the particles the bodies hold. (The fit matters only
where ρ curves along the free motion: a hinge's pendulum stiffness; a prismatic's rows are linear in
its slide, so a slider's gradients do not read λ* at all.)

Hard attachments. A hard one's augmented Lagrangian (:mod:`newton_vbd.energies.attachment`) stops
moving only where C = 0, so its free particle rides the body, x_p = X* p_local, and its multiplier is
the particle's residual without it: R_p + λ = 0, the force −R_p (inertia, elements, gravity, other
contacts) its body takes at P. So the step's limit has no unknown x_p: its row R_p = 0 is replaced by
the wrench (−R_p, r × (−R_p)), r = P − c, in its body's rows. The record takes the particle as free
without the attachment's term (:func:`_release_held`), M is assembled as if x_p were an unknown, and
then reduced to the true unknowns: its columns folded into the body's, ∂x_p/∂(Δc, δθ) = (I, −[r]×)
(:func:`_fold_held_columns`), its rows into the body's rows as −(I, [r]×) R_p, plus the lever's turn
∂(r × f)/∂δθ = [f]×[r]× (:func:`_fold_held_rows`), its own rows identity rows. Its ā + v̄/h is its
body's right-hand side (:func:`_held_seed`); after the solve its multiplier in the particle
contraction is −(μ_f + μ_τ × r) (:func:`_held_multipliers`: every parameter its row reads gets that
share), and its body point the explicit share (:func:`_held_contract`).

Adaptive substeps (``max_substeps > 1``): :class:`~.step.SubstepRecords` over coupled records, each
allocated before the step and filled as its substep ends (the rigid record split into allocate and
fill as the particle one is); the backward walks the kept level's substeps in reverse, each this
implicit adjoint of its converged substep.

Divide and Truncate (``rigid_soft_dat``): a step that no pass of DAT cut (its initial guess's, every
iteration's; ``RigidSoftTruncation.step_truncated``) is the step without DAT and is differentiated;
one that any pass cut raises at its backward (outside a capture; inside one ``stats["truncated"]``
counts it). Beside dynamic bodies the last iteration's count is not enough: sweeps after a cut do not
bring the coupled step back to its root (measured, benchmarks/RESULTS.md).

Scope (:meth:`CoupledStepAdjoint.unsupported` names the rest): soft and hard attachments to dynamic
bodies (a hard one holding a free particle of its own) and body–particle contacts with them, bodies on
joints or free, with or without body–shape contacts, substeps, DAT where it cut nothing, any number of
particles (by default dense up to N = 256, the Schur complement past it); not a fixed particle
hard-attached to a dynamic body (a pin), nor more than 600 body unknowns (6 × (bodies + joints): the
dense body block both solves keep).
"""

from __future__ import annotations

import numpy as np
import warp as wp
from newton import ParticleFlags

from ..energies.contact import shape_contact_particle_force
from ..rigid.math import body_com_world
from ..types import MODULE_OPTIONS, AttachmentData, ContactData, ShapeContactData, is_free
from .rigid import (
    MAX_UNKNOWNS,
    ROWS,
    _account,
    _accumulate,
    _lu_solve,
    _moved,
    _solve_multipliers,
    _view,
    kkt_inertia_rows,
    kkt_residual,
)
from .step import STAT_NAMES, SubstepRecords, _shallow, read_stats

DENSE_AUTO_MAX = 256
"""``adjoint_coupled_solve="auto"`` solves densely up to this many unknowns (N), by the Schur complement
past it. The measured crossover is the same on the CPU and an H200 (benchmarks/RESULTS.md, issue 31):
the 228-unknown gripper is faster dense (CPU 55 vs 74 ms a backward step, H200 110 vs 173), the
300-unknown pad by Schur (CPU 59 vs 100 ms, H200 123 vs 278)."""

wp.set_module_options(MODULE_OPTIONS)


@wp.func
def _coupled(a: int, att: AttachmentData, solved: wp.array[wp.int32]) -> bool:
    """Attachment a is enabled, soft and on a solved body."""
    b = att.body[a]
    if b < 0 or not att.enabled[a] or wp.isinf(att.stiffness[a]):
        return False
    return solved[b] != 0


@wp.func
def _skew(r: wp.vec3) -> wp.mat33:
    return wp.mat33(0.0, -r[2], r[1], r[2], 0.0, -r[0], -r[1], r[0], 0.0)


@wp.func
def _held(a: int, att: AttachmentData, held: wp.array[wp.int32]) -> bool:
    """Attachment a is the hard one that holds its particle on a solved body (:func:`_release_held`)."""
    return held[att.particle[a]] == a + 1


@wp.kernel
def _release_held(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],  # the model's
    solved: wp.array[wp.int32],
    # In and out (the record's):
    contacts: ContactData,
    flags: wp.array[wp.int32],
    held_kinematic: wp.array[wp.int32],
    # Out:
    held_out: wp.array[wp.int32],
):
    """A free particle hard-attached to a solved body rides it, x_p = X* p_local: the record's residual
    takes it as free again (its flag restored, the kinematic hold undone) without the attachment's
    term (ρ = 0, λ = 0), so its row is R_p, the force −R_p its attachment passes to the body, and
    ``held_out[p]`` names the attachment (index + 1) whose body the backward folds its row and column
    into (:func:`_fold_held_columns`, :func:`_fold_held_rows`)."""
    a = wp.tid()
    att = contacts.attachments
    p, b = att.particle[a], att.body[a]
    if not att.enabled[a] or not wp.isinf(att.stiffness[a]) or not is_free(p, mass, particle_flags):
        return
    if solved[b] == 0:
        return
    flags[p] = particle_flags[p]
    held_kinematic[p] = 0
    held_out[p] = a + 1
    att.rho[a] = 0.0
    att.multiplier[a] = wp.vec3(0.0)


@wp.func
def _lever(a: int, att: AttachmentData, body_q: wp.array[wp.transform], body_com: wp.array[wp.vec3]) -> wp.vec3:
    """r = P − c of attachment a at its body's pose: the anchor P = X p_local about the COM."""
    X = body_q[att.body[a]]
    return wp.transform_point(X, att.local[a]) - body_com_world(X, body_com[att.body[a]])


@wp.kernel
def _held_seed(
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],  # X*
    body_com: wp.array[wp.vec3],
    # In and out:
    b_particles: wp.array[wp.vec3],  # ā + v̄/h: a held particle's moved to its body
    b_bodies: wp.array[wp.spatial_vector],
    # Out:
    g_out: wp.array[wp.vec3],  # a held particle's ā + v̄/h (its body point's explicit share)
):
    """x_p = X* p_local moves with the body's tangent by Δc + δθ × r: b_body += (g, r × g), g = ā + v̄/h."""
    a = wp.tid()
    if not _held(a, att, held):
        return
    p = att.particle[a]
    g = b_particles[p]
    g_out[a] = g
    wp.atomic_add(b_bodies, att.body[a], wp.spatial_vector(g, wp.cross(_lever(a, att, body_q, body_com), g)))
    b_particles[p] = wp.vec3(0.0)


@wp.kernel
def _fold_held_columns(
    n3: int,
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    # In and out:
    M: wp.array2d[wp.float64],
):
    """Row i of M (one thread): a held particle's columns ∂F_i/∂x_p go to its body's, ∂x_p/∂(Δc, δθ) =
    (I, −[r]×): (g, r × g); the particle's columns are zeroed."""
    i = wp.tid()
    for a in range(att.particle.shape[0]):
        if not _held(a, att, held):
            continue
        p = att.particle[a]
        g = wp.vec3(float(M[i, 3 * p]), float(M[i, 3 * p + 1]), float(M[i, 3 * p + 2]))
        t = wp.cross(_lever(a, att, body_q, body_com), g)
        col = n3 + 6 * att.body[a]
        for k in range(3):
            M[i, col + k] = M[i, col + k] + wp.float64(g[k])
            M[i, col + 3 + k] = M[i, col + 3 + k] + wp.float64(t[k])
            M[i, 3 * p + k] = wp.float64(0.0)


@wp.kernel
def _fold_held_rows(
    n3: int,
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    residual: wp.array[wp.vec3],  # R at x*: a held particle's R_p (the force −R_p on its body)
    lever: int,  # 0: the lever's turn left out (a test's drop)
    # In and out:
    M: wp.array2d[wp.float64],
):
    """Column j of M (one thread): a held particle's rows leave R_p = 0 and enter its body's as the
    wrench (f, r × f), f = −R_p: body rows −= (d, r × d) with d its rows' entries, plus the lever's
    turn ∂(r × f)/∂δθ = [f]×[r]× in the torque rows; the particle's rows become identity rows."""
    j = wp.tid()
    for a in range(att.particle.shape[0]):
        if not _held(a, att, held):
            continue
        p = att.particle[a]
        r = _lever(a, att, body_q, body_com)
        d = wp.vec3(float(M[3 * p, j]), float(M[3 * p + 1, j]), float(M[3 * p + 2, j]))
        t = wp.cross(r, d)
        row = n3 + 6 * att.body[a]
        for k in range(3):
            M[row + k, j] = M[row + k, j] - wp.float64(d[k])
            M[row + 3 + k, j] = M[row + 3 + k, j] - wp.float64(t[k])
            value = wp.float64(0.0)
            if j == 3 * p + k:
                value = wp.float64(1.0)
            M[3 * p + k, j] = value
        if lever != 0 and j >= row + 3 and j < row + 6:
            T = _skew(-residual[p]) * _skew(r)
            for k in range(3):
                M[row + 3 + k, j] = M[row + 3 + k, j] + wp.float64(T[k, j - row - 3])


@wp.kernel
def _held_multipliers(
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    neg_mu: wp.array2d[float],
    # Out:
    lam: wp.array[wp.vec3],
):
    """A held particle's row R_p is its body's −(I, [r]×) R_p: its multiplier in the particle
    contraction is −w, w = μ_f + μ_τ × r (θ̄ −= (∂F/∂θ)ᵀ μ through the residual's adjoint)."""
    a = wp.tid()
    if not _held(a, att, held):
        return
    b = att.body[a]
    mu_f = -wp.vec3(neg_mu[0, 6 * b], neg_mu[0, 6 * b + 1], neg_mu[0, 6 * b + 2])
    mu_t = -wp.vec3(neg_mu[0, 6 * b + 3], neg_mu[0, 6 * b + 4], neg_mu[0, 6 * b + 5])
    lam[att.particle[a]] = -(mu_f + wp.cross(mu_t, _lever(a, att, body_q, body_com)))


@wp.kernel
def _held_contract(
    att: AttachmentData,
    held: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    residual: wp.array[wp.vec3],
    neg_mu: wp.array2d[float],
    g: wp.array[wp.vec3],  # ā + v̄/h at the held particle (:func:`_held_seed`)
    adj_x: wp.array[wp.vec3],  # the particle contraction's x slot
    lever: int,  # 0: the lever's share left out (a test's drop)
    # Out (accumulated):
    adj_local: wp.array[wp.vec3],
):
    """x_p = X* p_local with X* an unknown's function (M's δ columns): the body point's explicit share,
    P̄ = ā + v̄/h + x̄_p (the rows that read x_p, the held rows' −w included) + μ_τ × f (the lever of
    f = −R_p), into p_local."""
    a = wp.tid()
    if not _held(a, att, held):
        return
    p, b = att.particle[a], att.body[a]
    mu_t = -wp.vec3(neg_mu[0, 6 * b + 3], neg_mu[0, 6 * b + 4], neg_mu[0, 6 * b + 5])
    P_bar = g[a] + adj_x[p]
    if lever != 0:
        P_bar -= wp.cross(mu_t, residual[p])
    adj_local[a] = adj_local[a] + wp.quat_rotate_inv(wp.transform_get_rotation(body_q[b]), P_bar)


@wp.kernel
def _dynamic_anchors(att: AttachmentData, solved: wp.array[wp.int32], body_q: wp.array[wp.transform]):
    """Each coupled attachment's anchor P at its body's end pose X* (the rows' linearization point)."""
    a = wp.tid()
    if _coupled(a, att, solved):
        att.anchor[a] = wp.transform_point(body_q[att.body[a]], att.local[a])


@wp.func
def _dynamic_slot(slot: int, shapes: ShapeContactData, solved: wp.array[wp.int32]) -> bool:
    """Slot ``slot`` is in use and on a solved body."""
    p = slot // shapes.capacity
    if slot - p * shapes.capacity >= wp.min(shapes.count[p], shapes.capacity):
        return False
    b = shapes.body[slot]
    if b < 0:
        return False
    return solved[b] != 0


@wp.kernel
def _dynamic_slot_velocities(
    shapes: ShapeContactData, solved: wp.array[wp.int32], body_q: wp.array[wp.transform], dt: float
):
    """A dynamic slot's velocity (P − point)/h with P = X* p_local, its point carried to the end pose
    (what the forward's follow_dynamic_bodies converges to)."""
    slot = wp.tid()
    if _dynamic_slot(slot, shapes, solved):
        b = shapes.body[slot]
        shapes.velocity[slot] = (wp.transform_point(body_q[b], shapes.local[slot]) - shapes.point[slot]) / dt


@wp.kernel
def _dynamic_slot_grads(
    shapes: ShapeContactData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],  # X*
    dt: float,
    adj_point: wp.array[wp.vec3],
    adj_velocity: wp.array[wp.vec3],
    adj_local: wp.array[wp.vec3],  # empty: the body point held (VBDConfig.adjoint_contact_records)
):
    """v = (X* p_local − point)/h of a dynamic slot is an unknown's function (M's δ columns): its
    adjoint's share goes to the step-start point (−v̄/h) and to the body point p_local (R*ᵀ v̄/h, which
    :mod:`.records` carries to the detection's input), the rest is the matrix's."""
    slot = wp.tid()
    if _dynamic_slot(slot, shapes, solved):
        v_bar = adj_velocity[slot] / dt
        adj_point[slot] = adj_point[slot] - v_bar
        if adj_local.shape[0] > 0:
            q = wp.transform_get_rotation(body_q[shapes.body[slot]])
            adj_local[slot] = adj_local[slot] + wp.quat_rotate_inv(q, v_bar)
        adj_velocity[slot] = wp.vec3(0.0)


@wp.kernel(module="unique", module_options={**MODULE_OPTIONS, "enable_backward": True})
def _contact_wrenches(
    solved: wp.array[wp.int32],
    body_com: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],  # x*
    delta: wp.array[wp.spatial_vector],  # the bodies' moves (0: the linearization point)
    contacts: ContactData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    # Out:
    F: wp.array[float],  # the body rows, 6 a body
):
    """G of the body–particle contacts: minus the force on the slot's particle, at the shape point
    P = X p_local carried by the moved body, with its torque about the moved COM (the forward's
    couple_shape_contacts, as a function of the bodies' moves and the particles)."""
    slot = wp.tid()
    shapes = contacts.shapes
    if not _dynamic_slot(slot, shapes, solved):
        return
    b = shapes.body[slot]
    X = _moved(body_q[b], body_com[b], delta[b])
    P = wp.transform_point(X, shapes.local[slot])
    f = -shape_contact_particle_force(slot, x, x_prev, P, P - shapes.point[slot], contacts, dt)
    t = wp.cross(P - body_com_world(X, body_com[b]), f)
    for i in range(3):
        wp.atomic_add(F, 6 * b + i, f[i])
        wp.atomic_add(F, 6 * b + 3 + i, t[i])


@wp.kernel
def _count_truncated(truncated: wp.array[wp.int32], count: wp.array[wp.int32]):
    if truncated[0] != 0:
        count[0] = count[0] + 1


@wp.kernel
def _unit_row(k: int, seed: wp.array[float]):
    i = wp.tid()
    seed[i] = 0.0
    if i == k:
        seed[i] = 1.0


@wp.kernel
def _body_seed(neg_mu: wp.array2d[float], seed: wp.array[float]):
    i = wp.tid()
    seed[i] = neg_mu[0, i]


@wp.kernel
def _body_row(
    row: int,
    adj_x: wp.array[wp.vec3],  # ∂G_row/∂x
    adj_delta: wp.array[wp.spatial_vector],  # ∂G_row/∂δ
    mass: wp.array[float],
    flags: wp.array[wp.int32],
    # Out:
    M: wp.array2d[wp.float64],
):
    """Add G's row ``row`` (a body row) of the particle and body columns into M (the joints' multiplier
    columns past them: G does not read λ)."""
    j = wp.tid()
    n3 = adj_x.shape[0] * 3
    if j < n3:
        if is_free(j // 3, mass, flags):
            M[row, j] = M[row, j] + wp.float64(adj_x[j // 3][j % 3])
        return
    b = (j - n3) // 6
    if b < adj_delta.shape[0]:
        M[row, j] = M[row, j] + wp.float64(adj_delta[b][(j - n3) % 6])


@wp.kernel
def _unit(k: int, seed: wp.array[wp.vec3]):
    i = wp.tid()
    v = wp.vec3(0.0)
    if i == k // 3:
        v[k % 3] = 1.0
    seed[i] = v


@wp.kernel
def _particle_row(
    k: int,
    hp: wp.array[wp.vec3],  # row k of ∂R/∂x (the residual's adjoint seeded with e_k)
    adj_anchor: wp.array[wp.vec3],  # row k of ∂R/∂P
    adj_velocity: wp.array[wp.vec3],  # row k of ∂R/∂v of the contact slots
    dt: float,
    mass: wp.array[float],
    flags: wp.array[wp.int32],
    shapes: ShapeContactData,
    att: AttachmentData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    # Out:
    M: wp.array2d[wp.float64],
):
    """Row k of M (a particle row): its particle columns (identity for a fixed particle, zero in a fixed
    particle's columns), then (thread 3n) its bodies' columns ∂R_k/∂P ∂P/∂(Δc, δθ) = (P̄, r × P̄)."""
    j = wp.tid()
    n3 = hp.shape[0] * 3
    p = k // 3
    if j < n3:
        value = wp.float64(hp[j // 3][j % 3])
        if not is_free(p, mass, flags):
            value = wp.float64(0.0)
            if j == k:
                value = wp.float64(1.0)
        elif not is_free(j // 3, mass, flags):
            value = wp.float64(0.0)
        M[k, j] = value
        return
    if not is_free(p, mass, flags):
        return
    for a in range(att.particle.shape[0]):
        if not _coupled(a, att, solved):
            continue
        b = att.body[a]
        g = adj_anchor[a]
        r = att.anchor[a] - body_com_world(body_q[b], body_com[b])
        t = wp.cross(r, g)
        col = n3 + 6 * b
        for i in range(3):
            M[k, col + i] = M[k, col + i] + wp.float64(g[i])
            M[k, col + 3 + i] = M[k, col + 3 + i] + wp.float64(t[i])
    for slot in range(adj_velocity.shape[0]):  # v = (X p_local − point)/h: ∂v/∂(Δc, δθ) = (I, −[r]×)/h
        if not _dynamic_slot(slot, shapes, solved):
            continue
        b = shapes.body[slot]
        g = adj_velocity[slot] / dt
        X = body_q[b]
        r = wp.transform_point(X, shapes.local[slot]) - body_com_world(X, body_com[b])
        t = wp.cross(r, g)
        col = n3 + 6 * b
        for i in range(3):
            M[k, col + i] = M[k, col + i] + wp.float64(g[i])
            M[k, col + 3 + i] = M[k, col + 3 + i] + wp.float64(t[i])


@wp.kernel
def _rigid_block(n3: int, M_rigid: wp.array2d[wp.float64], M: wp.array2d[wp.float64]):
    i, j = wp.tid()
    M[n3 + i, n3 + j] = M_rigid[i, j]


@wp.func
def _force(a: int, att: AttachmentData, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], dt: float):
    """(C, C₀, g) of attachment a."""
    p = att.particle[a]
    C = x[p] - att.anchor[a]
    C0 = x_prev[p] - att.anchor_start[a]
    return C, C0, att.stiffness[a] * C + (att.damping[a] / dt) * (C - C0)


@wp.func
def _attachment_blocks(
    a: int,
    att: AttachmentData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
):
    """(s, [r]×, [g]×[r]× + s [r]×[r]×) of soft attachment a: G's blocks (:func:`_coupling_blocks`)."""
    s = att.stiffness[a] + att.damping[a] / dt
    _C, _C0, g = _force(a, att, x, x_prev, dt)
    b = att.body[a]
    R = _skew(att.anchor[a] - body_com_world(body_q[b], body_com[b]))
    return s, R, _skew(g) * R + s * (R * R)


@wp.func
def add_attachment_body_block(M: wp.array2d[wp.float64], row: int, s: float, R: wp.mat33, T: wp.mat33):
    """A soft attachment's G block in its body's own columns, at M[row : row + 6, row : row + 6]:
    ∂(g, r × g)/∂Δc = −s (I, [r]×), ∂/∂δθ = (s [r]×, T) (:func:`_attachment_blocks`)."""
    for i in range(3):
        for j in range(3):
            eye = 0.0
            if i == j:
                eye = s
            M[row + i, row + j] = M[row + i, row + j] - wp.float64(eye)
            M[row + i, row + 3 + j] = M[row + i, row + 3 + j] + wp.float64(s * R[i, j])
            M[row + 3 + i, row + j] = M[row + 3 + i, row + j] - wp.float64(s * R[i, j])
            M[row + 3 + i, row + 3 + j] = M[row + 3 + i, row + 3 + j] + wp.float64(T[i, j])


@wp.kernel
def _coupling_blocks(
    mass: wp.array[float],
    flags: wp.array[wp.int32],
    att: AttachmentData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    # Out:
    M: wp.array2d[wp.float64],
):
    """G's blocks in the body rows (one thread): ∂(g, r × g)/∂x_p = s (I, [r]×), ∂/∂Δc = −s (I, [r]×),
    ∂/∂δθ = (s [r]×, [g]×[r]× + s [r]×[r]×), s = k + k_d/h (P moves by Δc + δθ × r, r by δθ × r)."""
    n3 = x.shape[0] * 3
    for a in range(att.particle.shape[0]):
        if not _coupled(a, att, solved):
            continue
        p, b = att.particle[a], att.body[a]
        s, R, T = _attachment_blocks(a, att, body_q, body_com, x, x_prev, dt)
        row = n3 + 6 * b
        if is_free(p, mass, flags):
            for i in range(3):
                for j in range(3):
                    eye = 0.0
                    if i == j:
                        eye = s
                    M[row + i, 3 * p + j] = M[row + i, 3 * p + j] + wp.float64(eye)
                    M[row + 3 + i, 3 * p + j] = M[row + 3 + i, 3 * p + j] + wp.float64(s * R[i, j])
        add_attachment_body_block(M, row, s, R, T)


@wp.kernel
def _coupling_wrenches(
    att: AttachmentData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    held: wp.array[wp.int32],  # the particles hard attachments hold (:func:`_release_held`)
    residual: wp.array[wp.vec3],  # R at x*: a held particle's force on its body is −R_p
    contact_wrenches: wp.array[float],  # G of the body–particle contacts at x* (6 a body; empty: none)
    # In and out:
    F: wp.array2d[float],  # [1, rigid unknowns]: the rigid rows at (x*, λ = 0); G added to the body rows
):
    """F + G at x*, one thread: the attachments' reactions (g, r × g) (a hard one's g = −R_p) and the
    contacts' wrenches, so the multipliers' least-squares fit reads every force on the bodies."""
    for a in range(att.particle.shape[0]):
        b = att.body[a]
        g = wp.vec3(0.0)
        if _held(a, att, held):
            g = -residual[att.particle[a]]
        elif _coupled(a, att, solved):
            _C, _C0, g = _force(a, att, x, x_prev, dt)
        else:
            continue
        t = wp.cross(_lever(a, att, body_q, body_com), g)
        for i in range(3):
            F[0, 6 * b + i] = F[0, 6 * b + i] + g[i]
            F[0, 6 * b + 3 + i] = F[0, 6 * b + 3 + i] + t[i]
    for r in range(contact_wrenches.shape[0]):
        F[0, r] = F[0, r] + contact_wrenches[r]


@wp.kernel
def _solve_coupled(
    M: wp.array2d[wp.float64],
    b_particles: wp.array[wp.vec3],
    b_bodies: wp.array[wp.spatial_vector],
    # Scratch:
    A: wp.array2d[wp.float64],
    x: wp.array[wp.float64],
    # Out:
    lam: wp.array[wp.vec3],  # μ's particle part (the particle adjoint's λ)
    neg_mu: wp.array2d[float],  # [1, rigid unknowns]: −μ's body part (the rigid adjoint's seed)
):
    """Mᵀ μ = b, one thread, float64 LU."""
    n = M.shape[0]
    n3 = b_particles.shape[0] * 3
    nd = b_bodies.shape[0] * 6
    for i in range(n):
        for j in range(n):
            A[i, j] = M[j, i]
        x[i] = wp.float64(0.0)
        if i < n3:
            x[i] = wp.float64(b_particles[i // 3][i % 3])
        elif i - n3 < nd:
            x[i] = wp.float64(b_bodies[(i - n3) // 6][(i - n3) % 6])
    _lu_solve(A, x, n)
    for p in range(b_particles.shape[0]):
        lam[p] = wp.vec3(float(x[3 * p]), float(x[3 * p + 1]), float(x[3 * p + 2]))
    for r in range(n - n3):
        neg_mu[0, r] = -float(x[n3 + r])


@wp.kernel
def _coupling_contract(
    att: AttachmentData,
    solved: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    neg_mu: wp.array2d[float],
    # In and out:
    adj_anchor: wp.array[wp.vec3],  # the particle contraction's P̄: moved to the body point, then zeroed
    # Out (accumulated):
    adj_stiffness: wp.array[float],
    adj_damping: wp.array[float],
    adj_x_prev: wp.array[wp.vec3],
    adj_anchor_start: wp.array[wp.vec3],
    adj_local: wp.array[wp.vec3],
):
    """θ̄ −= (∂G/∂θ)ᵀ μ_b per attachment, w = μ_f + μ_τ × r: k̄ −= w·C, k̄_d −= w·(C − C₀)/h,
    x̄ᵗ_p += (k_d/h) w, P̄ᵗ −= (k_d/h) w; the end anchor P = X* p_local is an unknown's function
    (its δ columns are M's): P̄ (the particle rows' and G's, s w + μ_τ × g) goes to p_local only."""
    a = wp.tid()
    if not _coupled(a, att, solved):
        return
    p, b = att.particle[a], att.body[a]
    mu_f = -wp.vec3(neg_mu[0, 6 * b], neg_mu[0, 6 * b + 1], neg_mu[0, 6 * b + 2])
    mu_t = -wp.vec3(neg_mu[0, 6 * b + 3], neg_mu[0, 6 * b + 4], neg_mu[0, 6 * b + 5])
    X = body_q[b]
    r = att.anchor[a] - body_com_world(X, body_com[b])
    w = mu_f + wp.cross(mu_t, r)
    C, C0, g = _force(a, att, x, x_prev, dt)
    kd_h = att.damping[a] / dt
    adj_stiffness[a] = adj_stiffness[a] - wp.dot(w, C)
    adj_damping[a] = adj_damping[a] - wp.dot(w, C - C0) / dt
    wp.atomic_add(adj_x_prev, p, kd_h * w)
    adj_anchor_start[a] = adj_anchor_start[a] - kd_h * w
    P_bar = adj_anchor[a] + (att.stiffness[a] + kd_h) * w + wp.cross(mu_t, g)
    adj_local[a] = adj_local[a] + wp.quat_rotate_inv(wp.transform_get_rotation(X), P_bar)
    adj_anchor[a] = wp.vec3(0.0)


class _CoupledRecord:
    """One coupled step's records: the particle adjoint's (``p``) and the rigid one's (``r``)."""

    def __init__(self, p, r):
        self.p, self.r = p, r

    @property
    def state_in(self):
        return self.p.state_in


class _CoupledSubsteps(SubstepRecords):
    """:class:`~.step.SubstepRecords` of coupled substeps: the intermediate states' ``body_f`` are copies
    of the step's (as their ``particle_f``), so their adjoints add up into the step's."""

    def _backward_level(self, level: int) -> None:
        scratch = [r.state_in for r in self.records[level][1:]]
        wrenches = [s.body_f for s in scratch if s.body_f is not None and s.body_f.requires_grad]
        wrenches = list({id(f): f for f in wrenches}.values())
        for f in wrenches:
            f.grad.zero_()
        super()._backward_level(level)
        f_in = self.state_in.body_f
        if f_in is not None and f_in.requires_grad and f_in.grad is not None:
            for f in wrenches:
                wp.launch(_accumulate, dim=f.shape[0], inputs=[f.grad], outputs=[f_in.grad], device=self.adjoint.device)


def _grad_or(array, scratch):
    if array is not None and array.requires_grad and array.grad is not None:
        return array.grad
    return scratch


class CoupledStepAdjoint:
    """The backward of taped steps of particles coupled to dynamic bodies (module docstring): the
    particle adjoint (``.particles``, a :class:`~.step.StepAdjoint`) and the rigid one (``.rigid``, a
    :class:`~.rigid.RigidStepAdjoint`) share one dense solve."""

    def __init__(self, particle_adjoint, rigid_adjoint, coupled_bodies: np.ndarray):
        """``coupled_bodies``: the solved bodies that may couple to particles (:func:`.schur.coupled_bodies`),
        whose rows the Schur solve runs particle solves for."""
        self.particles, self.rigid = particle_adjoint, rigid_adjoint
        self.model, self.device = model, dev = particle_adjoint.model, particle_adjoint.device
        n = model.particle_count
        self.n3 = 3 * n
        self.n = self.n3 + rigid_adjoint.n
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._hp = z(n, wp.vec3)
        self._lam = z(n, wp.vec3)
        count = int(model.attachment_particle_body_count or 0)
        self._anchor_grad = z(count, wp.vec3)
        self._held_g = z(count, wp.vec3)
        self._residual = z(n, wp.vec3)
        self._scratch = {name: z(count, float) for name in ("stiffness", "damping")}
        self._scratch["x_prev"] = z(n, wp.vec3)
        self._scratch["local"] = z(count, wp.vec3)
        nb = model.body_count
        self.shapes = particle_adjoint.bodies  # body–particle contacts: their slots' adjoints are kept
        slots = particle_adjoint.particles.contacts.data.shapes.point.shape[0] if self.shapes else 0
        self._velocity_grad = z(slots, wp.vec3)
        self._F = z(6 * nb, float)
        self._seed_F = z(6 * nb, float)
        self._no_wrenches = z(0, float)
        self._no_local_grad = z(0, wp.vec3)
        self._no_held = z(n, wp.int32)
        self._truncated = z(1, wp.int32)
        self._adj_x = z(n, wp.vec3)
        self._adj_delta = z(nb, wp.spatial_vector)
        self._delta0 = z(nb, wp.spatial_vector)
        self.last_record_nbytes = 0
        self.dropped: set[str] = set()
        self._pending = None  # (state_in, control, contacts) of the step being recorded: the records' shapes
        self._coupled_bodies = coupled_bodies
        self._dense = self._schur = None
        mode = particle_adjoint.config.adjoint_coupled_solve
        self.use("dense" if mode == "dense" or (mode == "auto" and self.n <= DENSE_AUTO_MAX) else "schur")

    def use(self, solve: str) -> None:
        """Solve the coupled system densely (``"dense"``) or by the Schur complement onto the bodies
        (``"schur"``) from the next backward on; ``VBDConfig.adjoint_coupled_solve`` picks the first
        (tests switch a built scene; allocates, so not inside a graph capture)."""
        if solve not in ("dense", "schur"):
            raise ValueError(f"the coupled adjoint solves 'dense' or 'schur', got {solve!r}")
        if solve == "dense" and self._dense is None:
            z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=self.device)  # noqa: E731
            self._dense = True
            self._M = z((self.n, self.n), wp.float64)
            self._A = z((self.n, self.n), wp.float64)
            self._x = z(self.n, wp.float64)
            self._e = z(self.model.particle_count, wp.vec3)
        if solve == "schur" and self._schur is None:
            from .schur import SchurSolve

            self._schur = SchurSolve(self, self._coupled_bodies)
        self.solve = solve
        """The solve the next backward uses: ``"dense"`` or ``"schur"``."""

    TERMS = ("coupling", "turn", "lever", "complement")
    """The terms :meth:`drop` leaves out: ``"coupling"`` (G in the multipliers' fit), ``"turn"`` (a held
    particle's lever r = P − c turning with its body, [f]×[r]× in M), ``"lever"`` (r's share of the
    body point's adjoint, μ_τ × f) and, in the Schur solve (:mod:`.schur`), ``"complement"`` (its
    correction Bcᵀ A⁻ᵀ Cᵀ of the body block and Bcᵀ A⁻ᵀ b of its right-hand side, and the refinement
    that would restore them)."""

    def drop(self, term: str, dropped: bool = True) -> None:
        """Leave a term out (tests: each term moves a gradient): one of :attr:`TERMS`, or any of
        :attr:`RigidStepAdjoint.TERMS` (passed on to the rigid adjoint)."""
        if term in self.TERMS:
            (self.dropped.add if dropped else self.dropped.discard)(term)
        else:
            self.rigid.drop(term, dropped)

    @property
    def stats(self) -> dict[str, float]:
        """Counters since construction (or :meth:`reset_stats`), as the rigid adjoint's: ``steps`` and
        ``diverged`` (a non-finite solve); the dense solve has no iterations or residual to report, the
        Schur solve (:mod:`.schur`) its particle solves': ``solves``, ``iterations`` (in all),
        ``max_relative_residual`` and ``unconverged``, as the particle adjoint's.
        With DAT, ``truncated``: backward steps whose forward DAT cut (any pass of the step: not
        differentiated; outside a capture their backward raises)."""
        stats = self.rigid.stats
        if self.particles.dat is not None:
            stats["truncated"] = int(self._truncated.numpy()[0])
        if self._schur is not None:  # its particle solves: how many, their iterations and residuals
            schur = read_stats(self._schur._stats, STAT_NAMES)
            stats["solves"] = schur["steps"]
            for name in ("iterations", "max_relative_residual", "unconverged"):
                stats[name] = schur[name]
            stats["diverged"] += schur["diverged"]
        return stats

    def reset_stats(self) -> None:
        self.rigid.reset_stats()
        self._truncated.zero_()
        if self._schur is not None:
            self._schur._stats.zero_()

    @staticmethod
    def unsupported(solver) -> list[str]:
        """What a taped coupled step cannot differentiate yet (host reads; at construction)."""
        from .rigid import RigidStepAdjoint

        rigid, model, config = solver.rigid, solver.model, solver.config
        named = RigidStepAdjoint.unsupported(rigid, config)
        named = [what for what in named if "KKT unknowns" not in what]
        body_unknowns = ROWS * (rigid.body_count + rigid.joints.count)
        unknowns = 3 * model.particle_count + body_unknowns
        if body_unknowns > MAX_UNKNOWNS:
            named.append(
                f"{rigid.body_count} bodies and {rigid.joints.count} joints beside particles ({body_unknowns} body "
                f"unknowns, 6 × (bodies + joints), > {MAX_UNKNOWNS}: the coupled backward's dense body block, "
                "which its Schur complement keeps)"
            )
        elif unknowns > MAX_UNKNOWNS and config.adjoint_coupled_solve == "dense":
            named.append(
                f"{model.particle_count} particles beside {rigid.body_count} bodies and {rigid.joints.count} joints "
                f"({unknowns} coupled unknowns > {MAX_UNKNOWNS}: the dense solve that "
                "VBDConfig.adjoint_coupled_solve='dense' asks for; 'auto' or 'schur' solve it by the Schur "
                "complement onto the bodies)"
            )
        if model.attachment_particle_body_count and solver._attached_to_dynamic_bodies():
            named += CoupledStepAdjoint._unsupported_holds(solver)
        return named

    @staticmethod
    def _unsupported_holds(solver) -> list[str]:
        """Hard attachments to dynamic bodies that do not hold a free particle of their own (host reads)."""
        model, rigid = solver.model, solver.rigid
        hard = np.isinf(model.attachment_particle_body_stiffness.numpy())
        hard &= model.attachment_particle_body_enabled.numpy().astype(bool)
        particle = model.attachment_particle_body_particle.numpy()
        on_solved = rigid._solved_host[model.attachment_particle_body_body.numpy()].astype(bool)
        flags = model.particle_flags.numpy()
        free = (model.particle_mass.numpy() > 0.0) & ((flags & int(ParticleFlags.ACTIVE)) != 0)
        named = []
        if (hard & on_solved & ~free[particle]).any():
            named.append(
                "a fixed particle hard-attached to a dynamic body (a pin of the body, not a particle it holds)"
            )
        holds = np.bincount(particle[hard], minlength=model.particle_count)
        if (holds[particle[hard & on_solved]] > 1).any():
            named.append("a particle held by more than one hard attachment, one of them to a dynamic body")
        return named

    def record(self, state_in, state_out, control, contacts, dt: float):
        """(backward, arrays) of the step that just ran (as :meth:`StepAdjoint.record`)."""
        self._pending = (state_in, control, contacts)
        rec = self.allocate()
        self.fill(rec, state_in, state_out, dt)
        return (lambda: self.backward(rec)), self.tape_arrays(state_in, state_out, rec)

    def substeps(self, levels: list[int], state_in, control, contacts) -> SubstepRecords:
        """Records for a step that :class:`newton_vbd.adaptive.AdaptiveStep` splits into ``levels`` (each
        kept substep recorded as it ends, as the particle adjoint's)."""
        self._pending = (state_in, control, contacts)
        return _CoupledSubsteps(self, levels)

    def allocate(self) -> _CoupledRecord:
        """An empty record of the pending step (:meth:`record`, :meth:`substeps`): allocations only."""
        state, control, contacts = self._pending
        rec = _CoupledRecord(self.particles.allocate(), self.rigid.allocate(state, control, contacts))
        rec.p.held_dynamic = self._no_held
        if self.model.attachment_particle_body_count and self.particles.attachments:
            rec.p.held_dynamic = wp.zeros(self.model.particle_count, dtype=wp.int32, device=self.device)
        return rec

    def fill(self, rec: _CoupledRecord, state_in, state_out, dt: float) -> None:
        """Copy the step (or substep) that just ran into ``rec`` (launches and copies only)."""
        P, R = self.particles, self.rigid
        P.fill(rec.p, state_in, state_out, dt)
        if P.dat is not None:  # beside dynamic bodies DAT must have cut nothing in the whole step
            wp.copy(rec.p.truncated, P.dat.step_truncated)
        R.fill(rec.r, state_in, state_out, self._pending[2], dt)
        if rec.p.held_dynamic is not self._no_held:  # hard attachments to dynamic bodies: riding particles
            wp.launch(
                _release_held,
                dim=self.model.attachment_particle_body_count,
                inputs=[self.model.particle_mass, self.model.particle_flags, R.rigid.bodies.solved],
                outputs=[rec.p.contacts, rec.p.flags, rec.p.held, rec.p.held_dynamic],
                device=self.device,
            )
        self.last_record_nbytes = P.last_record_nbytes + R.last_record_nbytes

    def tape_arrays(self, state_in, state_out, rec: _CoupledRecord) -> list[wp.array]:
        """The arrays a recorded step writes adjoints into: the particle adjoint's and the rigid one's."""
        arrays = self.particles.tape_arrays(state_in, state_out)
        return arrays + [
            a for a in self.rigid.tape_arrays(state_in, state_out, rec.r) if all(a is not b for b in arrays)
        ]

    def backward(self, rec: _CoupledRecord) -> None:
        P, R, model, dev = self.particles, self.rigid, self.model, self.device
        rec_p, rec_r = rec.p, rec.r
        solved = R.rigid.bodies.solved
        att = rec_p.contacts.attachments
        count = att.particle.shape[0] if att.particle is not None else 0
        if count:
            wp.launch(_dynamic_anchors, dim=count, inputs=[att, solved, rec_r.body_q], device=dev)
        shapes = rec_p.contacts.shapes
        slots = self._velocity_grad.shape[0]
        if slots:
            wp.launch(_dynamic_slot_velocities, dim=slots, inputs=[shapes, solved, rec_r.body_q, rec_p.dt], device=dev)
        adj_q_out, adj_qd_out, adj_q_in, elements = P._seed_rhs(rec_p)
        R._seed_outputs(rec_r)
        held = rec_p.held_dynamic
        body = [rec_r.body_q, model.body_com]  # X*, the COMs: the held particles' levers
        if count:  # a held particle's x_p = X* p_local: its ā + v̄/h is its body's; R_p at x*, its force
            wp.launch(
                _held_seed, dim=count, inputs=[att, held, *body], outputs=[P._b, R._seed, self._held_g], device=dev
            )
            P.diagonal_blocks(rec_p)  # (and the residual)
            wp.copy(self._residual, P._r)
        R._lam_1.zero_()
        R._lam_n.zero_()
        if R.nj:  # λ*: the body rows' multipliers at x*, the coupling wrenches G among their forces
            self._multipliers(rec_p, rec_r, att, count, slots)
        R._jacobian(rec_r, gather=True)  # M_rigid at (0, λ*)
        # The residual's adjoint with its anchor and slot-velocity slots kept (M's particle rows' body columns).
        contacts = _shallow(rec_p.contacts_detached)
        if count:
            contacts.attachments = _shallow(rec_p.contacts_detached.attachments)
            contacts.attachments.anchor = _view(att.anchor, self._anchor_grad)
        if slots:
            contacts.shapes = _shallow(rec_p.contacts_detached.shapes)
            contacts.shapes.velocity = _view(shapes.velocity, self._velocity_grad)
        s = P._scratch
        adj_inputs = [s["mass"], None, None, s["gravity"], P._no_adj_elements, P._no_adj_contacts]
        adj_inputs += [s["x_prev"], s["v_prev"], s["f_ext"], self._hp, 0.0, None]
        if self.solve == "schur":
            self._schur.solve(rec, contacts, adj_inputs)
        else:
            self._dense_solve(rec, contacts, adj_inputs)
        wp.launch(_account, dim=1, inputs=[R._neg_mu], outputs=[R._stats], device=dev)
        if P.dat is not None:  # outside a capture P._seed_rhs raised for it; inside, counted
            wp.launch(_count_truncated, dim=1, inputs=[rec_p.truncated], outputs=[self._truncated], device=dev)
        if not wp.get_device(dev).is_capturing:
            if self.solve == "schur":
                self._schur.check()
            if not np.isfinite(R._neg_mu.numpy()).all() or not np.isfinite(self._lam.numpy()).all():
                raise FloatingPointError(
                    "the adjoint solve of a coupled VBD step is singular or not finite; check that the step "
                    "converged (raise VBDConfig.iterations) and that the state has no NaN"
                )
        self._contract_all(rec, adj_q_out, adj_qd_out, adj_q_in, elements)

    def _dense_solve(self, rec, contacts, adj_inputs) -> None:
        """Mᵀ μ = b assembled densely (3 × particles residual-adjoint launches) and solved by one LU:
        μ's particle part into ``_lam``, −μ's body part into the rigid adjoint's ``_neg_mu``."""
        P, R, model, dev = self.particles, self.rigid, self.model, self.device
        rec_p, rec_r = rec.p, rec.r
        solved = R.rigid.bodies.solved
        att = rec_p.contacts.attachments
        count = att.particle.shape[0] if att.particle is not None else 0
        slots = self._velocity_grad.shape[0]
        held = rec_p.held_dynamic
        body = [rec_r.body_q, model.body_com]
        s = P._scratch
        self._M.zero_()
        wp.launch(_rigid_block, dim=(R.n, R.n), inputs=[self.n3, R._M], outputs=[self._M], device=dev)
        # The particle rows: the residual's adjoint seeded with each unit row, its anchor slot kept.
        row_inputs = [model.particle_mass, rec_p.flags, rec_p.contacts_detached.shapes, att, solved]
        row_inputs += [rec_r.body_q, model.body_com]
        for k in range(self.n3):
            wp.launch(_unit, dim=model.particle_count, inputs=[k], outputs=[self._e], device=dev)
            self._hp.zero_()
            self._anchor_grad.zero_()
            self._velocity_grad.zero_()
            P._launch_adjoint(rec_p, P._elements_detached, contacts, self._e, adj_inputs)
            wp.launch(
                _particle_row,
                dim=self.n3 + 1,
                inputs=[k, self._hp, self._anchor_grad, self._velocity_grad, rec_p.dt, *row_inputs],
                outputs=[self._M],
                device=dev,
            )
        if slots:  # the contacts' wrenches G: the body rows' particle and body columns
            for k in range(6 * model.body_count):
                wp.launch(_unit_row, dim=6 * model.body_count, inputs=[k], outputs=[self._seed_F], device=dev)
                self._adj_x.zero_()
                self._adj_delta.zero_()
                self._contact_wrenches(rec_p, rec_r, rec_p.contacts_detached, self._adj_x, s["x_prev"])
                wp.launch(
                    _body_row,
                    dim=self.n,
                    inputs=[self.n3 + k, self._adj_x, self._adj_delta, model.particle_mass, rec_p.flags],
                    outputs=[self._M],
                    device=dev,
                )
        wp.launch(
            _coupling_blocks,
            dim=1,
            inputs=[
                model.particle_mass,
                rec_p.flags,
                att,
                solved,
                rec_r.body_q,
                model.body_com,
                rec_p.x,
                rec_p.x_prev,
                rec_p.dt,
            ],
            outputs=[self._M],
            device=dev,
        )
        if count:  # the held particles ride their bodies: their columns and rows folded into the bodies'
            wp.launch(_fold_held_columns, dim=self.n, inputs=[self.n3, att, held, *body], outputs=[self._M], device=dev)
            wp.launch(
                _fold_held_rows,
                dim=self.n,
                inputs=[self.n3, att, held, *body, self._residual, int("turn" not in self.dropped)],
                outputs=[self._M],
                device=dev,
            )
        wp.launch(
            _solve_coupled,
            dim=1,
            inputs=[self._M, P._b, R._seed, self._A, self._x],
            outputs=[self._lam, R._neg_mu],
            device=dev,
        )

    def _contract_all(self, rec, adj_q_out, adj_qd_out, adj_q_in, elements) -> None:
        """θ̄ += −(∂F/∂θ)ᵀ μ: the particle rows' (the held ones' too, as their bodies' rows), G's, the rigid rows'."""
        P, R, model, dev = self.particles, self.rigid, self.model, self.device
        rec_p, rec_r = rec.p, rec.r
        solved = R.rigid.bodies.solved
        att = rec_p.contacts.attachments
        count = att.particle.shape[0] if att.particle is not None else 0
        shapes = rec_p.contacts.shapes
        slots = self._velocity_grad.shape[0]
        held = rec_p.held_dynamic
        body = [rec_r.body_q, model.body_com]
        if count:
            wp.launch(
                _held_multipliers, dim=count, inputs=[att, held, *body, R._neg_mu], outputs=[self._lam], device=dev
            )
        P._contract(rec_p, self._lam, adj_q_out, adj_qd_out, adj_q_in, elements)
        if count:
            local_grad = _grad_or(model.attachment_particle_body_body_point, rec_p.anchor_scratch[2])
            wp.launch(
                _held_contract,
                dim=count,
                inputs=[
                    att,
                    held,
                    *body,
                    self._residual,
                    R._neg_mu,
                    self._held_g,
                    P._adj_x,
                    int("lever" not in self.dropped),
                ],
                outputs=[local_grad],
                device=dev,
            )
            sc = self._scratch
            wp.launch(
                _coupling_contract,
                dim=count,
                inputs=[att, solved, rec_r.body_q, model.body_com, rec_p.x, rec_p.x_prev, rec_p.dt, R._neg_mu],
                outputs=[
                    att.anchor.grad,
                    _grad_or(model.attachment_particle_body_stiffness, sc["stiffness"]),
                    _grad_or(model.attachment_particle_body_damping, sc["damping"]),
                    adj_q_in,
                    att.anchor_start.grad,
                    _grad_or(model.attachment_particle_body_body_point, rec_p.anchor_scratch[2]),
                ],
                device=dev,
            )
        if slots:
            local_grad = shapes.local.grad if shapes.local.requires_grad else self._no_local_grad
            wp.launch(
                _dynamic_slot_grads,
                dim=slots,
                inputs=[shapes, solved, rec_r.body_q, rec_p.dt],
                outputs=[shapes.point.grad, shapes.velocity.grad, local_grad],
                device=dev,
            )
            wp.launch(_body_seed, dim=6 * model.body_count, inputs=[R._neg_mu], outputs=[self._seed_F], device=dev)
            self._contact_wrenches(rec_p, rec_r, rec_p.contacts, self._adj_x, adj_q_in)
        P._materials_backward(rec_p)  # the slots' k_c, k_d, μ (particle rows and G) → shape_material_*
        P._bodies_backward(rec_p, kinematic_outputs=False)
        P._records_backward(rec_p)  # the slots' points and normals as the detection's functions
        R._contract(rec_r)

    def _multipliers(self, rec_p, rec_r, att, count: int, slots: int) -> None:
        """λ* = argmin ‖(F + G)(x*) − Jᵀλ‖ into the rigid adjoint's ``_lam_n`` (as its ``_solve``, with the
        attachments' and contacts' wrenches on the bodies added to the rigid rows)."""
        R, dev = self.rigid, self.device
        R._F_1.zero_()
        wp.launch(
            kkt_inertia_rows, dim=R.nb, inputs=R._inertia_args(rec_r, rec_r.start_scratch), outputs=[R._F_1], device=dev
        )
        inputs, outputs = R._residual_args(rec_r, R._delta_1, R._lam_1, R._F_1)
        wp.launch(kkt_residual, dim=rec_r.single_terms.shape, inputs=inputs, outputs=outputs, device=dev)
        if slots:  # G of the contacts at x* (the body moves δ = 0)
            self._F.zero_()
            wp.launch(
                _contact_wrenches,
                dim=slots,
                inputs=[
                    R.rigid.bodies.solved,
                    self.model.body_com,
                    rec_r.body_q,
                    self._delta0,
                    rec_p.contacts_detached,
                    rec_p.x,
                    rec_p.x_prev,
                    rec_p.dt,
                ],
                outputs=[self._F],
                device=dev,
            )
        if "coupling" not in self.dropped:
            wp.launch(
                _coupling_wrenches,
                dim=1,
                inputs=[
                    att,
                    R.rigid.bodies.solved,
                    rec_r.body_q,
                    self.model.body_com,
                    rec_p.x,
                    rec_p.x_prev,
                    rec_p.dt,
                    rec_p.held_dynamic,
                    self._residual,
                    self._F if slots else self._no_wrenches,
                ],
                outputs=[R._F_1],
                device=dev,
            )
        R._jacobian(rec_r)  # M_rigid's λ columns (−Jᵀ; they do not read λ)
        wp.launch(
            _solve_multipliers,
            dim=1,
            inputs=[R._M, R._F_1, ROWS * R.nb, R._A, R._x],
            outputs=[R._lam_n],
            device=dev,
        )
        if "multipliers" in R.dropped:
            R._lam_n.zero_()

    def _contact_wrenches(self, rec_p, rec_r, contacts, adj_x, adj_x_prev) -> None:
        """The adjoint of G seeded with ``self._seed_F``: x̄ into ``adj_x``, x̄ᵗ into ``adj_x_prev``, δ̄ into
        ``self._adj_delta``, and (``contacts`` the record's own) the slots' points' and normals' ``.grad``."""
        s = self.rigid._scratch
        wp.launch(
            _contact_wrenches,
            dim=self._velocity_grad.shape[0],
            inputs=[
                self.rigid.rigid.bodies.solved,
                self.model.body_com,
                rec_r.body_q,
                self._delta0,
                contacts,
                rec_p.x,
                rec_p.x_prev,
                rec_p.dt,
            ],
            outputs=[self._F],
            adj_inputs=[
                None,
                s["com"],
                s["body_q"],
                self._adj_delta,
                self.particles._no_adj_contacts,
                adj_x,
                adj_x_prev,
                0.0,
            ],
            adj_outputs=[self._seed_F],
            adjoint=True,
            device=self.device,
        )
