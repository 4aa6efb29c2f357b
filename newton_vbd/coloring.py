"""Vertex-graph coloring for the Gauss–Seidel sweeps of VBD (host side, NumPy).

VBD solves all vertices of one color in parallel, so two vertices that share a force element
(spring, triangle, bending quad, tet) must get different colors: then no vertex of a color reads
a position that another vertex of the same color writes in the same sweep.

Pipeline:

1. :func:`graph_edges` turns an :class:`~newton_vbd.topology.ElementTopology` into the unique
   vertex pairs that share an element (springs included, unlike ``ModelBuilder.color()``).
2. :func:`color_graph` colors that graph greedily, largest degree first, then optionally
   rebalances color sizes so that the parallel work per color is even.
3. :func:`color` is the public entry point for a ``newton.ModelBuilder`` or a ``newton.Model``.

Everything is vectorized NumPy: a million vertices color in seconds, once, at solver setup.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import warp as wp

from .topology import CORNERS, ELEMENT_KINDS, ElementTopology, active_elements

_WORD = 64
"""Colors per bitmask word: forbidden colors are tested 64 at a time, window by window."""

_BALANCE_TOLERANCE = 1.02
"""Balancing stops once max size / mean size is at most this (or ``ceil(mean)`` is reached)."""

_BALANCE_OVERSAMPLE = 3.0
"""Per balancing round, each oversized color lets about this many times its surplus try to move."""

_BALANCE_MAX_ROUNDS = 64
"""Upper bound on balancing rounds; each round moves an independent set, usually few are needed."""


# ---------------------------------------------------------------------------------------------
# Graph


def _sorted_unique(values: np.ndarray) -> np.ndarray:
    """Sorted distinct entries; ``np.unique`` is many times slower on large int64 arrays (NumPy 2.4)."""
    values = np.sort(values)
    if values.size:
        values = values[np.r_[True, values[1:] != values[:-1]]]
    return values


def _corner_pairs(kind: str) -> list[tuple[int, int]]:
    """Column pairs of one element kind whose vertices must differ in color."""
    return list(itertools.combinations(range(CORNERS[kind]), 2))


def graph_edges(topology: ElementTopology) -> np.ndarray:
    """Unique undirected vertex pairs that share at least one force element.

    Every pair of corners of every element contributes, for all kinds in
    :data:`~newton_vbd.topology.ELEMENT_KINDS`. Bending rows ``(o0, o1, v0, v1)`` contribute
    all pairs among their non-negative entries (``o0``–``o1`` included: the bending energy
    couples the two opposite vertices). Pairs of a vertex with itself (degenerate elements)
    are dropped.

    Returns:
        ``(E, 2)`` int64, each row ``(i, j)`` with ``i < j``, rows sorted and unique.

    Raises:
        ValueError: if an element names a vertex ``>= topology.num_vertices``.
    """
    n = int(topology.num_vertices)
    keys = []
    for kind in ELEMENT_KINDS:
        elements = topology.elements(kind)
        if elements.shape[0] == 0:
            continue
        if elements.max() >= n:
            raise ValueError(f"{kind} reference vertex {int(elements.max())}, but there are only {n} vertices")
        for a, b in _corner_pairs(kind):
            lo = np.minimum(elements[:, a], elements[:, b])
            hi = np.maximum(elements[:, a], elements[:, b])
            # Negative ids are Newton's "no opposite vertex" marker on boundary bending rows.
            valid = (lo >= 0) & (lo != hi)
            # One int64 key per pair makes dedup a single sort (i * n + j < n² fits for n < 3e9).
            lo *= n
            lo += hi
            keys.append(lo if valid.all() else lo[valid])
    if not keys:
        return np.zeros((0, 2), dtype=np.int64)
    keys = _sorted_unique(np.concatenate(keys))
    return np.stack((keys // n, keys % n), axis=1)


@dataclass
class _Csr:
    """Symmetric neighbour lists: ``neighbours[offsets[i]:offsets[i + 1]]`` are the neighbours of i."""

    offsets: np.ndarray  # (n + 1,) int64
    neighbours: np.ndarray  # (2E,) int64

    @property
    def degree(self) -> np.ndarray:
        return np.diff(self.offsets)

    def gather(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Concatenated neighbour lists of ``vertices`` and the length of each list."""
        starts = self.offsets[vertices]
        counts = self.offsets[vertices + 1] - starts
        total = int(counts.sum())
        # Index of entry k of list s is starts[s] + (k - first output slot of s).
        shift = np.repeat(starts - (np.cumsum(counts) - counts), counts)
        return self.neighbours[shift + np.arange(total, dtype=np.int64)], counts


