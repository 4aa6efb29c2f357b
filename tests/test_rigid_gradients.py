"""Gradients through taped steps of dynamic rigid bodies on joints with drives (issue 31, items 1 and 7).

Oracle: central finite differences of the float64 reference (newton_vbd.reference.rigid: the same
converged step, solved by Newton's method in NumPy), over 3 steps of a 3-body scene: a link on a
driven hinge from the world, a link on a driven rail from it, and a free tumbling body pushed by
Control.joint_f; gravity on. Each parameter family is checked along one random direction.
"""

import newton
import numpy as np
import pytest
import warp as wp
from newton import JointTargetMode

import newton_vbd
from newton_vbd.config import VBDConfig
from newton_vbd.reference.rigid import RigidRollout, default_params, qexp, qmul

GRADIENT_RTOL = 1.0e-3  # the bound: adjoint vs float64 finite differences of the reference
STATE_ATOL = 1.0e-5  # [m] the float32 step against the reference's (measured 1.6e-7: float32 poses)
DROP_MIN_CHANGE = 0.10  # the bound: leaving a term out moves some family by at least this
ITERATIONS = 300  # the forward converged to float32 (its multipliers too)
DT, STEPS = 1.0 / 60.0, 3
DROP_DT = 0.1  # [s] the term-dropping scene's step
CONTACT_FD_EPS = 1.0e-6  # with contacts: below friction's smoothing width ε_v h = 1.7e-5 m, which 1e-3 would cross
FD_EPS = 1.0e-3  # of a unit direction: truncation ~1e-6 relative; the reference solves to ~1e-12, ~1e-9 of this


@wp.kernel(enable_backward=True)  # the suite compiles without backward (compile_settings.py); the loss needs it
def _loss(
    q: wp.array[wp.transform],
    qd: wp.array[wp.spatial_vector],
    wq: wp.array[wp.transform],
    wqd: wp.array[wp.spatial_vector],
    out: wp.array[float],
):
    b = wp.tid()
    s = float(0.0)
    for i in range(7):
        s += q[b][i] * wq[b][i]
    for i in range(6):
        s += qd[b][i] * wqd[b][i]
    wp.atomic_add(out, 0, s)


def _scene(free_body: bool = True, payload: float = 0.7, up_axis: str = "Z"):
    b = newton.ModelBuilder(up_axis=up_axis)
    inertia1 = wp.mat33(*np.diag([0.02, 0.03, 0.025]).flatten())
    inertia2 = wp.mat33(*np.diag([0.01, 0.012, 0.008]).flatten())
    l1 = b.add_link(xform=wp.transform(wp.vec3(0.3, 0.0, 1.0), wp.quat_identity()), mass=1.2, inertia=inertia1)
    l2 = b.add_link(xform=wp.transform(wp.vec3(0.6, 0.0, 1.0), wp.quat_identity()), mass=payload, inertia=inertia2)
    mode = JointTargetMode.POSITION_VELOCITY
    j1 = b.add_joint_revolute(
        -1,
        l1,
        axis=(0.0, 1.0, 0.0),
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(-0.3, 0.0, 0.0), wp.quat_identity()),
        target_ke=40.0,
        target_kd=2.0,
        actuator_mode=mode,
    )
    j2 = b.add_joint_prismatic(
        l1,
        l2,
        axis=(1.0, 0.0, 0.0),
        parent_xform=wp.transform(wp.vec3(0.3, 0.0, 0.0), wp.quat_identity()),
        target_ke=80.0,
        target_kd=3.0,
        actuator_mode=mode,
    )
    b.add_articulation([j1, j2])
    if free_body:
        inertia3 = wp.mat33(0.02, 0.003, 0.0, 0.003, 0.015, 0.001, 0.0, 0.001, 0.01)
        tumbler = b.add_body(
            xform=wp.transform(wp.vec3(0.0, 1.0, 2.0), wp.quat_rpy(0.3, -0.2, 0.5)), mass=0.9, inertia=inertia3
        )
        assert tumbler == 2
    model = b.finalize("cpu", requires_grad=True)
    if free_body:
        qd = model.body_qd.numpy()
        qd[2] = [0.2, -0.1, 0.5, 3.0, -2.0, 4.0]  # fast enough to precess over the steps
        model.body_qd.assign(qd)
    return model


