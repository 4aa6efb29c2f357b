"""The gradient oracle: float64 central finite differences of a loss on the reference rollout.

A :class:`Rollout` is K converged float64 reference steps (:mod:`.solve`) from a state, as
:func:`step_trajectory` takes them, whose parameters θ are float64 copies read once from the
model and the state; the float32 arrays are never perturbed. The families, named and shaped
as the Newton arrays whose adjoints ``wp.Tape`` fills:

    particle_q, particle_qd       (N, 3)  step-0 positions [m] and velocities [m/s]
    gravity                       (W, 3)  [m/s²]
    particle_mass                 (N,)    [kg]; fixed particles (mass 0) are not perturbed (NaN)
    tet_materials                 (T, 3)  μ, λ [Pa], k_d [s]
    tri_materials                 (F, 5)  μ, λ [Pa], k_d [s], drag, lift (the last two where a triangle has
                                  either ≠ 0: elsewhere the term is not modelled, and its FD is 0)
    spring_stiffness, spring_damping  (S,)  [N/m], [N·s/m]
    edge_bending_properties       (E, 2)  k [N·m/rad], k_d [N·m·s/rad]
    body_q, body_qd               (B, 7), (B, 6)  a kinematic body's step-0 pose (p, q) and twist
                                  (v, ω); q is normalized after its perturbation, so its FD is
                                  tangent to the unit sphere (compare a gradient's tangent part)
    attachment_particle_body_stiffness, attachment_particle_body_damping  (A,)  k [N/m], k_d [N·s/m]
                                  of the soft particle–body attachments (hard ones, k = inf: NaN)
    shape_material_ke, shape_material_kd, shape_material_mu  (S,)  [N/m], [N·s/m], μ of the shapes:
                                  each contact's pair material is recombined from them and the model's
                                  ``soft_contact_*`` (:meth:`ShapeContacts.with_materials`; contacts
                                  whose shape is unknown keep the material the solver gathered)

A loss is any function of the positions [x₀, x₁, …, x_K] (float64 (N, 3) arrays). The
derivative of the loss along θ is the central difference (L(θ + s) − L(θ − s)) / 2s, each
perturbed rollout solved to the float64 rounding floor (:func:`minimize` with a zero gradient
target) from the unperturbed steps' minimizers, so that the difference is not that of two
stopping tests. :data:`FD_STEP` says how large s is and why.

Contacts are held as the solver's forward detected them (``contacts[k]``, one
:class:`ShapeContacts` per step, e.g. :meth:`ShapeContacts.from_solver` after each step), or
re-detected from each step's start (``detect``: a forward that collides before every step, whose
records' points and normals are functions of that state, e.g. :func:`.contacts.redetect_on_boxes`). A
contact of a kinematic body (``ShapeContacts.body``) moves with the body's pose of its step:
the body goes from ``body_q`` with its twist (c += h v, q = exp(h ω) q, as the solver moves
kinematic bodies), and its contact points, normals and surface velocities are carried
rigidly from the unperturbed pose to the perturbed one. Dynamic bodies are not modelled.

Particle–body attachments (:mod:`.attachments`) on kinematic or static bodies: each step's anchors
are the body points at the body's poses of that step (start and end), so they move with
``body_q``, ``body_qd``; a soft one is an energy term of the step, a hard one holds its particle
at the anchor (out of the unknowns).

Friction's normal force λ: ``friction="fixed_point"`` (default) solves every perturbed step
for the pair x*, λ = k_c max(d(x*), 0) (the fixed point the solver's forward converges to, as
:func:`solve` does, here to the rounding floor): the derivative of the forward, λ differentiated.
``friction="lagged"`` holds each step's λ at its value in the unperturbed rollout, which is
what an adjoint that does not differentiate λ computes; their difference is that adjoint's error
(on a sliding cube, 77 % of ∂L/∂g: tests/test_gradients.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import newton
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..config import VBDConfig
from ..energies import KINDS
from ..energies.float64 import np64
from ..topology import ElementTopology
from .attachments import SoftAttachments
from .contacts import ReferenceConvergenceError, ShapeContacts
from .problem import StepProblem
from .solve import minimize

FD_STEP = {
    "particle_q": 1.0e-6,
    "particle_qd": 1.0e-4,
    "gravity": 1.0e-3,
    "body_q": 1.0e-6,
    "body_qd": 1.0e-4,
}
"""Absolute central-difference steps (SI units of each family; body_q: [m] and the unit
quaternion's components). A central difference errs by ~(s/ℓ)² relative where the response
varies on the scale ℓ: elements of ≥ 1 cm, friction's slip direction over slips ≥ 1 mm (the
contact penalty is quadratic in the penetration, so only its on/off switch could matter, and
the scenes keep every penetration ≥ 1e-5 m from it); a velocity step moves x by h·s ≈ 1e-6 m.
That is ≤ 1e-6; the rounding error is the floor noise of x* (≈ 1e-13 m) over the move, ≤ 1e-6.
Checked by halving (tests/test_gradients.py): on its four scenes the FD of every family
changes by at most 4e-6 (most below 1e-7)."""

FD_RELATIVE_STEP = {
    "particle_mass": 1.0e-4,
    "tet_materials": (1.0e-4, 1.0e-4, 1.0e-2),
    "tri_materials": (1.0e-4, 1.0e-4, 1.0e-2, 1.0e-2, 1.0e-2),
    "spring_stiffness": 1.0e-4,
    "spring_damping": 1.0e-2,
    "edge_bending_properties": (1.0e-4, 1.0e-2),
    "attachment_particle_body_stiffness": 1.0e-4,
    "attachment_particle_body_damping": 1.0e-2,
    "shape_material_ke": 1.0e-4,
    "shape_material_kd": 1.0e-2,
    "shape_material_mu": 1.0e-4,
}
"""The other families: s = this × the largest |θ| of the component's column. x*(θ) varies on
the scale of θ itself (stiffnesses, masses), so the truncation error is ~1e-8; a damping k_d
moves x* by ~k_d / (h μ) of what μ does (1e-4 in soft scenes) and is linear in k_d up to
k_d ~ h μ, so its step is 100× larger to rise above the floor noise. Drag and lift (aerodynamic damping)
likewise: they move x* by h² D v/m ≪ what the elastic terms do and linearly up to D ~ m/h."""

FROZEN_MAX = 12
"""Most iterations with the unperturbed step's Hessian before the line-searched Newton takes over."""

