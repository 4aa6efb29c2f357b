"""Per-frame speeds of one of Newton's examples, with Newton's SolverVBD or ours.

    python benchmarks/example_trace.py NAME --solver {newton_vbd,newton} [--group N] [--set KEY=VALUE] -- ARGS...

After every frame prints the mean and max particle speed [m/s] (and, with ``--group N``, how many
groups of N consecutive particles, e.g. cards, have a particle faster than 0.5 m/s) and, for the
dynamic bodies, each body's height [m] and linear / angular speed [m/s, rad/s]. The example runs
unchanged (``newton_vbd.apps.newton_example.run_example``); its ``--test`` check still runs at the
end.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from newton_vbd.apps import newton_example


def report(example, frame: int, group: int, seconds: float) -> None:
    state = example.state_0
    line = [f"frame {frame:4d} {seconds:6.1f} s"]
    if state.particle_qd is not None and state.particle_count:
        speed = np.linalg.norm(state.particle_qd.numpy(), axis=1)
        line.append(f"particles mean {speed.mean():.3f} max {speed.max():.3f}")
        if group:
            count = speed.size // group
            per_group = speed[: count * group].reshape(count, group).max(axis=1)
            centre = state.particle_q.numpy()[: count * group].reshape(count, group, 3).mean(axis=1)
            line.append(f"groups>0.5 {(per_group > 0.5).sum()}")
            fastest = np.argsort(per_group)[::-1][:3]
            line.append(
                "fastest "
                + ", ".join(f"#{g} {per_group[g]:.2f} at ({', '.join(f'{c:.3f}' for c in centre[g])})" for g in fastest)
            )
    dynamic = np.flatnonzero(example.model.body_mass.numpy() > 0.0) if state.body_count else []
    if len(dynamic):
        q = state.body_q.numpy()[dynamic]
        qd = state.body_qd.numpy()[dynamic]
        line.append("z " + " ".join(f"{z:.4f}" for z in q[:, 2]))
        line.append("v " + " ".join(f"{v:.3f}" for v in np.linalg.norm(qd[:, :3], axis=1)))
        line.append("w " + " ".join(f"{w:.2f}" for w in np.linalg.norm(qd[:, 3:], axis=1)))
    print(" | ".join(line), flush=True)


def _keyword(item: str) -> tuple[str, object]:
    """``KEY=VALUE`` → (key, value as a number where it reads as one)."""
    key, value = item.split("=", 1)
    try:
        return key, float(value)
    except ValueError:
        return key, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("--solver", choices=newton_example.SOLVERS, default="newton_vbd")
    parser.add_argument("--group", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="keyword for our SolverVBD")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    args.example_args = argv[split + 1 :]
    import newton.examples

    frames = []

    run = newton.examples.run

    def traced_run(example, run_args):
        step = example.step

        def step_and_report():
            start = time.perf_counter()
            step()
            frames.append(time.perf_counter() - start)
            report(example, len(frames), args.group, frames[-1])

        example.step = step_and_report
        return run(example, run_args)

    newton.examples.run = traced_run
    if args.set:
        import newton_vbd

        base = newton_vbd.SolverVBD
        overrides = dict(_keyword(item) for item in args.set)

        class Overridden(base):
            def __init__(self, *a, **kw):
                super().__init__(*a, **{**kw, **overrides})

        newton_vbd.SolverVBD = Overridden
    newton_example.run_example(args.name, args.example_args, args.solver)
    print(f"{args.name} [{args.solver}]: passed its check, {len(frames)} frames")


if __name__ == "__main__":
    main()