def _linkage():
    """A body on a BALL joint from the world (spinning), one welded to it (FIXED), and one on a D6 from
    that with a driven rail and a driven hinge in tilted frames; gravity on."""
    DOF = newton.ModelBuilder.JointDofConfig
    b = newton.ModelBuilder()
    inertia = wp.mat33(0.02, 0.002, 0.0, 0.002, 0.03, 0.001, 0.0, 0.001, 0.025)
    a = b.add_link(xform=wp.transform(wp.vec3(0.1, 0.0, 0.8), wp.quat_identity()), mass=1.0, inertia=inertia)
    w = b.add_link(xform=wp.transform(wp.vec3(0.3, 0.0, 0.8), wp.quat_identity()), mass=0.5, inertia=inertia)
    tilt = wp.quat_rpy(0.2, 0.1, -0.3)
    c = b.add_link(xform=wp.transform(wp.vec3(0.5, 0.0, 0.8), tilt), mass=0.8, inertia=inertia)
    gains = dict(target_ke=60.0, target_kd=2.0, actuator_mode=JointTargetMode.POSITION_VELOCITY)
    j0 = b.add_joint_ball(
        -1,
        a,
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(-0.1, 0.0, 0.2), wp.quat_identity()),
    )
    j1 = b.add_joint_fixed(
        a,
        w,
        parent_xform=wp.transform(wp.vec3(0.1, 0.0, 0.0), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(-0.1, 0.0, 0.0), wp.quat_identity()),
    )
    j2 = b.add_joint_d6(
        w,
        c,
        parent_xform=wp.transform(wp.vec3(0.2, 0.0, 0.0), tilt),
        child_xform=wp.transform_identity(),
        linear_axes=[DOF(axis=(1.0, 0.0, 0.0), **gains)],
        angular_axes=[DOF(axis=(0.0, 0.0, 1.0), **gains)],
    )
    b.add_articulation([j0, j1, j2])
    model = b.finalize("cpu", requires_grad=True)
    qd = model.body_qd.numpy()
    qd[0, 3:] = [0.5, -1.0, 0.8]
    model.body_qd.assign(qd)
    return model


def _carried():
    """A kinematic base moving and turning with its velocity, a link on a driven hinge from it and a link
    on a driven rail from that: the base's pose and velocity reach the loss through the joints."""
    b = newton.ModelBuilder()
    inertia = wp.mat33(*np.diag([0.02, 0.03, 0.025]).flatten())
    start = wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity())
    base = b.add_link(xform=start, mass=5.0, inertia=inertia, is_kinematic=True)
    l1 = b.add_link(xform=wp.transform(wp.vec3(0.3, 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia)
    l2 = b.add_link(xform=wp.transform(wp.vec3(0.6, 0.0, 1.0), wp.quat_identity()), mass=0.6, inertia=inertia)
    gains = dict(target_ke=40.0, target_kd=2.0, actuator_mode=JointTargetMode.POSITION_VELOCITY)
    j0 = b.add_joint_fixed(-1, base)
    j1 = b.add_joint_revolute(
        base,
        l1,
        axis=(0.0, 1.0, 0.0),
        child_xform=wp.transform(wp.vec3(-0.3, 0.0, 0.0), wp.quat_identity()),
        **gains,
    )
    j2 = b.add_joint_prismatic(
        l1, l2, axis=(1.0, 0.0, 0.0), parent_xform=wp.transform(wp.vec3(0.3, 0.0, 0.0), wp.quat_identity()), **gains
    )
    b.add_articulation([j0, j1, j2])
    model = b.finalize("cpu", requires_grad=True)
    qd = model.body_qd.numpy()
    qd[base] = [0.3, 0.1, 0.2, 0.5, 0.8, -0.4]
    model.body_qd.assign(qd)
    return model


def _limited():
    """A link on a hinge from the world that gravity presses onto its upper limit (a weak drive holds
    it back), and a link thrown along a rail from it into the rail's upper limit."""
    b = newton.ModelBuilder()
    inertia = wp.mat33(*np.diag([0.02, 0.03, 0.025]).flatten())
    l1 = b.add_link(xform=wp.transform(wp.vec3(0.3, 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia)
    l2 = b.add_link(xform=wp.transform(wp.vec3(0.6, 0.0, 1.0), wp.quat_identity()), mass=0.5, inertia=inertia)
    mode = JointTargetMode.POSITION_VELOCITY
    j1 = b.add_joint_revolute(
        -1,
        l1,
        axis=(0.0, 1.0, 0.0),
        parent_xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(-0.3, 0.0, 0.0), wp.quat_identity()),
        limit_lower=-0.5,
        limit_upper=0.002,
        limit_ke=2.0e3,
        limit_kd=5.0,
        target_ke=5.0,
        target_kd=0.5,
        actuator_mode=mode,
    )
    j2 = b.add_joint_prismatic(
        l1,
        l2,
        axis=(1.0, 0.0, 0.0),
        parent_xform=wp.transform(wp.vec3(0.3, 0.0, 0.0), wp.quat_identity()),
        limit_lower=-0.2,
        limit_upper=0.01,
        limit_ke=5.0e3,
        limit_kd=10.0,
        target_ke=20.0,
        target_kd=1.0,
        actuator_mode=mode,
    )
    b.add_articulation([j1, j2])
    model = b.finalize("cpu", requires_grad=True)
    qd = model.body_qd.numpy()
    qd[1, 0] = 1.0  # [m/s] along the rail: past its upper limit within the first step
    model.body_qd.assign(qd)
    return model


def _stacked():
    """A box sliding on the ground with a box resting on it (body–shape and body–body contacts with
    friction), each starting 1 mm into what it rests on."""
    b = newton.ModelBuilder()
    b.add_ground_plane()
    cfg = newton.ModelBuilder.ShapeConfig(mu=0.4, ke=2.0e4, kd=20.0)
    lower = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.099), wp.quat_identity()))
    b.add_shape_box(lower, hx=0.2, hy=0.15, hz=0.1, cfg=cfg)
    upper = b.add_body(xform=wp.transform(wp.vec3(0.02, 0.01, 0.248), wp.quat_rpy(0.0, 0.0, 0.2)))
    b.add_shape_box(upper, hx=0.08, hy=0.08, hz=0.05, cfg=cfg)
    model = b.finalize("cpu", requires_grad=True)
    qd = model.body_qd.numpy()
    qd[lower] = [0.5, 0.1, 0.0, 0.0, 0.0, 0.3]
    model.body_qd.assign(qd)
    return model


