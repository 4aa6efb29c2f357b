"""The split block solve (``VBDConfig.block_split``, on by default on CUDA for the membrane cloth; issue 32 item 3).

The one-thread-per-vertex solve (:func:`newton_vbd.particle_solve.make_block_solve_kernel`) has
each thread walk its vertex's ~15 incident element corners in turn: on a color that fits the
card at once its time is one thread's chain of dependent loads and arithmetic, ~37 µs a color
on an H100 whatever the color's size (``benchmarks/RESULTS.md``, "where a step's GPU time goes").
The split solve spreads that walk over the card in two launches per color:

1. **corners**: one thread per (row r, vertex j) of the color. Row 0's thread sums the first
   ``prefix`` (``VBDConfig.block_split_prefix``) incident element corners of the color's j-th
   vertex in the serial walk's order (kind by kind in table order, each kind's entries in adjacency
   order), each corner's force and 3×3 Hessian block from the kind's own ``*_force_hessian`` (the
   function the serial walk calls; its first loads issued at once, :func:`_eager`); row r ≥ 1's
   thread computes corner ``prefix + r - 1`` alone, into its kind's slot rows: a rank-one kind's
   (bending: ``s g gᵀ`` and ``c g``) as its parts (c, s, g), 5 floats, from the kind's
   ``force_hessian_parts`` (``force_hessian`` is its ``expand`` of them), another kind's as 9 floats;
2. **vertices**: one thread per vertex of the color sums row 0, then each kind's slots in k's order
   (a rank-one slot expanded by the kind's own ``expand``), so the sums are the serial walk's
   additions in its order (row 0 is the walk's first ``prefix`` additions; adding it to a zero is
   exact, since a running sum from +0 is never -0) and bitwise the serial kernel's on the CPU, and
   finishes with the serial kernel's own update
   (:func:`newton_vbd.particle_solve.make_vertex_update`: contacts, residual, Newton step, line
   search, move).

The column layout (:class:`SplitColumnSlots`: slot ``row * n + j`` of the color's j-th vertex,
float arrays per component) makes consecutive threads of either pass touch consecutive slots: both
passes' loads and stores are coalesced. Every kind's corner Hessian is exactly symmetric as computed
(sums of scaled outer products ``a aᵀ`` and identities, whose (r, c) and (c, r) entries are the same
operations on the same operands), so a 9-float slot holds the block's upper triangle and its sums are
the full blocks' sums, bitwise (``tests/test_split.py`` checks it on every kind). Built at
construction (host work once): per color and vertex, where its entries of each kind lie in that
kind's CSR adjacency (:class:`SplitColumns`: pass 1 reads the entries from the CSR the other paths
read, no copy of it); slot rows for the largest color (per kind, the most entries of a vertex past
the prefix). The launches read and allocate nothing on the host (graph-capturable).

Memory (issue 32 item 2, measured on the CPU, gpu_speed's 68,265-vertex membrane cloth: ≤ 6
triangles and ≤ 12 bending corners a vertex): the default prefix, 6 (a vertex's triangles), leaves 12
bending rows, 85.6 B/vertex (slots 69.6, ranges 16), ours 289 against Newton's 196 (1.47×); prefix 1
takes 131 (ours 334). Before the prefix, the rank-one slots and the CSR reads, 9 floats a slot of
every entry and a (depth, n) table of the entries (a copy of the CSR, 72 B/vertex) took ours to 451.
Measured on an H200 (``benchmarks/RESULTS.md``, "the split's variants"): the column layout with the
eager loads was the fastest of the variants tried (AoS slots, register caps, the slot sum first).
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp
from newton import ParticleFlags

from .energies import ElementKind
from .particle_solve import make_vertex_update, scene_kinds, solve_kernel_suffix
from .types import (
    MODULE_OPTIONS,
    NO_CONTACTS,
    BendingData,
    ContactData,
    ContactFlags,
    ElementFlags,
    Elements,
    SweepStage,
    TriangleData,
    element_corner,
)


@functools.cache
def _eager(kind: ElementKind, parts: bool = False):
    """The kind's ``force_hessian`` (``parts``: its ``force_hessian_parts``) with its first loads
    unconditional (pass 1's), or the kind's own where there is no such wrapper.

    The kinds' functions branch right after their first load and the compiler issues no load across a
    branch, so a corner waits on dependent loads one at a time: bending loads its o0, tests it, loads
    o1, tests it, loads v0 and v1, then the four positions (entry → o0 → o1 → v0, v1 → x: four waits
    after the entry); the membrane loads μ, tests it, then its corner indices and D_m⁻¹, then the
    positions (three). The wrappers load every index (and the membrane's μ and λ) at once and take
    the same early exit on them, then call the kind's own function, whose loads of the same
    addresses the compiler reuses (no store comes between): entry → indices → x, two waits. The
    values are the kind's own: the wrappers' exit also on a negative v0, v1 or triangle index, which
    a valid model has none of (the kind's own function would read x out of bounds there)."""
    force_hessian = kind.force_hessian_parts if parts else kind.force_hessian
    if kind.name == "bending":

        @wp.func
        def bending_eager(
            element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
        ):
            i0 = data.indices[element, 0]
            i1 = data.indices[element, 1]
            i2 = data.indices[element, 2]
            i3 = data.indices[element, 3]
            if wp.min(wp.min(i0, i1), wp.min(i2, i3)) < 0:  # a boundary edge (o0 or o1 = -1): no bending
                return wp.vec3(0.0), wp.mat33(0.0)
            return force_hessian(element, corner, x, x_prev, data, dt)

        @wp.func
        def bending_eager_parts(
            element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: BendingData, dt: float
        ):
            i0 = data.indices[element, 0]
            i1 = data.indices[element, 1]
            i2 = data.indices[element, 2]
            i3 = data.indices[element, 3]
            if wp.min(wp.min(i0, i1), wp.min(i2, i3)) < 0:  # the parts of no bending: (0, 0, 0) expands to zeros
                return 0.0, 0.0, wp.vec3(0.0)
            return force_hessian(element, corner, x, x_prev, data, dt)

        return bending_eager_parts if parts else bending_eager
    if kind.name == "triangles" and not parts:

        @wp.func
        def membrane_eager(
            element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
        ):
            mu = data.materials[element, 0]
            lam = data.materials[element, 1]
            i0 = data.indices[element, 0]
            i1 = data.indices[element, 1]
            i2 = data.indices[element, 2]
            # μ = λ = 0 (a disabled or torn triangle) is the kind's own early exit: |μ| + |λ| = 0 exactly then.
            if wp.abs(mu) + wp.abs(lam) == 0.0 or wp.min(wp.min(i0, i1), i2) < 0:
                return wp.vec3(0.0), wp.mat33(0.0)
            return force_hessian(element, corner, x, x_prev, data, dt)

        return membrane_eager
    return force_hessian


def rank_one(kind: ElementKind) -> bool:
    """Whether the split stores ``kind``'s slots as rank-one parts (c, s, g): 5 floats, not 9."""
    return kind.force_hessian_parts is not None


@wp.struct
class SplitColumns:
    """One color's entry ranges, per vertex and kind, into each kind's CSR adjacency: the column index k
    of the color's j-th vertex runs over its entries kind by kind in table order, each kind's in
    adjacency order (the serial walk's order); kind q holds k in [ends[q - 1, j], ends[q, j]) (from 0
    for q = 0; ends[last, j] = the vertex's count), and its entry k is at ``base[q, j] + k`` of kind q's
    CSR entries (``base[q, j]`` = the vertex's CSR offset less the kind's first k)."""

    ends: wp.array2d[wp.int32]  # (scene kinds, n)
    base: wp.array2d[wp.int32]  # (scene kinds, n)


@wp.struct
class SplitColumnSlots:
    """The slots of the color being solved, slot ``row * n + j`` of a row for the color's j-th vertex.
    ``v``: a force (rows 0-2) and its Hessian block's upper triangle (rows 3-8: (0, 0), (0, 1), (0, 2),
    (1, 1), (1, 2), (2, 2)), 9 float arrays (the block is symmetric, module docstring): row 0 the sum of
    a vertex's first ``prefix`` entries, then each full kind's rows. ``c``: a rank-one kind's parts (c,
    s, g) of ``c g`` and ``s g gᵀ``, 5 float arrays. ``rows[q]``: the first row of kind q's entries after
    the prefix, in its kind's array; row ``rows[q] + k - max(start, prefix)`` holds its entry k."""

    v: wp.array2d[float]  # (9, full rows * n of the largest color)
    c: wp.array2d[float]  # (5, rank-one rows * n of the largest color)
    rows: wp.array[wp.int32]  # (scene kinds,)


@functools.cache
def _column_position(count: int):
    """wp.func (k, j, color) -> (q, p, start): the kind q of entry k of the color's j-th vertex, its
    position p in that kind's CSR entries and the kind's first k there, for ``count`` scene kinds.
    Every ends and base load is issued before any branch (selects), so the entry's own load waits on
    one coalesced load, not on a chain of them."""

    @wp.func
    def column_position(k: int, j: int, color: SplitColumns):
        q = int(0)
        p = color.base[0, j] + k
        start = int(0)
        for s in range(1, wp.static(count)):
            first = color.ends[s - 1, j]
            later = k >= first
            q = wp.where(later, s, q)
            p = wp.where(later, color.base[s, j] + k, p)
            start = wp.where(later, first, start)
        return q, p, start

    return column_position


@wp.func
def _no_prefix_walk(
    j: int,
    prefix: int,
    color: SplitColumns,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    elements: Elements,
    dt: float,
    f: wp.vec3,
    h: wp.mat33,
):
    return f, h


@functools.cache
def _prefix_walk(kinds_: tuple[ElementKind, ...]):
    """wp.func (j, prefix, color, x, x_prev, elements, dt, f, h) -> (f, h) plus the color's j-th vertex's
    entries k < ``prefix``, kind by kind in table order, each kind's in adjacency order (the serial
    walk's first additions): row 0 of pass 1. A loop per kind, as the serial walk's, with no per-entry
    dispatch; a chain of closures, as :func:`newton_vbd.particle_solve._sum_force_hessian`, for Warp's cache
    hash."""
    if not kinds_:
        return _no_prefix_walk
    head, kind, q = _prefix_walk(kinds_[:-1]), kinds_[-1], len(kinds_) - 1
    view, force_hessian, previous = kind.view, _eager(kind), max(q - 1, 0)

    @wp.func
    def prefix_walk(
        j: int,
        prefix: int,
        color: SplitColumns,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        f: wp.vec3,
        h: wp.mat33,
    ):
        f_sum, h_sum = head(j, prefix, color, x, x_prev, elements, dt, f, h)
        start = int(0)
        if wp.static(q > 0):
            start = color.ends[wp.static(previous), j]
        end = wp.min(color.ends[wp.static(q), j], prefix)
        base = color.base[wp.static(q), j]
        data, adj = view(elements)
        for k in range(start, end):
            element, corner = element_corner(adj.entries[base + k])
            fe, he = force_hessian(element, corner, x, x_prev, data, dt)
            f_sum += fe
            h_sum += he
        return f_sum, h_sum

    return prefix_walk


@wp.func
def _store_slot(slots: SplitColumnSlots, t: int, f: wp.vec3, h: wp.mat33):
    v = slots.v
    v[0, t] = f[0]
    v[1, t] = f[1]
    v[2, t] = f[2]
    v[3, t] = h[0, 0]
    v[4, t] = h[0, 1]
    v[5, t] = h[0, 2]
    v[6, t] = h[1, 1]
    v[7, t] = h[1, 2]
    v[8, t] = h[2, 2]


@wp.func
def _no_column_store(
    q: int,
    p: int,
    t: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    elements: Elements,
    dt: float,
    slots: SplitColumnSlots,
):
    return


@functools.cache
def _column_store(kinds_: tuple[ElementKind, ...]):
    """wp.func (q, p, t, x, x_prev, elements, dt, slots): entry p of kind q's CSR adjacency into slot t
    of its kind's array (q indexes ``kinds_``; through the kind's :func:`_eager` wrapper): a full kind's
    (f, H) into ``v``, a rank-one kind's parts into ``c``. A chain of closures, as :func:`_prefix_walk`."""
    if not kinds_:
        return _no_column_store
    head, kind, index = _column_store(kinds_[:-1]), kinds_[-1], len(kinds_) - 1
    view, parts = kind.view, rank_one(kind)
    force_hessian = _eager(kind, parts)

    @wp.func
    def column_store(
        q: int,
        p: int,
        t: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        slots: SplitColumnSlots,
    ):
        if q == wp.static(index):
            data, adj = view(elements)
            element, corner = element_corner(adj.entries[p])
            if wp.static(parts):
                c, s, g = force_hessian(element, corner, x, x_prev, data, dt)
                w = slots.c
                w[0, t] = c
                w[1, t] = s
                w[2, t] = g[0]
                w[3, t] = g[1]
                w[4, t] = g[2]
            else:
                f, h = force_hessian(element, corner, x, x_prev, data, dt)
                _store_slot(slots, t, f, h)
        else:
            head(q, p, t, x, x_prev, elements, dt, slots)

    return column_store


@functools.cache
def make_split_corner_kernel(flags: ElementFlags):
    """Pass 1: one thread per (r, vertex j) of a color (``(1 + depth - prefix) * n`` threads). Row 0: the
    running sum of the vertex's first ``prefix`` entries, in order (the serial walk's first additions:
    a shorter walk), into slot j of ``v``; r >= 1: entry k = ``prefix + r - 1`` alone (the threads past
    a vertex's count do nothing), into its kind's row (``SplitColumnSlots.rows``)."""
    kinds_ = scene_kinds(flags)
    prefix_walk = _prefix_walk(kinds_)
    column_store = _column_store(kinds_)
    column_position = _column_position(len(kinds_))

    def split_corners(color: SplitColumns, stage: SweepStage, prefix: int, slots: SplitColumnSlots):
        t = wp.tid()
        n = color.ends.shape[1]
        r = t // n
        j = t - r * n
        if r == 0:
            zero_f, zero_h = wp.vec3(0.0), wp.mat33(0.0)
            f, h = prefix_walk(j, prefix, color, stage.x, stage.x_prev, stage.elements, stage.dt, zero_f, zero_h)
            _store_slot(slots, j, f, h)
            return
        count = color.ends[color.ends.shape[0] - 1, j]
        k = prefix + r - 1
        # the entry's kind and position before the count's branch: their loads and the count's in flight at once
        q, p, start = column_position(k, j, color)
        if k >= count:
            return
        row = slots.rows[q] + k - wp.max(start, prefix)
        column_store(q, p, row * n + j, stage.x, stage.x_prev, stage.elements, stage.dt, slots)

    key = f"vbd_split_corners_{flags.describe().replace('+', '_')}"
    return wp.kernel(split_corners, name=key, module="unique", module_options=MODULE_OPTIONS)


@wp.func
def _column_slot(slots: SplitColumnSlots, p: int):
    v = slots.v
    f = wp.vec3(v[0, p], v[1, p], v[2, p])
    h01, h02, h12 = v[4, p], v[5, p], v[7, p]
    h = wp.mat33(v[3, p], h01, h02, h01, v[6, p], h12, h02, h12, v[8, p])
    return f, h


@wp.func
def _rank_one_slot(slots: SplitColumnSlots, p: int):
    w = slots.c
    return w[0, p], w[1, p], wp.vec3(w[2, p], w[3, p], w[4, p])


@functools.cache
def _segment_sum(kind: ElementKind):
    """wp.func (j, first, count, n, slots, f, h) -> (f, h) plus slots ``(first + k) * n + j`` of k = 0 ..
    count - 1 of ``kind``'s array, in k's order, four slots loaded at a time before they are added (a
    color of ~17k vertices gives an SM ~4 warps of pass 2: its latency is one thread's chain); a
    rank-one kind's parts expanded by the kind's own ``expand`` (the serial walk's operations)."""
    if rank_one(kind):
        expand = kind.expand

        @wp.func
        def rank_one_sum(j: int, first: int, count: int, n: int, slots: SplitColumnSlots, f: wp.vec3, h: wp.mat33):
            f_sum = wp.vec3(f)
            h_sum = wp.mat33(h)
            groups = count // 4
            for g in range(groups):
                p = (first + 4 * g) * n + j
                c0, s0, g0 = _rank_one_slot(slots, p)
                c1, s1, g1 = _rank_one_slot(slots, p + n)
                c2, s2, g2 = _rank_one_slot(slots, p + 2 * n)
                c3, s3, g3 = _rank_one_slot(slots, p + 3 * n)
                f0, h0 = expand(c0, s0, g0)
                f_sum += f0
                h_sum += h0
                f1, h1 = expand(c1, s1, g1)
                f_sum += f1
                h_sum += h1
                f2, h2 = expand(c2, s2, g2)
                f_sum += f2
                h_sum += h2
                f3, h3 = expand(c3, s3, g3)
                f_sum += f3
                h_sum += h3
            for k in range(groups * 4, count):
                c4, s4, g4 = _rank_one_slot(slots, (first + k) * n + j)
                f4, h4 = expand(c4, s4, g4)
                f_sum += f4
                h_sum += h4
            return f_sum, h_sum

        return rank_one_sum

    @wp.func
    def full_sum(j: int, first: int, count: int, n: int, slots: SplitColumnSlots, f: wp.vec3, h: wp.mat33):
        f_sum = wp.vec3(f)
        h_sum = wp.mat33(h)
        groups = count // 4
        for g in range(groups):
            p = (first + 4 * g) * n + j
            f0, h0 = _column_slot(slots, p)
            f1, h1 = _column_slot(slots, p + n)
            f2, h2 = _column_slot(slots, p + 2 * n)
            f3, h3 = _column_slot(slots, p + 3 * n)
            f_sum += f0
            h_sum += h0
            f_sum += f1
            h_sum += h1
            f_sum += f2
            h_sum += h2
            f_sum += f3
            h_sum += h3
        for k in range(groups * 4, count):
            f4, h4 = _column_slot(slots, (first + k) * n + j)
            f_sum += f4
            h_sum += h4
        return f_sum, h_sum

    return full_sum


@wp.func
def _no_sum(j: int, prefix: int, color: SplitColumns, slots: SplitColumnSlots, f: wp.vec3, h: wp.mat33):
    return f, h


@functools.cache
def _sum_columns(kinds_: tuple[ElementKind, ...]):
    """wp.func (j, prefix, color, slots, f, h) -> (f, h) plus the color's j-th vertex's slots after the
    prefix, kind by kind in table order (each kind's entries k >= prefix, in k's order): a chain of
    closures, as :func:`_prefix_walk`."""
    if not kinds_:
        return _no_sum
    head, kind, q = _sum_columns(kinds_[:-1]), kinds_[-1], len(kinds_) - 1
    segment_sum, previous = _segment_sum(kind), max(q - 1, 0)

    @wp.func
    def sum_columns(j: int, prefix: int, color: SplitColumns, slots: SplitColumnSlots, f: wp.vec3, h: wp.mat33):
        f_head, h_head = head(j, prefix, color, slots, f, h)
        start = int(0)
        if wp.static(q > 0):
            start = color.ends[wp.static(previous), j]
        first = wp.max(start, prefix)
        count = wp.max(color.ends[wp.static(q), j] - first, 0)
        f_sum, h_sum = segment_sum(j, slots.rows[wp.static(q)], count, color.ends.shape[1], slots, f_head, h_head)
        return f_sum, h_sum

    return sum_columns


@functools.cache
def make_split_vertex_kernel(
    flags: ElementFlags, line_search: bool, contacts: ContactFlags = NO_CONTACTS, sweep_residual: bool = False
):
    """Pass 2: one thread per vertex of a color, its slots summed in order (row 0, then
    :func:`_sum_columns`), then the serial kernel's update.

    The vertex's index is loaded first, the slots (which do not need it) next, then its mass and
    flags together, and the pinned-vertex branch comes after the sum (the compiler moves no load
    above a branch: testing first would wait on index → mass → flags before the first slot load);
    a pinned vertex sums its slots for nothing."""
    vertex_update = make_vertex_update(flags, line_search, contacts, sweep_residual)
    sum_columns = _sum_columns(scene_kinds(flags))

    def split_vertices(
        color_vertices: wp.array[wp.int32],
        color: SplitColumns,
        slots: SplitColumnSlots,
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        prefix: int,
        record_out: wp.array2d[wp.float64],
    ):
        j = wp.tid()
        i = color_vertices[j]
        # Slot j of v holds the first `prefix` entries' sum, each kind's rows the entries after them.
        f0, h0 = _column_slot(slots, j)
        f = wp.vec3(0.0)
        h = wp.mat33(0.0)
        f += f0
        h += h0
        f, h = sum_columns(j, prefix, color, slots, f, h)
        mass = stage.mass[i]
        active = stage.particle_flags[i] & ParticleFlags.ACTIVE
        # is_free's test on the same loads, as one select: an `and` would branch on the mass and only
        # then load the flags.
        if wp.where(mass > 0.0, active, 0) == 0:
            return
        vertex_update(i, stage.x[i], mass / (stage.dt * stage.dt), f, h, stage, contacts, row, record_out)

    key = "vbd_split_vertices_" + solve_kernel_suffix(flags, line_search, contacts, sweep_residual)
    return wp.kernel(split_vertices, name=key, module="unique", module_options=MODULE_OPTIONS)


def color_ranges(vertices: np.ndarray, adjacency: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(ends, base) of one color (:class:`SplitColumns`) from its vertices and each scene kind's CSR
    adjacency (offsets, entries), in table order."""
    vertices = np.asarray(vertices, dtype=np.int64)
    n = len(vertices)
    counts = np.array([off[vertices + 1].astype(np.int64) - off[vertices] for off, _ in adjacency]).reshape(-1, n)
    ends = np.cumsum(counts, axis=0)
    starts = ends - counts
    base = np.array([off[vertices].astype(np.int64) for off, _ in adjacency]).reshape(-1, n) - starts
    return ends.astype(np.int32), base.astype(np.int32)


def slot_rows(depth: int, prefix: int) -> int:
    """Pass 1's thread rows of a color whose deepest vertex has ``depth`` entries: row 0 (the first
    ``prefix`` entries' sum), then one a later entry."""
    return 1 + max(depth - prefix, 0)


def kind_rows(ends: np.ndarray, prefix: int) -> np.ndarray:
    """Per kind, the slot rows a color's entries after the prefix take (:class:`SplitColumnSlots`): its
    vertices' most entries of the kind at k >= ``prefix``."""
    ends = np.asarray(ends, dtype=np.int64)
    starts = np.concatenate([np.zeros_like(ends[:1]), ends[:-1]])
    return np.maximum(ends - np.maximum(starts, prefix), 0).max(axis=1, initial=0)


def default_prefix(flags: ElementFlags, adjacency: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """``VBDConfig.block_split_prefix=None``: the most entries a vertex has of the kinds before the scene's
    first rank-one kind (the membrane cloth's triangles: 6), so that every later entry has a rank-one
    slot of its own; 1 (a slot per entry) in a scene without a rank-one kind, where a prefix would only
    lengthen the first pass's walk."""
    kinds_ = scene_kinds(flags)
    first = next((q for q, kind in enumerate(kinds_) if rank_one(kind)), None)
    if first is None or first == 0:
        return 1
    before = sum(np.diff(offsets.astype(np.int64)) for offsets, _ in adjacency[:first])
    return max(1, int(before.max(initial=0)))


CORNER_BLOCK_DIM = 128
"""CUDA threads per block of pass 1. Measured with the kernel before the prefix (~72 registers a thread,
membrane, sm_90: 7 blocks of 128 on an SM, 896 threads, against 3 of Warp's default 256, 768); with the
prefix's walk in row 0 it takes 80 (ptxas 13.0), 6 blocks of 128 or 3 of 256 (768 threads either way)."""

VERTEX_BLOCK_DIM = 64
"""CUDA threads per block of pass 2: a color of ~17k vertices makes 266 blocks, enough for every SM of
an H100 or H200 (132), where 256 a block make 67 and leave half the SMs idle (the serial kernel's
threads-per-block probe on an H200, ``benchmarks/RESULTS.md``: 128 a block 6 % faster there)."""


AUTO_KINDS = frozenset(("triangles", "bending"))
"""``VBDConfig.block_split="auto"`` splits only scenes whose element kinds are among these (the membrane
cloth, where the split measured faster: ``benchmarks/RESULTS.md``, "the split block solve")."""

AUTO_VERTICES_PER_SM = (0, 256)
"""``block_split="auto"``: the colors split are those of (lower, upper) vertices per SM of the device,
bounds included, among the one-thread-per-vertex colors (the lane rule's smaller colors take the
lanes first). The upper bound lies between two measurements, not at a measured crossover. On an
H200 (132 SMs; ``benchmarks/RESULTS.md``, "the split's variants"): the split wins at ~17k-vertex
colors (129 per SM, membrane 68,265: 1.162 against 1.550 ms/step, Newton 1.517) and loses at ~68k
(517 per SM, membrane 273,060: 3.814 against 2.874); 256 is between the two (the crossover is to
be measured with ``gpu_speed.py --parts split`` on colors of 129-517 per SM)."""


def auto_split_colors(
    flags: ElementFlags, color_sizes: list[int], sm_count: int, per_sm: tuple[int, int] = AUTO_VERTICES_PER_SM
) -> list[bool]:
    """Which colors ``block_split="auto"`` splits: on a scene of only ``AUTO_KINDS`` element kinds, those of
    ``per_sm`` (lower, upper) vertices per SM, bounds included; none on other scenes."""
    kinds = {kind.name for kind in scene_kinds(flags)}
    lower, upper = per_sm
    if not kinds or not kinds <= AUTO_KINDS:
        return [False] * len(color_sizes)
    return [lower * sm_count <= n <= upper * sm_count for n in color_sizes]


class SplitSolve:
    """The split block solve of a particle system's colors (:mod:`newton_vbd.split_solve`).

    ``split_colors``: which colors it solves (None: all; the others keep the one-thread kernel and
    get no slots or ranges, :meth:`covers`). ``prefix``: the entries of a vertex that pass 1's row-0
    thread sums itself (``VBDConfig.block_split_prefix``; None: :func:`default_prefix`). ``block_dims``
    (pass 1, pass 2) are the CUDA launches' threads per block (ignored on the CPU)."""

    def __init__(
        self,
        flags: ElementFlags,
        elements: Elements,
        color_groups: list[wp.array],
        line_search: bool,
        contacts: ContactFlags,
        sweep_residual: bool,
        device,
        split_colors: list[bool] | None = None,
        prefix: int | None = None,
    ):
        self.device = device
        if prefix is not None and (isinstance(prefix, bool) or not isinstance(prefix, int) or prefix < 1):
            raise ValueError(f"VBDConfig.block_split_prefix must be None or an int >= 1, got {prefix!r}")
        csr = [getattr(elements, f"{kind.name}_adj") for kind in scene_kinds(flags)]
        adjacency = [(adj.offsets.numpy(), adj.entries.numpy()) for adj in csr]
        self.split_colors = [True] * len(color_groups) if split_colors is None else [bool(c) for c in split_colors]
        if len(self.split_colors) != len(color_groups):
            raise ValueError(
                f"SplitSolve: split_colors has {len(self.split_colors)} entries for {len(color_groups)} colors"
            )
        self.prefix = default_prefix(flags, adjacency) if prefix is None else prefix
        prefix = self.prefix
        self.colors, self.slot_counts = [], []
        kinds_ = scene_kinds(flags)
        rows, largest = np.zeros(len(kinds_), dtype=np.int64), 0
        for group, split in zip(color_groups, self.split_colors, strict=True):
            if not split:
                self.colors.append(None)
                self.slot_counts.append(0)
                continue
            ends, base = color_ranges(group.numpy(), adjacency)
            n = ends.shape[1]
            threads = slot_rows(int(ends[-1].max(initial=0)), prefix) * n
            if threads >= 2**31:
                raise ValueError(
                    f"VBDConfig.block_split: a color has {threads} first-pass threads, more than int32 indices "
                    "hold (raise VBDConfig.block_split_prefix)"
                )
            color = SplitColumns()
            color.ends = wp.array(ends, dtype=wp.int32, device=device)
            color.base = wp.array(base, dtype=wp.int32, device=device)
            self.colors.append(color)
            self.slot_counts.append(threads)  # pass 1's threads, with the rows' padding
            rows, largest = np.maximum(rows, kind_rows(ends, prefix)), max(largest, n)
        # Each kind's rows in its array (full kinds after the prefix row 0 of v; rank-one kinds in c).
        full = np.array([not rank_one(kind) for kind in kinds_])
        first = np.zeros(len(kinds_), dtype=np.int64)
        first[full] = 1 + np.cumsum(rows[full]) - rows[full]
        first[~full] = np.cumsum(rows[~full]) - rows[~full]
        self.rows = rows  # per kind (host)
        self.slots = SplitColumnSlots()
        self.slots.v = wp.zeros((9, (1 + int(rows[full].sum())) * largest), dtype=float, device=device)
        self.slots.c = wp.zeros((5, int(rows[~full].sum()) * largest), dtype=float, device=device)
        self.slots.rows = wp.array(first.astype(np.int32), dtype=wp.int32, device=device)
        if max(self.slots.v.shape[1], self.slots.c.shape[1]) >= 2**31:
            raise ValueError(
                "VBDConfig.block_split: more slots than int32 indices hold (raise VBDConfig.block_split_prefix)"
            )
        self.corner_kernel = make_split_corner_kernel(flags)
        self.vertex_kernel = make_split_vertex_kernel(flags, line_search, contacts, sweep_residual)
        self.block_dims = (CORNER_BLOCK_DIM, VERTEX_BLOCK_DIM) if wp.get_device(device).is_cuda else (None, None)

    @classmethod
    def of(cls, particles, **options) -> SplitSolve:
        """The split solve of a :class:`newton_vbd.particles.ParticleSystem`'s colors (``options``: the
        keyword arguments of the constructor after ``device``; ``prefix`` defaults to the config's)."""
        options.setdefault("prefix", particles.config.block_split_prefix)
        return cls(
            particles.flags,
            particles.elements,
            particles.color_groups,
            particles.config.line_search,
            particles.contact_flags,
            particles._sweep_residual,
            particles.device,
            **options,
        )

    def covers(self, color: int) -> bool:
        """Whether :meth:`solve` solves ``color`` (``split_colors``)."""
        return self.split_colors[color]

    def nbytes(self) -> int:
        """Device bytes of the split solve's own arrays (slot buffers, per-color ranges)."""
        ranges = [a for c in self.colors if c is not None for a in (c.ends, c.base)]
        return sum(a.capacity for a in [self.slots.v, self.slots.c, self.slots.rows] + ranges)

    def solve(
        self,
        color: int,
        color_vertices: wp.array,
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        record: wp.array,
    ) -> None:
        """The two passes of one color (``color_vertices`` = its group)."""
        split = self.colors[color]
        wp.launch(
            self.corner_kernel,
            dim=self.slot_counts[color],
            inputs=[split, stage, self.prefix, self.slots],
            device=self.device,
            block_dim=self.block_dims[0],
        )
        wp.launch(
            self.vertex_kernel,
            dim=color_vertices.shape[0],
            inputs=[color_vertices, split, self.slots, stage, contacts, row, self.prefix],
            outputs=[record],
            device=self.device,
            block_dim=self.block_dims[1],
        )
