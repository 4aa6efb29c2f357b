"""Contact energies (paper Sec. 3.5): particle–shape, vertex–triangle and edge–edge.

Every contact is a signed distance s(x) between its two sides with a contact distance r
(particle radius + shape margin for shapes, ``self_contact_radius`` for surfaces), the
penetration d = r − s, and the normal n = ∂s/∂(contact point), held fixed when differentiating:

    E_c = ½ k_c d²                                   (d > 0; zero otherwise)
    E_d = k_d / (2h) min(n·Δ, 0)²                    (damping of the approach rate)
    D   = μ λ f₀(‖(I − nnᵀ) Δ‖),  λ = k_c d lagged   (friction, :mod:`.friction`)

Δ = Σ_j w_j (x_j − x_jᵗ) is the relative displacement of the two contact points since the step
start, with the corner weights w of the pair (a shape side moves by its surface velocity times h):

    particle–shape:   w = (1),               shape point p(t+h) = p + h v_shape
      edge or face:   w = (b₀, b₁[, b₂])      (full-surface records: the soft point Σ b_k x_k)
    vertex–triangle:  w = (1, −b₀, −b₁, −b₂)  (b the closest point's barycentric weights)
    edge–edge:        w = (1 − s, s, −(1 − t), −t)

so the corner c of a contact gets the force and PSD Hessian block

    f_c = w_c (k_c d n − (k_d/h) min(n·Δ, 0) n) + w_c f_friction,
    H_c = ω_c ((k_c + [n·Δ < 0] k_d/h) nnᵀ + H_friction),   ω_c = |w_c| Σ_{j ~ c} |w_j|

(Gauss–Newton: the curvature of s, which would make the block indefinite, is dropped). The
weights of a pair sum to zero, so contact forces between deformables are equal and opposite;
those of an edge/face record against a shape sum to one, so its corners share the force on
the soft point (the shape's body takes minus their sum). An edge/face record's contact
distance is its corners' largest particle radius plus the shape margin, as in Newton's SolverVBD.
The vertices of one VT or EE pair may share a color (contacts change every step, so the
coloring cannot include them): they then update in the same parallel sweep, each against the
others' previous positions (Jacobi within the color), which VBD accepts for contacts. The sum j ~ c runs over the
pair's vertices of c's color (c included), so ω_c = w_c² unless a partner shares the color;
then the larger Hessian keeps the Jacobi step from overshooting (forces and fixed point are
unchanged). With ``VBDConfig.self_contact_jacobi_hessian = False`` a self-contact corner takes
Newton's ω_c = w_c² (Newton's SolverVBD, whose DAT bound cuts such an overshoot back).

Signatures follow the elastic energies (habit 2): ``<name>_force_hessian(slot, corner, x,
x_prev, data, dt)`` and ``<name>_energy(slot, corner, p, x, x_prev, data, dt)``, where ``slot``
indexes the contact buffers of :class:`newton_vbd.contacts.ContactData`.
"""

import warp as wp

from ..geometry import ee_signed_distance, vt_signed_distance
from ..types import ContactData, slot_feature
from .friction import friction_energy, friction_force_hessian


@wp.func
def _response(d: float, n: wp.vec3, rel: wp.vec3, material: wp.vec4, eps_u: float, dt: float, w: float, w_sq: float):
    """Force and Hessian on a corner of weight w (Hessian scaled by w_sq ≥ w²); material = (k_c, k_d, μ, ·)."""
    ke = material[0]
    kd = material[1]
    nn = wp.outer(n, n)
    f = (w * ke * d) * n
    h = (w_sq * ke) * nn
    vn = wp.dot(n, rel)
    if vn < 0.0 and kd > 0.0:
        f -= (w * kd / dt * vn) * n
        h += (w_sq * kd / dt) * nn
    ff, hf = friction_force_hessian(material[2], ke * d, n, rel, eps_u)
    return f + w * ff, h + w_sq * hf


@wp.func
def _jacobi_weight_sq(indices: wp.vec4i, weights: wp.vec4, corner: int, color: wp.array[wp.int32]) -> float:
    """|w_c| Σ_j |w_j| over the pair's vertices j of the corner's color (w_c² when it has none).

    Vertices of one color update in parallel, each against the others' old positions (Jacobi).
    Scaling the Hessian block of a pair to the row sum of its same-colored part keeps that
    Jacobi step diagonally dominant, so two vertices of one color on opposite sides of a stiff
    contact do not overshoot each other; the force, hence the solution, is unchanged.
    """
    mine = color[indices[corner]]
    total = float(0.0)
    for j in range(4):
        if color[indices[j]] == mine:
            total += wp.abs(weights[j])
    return wp.abs(weights[corner]) * total


