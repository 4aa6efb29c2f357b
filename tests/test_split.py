"""The split block solve (``VBDConfig.block_split``; a GPU speed experiment, issue 32) computes what
the one-thread-per-vertex solve computes: each corner's force and Hessian in a slot, summed per
vertex in adjacency order, then the same update, so whole trajectories agree bitwise on the CPU.

Two tiny scenes: the membrane cloth the experiment is for (triangles + bending, a pinned edge whose
vertices pass 2 skips), and one with every kind the first pass dispatches on (springs, membrane
triangles, bending, tets: four slot segments per color) plus ground contacts, whose serial kernel
``tests/test_unroll.py`` compiles too.
"""

import newton
import numpy as np
import pytest
import warp as wp
from test_unroll import _scene as _every_kind

import newton_vbd
import newton_vbd.particle_solve
from newton_vbd.apps import scenes
from newton_vbd.split_solve import SplitSolve, auto_split_colors, color_columns, color_slots


def _membrane_cloth():
    model = scenes.hanging_cloth(1).finalize("cpu")
    return model, 1.0 / 600.0, False


def _every_kind_on_ground():
    return _every_kind(), 1.0 / 240.0, True


def _run(model, dt, collide, steps, split_options=None, **config):
    solver = newton_vbd.SolverVBD(model, iterations=4, **config)
    if split_options is not None:  # a variant of the split (gpu_speed.py's split_options)
        solver.particles.split = SplitSolve.of(solver.particles, **split_options)
    split = solver.particles.split
    if split is not None and split.columns:  # a slot the first pass does not write poisons the trajectory
        split.slots.v.fill_(np.nan)
    elif split is not None:
        split.slots.f.fill_(wp.vec3(np.nan))
        split.slots.h.fill_(wp.mat33(np.nan))
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    s0, s1 = model.state(), model.state()
    for _ in range(steps):
        if collide:
            pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, dt)
        s0, s1 = s1, s0
    return solver, s0


@pytest.mark.parametrize("case", [_membrane_cloth, _every_kind_on_ground], ids=["membrane_cloth", "every_kind"])
def test_split_solve_matches_the_serial_solve_bitwise_on_cpu(case):
    model, dt, collide = case()
    serial_solver, serial = _run(model, dt, collide, 3)
    solver, split = _run(model, dt, collide, 3, block_split="always")
    p = solver.particles
    assert serial_solver.particles.split is None and p.split is not None
    assert p.split.vertex_kernel.key.startswith("vbd_split_vertices_" + serial_solver.particles.block_solve.key[16:])
    kinds = [k for k in ("springs", "triangles", "bending", "tets") if getattr(p.flags, k)]
    assert kinds == (["springs", "triangles", "bending", "tets"] if collide else ["triangles", "bending"])
    # Every adjacency entry of every color has a slot, and the solve wrote (then read) them.
    total = sum(getattr(p.elements, f"{k}_adj").entries.shape[0] for k in kinds)
    assert sum(p.split.slot_counts) == total > 0
    assert np.isfinite(p.split.slots.h.numpy()[: max(p.split.slot_counts)]).all()
    runs = np.concatenate([np.diff(c.starts.numpy(), axis=1).ravel() for c in p.split.colors])
    assert runs.max() >= 4 and {1, 2, 3} <= set(runs % 4)  # the grouped sum's groups and remainders
    if collide:
        assert p.contacts.data.shapes.count.numpy().sum() > 0, "the case must exercise ground contacts"
    else:
        assert (model.particle_mass.numpy() == 0.0).any(), "the case must have pinned vertices"
    q = serial.particle_q.numpy()
    assert np.isfinite(q).all() and np.abs(q - model.particle_q.numpy()).max() > 1.0e-4  # it moved
    assert q.tobytes() == split.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == split.particle_qd.numpy().tobytes()


def test_split_variants_match_the_serial_solve_bitwise_on_cpu():
    """The GPU experiments' variants compute the same: pass 1 under a register cap (CUDA only; the CPU
    code is the same) with the kinds' first loads unconditional (bending's boundary edges take its
    early exit: the cloth's border), pass 2 summing its slots before it reads the vertex, and only
    some colors split (``block_split="auto"``'s mask; the others take the one-thread kernel)."""
    model, dt, collide = _membrane_cloth()
    _, serial = _run(model, dt, collide, 3)
    colors = len(newton_vbd.SolverVBD(model).particles.color_groups)
    mask = [c % 2 == 0 for c in range(colors)]
    options = dict(split_colors=mask, corner_registers=48, eager=True, vertex_sum_first=True)
    solver, split = _run(model, dt, collide, 3, split_options=options, block_split="always")
    p = solver.particles
    assert colors >= 2 and [p.split.covers(c) for c in range(colors)] == mask
    assert p.split.corner_kernel.options["cuda_max_registers"] == 48
    assert p.split.corner_kernel.key.endswith("_eager_r48") and p.split.vertex_kernel.key.endswith("_sum_first")
    assert [n > 0 for n in p.split.slot_counts] == mask  # no slots or layout for the colors not split
    assert (p.elements.bending.indices.numpy()[:, :2] < 0).any()  # boundary edges: the early exit runs
    assert serial.particle_q.numpy().tobytes() == split.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == split.particle_qd.numpy().tobytes()


