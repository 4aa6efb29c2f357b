"""Coarse levels: a multi-resolution correction of the VBD sweep (``VBDConfig.coarse_levels``).

Gauss–Seidel over vertices moves information one element per sweep, so the smooth, long-range
part of the error (a stretched beam's recoil) takes hundreds of sweeps on stiff or fine meshes.
A coarse degree of freedom (DOF) c moves a group of fine vertices at once, x_i += w_ic u_c,
and solves for its 3-vector u_c the way a vertex does (paper Algorithm 1, lines 7–11), on the
same objective G:

    f_c = Σ_i w_ic f_i                        (the restricted fine force)
    H_c = Σ_i w_ic² m_i/h² I + Σ_e w_eᵀ H_e w_e  (the Galerkin block Pᵀ H P of DOF c)
    u_c = H_c⁻¹ f_c, halved until G decreases

where w_e are the weights of element e's corners. Each element kind gives its block for a
weighted move of all its corners (``<kind>_coarse_force_hessian`` in :mod:`newton_vbd.energies`):
for tets and triangles the move changes F by u (Σ_a w_a m_a)ᵀ, so the block is the corner
formula with m = Σ_a w_a m_a — exact, off-diagonal couplings inside the element included.

**Descent is kept.** Each DOF compares G before and after its move over exactly the terms the
move changes (its support's inertia and the elements it deforms) and halves u_c until G
decreases (at most ``VBDConfig.line_search_steps`` times, else it keeps still). DOFs of one
color share no vertex and no element, so their local decreases add up to a decrease of G:
no coarse move raises G, and no host read is needed (the check is inside the kernel, so the
step stays one capturable graph).

**Coarse space** (built once on the host, NumPy/SciPy): greedy aggregation of the vertex graph
(Vaněk, Mandel, Brezina 1996: a root vertex with its unaggregated neighbours, then the rest
joins its most connected neighbouring aggregate), repeated on the aggregate graph for each
further level; the interpolation to the fine vertices is the product of the levels'
prolongators, each the piecewise-constant one smoothed by one damped-Jacobi pass of its
level's graph Laplacian (``coarse_interpolation="smoothed"``: overlapping, roughly linear
hat functions, which represent a smooth stretch without the staircase of constant pieces),
or left constant (``"constant"``). Fixed vertices carry weight 0 (Dirichlet: the smoothing
lets the weights fall off towards them), aggregation follows only edges inside one world, so
no coarse DOF spans two worlds, and aggregates of one vertex are dropped (the fine solve
already moves it alone).

Vertices in contact this step (any particle–shape, vertex–triangle or edge–edge slot) and
vertices fixed at run time are held out of coarse moves: their weight is taken as 0, so the
contact terms are untouched by a coarse move and the descent check stays exact.

Per iteration, after the fine sweep, each level is swept once, its colors in turn (see
:data:`LEVEL_ORDER` for the order measured).
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp
import warp as wp
from newton import ParticleFlags

from . import coloring
from .energies import KINDS, ElementKind
from .particle_solve import move_vertex, scene_kinds
from .types import MODULE_OPTIONS, CoarseElements, CoarseLevel, ElementFlags, SweepStage

SMOOTHING_OMEGA = 2.0 / 3.0
"""Damped-Jacobi weight of the prolongator smoothing (the usual smoothed-aggregation choice)."""

MIN_WEIGHT = 1.0e-2
"""Composite interpolation weights below this are dropped: they widen a DOF's support (and its
cost) for a move too small to matter; any weights give a valid, descent-checked coarse move."""

UNIT_SNAP = 1.0e-6
"""Weights this close to 1 are set to 1, so an element inside an aggregate is seen to translate
only (its corners' float32 weights exactly equal) and is skipped by the coarse solve."""


# ---------------------------------------------------------------------------------------
# Host side: aggregation, interpolation, element lists, coloring
# ---------------------------------------------------------------------------------------


def _graph(n: int, edges: np.ndarray) -> sp.csr_matrix:
    """Symmetric 0/1 adjacency of ``edges`` (E, 2)."""
    if len(edges) == 0:
        return sp.csr_matrix((n, n))
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    a = (a + a.T).tocsr()
    a.data[:] = 1.0
    return a


def aggregate(graph: sp.csr_matrix, eligible: np.ndarray) -> np.ndarray:
    """Aggregate index per node (−1: not eligible, or alone): greedy aggregation of ``graph``.

    Pass 1 makes every eligible node whose eligible neighbours are all free a root with them;
    pass 2 adds each remaining node to the neighbouring aggregate it has most edges to; pass 3
    groups what is left with its free neighbours. Aggregates of one node are dropped.
    """
    n = graph.shape[0]
    indptr, indices = graph.indptr, graph.indices
    agg = np.full(n, -1, dtype=np.int64)
    count = 0

    def neighbours(i):
        nb = indices[indptr[i] : indptr[i + 1]]
        return nb[eligible[nb]]

    for i in range(n):
        if eligible[i] and agg[i] < 0:
            nb = neighbours(i)
            if not (agg[nb] >= 0).any():
                agg[i] = agg[nb] = count
                count += 1
    joined = agg.copy()
    for i in np.flatnonzero(eligible & (agg < 0)):
        near = agg[neighbours(i)]
        near = near[near >= 0]
        if near.size:
            joined[i] = np.bincount(near).argmax()
    agg = joined
    for i in np.flatnonzero(eligible & (agg < 0)):
        if agg[i] < 0:
            nb = neighbours(i)
            agg[i] = count
            agg[nb[agg[nb] < 0]] = count
            count += 1
    sizes = np.bincount(agg[agg >= 0], minlength=count)
    remap = np.full(count, -1, dtype=np.int64)
    remap[sizes > 1] = np.arange(int(np.count_nonzero(sizes > 1)))
    return np.where(agg >= 0, remap[np.maximum(agg, 0)], -1)


def _smoother(graph: sp.csr_matrix, eligible: np.ndarray) -> sp.csr_matrix:
    """diag(eligible) (I − ω D⁻¹ L), L = D − A the graph Laplacian; ineligible rows are 0."""
    degree = np.asarray(graph.sum(axis=1)).ravel()
    inv = np.where(degree > 0, SMOOTHING_OMEGA / np.maximum(degree, 1.0), 0.0)
    keep = sp.diags(eligible.astype(np.float64))
    s = sp.identity(graph.shape[0], format="csr") - sp.diags(inv) @ (sp.diags(degree) - graph)
    return (keep @ s).tocsr()


def interpolations(
    num_vertices: int, edges: np.ndarray, free: np.ndarray, levels: int, smoothed: bool = True
) -> list[sp.csr_matrix]:
    """The composite interpolation W_ℓ (fine vertices × DOFs of level ℓ) of each level, coarsest last.

    ``edges``: the vertex graph (only edges inside one world); ``free``: vertices that may move.
    Fewer than ``levels`` come back when a level would not coarsen (or has no DOF left).
    """
    graph = _graph(num_vertices, edges)
    eligible = free.astype(bool)
    composite = sp.diags(eligible.astype(np.float64)).tocsr()
    out = []
    for _ in range(levels):
        inside = (sp.diags(eligible.astype(np.float64)) @ graph @ sp.diags(eligible.astype(np.float64))).tocsr()
        inside.eliminate_zeros()
        agg = aggregate(inside, eligible)
        count = int(agg.max()) + 1 if agg.size else 0
        if count == 0 or count >= int(np.count_nonzero(eligible)):
            break
        rows = np.flatnonzero(agg >= 0)
        tentative = sp.csr_matrix((np.ones(rows.size), (rows, agg[rows])), shape=(graph.shape[0], count))
        prolongator = _smoother(graph, eligible) @ tentative if smoothed else tentative
        composite = (composite @ prolongator).tocsr()
        composite.data[np.abs(composite.data) < MIN_WEIGHT] = 0.0
        composite.data[np.abs(composite.data - 1.0) < UNIT_SNAP] = 1.0  # interior of an aggregate: exactly 1
        composite.eliminate_zeros()
        out.append(composite)
        # The next level's graph: aggregates joined by an edge (inside one world, as the edges are).
        graph = (tentative.T @ inside @ tentative).tocsr()
        graph.setdiag(0.0)
        graph.eliminate_zeros()
        graph.data[:] = 1.0
        eligible = np.ones(count, dtype=bool)
    return out


class HostLevel:
    """One level's arrays (NumPy): supports, per-kind element lists with corner weights, colors."""

    def __init__(self, weights: sp.csr_matrix, topology, active: dict[str, np.ndarray]):
        n, count = weights.shape
        self.count = count
        by_dof = weights.tocsc()
        by_dof.sort_indices()
        self.support_offsets = by_dof.indptr.astype(np.int32)
        self.support_vertices = by_dof.indices.astype(np.int32)
        self.support_weights = by_dof.data.astype(np.float32)
        padded = sp.vstack([weights, sp.csr_matrix((1, count))]).tocsr()  # row n: a missing corner (−1)
        self.elements: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        conflict = (weights.T @ weights).tocsr()  # DOFs sharing a vertex
        for kind in KINDS:
            rows_all = topology.elements(kind.name)
            ids = np.flatnonzero(active[kind.name]) if rows_all.shape[0] else np.zeros(0, np.int64)
            rows = np.where(rows_all[ids] >= 0, rows_all[ids], n)
            corner_w = [padded[rows[:, a]].tocoo() for a in range(kind.corners)]
            pattern = sum((abs(m) for m in corner_w), sp.csr_matrix((ids.size, count))).tocsc()
            pattern.sort_indices()
            pattern.data[:] = 1.0
            # Pairs (element, DOF) in DOF-major order: column c of ``pattern`` is DOF c's list.
            dof = np.repeat(np.arange(count), np.diff(pattern.indptr))
            elem = pattern.indices.astype(np.int64)
            keys = dof * max(ids.size, 1) + elem
            w = np.zeros((keys.size, 4), dtype=np.float32)
            for a, m in enumerate(corner_w):
                k = m.col.astype(np.int64) * max(ids.size, 1) + m.row
                w[np.searchsorted(keys, k), a] = m.data
            # Per DOF, the elements it deforms first, then those it only translates (every
            # corner of one weight, exactly: F, and so E, does not change).
            rigid = np.all(w[:, : kind.corners] == w[:, :1], axis=1) & kind.translation_invariant
            order = np.lexsort((rigid, dof))
            deformed_end = pattern.indptr[:-1] + np.bincount(dof[~rigid], minlength=count)
            self.elements[kind.name] = (
                pattern.indptr.astype(np.int32),
                ids[elem[order]].astype(np.int32),
                w[order],
                deformed_end.astype(np.int32),
            )
            conflict = conflict + (pattern.T @ pattern)
        conflict = sp.triu(conflict, k=1).tocoo()
        edges = np.stack([conflict.row, conflict.col], axis=1).astype(np.int64)
        colors = coloring.fewest_colors(count, edges) if count else np.zeros(0, np.int32)
        self.colors = [g.astype(np.int32) for g in coloring.colors_to_groups(colors) if len(g)]


def _upload(level: HostLevel, device) -> CoarseLevel:
    out = CoarseLevel()
    out.support_offsets = wp.array(level.support_offsets, dtype=wp.int32, device=device)
    out.support_vertices = wp.array(level.support_vertices, dtype=wp.int32, device=device)
    out.support_weights = wp.array(level.support_weights, dtype=float, device=device)
    for name, (offsets, entries, weights, deformed_end) in level.elements.items():
        ce = CoarseElements()
        ce.offsets = wp.array(offsets, dtype=wp.int32, device=device)
        ce.deformed_end = wp.array(deformed_end, dtype=wp.int32, device=device)
        ce.entries = wp.array(entries, dtype=wp.int32, device=device)
        ce.weights = wp.array(weights, dtype=wp.vec4, device=device)
        setattr(out, name, ce)
    return out


# ---------------------------------------------------------------------------------------
# Device side: the coarse block solve
# ---------------------------------------------------------------------------------------


@wp.struct
class CoarseWalk:
    """The share of coarse DOF ``dof`` one thread gathers: every ``lanes``-th entry from the
    ``lane``-th; ``any_held``: a vertex of its support is held (then its elements' held corners are
    zeroed, and the elements it only translates are visited too)."""

    dof: int
    lane: int
    lanes: int
    any_held: bool


@wp.func
def coarse_walk(dof: int, lane: int, lanes: int, any_held: bool) -> CoarseWalk:
    walk = CoarseWalk()
    walk.dof = dof
    walk.lane = lane
    walk.lanes = lanes
    walk.any_held = any_held
    return walk


@wp.func
def _held(i: int, mass: wp.array[float], flags: wp.array[wp.int32], in_contact: wp.array[wp.int32]) -> bool:
    """Vertex i takes no part in coarse moves: fixed (now), or in contact this step."""
    if mass[i] <= 0.0 or (flags[i] & ParticleFlags.ACTIVE) == 0:
        return True
    if in_contact.shape[0] > 0:
        return in_contact[i] > 0
    return False


@wp.func
def _held_in(i: int, stage: SweepStage) -> bool:
    """:func:`_held` of the stage's vertex i."""
    return _held(i, stage.mass, stage.particle_flags, stage.in_contact)


@wp.func
def _held_out(e: int, w: wp.vec4, indices: wp.array2d[wp.int32], stage: SweepStage) -> wp.vec4:
    """Element e's corner weights with every held corner at 0 (called only when the DOF's support has
    one: otherwise every corner outside the support has weight 0 already)."""
    out = wp.vec4(w)
    for a in range(indices.shape[1]):
        v = indices[e, a]
        if out[a] != 0.0 and v >= 0:
            if _held_in(v, stage):
                out[a] = 0.0
    return out


@wp.func
def _springs_of(level: CoarseLevel):
    return level.springs


@wp.func
def _triangles_of(level: CoarseLevel):
    return level.triangles


@wp.func
def _bending_of(level: CoarseLevel):
    return level.bending


@wp.func
def _tets_of(level: CoarseLevel):
    return level.tets


@wp.func
def _aero_of(level: CoarseLevel):
    return level.aero


_LEVEL_VIEWS = {
    "springs": _springs_of,
    "triangles": _triangles_of,
    "bending": _bending_of,
    "tets": _tets_of,
    "aero": _aero_of,
}


@functools.cache
def _kind_terms(kind: ElementKind):
    """wp.funcs (force_hessian, energy) summing one kind's elements of a coarse DOF, held corners at weight 0."""
    view, of_level = kind.view, _LEVEL_VIEWS[kind.name]
    force_hessian, energy = kind.coarse_force_hessian, kind.coarse_energy

    @wp.func
    def entries(walk: CoarseWalk, level: CoarseLevel):
        """The level's entries of this kind and the range of them the walk visits: its DOF's deformed
        elements, and the translated-only ones too when a corner may be held."""
        ce = of_level(level)
        end = ce.deformed_end[walk.dof]
        if walk.any_held:
            end = ce.offsets[walk.dof + 1]
        return ce, ce.offsets[walk.dof] + walk.lane, end

    @wp.func
    def add_force_hessian(
        walk: CoarseWalk, level: CoarseLevel, stage: SweepStage, f: wp.vec3, h: wp.mat33, energy: float
    ):
        data, adj = view(stage.elements)
        ce, begin, end = entries(walk, level)
        f_sum = wp.vec3(f)
        h_sum = wp.mat33(h)
        e_sum = float(energy)
        for k in range(begin, end, walk.lanes):
            e = ce.entries[k]
            w = ce.weights[k]
            if walk.any_held:
                w = _held_out(e, w, data.indices, stage)
            fe, he, ee = force_hessian(e, w, stage.x, stage.x_prev, data, stage.dt)
            f_sum += fe
            h_sum += he
            e_sum += ee
        return f_sum, h_sum, e_sum

    @wp.func
    def add_energy(walk: CoarseWalk, u: wp.vec3, level: CoarseLevel, stage: SweepStage, total: float) -> float:
        data, adj = view(stage.elements)
        ce, begin, end = entries(walk, level)
        out = float(total)
        for k in range(begin, end, walk.lanes):
            e = ce.entries[k]
            w = ce.weights[k]
            if walk.any_held:
                w = _held_out(e, w, data.indices, stage)
            out += energy(e, w, u, stage.x, stage.x_prev, data, stage.dt)
        return out

    return add_force_hessian, add_energy


@wp.func
def _no_force_hessian(walk: CoarseWalk, level: CoarseLevel, stage: SweepStage, f: wp.vec3, h: wp.mat33, energy: float):
    return f, h, energy


@wp.func
def _no_energy(walk: CoarseWalk, u: wp.vec3, level: CoarseLevel, stage: SweepStage, total: float) -> float:
    return total


@functools.cache
def _sum_terms(kinds: tuple[ElementKind, ...]):
    """wp.funcs (force_hessian, energy) continuing their running sums over every kind of ``kinds``, in
    order: a chain of closures, not a ``wp.static`` loop over a tuple, so that every kind's functions
    enter the kernel's cache hash (see ``particle_solve._sum_force_hessian``)."""
    if not kinds:
        return _no_force_hessian, _no_energy
    (head_fh, head_e), (term_fh, term_e) = _sum_terms(kinds[:-1]), _kind_terms(kinds[-1])

    @wp.func
    def add_force_hessian(
        walk: CoarseWalk, level: CoarseLevel, stage: SweepStage, f: wp.vec3, h: wp.mat33, energy: float
    ):
        f1, h1, e1 = head_fh(walk, level, stage, f, h, energy)
        f2, h2, e2 = term_fh(walk, level, stage, f1, h1, e1)
        return f2, h2, e2

    @wp.func
    def add_energy(walk: CoarseWalk, u: wp.vec3, level: CoarseLevel, stage: SweepStage, total: float) -> float:
        head = head_e(walk, u, level, stage, total)
        return term_e(walk, u, level, stage, head)

    return add_force_hessian, add_energy


@wp.func
def gather_inertia(c: int, lane: int, lanes: int, level: CoarseLevel, stage: SweepStage):
    """This lane's share of the inertia's restricted force and block scale, and its held count."""
    inv_h2 = 1.0 / (stage.dt * stage.dt)
    f = wp.vec3(0.0)
    h_inertia = float(0.0)
    held = int(0)
    for k in range(level.support_offsets[c] + lane, level.support_offsets[c + 1], lanes):
        i = level.support_vertices[k]
        if _held_in(i, stage):
            held += 1
        else:
            w = level.support_weights[k]
            s = stage.mass[i] * inv_h2
            f -= (w * s) * (stage.d[i] - stage.target_displacement[i])
            h_inertia += w * w * s
    return f, h_inertia, held


@wp.func
def move_support(c: int, lane: int, lanes: int, u: wp.vec3, level: CoarseLevel, stage: SweepStage):
    """Move this lane's share of DOF c's support by u (its held vertices stay)."""
    for k in range(level.support_offsets[c] + lane, level.support_offsets[c + 1], lanes):
        i = level.support_vertices[k]
        if not _held_in(i, stage):
            move_vertex(i, stage.d[i] + level.support_weights[k] * u, stage)


COARSE_LANES = 64
"""Threads per coarse DOF on a GPU (:func:`make_coarse_solve_kernel` with ``lanes=True``): a DOF
gathers from hundreds of elements, and a level has only tens to hundreds of DOFs per color."""


@functools.cache
def make_coarse_solve_kernel(flags: ElementFlags, lanes: bool = False):
    """The per-color solve of one coarse level for a scene's element kinds (see the module docstring).

    ``lanes=False``: one thread per DOF (``wp.launch``). ``lanes=True``: launched with
    ``wp.launch_tiled(dim=[color size], block_dim=lanes)``; lane l of DOF c's block gathers every
    lanes-th support vertex and element entry from the l-th, tile sums reduce the shares (and each
    trial energy of the descent check), every lane takes the same step, and each lane moves its
    share of the support. Both sum in the same order for one lane, so on the CPU (``block_dim``
    1) the two are bitwise equal (``tests/test_coarse.py``).
    """
    sum_force_hessian, sum_energy = _sum_terms(scene_kinds(flags))

    def coarse_solve(
        # Model and state in (the stage's x and d are read and written in place):
        color_dofs: wp.array[wp.int32],
        level: CoarseLevel,
        stage: SweepStage,
    ):
        if wp.static(lanes):
            v, lane = wp.tid()
            count = wp.block_dim()
        else:
            v = wp.tid()
            lane = int(0)
            count = int(1)
        c = color_dofs[v]
        f_inertia, h_inertia, held = gather_inertia(c, lane, count, level, stage)
        if wp.static(lanes):
            f_inertia = wp.tile_sum(wp.tile(f_inertia, preserve_type=True))[0]
            h_inertia = wp.tile_sum(wp.tile(h_inertia))[0]
            held = wp.tile_sum(wp.tile(held))[0]
        walk = coarse_walk(c, lane, count, held > 0)
        # g0: the energy of the elements the move deforms, before it
        f_e, h_e, g0 = sum_force_hessian(walk, level, stage, wp.vec3(0.0), wp.mat33(0.0), 0.0)
        if wp.static(lanes):
            f_e = wp.tile_sum(wp.tile(f_e, preserve_type=True))[0]
            h_e = wp.tile_sum(wp.tile(h_e, preserve_type=True))[0]
            g0 = wp.tile_sum(wp.tile(g0))[0]
        f = f_inertia + f_e
        h = h_inertia * wp.identity(n=3, dtype=float) + h_e
        scale = wp.trace(h) / 3.0
        if scale <= 0.0 or wp.abs(wp.determinant(h)) <= stage.det_epsilon * scale * scale * scale:
            return  # every lane alike: the sums are the block's
        u = wp.inverse(h) * f
        # Descent check on the terms the move changes: its elements and its support's inertia.
        accepted = int(0)
        for _ in range(stage.line_search_steps):
            if accepted == 0:
                # Σ_i ½ m_i/h² (‖r_i + w_i u‖² − ‖r_i‖²), r = d − (y − xᵗ): the inertia's exact change.
                change = 0.5 * h_inertia * wp.dot(u, u) - wp.dot(f_inertia, u)
                g = sum_energy(walk, u, level, stage, 0.0)
                if wp.static(lanes):
                    g = wp.tile_sum(wp.tile(g))[0]
                if change + (g - g0) < 0.0:
                    accepted = 1
                else:
                    u = 0.5 * u
        if accepted == 0:
            return
        move_support(c, lane, count, u, level, stage)

    key = f"vbd_coarse_solve_{flags.describe().replace('+', '_')}" + ("_lanes" if lanes else "")
    return wp.kernel(coarse_solve, name=key, module="unique", module_options=MODULE_OPTIONS)


LEVEL_ORDER = "finest_first"
"""Order of the levels after each fine sweep (:func:`level_order`): finest first. Measured with two
levels on the stretched beam (benchmarks/RESULTS.md): 24 / 34 iterations to 1e-3 soft / stiff,
against 35 / 190 coarsest first and 27 / 143 for a V ("v", three levels)."""


def level_order(levels: int, order: str) -> list[int]:
    """The level indices (0 = finest) swept after each fine sweep, in turn."""
    down = list(range(levels))
    if order == "coarsest_first":
        return down[::-1]
    if order == "finest_first":
        return down
    if order == "v":
        return down + down[-2::-1]
    if order == "w":
        return down + down[::-1]
    raise ValueError(f"unknown coarse level order {order!r}")


class CoarseSpace:
    """The coarse levels of a :class:`~newton_vbd.particles.ParticleSystem` and their sweep."""

    def __init__(self, model, topology, active: dict[str, np.ndarray], flags: ElementFlags, config, device):
        self.device, self.config = device, config
        n = int(model.particle_count)
        mass = model.particle_mass.numpy()
        pflags = model.particle_flags.numpy()
        free = (mass > 0.0) & ((pflags & int(ParticleFlags.ACTIVE)) != 0)
        edges = coloring.graph_edges(topology.restricted(active))
        world = model.particle_world.numpy()
        if len(edges):
            edges = edges[world[edges[:, 0]] == world[edges[:, 1]]]
        self.weights = interpolations(
            n, edges, free, config.coarse_levels, smoothed=config.coarse_interpolation == "smoothed"
        )
        self.host_levels = [HostLevel(w, topology, active) for w in self.weights]
        self.levels = [_upload(level, device) for level in self.host_levels]
        self.colors = [[wp.array(g, dtype=wp.int32, device=device) for g in lv.colors] for lv in self.host_levels]
        self.flags = flags
        self.kernel = make_coarse_solve_kernel(flags)
        self.lanes = COARSE_LANES if wp.get_device(device).is_cuda and config.block_lanes >= 2 else 0
        self.lane_kernel = make_coarse_solve_kernel(flags, lanes=True) if self.lanes else None
        self.order = level_order(len(self.levels), LEVEL_ORDER)

    @property
    def dof_counts(self) -> list[int]:
        """Coarse DOFs per level, finest first."""
        return [lv.count for lv in self.host_levels]

    def sweep(self, system, state_in, state_out, dt: float, lanes: int | None = None) -> None:
        """One block-descent sweep of every level, each color in turn (launches only).

        ``lanes``: threads per DOF, default :attr:`lanes` (:data:`COARSE_LANES` on a GPU with
        ``VBDConfig.block_lanes`` ≥ 2, else 0: one thread per DOF)."""
        lanes = self.lanes if lanes is None else lanes
        stage = system.stage(state_in, state_out, dt)
        for index in self.order:
            level = self.levels[index]
            for dofs in self.colors[index]:
                args = dict(inputs=[dofs, level, stage], device=self.device)
                if lanes:
                    kernel = self.lane_kernel or make_coarse_solve_kernel(self.flags, lanes=True)
                    wp.launch_tiled(kernel, dim=[dofs.shape[0]], block_dim=lanes, **args)
                else:
                    wp.launch(self.kernel, dim=dofs.shape[0], **args)
