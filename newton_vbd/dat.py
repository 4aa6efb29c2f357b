"""Divide and Truncate (Chen et al. 2026, Planar-DAT): penetration-free particle–shape contact.

Newton's ``SolverVBD(rigid_soft_enable_dat=True)``; here ``VBDConfig.rigid_soft_dat``. Each
particle–shape contact record (``Contacts.soft_contact_*``) divides space by a plane between its
two sides at the reference configuration, the poses it was detected at: the step start
(``state_in``), and with Newton's in-step rigid schedules (``collision_frequency_type[RIGID]``
``PRE_POST_INIT``, ``ITERATIONS``) the iterate of each later detection, where the reference and
the budget below start again (:meth:`RigidSoftTruncation.rebase`, Newton's reset of its DAT
reference at each rigid detection):

    n       the record's normal (out of the shape, toward the soft point)
    h       the rigid side's height n · a of the shape's surface point a (for a sphere, capsule or
            box: its support max n · p over the shape, if higher)
    gap     max(n · x_soft − h, 0): the soft point's (the record's barycentric point) height above it
    plane   n · x = h + λ gap, λ = Δ_rigid / (Δ_soft + Δ_rigid) (each side's approach along ∓n since
            the reference), clamped to [5 %, 95 %]: the side that moves more gets more of the gap

and the motion of each side since the reference is truncated, as a fraction t ∈ [0, 1] of it, so
that it stays on its own side of every plane it takes part in, an empty band ±ε around the plane
between them (ε = 1 µm, more at large coordinates where float32 needs it):

* soft: every corner particle of the record moves on a straight line x_ref + t d; the first
  crossing of ``n · x = plane + ε`` is closed form, and t is γ times that crossing's;
* rigid: the body moves on the curved trajectory c(τ) = c₀ + τ Δc, q(τ) = exp(τ θ) q₀ (θ the
  shortest-arc rotation vector from q₀ to q); the first τ at which the shape's height (support,
  or surface point for other shapes) passes ``plane − ε`` is bracketed by 16 samples and refined
  by 20 bisections, and t is min(γ τ, τ − 10⁻³). With ``VBDConfig.dat_certify_rigid`` (Newton's
  ``rigid_soft_dat_use_interval_arithmetic``, whose interval enclosures certify the whole arc) τ is
  further cut to what conservative advancement proves: the shape rises along n at most at the rate
  n · Δc + |θ| r_b, so from g below the plane it stays below for g / rate more of τ
  (:func:`certified_curved_truncation`; float32 rounding of g is left to the band ε).

A particle or body takes the smallest t of its records (atomic min) and moves to
x_ref + t d, (c₀ + t Δc, exp(t θ) q₀): every side of every plane is then where it was allowed,
so no particle centre of a record crosses into its sphere, capsule or box (the whole shape stays
behind the plane), nor, for other shapes, past the plane at the surface point. Pairs that were
not contacts at the reference are farther apart than the detection reach
R = soft_contact_gap + min particle radius + min shape margin; an isotropic budget keeps them
apart: no particle and no point of a body moves farther than ½ γ R from the reference (for a body,
|Δc| + |θ| r_b ≤ ½ γ R with r_b the reach of its shapes from its COM), so a step moves at most
one budget per detection (PRE_INIT 1, PRE_POST_INIT 2, ITERATIONS k: 1 + ⌊iterations / k⌋). γ is
``VBDConfig.dat_relaxation`` (Newton's ``dat_conservative_bound_relaxation``, 0.85).

:class:`RigidSoftTruncation` runs one joint pass (both sides against the same planes) after the
initial guess, after each particle sweep and after each body sweep (``SolverVBD._solve``). A
pass that truncates nothing writes nothing, and scenes without DAT launch none of these kernels,
so their trajectories are those of the solver without this module, bit for bit. Only kernels are
launched (graph-capturable).

What Newton does that this does not: certifying a separator between complete mesh primitives
(triangle-mesh shapes with ``enable_rigid_soft_full_surface_contact``, which newton_vbd.contacts
does not consume; rows against analytic shapes use the shape's support, Newton's its surface
point), Newton's per-variant body reach (bodies with variants), the self-contact DAT
of ``particle_enable_self_contact`` (our self-contact is swept detection with per-pair sides),
and truncation after every body color (ours: after each body sweep).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp
from newton import GeoType, Model, State
from newton.solvers import SolverBase

from ._newton_private import rigid_collision_mode
from .rigid.math import quat_exp, quat_log
from .types import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)

DAT_BAND = 1.0e-6
"""[m] half-width ε of the empty band around a division plane at metre-scale coordinates."""

DAT_BAND_ULPS = 8.0 * 1.1920929e-7
"""ε per metre of coordinate magnitude: eight float32 spacings, so the band stays representable."""

SIDE_FRACTION = 0.05
"""Least share of a gap either side keeps when the plane is placed (the other side may take 95 %)."""

TRAJECTORY_SAMPLES = 16
"""Samples of a rigid point's trajectory that bracket its first crossing (Planar-DAT Algorithm 1)."""

