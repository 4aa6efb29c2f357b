"""Soft–rigid coupling, all of it: particle–shape contacts on dynamic bodies act on both sides.

Two-way for dynamic bodies, one-way for kinematic ones. Within a step the
particle side must see a body where the rigid iterate has it: the shape point of a particle–shape
contact is ``transform_point(state_out.body_q[b], soft_contact_body_pos)`` (for a kinematic body
this is its prescribed end-of-step pose, written by ``initialize``; for a dynamic one it follows
the iterations), and the relative displacement since step start is the particle's minus that
point's. Between ``RigidSystem.clear_coupling`` and ``RigidSystem.iterate``, one launch
over those contacts calls the ``wp.func`` :func:`body_add_point_force` with the force **on the
body** (minus the force on the particle) at the shape point and the particle's 3×3 contact
Hessian (the potential depends on the relative position only, so the body's point block is the
same matrix). The body solve uses the accumulated wrench linearized about the poses recorded by
``clear_coupling``, ``f − H δ`` for a body move δ. A kinematic body is never solved, so the
contact acts on the particles only: adding it is harmless.

Particle–body attachments (Newton's ``add_attachment_particle_body``, energy in
:mod:`newton_vbd.energies.attachment`) take the same path: before each particle sweep every
anchor moves to where its body's iterate holds it (a kinematic body: its step-end pose), the
particle's block solve adds the attachment like a contact, and before each body sweep the
reaction (minus the force on the particle at the anchor, with the particle's 3×3 block) goes
into the body's accumulators through :func:`body_add_point_force`. A hard attachment's
multiplier ascends after the body sweep, once both ends have moved.

:class:`SoftRigidCoupling` is what ``SolverVBD.step`` calls: :meth:`~SoftRigidCoupling.begin_step`
once the bodies have their initial guess, :meth:`~SoftRigidCoupling.follow_bodies` before each
particle sweep, :meth:`~SoftRigidCoupling.push_to_bodies` before each body sweep and
:meth:`~SoftRigidCoupling.update_multipliers` after it.
"""

import functools

import warp as wp
from newton import BodyFlags, Model, ParticleFlags, State

from .energies.attachment import attachment_force_hessian
from .energies.contact import shape_contact_particle_force, shape_contact_point_force_hessian
from .particle_solve import make_vertex_force_hessian
from .rigid.joints import tension_stiffness
from .rigid.math import body_com_world, point_block
from .types import (
    MODULE_OPTIONS,
    BodyCoupling,
    ContactData,
    ElementFlags,
    Elements,
    ShapeContactData,
    is_free,
    slot_feature,
)

wp.set_module_options(MODULE_OPTIONS)


@wp.func
def body_add_point_force(
    coupling: BodyCoupling,
    body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3],
    body: int,
    point: wp.vec3,
    force: wp.vec3,
    stiffness: wp.mat33,
):
    """Add a contact force ``force`` [N] on ``body`` at world ``point`` [m] with the 3×3 Hessian
    ``stiffness`` [N/m] of its potential in the point's position. Thread-safe (atomics)."""
    if body < 0:
        return
    X = body_q[body]
    f, tau, A, B, C = point_block(point - body_com_world(X, body_com[body]), force, stiffness)
    wp.atomic_add(coupling.wrench, body, wp.spatial_vector(f, tau))
    wp.atomic_add(coupling.h_xx, body, A)
    wp.atomic_add(coupling.h_xt, body, B)
    wp.atomic_add(coupling.h_tt, body, C)


@wp.kernel
def clear_body_coupling(body_q: wp.array[wp.transform], coupling: BodyCoupling):
    b = wp.tid()
    coupling.wrench[b] = wp.spatial_vector()
    coupling.h_xx[b] = wp.mat33(0.0)
    coupling.h_xt[b] = wp.mat33(0.0)
    coupling.h_tt[b] = wp.mat33(0.0)
    coupling.pose[b] = body_q[b]


@wp.kernel
def follow_dynamic_bodies(
    # Model:
    body_solved: wp.array[wp.int32],
    # State in:
    body_q: wp.array[wp.transform],  # the current body iterate
    dt: float,
    # Out:
    data: ShapeContactData,
):
    """Contacts on dynamic bodies see the body where the rigid iterate has it (two-way coupling).

    The shape side's motion over the step, ``h · velocity``, becomes the carried point's move
    from its step-start position: penetration and friction then use the body's current pose.
    (A dynamic shape's own surface velocity, ``soft_contact_body_vel``, is not added.)
    """
    slot = wp.tid()
    p = slot // data.capacity
    if slot - p * data.capacity >= data.count[p]:
        return
    b = data.body[slot]
    if b < 0 or body_solved[b] == 0:
        return
    data.velocity[slot] = (wp.transform_point(body_q[b], data.local[slot]) - data.point[slot]) / dt


