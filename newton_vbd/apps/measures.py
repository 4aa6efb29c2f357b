"""What a run measures about its final state, and one step's error against the float64 reference.

Used by ``newton-vbd run`` (the ``measures`` of ``<scene>_summary.json``) and ``newton-vbd sweep``
(columns of its results table). SI units; host-side NumPy on copies of the state, after the run.
"""

from __future__ import annotations

import math

import numpy as np

REFERENCE_RTOL = 1.0e-8
"""Relative gradient of the reference solve, from the solver's result (as ``tradeoff --tolerance``)."""

REFERENCE_MAX_ITERATIONS = 400
"""Newton iterations of the reference solve (cloth in compression converges linearly); a solve
that stops above its target still gives its last iterate and is reported as unconverged."""

ELASTIC_KINDS = ("springs", "triangles", "bending", "tets")
"""Element energies of :meth:`newton_vbd.reference.StepProblem.energy_terms` that make up the elastic energy."""


def _np(array, shape) -> np.ndarray:
    return np.asarray(array.numpy(), dtype=np.float64).reshape(shape)


def _free_particles(model) -> np.ndarray:
    import newton

    mass = _np(model.particle_mass, (-1,))
    flags = np.asarray(model.particle_flags.numpy(), dtype=np.int64).reshape(-1)
    return (mass > 0.0) & ((flags & int(newton.ParticleFlags.ACTIVE)) != 0)


def _particle_gravity(model) -> np.ndarray:
    """(n, 3) gravity [m/s²] of each particle's world (Newton's convention: world −1 takes the last entry)."""
    gravity = _np(model.gravity, (-1, 3))
    n = int(model.particle_count)
    world = np.zeros(n, dtype=np.int64)
    if model.particle_world is not None:
        world = np.asarray(model.particle_world.numpy(), dtype=np.int64).reshape(n)
    return gravity[world]


