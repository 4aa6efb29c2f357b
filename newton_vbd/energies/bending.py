"""Dihedral-angle bending of triangle pairs (``model.edge_*``), with angle-rate damping.

Rows are (o₀, o₁, v₀, v₁): the edge v₀ → v₁ and the opposite vertices of its two triangles
(Newton's order and sign convention):

    n₁ = (v₀ − o₀) × (v₁ − o₀),  n₂ = (v₁ − o₁) × (v₀ − o₁),  e = v₁ − v₀
    θ = atan2((n̂₁ × n̂₂) · ê, n̂₁ · n̂₂)
    E = ½ k L₀ (θ − θ₀)² + k_d L₀ / (2h) (θ − θᵗ)²     (θ − θᵗ wrapped to (−π, π])

∂θ/∂x (Bridson et al. 2003, signs for this convention):
    ∂θ/∂o₀ = −‖e‖ n₁/‖n₁‖²,  ∂θ/∂o₁ = −‖e‖ n₂/‖n₂‖²
    ∂θ/∂v₀ = −((o₀ − v₁)·ê n₁/‖n₁‖² + (o₁ − v₁)·ê n₂/‖n₂‖²)
    ∂θ/∂v₁ = (o₀ − v₀)·ê n₁/‖n₁‖² + (o₁ − v₀)·ê n₂/‖n₂‖²

The Hessian block is Gauss–Newton, (k + k_d/h) L₀ ∂θ ∂θᵀ: the term (∂E/∂θ) ∂²θ/∂x² is
dropped. It is exact where θ = θ₀ and θ = θᵗ, and PSD everywhere.
"""

import numpy as np
import warp as wp

from ..checks import check_finite_nonnegative, first_bad, host
from ..types import BendingData, Elements
from .float64 import ElementBlock, Terms, dot, norm, np64, skew

_MIN_AREA2 = 1.0e-20  # [m⁴] ‖n‖² below this: degenerate triangle, no bending force


@wp.func
def _wrap_angle(a: float) -> float:
    if a > wp.pi:
        return a - 2.0 * wp.pi
    if a <= -wp.pi:
        return a + 2.0 * wp.pi
    return a


@wp.func
def _dihedral(o0: wp.vec3, o1: wp.vec3, v0: wp.vec3, v1: wp.vec3) -> float:
    n1 = wp.cross(v0 - o0, v1 - o0)
    n2 = wp.cross(v1 - o1, v0 - o1)
    e = v1 - v0
    l1 = wp.length(n1)
    l2 = wp.length(n2)
    le = wp.length(e)
    if l1 * l1 < _MIN_AREA2 or l2 * l2 < _MIN_AREA2 or le == 0.0:
        return 0.0
    n1 = n1 / l1
    n2 = n2 / l2
    return wp.atan2(wp.dot(wp.cross(n1, n2), e / le), wp.dot(n1, n2))


@wp.func
def _positions(element: int, x: wp.array[wp.vec3], data: BendingData):
    return (
        x[data.indices[element, 0]],
        x[data.indices[element, 1]],
        x[data.indices[element, 2]],
        x[data.indices[element, 3]],
    )


@wp.func
def _energy_at(
    element: int,
    o0: wp.vec3,
    o1: wp.vec3,
    v0: wp.vec3,
    v1: wp.vec3,
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
) -> float:
    theta = _dihedral(o0, o1, v0, v1)
    p0, p1, p2, p3 = _positions(element, x_prev, data)
    rest_length = data.rest_length[element]
    bend = theta - data.rest_angle[element]
    rate = _wrap_angle(theta - _dihedral(p0, p1, p2, p3))
    return (
        0.5 * rest_length * (data.properties[element, 0] * bend * bend + data.properties[element, 1] / dt * rate * rate)
    )


@wp.func
def bending_energy(
    element: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
) -> float:
    if data.indices[element, 0] < 0 or data.indices[element, 1] < 0:
        return 0.0
    o0, o1, v0, v1 = _positions(element, x, data)
    if corner == 0:
        o0 = p
    elif corner == 1:
        o1 = p
    elif corner == 2:
        v0 = p
    elif corner == 3:
        v1 = p
    return _energy_at(element, o0, o1, v0, v1, x_prev, data, dt)


