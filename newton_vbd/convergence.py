"""Device-side convergence measure: the merit G(x) and the force residual ‖∇G(x)‖.

Both are accumulated in float64 with atomics into one row of a record array (one row per
iteration), so measuring needs no host synchronisation and stays inside a CUDA graph.
Only the free particles contribute to the residual (fixed ones have no unknowns).

Contacts enter as in the block solve: each particle–shape, vertex–triangle and edge–edge slot
in use adds its energy once (penalty, approach damping, friction with the normal force lagged
at the iterate), and each vertex's residual includes its contact forces. Particle–body
attachments count as contacts (a hard one's energy and force with the current multiplier, so
across its dual ascent G is not monotone; its residual adds the force of the pending multiplier
step −ρ C, so a step is solved only once the hard attachments are closed too).

A third column holds the square of a float32 rounding floor of the residual,
ROUNDOFF · eps₃₂ · (m_i/h² + tr H_i/3)(‖x_i‖ + ‖y_i‖) per vertex (H_i the vertex's elastic and
contact Hessian block): every force term is a stiffness times a difference of float32
positions, so below it the float32 residual is noise. :func:`check_tolerance`
(one thread, after each iteration) compares the record with the tolerance and clears the
"still iterating" flag that the next iteration's conditional launch reads. With
``VBDConfig.tolerance_residual="sweep"`` the residual and floor columns of row n + 1 are summed by
the block solve of sweep n instead (:func:`newton_vbd.particle_solve.add_sweep_residual`), from
each vertex's force before its update: no extra force pass.
"""

import functools

import warp as wp

from .energies import KINDS, MEMBRANES
from .energies.attachment import attachment_energy, attachment_multiplier_force
from .energies.contact import ee_contact_energy, shape_contact_energy, vt_contact_energy
from .particle_solve import make_vertex_contact_force_hessian, make_vertex_force_hessian
from .types import (
    COLUMNS,
    ENERGY,
    EPS32,
    FLOOR_SQ,
    MODULE_OPTIONS,
    NO_CONTACTS,
    RESIDUAL_SQ,
    ROUNDOFF,
    ContactData,
    ContactFlags,
    ElementFlags,
    Elements,
    is_free,
    slot_feature,
)

__all__ = ["COLUMNS", "ENERGY", "EPS32", "FLOOR_SQ", "RESIDUAL_SQ", "ROUNDOFF"]  # the record layout, from types

MEASURE_RESIDUAL, MEASURE_LOSS = 0, 1


def _element_energy_kernel(energy_func, data_type, name: str):
    def element_energy(
        data: data_type,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        row: int,
        record_out: wp.array2d[wp.float64],
    ):
        e = wp.tid()
        energy = energy_func(e, -1, wp.vec3(0.0), x, x_prev, data, dt)
        wp.atomic_add(record_out, row, ENERGY, wp.float64(energy))

    return wp.kernel(element_energy, name=name, module="unique", module_options=MODULE_OPTIONS)


ELEMENT_ENERGY_KERNELS = {
    kind.key: _element_energy_kernel(kind.energy, kind.data_type, f"vbd_energy_{kind.key}")
    for kind in (*KINDS, *MEMBRANES.values())
}
"""Per element kind and model (:attr:`~newton_vbd.energies.ElementKind.key`): a kernel adding Σ_e E_e(x)
into a record row (each compiles on its first launch, so only a scene's own)."""


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def shape_contact_energies(
    data: ContactData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    row: int,
    record_out: wp.array2d[wp.float64],
):
    """Σ over particle–shape records in use (one thread per slot) into G."""
    slot = wp.tid()
    cap = data.shapes.capacity
    i = slot // cap
    if slot - i * cap >= wp.min(data.shapes.count[i], cap):
        return
    if slot_feature(data.shapes, slot)[0] != i:
        return  # an edge/face record counts once, at its owner slot
    energy = shape_contact_energy(slot, 0, x[i], x, x_prev, data, dt)
    wp.atomic_add(record_out, row, ENERGY, wp.float64(energy))


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def vt_contact_energies(
    data: ContactData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    row: int,
    record_out: wp.array2d[wp.float64],
):
    """Σ over vertex–triangle slots in use into G (each pair once, at its vertex's slot)."""
    slot = wp.tid()
    s = data.surface
    v = slot // s.vt_capacity
    if slot - v * s.vt_capacity >= wp.min(s.vt_count[v], s.vt_capacity):
        return
    energy = vt_contact_energy(slot, 0, x[v], x, x_prev, data, dt)
    wp.atomic_add(record_out, row, ENERGY, wp.float64(energy))


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def ee_contact_energies(
    data: ContactData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    row: int,
    record_out: wp.array2d[wp.float64],
):
    """Σ over edge–edge slots in use into G (each pair once, at its lower edge's slot)."""
    slot = wp.tid()
    s = data.surface
    e = slot // s.ee_capacity
    if slot - e * s.ee_capacity >= wp.min(s.ee_count[e], s.ee_capacity):
        return
    energy = ee_contact_energy(slot, 0, x[s.edges[e, 0]], x, x_prev, data, dt)
    wp.atomic_add(record_out, row, ENERGY, wp.float64(energy))


