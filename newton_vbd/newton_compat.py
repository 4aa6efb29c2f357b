"""Newton 1.8 ``SolverVBD`` keywords → :class:`~newton_vbd.VBDConfig` fields: the drop-in promise.

:data:`TABLE` holds every keyword of ``newton.solvers.SolverVBD.__init__`` exactly once, as one of

* :class:`Converts`: the keyword sets VBDConfig / RigidConfig fields through a converter that
  implements Newton's meaning of it (some keywords are read together, e.g. the self-contact
  distances; a converter shared by several keywords runs once);
* :class:`NoEffect`: it only tunes Newton's implementation (kernels, the AVBD
  multiplier schedule, buffer layouts newton_vbd does not have); accepted and ignored;
* :class:`Unsupported`: it asks for physics newton_vbd does not model; a value other than
  Newton's default raises ``ValueError`` naming the keyword, what it does in Newton and the
  alternative.

:func:`translate` applies the table; ``SolverVBD.__init__`` calls :func:`split` to separate
Newton's keywords from VBDConfig fields. Keywords that are omitted keep newton_vbd's own
settings (``config=``, the scene's ``newton_vbd:*`` attributes, or VBDConfig's defaults); in
particular ``friction_epsilon`` defaults to 1e-3 here and 1e-2 in Newton. A keyword passed as
``None`` reads Newton's scene attribute (``model.vbd.*``, declared by Newton's
``SolverVBD.register_custom_attributes``) where Newton's does, else keeps ours; an omitted one
reads it too where the scene authored another value than Newton's default
(:data:`SCENE_ATTRIBUTES`), over ``config=`` and the ``newton_vbd:*`` settings.

``collision_pipeline``, ``collision_frequency`` and ``collision_frequency_type`` also go to
:class:`newton.solvers.SolverBase`: with an owned pipeline the solver detects into its own
:attr:`contacts` on ``state_in`` before the prediction (``PRE_INIT``, Newton's default for the
rigid slot), and for the rigid slot's ``PRE_POST_INIT`` once more on the initial guess, for
``ITERATIONS`` with frequency k on the iterate before iterations k, 2k, … (1-based), as Newton's
SolverVBD does; the step then takes the new contacts, bodies and particles alike
(``SolverVBD._redetect``). ``NONE`` leaves :attr:`contacts` to the caller.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np
from newton.solvers import SolverBase

from ._newton_private import newton_solver_vbd
from .config import VBDConfig

NEWTON_SELF_CONTACT_DISTANCE = 0.2
"""Newton's default self-contact interaction distance and legacy detection query radius [m]."""

NEWTON_VERTEX_BUFFER, NEWTON_EDGE_BUFFER = 32, 64
"""Newton's default vertex–triangle pairs per vertex and edge–edge pairs per edge."""

NEWTON_BODY_PARTICLE_BUFFER = 256
"""Newton's default per-body soft-contact list capacity (``rigid_body_particle_contact_buffer_size``)."""

NEWTON_INITIALIZATION = "inertia_acceleration"
"""Newton's one initial guess, x⁽⁰⁾ = xᵗ + h vᵗ + h² a_ext for particles and bodies (its
``forward_step`` kernels). With fixed, unconverged sweeps on stiff contacts the guess shapes the
step's result: under ours' ``"adaptive"`` guess a 6 mg box on a pinned cloth sheet (Newton's
vbd_soft_rigid_mix_contact materials, 15 sweeps) is lifted 2 cm and jitters at 0.2–0.4 m/s,
under Newton's it rests 1 cm lower, as with Newton's solver (``benchmarks/soft_rigid_rest.py``)."""

CORNERS_PER_PAIR_SLOT = 6
"""``self_contact_corner_capacity`` per ``self_contact_capacity`` slot (96 / 16, VBDConfig's
defaults): a triangle-mesh vertex is a corner of about six triangles."""

_Slot, _Frequency = SolverBase.CollisionSlot, SolverBase.CollisionFrequencyType


# ---------------------------------------------------------------- kinds of entries


@dataclasses.dataclass(frozen=True)
class Converts:
    """The keyword sets VBDConfig fields through ``convert(given, model) -> overrides``, which reads
    all the Newton keywords given (a group shares one converter, run once)."""

    fields: str
    """The field it sets, for the keyword table of docs/newton.md ("" none: only checked)."""
    convert: Callable[[Mapping[str, Any], Any], dict[str, Any]] | None
    meaning: str
    """Newton's meaning, in our terms."""
    solver_base: bool = False
    """Also passed on to :class:`newton.solvers.SolverBase` (the collision schedule)."""


@dataclasses.dataclass(frozen=True)
class NoEffect:
    """Accepted and ignored: the keyword only tunes Newton's implementation."""

    reason: str


@dataclasses.dataclass(frozen=True)
class Unsupported:
    """Newton's default (``accepts(value)``) is accepted; anything else raises ``ValueError``."""

    does: str
    alternative: str
    accepts: Callable[[Any], bool]


# ---------------------------------------------------------------- converters