BISECTIONS = 20
"""Bisections of that bracket: the crossing to 2⁻²⁴ of the step's motion."""

PARAMETER_BACKOFF = 1.0e-3
"""Rigid truncation backs off at least this much in τ before the crossing (float32 clearance)."""

ADVANCEMENT_STEPS = 32
"""Conservative-advancement steps of a certified rigid truncation (``VBDConfig.dat_certify_rigid``)."""

_SPHERE = wp.constant(int(GeoType.SPHERE))
_CAPSULE = wp.constant(int(GeoType.CAPSULE))
_BOX = wp.constant(int(GeoType.BOX))


@wp.func
def _band(scale: float) -> float:
    return wp.max(DAT_BAND, DAT_BAND_ULPS * scale)


@wp.func
def _abs_max(v: wp.vec3) -> float:
    return wp.max(wp.abs(v[0]), wp.max(wp.abs(v[1]), wp.abs(v[2])))


@wp.func
def pose_delta(X_ref: wp.transform, X: wp.transform, com: wp.vec3):
    """(c₀, Δc, θ): the reference COM [m], its move [m] and the shortest-arc rotation vector [rad]
    that take the body from ``X_ref`` to ``X``."""
    c0 = wp.transform_point(X_ref, com)
    dc = wp.transform_point(X, com) - c0
    theta = quat_log(wp.normalize(wp.transform_get_rotation(X) * wp.quat_inverse(wp.transform_get_rotation(X_ref))))
    return c0, dc, theta


@wp.func
def pose_at(tau: float, c0: wp.vec3, dc: wp.vec3, theta: wp.vec3, q0: wp.quat, com: wp.vec3) -> wp.transform:
    """The body pose at the fraction ``tau`` of its motion: COM c₀ + τ Δc, orientation exp(τ θ) q₀."""
    q = wp.normalize(quat_exp(tau * theta) * q0)
    return wp.transform(c0 + tau * dc - wp.quat_rotate(q, com), q)


@wp.func
def support_height(
    kind: int, scale: wp.vec3, X_bs: wp.transform, local: wp.vec3, X_wb: wp.transform, n: wp.vec3
) -> float:
    """max n · p over the points p of a sphere, capsule or box shape at body pose ``X_wb``: the whole
    shape then stays on its side of a plane; other shapes: n · (the body point ``local``)."""
    X = wp.transform_multiply(X_wb, X_bs)
    center = wp.transform_get_translation(X)
    if kind == _SPHERE:
        return wp.dot(n, center) + scale[0]
    if kind == _CAPSULE:
        axis = wp.quat_rotate(wp.transform_get_rotation(X), wp.vec3(0.0, 0.0, 1.0))
        return wp.dot(n, center) + scale[1] * wp.abs(wp.dot(n, axis)) + scale[0]
    if kind == _BOX:
        m = wp.quat_rotate_inv(wp.transform_get_rotation(X), n)
        return wp.dot(n, center) + wp.abs(m[0]) * scale[0] + wp.abs(m[1]) * scale[1] + wp.abs(m[2]) * scale[2]
    return wp.dot(n, wp.transform_point(X_wb, local))


