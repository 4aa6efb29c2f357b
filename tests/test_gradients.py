"""Gradients through ``SolverVBD.step`` (issue 21) against the float64 finite-difference oracle
(:mod:`newton_vbd.reference.sensitivity`): four small scenes, each parameter family they have,
and the check that dropping any one term's adjoint fails it.

The device gradient comes from Newton's differentiable-rollout pattern (``wp.Tape`` around the
steps and a loss kernel, ``tape.backward``); the oracle differentiates the float64 reference
rollout of the same scene, with each step's contacts held as the device forward detected them.
The loss is L = Σ_i a_i·x_K,i + b_i·v_K,i with fixed Gaussian weights, so every particle's final
position and velocity carry adjoint.

Error measure, per family: the norm-wise relative error ‖g − g_FD‖ / ‖g_FD‖. Families of at most
FULL_FD_MAX components are differenced component by component; larger ones along DIRECTIONS
Gaussian directions w_j (each component scaled by its column's magnitude, so materials of
different units weigh alike), ‖(g·w_j − FD_j)_j‖ / ‖(FD_j)_j‖: the same error in expectation
(E (e·w)² = Σ e_i² s_i²), at 2·DIRECTIONS rollouts instead of 2·n. Measured numbers print with
``pytest -s``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps.scenes import add_soft_cube
from newton_vbd.reference.sensitivity import Rollout

G = 9.81
ITERATIONS = 200  # forward sweeps: x* within 1e-7 m of the float64 reference in every scene (measured)
ADJOINT_TOLERANCE = 1.0e-7  # relative residual of the adjoint solve
GRADIENT_RTOL = 1.0e-3  # issue 21's bound on the relative error of a gradient
DROP_MIN_ERROR = 1.0e-2  # a dropped term's adjoint must move some family's gradient by more than this
HALVING_RTOL = 1.0e-5  # the oracle's FD changes by less than this when its step is halved
DIRECTIONS = 4  # Gaussian directions per large family (see the module docstring)
FULL_FD_MAX = 6  # families with at most this many components are differenced component by component
FLOAT32_FD_RTOL = 2.0e-2  # a float32 FD of the device forward (the friction check) is this noisy

CONTACT_MARGIN = 1.0e-5  # [m] every contact's |d| at x*: 10× the moves of x* the FD steps cause
RADIUS = 0.005  # [m] particle radius: the contact distance
CONTACT_KE = 1.0e4  # [N/m] both sides: k_c = 1e4
CONTACT_MU = 0.5


# ------------------------------------------------------------------ scenes


@dataclasses.dataclass(frozen=True)
class Scene:
    """A small scene: its builder, step size and length, the families it differentiates."""

    name: str
    build: Callable[[], newton.ModelBuilder]
    dt: float
    steps: int
    families: tuple[tuple[str, tuple[int, ...] | None], ...]
    """(family, columns or None for all) of :mod:`newton_vbd.reference.sensitivity`."""
    contacts: bool = False
    prepare: Callable | None = None
    """(model, solver, pipeline, contacts, state) -> None: sets up the step-0 state."""
    config: tuple[tuple[str, object], ...] = ()
    """VBDConfig overrides of the scene."""
    substeps: int = 1
    """Substeps the forward takes of each step (every step: its oracle is steps × substeps of dt / substeps)."""
    owned_pipeline: bool = False
    """The solver owns the collision pipeline (``step(contacts=None)``), as Divide and Truncate needs."""


def _tet_beam(fix_left: bool = True):
    """A 4×1×1-cell tet beam (20 particles, 20 tets), its x = 0 end fixed, sagging under gravity."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.3),
        dim_x=4,
        dim_y=1,
        dim_z=1,
        cell_x=0.05,
        cell_y=0.05,
        cell_z=0.05,
        density=500.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=1.0e-2,
        fix_left=fix_left,
    )
    return b


CLOTH_SPEED = (1.0, 0.3, -1.0)  # [m/s] the cloth's start velocity: drag and lift of half its weight


