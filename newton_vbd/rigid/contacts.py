"""Rigid contacts as penalty potentials with smoothed friction (paper Sec. 3.5–3.6 applied to bodies).

Each rigid contact of Newton's collision pipeline (``Contacts.rigid_contact_*``) between shape 0
(body b₀ or static) and shape 1 (body b₁ or static), with normal n from 0 to 1 (fixed for the
step), penetration

    d(x) = m₀ + m₁ − n · (X₁ p₁ − X₀ p₀)        (p: body-frame support points, m: margins)

and relative displacement since step start of the surface anchors a = X (p + offset),

    Δ = (a₁ − a₁ᵗ) − (a₀ − a₀ᵗ),

contributes, while d > 0, the particle contacts' model (:mod:`newton_vbd.energies.contact`):

    E_c = ½ k_e d²,   E_d = k_d/(2h) max(d − dᵗ, 0)²  (damping of the approach since step start)
    D   = μ λ f₀(‖(I − nnᵀ)Δ‖),  λ = k_e d lagged    (newton_vbd.energies.friction)

i.e. IPC's f₁ smoothing with ε_u = ε_v h, the Hessian without differentiating ‖u‖. The 3×3
point Hessian ``(k_e + [d > dᵗ] k_d/h) nnᵀ + H_friction`` is mapped to each body's 6×6 block
by :func:`newton_vbd.rigid.math.point_block` at its anchor.

Materials per contact: k_e, k_d the mean of the two shapes' ``shape_material_ke`` / ``kd``
(a shape with k_e ≤ 0 uses ``RigidConfig.contact_stiffness``), μ the geometric mean of
``shape_material_mu`` — Newton's own averaging, so a scene means the same on both solvers.
Restitution is not modeled.

Per step, :func:`prepare_contacts` records the step-start quantities (dᵗ, aᵗ), the coloring
edges, and per-body contact counts; after an exclusive scan, :func:`fill_body_contacts` writes
each body's CSR list of ``contact * 2 + side``. Every array is sized by the contact capacity.
"""

import warp as wp

from ..energies.friction import friction_force_hessian
from .math import body_com_world, point_block

wp.set_module_options({"enable_backward": False})


@wp.struct
class RigidContactData:
    """One step's rigid contacts (capacity ``rigid_contact_max``) and each body's CSR list of them."""

    body: wp.array[wp.vec2i]  # (b₀, b₁); −1: static shape or an unused slot
    point0: wp.array[wp.vec3]  # support point in b₀'s frame (world if static) [m]
    point1: wp.array[wp.vec3]
    anchor0: wp.array[wp.vec3]  # surface anchor point + offset in b₀'s frame [m]
    anchor1: wp.array[wp.vec3]
    normal: wp.array[wp.vec3]  # world, from shape 0 to shape 1
    margin: wp.array[float]  # m₀ + m₁ [m]
    material: wp.array[wp.vec3]  # (k_e [N/m], k_d [N·s/m], μ)
    penetration_start: wp.array[float]  # max(dᵗ, 0) [m]: where the damper counts the approach from
    anchor0_start: wp.array[wp.vec3]  # aᵗ, world [m]
    anchor1_start: wp.array[wp.vec3]
    body_offsets: wp.array[wp.int32]  # CSR start per body (exclusive scan of body_counts)
    body_counts: wp.array[wp.int32]
    body_entries: wp.array[wp.int32]  # contact * 2 + side


@wp.func
def _pose(body: int, body_q: wp.array[wp.transform]) -> wp.transform:
    if body < 0:
        return wp.transform_identity()
    return body_q[body]


@wp.func
def _penetration(i: int, contacts: RigidContactData, X0: wp.transform, X1: wp.transform) -> float:
    p0 = wp.transform_point(X0, contacts.point0[i])
    p1 = wp.transform_point(X1, contacts.point1[i])
    return contacts.margin[i] - wp.dot(contacts.normal[i], p1 - p0)


@wp.func
def _solved(body: int, body_solved: wp.array[wp.int32]) -> bool:
    if body < 0:
        return False
    return body_solved[body] != 0


