"""Contacts on the GPU: a captured step equals a direct one, scenes stay sane, cost per step.

    python benchmarks/contacts_gpu.py [device]   # default cuda:0; contacts_gpu.json into $OUT, else benchmarks/out

Scenes (the CPU test scenes of tests/test_contacts.py): a soft cube dropped on the ground
(particle–shape contacts from Newton's CollisionPipeline) and a 10×10 cloth folding onto itself
(self-contact). Per scene: one step direct vs replayed from a CUDA graph (max |Δx|; atomics make
the order of contact slots, hence the last bits, device-scheduled), then 1 s of simulation
(no NaN, penetration), then the time per step of the graph (collide + step); the cube also
without its ground and the fold without self-contact, for the cost of the contacts.
"""

import json
import os
import sys
import time

import newton
import numpy as np
import warp as wp

import newton_vbd

wp.config.quiet = True


def cube_on_ground(device, contacts=True):
    b = newton.ModelBuilder()
    if contacts:
        cfg = b.default_shape_cfg.copy()
        cfg.ke, cfg.kd, cfg.mu = 1.0e5, 10.0, 0.5
        b.add_ground_plane(cfg=cfg)
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 0.1),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=3,
        dim_y=3,
        dim_z=3,
        cell_x=0.05,
        cell_y=0.05,
        cell_z=0.05,
        density=1000.0,
        k_mu=1e5,
        k_lambda=1e5,
        k_damp=1e-2,
        particle_radius=0.005,
    )
    model = b.finalize(device)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e5, 10.0, 0.5
    return model, {"iterations": 10}, 1.0 / 240.0, None


def cloth_fold(device, contacts=True):
    r = 0.01
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 1.0, 0.5
    b.add_ground_plane(cfg=cfg)
    b.add_cloth_grid(
        pos=wp.vec3(-0.25, -0.25, r),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=10,
        dim_y=10,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        tri_ke=1e3,
        tri_ka=1e3,
        tri_kd=1e-2,
        edge_ke=1e-3,
        edge_kd=0.0,
        particle_radius=r,
    )
    model = b.finalize(device)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 1.0, 0.5
    rest = model.particle_q.numpy()
    q = rest.copy()
    upper = rest[:, 1] > 1e-6
    angle = np.deg2rad(110.0)
    q[upper, 1], q[upper, 2] = rest[upper, 1] * np.cos(angle), r + rest[upper, 1] * np.sin(angle)
    return model, {"iterations": 10, "self_contact": contacts}, 1.0 / 600.0, q


def run(scene, device, contacts_on=True):
    model, config, dt, q0 = scene(device, contacts_on)
    out = {}
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    direct, captured = newton_vbd.SolverVBD(model, **config), newton_vbd.SolverVBD(model, **config)
    state = model.state()
    if q0 is not None:
        state.particle_q.assign(q0)
    pipeline.collide(state, contacts)
    a, b = model.state(), model.state()
    direct.step(state, a, None, contacts, dt)
    with wp.ScopedCapture(device=device) as capture:
        captured.step(state, b, None, contacts, dt)
    b.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    out["capture_max_abs_diff_m"] = float(np.abs(a.particle_q.numpy() - b.particle_q.numpy()).max())

    s0, s1 = model.state(), model.state()
    if q0 is not None:
        s0.particle_q.assign(q0)
    solver = newton_vbd.SolverVBD(model, **config)

    def substep():
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, dt)
        wp.copy(s0.particle_q, s1.particle_q)
        wp.copy(s0.particle_qd, s1.particle_qd)

    substep()
    with wp.ScopedCapture(device=device) as capture:
        substep()
    steps = int(round(1.0 / dt))
    lowest = np.inf
    for _ in range(steps):
        wp.capture_launch(capture.graph)
        lowest = min(lowest, float(s0.particle_q.numpy()[:, 2].min()))
    q = s0.particle_q.numpy()
    radius = float(model.particle_radius.numpy().min())
    out.update(
        finite=bool(np.isfinite(q).all()), ground_penetration_m=radius - lowest, overflow=solver.contact_overflow()
    )
    wp.synchronize_device(device)
    start = time.perf_counter()
    for _ in range(200):
        wp.capture_launch(capture.graph)
    wp.synchronize_device(device)
    out["ms_per_step"] = 1e3 * (time.perf_counter() - start) / 200
    return out


def main():
    device = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
    wp.init()
    results = {"device": wp.get_device(device).name}
    for name, scene, on in (
        ("cube_on_ground", cube_on_ground, True),
        ("cube_in_the_air", cube_on_ground, False),
        ("cloth_fold", cloth_fold, True),
        ("cloth_fold_no_self_contact", cloth_fold, False),
    ):
        results[name] = run(scene, device, on)
        print(name, results[name], flush=True)
    folder = os.environ.get("OUT") or os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "contacts_gpu.json")
    with open(path, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
