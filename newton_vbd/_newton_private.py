"""The one place newton_vbd touches Newton internals (STYLE: private imports live here only).

Each helper names what it relies on, so a Newton upgrade that moves it breaks here, loudly.
"""

from typing import NamedTuple

from newton._src.geometry.kernels import sdf_box_grad, sdf_capsule_grad, sdf_sphere_grad
from newton._src.geometry.soft_contacts_mesh import (
    _make_soft_contact_filter_data,
    _soft_contact_force_enabled,
    _SoftContactFilterData,
)
from newton.solvers import SolverBase

SOFT_CONTACT_NORMALS = (sdf_sphere_grad, sdf_box_grad, sdf_capsule_grad)
"""Newton's outward SDF gradients of a sphere, a box and a capsule (``newton._src.geometry.kernels``,
private; the distances are public as ``newton.geometry.sdf_*``): the normals its collision pipeline's
``create_soft_contacts`` reports for particle–shape records, which :mod:`newton_vbd.adjoint.records`
differentiates (the same functions, so the same feature logic: a box's faces, edges, corners and its
inside)."""

MeshContactFilter = _SoftContactFilterData
"""The references :func:`mesh_contact_force_enabled` reads (Newton's ``_SoftContactFilterData``)."""

mesh_contact_force_enabled = _soft_contact_force_enabled
"""``wp.func (record, MeshContactFilter) -> bool``: whether a soft-contact record carries force.

Newton's pipeline (``newton._src.geometry.soft_contacts_mesh``, private) reports every vertex–face,
face–vertex and edge–edge pair within the band against a triangle mesh, so one surface patch
appears in several overlapping records (a vertex over a shared mesh edge, in both triangles); this
is the pipeline's own per-record test for its consumers: the record's closest mesh feature must be
owned by its triangle (one owner per shared edge or vertex) and its separation must lie in that
feature's normal cone, at the positions bound in the filter. Records without mesh features (analytic
shapes, plain particle records) pass."""


def full_surface_soft_contacts(contacts) -> bool:
    """True when ``contacts`` may hold edge and face records (a ``CollisionPipeline`` built with
    ``enable_rigid_soft_full_surface_contact``): a particle is then a corner of several records per
    shape. Relies on the pipeline's private flag ``Contacts._enable_rigid_soft_full_surface_contact``."""
    return bool(getattr(contacts, "_enable_rigid_soft_full_surface_contact", False))


def has_mesh_feature_soft_contacts(contacts) -> bool:
    """True when ``contacts`` holds full-surface records against triangle-mesh shapes: Newton then
    tags them with mesh features (``Contacts._soft_contact_mesh_features``, private) that select,
    at the consumer's positions, which of the overlapping vertex/edge/face rows carry force."""
    return getattr(contacts, "_soft_contact_mesh_features", None) is not None


def mesh_contact_filter(model, contacts, particle_q, body_q) -> MeshContactFilter:
    """The :data:`MeshContactFilter` of ``contacts`` evaluated at ``particle_q`` and ``body_q``.

    Binds existing arrays only (no device allocation or read), so a captured step may build it.
    Relies on ``Contacts._soft_contact_mesh_data`` (the mesh feature tables the pipeline built)
    and Newton's binder ``_make_soft_contact_filter_data``.
    """
    return _make_soft_contact_filter_data(model, contacts, particle_q, body_q)


class Redetection(NamedTuple):
    """When a step re-runs its owned collision pipeline after the pass on ``state_in``."""

    after_initialize: bool = False  # once, on the initial guess (PRE_POST_INIT)
    every: int = 0  # k >= 1: on the iterate before iterations k, 2k, ... (1-based; ITERATIONS)

    @property
    def in_step(self) -> bool:
        """Whether any pass is due inside the step (the DAT reference then moves with it)."""
        return self.after_initialize or self.every > 0

    def before_iteration(self, n: int) -> bool:
        """Whether the pass is due before iteration ``n`` (0-based)."""
        return self.every > 0 and (n + 1) % self.every == 0


def owned_pipeline_contacts(solver, state_in, contacts, dt: float) -> tuple:
    """The contacts of a step and its :class:`Redetection`; with a solver-owned ``CollisionPipeline``,
    first detect into them on ``state_in``.

    Relies on SolverBase's owned-pipeline protocol (``_resolve_step_contacts``,
    ``_resolved_collision_frequency_type``, ``_collision_frequency``, ``_run_rigid_collision``):
    ``step(contacts=None)``; every type but ``NONE`` (which leaves :attr:`SolverBase.contacts` to
    the user) detects on ``state_in`` before the step (``AUTO`` resolves to ``PRE_INIT``), then
    ``PRE_POST_INIT`` once more after initialization and ``ITERATIONS`` before every k-th
    iteration (k = ``collision_frequency[RIGID]``), as Newton's SolverVBD schedules them.
    """
    if solver.collision_pipeline is None:
        return contacts, Redetection()
    contacts = solver._resolve_step_contacts(contacts)
    slot, kind = SolverBase.CollisionSlot.RIGID, SolverBase.CollisionFrequencyType
    mode = solver._resolved_collision_frequency_type(slot)
    if mode == kind.NONE:
        return contacts, Redetection()
    solver._run_rigid_collision(state_in, dt)
    if mode == kind.PRE_POST_INIT:
        return contacts, Redetection(after_initialize=True)
    if mode == kind.ITERATIONS:
        return contacts, Redetection(every=int(solver._collision_frequency[slot]))
    return contacts, Redetection()


def step_contacts(solver, contacts):
    """The ``Contacts`` a step reads: ``contacts``, or with a solver-owned pipeline its own buffer
    (SolverBase's ``_resolve_step_contacts``; nothing detected here): what a taped step's record keeps."""
    if solver.collision_pipeline is None:
        return contacts
    return solver._resolve_step_contacts(contacts)


def run_owned_pipeline(solver, state, dt: float) -> None:
    """Detect into the solver-owned contacts at ``state`` (SolverBase's ``_run_rigid_collision``, which
    Newton's tests count)."""
    solver._run_rigid_collision(state, dt)


def rigid_collision_mode(solver) -> SolverBase.CollisionFrequencyType:
    """The RIGID slot's schedule with ``AUTO`` resolved (SolverBase's private
    ``_resolved_collision_frequency_type``)."""
    return solver._resolved_collision_frequency_type(SolverBase.CollisionSlot.RIGID)


def newton_solver_vbd():
    """Newton's own ``SolverVBD`` class, also while ``newton.solvers.SolverVBD`` is swapped for ours
    (``newton-vbd newton-example``): its defining module, ``newton._src.solvers.vbd.solver_vbd``."""
    from newton._src.solvers.vbd.solver_vbd import SolverVBD  # noqa: PLC0415 (private: this module only)

    return SolverVBD


def estimated_rigid_contact_max(model) -> int:
    """The rigid-contact capacity a ``CollisionPipeline(model)`` built later will choose by default
    (Newton's private estimate, ``newton._src.sim.collide._estimate_rigid_contact_max``), so a
    solver built before its pipeline can size its body-contact buffers at construction."""
    if not model.shape_count:
        return 0
    from newton._src.sim.collide import _estimate_rigid_contact_max  # noqa: PLC0415

    return int(_estimate_rigid_contact_max(model))
