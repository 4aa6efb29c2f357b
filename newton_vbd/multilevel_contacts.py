"""Particle–shape contacts in the multilevel cycle's coarse problem (issue 30, item 5).

The coarse correction of :mod:`newton_vbd.multilevel` minimizes the quadratic model of the step
objective G along its coarse space. G includes the contact energies, so a vertex in contact either
stays out of the coarse space (its rows of P are 0: the correction never changes a contact term)
or its contact terms enter all three places the correction reads G:

    the fine Hessian H the Galerkin levels are built from   (+ the block solve's contact block H_c)
    the force f = −∇G the correction's right-hand side is   (+ the contact force f_c)
    the line search's trial changes of G                    (+ Σ E_c(x + α d) − E_c(x))

This module does the second for **particle records of particle–shape contacts** (a vertex against a
shape: the ground, a body): their energy depends on the one vertex, so H_c is a diagonal block and
H's pattern does not change. Force and Hessian are the block solve's
(:func:`~newton_vbd.energies.contact.shape_contact_force_hessian`: penalty, approach damping and
friction with its lagged PSD block), walked over the vertex's slots as particle_solve.py walks
them. The trials' energy holds friction's normal force at the iterate, λ = k_c max(d(x), 0), as the
force does (:func:`_lagged_energy`; the reference's lagged G): its slope at α = 0 is then −f · d.
With λ taken at each trial (the block solve's ``shape_contact_energy``) the slope differs by
μ k_c f₀(‖u‖) n · d, as large as the normal force near the solution: measured, the 5,030-vertex
bunny then rejected 215 of 256 corrections and did not reach 1e-3 (with the first correction below).

A vertex with any other contact term this step (a vertex–triangle or edge–edge pair, an
attachment, a corner of an edge or face record) stays held, as do the vertices fixed at run time:
:func:`held_contacts` counts those terms per vertex, and the multilevel kernels read that count
where they read the step's contact count before (``_held``: held when it is > 0).

**The step's first iteration starts with a correction** (``ParticleSystem.iterate``, before the
first sweep): where the initial guess puts a body's bottom deep into the ground, the correction,
which now sees the contacts, lifts the body as a whole (a smooth mode), where the first sweep alone
throws each contact vertex out on its own and crushes the contact layer (1,706 inverted tets of the
80,529-tet bunny after it), a state the iterate never left (the error stalled at 3e-2, G 89 J above
the minimizer's, the excess in the contact layer's flattened tets).

Measured (CPU, ``benchmarks/RESULTS.md``, "Issue 30: multilevel"), iterations to 1e-3 on the
bunny dropped into the ground: 5,030 vertices 84 (held out) → 38 (contacts in) → 42 (and the
first correction); 15,891 vertices > 256 (stalls at 3.2e-2) → > 256 (4.1e-2) → 36. Both are
needed: with the contacts held out, the first correction cannot lift the body (84 / stall).
"""

import warp as wp

from .coarse import _held
from .energies.contact import _shape_contact_point, _shape_penetration, shape_contact_force_hessian
from .energies.friction import friction_energy
from .multilevel import (
    _TRIAL,
    SUM_CHUNK,
    SUM_LANES,
    _alpha0,
    _chunk_end,
    vec4d,
)
from .types import MODULE_OPTIONS, ContactData, slot_feature

SHAPE_CONTACTS_IN_COARSE = True
"""Whether particle–shape contact vertices take part in the correction (their terms in H, f and
the line search); ``False`` holds every vertex in contact out, as before (kept for the measurement)."""


@wp.func
def _particle_record(data: ContactData, slot: int) -> bool:
    """Whether a particle–shape slot is a particle record (its energy depends on its particle only)."""
    return slot_feature(data.shapes, slot)[1] < 0


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def held_contacts(
    vertex_contacts: wp.array[wp.int32],
    data: ContactData,
    # Out:
    held_out: wp.array[wp.int32],
):
    """Per vertex, its contact terms the coarse problem does not hold: the step's contact count
    (:func:`newton_vbd.contacts.count_vertex_contacts`) less its particle-record shape slots."""
    i = wp.tid()
    total = vertex_contacts[i]
    cap = data.shapes.capacity
    for k in range(wp.min(data.shapes.count[i], cap)):
        slot = i * cap + k
        if _particle_record(data, slot):
            total -= 1
    held_out[i] = total


@wp.func
def _shape_force_hessian(i: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float):
    """Σ over vertex i's particle-record slots of the block solve's contact force and Hessian block."""
    f = wp.vec3(0.0)
    h = wp.mat33(0.0)
    cap = data.shapes.capacity
    for k in range(wp.min(data.shapes.count[i], cap)):
        slot = i * cap + k
        if _particle_record(data, slot):
            fe, he = shape_contact_force_hessian(slot, 0, x, x_prev, data, dt)
            f += fe
            h += he
    return f, h


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def assemble_shape_contacts(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    held: wp.array[wp.int32],
    data: ContactData,
    diag_slot: wp.array[wp.int32],
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    h_out: wp.array[wp.mat33],
):
    """H_ii += the contact block of every vertex the correction moves (after ``assemble_diagonal``)."""
    i = wp.tid()
    if _held(i, mass, particle_flags, held):
        return
    f, h = _shape_force_hessian(i, x, x_prev, data, dt)
    k = diag_slot[i]
    h_out[k] = h_out[k] + h


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def add_shape_contact_force(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    held: wp.array[wp.int32],
    data: ContactData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    f_out: wp.array[wp.vec3],
):
    """f_i += the contact force of every vertex the correction moves (after the force kernel)."""
    i = wp.tid()
    if _held(i, mass, particle_flags, held):
        return
    f, h = _shape_force_hessian(i, x, x_prev, data, dt)
    f_out[i] = f_out[i] + f


