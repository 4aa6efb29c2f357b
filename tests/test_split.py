"""The split block solve (``VBDConfig.block_split``, issue 32 item 3; "auto" by default, CUDA only)
computes what the one-thread-per-vertex solve computes: each corner's force and Hessian in a column
slot (the Hessian as its upper triangle: every kind's corner block is exactly symmetric, which the
bitwise trajectories check), summed per vertex in adjacency order, then the same update, so whole
trajectories agree bitwise on the CPU.

Two tiny scenes: the membrane cloth the default splits on CUDA (triangles + bending, a pinned edge
whose vertices pass 2 skips, boundary edges whose bending takes the eager early exit), and one with
every kind the first pass dispatches on (springs, membrane triangles, bending, tets: four kinds per
vertex column) plus ground contacts, whose serial kernel ``tests/test_unroll.py`` compiles too.
"""

import newton
import numpy as np
import pytest
from test_unroll import _scene as _every_kind

import newton_vbd
import newton_vbd.particle_solve
from newton_vbd.apps import scenes
from newton_vbd.split_solve import SplitSolve, auto_split_colors, color_ranges, default_prefix, slot_rows


def _membrane_cloth():
    model = scenes.hanging_cloth(1).finalize("cpu")
    return model, 1.0 / 600.0, False


def _every_kind_on_ground():
    return _every_kind(), 1.0 / 240.0, True


def _run(model, dt, collide, steps, split_colors=None, **config):
    solver = newton_vbd.SolverVBD(model, iterations=4, **config)
    if split_colors is not None:  # only some colors split (block_split="auto"'s mask)
        solver.particles.split = SplitSolve.of(solver.particles, split_colors=split_colors)
    split = solver.particles.split
    if split is not None:  # a slot the first pass does not write poisons the trajectory
        split.slots.v.fill_(np.nan)
        split.slots.c.fill_(np.nan)
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    s0, s1 = model.state(), model.state()
    for _ in range(steps):
        if collide:
            pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, dt)
        s0, s1 = s1, s0
    return solver, s0


@pytest.mark.parametrize(
    ("case", "prefix"),
    [
        (_membrane_cloth, None),
        (_membrane_cloth, 1),
        (_membrane_cloth, 40),
        (_every_kind_on_ground, None),
        (_every_kind_on_ground, 1),
    ],
    ids=["membrane_cloth", "membrane_cloth_prefix1", "membrane_cloth_prefix_all", "every_kind", "every_kind_prefix1"],
)
def test_split_solve_matches_the_serial_solve_bitwise_on_cpu(case, prefix):
    """Bitwise the serial solve with the default prefix (row 0 sums a vertex's entries before its bending
    ones: the membrane's 6 triangles; then bending's rank-one slots), with prefix 1 (a slot per entry,
    triangles' too; on the scene of every kind also the tets' full slots after bending's rank-one ones)
    and with one longer than any vertex's entries (row 0 sums them all)."""
    model, dt, collide = case()
    # the default block_split ("auto"): no split on the CPU; the branching walk the split's passes compute
    serial_solver, serial = _run(model, dt, collide, 3, branch_free=False, block_unroll=1)
    options = {} if prefix is None else {"block_split_prefix": prefix}
    solver, split = _run(model, dt, collide, 3, block_split="always", **options)
    p = solver.particles
    assert serial_solver.config.block_split == "auto"
    assert serial_solver.particles.split is None and p.split is not None
    if prefix is None:  # the default: a vertex's most entries before its bending ones (the membrane's triangles)
        before_bending = [k for k in ("springs", "triangles") if getattr(p.flags, k)]
        offsets = [getattr(p.elements, f"{k}_adj").offsets.numpy() for k in before_bending]
        before = int(max(sum(np.diff(o) for o in offsets)))
        assert p.split.prefix == before > 1 and (collide or before == 6)
    else:
        assert p.split.prefix == prefix
    assert p.split.vertex_kernel.key == "vbd_split_vertices_" + serial_solver.particles.block_solve.key[16:]
    kinds = [k for k in ("springs", "triangles", "bending", "tets") if getattr(p.flags, k)]
    assert kinds == (["springs", "triangles", "bending", "tets"] if collide else ["triangles", "bending"])
    # Every adjacency entry of every color is in its vertex's ranges, and the slots cover every entry
    # past the prefix (rows below the deepest vertex's: padding for the others).
    total = sum(getattr(p.elements, f"{k}_adj").entries.shape[0] for k in kinds)
    counts = [c.ends.numpy()[-1] for c in p.split.colors]
    assert sum(int(c.sum()) for c in counts) == total > 0
    depth = max(int(c.max()) for c in counts)
    rows = [slot_rows(int(c.max()), p.split.prefix) for c in counts]
    assert p.split.slot_counts == [r * len(c) for r, c in zip(rows, counts, strict=True)]
    if prefix == 40:
        assert depth < 40 and rows == [1] * len(rows)  # every entry in row 0
    else:
        assert max(rows) > 1 and any(((c > p.split.prefix) & (c < depth)).any() for c in counts)
        # slot rows per kind: bending's rank-one ones, and the full ones of the other kinds past the prefix
        bending = kinds.index("bending")
        assert p.split.rows[bending] > 0 and p.split.slots.c.shape[1] > 0
        # prefix 1: full slots of every kind beside bending's (after them too: tets); the default: bending's only
        assert (p.split.rows.sum() - p.split.rows[bending] > 0) == (prefix == 1)
        if collide and prefix == 1:
            assert p.split.rows[kinds.index("tets")] > 0
    # pass 2's per-kind slot sums (four loads at a time): groups and remainders of full and rank-one slots
    remainders, largest = {False: set(), True: set()}, {False: 0, True: 0}
    for c in p.split.colors:
        ends = c.ends.numpy().astype(np.int64)
        starts = np.concatenate([np.zeros_like(ends[:1]), ends[:-1]])
        for kind, n in zip(kinds, np.maximum(ends - np.maximum(starts, p.split.prefix), 0), strict=True):
            remainders[kind == "bending"] |= set((n[n > 0] % 4).tolist())
            largest[kind == "bending"] = max(largest[kind == "bending"], int(n.max()))
    if prefix != 40 and not (collide and prefix is None):
        assert largest[True] >= 4 and {1, 2, 3} <= remainders[True]
    if collide and prefix == 1:
        assert largest[False] >= 4 and {1, 2, 3} <= remainders[False]
    if collide:
        assert p.contacts.data.shapes.count.numpy().sum() > 0, "the case must exercise ground contacts"
    else:
        assert (model.particle_mass.numpy() == 0.0).any(), "the case must have pinned vertices"
        assert (p.elements.bending.indices.numpy()[:, :2] < 0).any()  # boundary edges: the eager early exit
    q = serial.particle_q.numpy()
    assert np.isfinite(q).all() and np.abs(q - model.particle_q.numpy()).max() > 1.0e-4  # it moved
    assert q.tobytes() == split.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == split.particle_qd.numpy().tobytes()