def _build_csr(num_vertices: int, edges: np.ndarray) -> _Csr:
    """Symmetric CSR of an edge list; duplicate pairs and self-pairs are dropped."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if edges.size and (edges.min() < 0 or edges.max() >= num_vertices):
        raise ValueError(f"edges name vertices outside [0, {num_vertices})")
    edges = edges[edges[:, 0] != edges[:, 1]]
    src = np.concatenate((edges[:, 0], edges[:, 1]))
    dst = np.concatenate((edges[:, 1], edges[:, 0]))
    # Sorting one packed key is much faster than argsort + gather, and it dedups for free.
    keys = _sorted_unique(src * num_vertices + dst)
    counts = np.bincount(keys // num_vertices, minlength=num_vertices)
    offsets = np.zeros(num_vertices + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return _Csr(offsets=offsets, neighbours=keys % num_vertices)


# ---------------------------------------------------------------------------------------------
# Bitmask helpers


def _segment_or(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Bitwise OR of consecutive segments of ``values`` with lengths ``counts`` (0 for empty)."""
    out = np.zeros(counts.shape[0], dtype=np.uint64)
    nonempty = counts > 0
    if values.size:
        # reduceat misreads empty segments, so reduce over the non-empty ones only: their
        # starts are still consecutive boundaries because empty ones have no entries.
        starts = (np.cumsum(counts) - counts)[nonempty]
        out[nonempty] = np.bitwise_or.reduceat(values, starts)
    return out


def _window_masks(neighbour_colors: np.ndarray, counts: np.ndarray, window: int) -> np.ndarray:
    """Per segment, bit ``c - 64 * window`` is set if a neighbour has color c of that window."""
    base = window * _WORD
    inside = (neighbour_colors >= base) & (neighbour_colors < base + _WORD)
    bits = np.zeros(neighbour_colors.shape[0], dtype=np.uint64)
    bits[inside] = np.left_shift(np.uint64(1), (neighbour_colors[inside] - base).astype(np.uint64))
    return _segment_or(bits, counts)


def _lowest_zero_bit(masks: np.ndarray) -> np.ndarray:
    """Index of the lowest clear bit of each uint64 mask, -1 where all 64 bits are set."""
    free = ~masks
    lowest = free & (~free + np.uint64(1))  # isolates the lowest set bit of ``free``
    # A power of two converts to float64 exactly; frexp(2**k) = (0.5, k + 1).
    index = np.frexp(lowest.astype(np.float64))[1] - 1
    return np.where(lowest == 0, -1, index).astype(np.int64)


