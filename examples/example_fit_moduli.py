"""Fit moduli (issue 21): identify a soft beam's shear and bulk moduli from a recorded sag.

A Neo-Hookean tet cantilever (0.4 m × 0.1 m × 0.1 m, the x = 0 face fixed) is released straight
and sags under gravity. Its positions over ``--frames`` steps, simulated with the true moduli
(E = 5e5 Pa, ν = 0.3: μ* ≈ 1.92e5 Pa, K* ≈ 4.17e5 Pa), are the recording. Starting from moduli
``--start-mu`` and ``--start-k`` times the truth, each frame of the example is one BFGS iteration
(:class:`newton_vbd.apps.optimize.BFGS`) on the mean squared position error of the whole
trajectory, its gradient through ``SolverVBD.step`` on a ``wp.Tape`` (the implicit adjoint of
each converged step, :mod:`newton_vbd.adjoint`), in log-parameters (log μ, log K): the two moduli
differ in scale and in how strongly the sag sees them (bending is E ≈ 9Kμ/(3K + μ), mostly μ), so
equal steps in log μ and log K are comparable where equal steps in Pa are not. Newton's tets
carry Lamé parameters, so each evaluation writes (μ, λ = K − 2μ/3) into ``model.tet_materials``,
which the solver reads in place.

python -m newton_vbd.examples fit_moduli --viewer null --num-frames 30 [--plot out/fit_moduli.png]
"""

import time

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps.optimize import BFGS
from newton_vbd.apps.plots import plot_optimization
from newton_vbd.apps.scenes import lame

# The loss kernels below are differentiated (tape.backward) whatever wp.config.enable_backward says.
wp.set_module_options({"enable_backward": True})

YOUNG, POISSON = 5.0e5, 0.3
"""The true material [Pa, –]."""


@wp.kernel
def squared_error(q: wp.array[wp.vec3], target: wp.array[wp.vec3], weight: float, loss: wp.array[float]):
    """loss += weight · |q_i − target_i|² (one thread per particle)."""
    i = wp.tid()
    d = q[i] - target[i]
    wp.atomic_add(loss, 0, weight * wp.dot(d, d))


