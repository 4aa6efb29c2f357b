"""The step's adjoint operator assembled as 3×3 blocks, and a symmetric block Gauss–Seidel preconditioner.

The matrix-free product (the residual kernel's adjoint, :mod:`.residual`) differentiates every
element of every vertex at each Krylov iteration; on a hanging cloth it is ~99 % of a CG iteration
and the solve needs hundreds of them. :class:`AssembledOperator` measures the operator A once per
backward step instead: r_i depends on x_j only where i and j share an element (or i = j; contacts
against shapes and particle–body attachments touch their own particle only), so the blocks A_ij
form the vertex graph's pattern, and with the vertices colored so that no two of one color are
within distance 2 of each other, one product A (Σ_{j ∈ color} e_j,k) holds column k of every block
A_ij whose j has that color, unambiguously for every row i (3 products per distance-2 color; 18
colors for a 16×16 cloth with bending, 25 for a tet grid). The Krylov iterations then multiply the
blocks (:meth:`multiply`), exactly the matrix-free product up to float32 rounding of the sums.

With the off-diagonal blocks at hand, :class:`SymmetricGaussSeidel` is one colored symmetric block
Gauss–Seidel sweep from zero, M = (D + L) D⁻¹ (D + U) (D the exact diagonal blocks, L/U the
couplings to earlier/later colors of a distance-1 coloring, one launch per color each way): SPD
where H is, so CG takes it.

:class:`~.step.StepAdjoint` assembles at once where the exact diagonal blocks pay
(``VBDConfig.adjoint_assemble``), and otherwise lets a CG solve switch to the blocks once it has
spent as many matrix-free iterations as the assembly costs (:meth:`.cg.BlockCG.solve`'s ``switch``).

Self-contact couples a particle to vertices outside its elements: such scenes stay matrix-free
(:func:`assembly_supported`). Tearing only removes elements, so the pattern stays a superset.
Everything after construction only launches kernels (capturable, no host reads, deterministic:
every block and every Gauss–Seidel row is written by one thread).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import warp as wp

from ..coloring import color_graph, colors_to_groups, graph_edges
from ..topology import ElementTopology
from ..types import MODULE_OPTIONS, is_free

wp.set_module_options(MODULE_OPTIONS)


def assembly_supported(contact_flags) -> bool:
    """Whether the operator's pattern is the vertex graph's (no self-contact)."""
    return not contact_flags.self_contact


def _neighbourhoods(n: int, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR (offsets, columns) of every vertex's closed neighbourhood, the vertex itself first."""
    both = np.concatenate([edges, edges[:, ::-1]]) if edges.size else np.zeros((0, 2), np.int64)
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    counts = np.bincount(both[:, 0], minlength=n) + 1
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    columns = np.empty(offsets[-1], np.int64)
    columns[offsets[:-1]] = np.arange(n)
    # Row i's others after its own slot, in sorted order.
    starts = np.repeat(offsets[:-1] + 1, counts - 1)
    rank = np.arange(both.shape[0]) - np.repeat(np.cumsum(np.concatenate([[0], counts[:-1] - 1])), counts - 1)
    columns[starts + rank] = both[:, 1]
    return offsets, columns