@pytest.mark.parametrize("case", [_membrane_cloth, _every_kind_on_ground], ids=["membrane_cloth", "every_kind"])
def test_column_layout_matches_the_serial_solve_bitwise_on_cpu(case):
    """The column layout (slot k * n + j, 12 float arrays) computes the same: on the membrane cloth with
    the eager first loads, on every kind (four kinds per vertex column) plain."""
    model, dt, collide = case()
    _, serial = _run(model, dt, collide, 3)
    options = dict(columns=True, eager=not collide)
    solver, split = _run(model, dt, collide, 3, split_options=options, block_split="always")
    p = solver.particles
    assert p.split.columns and p.split.corner_kernel.key.startswith("vbd_split_column_corners_")
    # Padding: the columns are as deep as the color's largest vertex; every other slot is written.
    kinds = newton_vbd.particle_solve.scene_kinds(p.flags)
    total = sum(getattr(p.elements, f"{k.name}_adj").entries.shape[0] for k in kinds)
    entries = [c.entries.numpy() for c in p.split.colors]
    assert sum(int((e >= 0).sum()) for e in entries) == total and any((e < 0).any() for e in entries)
    assert serial.particle_q.numpy().tobytes() == split.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == split.particle_qd.numpy().tobytes()


def test_color_columns_hold_each_vertex_entries_in_slot_order():
    """Column j of a color holds its j-th vertex's slots of :func:`color_slots` kind by kind, -1 below."""
    rng = np.random.default_rng(4)
    adjacency = []
    for _ in range(3):
        counts = rng.integers(0, 4, size=10)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        adjacency.append((offsets, rng.integers(0, 1000, size=offsets[-1]).astype(np.int32)))
    vertices = np.array([7, 2, 9, 0, 5], dtype=np.int32)
    flat, starts = color_slots(vertices, adjacency)
    table, kinds = color_columns(vertices, adjacency)
    assert table.dtype == np.int32 and kinds.shape == (4, len(vertices)) and (kinds[0] == 0).all()
    for j in range(len(vertices)):
        runs = [flat[starts[q, j] : starts[q, j + 1]] for q in range(3)]
        assert np.diff(kinds[:, j]).tolist() == [len(r) for r in runs]
        assert table[: kinds[-1, j], j].tolist() == np.concatenate(runs).tolist()
        assert (table[kinds[-1, j] :, j] == -1).all()
    assert table.shape[0] == kinds[-1].max()


def test_auto_splits_membrane_colors_within_the_bounds_only():
    cloth = newton_vbd.SolverVBD(scenes.hanging_cloth(1).finalize("cpu")).particles.flags
    tets = newton_vbd.SolverVBD(_every_kind()).particles.flags
    sizes = [99, 100, 250, 251, 7]
    assert auto_split_colors(cloth, sizes, 10, (10, 25)) == [False, True, True, False, False]
    assert auto_split_colors(tets, sizes, 10, (10, 25)) == [False] * 5  # not only triangles and bending
    # "auto" is CUDA only: the CPU keeps the serial solve.
    assert newton_vbd.SolverVBD(scenes.hanging_cloth(1).finalize("cpu"), block_split="auto").particles.split is None


def test_color_slots_lay_out_kinds_then_vertices_in_adjacency_order():
    """Slots of a color: kind by kind, within a kind the color's vertices in order, within a vertex its
    adjacency entries in order; ``starts`` brackets each (kind, vertex) run."""
    rng = np.random.default_rng(3)
    adjacency = []
    for _ in range(3):
        counts = rng.integers(0, 4, size=10)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        adjacency.append((offsets, rng.integers(0, 1000, size=offsets[-1]).astype(np.int32)))
    vertices = np.array([7, 2, 9, 0], dtype=np.int32)
    entries, starts = color_slots(vertices, adjacency)
    expected, runs = [], []
    for offsets, kind_entries in adjacency:
        row = []
        for v in vertices:
            row.append(len(expected))
            expected.extend(kind_entries[offsets[v] : offsets[v + 1]])
        runs.append(row + [len(expected)])
    assert entries.dtype == np.int32 and entries.tolist() == expected
    assert starts.shape == (3, len(vertices) + 1) and starts.tolist() == runs


def test_split_is_cuda_only_unless_always():
    model = scenes.hanging_cloth(1).finalize("cpu")
    assert newton_vbd.SolverVBD(model, block_split=True).particles.split is None  # CPU: the serial solve


@pytest.mark.parametrize("value", ["on", 1, 0, "cuda", None])
def test_block_split_is_validated(value):
    with pytest.raises(ValueError, match="VBDConfig.block_split"):
        newton_vbd.VBDConfig(block_split=value)