@wp.kernel
def prepare_contacts(
    # Contacts (Newton's CollisionPipeline output):
    contact_count: wp.array[wp.int32],
    contact_max: int,
    shape0: wp.array[wp.int32],
    shape1: wp.array[wp.int32],
    point0: wp.array[wp.vec3],
    point1: wp.array[wp.vec3],
    offset0: wp.array[wp.vec3],
    offset1: wp.array[wp.vec3],
    normal: wp.array[wp.vec3],
    margin0: wp.array[float],
    margin1: wp.array[float],
    # Model:
    shape_body: wp.array[wp.int32],
    shape_ke: wp.array[float],
    shape_kd: wp.array[float],
    shape_mu: wp.array[float],
    default_ke: float,
    body_solved: wp.array[wp.int32],
    # State in:
    body_q_start: wp.array[wp.transform],
    edge_offset: int,
    # Out:
    contacts: RigidContactData,
    edges_out: wp.array[wp.vec2i],
):
    """One thread per contact slot of our capacity; slots past the live count are cleared."""
    i = wp.tid()
    invalid = wp.vec2i(-1, -1)
    edges_out[edge_offset + i] = invalid
    if i >= wp.min(contact_count[0], contact_max):
        contacts.body[i] = invalid
        return
    s0 = shape0[i]
    s1 = shape1[i]
    b0 = shape_body[s0]
    b1 = shape_body[s1]
    solved0 = _solved(b0, body_solved)
    solved1 = _solved(b1, body_solved)
    if b0 == b1 or not (solved0 or solved1):
        contacts.body[i] = invalid
        return
    contacts.body[i] = wp.vec2i(b0, b1)
    contacts.point0[i] = point0[i]
    contacts.point1[i] = point1[i]
    contacts.anchor0[i] = point0[i] + offset0[i]
    contacts.anchor1[i] = point1[i] + offset1[i]
    contacts.normal[i] = normal[i]
    contacts.margin[i] = margin0[i] + margin1[i]
    ke0 = shape_ke[s0]
    ke1 = shape_ke[s1]
    if ke0 <= 0.0:
        ke0 = default_ke
    if ke1 <= 0.0:
        ke1 = default_ke
    mu = wp.sqrt(wp.max(shape_mu[s0], 0.0) * wp.max(shape_mu[s1], 0.0))
    kd = wp.max(0.5 * (shape_kd[s0] + shape_kd[s1]), 0.0)
    contacts.material[i] = wp.vec3(0.5 * (ke0 + ke1), kd, mu)
    X0 = _pose(b0, body_q_start)
    X1 = _pose(b1, body_q_start)
    # The damper counts the approach from where the contact closes: a contact that opens the step
    # apart starts at 0, or its force would jump by (k_d/h)|dᵗ| as it closes (the minimum then sits
    # on the jump, and the block step hops across it every sweep: a light body bounces).
    contacts.penetration_start[i] = wp.max(_penetration(i, contacts, X0, X1), 0.0)
    contacts.anchor0_start[i] = wp.transform_point(X0, contacts.anchor0[i])
    contacts.anchor1_start[i] = wp.transform_point(X1, contacts.anchor1[i])
    if solved0:
        wp.atomic_add(contacts.body_counts, b0, 1)
    if solved1:
        wp.atomic_add(contacts.body_counts, b1, 1)
    if solved0 and solved1:
        edges_out[edge_offset + i] = wp.vec2i(b0, b1)


@wp.kernel
def fill_body_contacts(
    body_solved: wp.array[wp.int32],
    contacts: RigidContactData,
    cursor: wp.array[wp.int32],  # zeroed before the launch
):
    i = wp.tid()
    b = contacts.body[i]
    for side in range(2):
        body = b[side]
        if _solved(body, body_solved):
            slot = wp.atomic_add(cursor, body, 1)
            contacts.body_entries[contacts.body_offsets[body] + slot] = 2 * i + side


