"""Throw a ball (issue 21): find the initial velocity that lands a soft ball on a target.

A soft Neo-Hookean tet ball (radius 0.1 m, foam: E = 2e4 Pa, ν = 0.3, 200 kg/m³) starts at rest at
0.5 m height. Its initial velocity is a throw with spin, v_i = v + ω × (x_i − c), and the example
finds (v, ω) such that after ``--frames`` steps of 1/60 s the ball's centre of mass c is at the
target point (touching the ground there: the target is one radius above it) and the marked
vertex that starts on top points along ``--facing`` (the ball lands on its marked side). Each
frame of the example is one BFGS iteration (:class:`newton_vbd.apps.optimize.BFGS`) on

    L = |c(T) − c_target|² + |x_m(T) − c(T) − r d|²     [m²],

its gradient through ``SolverVBD.step`` on a ``wp.Tape`` (:mod:`newton_vbd.adjoint`) into
``state_0.particle_qd`` and from there into (v, ω). The flight ends above the ground and has no
contact, so c(T) obeys the converged implicit Euler of a free body exactly: c_N = c_0 + N h v +
h² g N(N+1)/2, which gives the v that the optimizer must find (the plot's dashed lines). The
forward sweeps conserve momentum only as far as they converge: a stiffer ball (E = 1e5 Pa,
spinning at π rad/s) drifts 18 mm from that c(T) in 30 steps of 200 sweeps, this one 0.08 mm.

python -m newton_vbd.examples throw_ball --viewer null --num-frames 30 [--plot out/throw_ball.png]
"""

import itertools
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

RADIUS = 0.1
"""Ball radius [m]."""

YOUNG, POISSON = 2.0e4, 0.3
"""The ball's material [Pa, –]."""

START = np.array([0.0, 0.0, 0.5])
"""The ball's centre at rest before the throw [m]."""


def ball_mesh(cells: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A tet ball: a cube of ``cells``³ cells, six tets per cell along its main diagonal (the Kuhn
    split, conforming across cells), each point u ∈ [−1, 1]³ moved to radius · u · max|u_i| / |u|
    (the cube's shells onto spheres). Returns vertices (n, 3) [m] and tets (m, 4), positive volume."""
    axis = np.linspace(-1.0, 1.0, cells + 1)
    u = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    norm = np.linalg.norm(u, axis=1)
    scale = np.divide(np.abs(u).max(axis=1), norm, out=np.zeros_like(norm), where=norm > 0.0)
    vertices = radius * u * scale[:, None]

    def index(i, j, k):
        return (i * (cells + 1) + j) * (cells + 1) + k

    tets = []
    for i, j, k in itertools.product(range(cells), repeat=3):
        for order in itertools.permutations(range(3)):
            corner = np.zeros(3, dtype=int)
            path = [index(i, j, k)]
            for a in order:
                corner[a] = 1
                path.append(index(i + corner[0], j + corner[1], k + corner[2]))
            tets.append(path)
    tets = np.array(tets)
    x = vertices[tets]
    volume = np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0])
    tets[volume < 0.0] = tets[volume < 0.0][:, [0, 2, 1, 3]]
    if np.abs(volume).min() <= 0.0:
        raise ValueError(f"ball_mesh({cells}) has a degenerate tet")
    return vertices, tets


@wp.kernel
def center_of_mass(q: wp.array[wp.vec3], mass: wp.array[float], total_mass: float, com_out: wp.array[wp.vec3]):
    """com_out[0] += m_i x_i / M (one thread per particle; com_out zeroed before)."""
    i = wp.tid()
    wp.atomic_add(com_out, 0, mass[i] / total_mass * q[i])