FIXED_POINT_RTOL = 1.0e-13
"""``friction="fixed_point"``: re-solve until max |Δλ| ≤ this × max λ."""

FIXED_POINT_MAX = 60
"""Most re-solves of one step's λ fixed point."""

FLOOR_SLACK = 1.0e3
"""A perturbed step is accepted when the Newton loop stopped (or stalled) with ‖∇G‖ within this
factor of the float64 rounding floor; beyond it the step is an error."""

FAMILIES = (
    "particle_q",
    "particle_qd",
    "gravity",
    "particle_mass",
    "tet_materials",
    "tri_materials",
    "spring_stiffness",
    "spring_damping",
    "edge_bending_properties",
    "body_q",
    "body_qd",
    "attachment_particle_body_stiffness",
    "attachment_particle_body_damping",
    "shape_material_ke",
    "shape_material_kd",
    "shape_material_mu",
)

# (kind, family, {data key: column}) of the element parameters; column None: a 1-D family.
_ELEMENT_PARAMETERS = (
    ("tets", "tet_materials", {"mu": 0, "lam": 1, "damping": 2}),
    ("triangles", "tri_materials", {"mu": 0, "lam": 1, "damping": 2}),
    ("springs", "spring_stiffness", {"stiffness": None}),
    ("springs", "spring_damping", {"damping": None}),
    ("bending", "edge_bending_properties", {"stiffness": 0, "damping": 1}),
    ("aero", "tri_materials", {"drag": 3, "lift": 4}),
)


