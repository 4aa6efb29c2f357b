"""A rigid box dropped onto a pinned cloth sheet comes to rest: body speed per frame, Newton's SolverVBD vs ours.

    python benchmarks/soft_rigid_rest.py [--solver newton_vbd|newton] [--frames 120] [--iterations 15]
                                         [--set KEY=VALUE ...]

The materials, sizes and step of Newton's ``vbd_soft_rigid_mix_contact`` (its bag's bottom as a
sheet pinned along its border, one of its bodies: a 4 cm box of density 100): 60 fps, 5 substeps,
shape ke 1e3 / kd 0.1 / mu 0.5, soft contact ke 1e3 / kd 1 / mu 0.8, cloth tri_ke 1e5. Prints the
box's height [m] and linear / angular speed [m/s, rad/s] every 10 frames and their largest values
over the last half of the frames.
"""

from __future__ import annotations

import argparse

import numpy as np


def build(solver_name: str, iterations: int, overrides: dict, boxes: int = 1):
    import newton

    import newton_vbd
    from newton_vbd.apps import scenes

    builder = newton.ModelBuilder(gravity=(0.0, 0.0, -9.8))
    scenes.add_boxes_on_pinned_sheet(builder, resolution=20, boxes=boxes)
    model = builder.finalize()
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scenes.SHEET_SOFT_CONTACT
    cls = newton_vbd.SolverVBD if solver_name == "newton_vbd" else newton.solvers.SolverVBD
    solver = cls(model=model, iterations=iterations, rigid_body_particle_contact_buffer_size=1024, **overrides)
    pipeline = newton.CollisionPipeline(model, broad_phase="nxn", soft_contact_gap=0.01)
    return model, solver, pipeline


def run(solver_name: str, frames: int, iterations: int, overrides: dict, boxes: int = 1, quiet: bool = False):
    """Body heights and speeds per frame: arrays (frames, boxes) of z [m], |v| [m/s], |ω| [rad/s]."""
    model, solver, pipeline = build(solver_name, iterations, overrides, boxes)
    s0, s1, control = model.state(), model.state(), model.control()
    contacts = pipeline.contacts()
    dt = 1.0 / 60.0 / 5
    z, v, w = [], [], []
    for frame in range(frames):
        for _ in range(5):
            s0.clear_forces()
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0
        q, qd = s0.body_q.numpy(), s0.body_qd.numpy()
        z.append(q[:, 2])
        v.append(np.linalg.norm(qd[:, :3], axis=1))
        w.append(np.linalg.norm(qd[:, 3:], axis=1))
        if not quiet and (frame + 1) % 10 == 0:
            print(f"frame {frame + 1:4d}  xyz {q[:, :3].round(4)}  v {v[-1].round(4)}  w {w[-1].round(3)}", flush=True)
    return np.array(z), np.array(v), np.array(w)


def _keyword(item: str) -> tuple[str, object]:
    """``KEY=VALUE`` → (key, value as a number where it reads as one)."""
    key, value = item.split("=", 1)
    try:
        return key, float(value)
    except ValueError:
        return key, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", choices=("newton_vbd", "newton"), default="newton_vbd")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--iterations", type=int, default=15)
    parser.add_argument("--boxes", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    overrides = dict(_keyword(item) for item in args.set)
    z, v, w = run(args.solver, args.frames, args.iterations, overrides, args.boxes)
    late = slice(args.frames // 2, None)
    print(
        f"{args.solver} {overrides}: last half max |v| {v[late].max():.4f} m/s, max |w| {w[late].max():.3f} rad/s, "
        f"z {z[late].min():.4f}..{z[late].max():.4f} m"
    )


if __name__ == "__main__":
    main()
