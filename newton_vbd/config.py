"""Solver configuration: the one place a default value lives."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

INITIALIZATIONS = ("previous", "inertia", "inertia_acceleration", "adaptive")
"""Initial guesses of the paper (Sec. 3.7), in its order (a)–(d)."""

COLORINGS = ("auto", "model", "recolor")

COARSE_INTERPOLATIONS = ("smoothed", "constant")
"""Interpolations of :attr:`VBDConfig.coarse_interpolation` (see :mod:`newton_vbd.coarse`)."""

MEMBRANE_MODELS = ("neo_hookean", "stvk")
"""Triangle energies of :attr:`VBDConfig.membrane` (:mod:`newton_vbd.energies`)."""

LANE_KINDS = ("tets", "springs", "triangles", "bending")
"""Element kinds ``VBDConfig.lane_vertices_per_sm`` keys its crossovers by."""

BLOCK_PREFETCH = ("off", "L1", "L2")
"""Values of ``VBDConfig.block_prefetch`` (the keys of ``newton_vbd.prefetch.PREFETCH_LEVELS``)."""

ADJACENCY_LAYOUTS = ("csr", "sliced", "csr_sorted", "sliced_sorted")
"""Values of ``VBDConfig.adjacency_layout``."""

TET_LAYOUTS = ("arrays", "packed", "packed_v4")
"""Values of ``VBDConfig.tet_layout``."""

SPRING_LAYOUTS = ("arrays", "packed")
"""Values of ``VBDConfig.spring_layout``."""

TOLERANCE_MEASURES = ("residual", "loss")
"""Convergence measures of :attr:`VBDConfig.tolerance` (see :mod:`newton_vbd.convergence`)."""

TOLERANCE_RESIDUALS = ("iterate", "sweep")
"""Where the residual of :attr:`VBDConfig.tolerance` comes from (:attr:`VBDConfig.tolerance_residual`)."""

MAX_COLOR_BITS = 32
"""Colors a body can take in one step: the per-body "colors in use by neighbours" set is a 32-bit mask."""


BRANCH_FREE_KINDS = ("springs", "triangles", "bending", "tets")
"""The kinds ``VBDConfig.branch_free`` can name (the Neo-Hookean triangles only: the StVK ones branch)."""


BRANCH_FREE_AUTO_VERTICES_PER_SM = 512
"""``VBDConfig.branch_free="auto"``: the largest one-thread color, in vertices per SM of the CUDA device, whose
cloth kinds are walked branch-free: one wave of the branch-free kernel (112 registers on the cloths with
pairs: 2 blocks of 256 threads an SM, against 3 for the branching kernel's 76-79). Measured on an H200
(issue 32, benchmarks/RESULTS.md): the spring cloth's colors of ~200 per SM 2.99 → 2.08 ms a step; the
membrane cloth's of 517 per SM (1.01 waves: a second, nearly empty wave) 2.91 → 3.13."""


def branch_free_kinds(setting: bool | str) -> frozenset[str]:
    """The kinds walked branch-free for ``VBDConfig.branch_free`` on every color: ``True`` every kind of
    :data:`BRANCH_FREE_KINDS`, ``False`` none, ``"auto"`` the tets (the cloth kinds per color, by
    :data:`BRANCH_FREE_AUTO_VERTICES_PER_SM`), a string the kinds it names joined by ``+``
    (``"tets+springs"``); a ValueError naming the field for anything else."""
    if setting is True or setting is False:
        return frozenset(BRANCH_FREE_KINDS if setting else ())
    if setting == "auto":
        return frozenset(("tets",))
    names = setting.split("+") if isinstance(setting, str) else None
    if not names or any(name not in BRANCH_FREE_KINDS for name in names) or len(set(names)) != len(names):
        raise ValueError(
            f'VBDConfig.branch_free must be "auto" (the default), True (every kind), False (none) or kinds '
            f"joined by '+' from {BRANCH_FREE_KINDS} (each once, e.g. \"tets+springs\"), got {setting!r}"
        )
    return frozenset(names)


@dataclass(frozen=True)
class RigidConfig:
    """Stiffnesses and coloring limits of the rigid-body block descent (:mod:`newton_vbd.rigid.system`);
    SI units. Friction uses :attr:`VBDConfig.friction_epsilon`, as for particles.

    Every field is validated on construction; a bad value raises ``ValueError`` naming it.
    """

    joint_linear_stiffness: float = 1.0e8
    """k_lin [N/m] of the joint anchor potential ½ k_lin ‖o_c − o_p‖² (FIXED, BALL, REVOLUTE),
    before the cap of ``joint_stiffness_cap``; 0 switches it off. The default is "rigid": for
    bodies up to ~10⁴ kg at h ≈ 4 ms the cap decides."""

    joint_angular_stiffness: float = 1.0e7
    """k_ang [N·m/rad] of the joint orientation potential, ½ k_ang ‖φ‖² for small relative
    rotations φ (FIXED: all of φ; REVOLUTE: the part of φ off the hinge axis; BALL: none),
    before the cap of ``joint_stiffness_cap``."""

    joint_linear_damping: float = 0.0
    """c_lin [N·s/m] of the joints' linear damper c_lin/(2h) ‖C_lin − C_lin,t‖² on the locked linear
    residual C_lin (the anchor separation off the free axes; C_t at the step start): implicit
    Euler's damper −c_lin Ċ_lin, not capped (Newton's ``rigid_joint_linear_kd``). 0: undamped."""

    joint_angular_damping: float = 0.0
    """c_ang [N·m·s/rad] of the same damper on the locked angular residual (Newton's
    ``rigid_joint_angular_kd``). Neither acts on DISTANCE or ROD joints (ROD: its own material)."""

    joint_stiffness_cap: float = 20.0
    """κ > 0: each step a joint acts with k in series with κ m_eff/h² in every direction,
    K = (I/k + h²/κ · W)⁻¹, W the Delassus operator (inverse effective mass) of its anchors
    (:mod:`newton_vbd.rigid.joints`). Gauss–Seidel over bodies resolves a joint in a few sweeps only
    while k h²/m_eff is O(10); a stiffer joint converges so slowly that a chain of light links
    swings visibly too slowly. A capped joint stretches under a load F by ≈ h²/κ · W F."""

    joint_augmented_lagrangian: bool = True
    """Give every joint multipliers λ (AVBD-style dual ascent: λ ← λ + K (C − αC₀) after each
    sweep, K the capped stiffness; :mod:`newton_vbd.rigid.joints`). The multiplier carries the
    load, so a capped joint holds instead of stretching by h²/κ · W F (five 0.1 kg links under
    10 kg, 60 Hz, 10 iterations, 2 s: 0.08 mm instead of 33 mm; Newton's SolverVBD 1.5 mm). The
    default: it holds loaded joints 90× tighter at the same cost, and pendulum periods are
    unchanged. False: pure penalty (primal VBD), which stretches a loaded joint by h²/κ · W F."""

    joint_multiplier_warm_start: float = 1.0
    """Share of last step's λ a joint starts the step with (0 … 1); with
    ``joint_augmented_lagrangian`` only. 1 keeps the load a joint carries from step to step (a
    hanging chain: 0.08 mm anchor separation after 2 s at 1, 0.84 mm at 0.95)."""

    joint_penalty_growth_linear: float = 1.0e6
    """β_lin [N/m per m]: with ``joint_augmented_lagrangian``, after each multiplier update a joint's
    linear penalty K_lin grows by β_lin ‖C_lin − αC₀‖ (AVBD's ramp; at most to
    ``joint_linear_stiffness``), so a joint whose residual persists stiffens beyond its cap (see
    :mod:`newton_vbd.rigid.joints`). 0: K stays at the cap."""

    joint_penalty_growth_angular: float = 1.0e4
    """β_ang [N·m/rad per rad]: the same for the angular penalty K_ang (at most
    ``joint_angular_stiffness``). Measured: without it a gripper finger hanging from two
    near-massless gantry links (Newton's vbd_gripper examples) swings out to 0.93 rad in 1 s."""

    joint_penalty_decay: float = 0.99
    """γ ∈ [0, 1]: the share of its grown penalty a joint keeps from one step to the next (AVBD's γ)."""

    joint_stabilization: float = 0.98
    """α ∈ [0, 1]: with ``joint_augmented_lagrangian``, a step drives C − α C₀ to zero (C₀ the
    violation at the step start), so an error left by one step decays by α per step instead of
    being corrected at once, and the multiplier cannot wind up on an old error as an integral
    controller would: the hanging chain above diverges at α ≤ 0.8 and holds at 0.9 … 0.99. With
    α = 0.95 and κ = 10 a 20-link chain of 0.05 kg links under 10 kg bounced with a growing
    amplitude at 10 iterations; α = 0.98 with κ = 20 held it at 9.8 mm, and with the growing
    penalty (``joint_penalty_growth_*``) at 2.05 mm. A larger κ instead (30: 6.7 mm without the
    growth) doubles the float32 jitter of a driven arm's angles and slows a double pendulum
    (κ = 40: 4.5 % long period)."""

    contact_stiffness: float = 1.0e5
    """Contact stiffness k_e [N/m] used for a shape whose ``model.shape_material_ke`` is ≤ 0;
    otherwise a contact's k_e is the mean of its two shapes' ``shape_material_ke``."""

    max_colors: int = 16
    """Colors per step in which bodies are solved in parallel (1 … 32). Bodies the coloring
    cannot place (more contacting neighbours than colors, or left after ``coloring_rounds``)
    are solved one after another in a serial color at the end of each sweep: still correct, slower."""

    coloring_rounds: int = 16
    """Rounds of the parallel (Jones–Plassmann) coloring per step; each round colors every
    body whose uncolored neighbours all have lower priority."""

    def __post_init__(self):
        finite = (
            "joint_linear_stiffness",
            "joint_angular_stiffness",
            "joint_stiffness_cap",
            "joint_linear_damping",
            "joint_angular_damping",
            "joint_penalty_growth_linear",
            "joint_penalty_growth_angular",
            "contact_stiffness",
        )
        for name in finite:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"RigidConfig.{name} must be a finite number, got {value!r}")
        for name in (
            "joint_linear_stiffness",
            "joint_angular_stiffness",
            "joint_linear_damping",
            "joint_angular_damping",
            "joint_penalty_growth_linear",
            "joint_penalty_growth_angular",
        ):
            if getattr(self, name) < 0.0:
                raise ValueError(f"RigidConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("joint_stiffness_cap", "contact_stiffness"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"RigidConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if (
            isinstance(self.max_colors, bool)
            or not isinstance(self.max_colors, int)
            or not 1 <= self.max_colors <= MAX_COLOR_BITS
        ):
            raise ValueError(f"RigidConfig.max_colors must be an int in [1, {MAX_COLOR_BITS}], got {self.max_colors!r}")
        if not isinstance(self.joint_augmented_lagrangian, bool):
            raise ValueError(
                f"RigidConfig.joint_augmented_lagrangian must be a bool, got {self.joint_augmented_lagrangian!r}"
            )
        for name in ("joint_multiplier_warm_start", "joint_stabilization", "joint_penalty_decay"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"RigidConfig.{name} must be in [0, 1], got {value!r}")
        rounds = self.coloring_rounds
        if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
            raise ValueError(f"RigidConfig.coloring_rounds must be an int >= 1, got {self.coloring_rounds!r}")

    def replace(self, **overrides) -> RigidConfig:
        """A copy with ``overrides`` applied; an unknown name raises ``ValueError`` listing the fields."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown RigidConfig field(s) {unknown}; valid fields are {sorted(names)}")
        return dataclasses.replace(self, **overrides)


def _index_pair(pair) -> bool:
    return (
        isinstance(pair, tuple)
        and len(pair) == 2
        and all(isinstance(i, numbers.Integral) and not isinstance(i, bool) and i >= 0 for i in pair)
    )


@dataclass(frozen=True)
class VBDConfig:
    """Settings of :class:`newton_vbd.SolverVBD`; pass as ``config=`` or as keyword overrides.

    Every field is validated on construction; a bad value raises ``ValueError`` naming it.
    """

    iterations: int = 10
    """Gauss–Seidel sweeps over all colors per step; with :attr:`tolerance`, the most per (sub)step; 0
    makes a step the prediction and the velocity update only (the initial guess becomes xᵗ⁺¹,
    contacts are gathered but not solved)."""

    tolerance: float | None = None
    """Accuracy on demand: iterate until the step is solved to this relative tolerance of
    :attr:`tolerance_measure`, at most :attr:`iterations` sweeps (decided on the device, no
    host sync; see :meth:`SolverVBD.solve_stats`). ``None``: always :attr:`iterations` sweeps.
    Measured per iteration: one extra force evaluation per sweep, or none with
    :attr:`tolerance_residual` ``"sweep"``."""

    tolerance_measure: str = "residual"
    """``"residual"``: ‖∇G(x⁽ⁿ⁾)‖ ≤ tolerance · ‖∇G(x⁽⁰⁾)‖ (or below the float32 rounding
    floor of the force sum); ``"loss"``: the last sweep's decrease of G is at most tolerance
    times the decrease since x⁽⁰⁾, (G⁽ⁿ⁻¹⁾ − G⁽ⁿ⁾) ≤ tolerance · (G⁽⁰⁾ − G⁽ⁿ⁾). The residual
    tracks the float64 reference's position error better (benchmarks/TOLERANCE.md)."""

    tolerance_residual: str = "iterate"
    """With the ``"residual"`` measure: ``"iterate"`` evaluates ‖∇G‖ of the iterate after each
    sweep (one extra force pass per sweep); ``"sweep"`` sums it inside the block solve from each
    vertex's force before its update (no extra pass: the sweep costs what a fixed one does), which
    is the residual of the iterate the sweep started from, so the stop comes one sweep later.
    Not with :attr:`track_convergence` (whose record is of the iterates)."""

    max_substeps: int = 1
    """Adaptive substeps (needs :attr:`tolerance`): a step that does not reach the tolerance
    within :attr:`iterations` sweeps is redone from its start as 2, 4, … substeps of h/2, h/4, …
    up to this many (the last level is kept whether or not it converged). 1 turns it off."""

    initialization: str = "adaptive"
    """Initial guess x⁽⁰⁾ (paper Sec. 3.7): ``"previous"`` xᵗ, ``"inertia"`` xᵗ + h vᵗ,
    ``"inertia_acceleration"`` y = xᵗ + h vᵗ + h² a_ext, or ``"adaptive"``
    xᵗ + h vᵗ + h² ã a_ext with the per-vertex ratio ã = clamp(aᵗ·â_ext / ‖a_ext‖, 0, 1) of the
    previous step's acceleration aᵗ = (vᵗ − vᵗ⁻¹)/h (ã = 1 on the first step after a reset)."""

    chebyshev_rho: float | None = None
    """Spectral-radius estimate ρ ∈ (0, 1) for Chebyshev acceleration (paper Sec. 3.8);
    ``None`` turns it off. Acceleration gives up the per-iteration monotone decrease of G."""

    line_search: bool = False
    """Backtrack each vertex step on its local objective G_i until it decreases (paper Sec. 3.4)."""

    line_search_steps: int = 8
    """Halvings tried by the line search before the vertex keeps its position."""

    coarse_levels: int = 0
    """Coarse levels below the mesh (:mod:`newton_vbd.coarse`): after each fine sweep every level
    moves groups of vertices at once (aggregates of the vertex graph, interpolated by
    :attr:`coarse_interpolation`), with the Galerkin block of the fine energy and a descent check
    on G, so the smooth long-range error of stiff or fine meshes falls in fewer sweeps. 0 (the
    default): the fine solve only. A level that would not coarsen further is not built."""

    coarse_interval: int = 1
    """Sweep the coarse levels after every ``coarse_interval``-th fine sweep (iterations k − 1,
    2k − 1, …; 1: after each). A coarse sweep costs several fine sweeps (each element is deformed
    by several overlapping DOFs), so a longer interval buys cheaper iterations with more of them:
    measured in benchmarks/RESULTS.md (issue 18). Fixed per step, so the step stays one graph."""

    coarse_interpolation: str = "smoothed"
    """How a coarse DOF moves its fine vertices: ``"smoothed"`` (smoothed aggregation: weights
    of one damped-Jacobi pass over the piecewise-constant aggregates, overlapping hat functions)
    or ``"constant"`` (each aggregate moves rigidly in translation)."""

    multilevel: bool = False
    """The accuracy mode (:mod:`newton_vbd.multilevel`): each iteration is a VBD sweep, a coarse
    correction on G from a smoothed-aggregation hierarchy with six rigid-body modes per aggregate
    (Galerkin operators of the step's projected Hessian, levels down to a dense inverse, the
    correction line-searched so G never rises), and a VBD sweep. An iteration costs a few fine
    sweeps and the count to a given accuracy stays flat as the mesh is refined (benchmarks/RESULTS.md,
    issue 30). The coarse operator holds tets, springs, triangles and bending (PSD approximations of
    their Hessians); without any of them there is nothing to coarsen.
    Not with :attr:`coarse_levels` (the older, translation-only levels): choose one. With
    :attr:`chebyshev_rho`, ρ must fit the cycle's contraction, far below a sweep's: measured on issue
    30's bar (208 / 1,225 vertices, iterations to 1e-3), 10 / 8 without, 8 / 7 with ρ = 0.5, 18 / 17
    with the fine sweeps' 0.9 (benchmarks/RESULTS.md, "Item 5")."""

    det_epsilon: float = 1.0e-12
    """A vertex skips its step when |det H| ≤ det_epsilon · (tr H / 3)³ (H near singular)."""

    coloring: str = "auto"
    """``"model"``: use ``model.particle_color_groups`` and raise if it lets two vertices of one
    element share a color. ``"recolor"``: always color with :func:`newton_vbd.color`.
    ``"auto"``: like ``"model"``, but color by itself when the model has no coloring, or when
    the model's coloring only misses springs or bending pairs (as ``ModelBuilder.color()``
    leaves out by default), with a warning; a conflict inside a triangle or tet still raises."""

    membrane: str = "neo_hookean"
    """Energy of the triangles (``tri_*``, μ, λ, k_d = ``tri_materials[:, :3]``):
    ``"neo_hookean"``, Newton 1.8's SolverVBD membrane, E = A (μ (½ ‖F‖² − J) + ½ (λ + μ) (J − 1)²)
    with J the area ratio, so a scene built for Newton's solver keeps its material when swapped;
    or ``"stvk"``, the paper's StVK membrane, E = A (μ ‖G‖² + ½ λ tr(G)²), which the paper's cloth
    figures use. The two agree for small strains; under large stretch StVK contracts less sideways
    (a sheet stretched 2× at ν = 0.1 keeps area ratio 1.67 against 1.51). Both have the same
    strain-rate damping (:mod:`newton_vbd.energies`). Kernels are built for the chosen one only."""

    adjoint_tolerance: float = 1.0e-6
    """Gradients (:mod:`newton_vbd.adjoint`): the backward of a step recorded on a ``wp.Tape`` solves
    H λ = ∂L/∂x* until ‖∂L/∂x* − Hλ‖ ≤ adjoint_tolerance · ‖∂L/∂x*‖ (block-Jacobi CG on the device).
    The gradient is that of the converged step, so the forward needs iterations (or a
    :attr:`tolerance`) enough to converge; float32 limits useful values to ≳ 1e-7."""

    adjoint_max_iterations: int = 2000
    """The most CG iterations of one step's adjoint solve."""

    adjoint_exact_blocks: bool | None = None
    """Precondition the adjoint solve with H's exact diagonal blocks, measured each backward by
    3 products per color (``True``), or with the block solve's PSD-approximated ones (``False``).
    ``None``: exact where the scene has triangles and no contacts (a hanging cloth: 1,067 → 781 CG
    iterations; a tet's block is exact already; with friction contacts BiCGSTAB needed 54 instead
    of 21; benchmarks/RESULTS.md), and only at steps whose h lets some element block outweigh
    its vertex's inertia (``newton_vbd.adjoint.cg.EXACT_BLOCKS_MIN_STIFFNESS``: Newton's
    diffsim_cloth at h = 1/960 s needs the same 13 iterations either way, 2.2× faster unprobed)."""

    adjoint_assemble: bool | str | None = None
    """Assemble the adjoint operator's 3×3 blocks (3 matrix-free products per distance-2 color of the
    vertex graph: 54 for a cloth with bending, 75 for a tet grid) and iterate on them, with one
    symmetric block Gauss–Seidel sweep as the preconditioner (``True``: every backward step), or
    iterate matrix-free with block Jacobi (``False``). ``None``: assemble at once where the exact
    diagonal blocks would be probed (:attr:`adjoint_exact_blocks`: triangles, no contacts, a step
    whose h lets the membranes outweigh inertia; the hanging cloth of benchmarks/adjoint.py goes
    from 188 matrix-free iterations to 76 on the blocks, backward 2.6× → 0.53× its forward), else
    matrix-free. ``"switch"``: as ``None``, and the other CG solves switch to the blocks once as many
    matrix-free iterations as the assembly costs have not converged (decided on the device; CG
    restarts on the blocks: a 32×8×8 beam's backward 1.50× → 0.68× its forward); not the default
    because a captured backward records the switch's assembly for every step (Newton's
    diffsim_cloth captures 96 steps: 1.8× the time at 2 frames). benchmarks/RESULTS.md. Never with
    self-contact (its couplings are outside the element graph: ``True`` raises) or BiCGSTAB's
    contact scenes under ``None`` / ``"switch"``."""

    adjoint_coupled_solve: str = "auto"
    """The backward of a step with particles coupled to dynamic bodies (attachments, body–particle
    contacts; :mod:`newton_vbd.adjoint.coupled`): ``"dense"`` assembles the whole coupled Jacobian
    (3 × particles + 6 × (bodies + joints) unknowns, 3 × particles residual-adjoint launches) and solves
    it by one float64 LU on a device thread; ``"schur"`` solves the Schur complement onto the body
    unknowns (:mod:`newton_vbd.adjoint.schur`: one particle Krylov solve per row of a body that may
    touch particles, plus one, on the particle operator's assembled blocks unless
    :attr:`adjoint_assemble` is False, and a float64 LU of 6 × (bodies + joints) ≤ 600); ``"auto"``:
    dense up to 256 unknowns in all (``newton_vbd.adjoint.coupled.DENSE_AUTO_MAX``), Schur above: the
    measured crossover lies between 228 and 300 unknowns on the CPU and on an H200 alike (a 606-unknown
    pad: CPU 398 → 89 ms a backward step, H200 2,458 → 132 ms; 5,772 unknowns: 0.65 s on the CPU, where
    dense would take minutes; benchmarks/RESULTS.md, issue 31); gradients agree to ~1e-5 (float32
    solves). ``"dense"`` is refused past 600 unknowns."""

    adjoint_contact_records: str = "detected"
    """What a taped step's backward takes the particle–shape contact records (the shape point and the
    normal Newton's pipeline detected) to be: ``"detected"``, functions of the step's input particles
    and body poses where they were detected from them (the pipeline run on the step's input state, as
    ``collide`` before each step does; on spheres, boxes, capsules and planes:
    :mod:`newton_vbd.adjoint.records`), so the gradient follows an edge contact's normal turning with
    the positions (a sliding grasp's gradient 0.41–1.7× the forward's finite differences with them
    held, benchmarks/RESULTS.md, issue 31); ``"held"``: constants of the step, as a float64 reference
    that replays the detected records differentiates them. Face contacts are the same either way."""

    track_convergence: bool = False
    """Record G(x) and ‖∇G(x)‖ after the initial guess and after every iteration of each step
    (device-side); read the last step's record with :meth:`SolverVBD.convergence`. The record
    covers inertia, elastic and contact energies (penalty, approach damping, and friction with
    its normal force lagged at the iterate, as the block solve sees it)."""

    # ---- contacts (paper Sec. 3.5–3.6; see newton_vbd.contacts and newton_vbd.self_contact)

    friction_epsilon: float = 1.0e-3
    """ε_v [m/s]: slip speeds below it are smoothed by IPC's f₁ (displacement threshold ε_v·h).
    It bounds static-friction creep: a contact below the Coulomb limit slips slower than
    ε_v (1 − √(1 − W/(μλ))) < ε_v (W the tangential load). Smaller is stickier and stiffer."""

    shape_contact_capacity: int = 8
    """The most particle–shape contact slots per particle (Newton's ``Contacts.soft_contact_*``
    records of one particle in one step); extra contacts are counted in
    :meth:`SolverVBD.contact_overflow`. The solver allocates fewer where it can: as many as the
    shapes a particle pairs with (its world's and the global ones), since Newton's
    ``CollisionPipeline`` writes at most one vertex record a particle–shape pair (one slot with a
    lone ground plane). Full-surface records (``enable_rigid_soft_full_surface_contact``: a
    particle is a corner of edge and face records) take this many: allocated at construction when
    such a pipeline was built on the model before the solver, else at the first step that has them
    (inside a graph capture too, as Newton's SolverVBD grows its soft-contact buffers: on the CPU
    and on CUDA with the memory pool)."""

    self_contact: bool = False
    """Vertex–triangle and edge–edge contact between the surfaces (triangles, tet boundary
    faces) of all deformables: between bodies and of a body with itself."""

    self_contact_radius: float = 5.0e-3
    """Contact thickness r [m] of surfaces: surface features are kept r apart. Features that are
    not topological neighbours should be farther apart than r at rest (neighbours closer than
    ``self_contact_margin`` at rest are never paired)."""

    self_contact_margin: float = 1.0e-2
    """Detection distance [m] (≥ ``self_contact_radius``): feature pairs closer than this at the
    step start or at a re-detection are recorded; it should exceed the motion between detections."""

    self_contact_capacity: int = 16
    """Vertex–triangle pairs per vertex and edge–edge pairs per edge; extra pairs are counted in
    :meth:`SolverVBD.contact_overflow`."""

    self_contact_corner_capacity: int = 96
    """Per vertex, the pairs it takes part in as a triangle corner, and as an edge endpoint (one
    list each; a vertex of k triangles and edges can see up to k · ``self_contact_capacity``)."""

    self_contact_exclude_vertex_triangle: tuple[tuple[int, int], ...] = ()
    """(vertex, triangle) pairs never paired by self-contact: the triangle is the row of
    ``model.tri_indices`` (Newton's ``particle_external_vertex_contact_filtering_map``, e.g. the
    seams of a garment that touch by construction)."""

    self_contact_exclude_edge_edge: tuple[tuple[int, int], ...] = ()
    """(edge, edge) pairs never paired by self-contact, rows of ``model.edge_indices`` (either order;
    Newton's ``particle_external_edge_contact_filtering_map``)."""

    self_contact_dat: bool = False
    """Newton's penetration-free self-contact bound (Divide-and-Truncate) with relaxation γ =
    :attr:`dat_relaxation`: after the initial guess and each color, every detected pair may close
    at most γ of its side's share of the gap since the step start, and no particle moves more than
    ½ γ ``self_contact_margin`` in a step (:mod:`newton_vbd.truncation`). Not an energy: it trades
    the step's minimizer for bounded approach speeds. Off for ours; Newton's
    ``particle_enable_self_contact`` turns it on."""

    self_contact_jacobi_hessian: bool = True
    """Scale each self-contact Hessian block of a corner c from w_c² to |w_c| Σ_j |w_j|, the sum over
    the pair's vertices of c's color (:mod:`newton_vbd.energies.contact`): vertices of one color on
    opposite sides of a contact update in parallel (Jacobi), and the larger block keeps that update
    from overshooting. Forces and the fixed point are unchanged; within a fixed number of sweeps the
    larger blocks resolve less of a contact's penetration per sweep. False: Newton's block w_c² k nnᵀ,
    whose overshoot Newton's DAT bound (:attr:`self_contact_dat`) cuts back instead; Newton's
    ``particle_enable_self_contact`` selects it together with that bound."""

    collision_interval: int = 5
    """Re-run (continuous, swept) self-contact detection every this many iterations (Algorithm 1,
    line 5); 0 detects only at the step start (line 2)."""

    # ---- GPU execution (results agree to rounding; see newton_vbd.particle_solve)

    block_lanes: int = 32
    """Threads per vertex of the lane-parallel block solve on CUDA (a power of two ≤ 64); 0 or 1:
    one thread per vertex always. A vertex's ~20 elements are spread over its lanes, which pays
    where a color is too small to fill the GPU. Ignored on the CPU and with ``line_search``.
    32, measured per color on an H100 (``benchmarks/lanes.py``): as fast as 16 or up to 8 % faster
    on every color that takes lanes (tets, spring cloth, membrane cloth; 4 and 8 are 1.4-2.2×
    slower than 32 there)."""

    lane_gather: bool = False
    """The lane-parallel solve (``block_lanes``) with each lane loading its first element of every kind
    before any kind's arithmetic (the gathers of ``branch_free``'s walks, whatever ``branch_free`` is set
    to), the vertex's own step inputs before the walk, and one tile sum of the 12 numbers of a force and
    Hessian instead of two: one chain of dependent loads a color instead of one per kind. Equal to the
    default lanes to rounding, not bitwise. An experiment for the latency-bound lanes' colors (issue 32:
    the 8,385-vertex membrane cloth); ignored where no color takes the lanes (the CPU)."""

    lane_vertices_per_sm: tuple[tuple[str, int], ...] = (("tets", 158), ("springs", 114), ("triangles", 98))
    """The largest color, in vertices per streaming multiprocessor of the CUDA device, that takes the
    lane-parallel solve (``block_lanes``); larger colors fill the GPU with one thread per vertex. By
    element kind (``"tets"``, ``"springs"``, ``"triangles"``, ``"bending"``): the first entry whose
    kind the scene has, else the last. Measured on an H100 (132 SMs; ``benchmarks/RESULTS.md``,
    "Issue 32: lanes by measurement"): one thread per vertex has a latency floor of about 3 µs per
    incident element corner, the lanes cost about 0.18 ns per vertex and corner, so the crossover
    is a color size that scales with the SMs sharing the lanes' work, and a kind's own per-corner
    costs move it: tets 20,900 vertices (158 per SM), spring cloth 13,200-17,500 (114), membrane
    cloth with bending 11,700-14,200 (98), from whole steps with colors on either side."""

    block_unroll: int | str = "auto"
    """``"auto"`` (the default): 2 for the kinds walked branch-free (``branch_free``), whose pairs load both
    elements before either's arithmetic (measured: the tets, above), 1 for the others; or incident
    elements per loop iteration of every kind in the one-thread-per-vertex block solve (1 to 8): each
    thread loads the adjacency entries of a group of ``block_unroll`` elements together, then adds
    their forces and Hessians one by one in the same order as the plain loop (the same sums, bitwise).
    An experiment for the latency-bound large colors (``benchmarks/gpu_speed.py --parts unroll``,
    issue 32); 1 is the plain loop. Not used by the lane-parallel solve (``block_lanes``) nor on the
    colors the split solve takes (``block_split``; ``block_split=False`` to measure it there)."""

    block_prefetch: str = "off"
    """``"off"``, ``"L1"`` or ``"L2"``: with the one-thread-per-vertex block solve on CUDA, each group
    of ``block_unroll`` elements first loads its corner indices and prefetches (PTX ``prefetch``
    into that cache level) every element's rows and corner positions, so the group waits on memory
    about once rather than once per dependent load (:mod:`newton_vbd.prefetch`). A prefetch changes
    no value; nothing is prefetched on the CPU. An experiment like ``block_unroll``."""

    adjacency_layout: str = "csr"
    """How the one-thread-per-vertex block solve reads each vertex's incident elements: ``"csr"``
    (per-vertex lists one after another: at step k a warp's threads load 32 words strided by their
    degrees) or ``"sliced"`` (SELL-32: per 32 consecutive vertices of a color, the lists padded to the
    slice's largest degree and stored entry-major, so a warp loads 32 consecutive words; built at
    construction, in addition to the CSR the other paths read). The same elements in the same order:
    the same sums, bitwise. An experiment (issue 32, ``benchmarks/gpu_speed.py --parts unroll``); the
    lane-parallel and split solves and the line search read the CSR. ``"sliced_sorted"``: sliced,
    with each color's vertices first ordered by their number of incident elements, most first
    (stable; SELL-C-σ with σ the color), so a slice holds vertices of like degree (less padding, and
    a warp's threads walk lists of like length). Vertices of one color are independent: the order
    changes no position, only the order of the sweep residual's additions. ``"csr_sorted"``: the CSR
    on colors ordered so (what the sorting alone does)."""

    tet_layout: str = "arrays"
    """Where the one-thread-per-vertex block solve reads a tet's numbers: ``"arrays"`` (the model's
    ``tet_indices``, ``tet_poses``, ``tet_materials`` and the rest volumes: four arrays, ~5-6 memory
    sectors a tet corner) or ``"packed"`` (one 64-byte record per tet, :class:`newton_vbd.types.TetRecord`:
    its indices, Dm⁻¹ and the moduli times the rest volume, V μ, V λ, V k_d; two sectors), built at
    construction as an extra copy (64 B a tet: +278 B/vertex on the tet cube) and packed again by
    ``SolverVBD.tear`` and ``notify_model_changed``, so a later edit of ``model.tet_materials`` or
    ``tet_poses`` is seen only after one of those. The same energy: trajectories agree to float32
    rounding (V μ is rounded once more), not bitwise. The lane-parallel and split solves, the line
    search's energies, the convergence record, coarse levels, multilevel and the adjoint read the
    arrays. ``"packed_v4"``: the same records, each read in four 16-byte loads on CUDA (``ld.global.nc.v4``:
    4 load instructions a record instead of 16; the same words, so the same values as ``"packed"``).
    Measured on an H200 (issue 32 item 4, ``benchmarks/gpu_speed.py --parts unroll``), 1M vertices, tets
    + ground: ``"packed"`` +10 %, ``"packed_v4"`` −18 % a step (17.8 → 14.5 ms), at +278 B/vertex."""

    branch_free: bool | str = "auto"
    """Which element kinds the one-thread-per-vertex block solve walks without a data-dependent branch:
    ``"auto"`` (the default): the tets on every color, and the cloth kinds (springs, Neo-Hookean triangles,
    bending) too on the one-thread colors of a CUDA device that fit one wave of the branch-free kernel
    (:data:`BRANCH_FREE_AUTO_VERTICES_PER_SM`, 512 vertices per SM: a second kernel, compiled only where
    such a color exists; the CPU's colors branch); ``True`` (every kind, every color), ``False`` (none), or
    kinds joined by ``+`` from ``"springs"``, ``"triangles"``, ``"bending"``, ``"tets"`` (every color;
    ``"tets"`` alone was the default before ``"auto"``). The kinds' ``force_hessian_branch_free``
    (``energies.spring``'s, ``membrane_nh``'s, ``bending``'s and ``tet``'s; the StVK membrane keeps
    branching), in any ``spring_layout`` / ``tet_layout``.
    A triangle corner loads x and xᵗ at its corners, Dm⁻¹, μ, λ, k_d, the area first and selects (the
    corner's d, J > 0, k_d > 0, μ = λ = 0). A spring corner loads its indices, x at both ends, xᵗ at both
    ends, l₀, k and k_d first and selects for coincident endpoints (length < 1e-12 m). A bending corner
    loads its four indices, x and xᵗ at the four vertices (a missing opposite vertex read at vertex 0),
    k, k_d, L₀ and θ₀, computes every corner's ∂θ term and selects (its corner's; a boundary edge or a
    degenerate pair: no force; θᵗ's degenerate case and wrap). Each tet corner loads its indices, x and xᵗ at the four
    corners, Dm⁻¹ and the moduli first, computes every case and selects (a disabled tet, λ' ≤ 0, k_d = 0);
    with ``block_unroll`` ≥ 2 a group's elements of each kind go in pairs, both elements' loads before both
    elements' arithmetic (the tets' SASS of the unroll-2 loop: 83 of its 84 loads before its first
    f32 operation, against 31 of 86 branching), at 126 registers instead of 95 (``"packed_v4"``: 119
    instead of 80; the cloths 112 instead of 76-79). The same bits as the branching version on the CPU (the
    same expressions, summed in the same order); an undamped element loads its xᵗ too. Measured
    (``benchmarks/gpu_speed.py --parts unroll``, benchmarks/RESULTS.md), ms per 10-iteration step: on an H100,
    tets + ground 1,064,800 vertices 20.50 → 13.82 with the tets branch-free and ``block_unroll="auto"``'s
    pairs (``"packed_v4"`` + sliced 14.70 → 9.20, 0.864 ns/(vertex·it)), 106,480 vertices 2.81 → 1.68; on an
    H200, the spring cloth (springs, triangles, bending) with every kind branch-free 105,850 vertices 2.99 →
    2.08, 1,058,500 17.30 → 16.30, the membrane cloth 273,060 2.91 → 3.13 (its colors of 1.01 waves of the
    branch-free kernel: ``"auto"`` keeps them branching). The trajectories are the branching ones' on the
    card. The lane-parallel and split solves and the line search keep the branching versions."""

    spring_layout: str = "arrays"
    """Where the one-thread-per-vertex block solve reads a spring's numbers: ``"arrays"`` (the model's
    ``spring_indices``, ``spring_rest_length``, ``spring_stiffness``, ``spring_damping``: four arrays, four
    memory sectors a spring corner) or ``"packed"`` (one 32-byte record per spring,
    :class:`newton_vbd.types.SpringRecord`: one sector), an extra copy as ``tet_layout``'s, packed again
    by ``SolverVBD.tear`` and ``notify_model_changed``. The same values: the same bits. Measured as
    ``tet_layout`` (H200, the 1M-vertex spring cloth: −7 % a step, at +188 B/vertex), with the same paths
    reading the arrays."""

    block_split: bool | str = "auto"
    """The split block solve (issue 32 item 3; :mod:`newton_vbd.split_solve`) in place of the
    one-thread-per-vertex solve, wherever that one runs (colors above the lane crossover, every color
    with ``block_lanes=0`` or ``line_search``): per color one thread per incident element corner writes
    that corner's force and Hessian to a slot (coalesced column slots), then one thread per vertex sums
    its slots in adjacency order and takes the same Newton step (the same sums, bitwise on the CPU).
    ``"auto"`` (the default): on CUDA only, only the one-thread colors of a membrane cloth (triangles
    and bending only) of ``newton_vbd.split_solve.AUTO_VERTICES_PER_SM`` (0 to 256) vertices per SM;
    no split elsewhere and never on the CPU. ``True``: every one-thread color, CUDA only; ``"always"``:
    the CPU too (for tests); ``False``: off. Measured on an H200 (``benchmarks/RESULTS.md``, "the
    split's variants"): membrane cloth 68,265 vertices (4 colors of ~17k, 129 per SM) 1.162 against
    1.550 ms/step unsplit, 1.31× Newton's SolverVBD (1.517); it loses where the colors fill the card
    (membrane 273,060, 517 per SM: 3.814 against 2.874; spring cloth 105,850: 3.179 against 2.931) and
    is equal on tets 106,480 (2.492 against 2.509), which is why ``"auto"`` splits only the window
    between (256 per SM is a bound between the two membrane measurements). Memory, allocated at
    construction: ``block_split_prefix``'s; on the membrane cloth at 68,265 vertices 85.6 B/vertex, so
    ours takes 289 B/vertex there against 203 unsplit (Newton's 196).
    ``benchmarks/gpu_speed.py --parts split``."""

    block_split_prefix: int | None = None
    """The leading entries of a vertex (its incident element corners, kind by kind in table order) that
    the split block solve's first pass sums in one thread (the serial walk's first additions, so the
    sums stay the serial walk's, bitwise on the CPU); every later entry gets a thread and a slot of its
    own: 20 B for a bending corner (its rank-one block s g gᵀ and force c g as c, s, g), 36 B for the
    other kinds' (the force and the Hessian block's upper triangle). None (the default): the most
    entries a vertex has of the kinds before bending (the membrane cloth's triangles: 6), so that every
    bending corner has its thread and rank-one slot; 1 (a slot per entry) without bending. Memory:
    those slots of the largest split color's vertices (per kind, its vertices' most entries past the
    prefix), one 36-B slot per vertex of it for the prefix's sum, and 8 B per split vertex and kind
    (where its entries lie in the CSR adjacency). On gpu_speed's membrane cloth at 68,265 vertices
    (prefix 6) the split takes 85.6 B/vertex (slots 69.6, ranges 16; measured on the CPU), ours 289
    against Newton's 196 (1.47×; prefix 1: 334, 11: 264). The longer the prefix, the longer that
    thread's walk (a chain of dependent loads per corner) and the fewer slots. None or ≥ 1;
    ``benchmarks/gpu_speed.py --parts split`` (``ours_split_p*``) measures it."""

    # ---- rigid bodies (paper Sec. 6.2; see newton_vbd.rigid.system)

    external_rigid_bodies: bool = False
    """Bodies are integrated by another solver (Newton's ``integrate_with_external_rigid_solver``):
    ``step`` leaves ``body_q`` / ``body_qd`` alone and the particles meet each body's shapes as
    colliders moving from ``state_in.body_q`` (the previous pose) to ``state_out.body_q`` (the
    pose the other solver wrote) over the step; one-way, the bodies feel no reaction."""

    rigid_soft_dat: bool = False
    """Divide and Truncate (Newton's ``rigid_soft_enable_dat``, Chen et al. 2026): every particle–shape
    contact of the step divides its two sides by a plane, and each pass truncates the particles' and
    bodies' motion since the contacts' detection so neither crosses it; no particle and no body point
    moves farther than ``dat_relaxation`` × ½ the detection reach from where it was detected (each
    in-step rigid detection starts the planes and this budget again). Penetration-free where
    penalty contact alone is too soft for the speeds. Needs a solver-owned collision pipeline
    (``SolverVBD(model, collision_pipeline=...)``); see :mod:`newton_vbd.dat`."""

    dat_relaxation: float = 0.85
    """γ in (0, 1) of ``rigid_soft_dat`` (Newton's ``dat_conservative_bound_relaxation``): a side stops at
    γ of the way to its plane, and the per-step motion budget is ½ γ R."""

    dat_certify_rigid: bool = False
    """With ``rigid_soft_dat``: certify each body's truncated arc as a whole, not only at its 16 samples
    (Newton's ``rigid_soft_dat_use_interval_arithmetic``, by a rate bound instead of intervals): no point
    of a body rises toward a plane faster than n · Δc + |θ| r_b, and conservative advancement takes the
    body only as far as that bound proves it stays behind the plane. A sampled crossing that returns
    between samples is then caught; the price is a shorter step where rotation dominates
    (:func:`newton_vbd.dat.certified_curved_truncation`)."""

    # ---- particle–body attachments (Newton's add_attachment_particle_body; newton_vbd.energies.attachment)

    attachment_penalty: float = 1.0
    """κ > 0: a hard attachment (stiffness +inf) acts with the penalty ρ = κ / (h² (w_p + w_b))
    beside its multiplier, w the inverse mass of a solved end (0 of a fixed or kinematic one):
    κ times the pair's effective mass over a step. Against a fixed anchor the gap then shrinks by
    m/(m + κ m) = 1/(1 + κ) per iteration; a much larger κ makes the attachment dominate both ends'
    block solves, and Gauss–Seidel between a particle and its body then moves the pair slowly."""

    attachment_penalty_growth: float = 1.0e6
    """β [N/m per m]: within a step, after each multiplier update a hard attachment's ρ grows by β ‖C‖
    (AVBD's ramp, as the joints' ``RigidConfig.joint_penalty_growth_linear``), at most to κ / (h²
    min(w_p, w_b)) between two solved ends (the heavier end's mass over a step) and to
    :attr:`attachment_penalty_max` times its start against a fixed or kinematic one; each step
    starts from the ρ of the masses again. Pairwise masses misjudge chains: a 0.01 kg body pinned
    by one hard attachment and carrying a 1 kg particle by another gets ρ of its own mass at both,
    the multipliers wind up and the chain diverges (gaps of 3e4 m after 2 s; Newton's SolverVBD
    7e12 m); with the growth it holds within 0.3 mm (``tests/test_attachments.py``). 0: ρ stays
    at its start."""

    attachment_penalty_max: float = 1000.0
    """≥ 1: how far ρ may grow against a fixed or kinematic end, in multiples of its start. That
    end's block solve is exact for any ρ; the limit is float32: λ is a sum of ρ C, so its rounding
    grows with ρ (ρ · ulp(x) = 0.04 N at 1000 m/h² for 0.1 kg, h = 1/60 s, x ≈ 1 m)."""

    attachment_multiplier_warm_start: float = 1.0
    """Share of last step's λ a hard attachment starts the step with (0 … 1): 1 keeps the load it
    carries, so a loaded attachment holds from the first iteration of the next step."""

    rigid: RigidConfig = field(default_factory=RigidConfig)
    """Joint and contact stiffnesses and coloring limits of the 6-DoF body blocks."""

    def __post_init__(self):
        if not isinstance(self.rigid, RigidConfig):
            raise ValueError(f"VBDConfig.rigid must be a RigidConfig, got {self.rigid!r}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"VBDConfig.iterations must be an int >= 0, got {self.iterations!r}")
        if self.initialization not in INITIALIZATIONS:
            raise ValueError(f"VBDConfig.initialization must be one of {INITIALIZATIONS}, got {self.initialization!r}")
        rho = self.chebyshev_rho
        if rho is not None and not (isinstance(rho, (int, float)) and 0.0 < rho < 1.0):
            raise ValueError(f"VBDConfig.chebyshev_rho must be None or in (0, 1), got {rho!r}")
        if not isinstance(self.line_search_steps, int) or self.line_search_steps < 1:
            raise ValueError(f"VBDConfig.line_search_steps must be an int >= 1, got {self.line_search_steps!r}")
        levels = self.coarse_levels
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 0:
            raise ValueError(f"VBDConfig.coarse_levels must be an int >= 0, got {levels!r}")
        if not (math.isfinite(self.adjoint_tolerance) and 0.0 < self.adjoint_tolerance < 1.0):
            raise ValueError(f"VBDConfig.adjoint_tolerance must be in (0, 1), got {self.adjoint_tolerance!r}")
        if self.adjoint_exact_blocks is not None and not isinstance(self.adjoint_exact_blocks, bool):
            raise ValueError(
                f"VBDConfig.adjoint_exact_blocks must be None, True or False, got {self.adjoint_exact_blocks!r}"
            )
        if (
            self.adjoint_assemble is not None
            and not isinstance(self.adjoint_assemble, bool)
            and (self.adjoint_assemble != "switch")
        ):
            raise ValueError(
                f"VBDConfig.adjoint_assemble must be None, True, False or 'switch', got {self.adjoint_assemble!r}"
            )
        if self.adjoint_contact_records not in ("detected", "held"):
            raise ValueError(
                f"VBDConfig.adjoint_contact_records must be 'detected' or 'held', got {self.adjoint_contact_records!r}"
            )
        if self.adjoint_coupled_solve not in ("auto", "dense", "schur"):
            raise ValueError(
                "VBDConfig.adjoint_coupled_solve must be 'auto', 'dense' or 'schur', "
                f"got {self.adjoint_coupled_solve!r}"
            )
        if (
            isinstance(self.adjoint_max_iterations, bool)
            or not isinstance(self.adjoint_max_iterations, int)
            or self.adjoint_max_iterations < 1
        ):
            raise ValueError(
                f"VBDConfig.adjoint_max_iterations must be an int >= 1, got {self.adjoint_max_iterations!r}"
            )
        if not isinstance(self.multilevel, bool):
            raise ValueError(f"VBDConfig.multilevel must be True or False, got {self.multilevel!r}")
        if self.multilevel and self.coarse_levels:
            raise ValueError(
                "VBDConfig.multilevel and coarse_levels are two coarse corrections: choose one "
                "(coarse_levels=0 with multilevel=True)"
            )
        interval = self.coarse_interval
        if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
            raise ValueError(f"VBDConfig.coarse_interval must be an int >= 1, got {interval!r}")
        if self.coarse_interpolation not in COARSE_INTERPOLATIONS:
            raise ValueError(
                f"VBDConfig.coarse_interpolation must be one of {COARSE_INTERPOLATIONS}, "
                f"got {self.coarse_interpolation!r}"
            )
        if not (math.isfinite(self.det_epsilon) and self.det_epsilon >= 0.0):
            raise ValueError(f"VBDConfig.det_epsilon must be finite and >= 0, got {self.det_epsilon!r}")
        if self.coloring not in COLORINGS:
            raise ValueError(f"VBDConfig.coloring must be one of {COLORINGS}, got {self.coloring!r}")
        if self.membrane not in MEMBRANE_MODELS:
            raise ValueError(
                f"VBDConfig.membrane must be one of {MEMBRANE_MODELS} (Newton's Neo-Hookean membrane or the "
                f"paper's StVK), got {self.membrane!r}"
            )
        lanes = self.block_lanes
        if isinstance(lanes, bool) or not isinstance(lanes, int) or lanes not in (0, 1, 2, 4, 8, 16, 32, 64):
            raise ValueError(f"VBDConfig.block_lanes must be 0 or a power of two <= 64, got {lanes!r}")
        if not isinstance(self.lane_gather, bool):
            raise ValueError(f"VBDConfig.lane_gather must be True or False, got {self.lane_gather!r}")
        unroll = self.block_unroll
        if unroll != "auto" and (isinstance(unroll, bool) or not isinstance(unroll, int) or not 1 <= unroll <= 8):
            raise ValueError(
                f'VBDConfig.block_unroll must be "auto" or an int from 1 (the plain loop) to 8, got {unroll!r}'
            )
        if not (self.block_split is True or self.block_split is False or self.block_split in ("always", "auto")):
            raise ValueError(
                "VBDConfig.block_split must be False (off), True (the split block solve on CUDA), "
                '"auto" (on CUDA, the membrane cloth\'s colors of newton_vbd.split_solve.AUTO_VERTICES_PER_SM '
                f'only) or "always" (on the CPU too), got {self.block_split!r}'
            )
        prefix = self.block_split_prefix
        if prefix is not None and (isinstance(prefix, bool) or not isinstance(prefix, int) or prefix < 1):
            raise ValueError(
                "VBDConfig.block_split_prefix must be None (the entries before bending's) or an int >= 1 (the "
                f"entries of a vertex the split solve's first pass sums in one thread), got {prefix!r}"
            )
        if self.adjacency_layout not in ADJACENCY_LAYOUTS:
            raise ValueError(
                f"VBDConfig.adjacency_layout must be one of {ADJACENCY_LAYOUTS} (per-vertex lists, or sliced "
                f"per 32 vertices of a color, in the colors' order or by degree), got {self.adjacency_layout!r}"
            )
        if self.tet_layout not in TET_LAYOUTS:
            raise ValueError(
                f"VBDConfig.tet_layout must be one of {TET_LAYOUTS} (the model's tet arrays, or one 64-byte "
                f"record per tet for the one-thread block solve), got {self.tet_layout!r}"
            )
        branch_free_kinds(self.branch_free)  # raises, naming the field
        if self.spring_layout not in SPRING_LAYOUTS:
            raise ValueError(
                f"VBDConfig.spring_layout must be one of {SPRING_LAYOUTS} (the model's spring arrays, or one "
                f"32-byte record per spring for the one-thread block solve), got {self.spring_layout!r}"
            )
        if self.block_prefetch not in BLOCK_PREFETCH:
            raise ValueError(f"VBDConfig.block_prefetch must be one of {BLOCK_PREFETCH}, got {self.block_prefetch!r}")
        per_sm = self.lane_vertices_per_sm
        if (
            not isinstance(per_sm, tuple)
            or not per_sm
            or not all(
                isinstance(e, tuple)
                and len(e) == 2
                and e[0] in LANE_KINDS
                and isinstance(e[1], int)
                and not isinstance(e[1], bool)
                and e[1] >= 0
                for e in per_sm
            )
        ):
            raise ValueError(
                "VBDConfig.lane_vertices_per_sm must be a non-empty tuple of (kind, vertices per SM >= 0) pairs, "
                f"kind one of {LANE_KINDS}, got {per_sm!r}"
            )
        self._validate_tolerance()
        self._validate_contacts()

    def _validate_tolerance(self) -> None:
        tol = self.tolerance
        if tol is not None and not (
            isinstance(tol, (int, float)) and not isinstance(tol, bool) and math.isfinite(tol) and 0.0 < tol < 1.0
        ):
            raise ValueError(f"VBDConfig.tolerance must be None or a number in (0, 1), got {tol!r}")
        if self.tolerance_measure not in TOLERANCE_MEASURES:
            raise ValueError(
                f"VBDConfig.tolerance_measure must be one of {TOLERANCE_MEASURES}, got {self.tolerance_measure!r}"
            )
        if self.tolerance_residual not in TOLERANCE_RESIDUALS:
            raise ValueError(
                f"VBDConfig.tolerance_residual must be one of {TOLERANCE_RESIDUALS}, got {self.tolerance_residual!r}"
            )
        if self.tolerance_residual == "sweep" and (self.track_convergence or self.tolerance_measure != "residual"):
            raise ValueError(
                "VBDConfig.tolerance_residual='sweep' sums the residual inside the sweeps; it needs "
                "tolerance_measure='residual' and track_convergence=False (use 'iterate' for a record of the iterates)"
            )
        m = self.max_substeps
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"VBDConfig.max_substeps must be an int >= 1, got {m!r}")
        if m > 1 and tol is None:
            raise ValueError("VBDConfig.max_substeps > 1 splits steps that miss the tolerance; set tolerance too")

    def _validate_contacts(self) -> None:
        def positive(name):
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and value > 0.0):
                raise ValueError(f"VBDConfig.{name} must be a finite number > 0, got {value!r}")

        def count(name, minimum):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"VBDConfig.{name} must be an int >= {minimum}, got {value!r}")

        positive("friction_epsilon")
        positive("attachment_penalty")
        growth = self.attachment_penalty_growth
        if isinstance(growth, bool) or not (isinstance(growth, (int, float)) and math.isfinite(growth) and growth >= 0):
            raise ValueError(f"VBDConfig.attachment_penalty_growth must be finite and >= 0, got {growth!r}")
        cap = self.attachment_penalty_max
        if isinstance(cap, bool) or not (isinstance(cap, (int, float)) and math.isfinite(cap) and cap >= 1.0):
            raise ValueError(f"VBDConfig.attachment_penalty_max must be finite and >= 1, got {cap!r}")
        keep = self.attachment_multiplier_warm_start
        if isinstance(keep, bool) or not (isinstance(keep, (int, float)) and 0.0 <= keep <= 1.0):
            raise ValueError(f"VBDConfig.attachment_multiplier_warm_start must be in [0, 1], got {keep!r}")
        positive("self_contact_radius")
        positive("self_contact_margin")
        count("shape_contact_capacity", 1)
        count("self_contact_capacity", 1)
        count("self_contact_corner_capacity", 1)
        count("collision_interval", 0)
        if not isinstance(self.rigid_soft_dat, bool):
            raise ValueError(f"VBDConfig.rigid_soft_dat must be a bool, got {self.rigid_soft_dat!r}")
        if not isinstance(self.dat_certify_rigid, bool):
            raise ValueError(f"VBDConfig.dat_certify_rigid must be a bool, got {self.dat_certify_rigid!r}")
        gamma = self.dat_relaxation
        if isinstance(gamma, bool) or not (isinstance(gamma, (int, float)) and 0.0 < gamma < 1.0):
            raise ValueError(f"VBDConfig.dat_relaxation must be in (0, 1), got {gamma!r}")
        if not isinstance(self.self_contact_dat, bool):
            raise ValueError(f"VBDConfig.self_contact_dat must be a bool, got {self.self_contact_dat!r}")
        if not isinstance(self.self_contact_jacobi_hessian, bool):
            raise ValueError(
                f"VBDConfig.self_contact_jacobi_hessian must be a bool, got {self.self_contact_jacobi_hessian!r}"
            )
        for name in ("self_contact_exclude_vertex_triangle", "self_contact_exclude_edge_edge"):
            pairs = getattr(self, name)
            if not isinstance(pairs, tuple) or not all(_index_pair(p) for p in pairs):
                shown = repr(pairs) if len(repr(pairs)) <= 80 else repr(pairs)[:77] + "..."
                raise ValueError(f"VBDConfig.{name} must be a tuple of (int, int) index pairs >= 0, got {shown}")
        if not isinstance(self.self_contact, bool):
            raise ValueError(f"VBDConfig.self_contact must be a bool, got {self.self_contact!r}")
        if self.self_contact_margin < self.self_contact_radius:
            raise ValueError(
                f"VBDConfig.self_contact_margin ({self.self_contact_margin}) must be >= self_contact_radius "
                f"({self.self_contact_radius}): pairs are detected before they touch"
            )

    def replace(self, **overrides) -> VBDConfig:
        """A copy with ``overrides`` applied; an unknown name raises ``ValueError`` listing the fields.

        ``rigid`` may be a :class:`RigidConfig` or a dict of overrides of the current one.
        """
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown VBDConfig field(s) {unknown}; valid fields are {sorted(names)}")
        if isinstance(overrides.get("rigid"), dict):
            overrides = {**overrides, "rigid": self.rigid.replace(**overrides["rigid"])}
        return dataclasses.replace(self, **overrides)


