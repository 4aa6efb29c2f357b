"""Contact data of a step: particle–shape contacts from Newton's collision pipeline and the
self-contact pairs of :mod:`newton_vbd.self_contact`, as per-vertex lists for the block solve.

Particle–shape contacts (``Contacts.soft_contact_*``) are gathered once at the step start
(Algorithm 1, line 2) into slots per particle: as many as the shapes a particle pairs with
(:func:`shape_pairs`, Newton's pipeline writes at most one vertex record a pair),
at most ``shape_contact_capacity``, which full-surface records get. Each slot holds the
shape's surface point at the step start (``soft_contact_body_pos`` moved by the body pose of
``state_in``), the shape surface velocity there (body twist from ``state_in.body_qd`` plus
``soft_contact_body_vel``, so kinematic bodies and robot links drag particles by friction), the
contact normal (held fixed for the step), and the pair material, combined as Newton's
``SolverVBD`` does:

    k_c = ½ (model.soft_contact_ke + shape_material_ke[s])      [N/m]
    k_d = ½ (model.soft_contact_kd + shape_material_kd[s])      [N·s/m]
    μ   = √(model.soft_contact_mu · shape_material_mu[s])
    r   = particle_radius[p] + shape_margin[s]                   [m], the contact distance

With ``enable_rigid_soft_full_surface_contact`` the pipeline also reports edge and face records
(``soft_contact_indices`` with ``soft_contact_barycentric``): the contact point is then the
barycentric point of the soft edge or triangle, and each corner particle gets a slot of the
record (see :mod:`newton_vbd.energies.contact`), so a shape can grip a mesh between its
vertices. Against a triangle-mesh shape the pipeline reports every vertex–face, face–vertex and
edge–edge pair in the band, so one surface patch appears in several records (a particle over a
mesh edge, in both triangles); only the records that own their patch get slots, selected by the
pipeline's own per-record test at the positions they were detected at
(:func:`make_gather_shape_contacts`), so each contact counts once. Contacts beyond a particle's capacity,
and those Newton itself dropped (``soft_contact_count > soft_contact_max``), are counted.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import warp as wp
from newton import ShapeFlags

from ._newton_private import (
    MeshContactFilter,
    full_surface_soft_contacts,
    has_mesh_feature_soft_contacts,
    mesh_contact_filter,
    mesh_contact_force_enabled,
)
from .self_contact import OVERFLOW_NAMES, SelfContactDetector
from .types import MODULE_OPTIONS, AttachmentData, ContactData, ContactFlags, ShapeContactData

wp.set_module_options(MODULE_OPTIONS)

OVERFLOW_SHAPE_SLOTS, OVERFLOW_NEWTON_BUFFER = range(2)
SHAPE_OVERFLOW_NAMES = ("particle_shape", "newton_soft_contact_max")


@functools.cache
def make_gather_shape_contacts(mesh_features: bool):
    """The kernel that gathers Newton's soft-contact records into per-particle slots.

    ``mesh_features``: the pipeline reports full-surface contacts against triangle meshes, whose
    overlapping records (a particle over a shared mesh edge, in both triangles) Newton selects
    with its per-record test (:data:`newton_vbd._newton_private.mesh_contact_force_enabled`, at
    the step-start positions bound in ``mesh_filter``); only records that carry force get slots,
    so each contact is counted once. Without it the filter is neither compiled nor read.
    """

    def gather(
        # Model:
        particle_radius: wp.array[float],
        shape_body: wp.array[wp.int32],
        shape_margin: wp.array[float],
        shape_ke: wp.array[float],
        shape_kd: wp.array[float],
        shape_mu: wp.array[float],
        body_com: wp.array[wp.vec3],
        soft_ke: float,
        soft_kd: float,
        soft_mu: float,
        # Contacts (Newton's collision pipeline):
        contact_count: wp.array[wp.int32],
        contact_particle: wp.array[wp.int32],
        contact_indices: wp.array[wp.vec3i],
        contact_barycentric: wp.array[wp.vec3],
        contact_shape: wp.array[wp.int32],
        contact_body_pos: wp.array[wp.vec3],
        contact_body_vel: wp.array[wp.vec3],
        contact_normal: wp.array[wp.vec3],
        contact_max: int,
        mesh_filter: MeshContactFilter,
        # State in:
        body_q: wp.array[wp.transform],
        body_qd: wp.array[wp.spatial_vector],
        body_q_end: wp.array[wp.transform],  # bodies integrated elsewhere: their pose at the step end, else empty
        dt: float,
        # Out:
        data: ShapeContactData,
        overflow_out: wp.array[wp.int32],
    ):
        tid = wp.tid()
        found = contact_count[0]
        if tid == 0 and found > contact_max:
            wp.atomic_add(overflow_out, OVERFLOW_NEWTON_BUFFER, found - contact_max)
        if tid >= wp.min(found, contact_max):
            return
        if wp.static(mesh_features):
            if not mesh_contact_force_enabled(tid, mesh_filter):
                return  # a record of a surface patch that another record owns
        p = contact_particle[tid]
        feature = wp.vec3i(p, -1, -1)
        weights = wp.vec3(1.0, 0.0, 0.0)
        if p < 0:  # an edge or face record (enable_rigid_soft_full_surface_contact)
            feature = contact_indices[tid]
            weights = contact_barycentric[tid]
            if feature[0] < 0:
                return
            if data.feature.shape[0] == 0:  # Contacts not flagged full-surface (_fit_shape_slots): no room
                wp.atomic_add(overflow_out, OVERFLOW_SHAPE_SLOTS, 1)
                return
        radius = particle_radius[feature[0]]
        for k in range(1, 3):
            if feature[k] >= 0:
                radius = wp.max(radius, particle_radius[feature[k]])
        s = contact_shape[tid]
        body = shape_body[s]
        X = wp.transform_identity()
        if body >= 0:
            X = body_q[body]
        point = wp.transform_point(X, contact_body_pos[tid])
        velocity = wp.transform_vector(X, contact_body_vel[tid])
        if body >= 0:
            if body_q_end.shape[0] > 0:
                # Moved by another solver from body_q to body_q_end over the step (state_in → state_out).
                velocity = (wp.transform_point(body_q_end[body], contact_body_pos[tid]) - point) / dt
            else:
                twist = body_qd[body]
                r = point - wp.transform_point(X, body_com[body])
                velocity += wp.spatial_top(twist) + wp.cross(wp.spatial_bottom(twist), r)
        margin = float(0.0)
        if shape_margin.shape[0] > 0:
            margin = shape_margin[s]
        material = wp.vec4(
            0.5 * (soft_ke + shape_ke[s]),
            0.5 * (soft_kd + shape_kd[s]),
            wp.sqrt(soft_mu * shape_mu[s]),
            radius + margin,
        )
        normal = wp.normalize(contact_normal[tid])
        for corner in range(3):  # a slot at each corner particle of the record
            v = feature[corner]
            if v < 0:
                continue
            k = wp.atomic_add(data.count, v, 1)
            if k >= data.capacity:
                wp.atomic_add(overflow_out, OVERFLOW_SHAPE_SLOTS, 1)
                continue
            slot = v * data.capacity + k
            data.point[slot] = point
            data.velocity[slot] = velocity
            data.body[slot] = body
            if data.local.shape[0] > 0:
                data.local[slot] = contact_body_pos[tid]
            data.normal[slot] = normal
            data.record[slot] = tid
            if data.feature.shape[0] > 0:
                data.feature[slot] = feature
                data.weights[slot] = weights
            data.material[slot] = material

    name = "gather_shape_contacts" + ("_mesh_features" if mesh_features else "")
    return wp.kernel(gather, name=name, module="unique", module_options=MODULE_OPTIONS)


@wp.kernel
def record_stiffness(
    # Model:
    shape_ke: wp.array[float],
    soft_ke: float,
    # Contacts (Newton's collision pipeline):
    contact_count: wp.array[wp.int32],
    contact_shape: wp.array[wp.int32],
    contact_max: int,
    # Out:
    stiffness_out: wp.array[float],
):
    """Per soft-contact record, its penalty stiffness k_c = ½ (soft_ke + shape_ke[s]) [N/m]; 0 past the count."""
    i = wp.tid()
    stiffness_out[i] = 0.0
    if i < wp.min(contact_count[0], contact_max):
        stiffness_out[i] = 0.5 * (soft_ke + shape_ke[contact_shape[i]])


@wp.kernel
def count_vertex_contacts(
    # State in:
    data: ContactData,
    has_shapes: int,
    has_surface: int,
    has_attachments: int,
    # Out:
    count_out: wp.array[wp.int32],
):
    """Per vertex, the number of contact slots in use and attachments (Chebyshev and the coarse
    levels leave vertices with any alone)."""
    i = wp.tid()
    total = int(0)
    if has_shapes != 0:
        total += wp.min(data.shapes.count[i], data.shapes.capacity)
    if has_surface != 0:
        s = data.surface
        total += wp.min(s.vt_count[i], s.vt_capacity) + wp.min(s.corner_count[i], s.corner_capacity)
        total += wp.min(s.endpoint_count[i], s.endpoint_capacity)
    if has_attachments != 0:
        total += data.attachments.offsets[i + 1] - data.attachments.offsets[i]
    count_out[i] = total


def _attachment_data(model, device) -> AttachmentData:
    """Views of the model's particle–body attachments, their per-step buffers and each particle's
    CSR list of them (host work, once)."""
    count = model.attachment_particle_body_count
    particle = model.attachment_particle_body_particle.numpy()
    order = np.argsort(particle, kind="stable")
    offsets = np.zeros(model.particle_count + 1, dtype=np.int32)
    np.cumsum(np.bincount(particle, minlength=model.particle_count), out=offsets[1:])
    data = AttachmentData()
    data.particle = model.attachment_particle_body_particle
    data.body = model.attachment_particle_body_body
    data.local = model.attachment_particle_body_body_point
    data.stiffness = model.attachment_particle_body_stiffness
    data.damping = model.attachment_particle_body_damping
    data.enabled = model.attachment_particle_body_enabled
    data.anchor = wp.zeros(count, dtype=wp.vec3, device=device)
    data.anchor_start = wp.zeros(count, dtype=wp.vec3, device=device)
    data.rho = wp.zeros(count, dtype=float, device=device)
    data.rho_max = wp.zeros(count, dtype=float, device=device)
    data.multiplier = wp.zeros(count, dtype=wp.vec3, device=device)
    data.offsets = wp.array(offsets, dtype=wp.int32, device=device)
    data.entries = wp.array(order.astype(np.int32), dtype=wp.int32, device=device)
    return data


def _particle_shapes(model) -> bool:
    """True when some shape collides with particles (the scene needs particle–shape contact)."""
    if not model.shape_count or not model.particle_count:
        return False
    return bool((model.shape_flags.numpy() & int(ShapeFlags.COLLIDE_PARTICLES)).any())


def shape_pairs(model) -> np.ndarray:
    """Per particle, its particle–shape pairs: the shapes of its world and the global ones (every
    shape, for a global particle), as Newton's ``CollisionPipeline`` pairs them for vertex records,
    at most one record a pair and step. Every shape counts, whether it collides with particles now
    or not: the pipeline reads ``COLLIDE_PARTICLES`` per step (host work, once)."""
    if not model.shape_count or not model.particle_count:
        return np.zeros(model.particle_count, dtype=np.int64)
    shape_world, particle_world = model.shape_world.numpy(), model.particle_world.numpy()
    worlds = int(model.world_count)
    local = shape_world[(shape_world >= 0) & (shape_world < worlds)]
    per_world = np.bincount(local, minlength=worlds) + int(np.count_nonzero(shape_world < 0))
    pairs = np.zeros(particle_world.shape[0], dtype=np.int64)
    pairs[particle_world < 0] = model.shape_count
    in_world = (particle_world >= 0) & (particle_world < worlds)
    pairs[in_world] = per_world[particle_world[in_world]]
    return pairs


def can_allocate_in_capture(device) -> bool:
    """Newton's rule for buffers grown during a graph capture (``newton._src.utils.
    is_graph_capture_allocation_enabled``): plain host allocation on the CPU, a captured
    stream-ordered allocation on CUDA with the memory pool on."""
    return device.is_cpu or device.is_mempool_enabled


class ContactStage:
    """The contact buffers of one solver, sized from the model at construction.

    :meth:`begin_step` (step start) and :meth:`redetect` (every ``collision_interval``
    iterations) only launch kernels, so a step stays graph-capturable.
    """

    def __init__(self, model, topology, config, device, color_groups):
        self.model, self.device, self.config = model, device, config
        self.shape_records = None
        """The Newton ``Contacts`` the particle–shape slots were last gathered from (each slot's
        ``record`` indexes its ``soft_contact_*``; the adjoint reads the slots' shapes from it)."""
        surface = None
        colors = np.zeros(model.particle_count, dtype=np.int32)  # each particle's color
        for c, group in enumerate(color_groups):
            colors[group.numpy()] = c
        if config.self_contact:
            surface = SelfContactDetector(model, topology, config, device, colors)
            if surface.num_triangles == 0:
                warnings.warn(
                    "VBDConfig.self_contact=True but the model has no triangles or tets to collide; "
                    "self-contact is off",
                    stacklevel=3,
                )
                surface = None
        self.surface = surface
        self.flags = ContactFlags(
            shapes=_particle_shapes(model),
            self_contact=surface is not None,
            attachments=bool(getattr(model, "attachment_particle_body_count", 0)),
        )
        n = model.particle_count
        self.data = ContactData()
        self.data.friction_epsilon = float(config.friction_epsilon)
        if surface is not None:
            # Assigning a nested struct copies it; rebind the detector to the copy inside
            # self.data so the per-step material it sets is what the block solve reads.
            self.data.surface = surface.data
            surface.data = self.data.surface
        if self.flags.attachments:
            self.data.attachments = _attachment_data(model, device)
        if self.flags.shapes:
            # The particle colors; self-contact already holds them on the device.
            self._colors = (
                surface.data.color if surface is not None else wp.array(colors, dtype=wp.int32, device=device)
            )
            # Vertex records never exceed a particle's shape pairs (one record a pair): that many slots,
            # at most shape_contact_capacity. Not 8 for every particle: with one ground plane it is one
            # slot of 60 B, where 8 slots of 96 B were most of the solver's memory (issue 32, RESULTS.md).
            # Full-surface records take shape_contact_capacity: now, where a pipeline built before the
            # solver reserved room for edge and face records (model.soft_contact_max above the vertex
            # pairs), else at their first step (_fit_shape_slots).
            pairs = shape_pairs(model)
            reserved = getattr(model, "soft_contact_max", None)
            if reserved is not None and reserved > int(pairs.sum()):
                self._allocate_shape_slots(int(config.shape_contact_capacity), full_surface=True)
            else:
                cap = max(1, min(int(config.shape_contact_capacity), int(pairs.max())))
                self._allocate_shape_slots(cap, full_surface=False)
        self.shape_overflow = wp.zeros(len(SHAPE_OVERFLOW_NAMES), dtype=wp.int32, device=device)
        # Contacts per vertex, for those that leave vertices in contact alone: Chebyshev, the coarse
        # levels, the multilevel corrections.
        counted = self.active and (
            config.chebyshev_rho is not None or bool(config.coarse_levels) or bool(config.multilevel)
        )
        self.vertex_contacts = wp.zeros(n if counted else 0, dtype=wp.int32, device=device)
        self._no_bodies_q = wp.zeros(0, dtype=wp.transform, device=device)
        self._no_bodies_qd = wp.zeros(0, dtype=wp.spatial_vector, device=device)
        self._no_mesh_filter = MeshContactFilter()

    def _allocate_shape_slots(self, cap: int, full_surface: bool) -> None:
        """``cap`` particle–shape slots per particle (host allocation); with ``full_surface``, room for
        edge and face records' corners and weights (a particle record's are implied: ``slot_feature``)."""
        n, device = self.model.particle_count, self.device
        surface = n * cap if full_surface else 0
        shapes = ShapeContactData()
        shapes.capacity = cap
        shapes.count = wp.zeros(n, dtype=wp.int32, device=device)
        shapes.point = wp.zeros(n * cap, dtype=wp.vec3, device=device)
        shapes.velocity = wp.zeros(n * cap, dtype=wp.vec3, device=device)
        shapes.body = wp.full(n * cap, -1, dtype=wp.int32, device=device)
        # The body-frame point, for bodies that move the slot's shape point (read where body >= 0 only).
        shapes.local = wp.zeros(n * cap if self.model.body_count else 0, dtype=wp.vec3, device=device)
        shapes.normal = wp.zeros(n * cap, dtype=wp.vec3, device=device)
        shapes.material = wp.zeros(n * cap, dtype=wp.vec4, device=device)
        shapes.record = wp.zeros(n * cap, dtype=wp.int32, device=device)
        shapes.feature = wp.full(surface, wp.vec3i(-1, -1, -1), dtype=wp.vec3i, device=device)
        shapes.weights = wp.zeros(surface, dtype=wp.vec3, device=device)
        shapes.color = self._colors
        self.data.shapes = shapes

    def _fit_shape_slots(self, contacts) -> None:
        """Slots for full-surface records: the first ``contacts`` that may hold edge and face records
        (``enable_rigid_soft_full_surface_contact``) raise the slots per particle to
        ``shape_contact_capacity``, as a particle is a corner of several records per shape then.
        Allocates once; inside a graph capture where Newton's SolverVBD grows its soft-contact buffers
        (the CPU, CUDA with the memory pool: Newton's vbd_gripper_soft_grid captures its first step),
        else refused."""
        shapes, cap = self.data.shapes, int(self.config.shape_contact_capacity)
        if shapes.feature.shape[0] or not full_surface_soft_contacts(contacts):
            return
        device = wp.get_device(self.device)
        if device.is_capturing and not can_allocate_in_capture(device):
            raise RuntimeError(
                f"newton_vbd.SolverVBD holds {shapes.capacity} particle–shape contact slots per particle "
                "(its particles' shape pairs), but these Contacts hold full-surface (edge and face) records, which "
                f"take shape_contact_capacity={cap} and their corners: it would allocate inside this graph capture, "
                "and this device has no memory pool. Run one step with these Contacts before capturing, or build "
                "the CollisionPipeline before the solver"
            )
        self._allocate_shape_slots(cap, full_surface=True)

    @property
    def active(self) -> bool:
        return self.flags.any

    # ------------------------------------------------------------ per step

    def begin_step(self, contacts, state_in, x_guess: wp.array, dt: float, body_q_end: wp.array | None = None) -> None:
        """Gather particle–shape contacts and detect self-contact over xᵗ → x⁽⁰⁾ (Algorithm 1, line 2).

        ``body_q_end``: body poses at the step end when another solver integrates the bodies
        (``VBDConfig.external_rigid_bodies``); their shapes then move from ``state_in.body_q`` to it.
        """
        if not self.active:
            return
        self._gather_shapes(contacts, state_in, state_in.particle_q, state_in.body_q, dt, body_q_end)
        if self.surface is not None:
            model = self.model
            self.surface.set_material(model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu)
            self.surface.detect(state_in.particle_q, x_guess)
        self._count()

    def regather(self, contacts, state_in, state, dt: float, body_q_end: wp.array | None = None) -> None:
        """The particle–shape contacts of ``contacts`` after the pipeline re-ran on ``state`` (the
        iterate) within the step; their friction and damping still measure the motion from ``state_in``."""
        if self.flags.shapes:
            self._gather_shapes(contacts, state_in, state.particle_q, state.body_q, dt, body_q_end)
            self._count()

    def _gather_shapes(self, contacts, state_in, detected_q, detected_body_q, dt: float, body_q_end) -> None:
        """Slots of the records of ``contacts``, detected at ``detected_q`` / ``detected_body_q`` (where
        the records of a mesh are selected), their shape points and velocities at ``state_in``."""
        if not self.flags.shapes:
            return
        model = self.model
        self.shape_records = contacts
        if contacts is not None:
            self._fit_shape_slots(contacts)
        self.data.shapes.count.zero_()
        if contacts is not None and contacts.soft_contact_max > 0:
            body_q = state_in.body_q if model.body_count else self._no_bodies_q
            body_qd = state_in.body_qd if model.body_count else self._no_bodies_qd
            mesh_features = has_mesh_feature_soft_contacts(contacts)
            mesh_filter = self._no_mesh_filter
            if mesh_features:
                detected_body_q = detected_body_q if model.body_count else self._no_bodies_q
                mesh_filter = mesh_contact_filter(model, contacts, detected_q, detected_body_q)
            wp.launch(
                make_gather_shape_contacts(mesh_features),
                dim=contacts.soft_contact_max,
                inputs=[
                    model.particle_radius,
                    model.shape_body,
                    model.shape_margin,
                    model.shape_material_ke,
                    model.shape_material_kd,
                    model.shape_material_mu,
                    model.body_com,
                    float(model.soft_contact_ke),
                    float(model.soft_contact_kd),
                    float(model.soft_contact_mu),
                    contacts.soft_contact_count,
                    contacts.soft_contact_particle,
                    contacts.soft_contact_indices,
                    contacts.soft_contact_barycentric,
                    contacts.soft_contact_shape,
                    contacts.soft_contact_body_pos,
                    contacts.soft_contact_body_vel,
                    contacts.soft_contact_normal,
                    int(contacts.soft_contact_max),
                    mesh_filter,
                    body_q,
                    body_qd,
                    body_q_end if body_q_end is not None else self._no_bodies_q,
                    dt,
                ],
                outputs=[self.data.shapes, self.shape_overflow],
                device=self.device,
            )

    def redetect(self, iteration: int, state_in, x: wp.array) -> None:
        """Continuous self-contact detection over xᵗ → x every ``collision_interval`` iterations (line 5)."""
        interval = self.config.collision_interval
        if self.surface is None or interval == 0 or iteration == 0 or iteration % interval:
            return
        self.surface.detect(state_in.particle_q, x)
        self._count()

    def _count(self) -> None:
        if not self.vertex_contacts.shape[0]:
            return
        wp.launch(
            count_vertex_contacts,
            dim=self.model.particle_count,
            inputs=[self.data, int(self.flags.shapes), int(self.flags.self_contact), int(self.flags.attachments)],
            outputs=[self.vertex_contacts],
            device=self.device,
        )

    # ------------------------------------------------------------ reporting

    def record_stiffness(self, contacts) -> wp.array:
        """k_c [N/m] of each soft-contact record of ``contacts`` (length ``soft_contact_max``; allocates)."""
        out = wp.zeros(contacts.soft_contact_max, dtype=float, device=self.device)
        if contacts.soft_contact_max:
            wp.launch(
                record_stiffness,
                dim=contacts.soft_contact_max,
                inputs=[
                    self.model.shape_material_ke,
                    float(self.model.soft_contact_ke),
                    contacts.soft_contact_count,
                    contacts.soft_contact_shape,
                    int(contacts.soft_contact_max),
                ],
                outputs=[out],
                device=self.device,
            )
        return out

    def overflow(self) -> dict[str, int]:
        """Contacts dropped for lack of buffer space since construction, by kind (reads the device)."""
        counts = dict(zip(SHAPE_OVERFLOW_NAMES, self.shape_overflow.numpy().tolist()))
        surface = self.surface.overflow.numpy().tolist() if self.surface is not None else [0] * len(OVERFLOW_NAMES)
        counts.update(zip(OVERFLOW_NAMES, surface))
        dropped = {kind: int(c) for kind, c in counts.items() if c}
        if dropped:
            warnings.warn(
                f"newton_vbd.SolverVBD dropped contacts for lack of buffer space: {dropped}; raise "
                "VBDConfig.shape_contact_capacity, self_contact_capacity or self_contact_corner_capacity "
                "(CollisionPipeline(soft_contact_max=...) for 'newton_soft_contact_max')",
                stacklevel=3,
            )
        return {kind: int(c) for kind, c in counts.items()}

    def reset_overflow(self) -> None:
        self.shape_overflow.zero_()
        if self.surface is not None:
            self.surface.overflow.zero_()
