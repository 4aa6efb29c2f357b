"""Elastic energies of the VBD step objective, one file per energy.

Every energy is a potential of the vertex positions ``x`` given the step-start
positions ``x_prev`` (= xᵗ) and the step size ``h``, so the step objective

    G(x) = Σ_i m_i / (2h²) ‖x_i − y_i‖² + Σ_e E_e(x)

stays one function to minimize; damping enters as a dissipation potential of the
incremental form (paper Sec. 3.3) that vanishes for rigid motion.  SI units.

Definitions (shared with the float64 reference in :mod:`newton_vbd.reference`):

spring (``spring_*``), length l = ‖x_a − x_b‖:
    E = ½ k (l − l₀)² + k_d / (2h) (l − lᵗ)²

membrane (``tri_*``), F = [x₁−x₀, x₂−x₀] Dm⁻¹ (3×2), G = ½(FᵀF − I), J = ‖f₀ × f₁‖,
rest area A, μ = tri_materials[:,0], λ = tri_materials[:,1], k_d = tri_materials[:,2]; one of two
models, chosen by ``VBDConfig.membrane`` (table :data:`MEMBRANES`):
    "neo_hookean" (default, Newton 1.8's SolverVBD), λ' = λ + μ:
        E = A (μ (½ ‖F‖²_F − J) + ½ λ' (J − 1)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F
    "stvk" (the paper's):
        E = A (μ ‖G‖²_F + ½ λ tr(G)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F

bending (dihedral angle, ``edge_*``), rows (o₀, o₁, v₀, v₁) with edge v₀→v₁,
θ the signed dihedral angle, L₀ = edge_rest_length, k, k_d = edge_bending_properties:
    E = ½ k L₀ (θ − θ₀)² + k_d L₀ / (2h) (θ − θᵗ)²    (θ − θᵗ wrapped to (−π, π])

tetrahedron (stable Neo-Hookean, ``tet_*``), F = [x₁−x₀, x₂−x₀, x₃−x₀] Dm⁻¹,
J = det F, rest volume V, μ, λ, k_d = tet_materials, λ' = λ + μ, α = 1 + μ/λ':
    E = V (½ μ (tr FᵀF − 3) + ½ λ' (J − α)² − μ² / (2λ')) + (2 k_d V / h) ‖G − Gᵗ‖²_F

aerodynamic drag and lift (``tri_materials[:, 3:5]``, Newton's semi-implicit forces, :mod:`.aero`),
v̄ = 0.3333 Σ_c (x_c − xᵗ_c)/h, D the drag/lift matrix of the step start (xᵗ, vᵗ), a = 0.3333:
    E = h/(2a) v̄ᵀ D v̄    (a damping term: its force −D v̄ is Newton's, v̄ taken at the step end)

Triangles and tets with μ = λ = 0 carry no energy, damping included (Newton's convention for
a disabled element; aero is its own kind and acts on them, as in Newton), and bending rows with a
missing opposite vertex (−1) carry none.

Contacts (:mod:`.contact`, with :mod:`.friction`) follow the same pattern on contact slots
instead of elements: a penalty ½ k_c d² on the penetration d, approach-rate damping and
IPC-smoothed friction, defined in :mod:`newton_vbd.energies.contact`.

The element kinds are the table :data:`KINDS` at the end of this file: one :class:`ElementKind`
per energy file, and everything that loops over kinds (the block-solve and convergence kernels,
the solver's upload, topology, coloring, validation and the float64 reference) loops over it.
Triangles have two energy models (:data:`MEMBRANES`) on one set of Newton arrays; :func:`kinds`
is the table with the chosen one, and the kernels of a scene are built for that one only.
A new element energy is its file, one entry here, and its ``wp.struct`` plus two ``Elements``
fields in :mod:`newton_vbd.types` (and one :class:`~newton_vbd.types.ElementFlags` field).

Each module provides, with one argument order (STYLE habit 2):

    <name>_energy(element, corner, p, x, x_prev, data, dt) -> float
        energy of ``element`` with the position of its vertex ``corner`` replaced by
        ``p`` (``corner = -1`` replaces none); used by the line search and the merit.
    <name>_force_hessian(element, corner, x, x_prev, data, dt) -> (vec3, mat33)
        −∂E/∂x_corner and a positive semi-definite 3×3 block of ∂²E/∂x_corner²:
        exact where the exact block is PSD, otherwise the exact block with its
        indefinite part clamped (each file says which term).
    <name>_coarse_force_hessian(element, w, x, x_prev, data, dt) -> (vec3, mat33, float)
    <name>_coarse_energy(element, w, u, x, x_prev, data, dt) -> float
        the same two for the move x_a += w_a u of every corner a at once (w: vec4 of
        corner weights): the Galerkin block wᵀ H_e w of a coarse degree of freedom
        (:mod:`newton_vbd.coarse`) with E at x, and the energy after its move.
    <name>_pair_hessian(element, a, b, x, x_prev, data, dt) -> mat33    (triangles, bending)
        the block (a, b) of a PSD approximation of the element Hessian (the multilevel
        Hessian, :mod:`newton_vbd.multilevel`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from types import ModuleType

from ..config import VBDConfig
from ..types import AeroData, TriangleData
from . import aero, bending, membrane, membrane_nh, spring, tet


@dataclass(frozen=True)
class ElementKind:
    """One element kind: its Newton arrays, its Warp energy and its float64 reference."""

    name: str
    """Field of :class:`~newton_vbd.types.ElementFlags` and :class:`~newton_vbd.types.Elements`
    (with ``<name>_adj``), key of the topology and of the reference."""
    corners: int
    newton: str
    """Prefix of Newton's arrays: ``model.<newton>_indices``, ``model.<newton>_count`` (and builder lists)."""
    data_type: type
    """The kind's ``wp.struct`` (:mod:`newton_vbd.types`)."""
    energy: Callable
    """``wp.func (element, corner, p, x, x_prev, data, dt) -> float``"""
    force_hessian: Callable
    """``wp.func (element, corner, x, x_prev, data, dt) -> (vec3, mat33)``"""
    coarse_force_hessian: Callable
    """``wp.func (element, w, x, x_prev, data, dt) -> (vec3, mat33, float)``: the same for the move
    x_a += w_a u of all corners at once (``w`` a vec4 of corner weights; :mod:`newton_vbd.coarse`),
    and the element's energy at x."""
    coarse_energy: Callable
    """``wp.func (element, w, u, x, x_prev, data, dt) -> float``: E after the move x_a += w_a u."""
    view: Callable
    """``wp.func (elements) -> (data, adjacency)``: the kind's fields of ``Elements``."""
    upload: Callable
    """``(model, device) -> data``: the struct viewing the model's arrays."""
    active: Callable
    """``(model, rows) -> bool mask``: rows that carry energy (the kernels skip the others)."""
    validate: Callable
    """``(model, rows) -> None``: raises ``ValueError`` naming the field and the fix."""
    reference: ModuleType
    """Module with the float64 terms ``reference_block / _prev / _terms / _hessian`` (energies/float64.py)."""
    negative_vertex_ok: bool = False
    """Rows may hold −1 for a missing vertex (bending's opposite vertices); such corners have no adjacency."""
    model: str = ""
    """The energy model where a kind has several (triangles: a key of :data:`MEMBRANES`)."""
    translation_invariant: bool = True
    """E is unchanged when every corner moves by the same u (elastic energies and their damping): a
    coarse move that only translates an element skips it (:mod:`newton_vbd.coarse`). Not aero's, whose
    E measures the motion against still air."""
    begin_step: Callable | None = None
    """``(data, x_prev, v_prev, device) -> None`` for a kind whose terms read the step-start velocity
    vᵗ (aero's D): launched once a step before the sweeps, and its ``reference_prev`` takes
    ``(X_prev, data, V_prev)``. The other kinds read xᵗ only, inside their functions."""
    pair_hessian: Callable | None = None
    """``wp.func (element, a, b, x, x_prev, data, dt) -> mat33``: the block ∂²E/∂x_a∂x_b of a PSD
    approximation of the element's Hessian (the multilevel Hessian, :mod:`newton_vbd.multilevel`;
    ``<prefix>_pair_hessian``; each file says what it projects). Tets and springs have their own
    assembly there."""
    force_hessian_parts: Callable | None = None
    """``wp.func (element, corner, x, x_prev, data, dt) -> (c, s, g)`` for a kind whose corner block is
    rank one, with ``force_hessian`` = ``expand`` of them: the split block solve
    (:mod:`newton_vbd.split_solve`) stores (c, s, g), 5 floats a slot, not 9. Bending's."""
    expand: Callable | None = None
    """``wp.func (c, s, g) -> (vec3, mat33)``: (c g, s g gᵀ), with ``force_hessian_parts``."""
    gather: Callable | None = None
    """``wp.func (element, corner, x, x_prev, data) -> struct``: every load of ``force_hessian``, for a kind
    whose ``force_hessian`` is ``gathered_force_hessian(gather(…), dt)`` (the branch-free springs and tets,
    ``VBDConfig.branch_free``): the grouped walk (``block_unroll`` ≥ 2) gathers two elements, then
    computes both, so the second's loads come before the first's arithmetic."""
    gathered_force_hessian: Callable | None = None
    """``wp.func (gathered, dt) -> (vec3, mat33)``, with ``gather``."""

    @property
    def key(self) -> str:
        """Unique name of the kind and its model (kernel names)."""
        return f"{self.name}_{self.model}" if self.model else self.name


