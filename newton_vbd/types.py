"""Structs, flags and options the kernels share. No logic beyond one-line predicates.

Each element ``*Data`` struct views the Newton model arrays of one element kind (no copies,
except the derived ``rest_volume`` and the packed records of ``VBDConfig.tet_layout`` / ``spring_layout``),
so a model edit of a material is seen by the next step.
The contact structs hold the fixed-capacity contact buffers of :mod:`newton_vbd.contacts` and
:mod:`newton_vbd.self_contact`. :class:`ElementFlags` and :class:`ContactFlags` are the keys of
every specialized kernel ("model only what a scene requires").
"""

from typing import NamedTuple

import warp as wp
from newton import ParticleFlags

MODULE_OPTIONS = {"enable_backward": False}

# The convergence record (newton_vbd.convergence): one float64 row per iteration.
ENERGY, RESIDUAL_SQ, FLOOR_SQ = 0, 1, 2  # columns of a record row
COLUMNS = 3

ROUNDOFF = 1.0
"""Multiple of eps₃₂ (m/h² + tr H/3)(‖x‖ + ‖y‖) below which a vertex's float32 residual is rounding noise."""

EPS32 = 1.1920929e-07


class ElementFlags(NamedTuple):
    """Which element kinds a model has, and the triangles' energy model; the key of every
    specialized kernel."""

    springs: bool
    triangles: bool
    bending: bool
    tets: bool
    membrane: str
    """``VBDConfig.membrane`` when ``triangles``, else "" (a scene without triangles shares its kernels)."""
    aero: bool = False
    """Triangles with aerodynamic drag or lift (:mod:`newton_vbd.energies.aero`)."""

    def describe(self) -> str:
        kinds = [
            f"triangles_{self.membrane}" if name == "triangles" else name
            for name, present in self._asdict().items()
            if name != "membrane" and present
        ]
        return "+".join(kinds) if kinds else "particles"


@wp.func
def world_gravity(world: int, gravity: wp.array[wp.vec3]) -> wp.vec3:
    """The gravity of ``world``; world −1 (global) uses the last entry (Newton's ``Model.gravity``)."""
    if world < 0:
        return gravity[gravity.shape[0] - 1]
    return gravity[world]


@wp.func
def is_free(i: int, mass: wp.array[float], flags: wp.array[wp.int32]) -> bool:
    """A particle is simulated when it has mass and its ACTIVE flag is set; others are fixed."""
    return mass[i] > 0.0 and (flags[i] & ParticleFlags.ACTIVE) != 0


@wp.func
def pack_element_corner(element: int, corner: int) -> int:
    """One int32 per incidence: ``element * 4 + corner`` (corner < 4 for every kind)."""
    return element * 4 + corner


@wp.func
def element_corner(packed: wp.int32):
    """(element, corner) of an entry made by :func:`pack_element_corner`."""
    return packed >> 2, packed & 3


SLICE_WIDTH = 32
"""Vertices per slice of the sliced adjacency layout (``VBDConfig.adjacency_layout="sliced"``): a warp."""


@wp.struct
class Adjacency:
    """CSR list of ``element * 4 + corner`` per vertex (see :func:`newton_vbd.topology.build_adjacency`),
    and with ``VBDConfig.adjacency_layout="sliced"`` the same lists sliced (SELL-C,
    :func:`newton_vbd.topology.build_sliced_adjacency`): the k-th entry of vertex i at
    ``sliced_begin[i] + k * SLICE_WIDTH`` (< ``sliced_end[i]``), so the k-th entries of the 32
    consecutive vertices of a slice of a color are 32 consecutive words; empty in the CSR layout."""

    offsets: wp.array[wp.int32]
    entries: wp.array[wp.int32]
    sliced_begin: wp.array[wp.int32]  # (n,)
    sliced_end: wp.array[wp.int32]  # (n,) sliced_begin + degree * SLICE_WIDTH
    sliced_entries: wp.array[wp.int32]  # per slice, its widest vertex's degree × SLICE_WIDTH words


@wp.struct
class SpringRecord:
    """One spring in one 32-byte record (``VBDConfig.spring_layout="packed"``): 8 + 3 · 4 B and 12 B of
    padding, so record e is the 32-byte sector 32 e of a 64-byte (CPU) or 256-byte (CUDA) aligned
    allocation."""

    indices: wp.vec2i  # the spring's two particles (model.spring_indices)
    rest_length: float  # [m]
    stiffness: float  # k [N/m]
    damping: float  # k_d [N·s/m]
    padding: wp.vec3  # unused: the record fills its sector


