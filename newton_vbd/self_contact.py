"""Deformable–deformable and self-contact detection (paper Sec. 3.5, Algorithm 1 lines 2 and 5).

The collision surface is every triangle of the model (cloth and the surface rows Newton's
soft-body builders add) plus the boundary faces of the tetrahedra, and the edges of those
triangles. Two pair kinds are detected between non-adjacent surface features:

* vertex–triangle (VT): a surface vertex near a triangle that does not contain it;
* edge–edge (EE): two edges that share no vertex, with closest points interior to both
  (endpoint cases are vertex–triangle contacts of that endpoint).

Pairs of topological neighbours (a triangle with a corner in the vertex's 1-ring, an edge with
an endpoint in the other edge's 1-ring) are skipped when they are closer than the detection
margin in the rest shape (``model.particle_q``): on a mesh finer than the margin they touch
by construction, not by contact. On coarser meshes they are kept, so a sharp crease cannot
fold a triangle through its neighbour. Pairs listed in ``VBDConfig.self_contact_exclude_vertex_triangle``
/ ``self_contact_exclude_edge_edge`` (Newton's external filtering maps, by ``model.tri_indices`` and
``model.edge_indices`` rows) are never recorded: each vertex and edge has a sorted CSR list of what
it skips, searched by bisection.

Detection is a swept query: the bounding boxes span each feature's motion from the step-start
positions xᵗ to the current iterate x (at the step start, x is the initial guess), and a pair
is recorded when the features are closer than ``self_contact_margin`` at xᵗ or at x, or when
the vertex crossed the triangle's plane (the edges crossed each other's) on the way. At the
step start this is the discrete check of Algorithm 1 line 2 extended over the initial guess's
motion; every ``collision_interval`` iterations it is the continuous check of line 5 (a
conservative swept test: the exact time of impact is not needed because the contact energy is
evaluated at the current positions, see :mod:`newton_vbd.energies.contact`). Each pair stores
the side of the triangle (edge pair) the vertex was on at xᵗ, so a pair that crosses during the
iterations is pushed back to the side it came from.

Newton's ``TriMeshCollisionDetector`` is not reused: it queries one configuration (no swept
boxes for line 5), collides ``model.tri_indices`` / ``model.edge_indices`` only (a tet model
built without surface triangles has none), and has no per-pair side, which the energies here
need. The BVH is Warp's (``wp.Bvh``, refit every detection; a refit is recorded by CPU and
CUDA graph capture).

Storage is fixed at construction (graph-capturable): per vertex ``self_contact_capacity`` VT
slots, per edge ``self_contact_capacity`` EE slots, and per vertex ``self_contact_corner_capacity``
back-references for each of its roles as a triangle corner and as an edge endpoint, so the block
solve of a vertex finds every contact energy it enters. Pairs beyond a capacity are counted in an
overflow counter (see :meth:`newton_vbd.SolverVBD.contact_overflow`), never silently dropped.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .geometry import edge_side, ee_signed_distance, plane_distance, vt_signed_distance
from .topology import ElementTopology
from .types import MODULE_OPTIONS, SelfContactData, pack_element_corner

wp.set_module_options(MODULE_OPTIONS)


OVERFLOW_VT, OVERFLOW_CORNER, OVERFLOW_EE, OVERFLOW_ENDPOINT = range(4)
OVERFLOW_NAMES = ("vertex_triangle", "triangle_corner", "edge_edge", "edge_endpoint")


# ---------------------------------------------------------------------------------------
# Detection kernels.


@wp.func
def _same_world(a: int, b: int) -> bool:
    return a < 0 or b < 0 or a == b


@wp.func
def _in_ring(v: int, u: int, ring_offsets: wp.array[wp.int32], ring: wp.array[wp.int32]) -> bool:
    """True when u shares a collision edge with v."""
    for k in range(ring_offsets[v], ring_offsets[v + 1]):
        if ring[k] == u:
            return True
    return False


@wp.func
def _excluded(i: int, j: int, offsets: wp.array[wp.int32], entries: wp.array[wp.int32]) -> bool:
    """True when j is in i's sorted exclusion list (bisection)."""
    lo = offsets[i]
    hi = offsets[i + 1]
    while lo < hi:
        mid = (lo + hi) // 2
        if entries[mid] < j:
            lo = mid + 1
        else:
            hi = mid
    return lo < offsets[i + 1] and entries[lo] == j


