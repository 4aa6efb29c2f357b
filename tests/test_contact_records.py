"""The taped step follows the contact records it detects (issue 31; :mod:`newton_vbd.adjoint.records`).

Three particles on a kinematic box that turns about its vertical axis and drifts: two pressed by their
weight onto its top +x edge, sliding along and around it (their normals turn with their positions), one
on its top face. The forward collides before every step (Newton's pattern); the loss is
L = Σ a·x_K + b·v_K with fixed Gaussian weights. The oracle is the float64 reference rollout whose
contacts are detected again at every step's start from its positions and the box's pose, by a numpy
closest point on the box (:func:`newton_vbd.reference.contacts.redetect_on_boxes`), and central finite
differences of it. With the records held (``adjoint_contact_records="held"``, the adjoint before issue
31's fix) the gradient misses their dependence on x_t and the box's pose, and fails the check.

A tet far from the box, falling freely, gives the scene the box cube's kernels (tests/test_gradients.py:
tets and shape contacts), so the test compiles nothing the suite has not.

Beside a dynamic body (:mod:`newton_vbd.adjoint.coupled`: the slot point rides the body's iterate,
X* P_b, in the particle rows and the body's contact wrench): tests/test_coupled_gradients.py's cube on a
free box that slides and turns under it (face contacts; the points slide over the turning face, which
moves the friction's surface velocity and the wrench's lever), against the float64 coupled reference
that detects the contacts again at each step (:meth:`BodyContacts.redetected_on_boxes`).
"""

from __future__ import annotations

import functools
import math

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes
from newton_vbd.reference.contacts import redetect_on_boxes
from newton_vbd.reference.coupled import BodyContacts, CoupledRollout
from newton_vbd.reference.sensitivity import Rollout

DT = 1.0 / 60.0
STEPS = 4
ITERATIONS = 200  # forward sweeps: converged to float32 (three independent contacts and a free tet)
HALF = 0.05  # [m] the box's half extents
RADIUS = 0.005  # [m] particle radius: the contact distance
KE = 1.0e3  # [N/m] both sides: k_c = 1e3, the weight's penetration ~1e-4 m (10× the FD's margin)
MU = 0.5
MASS = 0.01  # [kg]
TWIST = (0.0, 0.05, 0.0, 0.0, 0.0, 0.5)  # (v [m/s], ω [rad/s]) of the box about its centre
EDGE = ((0.35, -0.01, (0.03, 0.2, -0.01)), (0.7, 0.02, (-0.02, -0.15, 0.0)))
"""(angle from the top face's normal about the edge [rad], y [m], velocity [m/s]) of the edge particles."""
FACE = ((0.0, 0.01), (0.1, 0.0, 0.0))  # (x, y) [m] and velocity [m/s] of the face particle
GRADIENT_RTOL = 1.0e-3  # issue 21's bound, as tests/test_gradients.py
DIRECTIONS = 2  # Gaussian directions per family (each two float64 rollouts)
HELD_MIN_ERROR = 0.1  # the held records' gradient misses the check by more than this (measured: 0.88–1.3)
CONTACT_MARGIN = 1.0e-5  # [m] every contact's |d| at x* exceeds this (the FD's moves of x* ~1e-6 m)
FAMILIES = (("particle_qd", None), ("body_q", (0, 1, 2)), ("body_q", (3, 4, 5, 6)), ("shape_material_ke", None))


def _build(edge: bool = True, turning: bool = True):
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    box = b.add_body(xform=wp.transform_identity(), is_kinematic=True)
    b.body_qd[box] = TWIST if turning else (0.0, TWIST[1], 0.0, 0.0, 0.0, 0.0)
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = KE, 0.0, MU
    b.add_shape_box(box, hx=HALF, hy=HALF, hz=HALF, cfg=cfg)
    r = RADIUS - 1.0e-4  # about the weight's penetration: the contact neither bounces nor leaves
    for angle, y, v in EDGE if edge else ():
        b.add_particle(pos=(HALF + r * math.sin(angle), y, HALF + r * math.cos(angle)), vel=v, mass=MASS, radius=RADIUS)
    (x, y), v = FACE
    b.add_particle(pos=(x, y, HALF + r), vel=v, mass=MASS, radius=RADIUS)
    first = len(b.particle_q)
    for p in ((0.0, 0.0, 1.0), (0.02, 0.0, 1.0), (0.0, 0.02, 1.0), (0.0, 0.0, 1.02)):
        b.add_particle(pos=p, vel=(0.0, 0.0, 0.0), mass=MASS, radius=RADIUS)
    b.add_tetrahedron(first, first + 1, first + 2, first + 3, k_mu=1.0e3, k_lambda=1.0e3, k_damp=0.0)
    return b


