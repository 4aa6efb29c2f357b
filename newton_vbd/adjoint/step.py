"""The backward of one recorded step: the implicit adjoint of the converged minimizer.

:meth:`StepAdjoint.record` runs when ``SolverVBD.step`` is called inside a ``wp.Tape``: it keeps
what the backward needs (copies, so a rollout that reuses its states stays correct), and the step
puts :meth:`StepAdjoint.backward` on the tape in its place; neither the sweeps nor the copies are
recorded. The backward reads the adjoints of the step's outputs, ``state_out.particle_q.grad``
(ā) and ``state_out.particle_qd.grad`` (v̄), and since x* = argmin G, v = (x* − xᵗ)/h:

    Jᵀλ = ā + v̄/h                       (free particles, J = ∂r/∂x* = H; :mod:`.cg`, on the
                                          assembled blocks where that pays, :mod:`.assembled`)
    θ̄  += −(∂r/∂θ)ᵀ λ                   (the residual kernel's adjoint seeded with −λ, :mod:`.residual`)
    x̄ᵗ += −v̄/h (free),  ā − (∂r/∂x)ᵀλ (fixed: x* = xᵗ there, and their neighbours' forces read it)

θ: xᵗ, vᵗ, f_ext (``state_in.particle_f``), gravity, masses and the element arrays of the model
(``tet_materials``, ``tri_materials``, ``spring_stiffness``/``spring_damping``/``spring_rest_length``,
``edge_bending_properties``, ``edge_rest_angle``, the soft attachments' ``attachment_particle_body_*``
stiffness, damping and body point), the particle–shape contacts' ``shape_material_ke/kd/mu`` (through
the slots' pair material, :mod:`.materials`), each into its ``.grad`` where it has one; and the slots'
detected points and normals as functions of xᵗ and the bodies' step-start poses (:mod:`.records`,
:meth:`StepAdjoint._records_backward`). Not the
rest shapes: ``tet_poses.grad`` gets Dm⁻¹'s explicit use only (the rest volume is derived on the host).

Particle–body attachments (kinematic or static bodies): a soft one is a term of r, its anchors' adjoints
go to the bodies (:func:`~.bodies.attachment_anchors`); a hard one holds its particle at the anchor P
once the step has converged, so the record marks that particle fixed (``_Record.flags``) and its
x* = P: ā + v̄/h and its x slot's adjoint go to P̄, −v̄/h to x̄ᵗ (:func:`_held_rows_to_anchors`).

Adaptive substeps (:class:`SubstepRecords`): the records of every substep the step may try, each
filled as its substep ends; the backward walks the kept level's substeps in reverse (``wp.capture_if``
on a device flag per level), the intermediate states' adjoints carrying one substep's x̄ᵗ, v̄ᵗ into the
previous one's ā, v̄. Divide and Truncate: a step whose last pass cut some particle is not a minimizer;
its backward raises (outside a capture) or counts it (``stats["truncated"]``).

Graph capture: recording and the backward only launch kernels and copy arrays (the record's
copies are allocations, which a capture takes where the device can allocate inside one: the CPU,
CUDA with the memory pool), and the solve decides its iterations on the device (:mod:`.cg`), so
Newton's diffsim pattern (``wp.ScopedCapture`` around a taped rollout and its ``tape.backward``,
replayed with ``wp.capture_launch``) replays the gradients. What each solve did is counted on
the device (:attr:`StepAdjoint.stats`); outside a capture a solve that diverged raises and one
cut short warns at once, inside one only the counters say so.
"""

from __future__ import annotations

import warnings

import newton
import numpy as np
import warp as wp
from newton import ParticleFlags

from ..contacts import can_allocate_in_capture
from ..energies.aero import aero_coefficients
from ..types import MODULE_OPTIONS, ContactData, is_free
from .assembled import AssembledOperator, SymmetricGaussSeidel, assembly_supported
from .bodies import attachment_anchors, kinematic_step, slot_motion, surface_velocities
from .cg import (
    EXACT_BLOCKS_MIN_STIFFNESS,
    ITERATIONS,
    RELATIVE_RESIDUAL,
    BlockBiCGSTAB,
    BlockCG,
    BlockJacobi,
    ExactBlockJacobi,
)
from .materials import MATERIAL_FIELDS, differentiated, material_to_shapes, slot_shapes
from .records import match_records, record_geometry
from .residual import make_residual_kernel, term_names

wp.set_module_options(MODULE_OPTIONS)

STAT_NAMES = ("steps", "iterations", "max_relative_residual", "unconverged", "diverged", "truncated")
"""Entries of :attr:`StepAdjoint.stats` (the device counters), in order; ``truncated``: backward steps
whose forward ended truncated by Divide and Truncate (not differentiated, :meth:`StepAdjoint.backward`)."""
STAT_STEPS, STAT_ITERATIONS, STAT_MAX_RESIDUAL, STAT_UNCONVERGED, STAT_DIVERGED, STAT_TRUNCATED = range(len(STAT_NAMES))


def read_stats(stats: wp.array, names: tuple[str, ...]) -> dict[str, float]:
    """An adjoint's device counters by name (reading synchronizes): ``max_relative_residual`` a float,
    the others counts (shared by the particle and the rigid adjoint)."""
    return {
        name: (float(v) if name == "max_relative_residual" else int(v))
        for name, v in zip(names, stats.numpy(), strict=True)
    }


@wp.kernel
def _account(
    result: wp.array[wp.float64], truncated: wp.array[wp.int32], tolerance: wp.float64, stats: wp.array[wp.float64]
):
    """Add one backward step's solve to the counters: its iterations, its final relative residual's
    maximum, whether it stopped above the tolerance or diverged (a non-finite residual), whether its
    forward ended truncated."""
    stats[STAT_STEPS] += wp.float64(1.0)
    if truncated[0] != 0:
        stats[STAT_TRUNCATED] += wp.float64(1.0)
    stats[STAT_ITERATIONS] += result[ITERATIONS]
    rel = result[RELATIVE_RESIDUAL]
    if not wp.isfinite(rel):
        stats[STAT_DIVERGED] += wp.float64(1.0)
        return
    stats[STAT_MAX_RESIDUAL] = wp.max(stats[STAT_MAX_RESIDUAL], rel)
    if rel > tolerance:
        stats[STAT_UNCONVERGED] += wp.float64(1.0)


_MODEL_ATTACHMENT_FIELDS = ("particle", "body", "local", "stiffness", "damping", "enabled", "offsets", "entries")
"""The attachments' arrays that are the model's (read live by the backward, as the elements are; their
adjoints go to the model's ``.grad``); the others are per-step state, copied into each record."""


