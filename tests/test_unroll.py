"""The grouped walk over a vertex's elements (``VBDConfig.block_unroll``, ``block_prefetch``; a GPU
speed experiment) computes what the plain loop computes: the same additions in the same order.

One tiny scene has every kind the grouped loop specializes on (springs, membrane triangles,
bending, tets) and ground contacts, so one extra kernel covers them; a group of 3 leaves
remainders of 1 and 2 (checked on the scene's adjacency), and the prefetch code is compiled and
runs its index loads (its prefetch instructions are CUDA only).
"""

import newton
import numpy as np
import pytest
import warp as wp
from mixed_scene import cube_and_cloth, finalize

import newton_vbd

UNROLL = 3  # groups of 3: vertices with remainders 0, 1 and 2 after the groups


def _scene():
    model = finalize(cube_and_cloth(density=1000.0, k_mu=1.0e5, k_lambda=1.0e5, k_damp=1.0e-2, vel=(0.0, 0.0, -0.5)))
    return model


def _steps(model, solver, steps):
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    for _ in range(steps):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, 1.0 / 240.0)
        s0, s1 = s1, s0
    return s0


def _run(model, steps, **config):
    solver = newton_vbd.SolverVBD(model, iterations=4, **config)
    return solver, _steps(model, solver, steps)


def test_grouped_walk_matches_the_plain_loop_bitwise_on_cpu():
    model = _scene()
    solver, plain = _run(model, 3)
    grouped_solver, grouped = _run(model, 3, block_unroll=UNROLL, block_prefetch="L1")
    assert f"_unroll{UNROLL}_prefetchL1" in grouped_solver.particles.block_solve.key
    p = solver.particles
    assert p.flags.springs and p.flags.triangles and p.flags.bending and p.flags.tets and p.contact_flags.shapes
    assert p.contacts.data.shapes.count.numpy().sum() > 0, "the case must exercise ground contacts"
    for name in ("springs", "triangles", "bending", "tets"):  # groups and both remainders, per kind
        counts = np.diff(getattr(p.elements, f"{name}_adj").offsets.numpy())
        assert counts.max() >= UNROLL and {1, 2} <= set(counts % UNROLL), name
    q = plain.particle_q.numpy()
    assert np.isfinite(q).all() and np.abs(q - model.particle_q.numpy()).max() > 1.0e-4  # it moved
    assert q.tobytes() == grouped.particle_q.numpy().tobytes()
    assert plain.particle_qd.numpy().tobytes() == grouped.particle_qd.numpy().tobytes()


