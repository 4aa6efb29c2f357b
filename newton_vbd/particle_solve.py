"""Per-color vertex block solve (paper Algorithm 1, lines 7–11) and its kernel factory.

One thread per vertex of a color. The vertex gathers the force and 3×3 Hessian of the
inertia term and of every adjacent element, and takes the Newton step Δx = H⁻¹ f on its
local objective G_i with all other vertices fixed. Vertices of one color share no element,
so they update in place without races, and every local decrease is a global decrease.

Kernels are specialized at build time (STYLE habit 3): :class:`ElementFlags` says which
element kinds a scene has and :class:`~newton_vbd.contacts.ContactFlags` which contact kinds,
and ``wp.static`` drops the code of the others, so a cloth model compiles no tet path and a
scene without contacts no contact code.

Contacts enter a vertex's local objective like elements: the vertex walks its per-vertex
contact lists (particle–shape slots, vertex–triangle pairs as the vertex or as a triangle
corner, edge–edge pairs as an endpoint) and adds each contact energy's force and Hessian
block (:mod:`newton_vbd.energies.contact`); a particle attached to a body point walks its
attachments the same way (:mod:`newton_vbd.energies.attachment`).
"""

import functools

import warp as wp

from .config import branch_free_kinds
from .energies import BRANCH_FREE, KINDS, RECORD_LAYOUTS, ElementKind, kinds
from .energies.attachment import attachment_energy, attachment_force_hessian
from .energies.contact import (
    ee_contact_energy,
    ee_contact_force_hessian,
    shape_contact_energy,
    shape_contact_force_hessian,
    vt_contact_energy,
    vt_contact_force_hessian,
)
from .prefetch import PREFETCH_LEVELS, prefetch_row, prefetch_rows
from .prefetch import prefetch as prefetch_array
from .types import (
    EPS32,
    FLOOR_SQ,
    MODULE_OPTIONS,
    NO_CONTACTS,
    RESIDUAL_SQ,
    ROUNDOFF,
    SLICE_WIDTH,
    ContactData,
    ContactFlags,
    ElementFlags,
    Elements,
    SweepStage,
    element_corner,
    is_free,
)


def scene_kinds(flags: ElementFlags, records: tuple[tuple[str, str], ...] = ()) -> tuple[ElementKind, ...]:
    """The entries of :data:`~newton_vbd.energies.KINDS` a scene has, in table order, the triangles
    with the scene's membrane model (:data:`~newton_vbd.energies.MEMBRANES`); ``records``: (kind name,
    layout) pairs of kinds read from their packed records (:data:`~newton_vbd.energies.RECORD_LAYOUTS`,
    ``VBDConfig.tet_layout`` / ``spring_layout``: the one-thread block solve only)."""
    table = kinds(flags.membrane) if flags.triangles else KINDS
    layouts = dict(records)
    return tuple(
        RECORD_LAYOUTS[kind.name][layouts[kind.name]] if kind.name in layouts else kind
        for kind in table
        if getattr(flags, kind.name)
    )


def record_layouts(
    flags: ElementFlags, spring_layout: str, tet_layout: str, branch_free: bool | str = False
) -> tuple[tuple[str, str], ...]:
    """The ``records`` argument of the factories below for ``VBDConfig.spring_layout`` / ``tet_layout`` /
    ``branch_free``: the (kind, layout) pairs not read by the kinds' own ``force_hessian`` from the
    arrays, of the kinds the scene has, in table order (a kind walked branch-free: its layout +
    :data:`~newton_vbd.energies.BRANCH_FREE`, ``"arrays_branch_free"`` included)."""
    free = branch_free_kinds(branch_free)

    def suffix(name):
        return BRANCH_FREE if name in free else ""

    # the triangles' branch-free force and Hessian: the Neo-Hookean membrane's only (the StVK one branches)
    triangles = "arrays" + (suffix("triangles") if flags.membrane == "neo_hookean" else "")
    chosen = (
        ("springs", spring_layout + suffix("springs")),
        ("triangles", triangles),
        ("bending", "arrays" + suffix("bending")),
        ("tets", tet_layout + suffix("tets")),
    )
    return tuple((name, layout) for name, layout in chosen if layout != "arrays" and getattr(flags, name))


def block_unroll(setting: int | str, kinds_: tuple[ElementKind, ...]) -> int:
    """The ``unroll`` of :func:`make_block_solve_kernel` for ``VBDConfig.block_unroll``: an int as given;
    ``"auto"``: 0 (pairs for the kinds walked branch-free, one by one for the others) where a kind of the
    scene is walked branch-free, else 1 (the plain loop: the same kernel as before the setting)."""
    if setting != "auto":
        return setting
    return 0 if any(kind.gather is not None for kind in kinds_) else 1