@wp.func
def _frame(element: int, x: wp.array[wp.vec3], data: BendingData):
    """The corners o₀, o₁, v₀, v₁, the normals n₁, n₂, ‖e‖, and whether both triangles and the edge
    are non-degenerate (else the row has no force)."""
    o0, o1, v0, v1 = _positions(element, x, data)
    n1 = wp.cross(v0 - o0, v1 - o0)
    n2 = wp.cross(v1 - o1, v0 - o1)
    le = wp.length(v1 - v0)
    valid = not (wp.dot(n1, n1) < _MIN_AREA2 or wp.dot(n2, n2) < _MIN_AREA2 or le == 0.0)
    return o0, o1, v0, v1, n1, n2, le, valid


@wp.func
def _angle_gradient(
    w: wp.vec4,
    o0: wp.vec3,
    o1: wp.vec3,
    v0: wp.vec3,
    v1: wp.vec3,
    a1: wp.vec3,
    a2: wp.vec3,
    le: float,
    e_hat: wp.vec3,
) -> wp.vec3:
    """Σ_a w_a ∂θ/∂x_a (module docstring; a1 = n₁/‖n₁‖², a2 = n₂/‖n₂‖², le = ‖e‖)."""
    grad_theta = wp.vec3(0.0)
    if w[0] != 0.0:
        grad_theta += w[0] * (-le * a1)
    if w[1] != 0.0:
        grad_theta += w[1] * (-le * a2)
    if w[2] != 0.0:
        grad_theta += w[2] * (-(wp.dot(o0 - v1, e_hat) * a1 + wp.dot(o1 - v1, e_hat) * a2))
    if w[3] != 0.0:
        grad_theta += w[3] * (wp.dot(o0 - v0, e_hat) * a1 + wp.dot(o1 - v0, e_hat) * a2)
    return grad_theta


@wp.func
def bending_pair_hessian(
    element: int, a: int, b: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
) -> wp.mat33:
    """The Gauss–Newton block (k + k_d/h) L₀ ∂θ/∂x_a ∂θ/∂x_bᵀ of corners a, b (a PSD 12×12 over the
    corner pairs, exact where θ = θ₀ and θ = θᵗ; a = b: the block solve's block)."""
    if data.indices[element, 0] < 0 or data.indices[element, 1] < 0:
        return wp.mat33(0.0)
    o0, o1, v0, v1, n1, n2, le, valid = _frame(element, x, data)
    if not valid:
        return wp.mat33(0.0)
    e_hat = (v1 - v0) / le
    wa = wp.vec4(0.0)
    wa[a] = 1.0
    wb = wp.vec4(0.0)
    wb[b] = 1.0
    a1 = n1 / wp.dot(n1, n1)
    a2 = n2 / wp.dot(n2, n2)
    grad_a = _angle_gradient(wa, o0, o1, v0, v1, a1, a2, le, e_hat)
    grad_b = _angle_gradient(wb, o0, o1, v0, v1, a1, a2, le, e_hat)
    stiffness = data.rest_length[element] * (data.properties[element, 0] + data.properties[element, 1] / dt)
    return stiffness * wp.outer(grad_a, grad_b)


@wp.func
def bending_expand(c: float, s: float, g: wp.vec3):
    """(c g, s g gᵀ): a bending force and its Gauss–Newton block from their rank-one parts
    (:func:`bending_force_hessian_parts`; the split block solve stores the parts, 5 floats)."""
    return c * g, s * wp.outer(g, g)