def test_branch_free_elements_match_the_branching_ones_bitwise_on_cpu(monkeypatch):
    """``VBDConfig.branch_free`` with ``block_unroll=2``: selects in place of the branches, the same
    expressions, so the same bits as the default kernel, on tets damped (k_d > 0) and undamped (k_d = 0),
    one with λ' = 0 and one disabled after construction (μ = λ = 0 in the model's array the kernels read,
    its k_d left on, so it stays in the adjacency: a tet disabled at construction has no entry there),
    and on springs damped and undamped, one of stiffness 0 and one whose ends are one vertex (length 0 <
    ``_MIN_LENGTH``: the branch's no force; edited after construction in the model's arrays, the
    adjacency keeps the spring at its two vertices), and on bending rows damped and undamped, two of them
    made boundary edges (an opposite vertex −1) after construction, and Neo-Hookean triangles damped and
    undamped, one disabled after construction (μ = λ = 0)."""
    model = _scene()
    m = model.tet_materials.numpy()
    m *= np.random.default_rng(5).uniform(0.5, 1.5, size=m.shape).astype(np.float32)
    m[1::2, 2] = 0.0  # every other tet undamped
    model.tet_materials.assign(m)
    # the branching kernel, every kind walked one by one (the defaults walk the tets branch-free, in pairs)
    plain_solver = newton_vbd.SolverVBD(model, iterations=4, branch_free=False, block_unroll=1)
    assert newton_vbd.SolverVBD(model, iterations=4).particles.block_solve.key.endswith(
        "_unrollauto_tets_arrays_branch_free"
    )
    # kinds named one by one: the springs and tets branch-free (in pairs), the triangles and bending branching
    mixed = newton_vbd.SolverVBD(model, iterations=4, branch_free="springs+tets").particles.block_solve.key
    assert mixed.endswith("_unrollauto_springs_arrays_branch_free_tets_arrays_branch_free"), mixed
    # "auto" (the default) on the CPU: the tets' walk on every color, no second kernel
    default_solver = newton_vbd.SolverVBD(model, iterations=4)
    default = default_solver.particles
    assert default.block_solve_branch_free is None
    assert default.color_branch_free == [False] * len(default.color_groups)
    # its choice on a card, asked of the CPU's system: every color fits one wave of 132 SMs, none of 0
    colors, kernel = default._branch_free_colors(is_cuda=True, sm_count=132)
    assert colors == [True] * len(default.color_groups)
    assert kernel.key.endswith(
        "_unrollauto_springs_arrays_branch_free_triangles_arrays_branch_free_bending_arrays_branch_free"
        "_tets_arrays_branch_free"
    ), kernel.key
    assert default._branch_free_colors(is_cuda=True, sm_count=0) == (
        [False] * len(default.color_groups),
        None,
    )
    free_solver = newton_vbd.SolverVBD(model, iterations=4, branch_free=True, block_unroll=2)
    key = free_solver.particles.block_solve.key
    assert key.endswith(
        "_unroll2_springs_arrays_branch_free_triangles_arrays_branch_free_bending_arrays_branch_free"
        "_tets_arrays_branch_free"
    ), key
    assert free_solver.particles.elements.tets.records is None  # the arrays: nothing packed
    m[0, :2] = 0.0  # disabled (Newton's convention), damped
    m[2, 1] = -m[2, 0]  # λ' = λ + μ = 0: no elastic term (α = 1 + μ/λ' not selected), damped
    model.tet_materials.assign(m)
    assert m[0, 2] > 0.0 and m[2, 2] > 0.0 and (m[:, 2] > 0.0).sum() > 1 and (m[:, 2] == 0.0).sum() > 1
    assert {0, 2} <= set((free_solver.particles.elements.tets_adj.entries.numpy() >> 2).tolist())
    k, kd = model.spring_stiffness.numpy(), model.spring_damping.numpy()
    k[0] = 0.0  # no elastic force, damped
    kd[1::2] = 0.0  # every other spring undamped
    model.spring_stiffness.assign(k)
    model.spring_damping.assign(kd)
    assert kd[0] > 0.0 and (kd == 0.0).sum() > 1
    ends = model.spring_indices.numpy()
    ends[5] = ends[4]  # spring 2 from its first end to itself: length 0 at both corners (n = 0/0 not selected)
    model.spring_indices.assign(ends)
    rows = model.edge_indices.numpy()
    bending_rows = np.unique(free_solver.particles.elements.bending_adj.entries.numpy() >> 2)
    interior = bending_rows[(rows[bending_rows, :2] >= 0).all(axis=1)]
    rows[interior[0], 0] = -1  # an interior bending row made a boundary edge: no force, read at vertex 0
    rows[interior[1], 1] = -1
    model.edge_indices.assign(rows)
    props = model.edge_bending_properties.numpy()
    props[1::2, 1] = 0.0  # every other bending row undamped
    model.edge_bending_properties.assign(props)
    assert (props[:, 1] > 0.0).sum() > 1 and (props[:, 1] == 0.0).sum() > 1
    tri = model.tri_materials.numpy()
    tri[1::2, 2] = 0.0  # every other triangle undamped
    tri[np.unique(free_solver.particles.elements.triangles_adj.entries.numpy() >> 2)[0], :2] = 0.0  # disabled
    model.tri_materials.assign(tri)
    assert (tri[:, 2] > 0.0).sum() > 1 and (tri[:, 2] == 0.0).sum() > 1
    # the dispatch "auto" does on a card, on the CPU: every other color through the branch-free kernel
    default.block_solve_branch_free = free_solver.particles.block_solve
    default.color_branch_free = [c % 2 == 0 for c in range(len(default.color_groups))]
    default._sweep_vertices = None  # as on a card: a launch per color
    plain, free = (_steps(model, solver, 3) for solver in (plain_solver, free_solver))
    launched = []  # the block-solve kernels the default's sweeps launch, in order
    launch = wp.launch

    def recording_launch(kernel, *args, **kwargs):
        launched.append(kernel)
        return launch(kernel, *args, **kwargs)

    monkeypatch.setattr(wp, "launch", recording_launch)
    mixed = _steps(model, default_solver, 3)
    monkeypatch.undo()
    solves = [k for k in launched if k in (default.block_solve, default.block_solve_branch_free)]
    colors = len(default.color_groups)
    assert solves == [
        default.block_solve_branch_free if default.color_branch_free[c] else default.block_solve
        for _ in range(3 * 4)
        for c in range(colors)
    ]
    q = plain.particle_q.numpy()
    assert np.isfinite(q).all() and np.abs(q - model.particle_q.numpy()).max() > 1.0e-4  # it moved
    for other in (free, mixed):
        assert q.tobytes() == other.particle_q.numpy().tobytes()
        assert plain.particle_qd.numpy().tobytes() == other.particle_qd.numpy().tobytes()
    for bad in (1, "cloth", "tets+tets", "", "tets+"):
        with pytest.raises(ValueError, match="VBDConfig.branch_free"):
            newton_vbd.VBDConfig(branch_free=bad)


@pytest.mark.parametrize(
    "field, value",
    [("block_unroll", 0), ("block_unroll", 9), ("block_unroll", 2.0), ("block_unroll", True), ("block_prefetch", "l1")],
)
def test_grouping_fields_are_validated(field, value):
    with pytest.raises(ValueError, match=f"VBDConfig.{field}"):
        newton_vbd.VBDConfig(**{field: value})