@wp.func
def _corner_weight_sq(indices: wp.vec4i, weights: wp.vec4, corner: int, data: ContactData) -> float:
    """The Hessian weight of a self-contact corner: :func:`_jacobi_weight_sq`, or Newton's w_c²
    (``VBDConfig.self_contact_jacobi_hessian = False``)."""
    if data.surface.plain_hessian != 0:
        return weights[corner] * weights[corner]
    return _jacobi_weight_sq(indices, weights, corner, data.surface.color)


@wp.func
def _energy(d: float, n: wp.vec3, rel: wp.vec3, material: wp.vec4, eps_u: float, dt: float) -> float:
    ke = material[0]
    energy = 0.5 * ke * d * d
    vn = wp.dot(n, rel)
    if vn < 0.0:
        energy += 0.5 * material[1] / dt * vn * vn
    return energy + friction_energy(material[2], ke * d, n, rel, eps_u)


# ---------------------------------------------------------------- particle–shape


@wp.func
def _shape_penetration(slot: int, point: wp.vec3, data: ContactData, dt: float) -> float:
    shapes = data.shapes
    p_end = shapes.point[slot] + dt * shapes.velocity[slot]
    return shapes.material[slot][3] - wp.dot(shapes.normal[slot], point - p_end)


@wp.func
def _shape_contact_point(
    slot: int, p: wp.vec3, replace: bool, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData
):
    """(c, Δc, w, w_sq) of a particle–shape slot: the soft contact point c = Σ_k b_k x_k of its
    record (the particle, or the edge/face point at barycentric weights b), its displacement
    since the step start, the slot's corner weight w = b_i and the Jacobi weight w_sq = w Σ_j b_j
    over the record's corners of the slot particle's color (x_i = p when ``replace``)."""
    shapes = data.shapes
    i = slot // shapes.capacity
    feature = slot_feature(shapes, slot)
    if feature[1] < 0:  # a particle record: c = x_i
        xi = x[i]
        if replace:
            xi = p
        return xi, xi - x_prev[i], 1.0, 1.0
    b = shapes.weights[slot]
    mine = shapes.color[i]
    c = wp.vec3(0.0)
    dc = wp.vec3(0.0)
    w = float(0.0)
    same = float(0.0)
    for k in range(3):
        v = feature[k]
        if v >= 0:
            xv = x[v]
            if v == i:
                w = b[k]
                if replace:
                    xv = p
            c += b[k] * xv
            dc += b[k] * (xv - x_prev[v])
            if shapes.color[v] == mine:
                same += wp.abs(b[k])
    return c, dc, w, wp.abs(w) * same


@wp.func
def shape_contact_point_force_hessian(
    slot: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
):
    """(F, H, w, w_sq): the force on the soft contact point and the Hessian of the contact's
    potential in it, the slot's corner weight and Jacobi weight (:func:`_shape_contact_point`)."""
    c, dc, w, w_sq = _shape_contact_point(slot, wp.vec3(0.0), False, x, x_prev, data)
    d = _shape_penetration(slot, c, data, dt)
    if d <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0), w, w_sq
    shapes = data.shapes
    rel = dc - dt * shapes.velocity[slot]
    f, h = _response(d, shapes.normal[slot], rel, shapes.material[slot], data.friction_epsilon * dt, dt, 1.0, 1.0)
    return f, h, w, w_sq


@wp.func
def shape_contact_particle_force(
    slot: int,
    x: wp.array[wp.vec3],
    x_start: wp.array[wp.vec3],
    shape_point: wp.vec3,
    shape_move: wp.vec3,
    data: ContactData,
    dt: float,
) -> wp.vec3:
    """The force on slot ``slot``'s particle from its shape (normal, material) at ``shape_point``, which
    moved by ``shape_move``, for soft points at ``x`` that moved from ``x_start`` over a step of size ``dt``:
    the solve's force law over another history than the slot's own step (a coupler's whole step,
    evaluated after it). An edge or face record's force acts at its point c = Σ_k b_k x_k; the slot's
    particle gets its barycentric share b_i of it, as in the solve."""
    c, dc, w, _w_sq = _shape_contact_point(slot, wp.vec3(0.0), False, x, x_start, data)
    shapes = data.shapes
    n = shapes.normal[slot]
    d = shapes.material[slot][3] - wp.dot(n, c - shape_point)
    if d <= 0.0:
        return wp.vec3(0.0)
    f, _h = _response(d, n, dc - shape_move, shapes.material[slot], data.friction_epsilon * dt, dt, 1.0, 1.0)
    return w * f