SCENES = {"arm": _scene, "linkage": _linkage, "carried": _carried, "limited": _limited, "stacked": _stacked}
CONTACT_SCENES = {"stacked"}  # collided once at the start; every step takes those contacts


def _taped(model, solver, control, weights, dt=DT, contacts=None):
    states = [model.state(requires_grad=True) for _ in range(STEPS + 1)]
    loss = wp.zeros(1, dtype=float, requires_grad=True)
    tape = wp.Tape()
    with tape:
        for n in range(STEPS):
            solver.step(states[n], states[n + 1], control, contacts, dt)
        wp.launch(_loss, model.body_count, [states[-1].body_q, states[-1].body_qd, *weights], [loss])
    tape.backward(loss)
    return tape, loss, states


def _control(model, rng, joint_f: bool):
    control = model.control()
    # targets off the start on every coordinate (those without a drive are not read)
    tq = model.joint_target_q.numpy() + 0.2 * rng.normal(size=model.joint_coord_count)
    control.joint_target_q = wp.array(tq, dtype=float, requires_grad=True)
    tqd = 0.2 * rng.normal(size=model.joint_dof_count)
    control.joint_target_qd = wp.array(tqd, dtype=float, requires_grad=True)
    if joint_f:
        f = rng.normal(size=model.joint_dof_count) * 0.5
        control.joint_f = wp.array(f, dtype=float, requires_grad=True)
    return control


def _weights(model, rng):
    n = model.body_count
    wq, wqd = rng.normal(size=(n, 7)), rng.normal(size=(n, 6)) * 0.05
    return (wp.array(wq, dtype=wp.transform), wp.array(wqd, dtype=wp.spatial_vector)), wq, wqd


def _has_contacts(solver) -> bool:
    body = solver.rigid.contacts.body.numpy()
    return bool(len(body) and (body >= 0).any())


@pytest.fixture(scope="module", params=list(SCENES))
def taped(request):
    rng = np.random.default_rng(3)
    model = SCENES[request.param]()
    solver = newton_vbd.SolverVBD(model, config=VBDConfig(iterations=ITERATIONS))
    control = _control(model, rng, joint_f=True)
    if request.param == "limited":  # targets inside the ranges (a clamped target has no gradient)
        control.joint_target_q.assign(np.array([-0.05, -0.1], np.float32))
    contacts = None
    if request.param in CONTACT_SCENES:
        pipeline = newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
        pipeline.collide(model.state(), contacts)
    weights, wq, wqd = _weights(model, rng)
    tape, loss, states = _taped(model, solver, control, weights, contacts=contacts)
    assert solver.adjoint.stats["steps"] == STEPS and solver.adjoint.stats["diverged"] == 0
    return model, solver, control, states, loss, wq, wqd, rng, contacts


