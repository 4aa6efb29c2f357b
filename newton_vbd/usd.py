"""Scene settings authored in USD, and the USD import of ``newton_vbd`` scenes.

Settings travel through Newton's custom-attribute mechanism, so a plain Newton pipeline
picks them up::

    builder = newton.ModelBuilder()
    newton_vbd.SolverVBD.register_custom_attributes(builder)   # declares newton_vbd:* (ONCE)
    builder.add_usd("usd_scenes/beam.usda")                     # reads them off the PhysicsScene
    model = builder.finalize()                                  # lands them on model.newton_vbd.*
    solver = newton_vbd.SolverVBD(model)                        # uses them as its config

Every scalar field of :class:`newton_vbd.VBDConfig` is authorable on the ``PhysicsScene``
prim as ``newton_vbd:<field>`` (e.g. ``custom int newton_vbd:iterations = 20``), plus the
run-loop settings of :class:`SceneSettings` (``newton_vbd:substeps``, ``newton_vbd:frames``).
A solver field that accepts ``None`` (``chebyshev_rho``) takes ``0`` for ``None``. Unauthored
attributes keep a sentinel default (see :data:`UNAUTHORED`) and leave the field alone.
The particle radius and contact material (``newton_vbd:particle_radius``,
``newton_vbd:soft_contact_ke`` / ``_kd`` / ``_mu``) are model properties that Newton's importer
has no attribute for: :func:`apply_scene_settings` (``newton-vbd run`` calls it) writes them to
``model.particle_radius`` and ``model.soft_contact_*`` after ``finalize()``.

Pinned vertices: Newton 1.8's USD deformables have no pinned-vertex notion (an attachment
of a cloth or volume to the world is unsupported), so a deformable prim may author
``int[] newton_vbd:fixedPoints`` (indices into its ``points``). :func:`add_usd` imports a
scene and gives those particles mass 0 with ``ParticleFlags.ACTIVE`` cleared, Newton's
convention for a fixed particle, so they are fixed for every solver.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any

import newton
import numpy as np
import warp as wp

from .config import SceneSettings, VBDConfig

NAMESPACE = "newton_vbd"
"""Custom-attribute namespace: ``model.newton_vbd.<name>``, USD ``newton_vbd:<name>``
(distinct from Newton's own SolverVBD, which uses ``vbd``)."""

FIXED_POINTS_ATTRIBUTE = f"{NAMESPACE}:fixedPoints"
"""``int[]`` on a TetMesh / surface-deformable Mesh prim: indices of its fixed points."""

_INT_UNSET = -(2**31)
UNAUTHORED = {int: _INT_UNSET, bool: -1, float: math.nan, str: ""}
"""Sentinel default per Python type: the attribute keeps it when the scene does not author it."""


def _authorable_fields(cls) -> dict[str, tuple[type, bool]]:
    """Field → (scalar type, accepts None) for the scalar fields of a config dataclass."""
    hints = typing.get_type_hints(cls)
    fields = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = set(typing.get_args(hint)) or {hint}
        optional = type(None) in args
        scalar = args - {type(None)}
        if len(scalar) == 1 and (kind := scalar.pop()) in UNAUTHORED:
            fields[f.name] = (kind, optional)
    return fields


SOLVER_FIELDS = _authorable_fields(VBDConfig)
"""VBDConfig fields authorable on a scene: name → (type, accepts None)."""

SCENE_FIELDS = _authorable_fields(SceneSettings)

_WARP_DTYPE = {int: wp.int32, bool: wp.int32, float: wp.float64, str: str}


def _usd_string(value, _context):
    return None if value is None else str(value)


def register_custom_attributes(builder: newton.ModelBuilder) -> None:
    """Declare ``newton_vbd:*`` ONCE-frequency model attributes on ``builder`` (idempotent).

    Call before ``builder.add_usd`` so the importer reads them from the ``PhysicsScene`` prim.
    """
    for name, (kind, _optional) in {**SOLVER_FIELDS, **SCENE_FIELDS}.items():
        builder.add_custom_attribute(
            newton.ModelBuilder.CustomAttribute(
                name=name,
                frequency=newton.Model.AttributeFrequency.ONCE,
                assignment=newton.Model.AttributeAssignment.MODEL,
                dtype=_WARP_DTYPE[kind],
                default=UNAUTHORED[kind],
                namespace=NAMESPACE,
                usd_attribute_name=f"{NAMESPACE}:{name}",
                usd_value_transformer=_usd_string if kind is str else None,
            )
        )


def _read(model, fields: dict[str, tuple[type, bool]], zero_is_none: bool) -> dict[str, Any]:
    """The authored values of ``fields`` on ``model.newton_vbd`` as Python values.

    ``zero_is_none``: an authored 0 of a field that accepts ``None`` stands for ``None``.
    """
    namespace = getattr(model, NAMESPACE, None)
    if namespace is None:
        return {}
    authored = {}
    for name, (kind, optional) in fields.items():
        stored = getattr(namespace, name, None)
        if stored is None or len(stored) == 0:
            continue
        raw = stored[0] if isinstance(stored, list) else stored.numpy()[0]
        if kind is float:
            value = float(raw)
            if math.isnan(value):
                continue
            authored[name] = None if (optional and zero_is_none and value == 0.0) else value
        elif kind is str:
            if raw != "":
                authored[name] = str(raw)
        else:
            if int(raw) == UNAUTHORED[kind]:
                continue
            authored[name] = bool(raw) if kind is bool else int(raw)
    return authored


def authored_settings(model) -> dict[str, Any]:
    """The VBDConfig fields a scene authored on ``model`` (empty for a model without them)."""
    return _read(model, SOLVER_FIELDS, zero_is_none=True)


def config_from_model(model, base: VBDConfig | None = None) -> VBDConfig:
    """``base`` (default: ``VBDConfig()``) with the settings authored on ``model`` applied.

    Raises:
        ValueError: an authored value is invalid, naming the USD attribute.
    """
    base = base if base is not None else VBDConfig()
    authored = authored_settings(model)
    if not authored:
        return base
    try:
        return base.replace(**authored)
    except ValueError as error:
        names = ", ".join(f"{NAMESPACE}:{k} = {v!r}" for k, v in authored.items())
        raise ValueError(f"invalid solver settings authored on the scene ({names}): {error}") from None


def scene_settings(model) -> SceneSettings:
    """The scene settings authored on ``model`` (defaults where not authored)."""
    return SceneSettings(**_read(model, SCENE_FIELDS, zero_is_none=False))


def apply_scene_settings(model) -> SceneSettings:
    """Write the authored particle radius and contact material to ``model``; returns the settings."""
    settings = scene_settings(model)
    apply_model_settings(model, settings)
    return settings


def apply_model_settings(model, settings: SceneSettings) -> None:
    """Write ``settings``' particle radius and contact material (those not ``None``) to ``model``."""
    if settings.particle_radius is not None and model.particle_count:
        model.particle_radius.fill_(settings.particle_radius)
        model.particle_max_radius = settings.particle_radius
    for name in ("soft_contact_ke", "soft_contact_kd", "soft_contact_mu"):
        value = getattr(settings, name)
        if value is not None:
            setattr(model, name, value)


# ---------------------------------------------------------------- import


def add_usd(builder: newton.ModelBuilder, source, **kwargs) -> dict[str, Any]:
    """``builder.add_usd(source)`` with ``newton_vbd`` settings declared and fixed points applied.

    Registers :func:`register_custom_attributes`, imports with Newton's importer (``kwargs``
    pass through to :meth:`newton.ModelBuilder.add_usd`), then fixes the particles listed
    in each deformable prim's ``newton_vbd:fixedPoints``. Returns the importer's result with
    ``return_deformable_results=True`` entries (``path_soft_map``, ``path_cloth_map``, ...).
    """
    register_custom_attributes(builder)
    kwargs.setdefault("return_deformable_results", True)
    result = builder.add_usd(str(source) if isinstance(source, Path) else source, **kwargs)
    stage = _open_stage(source)
    ranges = {
        path: entry["particle"]
        for key in ("path_soft_map", "path_cloth_map")
        for path, entry in result.get(key, {}).items()
    }
    for path, (start, end) in ranges.items():
        fixed = fixed_points(stage.GetPrimAtPath(path), end - start)
        for i in fixed:
            builder.particle_mass[start + i] = 0.0
            builder.particle_flags[start + i] = int(builder.particle_flags[start + i]) & ~int(
                newton.ParticleFlags.ACTIVE
            )
    return result


def fixed_points(prim, point_count: int) -> np.ndarray:
    """The authored ``newton_vbd:fixedPoints`` of ``prim`` (empty if none).

    Raises:
        ValueError: an index outside ``0 .. point_count - 1``.
    """
    attr = prim.GetAttribute(FIXED_POINTS_ATTRIBUTE) if prim and prim.IsValid() else None
    if attr is None or not attr.HasAuthoredValue():
        return np.zeros(0, dtype=np.int64)
    indices = np.asarray(attr.Get(), dtype=np.int64).reshape(-1)
    bad = indices[(indices < 0) | (indices >= point_count)]
    if bad.size:
        raise ValueError(
            f"{prim.GetPath()}: {FIXED_POINTS_ATTRIBUTE} index {int(bad[0])} is outside the prim's {point_count} points"
        )
    return np.unique(indices)


def _open_stage(source):
    from pxr import Usd

    if isinstance(source, (str, Path)):
        return Usd.Stage.Open(str(source))
    return source