def _kind(module: ModuleType, name: str, corners: int, newton: str, data_type: type, prefix: str, **kw) -> ElementKind:
    def get(suffix):
        return getattr(module, f"{prefix}_{suffix}")

    return ElementKind(
        name,
        corners,
        newton,
        data_type,
        get("energy"),
        get("force_hessian"),
        get("coarse_force_hessian"),
        get("coarse_energy"),
        get("view"),
        get("upload"),
        get("active"),
        get("validate"),
        module,
        pair_hessian=getattr(module, f"{prefix}_pair_hessian", None),
        **kw,
    )


def _membrane(module: ModuleType, prefix: str, model: str) -> ElementKind:
    """Triangles with the energy of ``module`` (``<prefix>_energy``, ``<prefix>_force_hessian``, the
    coarse pair ``<prefix>_coarse_force_hessian`` / ``_coarse_energy``, its float64 terms) on the
    shared model side of :mod:`.membrane` (Newton's ``tri_*`` arrays)."""
    return ElementKind(
        "triangles",
        3,
        "tri",
        TriangleData,
        getattr(module, f"{prefix}_energy"),
        getattr(module, f"{prefix}_force_hessian"),
        getattr(module, f"{prefix}_coarse_force_hessian"),
        getattr(module, f"{prefix}_coarse_energy"),
        membrane.membrane_view,
        membrane.membrane_upload,
        membrane.membrane_active,
        membrane.membrane_validate,
        module,
        model=model,
        pair_hessian=getattr(module, f"{prefix}_pair_hessian"),
    )