SCENE_ATTRIBUTES = {
    "iterations": ("max_solver_iterations", -1, "newton:maxSolverIterations"),
    "rigid_contact_history": ("rigid_contact_history", False, "newton:vbd:rigid:contactHistory"),
    "rigid_joint_linear_ke": ("rigid_joint_linear_ke", 1.0e5, "newton:vbd:rigid:jointLinearStiffness"),
    "rigid_joint_angular_ke": ("rigid_joint_angular_ke", 1.0e5, "newton:vbd:rigid:jointAngularStiffness"),
    "rigid_joint_linear_kd": ("rigid_joint_linear_kd", 0.0, "newton:vbd:rigid:jointLinearDamping"),
    "rigid_joint_angular_kd": ("rigid_joint_angular_kd", 0.0, "newton:vbd:rigid:jointAngularDamping"),
}
"""Keyword → (``model.vbd`` attribute, Newton's registered default, USD attribute) of the keywords
whose ``None`` (Newton's default) reads the scene. An omitted keyword reads it too where the scene
holds another value than that default (authored): Newton's scene wins over newton_vbd's defaults."""


def _scene_value(model, name: str):
    """Newton's scene attribute ``model.vbd.<name>`` (first world), or None when not declared."""
    attribute = getattr(getattr(model, "vbd", None), name, None)
    return None if attribute is None else attribute.numpy()[0].item()


