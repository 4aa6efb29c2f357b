"""``SolverVBD``: the VBD step (Chen et al. 2024, Algorithm 1) as two systems and their coupling.

    particles: predict y and the initial guess → collide (step start)     (newton_vbd.particles)
    bodies:    predict, initial guess, contacts, joint stiffness, colors  (newton_vbd.rigid.system)
    (truncate)                                                             (newton_vbd.dat)
    (owned pipeline, Newton's rigid PRE_POST_INIT: collide again on the initial guess)
    for each iteration (with a tolerance: while the step is not solved, on the device):
        (owned pipeline, Newton's rigid ITERATIONS k: collide on the iterate every k-th; DAT re-based there)
        particles: (collide every collision_interval) → each color: block solve → (accelerate)
        (truncate: Divide and Truncate, with VBDConfig.rigid_soft_dat)
        coupling:  particle contact and attachment reactions onto the dynamic bodies (newton_vbd.coupling)
        bodies:    each body color: 6×6 block solve → (truncate)
        coupling:  the hard attachments' multipliers
    velocities of both

With ``VBDConfig.tolerance`` the step is driven by :mod:`newton_vbd.adaptive`: sweeps stop once
the step is solved, and a step that is not is redone as substeps (``max_substeps``).

Everything else is a named call into the module that owns it.
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp
from newton import Contacts, Control, Model, ModelFlags, NewtonDeprecationWarning, State, StateFlags
from newton.solvers import SolverBase
from newton.solvers.experimental.coupled import CouplingInterface

from . import newton_compat, usd
from ._newton_private import Redetection, owned_pipeline_contacts, run_owned_pipeline, step_contacts
from .adaptive import AdaptiveStep
from .adjoint import StepAdjoint, active_tape, suspended_tape
from .adjoint.coupled import CoupledStepAdjoint
from .adjoint.rigid import RigidStepAdjoint
from .adjoint.schur import coupled_bodies
from .config import VBDConfig
from .coupling import SoftRigidCoupling, proxy_particle_shape_forces, shape_contact_wrenches
from .dat import RigidSoftTruncation
from .particles import ParticleSystem
from .rigid.system import RigidSystem
from .tearing import Tearing

_JOINT_FLAGS = (
    ModelFlags.JOINT_PROPERTIES | ModelFlags.JOINT_DOF_PROPERTIES | ModelFlags.JOINT_REFERENCE_POSE_PROPERTIES
)


class SolverVBD(SolverBase, CouplingInterface):
    """Vertex Block Descent: cloth, soft bodies, mass–spring systems and rigid bodies.

    A drop-in for ``newton.solvers.SolverVBD``::

        solver = newton_vbd.SolverVBD(model, iterations=10)
        solver.step(state_in, state_out, control, contacts, dt)

    Args:
        model: a finalized :class:`newton.Model` with particles and any of springs,
            triangles (Newton's Neo-Hookean membrane, or StVK: ``membrane``), bending edges and
            tetrahedra (stable Neo-Hookean).
        config: a :class:`VBDConfig`; ``None`` uses the settings authored on the model
            (``model.newton_vbd.*``, see :meth:`register_custom_attributes`), else the defaults.
        **overrides: :class:`VBDConfig` fields replacing those of ``config``, and any keyword of
            ``newton.solvers.SolverVBD`` (translated by :mod:`newton_vbd.newton_compat`).

    Contacts: ``step(..., contacts, dt)`` takes the :class:`newton.Contacts` of a
    :class:`newton.CollisionPipeline` (particle–shape contacts with ground planes, boxes,
    spheres, capsules, meshes, static or kinematic bodies; see :mod:`newton_vbd.contacts` for
    the material combination), and ``VBDConfig(self_contact=True)`` adds vertex–triangle and
    edge–edge contacts between the surfaces of all deformables (:mod:`newton_vbd.self_contact`).
    Contacts dropped for lack of buffer space are counted, see :meth:`contact_overflow`.

    Rigid bodies (paper Sec. 6.2, :mod:`newton_vbd.rigid.system`): every dynamic body is a 6-DoF
    block solved after the particles in each iteration, with body–body and body–shape contacts
    (``Contacts.rigid_contact_*``), joints of every Newton joint type (:mod:`newton_vbd.rigid.joints`), and
    two-way particle–body contact. Kinematic bodies (``is_kinematic=True``) are colliders the
    user prescribes: over a step they move with their ``body_qd`` (``state_out.body_q`` is the
    pose h later, ``body_qd`` is kept), and their contacts act on the others only.

    Particle–body attachments (``ModelBuilder.add_attachment_particle_body``): a spring of
    stiffness k (and damping k_d) between a particle and a body point, or with k = +inf a hard
    attachment held by an augmented Lagrangian (:mod:`newton_vbd.energies.attachment`); both
    ends feel it, a kinematic body drags its particle along. Read ``model.attachment_particle_body_*``
    every step (enable, stiffness and damping may change); their multipliers are
    :attr:`attachment_multipliers`, cleared per world by :meth:`reset`.

    Raises:
        ValueError: bad model content (see :func:`newton_vbd.topology.validate_model`),
            an invalid coloring, or an unknown / invalid config field.
    """

    def __init__(self, model: Model, config: VBDConfig | None = None, **overrides):
        # Newton SolverVBD keywords → VBDConfig overrides and SolverBase arguments (newton_compat).
        list_capacity = newton_compat.body_particle_list_capacity(model, overrides)
        deprecated = newton_compat.deprecations(model, overrides)
        overrides, solver_base, newton_values = newton_compat.split(model, overrides, config is not None)
        super().__init__(model, **solver_base)
        # Settings authored on the scene (model.newton_vbd.*, see newton_vbd.usd) stand in for
        # the defaults; an explicit config and keyword overrides win over them.
        config = config if config is not None else usd.config_from_model(model)
        self.config = config.replace(**overrides) if overrides else config
        newton_compat.check_materials(model, self.config.external_rigid_bodies)
        newton_compat.check_scene(model, self.config.external_rigid_bodies)
        newton_compat.warn_unmodelled(model)
        # Newton's warm-start switch, resolved as Newton does; newton_vbd keeps no contact history.
        self.rigid_contact_history = bool(newton_values.get("rigid_contact_history", False))
        cfg = self.config
        self.particles = ParticleSystem(model, cfg) if model.particle_count else None
        self.rigid = (
            RigidSystem(model, cfg.rigid, cfg.initialization, friction_epsilon=cfg.friction_epsilon)
            if model.body_count and not cfg.external_rigid_bodies
            else None
        )
        # Particle–shape contacts on dynamic bodies push back on them (two-way coupling).
        self.coupling = self._soft_rigid_coupling()
        # Divide and Truncate (newton_vbd.dat): penetration-free particle–shape contact, when asked.
        self.dat = RigidSoftTruncation(self) if cfg.rigid_soft_dat else None
        # Newton's SolverVBD.body_particle_contact_counts: this step's soft contacts on each dynamic body.
        self.body_particle_contact_counts = wp.zeros(model.body_count, dtype=wp.int32, device=model.device)
        # ... and body_particle_contact_overflow_max: the largest of them past Newton's per-body list length
        # (rigid_body_particle_contact_buffer_size), 0 when none is; ours keeps every contact either way.
        self.body_particle_contact_overflow_max = wp.zeros(1, dtype=wp.int32, device=model.device)
        self._body_particle_list_capacity = list_capacity
        self._redetection = Redetection()  # this step's in-step pipeline passes (owned pipeline only)
        self._step_contacts = None  # the Contacts of the last step
        self._no_body_counts = wp.zeros(model.body_count, dtype=wp.int32, device=model.device)
        self.adaptive = None
        self.adjoint = None  # the backward of taped steps (newton_vbd.adjoint), built on first use
        if cfg.tolerance is not None:
            if self.particles is None:
                raise ValueError("VBDConfig.tolerance measures the particles' step; this model has none")
            self.adaptive = AdaptiveStep(model, cfg, self.particles, self._carried_state())
        # A differentiable model's adjoint buffers now, so a first taped step inside a graph capture
        # allocates only its record (newton_vbd.adjoint; a scene the adjoint does not support raises there).
        if model.requires_grad and not self._adjoint_unsupported():
            self._step_adjoint()
        # Newton's deprecated keywords and scene attributes warn as in Newton: last, once all is validated.
        for message in deprecated:
            warnings.warn(message, NewtonDeprecationWarning, stacklevel=2)

    def _carried_state(self) -> list[wp.array]:
        """The arrays a step reads of the last one's end (the adaptive guess's history, the bodies' and
        joints' (:meth:`RigidSystem.carried_state`), the attachments' multipliers): what a redone
        solve restores (:class:`newton_vbd.adaptive.AdaptiveStep`)."""
        arrays = [self.particles._v_history, self.particles._history_valid] if self.particles else []
        if self.rigid:
            arrays += self.rigid.carried_state()
        if self.coupling and self.coupling.attachment_count:
            arrays.append(self.coupling.contacts.data.attachments.multiplier)
        return arrays

    def _soft_rigid_coupling(self) -> SoftRigidCoupling | None:
        """Two-way coupling when particle–shape contacts can touch solved (dynamic) bodies or the model
        has particle–body attachments, else None."""
        particles, rigid = self.particles, self.rigid
        if not (particles and rigid):
            return None
        shapes = bool(particles.contact_flags.shapes and rigid.solved_count)
        if not (shapes or particles.contact_flags.attachments):
            return None
        return SoftRigidCoupling(self.model, particles, rigid, self.config, shapes=shapes)

    @classmethod
    def register_custom_attributes(cls, builder) -> None:
        """Declare the ``newton_vbd:*`` scene settings on ``builder`` before ``add_usd``.

        Every scalar :class:`VBDConfig` field can then be authored on the USD ``PhysicsScene``
        prim as ``newton_vbd:<field>``; ``finalize()`` lands it on ``model.newton_vbd.<field>``
        and the solver uses it unless ``config=`` or a keyword override says otherwise.
        See :mod:`newton_vbd.usd`. Newton's own ``vbd:*`` attributes are declared too, so scenes and
        builders written for Newton's SolverVBD load unchanged (:func:`newton_compat.check_scene`
        says which of them we read).
        """
        usd.register_custom_attributes(builder)
        newton_compat.register_newton_attributes(builder)

    # ---------------------------------------------------------------- what the model has

    @property
    def topology(self):
        """The particles' :class:`~newton_vbd.topology.ElementTopology` (``None`` without particles)."""
        return self.particles.topology if self.particles else None

    @property
    def flags(self):
        """The element kinds the model has (:class:`~newton_vbd.types.ElementFlags`)."""
        return self.particles.flags if self.particles else None

    @property
    def contact_flags(self):
        """The contact kinds the solver handles (:class:`~newton_vbd.types.ContactFlags`)."""
        return self.particles.contact_flags if self.particles else None

    @property
    def coloring(self):
        """The particle coloring's :class:`~newton_vbd.coloring.ColoringReport`."""
        return self.particles.coloring if self.particles else None

    @property
    def iterations(self) -> int:
        """Sweeps per step (``VBDConfig.iterations``), under Newton's name."""
        return self.config.iterations

    @property
    def rigid_joint_linear_ke(self) -> float:
        """Joint linear stiffness [N/m] (``RigidConfig.joint_linear_stiffness``), under Newton's name."""
        return self.config.rigid.joint_linear_stiffness

    @property
    def rigid_joint_angular_ke(self) -> float:
        """Joint angular stiffness [N·m/rad] (``RigidConfig.joint_angular_stiffness``), under Newton's name."""
        return self.config.rigid.joint_angular_stiffness

    @property
    def dat_conservative_bound_relaxation(self) -> float:
        """γ of Divide and Truncate (``VBDConfig.dat_relaxation``), under Newton's name."""
        return self.config.dat_relaxation

    @property
    def rigid_joint_linear_kd(self) -> float:
        """Joint linear damping [N·s/m] (``RigidConfig.joint_linear_damping``), under Newton's name."""
        return self.config.rigid.joint_linear_damping

    @property
    def rigid_joint_angular_kd(self) -> float:
        """Joint angular damping [N·m·s/rad] (``RigidConfig.joint_angular_damping``), under Newton's name."""
        return self.config.rigid.joint_angular_damping

    @property
    def joint_sigma_prev(self) -> wp.array | None:
        """Dahl friction stress σ [N·m] of each model joint at the last step end (bend x, bend y,
        twist z; zero but on ROD joints with ``vbd:dahl_eps_max`` / ``vbd:dahl_tau``), as Newton's
        SolverVBD names it; ``None`` without bodies."""
        return self.rigid.joint_sigma_prev if self.rigid else None

    @property
    def joint_kappa_prev(self) -> wp.array | None:
        """The strain φ [rad] of each ROD joint at the last step end (bend x, bend y, twist z: the
        rotation vector of the joint's rotation from rest; zero on other joints)."""
        return self.rigid.joint_kappa_prev if self.rigid else None

    @property
    def attachment_multipliers(self) -> wp.array:
        """λ [N] of each particle–body attachment (world frame): a hard attachment's multiplier, the
        force its particle exerts on the body once the gap is closed (the particle feels −λ); 0 on soft
        and disabled attachments, whose force is their spring's. Length ``attachment_particle_body_count``."""
        if self.contact_flags and self.contact_flags.attachments:
            return self.particles.contacts.data.attachments.multiplier
        return wp.zeros(0, dtype=wp.vec3, device=self.device)

    @property
    def _attachment_particle_body_lambda(self) -> wp.array:
        """:attr:`attachment_multipliers` under Newton's SolverVBD name (which its tests read)."""
        return self.attachment_multipliers

    # ---------------------------------------------------------------- step

    def step(
        self,
        state_in: State,
        state_out: State,
        control: Control | None,
        contacts: Contacts | None,
        dt: float,
        *,
        observables: SolverBase.Observables | None = None,
    ) -> None:
        """Advance particles and bodies by one implicit-Euler step of size ``dt`` [s]; ``state_in`` is
        not modified.

        Launches only (no host reads or allocations), so a step can be captured in a CUDA graph
        (or Warp's CPU graph). With ``VBDConfig.tolerance`` the sweeps and substeps are
        conditional graph nodes decided on the device (:mod:`newton_vbd.adaptive`); launched
        without a graph they read their flag directly on the CPU, but synchronize on CUDA, so
        capture the step there.
        Two exceptions, where the first step with such contacts allocates unless a
        ``CollisionPipeline`` was built on the model before the solver: with rigid bodies, the
        body-contact buffers are sized from the ``model.rigid_contact_max`` such a pipeline
        publishes (else the first step with contacts allocates them; run one step before capturing);
        full-surface particle–shape records (``enable_rigid_soft_full_surface_contact``) take
        ``VBDConfig.shape_contact_capacity`` slots per particle where vertex records take one per
        shape (the first step with them allocates, inside a capture too where Newton's SolverVBD
        does: on the CPU and on CUDA with the memory pool).

        Inside a ``wp.Tape`` the step is differentiable (:mod:`newton_vbd.adjoint`): the forward runs
        unrecorded and the tape gets the implicit adjoint of the converged step; such a step copies
        what its backward reads (allocations, which a graph capture takes on the CPU and on CUDA with
        the memory pool), and forward and backward replay from one graph, as Newton's diffsim
        examples capture them (:meth:`adjoint_stats` then reports the backward's solves). With adaptive
        substeps each kept substep is recorded (the redone levels are not); a step driven by a Newton
        coupler raises (coupled steps are not differentiated).
        """
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        tape = active_tape()
        if tape is not None:  # gradients: the forward unrecorded, its implicit adjoint in its place
            if self._coupled:
                raise NotImplementedError(
                    "gradients through SolverVBD.step driven by a Newton coupler (SolverCoupled, SolverCoupledProxy, "
                    "e.g. with MuJoCo): coupled steps are not differentiated, whichever solver the other one is; "
                    "record only uncoupled SolverVBD steps on the tape"
                )
            adjoint = self._step_adjoint()
            substepped = self.adaptive is not None and len(self.adaptive.levels) > 1
            recorded = step_contacts(self, contacts)  # a solver-owned pipeline's buffer: the bodies' contacts
            with suspended_tape(tape):
                if isinstance(adjoint, CoupledStepAdjoint) and substepped:  # each kept substep recorded
                    substeps = adjoint.substeps(self.adaptive.levels, state_in, control, recorded)
                    self._step(state_in, state_out, control, contacts, dt, observables, substeps)
                    backward, arrays = (
                        substeps.backward,
                        adjoint.tape_arrays(state_in, state_out, substeps.records[0][0]),
                    )
                elif isinstance(adjoint, (RigidStepAdjoint, CoupledStepAdjoint)):  # dynamic bodies (adjoint/rigid.py)
                    self._step(state_in, state_out, control, contacts, dt, observables)
                    backward, arrays = adjoint.record(state_in, state_out, control, recorded, dt)
                elif substepped:  # each kept substep recorded
                    substeps = adjoint.substeps(self.adaptive.levels)
                    self._step(state_in, state_out, control, contacts, dt, observables, substeps)
                    backward, arrays = substeps.backward, adjoint.tape_arrays(state_in, state_out)
                else:
                    self._step(state_in, state_out, control, contacts, dt, observables)
                    backward, arrays = adjoint.record(state_in, state_out, dt)
            tape.record_func(backward=backward, arrays=arrays)
            return
        self._step(state_in, state_out, control, contacts, dt, observables)

    def _step(
        self, state_in: State, state_out: State, control, contacts, dt: float, observables, recorder=None
    ) -> None:
        if self.dat:
            self.dat.check_schedule(self)
        contacts, self._redetection = owned_pipeline_contacts(self, state_in, contacts, dt)
        self._step_contacts = contacts
        self.validate_observables(observables, contacts)
        if self.adaptive is None:
            self._solve(state_in, state_out, control, contacts, dt, observables)
        else:
            solve = lambda a, b, h: self._solve(a, b, control, contacts, h, observables)  # noqa: E731
            self.adaptive.step(solve, state_in, state_out, dt, recorder)

    def _step_adjoint(self) -> StepAdjoint:
        """The backward of a step recorded on a ``wp.Tape`` (built on first use; see :mod:`newton_vbd.adjoint`)."""
        if self.adjoint is None:
            named = self._adjoint_unsupported()
            if named:
                raise NotImplementedError(
                    f"gradients through SolverVBD.step (a step inside wp.Tape) support particles with elements, "
                    f"contacts against kinematic or static shapes and attachments to kinematic or static bodies, "
                    f"dynamic rigid bodies on joints with drives, and particles attached to or touching "
                    f"them; this solver has "
                    f"{', '.join(named)}. Record the "
                    "step outside the tape, or remove these"
                )
            if wp.get_device(self.model.device).is_capturing:
                raise RuntimeError(
                    "the first SolverVBD.step inside wp.Tape builds the adjoint's buffers, and a graph capture would "
                    "defer their initialization to its launch; finalize the model with requires_grad=True (the "
                    "solver then builds them at construction), or record one taped step before capturing"
                )
            if self._rigid_only_adjoint():
                self.adjoint = RigidStepAdjoint(self.rigid, self.config)
            elif self._coupled_adjoint():
                particles = StepAdjoint(self.particles, self.config, self.rigid, self.dat)
                self.adjoint = CoupledStepAdjoint(
                    particles, RigidStepAdjoint(self.rigid, self.config), coupled_bodies(self, particles.bodies)
                )
            else:
                self.adjoint = StepAdjoint(self.particles, self.config, self.rigid, self.dat)
        return self.adjoint

    def _rigid_only_adjoint(self) -> bool:
        """A model of dynamic rigid bodies and no particles: its taped steps use :mod:`newton_vbd.adjoint.rigid`."""
        return self.particles is None and self.rigid is not None and self.rigid.solved_count > 0

    def _coupled_adjoint(self) -> bool:
        """Particles beside dynamic rigid bodies: taped steps use :mod:`newton_vbd.adjoint.coupled`."""
        return self.particles is not None and self.rigid is not None and self.rigid.solved_count > 0

    def _adjoint_unsupported(self) -> list[str]:
        """What this solver has that a taped step does not differentiate (empty: gradients work)."""
        if self._coupled_adjoint():  # particles attached to or touching dynamic bodies (adjoint/coupled.py)
            named = CoupledStepAdjoint.unsupported(self)
            return named + (["VBDConfig.external_rigid_bodies"] if self.config.external_rigid_bodies else [])
        if self._rigid_only_adjoint():  # bodies, joints and drives without particles (adjoint/rigid.py)
            unsupported = [
                (self.config.max_substeps > 1, "VBDConfig.max_substeps > 1"),
                (self.config.external_rigid_bodies, "VBDConfig.external_rigid_bodies"),
            ]
            return RigidStepAdjoint.unsupported(self.rigid, self.config) + [what for bad, what in unsupported if bad]
        unsupported = [
            (self.particles is None, "a model without particles"),
            (self.config.external_rigid_bodies, "VBDConfig.external_rigid_bodies"),
        ]
        return [what for bad, what in unsupported if bad]

    def _attached_to_dynamic_bodies(self) -> bool:
        """Some particle–body attachment's body is solved (host reads, outside any step)."""
        if self.rigid is None or not self.model.attachment_particle_body_count:
            return False
        return bool(self.rigid._solved_host[self.model.attachment_particle_body_body.numpy()].any())

    def _solve(self, state_in: State, state_out: State, control, contacts, dt: float, observables=None) -> None:
        """One implicit-Euler step of size ``dt``: initialize, the sweeps, finalize."""
        particles, rigid = self.particles, self.rigid
        if self.coupling and contacts is not None:
            self.coupling.count_contacts(
                contacts,
                self._body_particle_list_capacity,
                self.body_particle_contact_counts,
                self.body_particle_contact_overflow_max,
            )
        if rigid:
            rigid.initialize(state_in, state_out, contacts, dt, control)
        if self.coupling:
            self.coupling.begin_step(state_in, state_out, dt)  # attachments: anchors at the bodies' initial guess
        if particles:
            particles.initialize(state_in, state_out, contacts, dt)
        if self.dat:
            self.dat.begin(state_in, self._redetection.in_step)
            self.dat.truncate(state_in, state_out, contacts)  # the initial guess
        if self._redetection.after_initialize:
            self._redetect(state_in, state_out, contacts, dt)
        for n in range(self.config.iterations):
            if self.adaptive is None:
                self._iterate(n, state_in, state_out, contacts, dt)
            else:  # skipped on the device once the step is solved
                wp.capture_if(
                    particles.iterating,
                    on_true=self._iterate,
                    n=n,
                    state_in=state_in,
                    state_out=state_out,
                    contacts=contacts,
                    dt=dt,
                )
        self._observe(observables, state_in, state_out, contacts, dt)  # at the final iterate
        if particles:
            particles.finalize(state_in, state_out, dt)
        if rigid:
            rigid.finalize(state_in, state_out, dt)

    def _iterate(self, n: int, state_in: State, state_out: State, contacts: Contacts | None, dt: float) -> None:
        particles, rigid, coupling = self.particles, self.rigid, self.coupling
        if self._redetection.before_iteration(n):
            self._redetect(state_in, state_out, contacts, dt)
        if coupling:
            coupling.follow_bodies(state_out, dt)  # particle contacts see the bodies' iterate
        if particles:
            particles.iterate(n, state_in, state_out, dt)
        if self.dat:
            self.dat.truncate(state_in, state_out, contacts)
        if coupling:
            coupling.push_to_bodies(state_in, state_out, dt)  # and push back on them
        if rigid:
            rigid.iterate(state_in, state_out, contacts, dt)
            if self.dat:  # its cuts add to the particle pass's: the iteration's count
                self.dat.truncate(state_in, state_out, contacts, accumulate=True)
        if coupling:
            coupling.update_multipliers(state_out)  # hard attachments, once both ends have moved

    def _redetect(self, state_in: State, state_out: State, contacts: Contacts, dt: float) -> None:
        """Run the owned pipeline again on the iterate (``state_out``'s particles and bodies) and take
        its contacts, as Newton's ``PRE_POST_INIT`` / ``ITERATIONS`` rigid schedules do; the
        contacts' friction and damping still measure the motion from ``state_in``."""
        iterate = State()
        iterate.particle_q, iterate.particle_qd = state_out.particle_q, state_in.particle_qd
        iterate.body_q, iterate.body_qd = state_out.body_q, state_in.body_qd
        run_owned_pipeline(self, iterate, dt)
        if self.coupling:
            self.coupling.count_contacts(
                contacts,
                self._body_particle_list_capacity,
                self.body_particle_contact_counts,
                self.body_particle_contact_overflow_max,
            )
        if self.rigid:
            self.rigid.refresh_contacts(contacts)
        if self.particles:
            external = self.config.external_rigid_bodies and self.model.body_count
            self.particles.contacts.regather(contacts, state_in, iterate, dt, state_out.body_q if external else None)
        if self.dat:
            self.dat.rebase(iterate)  # the planes and the motion budget start where detection ran

    # ---------------------------------------------------------------- observables

    SUPPORTED_OBSERVABLES = frozenset({SolverBase.ObservableKind.CONTACT_F})
    """``contact_f``: one wrench per rigid contact (force on shape 0's body, torque about its COM) and
    per particle–shape contact record (force on the shape's body), as Newton's SolverVBD reports them."""

    def _observe(self, observables, state_in: State, state_out: State, contacts: Contacts | None, dt: float) -> None:
        if observables is None or not observables.is_requested(SolverBase.ObservableKind.CONTACT_F):
            return
        contact_f = observables.contact_f
        contact_f.zero_()
        if contacts is None:
            return
        if self.rigid and contacts.rigid_contact_max:
            self.rigid.contact_wrenches(state_out, contacts, dt, contact_f[: contacts.rigid_contact_max])
        stage = self.particles.contacts if self.particles else None
        if stage is not None and stage.flags.shapes and contacts.soft_contact_max:
            body_q = state_out.body_q if self.model.body_count else stage._no_bodies_q
            wp.launch(
                shape_contact_wrenches,
                dim=stage.data.shapes.point.shape[0],
                inputs=[self.model.body_com, stage.data, state_out.particle_q, state_in.particle_q, body_q, dt],
                outputs=[contact_f[contacts.rigid_contact_max :]],
                device=self.device,
            )

    # ---------------------------------------------------------------- contacts

    @property
    def body_body_contact_counts(self) -> wp.array:
        """Newton's ``body_body_contact_counts``: the rigid contacts of this step on each dynamic body
        (0 on the others), as the step took them (the last pipeline pass of an owned pipeline)."""
        return self.rigid.contacts.body_counts if self.rigid else self._no_body_counts

    @property
    def body_particle_contact_penalty_k(self) -> wp.array:
        """Newton's per soft-contact record penalty stiffness [N/m] for the last step's contacts
        (length ``soft_contact_max``, 0 past the count). Ours is fixed, k_c = ½ (soft_contact_ke +
        shape_material_ke), where Newton's AVBD penalty may ramp up to it. Allocates; outside a step."""
        stage = self.particles.contacts if self.particles else None
        contacts = self._step_contacts
        if stage is None or contacts is None:
            return wp.zeros(0, dtype=float, device=self.device)
        return stage.record_stiffness(contacts)

    def contact_overflow(self, reset: bool = False) -> dict[str, int]:
        """Contacts dropped for lack of buffer space since construction (or the last reset), by kind.

        Kinds: ``particle_shape`` (at most ``VBDConfig.shape_contact_capacity`` per particle),
        ``newton_soft_contact_max`` (dropped by Newton's pipeline), and for self-contact
        ``vertex_triangle``, ``edge_edge`` (``self_contact_capacity`` per vertex / edge),
        ``triangle_corner``, ``edge_endpoint`` (``self_contact_corner_capacity`` per vertex).
        Warns when any is nonzero.
        ``step()`` never reads the device, so this is where overflow surfaces; it synchronizes.
        """
        counts = self.particles.contacts.overflow() if self.particles else {}
        if reset and self.particles:
            self.particles.contacts.reset_overflow()
        return counts

    def coupling_notify_input_state_update(
        self, state: State, flags: StateFlags | int, *, iteration_restart: bool = False, dt: float = 0.0
    ) -> None:
        """Newton's coupler wrote ``state`` (Newton's hook): a body pose written since the last step is
        motion of the coming one, as in Newton's SolverVBD (:meth:`RigidSystem.absorb_pose_updates`);
        a world ``reset`` starts a new history. ``dt = 0`` (a reset distributing state) changes nothing.
        From then on the solver is a coupler's entry, whose steps a tape does not differentiate."""
        self._coupled = True
        if self._restart_history and dt > 0.0:  # the adaptive guess's history: the first pass's again
            for saved, live in self._restart_history:
                if iteration_restart:
                    wp.copy(live, saved)
                else:
                    wp.copy(saved, live)
        if self.rigid and int(flags) & int(StateFlags.BODY_Q) and dt > 0.0:
            self.rigid.absorb_pose_updates(state, dt, iteration_restart)

    _restart_history: list | None = None
    _coupled = False  # a Newton coupler drives the steps (its first hook call says so)

    def coupling_notify_iteration_restarts(self, enabled: bool) -> None:
        """Newton's hook: a coupler (ADMM) may solve each step again from the same input. The adaptive
        initial guess reads the velocity history the last step left; a restarted pass then reads the
        first pass's (saved by it in :meth:`coupling_notify_input_state_update`), so passes agree."""
        self._restart_history = None
        if enabled:
            systems = [s for s in (self.particles, self.rigid) if s is not None]
            live = [a for s in systems for a in (s._v_history, s._history_valid)]
            if self.contact_flags and self.contact_flags.attachments:  # warm-started multipliers
                live.append(self.particles.contacts.data.attachments.multiplier)
            self._restart_history = [(wp.empty_like(a), a) for a in live]

    def coupling_harvest_proxy_particle_forces(
        self,
        particle_local_to_proxy_global: wp.array,
        out_particle_f: wp.array,
        *,
        particle_qd_before: wp.array,
        state: State,
        state_out: State,
        contacts: Contacts | None,
        dt: float,
    ) -> None:
        """Newton's hook: the contact forces on proxy particles from dynamic, non-proxy bodies (Newton's
        SolverVBD harvests contact forces, not momentum change, so what the destination solve adds
        against proxies or static shapes is not fed back).

        Each particle–shape contact of the last (sub)step is evaluated by the solve's force law at the
        solved pose ``state_out``, its damping and friction over the whole coupled step from ``state``
        (the entry's step start) and ``dt``, as Newton's; a sub-stepped entry thus reports the reaction
        at its end, not its average. Edge and face records (``enable_rigid_soft_full_surface_contact``)
        give each corner its barycentric share of the record's force, as the solve does (Newton's
        raises NotImplementedError for such contacts). Self-contact forces on proxy particles are not
        harvested (Newton's are).
        """
        del particle_qd_before, contacts
        out_particle_f.zero_()
        stage = self.particles.contacts if self.particles else None
        if stage is None or not stage.flags.shapes or particle_local_to_proxy_global.shape[0] == 0:
            return
        model = self.model
        no_bodies = stage._no_bodies_q
        wp.launch(
            proxy_particle_shape_forces,
            dim=stage.data.shapes.point.shape[0],
            inputs=[
                model.particle_flags,
                model.body_flags,
                model.body_inv_mass,
                particle_local_to_proxy_global,
                stage.data,
                state.particle_q,
                state.body_q if model.body_count else no_bodies,
                state_out.particle_q,
                state_out.body_q if model.body_count else no_bodies,
                dt,
            ],
            outputs=[out_particle_f],
            device=self.device,
        )

    def coupling_supports_full_surface_soft_contacts(self) -> bool:
        """Edge and face soft contacts (``enable_rigid_soft_full_surface_contact``) are consumed,
        their penetration evaluated at the current positions; against triangle meshes only the
        records that own their surface patch carry force, as in Newton's (see :mod:`newton_vbd.contacts`)."""
        return True

    # ---------------------------------------------------------------- convergence

    def convergence(self) -> np.ndarray:
        """The last (sub)step's record, shape (iterations used + 1, 2): columns G(x) [J] and ‖∇G(x)‖ [N].

        Row 0 is the initial guess, row n the iterate after n iterations (after acceleration);
        G includes the contact energies. Without a tolerance every step uses ``iterations``.
        Requires ``VBDConfig(track_convergence=True)``; reading it synchronizes with the device.
        """
        if self.particles is None:
            raise RuntimeError("convergence() measures the particles' step; this model has none")
        return self.particles.convergence()

    def solve_stats(self, reset: bool = False) -> dict[str, int]:
        """The work of tolerance-driven steps (``VBDConfig.tolerance``), counted on the device.

        ``iterations``: sweeps of the last step, over all its substeps (a redone level's too);
        ``substeps``: substeps of the last step's kept level (1, 2, 4, …); ``total_iterations``,
        ``total_substeps``, ``steps``: sums since construction (or the last reset);
        ``unconverged_steps``: steps whose last level still missed the tolerance.
        Reading synchronizes with the device.
        """
        if self.adaptive is None:
            raise RuntimeError("solve_stats() counts tolerance-driven steps; set VBDConfig.tolerance")
        return self.adaptive.stats(reset)

    def adjoint_stats(self, reset: bool = False) -> dict[str, float]:
        """What the backward steps of taped steps did, counted on the device
        (:attr:`newton_vbd.adjoint.StepAdjoint.stats`): ``steps``, ``iterations``,
        ``max_relative_residual``, ``unconverged``, ``diverged`` and ``truncated`` (backward steps whose
        forward Divide and Truncate cut: not differentiated, raised outside a capture). Outside a graph capture a
        diverged solve raises and one cut short warns at once; a captured backward reports only
        here, so read it after replaying one. Reading synchronizes with the device.
        """
        if self.adjoint is None:
            raise RuntimeError("adjoint_stats() counts the backward of steps taken inside wp.Tape; none was")
        stats = self.adjoint.stats
        if reset:
            self.adjoint.reset_stats()
        return stats

    # ---------------------------------------------------------------- reset

    def reset(self, state: State, world_mask: wp.array | None = None, flags: StateFlags | int | None = None) -> None:
        """Forget what a step carries from the last one and restore particle and body state, per world.

        Forgotten whatever ``flags`` say: the adaptive guess's velocity history (particles and
        bodies), the joints' multipliers and grown penalties, the limits' multipliers, the ROD joints'
        Dahl friction state (:attr:`joint_sigma_prev`, :attr:`joint_kappa_prev`), the hinges' winding
        (restarted from ``joint_q``) and the attachments' multipliers (:attr:`attachment_multipliers`),
        as Newton's SolverVBD reset clears its duals and penalties. A rollout after ``reset`` is then
        the same, bit for bit, as a new solver's from the same state and control, and so is every
        replay of a graph that captured the reset and the steps (Newton's diffsim pattern).

        ``flags`` (default: all) selects ``PARTICLE_Q`` / ``PARTICLE_QD`` / ``BODY_Q`` / ``BODY_QD``
        to copy from the model's ``particle_q`` / ``particle_qd`` / ``body_q`` / ``body_qd`` into
        ``state``; ``world_mask`` (bool, shape ``world_count + 1``, the last entry for global
        entities) selects worlds, ``None`` all. Graph-capturable.
        """
        world_mask = self._normalize_reset_world_mask(world_mask)
        flags = int(StateFlags.ALL if flags is None else flags)
        if self.rigid:
            self.rigid.reset_history(
                world_mask, state, bool(flags & StateFlags.BODY_Q), bool(flags & StateFlags.BODY_QD)
            )
        if self.particles:
            self.particles.reset(state, world_mask, flags)
        if self.coupling:
            self.coupling.reset(world_mask)

    # ---------------------------------------------------------------- tearing

    tearing: Tearing | None = None
    """The solver's :class:`newton_vbd.tearing.Tearing` after its first :meth:`tear` call."""

    def tear(
        self, triangles=None, *, tets=None, springs=None, state: State | None = None, max_stretch: float | None = None
    ) -> None:
        """Remove force elements at run time (paper Sec. 3.9); the coloring stays valid, no recoloring.

        Removes the listed elements (indices into the model's ``tri_*``, ``tet_*``, ``spring_*``
        arrays) and, given ``state`` and ``max_stretch``, every triangle whose largest principal
        stretch in ``state`` exceeds ``max_stretch``; bending rows across a removed triangle go
        too. The first call copies the material arrays the solver reads, and later calls tear
        the copies: the model is never modified. After the first call it only launches kernels,
        so call ``tear()`` once before capturing a graph that tears. With ``VBDConfig.multilevel``, a
        listed tear before the solver's first step also rebuilds the hierarchy without those elements
        (no aggregate spans the cut: 8 / 11 iterations to 1e-3 / 1e-4 on a bar cut in two, 16 / 24
        with the hierarchy kept, as it is for later tears). See :mod:`newton_vbd.tearing`.
        """
        if self.tearing is None:
            self.tearing = Tearing(self.model, copy=True)
            elements, owned = self.particles.elements, self.tearing
            if self.flags.triangles:
                elements.triangles.materials = owned.tri_materials
            if self.flags.aero:  # a torn triangle's drag and lift go with it
                elements.aero.materials = owned.tri_materials
            if self.flags.bending:
                elements.bending.properties = owned.edge_bending_properties
            if self.flags.tets:
                elements.tets.materials = owned.tet_materials
            if self.flags.springs:
                elements.springs.stiffness = owned.spring_stiffness
                elements.springs.damping = owned.spring_damping
        self.tearing.remove(triangles=triangles, tets=tets, springs=springs)
        if (tets is not None or springs is not None) and self.particles is not None:  # packed records follow
            self.particles.repack_records()
        if self.particles is not None:  # VBDConfig.multilevel before the first step: aggregates follow the tear
            listed = {"triangles": triangles, "tets": tets, "springs": springs}
            rows = {kind: self.tearing.rows(kind, r) for kind, r in listed.items() if r is not None}
            self.particles.reaggregate(rows)
        if state is not None or max_stretch is not None:
            if state is None or max_stretch is None:
                raise ValueError("tearing by stretch needs both state= and max_stretch=")
            self.tearing.remove_stretched(state, max_stretch)

    # ---------------------------------------------------------------- Newton SolverVBD API

    def notify_model_changed(self, flags: ModelFlags | int) -> None:
        """Refresh what depends on model data changed after construction (Newton's contract).

        ``BODY_PROPERTIES`` / ``BODY_INERTIAL_PROPERTIES``: the solved bodies are read again, so a
        body switched between kinematic and dynamic at run time is simulated as such. Element
        materials and particle masses are read from the model every step and need no call, except
        with ``VBDConfig.tet_layout`` or ``spring_layout`` ``"packed"``: any call packs the records again.
        ``JOINT_PROPERTIES`` / ``JOINT_DOF_PROPERTIES`` / ``JOINT_REFERENCE_POSE_PROPERTIES``: the joints
        are read again (``joint_enabled`` alone needs no call: it is read every step).
        """
        flags = int(flags)
        if self.particles is not None:  # VBDConfig.tet_layout / spring_layout: the records from the arrays again
            self.particles.repack_records()
        if self.rigid and flags & int(ModelFlags.BODY_PROPERTIES | ModelFlags.BODY_INERTIAL_PROPERTIES):
            self.rigid.refresh_bodies()
            self.coupling = self._soft_rigid_coupling()
        elif self.rigid and flags & int(_JOINT_FLAGS):
            self.rigid.refresh_joints()
        else:
            return
        if self.adaptive:  # the rebuilt joints' and coupling's arrays
            self.adaptive.rebind(self._carried_state())

    supports_collision_pipeline = True
    """``SolverVBD(model, collision_pipeline=...)`` detects into :attr:`contacts` before each step."""

    def rebuild_bvh(self, state: State) -> None:
        """Rebuild the self-contact BVHs from ``state.particle_q`` (Newton's ``SolverVBD.rebuild_bvh``).

        Detection refits them every time; a rebuild restores their quality after large deformation.
        Does nothing without self-contact.
        """
        if self.particles and self.particles.contacts.surface is not None:
            self.particles.contacts.surface.rebuild_bvh(state.particle_q)

    def set_rigid_history_update(self, update: bool) -> None:
        """Accepted for Newton's ``SolverVBD.set_rigid_history_update``; nothing to do here.

        Newton caches per-body contact lists and multipliers between collision passes and this
        says whether the next step rebuilds them. newton_vbd keeps no such state: every step reads
        the ``Contacts`` it is given, which is what reusing them amounts to when they were not
        collided again.
        """

    _joint_mode_warned = False

    def set_joint_constraint_mode(self, joint_index: int, hard: bool, slot: int | None = None) -> None:
        """Accepted for Newton's deprecated ``SolverVBD.set_joint_constraint_mode``; warns (once per solver, as
        Newton's does) and changes nothing.

        It selects hard or soft mode per joint slot on Newton's legacy AVBD path and has no effect under
        Newton's compliant formulation, which is the one newton_vbd has.

        Raises:
            ValueError: ``joint_index`` out of range.
        """
        del hard, slot
        if not self._joint_mode_warned:
            warnings.warn(newton_compat.DEPRECATED["set_joint_constraint_mode"], NewtonDeprecationWarning, stacklevel=2)
            self._joint_mode_warned = True
        if not 0 <= joint_index < self.model.joint_count:
            raise ValueError(f"joint_index={joint_index} out of range [0, {self.model.joint_count})")