def _rotate(quat_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (n, 3) by unit quaternions (n, 4), (x, y, z, w) as Warp stores them."""
    q, w = quat_xyzw[:, :3], quat_xyzw[:, 3:4]
    t = 2.0 * np.cross(q, v)
    return v + w * t + np.cross(q, t)


def final_measures(model, state, solver=None) -> dict:
    """Energies, contact depth, tet volume change and centre of mass of ``state``.

    * ``kinetic_energy_j``: ½ Σ m‖v‖² of the free particles plus ½ m‖v‖² + ½ ωᵀ(R I Rᵀ)ω of the bodies.
    * ``elastic_energy_j``: the element energies E_e(x) of :mod:`newton_vbd.energies` (damping
      vanishes at rest relative to itself), float64.
    * ``potential_energy_j``: elastic plus gravitational −Σ m g·x (particles and body centres of
      mass, relative to the origin).
    * ``max_penetration_m``: the deepest particle–shape contact point inside its contact distance
      (particle radius + shape margin) among the contacts the last step of a ``newton_vbd``
      solver gathered; 0 when none touches; ``None`` without particle–shape contacts or for
      another solver.
    * ``max_volume_change``: max |V/V₀ − 1| = max |det F − 1| over the tets (``None`` without tets).
    * ``com_m``: the mass-weighted centre of particles and bodies [x, y, z].
    * ``finite``: every position and velocity is finite.
    """
    out = {
        "kinetic_energy_j": 0.0,
        "elastic_energy_j": 0.0,
        "potential_energy_j": 0.0,
        "max_penetration_m": None,
        "max_volume_change": None,
        "com_m": None,
        "finite": True,
    }
    mass_sum, moment = 0.0, np.zeros(3)
    if model.particle_count:
        n = int(model.particle_count)
        x, v = _np(state.particle_q, (n, 3)), _np(state.particle_qd, (n, 3))
        m, free = _np(model.particle_mass, (n,)), _free_particles(model)
        finite = bool(np.isfinite(x).all() and np.isfinite(v).all())
        out["finite"] = finite
        out["kinetic_energy_j"] += float(0.5 * np.sum(m[free] * np.sum(v[free] ** 2, axis=1)))
        gravity = float(-np.sum(m[free] * np.sum(_particle_gravity(model)[free] * x[free], axis=1)))
        out["potential_energy_j"] += gravity
        mass_sum += float(np.sum(m))
        moment += (m[:, None] * x).sum(axis=0)
        if finite:
            out["elastic_energy_j"] = _elastic_energy(model, state)
            out["max_penetration_m"] = _max_penetration(solver, x)
        if model.tet_count:
            out["max_volume_change"] = _max_volume_change(model, x)
    if model.body_count:
        nb = int(model.body_count)
        q, qd = _np(state.body_q, (nb, 7)), _np(state.body_qd, (nb, 6))
        m, com_local = _np(model.body_mass, (nb,)), _np(model.body_com, (nb, 3))
        inertia = _np(model.body_inertia, (nb, 3, 3))
        out["finite"] = out["finite"] and bool(np.isfinite(q).all() and np.isfinite(qd).all())
        com = q[:, :3] + _rotate(q[:, 3:], com_local)
        # Body velocities: linear velocity of the COM, then angular, both in the world frame (Newton 1.8).
        lin, ang = qd[:, :3], qd[:, 3:]
        ang_body = _rotate(q[:, 3:] * np.array([-1.0, -1.0, -1.0, 1.0]), ang)  # ω in the body frame
        rotational = 0.5 * np.einsum("bi,bij,bj->b", ang_body, inertia, ang_body)
        out["kinetic_energy_j"] += float(np.sum(0.5 * m * np.sum(lin**2, axis=1) + rotational))
        gravity = _np(model.gravity, (-1, 3))
        world = np.asarray(model.body_world.numpy(), dtype=np.int64) if model.body_world is not None else 0
        out["potential_energy_j"] += float(-np.sum(m * np.sum(gravity[world] * com, axis=1)))
        mass_sum += float(np.sum(m))
        moment += (m[:, None] * com).sum(axis=0)
    out["potential_energy_j"] += out["elastic_energy_j"]
    if mass_sum > 0.0:
        out["com_m"] = [float(c) for c in moment / mass_sum]
    return out


def _elastic_energy(model, state) -> float:
    from newton_vbd import reference

    # The state as its own step start: the damping potentials (of x − xᵗ) are zero, dt is immaterial.
    problem = reference.StepProblem.from_model(model, state, dt=1.0)
    terms = problem.energy_terms(problem.x_prev)
    return float(sum(terms[kind] for kind in ELASTIC_KINDS if kind in terms))


def _max_penetration(solver, x: np.ndarray) -> float | None:
    from newton_vbd import SolverVBD, reference

    if not isinstance(solver, SolverVBD):
        return None
    contacts = reference.ShapeContacts.from_solver(solver)
    if contacts is None:
        return None
    if not contacts.count:
        return 0.0
    depth = contacts.terms(x, x, 1.0)[3]
    return float(max(0.0, np.max(depth)))


def _max_volume_change(model, x: np.ndarray) -> float:
    tets = np.asarray(model.tet_indices.numpy(), dtype=np.int64).reshape(-1, 4)
    dm_inv = _np(model.tet_poses, (-1, 3, 3))
    ds = np.stack([x[tets[:, k]] - x[tets[:, 0]] for k in (1, 2, 3)], axis=-1)  # columns x_k − x_0
    return float(np.max(np.abs(np.linalg.det(ds) * np.linalg.det(dm_inv) - 1.0)))


def reference_step_error(model, make_solver, dt: float) -> dict:
    """One step of a fresh ``make_solver()`` from the model's initial state against the float64
    reference minimizer of the same step (:func:`newton_vbd.reference.solve`, with the contacts
    the solver gathered, started from its result).

    Returns ``reference_error_m``, the mass-weighted RMS distance √(Σ m‖x − x*‖² / Σ m) over the
    free particles [m], and ``reference_converged``; both ``None`` where the scene has no
    float64 reference (no particles, rigid bodies, self-contact, or a solver other than ours).
    """
    import newton

    from newton_vbd import SolverVBD, reference

    none = {"reference_error_m": None, "reference_converged": None}
    if not model.particle_count or model.body_count:
        return none
    solver = make_solver()
    if not isinstance(solver, SolverVBD) or solver.config.self_contact or solver.config.max_substeps > 1:
        return none
    state_in, state_out = model.state(), model.state()
    pipeline = newton.CollisionPipeline(model) if model.shape_count else None
    contacts = pipeline.contacts() if pipeline is not None else None
    if pipeline is not None:
        pipeline.collide(state_in, contacts)
    solver.step(state_in, state_out, model.control(), contacts, dt)
    x = state_out.particle_q.numpy()
    if not np.isfinite(x).all():
        return {"reference_error_m": math.inf, "reference_converged": None}
    problem = reference.StepProblem.from_model(
        model, state_in, dt, contacts=reference.ShapeContacts.from_solver(solver)
    )
    solved = reference.solve(
        problem, x_init=x, rtol=REFERENCE_RTOL, max_iterations=REFERENCE_MAX_ITERATIONS, raise_on_failure=False
    )
    u = (np.asarray(x, dtype=np.float64) - solved.x)[problem.free]
    m = problem.mass[problem.free]
    error = math.sqrt(float(np.sum(m[:, None] * u * u) / np.sum(m)))
    return {"reference_error_m": error, "reference_converged": bool(solved.converged)}