@wp.func
def _parts_at(
    element: int,
    w: wp.vec4,
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
    o0: wp.vec3,
    o1: wp.vec3,
    v0: wp.vec3,
    v1: wp.vec3,
    n1: wp.vec3,
    n2: wp.vec3,
    le: float,
):
    """(c, s, g) of a valid row at its frame (:func:`_frame`): −∂E/∂u = c g and the Gauss–Newton block
    s g gᵀ of the move x_a += w_a u, g = ∇θ·w, c = −∂E/∂θ, s = (k + k_d/h) L₀."""
    e_hat = (v1 - v0) / le
    grad_theta = _angle_gradient(w, o0, o1, v0, v1, n1 / wp.dot(n1, n1), n2 / wp.dot(n2, n2), le, e_hat)
    theta = wp.atan2(wp.dot(wp.cross(n1, n2), e_hat), wp.dot(n1, n2))
    p0, p1, p2, p3 = _positions(element, x_prev, data)
    k = data.properties[element, 0]
    kd_h = data.properties[element, 1] / dt
    rest_length = data.rest_length[element]
    dE_dtheta = rest_length * (
        k * (theta - data.rest_angle[element]) + kd_h * _wrap_angle(theta - _dihedral(p0, p1, p2, p3))
    )
    return -dE_dtheta, rest_length * (k + kd_h), grad_theta


@wp.func
def _parts_w(element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float):
    """(c, s, g) of the move x_a += w_a u (:func:`_parts_at`); a boundary edge's or a degenerate row's
    (0, 0, 0), which :func:`bending_expand` makes zeros."""
    if data.indices[element, 0] < 0 or data.indices[element, 1] < 0:
        return 0.0, 0.0, wp.vec3(0.0)
    o0, o1, v0, v1, n1, n2, le, valid = _frame(element, x, data)
    if not valid:
        return 0.0, 0.0, wp.vec3(0.0)
    return _parts_at(element, w, x_prev, data, dt, o0, o1, v0, v1, n1, n2, le)


@wp.func
def _force_hessian_w(
    element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
):
    """−∂E/∂u and the Gauss–Newton block for the move x_a += w_a u (a corner: w its unit vector)."""
    c, s, g = _parts_w(element, w, x, x_prev, data, dt)
    return bending_expand(c, s, g)


@wp.func
def bending_force_hessian_parts(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
):
    """(c, s, g) of :func:`bending_force_hessian`, which is :func:`bending_expand` of them (a row without
    force: (0, 0, 0), which expands to zeros)."""
    w = wp.vec4(0.0)
    w[corner] = 1.0
    return _parts_w(element, w, x, x_prev, data, dt)


@wp.func
def bending_force_hessian(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
):
    w = wp.vec4(0.0)
    w[corner] = 1.0
    return _force_hessian_w(element, w, x, x_prev, data, dt)


@wp.struct
class BendingGather:
    """What the branch-free force and Hessian of one bending corner reads (registers, not memory): x and
    xᵗ at o₀, o₁, v₀, v₁ (a missing opposite vertex's read at vertex 0, not used), k, k_d, L₀, θ₀, whether
    both opposite vertices exist, the corner."""

    o0: wp.vec3
    o1: wp.vec3
    v0: wp.vec3
    v1: wp.vec3
    p0: wp.vec3
    p1: wp.vec3
    p2: wp.vec3
    p3: wp.vec3
    stiffness: float
    damping: float
    rest_length: float
    rest_angle: float
    interior: bool
    corner: int


@wp.func
def _wrap_angle_branch_free(a: float) -> float:
    """:func:`_wrap_angle` with selects."""
    return wp.where(a > wp.pi, a - 2.0 * wp.pi, wp.where(a <= -wp.pi, a + 2.0 * wp.pi, a))


@wp.func
def _dihedral_branch_free(o0: wp.vec3, o1: wp.vec3, v0: wp.vec3, v1: wp.vec3) -> float:
    """:func:`_dihedral`'s expressions in its order, a select for the degenerate case."""
    n1 = wp.cross(v0 - o0, v1 - o0)
    n2 = wp.cross(v1 - o1, v0 - o1)
    e = v1 - v0
    l1 = wp.length(n1)
    l2 = wp.length(n2)
    le = wp.length(e)
    degenerate = l1 * l1 < _MIN_AREA2 or l2 * l2 < _MIN_AREA2 or le == 0.0
    n1 = n1 / l1
    n2 = n2 / l2
    return wp.where(degenerate, 0.0, wp.atan2(wp.dot(wp.cross(n1, n2), e / le), wp.dot(n1, n2)))


