"""Accuracy figures of issue 12: ours (``newton_vbd.SolverVBD``) against ``newton.solvers.SolverVBD``
on the same scene, in the same test, both at 60 Hz with 10 iterations.

    arm      a 2-link arm on POSITION drives holds 1 kg at its tip: drive error and drift over 10 s,
             against the float64 static equilibrium k (q* − q) = τ_gravity(q)
    chain    20 links of 0.05 kg under a 10 kg end (the rigid analogue of the paper's Fig. 21):
             the largest anchor separation of any joint
    fingers  two PRISMATIC fingers squeeze a free box (no gravity): the squeeze force against the
             drive's commanded force, and its series-spring closed form

The measured numbers in the docstrings are from this CPU (Warp 1.19, Newton 1.8, float32).
"""

import newton
import numpy as np
import pytest
import warp as wp
from graphs import GraphLoop
from test_joints import _rot, hanging_chain, simulate_chain

import newton_vbd

G = 9.81
FPS = 60
ITERATIONS = 10

# ------------------------------------------------------------------ a 2-link arm holding a load

ARM_LINK = 0.5  # [m]
ARM_LINK_MASS = 1.0  # [kg]
ARM_LOAD = 1.0  # [kg] a 5 cm ball welded (FIXED) to the tip
ARM_TARGETS = (0.2, -0.4)  # [rad] shoulder, elbow: the forearm 0.2 rad below the horizontal
ARM_KE = 1.0e3  # [N·m/rad] ~20 N·m of gravity at the shoulder: ~19 mrad of drive compliance
ARM_KD = 2.0 * np.sqrt(ARM_KE * 2.0)  # [N·m·s/rad] ~critical for the ~2 kg·m² about the shoulder
ARM_SECONDS = 10.0
ARM_SETTLED = 2.0  # [s] drift and the equilibrium error are measured from here on
ARM_EQUILIBRIUM_TOL = 1.0e-5  # [rad] measured ≤ 3.7e-7: the float32 floor of an angle from two poses
ARM_DRIFT_TOL = 5.0e-6  # [rad] peak-to-peak after settling; measured ≤ 5.4e-7 (float32 jitter)
ARM_ERROR_MARGIN = 1.0e-4  # [rad] ours may exceed Newton's drive error by this much (0.5 % of the sag)
ARM_DRIFT_MARGIN = 1.0e-6  # [rad] ... and its drift by this: both sit at the float32 floor (~1e-7 … 1e-6)


def two_link_arm(ke=ARM_KE, kd=ARM_KD):
    """Shoulder on the world at (0, 0, 1), elbow, both REVOLUTE about −y (positive lifts the arm) with
    POSITION drives to ``ARM_TARGETS``, a 1 kg load welded to the tip; built at the targets, with
    ``joint_q`` set to match (Newton's SolverVBD reads its drive offsets from the model's joint_q)."""
    b = newton.ModelBuilder()
    axis = (0.0, -1.0, 0.0)
    absolute = np.cumsum(ARM_TARGETS)
    I_link = ARM_LINK_MASS / 12 * np.diag([5e-3, ARM_LINK**2 + 2.5e-3, ARM_LINK**2 + 2.5e-3])
    joints, parent, pivot = [], -1, np.array([0.0, 0.0, 1.0])
    for i, target in enumerate(ARM_TARGETS):
        rotation = wp.quat_from_axis_angle(wp.vec3(*axis), float(absolute[i]))
        along = np.array([np.cos(absolute[i]), 0.0, np.sin(absolute[i])])
        body = b.add_link(
            xform=wp.transform(wp.vec3(*(pivot + 0.5 * ARM_LINK * along)), rotation),
            mass=ARM_LINK_MASS,
            inertia=wp.mat33(*I_link.flatten()),
        )
        X_p = wp.transform(wp.vec3(*pivot) if parent < 0 else wp.vec3(0.5 * ARM_LINK, 0.0, 0.0), wp.quat_identity())
        X_c = wp.transform(wp.vec3(-0.5 * ARM_LINK, 0.0, 0.0), wp.quat_identity())
        joints.append(
            b.add_joint_revolute(
                parent, body, axis=axis, parent_xform=X_p, child_xform=X_c, target_q=target, target_ke=ke, target_kd=kd
            )
        )
        parent, pivot = body, pivot + ARM_LINK * along
    load = b.add_link(
        xform=wp.transform(wp.vec3(*pivot), rotation),
        mass=ARM_LOAD,
        inertia=wp.mat33(*(0.4 * ARM_LOAD * 0.05**2 * np.eye(3)).flatten()),
    )
    joints.append(
        b.add_joint_fixed(
            parent, load, parent_xform=wp.transform(wp.vec3(0.5 * ARM_LINK, 0.0, 0.0), wp.quat_identity())
        )
    )
    b.joint_q[0], b.joint_q[1] = ARM_TARGETS
    b.add_articulation(joints)
    b.color()  # for newton.solvers.SolverVBD
    return b.finalize("cpu")