def _cloth():
    """A 4×4-cell cloth (25 particles) pinned along one edge, thrown through still air: membranes,
    bending, springs, aerodynamic drag and lift."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(*CLOTH_SPEED),
        dim_x=4,
        dim_y=4,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        fix_left=True,
        tri_ke=2.0e2,
        tri_ka=2.0e2,
        tri_kd=1.0e-3,
        edge_ke=1.0e-2,
        edge_kd=1.0e-4,
        add_springs=True,
        spring_ke=2.0e1,
        spring_kd=1.0e-3,
        tri_drag=20.0,
        tri_lift=20.0,
    )
    return b


def _contact_shape(b):
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = CONTACT_KE, 0.0, CONTACT_MU
    return cfg


def _soft_cube(b, corner):
    """A 2×2×2-cell tet cube (27 particles, 40 tets) of 10 cm, 1 kg, lower corner at ``corner``."""
    add_soft_cube(b, corner, 0.1, 2, density=1000.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=1.0e-2, radius=RADIUS)


def _ground_cube():
    """The cube on the ground plane (contact damping 0: at rest its approach rate would flip sign)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_ground_plane(cfg=_contact_shape(b))
    _soft_cube(b, (-0.05, -0.05, RADIUS))
    return b


SETTLE_ITERATIONS = 20  # the settling before the measured steps needs no converged steps
SLIDE_SPEED = 0.5  # [m/s] the settled cube's push along x: it slides (friction decelerates it)


def _slide(model, solver, pipeline, contacts, state):
    """Settle the cube on the ground (30 steps), then push it sideways: friction is sliding."""
    other = model.state()
    settle = newton_vbd.SolverVBD(model, config=solver.config.replace(iterations=SETTLE_ITERATIONS))
    for _ in range(30):
        pipeline.collide(state, contacts)
        settle.step(state, other, None, contacts, GROUND.dt)
        wp.copy(state.particle_q, other.particle_q)
        wp.copy(state.particle_qd, other.particle_qd)
    qd = state.particle_qd.numpy()
    qd[:, 0] += SLIDE_SPEED
    state.particle_qd.assign(qd)


BOX_SPEED = 0.5  # [m/s] of the kinematic box along +x


BOX_KD = 10.0  # [N·s/m] the box's contact damping (k_d = 5 with the particles' 0): the box approaches