MEMBRANES: dict[str, ElementKind] = {
    "neo_hookean": _membrane(membrane_nh, "nh_membrane", "neo_hookean"),
    "stvk": _membrane(membrane, "stvk_membrane", "stvk"),
}
"""The triangle energy models, by ``VBDConfig.membrane``."""

KINDS: tuple[ElementKind, ...] = (
    _kind(spring, "springs", 2, "spring", spring.SpringData, "spring"),
    MEMBRANES[VBDConfig.membrane],
    _kind(
        bending,
        "bending",
        4,
        "edge",
        bending.BendingData,
        "bending",
        negative_vertex_ok=True,
        force_hessian_parts=bending.bending_force_hessian_parts,
        expand=bending.bending_expand,
    ),
    _kind(tet, "tets", 4, "tet", tet.TetData, "tet"),
    _kind(aero, "aero", 3, "tri", AeroData, "aero", translation_invariant=False, begin_step=aero.begin_step),
)
"""The element kinds, in the fixed order of adjacency, coloring, kernels and the reference
(triangles with the default membrane; :func:`kinds` for another). ``aero`` is the triangles'
aerodynamic drag and lift, a kind of its own on the same ``tri_*`` arrays (its own adjacency: the
triangles that carry drag or lift), last so that a scene without it sums the others as before."""