def arm_equilibrium(ke=ARM_KE):
    """The float64 static pose: ke (q* − q) = the gravity torque about each joint at q (fixed point)."""
    target = np.array(ARM_TARGETS)
    q = target.copy()
    for _ in range(100):  # contraction ~ τ/ke ≈ 0.02 per sweep
        a = np.cumsum(q)
        elbow = ARM_LINK * np.cos(a[0])  # horizontal offsets from the shoulder [m]
        forearm, tip = elbow + 0.5 * ARM_LINK * np.cos(a[1]), elbow + ARM_LINK * np.cos(a[1])
        tau_shoulder = G * (ARM_LINK_MASS * 0.5 * elbow + ARM_LINK_MASS * forearm + ARM_LOAD * tip)
        tau_elbow = G * (ARM_LINK_MASS * (forearm - elbow) + ARM_LOAD * (tip - elbow))
        q = target - np.array([tau_shoulder, tau_elbow]) / ke
    return q


def simulate_arm(model, solver, seconds=ARM_SECONDS):
    """The two drive angles [rad] after every step (steps, 2), read back with ``newton.eval_ik``."""
    control = model.control()
    joint_q = wp.zeros(model.joint_coord_count, dtype=float, device="cpu")
    joint_qd = wp.zeros(model.joint_dof_count, dtype=float, device="cpu")

    def step(s0, s1):
        solver.step(s0, s1, control, None, 1.0 / FPS)
        newton.eval_ik(model, s1, joint_q, joint_qd)
        return s1, s0

    loop = GraphLoop(step, model.state(), model.state())
    angles = []
    for _ in range(int(round(seconds * FPS))):
        loop.run()
        angles.append(joint_q.numpy()[:2].astype(np.float64))
    return np.array(angles)


def test_two_link_arm_holds_its_load(record_property):
    """1 kg at the tip of two 1 kg, 0.5 m links, POSITION drives (ke 1000 N·m/rad), 10 s from the targets.

    Drive error |q − q*| is mostly the drive's own compliance τ/ke (the float64 equilibrium sags by
    19.23 / 7.17 mrad at shoulder / elbow); the solver's error is the part beyond it, |q − q_eq|.
    Measured: ours |q − q*| = 19.23 / 7.17 mrad, |q − q_eq| ≤ 3.7e-7 rad after 2 s, drift (peak to
    peak, 2 … 10 s) 5.4e-7 / 3.0e-7 rad; Newton's |q − q*| = 43.1 / 21.0 mrad, |q − q_eq| = 23.9 /
    13.9 mrad (it sags 2.2 … 2.9× the drive compliance at 10 iterations and approaches q_eq only with
    more: 2.6 / 1.9 mrad at 40), drift 1.6e-7 / 2.4e-7 rad. Ours ~2 s, Newton's ~4 s of CPU.
    """
    model = two_link_arm()
    target, equilibrium = np.array(ARM_TARGETS), arm_equilibrium()
    settled = slice(int(ARM_SETTLED * FPS), None)
    figures = {}
    for name, solver in (
        ("ours", newton_vbd.SolverVBD(model, iterations=ITERATIONS)),
        ("newton", newton.solvers.SolverVBD(model, iterations=ITERATIONS)),
    ):
        q = simulate_arm(model, solver)[settled]
        figures[name] = dict(
            error=np.abs(q - target).max(axis=0),
            off_equilibrium=np.abs(q - equilibrium).max(axis=0),
            drift=np.ptp(q, axis=0),
        )
        for key, value in figures[name].items():
            record_property(f"{name}_{key}_rad", value.tolist())
        print(
            f"arm {name}: |q − q*| {figures[name]['error'] * 1e3} mrad, "
            f"|q − q_eq| {figures[name]['off_equilibrium']} rad, drift {figures[name]['drift']} rad"
        )
    ours, theirs = figures["ours"], figures["newton"]
    assert np.all(ours["off_equilibrium"] < ARM_EQUILIBRIUM_TOL)
    assert np.all(ours["drift"] < ARM_DRIFT_TOL)
    assert np.all(ours["error"] <= theirs["error"] + ARM_ERROR_MARGIN)
    assert np.all(ours["drift"] <= theirs["drift"] + ARM_DRIFT_MARGIN)


# ------------------------------------------------------------------ a heavy chain of light links