@wp.kernel
def couple_shape_contacts(
    # Model:
    body_solved: wp.array[wp.int32],
    body_com: wp.array[wp.vec3],
    contacts: ContactData,
    # State in:
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    dt: float,
    # Out:
    coupling: BodyCoupling,
):
    slot = wp.tid()
    shapes = contacts.shapes
    p = slot // shapes.capacity
    if slot - p * shapes.capacity >= shapes.count[p]:
        return
    b = shapes.body[slot]
    if b < 0 or body_solved[b] == 0:
        return
    # The slot's share w of its record (w = 1 for a particle; an edge/face record's corner slots
    # add up to the whole force on the soft point and the whole Hessian).
    f, h, w, _w_sq = shape_contact_point_force_hessian(slot, x, x_prev, contacts, dt)
    point = shapes.point[slot] + dt * shapes.velocity[slot]
    body_add_point_force(coupling, body_q, body_com, b, point, -(w * f), w * h)


@wp.func
def _row_sum_norm(h: wp.mat33) -> float:
    """max_i Σ_j |h_ij|: a bound on the largest eigenvalue of ``h`` [N/m]."""
    norm = float(0.0)
    for i in range(3):
        norm = wp.max(norm, wp.abs(h[i, 0]) + wp.abs(h[i, 1]) + wp.abs(h[i, 2]))
    return norm


@functools.cache
def make_begin_attachments_kernel(flags: ElementFlags):
    """The step-start kernel of the attachments of a scene with the element kinds ``flags``.

    Per attachment: its anchor at the step-start pose and at the bodies' initial guess; a hard
    one's penalty ρ = κ / (h² (w_p + w_b)) (:mod:`newton_vbd.energies.attachment`), the most it
    may grow to in the step, and its multiplier kept at ``warm_start`` (a disabled or soft one:
    ρ = 0, λ = 0). The particle's end
    counts the elements that hold it too, w_p = 1 / (m + h² s) with s the row-sum norm of its
    elastic Hessian block at the step start: a particle in a stiff cloth barely moves in its own
    block solve, so a penalty of its mass alone would close the gap only by s h²/m per iteration.
    """
    vertex_force_hessian = make_vertex_force_hessian(flags)

    def begin_attachments(
        # Model:
        particle_mass: wp.array[float],
        particle_flags: wp.array[wp.int32],
        elements: Elements,
        body_mass: wp.array[float],
        body_solved: wp.array[wp.int32],
        penalty: float,
        penalty_max: float,
        warm_start: float,
        # State in:
        x: wp.array[wp.vec3],
        body_q_start: wp.array[wp.transform],
        body_q: wp.array[wp.transform],  # the bodies' initial guess
        dt: float,
        # Out:
        data: ContactData,
    ):
        a = wp.tid()
        att = data.attachments
        b = att.body[a]
        att.anchor_start[a] = wp.transform_point(body_q_start[b], att.local[a])
        att.anchor[a] = wp.transform_point(body_q[b], att.local[a])
        if not att.enabled[a] or not wp.isinf(att.stiffness[a]):
            att.rho[a] = 0.0
            att.multiplier[a] = wp.vec3(0.0)
            return
        w_p = float(0.0)
        w_b = float(0.0)
        p = att.particle[a]
        if is_free(p, particle_mass, particle_flags):
            _f, h = vertex_force_hessian(p, x, x, elements, dt)
            w_p = 1.0 / (particle_mass[p] + dt * dt * _row_sum_norm(h))
        if body_solved[b] != 0:
            w_b = 1.0 / body_mass[b]
        rho = float(0.0)
        if w_p + w_b > 0.0:
            rho = penalty / (dt * dt * (w_p + w_b))
        rho_max = penalty_max * rho  # against a fixed end: bounded by λ's float32 rounding
        if w_p > 0.0 and w_b > 0.0:
            rho_max = penalty / (dt * dt * wp.min(w_p, w_b))  # between solved ends: the heavier one's
        att.rho[a] = rho
        att.rho_max[a] = rho_max
        att.multiplier[a] = warm_start * att.multiplier[a]

    name = f"begin_attachments_{flags.describe().replace('+', '_')}"
    return wp.kernel(begin_attachments, name=name, module="unique", module_options=MODULE_OPTIONS)