def _box_cube():
    """The cube in the air, its x = −5 cm face at the contact distance of a kinematic box's face."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    box = b.add_body(xform=wp.transform(wp.vec3(-0.101, 0.0, 1.0), wp.quat_identity()), is_kinematic=True)
    cfg = _contact_shape(b)
    cfg.kd = BOX_KD
    b.add_shape_box(box, hx=0.05, hy=0.1, hz=0.1, cfg=cfg)
    _soft_cube(b, (-0.046, -0.05, 0.95))
    return b


def _push(model, solver, pipeline, contacts, state):
    """The box moves into the cube, which falls along its face (sliding friction)."""
    state.body_qd.assign([wp.spatial_vector(BOX_SPEED, 0.0, 0.0, 0.0, 0.0, 0.0)])


ATTACH_K = 200.0  # [N/m] soft attachments: the beam end's 4 particles hang ~ m g / k = 1 mm off their anchors
ATTACH_KD = 1.0  # [N·s/m]
ATTACH_TWIST = (0.2, -0.1, 0.3, 0.5, -0.4, 0.8)  # (v [m/s], ω [rad/s]) of the kinematic holder


def _attached_beam():
    """The tet beam held by a kinematic body that moves and turns (ATTACH_TWIST): its x = 0 end's
    four particles hard-attached (two) and soft-attached (two), a soft attachment at its far end."""
    b = _tet_beam(fix_left=False)
    q = np.array(b.particle_q)
    holder = b.add_body(
        xform=wp.transform((0.0, 0.02, 1.0), wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), 0.3)),
        mass=1.0,
        inertia=wp.mat33(np.eye(3)),
        lock_inertia=True,
        is_kinematic=True,
    )
    b.body_qd[holder] = ATTACH_TWIST
    X = b.body_q[holder]
    left = np.flatnonzero(q[:, 0] < 1e-6)
    right = np.flatnonzero(q[:, 0] > q[:, 0].max() - 1e-6)[:1]
    for n, p in enumerate([*left, *right]):
        local = wp.transform_point(wp.transform_inverse(X), wp.vec3(*q[p]))
        hard = n < 2
        b.add_attachment_particle_body(
            int(p), holder, body_point=local, stiffness=math.inf if hard else ATTACH_K, damping=ATTACH_KD
        )
    return b


_PARTICLES = (("particle_q", None), ("particle_qd", None), ("gravity", None), ("particle_mass", None))
_TETS = (("tet_materials", (0, 1)), ("tet_materials", (2,)))

BEAM = Scene("tet_beam", _tet_beam, 1.0 / 60.0, 3, (*_PARTICLES, *_TETS))
CLOTH = Scene(
    "cloth",
    _cloth,
    1.0 / 60.0,
    3,
    (
        *_PARTICLES,
        ("tri_materials", (0, 1)),
        ("tri_materials", (2,)),
        ("tri_materials", (3, 4)),
        ("spring_stiffness", None),
        ("spring_damping", None),
        ("edge_bending_properties", (0,)),
        ("edge_bending_properties", (1,)),
    ),
)
# The contacts' shape materials (issue 31): the ground's ke and μ; the cube slides on it, so μ acts
# through sliding friction (|v_t| ≫ ε_v at every contact), not the sticking branch. (Its kd is 0, where
# contact damping switches on: the box's, below, is the damped one.)
_SHAPE_MATERIALS = (("shape_material_ke", None), ("shape_material_mu", None))
GROUND = Scene(
    "ground_cube",
    _ground_cube,
    1.0 / 60.0,
    3,
    (*_PARTICLES, *_TETS, *_SHAPE_MATERIALS),
    contacts=True,
    prepare=_slide,
)
BOX = Scene(
    "box_cube",
    _box_cube,
    1.0 / 60.0,
    3,
    (
        *_PARTICLES,
        *_TETS,
        ("body_q", (0, 1, 2)),
        ("body_q", (3, 4, 5, 6)),
        ("body_qd", (0, 1, 2)),
        ("body_qd", (3, 4, 5)),
        ("shape_material_kd", None),
        ("shape_material_mu", None),
    ),
    contacts=True,
    prepare=_push,
)
ATTACHED = Scene(
    "attached_beam",
    _attached_beam,
    1.0 / 60.0,
    3,
    (
        *_PARTICLES,
        *_TETS,
        ("body_q", (0, 1, 2)),
        ("body_q", (3, 4, 5, 6)),
        ("body_qd", (0, 1, 2)),
        ("body_qd", (3, 4, 5)),
        ("attachment_particle_body_stiffness", None),
        ("attachment_particle_body_damping", None),
    ),
)
# Adaptive substeps (issue 31): at h = 1/15 s no step is solved in ITERATIONS sweeps and every one
# is redone as 2 substeps of h/2, which are (measured: 6 substeps, 0 unconverged): the tape holds
# the kept substeps only, the oracle 6 steps of h/2. A tolerance-driven substep stops at the float32
# rounding floor of ‖∇G‖ (the tolerance is below it), not after ITERATIONS sweeps: its x* is that much
# less exact, which is this scene's gradient error (measured: 7.5e-4 at most, tet damping; an unsplit
# tolerance-driven rollout of 6 steps of h/2 errs alike), "sweep" residuals stopping one sweep later.
SUBSTEPPED = Scene(
    "substepped_beam",
    _tet_beam,
    1.0 / 15.0,
    3,
    (*_PARTICLES, *_TETS),
    config=(("tolerance", 1.0e-6), ("tolerance_residual", "sweep"), ("max_substeps", 2)),
    substeps=2,
)
DAT_GAP = 0.02  # [m] the pipeline's soft_contact_gap: DAT's budget ½ γ (gap + radius) = 1.1 cm a step


def _dat_cube():
    """The cube on a static box (its top at z = 0.1), for Divide and Truncate."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_shape_box(body=-1, xform=wp.transform_identity(), hx=0.5, hy=0.5, hz=0.1, cfg=_contact_shape(b))
    _soft_cube(b, (-0.05, -0.05, 0.1 + RADIUS))
    return b