@wp.func
def straight_truncation(s0: float, ds: float, gamma: float) -> float:
    """The fraction of a straight move that keeps the signed distance ``s0 + t ds`` ≥ 0.

    A start on the wrong side (``s0 < 0``) may move away from the plane but not toward it."""
    s1 = s0 + ds
    if s0 < 0.0:
        if s1 < s0:
            return 0.0
        return 1.0
    if s1 >= 0.0:
        return 1.0
    return wp.clamp(gamma * s0 / (s0 - s1), 0.0, 1.0)


@wp.func
def first_crossing(
    n: wp.vec3,
    plane: float,
    kind: int,
    scale: wp.vec3,
    X_bs: wp.transform,
    local: wp.vec3,
    c0: wp.vec3,
    dc: wp.vec3,
    theta: wp.vec3,
    q0: wp.quat,
    com: wp.vec3,
):
    """(τ, crossed) for a start on the near side (``support_height ≤ plane`` at τ = 0): τ the near end of
    the first sampled crossing's bracket, refined by bisection; (1, False) where no sample crosses."""
    lo = float(0.0)
    hi = float(-1.0)
    for k in range(TRAJECTORY_SAMPLES):
        tau = float(k + 1) / float(TRAJECTORY_SAMPLES)
        if support_height(kind, scale, X_bs, local, pose_at(tau, c0, dc, theta, q0, com), n) > plane:
            hi = tau
            break
        lo = tau
    if hi < 0.0:
        return 1.0, False
    for _j in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        if support_height(kind, scale, X_bs, local, pose_at(mid, c0, dc, theta, q0, com), n) > plane:
            hi = mid
        else:
            lo = mid
    return lo, True


@wp.func
def curved_truncation(
    n: wp.vec3,
    plane: float,
    kind: int,
    scale: wp.vec3,
    X_bs: wp.transform,
    local: wp.vec3,
    c0: wp.vec3,
    dc: wp.vec3,
    theta: wp.vec3,
    q0: wp.quat,
    com: wp.vec3,
    gamma: float,
) -> float:
    """The fraction t of a body's motion that keeps its shape's ``support_height ≤ plane`` on τ ∈ [0, t].

    The first sampled crossing is refined by bisection; a start beyond the plane may only move
    back (every sample no higher than the one before), else the body holds (0)."""
    g_prev = support_height(kind, scale, X_bs, local, pose_at(0.0, c0, dc, theta, q0, com), n) - plane
    if g_prev > 0.0:
        for k in range(TRAJECTORY_SAMPLES):
            tau = float(k + 1) / float(TRAJECTORY_SAMPLES)
            g = support_height(kind, scale, X_bs, local, pose_at(tau, c0, dc, theta, q0, com), n) - plane
            if g > g_prev:
                return 0.0
            g_prev = g
        return 1.0
    lo, crossed = first_crossing(n, plane, kind, scale, X_bs, local, c0, dc, theta, q0, com)
    if not crossed:
        return 1.0
    return wp.clamp(wp.min(gamma * lo, lo - PARAMETER_BACKOFF), 0.0, 1.0)