@wp.struct
class SpringData:
    indices: wp.array2d[wp.int32]  # (n, 2)
    rest_length: wp.array[float]  # [m]
    stiffness: wp.array[float]  # k [N/m]
    damping: wp.array[float]  # k_d [N·s/m]
    # (n,) the same per spring in one record, with VBDConfig.spring_layout="packed" (an extra copy, read by
    # the one-thread-per-vertex block solve); empty otherwise
    records: wp.array[SpringRecord]


@wp.struct
class TriangleData:
    indices: wp.array2d[wp.int32]  # (n, 3)
    Dm_inv: wp.array[wp.mat22]  # inverse rest shape in the triangle's 2-D frame
    area: wp.array[float]  # rest area [m²]
    materials: wp.array2d[float]  # (n, 5): μ [Pa], λ [Pa], k_d [Pa·s], drag, lift (AeroData's)


@wp.struct
class AeroData:
    indices: wp.array2d[wp.int32]  # (n, 3) = the triangles'
    materials: wp.array2d[float]  # (n, 5) = the triangles': drag k_d [kg/m³] at 3, lift k_l [kg/m³] at 4
    coefficients: wp.array[wp.mat33]  # (n,) D of the step [kg/s], from its start state (energies/aero.py)


@wp.struct
class BendingData:
    indices: wp.array2d[wp.int32]  # (n, 4): o0, o1, v0, v1; o* = -1 on a boundary edge
    rest_angle: wp.array[float]  # θ₀ [rad]
    rest_length: wp.array[float]  # L₀ [m]
    properties: wp.array2d[float]  # (n, 2): k [N·m/rad per m], k_d [N·s per m]


@wp.struct
class TetRecord:
    """One tet in one 64-byte record (``VBDConfig.tet_layout="packed"``): what ``tet_force_hessian``
    reads of it, the rest volume folded into the moduli. 16 + 36 + 12 = 64 B, no padding (every
    member 4-byte aligned), so record e starts at 64 e of a 64-byte (CPU) or 256-byte (CUDA)
    aligned allocation: two 32-byte sectors, half a cache line."""

    indices: wp.vec4i  # the tet's vertices (model.tet_indices)
    Dm_inv: wp.mat33  # inverse rest shape (model.tet_poses)
    moduli: wp.vec3  # V μ [N·m], V λ [N·m], V k_d [N·s·m]: rest volume times model.tet_materials


@wp.struct
class TetData:
    indices: wp.array2d[wp.int32]  # (n, 4)
    Dm_inv: wp.array[wp.mat33]  # inverse rest shape
    rest_volume: wp.array[float]  # V [m³]
    materials: wp.array2d[float]  # (n, 3): μ [Pa], λ [Pa], k_d [Pa·s]
    # (n,) the same per tet in one record, with VBDConfig.tet_layout="packed" (an extra copy, read by the
    # one-thread-per-vertex block solve); empty otherwise
    records: wp.array[TetRecord]


@wp.struct
class Elements:
    """All force elements of a model with their per-vertex adjacency; absent kinds hold empty arrays.

    One ``<kind>`` and one ``<kind>_adj`` field per entry of :data:`newton_vbd.energies.KINDS`.
    """

    springs: SpringData
    springs_adj: Adjacency
    triangles: TriangleData
    triangles_adj: Adjacency
    bending: BendingData
    bending_adj: Adjacency
    tets: TetData
    tets_adj: Adjacency
    aero: AeroData
    aero_adj: Adjacency


@wp.struct
class SweepStage:
    """What a sweep of the particle block solve reads and writes, for the fine vertices
    (:mod:`newton_vbd.particle_solve`) and the coarse levels (:mod:`newton_vbd.coarse`) alike.

    Built once by :class:`newton_vbd.particles.ParticleSystem` (``stage()`` points ``x_prev``,
    ``x`` and ``dt`` at a step's states); a launch copies it by value, so a captured graph keeps
    the arrays it was captured with, as it would keep them as separate arguments. The contacts
    (:class:`ContactData`) stay an argument of their own: their per-step fields are set in place.
    """

    elements: Elements
    mass: wp.array[float]  # the model's particle_mass
    particle_flags: wp.array[wp.int32]  # the model's particle_flags
    in_contact: wp.array[wp.int32]  # (n,) contact slots in use per vertex, or empty (not counted)
    target_displacement: wp.array[wp.vec3]  # y − xᵗ
    x_prev: wp.array[wp.vec3]  # xᵗ
    # Read and written in place: the iterate x and its displacement d = x − xᵗ
    x: wp.array[wp.vec3]
    d: wp.array[wp.vec3]
    dt: float
    det_epsilon: float
    line_search_steps: int