def _grouping(unroll: int, prefetch: str, layout: str = "csr", records: tuple = ()) -> tuple:
    """The (unroll, prefetch, layout, records) arguments to pass down the factories below: none for the
    plain CSR loop on the arrays, so a factory's default call and the block solve's share one cached
    function."""
    key = (unroll, prefetch, layout) + ((records,) if records else ())
    return () if key == (1, "off", "csr") else key


@functools.cache
def _kind_force_hessian(kind: ElementKind, unroll: int = 1, prefetch: str = "off", layout: str = "csr"):
    """wp.func (i, lane, lanes, x, x_prev, elements, dt, f, h) -> (f, h) plus the kind's elements of
    vertex i that fall to ``lane`` of ``lanes`` (every lanes-th, from the lane-th; 0 of 1: all).

    ``unroll`` > 1 walks them in groups of ``unroll`` (:func:`_kind_force_hessian_groups`); the sums
    are the same additions in the same order, so the result is the same bits. ``layout="sliced"``
    (``VBDConfig.adjacency_layout``) reads the vertex's list from the sliced arrays of its
    :class:`~newton_vbd.types.Adjacency`, all of it (one lane only): the same entries in the same order."""
    if unroll > 1 or prefetch != "off":
        return _kind_force_hessian_groups(kind, unroll, prefetch, layout)
    view, force_hessian = kind.view, kind.force_hessian
    sliced = layout == "sliced"

    @wp.func
    def add_force_hessian(
        i: int,
        lane: int,
        lanes: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        f: wp.vec3,
        h: wp.mat33,
    ):
        data, adj = view(elements)
        f_sum = wp.vec3(f)
        h_sum = wp.mat33(h)
        if wp.static(sliced):
            for k in range(adj.sliced_begin[i], adj.sliced_end[i], wp.static(SLICE_WIDTH)):
                element, corner = element_corner(adj.sliced_entries[k])
                fe, he = force_hessian(element, corner, x, x_prev, data, dt)
                f_sum += fe
                h_sum += he
        else:
            for k in range(adj.offsets[i] + lane, adj.offsets[i + 1], lanes):
                element, corner = element_corner(adj.entries[k])
                fe, he = force_hessian(element, corner, x, x_prev, data, dt)
                f_sum += fe
                h_sum += he
        return f_sum, h_sum

    return add_force_hessian