def _empty_struct(struct, keep: tuple[str, ...] = ()):
    """A Warp struct instance shaped as ``struct`` with arrays of its own (uninitialized; nested structs
    recursively), but the fields named in ``keep``, which stay ``struct``'s arrays."""
    copy = type(struct)()
    for name in struct._cls.vars:
        value = getattr(struct, name)
        if isinstance(value, wp.array) and name not in keep:
            value = wp.empty_like(value, requires_grad=False)
        elif hasattr(value, "_cls"):
            value = _empty_struct(value, _MODEL_ATTACHMENT_FIELDS if name == "attachments" else ())
        setattr(copy, name, value)
    return copy


def _copy_struct(dst, src) -> None:
    """``dst`` ← ``src`` (:func:`_empty_struct`'s arrays copied, scalars set; shared arrays left)."""
    for name in src._cls.vars:
        value, own = getattr(src, name), getattr(dst, name)
        if isinstance(value, wp.array):
            if own is value:
                continue
            if own.shape != value.shape:
                raise RuntimeError(
                    f"the contact buffers of a SolverVBD step changed size within a taped step ({name}: "
                    f"{value.shape} for {own.shape}); run one step before taping substeps"
                )
            wp.copy(own, value)
        elif hasattr(value, "_cls"):
            _copy_struct(own, value)
        else:
            setattr(dst, name, value)


def _shallow(struct):
    """A copy of a Warp struct instance holding the same arrays (a field can then be replaced)."""
    copy = type(struct)()
    for name in struct._cls.vars:
        setattr(copy, name, getattr(struct, name))
    return copy


def _detached(struct):
    """The same struct over views of its arrays without gradients: adjoint launches through it leave
    the arrays' ``.grad`` untouched (Warp accumulates a struct's array adjoints into their ``.grad``)."""
    copy = type(struct)()
    for name in struct._cls.vars:
        value = getattr(struct, name)
        if isinstance(value, wp.array) and value.ptr is not None:
            value = wp.array(
                ptr=value.ptr, dtype=value.dtype, shape=value.shape, strides=value.strides, device=value.device
            )
        elif hasattr(value, "_cls"):
            value = _detached(value)
        setattr(copy, name, value)
    return copy


@wp.kernel
def _seed(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    held: wp.array[wp.int32],
    adj_q_out: wp.array[wp.vec3],
    adj_qd_out: wp.array[wp.vec3],
    has_q: int,
    has_qd: int,
    dt: float,
    # Out:
    b_out: wp.array[wp.vec3],
    adj_q_in: wp.array[wp.vec3],
):
    """b = ā + v̄/h at free particles; the direct parts of x̄ᵗ (−v̄/h free, ā fixed; a particle held
    by a hard attachment is :func:`_held_rows_to_anchors`'s)."""
    i = wp.tid()
    a = wp.vec3(0.0)
    v = wp.vec3(0.0)
    if has_q != 0:
        a = adj_q_out[i]
    if has_qd != 0:
        v = adj_qd_out[i]
    if is_free(i, mass, particle_flags):
        b_out[i] = a + v / dt
        adj_q_in[i] = adj_q_in[i] - v / dt
    else:
        b_out[i] = wp.vec3(0.0)
        if held[i] == 0:
            adj_q_in[i] = adj_q_in[i] + a


@wp.kernel
def _fixed_rows_to_start(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    held: wp.array[wp.int32],
    adj_x: wp.array[wp.vec3],
    # Out:
    adj_q_in: wp.array[wp.vec3],
):
    i = wp.tid()
    if not is_free(i, mass, particle_flags) and held[i] == 0:
        adj_q_in[i] = adj_q_in[i] + adj_x[i]


@wp.kernel
def _hold_hard_attachments(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    contacts: ContactData,
    # Out:
    flags_out: wp.array[wp.int32],
    held_out: wp.array[wp.int32],
):
    """A free particle with an enabled hard attachment is held at its anchor once the step has
    converged (C = 0): for the adjoint it is fixed (ACTIVE cleared in ``flags_out``, a copy of the
    flags), and ``held_out`` names the attachment (index + 1; the last, of several) that holds it."""
    a = wp.tid()
    att = contacts.attachments
    p = att.particle[a]
    if att.enabled[a] and wp.isinf(att.stiffness[a]) and is_free(p, mass, particle_flags):
        flags_out[p] = particle_flags[p] - (particle_flags[p] & ParticleFlags.ACTIVE)
        wp.atomic_max(held_out, p, a + 1)


@wp.kernel
def _held_rows_to_anchors(
    held: wp.array[wp.int32],
    contacts: ContactData,
    adj_q_out: wp.array[wp.vec3],
    adj_qd_out: wp.array[wp.vec3],
    has_q: int,
    has_qd: int,
    adj_x: wp.array[wp.vec3],
    dt: float,
    # Out:
    adj_anchor: wp.array[wp.vec3],
    adj_q_in: wp.array[wp.vec3],
):
    """A held particle's x* is its anchor P and its velocity (P − xᵗ)/h: ā + v̄/h and the x slot's
    adjoint (its neighbours' forces read it) go to P̄, −v̄/h to x̄ᵗ."""
    a = wp.tid()
    p = contacts.attachments.particle[a]
    if held[p] != a + 1:
        return
    g = adj_x[p]
    v = wp.vec3(0.0)
    if has_q != 0:
        g += adj_q_out[p]
    if has_qd != 0:
        v = adj_qd_out[p]
    adj_anchor[a] = adj_anchor[a] + g + v / dt
    adj_q_in[p] = adj_q_in[p] - v / dt


@wp.kernel
def _mark_kept(pending: wp.array[wp.int32], kept_out: wp.array[wp.int32]):
    """After a level of substeps ran: it is the kept one when it cleared ``pending``."""
    kept_out[0] = 1 - pending[0]