@wp.func
def bending_gather(
    element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData
) -> BendingGather:
    """Every number the branch-free force and Hessian of ``corner`` reads (the four indices once; a
    missing opposite vertex, −1, read at vertex 0)."""
    g = BendingGather()
    i0 = data.indices[element, 0]
    i1 = data.indices[element, 1]
    i2 = data.indices[element, 2]
    i3 = data.indices[element, 3]
    g.interior = not (i0 < 0 or i1 < 0)
    j0 = wp.max(i0, 0)
    j1 = wp.max(i1, 0)
    g.stiffness = data.properties[element, 0]
    g.damping = data.properties[element, 1]
    g.rest_length = data.rest_length[element]
    g.rest_angle = data.rest_angle[element]
    g.o0 = x[j0]
    g.o1 = x[j1]
    g.v0 = x[i2]
    g.v1 = x[i3]
    g.p0 = x_prev[j0]
    g.p1 = x_prev[j1]
    g.p2 = x_prev[i2]
    g.p3 = x_prev[i3]
    g.corner = corner
    return g


@wp.func
def bending_gathered_force_hessian(g: BendingGather, dt: float):
    """:func:`bending_force_hessian`'s arithmetic on gathered numbers (:func:`_frame`, :func:`_parts_at`,
    :func:`bending_expand`: their expressions in their order), every corner's ∂θ term computed and the
    corner's selected, and selects in place of the branches: a boundary edge's or a degenerate row's
    (c, s, g) = (0, 0, 0)."""
    o0 = g.o0
    o1 = g.o1
    v0 = g.v0
    v1 = g.v1
    n1 = wp.cross(v0 - o0, v1 - o0)
    n2 = wp.cross(v1 - o1, v0 - o1)
    le = wp.length(v1 - v0)
    valid = not (wp.dot(n1, n1) < _MIN_AREA2 or wp.dot(n2, n2) < _MIN_AREA2 or le == 0.0)
    e_hat = (v1 - v0) / le
    a1 = n1 / wp.dot(n1, n1)
    a2 = n2 / wp.dot(n2, n2)
    t0 = -le * a1
    t1 = -le * a2
    t2 = -(wp.dot(o0 - v1, e_hat) * a1 + wp.dot(o1 - v1, e_hat) * a2)
    t3 = wp.dot(o0 - v0, e_hat) * a1 + wp.dot(o1 - v0, e_hat) * a2
    term = wp.where(g.corner == 0, t0, wp.where(g.corner == 1, t1, wp.where(g.corner == 2, t2, t3)))
    grad_theta = wp.vec3(0.0)
    grad_theta += 1.0 * term  # _angle_gradient with w the corner's unit vector
    theta = wp.atan2(wp.dot(wp.cross(n1, n2), e_hat), wp.dot(n1, n2))
    k = g.stiffness
    kd_h = g.damping / dt
    rest_length = g.rest_length
    dE_dtheta = rest_length * (
        k * (theta - g.rest_angle)
        + kd_h * _wrap_angle_branch_free(theta - _dihedral_branch_free(g.p0, g.p1, g.p2, g.p3))
    )
    has_force = g.interior and valid
    c = wp.where(has_force, -dE_dtheta, 0.0)
    s = wp.where(has_force, rest_length * (k + kd_h), 0.0)
    return bending_expand(c, s, wp.where(has_force, grad_theta, wp.vec3(0.0)))


@wp.func
def bending_force_hessian_branch_free(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: BendingData,
    dt: float,
):
    """:func:`bending_force_hessian` with no data-dependent branch (``VBDConfig.branch_free``): every
    load first (:func:`bending_gather`), then :func:`bending_gathered_force_hessian`."""
    return bending_gathered_force_hessian(bending_gather(element, corner, x, x_prev, data), dt)