@wp.kernel
def follow_attachment_bodies(
    # State in:
    body_q: wp.array[wp.transform],  # the current body iterate
    # Out:
    data: ContactData,
):
    """Each attachment's anchor where its body's iterate holds it."""
    a = wp.tid()
    att = data.attachments
    att.anchor[a] = wp.transform_point(body_q[att.body[a]], att.local[a])


@wp.kernel
def couple_attachments(
    # Model:
    body_solved: wp.array[wp.int32],
    body_com: wp.array[wp.vec3],
    contacts: ContactData,
    # State in:
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    dt: float,
    # Out:
    coupling: BodyCoupling,
):
    """Each attachment's reaction on its (solved) body: minus the force on the particle, at the anchor,
    with the tension stiffness of that load (:func:`newton_vbd.rigid.joints.tension_stiffness`)."""
    a = wp.tid()
    att = contacts.attachments
    b = att.body[a]
    if body_solved[b] == 0:
        return
    f, h = attachment_force_hessian(a, 0, x, x_prev, contacts, dt)
    anchor = att.anchor[a]
    body_add_point_force(coupling, body_q, body_com, b, anchor, -f, h)
    # The load turns with the body: its curvature in θ, which Gauss–Newton drops, keeps the rotation
    # step of a light body carrying a heavy particle from overshooting (as at a loaded joint anchor).
    r = anchor - body_com_world(body_q[b], body_com[b])
    wp.atomic_add(coupling.h_tt, b, tension_stiffness(r, -f))


@wp.kernel
def attachment_dual_ascent(
    # Model:
    growth: float,
    # State in:
    x: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],  # the body iterate after the sweep
    # Out:
    data: ContactData,
):
    """λ ← λ + ρ C of each hard attachment at the iterate, then ρ ← min(ρ + β ‖C‖, ρ_max) (soft and
    disabled ones have ρ = 0)."""
    a = wp.tid()
    att = data.attachments
    anchor = wp.transform_point(body_q[att.body[a]], att.local[a])
    att.anchor[a] = anchor
    rho = att.rho[a]
    if rho > 0.0:
        C = x[att.particle[a]] - anchor
        att.multiplier[a] = att.multiplier[a] + rho * C
        att.rho[a] = wp.min(rho + growth * wp.length(C), att.rho_max[a])


@wp.kernel
def reset_attachment_multipliers(
    # Model:
    attachment_world: wp.array[wp.int32],
    world_mask: wp.array[wp.bool],
    world_count: int,
    # Out:
    data: ContactData,
):
    """Forget the multipliers of the attachments of the selected worlds (a null mask: all)."""
    a = wp.tid()
    if world_mask:
        w = attachment_world[a]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    data.attachments.multiplier[a] = wp.vec3(0.0)


@wp.kernel
def shape_contact_wrenches(
    # Model:
    body_com: wp.array[wp.vec3],
    contacts: ContactData,
    # State:
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    dt: float,
    # Out (Newton's contact_f rows of the soft contacts, indexed by their soft_contact record):
    wrench_out: wp.array[wp.spatial_vector],
):
    """Per particle–shape contact record: the force on the shape's body (minus the force on the soft point,
    by the solve's force law at ``x``) and its torque about the body's COM (the world origin for a
    static shape), world frame, into the row of the Newton soft-contact record it came from."""
    slot = wp.tid()
    shapes = contacts.shapes
    p = slot // shapes.capacity
    if slot - p * shapes.capacity >= shapes.count[p]:
        return
    if slot_feature(shapes, slot)[0] != p:
        return  # an edge/face record's other corners: its owner slot reports it whole
    f, _h, _w, _w_sq = shape_contact_point_force_hessian(slot, x, x_prev, contacts, dt)
    point = shapes.point[slot] + dt * shapes.velocity[slot]  # the shape point at the step end
    b = shapes.body[slot]
    lever = point
    if b >= 0:
        lever = point - wp.transform_point(body_q[b], body_com[b])
    wrench_out[shapes.record[slot]] = wp.spatial_vector(-f, wp.cross(lever, -f))