def test_rigid_step_matches_the_reference(taped):
    model, solver, control, states, loss, wq, wqd, rng, contacts = taped
    rollout = RigidRollout(solver, DT, STEPS, contacts)
    X, V, trajectory = rollout.run(states[0].body_q.numpy(), states[0].body_qd.numpy(), default_params(solver, control))
    for n, (Xn, Vn) in enumerate(trajectory):
        np.testing.assert_allclose(states[n + 1].body_q.numpy(), Xn, atol=STATE_ATOL)
        np.testing.assert_allclose(states[n + 1].body_qd.numpy(), Vn, atol=STATE_ATOL / DT)


def test_rigid_gradients_match_float64_finite_differences(taped, record_property):
    model, solver, control, states, loss, wq, wqd, rng, contacts = taped
    rollout = RigidRollout(solver, DT, STEPS, contacts)
    P0 = default_params(solver, control)
    X0 = states[0].body_q.numpy().astype(np.float64)
    V0 = states[0].body_qd.numpy().astype(np.float64)

    _, _, unperturbed = rollout.run(X0, V0, P0)

    def L(X=X0, V=V0, P=P0):
        XN, VN, _ = rollout.run(X, V, P, guesses=unperturbed)  # Newton from the unperturbed roots: the same roots
        return float((XN * wq).sum() + (VN * wqd).sum())

    eps = CONTACT_FD_EPS if _has_contacts(solver) else FD_EPS

    def central(fn):
        return (fn(eps) - fn(-eps)) / (2.0 * eps)

    def param(name, d):
        return lambda e: L(P={**P0, name: P0[name] + e * d})

    checks = {}
    # body_q: a shift of every body and a rotation exp(e ω) q of each (the tangent of the unit quaternion)
    nb = model.body_count
    dp, omega = rng.normal(size=(nb, 3)), rng.normal(size=(nb, 3))

    def moved(e):
        X = X0.copy()
        X[:, :3] += e * dp
        for b in range(nb):
            X[b, 3:] = qmul(qexp(e * omega[b]), X0[b, 3:])
        return L(X=X)

    g = states[0].body_q.grad.numpy().astype(np.float64)
    dq = np.array([0.5 * qmul(np.concatenate([omega[b], [0.0]]), X0[b, 3:]) for b in range(nb)])
    checks["body_q"] = ((g[:, :3] * dp).sum() + (g[:, 3:] * dq).sum(), central(moved))
    d = rng.normal(size=(nb, 6))
    checks["body_qd"] = ((states[0].body_qd.grad.numpy() * d).sum(), central(lambda e: L(V=V0 + e * d)))
    families = [("body_mass", model.body_mass, "mass"), ("gravity", model.gravity, "gravity")]
    if solver.rigid.joints.axis_count:  # drives
        families += [
            ("joint_target_ke", model.joint_target_ke, "ke"),
            ("joint_target_kd", model.joint_target_kd, "kd"),
            ("joint_target_q", control.joint_target_q, "target_q"),
            ("joint_target_qd", control.joint_target_qd, "target_qd"),
        ]
    families.append(("joint_f", control.joint_f, "joint_f"))
    if _has_contacts(solver):
        families += [
            ("shape_material_mu", model.shape_material_mu, "shape_mu"),
            ("shape_material_ke", model.shape_material_ke, "shape_ke"),
            ("shape_material_kd", model.shape_material_kd, "shape_kd"),
        ]
    for name, array, key in families:
        d = rng.normal(size=P0[key].shape)
        checks[name] = ((array.grad.numpy() * d).sum(), central(param(key, d)))
    # inertia: the forward reads body_inertia and body_inv_inertia; d(I⁻¹) = −I⁻¹ dI I⁻¹
    d = rng.normal(size=(nb, 3, 3)) * 1e-3
    d = d + d.transpose(0, 2, 1)
    inv = np.linalg.inv(P0["inertia"])
    g_inertia = model.body_inertia.grad.numpy().astype(np.float64)
    g_inverse = model.body_inv_inertia.grad.numpy().astype(np.float64)
    adjoint = (g_inertia * d).sum() - (g_inverse * (inv @ d @ inv)).sum()
    checks["body_inertia"] = (adjoint, central(param("inertia", d)))

    worst = 0.0
    for name, (adj, fd) in checks.items():
        rel = abs(adj - fd) / abs(fd)
        worst = max(worst, rel)
        print(f"{name:16s} adjoint {adj: .6e}  fd {fd: .6e}  relative {rel:.1e}")
        record_property(f"{name}_relative_error", rel)
        assert abs(fd) > 1e-6, f"{name}: the finite difference is ~0; the check would be empty"
        assert rel < GRADIENT_RTOL, f"{name}: adjoint {adj} vs float64 finite difference {fd}"
    record_property("worst_relative_error", worst)