@wp.func
def bending_coarse_force_hessian(
    element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
):
    """−∂E/∂u and the Gauss–Newton block k̃ L₀ (∇θ·w)(∇θ·w)ᵀ of the move x_a += w_a u, ∇θ·w = Σ_a w_a ∂θ/∂x_a,
    and E."""
    f, h = _force_hessian_w(element, w, x, x_prev, data, dt)
    return f, h, bending_energy(element, -1, wp.vec3(0.0), x, x_prev, data, dt)


@wp.func
def bending_coarse_energy(
    element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
) -> float:
    """E of ``element`` after the move x_a += w_a u."""
    if data.indices[element, 0] < 0 or data.indices[element, 1] < 0:
        return 0.0
    o0, o1, v0, v1 = _positions(element, x, data)
    return _energy_at(element, o0 + w[0] * u, o1 + w[1] * u, v0 + w[2] * u, v1 + w[3] * u, x_prev, data, dt)


# ---------------------------------------------------------------- model side (the element-kind table)


@wp.func
def bending_view(elements: Elements):
    """The bending rows and their per-vertex adjacency inside :class:`Elements`."""
    return elements.bending, elements.bending_adj


def bending_upload(model, device) -> BendingData:
    """Views of ``model.edge_*`` (no copies)."""
    data = BendingData()
    data.indices = model.edge_indices
    data.rest_angle = model.edge_rest_angle
    data.rest_length = model.edge_rest_length
    data.properties = model.edge_bending_properties
    return data


def bending_active(model, rows: np.ndarray) -> np.ndarray:
    """Rows with both opposite vertices present and a nonzero stiffness or damping."""
    active = (rows[:, 0] >= 0) & (rows[:, 1] >= 0)
    if rows.shape[0]:
        props = host(model.edge_bending_properties).reshape(rows.shape[0], 2)
        active &= (props[:, 0] != 0.0) | (props[:, 1] != 0.0)
    return active


def bending_validate(model, rows: np.ndarray) -> None:
    check_finite_nonnegative(
        host(model.edge_bending_properties),
        "model.edge_bending_properties (stiffness, damping)",
        "use 0 to disable bending",
    )
    check_finite_nonnegative(host(model.edge_rest_length), "model.edge_rest_length", "rest lengths are distances")
    bad = first_bad(~np.isfinite(host(model.edge_rest_angle)))
    if bad is not None:
        raise ValueError(f"model.edge_rest_angle[{bad}] is not finite; use the rest dihedral angle in radians")


# ---------------------------------------------------------------- float64 reference
# The same energy in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py).


# Bending.  Sign convention of the dihedral angle θ of a row (o₀, o₁, v₀, v₁), the same as
# Newton's edge_rest_angle (ModelBuilder.add_edge(s) → geometry/rest_shape._dihedral_angles):
#
#     n₁ = (x_v0 − x_o0) × (x_v1 − x_o0)        normal of triangle (o₀, v₀, v₁)
#     n₂ = (x_v1 − x_o1) × (x_v0 − x_o1)        normal of triangle (o₁, v₁, v₀)
#     e  = x_v1 − x_v0
#     θ  = atan2((n̂₁ × n̂₂) · ê, n̂₁ · n̂₂)  ∈ (−π, π]
#
# θ = 0 for a flat pair; moving o₀ along +n₁ (folding triangle 1 towards its normal side)
# makes θ negative.  Gradient (Bridson et al. 2003, with this sign):
#     ∂θ/∂x_o0 = −‖e‖ n₁/‖n₁‖²,   ∂θ/∂x_o1 = −‖e‖ n₂/‖n₂‖²,
#     ∂θ/∂x_v0 = −[(x_o0 − x_v1)·ê n₁/‖n₁‖² + (x_o1 − x_v1)·ê n₂/‖n₂‖²],
#     ∂θ/∂x_v1 = +[(x_o0 − x_v0)·ê n₁/‖n₁‖² + (x_o1 − x_v0)·ê n₂/‖n₂‖²].