@wp.func
def shape_contact_force_hessian(
    slot: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
):
    """Force and Hessian block of a particle–shape slot at its particle (``corner`` unused: a slot
    belongs to one particle, ``slot // capacity``; it is w F and w_sq H of the record's point)."""
    f, h, w, w_sq = shape_contact_point_force_hessian(slot, x, x_prev, data, dt)
    return w * f, w_sq * h


@wp.func
def shape_contact_energy(
    slot: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
    dt: float,
) -> float:
    c, dc, w, w_sq = _shape_contact_point(slot, p, True, x, x_prev, data)
    d = _shape_penetration(slot, c, data, dt)
    if d <= 0.0:
        return 0.0
    rel = dc - dt * data.shapes.velocity[slot]
    return _energy(d, data.shapes.normal[slot], rel, data.shapes.material[slot], data.friction_epsilon * dt, dt)


# ---------------------------------------------------------------- vertex–triangle


@wp.func
def _surface_material(data: ContactData) -> wp.vec4:
    s = data.surface
    return wp.vec4(s.ke, s.kd, s.mu, s.radius)


@wp.func
def _corner_positions(indices: wp.vec4i, corner: int, p: wp.vec3, replace: bool, x: wp.array[wp.vec3]):
    """The four corner positions of a VT or EE pair, corner ``corner`` at ``p`` when ``replace``."""
    x0 = x[indices[0]]
    x1 = x[indices[1]]
    x2 = x[indices[2]]
    x3 = x[indices[3]]
    if replace:
        if corner == 0:
            x0 = p
        elif corner == 1:
            x1 = p
        elif corner == 2:
            x2 = p
        else:
            x3 = p
    return x0, x1, x2, x3


@wp.func
def _vt_evaluate(
    slot: int,
    corner: int,
    p: wp.vec3,
    replace: bool,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
):
    """(d, n, Δ, w): penetration, normal, relative displacement and corner weights of VT slot."""
    s = data.surface
    v = slot // s.vt_capacity
    t = s.vt_triangle[slot]
    a = s.triangles[t, 0]
    b = s.triangles[t, 1]
    c = s.triangles[t, 2]
    xv, xa, xb, xc = _corner_positions(wp.vec4i(v, a, b, c), corner, p, replace, x)
    dist, n, bary = vt_signed_distance(xv, xa, xb, xc, s.vt_side[slot])
    weights = wp.vec4(1.0, -bary[0], -bary[1], -bary[2])
    rel = (xv - x_prev[v]) - bary[0] * (xa - x_prev[a]) - bary[1] * (xb - x_prev[b]) - bary[2] * (xc - x_prev[c])
    return s.radius - dist, n, rel, weights, wp.vec4i(v, a, b, c)


@wp.func
def vt_contact_force_hessian(
    slot: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
):
    d, n, rel, weights, indices = _vt_evaluate(slot, corner, wp.vec3(0.0), False, x, x_prev, data)
    if d <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    w_sq = _corner_weight_sq(indices, weights, corner, data)
    return _response(d, n, rel, _surface_material(data), data.friction_epsilon * dt, dt, weights[corner], w_sq)


@wp.func
def vt_contact_energy(
    slot: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
    dt: float,
) -> float:
    d, n, rel, weights, indices = _vt_evaluate(slot, corner, p, True, x, x_prev, data)
    if d <= 0.0:
        return 0.0
    return _energy(d, n, rel, _surface_material(data), data.friction_epsilon * dt, dt)


# ---------------------------------------------------------------- edge–edge


@wp.func
def _ee_evaluate(
    slot: int,
    corner: int,
    p: wp.vec3,
    replace: bool,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
):
    s = data.surface
    e = slot // s.ee_capacity
    f = s.ee_edge[slot]
    i0 = s.edges[e, 0]
    i1 = s.edges[e, 1]
    j0 = s.edges[f, 0]
    j1 = s.edges[f, 1]
    p0, p1, q0, q1 = _corner_positions(wp.vec4i(i0, i1, j0, j1), corner, p, replace, x)
    dist, n, st = ee_signed_distance(p0, p1, q0, q1, s.ee_side[slot])
    weights = wp.vec4(1.0 - st[0], st[0], st[1] - 1.0, -st[1])
    indices = wp.vec4i(i0, i1, j0, j1)
    rel = (
        weights[0] * (p0 - x_prev[i0])
        + weights[1] * (p1 - x_prev[i1])
        + weights[2] * (q0 - x_prev[j0])
        + weights[3] * (q1 - x_prev[j1])
    )
    return s.radius - dist, n, rel, weights, indices