@wp.func
def certified_curved_truncation(
    n: wp.vec3,
    plane: float,
    kind: int,
    scale: wp.vec3,
    X_bs: wp.transform,
    local: wp.vec3,
    c0: wp.vec3,
    dc: wp.vec3,
    theta: wp.vec3,
    q0: wp.quat,
    com: wp.vec3,
    reach: float,
    gamma: float,
) -> float:
    """:func:`curved_truncation` certified on the whole arc τ ∈ [0, t], not only at its samples.

    Along n no point of the body rises faster than ρ = n · Δc + |θ| r per unit τ (r: the body's reach
    from its COM), nor, so, its shape's support. A start beyond the plane is released only where
    ρ ≤ 0 (it cannot rise anywhere), else it holds; from a start g below the plane, conservative
    advancement τ ← τ + g(τ)/ρ moves through an arc that provably stays below, up to the sampled
    crossing (or the whole motion) or ``ADVANCEMENT_STEPS`` steps, and t backs off from there."""
    rate = wp.dot(n, dc) + wp.length(theta) * reach
    g0 = support_height(kind, scale, X_bs, local, pose_at(0.0, c0, dc, theta, q0, com), n) - plane
    if g0 > 0.0:
        if rate <= 0.0:
            return 1.0
        return 0.0
    target, _crossed = first_crossing(n, plane, kind, scale, X_bs, local, c0, dc, theta, q0, com)
    tau = target
    if rate > 0.0:
        tau = float(0.0)
        below = -g0
        for _k in range(ADVANCEMENT_STEPS):
            tau = wp.min(tau + below / rate, target)
            if tau >= target:
                break
            below = plane - support_height(kind, scale, X_bs, local, pose_at(tau, c0, dc, theta, q0, com), n)
            if below <= 0.0:
                break
    if tau >= 1.0:
        return 1.0
    return wp.clamp(wp.min(gamma * tau, tau - PARAMETER_BACKOFF), 0.0, 1.0)


@functools.cache
def make_plane_truncation(certify: bool):
    """The kernel of a truncation pass against the division planes; ``certify``
    (``VBDConfig.dat_certify_rigid``): bodies by :func:`certified_curved_truncation`, else
    :func:`curved_truncation` (sampled)."""

    def truncate_against_planes(
        # Model:
        shape_body: wp.array[wp.int32],
        shape_type: wp.array[wp.int32],
        shape_transform: wp.array[wp.transform],
        shape_scale: wp.array[wp.vec3],
        body_solved: wp.array[wp.int32],
        body_com: wp.array[wp.vec3],
        body_reach: wp.array[float],
        gamma: float,
        # Contacts (Newton's collision pipeline, detected at the reference):
        contact_count: wp.array[wp.int32],
        contact_particle: wp.array[wp.int32],
        contact_indices: wp.array[wp.vec3i],
        contact_barycentric: wp.array[wp.vec3],
        contact_shape: wp.array[wp.int32],
        contact_body_pos: wp.array[wp.vec3],
        contact_normal: wp.array[wp.vec3],
        contact_max: int,
        # State in:
        x_ref: wp.array[wp.vec3],
        x: wp.array[wp.vec3],
        body_q_ref: wp.array[wp.transform],
        body_q: wp.array[wp.transform],
        # Out (min-reduced, pre-filled with 1):
        particle_t: wp.array[float],
        body_t: wp.array[float],
    ):
        """One thread per contact record: its division plane, then both sides' truncation against it."""
        k = wp.tid()
        if k >= wp.min(contact_count[0], contact_max):
            return
        feature = wp.vec3i(contact_particle[k], -1, -1)
        weights = wp.vec3(1.0, 0.0, 0.0)
        if feature[0] < 0:  # an edge or face record (full-surface contact)
            feature = contact_indices[k]
            weights = contact_barycentric[k]
            if feature[0] < 0:
                return
        soft = wp.vec3(0.0)
        extent = float(1.0)
        for i in range(3):
            v = feature[i]
            if v >= 0:
                soft += weights[i] * x_ref[v]
                extent = wp.max(extent, _abs_max(x_ref[v]))
        shape = contact_shape[k]
        b = shape_body[shape]
        X_ref = wp.transform_identity()
        if b >= 0:
            X_ref = body_q_ref[b]
        kind = shape_type[shape]
        X_bs = shape_transform[shape]
        scale = shape_scale[shape]
        local = contact_body_pos[k]
        anchor = wp.transform_point(X_ref, local)
        n = wp.normalize(contact_normal[k])
        # The rigid side's height along n: its surface point, or its support if that is higher (the two
        # agree for a convex shape up to the rounding of n).
        base = support_height(kind, scale, X_bs, local, X_ref, n)
        base = wp.max(base, wp.dot(n, anchor))
        gap = wp.max(wp.dot(n, soft) - base, 0.0)  # a start inside the shape divides at its surface
        band = _band(wp.max(extent, _abs_max(anchor)))

        soft_approach = float(0.0)
        for i in range(3):
            v = feature[i]
            if v >= 0:
                soft_approach = wp.max(soft_approach, -wp.dot(n, x[v] - x_ref[v]))
        rigid_approach = float(0.0)
        if b >= 0:
            rigid_approach = wp.max(support_height(kind, scale, X_bs, local, body_q[b], n) - base, 0.0)

        share = float(0.5)  # λ: the rigid side's share of the gap
        if gap >= 2.0 * band:
            if soft_approach + rigid_approach > 0.0:
                share = rigid_approach / (soft_approach + rigid_approach)
            least = wp.max(SIDE_FRACTION, band / gap)
            share = wp.clamp(share, least, 1.0 - least)
        plane = base + share * gap

        for i in range(3):
            v = feature[i]
            if v >= 0:
                t = straight_truncation(wp.dot(n, x_ref[v]) - plane - band, wp.dot(n, x[v] - x_ref[v]), gamma)
                if t < 1.0:
                    wp.atomic_min(particle_t, v, t)

        if b >= 0:
            if body_solved[b] != 0:  # kinematic bodies move as prescribed
                com = body_com[b]
                c0, dc, theta = pose_delta(X_ref, body_q[b], com)
                if wp.length_sq(dc) > 0.0 or wp.length_sq(theta) > 0.0:
                    q0 = wp.transform_get_rotation(X_ref)
                    if wp.static(certify):
                        reach = body_reach[b]
                        t = certified_curved_truncation(
                            n, plane - band, kind, scale, X_bs, local, c0, dc, theta, q0, com, reach, gamma
                        )
                    else:
                        t = curved_truncation(n, plane - band, kind, scale, X_bs, local, c0, dc, theta, q0, com, gamma)
                    if t < 1.0:
                        wp.atomic_min(body_t, b, t)

    name = f"dat_truncate_against_planes_{'certified' if certify else 'sampled'}"
    return wp.kernel(truncate_against_planes, name=name, module="unique", module_options=MODULE_OPTIONS)


