"""Host-side topology: the force elements of a model, per-vertex adjacency (CSR), validation.

Everything here is NumPy and runs once at solver construction; the device sees only
the arrays built here (see :mod:`newton_vbd.types`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ELEMENT_KINDS = ("springs", "triangles", "bending", "tets")
"""Force-element kinds in the fixed order used by adjacency, coloring and kernels."""

CORNERS = {"springs": 2, "triangles": 3, "bending": 4, "tets": 4}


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


@dataclass
class ElementTopology:
    """Vertex indices of every force element of a model, one (n, corners) array per kind.

    Bending rows are ``(o0, o1, v0, v1)`` as in Newton (``o*`` the opposite vertices,
    ``-1`` on a boundary edge; such rows carry no bending energy).
    """

    num_vertices: int
    springs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    bending: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int64))
    tets: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int64))

    @classmethod
    def from_model(cls, model) -> ElementTopology:
        """Read the element arrays of a finalized :class:`newton.Model`."""
        return cls(
            num_vertices=int(model.particle_count),
            springs=_rows(model.spring_indices if model.spring_count else None, 2),
            triangles=_rows(model.tri_indices if model.tri_count else None, 3),
            bending=_rows(model.edge_indices if model.edge_count else None, 4),
            tets=_rows(model.tet_indices if model.tet_count else None, 4),
        )

    @classmethod
    def from_builder(cls, builder) -> ElementTopology:
        """Read the element lists of a :class:`newton.ModelBuilder` before ``finalize()``."""
        return cls(
            num_vertices=int(builder.particle_count),
            springs=_rows(builder.spring_indices, 2),
            triangles=_rows(builder.tri_indices, 3),
            bending=_rows(builder.edge_indices, 4),
            tets=_rows(builder.tet_indices, 4),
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
    stiffness or damping; every spring counts.
    """

    def lame_nonzero(materials, count):
        if not count:
            return np.zeros(0, dtype=bool)
        m = materials.numpy()
        return (m[:, 0] != 0.0) | (m[:, 1] != 0.0)

    bending = topology.active_bending()
    if model.edge_count:
        props = model.edge_bending_properties.numpy()
        bending &= (props[:, 0] != 0.0) | (props[:, 1] != 0.0)
    return {
        "springs": np.ones(topology.springs.shape[0], dtype=bool),
        "triangles": lame_nonzero(model.tri_materials, model.tri_count),
        "bending": bending,
        "tets": lame_nonzero(model.tet_materials, model.tet_count),
    }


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


# ---------------------------------------------------------------------------------------
# Validation: bad input gets a ValueError naming the element or field and the fix.

_MIN_REST_MEASURE = 1.0e-18  # rest area [m²] / volume [m³] below this is degenerate


def _numpy(array) -> np.ndarray:
    return array.numpy() if hasattr(array, "numpy") else np.asarray(array)


def _first_bad(mask: np.ndarray) -> int | None:
    bad = np.flatnonzero(mask)
    return int(bad[0]) if bad.size else None


def _check_finite_nonnegative(values: np.ndarray, what: str, fix: str) -> None:
    rows = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    bad_rows = (~np.isfinite(rows) | (rows < 0.0)).any(axis=1)
    bad = _first_bad(bad_rows)
    if bad is not None:
        shown = rows[bad].tolist() if rows.shape[1] > 1 else rows[bad, 0]
        raise ValueError(
            f"{what}[{bad}] = {shown} must be finite and >= 0 ({np.count_nonzero(bad_rows)} bad rows); {fix}"
        )


def _check_indices(topology: ElementTopology, kind: str, field_name: str) -> None:
    rows = topology.elements(kind)
    if rows.size == 0:
        return
    valid = rows < topology.num_vertices
    valid &= rows >= (-1 if kind == "bending" else 0)
    bad = _first_bad(~valid.all(axis=1))
    if bad is not None:
        raise ValueError(
            f"model.{field_name} row {bad} = {rows[bad].tolist()} references a particle outside "
            f"0..{topology.num_vertices - 1}; rebuild the model so every element uses existing particles"
        )
    if kind != "bending":
        s = np.sort(rows, axis=1)
        bad = _first_bad((s[:, 1:] == s[:, :-1]).any(axis=1))
        if bad is not None:
            raise ValueError(
                f"model.{field_name} row {bad} = {rows[bad].tolist()} repeats a particle; "
                "an element needs distinct vertices"
            )