def _distance2_edges(n: int, offsets: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Pairs (i < j) within distance 2 in the graph of the closed neighbourhoods (the pattern of A²)."""
    a = scipy.sparse.csr_matrix((np.ones(columns.shape[0]), columns, offsets), shape=(n, n))
    square = (a @ a).tocoo()
    keep = square.row < square.col
    return np.stack([square.row[keep], square.col[keep]], axis=1).astype(np.int64)


@wp.kernel
def _probe(group: wp.array[wp.int32], axis: int, probe_out: wp.array[wp.vec3]):
    e = wp.vec3(0.0)
    e[axis] = 1.0
    probe_out[group[wp.tid()]] = e


@wp.kernel
def _scatter_columns(
    offsets: wp.array[wp.int32],
    slot_color: wp.array[wp.int32],
    color: int,
    axis: int,
    hp: wp.array[wp.vec3],
    blocks: wp.array[wp.mat33],
):
    """Row i of A e (e: axis ``axis`` at every vertex of ``color``) is column ``axis`` of A_ij for
    the one j of that color in i's neighbourhood."""
    i = wp.tid()
    col = hp[i]
    for s in range(offsets[i], offsets[i + 1]):
        if slot_color[s] == color:
            B = blocks[s]
            for row in range(3):
                B[row, axis] = col[row]
            blocks[s] = B


@wp.kernel
def _multiply(
    offsets: wp.array[wp.int32],
    columns: wp.array[wp.int32],
    blocks: wp.array[wp.mat33],
    p: wp.array[wp.vec3],
    out: wp.array[wp.vec3],
):
    i = wp.tid()
    acc = wp.vec3(0.0)
    for s in range(offsets[i], offsets[i + 1]):
        acc += blocks[s] * p[columns[s]]
    out[i] = acc


@wp.kernel
def _diagonal(offsets: wp.array[wp.int32], blocks: wp.array[wp.mat33], out: wp.array[wp.mat33]):
    i = wp.tid()
    out[i] = blocks[offsets[i]]


@wp.kernel
def _gauss_seidel_color(
    group: wp.array[wp.int32],
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    offsets: wp.array[wp.int32],
    columns: wp.array[wp.int32],
    blocks: wp.array[wp.mat33],
    inv_block: wp.array[wp.mat33],
    r: wp.array[wp.vec3],
    # In/out:
    z: wp.array[wp.vec3],
):
    """z_i = D_i⁻¹ (r_i − Σ_{j ≠ i} A_ij z_j) for the vertices of one color (0 at fixed ones)."""
    i = group[wp.tid()]
    if not is_free(i, mass, particle_flags):
        z[i] = wp.vec3(0.0)
        return
    acc = r[i]
    for s in range(offsets[i] + 1, offsets[i + 1]):
        acc -= blocks[s] * z[columns[s]]
    z[i] = inv_block[i] * acc


class AssembledOperator:
    """The adjoint operator's blocks on the vertex graph's pattern, measured by probing (see the module)."""

    def __init__(self, model, device):
        n = int(model.particle_count)
        self.count, self.device = n, device
        edges = graph_edges(ElementTopology.from_model(model))
        offsets, columns = _neighbourhoods(n, edges)
        colors2 = color_graph(n, _distance2_edges(n, offsets, columns), balance=False)
        self.probe_groups = [
            wp.array(g.astype(np.int32), dtype=wp.int32, device=device) for g in colors_to_groups(colors2)
        ]
        """Vertices of each distance-2 color (3 products each per assembly)."""
        self.color_groups = [
            wp.array(g.astype(np.int32), dtype=wp.int32, device=device)
            for g in colors_to_groups(color_graph(n, edges, balance=False))
        ]
        """Vertices of each distance-1 color (the Gauss–Seidel sweep's order)."""
        self.offsets = wp.array(offsets.astype(np.int32), dtype=wp.int32, device=device)
        self.columns = wp.array(columns.astype(np.int32), dtype=wp.int32, device=device)
        self.slot_color = wp.array(colors2[columns].astype(np.int32), dtype=wp.int32, device=device)
        self.blocks = wp.zeros(columns.shape[0], dtype=wp.mat33, device=device)
        self.diagonal = wp.zeros(n, dtype=wp.mat33, device=device)
        self._probe = wp.zeros(n, dtype=wp.vec3, device=device)
        self._hp = wp.zeros(n, dtype=wp.vec3, device=device)

    @property
    def products(self) -> int:
        """Matrix-free products per :meth:`assemble`."""
        return 3 * len(self.probe_groups)

    def assemble(self, product) -> None:
        """Measure the blocks from ``product(p, out)`` (out = A p, matrix-free); also :attr:`diagonal`."""
        dev = self.device
        for color, group in enumerate(self.probe_groups):
            for axis in range(3):
                self._probe.zero_()
                wp.launch(_probe, dim=group.shape[0], inputs=[group, axis], outputs=[self._probe], device=dev)
                product(self._probe, self._hp)
                wp.launch(
                    _scatter_columns,
                    dim=self.count,
                    inputs=[self.offsets, self.slot_color, color, axis, self._hp],
                    outputs=[self.blocks],
                    device=dev,
                )
        wp.launch(_diagonal, dim=self.count, inputs=[self.offsets, self.blocks], outputs=[self.diagonal], device=dev)

    def multiply(self, p, out) -> None:
        """out = A p from the blocks."""
        wp.launch(
            _multiply,
            dim=self.count,
            inputs=[self.offsets, self.columns, self.blocks, p],
            outputs=[out],
            device=self.device,
        )


class SymmetricGaussSeidel:
    """M⁻¹ of one colored symmetric block Gauss–Seidel sweep on an :class:`AssembledOperator`
    (forward over the colors, then back), D⁻¹ the inverted exact diagonal blocks (``inv_block``,
    set by the caller)."""

    def __init__(self, operator: AssembledOperator, inv_block):
        self.operator, self.inv_block = operator, inv_block

    def apply(self, a, out, mass, particle_flags) -> None:
        op = self.operator
        groups = op.color_groups
        out.zero_()
        order = list(range(len(groups))) + list(reversed(range(len(groups) - 1)))
        for c in order:
            group = groups[c]
            wp.launch(
                _gauss_seidel_color,
                dim=group.shape[0],
                inputs=[group, mass, particle_flags, op.offsets, op.columns, op.blocks, self.inv_block, a],
                outputs=[out],
                device=op.device,
            )