@wp.kernel
def truncate_particles(
    # Model:
    budget: float,
    # State in:
    x_start: wp.array[wp.vec3],
    x_ref: wp.array[wp.vec3],
    particle_t: wp.array[float],
    # Out (read and written in place):
    x: wp.array[wp.vec3],
    d: wp.array[wp.vec3],  # the solver's x − x_start, kept in step
    truncated_out: wp.array[wp.int32],  # + the particles this pass cuts
    step_truncated_out: wp.array[wp.int32],  # + the same, over the step
):
    """x = x_ref + t (x − x_ref), also within the isotropic budget t |x − x_ref| ≤ ½ γ R; untouched
    where nothing cuts. ``x_ref`` is the last detection's pose, ``x_start`` the step start's."""
    i = wp.tid()
    move = x[i] - x_ref[i]
    t = particle_t[i]
    length = wp.length(move)
    if t * length > budget:
        t = budget / length
    if t < 1.0:
        d[i] = (x_ref[i] - x_start[i]) + t * move  # exactly t * move while x_ref is x_start
        x[i] = x_ref[i] + t * move
        wp.atomic_add(truncated_out, 0, 1)
        wp.atomic_add(step_truncated_out, 0, 1)


@wp.kernel
def truncate_bodies(
    # Model:
    body_solved: wp.array[wp.int32],
    body_com: wp.array[wp.vec3],
    body_reach: wp.array[float],
    budget: float,
    # State in:
    body_q_ref: wp.array[wp.transform],
    body_t: wp.array[float],
    # Out (read and written in place):
    body_q: wp.array[wp.transform],
    step_truncated_out: wp.array[wp.int32],  # + the bodies this pass cuts, over the step
):
    """(c₀ + t Δc, exp(t θ) q₀), also within the budget t (|Δc| + |θ| r_b) ≤ ½ γ R; untouched where
    nothing cuts."""
    b = wp.tid()
    if body_solved[b] == 0:
        return
    X_ref = body_q_ref[b]
    com = body_com[b]
    c0, dc, theta = pose_delta(X_ref, body_q[b], com)
    t = body_t[b]
    bound = wp.length(dc) + wp.length(theta) * body_reach[b]
    if t * bound > budget:
        t = budget / bound
    if t < 1.0:
        body_q[b] = pose_at(t, c0, dc, theta, wp.transform_get_rotation(X_ref), com)
        wp.atomic_add(step_truncated_out, 0, 1)