def _dat_slide(model, solver, pipeline, contacts, state):
    """Settle the cube on the box (30 steps, DAT on), then push it sideways at SLIDE_SPEED: 8 mm a step,
    within DAT's budget, so no pass truncates."""
    other = model.state()
    own = newton.CollisionPipeline(model, soft_contact_gap=DAT_GAP)
    config = solver.config.replace(iterations=SETTLE_ITERATIONS)
    settle = newton_vbd.SolverVBD(model, config=config, collision_pipeline=own)
    for _ in range(30):
        settle.step(state, other, None, None, DAT.dt)
        wp.copy(state.particle_q, other.particle_q)
        wp.copy(state.particle_qd, other.particle_qd)
    qd = state.particle_qd.numpy()
    qd[:, 0] += SLIDE_SPEED
    state.particle_qd.assign(qd)


# Divide and Truncate on, inactive (no pass cuts the slide): the step is the minimizer and differentiated.
DAT = Scene(
    "dat_cube",
    _dat_cube,
    1.0 / 60.0,
    3,
    (*_PARTICLES, *_TETS),
    contacts=True,
    prepare=_dat_slide,
    config=(("rigid_soft_dat", True),),
    owned_pipeline=True,
)
SCENES = (BEAM, CLOTH, GROUND, BOX, ATTACHED, SUBSTEPPED, DAT)


# ------------------------------------------------------------------ the device rollout


@wp.kernel(enable_backward=True)  # the suite compiles without backward (compile_settings.py); the loss needs it
def _final_state_loss(
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    weight_q: wp.array[wp.vec3],
    weight_qd: wp.array[wp.vec3],
    loss: wp.array[float],
):
    i = wp.tid()
    wp.atomic_add(loss, 0, wp.dot(weight_q[i], q[i]) + wp.dot(weight_qd[i], qd[i]))


_MODEL_FAMILIES = (
    "gravity",
    "particle_mass",
    "tet_materials",
    "tri_materials",
    "spring_stiffness",
    "spring_damping",
    "edge_bending_properties",
    "attachment_particle_body_stiffness",
    "attachment_particle_body_damping",
    "shape_material_ke",
    "shape_material_kd",
    "shape_material_mu",
)
_STATE_FAMILIES = ("particle_q", "particle_qd", "body_q", "body_qd")


