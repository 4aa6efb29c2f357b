"""Gradients of coupled soft–rigid steps (issue 31, items 1–2, stage B): backward time per step
against forward time per step.

    python benchmarks/coupled_adjoint.py             # CPU: 2×2×1- and 3×3×1-cell pads, the cube on the box
    python benchmarks/coupled_adjoint.py --cells 2,3,4 --iterations 50,200 --device cuda:0
    python benchmarks/coupled_adjoint.py --cells 2 --joints slider,hinge   # the pad's box on a driven joint
    python benchmarks/coupled_adjoint.py --cells 2 --held soft,hard        # the bottom layer held hard too
    python benchmarks/coupled_adjoint.py --cells 2 --held hard --joints hinge --iterations 20 --max-substeps 2
                                              # adaptive substeps (tolerance 1e-6): each step split in 2
    python benchmarks/coupled_adjoint.py --cells 4,9,10 --solve dense,schur   # the two solves side by side
    python benchmarks/coupled_adjoint.py --cells 20,30 --solve schur --steps 2 # 882 and 1,922 particles
    python benchmarks/coupled_adjoint.py --cells "" --grip 3,6 --iterations 200 --solve dense,schur
                                              # the gripper squeezing a 3³- and a 6³-cell cube

A tet pad of ``cells``×``cells``×1 cells whose bottom layer is softly attached to a free box, thrown
and spinning under gravity (``tests/test_coupled_gradients.py``'s scene), runs ``--steps`` steps of
1/60 s three ways: plain (the forward alone), inside a ``wp.Tape`` (forward + the record's copies),
and ``tape.backward`` of a loss on the last positions, velocities and the box's pose
(newton_vbd.adjoint.coupled: ``dense``, 3 × particles residual-adjoint launches to build the dense KKT,
one float64 LU on one thread; ``schur``, newton_vbd.adjoint.schur, one particle Krylov solve per
coupled body row plus one, their count and iterations reported; ``auto``: dense up to 600 unknowns,
as the solver picks; ``dense`` past 600 is forced after construction, to time it). Times are the
fastest of ``--repeats`` runs after a warm-up.
"""

from __future__ import annotations

import argparse
import itertools
import time

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes

wp.config.quiet = True
SUBSTEP_TOLERANCE = 1.0e-6
CLOCK = [time.perf_counter]  # --clock cpu: time.process_time (Warp's CPU kernels run on this thread; a shared
# machine's other load then does not count)  # tests/test_coupled_gradients.py's: its hinge's steps split at 20 sweeps


def pad(cells: int, device, joint: str = "free", held: str = "soft"):
    """``scenes.attached_pad``: the box free, on a prismatic joint along x to the world ("slider") or
    hanging from a hinge about y above it ("hinge"), position-driven; the bottom layer attached softly
    or (``held`` "hard") hard."""
    stiffness = float("inf") if held == "hard" else scenes.PAD_ATTACHMENT[0]
    builder = scenes.attached_pad(cells, joint=None if joint == "free" else joint, stiffness=stiffness)
    return builder.finalize(device=device, requires_grad=True)