@wp.func
def contact_side_block(
    i: int,
    side: int,
    contacts: RigidContactData,
    X0: wp.transform,
    X1: wp.transform,
    anchor0_start: wp.vec3,
    anchor1_start: wp.vec3,
    penetration_start: float,
    material: wp.vec3,  # (k_e, k_d, μ) of the contact
    com: wp.vec3,  # the side's body's COM, body frame
    dt: float,
    friction_epsilon: float,
):
    """:func:`contact_block` at the poses X0, X1 with the step-start quantities given (the adjoint
    recomputes them from the step-start poses, :mod:`newton_vbd.adjoint.rigid`)."""
    penetration = _penetration(i, contacts, X0, X1)
    zero3 = wp.vec3(0.0)
    zero33 = wp.mat33(0.0)
    if penetration <= 0.0:
        return zero3, zero3, zero33, zero33, zero33
    ke = material[0]
    kd_h = material[1] / dt
    n = contacts.normal[i]
    normal_force = ke * penetration
    normal_stiffness = ke
    approach = penetration - penetration_start
    if approach > 0.0:
        normal_force += kd_h * approach
        normal_stiffness += kd_h
    a0 = wp.transform_point(X0, contacts.anchor0[i])
    a1 = wp.transform_point(X1, contacts.anchor1[i])
    rel = (a1 - anchor1_start) - (a0 - anchor0_start)
    friction, friction_hessian = friction_force_hessian(material[2], ke * penetration, n, rel, friction_epsilon * dt)
    # The normal force is −∂E/∂x of d(x), which moves with the support point p, so it acts at p's
    # lever; friction acts where the surfaces slide, at the anchor's. At the anchor's lever the
    # normal force of a round shape (anchor = p + radius · body-frame offset) would torque it about
    # its own axis once it turns (no such term is in the energy): a capsule's axial spin feeds itself.
    sign = 1.0
    X = X1
    point = contacts.point1[i]
    anchor = a1
    if side == 0:
        sign = -1.0
        X = X0
        point = contacts.point0[i]
        anchor = a0
    c = body_com_world(X, com)
    f, tau, A, B, C = point_block(
        wp.transform_point(X, point) - c, sign * normal_force * n, normal_stiffness * wp.outer(n, n)
    )
    ff, tf, Af, Bf, Cf = point_block(anchor - c, sign * friction, friction_hessian)
    return f + ff, tau + tf, A + Af, B + Bf, C + Cf


@wp.func
def contact_block(
    entry: int,
    contacts: RigidContactData,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    dt: float,
    friction_epsilon: float,
):
    """(f, τ, A, B, C) of contact ``entry >> 1`` on its side ``entry & 1`` (see the module docstring)."""
    i = entry >> 1
    side = entry & 1
    b = contacts.body[i]
    return contact_side_block(
        i,
        side,
        contacts,
        _pose(b[0], body_q),
        _pose(b[1], body_q),
        contacts.anchor0_start[i],
        contacts.anchor1_start[i],
        contacts.penetration_start[i],
        contacts.material[i],
        body_com[b[side]],
        dt,
        friction_epsilon,
    )


@wp.kernel
def contact_wrenches(
    # Contacts:
    contact_count: wp.array[wp.int32],
    contacts: RigidContactData,
    # State:
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    dt: float,
    friction_epsilon: float,
    # Out:
    wrench_out: wp.array[wp.spatial_vector],
):
    """Newton's ``contact_f`` convention per contact slot: the force on shape 0's body and its torque
    about that body's COM (the world origin for a static shape), world frame, at the given poses, by
    the same force law as the solve. Unused slots and contacts between unsolved bodies are zero."""
    i = wp.tid()
    wrench_out[i] = wp.spatial_vector()
    if i >= contact_count[0]:
        return
    b = contacts.body[i]
    if b[0] < 0 and b[1] < 0:
        return
    if b[0] >= 0:
        f, tau, _a, _b, _c = contact_block(2 * i, contacts, body_q, body_com, dt, friction_epsilon)
        wrench_out[i] = wp.spatial_vector(f, tau)
        return
    f1, _tau, _a, _b, _c = contact_block(2 * i + 1, contacts, body_q, body_com, dt, friction_epsilon)
    anchor = contacts.anchor0[i]  # world: shape 0 is static
    wrench_out[i] = wp.spatial_vector(-f1, wp.cross(anchor, -f1))
