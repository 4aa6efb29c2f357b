"""Point, segment and triangle geometry shared by self-contact detection and the contact energies.

Closest points follow Ericson, *Real-Time Collision Detection* (2005), Sec. 5.1. Distances are
signed by the side a feature was on at detection, so a pair that crossed during the iterations
has a negative distance and is pushed back (see :mod:`newton_vbd.self_contact`).
"""

import warp as wp

from .types import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)

FEATURE_FACE, FEATURE_EDGE, FEATURE_VERTEX = 0, 1, 2
NO_CONTACT_DISTANCE = 1.0e30  # [m] returned for degenerate geometry: no contact
_PARALLEL = 1.0e-2  # ‖e₁ × e₂‖ below this fraction of ‖e₁‖‖e₂‖ (0.6°): parallel edges, no EE normal
_COPLANAR = 1.0e-5  # a plane distance below this fraction of the feature size is rounding, not a side
_MIN_DISTANCE = 1.0e-12  # [m] coincident points: the direction falls back to the face normal


@wp.func
def triangle_closest_point(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights of the point of triangle abc closest to p, and its feature (Ericson 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0), FEATURE_VERTEX
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0), FEATURE_VERTEX
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec3(1.0 - v, v, 0.0), FEATURE_EDGE
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0), FEATURE_VERTEX
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec3(1.0 - w, 0.0, w), FEATURE_EDGE
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - w, w), FEATURE_EDGE
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec3(1.0 - v - w, v, w), FEATURE_FACE


@wp.func
def segment_closest_parameters(p0: wp.vec3, p1: wp.vec3, q0: wp.vec3, q1: wp.vec3):
    """(s, t) ∈ [0, 1]² of the closest points p₀ + s(p₁ − p₀), q₀ + t(q₁ − q₀) (Ericson 5.1.9)."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    if a <= _MIN_DISTANCE * _MIN_DISTANCE and e <= _MIN_DISTANCE * _MIN_DISTANCE:
        return 0.0, 0.0
    if a <= _MIN_DISTANCE * _MIN_DISTANCE:
        return 0.0, wp.clamp(f / e, 0.0, 1.0)
    c = wp.dot(d1, r)
    if e <= _MIN_DISTANCE * _MIN_DISTANCE:
        return wp.clamp(-c / a, 0.0, 1.0), 0.0
    b = wp.dot(d1, d2)
    denom = a * e - b * b
    s = float(0.0)
    if denom > _PARALLEL * _PARALLEL * a * e:
        s = wp.clamp((b * f - c * e) / denom, 0.0, 1.0)
    t = (b * s + f) / e
    if t < 0.0:
        t = 0.0
        s = wp.clamp(-c / a, 0.0, 1.0)
    elif t > 1.0:
        t = 1.0
        s = wp.clamp((b - c) / a, 0.0, 1.0)
    return s, t


@wp.func
def vt_signed_distance(xv: wp.vec3, xa: wp.vec3, xb: wp.vec3, xc: wp.vec3, side: float):
    """(s, n, w): distance s [m] of xv from triangle abc, n = ∂s/∂x_v, w = barycentric weights.

    Where the closest point is inside the face, s is the plane distance signed by ``side`` (the
    side xv was on at detection), so a vertex that crossed the face has s < 0; at edges and
    corners it is the unsigned distance (a vertex may legitimately pass around a boundary).
    """
    bary, feature = triangle_closest_point(xv, xa, xb, xc)
    dvec = xv - (bary[0] * xa + bary[1] * xb + bary[2] * xc)
    dist = wp.length(dvec)
    nt = wp.cross(xb - xa, xc - xa)
    ln = wp.length(nt)
    if feature == FEATURE_FACE and ln > 0.0:
        n = (side / ln) * nt
        return wp.dot(dvec, n), n, bary
    if dist > _MIN_DISTANCE:
        return dist, dvec / dist, bary
    if ln > 0.0:
        return 0.0, (side / ln) * nt, bary
    return NO_CONTACT_DISTANCE, wp.vec3(0.0), bary


@wp.func
def ee_signed_distance(p0: wp.vec3, p1: wp.vec3, q0: wp.vec3, q1: wp.vec3, side: float):
    """(s, n, st): distance s [m] between segments p and q, n = ∂s/∂(contact point on p), st = (s, t).

    Only edges whose closest points are interior to both and that are not parallel have an
    edge–edge distance: s is the distance along e₁ × e₂ signed by ``side`` (edges that passed
    through each other have s < 0). Closest points at an endpoint are a vertex–edge contact,
    which the vertex–triangle pairs of that endpoint already carry, so s = ∞ there (no double
    counting).
    """
    sp, tq = segment_closest_parameters(p0, p1, q0, q1)
    e1 = p1 - p0
    e2 = q1 - q0
    dvec = (p0 + sp * e1) - (q0 + tq * e2)
    ne = wp.cross(e1, e2)
    ln = wp.length(ne)
    st = wp.vec2(sp, tq)
    if ln > _PARALLEL * wp.length(e1) * wp.length(e2) and sp > 0.0 and sp < 1.0 and tq > 0.0 and tq < 1.0:
        n = (side / ln) * ne
        return wp.dot(dvec, n), n, st
    return NO_CONTACT_DISTANCE, wp.vec3(0.0), st


@wp.func
def plane_distance(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> float:
    """Signed distance of p from the plane of abc [m]; 0 within rounding of the triangle's size."""
    n = wp.cross(b - a, c - a)
    ln = wp.length(n)
    if ln == 0.0:
        return 0.0
    h = wp.dot(p - a, n) / ln
    if wp.abs(h) <= _COPLANAR * wp.max(wp.length(b - a), wp.length(c - a)):
        return 0.0
    return h


@wp.func
def edge_side(p0: wp.vec3, p1: wp.vec3, q0: wp.vec3, q1: wp.vec3) -> float:
    """Signed distance [m] of edge p from the line of q along e₁ × e₂; 0 for (near-)parallel or coplanar edges."""
    e1 = p1 - p0
    e2 = q1 - q0
    ne = wp.cross(e1, e2)
    ln = wp.length(ne)
    if ln <= _PARALLEL * wp.length(e1) * wp.length(e2):
        return 0.0
    h = wp.dot(p0 - q0, ne) / ln
    if wp.abs(h) <= _COPLANAR * wp.max(wp.length(e1), wp.length(e2)):
        return 0.0
    return h
