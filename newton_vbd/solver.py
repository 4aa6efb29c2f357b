"""``SolverVBD``: orchestration of the VBD step (Chen et al. 2024, Algorithm 1).

    predict y and the initial guess → collide (step start) → for each iteration: (collide every
    collision_interval) → for each color: block solve → (accelerate) → (record) → velocities

Everything else is a named call into the module that owns it.
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp
from newton import Contacts, Control, Model, State, StateFlags
from newton.solvers import SolverBase

from . import coloring, newton_compat, usd
from .integrate import (
    INIT_MODE,
    chebyshev_update,
    chebyshev_weights,
    finalize_velocity,
    predict_and_initialize,
    reset_particles,
)
from ._newton_private import owned_pipeline_contacts
from .config import VBDConfig
from .contacts import ContactStage
from .coupling import SoftRigidCoupling
from .convergence import ELEMENT_ENERGY_KERNELS, RESIDUAL_SQ, make_residual_kernel
from .particle_solve import make_block_solve_kernel
from .rigid.system import RigidSystem
from .tearing import Tearing
from .topology import ElementTopology, active_elements, build_adjacency, tet_rest_volumes, validate_model
from .types import Adjacency, BendingData, ElementFlags, Elements, SpringData, TetData, TriangleData

_SOFT_COUPLINGS = ("springs", "bending")  # what ModelBuilder.color() leaves out by default


class SolverVBD(SolverBase):
    """Vertex Block Descent: cloth, soft bodies, mass–spring systems and rigid bodies.

    A drop-in for ``newton.solvers.SolverVBD``::

        solver = newton_vbd.SolverVBD(model, iterations=10)
        solver.step(state_in, state_out, control, contacts, dt)

    Args:
        model: a finalized :class:`newton.Model` with particles and any of springs,
            triangles (StVK membrane), bending edges and tetrahedra (stable Neo-Hookean).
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
    (``Contacts.rigid_contact_*``), FIXED / BALL / REVOLUTE joints as stiff potentials, and
    two-way particle–body contact. Kinematic bodies (``is_kinematic=True``) are colliders the
    user prescribes: over a step they move with their ``body_qd`` (``state_out.body_q`` is the
    pose h later, ``body_qd`` is kept), and their contacts act on the others only.

    Raises:
        ValueError: bad model content (see :func:`newton_vbd.topology.validate_model`),
            an invalid coloring, or an unknown / invalid config field.
    """

    def __init__(self, model: Model, config: VBDConfig | None = None, **overrides):
        # Newton SolverVBD keywords → VBDConfig overrides and SolverBase arguments (newton_compat).
        overrides, solver_base = newton_compat.split(model, overrides)
        super().__init__(model, **solver_base)
        # Settings authored on the scene (model.newton_vbd.*, see newton_vbd.usd) stand in for
        # the defaults; an explicit config and keyword overrides win over them.
        config = config if config is not None else usd.config_from_model(model)
        self.config = config.replace(**overrides) if overrides else config
        self.topology = ElementTopology.from_model(model)
        validate_model(model, self.topology)
        # Kinds and elements are fixed here: "model only what a scene requires".
        self._active = active_elements(model, self.topology)
        self.flags = ElementFlags(**{kind: bool(mask.any()) for kind, mask in self._active.items()})
        self._color_groups, self.coloring = self._resolve_coloring()
        self._elements = self._upload_elements()
        self._contacts = ContactStage(model, self.topology, self.config, self.device, self._color_groups)
        self.contact_flags = self._contacts.flags
        self.rigid = (
            RigidSystem(model, self.config.rigid, self.config.initialization, friction_epsilon=self.config.friction_epsilon)
            if model.body_count
            else None
        )
        # Particle–shape contacts on dynamic bodies push back on them (two-way coupling).
        coupled = self.rigid is not None and self.rigid.solved_count > 0 and self.contact_flags.shapes
        self._coupling = SoftRigidCoupling(model, self._contacts, self.rigid) if coupled else None
        self._block_solve = make_block_solve_kernel(self.flags, self.config.line_search, self.contact_flags)
        self._init_mode = INIT_MODE[self.config.initialization]
        self._omegas = (
            chebyshev_weights(self.config.chebyshev_rho, self.config.iterations)
            if self.config.chebyshev_rho is not None
            else None
        )

        n, device = model.particle_count, self.device
        self._inertia_target = wp.zeros(n, dtype=wp.vec3, device=device)
        self._v_history = wp.zeros(n, dtype=wp.vec3, device=device)
        self._history_valid = wp.zeros(n, dtype=wp.int32, device=device)
        self._x_cheb1 = wp.zeros(n, dtype=wp.vec3, device=device) if self._omegas else None
        self._x_cheb2 = wp.zeros(n, dtype=wp.vec3, device=device) if self._omegas else None
        self._record = None
        if self.config.track_convergence:
            self._record = wp.zeros((self.config.iterations + 1, 2), dtype=wp.float64, device=device)
            self._residual_kernel = make_residual_kernel(self.flags)

    @classmethod
    def register_custom_attributes(cls, builder) -> None:
        """Declare the ``newton_vbd:*`` scene settings on ``builder`` before ``add_usd``.

        Every scalar :class:`VBDConfig` field can then be authored on the USD ``PhysicsScene``
        prim as ``newton_vbd:<field>``; ``finalize()`` lands it on ``model.newton_vbd.<field>``
        and the solver uses it unless ``config=`` or a keyword override says otherwise.
        See :mod:`newton_vbd.usd`.
        """
        usd.register_custom_attributes(builder)

    # ---------------------------------------------------------------- setup

    def _resolve_coloring(self) -> tuple[list[wp.array], coloring.ColoringReport]:
        """The color groups to sweep: the model's if valid, else ours (see ``VBDConfig.coloring``)."""
        # Only elements that carry energy couple vertices (e.g. add_soft_grid's zero-stiffness
        # surface bending rows, which ModelBuilder.color() rightly ignores, do not).
        model, topo, mode = self.model, self.topology.restricted(self._active), self.config.coloring
        groups = [g.numpy() for g in model.particle_color_groups]
        if mode != "recolor" and groups:
            colors = coloring.groups_to_colors(groups, topo.num_vertices)
            conflicts = coloring.find_conflicts(colors, topo)
            if not conflicts:
                return self._device_groups(coloring.colors_to_groups(colors)), coloring.ColoringReport.from_colors(colors)
            hard = [c for c in conflicts if c[0] not in _SOFT_COUPLINGS]
            kind, index = (hard or conflicts)[0]
            if mode == "model" or hard:
                raise ValueError(
                    f"model.particle_color_groups is invalid: {len(conflicts)} elements have two vertices of one "
                    f"color, e.g. {kind} {index} (vertices {topo.elements(kind)[index].tolist()}); call "
                    "newton_vbd.color(builder) before finalize(), or pass coloring='recolor'"
                )
            warnings.warn(
                f"model.particle_color_groups ignores {len(conflicts)} {kind}-type couplings (e.g. from "
                "ModelBuilder.color() without springs/bending); newton_vbd recolored the particles",
                stacklevel=3,
            )
        elif mode == "model" and topo.num_vertices:
            raise ValueError(
                "VBDConfig.coloring='model' but model.particle_color_groups is empty; "
                "call newton_vbd.color(builder) before finalize()"
            )
        colors = coloring.color_graph(topo.num_vertices, coloring.graph_edges(topo))
        return self._device_groups(coloring.colors_to_groups(colors)), coloring.ColoringReport.from_colors(colors)

    def _device_groups(self, groups: list[np.ndarray]) -> list[wp.array]:
        return [wp.array(g.astype(np.int32), dtype=wp.int32, device=self.device) for g in groups if len(g)]

    def _upload_elements(self) -> Elements:
        """Views of the model's element arrays plus our CSR adjacency, as one kernel struct."""
        model, topo, device = self.model, self.topology, self.device
        elements = Elements()

        def adjacency(kind: str) -> Adjacency:
            csr = build_adjacency(topo.num_vertices, topo.elements(kind), self._active[kind])
            adj = Adjacency()
            adj.offsets = wp.array(csr.offsets, dtype=wp.int32, device=device)
            adj.entries = wp.array(csr.entries, dtype=wp.int32, device=device)
            return adj

        if self.flags.springs:
            springs = SpringData()
            springs.indices = model.spring_indices.reshape((model.spring_count, 2))
            springs.rest_length = model.spring_rest_length
            springs.stiffness = model.spring_stiffness
            springs.damping = model.spring_damping
            elements.springs, elements.spring_adj = springs, adjacency("springs")
        if self.flags.triangles:
            tris = TriangleData()
            tris.indices = model.tri_indices
            tris.Dm_inv = model.tri_poses
            tris.area = model.tri_areas
            tris.materials = model.tri_materials
            elements.triangles, elements.triangle_adj = tris, adjacency("triangles")
        if self.flags.bending:
            bend = BendingData()
            bend.indices = model.edge_indices
            bend.rest_angle = model.edge_rest_angle
            bend.rest_length = model.edge_rest_length
            bend.properties = model.edge_bending_properties
            elements.bending, elements.bending_adj = bend, adjacency("bending")
        if self.flags.tets:
            tets = TetData()
            tets.indices = model.tet_indices
            tets.Dm_inv = model.tet_poses
            volume = tet_rest_volumes(model.tet_poses.numpy()).astype(np.float32)
            tets.rest_volume = wp.array(volume, dtype=float, device=device)
            tets.materials = model.tet_materials
            elements.tets, elements.tet_adj = tets, adjacency("tets")
        return elements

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

        Launches only (no host reads or allocations), so a step can be captured in a CUDA graph.
        One exception: with rigid bodies, the body-contact buffers are sized from
        ``model.rigid_contact_max``, which a ``CollisionPipeline`` built on the model before the
        solver publishes; otherwise the first step with contacts allocates them, so run one step
        before capturing.
        """
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        contacts = owned_pipeline_contacts(self, state_in, contacts, dt)
        if observables is not None:
            raise ValueError("newton_vbd.SolverVBD supports no solver observables yet; pass observables=None")
        rigid, particles = self.rigid, self.model.particle_count > 0
        if rigid is not None:
            rigid.initialize(state_in, state_out, contacts, dt)
        if particles:
            self._predict_and_initialize(state_in, state_out, dt)
            self._contacts.begin_step(contacts, state_in, state_out.particle_q, dt)
            self._record_convergence(0, state_in, state_out, dt)
        for n in range(self.config.iterations):
            if particles:
                self._contacts.redetect(n, state_in, state_out.particle_q)
                if self._coupling is not None:
                    self._coupling.follow_bodies(state_out, dt)
                for color_vertices in self._color_groups:
                    self._solve_color(color_vertices, state_in, state_out, dt)
                if self._omegas is not None:
                    self._accelerate(n, state_out)
            if rigid is not None:
                if self._coupling is not None:
                    self._coupling.push_to_bodies(state_in, state_out, dt)
                rigid.iterate(state_in, state_out, contacts, dt)
            if particles:
                self._record_convergence(n + 1, state_in, state_out, dt)
        if particles:
            self._finalize_velocities(state_in, state_out, dt)
        if rigid is not None:
            rigid.finalize(state_in, state_out, dt)

    def _predict_and_initialize(self, state_in: State, state_out: State, dt: float) -> None:
        model = self.model
        wp.launch(
            predict_and_initialize,
            dim=model.particle_count,
            inputs=[
                model.particle_mass,
                model.particle_flags,
                model.particle_world,
                model.gravity,
                state_in.particle_q,
                state_in.particle_qd,
                state_in.particle_f,
                self._history_valid,
                dt,
                self._init_mode,
            ],
            outputs=[self._inertia_target, state_out.particle_q, self._v_history],
            device=self.device,
        )
        if self._omegas:  # empty with iterations=0: nothing to accelerate
            wp.copy(self._x_cheb1, state_out.particle_q)
            wp.copy(self._x_cheb2, state_out.particle_q)

    def _solve_color(self, color_vertices: wp.array, state_in: State, state_out: State, dt: float) -> None:
        model = self.model
        wp.launch(
            self._block_solve,
            dim=color_vertices.shape[0],
            inputs=[
                color_vertices,
                model.particle_mass,
                model.particle_flags,
                self._elements,
                self._contacts.data,
                self._inertia_target,
                state_in.particle_q,
                dt,
                self.config.det_epsilon,
                self.config.line_search_steps,
            ],
            outputs=[state_out.particle_q],
            device=self.device,
        )

    def _accelerate(self, n: int, state_out: State) -> None:
        wp.launch(
            chebyshev_update,
            dim=self.model.particle_count,
            inputs=[
                self.model.particle_mass,
                self.model.particle_flags,
                self._omegas[n],
                self._contacts.vertex_contacts,
            ],
            outputs=[state_out.particle_q, self._x_cheb1, self._x_cheb2],
            device=self.device,
        )

    def _finalize_velocities(self, state_in: State, state_out: State, dt: float) -> None:
        wp.launch(
            finalize_velocity,
            dim=self.model.particle_count,
            inputs=[state_in.particle_q, dt],
            outputs=[state_out.particle_q, state_out.particle_qd, self._history_valid],
            device=self.device,
        )

    # ---------------------------------------------------------------- contacts

    def contact_overflow(self, reset: bool = False) -> dict[str, int]:
        """Contacts dropped for lack of buffer space since construction (or the last reset), by kind.

        Kinds: ``particle_shape`` (``VBDConfig.shape_contact_capacity`` per particle),
        ``newton_soft_contact_max`` (dropped by Newton's pipeline), and for self-contact
        ``vertex_triangle``, ``edge_edge`` (``self_contact_capacity`` per vertex / edge),
        ``triangle_corner``, ``edge_endpoint`` (``self_contact_corner_capacity`` per vertex).
        Warns when any is nonzero.
        ``step()`` never reads the device, so this is where overflow surfaces; it synchronizes.
        """
        counts = self._contacts.overflow()
        if reset:
            self._contacts.reset_overflow()
        return counts

    # ---------------------------------------------------------------- convergence

    def _record_convergence(self, row: int, state_in: State, state_out: State, dt: float) -> None:
        if self._record is None:
            return
        if row == 0:
            self._record.zero_()
        model, x, x_prev = self.model, state_out.particle_q, state_in.particle_q
        for kind, present in self.flags._asdict().items():
            if present:
                data = getattr(self._elements, kind)
                wp.launch(
                    ELEMENT_ENERGY_KERNELS[kind],
                    dim=data.indices.shape[0],
                    inputs=[data, x, x_prev, dt, row],
                    outputs=[self._record],
                    device=self.device,
                )
        wp.launch(
            self._residual_kernel,
            dim=model.particle_count,
            inputs=[model.particle_mass, model.particle_flags, self._elements, self._inertia_target, x, x_prev, dt, row],
            outputs=[self._record],
            device=self.device,
        )

    def convergence(self) -> np.ndarray:
        """The last step's record, shape (iterations + 1, 2): columns G(x) [J] and ‖∇G(x)‖ [N].

        Row 0 is the initial guess, row n the iterate after n iterations (after acceleration).
        Requires ``VBDConfig(track_convergence=True)``; reading it synchronizes with the device.
        """
        if self._record is None:
            raise RuntimeError("convergence() needs SolverVBD(..., track_convergence=True)")
        record = self._record.numpy().copy()
        record[:, RESIDUAL_SQ] = np.sqrt(record[:, RESIDUAL_SQ])
        return record

    # ---------------------------------------------------------------- reset

    def reset(self, state: State, world_mask: wp.array | None = None, flags: StateFlags | int | None = None) -> None:
        """Forget the adaptive guess's velocity history and restore particle and body state, per world.

        ``flags`` (default: all) selects ``PARTICLE_Q`` / ``PARTICLE_QD`` / ``BODY_Q`` / ``BODY_QD``
        to copy from the model's ``particle_q`` / ``particle_qd`` / ``body_q`` / ``body_qd`` into
        ``state``; ``world_mask`` (bool, shape ``world_count + 1``, the last entry for global
        entities) selects worlds, ``None`` all. Graph-capturable.
        """
        world_mask = self._normalize_reset_world_mask(world_mask)
        flags = int(StateFlags.ALL if flags is None else flags)
        if self.rigid is not None:
            self.rigid.reset_history(world_mask, state, bool(flags & StateFlags.BODY_Q), bool(flags & StateFlags.BODY_QD))
        if self.model.particle_count == 0:
            return
        copy_q = bool(flags & StateFlags.PARTICLE_Q) and state.particle_q is not None
        copy_qd = bool(flags & StateFlags.PARTICLE_QD) and state.particle_qd is not None
        wp.launch(
            reset_particles,
            dim=self.model.particle_count,
            inputs=[
                self.model.particle_world,
                self.model.particle_q,
                self.model.particle_qd,
                world_mask,
                int(self.model.world_count),
                int(copy_q),
                int(copy_qd),
            ],
            outputs=[state.particle_q, state.particle_qd, self._history_valid],
            device=self.device,
        )

    # ---------------------------------------------------------------- tearing

    tearing: Tearing | None = None
    """The solver's :class:`newton_vbd.tearing.Tearing` after its first :meth:`tear` call."""

    def tear(self, triangles=None, *, tets=None, springs=None, state: State | None = None, max_stretch: float | None = None) -> None:
        """Remove force elements at run time (paper Sec. 3.9); the coloring stays valid, no recoloring.

        Removes the listed elements (indices into the model's ``tri_*``, ``tet_*``, ``spring_*``
        arrays) and, given ``state`` and ``max_stretch``, every triangle whose largest principal
        stretch in ``state`` exceeds ``max_stretch``; bending rows across a removed triangle go
        too. The first call copies the material arrays the solver reads, and later calls tear
        the copies: the model is never modified. After the first call it only launches kernels,
        so call ``tear()`` once before capturing a graph that tears. See :mod:`newton_vbd.tearing`.
        """
        if self.tearing is None:
            self.tearing = Tearing(self.model, copy=True)
            elements, owned = self._elements, self.tearing
            if self.flags.triangles:
                elements.triangles.materials = owned.tri_materials
            if self.flags.bending:
                elements.bending.properties = owned.edge_bending_properties
            if self.flags.tets:
                elements.tets.materials = owned.tet_materials
            if self.flags.springs:
                elements.springs.stiffness = owned.spring_stiffness
                elements.springs.damping = owned.spring_damping
        self.tearing.remove(triangles=triangles, tets=tets, springs=springs)
        if state is not None or max_stretch is not None:
            if state is None or max_stretch is None:
                raise ValueError("tearing by stretch needs both state= and max_stretch=")
            self.tearing.remove_stretched(state, max_stretch)

    # ---------------------------------------------------------------- Newton SolverVBD API

    supports_collision_pipeline = True
    """``SolverVBD(model, collision_pipeline=...)`` detects into :attr:`contacts` before each step."""

    def rebuild_bvh(self, state: State) -> None:
        """Rebuild the self-contact BVHs from ``state.particle_q`` (Newton's ``SolverVBD.rebuild_bvh``).

        Detection refits them every time; a rebuild restores their quality after large deformation.
        Does nothing without self-contact.
        """
        if self._contacts.surface is not None:
            self._contacts.surface.rebuild_bvh(state.particle_q)

    def set_rigid_history_update(self, update: bool) -> None:
        """Accepted for Newton's ``SolverVBD.set_rigid_history_update``; nothing to do here.

        Newton caches per-body contact lists and multipliers between collision passes and this
        says whether the next step rebuilds them. newton_vbd keeps no such state: every step reads
        the ``Contacts`` it is given, which is what reusing them amounts to when they were not
        collided again.
        """