def _kind_force_hessian_groups(kind: ElementKind, unroll: int, prefetch: str, layout: str = "csr"):
    """:func:`_kind_force_hessian` for ``VBDConfig.block_unroll`` / ``block_prefetch``: memory-level
    parallelism for the latency-bound one-thread-per-vertex solve (benchmarks/RESULTS.md, issue 32).

    A group of ``unroll`` elements loads its ``unroll`` adjacency entries together, then adds the
    elements' forces and Hessians one by one in adjacency order; the remainder (fewer than
    ``unroll``) follows the groups as in the plain loop: the same sums as the plain loop, bitwise.

    With ``prefetch`` ("L1" or "L2") the walk is a two-stage software pipeline one group ahead:
    while a group computes, the next group's element rows (:func:`newton_vbd.prefetch.prefetch_rows`)
    and index rows are prefetched at its start, its corner indices loaded (from cache) and its
    corner positions (x and xᵗ) prefetched at its end; the vertex's adjacency entries are prefetched
    once. Without it each element waits on a chain of dependent loads (entry → rows → corners),
    and each ``*_force_hessian`` branches on its first loads, across which the compiler issues no
    load of the next element. The last group prefetches the remainder.

    ``layout="sliced"``: the walk over the sliced arrays, the vertex's entries ``SLICE_WIDTH`` apart
    (in the place of the lanes' stride; one lane only).

    A kind with ``gather`` (:class:`~newton_vbd.energies.ElementKind`: the branch-free springs, triangles,
    bending and tets, ``VBDConfig.branch_free``) takes a group's elements in pairs: both elements' loads, then both
    elements' arithmetic, added in adjacency order (the same sums).
    """
    view, force_hessian, corners, data_type = kind.view, kind.force_hessian, kind.corners, kind.data_type
    sliced = layout == "sliced"
    # A kind with gather (the branch-free kinds): each pair of a group gathers both, then computes both.
    paired = kind.gather is not None
    gather = kind.gather if paired else force_hessian  # (the placeholders are never compiled)
    gathered_force_hessian = kind.gathered_force_hessian if paired else force_hessian
    level = PREFETCH_LEVELS[prefetch]
    entries_type = wp.types.vector(length=unroll, dtype=wp.int32)
    corners_type = wp.types.vector(length=unroll * corners, dtype=wp.int32)

    @wp.func
    def prefetch_group_rows(k0: int, end: int, lanes: int, entries: wp.array[wp.int32], data: data_type):
        """Stage 1 for the group at ``k0`` (< end): its elements' rows and index rows."""
        for u in range(wp.static(unroll)):
            element = entries[wp.min(k0 + u * lanes, end - 1)] >> 2  # a short group repeats its last
            prefetch_rows(element, data, wp.static(level))
            prefetch_row(data.indices, element, wp.static(level))

    @wp.func
    def prefetch_group_corners(
        k0: int,
        end: int,
        lanes: int,
        entries: wp.array[wp.int32],
        data: data_type,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
    ):
        """Stage 2 for the group at ``k0`` (< end): its corner indices, then x and xᵗ at the corners."""
        vertices = corners_type()
        for u in range(wp.static(unroll)):
            element = entries[wp.min(k0 + u * lanes, end - 1)] >> 2
            for c in range(wp.static(corners)):
                vertices[u * wp.static(corners) + c] = data.indices[element, c]
        for j in range(wp.static(unroll * corners)):
            v = wp.max(vertices[j], 0)  # bending's missing opposite vertex is -1
            prefetch_array(x, v, wp.static(level))
            prefetch_array(x_prev, v, wp.static(level))

    @wp.func
    def add_force_hessian(
        i: int,
        lane: int,
        lanes: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        f: wp.vec3,
        h: wp.mat33,
    ):
        data, adj = view(elements)
        f_sum = wp.vec3(f)
        h_sum = wp.mat33(h)
        if wp.static(sliced):
            table = adj.sliced_entries
            begin = adj.sliced_begin[i]
            end = adj.sliced_end[i]
            step = int(wp.static(SLICE_WIDTH))
        else:
            table = adj.entries
            begin = adj.offsets[i] + lane
            end = adj.offsets[i + 1]
            step = lanes
        count = wp.max(end - begin + step - 1, 0) // step  # this lane's elements
        groups = count // wp.static(unroll)
        stride = wp.static(unroll) * step
        if wp.static(level > 0):
            if begin < end:  # the vertex's entries (one or two cache lines in CSR), then the first group
                prefetch_array(table, begin, wp.static(level))
                prefetch_array(table, end - 1, wp.static(level))
                prefetch_group_rows(begin, end, step, table, data)
                prefetch_group_corners(begin, end, step, table, data, x, x_prev)
        for g in range(groups):
            k = begin + g * stride
            entries = entries_type()
            for u in range(wp.static(unroll)):
                entries[u] = table[k + u * step]
            if wp.static(level > 0):
                if k + stride < end:
                    prefetch_group_rows(k + stride, end, step, table, data)
            if wp.static(paired):  # two elements' loads, then their arithmetic (in adjacency order)
                for q in range(wp.static(unroll // 2)):
                    element0, corner0 = element_corner(entries[2 * q])
                    element1, corner1 = element_corner(entries[2 * q + 1])
                    gathered0 = gather(element0, corner0, x, x_prev, data)
                    gathered1 = gather(element1, corner1, x, x_prev, data)
                    fe, he = gathered_force_hessian(gathered0, dt)
                    f_sum += fe
                    h_sum += he
                    fe, he = gathered_force_hessian(gathered1, dt)
                    f_sum += fe
                    h_sum += he
                if wp.static(unroll % 2 == 1):
                    element, corner = element_corner(entries[unroll - 1])
                    fe, he = force_hessian(element, corner, x, x_prev, data, dt)
                    f_sum += fe
                    h_sum += he
            else:
                for u in range(wp.static(unroll)):
                    element, corner = element_corner(entries[u])
                    fe, he = force_hessian(element, corner, x, x_prev, data, dt)
                    f_sum += fe
                    h_sum += he
            if wp.static(level > 0):
                if k + stride < end:
                    prefetch_group_corners(k + stride, end, step, table, data, x, x_prev)
        for k in range(begin + groups * stride, end, step):
            element, corner = element_corner(table[k])
            fe, he = force_hessian(element, corner, x, x_prev, data, dt)
            f_sum += fe
            h_sum += he
        return f_sum, h_sum

    return add_force_hessian


@functools.cache
def _kind_energy(kind: ElementKind):
    """wp.func (i, p, x, x_prev, elements, dt, energy) -> energy plus kind's elements at vertex i (x_i = p)."""
    view, element_energy = kind.view, kind.energy

    @wp.func
    def add_energy(
        i: int,
        p: wp.vec3,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        energy: float,
    ) -> float:
        data, adj = view(elements)
        total = float(energy)
        for k in range(adj.offsets[i], adj.offsets[i + 1]):
            element, corner = element_corner(adj.entries[k])
            total += element_energy(element, corner, p, x, x_prev, data, dt)
        return total

    return add_energy


@wp.func
def _no_force_hessian(
    i: int,
    lane: int,
    lanes: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    elements: Elements,
    dt: float,
    f: wp.vec3,
    h: wp.mat33,
):
    return f, h


@functools.cache
def _sum_force_hessian(kinds_: tuple[ElementKind, ...], unroll: int = 1, prefetch: str = "off", layout: str = "csr"):
    """wp.func (i, lane, lanes, x, x_prev, elements, dt, f, h) -> (f, h) plus the elements of every kind
    of ``kinds_`` at vertex i, in order: each kind's function continues the running sum, so the order
    of additions is one fixed sequence (``unroll``, ``prefetch``, ``layout``: :func:`_kind_force_hessian`).

    A chain of closures rather than a ``wp.static`` loop over a tuple: Warp puts every function a
    closure refers to into the kernel's cache hash, but of ``wp.static(terms[n])`` in a loop only the
    last kind's, so an edit of another kind's energy would load a stale cached kernel.
    """
    if not kinds_:
        return _no_force_hessian
    group = _grouping(unroll, prefetch, layout)
    # unroll 0 (VBDConfig.block_unroll="auto"): pairs for the kinds walked branch-free, one by one otherwise
    kind_unroll = unroll if unroll > 0 else (2 if kinds_[-1].gather is not None else 1)
    head = _sum_force_hessian(kinds_[:-1], *group)
    term = _kind_force_hessian(kinds_[-1], *_grouping(kind_unroll, prefetch, layout))

    @wp.func
    def add_force_hessian(
        i: int,
        lane: int,
        lanes: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        f: wp.vec3,
        h: wp.mat33,
    ):
        f_head, h_head = head(i, lane, lanes, x, x_prev, elements, dt, f, h)
        f_sum, h_sum = term(i, lane, lanes, x, x_prev, elements, dt, f_head, h_head)
        return f_sum, h_sum

    return add_force_hessian


@functools.cache
def make_lane_force_hessian(
    flags: ElementFlags, unroll: int = 1, prefetch: str = "off", layout: str = "csr", records: tuple = ()
):
    """wp.func (i, lane, lanes, x, x_prev, elements, dt) -> (f, H): the share of ``lane`` of the elastic
    force and Hessian block at vertex i (the lanes' shares sum to the whole).

    The kinds of the scene are summed in table order into one accumulator (:func:`_sum_force_hessian`);
    ``unroll`` and ``prefetch`` group each kind's elements (:func:`_kind_force_hessian_groups`);
    ``layout="sliced"`` reads the sliced lists (one lane only: :func:`_kind_force_hessian`);
    ``records`` reads those kinds from their records (:func:`record_layouts`).
    """
    terms = _sum_force_hessian(scene_kinds(flags, records), *_grouping(unroll, prefetch, layout))

    @wp.func
    def lane_force_hessian(
        i: int, lane: int, lanes: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float
    ):
        f, h = terms(i, lane, lanes, x, x_prev, elements, dt, wp.vec3(0.0), wp.mat33(0.0))
        return f, h

    return lane_force_hessian


@wp.func
def _no_lane_gathered(
    i: int, lane: int, lanes: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float
):
    return wp.vec3(0.0), wp.mat33(0.0)


@functools.cache
def _lane_gathered_force_hessian(kinds_: tuple[ElementKind, ...]):
    """wp.func (i, lane, lanes, x, x_prev, elements, dt) -> (f, h): :func:`make_lane_force_hessian`'s share of
    ``lane`` with every kind's first element of the lane loaded before any kind's arithmetic
    (``VBDConfig.lane_gather``). The lane's first element of a kind with ``gather`` (the branch-free
    layouts, :data:`~newton_vbd.energies.RECORD_LAYOUTS`) is gathered whether or not the vertex has it
    (an absent one reads a valid entry of the kind's table, and its force and Hessian are dropped by a
    select), then the later kinds' are (a chain of closures, one kind a level: the cache hash, see
    :func:`_sum_force_hessian`), then each kind's arithmetic, innermost first; a lane's further elements
    (a vertex with more than ``lanes`` of a kind) and the kinds without ``gather`` follow one by one.
    The same terms as :func:`make_lane_force_hessian`, added in another order: equal to rounding."""
    if not kinds_:
        return _no_lane_gathered
    kind, tail = kinds_[0], _lane_gathered_force_hessian(kinds_[1:])
    view, force_hessian = kind.view, kind.force_hessian
    paired = kind.gather is not None
    gather = kind.gather if paired else force_hessian  # (the placeholders are never compiled)
    gathered_force_hessian = kind.gathered_force_hessian if paired else force_hessian

    @wp.func
    def lane_gathered(
        i: int, lane: int, lanes: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float
    ):
        data, adj = view(elements)
        begin = adj.offsets[i] + lane
        end = adj.offsets[i + 1]
        if wp.static(paired):
            have = begin < end
            element, corner = element_corner(adj.entries[wp.min(begin, adj.entries.shape[0] - 1)])
            gathered = gather(element, corner, x, x_prev, data)
            f, h = tail(i, lane, lanes, x, x_prev, elements, dt)
            fe, he = gathered_force_hessian(gathered, dt)
            f += wp.where(have, fe, wp.vec3(0.0))
            h += wp.where(have, he, wp.mat33(0.0))
            begin += lanes
        else:
            f, h = tail(i, lane, lanes, x, x_prev, elements, dt)
        # The loop of _kind_force_hessian's walk, written out: calling that walk from lane + lanes takes the
        # membrane kernel from 120 to 123 registers (ptxas, sm_90), 16 resident warps an SM instead of the 17
        # that the 8,385-vertex membrane's colors of 2,145 blocks need on 132 SMs.
        for k in range(begin, end, lanes):
            element, corner = element_corner(adj.entries[k])
            fe, he = force_hessian(element, corner, x, x_prev, data, dt)
            f += fe
            h += he
        return f, h

    return lane_gathered


@functools.cache
def make_vertex_force_hessian(
    flags: ElementFlags, unroll: int = 1, prefetch: str = "off", layout: str = "csr", records: tuple = ()
):
    """wp.func (i, x, x_prev, elements, dt) -> (f, H): elastic force and Hessian block at vertex i
    (``unroll``, ``prefetch``, ``layout``, ``records``: :func:`make_lane_force_hessian`)."""
    lane_force_hessian = make_lane_force_hessian(flags, *_grouping(unroll, prefetch, layout, records))

    @wp.func
    def vertex_force_hessian(i: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float):
        return lane_force_hessian(i, 0, 1, x, x_prev, elements, dt)

    return vertex_force_hessian


@wp.func
def _no_energy(
    i: int, p: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float, energy: float
) -> float:
    return energy


@functools.cache
def _sum_energy(kinds_: tuple[ElementKind, ...]):
    """wp.func (i, p, x, x_prev, elements, dt, energy) -> energy plus every kind of ``kinds_`` at vertex i
    (x_i = p), in order; a chain of closures for the reason of :func:`_sum_force_hessian`."""
    if not kinds_:
        return _no_energy
    head, term = _sum_energy(kinds_[:-1]), _kind_energy(kinds_[-1])

    @wp.func
    def add_energy(
        i: int,
        p: wp.vec3,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        energy: float,
    ) -> float:
        return term(i, p, x, x_prev, elements, dt, head(i, p, x, x_prev, elements, dt, energy))

    return add_energy


@functools.cache
def make_vertex_energy(flags: ElementFlags):
    """wp.func (i, p, x, x_prev, elements, dt) -> Σ E_e over the elements of vertex i, with x_i = p."""
    terms = _sum_energy(scene_kinds(flags))

    @wp.func
    def vertex_energy(
        i: int, p: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], elements: Elements, dt: float
    ) -> float:
        return terms(i, p, x, x_prev, elements, dt, float(0.0))

    return vertex_energy


@functools.cache
def make_lane_contact_force_hessian(contacts: ContactFlags):
    """wp.func (i, lane, lanes, x, x_prev, contacts, dt) -> (f, H): the share of ``lane`` of the
    contact force and Hessian block at vertex i (each contact list split over the lanes)."""

    @wp.func
    def lane_contact_force_hessian(
        i: int, lane: int, lanes: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
    ):
        f = wp.vec3(0.0)
        h = wp.mat33(0.0)
        if wp.static(contacts.shapes):
            cap = data.shapes.capacity
            for k in range(lane, wp.min(data.shapes.count[i], cap), lanes):
                fe, he = shape_contact_force_hessian(i * cap + k, 0, x, x_prev, data, dt)
                f += fe
                h += he
        if wp.static(contacts.self_contact):
            s = data.surface
            for k in range(lane, wp.min(s.vt_count[i], s.vt_capacity), lanes):
                fe, he = vt_contact_force_hessian(i * s.vt_capacity + k, 0, x, x_prev, data, dt)
                f += fe
                h += he
            for k in range(lane, wp.min(s.corner_count[i], s.corner_capacity), lanes):
                slot, corner = element_corner(s.corner_entries[i * s.corner_capacity + k])
                fe, he = vt_contact_force_hessian(slot, corner, x, x_prev, data, dt)
                f += fe
                h += he
            for k in range(lane, wp.min(s.endpoint_count[i], s.endpoint_capacity), lanes):
                slot, corner = element_corner(s.endpoint_entries[i * s.endpoint_capacity + k])
                fe, he = ee_contact_force_hessian(slot, corner, x, x_prev, data, dt)
                f += fe
                h += he
        if wp.static(contacts.attachments):
            att = data.attachments
            for k in range(att.offsets[i] + lane, att.offsets[i + 1], lanes):
                fe, he = attachment_force_hessian(att.entries[k], 0, x, x_prev, data, dt)
                f += fe
                h += he
        return f, h

    return lane_contact_force_hessian


@functools.cache
def make_vertex_contact_force_hessian(contacts: ContactFlags):
    """wp.func (i, x, x_prev, contacts, dt) -> (f, H): contact force and Hessian block at vertex i."""
    lane_contact_force_hessian = make_lane_contact_force_hessian(contacts)

    @wp.func
    def vertex_contact_force_hessian(
        i: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
    ):
        return lane_contact_force_hessian(i, 0, 1, x, x_prev, data, dt)

    return vertex_contact_force_hessian


@functools.cache
def make_vertex_contact_energy(contacts: ContactFlags):
    """wp.func (i, p, x, x_prev, contacts, dt) -> Σ contact energies of vertex i, with x_i = p."""

    @wp.func
    def vertex_contact_energy(
        i: int, p: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
    ) -> float:
        energy = float(0.0)
        if wp.static(contacts.shapes):
            cap = data.shapes.capacity
            for k in range(wp.min(data.shapes.count[i], cap)):
                energy += shape_contact_energy(i * cap + k, 0, p, x, x_prev, data, dt)
        if wp.static(contacts.self_contact):
            s = data.surface
            for k in range(wp.min(s.vt_count[i], s.vt_capacity)):
                energy += vt_contact_energy(i * s.vt_capacity + k, 0, p, x, x_prev, data, dt)
            for k in range(wp.min(s.corner_count[i], s.corner_capacity)):
                slot, corner = element_corner(s.corner_entries[i * s.corner_capacity + k])
                energy += vt_contact_energy(slot, corner, p, x, x_prev, data, dt)
            for k in range(wp.min(s.endpoint_count[i], s.endpoint_capacity)):
                slot, corner = element_corner(s.endpoint_entries[i * s.endpoint_capacity + k])
                energy += ee_contact_energy(slot, corner, p, x, x_prev, data, dt)
        if wp.static(contacts.attachments):
            att = data.attachments
            for k in range(att.offsets[i], att.offsets[i + 1]):
                energy += attachment_energy(att.entries[k], 0, p, x, x_prev, data, dt)
        return energy

    return vertex_contact_energy


vec12 = wp.types.vector(length=12, dtype=wp.float32)


@wp.func
def pack_force_hessian(f: wp.vec3, h: wp.mat33):
    """(f, H) as one vector of 12 (the lanes' single tile sum)."""
    return vec12(f[0], f[1], f[2], h[0, 0], h[0, 1], h[0, 2], h[1, 0], h[1, 1], h[1, 2], h[2, 0], h[2, 1], h[2, 2])


@wp.func
def unpack_force_hessian(v: vec12):
    """:func:`pack_force_hessian` undone."""
    return wp.vec3(v[0], v[1], v[2]), wp.mat33(v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11])


