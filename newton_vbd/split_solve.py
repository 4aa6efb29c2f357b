"""The split block solve (``VBDConfig.block_split``, on by default on CUDA for the membrane cloth; issue 32 item 3).

The one-thread-per-vertex solve (:func:`newton_vbd.particle_solve.make_block_solve_kernel`) has
each thread walk its vertex's ~15 incident element corners in turn: on a color that fits the
card at once its time is one thread's chain of dependent loads and arithmetic, ~37 µs a color
on an H100 whatever the color's size (``benchmarks/RESULTS.md``, "where a step's GPU time goes").
The split solve spreads that walk over the card in two launches per color:

1. **corners**: one thread per (entry k, vertex j) of the color's columns computes the k-th
   incident element corner's force and 3×3 Hessian block of the color's j-th vertex with the
   kind's own ``*_force_hessian`` (the function the serial walk calls; its first loads issued at
   once, :func:`_eager`) and writes it to slot ``k * n + j`` (n = the color's vertices);
2. **vertices**: one thread per vertex of the color sums its slots in k's order, which is the
   serial walk's order (kind by kind in table order, each kind's entries in adjacency order), so
   the sums are the serial walk's additions in its order (bitwise the same on the CPU), and
   finishes with the serial kernel's own update
   (:func:`newton_vbd.particle_solve.make_vertex_update`: contacts, residual, Newton step, line
   search, move).

The column layout (:class:`SplitColumns`, slots as 9 float arrays: the force and the Hessian
block's upper triangle) makes consecutive threads of either pass touch consecutive slots: both
passes' loads and stores are coalesced. Every kind's corner Hessian is exactly symmetric as
computed (sums of scaled outer products ``a aᵀ`` and identities, whose (r, c) and (c, r) entries are
the same operations on the same operands), so pass 2 rebuilds the block from its upper triangle and
its sums are the full blocks' sums, bitwise (``tests/test_split.py`` checks it on every kind). Built at
construction (host work once): per color a (depth, n) table of the packed ``element * 4 + corner``
of every entry (-1 below a vertex's count; depth = the color's largest count) and each vertex's
entry range per kind; one slot buffer sized for the largest color. The launches read and
allocate nothing on the host (graph-capturable). Measured on an H200 (``benchmarks/RESULTS.md``,
"the split's variants"): the column layout with the eager loads was the fastest of the variants
tried (AoS slots, register caps, the slot sum first), so it is the only one kept.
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
def _eager(kind: ElementKind):
    """The kind's ``force_hessian`` with its first loads unconditional (pass 1's), or the kind's own
    where there is no such wrapper.

    The kinds' functions branch right after their first load and the compiler issues no load across a
    branch, so a corner waits on dependent loads one at a time: bending loads its o0, tests it, loads
    o1, tests it, loads v0 and v1, then the four positions (entry → o0 → o1 → v0, v1 → x: four waits
    after the entry); the membrane loads μ, tests it, then its corner indices and D_m⁻¹, then the
    positions (three). The wrappers load every index (and the membrane's μ and λ) at once and take
    the same early exit on them, then call the kind's own function, whose loads of the same
    addresses the compiler reuses (no store comes between): entry → indices → x, two waits. The
    values are the kind's own: the wrappers' exit also on a negative v0, v1 or triangle index, which
    a valid model has none of (the kind's own function would read x out of bounds there)."""
    force_hessian = kind.force_hessian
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

        return bending_eager
    if kind.name == "triangles":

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


@wp.struct
class SplitColumns:
    """One color's adjacency entries in columns: the k-th entry of the color's j-th vertex (its entries
    kind by kind in table order, each kind's in adjacency order) at ``[k, j]``, and its slot at
    ``k * n + j`` (n = the color's vertices), so that consecutive threads of either pass touch
    consecutive slots."""

    entries: wp.array2d[wp.int32]  # (depth, n): element * 4 + corner; -1 past the vertex's count
    # (scene kinds + 1, n): the entries of kind q of the j-th vertex are k in [kinds[q, j], kinds[q + 1, j])
    kinds: wp.array2d[wp.int32]


@wp.struct
class SplitColumnSlots:
    """Each slot's force (rows 0-2) and its Hessian block's upper triangle (rows 3-8: (0, 0), (0, 1),
    (0, 2), (1, 1), (1, 2), (2, 2)) as 9 float arrays: the block is symmetric (module docstring)."""

    v: wp.array2d[float]  # (9, depth * n of the largest color)


@wp.func
def _no_column_corner(
    k: int,
    j: int,
    entry: wp.int32,
    color: SplitColumns,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    elements: Elements,
    dt: float,
):
    return wp.vec3(0.0), wp.mat33(0.0)


@functools.cache
def _column_force_hessian(kinds_: tuple[ElementKind, ...]):
    """wp.func (k, j, entry, color, x, x_prev, elements, dt) -> (f, H) of entry k of the color's j-th
    vertex (``entry`` = its element and corner), by the last kind q of ``kinds_`` with
    ``k >= kinds[q, j]``, through the kind's :func:`_eager` wrapper. A chain of closures, as
    :func:`newton_vbd.particle_solve._sum_force_hessian`, for Warp's cache hash."""
    if not kinds_:
        return _no_column_corner
    head, kind, q = _column_force_hessian(kinds_[:-1]), kinds_[-1], len(kinds_) - 1
    view, force_hessian = kind.view, _eager(kind)

    @wp.func
    def column_force_hessian(
        k: int,
        j: int,
        entry: wp.int32,
        color: SplitColumns,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
    ):
        f = wp.vec3(0.0)
        h = wp.mat33(0.0)
        if k >= color.kinds[wp.static(q), j]:
            data, adj = view(elements)
            element, corner = element_corner(entry)
            f, h = force_hessian(element, corner, x, x_prev, data, dt)
        else:
            f, h = head(k, j, entry, color, x, x_prev, elements, dt)
        return f, h

    return column_force_hessian


@functools.cache
def make_split_corner_kernel(flags: ElementFlags):
    """Pass 1: one thread per (k, j) of a color's columns (``depth * n``; the threads past a vertex's
    count do nothing), its corner's force and Hessian into slot k * n + j."""
    column_force_hessian = _column_force_hessian(scene_kinds(flags))

    def split_corners(color: SplitColumns, stage: SweepStage, slots: SplitColumnSlots):
        t = wp.tid()
        n = color.entries.shape[1]
        k = t // n
        j = t - k * n
        entry = color.entries[k, j]
        if entry < 0:
            return
        f, h = column_force_hessian(k, j, entry, color, stage.x, stage.x_prev, stage.elements, stage.dt)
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
def sum_columns(j: int, count: int, n: int, slots: SplitColumnSlots):
    """(f, H): slots k * n + j of k = 0 .. count - 1 summed in k's order (kind by kind, each in
    adjacency order: the serial walk's additions), four slots loaded at a time before they are added
    (a color of ~17k vertices gives an SM ~4 warps of this pass: its latency is one thread's chain)."""
    f = wp.vec3(0.0)
    h = wp.mat33(0.0)
    groups = count // 4
    for g in range(groups):
        p = (4 * g) * n + j
        f0, h0 = _column_slot(slots, p)
        f1, h1 = _column_slot(slots, p + n)
        f2, h2 = _column_slot(slots, p + 2 * n)
        f3, h3 = _column_slot(slots, p + 3 * n)
        f += f0
        h += h0
        f += f1
        h += h1
        f += f2
        h += h2
        f += f3
        h += h3
    for k in range(groups * 4, count):
        f4, h4 = _column_slot(slots, k * n + j)
        f += f4
        h += h4
    return f, h


@functools.cache
def make_split_vertex_kernel(
    flags: ElementFlags, line_search: bool, contacts: ContactFlags = NO_CONTACTS, sweep_residual: bool = False
):
    """Pass 2: one thread per vertex of a color, its slots summed in order (:func:`sum_columns`), then
    the serial kernel's update.

    The vertex's index is loaded first, the slots (which do not need it) next, then its mass and
    flags together, and the pinned-vertex branch comes after the sum (the compiler moves no load
    above a branch: testing first would wait on index → mass → flags before the first slot load);
    a pinned vertex sums its slots for nothing."""
    vertex_update = make_vertex_update(flags, line_search, contacts, sweep_residual)

    def split_vertices(
        color_vertices: wp.array[wp.int32],
        color: SplitColumns,
        slots: SplitColumnSlots,
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        record_out: wp.array2d[wp.float64],
    ):
        j = wp.tid()
        i = color_vertices[j]
        count = color.kinds[color.kinds.shape[0] - 1, j]
        f, h = sum_columns(j, count, color.entries.shape[1], slots)
        mass = stage.mass[i]
        active = stage.particle_flags[i] & ParticleFlags.ACTIVE
        # is_free's test on the same loads, as one select: an `and` would branch on the mass and only
        # then load the flags.
        if wp.where(mass > 0.0, active, 0) == 0:
            return
        vertex_update(i, stage.x[i], mass / (stage.dt * stage.dt), f, h, stage, contacts, row, record_out)

    key = "vbd_split_vertices_" + solve_kernel_suffix(flags, line_search, contacts, sweep_residual)
    return wp.kernel(split_vertices, name=key, module="unique", module_options=MODULE_OPTIONS)


def color_columns(
    vertices: np.ndarray, adjacency: list[tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """(entries, kinds) of one color (:class:`SplitColumns`) from its vertices and
    each scene kind's CSR adjacency (offsets, entries), in table order."""
    vertices = np.asarray(vertices, dtype=np.int64)
    n = len(vertices)
    counts = np.array([off[vertices + 1].astype(np.int64) - off[vertices] for off, _ in adjacency]).reshape(-1, n)
    kinds = np.zeros((len(adjacency) + 1, n), dtype=np.int64)
    np.cumsum(counts, axis=0, out=kinds[1:])
    depth = int(kinds[-1].max(initial=0))
    if depth * n >= 2**31:
        raise ValueError(f"VBDConfig.block_split: a color has {depth} x {n} column slots, more than int32 indices hold")
    table = np.full((depth, n), -1, dtype=np.int32)
    for q, (offsets, entries) in enumerate(adjacency):
        c = counts[q]
        jj = np.repeat(np.arange(n), c)
        r = np.arange(int(c.sum()), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        table[kinds[q, jj] + r, jj] = entries[np.repeat(offsets[vertices].astype(np.int64), c) + r]
    return table, kinds.astype(np.int32)


CORNER_BLOCK_DIM = 128
"""CUDA threads per block of pass 1. Its ~72 registers a thread (membrane, sm_90) hold 7 blocks of 128
on an SM (896 threads) against 3 of Warp's default 256 (768)."""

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
    get no slots or layout, :meth:`covers`). ``block_dims`` (pass 1, pass 2) are the CUDA launches'
    threads per block (ignored on the CPU)."""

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
    ):
        self.device = device
        csr = [getattr(elements, f"{kind.name}_adj") for kind in scene_kinds(flags)]
        adjacency = [(adj.offsets.numpy(), adj.entries.numpy()) for adj in csr]
        self.split_colors = [True] * len(color_groups) if split_colors is None else [bool(c) for c in split_colors]
        if len(self.split_colors) != len(color_groups):
            raise ValueError(
                f"SplitSolve: split_colors has {len(self.split_colors)} entries for {len(color_groups)} colors"
            )
        self.colors, self.slot_counts = [], []
        for group, split in zip(color_groups, self.split_colors, strict=True):
            if not split:
                self.colors.append(None)
                self.slot_counts.append(0)
                continue
            entries, kinds = color_columns(group.numpy(), adjacency)
            color = SplitColumns()
            color.entries = wp.array(entries, dtype=wp.int32, device=device)
            color.kinds = wp.array(kinds, dtype=wp.int32, device=device)
            self.colors.append(color)
            self.slot_counts.append(int(entries.size))  # pass 1's threads, with the columns' padding
        self.slots = SplitColumnSlots()
        self.slots.v = wp.zeros((9, max(self.slot_counts, default=0)), dtype=float, device=device)
        self.corner_kernel = make_split_corner_kernel(flags)
        self.vertex_kernel = make_split_vertex_kernel(flags, line_search, contacts, sweep_residual)
        self.block_dims = (CORNER_BLOCK_DIM, VERTEX_BLOCK_DIM) if wp.get_device(device).is_cuda else (None, None)

    @classmethod
    def of(cls, particles, **options) -> SplitSolve:
        """The split solve of a :class:`newton_vbd.particles.ParticleSystem`'s colors (``options``: the
        keyword arguments of the constructor after ``device``)."""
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
        """Device bytes of the split solve's own arrays (slot buffer, per-color entries and ranges)."""
        layouts = [a for c in self.colors if c is not None for a in (c.entries, c.kinds)]
        return sum(a.capacity for a in [self.slots.v] + layouts)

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
            inputs=[split, stage, self.slots],
            device=self.device,
            block_dim=self.block_dims[0],
        )
        wp.launch(
            self.vertex_kernel,
            dim=color_vertices.shape[0],
            inputs=[color_vertices, split, self.slots, stage, contacts, row],
            outputs=[record],
            device=self.device,
            block_dim=self.block_dims[1],
        )
