"""Gradients of coupled soft–rigid steps (issue 31, items 1–2, stage B): backward time per step
against forward time per step.

    python benchmarks/coupled_adjoint.py             # CPU: 2×2×1- and 3×3×1-cell pads, the cube on the box
    python benchmarks/coupled_adjoint.py --cells 2,3,4 --iterations 50,200 --device cuda:0
    python benchmarks/coupled_adjoint.py --cells 2 --joints slider,hinge   # the pad's box on a driven joint

A tet pad of ``cells``×``cells``×1 cells whose bottom layer is softly attached to a free box, thrown
and spinning under gravity (``tests/test_coupled_gradients.py``'s scene), runs ``--steps`` steps of
1/60 s three ways: plain (the forward alone), inside a ``wp.Tape`` (forward + the record's copies),
and ``tape.backward`` of a loss on the last positions, velocities and the box's pose
(newton_vbd.adjoint.coupled: 3 × particles residual-adjoint launches to build the dense KKT, one
float64 LU on one thread). Times are the fastest of ``--repeats`` runs after a warm-up.
"""

from __future__ import annotations

import argparse
import time

import newton
import numpy as np
import warp as wp

import newton_vbd

wp.config.quiet = True


def pad(cells: int, device, joint: str = "free"):
    """``joint``: the box free, on a prismatic joint along x to the world ("slider") or hanging from a
    hinge about y 0.25 m above it ("hinge"), position-driven (``tests/test_coupled_gradients.py``'s)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    pose = wp.transform((0.025 * cells, 0.025 * cells, 0.95), wp.quat_identity())
    add = b.add_body if joint == "free" else b.add_link
    box = add(xform=pose, mass=0.5, inertia=wp.mat33(np.diag([2.0e-3, 2.0e-3, 3.0e-3])), lock_inertia=True)
    b.body_qd[box] = (0.1, -0.05, 0.2, 0.3, -0.2, 0.4)
    if joint == "slider":
        b.body_qd[box] = (0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
        drive = {"target_ke": 60.0, "target_kd": 2.0, "actuator_mode": newton.JointTargetMode.POSITION}
        b.add_articulation([b.add_joint_prismatic(-1, box, axis=(1.0, 0.0, 0.0), parent_xform=pose, **drive)])
    elif joint == "hinge":
        b.body_qd[box] = (-0.25, 0.0, 0.0, 0.0, 1.0, 0.0)
        drive = {"target_ke": 5.0, "target_kd": 0.2, "actuator_mode": newton.JointTargetMode.POSITION}
        pivot = wp.vec3(0.0, 0.0, 0.25)
        parent = wp.transform(wp.transform_get_translation(pose) + pivot, wp.quat_identity())
        child = wp.transform(pivot, wp.quat_identity())
        j = b.add_joint_revolute(-1, box, axis=(0.0, 1.0, 0.0), parent_xform=parent, child_xform=child, **drive)
        b.add_articulation([j])
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.3),
        dim_x=cells,
        dim_y=cells,
        dim_z=1,
        cell_x=0.05,
        cell_y=0.05,
        cell_z=0.05,
        density=500.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=1.0e-2,
    )
    q = np.array(b.particle_q)
    X_inv = wp.transform_inverse(b.body_q[box])
    for p in np.flatnonzero(q[:, 2] < 1.0 + 1.0e-6):
        b.add_attachment_particle_body(
            int(p), box, body_point=wp.transform_point(X_inv, wp.vec3(*q[p])), stiffness=300.0, damping=0.5
        )
    b.color()
    return b.finalize(device=device, requires_grad=True)


def cube_on_box(device):
    """``tests/test_coupled_gradients.py``'s second scene: a 27-particle soft cube on a free box that
    slides and turns under it, pushed up (``body_f``): 9 body–particle contacts with sliding friction."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 0.0, 0.5
    box = b.add_body(
        xform=wp.transform((0.0, 0.0, 0.9), wp.quat_identity()),
        mass=2.0,
        inertia=wp.mat33(np.diag([0.01, 0.01, 0.015])),
        lock_inertia=True,
    )
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.05, cfg=cfg)
    b.body_qd[box] = (2.0, 0.0, 0.3, 0.0, 0.0, 0.2)
    b.add_soft_grid(
        pos=wp.vec3(-0.05, -0.05, 0.954),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=2,
        dim_z=2,
        cell_x=0.05,
        cell_y=0.05,
        cell_z=0.05,
        density=1000.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=1.0e-2,
        particle_radius=0.005,
    )
    b.color()
    model = b.finalize(device=device, requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 0.0, 0.5
    return model


@wp.kernel
def _loss(q: wp.array[wp.vec3], qd: wp.array[wp.vec3], body_q: wp.array[wp.transform], loss: wp.array[float]):
    i = wp.tid()
    value = q[i][2] + 0.1 * qd[i][0]
    if i < body_q.shape[0]:
        value += body_q[i][0] + body_q[i][3]
    wp.atomic_add(loss, 0, value)


def run(cells: int, iterations: int, steps: int, repeats: int, device, joint: str = "free") -> dict:
    """``cells`` 0: the cube on the box (its contacts detected once per step before the timed runs)."""
    model = pad(cells, device, joint) if cells else cube_on_box(device)
    solver = newton_vbd.SolverVBD(model, iterations=iterations)
    states = [model.state(requires_grad=True) for _ in range(steps + 1)]
    detected = [None] * steps
    if not cells:
        pipeline = newton.CollisionPipeline(model)
        detected = [pipeline.contacts() for _ in range(steps)]
        push = np.array([[0.0, 0.0, 70.0, 0.0, 0.0, 0.0]], dtype=np.float32)
        for k in range(steps):
            states[k].body_f.assign(push)
            pipeline.collide(states[k], detected[k])
            solver.step(states[k], states[k + 1], None, detected[k], 1.0 / 60.0)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    best = {"plain": np.inf, "taped": np.inf, "backward": np.inf}
    for _ in range(repeats + 1):  # the first: warm-up (compiles)
        wp.synchronize_device(device)
        t = time.perf_counter()
        for k in range(steps):
            solver.step(states[k], states[k + 1], None, detected[k], 1.0 / 60.0)
        wp.synchronize_device(device)
        plain = time.perf_counter() - t
        tape = wp.Tape()
        t = time.perf_counter()
        with tape:
            for k in range(steps):
                solver.step(states[k], states[k + 1], None, detected[k], 1.0 / 60.0)
            s = states[-1]
            wp.launch(_loss, dim=model.particle_count, inputs=[s.particle_q, s.particle_qd, s.body_q], outputs=[loss])
        wp.synchronize_device(device)
        taped = time.perf_counter() - t
        t = time.perf_counter()
        tape.backward(loss)
        wp.synchronize_device(device)
        backward = time.perf_counter() - t
        for name, value in (("plain", plain), ("taped", taped), ("backward", backward)):
            best[name] = min(best[name], value)
        tape.zero()
    unknowns = solver.adjoint.n
    return {"particles": model.particle_count, "unknowns": unknowns, **{k: 1e3 * v / steps for k, v in best.items()}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cells", default="2,3,0", help="pads of these cells; 0: the cube on the box")
    parser.add_argument("--iterations", default="50,200")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--joints", default="free", help="the pads' box: free, slider, hinge (comma-separated)")
    args = parser.parse_args()
    header = ("scene", "particles", "KKT unknowns", "iterations", "forward ms/step", "taped forward ms/step")
    header += ("backward ms/step", "backward / forward")
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    for cells in (int(c) for c in args.cells.split(",")):
        for joint in args.joints.split(",") if cells else ["free"]:
            for iterations in (int(i) for i in args.iterations.split(",")):
                r = run(cells, iterations, args.steps, args.repeats, args.device, joint)
                name = f"{cells}×{cells}×1 pad" if cells else "cube on box"
                name += f" on a {joint}" if joint != "free" else ""
                print(
                    f"| {name} | {r['particles']} | {r['unknowns']} | {iterations} | {r['plain']:.1f} | "
                    f"{r['taped']:.1f} | {r['backward']:.1f} | {r['backward'] / r['plain']:.2f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
