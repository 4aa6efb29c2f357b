"""Memory (issue 32): a solver allocates the buffers of the terms its scene has, sized by the scene.

Allocation sizes need no GPU: :mod:`newton_vbd.apps.memory` walks the solver's arrays (and counts
the CPU allocator's live bytes), as ``benchmarks/memory.py`` does for the table in RESULTS.md.
"""

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import memory, scenes
from newton_vbd.contacts import shape_pairs

CELLS = 3  # a 4×4×4-vertex cube: 64 vertices, 135 tets

STEP_STATE = 40
"""[B/vertex] y − xᵗ, x − xᵗ and the last velocity (vec3 each) and its valid flag (int32)."""
SHAPE_SLOT = 60 + 4
"""[B/vertex] one particle–shape slot (point, velocity, normal: vec3; material: vec4; body, record:
int32) and the particle's contact count; no body-frame point without bodies, no corners and
weights until full-surface records come."""
COLORS = 8
"""[B/vertex] each particle's color on the device (for the contacts) and the color groups."""
ADJACENCY_ENTRY = 4
"""[B] one (element, corner) incidence of a vertex, packed in an int32 (plus an int32 offset a vertex)."""
PER_TET = 4
"""[B] the rest volume of a tet, the one per-element cache (the rest are views of the model)."""
COUNTERS = 64
"""[B] a few scalars per solver (overflow counters, the iteration flags)."""


def _cube(ground: bool, worlds: int = 1, shapes_per_world: int = 0) -> newton.Model:
    """A soft cube (on a ground plane); ``worlds`` copies, each with ``shapes_per_world`` static boxes."""
    base = newton.ModelBuilder()
    scenes.add_soft_cube(base, (0.0, 0.0, 0.005), 0.1, CELLS, density=500.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=0.0)
    for k in range(shapes_per_world):
        base.add_shape_box(-1, xform=wp.transform((1.0 + k, 0.0, 0.0), wp.quat_identity()), hx=0.1, hy=0.1, hz=0.1)
    newton_vbd.color(base)
    if worlds == 1 and not ground:
        return base.finalize("cpu")
    b = newton.ModelBuilder()
    if ground:
        b.add_ground_plane()  # global: every world's particles pair with it
    for _ in range(worlds):
        b.add_world(base)
    return b.finalize("cpu")


def _held(solver) -> tuple[int, dict[str, int]]:
    arrays = memory.solver_arrays(solver)
    return sum(a.nbytes for a in arrays), memory.by_purpose(arrays)


def test_a_scene_without_shapes_allocates_no_contact_buffers():
    """Tets alone: no contact slots, counts or colors for contacts, no convergence record, no
    Chebyshev iterates, no adjoint (built at the first taped step), no coarse levels."""
    model = _cube(ground=False)
    solver = newton_vbd.SolverVBD(model)
    held, purposes = _held(solver)
    contact_bytes = sum(a.nbytes for a in memory.solver_arrays(solver) if ".contacts." in a.path)
    assert contact_bytes <= COUNTERS  # the overflow counters
    for purpose in ("particle–shape contact slots", "self-contact", "adjoint", "coarse levels", "acceleration"):
        assert purpose not in purposes
    assert solver.particles._inertia_target.shape[0] == 0  # y is kept for a convergence record only
    assert purposes.get("convergence record", 0) <= COUNTERS


def test_bytes_per_vertex_of_a_small_tet_scene_on_the_ground():
    """A cube on the ground holds what the budget names (step state, one shape slot a vertex, colors,
    the adjacency, the tets' rest volumes), and the walker sees every byte the constructor kept."""
    model = _cube(ground=True)
    n, tets = model.particle_count, model.tet_count
    with memory.live_bytes("cpu") as live:
        before = live()
        solver = newton_vbd.SolverVBD(model)
        kept = live() - before
    held, purposes = _held(solver)
    assert held == kept  # nothing the solver keeps is out of the walker's sight
    budget = n * (STEP_STATE + SHAPE_SLOT + COLORS + ADJACENCY_ENTRY) + tets * (4 * ADJACENCY_ENTRY + PER_TET)
    print(f"{held / n:.1f} B/vertex held, budget {budget / n:.1f}: {purposes}")
    assert held <= budget + COUNTERS
    assert purposes["particle–shape contact slots"] <= n * SHAPE_SLOT + COUNTERS


