"""The one place newton_vbd touches Newton internals (STYLE: private imports live here only).

Each helper names what it relies on, so a Newton upgrade that moves it breaks here, loudly.
"""

from newton.solvers import SolverBase


def has_mesh_feature_soft_contacts(contacts) -> bool:
    """True when ``contacts`` holds full-surface records against triangle-mesh shapes: Newton then
    tags them with mesh features (``Contacts._soft_contact_mesh_features``, private) that select,
    at the consumer's positions, which of the overlapping vertex/edge/face rows carry force."""
    return getattr(contacts, "_soft_contact_mesh_features", None) is not None


def owned_pipeline_contacts(solver, state_in, contacts, dt: float):
    """The contacts of a step; with a solver-owned ``CollisionPipeline``, first detect into them.

    Relies on SolverBase's owned-pipeline protocol (``_resolve_step_contacts``,
    ``_resolved_collision_frequency_type``, ``_run_rigid_collision``): ``step(contacts=None)``,
    detection on ``state_in`` before the step (``PRE_INIT``; ``AUTO`` resolves to it), ``NONE``
    leaves :attr:`SolverBase.contacts` to the user.
    """
    if solver.collision_pipeline is None:
        return contacts
    contacts = solver._resolve_step_contacts(contacts)
    mode = solver._resolved_collision_frequency_type(SolverBase.CollisionSlot.RIGID)
    if mode == SolverBase.CollisionFrequencyType.PRE_INIT:
        solver._run_rigid_collision(state_in, dt)
    elif mode != SolverBase.CollisionFrequencyType.NONE:
        raise ValueError(
            f"collision_frequency_type[RIGID] = {mode.name}: newton_vbd runs its collision pipeline once per step, "
            "before the prediction; use PRE_INIT or NONE"
        )
    return contacts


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