KIND = {kind.name: kind for kind in KINDS}

BRANCH_FREE = "_branch_free"
"""Suffix of the spring, triangle (Neo-Hookean), bending and tet layouts read by the branch-free force and
Hessian (``VBDConfig.branch_free``)."""

RECORD_LAYOUTS: dict[str, dict[str, ElementKind]] = {
    "springs": {
        "packed": replace(KIND["springs"], force_hessian=spring.spring_functions("packed").force_hessian),
        **{
            layout + BRANCH_FREE: replace(
                KIND["springs"],
                force_hessian=spring.spring_functions(layout).force_hessian_branch_free,
                gather=spring.spring_functions(layout).gather,
                gathered_force_hessian=spring.spring_gathered_force_hessian,
            )
            for layout in ("arrays", "packed")
        },
    },
    "triangles": {
        "arrays" + BRANCH_FREE: replace(  # the Neo-Hookean membrane's (VBDConfig.membrane's default)
            MEMBRANES["neo_hookean"],
            force_hessian=membrane_nh.nh_membrane_force_hessian_branch_free,
            gather=membrane_nh.nh_membrane_gather,
            gathered_force_hessian=membrane_nh.nh_membrane_gathered_force_hessian,
        )
    },
    "bending": {
        "arrays" + BRANCH_FREE: replace(
            KIND["bending"],
            force_hessian=bending.bending_force_hessian_branch_free,
            gather=bending.bending_gather,
            gathered_force_hessian=bending.bending_gathered_force_hessian,
        )
    },
    "tets": {
        "packed": replace(KIND["tets"], force_hessian=tet.tet_functions("packed").force_hessian),
        "packed_v4": replace(KIND["tets"], force_hessian=tet.tet_functions("packed_v4").force_hessian),
        **{
            layout + BRANCH_FREE: replace(
                KIND["tets"],
                force_hessian=tet.tet_functions(layout).force_hessian_branch_free,
                gather=tet.tet_functions(layout).gather,
                gathered_force_hessian=tet.gathered_force_hessian,
            )
            for layout in ("arrays", "packed", "packed_v4")
        },
    },
}
"""Kinds whose force and Hessian the one-thread-per-vertex block solve can read from one record per
element (``VBDConfig.spring_layout``, ``tet_layout``; ``types.SpringRecord``, ``types.TetRecord``): kind
name → layout → the kind with that ``force_hessian`` (:func:`newton_vbd.particle_solve.scene_kinds`);
its line search's energies and every other path read the arrays ("arrays", the table's own entry).
A spring, bending or tet layout with the suffix :data:`BRANCH_FREE` (``VBDConfig.branch_free``; ``"arrays_branch_free"``
reads the arrays) is that layout's ``force_hessian_branch_free``: the same bits, no branch."""


def reads_records(layout: str) -> bool:
    """Whether a :data:`RECORD_LAYOUTS` key reads the kind's packed records (``data.records`` packed)."""
    return layout.removesuffix(BRANCH_FREE) != "arrays"


PACK_RECORDS: dict[str, Callable] = {"springs": spring.pack_spring_records, "tets": tet.pack_tet_records}
"""Kind name → ``(data, device) -> None``: fills (first call: allocates) ``data.records`` from ``data``'s arrays."""


def kinds(membrane_model: str) -> tuple[ElementKind, ...]:
    """:data:`KINDS` with the triangles of ``membrane_model`` (a key of :data:`MEMBRANES`)."""
    if membrane_model not in MEMBRANES:
        raise ValueError(f"membrane must be one of {tuple(MEMBRANES)}, got {membrane_model!r}")
    return tuple(MEMBRANES[membrane_model] if kind.name == "triangles" else kind for kind in KINDS)