@wp.kernel
def set_moduli(mu: float, bulk: float, materials: wp.array2d[float]):
    """Every tet's (k_mu, k_lambda) from the shear and bulk moduli; k_damp is kept."""
    t = wp.tid()
    materials[t, 0] = mu
    materials[t, 1] = bulk - 2.0 * mu / 3.0


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        mu, lam = lame(YOUNG, POISSON)
        self.truth = np.array([mu, lam + 2.0 * mu / 3.0])
        """(μ*, K*) [Pa]."""
        nx = args.cells
        builder = newton.ModelBuilder()
        builder.add_soft_grid(
            pos=wp.vec3(0.0, 0.0, 1.0),
            rot=wp.quat_identity(),
            vel=wp.vec3(0.0, 0.0, 0.0),
            dim_x=nx,
            dim_y=max(nx // 3, 1),
            dim_z=max(nx // 3, 1),
            cell_x=0.4 / nx,
            cell_y=0.1 / max(nx // 3, 1),
            cell_z=0.1 / max(nx // 3, 1),
            density=1000.0,
            k_mu=mu,
            k_lambda=lam,
            k_damp=0.0,
            fix_left=True,
        )
        newton_vbd.color(builder)
        self.model = builder.finalize(requires_grad=True)
        self.frame_dt = 1.0 / 60.0
        config = newton_vbd.VBDConfig(iterations=args.iterations, adjoint_tolerance=1.0e-7, track_convergence=True)
        self.solver = newton_vbd.SolverVBD(self.model, config=config)
        self.states = [self.model.state(requires_grad=True) for _ in range(args.frames + 1)]
        self.loss = wp.zeros(1, dtype=float, requires_grad=True)
        self.weight = 1.0 / (args.frames * self.model.particle_count)
        self.residual = (0.0, 0.0)
        """The last evaluation's final step: ‖∇G‖ [N] of the initial guess and after the sweeps."""

        self.recording = self.rollout(self.truth)
        start = self.truth * np.array([args.start_mu, args.start_k])
        self.wall = 0.0
        self.optimizer = BFGS(self.evaluate, np.log(start), max_step=args.max_step)
        self.history = [self.row()]
        self.print_row(self.history[-1])
        self.viewer.set_model(self.model)

    # ---------------------------------------------------------------- the loss and its gradient

    def set_moduli(self, moduli) -> None:
        wp.launch(
            set_moduli,
            dim=self.model.tet_count,
            inputs=[float(moduli[0]), float(moduli[1])],
            outputs=[self.model.tet_materials],
        )

    def rollout(self, moduli) -> list:
        """Simulate the trajectory with ``moduli`` (no tape); returns copies of its positions."""
        self.set_moduli(moduli)
        # From the model's rest state, and without the adaptive initial guess's velocity history
        # (which a solver otherwise carries over from the previous rollout's last step).
        self.solver.reset(self.states[0])
        for k in range(self.args.frames):
            self.solver.step(self.states[k], self.states[k + 1], None, None, self.frame_dt)
        return [wp.clone(s.particle_q, requires_grad=False) for s in self.states[1:]]

    def evaluate(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Loss [m²] and its gradient in p = (log μ, log K): one taped rollout and its backward."""
        start = time.perf_counter()
        moduli = np.exp(p)
        self.set_moduli(moduli)
        self.solver.reset(self.states[0])  # rest state, no velocity history: see rollout()
        self.loss.zero_()
        tape = wp.Tape()
        with tape:
            for k in range(self.args.frames):
                self.solver.step(self.states[k], self.states[k + 1], None, None, self.frame_dt)
            for k in range(self.args.frames):
                wp.launch(
                    squared_error,
                    dim=self.model.particle_count,
                    inputs=[self.states[k + 1].particle_q, self.recording[k], self.weight],
                    outputs=[self.loss],
                )
        record = self.solver.convergence()
        self.residual = (float(record[0, 1]), float(record[-1, 1]))
        tape.backward(self.loss)
        grad = self.model.tet_materials.grad.numpy()
        d_mu, d_lambda = float(grad[:, 0].sum()), float(grad[:, 1].sum())
        tape.zero()
        # λ = K − 2μ/3: at fixed K, dL/dμ = ∂L/∂μ − (2/3) ∂L/∂λ; dL/dK = ∂L/∂λ; d/dlog θ = θ d/dθ.
        g = np.array([moduli[0] * (d_mu - 2.0 / 3.0 * d_lambda), moduli[1] * d_lambda])
        self.wall += time.perf_counter() - start
        return float(self.loss.numpy()[0]), g

    # ---------------------------------------------------------------- the Example contract

    def row(self) -> dict:
        mu, bulk = np.exp(self.optimizer.p)
        return {
            "iteration": self.optimizer.iterations,
            "evaluations": self.optimizer.evaluations,
            "loss": self.optimizer.f,
            "mu": mu,
            "K": bulk,
            "μ / μ*": mu / self.truth[0],
            "K / K*": bulk / self.truth[1],
            "residual": self.residual,
            "wall_s": self.wall,
        }

    @staticmethod
    def print_row(r: dict) -> None:
        print(
            f"iteration {r['iteration']:2d}  evaluations {r['evaluations']:2d}  loss {r['loss']:.3e} m²  "
            f"μ {r['mu']:.4e} Pa ({r['μ / μ*'] - 1.0:+.3%})  K {r['K']:.4e} Pa ({r['K / K*'] - 1.0:+.3%})  "
            f"last step ‖∇G‖ {r['residual'][0]:.1e} → {r['residual'][1]:.1e} N  {r['wall_s']:.1f} s",
            flush=True,
        )

    def step(self):
        if self.optimizer.step():
            self.history.append(self.row())
            self.print_row(self.history[-1])
            plot_optimization(
                self.history,
                ["μ / μ*", "K / K*"],
                self.args.plot,
                truth={"μ / μ*": 1.0, "K / K*": 1.0},
                ylabel="modulus / true modulus",
                log_params=True,
                title=f"fit μ and K of a tet beam from {self.args.frames} frames of its sag (BFGS, log-parameters)",
            )

    def render(self):
        self.viewer.begin_frame(float(self.optimizer.iterations))
        self.viewer.log_state(self.states[-1])
        self.viewer.log_points("/recording", self.recording[-1], 0.005, (1.0, 0.3, 0.1))
        self.viewer.end_frame()

    def errors(self) -> np.ndarray:
        """|θ/θ* − 1| of (μ, K) now."""
        return np.abs(np.exp(self.optimizer.p) / self.truth - 1.0)

    def test_final(self):
        first, last = self.history[0], self.history[-1]
        start_errors = np.abs(np.array([first["μ / μ*"], first["K / K*"]]) - 1.0)
        assert np.isfinite(last["loss"]) and last["loss"] < first["loss"], f"the loss did not decrease: {last}"
        assert np.all(self.errors() < start_errors), f"(μ, K) errors {self.errors()} not below the start's"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.set_defaults(num_frames=30)
        parser.add_argument("--cells", type=int, default=6, help="cells along the beam (a third across)")
        parser.add_argument("--frames", type=int, default=30, help="recorded steps of 1/60 s")
        parser.add_argument("--iterations", type=int, default=200, help="VBD sweeps per step")
        parser.add_argument("--start-mu", type=float, default=0.2, help="start μ as a multiple of the truth")
        parser.add_argument("--start-k", type=float, default=0.2, help="start K as a multiple of the truth")
        parser.add_argument("--max-step", type=float, default=1.0, help="largest log-parameter step per iteration")
        parser.add_argument("--plot", default="out/fit_moduli.png", help="loss and moduli against iteration (PNG)")
        return parser