@wp.kernel(enable_backward=True)
def _loss(
    q: wp.array[wp.vec3], qd: wp.array[wp.vec3], a: wp.array[wp.vec3], b: wp.array[wp.vec3], out: wp.array[float]
):
    i = wp.tid()
    wp.atomic_add(out, 0, wp.dot(a[i], q[i]) + wp.dot(b[i], qd[i]))


class Sim:
    """The scene's taped rollout (both record modes) and its float64 oracle."""

    def __init__(self, edge: bool = True, turning: bool = True):
        self.model = model = _build(edge, turning).finalize(requires_grad=True)
        model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = KE, 0.0, MU
        self.pipeline = newton.CollisionPipeline(model)
        self.contacts = self.pipeline.contacts()
        self.state = model.state()
        rng = np.random.default_rng(31)
        n = model.particle_count
        self.a, self.b = rng.normal(size=(n, 3)), 0.1 * rng.normal(size=(n, 3))
        self.shape_contacts = None
        self.chained = None
        """The slots whose records follow their step's input state, per step."""

    def loss(self, xs: list[np.ndarray]) -> float:
        return float(np.sum(self.a * xs[-1]) + np.sum(self.b * (xs[-1] - xs[-2]) / DT))

    def gradients(self) -> dict[str, dict[str, np.ndarray]]:
        """{"detected", "held": {family: gradient}} of one taped rollout, its backward with the records
        followed and held (``StepAdjoint.hold_records``, as ``adjoint_contact_records="held"``)."""
        model = self.model
        solver = newton_vbd.SolverVBD(model, iterations=ITERATIONS, adjoint_tolerance=1.0e-7)
        states = [model.state(requires_grad=True) for _ in range(STEPS + 1)]
        for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
            wp.copy(getattr(states[0], name), getattr(self.state, name))
        weights = [wp.array(w, dtype=wp.vec3) for w in (self.a, self.b)]
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        shapes, chained = [], []
        for k in range(STEPS):
            self.pipeline.collide(states[k], self.contacts)
            with tape:
                solver.step(states[k], states[k + 1], None, self.contacts, DT)
            shapes.append(reference.ShapeContacts.from_solver(solver))
            chained.append(int(solver.adjoint.last_filled.chained.numpy().sum()))
        with tape:
            wp.launch(
                _loss,
                dim=model.particle_count,
                inputs=[states[-1].particle_q, states[-1].particle_qd, *weights],
                outputs=[loss],
            )
        self.shape_contacts, self.chained = shapes, chained
        arrays = {
            "particle_qd": states[0].particle_qd,
            "body_q": states[0].body_q,
            "shape_material_ke": model.shape_material_ke,
        }
        grads = {}
        for mode in ("detected", "held"):
            solver.adjoint.hold_records = mode == "held"
            tape.backward(loss)
            grads[mode] = {k: a.grad.numpy().astype(np.float64).reshape(a.shape[0], -1) for k, a in arrays.items()}
            tape.zero()
            model.shape_material_ke.grad.zero_()
        return grads

    def oracle(self) -> Rollout:
        held = self.shape_contacts

        def detect(k, x, pose, twist):
            return redetect_on_boxes(held[k], x, np.full(3, HALF), pose, twist)

        return Rollout(self.model, self.state, DT, STEPS, held, detect=detect)


