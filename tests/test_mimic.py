"""Joint-owned mimics (newton_vbd.rigid.mimic) against the closed-form minimizer of the step.

With no gravity and bodies at rest, one implicit-Euler step from a mismatch C₀ of the relation
q_F = c₀ + c₁ q_R is the inertia-weighted projection onto it: minimize ½ Σ m_b/h² Δ_b² over the
coordinates' changes subject to the (here linear) relation. Both scenes turn or slide their bodies
about fixed axes through their COMs, so the coordinates are exactly the bodies' translations and
rotation angles, and the projection is closed-form.
"""

import newton
import numpy as np
import warp as wp

import newton_vbd

DT = 1.0 / 60.0
INERTIA = (0.02, 0.03, 0.05)  # [kg·m²] body-frame diagonal; the hinges turn about z
MASS = 2.0  # [kg]


def _link(builder):
    return builder.add_link(mass=MASS, inertia=wp.mat33(np.diag(INERTIA).astype(np.float32)))


def _step(model, iterations=10, steps=1, kinematic_rate=None):
    solver = newton_vbd.SolverVBD(model, iterations=iterations)
    s0, s1 = model.state(), model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    for _ in range(steps):
        solver.step(s0, s1, None, None, DT)
        s0, s1 = s1, s0
    q = wp.empty_like(model.joint_q)
    qd = wp.empty_like(model.joint_qd)
    newton.eval_ik(model, s0, q, qd)
    return q.numpy().astype(np.float64)


C0, C1 = 0.1, -1.5  # the lead screw: q_F = 0.1 − 1.5 q_R
Q0 = np.array([0.35, -0.405])  # a 0.02 m mismatch


def _lead_screw(coeffs=(C0, C1), q0=Q0, kinematic_screw=False):
    """A slider (the nut, joint 1) mimics a hinge (the screw, joint 0) by ``coeffs``, both at rest at
    ``q0`` (None: at 0); the screw kinematic if ``kinematic_screw``."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    screw, nut = _link(b), _link(b)
    j_r = b.add_joint_revolute(-1, screw, axis=newton.Axis.Z)
    j_f = b.add_joint_prismatic(-1, nut, axis=newton.Axis.X)
    b.add_articulation([j_r, j_f])
    if kinematic_screw:
        b.body_flags[screw] = int(newton.BodyFlags.KINEMATIC)
    b.set_joint_mimic(j_f, j_r, coeffs=coeffs)
    b.color()
    model = b.finalize("cpu")
    if q0 is not None:
        model.joint_q.assign(np.asarray(q0, np.float32))
    return model


def _projection(q0):
    """The step's minimizer from rest: q0 projected onto the relation, weighted by m and I_zz."""
    mismatch = q0[1] - C0 - C1 * q0[0]
    w_f, w_r = 1.0 / MASS, C1**2 / INERTIA[2]
    return q0 + mismatch * np.array([C1 / INERTIA[2], -1.0 / MASS]) / (w_f + w_r)


def test_slider_follows_hinge_at_the_step_minimizer():
    """A slider mimics a hinge (a lead screw) from a 0.02 m mismatch: after one step the relation holds
    and the split is the projection weighted by m and I_zz."""
    q = _step(_lead_screw())
    assert abs(q[1] - C0 - C1 * q[0]) < 1e-5
    np.testing.assert_allclose(q, _projection(Q0), atol=2e-5)


def test_mimic_reads_joint_enabled_every_step():
    """``model.joint_enabled`` switched at run time switches the mimic, as Newton's projection reads it: a
    solver built with the follower joint off leaves the mismatch (bodies at rest, no forces) until
    the joint is switched on, then takes the projection; one built with it on and switched off
    before its step leaves the mismatch too."""
    model = _lead_screw()
    enabled = model.joint_enabled.numpy()
    enabled[1] = False
    model.joint_enabled.assign(enabled)
    solver = newton_vbd.SolverVBD(model, iterations=10)
    s0, s1 = model.state(), model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    q, qd = wp.empty_like(model.joint_q), wp.empty_like(model.joint_qd)

    def step():
        solver.step(s0, s1, None, None, DT)
        s0.assign(s1)
        newton.eval_ik(model, s0, q, qd)
        return q.numpy().astype(np.float64)

    np.testing.assert_allclose(step(), Q0, atol=1e-6)
    enabled[1] = True
    model.joint_enabled.assign(enabled)
    np.testing.assert_allclose(step(), _projection(Q0), atol=2e-5)

    model = _lead_screw()
    solver = newton_vbd.SolverVBD(model, iterations=10)
    model.joint_enabled.assign(np.array([True, False]))
    s0, s1 = model.state(), model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    np.testing.assert_allclose(step(), Q0, atol=1e-6)