def test_contact_slots_per_particle_are_the_shapes_it_pairs_with():
    """A particle gets a slot per shape of its world and per global shape, at most shape_contact_capacity."""
    alone = newton_vbd.SolverVBD(_cube(ground=True))
    assert alone.particles.contacts.data.shapes.capacity == 1
    model = _cube(ground=True, worlds=3, shapes_per_world=2)  # the ground and its world's two boxes
    assert (shape_pairs(model) == 3).all()
    assert newton_vbd.SolverVBD(model).particles.contacts.data.shapes.capacity == 3
    assert newton_vbd.SolverVBD(model, shape_contact_capacity=2).particles.contacts.data.shapes.capacity == 2
    crowded = _cube(ground=False, shapes_per_world=12)
    assert newton_vbd.SolverVBD(crowded).particles.contacts.data.shapes.capacity == 8  # the default capacity


def test_slot_fields_of_absent_terms_are_empty():
    """A slot's body-frame point only with bodies, its record's corners and weights only for
    full-surface records (tests/test_contacts.py: allocated at their first step)."""
    shapes = newton_vbd.SolverVBD(_cube(ground=True)).particles.contacts.data.shapes
    assert shapes.local.shape[0] == shapes.feature.shape[0] == shapes.weights.shape[0] == 0
    b = newton.ModelBuilder()
    b.add_ground_plane()
    box = b.add_body(xform=wp.transform((1.0, 0.0, 0.1), wp.quat_identity()))
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.1)
    scenes.add_soft_cube(b, (0.0, 0.0, 0.005), 0.1, CELLS, density=500.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=0.0)
    shapes = newton_vbd.SolverVBD(b.finalize("cpu")).particles.contacts.data.shapes
    assert shapes.capacity == 2 and shapes.local.shape[0] == 2 * shapes.count.shape[0]
    assert shapes.feature.shape[0] == 0


SLOT = 9 * 4
"""[B] one slot of the split block solve: a corner's force and its Hessian block's upper triangle (float32)."""
RANK_ONE_SLOT = 5 * 4
"""[B] a bending corner's slot: its rank-one parts c, s, g of the force c g and the block s g gᵀ."""
RANGES = 2 * 4
"""[B] per split vertex and element kind: where its entries of the kind end and start in the kind's CSR."""


def test_split_block_solve_bytes_per_vertex_of_a_small_membrane_cloth():
    """The split (``block_split="always"``, which on CUDA the default ``"auto"`` is on gpu_speed's 68k
    membrane cloth) holds what its design says and nothing else: per split color its vertices' entry
    ranges, and slots for the largest color: one for the sum of a vertex's first
    ``block_split_prefix`` entries, and per kind as many rows as its vertices' most entries of the kind
    past the prefix (bending's of the rank-one size)."""
    model = scenes.hanging_cloth(1).finalize("cpu")
    n = model.particle_count
    unsplit_held, _ = _held(newton_vbd.SolverVBD(model, block_split=False))
    sizes = {}
    for prefix in (1, 6):
        with memory.live_bytes("cpu") as live:
            before = live()
            solver = newton_vbd.SolverVBD(model, block_split="always", block_split_prefix=prefix)
            kept = live() - before
        held, purposes = _held(solver)
        p = solver.particles
        kinds = [k for k in ("springs", "triangles", "bending", "tets", "aero") if getattr(p.flags, k)]
        assert kinds == ["triangles", "bending"]
        offsets = [getattr(p.elements, f"{k}_adj").offsets.numpy() for k in kinds]
        triangles, bending, largest, ranges = 0, 0, 0, 0
        for group in p.color_groups:  # every color splits on the CPU with "always"
            g = group.numpy()
            t, b = (o[g + 1] - o[g] for o in offsets)
            triangles = max(triangles, int(np.maximum(t - prefix, 0).max()))
            bending = max(bending, int((t + b - np.maximum(t, prefix)).max()))
            largest = max(largest, len(g))
            ranges += RANGES * len(kinds) * len(g)
        slots = largest * (SLOT * (1 + triangles) + RANK_ONE_SLOT * bending) + 4 * len(kinds)  # + each kind's first row
        design = slots + ranges
        sizes[prefix] = design / n
        print(f"prefix {prefix}: split {design / n:.1f} B/vertex (slots {slots / n:.1f}, ranges {ranges / n:.1f})")
        assert held == kept and p.split.nbytes() == design == purposes["split block solve"]
        assert held - unsplit_held == design  # the split allocates nothing else
        assert (triangles == 0) == (prefix == 6) and bending == 12  # the cloth's 6 triangles and 12 hinges a vertex
    assert sizes[6] < sizes[1]