@wp.kernel
def triangle_bounds(
    # Model:
    triangles: wp.array2d[wp.int32],
    # State in:
    x_start: wp.array[wp.vec3],
    x_now: wp.array[wp.vec3],
    # Out:
    lower_out: wp.array[wp.vec3],
    upper_out: wp.array[wp.vec3],
):
    """Box of a triangle over its motion xᵗ → x (the BVH leaves)."""
    t = wp.tid()
    lo = wp.min(x_start[triangles[t, 0]], x_now[triangles[t, 0]])
    hi = wp.max(x_start[triangles[t, 0]], x_now[triangles[t, 0]])
    for j in range(1, 3):
        v = triangles[t, j]
        lo = wp.min(lo, wp.min(x_start[v], x_now[v]))
        hi = wp.max(hi, wp.max(x_start[v], x_now[v]))
    lower_out[t] = lo
    upper_out[t] = hi


@wp.kernel
def edge_bounds(
    # Model:
    edges: wp.array2d[wp.int32],
    # State in:
    x_start: wp.array[wp.vec3],
    x_now: wp.array[wp.vec3],
    # Out:
    lower_out: wp.array[wp.vec3],
    upper_out: wp.array[wp.vec3],
):
    e = wp.tid()
    a = edges[e, 0]
    b = edges[e, 1]
    lower_out[e] = wp.min(wp.min(x_start[a], x_now[a]), wp.min(x_start[b], x_now[b]))
    upper_out[e] = wp.max(wp.max(x_start[a], x_now[a]), wp.max(x_start[b], x_now[b]))


@wp.kernel
def detect_vertex_triangle(
    # Model:
    bvh: wp.uint64,
    surface_vertices: wp.array[wp.int32],
    ring_offsets: wp.array[wp.int32],
    ring: wp.array[wp.int32],
    particle_world: wp.array[wp.int32],
    x_rest: wp.array[wp.vec3],
    exclude_offsets: wp.array[wp.int32],  # per vertex, CSR into exclude
    exclude: wp.array[wp.int32],  # sorted collision-triangle indices
    # State in:
    x_start: wp.array[wp.vec3],
    x_now: wp.array[wp.vec3],
    margin: float,
    # Out (pair lists inside data, counters):
    data: SelfContactData,
    overflow_out: wp.array[wp.int32],
):
    """One thread per surface vertex: record the triangles it is near (or crossed) into its VT slots."""
    v = surface_vertices[wp.tid()]
    xs = x_start[v]
    xn = x_now[v]
    pad = wp.vec3(margin)
    query = wp.bvh_query_aabb(bvh, wp.min(xs, xn) - pad, wp.max(xs, xn) + pad)
    t = int(0)
    count = int(0)
    world = particle_world[v]
    while wp.bvh_query_next(query, t):
        a = data.triangles[t, 0]
        b = data.triangles[t, 1]
        c = data.triangles[t, 2]
        if a == v or b == v or c == v:
            continue
        if not _same_world(world, particle_world[a]):
            continue
        if _excluded(v, t, exclude_offsets, exclude):
            continue
        neighbours = _in_ring(v, a, ring_offsets, ring) or _in_ring(v, b, ring_offsets, ring)
        if neighbours or _in_ring(v, c, ring_offsets, ring):
            d_rest, n_rest, w_rest = vt_signed_distance(x_rest[v], x_rest[a], x_rest[b], x_rest[c], 1.0)
            if wp.abs(d_rest) < margin:
                continue
        h_start = plane_distance(xs, x_start[a], x_start[b], x_start[c])
        h_now = plane_distance(xn, x_now[a], x_now[b], x_now[c])
        d_start, n_start, w_start = vt_signed_distance(xs, x_start[a], x_start[b], x_start[c], 1.0)
        d_now, n_now, w_now = vt_signed_distance(xn, x_now[a], x_now[b], x_now[c], 1.0)
        if wp.abs(d_start) < margin or wp.abs(d_now) < margin or h_start * h_now < 0.0:
            if count < data.vt_capacity:
                slot = v * data.vt_capacity + count
                data.vt_triangle[slot] = t
                side = float(1.0)
                if h_start < 0.0 or (h_start == 0.0 and h_now < 0.0):  # in the plane at xᵗ: the side now
                    side = -1.0
                data.vt_side[slot] = side
                for j in range(3):
                    corner = data.triangles[t, j]
                    k = wp.atomic_add(data.corner_count, corner, 1)
                    if k < data.corner_capacity:
                        data.corner_entries[corner * data.corner_capacity + k] = pack_element_corner(slot, j + 1)
                    else:
                        wp.atomic_add(overflow_out, OVERFLOW_CORNER, 1)
            count += 1
    data.vt_count[v] = count
    if count > data.vt_capacity:
        wp.atomic_add(overflow_out, OVERFLOW_VT, count - data.vt_capacity)