# ---------------------------------------------------------------- quaternions (x, y, z, w), Warp's order


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, -1, keepdims=True)], -1)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation of the unit quaternions ``q`` (…, 4)."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _quat_exp(theta: np.ndarray) -> np.ndarray:
    """Unit quaternions of the rotation vectors ``theta`` (…, 3) [rad]."""
    angle = np.linalg.norm(theta, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ → 1/2 as θ → 0
    s = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([s * theta, np.cos(half)], -1)


def kinematic_poses(body_q: np.ndarray, body_qd: np.ndarray, com: np.ndarray, dt: float, steps: int):
    """Poses of kinematic bodies at the start of each step 0…steps: (positions (K+1, B, 3),
    rotations (K+1, B, 3, 3), COMs (K+1, B, 3)), moved as the solver moves them (c += h v,
    q ← normalize(exp(h ω) q), ω in the world frame)."""
    p, q = body_q[:, :3], body_q[:, 3:] / np.linalg.norm(body_q[:, 3:], axis=1, keepdims=True)
    c = p + np.einsum("bij,bj->bi", _quat_matrix(q), com)
    turn = _quat_exp(dt * body_qd[:, 3:])
    positions, rotations, coms = [], [], []
    for _ in range(steps + 1):
        R = _quat_matrix(q)
        positions.append(c - np.einsum("bij,bj->bi", R, com))
        rotations.append(R)
        coms.append(c)
        c = c + dt * body_qd[:, :3]
        q = _quat_mul(turn, q)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.array(positions), np.array(rotations), np.array(coms)


# ---------------------------------------------------------------- the rollout


class Rollout:
    """K float64 reference steps of ``model`` from ``state``, differentiable by finite differences.

    Args:
        model: a finalized :class:`newton.Model` (read once; never modified).
        state: the step-0 :class:`newton.State` (``particle_q``, ``particle_qd``, ``particle_f``
            held over the rollout, ``body_q`` / ``body_qd`` of kinematic bodies).
        dt: step size h [s].
        steps: K.
        contacts: ``None`` or one :class:`ShapeContacts` (or ``None``) per step, as the
            solver's forward detected them.
        membrane: the triangles' model (the solver's ``config.membrane``).
        friction: ``"fixed_point"`` or ``"lagged"`` (module docstring).
        detect: ``None`` (contacts held), or ``detect(k, x, poses, twist) -> ShapeContacts``: step k's
            contacts from its start positions ``x`` (N, 3), the bodies' poses of that step
            ((B, 3) positions, (B, 3, 3) rotations, (B, 3) COMs; ``None`` without kinematic bodies)
            and twists (B, 6).
    """

    def __init__(
        self,
        model,
        state,
        dt: float,
        steps: int,
        contacts: list[ShapeContacts | None] | None = None,
        membrane: str = VBDConfig.membrane,
        friction: str = "fixed_point",
        detect: Callable | None = None,
    ):
        if friction not in ("lagged", "fixed_point"):
            raise ValueError(f"friction must be 'lagged' or 'fixed_point', not {friction!r}")
        if contacts is not None and len(contacts) != steps:
            raise ValueError(f"contacts: one ShapeContacts (or None) per step, got {len(contacts)} for {steps} steps")
        self.dt, self.steps, self.membrane, self.friction = float(dt), int(steps), membrane, friction
        self._detect = detect
        n = int(model.particle_count)
        self._base = StepProblem.from_model(model, state, dt, membrane=membrane)
        flags = np.asarray(model.particle_flags.numpy(), dtype=np.int64).reshape(n)
        self._active = (flags & int(newton.ParticleFlags.ACTIVE)) != 0
        self._world = (
            np.asarray(model.particle_world.numpy(), dtype=np.int64).reshape(n)
            if model.particle_world is not None
            else np.zeros(n, dtype=np.int64)
        )
        self._f_ext = np64(state.particle_f, (n, 3)) if state.particle_f is not None else np.zeros((n, 3))
        self._rows = _element_rows(model)
        self.parameters = self._read_parameters(model, state)
        self._com = np64(model.body_com, (-1, 3)) if model.body_count else np.zeros((0, 3))
        self._kinematic = np.zeros(model.body_count, dtype=bool)
        if model.body_count:
            body_flags = np.asarray(model.body_flags.numpy(), dtype=np.int64)
            self._kinematic = (body_flags & int(newton.BodyFlags.KINEMATIC)) != 0
        self._attachments = _read_attachments(model)
        self._contacts = list(contacts) if contacts is not None else [None] * self.steps
        for c in self._contacts:
            if c is not None and c.count and c.body is not None and (c.body >= 0).any():
                if not self._kinematic[c.body[c.body >= 0]].all():
                    raise ValueError("contacts: only static and kinematic bodies are modelled, not dynamic ones")
        # The unperturbed rollout: its minimizers start every perturbed step, its λ are the lagged ones.
        self._x_star = None
        self._poses = self._body_poses(self.parameters)
        self._x_star, self._lambda, problems = self._run(self.parameters, "fixed_point")
        # Perturbed steps iterate with the unperturbed step's exact Jacobian at its x* (per friction
        # mode: λ held or differentiated), factorized once on first use.
        self._problems = problems
        self._factors = {}

    # -- parameters ----------------------------------------------------------------------

    def _read_parameters(self, model, state) -> dict[str, np.ndarray]:
        base = self._base
        p = {
            "particle_q": base.x_prev.copy(),
            "particle_qd": base.v.copy(),
            "gravity": np64(model.gravity, (-1, 3)).copy(),
            "particle_mass": base.mass.copy(),
        }
        for _, family, columns in _ELEMENT_PARAMETERS:
            array = getattr(model, family, None)
            if array is None or array.shape[0] == 0:
                p[family] = np.zeros((0,) if None in columns.values() else (0, len(columns)))
                continue
            p[family] = np.asarray(array.numpy(), dtype=np.float64).copy()
        if model.body_count:
            p["body_q"] = np64(state.body_q, (-1, 7)).copy()
            p["body_qd"] = np64(state.body_qd, (-1, 6)).copy()
        else:
            p["body_q"], p["body_qd"] = np.zeros((0, 7)), np.zeros((0, 6))
        count = int(getattr(model, "attachment_particle_body_count", 0) or 0)
        for family in ("attachment_particle_body_stiffness", "attachment_particle_body_damping"):
            p[family] = np64(getattr(model, family), (count,)).copy() if count else np.zeros(0)
        self._soft = (float(model.soft_contact_ke), float(model.soft_contact_kd), float(model.soft_contact_mu))
        for family in ("shape_material_ke", "shape_material_kd", "shape_material_mu"):
            p[family] = np64(getattr(model, family), (model.shape_count,)).copy() if model.shape_count else np.zeros(0)
        return p

    def perturbable(self, family: str) -> np.ndarray:
        """Bool mask (the family's shape) of the components the oracle differentiates."""
        theta = self.parameters[family]
        mask = np.ones(theta.shape, dtype=bool)
        if family == "particle_mass":
            mask &= self._base.free
        elif family == "tri_materials":
            aero = np.zeros(theta.shape[0], dtype=bool)
            aero[self._rows["aero"]] = True
            mask[:, 3:] &= aero[:, None]  # drag and lift where the reference has the term
        elif family in ("body_q", "body_qd"):
            mask &= self._kinematic[:, None]
        elif family.startswith("attachment_particle_body_"):
            a = self._attachments
            mask &= a["enabled"] & np.isfinite(self.parameters["attachment_particle_body_stiffness"])
        return mask

    def steps_of(self, family: str) -> np.ndarray:
        """The central-difference step s of each component (the family's shape)."""
        theta = self.parameters[family]
        if family in FD_STEP:
            return np.full(theta.shape, FD_STEP[family])
        scale = np.abs(np.where(np.isfinite(theta), theta, 0.0)).max(axis=0, initial=0.0)  # hard attachments: inf
        relative = np.asarray(FD_RELATIVE_STEP[family])
        return np.broadcast_to(relative * np.where(scale > 0.0, scale, 1.0), theta.shape).copy()

    def contact_margin(self) -> float:
        """Smallest |d(x*)| [m] of any contact of the unperturbed rollout (∞ without contacts): a
        central difference is exact to its truncation only while no contact crosses d = 0, where the
        penalty, damping and friction switch on or off, so this must exceed the moves of x* the
        steps cause (~1e-6 m, :data:`FD_STEP`)."""
        margin = np.inf
        for problem, x in zip(self._problems, self._x_star[1:], strict=True):
            if problem.contacts is not None and problem.contacts.count:
                d = problem.contacts.terms(x, problem.x_prev, problem.dt)[3]
                margin = min(margin, float(np.abs(d).min()))
        return margin

    # -- one rollout -----------------------------------------------------------------------

    def _problem(self, p: dict[str, np.ndarray]) -> StepProblem:
        """Step 0 with parameters ``p`` (contacts added per step)."""
        base = self._base
        mass = p["particle_mass"]
        free = (mass > 0.0) & self._active
        accel = np.zeros_like(base.accel)
        g = p["gravity"][np.where(self._world < 0, p["gravity"].shape[0] - 1, self._world)]
        accel[free] = g[free] + self._f_ext[free] / mass[free, None]
        elements = dict(base.elements)
        for kind, family, columns in _ELEMENT_PARAMETERS:
            block = elements[kind]
            if not block.count:
                continue
            rows = self._rows[kind]
            data = dict(block.data)
            for key, column in columns.items():
                data[key] = p[family][rows] if column is None else p[family][rows, column]
            elements[kind] = dataclasses.replace(block, data=data)
        return dataclasses.replace(
            base, x_prev=p["particle_q"], v=p["particle_qd"], mass=mass, free=free, accel=accel, elements=elements
        )

    def _body_poses(self, p):
        if not (self._kinematic.any() or self._attachments["enabled"].any()):
            return None
        return kinematic_poses(p["body_q"], p["body_qd"], self._com, self.dt, self.steps)

    def _step_contacts(self, k: int, poses, twist: np.ndarray) -> ShapeContacts | None:
        """Step k's contacts, moved with the kinematic bodies from the unperturbed poses to ``poses``."""
        c = self._contacts[k]
        if c is None or not c.count or poses is None or c.body is None:
            return c
        on_body = c.body >= 0
        if not on_body.any():
            return c
        b = c.body[on_body]
        (P0, R0, C0), (P1, R1, C1) = ((a[k][b] for a in self._poses), (a[k][b] for a in poses))
        twist0 = self.parameters["body_qd"][b]
        twist1 = twist[b]
        D = R1 @ np.swapaxes(R0, 1, 2)  # the rotation from the unperturbed pose to the perturbed one

        def turn(u):
            return np.einsum("mij,mj->mi", D, u)

        point, normal, velocity = c.point.copy(), c.normal.copy(), c.velocity.copy()
        old = point[on_body]
        new = P1 + turn(old - P0)
        surface = velocity[on_body] - twist0[:, :3] - np.cross(twist0[:, 3:], old - C0)
        point[on_body] = new
        normal[on_body] = turn(normal[on_body])
        velocity[on_body] = turn(surface) + twist1[:, :3] + np.cross(twist1[:, 3:], new - C1)
        return dataclasses.replace(c, point=point, normal=normal, velocity=velocity)

    def _attach(self, problem: StepProblem, k: int, poses, p) -> StepProblem:
        """Step k's attachments: the soft ones as a term, the hard ones holding their particles."""
        a = self._attachments
        if not a["enabled"].any():
            return problem
        positions, rotations = poses[0], poses[1]
        b, local = a["body"], a["local"]

        def anchor(step):
            return positions[step][b] + np.einsum("mij,mj->mi", rotations[step][b], local)

        start, end = anchor(k), anchor(k + 1)
        k_s, k_d = p["attachment_particle_body_stiffness"], p["attachment_particle_body_damping"]
        soft = a["enabled"] & np.isfinite(k_s)
        hard = a["enabled"] & np.isinf(k_s)
        unknown = (p["particle_mass"] > 0.0) & self._active
        hard &= unknown[a["particle"]]
        free = unknown.copy()
        free[a["particle"][hard]] = False
        fixed_at = problem.x_prev.copy()
        fixed_at[a["particle"][hard]] = end[hard]
        attachments = SoftAttachments(a["particle"][soft], end[soft], start[soft], k_s[soft], k_d[soft])
        return dataclasses.replace(problem, free=free, fixed_at=fixed_at, attachments=attachments)

    def _factor(self, k: int, friction: str):
        if friction not in self._factors:
            coupled = friction == "fixed_point"
            self._factors[friction] = [
                _factorize(q, x, coupled) for q, x in zip(self._problems, self._x_star[1:], strict=True)
            ]
        return self._factors[friction][k]

    def _run(self, p: dict[str, np.ndarray], friction: str):
        """Positions [x₀ … x_K], each step's λ (or ``None``) and each step's problem with its λ held."""
        problem = self._problem(p)
        poses = self._body_poses(p)
        xs, lambdas, problems = [problem.x_prev], [], []
        for k in range(self.steps):
            if self._detect is not None:
                pose = None if poses is None else tuple(a[k] for a in poses)
                contacts = self._detect(k, xs[-1], pose, p["body_qd"])
            else:
                contacts = self._step_contacts(k, poses, p["body_qd"])
            if contacts is not None and contacts.shape is not None:  # the pair materials from the shapes'
                contacts = contacts.with_materials(
                    self._soft, p["shape_material_ke"], p["shape_material_kd"], p["shape_material_mu"]
                )
            if k:
                problem = problem.next_step(xs[-1], contacts)
            else:
                problem = dataclasses.replace(problem, contacts=contacts)
            problem = self._attach(problem, k, poses, p)
            if self._x_star is None:  # the unperturbed rollout
                x_init, lam, factor = problem.y, None, None
            else:
                x_init, lam, factor = self._x_star[k + 1], self._lambda[k], self._factor(k, friction)
            x, lam, held = self._solve(problem, x_init, lam, friction, factor)
            xs.append(x)
            lambdas.append(lam)
            problems.append(held)
        return xs, lambdas, problems

    def _solve(self, problem: StepProblem, x_init: np.ndarray, lam, friction: str, factor):
        """(x*, λ, the problem with λ held) of one step; ``factor`` the unperturbed step's Jacobian."""
        contacts = problem.contacts
        if contacts is None or not contacts.count:
            return _minimize_to_floor(problem, x_init, factor), None, problem
        if friction == "lagged":
            held = _held(problem, lam)
            return _minimize_to_floor(held, x_init, factor), lam, held
        x = problem.constrain(x_init)
        if factor is None:  # the unperturbed step: λ from x_init, one minimization, then Newton on the pair
            x = _minimize_to_floor(_held(problem, _normal_force(problem, x)), x)
            solved = _coupled_newton(problem, x)
        else:
            solved = _frozen_newton(problem, x, factor, relag=True)
        if solved is not None:
            lam = _normal_force(problem, solved)
            return solved, lam, _held(problem, lam)
        # The pair's Newton did not settle: re-solve λ by fixed-point iteration.
        lam = _normal_force(problem, x)
        for _ in range(FIXED_POINT_MAX):
            held = _held(problem, lam)
            x = _minimize_to_floor(held, x)
            new = _normal_force(problem, x)
            if np.abs(new - lam).max(initial=0.0) <= FIXED_POINT_RTOL * new.max(initial=0.0):
                return x, lam, held
            lam = new
        raise ReferenceConvergenceError(f"friction λ fixed point not within {FIXED_POINT_RTOL:g} in {FIXED_POINT_MAX}")

    def positions(self, friction: str | None = None, **overrides: np.ndarray) -> list[np.ndarray]:
        """[x₀, x₁, …, x_K] (float64 (N, 3)) with the families in ``overrides`` replaced."""
        unknown = set(overrides) - set(self.parameters)
        if unknown:
            raise ValueError(f"unknown parameter families {sorted(unknown)}; known: {sorted(self.parameters)}")
        p = {**self.parameters, **{k: np.asarray(v, dtype=np.float64) for k, v in overrides.items()}}
        return self._run(p, friction or self.friction)[0]

    # -- derivatives -----------------------------------------------------------------------

    def gradient(
        self, loss: Callable[[list[np.ndarray]], float], family: str, scale: float = 1.0, friction: str | None = None
    ) -> np.ndarray:
        """∂loss/∂θ of one family by central differences, component by component (the family's
        shape; NaN where :meth:`perturbable` is False). ``scale`` multiplies every step (the
        convergence check halves it); ``friction`` overrides the rollout's."""
        theta = self.parameters[family]
        steps = scale * self.steps_of(family)
        mask = self.perturbable(family)
        out = np.full(theta.shape, np.nan)
        out[~mask & (family == "tri_materials")] = 0.0  # drag and lift of triangles without the term
        for index in zip(*np.nonzero(mask)):
            out[index] = self._central(loss, family, _unit(theta.shape, index), steps[index], friction)
        return out

    def directional(
        self, loss, family: str, direction: np.ndarray, scale: float = 1.0, friction: str | None = None
    ) -> float:
        """∇_θ loss · ``direction`` for one family (``direction`` in the family's units and shape,
        zero where :meth:`perturbable` is False), by central differences with the step t that
        moves no component by more than its :meth:`steps_of` (× ``scale``)."""
        direction = np.asarray(direction, dtype=np.float64)
        if np.any(direction[~self.perturbable(family)] != 0.0):
            raise ValueError(f"direction moves components of {family} that the oracle does not differentiate")
        moved = direction != 0.0
        t = scale / np.max(np.abs(direction[moved]) / self.steps_of(family)[moved])
        return self._central(loss, family, direction, t, friction)

    def _central(self, loss, family: str, direction: np.ndarray, t: float, friction: str | None) -> float:
        theta = self.parameters[family]
        plus = loss(self.positions(friction, **{family: theta + t * direction}))
        minus = loss(self.positions(friction, **{family: theta - t * direction}))
        return (plus - minus) / (2.0 * t)


def _read_attachments(model) -> dict[str, np.ndarray]:
    """The model's particle–body attachments (host reads, once); an empty set without them."""
    count = int(getattr(model, "attachment_particle_body_count", 0) or 0)
    if not count:
        return {"enabled": np.zeros(0, dtype=bool)}
    return {
        "particle": np.asarray(model.attachment_particle_body_particle.numpy(), dtype=np.int64),
        "body": np.asarray(model.attachment_particle_body_body.numpy(), dtype=np.int64),
        "local": np64(model.attachment_particle_body_body_point, (count, 3)),
        "enabled": np.asarray(model.attachment_particle_body_enabled.numpy(), dtype=bool),
    }


def _unit(shape, index) -> np.ndarray:
    e = np.zeros(shape)
    e[index] = 1.0
    return e


def _element_rows(model) -> dict[str, np.ndarray]:
    """Per kind, the model row of each element the reference keeps (those that carry energy).

    The kinds' ``reference_block`` selects rows by their data (and bending by its −1 corners);
    given the row numbers in place of the vertex indices (−1 kept) it returns them as indices.
    """
    topo = ElementTopology.from_model(model)
    rows = {}
    for kind in KINDS:
        elements = topo.elements(kind.name)
        numbered = np.where(elements >= 0, np.arange(elements.shape[0])[:, None], -1)
        rows[kind.name] = kind.reference.reference_block(model, numbered).indices[:, -1].astype(np.int64)
    return rows


def _held(problem: StepProblem, lam) -> StepProblem:
    """``problem`` with its contacts' friction normal force held at ``lam``."""
    return dataclasses.replace(problem, contacts=dataclasses.replace(problem.contacts, normal_force=lam))


def _normal_force(problem: StepProblem, x: np.ndarray) -> np.ndarray:
    """λ = k_c max(d(x), 0) of ``problem``'s contacts."""
    return problem.contacts.lagged(x, problem.x_prev, problem.dt).normal_force


def _friction_coupling(problem: StepProblem, x: np.ndarray) -> sp.csr_matrix:
    """∂(friction force gradient)/∂λ · ∂λ/∂x over the free DoFs: the part of the Jacobian of
    r(x) = ∇G(x; λ = k_c max(d(x), 0)) that holding λ leaves out.

    The friction gradient at a contact point is μ λ f₁(y)/y u (:func:`reference_shape_contact_terms`)
    and ∂λ/∂c = −k_c n where d > 0, so the point's block is −μ k_c f₁(y)/y u nᵀ, spread onto the
    corners by w_k w_l.
    """
    c = problem.contacts
    dt = problem.dt
    point, start = c.points(x), c.points(problem.x_prev)
    n = c.normal
    d = c.radius - np.einsum("ij,ij->i", n, point - (c.point + dt * c.velocity))
    rel = (point - start) - dt * c.velocity
    u = rel - np.einsum("ij,ij->i", n, rel)[:, None] * n
    y = np.linalg.norm(u, axis=1)
    eps_u = c.friction_epsilon * dt
    f1_over_y = np.where(y < eps_u, (2.0 - y / eps_u) / eps_u, 1.0 / np.maximum(y, 1e-300))
    active = (c.normal_force > 0.0) & (c.mu > 0.0) & (d > 0.0)
    scale = np.where(active, -c.mu * c.ke * f1_over_y, 0.0)
    blocks = scale[:, None, None] * u[:, :, None] * n[:, None, :]
    contact, row, col, weight = c.corner_pairs()
    index = problem.free_index
    r, q = index[row], index[col]
    keep = (r >= 0) & (q >= 0)
    values = weight[keep, None, None] * blocks[contact[keep]]
    dof = np.arange(3)
    rows = (3 * r[keep, None, None] + dof[None, :, None]) + 0 * dof[None, None, :]
    cols = (3 * q[keep, None, None] + dof[None, None, :]) + 0 * dof[None, :, None]
    size = 3 * problem.num_free
    return sp.csr_matrix((values.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(size, size))


def _factorize(problem: StepProblem, x: np.ndarray, coupled: bool = False):
    """Sparse LU of the exact (unprojected) Hessian of ``problem`` (its λ held) at its minimizer
    ``x``; with ``coupled``, of the Jacobian with λ = k_c max(d, 0) differentiated (not symmetric)."""
    K = problem.hessian(x, project=False)
    if coupled and problem.contacts is not None and problem.contacts.count:
        return spla.splu((K + _friction_coupling(problem, x)).tocsc())
    return spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _frozen_newton(problem: StepProblem, x: np.ndarray, factor, relag: bool = False) -> np.ndarray | None:
    """Newton's iteration on ∇G = 0 with the Jacobian ``factor`` held (that of a nearby problem at
    its solution: a perturbation of relative size ε contracts the error by ~ε per iteration); with
    ``relag`` λ = k_c max(d(x), 0) is re-evaluated at every iterate. Returns x once ‖∇G‖ is at the
    float64 rounding floor (or no longer halves within FLOOR_SLACK of it), else ``None``."""
    x = problem.constrain(x)
    free = problem.free
    last = np.inf
    for _ in range(FROZEN_MAX):
        point = (_held(problem, _normal_force(problem, x)) if relag else problem).evaluate(x)
        g = float(np.linalg.norm(point.gradient))
        if g <= point.gradient_floor or (g > 0.5 * last and g <= FLOOR_SLACK * point.gradient_floor):
            return x
        if not np.isfinite(g) or g > 2.0 * last:
            return None
        last = g
        x[free] -= factor.solve(point.gradient[free].reshape(-1)).reshape(-1, 3)
    return None


def _coupled_newton(problem: StepProblem, x: np.ndarray) -> np.ndarray | None:
    """Newton's iteration on ∇G(x; λ = k_c max(d(x), 0)) = 0 with the Jacobian of the pair refactorized
    at every iterate (from a nearby ``x``: no line search), to the rounding floor; ``None`` if it
    does not get there in FROZEN_MAX iterations."""
    free = problem.free
    last = np.inf
    for _ in range(FROZEN_MAX):
        held = _held(problem, _normal_force(problem, x))
        point = held.evaluate(x)
        g = float(np.linalg.norm(point.gradient))
        if g <= point.gradient_floor or (g > 0.5 * last and g <= FLOOR_SLACK * point.gradient_floor):
            return x
        if not np.isfinite(g) or g > 2.0 * last:
            return None
        last = g
        x = x.copy()
        x[free] -= _factorize(held, x, coupled=True).solve(point.gradient[free].reshape(-1)).reshape(-1, 3)
    return None


def _minimize_to_floor(problem: StepProblem, x_init: np.ndarray, factor=None) -> np.ndarray:
    """x* of ``problem`` to the float64 rounding floor of ∇G: :func:`_frozen_newton` with ``factor``
    (the unperturbed step's), finished (or, without ``factor``, done) by projected Newton with a
    line search (:func:`minimize`)."""
    if factor is not None:
        x = _frozen_newton(problem, x_init, factor)
        if x is not None:
            return x
    result = minimize(problem, x_init, gradient_target=0.0, max_iterations=100, raise_on_failure=False)
    if not result.gradient_norm <= FLOOR_SLACK * result.gradient_floor:
        raise ReferenceConvergenceError(
            f"perturbed step: ‖∇G‖ = {result.gradient_norm:.3e} N, floor {result.gradient_floor:.3e} N"
        )
    return result.x