def test_hinge_on_hinge_mimic_couples_a_shared_body():
    """The follower hinge's parent is the reference hinge's child (one body at two ends of the row):
    q_F = θ_c − θ_a = 0.2 + 0.5 θ_a. From θ_a = 0.3, θ_c = 0.9 (C₀ = 0.25 rad) the converged step (100 sweeps) is the
    projection (two adjacent bodies converge slowly: |C| 1.3e-3 after 4 sweeps, 3.6e-4 after 10)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    a, c = _link(b), _link(b)
    j_r = b.add_joint_revolute(-1, a, axis=newton.Axis.Z)
    j_f = b.add_joint_revolute(a, c, axis=newton.Axis.Z)
    b.add_articulation([j_r, j_f])
    c0, c1 = 0.2, 0.5
    b.set_joint_mimic(j_f, j_r, coeffs=(c0, c1))
    b.color()
    model = b.finalize("cpu")
    q0 = np.array([0.3, 0.6])  # θ_a, θ_c − θ_a
    model.joint_q.assign(q0.astype(np.float32))
    q = _step(model, iterations=100)
    # absolute angles: C = θ_c − (1 + c₁) θ_a − c₀, so Δθ_a ∝ (1 + c₁)/I, Δθ_c ∝ −1/I
    mismatch = q0[1] - c0 - c1 * q0[0]
    inv_i = 1.0 / INERTIA[2]
    weights = np.array([(1.0 + c1) * inv_i, -inv_i]) / ((1.0 + c1) ** 2 * inv_i + inv_i)
    theta = np.array([q0[0], q0[0] + q0[1]]) + mismatch * weights
    assert abs(q[1] - c0 - c1 * q[0]) < 1e-5
    np.testing.assert_allclose([q[0], q[0] + q[1]], theta, atol=2e-5)


def test_follower_tracks_a_kinematic_reference():
    """A kinematic reference hinge turning at 2 rad/s drives a slider (c₁ = 0.05 m/rad): the slider
    sits on c₀ + c₁ θ_R(t) at every step end while the reference keeps its prescribed motion."""
    c0, c1 = 0.0, 0.05
    model = _lead_screw((c0, c1), q0=None, kinematic_screw=True)
    model.joint_qd.assign(np.array([2.0, 0.0], np.float32))
    q = _step(model, iterations=4, steps=12)
    theta = 2.0 * 12 * DT
    np.testing.assert_allclose(q[0], theta, atol=1e-5)
    np.testing.assert_allclose(q[1], c0 + c1 * theta, atol=2e-5)


def test_hinge_mimic_keeps_the_turns_past_pi():
    """A kinematic reference hinge turning at 2 rad/s for 2.5 s (to 5 rad, past π) drives a hinge at half
    its angle: the follower ends at 2.5 rad; measured the short way, the reference's −1.28 rad would
    have sent it to −0.64 rad."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    reference, follower = _link(b), _link(b)
    j_r = b.add_joint_revolute(-1, reference, axis=newton.Axis.Z)
    j_f = b.add_joint_revolute(-1, follower, axis=newton.Axis.Z)
    b.add_articulation([j_r, j_f])
    b.body_flags[reference] = int(newton.BodyFlags.KINEMATIC)
    b.set_joint_mimic(j_f, j_r, coeffs=(0.0, 0.5))
    b.color()
    model = b.finalize("cpu")
    model.joint_qd.assign(np.array([2.0, 0.0], np.float32))
    q = _step(model, iterations=4, steps=150)
    theta = 2.0 * 150 * DT
    turns = np.angle(np.exp(1j * (q - [theta, 0.5 * theta])))  # modulo 2π: eval_ik may keep turns or not
    np.testing.assert_allclose(turns, 0.0, atol=1e-4)