@wp.kernel
def _accumulate(a: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    i = wp.tid()
    out[i] = out[i] + a[i]


@wp.kernel
def _negate(a: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    i = wp.tid()
    out[i] = -a[i]


class _Record:
    """What one recorded step's backward reads: copies of its inputs, iterate and contacts.

    Allocated first (:meth:`__init__`, from the solver's buffers as templates), then filled by
    :meth:`fill` once the step has run: a substepped step allocates the records of all its substeps
    before its conditional levels and fills them inside, where nothing is allocated."""

    def __init__(self, adjoint: StepAdjoint):
        zeros, particles = adjoint._zeros, adjoint.particles
        n = zeros.shape[0]
        self.state_in = self.state_out = None
        self.dt = 0.0
        self.x_prev, self.v_prev, self.f_ext, self.x = (wp.empty_like(zeros) for _ in range(4))
        self.contacts = _empty_struct(particles.contacts.data)
        self.contacts_detached = self.contacts
        self.body_q = self.body_qd = self.surface_local = self.normal_local = None
        self.flags, self.held = adjoint.model.particle_flags, adjoint._no_held
        self.truncated = adjoint._no_truncation
        bodies, attachments = adjoint.bodies, adjoint.attachments
        self.slot_shape = self.chained = None
        materials = adjoint.materials_differentiated()
        records = adjoint.records
        if materials or records:  # each slot's shape (materials: material_to_shapes; records: their geometry)
            shapes = self.contacts.shapes
            self.slot_shape = wp.full(shapes.material.shape[0], -1, dtype=wp.int32, device=zeros.device)
        if materials:  # the slots' materials get adjoints, which material_to_shapes carries to the shapes
            shapes.material = wp.empty_like(shapes.material, requires_grad=True)
        if bodies or records:  # the shape points and velocities get adjoints, which slot_motion carries to the
            # bodies (and record_geometry to the detection's input)
            shapes = self.contacts.shapes
            shapes.point = wp.empty_like(shapes.point, requires_grad=True)
            shapes.velocity = wp.empty_like(shapes.velocity, requires_grad=True)
            shapes.normal = wp.empty_like(shapes.normal, requires_grad=True)
        if records:  # which slots follow x_t, X_t (match_records); the body-frame points' adjoints
            self.chained = wp.zeros(shapes.point.shape[0], dtype=wp.int32, device=zeros.device)
            shapes.local = wp.empty_like(shapes.local, requires_grad=True)
            # What record_geometry's adjoint writes and nobody reads.
            slots = shapes.point.shape[0]
            self.record_scratch = [wp.zeros(slots, dtype=wp.vec3, device=zeros.device) for _ in range(2)]
            self.record_scratch += [wp.zeros(shapes.local.shape[0], dtype=wp.vec3, device=zeros.device)]
            self.record_scratch += [wp.zeros(slots if bodies else 0, dtype=wp.vec3, device=zeros.device)]
        if bodies:
            shapes = self.contacts.shapes
            self.surface_local = wp.zeros_like(shapes.point, requires_grad=False)
            self.normal_local = wp.zeros_like(shapes.point, requires_grad=False)
            # What the backward's slot_motion adjoint writes and nobody reads (allocated here, with the
            # record: the backward allocates nothing).
            self.slot_scratch = [wp.zeros_like(a, requires_grad=False) for a in (shapes.point,) * 3 + (shapes.local,)]
            self.slot_scratch += [wp.zeros_like(shapes.point, requires_grad=False) for _ in range(2)]
        if attachments:  # the anchors get adjoints, which attachment_anchors carries to the bodies
            att = self.contacts.attachments
            att.anchor = wp.empty_like(att.anchor, requires_grad=True)
            att.anchor_start = wp.empty_like(att.anchor_start, requires_grad=True)
            self.flags = wp.empty_like(adjoint.model.particle_flags, requires_grad=False)
            self.held = wp.zeros(n, dtype=wp.int32, device=zeros.device)
            self.anchor_scratch = [wp.zeros_like(att.anchor, requires_grad=False) for _ in range(3)]
        if bodies or attachments or materials or records:
            self.contacts_detached = _detached(self.contacts)
        if bodies or attachments:
            nb = adjoint.model.body_count
            self.body_q = wp.zeros(nb, dtype=wp.transform, device=zeros.device)
            self.body_qd = wp.zeros(nb, dtype=wp.spatial_vector, device=zeros.device)
        if adjoint.dat is not None:
            self.truncated = wp.zeros(1, dtype=wp.int32, device=zeros.device)

    def fill(self, adjoint: StepAdjoint, state_in, state_out, dt: float) -> None:
        """Copy in what the step that just ran (``state_in`` → ``state_out`` over ``dt``) leaves."""
        self.state_in, self.state_out, self.dt = state_in, state_out, float(dt)
        wp.copy(self.x_prev, state_in.particle_q)
        wp.copy(self.v_prev, state_in.particle_qd)
        wp.copy(self.f_ext, state_in.particle_f if state_in.particle_f is not None else adjoint._zeros)
        wp.copy(self.x, state_out.particle_q)
        _copy_struct(self.contacts, adjoint.particles.contacts.data)
        records = adjoint.particles.contacts.shape_records
        if self.slot_shape is not None and records is not None and records.soft_contact_max > 0:
            shapes = self.contacts.shapes
            wp.launch(
                slot_shapes,
                dim=self.slot_shape.shape[0],
                inputs=[shapes.count, shapes.capacity, shapes.record, records.soft_contact_shape],
                outputs=[self.slot_shape],
                device=adjoint.device,
            )
        if self.body_q is not None and self.body_q.shape[0]:
            wp.copy(self.body_q, state_in.body_q)
            wp.copy(self.body_qd, state_in.body_qd)
        if adjoint.attachments:
            model = adjoint.model
            wp.copy(self.flags, model.particle_flags)
            self.held.zero_()
            wp.launch(
                _hold_hard_attachments,
                dim=model.attachment_particle_body_count,
                inputs=[model.particle_mass, model.particle_flags, self.contacts],
                outputs=[self.flags, self.held],
                device=adjoint.device,
            )
        if self.chained is not None:
            self._match(adjoint, state_in)
        if adjoint.dat is not None:
            wp.copy(self.truncated, adjoint.dat.truncated)

    def _match(self, adjoint: StepAdjoint, state_in) -> None:
        """Mark the slots whose records follow this step's input state (:func:`.records.match_records`)."""
        model, shapes = adjoint.model, self.contacts.shapes
        wp.launch(
            match_records,
            dim=self.chained.shape[0],
            inputs=[
                model.shape_transform,
                model.shape_type,
                model.shape_scale,
                shapes.count,
                shapes.capacity,
                shapes.feature,
                shapes.body,
                self.slot_shape,
                shapes.point,
                shapes.local,
                self.x_prev,
                state_in.body_q if model.body_count else adjoint._no_body_q,
            ],
            outputs=[self.chained],
            device=adjoint.device,
        )

    def nbytes(self) -> int:
        own = (
            self.x_prev,
            self.v_prev,
            self.f_ext,
            self.x,
            self.body_q,
            self.body_qd,
            self.surface_local,
            self.normal_local,
            self.slot_shape,
            self.chained,
        )
        total = sum(a.capacity for a in own if a is not None)
        stack = [(self.contacts, ())]
        while stack:
            s, shared = stack.pop()
            for name in s._cls.vars:
                value = getattr(s, name)
                if isinstance(value, wp.array):
                    if name not in shared:
                        total += value.capacity * (2 if value.requires_grad else 1)
                elif hasattr(value, "_cls"):
                    stack.append((value, _MODEL_ATTACHMENT_FIELDS if name == "attachments" else ()))
        return int(total)


def _zero_state_grads(state) -> None:
    for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
        a = getattr(state, name, None)
        if a is not None and a.requires_grad and a.grad is not None:
            a.grad.zero_()


class SubstepRecords:
    """The records of one taped step that :class:`newton_vbd.adaptive.AdaptiveStep` may split:
    every substep of every level it may try, allocated before the step (its levels are conditional
    graph nodes, which allocate nothing), each filled as its substep ends, and per level a device
    flag set when that level is the one kept. The backward (:meth:`backward`, on the tape) walks the
    kept level's substeps in reverse, each the implicit adjoint of its converged substep, through
    the intermediate states' adjoints; levels that were tried and redone are not on it.
    """

    def __init__(self, adjoint: StepAdjoint, levels: list[int]):
        self.adjoint = adjoint
        self.records = [[adjoint.allocate() for _ in range(m)] for m in levels]
        self.kept = [wp.zeros(1, dtype=wp.int32, device=adjoint.device) for _ in levels]
        self.state_in = None

    def substep(self, level: int, j: int, src, dst, h: float) -> None:
        """Substep ``j`` of level ``level`` ran from ``src`` to ``dst`` over ``h``."""
        if level == 0 and j == 0:
            self.state_in = src
        self.adjoint.fill(self.records[level][j], src, dst, h)

    def level_end(self, level: int, pending: wp.array) -> None:
        """Level ``level`` ended; ``pending`` is clear when it is kept."""
        wp.launch(_mark_kept, dim=1, inputs=[pending], outputs=[self.kept[level]], device=self.adjoint.device)

    def backward(self) -> None:
        for level in reversed(range(len(self.records))):
            wp.capture_if(self.kept[level], on_true=self._backward_level, level=level)

    def _backward_level(self, level: int) -> None:
        records = self.records[level]
        adjoint, state_in = self.adjoint, self.state_in
        scratch = [r.state_in for r in records[1:]]
        forces = [s.particle_f for s in scratch if s.particle_f is not None and s.particle_f.requires_grad]
        forces = list({id(f): f for f in forces}.values())
        for f in forces:
            f.grad.zero_()
        for j in reversed(range(len(records))):
            if j > 0:  # an intermediate state: its adjoint starts here (it held a later substep's)
                _zero_state_grads(records[j].state_in)
            adjoint.backward(records[j])
        f_in = state_in.particle_f
        if f_in is not None and f_in.requires_grad and f_in.grad is not None:
            for f in forces:  # the substeps' f_ext are copies of the step's
                wp.launch(_accumulate, dim=f.shape[0], inputs=[f.grad], outputs=[f_in.grad], device=adjoint.device)


class StepAdjoint:
    """The implicit adjoint of a particle system's step (see the module docstring).

    ``config.adjoint_tolerance`` is the relative residual ‖ā + v̄/h − Hλ‖/‖ā + v̄/h‖ the solve
    stops at, ``config.adjoint_max_iterations`` its cap.
    """

    def __init__(self, particles, config, rigid=None, dat=None):
        self.particles, self.config, self.rigid, self.dat = particles, config, rigid, dat
        self.model, self.device = particles.model, particles.device
        # Kinematic bodies (the only bodies a taped step allows) reach the loss through the shape slots
        # and through the anchors of particle–body attachments.
        self.bodies = rigid is not None and particles.contact_flags.shapes
        # The contact records as functions of the step's input state (:mod:`.records`).
        self.records = particles.contact_flags.shapes and config.adjoint_contact_records == "detected"
        self.hold_records = False
        """Test hook: True holds the records in the backward (as ``adjoint_contact_records="held"``)."""
        self.attachments = rigid is not None and particles.contact_flags.attachments
        self.kernel = make_residual_kernel(particles.flags, particles.contact_flags)
        self.terms = term_names(particles.flags, particles.contact_flags)
        n = self.model.particle_count
        self.scales = wp.ones(len(self.terms), dtype=float, device=self.device)
        # H is symmetric unless contacts carry friction, whose normal force λ_c = k_c d(x) is
        # differentiated: then the adjoint operator Jᵀ is not, and BiCGSTAB replaces CG.
        contacts = particles.contact_flags
        self.symmetric = not (contacts.shapes or contacts.self_contact)
        self.cg = BlockCG(n, self.device) if self.symmetric else BlockBiCGSTAB(n, self.device)
        self._r = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._block = wp.zeros(n, dtype=wp.mat33, device=self.device)
        self._adj_x = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._seed_lam = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._b = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._zeros = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._zero_blocks = wp.zeros(n, dtype=wp.mat33, device=self.device)
        self._no_held = wp.zeros(n, dtype=wp.int32, device=self.device)  # no hard attachments
        self._no_truncation = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._no_body_q = wp.zeros(0, dtype=wp.transform, device=self.device)
        self._no_vec3 = wp.zeros(0, dtype=wp.vec3, device=self.device, requires_grad=True)
        # Aero's D is recomputed from each record's xᵗ, vᵗ into an array of the adjoint's own, whose
        # .grad takes D̄ from the residual's adjoint, carried on to xᵗ, vᵗ and tri_materials.
        self._aero = (
            wp.zeros(self.model.tri_count, dtype=wp.mat33, device=self.device, requires_grad=True)
            if particles.flags.aero
            else None
        )
        self._elements_detached = _detached(self._elements())
        # Adjoint slots of the structs (unused: a struct's array adjoints go to the arrays' .grad).
        self._no_adj_elements = type(particles.elements)()
        self._no_adj_contacts = type(particles.contacts.data)()
        self._scratch = {
            "mass": wp.zeros(n, dtype=float, device=self.device),
            "gravity": wp.zeros(self.model.gravity.shape[0], dtype=wp.vec3, device=self.device),
            **{name: wp.zeros(n, dtype=wp.vec3, device=self.device) for name in ("x_prev", "v_prev", "f_ext")},
        }
        if particles.contact_flags.shapes:  # where a shape material has no .grad (materials_backward)
            for name in MATERIAL_FIELDS:
                self._scratch[name] = wp.zeros_like(getattr(self.model, name), requires_grad=False)
        if particles.flags.aero:
            self._scratch["tri_materials"] = wp.zeros_like(self.model.tri_materials, requires_grad=False)
        self._stats = wp.zeros(len(STAT_NAMES), dtype=wp.float64, device=self.device)
        # The kinematic bodies' adjoint scratch (the slots' is the record's own).
        nb = self.model.body_count if rigid is not None else 0
        self._body_scratch = {
            "q": wp.zeros(nb, dtype=wp.transform, device=self.device),
            "qd": wp.zeros(nb, dtype=wp.spatial_vector, device=self.device),
            "com": wp.zeros(nb, dtype=wp.vec3, device=self.device),
            "q_out": wp.zeros(nb, dtype=wp.transform, device=self.device),
            "qd_out": wp.zeros(nb, dtype=wp.spatial_vector, device=self.device),
            "q_seed": wp.zeros(nb, dtype=wp.transform, device=self.device),
            "qd_seed": wp.zeros(nb, dtype=wp.spatial_vector, device=self.device),
        }
        self.last_record_nbytes = 0
        """Bytes kept by the last recorded step (its copies)."""
        self.last_filled = None
        """The last record filled (tests and benchmarks: which slots follow x_t, ``last_filled.chained``)."""
        exact = config.adjoint_exact_blocks
        if exact is None:  # measured: the membranes' blocks are where the block solve approximates
            exact = particles.flags.triangles and self.symmetric
        self.preconditioner = (
            ExactBlockJacobi(
                n,
                self.device,
                particles.color_groups,
                self._rest_stiffness(),
                always=config.adjoint_exact_blocks is True,
            )
            if exact
            else BlockJacobi(n, self.device)
        )
        assemble = config.adjoint_assemble
        if assemble is True and not assembly_supported(contacts):
            raise ValueError(
                "VBDConfig.adjoint_assemble=True assembles the adjoint operator on the elements' vertex graph, "
                "and self-contact couples particles outside it; leave adjoint_assemble at None (or False)"
            )
        if assemble is None or assemble == "switch":  # at once where the exact blocks pay ("switch": in CG too)
            assemble = assembly_supported(contacts) and (
                isinstance(self.preconditioner, ExactBlockJacobi) or (assemble == "switch" and self.symmetric)
            )
        self.assembled = AssembledOperator(self.model, self.device) if assemble else None
        """The assembled operator (:mod:`.assembled`) where the backward may assemble, else None."""
        self.switch_after = self.assembled.products if self.assembled is not None else 0
        """Matrix-free CG iterations after which a solve that has not converged assembles the operator and
        restarts on it (``adjoint_assemble="switch"``, steps not assembled at once): the assembly's cost."""
        self._measured = (
            ExactBlockJacobi(n, self.device, [], (np.zeros(0),) * 3)
            if self.assembled is not None and not isinstance(self.preconditioner, ExactBlockJacobi)
            else self.preconditioner
        )
        self.last_assembled = False
        """Whether the last backward step assembled the operator (host-side: decided from its h)."""

    @property
    def stats(self) -> dict[str, float]:
        """Counters of the backward steps since construction (or :meth:`reset_stats`), kept on the
        device (reading synchronizes): ``steps``, ``iterations`` (Krylov iterations in all),
        ``max_relative_residual`` (the largest final ‖b − Jᵀλ‖/‖b‖ of a finite solve),
        ``unconverged`` (solves that stopped at ``adjoint_max_iterations`` above
        ``adjoint_tolerance``: their gradient is that inexact) and ``diverged`` (solves whose residual
        was not finite: their gradient is NaN). Inside a graph capture these are the only report."""
        return read_stats(self._stats, STAT_NAMES)

    def reset_stats(self) -> None:
        self._stats.zero_()

    def _rest_stiffness(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m, tr K, tr C) of every free vertex: its mass and the traces of its element blocks' elastic
        and damping parts at the model's rest state (the residual kernel's blocks less inertia at h = 1
        and h = 1/2; the damping part is C/h), for :class:`ExactBlockJacobi`'s choice. Host reads, once."""
        model, n = self.model, self.model.particle_count
        x = model.particle_q
        traces = []
        for dt in (1.0, 0.5):
            wp.launch(
                self.kernel,
                dim=n,
                inputs=[
                    model.particle_mass,
                    model.particle_flags,
                    model.particle_world,
                    model.gravity,
                    self._elements_detached,
                    self.particles.contacts.data,
                    x,
                    self._zeros,
                    self._zeros,
                    x,
                    dt,
                    self.scales,
                ],
                outputs=[self._r, self._block],
                device=self.device,
            )
            mass = model.particle_mass.numpy().astype(np.float64)
            traces.append(np.trace(self._block.numpy().astype(np.float64), axis1=1, axis2=2) - 3.0 * mass / dt**2)
        flags = model.particle_flags.numpy()
        free = (mass > 0.0) & ((flags & int(newton.ParticleFlags.ACTIVE)) != 0)
        damping = np.maximum(traces[1] - traces[0], 0.0)
        elastic = np.maximum(traces[0] - damping, 0.0)
        return mass[free], elastic[free], damping[free]

    def drop(self, term: str, dropped: bool = True) -> None:
        """Test hook: scale ``term``'s share of the adjoint (:func:`~.residual.term_names`) by 0 (or back to 1)."""
        if term not in self.terms:
            raise ValueError(f"unknown adjoint term {term!r}; this scene's terms are {self.terms}")
        scales = self.scales.numpy()
        scales[self.terms.index(term)] = 0.0 if dropped else 1.0
        self.scales.assign(scales)

    # ---------------------------------------------------------------- recording

    def record(self, state_in, state_out, dt: float):
        """(backward, arrays) of the step that just ran, for ``wp.Tape.record_func``: the backward
        closes over copies of what it reads; ``arrays`` are those it writes adjoints into."""
        rec = self.allocate()
        self.fill(rec, state_in, state_out, dt)
        return (lambda: self.backward(rec)), self.tape_arrays(state_in, state_out)

    def substeps(self, levels: list[int]) -> SubstepRecords:
        """Records for a step that :class:`newton_vbd.adaptive.AdaptiveStep` splits into ``levels``."""
        return SubstepRecords(self, levels)

    def allocate(self) -> _Record:
        """An empty record (allocations: a graph capture must be able to take them)."""
        device = wp.get_device(self.device)
        if device.is_capturing and not can_allocate_in_capture(device):
            raise RuntimeError(
                "a SolverVBD.step inside wp.Tape copies what its backward reads (its start state, end state and "
                "contacts), and this graph capture cannot allocate: the device has no memory pool. Enable it "
                f"(wp.set_mempool_enabled({device.alias!r}, True)) or record the tape without a capture"
            )
        return _Record(self)

    def fill(self, rec: _Record, state_in, state_out, dt: float) -> None:
        """Copy the step (or substep) that just ran into ``rec`` (launches and copies only)."""
        rec.fill(self, state_in, state_out, dt)
        self.last_filled = rec
        if self.bodies:
            shapes = rec.contacts.shapes
            wp.launch(
                surface_velocities,
                dim=shapes.point.shape[0],
                inputs=[
                    shapes.count,
                    shapes.capacity,
                    shapes.body,
                    shapes.point,
                    shapes.velocity,
                    self.model.body_com,
                    rec.body_q,
                    rec.body_qd,
                    shapes.normal,
                ],
                outputs=[rec.surface_local, rec.normal_local],
                device=self.device,
            )
        self.last_record_nbytes = rec.nbytes()

    def tape_arrays(self, state_in, state_out) -> list[wp.array]:
        """The arrays a recorded step writes adjoints into (``tape.zero()`` clears them)."""
        arrays = [
            a
            for a in (
                state_in.particle_q,
                state_in.particle_qd,
                state_out.particle_q,
                state_out.particle_qd,
                state_in.body_q,
                state_in.body_qd,
                state_out.body_q,
                state_out.body_qd,
            )
            if a is not None and a.requires_grad
        ]
        return arrays + [a for a in self._model_arrays() if a.requires_grad and a.grad is not None]

    def _model_arrays(self) -> list[wp.array]:
        """The model arrays the backward writes adjoints into (so ``tape.zero()`` clears them too)."""
        model = self.model
        names = ("particle_mass", "gravity", "tet_materials", "tet_poses", "tri_materials", "tri_poses")
        names += ("tri_areas", "spring_stiffness", "spring_damping", "spring_rest_length")
        names += ("edge_bending_properties", "edge_rest_angle", "edge_rest_length")
        names += ("attachment_particle_body_stiffness", "attachment_particle_body_damping")
        names += ("attachment_particle_body_body_point",)
        if self.particles.contact_flags.shapes:
            names += MATERIAL_FIELDS
        arrays = [getattr(model, name, None) for name in names]
        return [a for a in arrays if isinstance(a, wp.array) and a.size > 0]

    # ---------------------------------------------------------------- backward

    def _elements(self):
        """The particle system's elements, the aero term's D replaced by the adjoint's own array."""
        elements = self.particles.elements
        if self._aero is None:
            return elements
        copy = _shallow(elements)
        copy.aero = _shallow(elements.aero)
        copy.aero.coefficients = self._aero
        return copy

    def _aero_forward(self, rec: _Record) -> None:
        """D of the record's step start, as the forward's :func:`~newton_vbd.energies.aero.begin_step`."""
        aero = self.particles.elements.aero
        wp.launch(
            aero_coefficients,
            dim=self._aero.shape[0],
            inputs=[aero.indices, aero.materials, rec.x_prev, rec.v_prev],
            outputs=[self._aero],
            device=self.device,
        )
        self._aero.grad.zero_()

    def _aero_backward(self, rec: _Record, adj_x_prev, adj_v_prev) -> None:
        """D̄ → x̄ᵗ, v̄ᵗ and the drag and lift columns of ``tri_materials.grad``."""
        model, aero = self.model, self.particles.elements.aero
        s = self._scratch
        wp.launch(
            aero_coefficients,
            dim=self._aero.shape[0],
            inputs=[aero.indices, aero.materials, rec.x_prev, rec.v_prev],
            outputs=[self._aero],
            adj_inputs=[None, _grad_or(model.tri_materials, s["tri_materials"]), adj_x_prev, adj_v_prev],
            adj_outputs=[self._aero.grad],
            adjoint=True,
            device=self.device,
        )

    def _residual_inputs(self, rec: _Record, elements, contacts) -> list:
        model = self.model
        return [
            model.particle_mass,
            rec.flags,
            model.particle_world,
            model.gravity,
            elements,
            contacts,
            rec.x_prev,
            rec.v_prev,
            rec.f_ext,
            rec.x,
            rec.dt,
            self.scales,
        ]

    def diagonal_blocks(self, rec: _Record) -> wp.array:
        """The block solve's diagonal blocks at the record's x* (the residual kernel's forward pass)."""
        wp.launch(
            self.kernel,
            dim=self.model.particle_count,
            inputs=self._residual_inputs(rec, self._elements_detached, rec.contacts_detached),
            outputs=[self._r, self._block],
            device=self.device,
        )
        return self._block

    def _launch_adjoint(self, rec: _Record, elements, contacts, adj_r, adj_inputs) -> None:
        """The residual kernel's adjoint seeded with adj_r; the structs' array adjoints go to their ``.grad``."""
        wp.launch(
            self.kernel,
            dim=self.model.particle_count,
            inputs=self._residual_inputs(rec, elements, contacts),
            outputs=[self._r, self._block],
            adj_inputs=adj_inputs,
            adj_outputs=[adj_r, self._zero_blocks],
            adjoint=True,
            device=self.device,
        )

    def _hessian_product(self, rec: _Record, p: wp.array, hp: wp.array) -> None:  # noqa: D417
        """hp = Jᵀ p (H p without contacts): the x slot of the residual's adjoint seeded with p; every
        other slot goes to scratch and the elements are the detached views, so no model ``.grad`` changes."""
        hp.zero_()
        s = self._scratch
        self._launch_adjoint(
            rec,
            self._elements_detached,
            rec.contacts_detached,
            p,
            [s["mass"], None, None, s["gravity"], self._no_adj_elements, self._no_adj_contacts]
            + [s["x_prev"], s["v_prev"], s["f_ext"], hp, 0.0, None],
        )

    def _seed_rhs(self, rec: _Record):
        """b = ā + v̄/h into ``self._b`` and the outputs' direct share of x̄ᵗ; the element views of this
        backward. Returns (adj_q_out, adj_qd_out, adj_q_in, elements)."""
        self._last_record = rec  # for tests and benchmarks that probe H at the last step's x*
        model, dev, n = self.model, self.device, self.model.particle_count
        out, inp = rec.state_out, rec.state_in
        adj_q_out = out.particle_q.grad if out.particle_q.requires_grad else None
        adj_qd_out = out.particle_qd.grad if out.particle_qd is not None and out.particle_qd.requires_grad else None
        adj_q_in = _grad_or(inp.particle_q, self._scratch["x_prev"])
        capturing = wp.get_device(dev).is_capturing
        if self.dat is not None and not capturing:  # inside a capture the counters report it
            self._check_truncation(rec)
        wp.launch(
            _seed,
            dim=n,
            inputs=[
                model.particle_mass,
                rec.flags,
                rec.held,
                adj_q_out if adj_q_out is not None else self._zeros,
                adj_qd_out if adj_qd_out is not None else self._zeros,
                int(adj_q_out is not None),
                int(adj_qd_out is not None),
                rec.dt,
            ],
            outputs=[self._b, adj_q_in],
            device=dev,
        )
        # The element views without gradients, of the arrays the model holds now (tearing, model edits).
        elements = self._elements()
        self._elements_detached = _detached(elements)
        if self._aero is not None:
            self._aero_forward(rec)
        return adj_q_out, adj_qd_out, adj_q_in, elements

    def backward(self, rec: _Record) -> None:
        model, dev = self.model, self.device
        capturing = wp.get_device(dev).is_capturing
        adj_q_out, adj_qd_out, adj_q_in, elements = self._seed_rhs(rec)
        block = self.diagonal_blocks(rec)
        hessian_product = lambda p, hp: self._hessian_product(rec, p, hp)  # noqa: E731

        def assembled():  # the operator's blocks, exact diagonal-block inverses, Gauss–Seidel on them
            self.assembled.assemble(hessian_product)
            self._measured.setup_measured(self.assembled.diagonal, block, model.particle_mass, rec.flags)
            return self.assembled.multiply, SymmetricGaussSeidel(self.assembled, self._measured.inv_block)

        self.last_assembled = self._assembles(rec.dt)
        switch = {}
        if self.last_assembled:
            operator, preconditioner = assembled()
        else:
            operator, preconditioner = hessian_product, self.preconditioner
            self.preconditioner.setup(block, model.particle_mass, rec.flags, hessian_product, rec.dt)
            if self.assembled is not None and self.symmetric and self.config.adjoint_assemble == "switch":
                switch = {"switch": assembled, "switch_after": int(self.switch_after)}
        lam = self.cg.solve(
            operator,
            preconditioner,
            self._b,
            model.particle_mass,
            rec.flags,
            float(self.config.adjoint_tolerance),
            int(self.config.adjoint_max_iterations),
            **switch,
        )
        wp.launch(
            _account,
            dim=1,
            inputs=[self.cg.result, rec.truncated, wp.float64(self.config.adjoint_tolerance)],
            outputs=[self._stats],
            device=dev,
        )
        if not capturing:  # inside a capture the counters report it
            self._check_solve()
        self._contract(rec, lam, adj_q_out, adj_qd_out, adj_q_in, elements)
        self._materials_backward(rec)
        if self.rigid is not None:
            self._bodies_backward(rec)
        self._records_backward(rec)

    def materials_differentiated(self) -> bool:
        """Whether a record now carries the contact slots' material adjoint to ``shape_material_*``
        (:mod:`.materials`): the scene has particle–shape contacts and one of those arrays a ``.grad``."""
        return self.particles.contact_flags.shapes and differentiated(self.model)

    def _materials_backward(self, rec: _Record) -> None:
        """The slots' material adjoints (the contraction's, all of it: :mod:`.coupled` adds its contacts'
        wrenches' first) → ``shape_material_ke/kd/mu.grad`` (:mod:`.materials`)."""
        if rec.slot_shape is None:
            return
        model, s = self.model, self._scratch
        wp.launch(
            material_to_shapes,
            dim=rec.slot_shape.shape[0],
            inputs=[
                rec.slot_shape,
                rec.contacts.shapes.material.grad,
                model.shape_material_mu,
                float(model.soft_contact_mu),
            ],
            outputs=[_grad_or(getattr(model, name), s[name]) for name in MATERIAL_FIELDS],
            device=self.device,
        )

    def _contract(self, rec: _Record, lam, adj_q_out, adj_qd_out, adj_q_in, elements) -> None:
        """θ̄ += −(∂r/∂θ)ᵀ λ: the model's and the step inputs' grads (the bodies' chain excepted:
        :meth:`_bodies_backward`)."""
        model, dev, n = self.model, self.device, self.model.particle_count
        inp = rec.state_in
        wp.launch(_negate, dim=n, inputs=[lam], outputs=[self._seed_lam], device=dev)

        s = self._scratch
        self._adj_x.zero_()
        # The record's own adjoint buffers: a second backward starts from 0.
        if self.bodies or self.records:
            shapes = rec.contacts.shapes
            for a in (shapes.point, shapes.velocity, shapes.normal, shapes.local):
                if a.requires_grad:
                    a.grad.zero_()
        if rec.slot_shape is not None:
            rec.contacts.shapes.material.grad.zero_()
        if self.attachments:
            rec.contacts.attachments.anchor.grad.zero_()
            rec.contacts.attachments.anchor_start.grad.zero_()
        self._launch_adjoint(
            rec,
            elements,
            rec.contacts,
            self._seed_lam,
            [
                _grad_or(model.particle_mass, s["mass"]),
                None,
                None,
                _grad_or(model.gravity, s["gravity"]),
                self._no_adj_elements,
                self._no_adj_contacts,
                adj_q_in,
                _grad_or(inp.particle_qd, s["v_prev"]),
                _grad_or(inp.particle_f, s["f_ext"]),
                self._adj_x,
                0.0,
                None,
            ],
        )
        if self._aero is not None:
            self._aero_backward(rec, adj_q_in, _grad_or(inp.particle_qd, s["v_prev"]))
        # A fixed particle's x* is its xᵗ: the x slot's adjoint at its row belongs to xᵗ.
        wp.launch(
            _fixed_rows_to_start,
            dim=n,
            inputs=[model.particle_mass, rec.flags, rec.held, self._adj_x],
            outputs=[adj_q_in],
            device=dev,
        )
        if self.attachments:  # a held particle's x* is its anchor
            wp.launch(
                _held_rows_to_anchors,
                dim=model.attachment_particle_body_count,
                inputs=[
                    rec.held,
                    rec.contacts,
                    adj_q_out if adj_q_out is not None else self._zeros,
                    adj_qd_out if adj_qd_out is not None else self._zeros,
                    int(adj_q_out is not None),
                    int(adj_qd_out is not None),
                    self._adj_x,
                    rec.dt,
                ],
                outputs=[rec.contacts.attachments.anchor.grad, adj_q_in],
                device=dev,
            )

    def _assembles(self, dt: float) -> bool:
        """Whether a backward step of size ``dt`` assembles the operator (``VBDConfig.adjoint_assemble``;
        ``None``: where the exact diagonal blocks are probed, from h on the host)."""
        if self.assembled is None:
            return False
        if self.config.adjoint_assemble is True:
            return True
        pre = self.preconditioner
        if not isinstance(pre, ExactBlockJacobi):
            return False
        return pre.always or pre.stiffness_ratio(dt) > EXACT_BLOCKS_MIN_STIFFNESS

    def _check_truncation(self, rec: _Record) -> None:
        """Raise where Divide and Truncate cut the step's last pass (reads the record's count)."""
        count = int(rec.truncated.numpy()[0])
        if count:
            raise NotImplementedError(
                f"gradients through a SolverVBD step where Divide and Truncate (VBDConfig.rigid_soft_dat) was "
                f"active: it held {count} particle or body move(s) short of the solve (in its last iteration; "
                "beside dynamic bodies in any pass of the step), so x* is not the step's "
                "minimizer and is not differentiated; take smaller steps (or more of them) so the truncation "
                "stays inactive, or turn rigid_soft_dat off for the taped steps"
            )

    def _check_solve(self) -> None:
        """Raise for a diverged solve, warn for one cut short (reads the last solve's result)."""
        iterations, residual = (float(v) for v in self.cg.result.numpy())
        if not np.isfinite(residual):
            raise FloatingPointError(
                "the adjoint solve of a VBD step diverged (non-finite residual); check that the step "
                "converged (raise VBDConfig.iterations) and that the state has no NaN"
            )
        if residual > self.config.adjoint_tolerance:
            warnings.warn(
                f"the adjoint solve of a VBD step stopped at VBDConfig.adjoint_max_iterations="
                f"{self.config.adjoint_max_iterations} ({int(iterations)} iterations) with relative residual "
                f"{residual:.2e} > adjoint_tolerance={self.config.adjoint_tolerance:g}; the gradient is that "
                "inexact (raise adjoint_max_iterations)",
                RuntimeWarning,
                stacklevel=3,
            )

    def _bodies_backward(self, rec: _Record, kinematic_outputs: bool = True) -> None:
        """Shape-slot adjoints → ``state_in.body_q/body_qd.grad``; the kinematic step's own chain (unless
        ``kinematic_outputs`` is False: the rigid adjoint's outputs carry it, :mod:`.coupled`)."""
        model, dev = self.model, self.device
        inp, out = rec.state_in, rec.state_out
        nb = model.body_count
        scratch = self._body_scratch
        adj_q_in = _grad_or(inp.body_q, scratch["q"])
        adj_qd_in = _grad_or(inp.body_qd, scratch["qd"])
        body_q = rec.body_q if rec.body_q is not None else inp.body_q
        body_qd = rec.body_qd if rec.body_qd is not None else inp.body_qd
        if self.bodies:
            shapes = rec.contacts.shapes
            slots = shapes.point.shape[0]
            for a in rec.slot_scratch[3:]:  # the held point's, surface velocity's and normal's adjoints
                a.zero_()
            local_adj = shapes.local.grad if shapes.local.requires_grad else rec.slot_scratch[3]
            wp.launch(
                slot_motion,
                dim=slots,
                inputs=[
                    shapes.count,
                    shapes.capacity,
                    shapes.body,
                    shapes.local,
                    rec.surface_local,
                    rec.normal_local,
                    model.body_com,
                    body_q,
                    body_qd,
                ],
                outputs=rec.slot_scratch[:3],
                adj_inputs=[
                    None,
                    0,
                    None,
                    local_adj,
                    *rec.slot_scratch[4:],
                    scratch["com"],
                    adj_q_in,
                    adj_qd_in,
                ],
                adj_outputs=[shapes.point.grad, shapes.velocity.grad, shapes.normal.grad],
                adjoint=True,
                device=dev,
            )
        if self.attachments:
            att = rec.contacts.attachments
            local_grad = _grad_or(model.attachment_particle_body_body_point, rec.anchor_scratch[2])
            wp.launch(
                attachment_anchors,
                dim=model.attachment_particle_body_count,
                inputs=[att.body, att.local, model.body_com, body_q, body_qd, rec.dt],
                outputs=rec.anchor_scratch[:2],
                adj_inputs=[None, local_grad, scratch["com"], adj_q_in, adj_qd_in, 0.0],
                adj_outputs=[att.anchor.grad, att.anchor_start.grad],
                adjoint=True,
                device=dev,
            )
        adj_q_out = _grad_or(out.body_q, None)
        adj_qd_out = _grad_or(out.body_qd, None)
        if (adj_q_out is None and adj_qd_out is None) or not kinematic_outputs:
            return
        if adj_q_out is None or adj_qd_out is None:  # the missing seed is zero
            scratch["q_seed"].zero_()
            scratch["qd_seed"].zero_()
        wp.launch(
            kinematic_step,
            dim=nb,
            inputs=[self.rigid.bodies.solved, model.body_com, body_q, body_qd, rec.dt],
            outputs=[scratch["q_out"], scratch["qd_out"]],
            adj_inputs=[None, scratch["com"], adj_q_in, adj_qd_in, 0.0],
            adj_outputs=[
                adj_q_out if adj_q_out is not None else scratch["q_seed"],
                adj_qd_out if adj_qd_out is not None else scratch["qd_seed"],
            ],
            adjoint=True,
            device=dev,
        )

    def _records_backward(self, rec: _Record) -> None:
        """The slots' detected points and normals → x̄_t and X̄_t where they follow the step's input state
        (:mod:`.records`): seeded with the world adjoints of a static shape's slot, the body-frame ones
        (:meth:`_bodies_backward`'s, after it) of a body's."""
        if rec.chained is None or self.hold_records:
            return
        model, shapes, inp = self.model, rec.contacts.shapes, rec.state_in
        body_q = rec.body_q if rec.body_q is not None else self._no_body_q
        adj_body_q = _grad_or(inp.body_q, self._body_scratch["q"]) if rec.body_q is not None else self._no_body_q
        normal_local = rec.slot_scratch[5] if self.bodies else self._no_vec3
        local = shapes.local if shapes.local.requires_grad else self._no_vec3
        wp.launch(
            record_geometry,
            dim=rec.chained.shape[0],
            inputs=[
                model.shape_transform,
                model.shape_type,
                model.shape_scale,
                shapes.capacity,
                rec.chained,
                shapes.body,
                rec.slot_shape,
                rec.x_prev,
                body_q,
            ],
            outputs=rec.record_scratch,
            adj_inputs=[
                None,
                None,
                None,
                0,
                None,
                None,
                None,
                _grad_or(inp.particle_q, self._scratch["x_prev"]),
                adj_body_q,
            ],
            adj_outputs=[shapes.point.grad, shapes.normal.grad, local.grad, normal_local],
            adjoint=True,
            device=self.device,
        )


def _grad_or(array, scratch: wp.array) -> wp.array:
    """``array.grad`` where ``array`` has one, else ``scratch`` (an adjoint slot Warp must not fill
    through a missing ``.grad``)."""
    if array is not None and array.requires_grad and array.grad is not None:
        return array.grad
    return scratch
