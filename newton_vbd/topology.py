"""Host-side topology: the force elements of a model, per-vertex adjacency (CSR), validation.

Everything here is NumPy and runs once at solver construction; the device sees only
the arrays built here (see :mod:`newton_vbd.types`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import check_finite_nonnegative, first_bad, host
from .energies import KINDS, ElementKind

ELEMENT_KINDS = tuple(kind.name for kind in KINDS)
"""Force-element kinds in the fixed order used by adjacency, coloring and kernels."""

CORNERS = {kind.name: kind.corners for kind in KINDS}


def _rows(values, width: int) -> np.ndarray:
    """Return ``values`` (list, NumPy or Warp array, flat or 2-D) as an (n, width) int64 array."""
    if values is None:
        return np.zeros((0, width), dtype=np.int64)
    if hasattr(values, "numpy"):
        values = values.numpy()
    arr = np.asarray(values, dtype=np.int64)
    if arr.size == 0:
        return np.zeros((0, width), dtype=np.int64)
    return arr.reshape(-1, width)


class ElementTopology:
    """Vertex indices of every force element of a model, one (n, corners) array per kind.

    ``topology.<kind>`` (e.g. ``topology.tets``) is the array of a kind of
    :data:`newton_vbd.energies.KINDS`. Bending rows are ``(o0, o1, v0, v1)`` as in Newton
    (``o*`` the opposite vertices, ``-1`` on a boundary edge; such rows carry no bending energy).
    """

    def __init__(self, num_vertices: int, **elements: np.ndarray):
        unknown = set(elements) - set(ELEMENT_KINDS)
        if unknown:
            raise TypeError(f"unknown element kind(s) {sorted(unknown)}; kinds are {ELEMENT_KINDS}")
        self.num_vertices = int(num_vertices)
        for kind in KINDS:
            rows = elements.get(kind.name)
            setattr(
                self,
                kind.name,
                _rows(rows, kind.corners) if rows is not None else np.zeros((0, kind.corners), np.int64),
            )

    @classmethod
    def from_model(cls, model) -> ElementTopology:
        """Read the element arrays of a finalized :class:`newton.Model`."""
        return cls(
            int(model.particle_count),
            **{
                kind.name: getattr(model, f"{kind.newton}_indices") if getattr(model, f"{kind.newton}_count") else None
                for kind in KINDS
            },
        )

    @classmethod
    def from_builder(cls, builder) -> ElementTopology:
        """Read the element lists of a :class:`newton.ModelBuilder` before ``finalize()``."""
        return cls(
            int(builder.particle_count), **{kind.name: getattr(builder, f"{kind.newton}_indices") for kind in KINDS}
        )

    def elements(self, kind: str) -> np.ndarray:
        """The (n, corners) index array of one element kind."""
        return getattr(self, kind)

    def restricted(self, masks: dict[str, np.ndarray]) -> ElementTopology:
        """The same vertices with only the elements selected by ``masks`` (kind → bool per element)."""
        return ElementTopology(self.num_vertices, **{kind: self.elements(kind)[masks[kind]] for kind in ELEMENT_KINDS})

    def active_bending(self) -> np.ndarray:
        """Mask of bending rows with both opposite vertices present."""
        return (self.bending[:, 0] >= 0) & (self.bending[:, 1] >= 0)


def active_elements(model, topology: ElementTopology) -> dict[str, np.ndarray]:
    """Per kind, the mask of elements that carry energy (the others are skipped by the kernels).

    Triangles and tets need μ or λ ≠ 0, bending rows both opposite vertices and a nonzero
    stiffness or damping; every spring counts (each kind's ``active``).
    """
    return {kind.name: kind.active(model, topology.elements(kind.name)) for kind in KINDS}


@dataclass
class Adjacency:
    """Per-vertex CSR list of ``element * 4 + corner`` for one element kind.

    ``offsets[i] : offsets[i + 1]`` indexes ``entries`` for vertex ``i``; the packing
    keeps one int32 per incidence (corner < 4 for every kind).
    """

    offsets: np.ndarray
    entries: np.ndarray

    @property
    def max_degree(self) -> int:
        return int(np.max(np.diff(self.offsets))) if self.offsets.size > 1 else 0


def build_adjacency(num_vertices: int, elements: np.ndarray, valid: np.ndarray | None = None) -> Adjacency:
    """CSR incidence of ``elements`` (n, corners), skipping negative vertex ids and rows not in ``valid``."""
    n, corners = elements.shape
    elem_ids = np.repeat(np.arange(n, dtype=np.int64), corners)
    corner_ids = np.tile(np.arange(corners, dtype=np.int64), n)
    verts = elements.reshape(-1)
    keep = verts >= 0
    if valid is not None:
        keep &= np.repeat(valid, corners)
    verts, elem_ids, corner_ids = verts[keep], elem_ids[keep], corner_ids[keep]
    # Stable sort by vertex keeps the incidences of a vertex in element order.
    order = np.argsort(verts, kind="stable")
    counts = np.bincount(verts, minlength=num_vertices)
    offsets = np.zeros(num_vertices + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    entries = (elem_ids[order] * 4 + corner_ids[order]).astype(np.int32)
    return Adjacency(offsets=offsets, entries=entries)


@dataclass
class SlicedAdjacency:
    """The lists of an :class:`Adjacency` in the sliced layout (SELL-C with C = ``width``).

    Per color, slice s holds the color's vertices at positions ``s * width`` to ``s * width + width - 1``
    (the order of the color's group, which is the order of the threads that solve it); a slice stores
    entry k of its vertex at lane l at ``base_s + k * width + l`` for k below the slice's largest degree
    (padding: -1). ``begin[i] = base_s + l`` and ``end[i] = begin[i] + degree_i * width``; a vertex in
    no color has ``begin = end = 0``. Entry k of a vertex is its k-th CSR entry: the same list, in order.
    """

    begin: np.ndarray
    end: np.ndarray
    entries: np.ndarray


def by_degree(groups, topology: ElementTopology, active: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Each color group (device or host array of vertex ids) ordered by its vertices' incident active
    elements of every kind, most first; ties keep the group's order."""
    degree = np.zeros(topology.num_vertices, np.int64)
    for kind in ELEMENT_KINDS:
        rows = topology.elements(kind)[active[kind]].reshape(-1)
        degree += np.bincount(rows[rows >= 0], minlength=topology.num_vertices)
    hosted = [g.numpy() if hasattr(g, "numpy") else np.asarray(g) for g in groups]
    return [g[np.argsort(-degree[g], kind="stable")] for g in hosted]


def build_sliced_adjacency(csr: Adjacency, groups: list[np.ndarray], width: int) -> SlicedAdjacency:
    """:class:`SlicedAdjacency` of ``csr`` for the color ``groups`` (vertex ids per color, each vertex in
    at most one)."""
    n = csr.offsets.shape[0] - 1
    degree = np.diff(csr.offsets).astype(np.int64)
    groups = [np.asarray(g, dtype=np.int64) for g in groups]
    vertices = np.concatenate(groups) if groups else np.zeros(0, np.int64)
    # Global slice of each position: the colors' slices one after another.
    slices = [(len(g) + width - 1) // width for g in groups]
    first = np.concatenate(([0], np.cumsum(slices)))
    slice_of = np.concatenate([first[c] + np.arange(len(g)) // width for c, g in enumerate(groups)] or [[]])
    slice_of = slice_of.astype(np.int64)
    lane = np.concatenate([np.arange(len(g)) % width for g in groups] or [[]]).astype(np.int64)
    deg = degree[vertices]
    widest = np.zeros(int(first[-1]), np.int64)
    np.maximum.at(widest, slice_of, deg)
    base = np.concatenate(([0], np.cumsum(widest * width)))
    total = int(base[-1])
    if total > np.iinfo(np.int32).max:
        raise ValueError(
            f"the sliced adjacency needs {total} entries, more than int32 indexes; "
            'use VBDConfig.adjacency_layout="csr" for this model'
        )
    begin = np.zeros(n, np.int32)
    end = np.zeros(n, np.int32)
    b = base[slice_of] + lane
    begin[vertices] = b
    end[vertices] = b + deg * width
    entries = np.full(total, -1, np.int32)
    k = np.arange(int(deg.sum())) - np.repeat(np.cumsum(deg) - deg, deg)
    entries[np.repeat(b, deg) + k * width] = csr.entries[np.repeat(csr.offsets[vertices].astype(np.int64), deg) + k]
    return SlicedAdjacency(begin=begin, end=end, entries=entries)


# ---------------------------------------------------------------------------------------
# Validation: bad input gets a ValueError naming the element or field and the fix.


def _check_indices(topology: ElementTopology, kind: ElementKind) -> None:
    rows, field_name = topology.elements(kind.name), f"{kind.newton}_indices"
    if rows.size == 0:
        return
    valid = rows < topology.num_vertices
    valid &= rows >= (-1 if kind.negative_vertex_ok else 0)
    bad = first_bad(~valid.all(axis=1))
    if bad is not None:
        raise ValueError(
            f"model.{field_name} row {bad} = {rows[bad].tolist()} references a particle outside "
            f"0..{topology.num_vertices - 1}; rebuild the model so every element uses existing particles"
        )
    if not kind.negative_vertex_ok:
        s = np.sort(rows, axis=1)
        bad = first_bad((s[:, 1:] == s[:, :-1]).any(axis=1))
        if bad is not None:
            raise ValueError(
                f"model.{field_name} row {bad} = {rows[bad].tolist()} repeats a particle; "
                "an element needs distinct vertices"
            )


def validate_model(model, topology: ElementTopology) -> None:
    """Raise ``ValueError`` for model content the solver cannot simulate correctly.

    Checks particle state and masses, element indices, degenerate or inverted rest elements,
    negative or non-finite stiffness and damping, and content this solver does not model.
    """
    # Rigid bodies and joints are validated by newton_vbd.rigid.system.RigidSystem; tendons and
    # muscles (of bodies too) by newton_compat.check_scene.
    n = topology.num_vertices
    if n == 0:
        return
    q = host(model.particle_q)
    bad = first_bad(~np.isfinite(q).all(axis=1))
    if bad is not None:
        raise ValueError(
            f"model.particle_q[{bad}] = {q[bad].tolist()} is not finite; give every particle a finite position"
        )
    qd = host(model.particle_qd)
    bad = first_bad(~np.isfinite(qd).all(axis=1))
    if bad is not None:
        raise ValueError(
            f"model.particle_qd[{bad}] = {qd[bad].tolist()} is not finite; give every particle a finite velocity"
        )
    check_finite_nonnegative(
        host(model.particle_mass), "model.particle_mass", "use mass 0 (or clear ParticleFlags.ACTIVE) to fix a particle"
    )

    for kind in KINDS:
        _check_indices(topology, kind)
    for kind in KINDS:
        if getattr(model, f"{kind.newton}_count"):
            kind.validate(model, topology.elements(kind.name))
