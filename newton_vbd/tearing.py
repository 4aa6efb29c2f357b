"""Tearing (paper Sec. 3.9): removing force elements while the simulation runs.

A removed element keeps its slot with its material zeroed: μ = λ = k_d = 0 for a triangle or
tet, k = k_d = 0 for a spring or bending row, which the energies treat as absent. Removing
elements only deletes edges of the vertex graph, so the coloring stays valid: nothing is
recolored or re-uploaded, the solver keeps running on the remaining elements, and the stress
concentrating at the end of a cut propagates the tear. When a triangle goes, the bending rows
across its three edges go with it (a hinge needs both of its triangles).

:meth:`newton_vbd.SolverVBD.tear` is the entry point. The solver tears its own copies of the
material arrays (made by its first ``tear`` call), never the model's, so one model can start
many untorn solvers; a later edit of ``model.tri_materials`` is not seen by a torn solver.
:class:`Tearing` with ``copy=False`` tears a model's arrays in place instead, for solvers that
read them every step (the tearing example uses it to run Newton's SolverVBD).

Everything after construction only launches kernels (no host reads), so tearing by stretch
can run inside a captured CUDA graph; construct (or call ``solver.tear()`` once) before capture.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .topology import ElementTopology
from .types import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def _zero_rows(rows: wp.array[wp.int32], columns: int, values_out: wp.array2d[float]):
    r = rows[wp.tid()]
    for c in range(columns):
        values_out[r, c] = 0.0


@wp.kernel
def _zero_entries(rows: wp.array[wp.int32], values_a_out: wp.array[float], values_b_out: wp.array[float]):
    r = rows[wp.tid()]
    values_a_out[r] = 0.0
    values_b_out[r] = 0.0


@wp.kernel
def _tear_stretched_triangles(
    # Model:
    indices: wp.array2d[wp.int32],
    Dm_inv: wp.array[wp.mat22],
    max_stretch_sq: float,
    # State in:
    x: wp.array[wp.vec3],
    # Out:
    materials_out: wp.array2d[float],
):
    """Zero μ, λ, k_d (and drag, lift) of a triangle whose largest principal stretch exceeds the limit."""
    t = wp.tid()
    if materials_out[t, 0] == 0.0 and materials_out[t, 1] == 0.0:
        return
    x0 = x[indices[t, 0]]
    e1 = x[indices[t, 1]] - x0
    e2 = x[indices[t, 2]] - x0
    D = Dm_inv[t]
    f0 = e1 * D[0, 0] + e2 * D[1, 0]
    f1 = e1 * D[0, 1] + e2 * D[1, 1]
    # Largest eigenvalue of the 2×2 right Cauchy–Green tensor C = FᵀF: the squared stretch.
    a = wp.dot(f0, f0)
    b = wp.dot(f0, f1)
    c = wp.dot(f1, f1)
    half_trace = 0.5 * (a + c)
    largest = half_trace + wp.sqrt(wp.max(0.25 * (a - c) * (a - c) + b * b, 0.0))
    if largest > max_stretch_sq:
        materials_out[t, 0] = 0.0
        materials_out[t, 1] = 0.0
        materials_out[t, 2] = 0.0
        if materials_out.shape[1] == 5:  # Newton's drag and lift
            materials_out[t, 3] = 0.0
            materials_out[t, 4] = 0.0


@wp.kernel
def _disable_bending_across_torn(
    # Model:
    bending_triangles: wp.array2d[wp.int32],
    tri_materials: wp.array2d[float],
    # Out:
    properties_out: wp.array2d[float],
):
    """Zero a bending row when either of its two triangles carries no energy (torn)."""
    e = wp.tid()
    torn = False
    for side in range(2):
        t = bending_triangles[e, side]
        if t >= 0 and tri_materials[t, 0] == 0.0 and tri_materials[t, 1] == 0.0:
            torn = True
    if torn:
        properties_out[e, 0] = 0.0
        properties_out[e, 1] = 0.0


@wp.kernel
def _visible_triangle_indices(
    indices: wp.array2d[wp.int32],
    tri_materials: wp.array2d[float],
    # Out:
    flat_indices_out: wp.array[wp.int32],
):
    """Triangle corner indices for drawing: a torn triangle collapses to a point (invisible)."""
    t = wp.tid()
    torn = tri_materials[t, 0] == 0.0 and tri_materials[t, 1] == 0.0
    for c in range(3):
        flat_indices_out[3 * t + c] = wp.where(torn, indices[t, 0], indices[t, c])


def bending_triangles(topology: ElementTopology) -> np.ndarray:
    """For each bending row (o₀, o₁, v₀, v₁), the triangles (o₀, v₀, v₁) and (o₁, v₀, v₁); −1 if absent."""
    owner = {}
    for t, tri in enumerate(topology.triangles.tolist()):
        for k in range(3):
            a, b, opposite = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            owner[(min(a, b), max(a, b), opposite)] = t
    out = np.full((topology.bending.shape[0], 2), -1, dtype=np.int32)
    for e, (o0, o1, v0, v1) in enumerate(topology.bending.tolist()):
        edge = (min(v0, v1), max(v0, v1))
        out[e, 0] = owner.get((*edge, o0), -1)
        out[e, 1] = owner.get((*edge, o1), -1)
    return out


def boundary_edges(triangles: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
    """Edges (sorted vertex pairs) that belong to exactly one of the ``active`` triangles."""
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if active is not None:
        tris = tris[np.asarray(active, dtype=bool)]
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return unique[counts == 1]


class Tearing:
    """Removes force elements of a model at run time by zeroing their material rows.

    Args:
        model: the finalized :class:`newton.Model` whose elements are torn.
        copy: ``True`` (default) tears private copies of the material arrays, exposed as
            :attr:`tri_materials`, :attr:`edge_bending_properties`, :attr:`tet_materials`,
            :attr:`spring_stiffness` and :attr:`spring_damping`, for a solver to read;
            ``False`` tears the model's own arrays in place.
    """

    def __init__(self, model, copy: bool = True):
        self.model = model
        self.device = model.device
        self.topology = ElementTopology.from_model(model)

        def own(array):
            return wp.clone(array) if (copy and array is not None) else array

        self.tri_materials = own(model.tri_materials) if model.tri_count else None
        self.edge_bending_properties = own(model.edge_bending_properties) if model.edge_count else None
        self.tet_materials = own(model.tet_materials) if model.tet_count else None
        self.spring_stiffness = own(model.spring_stiffness) if model.spring_count else None
        self.spring_damping = own(model.spring_damping) if model.spring_count else None
        self._bending_triangles = None
        if model.tri_count and model.edge_count:
            self._bending_triangles = wp.array(bending_triangles(self.topology), dtype=wp.int32, device=self.device)

    # ---------------------------------------------------------------- removal

    def remove(self, triangles=None, tets=None, springs=None) -> None:
        """Remove the listed elements (indices into the model's element arrays)."""
        for kind, rows in (("triangles", triangles), ("tets", tets), ("springs", springs)):
            if rows is None:
                continue
            rows = self._rows(kind, rows)
            if rows.shape[0] == 0:
                continue
            if kind == "triangles":
                columns = self.tri_materials.shape[1]  # μ, λ, k_d, drag, lift: a torn triangle feels no wind
                wp.launch(
                    _zero_rows,
                    dim=rows.shape[0],
                    inputs=[rows, columns],
                    outputs=[self.tri_materials],
                    device=self.device,
                )
            elif kind == "tets":
                wp.launch(
                    _zero_rows, dim=rows.shape[0], inputs=[rows, 3], outputs=[self.tet_materials], device=self.device
                )
            else:
                wp.launch(
                    _zero_entries,
                    dim=rows.shape[0],
                    inputs=[rows],
                    outputs=[self.spring_stiffness, self.spring_damping],
                    device=self.device,
                )
        if triangles is not None:
            self._disable_bending()

    def remove_stretched(self, state, max_stretch: float) -> None:
        """Remove every triangle whose largest principal stretch in ``state`` exceeds ``max_stretch``.

        The stretch is √λ_max(FᵀF) of the triangle's deformation gradient F (1 = rest length),
        so ``max_stretch = 1.5`` tears a triangle stretched by more than 50 % in some direction.
        """
        if not max_stretch >= 1.0:
            raise ValueError(f"max_stretch must be >= 1 (a stretch ratio; 1 = rest), got {max_stretch!r}")
        if self.tri_materials is None:
            return
        model = self.model
        wp.launch(
            _tear_stretched_triangles,
            dim=model.tri_count,
            inputs=[model.tri_indices, model.tri_poses, float(max_stretch) ** 2, state.particle_q],
            outputs=[self.tri_materials],
            device=self.device,
        )
        self._disable_bending()

    def _disable_bending(self) -> None:
        if self._bending_triangles is None:
            return
        wp.launch(
            _disable_bending_across_torn,
            dim=self.model.edge_count,
            inputs=[self._bending_triangles, self.tri_materials],
            outputs=[self.edge_bending_properties],
            device=self.device,
        )

    def rows(self, kind: str, rows) -> np.ndarray:
        """The listed ``kind`` rows as a host int64 array, checked against the model's element count."""
        count = self.topology.elements(kind).shape[0]
        rows = np.asarray(rows.numpy() if hasattr(rows, "numpy") else rows, dtype=np.int64).reshape(-1)
        bad = rows[(rows < 0) | (rows >= count)]
        if bad.size:
            raise ValueError(f"cannot tear {kind} {int(bad[0])}: the model has {count} {kind}")
        return rows

    def _rows(self, kind: str, rows) -> wp.array:
        return wp.array(self.rows(kind, rows).astype(np.int32), dtype=wp.int32, device=self.device)

    def visible_triangle_indices(self, out: wp.array | None = None) -> wp.array:
        """Flat (3·tri_count,) int32 triangle indices with every torn triangle collapsed to a point.

        For viewers: ``viewer.log_mesh(name, state.particle_q, tearing.visible_triangle_indices(),
        dynamic=True)`` draws the cloth with its tears open. Device-side; pass ``out`` to reuse.
        """
        if out is None:
            out = wp.empty(3 * self.model.tri_count, dtype=wp.int32, device=self.device)
        if self.tri_materials is not None:
            wp.launch(
                _visible_triangle_indices,
                dim=self.model.tri_count,
                inputs=[self.model.tri_indices, self.tri_materials],
                outputs=[out],
                device=self.device,
            )
        return out

    # ---------------------------------------------------------------- queries (read the device)

    def active_triangles(self) -> np.ndarray:
        """Per triangle, whether it still carries energy (μ or λ ≠ 0)."""
        if self.tri_materials is None:
            return np.zeros(0, dtype=bool)
        m = self.tri_materials.numpy()
        return (m[:, 0] != 0.0) | (m[:, 1] != 0.0)

    def boundary_edge_count(self) -> int:
        """Edges on the boundary of the remaining triangles: grows as the cloth tears."""
        return int(boundary_edges(self.topology.triangles, self.active_triangles()).shape[0])