def reference_block(model, rows: np.ndarray) -> ElementBlock:
    """The bending rows of ``model`` with both opposite vertices and k or k_d ≠ 0, float64."""
    n = rows.shape[0]
    props = np64(model.edge_bending_properties, (n, 2)) if n else np.zeros((0, 2))
    data = {
        "rest_angle": np64(model.edge_rest_angle, (n,)) if n else np.zeros(0),
        "rest_length": np64(model.edge_rest_length, (n,)) if n else np.zeros(0),
        "stiffness": props[:, 0].copy(),
        "damping": props[:, 1].copy(),
    }
    has_energy = (data["stiffness"] != 0.0) | (data["damping"] != 0.0)
    return ElementBlock(rows, data).subset((rows[:, 0] >= 0) & (rows[:, 1] >= 0) & has_energy)


def dihedral_angle(X: np.ndarray) -> np.ndarray:
    """Signed dihedral angle θ [rad] of bending rows X (n, 4, 3) ordered (o₀, o₁, v₀, v₁)."""
    o0, o1, v0, v1 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
    n1 = np.cross(v0 - o0, v1 - o0)
    n2 = np.cross(v1 - o1, v0 - o1)
    e = v1 - v0
    n1 = n1 / norm(n1)[:, None]
    n2 = n2 / norm(n2)[:, None]
    e = e / norm(e)[:, None]
    return np.arctan2(dot(np.cross(n1, n2), e), np.clip(dot(n1, n2), -1.0, 1.0))


def dihedral_angle_gradient(X: np.ndarray) -> np.ndarray:
    """∂θ/∂X (n, 4, 3) of :func:`dihedral_angle`."""
    o0, o1, v0, v1 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
    n1 = np.cross(v0 - o0, v1 - o0)
    n2 = np.cross(v1 - o1, v0 - o1)
    e = v1 - v0
    len_e = norm(e)
    e_hat = e / len_e[:, None]
    a1 = n1 / dot(n1, n1)[:, None]
    a2 = n2 / dot(n2, n2)[:, None]
    d_o0 = -len_e[:, None] * a1
    d_o1 = -len_e[:, None] * a2
    d_v0 = -(dot(o0 - v1, e_hat)[:, None] * a1 + dot(o1 - v1, e_hat)[:, None] * a2)
    d_v1 = dot(o0 - v0, e_hat)[:, None] * a1 + dot(o1 - v0, e_hat)[:, None] * a2
    return np.stack([d_o0, d_o1, d_v0, d_v1], axis=1)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """``a`` [rad] wrapped to (−π, π]."""
    return a - 2.0 * np.pi * np.ceil((a - np.pi) / (2.0 * np.pi))


def reference_prev(X_prev, data) -> dict:
    return {"angle": dihedral_angle(X_prev)}


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """E = ½ k L₀ (θ − θ₀)² + k_d L₀ / (2h) (θ − θᵗ)², θ − θᵗ wrapped to (−π, π].

    θ − θ₀ is not wrapped (as in the definition); both lie in (−π, π].
    """
    prev = reference_prev(X_prev, data) if prev is None else prev
    k, kd = data["stiffness"], data["damping"]
    theta0, L0, theta_t = data["rest_angle"], data["rest_length"], prev["angle"]
    theta = dihedral_angle(X)
    bend = theta - theta0
    rate = wrap_angle(theta - theta_t)
    energy = 0.5 * k * L0 * bend**2 + 0.5 * kd * L0 / dt * rate**2
    dE_dtheta = k * L0 * bend + kd * L0 / dt * rate
    dtheta = dihedral_angle_gradient(X)
    terms = Terms(energy, dE_dtheta[:, None, None] * dtheta)
    if scales:
        # atan2 carries an absolute rounding error of order eps, hence the "+ 1".
        bend_abs = np.abs(theta) + np.abs(theta0) + 1.0
        rate_abs = np.abs(theta) + np.abs(theta_t) + 1.0
        terms.energy_scale = 0.5 * k * L0 * bend_abs**2 + 0.5 * kd * L0 / dt * rate_abs**2
        terms.gradient_scale = (k * L0 * bend_abs + kd * L0 / dt * rate_abs) * np.max(norm(dtheta), axis=1)
    return terms