@wp.func
def local_newton_step(di: wp.vec3, yd: wp.vec3, stiffness: float, f_el: wp.vec3, h_el: wp.mat33, det_epsilon: float):
    """(solvable, Δx): the 3×3 Newton step Δx = H⁻¹ f on G_i (paper Eq. 12) from the element and
    contact force f_el and Hessian h_el plus the inertia term m/h² ‖x − y‖²/2, with x − y taken as
    d − (y − xᵗ) (displacements from xᵗ, no cancellation of absolute positions); a (near-)singular
    H (|det H| ≤ ε (tr H / 3)³) is skipped, as in the paper."""
    f = f_el - stiffness * (di - yd)
    h = h_el + stiffness * wp.identity(n=3, dtype=float)
    scale = wp.trace(h) / 3.0
    if wp.abs(wp.determinant(h)) <= det_epsilon * scale * scale * scale:
        return False, wp.vec3(0.0)
    return True, wp.inverse(h) * f


@wp.func
def add_sweep_residual(
    i: int,
    f_el: wp.vec3,
    h_el: wp.mat33,
    di: wp.vec3,
    yd: wp.vec3,
    stiffness: float,
    x_prev: wp.array[wp.vec3],
    row: int,
    record_out: wp.array2d[wp.float64],
):
    """‖f_i‖² (f_i = −∂G/∂x_i before vertex i's update) and its float32 floor into ``row`` of the
    convergence record, as :func:`newton_vbd.convergence.make_residual_kernel` would at this iterate."""
    f = f_el - stiffness * (di - yd)
    xi = x_prev[i] + di
    yi = x_prev[i] + yd
    floor = ROUNDOFF * EPS32 * (stiffness + wp.trace(h_el) / 3.0) * (wp.length(xi) + wp.length(yi))
    wp.atomic_add(record_out, row, RESIDUAL_SQ, wp.float64(wp.length_sq(f)))
    wp.atomic_add(record_out, row, FLOOR_SQ, wp.float64(floor) * wp.float64(floor))