def cube_on_box(device):
    """``scenes.cube_on_box``: a 27-particle soft cube on a free box that slides and turns under it,
    pushed up (``body_f``): 9 body–particle contacts with sliding friction."""
    model = scenes.cube_on_box().finalize(device=device, requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = (
        scenes.CUBE_CONTACT_KE,
        0.0,
        scenes.CUBE_CONTACT_MU,
    )
    return model


GRIP_WARMUP = 12  # untaped steps of the gripper closing (tests/test_coupled_gradients.py's): its fingers squeeze
GRIP_TARGETS = (0.0, scenes.GRIP_TOUCH + 0.02, scenes.GRIP_TOUCH + 0.02)  # lift, left, right finger [m]


def gripper(cells: int, device):
    """``scenes.gripper`` around a cells³-cell cube, its fingers driven toward ``GRIP_TARGETS``: the model,
    its control (``joint_target_q`` with a gradient) and a collision pipeline."""
    scene = scenes.gripper(cells=cells)
    model = scene.builder.finalize(device=device, requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scene.soft_contact
    control = model.control()
    control.joint_target_q = wp.array(GRIP_TARGETS, dtype=float, device=device, requires_grad=True)
    return model, control, newton.CollisionPipeline(model)


@wp.kernel
def _loss(q: wp.array[wp.vec3], qd: wp.array[wp.vec3], body_q: wp.array[wp.transform], loss: wp.array[float]):
    i = wp.tid()
    value = q[i][2] + 0.1 * qd[i][0]
    if i < body_q.shape[0]:
        value += body_q[i][0] + body_q[i][3]
    wp.atomic_add(loss, 0, value)


def run(
    cells: int,
    iterations: int,
    steps: int,
    repeats: int,
    device,
    joint: str = "free",
    held: str = "soft",
    max_substeps: int = 1,
    solve: str = "auto",
    grip: int = 0,
) -> dict:
    """``cells`` 0: the cube on the box (its contacts detected once per step before the timed runs);
    ``grip`` > 0: the gripper squeezing a grip³-cell cube instead (``GRIP_WARMUP`` untaped steps first);
    ``max_substeps`` > 1: tolerance-driven steps (``SUBSTEP_TOLERANCE``) split up to that many substeps;
    ``solve``: the coupled adjoint's (``VBDConfig.adjoint_coupled_solve``; "dense" past 600 unknowns is
    switched to after construction, bypassing the solver's refusal, to time it)."""
    control = None
    if grip:
        model, control, pipeline = gripper(grip, device)
    else:
        model = pad(cells, device, joint, held) if cells else cube_on_box(device)
    adaptive = {"tolerance": SUBSTEP_TOLERANCE, "max_substeps": max_substeps} if max_substeps > 1 else {}
    config = {"adjoint_coupled_solve": solve if solve != "dense" else "auto"}
    solver = newton_vbd.SolverVBD(model, iterations=iterations, **adaptive, **config)
    solver.adjoint.use("dense" if solve == "dense" else solver.adjoint.solve)
    states = [model.state(requires_grad=True) for _ in range(steps + 1)]
    detected = [None] * steps
    if grip:
        warm = [model.state(), model.state()]
        contacts = pipeline.contacts()
        for _ in range(GRIP_WARMUP):
            pipeline.collide(warm[0], contacts)
            solver.step(warm[0], warm[1], control, contacts, 1.0 / 60.0)
            warm.reverse()
        for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
            getattr(states[0], name).assign(getattr(warm[0], name))
        detected = [pipeline.contacts() for _ in range(steps)]
        for k in range(steps):
            pipeline.collide(states[k], detected[k])
            solver.step(states[k], states[k + 1], control, detected[k], 1.0 / 60.0)
    elif not cells:
        pipeline = newton.CollisionPipeline(model)
        detected = [pipeline.contacts() for _ in range(steps)]
        push = np.array([[0.0, 0.0, scenes.CUBE_PUSH, 0.0, 0.0, 0.0]], dtype=np.float32)
        for k in range(steps):
            states[k].body_f.assign(push)
            pipeline.collide(states[k], detected[k])
            solver.step(states[k], states[k + 1], None, detected[k], 1.0 / 60.0)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    best = {"plain": np.inf, "taped": np.inf, "backward": np.inf}
    for _ in range(repeats + 1):  # the first: warm-up (compiles)
        wp.synchronize_device(device)
        t = CLOCK[0]()
        for k in range(steps):
            solver.step(states[k], states[k + 1], control, detected[k], 1.0 / 60.0)
        wp.synchronize_device(device)
        plain = CLOCK[0]() - t
        tape = wp.Tape()
        t = CLOCK[0]()
        with tape:
            for k in range(steps):
                solver.step(states[k], states[k + 1], control, detected[k], 1.0 / 60.0)
            s = states[-1]
            wp.launch(_loss, dim=model.particle_count, inputs=[s.particle_q, s.particle_qd, s.body_q], outputs=[loss])
        wp.synchronize_device(device)
        taped = CLOCK[0]() - t
        t = CLOCK[0]()
        tape.backward(loss)
        wp.synchronize_device(device)
        backward = CLOCK[0]() - t
        for name, value in (("plain", plain), ("taped", taped), ("backward", backward)):
            best[name] = min(best[name], value)
        tape.zero()
    unknowns = solver.adjoint.n
    stats = solver.adjoint.stats
    solves = stats.get("solves", 0) / stats["steps"]  # per backward step (the Schur path's particle solves)
    iterations = stats.get("iterations", 0) / stats["steps"]
    return {
        "particles": model.particle_count,
        "unknowns": unknowns,
        "solve": solver.adjoint.solve,
        "krylov": f"{solves:.0f} / {iterations:.0f}" if solves else "–",
        **{k: 1e3 * v / steps for k, v in best.items()},
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cells", default="2,3,0", help="pads of these cells; 0: the cube on the box")
    parser.add_argument("--iterations", default="50,200")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--joints", default="free", help="the pads' box: free, slider, hinge (comma-separated)")
    parser.add_argument("--held", default="soft", help="the pads' attachments: soft, hard (comma-separated)")
    parser.add_argument("--max-substeps", type=int, default=1, help="> 1: adaptive substeps (tolerance 1e-6)")
    parser.add_argument("--solve", default="auto", help="the coupled adjoint's: auto, dense, schur (comma-separated)")
    parser.add_argument("--grip", default="", help="then the gripper around cubes of these cells³ (e.g. 3,6)")
    parser.add_argument("--clock", default="wall", help="wall (perf_counter) or cpu (process_time: CPU device only)")
    args = parser.parse_args()
    CLOCK[0] = time.process_time if args.clock == "cpu" else time.perf_counter
    header = ("scene", "particles", "KKT unknowns", "iterations", "solve", "particle solves / Krylov its per step")
    header += ("forward ms/step", "taped forward ms/step", "backward ms/step", "backward / forward")
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    cases = []  # (cells, joint, held, grip, name)
    for cells in (int(c) for c in args.cells.split(",") if c):
        for joint in args.joints.split(",") if cells else ["free"]:
            for held in args.held.split(",") if cells else ["soft"]:
                name = f"{cells}×{cells}×1 pad" if cells else "cube on box"
                name += " held hard" if held == "hard" else ""
                name += f" on a {joint}" if joint != "free" else ""
                cases.append((cells, joint, held, 0, name))
    cases += [(0, "free", "soft", int(g), f"gripper, {g}³-cell cube") for g in args.grip.split(",") if g]
    iterations = [int(i) for i in args.iterations.split(",")]
    for (cells, joint, held, grip, name), its, solve in itertools.product(cases, iterations, args.solve.split(",")):
        r = run(cells, its, args.steps, args.repeats, args.device, joint, held, args.max_substeps, solve, grip)
        name += f", ≤ {args.max_substeps} substeps" if args.max_substeps > 1 else ""
        fields = (r["particles"], r["unknowns"], its, r["solve"], r["krylov"])
        fields += (f"{r['plain']:.1f}", f"{r['taped']:.1f}", f"{r['backward']:.1f}")
        fields += (f"{r['backward'] / r['plain']:.2f}",)
        print(f"| {name} | " + " | ".join(str(c) for c in fields) + " |", flush=True)


if __name__ == "__main__":
    main()