@dataclass(frozen=True)
class SceneSettings:
    """Scene settings that are not solver settings: how ``newton-vbd run`` steps the scene, and
    the model's particle contact material, which Newton's USD importer has no attribute for.
    Authored as ``newton_vbd:<field>`` on the scene (:mod:`newton_vbd.usd`)."""

    substeps: int = 1
    """Solver steps per frame; the step is ``dt = 1 / (fps · substeps)`` with the stage's fps."""

    frames: int = 60
    """Frames ``newton-vbd run`` simulates when ``--frames`` is not given."""

    particle_radius: float | None = None
    """Radius [m] of every particle (``model.particle_radius``), the particle side of the contact
    distance (``None``: as imported; Newton gives tet-mesh vertices ``default_particle_radius``,
    0.1 m, and cloth vertices half the authored thickness). Applied by :func:`~newton_vbd.usd.apply_scene_settings`."""

    soft_contact_ke: float | None = None
    """``model.soft_contact_ke`` [N/m], the particle side of every particle contact
    (``None``: Newton's default). Applied by :func:`~newton_vbd.usd.apply_scene_settings`."""

    soft_contact_kd: float | None = None
    """``model.soft_contact_kd`` [N·s/m] (``None``: Newton's default)."""

    soft_contact_mu: float | None = None
    """``model.soft_contact_mu``, the particle side of the friction coefficient (``None``: Newton's default)."""

    def __post_init__(self):
        for name in ("substeps", "frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"scene setting newton_vbd:{name} must be an int >= 1, got {value!r}")
        for name in ("particle_radius", "soft_contact_ke", "soft_contact_kd", "soft_contact_mu"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"scene setting newton_vbd:{name} must be finite and >= 0, got {value!r}")