def test_each_rigid_adjoint_term_matters():
    """Leaving each term out of the backward moves some gradient family by ≥ 10 % (2-link arm: its
    drives keep M regular with the inertia rows left out; gravity along the arm on a 4 kg payload at
    10 Hz, so the joints' load along their lever arms (the multipliers' curvature λ·r) is comparable
    to the inertia over a step)."""
    rng = np.random.default_rng(5)
    model = _scene(free_body=False, payload=4.0, up_axis="X")
    solver = newton_vbd.SolverVBD(model, config=VBDConfig(iterations=ITERATIONS))
    control = _control(model, rng, joint_f=True)
    weights, _, _ = _weights(model, rng)
    tape, loss, states = _taped(model, solver, control, weights, dt=DROP_DT)

    def families():
        arrays = {
            "body_q": states[0].body_q,
            "body_qd": states[0].body_qd,
            "body_mass": model.body_mass,
            "body_inertia": model.body_inertia,
            "joint_target_q": control.joint_target_q,
            "joint_target_ke": model.joint_target_ke,
            "joint_f": control.joint_f,
        }
        return {name: a.grad.numpy().astype(np.float64).ravel().copy() for name, a in arrays.items()}

    full = families()
    adjoint = solver.adjoint
    for term in [t for t in adjoint.TERMS if t not in ("limits", "contacts")]:  # none here: the next test
        tape.zero()
        adjoint.drop(term)
        tape.backward(loss)
        adjoint.drop(term, dropped=False)
        dropped = families()
        change = {
            name: np.linalg.norm(dropped[name] - full[name]) / max(np.linalg.norm(full[name]), 1e-30) for name in full
        }
        name = max(change, key=change.get)
        print(f"without {term}: {name} moves {change[name]:.2f}")
        assert change[name] >= DROP_MIN_CHANGE, f"dropping {term} moved no family by 10 %: {change}"
    tape.zero()
    tape.backward(loss)
    for name, g in families().items():
        np.testing.assert_array_equal(g, full[name], err_msg=f"{name}: the backward is not repeatable")


def test_unsupported_rigid_part_is_named():
    """A D6 with two free angles (a universal joint) is not differentiated yet: the error names it."""
    DOF = newton.ModelBuilder.JointDofConfig
    b = newton.ModelBuilder()
    body = b.add_link(mass=1.0, inertia=wp.mat33(*np.diag([0.01, 0.01, 0.01]).flatten()))
    joint = b.add_joint_d6(-1, body, angular_axes=[DOF(axis=(1.0, 0.0, 0.0)), DOF(axis=(0.0, 1.0, 0.0))])
    b.add_articulation([joint])
    model = b.finalize("cpu", requires_grad=True)
    solver = newton_vbd.SolverVBD(model, config=VBDConfig(iterations=2))
    s0, s1 = model.state(requires_grad=True), model.state(requires_grad=True)
    with wp.Tape(), pytest.raises(NotImplementedError, match="D6 joints with two free angular axes"):
        solver.step(s0, s1, None, None, DT)