@wp.func
def move_vertex(i: int, d_new: wp.vec3, stage: SweepStage):
    """Vertex i to displacement ``d_new``: d and x = xᵗ + d of the stage's iterate."""
    stage.d[i] = d_new
    stage.x[i] = stage.x_prev[i] + d_new


@functools.cache
def make_vertex_update(
    flags: ElementFlags, line_search: bool, contacts: ContactFlags = NO_CONTACTS, sweep_residual: bool = False
):
    """wp.func (i, xi, stiffness, f_elastic, h_elastic, stage, contacts, row, record_out): the block solve
    of free vertex i at x_i = ``xi`` with inertia m_i/h² = ``stiffness``, given its elastic force and
    Hessian block (the sums over its incident elements):
    its contacts added, (its residual before the update added to ``row``), the local Newton step,
    (the line search on G_i) and the move. Shared by the one-thread-per-vertex kernel
    (:func:`make_block_solve_kernel`) and the split solve's second pass
    (:mod:`newton_vbd.split_solve`), which differ only in how they sum the elements."""
    vertex_energy = make_vertex_energy(flags)
    has_contacts = contacts.any
    vertex_contact_force_hessian = make_vertex_contact_force_hessian(contacts)
    vertex_contact_energy = make_vertex_contact_energy(contacts)

    @wp.func
    def vertex_update(
        i: int,
        xi: wp.vec3,
        stiffness: float,
        f_elastic: wp.vec3,
        h_elastic: wp.mat33,
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        record_out: wp.array2d[wp.float64],
    ):
        x_out, x_prev, dt = stage.x, stage.x_prev, stage.dt
        f_el = f_elastic
        h_el = h_elastic
        if wp.static(has_contacts):
            f_c, h_c = vertex_contact_force_hessian(i, x_out, x_prev, contacts, dt)
            f_el += f_c
            h_el += h_c
        di = stage.d[i]
        yd = stage.target_displacement[i]
        if wp.static(sweep_residual):
            add_sweep_residual(i, f_el, h_el, di, yd, stiffness, x_prev, row, record_out)
        solvable, dx = local_newton_step(di, yd, stiffness, f_el, h_el, stage.det_epsilon)
        if not solvable:
            return
        if wp.static(line_search):
            # Backtrack on G_i (paper Sec. 3.4): keep the first halving that does not increase it.
            g0 = 0.5 * stiffness * wp.length_sq(di - yd) + vertex_energy(i, xi, x_out, x_prev, stage.elements, dt)
            if wp.static(has_contacts):
                g0 += vertex_contact_energy(i, xi, x_out, x_prev, contacts, dt)
            accepted = int(0)
            for _ in range(stage.line_search_steps):
                if accepted == 0:
                    p = x_prev[i] + (di + dx)
                    g = 0.5 * stiffness * wp.length_sq(di + dx - yd)
                    g += vertex_energy(i, p, x_out, x_prev, stage.elements, dt)
                    if wp.static(has_contacts):
                        g += vertex_contact_energy(i, p, x_out, x_prev, contacts, dt)
                    if g <= g0:
                        accepted = 1
                    else:
                        dx = 0.5 * dx
            if accepted == 0:
                return
        move_vertex(i, di + dx, stage)

    return vertex_update