# ---------------------------------------------------------------- host side


def _shape_reach(kind: int, scale: np.ndarray, source, collision_radius: float, center: np.ndarray) -> float:
    """An upper bound [m] of the distance from ``center`` (shape frame) to any point of the shape."""
    r = float(abs(scale[0]))
    if kind == GeoType.SPHERE:
        return float(np.linalg.norm(center)) + r
    if kind == GeoType.CAPSULE:
        ends = np.array([[0.0, 0.0, -scale[1]], [0.0, 0.0, scale[1]]])
        return float(np.linalg.norm(ends - center, axis=1).max()) + r
    if kind == GeoType.BOX:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * np.abs(scale)
        return float(np.linalg.norm(corners - center, axis=1).max())
    if kind == GeoType.ELLIPSOID:
        return float(np.linalg.norm(center)) + float(np.abs(scale).max())
    if kind in (GeoType.CYLINDER, GeoType.CONE):
        return float(np.linalg.norm(center)) + math.hypot(r, float(scale[1]))
    vertices = getattr(source, "vertices", None)
    if kind in (GeoType.MESH, GeoType.CONVEX_MESH) and vertices is not None and len(vertices):
        points = np.asarray(vertices, dtype=np.float64) * np.asarray(scale, dtype=np.float64)
        return float(np.linalg.norm(points - center, axis=1).max())
    return float(np.linalg.norm(center)) + float(collision_radius)


def body_reach(model: Model) -> np.ndarray:
    """Per body, an upper bound [m] of the distance from its COM to any point of its shapes (0: none)."""
    reach = np.zeros(model.body_count, dtype=np.float32)
    if not model.shape_count or not model.body_count:
        return reach
    bodies = model.shape_body.numpy()
    kinds = model.shape_type.numpy()
    scales = model.shape_scale.numpy()
    transforms = model.shape_transform.numpy()
    radii = model.shape_collision_radius.numpy()
    com = model.body_com.numpy()
    for s, b in enumerate(bodies.tolist()):
        if b < 0:
            continue
        X = wp.transform(*transforms[s])
        center = np.array(wp.transform_point(wp.transform_inverse(X), wp.vec3(*com[b])), dtype=np.float64)
        source = model.shape_source[s] if s < len(model.shape_source) else None
        reach[b] = max(reach[b], _shape_reach(int(kinds[s]), scales[s], source, radii[s], center))
    return reach


def detection_reach(model: Model, pipeline) -> float:
    """R [m]: the least distance at which the pipeline reports a particle–shape pair
    (``soft_contact_gap`` + min particle radius + min shape margin); inf without such pairs."""
    if not model.particle_count or not model.shape_count:
        return math.inf
    radius = float(np.min(model.particle_radius.numpy()))
    margin = float(np.min(model.shape_margin.numpy()))
    return float(pipeline.soft_contact_gap) + radius + margin