@wp.kernel
def proxy_particle_shape_forces(
    # Model:
    particle_flags: wp.array[wp.int32],
    body_flags: wp.array[wp.int32],
    body_inv_mass: wp.array[float],
    particle_to_proxy: wp.array[int],
    contacts: ContactData,
    # State (the coupled step's start and end, its size):
    x_start: wp.array[wp.vec3],
    body_q_start: wp.array[wp.transform],
    x: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    dt: float,
    # Out:
    forces_out: wp.array[wp.vec3],
):
    """Per particle–shape contact of a proxy particle (``particle_to_proxy[p] >= 0``, flag PROXY) on a
    dynamic, non-proxy body: the force on the particle by the solve's force law at the end of the
    coupled step (``x``, ``body_q``), its damping and friction measured over the whole step from
    ``x_start``, ``body_q_start``; added into ``forces_out[particle_to_proxy[p]]``. An edge or face record
    (full-surface contact) gives each corner particle its barycentric share of the record's force, as
    the solve does (Newton's SolverVBD raises for full-surface contacts here)."""
    slot = wp.tid()
    shapes = contacts.shapes
    p = slot // shapes.capacity
    if slot - p * shapes.capacity >= shapes.count[p]:
        return
    if p >= particle_to_proxy.shape[0]:
        return
    proxy = particle_to_proxy[p]
    if proxy < 0 or proxy >= forces_out.shape[0] or (particle_flags[p] & ParticleFlags.PROXY) == 0:
        return
    b = shapes.body[slot]
    if b < 0:
        return
    if body_inv_mass[b] <= 0.0 or (body_flags[b] & BodyFlags.PROXY) != 0:
        return
    end = wp.transform_point(body_q[b], shapes.local[slot])
    start = wp.transform_point(body_q_start[b], shapes.local[slot])
    f = shape_contact_particle_force(slot, x, x_start, end, end - start, contacts, dt)
    wp.atomic_add(forces_out, proxy, f)


@wp.kernel
def count_body_particle_contacts(
    # Model:
    shape_body: wp.array[wp.int32],
    body_solved: wp.array[wp.int32],
    # State in:
    soft_contact_count: wp.array[wp.int32],
    soft_contact_shape: wp.array[wp.int32],
    list_capacity: int,
    # Out:
    counts_out: wp.array[wp.int32],
    overflow_max_out: wp.array[wp.int32],
):
    """Newton's ``body_particle_contact_counts``: the soft contact records (particle, edge and face)
    of this step on each solved (dynamic) body; and ``body_particle_contact_overflow_max``: the
    largest count past ``list_capacity`` (Newton's per-body list length), 0 when none is."""
    k = wp.tid()
    if k >= soft_contact_count[0]:
        return
    shape = soft_contact_shape[k]
    if shape < 0:
        return
    b = shape_body[shape]
    if b >= 0:
        if body_solved[b] != 0:
            listed = wp.atomic_add(counts_out, b, 1)
            if listed >= list_capacity:
                wp.atomic_max(overflow_max_out, 0, listed + 1)


def body_coupling(count: int, device) -> BodyCoupling:
    """Zeroed coupling accumulators for ``count`` bodies (no particle contacts yet)."""
    coupling = BodyCoupling()
    coupling.wrench = wp.zeros(count, dtype=wp.spatial_vector, device=device)
    coupling.h_xx = wp.zeros(count, dtype=wp.mat33, device=device)
    coupling.h_xt = wp.zeros(count, dtype=wp.mat33, device=device)
    coupling.h_tt = wp.zeros(count, dtype=wp.mat33, device=device)
    coupling.pose = wp.zeros(count, dtype=wp.transform, device=device)
    return coupling