def _scene_keywords(model, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """``kwargs`` plus ``None`` for each omitted scene keyword whose scene value is authored.

    Raises ``ValueError`` naming the USD attribute for a negative or non-finite scene joint stiffness
    or damping that no keyword overrides, as Newton's SolverVBD does.
    """
    out = dict(kwargs)
    for keyword, (name, default, usd_name) in SCENE_ATTRIBUTES.items():
        value = _scene_value(model, name)
        if value is None or out.get(keyword) is not None:
            continue
        if keyword.startswith("rigid_joint_") and not (math.isfinite(value) and value >= 0.0):
            raise ValueError(
                f"Scene-authored {usd_name} (model.vbd.{name}) must be finite and >= 0, got {value}; "
                f"fix the scene value or pass {keyword}= explicitly"
            )
        if keyword not in out and value != default:
            out[keyword] = None
    return out


def _iterations(given, model) -> dict:
    value = given["iterations"]
    if value is None:
        value = _scene_value(model, "max_solver_iterations")
        if value is None or value == -1:
            return {}
        if value <= 0:
            raise ValueError(
                f"Scene-authored newton:maxSolverIterations must be positive or -1 (use the default), got {value}; "
                "fix the scene value or pass iterations= explicitly"
            )
    return {"iterations": int(value)}


def _friction_epsilon(given, model) -> dict:
    # Same meaning in both: a slip speed [m/s]; the displacement threshold is ε·h.
    return {"friction_epsilon": given["friction_epsilon"]}


def _self_contact(given, model) -> dict:
    """Newton's self-contact switch, distances, buffers and detection schedule, read together."""
    enable = given.get("particle_enable_self_contact")
    radius = given.get("particle_self_contact_radius")
    margin = given.get("particle_self_contact_margin")
    gap = given.get("particle_self_contact_gap")
    out = {}
    if enable is not None:
        out["self_contact"] = bool(enable)
    enabled = bool(out.get("self_contact", False)) and model.particle_count > 0
    if {
        "particle_enable_self_contact",
        "particle_self_contact_radius",
        "particle_self_contact_margin",
        "particle_self_contact_gap",
    } & given.keys():
        out["self_contact_radius"], out["self_contact_margin"] = _self_contact_distances(radius, margin, gap, enabled)
    vertex = given.get("particle_vertex_contact_buffer_size")
    edge = given.get("particle_edge_contact_buffer_size")
    if vertex is not None or edge is not None:
        # One capacity holds both lists here: the larger of Newton's two.
        capacity = max(NEWTON_VERTEX_BUFFER if vertex is None else vertex, NEWTON_EDGE_BUFFER if edge is None else edge)
        out["self_contact_capacity"] = int(capacity)
        out["self_contact_corner_capacity"] = int(CORNERS_PER_PAIR_SLOT * capacity)
    interval = _self_contact_interval(given, enabled)
    if interval is not None:
        out["collision_interval"] = interval
    if enabled:  # Newton's self-contact is penetration-free: its DAT bound (γ: dat_relaxation) comes with it,
        out["self_contact_dat"] = True  # and its contact Hessian blocks are w_c² k nnᵀ (no Jacobi row sum)
        out["self_contact_jacobi_hessian"] = False
    return out


def _self_contact_distances(radius, margin, gap, enabled: bool) -> tuple[float, float]:
    """(interaction distance, detection query radius) [m] as Newton 1.8 resolves them.

    margin + gap (the current convention): margin is the interaction distance, margin + gap the
    query radius. The deprecated radius, or a margin without gap, selects the legacy meaning:
    radius (default 0.2) the interaction distance and margin the query radius.
    """
    default = NEWTON_SELF_CONTACT_DISTANCE
    if radius is not None:
        if gap is not None:
            raise ValueError(
                "particle_self_contact_gap cannot be combined with the deprecated particle_self_contact_radius; "
                "migrate to margin + gap"
            )
        query = default if margin is None else margin
        if query < radius:
            raise ValueError(
                f"particle_self_contact_margin ({query}) is smaller than particle_self_contact_radius ({radius}); "
                "this would miss contacts (make the margin 1.5-2 times the radius)"
            )
        return float(radius), float(query)
    if margin is not None and gap is None:
        if margin < default and enabled:
            raise ValueError(
                f"particle_self_contact_margin ({margin}) without particle_self_contact_gap keeps its legacy meaning, "
                f"the query radius, and is smaller than the legacy interaction distance {default}; pass "
                "particle_self_contact_gap to use the margin as the interaction distance"
            )
        return default, max(float(margin), default)
    interaction = default if margin is None else float(margin)
    gap = 0.0 if gap is None else float(gap)
    if gap < 0.0:
        raise ValueError(f"particle_self_contact_gap must be >= 0, got {gap}")
    return interaction, interaction + gap


def _self_contact_interval(given, enabled: bool) -> int | None:
    """VBDConfig.collision_interval for Newton's self-contact schedule, or None to keep ours.

    Our step-start detection is swept over xᵗ → x⁽⁰⁾, so it covers Newton's PRE_INIT and
    PRE_POST_INIT at once (interval 0). ITERATIONS with frequency k: Newton re-detects after
    k − 1, 2k − 1, … iterations (before iteration i when (i + 1) % k == 0), newton_vbd after
    k, 2k, …; identical for k = 1, one iteration later for k > 1 (our step-start detection
    already sees x⁽⁰⁾).
    """
    slot = _Slot.SOFT_SELF_CONTACT
    types = given.get("collision_frequency_type") or {}
    kind = _Frequency(types.get(slot, _Frequency.AUTO))
    legacy = given.get("particle_collision_detection_interval")
    if legacy is not None and kind != _Frequency.AUTO:
        raise ValueError(
            "set either the deprecated particle_collision_detection_interval or the self-contact slot of "
            "collision_frequency_type, not both"
        )
    if kind == _Frequency.NONE:
        if enabled:
            raise ValueError(
                "collision_frequency_type[SOFT_SELF_CONTACT] = NONE with particle_enable_self_contact=True: Newton's "
                "SolverVBD raises at step(); newton_vbd detects self-contact itself, pick PRE_INIT, PRE_POST_INIT "
                "or ITERATIONS"
            )
        return None
    if kind == _Frequency.ITERATIONS:
        return int((given.get("collision_frequency") or {}).get(slot, 1))
    if kind in (_Frequency.PRE_INIT, _Frequency.PRE_POST_INIT):
        return 0
    if legacy is not None:
        return int(legacy) if legacy >= 1 else 0
    if "particle_enable_self_contact" in given:
        return 0  # AUTO is PRE_POST_INIT in Newton: detection at the step start only
    return None


def _joint_stiffness(newton_name: str, ours: str):
    def convert(given, model) -> dict:
        value = given[newton_name]
        if value is None:
            value = _scene_value(model, newton_name)
            if value is None:
                return {}
        return {"rigid": {ours: float(value)}}

    return convert


def _joint_damping(newton_name: str, ours: str):
    """Newton's structural joint damping [N·s/m or N·m·s/rad]: ``None`` reads the scene (checked by
    :func:`_scene_keywords`); an explicit negative value is clamped to 0 and a non-finite one raises,
    as in Newton's SolverVBD."""

    def convert(given, model) -> dict:
        value = given[newton_name]
        if value is None:
            value = _scene_value(model, newton_name)
            if value is None:
                return {}
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{newton_name} must be finite (a negative value is clamped to 0), got {value}")
        return {"rigid": {ours: max(0.0, value)}}

    return convert


def _contact_history(given, model) -> dict:
    """Newton's warm-start switch, resolved as Newton resolves it (reported as
    ``SolverVBD.rigid_contact_history``; it changes nothing here).

    A scene value is ignored without bodies VBD integrates; with an owned pipeline whose contact
    matching is disabled, history raises as in Newton, so a scene fails alike with both solvers.
    """
    value = given["rigid_contact_history"]
    scene = value is None
    value = bool(_scene_value(model, "rigid_contact_history") if scene else value)
    integrates = getattr(model, "body_count", 0) > 0 and not given.get("integrate_with_external_rigid_solver")
    if scene and not integrates:
        value = False
    pipeline = given.get("collision_pipeline")
    if value and pipeline is not None and getattr(pipeline, "contact_matching", None) == "disabled":
        where = " (from the scene: model.vbd.rigid_contact_history, newton:vbd:rigid:contactHistory)" if scene else ""
        raise ValueError(
            f"rigid_contact_history=True{where} with an owned pipeline: Newton's SolverVBD requires contact "
            "matching for its warm start; construct the pipeline with contact_matching='latest' (or 'sticky'), "
            "or pass rigid_contact_history=False (newton_vbd keeps no contact history)"
        )
    return {"newton": {"rigid_contact_history": value}}


def _dat_relaxation(given, model) -> dict:
    """γ of rigid-soft DAT; the deprecated particle-only name overrides it, as in Newton."""
    value = given.get("particle_conservative_bound_relaxation")
    if value is None:
        value = given.get("dat_conservative_bound_relaxation")
    if value is None:
        return {}
    if not (0.0 < value < 1.0):
        raise ValueError(f"dat_conservative_bound_relaxation must be in (0, 1), got {value}")
    return {"dat_relaxation": float(value)}


_FILTER_FIELDS = {
    "particle_external_vertex_contact_filtering_map": "self_contact_exclude_vertex_triangle",
    "particle_external_edge_contact_filtering_map": "self_contact_exclude_edge_edge",
}


def _filtering_map(given, name: str) -> dict:
    """Newton's {index: indices} exclusion map as VBDConfig's sorted (index, index) pairs."""
    value = given.get(name)
    if not value:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must map an index to the indices it is not paired with, got {_short_repr(value)}")
    try:
        pairs = sorted({(int(i), int(j)) for i, others in value.items() for j in others})
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: {error}; it maps an index to an iterable of indices") from None
    return {_FILTER_FIELDS[name]: tuple(pairs)}


def _is(*values):
    return lambda value: any(value is v or value == v for v in values)


def _empty(value) -> bool:
    return not value


# ---------------------------------------------------------------- the table

_DAT_RELAXATION = (
    "γ of DAT, rigid-soft (rigid_soft_enable_dat) and self-contact (with particle_enable_self_contact: "
    "self_contact_dat); must be in (0, 1)"
)
_AVBD = "the AVBD multiplier / penalty schedule; newton_vbd's joints and contacts are fixed-stiffness potentials"
_FILTER = (
    "candidate filtering; newton_vbd skips topological neighbours (1-ring) closer than the detection "
    "distance in the rest shape, see newton_vbd.self_contact"
)
_RIGID_BUFFERS = (
    "per-body contact list capacity; newton_vbd sizes body contacts from model.rigid_contact_max "
    "and keeps no per-body lists"
)

TABLE: dict[str, Converts | NoEffect | Unsupported] = {
    # ---- common
    "iterations": Converts(
        "iterations", _iterations, "sweeps per step; None: the scene's newton:maxSolverIterations, else ours"
    ),
    "friction_epsilon": Converts("friction_epsilon", _friction_epsilon, "same meaning (slip speed [m/s])"),
    "dat_conservative_bound_relaxation": Converts("dat_relaxation", _dat_relaxation, _DAT_RELAXATION),
    "integrate_with_external_rigid_solver": Converts(
        "external_rigid_bodies",
        lambda given, model: {"external_rigid_bodies": bool(given["integrate_with_external_rigid_solver"])},
        "bodies integrated by another solver; particles meet them as colliders moving state_in → state_out",
    ),
    # ---- particles: self-contact (one converter reads the whole group)
    "particle_enable_self_contact": Converts(
        "self_contact", _self_contact, "switch; also Newton's default distances (0.2 m), schedule and DAT bound"
    ),
    "particle_self_contact_radius": Converts(
        "self_contact_radius", _self_contact, "legacy: interaction distance (margin is then the query radius)"
    ),
    "particle_self_contact_margin": Converts(
        "self_contact_radius", _self_contact, "interaction distance; without gap, legacy query radius"
    ),
    "particle_self_contact_gap": Converts(
        "self_contact_margin", _self_contact, "self_contact_margin = margin + gap (detection reach)"
    ),
    "particle_conservative_bound_relaxation": Converts(
        "dat_relaxation", _dat_relaxation, "deprecated: overrides dat_conservative_bound_relaxation"
    ),
    "particle_vertex_contact_buffer_size": Converts(
        "self_contact_capacity", _self_contact, "max(vertex, edge) buffer; corner capacity 6x"
    ),
    "particle_edge_contact_buffer_size": Converts(
        "self_contact_capacity", _self_contact, "max(vertex, edge) buffer; corner capacity 6x"
    ),
    "particle_collision_detection_interval": Converts(
        "collision_interval", _self_contact, "< 1: 0 (step start only); k >= 1: k"
    ),
    "particle_edge_parallel_epsilon": NoEffect("near-parallel edge test of Newton's edge-edge kernel"),
    "particle_enable_tile_solve": NoEffect("Warp tile kernels of Newton's elasticity solve"),
    "particle_topological_contact_filter_threshold": NoEffect(_FILTER),
    "particle_rest_shape_contact_exclusion_radius": NoEffect(_FILTER),
    "particle_external_vertex_contact_filtering_map": Converts(
        "self_contact_exclude_vertex_triangle",
        lambda given, model: _filtering_map(given, "particle_external_vertex_contact_filtering_map"),
        "vertex → model triangles never paired with it by self-contact",
    ),
    "particle_external_edge_contact_filtering_map": Converts(
        "self_contact_exclude_edge_edge",
        lambda given, model: _filtering_map(given, "particle_external_edge_contact_filtering_map"),
        "edge → model edges never paired with it by self-contact",
    ),
    # ---- rigid bodies: formulation
    "rigid_compliant_alm": Unsupported(
        "selects, when False, the deprecated legacy AVBD path with hard (augmented-Lagrangian) joints and contacts",
        "keep the default True: newton_vbd's joints and contacts are finite-stiffness potentials, as Newton's "
        "compliant path",
        _is(True),
    ),
    "rigid_avbd_alpha": NoEffect(_AVBD),
    "rigid_avbd_joint_alpha": NoEffect(_AVBD),
    "rigid_avbd_contact_alpha": NoEffect(_AVBD),
    "rigid_avbd_beta": NoEffect(_AVBD),
    "rigid_avbd_linear_beta": NoEffect(_AVBD),
    "rigid_avbd_angular_beta": NoEffect(_AVBD),
    "rigid_avbd_gamma": NoEffect(_AVBD),
    # ---- rigid bodies: contacts
    "rigid_contact_hard": NoEffect(_AVBD),
    "rigid_contact_history": Converts(
        "no effect",
        _contact_history,
        "warm start of Newton's contact multipliers across steps; resolved (scene too) and checked against "
        "the owned pipeline's contact matching as in Newton, reported as solver.rigid_contact_history",
    ),
    "rigid_contact_k_start": NoEffect(_AVBD),
    "rigid_body_contact_buffer_size": NoEffect(_RIGID_BUFFERS),
    "rigid_body_particle_contact_buffer_size": NoEffect(
        "per-body soft-contact list capacity; newton_vbd keeps no per-body lists (every contact acts): it only "
        "sets when body_particle_contact_overflow_max reports Newton's overflow"
    ),
    "rigid_soft_contact_use_log_barrier": Unsupported(
        "makes, when True, body-particle normal contact a C2 log barrier instead of a quadratic penalty",
        "keep False (newton_vbd's particle-shape contact is a quadratic penalty with stiffness soft_contact_ke)",
        _is(False),
    ),
    # ---- rigid bodies: joints
    "rigid_joint_linear_ke": Converts(
        "rigid.joint_linear_stiffness",
        _joint_stiffness("rigid_joint_linear_ke", "joint_linear_stiffness"),
        "same meaning [N/m]; None: scene, else ours",
    ),
    "rigid_joint_angular_ke": Converts(
        "rigid.joint_angular_stiffness",
        _joint_stiffness("rigid_joint_angular_ke", "joint_angular_stiffness"),
        "same meaning [N·m/rad]; None: scene, else ours",
    ),
    "rigid_joint_linear_k_start": NoEffect(_AVBD),
    "rigid_joint_angular_k_start": NoEffect(_AVBD),
    "rigid_joint_linear_kd": Converts(
        "rigid.joint_linear_damping",
        _joint_damping("rigid_joint_linear_kd", "joint_linear_damping"),
        "same meaning [N·s/m]: implicit Euler's damper on the locked linear residual (not DISTANCE, ROD); "
        "< 0 clamped to 0; None: scene, else ours (0)",
    ),
    "rigid_joint_angular_kd": Converts(
        "rigid.joint_angular_damping",
        _joint_damping("rigid_joint_angular_kd", "joint_angular_damping"),
        "same meaning [N·m·s/rad], on the locked angular residual; < 0 clamped to 0; None: scene, else ours (0)",
    ),
    # ---- tendons (check_scene rejects models with tendons)
    "tendon_max_sweeps": NoEffect("Newton's capstan relaxation; newton_vbd does not model tendons"),
    "tendon_settle_tol": NoEffect("Newton's capstan relaxation; newton_vbd does not model tendons"),
    "tendon_activation_tol": NoEffect("Newton's capstan relaxation; newton_vbd does not model tendons"),
    # ---- rigid-soft DAT
    "rigid_soft_enable_dat": Converts(
        "rigid_soft_dat",
        lambda given, model: {"rigid_soft_dat": bool(given["rigid_soft_enable_dat"])},
        "Divide and Truncate: particle and body motion truncated against per-contact division planes "
        "(newton_vbd.dat); needs an owned collision_pipeline",
    ),
    "rigid_soft_dat_use_interval_arithmetic": Converts(
        "dat_certify_rigid",
        lambda given, model: {"dat_certify_rigid": bool(given["rigid_soft_dat_use_interval_arithmetic"])},
        "True: each body's truncated arc certified as a whole, not only at its samples (Newton: interval "
        "arithmetic; ours: a rate bound and conservative advancement, newton_vbd.dat)",
    ),
    # ---- kernels
    "deterministic": NoEffect("Warp module options of Newton's atomic-emitting kernels"),
    "enable_fast_math": NoEffect("Warp fast_math of Newton's kernels"),
    # ---- collision schedule (also SolverBase's)
    "collision_pipeline": Converts(
        "SolverBase", None, "solver-owned pipeline, run per collision_frequency_type[RIGID]", solver_base=True
    ),
    "collision_frequency": Converts(
        "collision_interval",
        _self_contact,
        "SOFT_SELF_CONTACT: interval of ITERATIONS; RIGID: k of ITERATIONS",
        solver_base=True,
    ),
    "collision_frequency_type": Converts(
        "collision_interval",
        _self_contact,
        "SOFT: PRE_INIT/PRE_POST_INIT 0, ITERATIONS k; RIGID: as Newton's (pipeline re-run after the "
        "initial guess / before every k-th iteration)",
        solver_base=True,
    ),
}
"""Every keyword of Newton 1.8's ``SolverVBD.__init__`` (bar ``model``), once."""


# ---------------------------------------------------------------- deprecations

LEGACY_AVBD_CONTROLS = (
    "rigid_avbd_beta",
    "rigid_avbd_linear_beta",
    "rigid_avbd_angular_beta",
    "rigid_contact_hard",
    "rigid_contact_k_start",
    "rigid_joint_linear_k_start",
    "rigid_joint_angular_k_start",
)
"""Newton 1.6's deprecated penalty-ramp / hard-contact keywords: any value but None warns."""

DEPRECATED = {
    "particle_self_contact_radius": (
        "particle_self_contact_radius is deprecated; use particle_self_contact_margin (interaction distance) and "
        "particle_self_contact_gap (extra detection reach, query radius = margin + gap) instead. With radius set, "
        "particle_self_contact_margin keeps its legacy meaning (detection query radius)."
    ),
    "particle_self_contact_margin": (
        "particle_self_contact_margin without particle_self_contact_gap retains its deprecated meaning as the "
        "detection query radius; pass particle_self_contact_gap explicitly to use particle_self_contact_margin as "
        "the interaction distance."
    ),
    "particle_collision_detection_interval": (
        "particle_collision_detection_interval is deprecated; use the self-contact slot of collision_frequency / "
        "collision_frequency_type instead (PRE_INIT ~ interval < 0, PRE_POST_INIT ~ interval == 0, "
        "ITERATIONS ~ interval >= 1)."
    ),
    "particle_conservative_bound_relaxation": (
        "particle_conservative_bound_relaxation is deprecated and overrides dat_conservative_bound_relaxation; "
        "pass only dat_conservative_bound_relaxation."
    ),
    "joint_is_hard": (
        "model.vbd.joint_is_hard (per-slot joint hard/soft mode) is deprecated as of Newton 1.6 and will be removed "
        "with the legacy path; it has no effect in newton_vbd (nor under Newton's compliant ALM)."
    ),
    "set_joint_constraint_mode": (
        "SolverVBD.set_joint_constraint_mode (per-slot joint hard/soft mode) is deprecated as of Newton 1.6 and "
        "will be removed with the legacy path; it has no effect in newton_vbd (nor under Newton's compliant ALM)."
    ),
}
"""The NewtonDeprecationWarning text of each deprecated Newton keyword, scene attribute and method: Newton's
own wording (tests match it), plus what newton_vbd does with it."""


def deprecations(model, given: Mapping[str, Any]) -> list[str]:
    """The ``NewtonDeprecationWarning`` messages Newton's SolverVBD emits for keywords ``given`` on ``model``,
    in its order. ``SolverVBD.__init__`` warns them once everything is validated, as Newton's does (a warning
    raised as an error must not hide a ``ValueError``).

    Raises ``ValueError`` for ``model.vbd.joint_is_hard`` values other than 0 and 1, as Newton's does.
    """
    messages = []
    if given.get("particle_self_contact_radius") is not None:
        messages.append(DEPRECATED["particle_self_contact_radius"])
    elif given.get("particle_self_contact_margin") is not None and given.get("particle_self_contact_gap") is None:
        messages.append(DEPRECATED["particle_self_contact_margin"])
    for name in ("particle_collision_detection_interval", "particle_conservative_bound_relaxation"):
        if given.get(name) is not None:
            messages.append(DEPRECATED[name])
    is_hard = getattr(getattr(model, "vbd", None), "joint_is_hard", None)
    if (
        is_hard is not None
        and model.joint_count
        and model.body_count
        and not given.get("integrate_with_external_rigid_solver")
    ):
        values = is_hard.numpy()
        if not ((values == 0) | (values == 1)).all():
            raise ValueError("model.vbd.joint_is_hard values must be 0 (soft) or 1 (hard)")
        if (values == 0).any():  # an authored soft slot: all-hard is Newton's untouched default
            messages.append(DEPRECATED["joint_is_hard"])
    # (rigid_compliant_alm=False, which Newton lists first here, raises in translate(): Unsupported.)
    legacy = [name for name in LEGACY_AVBD_CONTROLS if given.get(name) is not None]
    if legacy:
        messages.append(
            f"VBD options {', '.join(legacy)} are deprecated as of Newton 1.6 and will be removed in a future "
            "release. Omit these options and author fixed finite material stiffness (newton_vbd ignores them: its "
            "joints and contacts are fixed-stiffness potentials)."
        )
    return messages


# ---------------------------------------------------------------- applying it


class Translation(NamedTuple):
    overrides: dict[str, Any]
    """VBDConfig overrides; ``rigid`` as a dict of RigidConfig overrides."""
    solver_base: dict[str, Any]
    """Keyword arguments of :class:`newton.solvers.SolverBase` (``collision_pipeline`` …)."""
    newton: dict[str, Any] = {}
    """Resolved values of keywords with no effect that the solver reports under Newton's names."""


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a filtering map's repr runs to megabytes)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 3]}... ({type(value).__name__}, {len(text)} characters)"


def translate(model, kwargs: Mapping[str, Any]) -> Translation:
    """VBDConfig overrides and SolverBase arguments for Newton ``SolverVBD`` keywords ``kwargs``.

    Raises ``ValueError`` for a keyword not in :data:`TABLE`, an :class:`Unsupported` value, or
    a value Newton's SolverVBD would reject.
    """
    unknown = sorted(set(kwargs) - set(TABLE))
    if unknown:
        raise ValueError(f"{unknown} are not keywords of Newton's SolverVBD")
    overrides: dict[str, Any] = {}
    converters = []
    for name, value in kwargs.items():
        entry = TABLE[name]
        if isinstance(entry, Unsupported) and not entry.accepts(value):
            raise ValueError(
                f"newton_vbd.SolverVBD does not model {name}={_short_repr(value)}: in Newton's SolverVBD it "
                f"{entry.does}. "
                f"Instead: {entry.alternative}"
            )
        if isinstance(entry, Converts) and entry.convert is not None and entry.convert not in converters:
            converters.append(entry.convert)
    newton: dict[str, Any] = {}
    for convert in converters:
        for field, value in convert(kwargs, model).items():
            if field in ("rigid", "newton"):
                (newton if field == "newton" else overrides.setdefault("rigid", {})).update(value)
            else:
                overrides[field] = value
    solver_base = {name: kwargs[name] for name in kwargs if getattr(TABLE[name], "solver_base", False)}
    return Translation(overrides, solver_base, newton)


def split(model, kwargs: Mapping[str, Any], config_given: bool = False) -> Translation:
    """Separate Newton ``SolverVBD`` keywords from VBDConfig fields in ``kwargs`` and merge them.

    Returns the VBDConfig overrides (ours as given, Newton's translated) and the SolverBase
    arguments. A field set both by one of ours and by a Newton keyword raises ``ValueError``.
    Newton's authored scene values (``model.vbd.*``) stand in for omitted keywords only where
    nothing explicit says otherwise: not with ``config_given`` (an explicit ``config=``), and a
    field of ours given directly wins over a scene value. Without ``config_given`` and without
    ``initialization``, a keyword of Newton's SolverVBD that is no VBDConfig field and no
    SolverBase argument (the drop-in's use: ``particle_enable_self_contact``,
    ``rigid_body_particle_contact_buffer_size`` …) also selects Newton's initial guess,
    :data:`NEWTON_INITIALIZATION`; shared names alone (``iterations``, ``collision_pipeline``)
    keep ours.
    """
    given = {k: v for k, v in kwargs.items() if k in TABLE}
    ours = {k: v for k, v in kwargs.items() if k not in TABLE}
    translated = translate(model, given if config_given else _scene_keywords(model, given))
    newtons_own = {k for k in given if k not in _CONFIG_FIELDS and not getattr(TABLE[k], "solver_base", False)}
    if not config_given and "initialization" not in ours and newtons_own:
        # Built in Newton's SolverVBD vocabulary (a keyword neither VBDConfig nor SolverBase shares):
        # Newton's initial guess.
        translated.overrides.setdefault("initialization", NEWTON_INITIALIZATION)
    explicit = translate(model, given).overrides if len(given) else {}
    both = sorted(set(ours) & set(explicit))
    if both:
        raise ValueError(
            f"VBDConfig field(s) {both} are set both directly and through Newton SolverVBD keywords "
            f"{sorted(given)}; pass one or the other"
        )
    return Translation({**translated.overrides, **ours}, translated.solver_base, translated.newton)


def body_particle_list_capacity(model, kwargs: Mapping[str, Any]) -> int:
    """Newton's per-body soft-contact list length, as its SolverVBD sizes it: the keyword
    ``rigid_body_particle_contact_buffer_size`` (default 256), 0 without shapes or particles.
    ``body_particle_contact_overflow_max`` reports counts beyond it; newton_vbd drops none."""
    if not (model.shape_count and model.particle_count):
        return 0
    return int(kwargs.get("rigid_body_particle_contact_buffer_size", NEWTON_BODY_PARTICLE_BUFFER))


_CONFIG_FIELDS = frozenset(f.name for f in dataclasses.fields(VBDConfig))
"""VBDConfig's field names: keywords ours shares with Newton's (``iterations``) are among them."""


def register_newton_attributes(builder) -> None:
    """Declare Newton's ``vbd:*`` custom attributes (Newton's ``SolverVBD.register_custom_attributes``), once."""
    namespace = getattr(builder, "custom_attributes", {}) or {}
    if any(str(key).startswith("vbd:") for key in namespace):
        return
    newton_solver_vbd().register_custom_attributes(builder)  # Newton's, also while ours is swapped in


NEWTON_ATTRIBUTES = {
    "max_solver_iterations": "read: iterations=None takes it (newton:maxSolverIterations)",
    "rigid_joint_linear_ke": "read: rigid_joint_linear_ke=None takes it",
    "rigid_joint_angular_ke": "read: rigid_joint_angular_ke=None takes it",
    "rigid_joint_linear_kd": "read: rigid_joint_linear_kd=None takes it",
    "rigid_joint_angular_kd": "read: rigid_joint_angular_kd=None takes it",
    "rigid_contact_history": "no effect, like the keyword (reported as SolverVBD.rigid_contact_history)",
    "joint_is_hard": "no effect: every joint carries augmented-Lagrangian multipliers (RigidConfig)",
    "dahl_eps_max": "read: Dahl friction of ROD joints, σ_max = ε_max × the bend/twist stiffness",
    "dahl_tau": "read: Dahl friction of ROD joints, its strain scale τ [rad] (both > 0: on)",
}
"""Newton's ``model.vbd.*`` attributes and what newton_vbd does with each."""


def check_materials(model, external_rigid_bodies: bool) -> None:
    """Raise ``ValueError`` naming ``model.shape_material_{ke,kd,mu}`` or ``model.joint_{target,limit}_{ke,kd}``
    when a material the step reads (particle contacts; contacts, drives and limits of the bodies
    newton_vbd integrates) is negative or not finite, as Newton's SolverVBD does."""
    names = ()
    if getattr(model, "shape_count", 0) and (model.particle_count or (model.body_count and not external_rigid_bodies)):
        names += ("shape_material_ke", "shape_material_kd", "shape_material_mu")
    if getattr(model, "joint_count", 0) and model.body_count and not external_rigid_bodies:
        names += ("joint_target_ke", "joint_target_kd", "joint_limit_ke", "joint_limit_kd")
    for name in names:
        values = getattr(model, name).numpy()
        if not values.size:
            continue
        if not np.all(np.isfinite(values)) or np.any(values < 0.0):
            bad = int(np.flatnonzero(~(np.isfinite(values) & (values >= 0.0)))[0])
            raise ValueError(
                f"model.{name}[{bad}] = {values[bad]}: contact, drive and limit coefficients must be finite "
                f"and >= 0; fix the {'shape' if name.startswith('shape') else 'joint DOF'}'s {name.rsplit('_', 1)[1]}"
            )


def check_scene(model, external_rigid_bodies: bool = False) -> None:
    """Raise ``ValueError`` for model content Newton's SolverVBD simulates and newton_vbd does not: the
    deprecated sparse mimic constraints (joint-owned mimics are modeled: :mod:`newton_vbd.rigid.mimic`),
    tendons and muscles; and, as Newton's does, for particle–body attachments whose bodies another solver integrates."""
    if getattr(model, "attachment_particle_body_count", 0) and external_rigid_bodies:
        raise ValueError(
            f"model.attachment_particle_body_count = {model.attachment_particle_body_count}: particle–body "
            "attachments need newton_vbd.SolverVBD to integrate both endpoints, and another solver integrates the "
            "bodies (integrate_with_external_rigid_solver=True / VBDConfig.external_rigid_bodies); drop that "
            "option, or couple the two solvers with newton.solvers.experimental.coupled.SolverCoupledADMM"
        )
    for name in ("tendon_count", "muscle_count"):
        if getattr(model, name, 0):
            raise ValueError(
                f"model.{name} = {getattr(model, name)}: newton_vbd.SolverVBD does not model tendons or muscles "
                "(they would be ignored); remove them or use newton.solvers.SolverVBD"
            )
    if getattr(model, "constraint_mimic_count", 0):
        raise ValueError(
            f"model.constraint_mimic_count = {model.constraint_mimic_count}: newton_vbd.SolverVBD does not model "
            "mimic constraints (a joint following another); remove them or use newton.solvers.SolverVBD"
        )


NEWTON_MAX_VELOCITY = 1.0e5
"""``Model.particle_max_velocity``'s default [m/s]: no clamp in practice."""


def warn_unmodelled(model) -> None:
    """Warn, naming the field, for model terms other Newton solvers simulate and newton_vbd ignores:
    triangle and tet activations (SolverSemiImplicit's area and volume targets), the particle speed
    clamp (``particle_max_velocity``: SolverSemiImplicit and SolverXPBD clamp, ours does not) and a
    soft-contact restitution (SolverXPBD's; our contacts are penalties with damping). Host reads, once."""
    import warnings  # noqa: PLC0415

    ignored = []
    for name, count in (("tri_activations", "tri_count"), ("tet_activations", "tet_count")):
        values = getattr(model, name, None)
        if getattr(model, count, 0) and values is not None and np.any(values.numpy() != 0.0):
            ignored.append(f"model.{name} (nonzero: newton_vbd.SolverVBD has no activated rest shapes)")
    if model.particle_count and getattr(model, "particle_max_velocity", NEWTON_MAX_VELOCITY) < NEWTON_MAX_VELOCITY:
        ignored.append(f"model.particle_max_velocity = {model.particle_max_velocity:g} (newton_vbd clamps no velocity)")
    if model.particle_count and getattr(model, "soft_contact_restitution", 0.0) != 0.0:
        ignored.append(
            f"model.soft_contact_restitution = {model.soft_contact_restitution:g} (newton_vbd's particle contacts are "
            "penalties with damping shape_material_kd; the bounce is what the implicit step keeps of them)"
        )
    for what in ignored:
        warnings.warn(f"newton_vbd.SolverVBD ignores {what}", UserWarning, stacklevel=3)


def markdown_table() -> str:
    """The keyword table of docs/newton.md ("Newton's keywords"): Newton keyword → ours."""
    rows = ["| Newton `SolverVBD` keyword | newton_vbd | meaning |", "|---|---|---|"]
    for name, entry in TABLE.items():
        if isinstance(entry, Converts):
            ours = {"SolverBase": "`SolverBase`", "": "Newton's default only", "no effect": "no effect"}.get(
                entry.fields, f"`{entry.fields}`"
            )
            rows.append(f"| `{name}` | {ours} | {entry.meaning} |")
        elif isinstance(entry, NoEffect):
            rows.append(f"| `{name}` | no effect | {entry.reason} |")
        else:
            rows.append(f"| `{name}` | Newton's default only | otherwise ValueError: {entry.does} |")
    return "\n".join(rows)