def test_split_of_some_colors_matches_the_serial_solve_bitwise_on_cpu():
    """Only some colors split (``block_split="auto"``'s mask; the others take the one-thread kernel and
    get no slots or layout)."""
    model, dt, collide = _membrane_cloth()
    _, serial = _run(model, dt, collide, 3)
    colors = len(newton_vbd.SolverVBD(model).particles.color_groups)
    mask = [c % 2 == 0 for c in range(colors)]
    solver, split = _run(model, dt, collide, 3, split_colors=mask, block_split="always")
    p = solver.particles
    assert colors >= 2 and [p.split.covers(c) for c in range(colors)] == mask
    assert [n > 0 for n in p.split.slot_counts] == mask and [c is not None for c in p.split.colors] == mask
    assert serial.particle_q.numpy().tobytes() == split.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == split.particle_qd.numpy().tobytes()


def test_color_ranges_hold_each_vertex_entries_kind_by_kind_in_adjacency_order():
    """Entry k of a color's j-th vertex runs over its entries kind by kind (table order), each kind's in
    adjacency order: kind q for k in [ends[q - 1, j], ends[q, j]), at base[q, j] + k of its CSR."""
    rng = np.random.default_rng(4)
    adjacency = []
    for _ in range(3):
        counts = rng.integers(0, 4, size=10)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        adjacency.append((offsets, rng.integers(0, 1000, size=offsets[-1]).astype(np.int32)))
    vertices = np.array([7, 2, 9, 0, 5], dtype=np.int32)
    ends, base = color_ranges(vertices, adjacency)
    assert ends.dtype == base.dtype == np.int32 and ends.shape == base.shape == (3, len(vertices))
    for j, v in enumerate(vertices):
        walk = [(q, e) for q, (offsets, entries) in enumerate(adjacency) for e in entries[offsets[v] : offsets[v + 1]]]
        assert ends[-1, j] == len(walk)
        columns = []
        for k in range(ends[-1, j]):
            q = int((k >= ends[:-1, j]).sum())  # the kernels' select: the last kind whose run starts at or before k
            columns.append((q, adjacency[q][1][base[q, j] + k]))
        assert columns == walk
    assert slot_rows(18, 11) == 8 and slot_rows(5, 11) == 1 and slot_rows(18, 1) == 18 and slot_rows(0, 1) == 1


def test_auto_splits_membrane_colors_within_the_bounds_only():
    cloth = newton_vbd.SolverVBD(scenes.hanging_cloth(1).finalize("cpu")).particles.flags
    tets = newton_vbd.SolverVBD(_every_kind()).particles.flags
    sizes = [99, 100, 250, 251, 7]
    assert auto_split_colors(cloth, sizes, 10, (10, 25)) == [False, True, True, False, False]
    assert auto_split_colors(tets, sizes, 10, (10, 25)) == [False] * 5  # not only triangles and bending
    # "auto" (the default) is CUDA only: the CPU keeps the serial solve.
    assert newton_vbd.VBDConfig().block_split == "auto"
    assert newton_vbd.SolverVBD(scenes.hanging_cloth(1).finalize("cpu")).particles.split is None


def test_default_prefix_is_one_without_bending():
    """Without a rank-one kind a prefix would only lengthen the first pass's walk: a slot per entry."""
    b = newton.ModelBuilder()
    scenes.add_soft_cube(b, (0.0, 0.0, 0.5), 0.1, 2, density=500.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=0.0)
    flags = newton_vbd.SolverVBD(b.finalize("cpu")).particles.flags
    assert flags.tets and not flags.bending
    adjacency = [(np.array([0, 3, 5]), np.zeros(5, dtype=np.int32))]
    assert default_prefix(flags, adjacency) == 1


def test_split_is_cuda_only_unless_always():
    model = scenes.hanging_cloth(1).finalize("cpu")
    assert newton_vbd.SolverVBD(model, block_split=True).particles.split is None  # CPU: the serial solve


@pytest.mark.parametrize("value", ["on", 1, 0, "cuda", None])
def test_block_split_is_validated(value):
    with pytest.raises(ValueError, match="VBDConfig.block_split"):
        newton_vbd.VBDConfig(block_split=value)


@pytest.mark.parametrize("value", [0, -1, True, 2.5, "6"])
def test_block_split_prefix_is_validated(value):
    with pytest.raises(ValueError, match="VBDConfig.block_split_prefix"):
        newton_vbd.VBDConfig(block_split_prefix=value)