def _tangent(rollout: Rollout, family: str, g: np.ndarray) -> np.ndarray:
    """``g`` in the family's shape; body_q's rotation part tangent to |q| = 1 (the oracle normalizes q)."""
    g = g.reshape(rollout.parameters[family].shape).copy()
    if family == "body_q":
        q = rollout.parameters["body_q"][:, 3:]
        g[:, 3:] -= np.sum(g[:, 3:] * q, axis=1, keepdims=True) * q
    return g


@functools.cache
def _measured():
    """(sim, rollout, {family: (detected error, held error)}): along DIRECTIONS Gaussian directions per
    family, ‖(g·w_j − FD_j)_j‖ / ‖(FD_j)_j‖ (as tests/test_gradients.py's large families)."""
    sim = Sim()
    grads = sim.gradients()
    rollout = sim.oracle()
    rng = np.random.default_rng(2021)
    errors = {}
    for family, columns in FAMILIES:
        mask = rollout.perturbable(family).copy()
        if columns is not None:
            keep = np.zeros(mask.shape[-1], dtype=bool)
            keep[list(columns)] = True
            mask &= keep
        if family == "particle_qd":  # the contact particles (the tet's own gradient is free flight)
            mask[sim.model.particle_count - 4 :] = False
        theta = rollout.parameters[family]
        scale = np.ones(theta.shape) if family == "particle_qd" else np.abs(theta).max(axis=0) + 1.0e-3
        directions = [np.where(mask, scale * rng.normal(size=theta.shape), 0.0) for _ in range(DIRECTIONS)]
        if family == "body_q":  # rotation directions tangent to |q| = 1
            directions = [_tangent(rollout, family, w) * mask for w in directions]
        fd = np.array([rollout.directional(sim.loss, family, w) for w in directions])
        label = family if columns is None else f"{family}{list(columns)}"
        errors[label] = tuple(
            float(np.linalg.norm([np.sum(_tangent(rollout, family, g[family]) * w) for w in directions] - fd))
            / float(np.linalg.norm(fd))
            for g in (grads["detected"], grads["held"])
        )
    return sim, rollout, errors


def test_detected_records_match_float64_finite_differences_with_redetection():
    """Every family within 1e-3 of the FD of the re-detecting float64 rollout; the held records' adjoint
    misses it by more than 10 % (issue 31: the sliding grasp's gradient)."""
    sim, rollout, errors = _measured()
    print("\n(detected, held) errors: " + ", ".join(f"{k} {d:.1e} / {h:.1e}" for k, (d, h) in errors.items()))
    print(f"chained slots per step: {sim.chained}")
    assert rollout.contact_margin() > CONTACT_MARGIN
    assert sim.chained == [3] * STEPS  # every record follows its step's input state
    assert max(d for d, _ in errors.values()) <= GRADIENT_RTOL, errors
    assert max(h for _, h in errors.values()) > HELD_MIN_ERROR, errors


def test_a_face_contact_on_a_box_that_does_not_turn_is_the_same_either_way():
    """On a face of a box that only translates the normal is constant and the point's slide along the face
    moves no force: the detected records' gradient is the held one's."""
    sim = Sim(edge=False, turning=False)
    grads = sim.gradients()
    detected, held = grads["detected"], grads["held"]
    assert sim.chained == [1] * STEPS
    for family, g in detected.items():
        np.testing.assert_allclose(g, held[family], rtol=1e-5, atol=1e-7 * np.abs(g).max(), err_msg=family)


COUPLED_STEPS = 2
COUPLED_ITERATIONS = 100  # the coupled step's sweeps: its gradient within 2e-5 of the FD (measured; 200: 2e-6)
COUPLED_BOX_HALF = (0.1, 0.1, 0.05)  # [m] scenes.cube_on_box's box
COUPLED_FD_STEP = {"particle_qd": 1.0e-4, "body_q": 1.0e-5}  # as tests/test_coupled_gradients.py
COUPLED_HELD_MIN_ERROR = 1.0e-2  # the held records' adjoint misses some family by more than this (measured: 0.53)