class Sim:
    """One scene on the device: model (requires_grad), solver, step-0 state and the loss weights."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = scene.build().finalize(device="cpu", requires_grad=True)
        if scene.contacts:
            self.model.soft_contact_ke, self.model.soft_contact_kd = CONTACT_KE, 0.0
            self.model.soft_contact_mu = CONTACT_MU
        config = newton_vbd.VBDConfig(iterations=ITERATIONS, adjoint_tolerance=ADJOINT_TOLERANCE, **dict(scene.config))
        if scene.owned_pipeline:
            self.pipeline = newton.CollisionPipeline(self.model, soft_contact_gap=DAT_GAP)
            self.solver = newton_vbd.SolverVBD(self.model, config=config, collision_pipeline=self.pipeline)
        else:
            self.solver = newton_vbd.SolverVBD(self.model, config=config)
            self.pipeline = newton.CollisionPipeline(self.model) if scene.contacts else None
        self.contacts = self.pipeline.contacts() if scene.contacts else None
        self.state = self.model.state()
        if scene.prepare is not None:
            scene.prepare(self.model, self.solver, self.pipeline, self.contacts, self.state)
        n = self.model.particle_count
        rng = np.random.default_rng(21)
        self.weight_q, self.weight_qd = rng.normal(size=(n, 3)), 0.1 * rng.normal(size=(n, 3))
        self._weights = [wp.array(w, dtype=wp.vec3, device="cpu") for w in (self.weight_q, self.weight_qd)]
        self.shape_contacts = None

    def loss(self, xs: list[np.ndarray]) -> float:
        """The loss of a float64 trajectory [x₀ … x_K] (v_K = (x_K − x_{K−1}) / h, h the (sub)step)."""
        v = (xs[-1] - xs[-2]) / (self.scene.dt / self.scene.substeps)
        return float(np.sum(self.weight_q * xs[-1]) + np.sum(self.weight_qd * v))

    def _params(self, states) -> dict[str, wp.array]:
        arrays = {name: getattr(self.model, name) for name in _MODEL_FAMILIES}
        arrays.update({name: getattr(states[0], name) for name in _STATE_FAMILIES})
        return {k: a for k, a in arrays.items() if a is not None and a.shape[0] and a.requires_grad}

    def gradients(self, drop: str = "", repeat: bool = False):
        """Device gradients {family: gradient} of a freshly taped rollout, with the adjoint term
        ``drop`` dropped (``solver.adjoint.drop``); with ``repeat`` also those of a second backward of
        the same tape after ``tape.zero()`` (else ``None``)."""
        model, dt = self.model, self.scene.dt
        states = [model.state(requires_grad=True) for _ in range(self.scene.steps + 1)]
        for name in _STATE_FAMILIES:
            if getattr(self.state, name) is not None and getattr(self.state, name).shape[0]:
                wp.copy(getattr(states[0], name), getattr(self.state, name))
        loss = wp.zeros(1, dtype=float, device="cpu", requires_grad=True)
        tape = wp.Tape()
        shapes = []
        for k in range(self.scene.steps):
            if self.pipeline is not None and not self.scene.owned_pipeline:  # detection is not differentiated
                self.pipeline.collide(states[k], self.contacts)
            contacts = None if self.scene.owned_pipeline else self.contacts  # owned: detected in the step
            with tape:
                self.solver.step(states[k], states[k + 1], None, contacts, dt)
            if self.pipeline is not None:
                shapes.append(reference.ShapeContacts.from_solver(self.solver))
        with tape:
            wp.launch(
                _final_state_loss,
                dim=model.particle_count,
                inputs=[states[-1].particle_q, states[-1].particle_qd, *self._weights],
                outputs=[loss],
                device="cpu",
            )
        self.shape_contacts = shapes if self.pipeline is not None else None
        params = self._params(states)
        runs = []
        for _ in range(2 if repeat else 1):
            tape.zero()
            for a in params.values():
                a.grad.zero_()
            if drop:
                self.solver.adjoint.drop(drop)
            tape.backward(loss)
            if drop:
                self.solver.adjoint.drop(drop, False)
            runs.append({k: np.array(a.grad.numpy(), dtype=np.float64) for k, a in params.items()})
        return runs[0], (runs[1] if repeat else None)


# ------------------------------------------------------------------ the oracle's side


def _columns(rollout: Rollout, family: str, columns) -> np.ndarray:
    """Mask of the differentiated components of ``family`` restricted to ``columns``."""
    mask = rollout.perturbable(family).copy()
    if columns is not None:
        keep = np.zeros(mask.shape[-1], dtype=bool)
        keep[list(columns)] = True
        mask &= keep
    return mask


class Oracle:
    """The FD side of one scene: per (family, columns), either the masked FD gradient or the
    Gaussian directions and the FD derivatives along them."""

    def __init__(self, sim: Sim, friction: str = "fixed_point"):
        scene = sim.scene
        self.rollout = Rollout(
            sim.model,
            sim.state,
            scene.dt / scene.substeps,
            scene.steps * scene.substeps,
            sim.shape_contacts,
            friction=friction,
        )
        self.sim = sim
        margin = self.rollout.contact_margin()
        assert margin > CONTACT_MARGIN, f"{sim.scene.name}: a contact is {margin:.1e} m from switching"
        rng = np.random.default_rng(2021)
        self.entries = {}
        for family, columns in sim.scene.families:
            mask = _columns(self.rollout, family, columns)
            if mask.sum() <= FULL_FD_MAX:
                fd = self.rollout.gradient(sim.loss, family)
                self.entries[family, columns] = ("full", mask, fd[mask])
                continue
            theta = self.rollout.parameters[family]
            scale = np.ones(theta.shape) if family in ("particle_q", "particle_qd") else np.abs(theta).max(axis=0)
            directions = [np.where(mask, scale * rng.normal(size=theta.shape), 0.0) for _ in range(DIRECTIONS)]
            fd = np.array([self.rollout.directional(sim.loss, family, w) for w in directions])
            self.entries[family, columns] = ("directions", directions, fd)

    def error(self, gradients: dict[str, np.ndarray], family: str, columns) -> float:
        """Norm-wise relative error of a device gradient of ``family`` (module docstring)."""
        how, what, fd = self.entries[family, columns]
        g = gradients[family].reshape(self.rollout.parameters[family].shape)  # vec3 arrays: (n, 3)
        if family == "body_q":  # the oracle's FD in q is tangent to |q| = 1: compare the tangent part
            q = self.rollout.parameters["body_q"][:, 3:]
            g = g.copy()
            g[:, 3:] -= np.sum(g[:, 3:] * q, axis=1, keepdims=True) * q
        device = g[what] if how == "full" else np.array([np.sum(g * w) for w in what])
        return float(np.linalg.norm(device - fd) / np.linalg.norm(fd))


@functools.cache
def _measure(scene: Scene):
    """(sim, oracle, device gradients {"" or the dropped term: {family: gradient}}, the gradients of
    a second backward of the first tape) of one scene, once per session; each drop on a fresh tape."""
    sim = Sim(scene)
    full, again = sim.gradients(repeat=True)
    grads = {"": full, **{term: sim.gradients(drop=term)[0] for term in sim.solver.adjoint.terms}}
    return sim, Oracle(sim), grads, again


@pytest.fixture(scope="module", params=SCENES, ids=[s.name for s in SCENES])
def measured(request):
    return _measure(request.param)


def _label(family, columns):
    return family if columns is None else f"{family}{list(columns)}"


# ------------------------------------------------------------------ tests


def test_gradients_match_finite_differences(measured):
    """Every family's device gradient is within 1e-3 (norm-wise relative) of the float64 FD."""
    sim, oracle, grads, _ = measured
    errors = {_label(f, c): oracle.error(grads[""], f, c) for f, c in sim.scene.families}
    print(f"\n{sim.scene.name}: " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))
    assert max(errors.values()) <= GRADIENT_RTOL, errors
    if sim.scene.substeps > 1:  # the oracle's substeps are the forward's
        assert sim.solver.solve_stats()["substeps"] == sim.scene.substeps
    if sim.solver.dat is not None:  # the scene is the inactive case
        assert sim.solver.adjoint_stats()["truncated"] == 0


