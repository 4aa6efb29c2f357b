"""Gradients of rigid steps (issue 31, item 1): backward time per step against forward time per step.

    python benchmarks/rigid_adjoint.py                       # CPU: 2- and 6-link driven chains
    python benchmarks/rigid_adjoint.py --links 2,12 --iterations 10,50 --device cuda:0

A chain of ``links`` bodies on driven hinges (POSITION_VELOCITY drives, gravity), every other joint
a driven rail, runs ``--steps`` steps of 1/60 s three ways: plain (the forward alone), inside a
``wp.Tape`` (forward + the record's copies), and ``tape.backward`` of a loss on the last poses and
velocities (newton_vbd.adjoint.rigid: one dense KKT solve per step). Times are the fastest of
``--repeats`` runs after a warm-up (kernels compiled).
"""

from __future__ import annotations

import argparse
import time

import newton
import numpy as np
import warp as wp
from newton import JointTargetMode

import newton_vbd

wp.config.quiet = True


def chain(links: int, device):
    b = newton.ModelBuilder()
    joints, parent, length = [], -1, 0.3
    inertia = wp.mat33(*np.diag([0.02, 0.03, 0.025]).flatten())
    for i in range(links):
        body = b.add_link(
            xform=wp.transform(wp.vec3(length * (i + 0.5), 0.0, 1.0), wp.quat_identity()), mass=1.0, inertia=inertia
        )
        at = wp.transform(
            wp.vec3(0.0 if parent < 0 else 0.5 * length, 0.0, 1.0 if parent < 0 else 0.0), wp.quat_identity()
        )
        child_at = wp.transform(wp.vec3(-0.5 * length, 0.0, 0.0), wp.quat_identity())
        gains = dict(target_ke=40.0, target_kd=2.0, actuator_mode=JointTargetMode.POSITION_VELOCITY)
        if i % 2 == 0:
            joints.append(
                b.add_joint_revolute(parent, body, axis=(0.0, 1.0, 0.0), parent_xform=at, child_xform=child_at, **gains)
            )
        else:
            joints.append(
                b.add_joint_prismatic(
                    parent, body, axis=(1.0, 0.0, 0.0), parent_xform=at, child_xform=child_at, **gains
                )
            )
        parent = body
    b.add_articulation(joints)
    return b.finalize(device=device, requires_grad=True)


@wp.kernel(enable_backward=True)
def _loss(q: wp.array[wp.transform], qd: wp.array[wp.spatial_vector], out: wp.array[float]):
    b = wp.tid()
    wp.atomic_add(out, 0, wp.transform_get_translation(q[b])[2] + 0.01 * wp.spatial_top(qd[b])[0])


def _run(model, iterations: int, steps: int, taped: bool, backward: bool) -> float:
    solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(iterations=iterations))
    states = [model.state(requires_grad=taped) for _ in range(steps + 1)]
    control = model.control()
    loss = wp.zeros(1, dtype=float, requires_grad=True)
    tape = wp.Tape() if taped else None
    wp.synchronize_device(model.device)
    t0 = time.perf_counter()
    if taped:
        with tape:
            for n in range(steps):
                solver.step(states[n], states[n + 1], control, None, 1.0 / 60.0)
            wp.launch(_loss, model.body_count, [states[-1].body_q, states[-1].body_qd], [loss], device=model.device)
    else:
        for n in range(steps):
            solver.step(states[n], states[n + 1], control, None, 1.0 / 60.0)
    wp.synchronize_device(model.device)
    t1 = time.perf_counter()
    if not backward:
        return t1 - t0
    tape.backward(loss)
    wp.synchronize_device(model.device)
    return time.perf_counter() - t1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--links", default="2,6")
    parser.add_argument("--iterations", default="10,50")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"device {args.device}, {args.steps} steps of 1/60 s; ms per step (fastest of {args.repeats})")
    print("links  iterations  forward  taped  backward  backward/forward")
    for links in [int(x) for x in args.links.split(",")]:
        model = chain(links, args.device)
        for iterations in [int(x) for x in args.iterations.split(",")]:
            best = {}
            for kind, taped, backward in (("forward", False, False), ("taped", True, False), ("backward", True, True)):
                _run(model, iterations, 1, taped, backward)  # warm-up: compile
                best[kind] = min(_run(model, iterations, args.steps, taped, backward) for _ in range(args.repeats))
            ms = {k: 1e3 * v / args.steps for k, v in best.items()}
            print(
                f"{links:5d}  {iterations:10d}  {ms['forward']:7.2f}  {ms['taped']:5.2f}  {ms['backward']:8.2f}  "
                f"{ms['backward'] / ms['forward']:16.2f}"
            )


if __name__ == "__main__":
    main()
