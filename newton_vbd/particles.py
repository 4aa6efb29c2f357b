"""The particle half of a VBD step: deformables, their contacts, and the per-color block solve.

:class:`ParticleSystem` has the phases of :class:`newton_vbd.rigid.system.RigidSystem`, so
``SolverVBD.step`` is the two systems and their coupling (paper Algorithm 1):

    initialize   inertial target y and initial guess (Sec. 3.7), step-start collisions (line 2)
    iterate      (collide every collision_interval, line 5) → each color: block solve (lines 7–11)
                 → (coarse levels, newton_vbd.coarse) → Chebyshev (Sec. 3.8) → convergence record
    finalize     velocities v = (x − xᵗ)/h

Construction does the host work once: validation, coloring, element upload (one entry of
:data:`newton_vbd.energies.KINDS` at a time), contact buffers and the kernels specialized for
the element and contact kinds the model has. The phases only launch kernels (graph-capturable).
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp
from newton import Model, State, StateFlags

from . import coloring
from .coarse import CoarseSpace
from .config import BRANCH_FREE_AUTO_VERTICES_PER_SM, VBDConfig
from .contacts import ContactStage
from .convergence import (
    COLUMNS,
    ELEMENT_ENERGY_KERNELS,
    ENERGY,
    MEASURE_LOSS,
    MEASURE_RESIDUAL,
    RESIDUAL_SQ,
    attachment_energies,
    check_tolerance,
    ee_contact_energies,
    make_residual_kernel,
    shape_contact_energies,
    vt_contact_energies,
)
from .energies import KINDS, PACK_RECORDS, reads_records
from .integrate import (
    INIT_MODE,
    chebyshev_update,
    chebyshev_weights,
    finalize_velocity,
    predict_and_initialize,
    reset_particles,
)
from .particle_solve import (
    block_unroll,
    make_block_solve_kernel,
    make_lane_block_solve_kernel,
    record_layouts,
    scene_kinds,
)
from .topology import (
    ElementTopology,
    active_elements,
    build_adjacency,
    build_sliced_adjacency,
    by_degree,
    validate_model,
)
from .truncation import SelfContactTruncation
from .types import SLICE_WIDTH, Adjacency, ElementFlags, Elements, SweepStage

_SOFT_COUPLINGS = ("springs", "bending")  # what ModelBuilder.color() leaves out by default


def lane_crossover(flags: ElementFlags, config: VBDConfig) -> int:
    """Vertices per SM up to which a color takes the lanes: ``VBDConfig.lane_vertices_per_sm``'s entry
    for the first kind the scene has, else its last."""
    present = flags._asdict()
    return next((v for kind, v in config.lane_vertices_per_sm if present[kind]), config.lane_vertices_per_sm[-1][1])


def branch_free_colors(color_sizes: list[int], one_thread: list[bool], sm_count: int) -> list[bool]:
    """``VBDConfig.branch_free="auto"``: which colors take the branch-free cloth kinds, the one-thread colors
    (``one_thread``: not lanes, not split) of at most ``BRANCH_FREE_AUTO_VERTICES_PER_SM`` × ``sm_count``
    vertices: one wave of the branch-free kernel."""
    limit = BRANCH_FREE_AUTO_VERTICES_PER_SM * sm_count
    return [alone and n <= limit for n, alone in zip(color_sizes, one_thread, strict=True)]


class ParticleSystem:
    """Particles of ``model`` with their force elements and contacts, as one VBD system.

    Raises:
        ValueError: bad model content (see :func:`newton_vbd.topology.validate_model`) or an
            invalid coloring.
    """

    def __init__(self, model: Model, config: VBDConfig):
        self.model, self.config, self.device = model, config, model.device
        self.topology = ElementTopology.from_model(model)
        validate_model(model, self.topology)
        # Kinds and elements are fixed here: "model only what a scene requires".
        self.active = active_elements(model, self.topology)
        present = {kind: bool(mask.any()) for kind, mask in self.active.items()}
        self.flags = ElementFlags(**present, membrane=config.membrane if present["triangles"] else "")
        self.color_groups, self.coloring = self._resolve_coloring()
        # VBDConfig.spring_layout / tet_layout: the kinds the one-thread block solve reads from packed records
        self.records = record_layouts(self.flags, config.spring_layout, config.tet_layout, config.branch_free)
        if config.adjacency_layout.endswith("_sorted"):  # each color's vertices by degree, most first
            self.color_groups = self._device_groups(by_degree(self.color_groups, self.topology, self.active))
        # The sweeps' stage (newton_vbd.types.SweepStage) holds the elements; assigning a nested struct
        # copies it, so self.elements is rebound to the copy: what is set on it later (tear()'s owned
        # materials) is what the sweeps read.
        self._stage = SweepStage()
        self._stage.elements = self._upload_elements()
        self.elements = self._stage.elements
        self.contacts = ContactStage(model, self.topology, config, self.device, self.color_groups)
        self.contact_flags = self.contacts.flags
        # With tolerance_residual="sweep" the block solve sums the residual (newton_vbd.convergence).
        self._sweep_residual = config.tolerance is not None and config.tolerance_residual == "sweep"
        self.block_solve = self._make_block_solve(self.records)
        self.lane_block_solve = make_lane_block_solve_kernel(
            self.flags, self.contact_flags, self._sweep_residual, config.lane_gather
        )
        self.color_lanes = [self._lanes(int(g.shape[0])) for g in self.color_groups]
        # VBDConfig.block_split: the one-thread-per-vertex colors in two passes (newton_vbd.split_solve).
        self.split = None
        if config.block_split == "always" or (config.block_split in (True, "auto") and self.device.is_cuda):
            from .split_solve import SplitSolve, auto_split_colors

            # Only the one-thread colors (the lanes' colors get no slots); "auto": of those, the membrane
            # cloth's colors of the measured range only.
            split_colors = [lanes == 1 for lanes in self.color_lanes]
            if config.block_split == "auto":
                sizes = [int(g.shape[0]) for g in self.color_groups]
                auto = auto_split_colors(self.flags, sizes, self.device.sm_count)
                split_colors = [a and b for a, b in zip(auto, split_colors, strict=True)]
            if any(split_colors):
                self.split = SplitSolve.of(self, split_colors=split_colors)
        # VBDConfig.branch_free="auto": the cloth kinds branch-free too on the one-thread colors of one wave
        self.color_branch_free, self.block_solve_branch_free = self._branch_free_colors()
        # Kinds with step-start quantities of their own (aero's D from xᵗ, vᵗ), computed before the sweeps.
        self._step_start_kinds = [kind for kind in scene_kinds(self.flags) if kind.begin_step is not None]
        self.coarse = (
            CoarseSpace(model, self.topology, self.active, self.flags, config, self.device)
            if config.coarse_levels
            else None
        )
        self.multilevel = None
        if config.multilevel:
            from .multilevel import Multilevel  # warp.sparse and its kernels only where asked for

            if not (self.flags.tets or self.flags.springs or self.flags.triangles or self.flags.bending):
                raise ValueError(
                    "VBDConfig.multilevel coarsens tets, springs, triangles and bending; this model has none "
                    "(leave multilevel off)"
                )
            self.multilevel = Multilevel(model, self.topology, self.active, self.flags, self.device)
        self._multilevel_active = {kind: mask.copy() for kind, mask in self.active.items()}
        self._stepped = False  # set by the first initialize (a direct or a captured step)
        self._init_mode = INIT_MODE[config.initialization]
        self._omegas = (
            chebyshev_weights(config.chebyshev_rho, config.iterations) if config.chebyshev_rho is not None else None
        )

        n, device = model.particle_count, self.device
        # y itself (xᵗ + (y − xᵗ) rounded once) only for the convergence record's residual; the sweeps read y − xᵗ.
        recorded = config.track_convergence or config.tolerance is not None
        self._inertia_target = wp.zeros(n if recorded else 0, dtype=wp.vec3, device=device)
        self._target_d = wp.zeros(n, dtype=wp.vec3, device=device)  # y − xᵗ
        self._d = wp.zeros(n, dtype=wp.vec3, device=device)  # the iterate's displacement x − xᵗ
        self._v_history = wp.zeros(n, dtype=wp.vec3, device=device)
        self._history_valid = wp.zeros(n, dtype=wp.int32, device=device)
        self._d_cheb1 = wp.zeros(n, dtype=wp.vec3, device=device) if self._omegas else None
        self._d_cheb2 = wp.zeros(n, dtype=wp.vec3, device=device) if self._omegas else None
        self.record = None
        self.tolerance = config.tolerance
        self._measure = MEASURE_LOSS if config.tolerance_measure == "loss" else MEASURE_RESIDUAL
        # G is needed for the record and the loss measure; the residual measure needs ‖∇G‖ only.
        self._record_energy = config.track_convergence or self._measure == MEASURE_LOSS
        if recorded:
            self.record = wp.zeros((config.iterations + 1, COLUMNS), dtype=wp.float64, device=device)
            self._residual_kernel = make_residual_kernel(self.flags, self.contact_flags)
        self._no_record = wp.zeros((0, COLUMNS), dtype=wp.float64, device=device)
        # The multilevel cycle's second sweep sums its residual here (the record's row is the first's).
        self._scratch_record = wp.zeros_like(self.record) if self.multilevel and self._sweep_residual else None
        # With a tolerance: 1 while the (sub)step iterates (the condition of each iteration's
        # conditional launch), and the iterations it took.
        self.iterating = wp.ones(1, dtype=wp.int32, device=device)
        self.used = wp.zeros(1, dtype=wp.int32, device=device)
        # Newton's penetration-free self-contact bound (opt-in, newton_vbd.truncation).
        surface = self.contacts.surface
        self.truncation = (
            SelfContactTruncation(surface, config.dat_relaxation, config.self_contact_margin, n, device)
            if surface is not None and config.self_contact_dat
            else None
        )
        self._sweep_vertices = self._one_launch_sweep()  # the CPU's sweep in one launch
        self._fill_stage()

    # ---------------------------------------------------------------- setup

    def _resolve_coloring(self) -> tuple[list[wp.array], coloring.ColoringReport]:
        """The color groups to sweep: the model's if valid, else ours (see ``VBDConfig.coloring``)."""
        # Only elements that carry energy couple vertices (e.g. add_soft_grid's zero-stiffness
        # surface bending rows, which ModelBuilder.color() rightly ignores, do not).
        model, topo, mode = self.model, self.topology.restricted(self.active), self.config.coloring
        groups = [g.numpy() for g in model.particle_color_groups]
        if mode != "recolor" and groups:
            colors = coloring.groups_to_colors(groups, topo.num_vertices)
            conflicts = coloring.find_conflicts(colors, topo)
            if not conflicts:
                return self._device_groups(coloring.colors_to_groups(colors)), coloring.ColoringReport.from_colors(
                    colors
                )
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
        colors = coloring.fewest_colors(topo.num_vertices, coloring.graph_edges(topo))
        return self._device_groups(coloring.colors_to_groups(colors)), coloring.ColoringReport.from_colors(colors)

    def _device_groups(self, groups: list[np.ndarray]) -> list[wp.array]:
        """The colors' vertex lists on the device: slices of one array, the colors one after another
        (:attr:`_groups_storage`, which :meth:`_sweep` launches over in one go on the CPU)."""
        groups = [g.astype(np.int32) for g in groups if len(g)]
        if not groups:
            self._groups_storage = None
            return []
        self._groups_storage = wp.array(np.concatenate(groups), dtype=wp.int32, device=self.device)
        ends = np.cumsum([len(g) for g in groups]).tolist()
        return [self._groups_storage[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]

    def _fill_stage(self) -> None:
        """The sweeps' arrays that live as long as the solver (the states come in :meth:`stage`)."""
        stage = self._stage
        stage.in_contact = self.contacts.vertex_contacts
        stage.target_displacement = self._target_d
        stage.d = self._d
        stage.det_epsilon = self.config.det_epsilon
        stage.line_search_steps = self.config.line_search_steps
        self._stage_dt = None

    def stage(self, state_in: State, state_out: State, dt: float) -> SweepStage:
        """The sweeps' stage for a (sub)step from ``state_in`` into ``state_out`` of ``dt``: the one struct
        built at construction, its states, step and the model's mass and flags set where they changed
        (host only, no allocation: capturable)."""
        stage, model = self._stage, self.model
        if stage.x_prev is not state_in.particle_q:
            stage.x_prev = state_in.particle_q
        if stage.x is not state_out.particle_q:
            stage.x = state_out.particle_q
        if stage.mass is not model.particle_mass:
            stage.mass = model.particle_mass
        if stage.particle_flags is not model.particle_flags:
            stage.particle_flags = model.particle_flags
        if self._stage_dt != dt:
            stage.dt, self._stage_dt = dt, dt
        return stage

    def _upload_elements(self) -> Elements:
        """Views of the model's element arrays plus our CSR adjacency, as one kernel struct."""
        elements = Elements()
        for kind in KINDS:
            if not getattr(self.flags, kind.name):
                continue
            csr = build_adjacency(self.topology.num_vertices, self.topology.elements(kind.name), self.active[kind.name])
            adj = Adjacency()
            adj.offsets = wp.array(csr.offsets, dtype=wp.int32, device=self.device)
            adj.entries = wp.array(csr.entries, dtype=wp.int32, device=self.device)
            if self.config.adjacency_layout.startswith("sliced"):  # VBDConfig.adjacency_layout, for the block solve
                sliced = build_sliced_adjacency(csr, [g.numpy() for g in self.color_groups], SLICE_WIDTH)
                adj.sliced_begin = wp.array(sliced.begin, dtype=wp.int32, device=self.device)
                adj.sliced_end = wp.array(sliced.end, dtype=wp.int32, device=self.device)
                adj.sliced_entries = wp.array(sliced.entries, dtype=wp.int32, device=self.device)
            data = kind.upload(self.model, self.device)
            if reads_records(dict(self.records).get(kind.name, "arrays")):  # spring_layout / tet_layout: an extra copy
                PACK_RECORDS[kind.name](data, self.device)
            setattr(elements, kind.name, data)
            setattr(elements, f"{kind.name}_adj", adj)
        return elements

    def repack_records(self) -> None:
        """The packed records (``VBDConfig.spring_layout`` / ``tet_layout``) again from the arrays the
        other paths read (after a tear or a model edit of their materials); a launch a kind, no
        allocation (capturable). Nothing without records."""
        for name, layout in self.records:
            if reads_records(layout):
                PACK_RECORDS[name](getattr(self.elements, name), self.device)

    def reaggregate(self, torn: dict[str, np.ndarray]) -> bool:
        """Before the first step (host work): the multilevel hierarchy built again without the ``torn``
        element rows (per kind), so no aggregate spans a tear (``SolverVBD.tear``); afterwards, or when
        nothing would be left to aggregate, the hierarchy is kept (a torn element carries no energy in
        it either). Returns whether it was rebuilt."""
        if self.multilevel is None or self._stepped:
            return False
        from .multilevel import Multilevel

        active = {kind: mask.copy() for kind, mask in self._multilevel_active.items()}
        for kind, rows in torn.items():
            active[kind][np.asarray(rows, dtype=np.int64)] = False
        if "triangles" in torn:  # their wind and the hinges across them go too (as tearing.py tears them)
            if active["aero"].shape == active["triangles"].shape:
                active["aero"] &= active["triangles"]
            if active["bending"].size:
                from .tearing import bending_triangles

                sides = bending_triangles(self.topology)
                gone = ((sides >= 0) & ~active["triangles"][np.maximum(sides, 0)]).any(axis=1)
                active["bending"] &= ~gone
        try:
            multilevel = Multilevel(self.model, self.topology, active, self.flags, self.device)
        except ValueError:  # every free vertex torn loose: nothing to aggregate
            return False
        self.multilevel, self._multilevel_active = multilevel, active
        return True

    # ---------------------------------------------------------------- phases

    def initialize(self, state_in: State, state_out: State, contacts, dt: float) -> None:
        """Inertial target and initial guess into ``state_out.particle_q``; step-start contacts and
        the step-start quantities of kinds that have them (aero's D)."""
        self._stepped = True
        self.predict_and_initialize(state_in, state_out, dt)
        for kind in self._step_start_kinds:
            kind.begin_step(getattr(self.elements, kind.name), state_in.particle_q, state_in.particle_qd, self.device)
        external = self.config.external_rigid_bodies and self.model.body_count
        self.contacts.begin_step(contacts, state_in, state_out.particle_q, dt, state_out.body_q if external else None)
        if self.truncation is not None:  # against xᵗ, then the sweeps against x⁽⁰⁾ (newton_vbd.truncation)
            self.truncation.apply(state_in.particle_q, state_out.particle_q, self._d)
            self.truncation.rebase(state_out.particle_q, self._d)
        if self.tolerance is not None:
            self.iterating.fill_(1)
            self.used.zero_()
        self.record_convergence(0, state_in, state_out, dt)

    def iterate(self, n: int, state_in: State, state_out: State, dt: float) -> None:
        """Iteration ``n``: (re-detect self-contact), one sweep over the colors, (Chebyshev), (record),
        (with a tolerance: clear :attr:`active` once the record says the step is solved)."""
        self.contacts.redetect(n, state_in, state_out.particle_q)
        if self.multilevel is not None and n == 0:  # the initial guess's smooth error before any sweep
            self.multilevel.correct(self, state_in, state_out, dt, n)  # (the bunny: RESULTS.md, issue 30)
            self._truncate(state_in, state_out)  # a correction is bounded as a color's update is
        self._sweep(state_in, state_out, dt, row=n + 1)
        if self.multilevel is not None:  # a cycle: sweep (above), coarse correction, sweep
            self.multilevel.correct(self, state_in, state_out, dt, n)
            self._truncate(state_in, state_out)
            self._sweep(state_in, state_out, dt, row=n + 1, residual=False)
        if self.coarse is not None and (n + 1) % self.config.coarse_interval == 0:
            self.coarse.sweep(self, state_in, state_out, dt)
        if self._omegas is not None:
            self._accelerate(n, state_in, state_out)
        if self.coarse is not None or self._omegas is not None:
            self._truncate(state_in, state_out)
        if not self._sweep_residual:  # else the sweep has summed row n + 1 (the iterate it started from)
            self.record_convergence(n + 1, state_in, state_out, dt)
        if self.tolerance is not None:
            wp.launch(
                check_tolerance,
                dim=1,
                inputs=[self.record, n + 1, float(self.tolerance), self._measure],
                outputs=[self.iterating, self.used],
                device=self.device,
            )

    def finalize(self, state_in: State, state_out: State, dt: float) -> None:
        """Velocities v = (x − xᵗ)/h = d/h into ``state_out.particle_qd``."""
        wp.launch(
            finalize_velocity,
            dim=self.model.particle_count,
            inputs=[self._d, dt],
            outputs=[state_out.particle_qd, self._history_valid],
            device=self.device,
        )

    # ---------------------------------------------------------------- kernels of a phase

    def _truncate(self, state_in: State, state_out: State) -> None:
        if self.truncation is not None:
            self.truncation.apply_since_rebase(state_in.particle_q, state_out.particle_q, self._d)

    def predict_and_initialize(self, state_in: State, state_out: State, dt: float) -> None:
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
            outputs=[self._inertia_target, self._target_d, state_out.particle_q, self._d, self._v_history],
            device=self.device,
        )
        if self._omegas:  # empty with iterations=0: nothing to accelerate
            wp.copy(self._d_cheb1, self._d)
            wp.copy(self._d_cheb2, self._d)

    def _branch_free_colors(
        self, is_cuda: bool | None = None, sm_count: int | None = None
    ) -> tuple[list[bool], object]:
        """``VBDConfig.branch_free="auto"``'s colors that take the cloth kinds branch-free (one-thread colors
        not split, of at most ``BRANCH_FREE_AUTO_VERTICES_PER_SM`` a CUDA SM) and their kernel (None: none);
        ``is_cuda`` / ``sm_count``: the device's unless given (a CPU test of the CUDA choice)."""
        colors, cfg = [False] * len(self.color_groups), self.config
        is_cuda = self.device.is_cuda if is_cuda is None else is_cuda
        if cfg.branch_free != "auto" or not is_cuda:
            return colors, None
        records = record_layouts(self.flags, cfg.spring_layout, cfg.tet_layout, True)
        if records == self.records:  # no cloth kind with a branch-free walk (tets only, StVK triangles)
            return colors, None
        sizes = [int(g.shape[0]) for g in self.color_groups]
        solved_alone = [
            lanes == 1 and not (self.split is not None and self.split.covers(c))
            for c, lanes in enumerate(self.color_lanes)
        ]
        colors = branch_free_colors(sizes, solved_alone, self.device.sm_count if sm_count is None else sm_count)
        if not any(colors):
            return colors, None
        return colors, self._make_block_solve(records)

    def _make_block_solve(self, records: tuple):
        """The one-thread-per-vertex block-solve kernel of this system's config for the layouts ``records``."""
        cfg = self.config
        return make_block_solve_kernel(
            self.flags,
            cfg.line_search,
            self.contact_flags,
            self._sweep_residual,
            block_unroll(cfg.block_unroll, scene_kinds(self.flags, records)),
            cfg.block_prefetch,
            cfg.adjacency_layout.removesuffix("_sorted"),
            records,
        )

    def _lanes(self, color_size: int) -> int:
        """Lanes per vertex for a color of ``color_size`` vertices: 1 = the one-thread-per-vertex kernel.
        Lanes while the color holds at most the scene's crossover vertices per SM of the device
        (``VBDConfig.lane_vertices_per_sm``: the entry of the first kind the scene has, else the last)."""
        cfg = self.config
        if not self.device.is_cuda or cfg.line_search or cfg.block_lanes < 2:
            return 1
        return cfg.block_lanes if color_size <= lane_crossover(self.flags, cfg) * self.device.sm_count else 1

    def _sweep(self, state_in: State, state_out: State, dt: float, row: int, residual: bool = True) -> None:
        """One Gauss–Seidel sweep: every color in order, each followed by the self-contact truncation. On the
        CPU without the truncation, the split or a second kernel: one launch over the colors' vertices one
        after another (:attr:`_sweep_vertices`), whose serial threads run in that order, so the same
        updates in the same order as a launch per color, bitwise, in one launch instead of one a color."""
        if self._sweep_vertices is not None:
            stage, record = self.stage(state_in, state_out, dt), self._sweep_record(residual)
            self._launch_block_solve(self.block_solve, self._sweep_vertices, stage, row, record)
            return
        for color in range(len(self.color_groups)):
            self._solve_color(color, state_in, state_out, dt, row=row, residual=residual)
            self._truncate(state_in, state_out)

    def _one_launch_sweep(self) -> wp.array | None:
        """The colors' vertices one after another, for :meth:`_sweep`'s single CPU launch (None on CUDA, with
        the self-contact truncation, the split or the branch-free colors' kernel: a launch per color)."""
        if self.device.is_cuda or self.truncation is not None or self.split is not None or any(self.color_branch_free):
            return None
        return self._groups_storage  # the colors' slices, in order (None: no color)

    def _solve_color(
        self, color: int, state_in: State, state_out: State, dt: float, row: int = 0, residual: bool = True
    ) -> None:
        """Block solve of one color; with ``tolerance_residual="sweep"`` its residual goes to record ``row``
        (``residual=False``: to a scratch record, for a second sweep of one iteration)."""
        color_vertices, lanes = self.color_groups[color], self.color_lanes[color]
        stage, record = self.stage(state_in, state_out, dt), self._sweep_record(residual)
        if lanes == 1 and self.split is not None and self.split.covers(color):  # VBDConfig.block_split
            self.split.solve(color, color_vertices, stage, self.contacts.data, row, record)
            return
        if lanes > 1:
            kernel = self.lane_block_solve
        else:
            kernel = self.block_solve_branch_free if self.color_branch_free[color] else self.block_solve
        self._launch_block_solve(kernel, color_vertices, stage, row, record, lanes)

    def _launch_block_solve(
        self, kernel, vertices: wp.array, stage: SweepStage, row: int, record: wp.array, lanes: int = 1
    ) -> None:
        """``kernel`` (a block solve: one thread, or ``lanes`` a vertex) over ``vertices``."""
        args = dict(inputs=[vertices, stage, self.contacts.data, row], outputs=[record], device=self.device)
        if lanes > 1:
            wp.launch_tiled(kernel, dim=[vertices.shape[0]], block_dim=lanes, **args)
        else:
            wp.launch(kernel, dim=vertices.shape[0], **args)

    def _sweep_record(self, residual: bool) -> wp.array:
        if not self._sweep_residual:
            return self._no_record
        return self.record if residual else self._scratch_record

    def _accelerate(self, n: int, state_in: State, state_out: State) -> None:
        wp.launch(
            chebyshev_update,
            dim=self.model.particle_count,
            inputs=[
                self.model.particle_mass,
                self.model.particle_flags,
                self._omegas[n],
                self.contacts.vertex_contacts,
                state_in.particle_q,
            ],
            outputs=[state_out.particle_q, self._d, self._d_cheb1, self._d_cheb2],
            device=self.device,
        )

    # ---------------------------------------------------------------- convergence

    def record_convergence(self, row: int, state_in: State, state_out: State, dt: float) -> None:
        if self.record is None:
            return
        if row == 0:
            self.record.zero_()
        model, x, x_prev = self.model, state_out.particle_q, state_in.particle_q
        if self._record_energy:
            for kind in scene_kinds(self.flags):
                data = getattr(self.elements, kind.name)
                wp.launch(
                    ELEMENT_ENERGY_KERNELS[kind.key],
                    dim=data.indices.shape[0],
                    inputs=[data, x, x_prev, dt, row],
                    outputs=[self.record],
                    device=self.device,
                )
            self._record_contact_energy(row, x, x_prev, dt)
        wp.launch(
            self._residual_kernel,
            dim=model.particle_count,
            inputs=[
                model.particle_mass,
                model.particle_flags,
                self.elements,
                self.contacts.data,
                self._inertia_target,
                x,
                x_prev,
                dt,
                row,
            ],
            outputs=[self.record],
            device=self.device,
        )

    def _record_contact_energy(self, row: int, x: wp.array, x_prev: wp.array, dt: float) -> None:
        data, flags = self.contacts.data, self.contact_flags
        launches = []
        if flags.shapes:
            launches.append((shape_contact_energies, data.shapes.point.shape[0]))
        if flags.self_contact:
            launches.append((vt_contact_energies, data.surface.vt_triangle.shape[0]))
            launches.append((ee_contact_energies, data.surface.ee_edge.shape[0]))
        if flags.attachments:
            launches.append((attachment_energies, data.attachments.particle.shape[0]))
        for kernel, dim in launches:
            wp.launch(kernel, dim=dim, inputs=[data, x, x_prev, dt, row], outputs=[self.record], device=self.device)

    def convergence(self) -> np.ndarray:
        """The last (sub)step's record, shape (iterations used + 1, 2): columns G(x) [J] and ‖∇G(x)‖ [N].

        Row 0 is the initial guess, row n the iterate after n iterations (after acceleration);
        without a tolerance every step uses ``iterations``. Requires
        ``VBDConfig(track_convergence=True)``; reading it synchronizes with the device.
        """
        if self.record is None or not self.config.track_convergence:
            raise RuntimeError("convergence() needs SolverVBD(..., track_convergence=True)")
        rows = self.config.iterations if self.tolerance is None else int(self.used.numpy()[0])
        record = self.record.numpy()[: rows + 1, [ENERGY, RESIDUAL_SQ]].copy()
        record[:, 1] = np.sqrt(record[:, 1])
        return record

    # ---------------------------------------------------------------- reset

    def reset(self, state: State, world_mask: wp.array | None, flags: int) -> None:
        """Forget the adaptive guess's history and copy the model's particle state, per world."""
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