def solve_kernel_suffix(flags: ElementFlags, line_search: bool, contacts: ContactFlags, sweep_residual: bool) -> str:
    """The part of a block-solve kernel's name its specialization sets (kinds, line search, contacts, residual)."""
    key = f"{flags.describe().replace('+', '_')}{'_ls' if line_search else ''}"
    if contacts.any:
        key += f"_contacts_{contacts.describe().replace('+', '_')}"
    if sweep_residual:
        key += "_residual"
    return key


@functools.cache
def make_block_solve_kernel(
    flags: ElementFlags,
    line_search: bool,
    contacts: ContactFlags = NO_CONTACTS,
    sweep_residual: bool = False,
    unroll: int = 1,
    prefetch: str = "off",
    layout: str = "csr",
    records: tuple[tuple[str, str], ...] = (),
):
    """The per-color solve kernel for a scene's element and contact kinds, with or without line search;
    with ``sweep_residual``, each vertex also adds its residual before the update to a record row.
    ``unroll`` and ``prefetch`` (``VBDConfig.block_unroll``, ``block_prefetch``) group the walk over
    each kind's elements for memory-level parallelism (:func:`_kind_force_hessian_groups`): the same
    sums, bitwise; ``layout`` (``VBDConfig.adjacency_layout``) is where it reads each vertex's list
    (the sliced arrays: their slices must be of the colors the kernel is launched on); ``records``
    (:func:`record_layouts`: ``VBDConfig.spring_layout``, ``tet_layout``) the kinds whose force and Hessian
    it reads from their records (each ``*Data.records`` must be packed; the line search's energies read
    the arrays). The rest of a vertex's solve is :func:`make_vertex_update`."""
    vertex_force_hessian = make_vertex_force_hessian(flags, *_grouping(unroll, prefetch, layout, records))
    vertex_update = make_vertex_update(flags, line_search, contacts, sweep_residual)

    def block_solve(
        # Model and state in (the stage's x and d are read and written in place):
        color_vertices: wp.array[wp.int32],
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        # Out:
        record_out: wp.array2d[wp.float64],  # with sweep_residual: the residual is added to its row
    ):
        i = color_vertices[wp.tid()]
        if not is_free(i, stage.mass, stage.particle_flags):
            return
        x_out, x_prev, dt = stage.x, stage.x_prev, stage.dt
        xi = x_out[i]
        stiffness = stage.mass[i] / (dt * dt)
        f_el, h_el = vertex_force_hessian(i, x_out, x_prev, stage.elements, dt)
        vertex_update(i, xi, stiffness, f_el, h_el, stage, contacts, row, record_out)

    key = "vbd_block_solve_" + solve_kernel_suffix(flags, line_search, contacts, sweep_residual)
    if unroll > 1:
        key += f"_unroll{unroll}"
    elif unroll == 0:
        key += "_unrollauto"
    if prefetch != "off":
        key += f"_prefetch{prefetch}"
    if layout != "csr":
        key += f"_{layout}"
    for name, record_layout in records:
        key += f"_{name}_{record_layout}"
    return wp.kernel(block_solve, name=key, module="unique", module_options=MODULE_OPTIONS)