@wp.kernel
def detect_edge_edge(
    # Model:
    bvh: wp.uint64,
    ring_offsets: wp.array[wp.int32],
    ring: wp.array[wp.int32],
    particle_world: wp.array[wp.int32],
    x_rest: wp.array[wp.vec3],
    exclude_offsets: wp.array[wp.int32],  # per edge, CSR into exclude
    exclude: wp.array[wp.int32],  # sorted collision-edge indices (both directions)
    # State in:
    x_start: wp.array[wp.vec3],
    x_now: wp.array[wp.vec3],
    margin: float,
    # Out (pair lists inside data, counters):
    data: SelfContactData,
    overflow_out: wp.array[wp.int32],
):
    """One thread per edge e: record the higher-numbered edges it is near (or crossed)."""
    e = wp.tid()
    p0 = data.edges[e, 0]
    p1 = data.edges[e, 1]
    pad = wp.vec3(margin)
    lo = wp.min(wp.min(x_start[p0], x_now[p0]), wp.min(x_start[p1], x_now[p1])) - pad
    hi = wp.max(wp.max(x_start[p0], x_now[p0]), wp.max(x_start[p1], x_now[p1])) + pad
    query = wp.bvh_query_aabb(bvh, lo, hi)
    f = int(0)
    count = int(0)
    world = particle_world[p0]
    while wp.bvh_query_next(query, f):
        if f <= e:
            continue
        q0 = data.edges[f, 0]
        q1 = data.edges[f, 1]
        if q0 == p0 or q0 == p1 or q1 == p0 or q1 == p1:
            continue
        if not _same_world(world, particle_world[q0]):
            continue
        if _excluded(e, f, exclude_offsets, exclude):
            continue
        if (
            _in_ring(p0, q0, ring_offsets, ring)
            or _in_ring(p0, q1, ring_offsets, ring)
            or _in_ring(p1, q0, ring_offsets, ring)
            or _in_ring(p1, q1, ring_offsets, ring)
        ):
            d_rest, n_rest, st_rest = ee_signed_distance(x_rest[p0], x_rest[p1], x_rest[q0], x_rest[q1], 1.0)
            if wp.abs(d_rest) < margin:
                continue
        vol_start = edge_side(x_start[p0], x_start[p1], x_start[q0], x_start[q1])
        vol_now = edge_side(x_now[p0], x_now[p1], x_now[q0], x_now[q1])
        d_start, n_start, st_start = ee_signed_distance(x_start[p0], x_start[p1], x_start[q0], x_start[q1], 1.0)
        d_now, n_now, st_now = ee_signed_distance(x_now[p0], x_now[p1], x_now[q0], x_now[q1], 1.0)
        # |d| < margin only where the closest points are interior (else d = ∞).
        if wp.abs(d_start) < margin or wp.abs(d_now) < margin or vol_start * vol_now < 0.0:
            if count < data.ee_capacity:
                slot = e * data.ee_capacity + count
                data.ee_edge[slot] = f
                side = float(1.0)
                if vol_start < 0.0 or (vol_start == 0.0 and vol_now < 0.0):
                    side = -1.0
                data.ee_side[slot] = side
                for j in range(4):
                    vertex = q1
                    if j == 0:
                        vertex = p0
                    elif j == 1:
                        vertex = p1
                    elif j == 2:
                        vertex = q0
                    k = wp.atomic_add(data.endpoint_count, vertex, 1)
                    if k < data.endpoint_capacity:
                        data.endpoint_entries[vertex * data.endpoint_capacity + k] = pack_element_corner(slot, j)
                    else:
                        wp.atomic_add(overflow_out, OVERFLOW_ENDPOINT, 1)
            count += 1
    data.ee_count[e] = count
    if count > data.ee_capacity:
        wp.atomic_add(overflow_out, OVERFLOW_EE, count - data.ee_capacity)