@wp.func
def ee_contact_force_hessian(
    slot: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
):
    d, n, rel, weights, indices = _ee_evaluate(slot, corner, wp.vec3(0.0), False, x, x_prev, data)
    if d <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    w_sq = _corner_weight_sq(indices, weights, corner, data)
    return _response(d, n, rel, _surface_material(data), data.friction_epsilon * dt, dt, weights[corner], w_sq)


@wp.func
def ee_contact_energy(
    slot: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
    dt: float,
) -> float:
    d, n, rel, weights, indices = _ee_evaluate(slot, corner, p, True, x, x_prev, data)
    if d <= 0.0:
        return 0.0
    return _energy(d, n, rel, _surface_material(data), data.friction_epsilon * dt, dt)


# ---------------------------------------------------------------- float64 reference (NumPy)


def reference_shape_contact_terms(x, x_prev, contacts, dt: float):
    """Particle–shape contact terms in float64 for :mod:`newton_vbd.reference`, vectorized over contacts.

    ``x``, ``x_prev`` (m, 3): the contacts' particle positions now and at the step start;
    ``contacts`` a :class:`newton_vbd.reference.ShapeContacts`, whose ``normal_force`` λ is the
    lagged friction normal force (held constant here; damping and friction act where λ > 0).
    Returns (energy (m,) [J], gradient (m, 3)
    ∂E/∂x [N], Hessian (m, 3, 3) [N/m], penetration d (m,) [m]). The energy is that of
    :func:`shape_contact_energy` with λ in place of k_c d; the Hessian is exact (with λ held) and
    PSD: the friction block is μλ [f₁(y)/y (P − ûûᵀ) + f₁′(y) ûûᵀ], P = I − nnᵀ, û = u/‖u‖,
    f₁′ = 2/ε_u − 2y/ε_u² ≥ 0 below ε_u and 0 above (the block solve drops the f₁′ − f₁/y radial
    correction, which Newton here needs on sliding contacts).
    """
    import numpy as np  # noqa: PLC0415 (NumPy is for the reference only)

    c = contacts
    n = c.normal
    d = c.radius - np.einsum("ij,ij->i", n, x - (c.point + dt * c.velocity))
    touching = d > 0.0
    rel = (x - x_prev) - dt * c.velocity
    vn = np.einsum("ij,ij->i", n, rel)
    # The contact's active set for damping and friction is held with λ (smooth in x): both act
    # where λ > 0. At the lagged fixed point λ = k_c max(d, 0), i.e. where the contact touches,
    # as in the block solve; holding it keeps G smooth for the Newton line search.
    held = c.normal_force > 0.0
    approaching = held & (vn < 0.0) & (c.kd > 0.0)
    eps_u = c.friction_epsilon * dt
    u = rel - vn[:, None] * n
    y = np.sqrt(np.einsum("ij,ij->i", u, u))
    slow = y < eps_u
    f0 = np.where(slow, y * y * (1.0 / eps_u - y / (3.0 * eps_u * eps_u)) + eps_u / 3.0, y)
    f1_over_y = np.where(slow, (2.0 - y / eps_u) / eps_u, 1.0 / np.maximum(y, 1e-300))
    mu_lam = np.where(held & (c.mu > 0.0), c.mu * c.normal_force, 0.0)

    energy = np.where(touching, 0.5 * c.ke * d * d, 0.0)
    energy += np.where(approaching, 0.5 * c.kd / dt * vn * vn, 0.0)
    energy += mu_lam * f0
    scale = np.where(touching, c.ke * d, 0.0) - np.where(approaching, c.kd / dt * vn, 0.0)
    gradient = -scale[:, None] * n + (mu_lam * f1_over_y)[:, None] * u
    nn = n[:, :, None] * n[:, None, :]
    k = np.where(touching, c.ke, 0.0) + np.where(approaching, c.kd / dt, 0.0)
    u_hat = u / np.maximum(y, 1e-300)[:, None]
    uu = np.where((y > 0.0)[:, None, None], u_hat[:, :, None] * u_hat[:, None, :], 0.0)
    f1_prime = np.where(slow, 2.0 / eps_u - 2.0 * y / (eps_u * eps_u), 0.0)
    tangent = f1_over_y[:, None, None] * (np.eye(3)[None] - nn - uu) + f1_prime[:, None, None] * uu
    hessian = k[:, None, None] * nn + mu_lam[:, None, None] * tangent
    return energy, gradient, hessian, d