@functools.cache
def make_lane_block_solve_kernel(
    flags: ElementFlags, contacts: ContactFlags = NO_CONTACTS, sweep_residual: bool = False, gather: bool = False
):
    """The per-color solve with the elements and contacts of a vertex spread over the lanes of a block.

    Launched with ``wp.launch_tiled(dim=[color size], block_dim=lanes)``: lane l of the block of
    vertex i gathers every lanes-th incident element (and contact) from the l-th, a tile sum
    reduces the shares, and lane 0 takes the Newton step. Small colors have too few vertices to
    fill a GPU with one thread each; this spreads a vertex's ~20 elements over its lanes. No
    line search (that uses :func:`make_block_solve_kernel`). On the CPU ``block_dim`` is 1, so
    the one lane walks every element in the serial kernel's order.

    ``gather`` (``VBDConfig.lane_gather``): each lane loads its first element of every kind before any
    kind's arithmetic, through the kinds' branch-free gathers (:func:`_lane_gathered_force_hessian`;
    a lane's shares equal to rounding, not bitwise), the lanes' forces and Hessians are summed as
    one tile of 12 numbers (one reduction, not two), and the vertex's d and y − xᵗ are loaded before
    the walk (every lane: one broadcast load), not after the reduction.
    """
    if gather:
        records = record_layouts(flags, "arrays", "arrays", True)
        lane_force_hessian = _lane_gathered_force_hessian(scene_kinds(flags, records))
    else:
        lane_force_hessian = make_lane_force_hessian(flags)
    has_contacts = contacts.any
    lane_contact_force_hessian = make_lane_contact_force_hessian(contacts)

    def block_solve_lanes(
        # Model and state in (the stage's x and d are read and written in place):
        color_vertices: wp.array[wp.int32],
        stage: SweepStage,
        contacts: ContactData,
        row: int,
        # Out:
        record_out: wp.array2d[wp.float64],  # with sweep_residual: the residual is added to its row
    ):
        v, lane = wp.tid()
        i = color_vertices[v]
        free = is_free(i, stage.mass, stage.particle_flags)
        if wp.static(gather):  # the step's own loads before the walk, not after the reduction's barrier
            di = stage.d[i]
            yd = stage.target_displacement[i]
        f = wp.vec3(0.0)
        h = wp.mat33(0.0)
        if free:  # every lane reaches the tile sums below, free or not
            f, h = lane_force_hessian(i, lane, wp.block_dim(), stage.x, stage.x_prev, stage.elements, stage.dt)
            if wp.static(has_contacts):
                f_c, h_c = lane_contact_force_hessian(
                    i, lane, wp.block_dim(), stage.x, stage.x_prev, contacts, stage.dt
                )
                f += f_c
                h += h_c
        if wp.static(gather):  # one reduction of the 12 numbers
            fh = wp.tile_sum(wp.tile(pack_force_hessian(f, h), preserve_type=True))
            if lane != 0 or not free:
                return
            f_i, h_i = unpack_force_hessian(fh[0])
        else:
            f_sum = wp.tile_sum(wp.tile(f, preserve_type=True))
            h_sum = wp.tile_sum(wp.tile(h, preserve_type=True))
            if lane != 0 or not free:
                return
            f_i, h_i = f_sum[0], h_sum[0]
            di = stage.d[i]
            yd = stage.target_displacement[i]
        stiffness = stage.mass[i] / (stage.dt * stage.dt)
        if wp.static(sweep_residual):
            add_sweep_residual(i, f_i, h_i, di, yd, stiffness, stage.x_prev, row, record_out)
        solvable, dx = local_newton_step(di, yd, stiffness, f_i, h_i, stage.det_epsilon)
        if solvable:
            move_vertex(i, di + dx, stage)

    key = f"vbd_block_solve_lanes_{flags.describe().replace('+', '_')}"
    if gather:
        key += "_gather"
    if has_contacts:
        key += f"_contacts_{contacts.describe().replace('+', '_')}"
    if sweep_residual:
        key += "_residual"
    return wp.kernel(block_solve_lanes, name=key, module="unique", module_options=MODULE_OPTIONS)