def _smallest_free_color(neighbour_colors: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Smallest color not among each segment's ``neighbour_colors`` (entries < 0 are ignored)."""
    result = np.full(counts.shape[0], -1, dtype=np.int64)
    window = 0
    while True:
        pending = result < 0
        if not pending.any():
            return result
        # Windows past the first are only reached by vertices with 64+ colored neighbours.
        free = _lowest_zero_bit(_window_masks(neighbour_colors, counts, window))
        found = pending & (free >= 0)
        result[found] = free[found] + window * _WORD
        window += 1


# ---------------------------------------------------------------------------------------------
# Coloring


def _ordered_round_budget(num_vertices: int) -> int:
    """Greedy rounds allowed in index-tie order: ~2x what a square cloth grid needs (4 √n)."""
    return 256 + 8 * int(np.sqrt(num_vertices))


def _waiting_counts(csr: _Csr, priority: np.ndarray, uncolored: np.ndarray) -> np.ndarray:
    """Per vertex, the number of uncolored neighbours of higher priority."""
    higher = uncolored[csr.neighbours] & (priority[csr.neighbours] > np.repeat(priority, csr.degree))
    # Segment sums as differences of one prefix sum (reduceat would misread empty lists).
    prefix = np.zeros(higher.size + 1, dtype=np.int64)
    np.cumsum(higher, out=prefix[1:])
    return prefix[csr.offsets[1:]] - prefix[csr.offsets[:-1]]


def _greedy_largest_degree_first(csr: _Csr, rng: np.random.Generator) -> np.ndarray:
    """Greedy coloring in order of decreasing degree, ties by increasing index, in parallel rounds.

    This is Jones–Plassmann: a vertex is colored, with the smallest color its neighbours lack,
    once every higher-priority neighbour is colored. Until the fallback below, the result equals
    sequential greedy in priority order, because a vertex only ever sees its higher-priority
    neighbours colored; yet each round colors a whole independent set, so there are no
    conflicts to repair, and each neighbour list is read once in total.

    Ties go by vertex index because meshes number their vertices coherently: on a cloth grid
    index order finds the 4-color lattice pattern where random ties give ~10 colors. The price
    is one round per step of the longest index-increasing path (a few times the grid side;
    all n for a rope numbered along its length), so after ``_ordered_round_budget`` rounds the
    remaining vertices switch to random ties, which need only a few dozen rounds.
    """
    n = csr.offsets.shape[0] - 1
    degree = csr.degree
    # Unique priorities: degree first (the classic good order), then lower index first.
    priority = degree * n + (n - 1 - np.arange(n, dtype=np.int64))
    colors = np.full(n, -1, dtype=np.int64)
    waiting = _waiting_counts(csr, priority, colors < 0)
    frontier = np.flatnonzero(waiting == 0)
    budget = _ordered_round_budget(n)
    for round_ in itertools.count():
        if frontier.size == 0:
            break
        if round_ == budget:
            uncolored = colors < 0
            priority = degree * n + rng.permutation(n)
            waiting = _waiting_counts(csr, priority, uncolored)
            frontier = np.flatnonzero(uncolored & (waiting == 0))
        neighbours, counts = csr.gather(frontier)
        neighbour_colors = colors[neighbours]
        # Uncolored neighbours hold -1 and are ignored; colored ones are exactly the higher ones.
        colors[frontier] = _smallest_free_color(neighbour_colors, counts)
        lower = neighbours[(neighbour_colors < 0) & (priority[neighbours] < np.repeat(priority[frontier], counts))]
        np.subtract.at(waiting, lower, 1)
        candidates = _sorted_unique(lower)
        frontier = candidates[waiting[candidates] == 0]
    return colors


def _rank_within(groups: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Rank of each entry among entries of the same group, ordered by ``keys``."""
    order = np.lexsort((keys, groups))
    sorted_groups = groups[order]
    first = np.r_[True, sorted_groups[1:] != sorted_groups[:-1]]
    group_start = np.maximum.accumulate(np.where(first, np.arange(order.size), 0))
    rank = np.empty(order.size, dtype=np.int64)
    rank[order] = np.arange(order.size) - group_start
    return rank


def _balance(csr: _Csr, colors: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Move vertices from colors above the mean size into smaller colors, keeping the coloring valid.

    Each round, vertices of oversized colors look for an undersized color that none of their
    neighbours has. Movers into the same color must not be neighbours, so a random priority
    keeps only the local winners; caps per source and per target color stop a round from
    overshooting the mean. Sources and targets are disjoint, so a mover never enters a color
    another mover is leaving. Colors are never added or removed.
    """
    n = colors.shape[0]
    num_colors = int(colors.max()) + 1 if n else 0
    if num_colors < 2:
        return colors
    target = -(-n // num_colors)  # ceil(mean): the best any color can reach
    num_windows = -(-num_colors // _WORD)
    sample_all = False
    for _ in range(_BALANCE_MAX_ROUNDS):
        sizes = np.bincount(colors, minlength=num_colors)
        if sizes.max() <= max(target, _BALANCE_TOLERANCE * n / num_colors):
            break
        surplus = np.maximum(sizes - target, 0)
        undersized = np.flatnonzero(sizes < target)
        # Only a few times the surplus of each color needs to try: later rounds, with small
        # surpluses, then touch a small part of the graph. If that finds no mover, try all.
        share = np.ones(num_colors) if sample_all else _BALANCE_OVERSAMPLE * surplus / np.maximum(sizes, 1)
        candidates = np.flatnonzero((surplus[colors] > 0) & (rng.random(n) < share[colors]))
        neighbours, counts = csr.gather(candidates)
        neighbour_colors = colors[neighbours]

        # Each candidate tries the undersized colors cyclically from a random start drawn in
        # proportion to their deficits, so one round fills all of them at once rather than
        # everyone crowding into the single smallest color.
        deficit = target - sizes[undersized]
        start = np.searchsorted(np.cumsum(deficit), rng.random(candidates.shape[0]) * deficit.sum(), side="right")
        windows = np.stack([_window_masks(neighbour_colors, counts, w) for w in range(num_windows)])
        destination = np.full(candidates.shape[0], -1, dtype=np.int64)
        for step in range(undersized.size):
            pending = np.flatnonzero(destination < 0)
            if pending.size == 0:
                break
            c = undersized[(start[pending] + step) % undersized.size]
            blocked = (windows[c // _WORD, pending] >> (c % _WORD).astype(np.uint64)) & np.uint64(1)
            destination[pending[blocked == 0]] = c[blocked == 0]

        # Neighbours moving into the same color: the higher (unique) key keeps its move.
        key = rng.permutation(n)
        moving_to = np.full(n, -1, dtype=np.int64)
        moving_to[candidates] = destination
        owner = np.repeat(candidates, counts)
        loses = (moving_to[owner] >= 0) & (moving_to[owner] == moving_to[neighbours])
        loses &= key[neighbours] > key[owner]
        moving_to[owner[loses]] = -1

        chosen = np.flatnonzero(moving_to >= 0)
        source, dest = colors[chosen], moving_to[chosen]
        keep = _rank_within(source, key[chosen]) < surplus[source]
        chosen, dest = chosen[keep], dest[keep]
        keep = _rank_within(dest, key[chosen]) < (target - sizes[dest])
        if not keep.any():
            if sample_all:
                break
            sample_all = True
            continue
        colors[chosen[keep]] = dest[keep]
    return colors


def color_graph(num_vertices: int, edges: np.ndarray, balance: bool = True, seed: int = 0) -> np.ndarray:
    """Color the vertices of an undirected graph so that no edge joins two equal colors.

    Greedy coloring in largest-degree-first order (ties by vertex index, see
    :func:`_greedy_largest_degree_first`), so the number of colors is at most max degree + 1.
    Isolated vertices get color 0 before balancing. With ``balance``, vertices then move
    between colors (the count stays the same) until the largest color is within ~2 % of the
    mean size or no vertex can move; isolated vertices may move too.

    Args:
        num_vertices: Vertex count n; vertices are ``0 .. n-1``.
        edges: ``(E, 2)`` integer vertex pairs in any order; duplicates and self-pairs are ignored.
        balance: Even out color sizes after coloring.
        seed: Seed of the randomness in balancing and in the greedy fallback order; the
            result is a deterministic function of the arguments.

    Returns:
        ``(n,)`` int32 colors, contiguous from 0.

    Raises:
        ValueError: if an edge names a vertex outside ``[0, n)``.
    """
    n = int(num_vertices)
    if n == 0:
        return np.zeros(0, dtype=np.int32)
    rng = np.random.default_rng(seed)
    csr = _build_csr(n, edges)
    colors = _greedy_largest_degree_first(csr, rng)
    if balance:
        colors = _balance(csr, colors, rng)
    return colors.astype(np.int32)


def mcs_colors(num_vertices: int, edges: np.ndarray) -> np.ndarray:
    """Colors from Warp's maximum-cardinality-search coloring (``wp.utils.graph_coloring_assign``).

    MCS colors chordal graphs optimally and structured grids close to it (Newton's
    ``ModelBuilder.color`` uses it): 4 colors on ``add_soft_grid``'s tet grids where the greedy
    order of :func:`color_graph` takes 8. Unbalanced; ``(n,)`` int32.
    """
    colors = wp.empty(num_vertices, dtype=wp.int32, device="cpu")
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    edges = edges[edges[:, 0] != edges[:, 1]]
    if not len(edges):
        return np.zeros(num_vertices, dtype=np.int32)
    wp.utils.graph_coloring_assign(
        wp.array(edges.astype(np.int32), dtype=int, device="cpu"), colors, wp.utils.GraphColoringAlgorithm.MCS
    )
    return colors.numpy().astype(np.int32)


def fewest_colors(num_vertices: int, edges: np.ndarray, balance: bool = True, seed: int = 0) -> np.ndarray:
    """The coloring with fewer colors of :func:`color_graph` (greedy) and :func:`mcs_colors`.

    Fewer colors are fewer launches per iteration and larger colors to fill a GPU with; on a
    tie the greedy one is kept. Balanced like :func:`color_graph` with ``balance``.
    """
    greedy = color_graph(num_vertices, edges, balance=balance, seed=seed)  # balancing keeps the count
    n = int(num_vertices)
    if n == 0:
        return greedy
    mcs = mcs_colors(n, edges)
    if mcs.max() >= greedy.max():
        return greedy
    if balance:
        mcs = _balance(_build_csr(n, edges), mcs.astype(np.int64), np.random.default_rng(seed))
    return mcs.astype(np.int32)


# ---------------------------------------------------------------------------------------------
# Reports, checks, conversions


@dataclass(frozen=True)
class ColoringReport:
    """Summary of a coloring: the number of colors and the vertex count of each."""

    num_colors: int
    sizes: tuple[int, ...]

    @classmethod
    def from_colors(cls, colors: np.ndarray) -> ColoringReport:
        """Report of a color-per-vertex array (colors without vertices are not counted)."""
        sizes = np.bincount(np.asarray(colors, dtype=np.int64)) if len(colors) else np.zeros(0, np.int64)
        sizes = sizes[sizes > 0]
        return cls(num_colors=int(sizes.size), sizes=tuple(int(s) for s in sizes))

    @property
    def balance(self) -> float:
        """Largest color size over mean color size (1.0 is perfect; 1.0 for no colors)."""
        if not self.sizes:
            return 1.0
        return max(self.sizes) * len(self.sizes) / sum(self.sizes)

    def __str__(self) -> str:
        if not self.sizes:
            return "0 colors"
        return f"{self.num_colors} colors, sizes {min(self.sizes)}–{max(self.sizes)}, balance {self.balance:.2f}"


def find_conflicts(colors: np.ndarray, topology: ElementTopology) -> list[tuple[str, int]]:
    """Every element in which two distinct vertices share a color.

    Uses the same pairs as :func:`graph_edges` (negative bending ids skipped, a vertex repeated
    within an element is not a conflict with itself).

    Returns:
        ``(kind, element index)`` per conflicting element, in :data:`ELEMENT_KINDS` order and
        increasing index, each element once; empty for a valid coloring.

    Raises:
        ValueError: if ``colors`` does not have one entry per vertex of ``topology``.
    """
    colors = np.asarray(colors)
    if colors.shape != (topology.num_vertices,):
        raise ValueError(f"colors has shape {colors.shape}, expected ({topology.num_vertices},)")
    conflicts = []
    for kind in ELEMENT_KINDS:
        elements = topology.elements(kind)
        if elements.shape[0] == 0:
            continue
        present = elements >= 0
        element_colors = colors[np.where(present, elements, 0)]
        bad = np.zeros(elements.shape[0], dtype=bool)
        for a, b in _corner_pairs(kind):
            bad |= (
                present[:, a]
                & present[:, b]
                & (elements[:, a] != elements[:, b])
                & (element_colors[:, a] == element_colors[:, b])
            )
        conflicts.extend((kind, int(i)) for i in np.flatnonzero(bad))
    return conflicts


def groups_to_colors(groups: list, num_vertices: int) -> np.ndarray:
    """Color per vertex from color groups (``groups[c]`` lists the vertices of color c).

    Raises:
        ValueError: if an index is outside ``[0, num_vertices)``, a vertex is in no group,
            or a vertex is in more than one group (or twice in one).
    """
    n = int(num_vertices)
    arrays = [np.asarray(g.numpy() if hasattr(g, "numpy") else g, dtype=np.int64).reshape(-1) for g in groups]
    members = np.concatenate(arrays) if arrays else np.zeros(0, dtype=np.int64)
    labels = np.repeat(np.arange(len(arrays), dtype=np.int32), [a.size for a in arrays])
    outside = members[(members < 0) | (members >= n)]
    if outside.size:
        raise ValueError(f"color groups name vertex {int(outside[0])}, outside [0, {n})")
    count = np.bincount(members, minlength=n)
    if (count == 0).any():
        missing = np.flatnonzero(count == 0)
        raise ValueError(f"{missing.size} vertices are in no color group, first {missing[:5].tolist()}")
    if (count > 1).any():
        repeated = np.flatnonzero(count > 1)
        raise ValueError(f"{repeated.size} vertices are in several color groups, first {repeated[:5].tolist()}")
    colors = np.empty(n, dtype=np.int32)
    colors[members] = labels
    return colors


def colors_to_groups(colors: np.ndarray) -> list[np.ndarray]:
    """Color groups from a color per vertex: int32 vertex indices per color, empty colors dropped.

    Raises:
        ValueError: if a color is negative.
    """
    colors = np.asarray(colors, dtype=np.int64)
    if colors.size == 0:
        return []
    if colors.min() < 0:
        raise ValueError(f"colors must be >= 0, got {int(colors.min())}")
    order = np.argsort(colors, kind="stable").astype(np.int32)
    sizes = np.bincount(colors)
    groups = np.split(order, np.cumsum(sizes)[:-1])
    return [g for g in groups if g.size]


def color(builder_or_model, balance: bool = True) -> ColoringReport:
    """Color the particles of a ``newton.ModelBuilder`` or a finalized ``newton.Model`` for VBD.

    Every element that carries energy constrains the coloring: springs, triangles, bending rows
    (including the opposite-vertex pair) and tets; rows the solver skips (μ = λ = 0 triangles and
    tets, bending rows without energy, see :func:`newton_vbd.topology.active_elements`) do not,
    as in the solver's own coloring. ``ModelBuilder.color()`` leaves out springs and, by default,
    bending, which lets a parallel sweep race on them. Of the greedy and the MCS coloring, the
    one with fewer colors is kept (:func:`fewest_colors`).

    A builder (anything with ``finalize``) gets the groups through ``builder.set_coloring``,
    which ``finalize()`` copies into the model. A model gets ``particle_color_groups`` (one
    int32 ``wp.array`` per color) and ``particle_colors`` (int32 per particle) on its device.

    Returns:
        The :class:`ColoringReport` of the stored coloring.
    """
    target = builder_or_model
    is_builder = hasattr(target, "finalize")
    topology = ElementTopology.from_builder(target) if is_builder else ElementTopology.from_model(target)
    topology = topology.restricted(active_elements(target, topology))
    colors = fewest_colors(topology.num_vertices, graph_edges(topology), balance=balance)
    groups = colors_to_groups(colors)
    if is_builder:
        target.set_coloring(groups)
    else:
        device = target.device
        target.particle_color_groups = [wp.array(g, dtype=wp.int32, device=device) for g in groups]
        target.particle_colors = wp.array(colors, dtype=wp.int32, device=device)
    return ColoringReport.from_colors(colors)