@wp.kernel(enable_backward=True)
def _coupled_loss(
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    X: wp.array[wp.transform],
    V: wp.array[wp.spatial_vector],
    a: wp.array[wp.vec3],
    b: wp.array[wp.vec3],
    c: wp.array[wp.transform],
    d: wp.array[wp.spatial_vector],
    out: wp.array[float],
):
    i = wp.tid()
    value = wp.dot(a[i], q[i]) + wp.dot(b[i], qd[i])
    if i < X.shape[0]:
        for k in range(7):
            value += c[i][k] * X[i][k]
        for k in range(6):
            value += d[i][k] * V[i][k]
    wp.atomic_add(out, 0, value)


def _coupled_gradients(model, weights):
    """({"detected", "held": gradients}, each step's contacts, the trajectory, the solver, step 0) of the cube
    on its box (one taped rollout, two backwards: as :meth:`Sim.gradients`)."""
    solver = newton_vbd.SolverVBD(model, iterations=COUPLED_ITERATIONS)
    pipeline = newton.CollisionPipeline(model)
    detected = pipeline.contacts()
    states = [model.state(requires_grad=True) for _ in range(COUPLED_STEPS + 1)]
    loss = wp.zeros(1, dtype=float, requires_grad=True)
    tape = wp.Tape()
    held, trajectory = [], []
    for k in range(COUPLED_STEPS):
        states[k].body_f.assign(np.array([[0.0, 0.0, scenes.CUBE_PUSH, 0.0, 0.0, 0.0]]))
        pipeline.collide(states[k], detected)
        with tape:
            solver.step(states[k], states[k + 1], None, detected, DT)
        held.append(BodyContacts.from_solver(solver, states[k].body_q.numpy().astype(np.float64)))
        trajectory.append([a.numpy().astype(np.float64) for a in (states[k + 1].particle_q, states[k + 1].body_q)])
    s = states[-1]
    with tape:
        wp.launch(
            _coupled_loss,
            dim=model.particle_count,
            inputs=[s.particle_q, s.particle_qd, s.body_q, s.body_qd, *weights],
            outputs=[loss],
        )
    grads = {}
    for mode in ("detected", "held"):
        solver.adjoint.particles.hold_records = mode == "held"
        tape.backward(loss)
        grads[mode] = {name: getattr(states[0], name).grad.numpy().astype(np.float64) for name in COUPLED_FD_STEP}
        tape.zero()
    return grads, held, trajectory, solver, states[0]