# ---------------------------------------------------------------------------------------
# Host side.


def collision_surface(topology: ElementTopology) -> tuple[np.ndarray, np.ndarray]:
    """(triangles (T, 3), edges (E, 2)): all model triangles plus the boundary faces of the tets.

    A tet face is on the boundary when no other tet has it; a face that is also a model
    triangle (Newton's soft-body builders add their surface as triangles) appears once.
    """
    tets = topology.tets
    faces = np.zeros((0, 3), dtype=np.int64)
    if tets.shape[0]:
        faces = np.concatenate([tets[:, [0, 2, 1]], tets[:, [0, 1, 3]], tets[:, [0, 3, 2]], tets[:, [1, 2, 3]]])
        keys = np.sort(faces, axis=1)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        faces = faces[counts[inverse.reshape(-1)] == 1]
    triangles = np.concatenate([topology.triangles.astype(np.int64), faces])
    if triangles.shape[0]:
        _, first = np.unique(np.sort(triangles, axis=1), axis=0, return_index=True)
        triangles = triangles[np.sort(first)]
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    edges = np.unique(edges, axis=0) if edges.shape[0] else np.zeros((0, 2), dtype=np.int64)
    return triangles.astype(np.int32), edges.astype(np.int32)


def _ring_csr(num_vertices: int, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex CSR of the vertices sharing a collision edge with it."""
    both = np.concatenate([edges, edges[:, ::-1]]) if edges.shape[0] else np.zeros((0, 2), np.int64)
    order = np.argsort(both[:, 0], kind="stable")
    counts = np.bincount(both[:, 0], minlength=num_vertices)
    offsets = np.zeros(num_vertices + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    return offsets, both[order, 1].astype(np.int32)


def _csr(count: int, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row CSR of the sorted, unique second entries of ``pairs`` (k, 2)."""
    pairs = np.unique(pairs.reshape(-1, 2), axis=0) if len(pairs) else np.zeros((0, 2), np.int64)
    offsets = np.zeros(count + 1, np.int32)
    np.cumsum(np.bincount(pairs[:, 0], minlength=count), out=offsets[1:])
    return offsets, pairs[:, 1].astype(np.int32)  # np.unique sorts by row, then by the second entry


def exclusion_lists(model, triangles: np.ndarray, edges: np.ndarray, config) -> tuple[np.ndarray, ...]:
    """(vertex offsets, triangles, edge offsets, edges): ``config``'s excluded pairs as CSR lists over
    the collision surface's triangles and edges (from rows of ``model.tri_indices`` / ``model.edge_indices``).

    Raises:
        ValueError: an index out of range, or a triangle / edge that is not on the collision surface.
    """
    n = model.particle_count
    vt = np.asarray(config.self_contact_exclude_vertex_triangle, np.int64).reshape(-1, 2)
    ee = np.asarray(config.self_contact_exclude_edge_edge, np.int64).reshape(-1, 2)
    surface_tri = {tuple(sorted(t)): i for i, t in enumerate(triangles.tolist())}
    surface_edge = {tuple(e): i for i, e in enumerate(edges.tolist())}
    pairs_vt, pairs_ee = np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
    if len(vt):
        tris = model.tri_indices.numpy() if model.tri_count else np.zeros((0, 3), np.int64)
        bad = (vt[:, 0] >= n) | (vt[:, 1] >= len(tris))
        if bad.any():
            v, t = vt[np.flatnonzero(bad)[0]]
            raise ValueError(
                f"VBDConfig.self_contact_exclude_vertex_triangle: ({v}, {t}) is out of range "
                f"({n} particles, {len(tris)} rows of model.tri_indices); fix the filtering map"
            )
        pairs_vt = np.array([(v, surface_tri[tuple(sorted(tris[t]))]) for v, t in vt], np.int64)
    if len(ee):
        rows = model.edge_indices.numpy() if model.edge_count else np.zeros((0, 4), np.int64)
        bad = ee.max(axis=1) >= len(rows)
        if bad.any():
            raise ValueError(
                f"VBDConfig.self_contact_exclude_edge_edge: {tuple(ee[np.flatnonzero(bad)[0]])} is out of range "
                f"({len(rows)} rows of model.edge_indices); fix the filtering map"
            )
        ours = np.array([surface_edge.get(tuple(sorted(r[2:4])), -1) for r in rows.tolist()], np.int64)
        mapped = ours[ee]
        missing = np.flatnonzero((mapped < 0).any(axis=1))
        if missing.size:
            raise ValueError(
                f"VBDConfig.self_contact_exclude_edge_edge: {tuple(ee[missing[0]])} names an edge that is not "
                "an edge of a collision triangle; fix the filtering map"
            )
        pairs_ee = np.concatenate([mapped, mapped[:, ::-1]])  # a pair is detected from one of its edges
    return (*_csr(n, pairs_vt), *_csr(len(edges), pairs_ee))


class SelfContactDetector:
    """Owns the collision surface, its BVHs and the pair buffers; :meth:`detect` only launches."""

    def __init__(self, model, topology: ElementTopology, config, device, colors: np.ndarray):
        triangles, edges = collision_surface(topology)
        n = topology.num_vertices
        self.device = device
        self.margin = float(config.self_contact_margin)
        self.num_triangles, self.num_edges = int(triangles.shape[0]), int(edges.shape[0])
        self.surface_vertices = wp.array(np.unique(triangles).astype(np.int32), dtype=wp.int32, device=device)
        offsets, ring = _ring_csr(n, edges.astype(np.int64))
        self.ring_offsets = wp.array(offsets, dtype=wp.int32, device=device)
        self.ring = wp.array(ring, dtype=wp.int32, device=device)
        self.particle_world = model.particle_world
        self.x_rest = wp.clone(model.particle_q)
        self.exclude = [
            wp.array(a, dtype=wp.int32, device=device) for a in exclusion_lists(model, triangles, edges, config)
        ]

        cap = int(config.self_contact_capacity)
        data = SelfContactData()
        data.triangles = wp.array(triangles.reshape(-1, 3), dtype=wp.int32, device=device)
        data.edges = wp.array(edges.reshape(-1, 2), dtype=wp.int32, device=device)
        data.vt_capacity = cap
        data.vt_count = wp.zeros(n, dtype=wp.int32, device=device)
        data.vt_triangle = wp.zeros(n * cap, dtype=wp.int32, device=device)
        data.vt_side = wp.zeros(n * cap, dtype=float, device=device)
        data.corner_capacity = int(config.self_contact_corner_capacity)
        data.corner_count = wp.zeros(n, dtype=wp.int32, device=device)
        data.corner_entries = wp.zeros(n * data.corner_capacity, dtype=wp.int32, device=device)
        data.ee_capacity = cap
        data.ee_count = wp.zeros(self.num_edges, dtype=wp.int32, device=device)
        data.ee_edge = wp.zeros(self.num_edges * cap, dtype=wp.int32, device=device)
        data.ee_side = wp.zeros(self.num_edges * cap, dtype=float, device=device)
        data.endpoint_capacity = int(config.self_contact_corner_capacity)
        data.endpoint_count = wp.zeros(n, dtype=wp.int32, device=device)
        data.endpoint_entries = wp.zeros(n * data.endpoint_capacity, dtype=wp.int32, device=device)
        data.color = wp.array(colors.astype(np.int32), dtype=wp.int32, device=device)
        data.radius = float(config.self_contact_radius)
        data.plain_hessian = int(not config.self_contact_jacobi_hessian)
        self.data = data
        self.overflow = wp.zeros(len(OVERFLOW_NAMES), dtype=wp.int32, device=device)

        x0 = model.particle_q
        self._tri_lower = wp.zeros(self.num_triangles, dtype=wp.vec3, device=device)
        self._tri_upper = wp.zeros(self.num_triangles, dtype=wp.vec3, device=device)
        self._edge_lower = wp.zeros(self.num_edges, dtype=wp.vec3, device=device)
        self._edge_upper = wp.zeros(self.num_edges, dtype=wp.vec3, device=device)
        self._tri_bvh = self._edge_bvh = None
        if self.num_triangles:  # a surface has edges too; Warp cannot build an empty BVH
            self._bounds(x0, x0)
            self._tri_bvh = wp.Bvh(self._tri_lower, self._tri_upper)
            self._edge_bvh = wp.Bvh(self._edge_lower, self._edge_upper)

    def set_material(self, ke: float, kd: float, mu: float) -> None:
        """Contact stiffness, damping and friction (the model's soft_contact_*), read every step."""
        self.data.ke, self.data.kd, self.data.mu = float(ke), float(kd), float(mu)

    def _bounds(self, x_start: wp.array, x_now: wp.array) -> None:
        wp.launch(
            triangle_bounds,
            dim=self.num_triangles,
            inputs=[self.data.triangles, x_start, x_now],
            outputs=[self._tri_lower, self._tri_upper],
            device=self.device,
        )
        wp.launch(
            edge_bounds,
            dim=self.num_edges,
            inputs=[self.data.edges, x_start, x_now],
            outputs=[self._edge_lower, self._edge_upper],
            device=self.device,
        )

    def rebuild_bvh(self, x: wp.array) -> None:
        """Rebuild both BVHs around the features at ``x`` (detection only refits them)."""
        self._bounds(x, x)
        self._tri_bvh.rebuild()
        self._edge_bvh.rebuild()

    def detect(self, x_start: wp.array, x_now: wp.array) -> None:
        """Replace the pair lists with the pairs of the motion x_start → x_now (launches only)."""
        self._bounds(x_start, x_now)
        self._tri_bvh.refit()
        self._edge_bvh.refit()
        self.data.corner_count.zero_()
        self.data.endpoint_count.zero_()
        wp.launch(
            detect_vertex_triangle,
            dim=self.surface_vertices.shape[0],
            inputs=[
                self._tri_bvh.id,
                self.surface_vertices,
                self.ring_offsets,
                self.ring,
                self.particle_world,
                self.x_rest,
                self.exclude[0],
                self.exclude[1],
                x_start,
                x_now,
                self.margin,
            ],
            outputs=[self.data, self.overflow],
            device=self.device,
        )
        wp.launch(
            detect_edge_edge,
            dim=self.num_edges,
            inputs=[
                self._edge_bvh.id,
                self.ring_offsets,
                self.ring,
                self.particle_world,
                self.x_rest,
                self.exclude[2],
                self.exclude[3],
                x_start,
                x_now,
                self.margin,
            ],
            outputs=[self.data, self.overflow],
            device=self.device,
        )
