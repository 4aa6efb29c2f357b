"""The particle–shape contacts' material adjoint, carried from the contact slots to the shapes.

The gather (:func:`newton_vbd.contacts.make_gather_shape_contacts`) writes each slot's pair material
from the model's particle side and the slot's shape s, as Newton's ``SolverVBD`` combines them:

    k_c = ½ (soft_contact_ke + shape_material_ke[s])    ∂k_c/∂ke_s = ½
    k_d = ½ (soft_contact_kd + shape_material_kd[s])    ∂k_d/∂kd_s = ½
    μ   = √(soft_contact_mu · shape_material_mu[s])     ∂μ/∂μ_s   = μ / (2 μ_s)   (μ_s > 0)

The residual's adjoint (:mod:`.residual`, and the coupled contacts' wrenches, :mod:`.coupled`) leaves
m̄ = (k̄_c, k̄_d, μ̄, ·) in the record's ``shapes.material.grad``; :func:`material_to_shapes` adds each
slot's share into ``shape_material_ke/kd/mu.grad``. The slot's shape is Newton's record's
(``soft_contact_shape[record]``), copied at the step's end (:func:`slot_shapes`): the pipeline
rewrites its records before a backward runs. ``soft_contact_*`` are Python floats of the model and
get no gradient. A shape with μ_s = 0 gets none for μ (√ has no derivative there).
"""

from __future__ import annotations

import warp as wp

from ..types import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)

MATERIAL_FIELDS = ("shape_material_ke", "shape_material_kd", "shape_material_mu")
"""The model arrays :func:`material_to_shapes` writes adjoints into."""


@wp.kernel
def slot_shapes(
    count: wp.array[wp.int32],
    capacity: int,
    record: wp.array[wp.int32],
    contact_shape: wp.array[wp.int32],
    # Out:
    shape_out: wp.array[wp.int32],
):
    """Each slot's shape (−1 for a slot not in use), from Newton's record the slot was gathered from."""
    slot = wp.tid()
    p = slot // capacity
    shape_out[slot] = -1
    if slot - p * capacity < wp.min(count[p], capacity):
        shape_out[slot] = contact_shape[record[slot]]


@wp.kernel
def material_to_shapes(
    slot_shape: wp.array[wp.int32],
    adj_material: wp.array[wp.vec4],
    shape_mu: wp.array[float],
    soft_mu: float,
    # Out (accumulated):
    adj_ke: wp.array[float],
    adj_kd: wp.array[float],
    adj_mu: wp.array[float],
):
    """shape_material_*.grad[s] += the slot's m̄ through the combination rules (module docstring)."""
    slot = wp.tid()
    s = slot_shape[slot]
    if s < 0:
        return
    g = adj_material[slot]
    wp.atomic_add(adj_ke, s, 0.5 * g[0])
    wp.atomic_add(adj_kd, s, 0.5 * g[1])
    m = shape_mu[s]
    if m > 0.0:
        wp.atomic_add(adj_mu, s, g[2] * wp.sqrt(soft_mu * m) / (2.0 * m))


def differentiated(model) -> bool:
    """Whether some ``shape_material_*`` array of ``model`` has a ``.grad`` (a taped step then carries
    the slots' material adjoint to them)."""
    arrays = [getattr(model, name, None) for name in MATERIAL_FIELDS]
    return any(a is not None and a.size and a.requires_grad and a.grad is not None for a in arrays)