@wp.kernel
def throw_loss(
    com: wp.array[wp.vec3],
    q: wp.array[wp.vec3],
    marker: int,
    target: wp.vec3,
    offset: wp.vec3,
    # Out:
    loss: wp.array[float],
):
    """One thread: loss = |c − target|² + |x_marker − c − offset|²."""
    d = com[0] - target
    e = q[marker] - com[0] - offset
    loss[0] = wp.dot(d, d) + wp.dot(e, e)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        mu, lam = lame(YOUNG, POISSON)
        vertices, tets = ball_mesh(args.cells, RADIUS)
        builder = newton.ModelBuilder()
        builder.add_soft_mesh(
            pos=wp.vec3(*START),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0),
            vertices=[wp.vec3(*v) for v in vertices],
            indices=tets.reshape(-1).tolist(),
            density=200.0,
            k_mu=mu,
            k_lambda=lam,
            k_damp=0.0,
        )
        newton_vbd.color(builder)
        self.model = builder.finalize(requires_grad=True)
        self.frame_dt = 1.0 / 60.0
        config = newton_vbd.VBDConfig(iterations=args.iterations, adjoint_tolerance=1.0e-7, track_convergence=True)
        self.solver = newton_vbd.SolverVBD(self.model, config=config)
        self.states = [self.model.state(requires_grad=True) for _ in range(args.frames + 1)]
        self.rest = self.model.particle_q.numpy().astype(np.float64)
        self.mass = self.model.particle_mass.numpy().astype(np.float64)
        self.com0 = self.mass @ self.rest / self.mass.sum()
        self.marker = int(np.argmax(self.rest[:, 2]))
        self.target = np.array(args.target, dtype=np.float64)
        facing = np.array(args.facing, dtype=np.float64)
        self.facing = facing / np.linalg.norm(facing)
        self.com = wp.zeros(1, dtype=wp.vec3, requires_grad=True)
        self.loss = wp.zeros(1, dtype=float, requires_grad=True)
        self.residual = (0.0, 0.0)
        """The last evaluation's final step: ‖∇G‖ [N] of the initial guess and after the sweeps."""
        n, h = args.frames, self.frame_dt
        gravity = np.array(self.model.gravity.numpy()[0], dtype=np.float64)
        self.closed_form_v = (self.target - self.com0 - h * h * gravity * n * (n + 1) / 2.0) / (n * h)
        """The v that puts c(T) on the target (converged implicit Euler of a free body, above)."""
        self.wall = 0.0
        # The optimizer's variables are v T and ω r T [m], what each moves the landing by: in (v, ω) the
        # loss's curvature differs ~(1/r)² = 100× between them, and BFGS would spend iterations
        # learning that (as log μ, log K in fit_moduli).
        self.scale = np.array([n * h] * 3 + [RADIUS * n * h] * 3)
        start = np.concatenate([args.start_v, [0.0, 0.0, 0.0]])
        self.optimizer = BFGS(self.evaluate, self.scale * start, max_step=args.max_step)
        self.history = [self.row()]
        self.print_row(self.history[-1])
        self.viewer.set_model(self.model)

    # ---------------------------------------------------------------- the loss and its gradient

    def velocity(self) -> np.ndarray:
        """The current (v [m/s], ω [rad/s])."""
        return self.optimizer.p / self.scale

    def evaluate(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Loss [m²] and its gradient in p = (v T, ω r T) [m]: one taped rollout and its backward."""
        start = time.perf_counter()
        p = p / self.scale
        arm = self.rest - self.com0
        # Each rollout from the model's rest state and without the adaptive initial guess's velocity
        # history: a rollout must not depend on the one before (the loss is then a function of p).
        self.solver.reset(self.states[0])
        self.states[0].particle_qd.assign((p[:3] + np.cross(p[3:], arm)).astype(np.float32))
        self.com.zero_()
        self.loss.zero_()
        q = self.states[-1].particle_q
        tape = wp.Tape()
        with tape:
            for k in range(self.args.frames):
                self.solver.step(self.states[k], self.states[k + 1], None, None, self.frame_dt)
            wp.launch(
                center_of_mass,
                dim=self.model.particle_count,
                inputs=[q, self.model.particle_mass, float(self.mass.sum())],
                outputs=[self.com],
            )
            wp.launch(
                throw_loss,
                dim=1,
                inputs=[self.com, q, self.marker, wp.vec3(*self.target), wp.vec3(*(RADIUS * self.facing))],
                outputs=[self.loss],
            )
        record = self.solver.convergence()
        self.residual = (float(record[0, 1]), float(record[-1, 1]))
        tape.backward(self.loss)
        dv = self.states[0].particle_qd.grad.numpy().astype(np.float64)
        tape.zero()
        # v_i = v + ω × r_i: ∂L/∂v = Σ v̄_i, ∂L/∂ω = Σ r_i × v̄_i.
        g = np.concatenate([dv.sum(axis=0), np.cross(arm, dv).sum(axis=0)])
        self.wall += time.perf_counter() - start
        return float(self.loss.numpy()[0]), g / self.scale

    # ---------------------------------------------------------------- the Example contract

    def landing(self) -> tuple[float, float]:
        """The last evaluation's miss: |c(T) − c_target| [m] and the marker's angle from the facing [deg]."""
        q = self.states[-1].particle_q.numpy().astype(np.float64)
        c = self.mass @ q / self.mass.sum()
        arm = q[self.marker] - c
        cos = float(arm @ self.facing / np.linalg.norm(arm))
        return float(np.linalg.norm(c - self.target)), float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))

    def row(self) -> dict:
        miss, angle = self.landing()
        v, w = self.velocity()[:3], self.velocity()[3:]
        return {
            "iteration": self.optimizer.iterations,
            "evaluations": self.optimizer.evaluations,
            "loss": self.optimizer.f,
            **{f"v{a} [m/s]": v[i] for i, a in enumerate("xyz")},
            **{f"ω{a} [rad/s]": w[i] for i, a in enumerate("xyz")},
            "miss [m]": miss,
            "angle [deg]": angle,
            "residual": self.residual,
            "wall_s": self.wall,
        }

    @staticmethod
    def print_row(r: dict) -> None:
        v = ", ".join(f"{r[f'v{a} [m/s]']:+.4f}" for a in "xyz")
        w = ", ".join(f"{r[f'ω{a} [rad/s]']:+.3f}" for a in "xyz")
        print(
            f"iteration {r['iteration']:2d}  evaluations {r['evaluations']:2d}  loss {r['loss']:.3e} m²  "
            f"v ({v}) m/s  ω ({w}) rad/s  miss {r['miss [m]'] * 1e3:.2f} mm  facing {r['angle [deg]']:.2f}°  "
            f"last step ‖∇G‖ {r['residual'][0]:.1e} → {r['residual'][1]:.1e} N  {r['wall_s']:.1f} s",
            flush=True,
        )

    def step(self):
        if self.optimizer.step():
            self.history.append(self.row())
            self.print_row(self.history[-1])
            keys = [f"v{a} [m/s]" for a in "xyz"] + [f"ω{a} [rad/s]" for a in "xyz"]
            plot_optimization(
                self.history,
                keys,
                self.args.plot,
                truth={f"v{a} [m/s]": self.closed_form_v[i] for i, a in enumerate("xyz")},
                ylabel="initial velocity (v [m/s], ω [rad/s])",
                title=f"throw a soft ball onto a target in {self.args.frames} frames (BFGS; dashed: closed-form v)",
            )

    def render(self):
        self.viewer.begin_frame(float(self.optimizer.iterations))
        self.viewer.log_state(self.states[-1])
        target = wp.array([wp.vec3(*self.target)], dtype=wp.vec3)
        self.viewer.log_points("/target", target, 0.01, (1.0, 0.3, 0.1))
        self.viewer.end_frame()

    def test_final(self):
        first, last = self.history[0], self.history[-1]
        assert np.isfinite(last["loss"]) and last["loss"] < first["loss"], f"the loss did not decrease: {last}"
        start_v = np.array([first[f"v{a} [m/s]"] for a in "xyz"])
        v = self.velocity()[:3]
        assert np.linalg.norm(v - self.closed_form_v) < np.linalg.norm(start_v - self.closed_form_v), (
            f"v = {v} did not move toward the closed-form {self.closed_form_v}"
        )

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.set_defaults(num_frames=30)
        parser.add_argument("--cells", type=int, default=3, help="cells across the ball's cube")
        parser.add_argument("--frames", type=int, default=30, help="steps of 1/60 s in the flight")
        parser.add_argument("--iterations", type=int, default=200, help="VBD sweeps per step")
        parser.add_argument("--target", type=float, nargs=3, default=[1.2, 0.4, RADIUS], help="c(T) target [m]")
        parser.add_argument("--facing", type=float, nargs=3, default=[1.0, 0.0, 0.0], help="marker direction at T")
        parser.add_argument("--start-v", type=float, nargs=3, default=[1.0, 0.0, 1.0], help="first guess of v [m/s]")
        parser.add_argument("--max-step", type=float, default=0.25, help="largest step of v T or ω r T [m]")
        parser.add_argument("--plot", default="out/throw_ball.png", help="loss and velocity against iteration (PNG)")
        return parser
