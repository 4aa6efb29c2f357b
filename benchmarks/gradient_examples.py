"""Gradient examples (issue 21 item 4): their gradients against central differences, and the
split of one evaluation into forward and backward.

    python benchmarks/gradient_examples.py

For each example at its default settings: ``Example.evaluate`` (one taped rollout and its
backward) against central differences of the loss of the same float32 rollout, per component
(fit_moduli: log μ, log K, ε = 3e-3, at the start point; throw_ball: v_x, v_z, ω_y in the scaled
variables (v T, ω r T), ε = 1e-3 m, at a point with spin); then three repeats of an untaped
rollout and of an evaluation, and the adjoint solve's CG statistics. The full optimization runs
are the examples themselves (commands in ``benchmarks/RESULTS.md``, "Gradients: examples").
"""

import time

import newton.viewer
import numpy as np
import warp as wp

from newton_vbd.examples import example_fit_moduli, example_throw_ball

CASES = (
    (example_fit_moduli, [0, 1], 3.0e-3, np.zeros(2)),
    (example_throw_ball, [0, 2, 4], 1.0e-3, np.array([0.5, 0.3, 0.2, 0.5, 1.0, 0.3])),
)
"""(module, components checked, ε, offset from the start point: (v [m/s], ω [rad/s]) for the ball)."""


def main() -> None:
    for module, components, eps, offset in CASES:
        name = module.__name__.rsplit(".", 1)[-1].removeprefix("example_")
        args = module.Example.create_parser().parse_args(["--viewer", "null"])
        example = module.Example(newton.viewer.ViewerNull(num_frames=1), args)
        p = example.optimizer.p + getattr(example, "scale", 1.0) * offset
        _, g = example.evaluate(p)
        for i in components:
            d = np.zeros_like(p)
            d[i] = eps
            fd = (example.evaluate(p + d)[0] - example.evaluate(p - d)[0]) / (2.0 * eps)
            print(
                f"{name}: component {i}: adjoint {g[i]:.7e}, central difference {fd:.7e}, "
                f"relative {abs(g[i] - fd) / abs(fd):.1e}"
            )
        forward, evaluation = [], []
        for _ in range(3):
            example.solver.reset(example.states[0])
            start = time.perf_counter()
            for k in range(args.frames):
                example.solver.step(example.states[k], example.states[k + 1], None, None, example.frame_dt)
            wp.synchronize()
            forward.append(time.perf_counter() - start)
            start = time.perf_counter()
            example.evaluate(p)
            evaluation.append(time.perf_counter() - start)
        stats = example.solver.adjoint.stats
        print(
            f"{name}: untaped rollout {np.round(forward, 2)} s, evaluation (taped rollout + backward) "
            f"{np.round(evaluation, 2)} s; CG iterations per step {stats['iterations'] / stats['steps']:.0f}, "
            f"largest final relative residual {stats['max_relative_residual']:.1e}, "
            f"{example.solver.adjoint.last_record_nbytes} bytes recorded per step"
        )


if __name__ == "__main__":
    main()