@wp.func
def _penetration_at(slot: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float):
    """(d, Δc) of a particle–shape slot at positions x."""
    c, dc, w, w_sq = _shape_contact_point(slot, wp.vec3(0.0), False, x, x_prev, data)
    return _shape_penetration(slot, c, data, dt), dc


@wp.func
def _lagged_energy(
    slot: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float, normal_force: float
) -> float:
    """The slot's contact energy at x with friction's normal force held at ``normal_force`` (λ, lagged
    as the block solve's force lags it): the penalty where it penetrates, approach damping and
    μλ f₀(‖u‖) where λ > 0 (the active set held with λ, as :mod:`newton_vbd.reference` holds it)."""
    shapes = data.shapes
    d, dc = _penetration_at(slot, x, x_prev, data, dt)
    n = shapes.normal[slot]
    material = shapes.material[slot]
    rel = dc - dt * shapes.velocity[slot]
    energy = float(0.0)
    if d > 0.0:
        energy = 0.5 * material[0] * d * d
    if normal_force > 0.0:
        vn = wp.dot(n, rel)
        if vn < 0.0:
            energy += 0.5 * material[1] / dt * vn * vn
    return energy + friction_energy(material[2], normal_force, n, rel, data.friction_epsilon * dt)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def shape_contact_trial_energy(
    scalars: wp.array[wp.float64],
    first: int,
    count: int,
    data: ContactData,
    x: wp.array[wp.vec3],
    x_trial: wp.array2d[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
):
    """Σ E_c(x + α d) − E_c(x) over every slot's record (counted at the slot of its first corner, as
    the block solve counts it) into the trial slots first … first + count − 1, skipped as the
    elements' trial energies are; ``wp.launch_tiled(dim=[⌈n / SUM_CHUNK⌉], block_dim=SUM_LANES)``.

    E_c holds friction's normal force at the iterate's λ = k_c max(d(x), 0), as the force f_c does
    (the block solve's lagged friction), so the trials' slope at α = 0 is −f · d: with λ taken at
    each trial (the block solve's own line-search energy) the slope differs by μ k_c f₀(‖u‖) n · d,
    as large as the normal force near the solution."""
    block, lane = wp.tid()
    if _alpha0(scalars) == wp.float64(0.0):
        return
    for trial in range(first):
        if scalars[_TRIAL + trial] < wp.float64(0.0):
            return
    cap = data.shapes.capacity
    acc = vec4d(wp.float64(0.0))
    for i in range(block * SUM_CHUNK + lane, _chunk_end(block, x.shape[0]), wp.block_dim()):
        for k in range(wp.min(data.shapes.count[i], cap)):
            slot = i * cap + k
            if slot_feature(data.shapes, slot)[0] == i:
                d, dc = _penetration_at(slot, x, x_prev, data, dt)
                lam = data.shapes.material[slot][0] * wp.max(d, 0.0)
                before = _lagged_energy(slot, x, x_prev, data, dt, lam)
                for trial in range(first, first + count):
                    after = _lagged_energy(slot, x_trial[trial], x_prev, data, dt, lam)
                    acc[trial] = acc[trial] + wp.float64(after - before)
    acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        for trial in range(first, first + count):
            wp.atomic_add(scalars, _TRIAL + trial, acc[trial])


class ContactTerms:
    """The hooks of :class:`newton_vbd.multilevel.Multilevel` (module docstring): inactive (every
    call returns at once, ``held`` the step's contact count) in a scene without shape contacts."""

    def __init__(self, n: int, device):
        self.n, self.device = n, device
        self._held = wp.zeros(n, dtype=wp.int32, device=device)

    def _active(self, system) -> bool:
        contacts = system.contacts
        return SHAPE_CONTACTS_IN_COARSE and contacts.flags.shapes and contacts.vertex_contacts.shape[0] > 0

    def held(self, system) -> wp.array:
        """The per-vertex count that holds a vertex out of the correction when > 0 (a launch)."""
        contacts = system.contacts
        if not self._active(system):
            return contacts.vertex_contacts
        wp.launch(
            held_contacts,
            dim=self.n,
            inputs=[contacts.vertex_contacts, contacts.data],
            outputs=[self._held],
            device=self.device,
        )
        return self._held

    def assemble(self, system, held, diag_slot, x, x_prev, dt: float, h_out) -> None:
        if self._active(system):
            model, data = system.model, system.contacts.data
            wp.launch(
                assemble_shape_contacts,
                dim=self.n,
                inputs=[model.particle_mass, model.particle_flags, held, data, diag_slot, x, x_prev, dt],
                outputs=[h_out],
                device=self.device,
            )

    def add_force(self, system, held, x, x_prev, dt: float, f_out) -> None:
        if self._active(system):
            model = system.model
            wp.launch(
                add_shape_contact_force,
                dim=self.n,
                inputs=[model.particle_mass, model.particle_flags, held, system.contacts.data, x, x_prev, dt],
                outputs=[f_out],
                device=self.device,
            )

    def trial_energy(self, system, first: int, count: int, scalars, x, x_trials, x_prev, dt: float) -> None:
        if self._active(system):
            wp.launch_tiled(
                shape_contact_trial_energy,
                dim=[(self.n + SUM_CHUNK - 1) // SUM_CHUNK],
                block_dim=SUM_LANES,
                inputs=[scalars, first, count, system.contacts.data, x, x_trials, x_prev, dt],
                device=self.device,
            )
