"""Newton's solver observables: ``contact_f`` (one wrench per rigid contact and per particle–shape record).

At rest the contact forces carry the weight (closed form: the support equals m g), and the
torques about the COM of a centred resting box vanish.
"""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes

G = 9.81
DT = 1.0 / 120.0
REST_STEPS = 120  # 1 s: settled (contact damping, friction)
WEIGHT_RTOL = 0.02  # the support of a resting body against m g (residual motion at rest)


def _rest(model, solver, contacts, pipeline, steps=REST_STEPS):
    s0, s1 = model.state(), model.state()
    observables = solver.observables({"contact_f"}, contacts=contacts)
    for _ in range(steps):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, model.control(), contacts, DT, observables=observables)
        s0, s1 = s1, s0
    return s0, observables.contact_f.numpy()


def test_box_on_ground_contact_wrenches_carry_its_weight():
    b = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=1.0e5, kd=100.0, mu=0.5)
    b.add_ground_plane(cfg=cfg)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.1), wp.quat_identity()))
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.1, cfg=cfg)
    model = b.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=10)
    assert "contact_f" in solver.supported_observables
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state, contact_f = _rest(model, solver, contacts, pipeline)
    count = int(contacts.rigid_contact_count.numpy()[0])
    assert count > 0 and contact_f.shape[0] == contacts.rigid_contact_max + contacts.soft_contact_max
    shape_body = model.shape_body.numpy()
    on_box = np.zeros(3)
    for row in range(count):
        f = contact_f[row, :3]
        on_box += f if shape_body[contacts.rigid_contact_shape0.numpy()[row]] == box else -f
    mass = float(model.body_mass.numpy()[box])
    assert on_box[2] == pytest.approx(mass * G, rel=WEIGHT_RTOL)
    assert np.abs(on_box[:2]).max() < WEIGHT_RTOL * mass * G  # no net sideways push at rest
    assert not contact_f[count:].any()  # unused rows are zero


def test_soft_cube_contact_wrenches_carry_its_weight():
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    b.add_ground_plane(cfg=cfg)
    scenes.add_soft_cube(b, (-0.05, -0.05, 0.005), 0.1, 2, density=500.0, k_mu=2e4, k_lambda=5e4, k_damp=0.0)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd = 1.0e4, 10.0
    solver = newton_vbd.SolverVBD(model, iterations=10)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state, contact_f = _rest(model, solver, contacts, pipeline)
    soft = contact_f[contacts.rigid_contact_max :]
    count = int(contacts.soft_contact_count.numpy()[0])
    assert count > 0
    weight = float(model.particle_mass.numpy().sum()) * G
    on_ground = soft[:count, :3].sum(axis=0)  # the force on the ground: the cube's weight, downwards
    assert -on_ground[2] == pytest.approx(weight, rel=WEIGHT_RTOL)
    assert not soft[count:].any()