def test_captured_rigid_forward_and_backward_replay_the_direct_gradients():
    """Forward and backward of 3 taped steps captured as one CPU graph (Newton's diffsim pattern) and
    replayed twice (tape.zero() between) give the direct run's gradients bit for bit: the backward
    launches kernels only (its dense solves decide nothing on the host)."""
    runs = []
    for captured in (False, True):
        rng = np.random.default_rng(7)
        model = _scene(free_body=False)
        solver = newton_vbd.SolverVBD(model, config=VBDConfig(iterations=20))
        control = _control(model, rng, joint_f=True)
        weights, _, _ = _weights(model, rng)
        states = [model.state(requires_grad=True) for _ in range(STEPS + 1)]
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()

        def forward_backward(tape=tape, states=states, loss=loss, solver=solver, control=control, weights=weights):
            with tape:
                for n in range(STEPS):
                    solver.step(states[n], states[n + 1], control, None, DT)
                wp.launch(_loss, model.body_count, [states[-1].body_q, states[-1].body_qd, *weights], [loss])
            tape.backward(loss)

        if not captured:
            forward_backward()
            runs.append([(states[0].body_q.grad.numpy().copy(), control.joint_target_q.grad.numpy().copy())])
            continue
        with wp.ScopedCapture(device="cpu") as capture:  # records the launches; the CPU runs none yet
            forward_backward()
        # What a step carries to the next (the joints' warm-started multipliers, windings): each replay
        # starts from the direct run's, so the forward, not only the backward, repeats bit for bit.
        start = [wp.clone(a) for a in solver._carried_state()]
        replays = []
        for _ in range(2):
            for a, saved in zip(solver._carried_state(), start, strict=True):
                wp.copy(a, saved)
            tape.zero()
            loss.zero_()
            wp.capture_launch(capture.graph)
            replays.append((states[0].body_q.grad.numpy().copy(), control.joint_target_q.grad.numpy().copy()))
        runs.append(replays)
    (direct,), replays = runs
    assert np.abs(direct[0]).max() > 0.0 and np.abs(direct[1]).max() > 0.0
    for i, (q_grad, target_grad) in enumerate(replays):
        print("replay", i, np.abs(q_grad - direct[0]).max())
        np.testing.assert_array_equal(q_grad, direct[0])
        np.testing.assert_array_equal(target_grad, direct[1])


@pytest.mark.parametrize("term", ["limits", "contacts"])
def test_limit_and_contact_terms_matter(term):
    """In the limited scene (both limits pushing over the 3 steps) and the stacked boxes, leaving the
    limits' or the contacts' rows out of the backward moves some family by ≥ 10 %."""
    rng = np.random.default_rng(3)
    model = _limited() if term == "limits" else _stacked()
    solver = newton_vbd.SolverVBD(model, config=VBDConfig(iterations=ITERATIONS))
    control = _control(model, rng, joint_f=False)
    contacts = None
    if term == "limits":
        control.joint_target_q.assign(np.array([-0.05, -0.1], np.float32))
    else:
        pipeline = newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
        pipeline.collide(model.state(), contacts)
    weights, _, _ = _weights(model, rng)
    tape, loss, states = _taped(model, solver, control, weights, contacts=contacts)
    arrays = (states[0].body_q, states[0].body_qd, model.body_mass, model.gravity)
    full = [a.grad.numpy().astype(np.float64).copy() for a in arrays]
    tape.zero()
    solver.adjoint.drop(term)
    tape.backward(loss)
    dropped = [a.grad.numpy().astype(np.float64) for a in arrays]
    change = max(np.linalg.norm(d - f) / np.linalg.norm(f) for d, f in zip(dropped, full, strict=True))
    print(f"without {term}: {change:.2f}")
    assert change >= DROP_MIN_CHANGE


def test_a_solver_owned_pipeline_records_its_contacts():
    """The stacked boxes with the solver's own pipeline (step(contacts=None), detected at each step's
    start) differentiate as with the same pipeline run by the caller before each step: the taped
    steps record the owned buffer's contacts (not the None passed), bit for bit."""
    grads = []
    for owned in (False, True):
        model = _stacked()
        pipeline = newton.CollisionPipeline(model)
        config = VBDConfig(iterations=ITERATIONS)
        solver = newton_vbd.SolverVBD(model, config=config, collision_pipeline=pipeline if owned else None)
        contacts = None if owned else pipeline.contacts()
        weights, _, _ = _weights(model, np.random.default_rng(3))
        states = [model.state(requires_grad=True) for _ in range(STEPS + 1)]
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        for n in range(STEPS):
            if not owned:
                pipeline.collide(states[n], contacts)
            with tape:
                solver.step(states[n], states[n + 1], None, contacts, DT)
        with tape:
            wp.launch(_loss, model.body_count, [states[-1].body_q, states[-1].body_qd, *weights], [loss])
        tape.backward(loss)
        assert _has_contacts(solver)
        grads.append([a.grad.numpy().copy() for a in (states[0].body_q, states[0].body_qd, model.shape_material_mu)])
    assert np.abs(grads[0][1]).max() > 0.0 and np.abs(grads[0][2]).max() > 0.0
    for a, b in zip(*grads, strict=True):
        np.testing.assert_array_equal(a, b)