def test_sliced_adjacency_matches_the_csr_lists():
    """Every vertex's sliced list is its CSR list in order, entry k of a slice's 32 vertices in 32
    consecutive words; slices of colors of 70 and 5 vertices (full, partial and short slices)."""
    from newton_vbd.topology import Adjacency, build_sliced_adjacency

    rng = np.random.default_rng(3)
    n = 80
    degree = rng.integers(0, 9, n)
    offsets = np.concatenate(([0], np.cumsum(degree))).astype(np.int32)
    csr = Adjacency(offsets=offsets, entries=rng.integers(0, 1000, offsets[-1]).astype(np.int32))
    order = rng.permutation(n)
    groups = [order[:70], order[70:75]]  # 5 vertices in no color
    sliced = build_sliced_adjacency(csr, groups, 32)
    base = 0
    for group in groups:
        for s in range(0, len(group), 32):
            members = group[s : s + 32]
            width = degree[members].max()
            for lane, v in enumerate(members):
                assert sliced.begin[v] == base + lane and sliced.end[v] == base + lane + 32 * degree[v]
                got = sliced.entries[sliced.begin[v] : sliced.end[v] : 32]
                assert got.tolist() == csr.entries[offsets[v] : offsets[v + 1]].tolist()
            base += 32 * width
    assert sliced.entries.shape[0] == base
    for v in order[75:]:
        assert sliced.begin[v] == sliced.end[v] == 0


def test_sliced_layout_matches_the_csr_layout_bitwise_on_cpu():
    """``VBDConfig.adjacency_layout="sliced"``: the same entries in the same order, so the same bits,
    plain and grouped (the tiny scene of every kind with ground contacts); ``"sliced_sorted"`` and
    ``"csr_sorted"`` (colors ordered by degree): the same positions."""
    model = _scene()
    solver, plain = _run(model, 3)
    sliced_solver, sliced = _run(model, 3, adjacency_layout="sliced")
    assert "_sliced" in sliced_solver.particles.block_solve.key
    _, grouped = _run(model, 3, adjacency_layout="sliced", block_unroll=UNROLL, block_prefetch="L1")
    # "sliced_sorted": the same kernel on colors reordered by degree (most first)
    sorted_solver, by_degree = _run(model, 3, adjacency_layout="sliced_sorted")
    assert sorted_solver.particles.block_solve is sliced_solver.particles.block_solve
    before = [g.numpy() for g in sliced_solver.particles.color_groups]
    after = [g.numpy() for g in sorted_solver.particles.color_groups]
    assert any(a.tolist() != b.tolist() for a, b in zip(before, after, strict=True))  # reordered
    assert [sorted(a.tolist()) for a in before] == [sorted(b.tolist()) for b in after]  # the same colors
    elements = sorted_solver.particles.elements
    kinds = ("springs", "triangles", "bending", "tets")
    degree = sum(np.diff(getattr(elements, f"{name}_adj").offsets.numpy()) for name in kinds)
    assert all((np.diff(degree[g]) <= 0).all() for g in after)  # most elements first
    csr_sorted_solver, csr_sorted = _run(model, 3, adjacency_layout="csr_sorted")  # the CSR kernel, sorted colors
    assert csr_sorted_solver.particles.block_solve is solver.particles.block_solve
    assert [g.numpy().tolist() for g in csr_sorted_solver.particles.color_groups] == [g.tolist() for g in after]
    for run in (sliced, grouped, by_degree, csr_sorted):
        assert plain.particle_q.numpy().tobytes() == run.particle_q.numpy().tobytes()
        assert plain.particle_qd.numpy().tobytes() == run.particle_qd.numpy().tobytes()


def test_adjacency_layout_is_validated():
    with pytest.raises(ValueError, match="VBDConfig.adjacency_layout"):
        newton_vbd.VBDConfig(adjacency_layout="ell")


def test_branch_free_auto_takes_the_one_thread_colors_of_one_wave():
    """``VBDConfig.branch_free="auto"``'s rule (``particles.branch_free_colors``): a one-thread color (not
    lanes, not split) of at most 512 vertices per SM takes the branch-free cloth kernel; a larger one, or a
    color solved by the lanes or the split, keeps the branching kernel."""
    from newton_vbd.config import BRANCH_FREE_AUTO_VERTICES_PER_SM
    from newton_vbd.particles import branch_free_colors

    sms, per_sm = 132, BRANCH_FREE_AUTO_VERTICES_PER_SM
    sizes = [10_000, 27_010, per_sm * sms, per_sm * sms + 1, 68_820, 30_000]
    alone = [False, True, True, True, True, False]  # the first a lanes color, the last a split one
    assert branch_free_colors(sizes, alone, sms) == [False, True, True, False, False, False]
    assert branch_free_colors(sizes, alone, 2 * sms) == [False, True, True, True, True, False]