def dihedral_angle_hessian(X: np.ndarray) -> np.ndarray:
    """∂²θ/∂X² (n, 12, 12): the Jacobian of :func:`dihedral_angle_gradient`, term by term."""
    n = X.shape[0]
    o0, o1, v0, v1 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    zero = np.zeros((n, 3, 3))

    def jac(*blocks):  # (n, 3, 12) from the ∂/∂(o0, o1, v0, v1) blocks
        return np.concatenate(blocks, axis=2)

    D_o0, D_o1 = jac(eye, zero, zero, zero), jac(zero, eye, zero, zero)
    D_v0, D_v1 = jac(zero, zero, eye, zero), jac(zero, zero, zero, eye)
    p1, q1 = v0 - o0, v1 - o0  # n₁ = p₁ × q₁
    p2, q2 = v1 - o1, v0 - o1  # n₂ = p₂ × q₂
    n1, n2 = np.cross(p1, q1), np.cross(p2, q2)
    # d(p × q) = −[q]× dp + [p]× dq
    Dn1 = -skew(q1) @ (D_v0 - D_o0) + skew(p1) @ (D_v1 - D_o0)
    Dn2 = -skew(q2) @ (D_v1 - D_o1) + skew(p2) @ (D_v0 - D_o1)

    def scaled_normal(nv, Dn):  # a = n/‖n‖² and ∂a/∂X
        nn = dot(nv, nv)[:, None, None]
        a = nv / nn[:, :, 0]
        return a, (Dn - 2.0 * nv[:, :, None] * (nv[:, None, :] @ Dn) / nn) / nn

    a1, Da1 = scaled_normal(n1, Dn1)
    a2, Da2 = scaled_normal(n2, Dn2)
    e = v1 - v0
    len_e = norm(e)
    e_hat = e / len_e[:, None]
    De = D_v1 - D_v0
    Dlen = e_hat[:, None, :] @ De  # (n, 1, 12)
    De_hat = ((eye - e_hat[:, :, None] * e_hat[:, None, :]) @ De) / len_e[:, None, None]

    def projection(u, Du):  # s = u·ê and ∂s/∂X (n, 1, 12)
        return dot(u, e_hat), e_hat[:, None, :] @ Du + u[:, None, :] @ De_hat

    def scaled(sv, Ds, a, Da):  # ∂(s a)/∂X
        return a[:, :, None] * Ds + sv[:, None, None] * Da

    s1, Ds1 = projection(o0 - v1, D_o0 - D_v1)
    s2, Ds2 = projection(o1 - v1, D_o1 - D_v1)
    t1, Dt1 = projection(o0 - v0, D_o0 - D_v0)
    t2, Dt2 = projection(o1 - v0, D_o1 - D_v0)
    rows = [
        -scaled(len_e, Dlen, a1, Da1),
        -scaled(len_e, Dlen, a2, Da2),
        -(scaled(s1, Ds1, a1, Da1) + scaled(s2, Ds2, a2, Da2)),
        scaled(t1, Dt1, a1, Da1) + scaled(t2, Dt2, a2, Da2),
    ]
    return np.concatenate(rows, axis=1)


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    k, kd = data["stiffness"], data["damping"]
    theta0, L0, theta_t = data["rest_angle"], data["rest_length"], prev["angle"]
    theta = dihedral_angle(X)
    dE_dtheta = k * L0 * (theta - theta0) + kd * L0 / dt * wrap_angle(theta - theta_t)
    d2E_dtheta2 = (k + kd / dt) * L0
    g = dihedral_angle_gradient(X).reshape(-1, 12)
    gauss_newton = d2E_dtheta2[:, None, None] * g[:, :, None] * g[:, None, :]
    return gauss_newton + dE_dtheta[:, None, None] * dihedral_angle_hessian(X)