attachment_energies = _element_energy_kernel(attachment_energy, ContactData, "attachment_energies")
"""Σ over particle–body attachments into G (one thread each; a hard one's with its current λ)."""


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def check_tolerance(
    record: wp.array2d[wp.float64],
    row: int,
    tolerance: float,
    measure: int,
    # Out:
    active_out: wp.array[wp.int32],  # 1 while the (sub)step iterates, 0 once it has converged
    used_out: wp.array[wp.int32],  # iterations done in this (sub)step
):
    """One thread, after iteration ``row``: has the step reached the tolerance?"""
    used_out[0] = row
    tol = wp.float64(tolerance)
    if measure == MEASURE_RESIDUAL:
        r = record[row, RESIDUAL_SQ]
        if r <= tol * tol * record[0, RESIDUAL_SQ] or r <= record[row, FLOOR_SQ]:
            active_out[0] = 0
    else:
        decrease = record[row - 1, ENERGY] - record[row, ENERGY]
        if decrease <= tol * (record[0, ENERGY] - record[row, ENERGY]):
            active_out[0] = 0


@functools.cache
def make_residual_kernel(flags: ElementFlags, contacts: ContactFlags = NO_CONTACTS):
    """Per vertex: inertia energy into G, ‖f_i‖² (f_i = −∂G/∂x_i, contacts included) into the
    residual column and the vertex's squared rounding floor into the floor column."""
    vertex_force_hessian = make_vertex_force_hessian(flags)
    has_contacts = contacts.any
    vertex_contact_force_hessian = make_vertex_contact_force_hessian(contacts)

    def inertia_and_residual(
        # Model:
        mass: wp.array[float],
        particle_flags: wp.array[wp.int32],
        elements: Elements,
        contact_data: ContactData,
        # State in:
        inertia_target: wp.array[wp.vec3],
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        row: int,
        # Out:
        record_out: wp.array2d[wp.float64],
    ):
        i = wp.tid()
        if not is_free(i, mass, particle_flags):
            return
        stiffness = mass[i] / (dt * dt)
        d = x[i] - inertia_target[i]
        f_el, h_el = vertex_force_hessian(i, x, x_prev, elements, dt)
        if wp.static(has_contacts):
            f_c, h_c = vertex_contact_force_hessian(i, x, x_prev, contact_data, dt)
            f_el += f_c
            h_el += h_c
        if wp.static(contacts.attachments):  # a hard attachment's gap counts as its pending multiplier step
            att = contact_data.attachments
            for k in range(att.offsets[i], att.offsets[i + 1]):
                f_el += attachment_multiplier_force(att.entries[k], x, contact_data)
        f = f_el - stiffness * d
        # Each force term is a stiffness times a difference of float32 positions.
        floor = ROUNDOFF * EPS32 * (stiffness + wp.trace(h_el) / 3.0) * (wp.length(x[i]) + wp.length(inertia_target[i]))
        wp.atomic_add(record_out, row, ENERGY, wp.float64(0.5 * stiffness * wp.length_sq(d)))
        wp.atomic_add(record_out, row, RESIDUAL_SQ, wp.float64(wp.length_sq(f)))
        wp.atomic_add(record_out, row, FLOOR_SQ, wp.float64(floor) * wp.float64(floor))

    key = f"vbd_residual_{flags.describe().replace('+', '_')}"
    if has_contacts:
        key += f"_contacts_{contacts.describe().replace('+', '_')}"
    return wp.kernel(
        inertia_and_residual,
        name=key,
        module="unique",
        module_options=MODULE_OPTIONS,
    )