# ---------------------------------------------------------------- contacts


class LayoutFunctions(NamedTuple):
    """An element kind's ``wp.func`` s of :data:`~newton_vbd.energies.KINDS` (signatures there) for one
    layout of its numbers (``energies.spring.spring_functions``, ``energies.tet.tet_functions``), and
    ``force_hessian``'s branch-free twin (``VBDConfig.branch_free``)."""

    energy: object
    force_hessian: object
    coarse_force_hessian: object
    coarse_energy: object
    force_hessian_branch_free: object
    gather: object
    """``wp.func (element, corner, x, x_prev, data) -> the kind's gather struct``: the loads of
    ``force_hessian_branch_free``, whose arithmetic is the kind's gathered force and Hessian
    (``block_unroll``: two elements' loads, then their math)."""


class ContactFlags(NamedTuple):
    """Which contact kinds a solver handles; with :class:`~newton_vbd.particle_solve.ElementFlags`,
    the key of every specialized block-solve kernel (a scene without contacts compiles none).
    Particle–body attachments (:mod:`newton_vbd.energies.attachment`) enter the block solve as
    contacts against a moving body point do, so they are a kind here too."""

    shapes: bool
    self_contact: bool
    attachments: bool = False

    @property
    def any(self) -> bool:
        """Some kind is present: the block solve walks per-vertex contact lists."""
        return self.shapes or self.self_contact or self.attachments

    def describe(self) -> str:
        kinds = [name for name, present in self._asdict().items() if present]
        return "+".join(kinds) if kinds else "none"


NO_CONTACTS = ContactFlags(shapes=False, self_contact=False)


@wp.struct
class ShapeContactData:
    """Particle–shape contacts of the step, ``capacity`` slots per particle (slot = p · capacity + k).

    A full-surface (edge or face) record has a slot at each of its corners; the slot whose
    particle is ``feature[0]`` owns it (counts its energy and reports its force). ``feature`` and
    ``weights`` are empty until full-surface records come (a particle record's are (p, −1, −1) and
    (1, 0, 0): read them with :func:`slot_feature`), ``local`` is empty in a scene without bodies."""

    capacity: int
    count: wp.array[wp.int32]  # (n,) contacts of a particle this step (may exceed capacity)
    point: wp.array[wp.vec3]  # shape surface point at the step start [m], world frame
    velocity: wp.array[wp.vec3]  # shape surface velocity at the point [m/s], world frame
    body: wp.array[wp.int32]  # the shape's body (-1: static)
    local: wp.array[wp.vec3]  # the point in the body frame [m] (where a dynamic body carries it), or empty
    normal: wp.array[wp.vec3]  # unit normal out of the shape, fixed for the step
    material: wp.array[wp.vec4]  # k_c [N/m], k_d [N·s/m], μ, contact distance r [m]
    record: wp.array[wp.int32]  # the slot's index in Newton's Contacts.soft_contact_* (for contact_f)
    feature: wp.array[wp.vec3i]  # the record's soft particles: (p, -1, -1), edge (a, b, -1), face (a, b, c)
    weights: wp.array[wp.vec3]  # their barycentric weights: the contact point is Σ_k weights[k] x[feature[k]]
    color: wp.array[wp.int32]  # (n,) particle colors (an edge or face record's corners in one color: Jacobi)