class RigidSoftTruncation:
    """Divide-and-Truncate passes of one solver (module docstring): buffers sized at construction.

    Args:
        solver: the :class:`newton_vbd.SolverVBD` under construction (its model, config, owned
            ``collision_pipeline``, particle and rigid systems).

    Raises:
        ValueError: no solver-owned collision pipeline, bodies integrated by another solver,
            substeps (``max_substeps > 1``), ROD joints (accumulated body iterates), or a
            detection reach that is not positive.
    """

    def __init__(self, solver):
        model, cfg = solver.model, solver.config
        if solver.collision_pipeline is None:
            raise ValueError(
                "rigid_soft_enable_dat (VBDConfig.rigid_soft_dat) requires a solver-owned collision pipeline: pass "
                "collision_pipeline=newton.CollisionPipeline(model, ...) to SolverVBD, so that the division planes "
                "are built at the poses the contacts were detected at"
            )
        if cfg.external_rigid_bodies:
            raise ValueError(
                "rigid_soft_enable_dat is not supported with an external rigid solver "
                "(integrate_with_external_rigid_solver / VBDConfig.external_rigid_bodies): the bodies' motion "
                "cannot be truncated here; turn one of them off"
            )
        if cfg.max_substeps > 1:
            raise ValueError(
                "VBDConfig.rigid_soft_dat with max_substeps > 1: substeps share the step's contacts, so the motion "
                "budget would be spent once per substep; use max_substeps=1 (or more solver steps)"
            )
        if solver.rigid is not None and solver.rigid.bodies.accumulate:
            raise ValueError(
                "newton_vbd.SolverVBD does not truncate bodies of scenes with ROD (cable) joints "
                "(rigid_soft_enable_dat): their iterates are accumulated sums; turn DAT off for this scene"
            )
        reach = detection_reach(model, solver.collision_pipeline)
        if not reach > 0.0:
            raise ValueError(
                f"rigid_soft_enable_dat requires a positive minimum rigid-soft query radius (the detection reach "
                f"CollisionPipeline soft_contact_gap + minimum particle radius + minimum shape margin), got {reach}; "
                "raise CollisionPipeline(soft_contact_gap=...), the particle radii or the shapes' margin"
            )
        self.model, self.device = model, model.device
        self.particles, self.rigid = solver.particles, solver.rigid
        self.gamma = float(cfg.dat_relaxation)
        self.budget = 0.5 * self.gamma * reach if math.isfinite(reach) else float(np.finfo(np.float32).max)
        """½ γ R [m]: how far any particle or body point may move over a step."""
        self.particle_t = wp.ones(model.particle_count, dtype=float, device=self.device)
        self.body_t = wp.ones(model.body_count, dtype=float, device=self.device)
        self.body_reach = wp.array(body_reach(model), dtype=float, device=self.device)
        self.truncated = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Particles the last iteration's passes cut (after its particle sweep and after its body sweep,
        whose pass sees them truncated already): a taped step's adjoint refuses a step whose last
        iteration cut any (its x* is then not the step's minimizer; :mod:`newton_vbd.adjoint`)."""
        self.step_truncated = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Particles and bodies every pass of the step cut, summed (the initial guess's included): beside
        dynamic bodies a taped step is differentiated only where this is 0 (the step then is the one
        without DAT; a cut the sweeps left to undo may not be undone, however the last pass ends)."""
        self._plane_truncation = make_plane_truncation(bool(cfg.dat_certify_rigid))
        self._no_bodies_q = wp.zeros(0, dtype=wp.transform, device=self.device)
        self._no_solved = wp.zeros(0, dtype=wp.int32, device=self.device)
        # The reference of steps that detect again inside (Newton's rigid PRE_POST_INIT, ITERATIONS): the
        # poses of the last detection, copied in at each (:meth:`begin`, :meth:`rebase`).
        self._x_detected = wp.zeros(model.particle_count, dtype=wp.vec3, device=self.device)
        self._body_q_detected = wp.zeros(model.body_count, dtype=wp.transform, device=self.device)
        self._x_ref = self._body_q_ref = None

    @staticmethod
    def check_schedule(solver) -> None:
        """Newton's rule, checked at ``step``: DAT needs the rigid detection to run (not ``NONE``)."""
        if rigid_collision_mode(solver) == SolverBase.CollisionFrequencyType.NONE:
            raise ValueError(
                "rigid_soft_enable_dat requires an active rigid collision schedule: set the RIGID slot of "
                "collision_frequency_type to PRE_INIT (or AUTO), not NONE"
            )

    def begin(self, state_in: State, redetects: bool) -> None:
        """Start a step at the reference ``state_in``, where its first contacts were detected.

        ``redetects``: the step runs the pipeline again inside (:meth:`rebase`); its reference then
        lives in this object's buffers from the start, so which arrays a pass reads is fixed before
        the iterations (a captured conditional iteration that is skipped changes nothing)."""
        self.step_truncated.zero_()
        if not redetects:
            self._x_ref, self._body_q_ref = state_in.particle_q, state_in.body_q
            return
        self._x_ref, self._body_q_ref = self._x_detected, self._body_q_detected
        self._copy_reference(state_in)

    def rebase(self, state: State) -> None:
        """Contacts were detected again at ``state`` (the iterate): their planes and the motion budget
        start there, as Newton resets its DAT reference at every rigid detection; the next passes
        truncate the motion since ``state``, each detection interval with its own budget ½ γ R."""
        self._copy_reference(state)

    def _copy_reference(self, state: State) -> None:
        if self.model.particle_count:
            wp.copy(self._x_detected, state.particle_q)
        if self.model.body_count:
            wp.copy(self._body_q_detected, state.body_q)

    def truncate(self, state_in: State, state_out: State, contacts, accumulate: bool = False) -> None:
        """One joint pass: ``state_out``'s particles and bodies truncated against the planes of
        ``contacts`` (reference: the poses of their detection, :meth:`begin` / :meth:`rebase`); its
        cuts into :attr:`truncated`, added to the last pass's with ``accumulate`` (the pass after an
        iteration's body sweep: the iteration's count is both of its passes')."""
        model, particles, rigid = self.model, self.particles, self.rigid
        if particles is None:
            return
        x_ref = self._x_ref
        body_q_ref = self._body_q_ref if model.body_count else self._no_bodies_q
        bodies = rigid is not None and rigid.solved_count > 0
        self.particle_t.fill_(1.0)
        if bodies:
            self.body_t.fill_(1.0)
        if contacts is not None and contacts.soft_contact_max > 0:
            body_q = state_out.body_q if model.body_count else self._no_bodies_q
            wp.launch(
                self._plane_truncation,
                dim=contacts.soft_contact_max,
                inputs=[
                    model.shape_body,
                    model.shape_type,
                    model.shape_transform,
                    model.shape_scale,
                    rigid.bodies.solved if rigid is not None else self._no_solved,
                    model.body_com,
                    self.body_reach,
                    self.gamma,
                    contacts.soft_contact_count,
                    contacts.soft_contact_particle,
                    contacts.soft_contact_indices,
                    contacts.soft_contact_barycentric,
                    contacts.soft_contact_shape,
                    contacts.soft_contact_body_pos,
                    contacts.soft_contact_normal,
                    int(contacts.soft_contact_max),
                    x_ref,
                    state_out.particle_q,
                    body_q_ref,
                    body_q,
                ],
                outputs=[self.particle_t, self.body_t],
                device=self.device,
            )
        if not accumulate:
            self.truncated.zero_()
        wp.launch(
            truncate_particles,
            dim=model.particle_count,
            inputs=[self.budget, state_in.particle_q, x_ref, self.particle_t],
            outputs=[state_out.particle_q, particles._d, self.truncated, self.step_truncated],
            device=self.device,
        )
        if bodies:
            wp.launch(
                truncate_bodies,
                dim=model.body_count,
                inputs=[
                    rigid.bodies.solved,
                    model.body_com,
                    self.body_reach,
                    self.budget,
                    body_q_ref,
                    self.body_t,
                ],
                outputs=[state_out.body_q, self.step_truncated],
                device=self.device,
            )