CHAIN_LINKS, CHAIN_LINK_MASS, CHAIN_END_MASS = 20, 0.05, 10.0  # [kg]: 200 : 1 per link
CHAIN_SECONDS = 2.0
NEWTON_CHAIN_MAX = 0.01  # [m] Newton's SolverVBD, measured 8.6 mm (hanging) / 7.9 mm (released at 30°)
OURS_CHAIN_MAX = 0.003  # [m] ours, measured 2.05 mm / 1.95 mm (9.75 mm before the growing joint penalty)
OURS_OVER_NEWTON = 0.5  # measured 0.24× / 0.25× of Newton's peak


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_heavy_chain_of_light_links(tilt_deg, record_property):
    """20 links of 0.05 kg (0.1 m, REVOLUTE) under a 10 kg end, hanging at rest or released at 30°, 2 s:
    the largest anchor separation of any joint over the run.

    Measured (max / final, mm): hanging: ours 2.05 / 0.30, Newton's 8.59 / 5.06; at 30°: ours
    1.95 / 0.69, Newton's 7.90 / 6.19. Before the growing joint penalty
    (``RigidConfig.joint_penalty_growth_*``) ours peaked at 9.75 / 9.04 mm, 1.1× behind Newton's;
    with the earlier defaults (joint_stabilization 0.95, joint_stiffness_cap 10) it did not settle
    at all (the 10 kg end bounced along the chain, 50 mm in 2 s). Ours ~1.3 s, Newton's ~1.6 s of
    CPU per tilt.
    """
    model = hanging_chain(
        links=CHAIN_LINKS, link_mass=CHAIN_LINK_MASS, end_mass=CHAIN_END_MASS, tilt=np.radians(tilt_deg)
    )
    ours = simulate_chain(model, newton_vbd.SolverVBD(model, iterations=ITERATIONS), seconds=CHAIN_SECONDS)
    theirs = simulate_chain(model, newton.solvers.SolverVBD(model, iterations=ITERATIONS), seconds=CHAIN_SECONDS)
    record_property("ours_max_separation_m", ours[0])
    record_property("newton_max_separation_m", theirs[0])
    print(
        f"chain at {tilt_deg}°: ours max {ours[0] * 1e3:.2f} / final {ours[1] * 1e3:.2f} mm, "
        f"Newton's max {theirs[0] * 1e3:.2f} / final {theirs[1] * 1e3:.2f} mm"
    )
    assert theirs[0] < NEWTON_CHAIN_MAX
    assert ours[0] < OURS_CHAIN_MAX
    assert ours[0] < OURS_OVER_NEWTON * theirs[0]


# ------------------------------------------------------------------ prismatic fingers squeezing a box

BOX_HALF = 0.05  # [m] a free 0.5 kg cube between the fingers
FINGER_HALF = 0.02  # [m] finger half thickness along the squeeze
FINGER_MASS = 0.2  # [kg]
FINGER_GAP = 0.03  # [m] finger face to box face at q = 0: contact at q_touch = 0.03
FINGER_PAST = 0.01  # [m] the drive target lies this far past contact
FINGER_KE = 5.0e3  # [N/m] commanded squeeze ke · 0.01 m = 50 N
CONTACT_KE = 1.0e5  # [N/m] per contact point, every shape
FINGER_SECONDS = 3.0
SQUEEZE_RTOL = 1.0e-3  # ours vs the series-spring closed form; measured ≤ 1e-6 (float32 positions)
BALANCE_RTOL = 1.0e-3  # contact force (penetration × k_e) vs drive force on each finger; measured ≤ 2e-5
RATIO_MARGIN = 1.0e-3  # ours may fall short of the commanded force by this much more than Newton's