@wp.func
def slot_feature(shapes: ShapeContactData, slot: int) -> wp.vec3i:
    """The soft particles of a slot's record; (its particle, −1, −1) where no full-surface record came."""
    if shapes.feature.shape[0] == 0:
        return wp.vec3i(slot // shapes.capacity, -1, -1)
    return shapes.feature[slot]


@wp.struct
class SelfContactData:
    """Collision surface and the detected VT / EE pairs, per-vertex and per-edge fixed capacity."""

    triangles: wp.array2d[wp.int32]  # (T, 3) collision triangles
    edges: wp.array2d[wp.int32]  # (E, 2) collision edges
    vt_capacity: int
    vt_count: wp.array[wp.int32]  # (n,) pairs found for a vertex (may exceed vt_capacity)
    vt_triangle: wp.array[wp.int32]  # (n · vt_capacity,) triangle of slot v · vt_capacity + k
    vt_side: wp.array[float]  # (n · vt_capacity,) ±1: the side of the triangle the vertex was on at xᵗ
    corner_capacity: int
    corner_count: wp.array[wp.int32]  # (n,) VT pairs in which the vertex is a triangle corner
    corner_entries: wp.array[wp.int32]  # (n · corner_capacity,) vt_slot · 4 + corner (1..3)
    ee_capacity: int
    ee_count: wp.array[wp.int32]  # (E,) pairs found for an edge (only with higher-numbered edges)
    ee_edge: wp.array[wp.int32]  # (E · ee_capacity,) the other edge of slot e · ee_capacity + k
    ee_side: wp.array[float]  # (E · ee_capacity,) ±1: sign of (p₀ − q₀)·(e₁ × e₂) at xᵗ
    endpoint_capacity: int
    endpoint_count: wp.array[wp.int32]  # (n,) EE pairs in which the vertex is an endpoint
    endpoint_entries: wp.array[wp.int32]  # (n · endpoint_capacity,) ee_slot · 4 + corner (0..3)
    color: wp.array[wp.int32]  # (n,) color of each vertex in the solver's sweep order
    radius: float  # contact thickness r [m]: surfaces are kept r apart
    plain_hessian: int  # 1: corner Hessian weights w_c² (Newton's; VBDConfig.self_contact_jacobi_hessian)
    ke: float  # k_c [N/m] (model.soft_contact_ke)
    kd: float  # [N·s/m] (model.soft_contact_kd)
    mu: float  # friction coefficient (model.soft_contact_mu)


@wp.struct
class AttachmentData:
    """Particle–body attachments (Newton's ``model.attachment_particle_body_*``, viewed: an edit of
    ``enabled``, ``stiffness`` or ``damping`` is seen by the next step) and each particle's list of them.

    The per-step arrays are written by :class:`newton_vbd.coupling.SoftRigidCoupling`."""

    particle: wp.array[wp.int32]
    body: wp.array[wp.int32]
    local: wp.array[wp.vec3]  # the anchor in the body frame [m]
    stiffness: wp.array[float]  # k [N/m]; +inf: a hard attachment (augmented Lagrangian)
    damping: wp.array[float]  # k_d [N·s/m] of a soft attachment (a hard one ignores it)
    enabled: wp.array[wp.bool]
    anchor: wp.array[wp.vec3]  # where the body's iterate holds the anchor [m], world
    anchor_start: wp.array[wp.vec3]  # where the step-start pose held it [m], world
    rho: wp.array[float]  # a hard attachment's penalty ρ of this step [N/m]; 0 on soft and disabled ones
    rho_max: wp.array[float]  # the most ρ grows to within this step [N/m]
    multiplier: wp.array[wp.vec3]  # a hard attachment's λ [N], world (the force on the body once C = 0)
    offsets: wp.array[wp.int32]  # (n + 1,) CSR by particle
    entries: wp.array[wp.int32]  # attachment indices


@wp.struct
class ContactData:
    """Everything the block solve reads about contacts; absent kinds hold empty arrays."""

    shapes: ShapeContactData
    surface: SelfContactData
    attachments: AttachmentData
    friction_epsilon: float  # ε_v [m/s]: slip speeds below it are smoothed (static friction)


# ---------------------------------------------------------------- soft–rigid coupling


@wp.struct
class BodyCoupling:
    """External point contacts (e.g. from particles) accumulated per body; see the module docstring."""

    wrench: wp.array[wp.spatial_vector]  # (force [N], torque about the COM [N·m]), world
    h_xx: wp.array[wp.mat33]  # Hessian blocks A, B, C (rigid_math conventions)
    h_xt: wp.array[wp.mat33]
    h_tt: wp.array[wp.mat33]
    pose: wp.array[wp.transform]  # body_q when cleared: the linearization point


# ---------------------------------------------------------------- coarse levels


@wp.struct
class CoarseElements:
    """Per coarse degree of freedom (CSR): the elements of one kind its move deforms, with the
    interpolation weight of each element corner (0 for a corner outside its support)."""

    offsets: wp.array[wp.int32]
    entries: wp.array[wp.int32]  # element index
    weights: wp.array[wp.vec4]  # w_a of corners a = 0..3 (unused corners 0)
    # (C,) end of DOF c's deformed elements; the rest of its list, offsets[c + 1] - deformed_end[c]
    # elements whose corners all have one weight, only translates (no energy change) unless a
    # corner is held out of the move at run time.
    deformed_end: wp.array[wp.int32]


@wp.struct
class CoarseLevel:
    """One coarse level (:mod:`newton_vbd.coarse`): coarse DOF c moves fine vertex i by w_ic u_c."""

    support_offsets: wp.array[wp.int32]  # (C + 1,) CSR over the fine vertices a DOF moves
    support_vertices: wp.array[wp.int32]
    support_weights: wp.array[float]  # w_ic > 0
    springs: CoarseElements
    triangles: CoarseElements
    bending: CoarseElements
    tets: CoarseElements
    aero: CoarseElements