def tet_rest_volumes(tet_poses: np.ndarray) -> np.ndarray:
    """Rest volume V = 1 / (6 det Dm⁻¹) of each tet [m³] (negative: inverted)."""
    poses = np.asarray(tet_poses, dtype=np.float64).reshape(-1, 3, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = np.linalg.det(poses)
        return 1.0 / (6.0 * det)


def validate_model(model, topology: ElementTopology) -> None:
    """Raise ``ValueError`` for model content the solver cannot simulate correctly.

    Checks particle state and masses, element indices, degenerate or inverted rest elements,
    negative or non-finite stiffness and damping, and content this solver does not model.
    """
    # Rigid bodies and joints are validated by newton_vbd.rigid.system.RigidSystem.
    for name in ("tendon_count", "muscle_count", "attachment_particle_body_count"):
        if getattr(model, name, 0):
            raise ValueError(f"model.{name} = {getattr(model, name)}: newton_vbd.SolverVBD does not model these; remove them")
    n = topology.num_vertices
    if n == 0:
        return
    q = _numpy(model.particle_q)
    bad = _first_bad(~np.isfinite(q).all(axis=1))
    if bad is not None:
        raise ValueError(f"model.particle_q[{bad}] = {q[bad].tolist()} is not finite; give every particle a finite position")
    qd = _numpy(model.particle_qd)
    bad = _first_bad(~np.isfinite(qd).all(axis=1))
    if bad is not None:
        raise ValueError(f"model.particle_qd[{bad}] = {qd[bad].tolist()} is not finite; give every particle a finite velocity")
    _check_finite_nonnegative(
        _numpy(model.particle_mass), "model.particle_mass", "use mass 0 (or clear ParticleFlags.ACTIVE) to fix a particle"
    )

    for kind, field_name in (("springs", "spring_indices"), ("triangles", "tri_indices"), ("bending", "edge_indices"), ("tets", "tet_indices")):
        _check_indices(topology, kind, field_name)

    if model.spring_count:
        _check_finite_nonnegative(_numpy(model.spring_rest_length), "model.spring_rest_length", "rest lengths are distances")
        _check_finite_nonnegative(_numpy(model.spring_stiffness), "model.spring_stiffness", "use 0 to disable a spring")
        _check_finite_nonnegative(_numpy(model.spring_damping), "model.spring_damping", "use 0 for no damping")
    if model.tri_count:
        area = _numpy(model.tri_areas).astype(np.float64)
        poses = _numpy(model.tri_poses).reshape(-1, 4)
        bad = _first_bad(~(area > _MIN_REST_MEASURE) | ~np.isfinite(poses).all(axis=1))
        if bad is not None:
            raise ValueError(
                f"triangle {bad} (vertices {topology.triangles[bad].tolist()}) is degenerate at rest "
                f"(area {area[bad]:.3g} m²); remove it or separate its vertices"
            )
        _check_finite_nonnegative(_numpy(model.tri_materials)[:, :3], "model.tri_materials[:, :3] (mu, lambda, damping)", "Lamé parameters and damping must be >= 0")
    if model.edge_count:
        _check_finite_nonnegative(_numpy(model.edge_bending_properties), "model.edge_bending_properties (stiffness, damping)", "use 0 to disable bending")
        _check_finite_nonnegative(_numpy(model.edge_rest_length), "model.edge_rest_length", "rest lengths are distances")
        angle = _numpy(model.edge_rest_angle)
        bad = _first_bad(~np.isfinite(angle))
        if bad is not None:
            raise ValueError(f"model.edge_rest_angle[{bad}] is not finite; use the rest dihedral angle in radians")
    if model.tet_count:
        volume = tet_rest_volumes(_numpy(model.tet_poses))
        bad = _first_bad(~np.isfinite(volume) | (np.abs(volume) < _MIN_REST_MEASURE))
        if bad is not None:
            raise ValueError(
                f"tet {bad} (vertices {topology.tets[bad].tolist()}) is degenerate at rest (volume {volume[bad]:.3g} m³); "
                "remove it or move its vertices off a common plane"
            )
        bad = _first_bad(volume < 0.0)
        if bad is not None:
            raise ValueError(
                f"tet {bad} (vertices {topology.tets[bad].tolist()}) is inverted at rest (signed volume {volume[bad]:.3g} m³, "
                f"{np.count_nonzero(volume < 0.0)} inverted tets); swap two of its vertices so the rest volume is positive"
            )
        _check_finite_nonnegative(_numpy(model.tet_materials), "model.tet_materials (mu, lambda, damping)", "Lamé parameters and damping must be >= 0")