def finger_pair():
    """A 0.1 m cube at rest at (0, 0, 1), no gravity, two fingers on PRISMATIC joints from the world
    along ∓x driven (POSITION, ~critical damping) to q* = q_touch + 0.01 m; frictionless."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    shape = newton.ModelBuilder.ShapeConfig(ke=CONTACT_KE, kd=0.0, mu=0.0, density=0.0)
    box = b.add_body(
        xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()),
        mass=0.5,
        inertia=wp.mat33(*(0.5 / 6 * (2 * BOX_HALF) ** 2 * np.eye(3)).flatten()),
    )
    b.add_shape_box(box, hx=BOX_HALF, hy=BOX_HALF, hz=BOX_HALF, cfg=shape)
    for side in (-1.0, 1.0):
        start = wp.transform(wp.vec3(side * (BOX_HALF + FINGER_GAP + FINGER_HALF), 0.0, 1.0), wp.quat_identity())
        finger = b.add_link(
            xform=start,
            mass=FINGER_MASS,
            inertia=wp.mat33(*(FINGER_MASS / 6 * (2 * FINGER_HALF) ** 2 * np.eye(3)).flatten()),
        )
        b.add_shape_box(finger, hx=FINGER_HALF, hy=0.04, hz=0.04, cfg=shape)
        b.add_articulation(
            [
                b.add_joint_prismatic(
                    -1,
                    finger,
                    axis=(-side, 0.0, 0.0),
                    parent_xform=start,
                    target_q=FINGER_GAP + FINGER_PAST,
                    target_ke=FINGER_KE,
                    target_kd=2.0 * np.sqrt(FINGER_KE * FINGER_MASS),
                )
            ]
        )
    b.color()
    return b.finalize("cpu")


def contact_force_on(model, contacts, body_q, body):
    """Σ k_e d [N] over the contacts of ``body`` with d = m₀ + m₁ − n · (X₁ p₁ − X₀ p₀) > 0, and how many
    touch: the penalty force of newton_vbd.rigid.contacts (here every normal is ±x)."""
    n = int(contacts.rigid_contact_count.numpy()[0])
    shape_body = model.shape_body.numpy()
    bodies = (
        shape_body[contacts.rigid_contact_shape0.numpy()[:n]],
        shape_body[contacts.rigid_contact_shape1.numpy()[:n]],
    )
    points = contacts.rigid_contact_point0.numpy()[:n], contacts.rigid_contact_point1.numpy()[:n]
    margin = contacts.rigid_contact_margin0.numpy()[:n] + contacts.rigid_contact_margin1.numpy()[:n]
    normal = contacts.rigid_contact_normal.numpy()[:n].astype(np.float64)
    poses = body_q.astype(np.float64)

    def world(side, i):
        X = poses[bodies[side][i]]
        return X[:3] + _rot(X[3:]) @ points[side][i]

    force, touching = 0.0, 0
    for i in range(n):
        if body in (bodies[0][i], bodies[1][i]):
            d = margin[i] - normal[i] @ (world(1, i) - world(0, i))
            if d > 0.0:
                force, touching = force + CONTACT_KE * d, touching + 1
    return force, touching


def test_prismatic_fingers_squeeze_with_the_drive_force(record_property):
    """Fingers driven 10 mm past contact (ke 5000 N/m: a commanded 50 N) squeeze a free box for 3 s.

    The squeeze F is each drive's spring force ke (q* − q) at rest (= its contact force: the fingers and
    the box are at rest, no gravity); the commanded force is ke (q* − q_touch). In series with the four
    contact points of a face (4 k_e) the closed form is F / (ke δ) = 4 k_e / (4 k_e + ke) = 0.98765.
    Measured: ours 0.98765 (contact force from penetration × k_e 49.383 N = drive force 49.383 N);
    Newton's 0.93453: its compliant-ALM contact yields 0.65 mm (k_e · d would be 262 N) where a
    4 × 1e5 N/m penalty yields 0.12 mm. Ours ~1 s, Newton's ~1.5 s of CPU.
    """
    model = finger_pair()
    commanded = FINGER_KE * FINGER_PAST
    ratios = {}
    for name, solver in (
        ("ours", newton_vbd.SolverVBD(model, iterations=ITERATIONS)),
        ("newton", newton.solvers.SolverVBD(model, iterations=ITERATIONS)),
    ):
        pipeline = newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
        control = model.control()

        def step(s0, s1):
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, 1.0 / FPS)
            return s1, s0

        loop = GraphLoop(step, model.state(), model.state())
        loop.run(int(round(FINGER_SECONDS * FPS)))
        body_q = loop.s0.body_q.numpy()
        reach = BOX_HALF + FINGER_GAP + FINGER_HALF
        q = np.array([body_q[1, 0] + reach, reach - body_q[2, 0]], np.float64)  # finger travel [m]
        squeeze = FINGER_KE * (FINGER_GAP + FINGER_PAST - q)
        ratios[name] = squeeze / commanded
        record_property(f"{name}_squeeze_ratio", ratios[name].tolist())
        print(
            f"fingers {name}: squeeze {squeeze} N of {commanded} N commanded, ratio {ratios[name]}, "
            f"box x {body_q[0, 0]:.2e} m"
        )
        if name == "ours":
            for finger in (0, 1):
                contact, touching = contact_force_on(model, contacts, body_q, finger + 1)
                print(f"  finger {finger}: contact force {contact:.4f} N over {touching} points")
                assert touching == 4
                assert contact == pytest.approx(squeeze[finger], rel=BALANCE_RTOL)
            assert abs(body_q[0, 0]) < 1e-6  # squeezed evenly: the box stays centered
    closed_form = 4 * CONTACT_KE / (4 * CONTACT_KE + FINGER_KE)
    np.testing.assert_allclose(ratios["ours"], closed_form, rtol=SQUEEZE_RTOL)
    assert np.all(1.0 - ratios["ours"] <= 1.0 - ratios["newton"] + RATIO_MARGIN)