class SoftRigidCoupling:
    """Two-way particle–body coupling of one solver: the particle contacts and attachments
    (``contacts.data`` of a :class:`newton_vbd.contacts.ContactStage`) and the bodies (a
    :class:`newton_vbd.rigid.system.RigidSystem`). Only launches kernels.

    ``particles``: the :class:`newton_vbd.particles.ParticleSystem`; ``shapes``: particle–shape contacts
    can touch solved bodies. Attachments are coupled when the particles' contact stage has them."""

    def __init__(self, model: Model, particles, rigid, config, shapes: bool):
        self.model, self.particles, self.rigid, self.device = model, particles, rigid, model.device
        self.contacts = particles.contacts
        self.config, self.shapes = config, shapes
        self.attachment_count = model.attachment_particle_body_count if self.contacts.flags.attachments else 0
        self._begin_attachments = make_begin_attachments_kernel(particles.flags) if self.attachment_count else None

    def count_contacts(self, contacts, list_capacity: int, counts_out: wp.array, overflow_max_out: wp.array) -> None:
        """The soft contact records of ``contacts`` (Newton's ``Contacts``) on each dynamic body, into
        ``counts_out``, and the largest count above ``list_capacity`` into ``overflow_max_out[0]``
        (both zeroed first). Nothing is dropped here: the counts only report Newton's diagnostics."""
        if not self.shapes:
            return
        counts_out.zero_()
        overflow_max_out.zero_()
        if contacts.soft_contact_max:
            wp.launch(
                count_body_particle_contacts,
                dim=contacts.soft_contact_max,
                inputs=[
                    self.model.shape_body,
                    self.rigid.bodies.solved,
                    contacts.soft_contact_count,
                    contacts.soft_contact_shape,
                    list_capacity,
                ],
                outputs=[counts_out, overflow_max_out],
                device=self.device,
            )

    def begin_step(self, state_in: State, state_out: State, dt: float) -> None:
        """Attachments at the step start (after the bodies' initialization: ``state_out.body_q`` holds
        their initial guess): anchors, the hard ones' penalties and warm-started multipliers."""
        if not self.attachment_count:
            return
        model, rigid = self.model, self.rigid
        wp.launch(
            self._begin_attachments,
            dim=self.attachment_count,
            inputs=[
                model.particle_mass,
                model.particle_flags,
                self.particles.elements,
                model.body_mass,
                rigid.bodies.solved,
                float(self.config.attachment_penalty),
                float(self.config.attachment_penalty_max),
                float(self.config.attachment_multiplier_warm_start),
                state_in.particle_q,
                rigid.body_q_start,
                state_out.body_q,
                dt,
            ],
            outputs=[self.contacts.data],
            device=self.device,
        )

    def follow_bodies(self, state_out: State, dt: float) -> None:
        """Move each contact's shape point and each attachment's anchor to where its body's iterate carries it."""
        if self.shapes:
            shapes = self.contacts.data.shapes
            wp.launch(
                follow_dynamic_bodies,
                dim=shapes.point.shape[0],
                inputs=[self.rigid.bodies.solved, state_out.body_q, dt],
                outputs=[shapes],
                device=self.device,
            )
        if self.attachment_count:
            wp.launch(
                follow_attachment_bodies,
                dim=self.attachment_count,
                inputs=[state_out.body_q],
                outputs=[self.contacts.data],
                device=self.device,
            )

    def push_to_bodies(self, state_in: State, state_out: State, dt: float) -> None:
        """Particle contact and attachment reactions into the bodies' accumulators, linearized at the current poses."""
        if not self.rigid.solved_count:
            return
        self.rigid.clear_coupling(state_out)
        launches = []
        if self.shapes:
            launches.append((couple_shape_contacts, self.contacts.data.shapes.point.shape[0]))
        if self.attachment_count:
            launches.append((couple_attachments, self.attachment_count))
        for kernel, dim in launches:
            wp.launch(
                kernel,
                dim=dim,
                inputs=[
                    self.rigid.bodies.solved,
                    self.model.body_com,
                    self.contacts.data,
                    state_out.particle_q,
                    state_in.particle_q,
                    state_out.body_q,
                    dt,
                ],
                outputs=[self.rigid.coupling],
                device=self.device,
            )

    def update_multipliers(self, state_out: State) -> None:
        """The hard attachments' dual ascent at the iterate, after the particle and the body sweep."""
        if self.attachment_count:
            wp.launch(
                attachment_dual_ascent,
                dim=self.attachment_count,
                inputs=[float(self.config.attachment_penalty_growth), state_out.particle_q, state_out.body_q],
                outputs=[self.contacts.data],
                device=self.device,
            )

    def reset(self, world_mask: wp.array | None) -> None:
        """Forget the attachments' multipliers in the worlds of ``world_mask`` (``None``: all)."""
        if self.attachment_count:
            wp.launch(
                reset_attachment_multipliers,
                dim=self.attachment_count,
                inputs=[self.model.attachment_particle_body_world, world_mask, int(self.model.world_count)],
                outputs=[self.contacts.data],
                device=self.device,
            )