def test_second_backward_of_a_tape_repeats_the_first(measured):
    """``tape.zero()`` then ``tape.backward(loss)`` again gives the same gradients (Warp's pattern for
    several losses or Jacobian rows on one tape): nothing of the first backward is left over."""
    sim, _, grads, again = measured
    for family, g in grads[""].items():
        scale = np.abs(g).max(initial=0.0)
        np.testing.assert_allclose(again[family], g, rtol=1e-6, atol=1e-9 * scale, err_msg=f"{sim.scene.name} {family}")


def test_dropping_any_term_fails_the_check(measured):
    """With one term's adjoint dropped (inertia, each element kind, contacts), some family's
    gradient is off by more than 1e-2: the comparison discriminates every term."""
    sim, oracle, grads, _ = measured
    worst = {}
    for term, dropped in grads.items():
        if not term:
            continue
        errors = {_label(f, c): oracle.error(dropped, f, c) for f, c in sim.scene.families}
        family = max(errors, key=errors.get)
        worst[term] = (family, errors[family])
    print(f"\n{sim.scene.name} dropped: " + ", ".join(f"{t} → {f} {e:.1e}" for t, (f, e) in worst.items()))
    assert worst and all(e > DROP_MIN_ERROR for _, e in worst.values()), worst


def test_oracle_step_converges(measured):
    """Halving the oracle's central-difference step changes each family's FD by < 1e-5 (relative):
    truncation and rounding are far below the 1e-3 being checked (first direction or component)."""
    sim, oracle, _, _ = measured
    changes = {}
    for (family, columns), (how, what, fd) in oracle.entries.items():
        if how == "full":
            half = oracle.rollout.gradient(sim.loss, family, scale=0.5)[what]
            changes[_label(family, columns)] = float(np.linalg.norm(half - fd) / np.linalg.norm(fd))
        else:
            half = oracle.rollout.directional(sim.loss, family, what[0], scale=0.5)
            changes[_label(family, columns)] = abs(half - fd[0]) / abs(fd[0])
    print(f"\n{sim.scene.name} FD step halved: " + ", ".join(f"{k} {v:.1e}" for k, v in changes.items()))
    assert max(changes.values()) < HALVING_RTOL, changes