def test_coupled_records_on_a_turning_dynamic_box_match_redetecting_finite_differences():
    """Beside a dynamic body the detected records' gradient meets the re-detecting float64 coupled
    reference within 1e-3 along a Gaussian direction per family; the held records' misses it by > 1e-2."""
    model = scenes.cube_on_box().finalize(requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = (
        scenes.CUBE_CONTACT_KE,
        0.0,
        scenes.CUBE_CONTACT_MU,
    )
    rng = np.random.default_rng(31)
    n, nb = model.particle_count, model.body_count
    w = [
        rng.normal(size=(n, 3)),
        0.1 * rng.normal(size=(n, 3)),
        rng.normal(size=(nb, 7)),
        0.1 * rng.normal(size=(nb, 6)),
    ]
    weights = [
        wp.array(a, dtype=t) for a, t in zip(w, (wp.vec3, wp.vec3, wp.transform, wp.spatial_vector), strict=True)
    ]
    grads, held, trajectory, solver, start = _coupled_gradients(model, weights)
    assert int(solver.adjoint.particles.last_filled.chained.numpy().sum()) == 9  # the cube's bottom layer
    reference_rollout = CoupledRollout(
        solver,
        start,
        DT,
        COUPLED_STEPS,
        contacts=held,
        detect=lambda k, x, X: held[k].redetected_on_boxes(x, X, COUPLED_BOX_HALF),
    )
    reference_rollout.start_from(trajectory)

    def loss(final):
        return float(sum(np.sum(a * b) for a, b in zip(w, final, strict=True)))

    errors = {}
    for family, step in COUPLED_FD_STEP.items():
        direction = rng.normal(size=reference_rollout.parameters[family].shape)
        if family == "body_q":  # the FD in q is tangent to |q| = 1: so is the direction
            q = reference_rollout.parameters["body_q"][:, 3:]
            direction[:, 3:] -= np.sum(direction[:, 3:] * q, axis=1, keepdims=True) * q
        fd = reference_rollout.directional(loss, family, direction, step)
        errors[family] = tuple(
            abs(float(np.sum(g[family] * direction)) - fd) / abs(fd) for g in (grads["detected"], grads["held"])
        )
    print("\n(detected, held) errors: " + ", ".join(f"{k} {d:.1e} / {h:.1e}" for k, (d, h) in errors.items()))
    assert max(d for d, _ in errors.values()) <= GRADIENT_RTOL, errors
    assert max(h for _, h in errors.values()) > COUPLED_HELD_MIN_ERROR, errors


# ------------------------------------------------------------------ the records' geometry alone

GEOMETRY_FD_STEP = 1.0e-4  # [m] central differences of Newton's pipeline (float32: ~1e-4 relative noise)
GEOMETRY_RTOL = 2.0e-3  # of the Jacobian's largest entry (|∂n/∂x| ~ 1/|x − P| ~ 1e2 /m)


def _geometry_scene():
    """Particles by a static sphere and capsule, the ground plane, and a kinematic body's box (its shape
    offset and turned on the turned body): on the box's face, edge, corner and just inside it."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_ground_plane()
    b.add_shape_sphere(-1, xform=wp.transform((1.0, 0.0, 0.5), wp.quat_identity()), radius=0.05)
    turn = wp.quat_from_axis_angle(wp.normalize(wp.vec3(1.0, 1.0, 0.0)), 0.7)
    b.add_shape_capsule(-1, xform=wp.transform((2.0, 0.0, 0.5), turn), radius=0.03, half_height=0.05)
    body = b.add_body(
        xform=wp.transform((0.0, 0.0, 0.5), wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), 0.4)), is_kinematic=True
    )
    X_bs = wp.transform((0.01, -0.02, 0.0), wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), 0.3))
    b.add_shape_box(body, xform=X_bs, hx=0.05, hy=0.04, hz=0.03)
    X_ws = wp.transform_multiply(b.body_q[body], X_bs)
    local = [
        (0.052, 0.01, 0.0),
        (0.053, 0.042, 0.0),
        (0.052, 0.042, 0.032),
        (0.045, 0.0, 0.01),
    ]  # face, edge, corner, in
    points = [wp.transform_point(X_ws, wp.vec3(*p)) for p in local]
    points += [wp.vec3(1.0 + 0.055, 0.01, 0.5), wp.vec3(-1.0, 0.2, 0.006)]  # the sphere's, the plane's
    points += [
        wp.transform_point(wp.transform((2.0, 0.0, 0.5), turn), wp.vec3(*p))
        for p in ((0.033, 0.0, 0.02), (0.01, 0.02, 0.075))
    ]
    for p in points:  # the capsule's side and cap above
        b.add_particle(pos=p, vel=(0.0, 0.0, 0.0), mass=0.01, radius=0.01)
    return b


def _records(model, pipeline, contacts, state):
    """Each particle's (shape, body-frame point, body-frame normal) as Newton's pipeline detects it."""
    pipeline.collide(state, contacts)
    count = int(contacts.soft_contact_count.numpy()[0])
    particle = contacts.soft_contact_particle.numpy()[:count]
    shape = contacts.soft_contact_shape.numpy()[:count]
    order = np.argsort(particle)
    assert np.array_equal(particle[order], np.arange(model.particle_count)), particle  # one record a particle
    shape = shape[order]
    point = contacts.soft_contact_body_pos.numpy()[:count][order].astype(np.float64)
    normal = contacts.soft_contact_normal.numpy()[:count][order].astype(np.float64)
    body = model.shape_body.numpy()[shape]
    X = state.body_q.numpy().astype(np.float64)
    for p in np.flatnonzero(body >= 0):  # the world normal in its body's frame
        q = X[body[p], 3:]
        R = np.array(wp.quat_to_matrix(wp.quat(*q))).reshape(3, 3)
        normal[p] = R.T @ normal[p]
    return shape, body, point, normal


def test_record_geometry_is_the_derivative_of_newtons_detection():
    """The Jacobians of the detected point and normal in the particle's position and the body's translation
    (the adjoint of :func:`record_geometry`, seeded per output component) against central differences of
    Newton's pipeline: a box's face, edge and corner and its inside (on a turned shape offset on a turned
    kinematic body), a sphere, a capsule's side and cap, the ground plane."""
    from newton_vbd.adjoint.records import match_records, record_geometry

    model = _geometry_scene().finalize()
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    shape, body, point, normal = _records(model, pipeline, contacts, state)
    n = model.particle_count
    slot_shape, slot_body = wp.array(shape, dtype=wp.int32), wp.array(body, dtype=wp.int32)
    static = body < 0
    world = wp.array(np.where(static[:, None], point, 0.0), dtype=wp.vec3)
    local = wp.array(np.where(static[:, None], 0.0, point), dtype=wp.vec3)
    chained = wp.zeros(n, dtype=wp.int32)
    geometry = [model.shape_transform, model.shape_type, model.shape_scale]
    wp.launch(
        match_records,
        dim=n,
        inputs=[*geometry, wp.ones(n, dtype=wp.int32), 1, wp.zeros(0, dtype=wp.vec3i), slot_body, slot_shape]
        + [world, local, state.particle_q, state.body_q],
        outputs=[chained],
    )
    assert chained.numpy().tolist() == [1] * n  # every record is the detection at this state
    x0, X0 = state.particle_q.numpy().copy(), state.body_q.numpy().copy()
    outputs = [wp.zeros(n, dtype=wp.vec3) for _ in range(4)]  # static: world point, normal; body: local ones
    seeds = [wp.zeros(n, dtype=wp.vec3) for _ in range(4)]
    adjoint = np.zeros((n, 6, 6))  # (particle, output: point 3, normal 3; input: x 3, the body's translation 3)
    for p in range(n):
        for k in range(6):
            for s in seeds:
                s.zero_()
            e = np.zeros((n, 3))
            e[p, k % 3] = 1.0
            seeds[2 * int(body[p] >= 0) + int(k >= 3)].assign(e)
            adj_x, adj_X = wp.zeros(n, dtype=wp.vec3), wp.zeros(model.body_count, dtype=wp.transform)
            wp.launch(
                record_geometry,
                dim=n,
                inputs=[*geometry, 1, chained, slot_body, slot_shape, state.particle_q, state.body_q],
                outputs=outputs,
                adj_inputs=[None, None, None, 0, None, None, None, adj_x, adj_X],
                adj_outputs=seeds,
                adjoint=True,
            )
            adjoint[p, k, :3] = adj_x.numpy()[p]
            adjoint[p, k, 3:] = adj_X.numpy()[0, :3]
    fd = np.zeros_like(adjoint)
    for j in range(6):
        values = []
        for sign in (1.0, -1.0):
            x, X = x0.copy(), X0.copy()
            if j < 3:
                x[:, j] += sign * GEOMETRY_FD_STEP
            else:
                X[0, j - 3] += sign * GEOMETRY_FD_STEP
            state.particle_q.assign(x)
            state.body_q.assign(X)
            values.append(np.concatenate(_records(model, pipeline, contacts, state)[2:], axis=1))
        fd[:, :, j] = (values[0] - values[1]) / (2.0 * GEOMETRY_FD_STEP)
    error = np.abs(adjoint - fd).max(axis=(1, 2)) / np.abs(fd).max()
    print(f"\nper particle, |adjoint − FD| / max |FD| (max |FD| {np.abs(fd).max():.1f}): {np.round(error, 6).tolist()}")
    assert error.max() <= GEOMETRY_RTOL, error
    assert np.abs(fd[1, 3:, :3]).max() > 10.0 and np.abs(fd[0, 3:, :3]).max() < 1e-3  # the edge's n turns, a face's not