def test_friction_normal_force_matters_and_is_the_forwards():
    """On the sliding cube, the oracle's friction (λ = k_c d(x*) re-solved, differentiated) is the
    device forward's: a float32 central difference of the device rollout in g_z agrees with it, and
    the lagged oracle (λ held at the unperturbed rollout's) does not, by more than the drop margin."""
    sim, oracle, _, _ = _measure(GROUND)
    fixed = oracle.rollout
    g_fixed = oracle.entries["gravity", None][2][2]  # the full FD's g_z component
    g_lagged = fixed.gradient(sim.loss, "gravity", friction="lagged")[0, 2]

    def device_loss(gz: float) -> float:
        sim.model.gravity.assign([wp.vec3(0.0, 0.0, gz)])
        states = [sim.state] + [sim.model.state() for _ in range(GROUND.steps)]
        for k in range(GROUND.steps):
            sim.pipeline.collide(states[k], sim.contacts)
            sim.solver.step(states[k], states[k + 1], None, sim.contacts, GROUND.dt)
        x = states[-1].particle_q.numpy().astype(np.float64)
        return sim.loss([states[-2].particle_q.numpy().astype(np.float64), x])

    step = 0.05 * G  # float32 positions: rounding ~1e-8 of the loss; truncation (step/g)² ~ 2e-3
    g_device = (device_loss(-G + step) - device_loss(-G - step)) / (2.0 * step)
    sim.model.gravity.assign([wp.vec3(0.0, 0.0, -G)])
    lag_error = abs(g_lagged - g_fixed) / abs(g_fixed)
    print(
        f"\n∂L/∂g_z: device forward FD {g_device:.6f}, oracle {g_fixed:.6f} (λ differentiated), "
        f"{g_lagged:.6f} (λ lagged: {lag_error:.1%} off)"
    )
    assert abs(g_device - g_fixed) <= FLOAT32_FD_RTOL * abs(g_fixed)
    assert lag_error > DROP_MIN_ERROR


# ------------------------------------------------------------------ the oracle on closed forms


CLOSED_FORM_RTOL = 1.0e-8  # float64 FD of an exactly linear (free particle) or one-step rational response


def _particle_model(spring: bool):
    """A 0.5 kg particle, free or hanging 0.3 m below a fixed one on a spring (k = 40 N/m)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    if spring:
        b.add_particle(wp.vec3(0.1, 0.2, 1.0), wp.vec3(0.0), mass=0.0)
        b.add_particle(wp.vec3(0.1, 0.2, 0.7), wp.vec3(0.0), mass=0.5)
        b.add_spring(0, 1, 40.0, 0.0, 0.0)
    else:
        b.add_particle(wp.vec3(0.1, 0.2, 1.0), wp.vec3(0.3, -0.1, 0.2), mass=0.5)
    return b.finalize(device="cpu")


def test_oracle_free_particle_closed_form():
    """A free particle under gravity: x_K = x₀ + K h v₀ + K(K+1)/2 h² g (implicit Euler), so for
    L = a·x_K the oracle gives ∂L/∂x₀ = a, ∂L/∂v₀ = K h a, ∂L/∂g = K(K+1)/2 h² a, ∂L/∂m = 0."""
    model, h, steps = _particle_model(spring=False), 1.0 / 60.0, 3
    rollout = Rollout(model, model.state(), h, steps)
    a = np.array([[0.3, -0.7, 1.1]])

    def loss(xs):
        return float(np.sum(a * xs[-1]))

    x0, v0, g = (rollout.parameters[k] for k in ("particle_q", "particle_qd", "gravity"))
    np.testing.assert_allclose(rollout.positions()[-1], x0 + steps * h * v0 + steps * (steps + 1) / 2 * h**2 * g)
    expected = {"particle_q": a, "particle_qd": steps * h * a, "gravity": steps * (steps + 1) / 2 * h**2 * a}
    for family, value in expected.items():
        np.testing.assert_allclose(rollout.gradient(loss, family), value, rtol=CLOSED_FORM_RTOL, err_msg=family)
    assert abs(rollout.gradient(loss, "particle_mass")[0]) < 1e-9


def test_oracle_spring_closed_form():
    """A particle on a vertical spring (anchor z = a, rest length l₀, stiffness k): it rests at
    z = a − l₀ − m g/k, and one step from z₀, v₀ ends at z₁ = (m y/h² + k (a − l₀)) / (m/h² + k),
    y = z₀ + h v₀ + h² g_z, so with D = m/h² + k: ∂z₁/∂k = (a − l₀ − z₁)/D, ∂z₁/∂v₀ = (m/h)/D,
    ∂z₁/∂g_z = m/D, ∂z₁/∂z₀ = (m/h²)/D, ∂z₁/∂m = (y − z₁)/(h² D)."""
    model, h = _particle_model(spring=True), 1.0 / 60.0
    m, k, anchor, rest = 0.5, 40.0, 1.0, 0.3
    state = model.state()
    rest_z = anchor - rest - m * G / k
    q = state.particle_q.numpy()
    q[1, 2] = rest_z
    state.particle_q.assign(q)
    resting = Rollout(model, state, h, 3).positions()
    np.testing.assert_allclose(resting[-1][1], [0.1, 0.2, rest_z], atol=1e-12)  # the rest state stays

    z0, v0 = rest_z + 0.02, 0.15
    q[1, 2] = z0
    state.particle_q.assign(q)
    state.particle_qd.assign(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, v0]], dtype=np.float32))
    rollout = Rollout(model, state, h, 1)
    # The float32 values the model holds: positions, velocity and the builder's rest length.
    z0, v0 = rollout.parameters["particle_q"][1, 2], rollout.parameters["particle_qd"][1, 2]
    anchor, rest = rollout.parameters["particle_q"][0, 2], float(model.spring_rest_length.numpy()[0])
    y = z0 + h * v0 + h**2 * rollout.parameters["gravity"][0, 2]
    D = m / h**2 + k
    z1 = (m * y / h**2 + k * (anchor - rest)) / D
    assert rollout.positions()[-1][1, 2] == pytest.approx(z1, rel=1e-12)

    def loss(xs):
        return float(xs[-1][1, 2])

    expected = {
        "spring_stiffness": ((anchor - rest - z1) / D, rollout.gradient(loss, "spring_stiffness")[0]),
        "particle_qd": ((m / h) / D, rollout.gradient(loss, "particle_qd")[1, 2]),
        "gravity": (m / D, rollout.gradient(loss, "gravity")[0, 2]),
        "particle_q": ((m / h**2) / D, rollout.gradient(loss, "particle_q")[1, 2]),
        "particle_mass": ((y - z1) / (h**2 * D), rollout.gradient(loss, "particle_mass")[1]),
    }
    for family, (value, fd) in expected.items():
        assert fd == pytest.approx(value, rel=CLOSED_FORM_RTOL), family
