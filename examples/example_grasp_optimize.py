"""Optimize a grasp (issue 31, item 4): a two-finger gripper lifts a soft cube 5 cm without slipping,
squeezing it as little as it can.

The scene is :func:`newton_vbd.apps.scenes.gripper`, every body ours: a palm on a prismatic z joint
to the world (the lift), two fingers on prismatic x joints to the palm (the closing), each a position
drive, around a 6 cm Neo-Hookean tet cube (E = 3e4 Pa, 0.216 kg) resting on a table; the fingers hold
it by friction (μ = 0.8). The finger target trajectory is ``--knots`` knots of the closing target c
(both fingers, [m]; 5 mm touches) and of the lift target l ([m]), at t_j = j T / K, j = 1..K, linear
in between and from (0, 0) at t = 0. Each frame of the example is one BFGS iteration
(:class:`newton_vbd.apps.optimize.BFGS`) on

    L = ((z(T) − z(0) − 5 cm) / 1 mm)²  +  mean_k ((s_k) / 1 mm)²  +  (S / 1 %)²

over the ``--frames`` steps of 1/60 s: z the cube's centre of mass height, s_k = (z(k) − z(0)) −
(z_f(k) − z_f(0)) its slip, its height change relative to the fingers' (z_f), and S the squeeze, the
8-power mean of |det F − 1| over the cube's tets and the rollout's steps, (mean (det F − 1)⁸)^(1/8):
a smooth surrogate of the peak max |det F − 1| (it is at most the peak and at least count^(−1/8) of it,
the 135 tets × 36 steps: 0.35), which the rows report beside it. The gradient is one taped rollout of
``SolverVBD.step`` and its backward (:mod:`newton_vbd.adjoint.coupled`: the particles, the three
bodies and their joints and drives, the fingers' and the table's contacts with friction in one dense
float64 solve a step), into each step's ``Control.joint_target_q`` and from there into the knots.

The start squeezes hard (c = 35 mm at every knot: about 8 N a finger) and lifts 4.5 cm, short; the optimizer
loosens the grip toward the least that holds the cube (friction must carry its weight: the sticking
friction creeps faster as the load nears μ λ, which the slip term sees) and sets the lift.

Measured (CPU, 2 cores shared, load ~4; the defaults: 36 steps, 3 knots, 200 sweeps a step, 20 iterations):
loss 114.3 → 20.7 (26 evaluations); the cube lifted 4.27 → 4.98 cm; peak |det F − 1| 0.112 → 0.070 (the
surrogate S 7.5 % → 3.6 %); slip, the largest |s_k|, 1.40 → 1.88 mm (it counts the hanging cube's elastic
sag and its friction's creep: the optimizer gives 0.5 mm of it for 38 % less squeeze); closing knots
3.5 cm → (1.85, 2.05, 1.64) cm (the fingers touch at 0.5 cm), lift knots (0, 2, 4.5) → (−0.02, 1.91,
5.27) cm. One evaluation ≈ 6 s (forward ≈ 3.1 s, backward ≈ 2.9 s: 81 ms a step), 240 s in all (4 min 34 s
for the process; re-measured after ``SolverVBD.reset`` cleared the joints' multipliers, on a quiet
machine: the same figures to the digits above, 116 s for the 26 evaluations). At 200 sweeps a step
the forward is within ~2e-6 m of the converged step and the
gradient ~2e-3 of the converged one's (tests/test_coupled_gradients.py's gripper case: at 1000 sweeps,
within 5e-5 of the float64 FD): a descent direction BFGS's line search checks.

python -m newton_vbd.examples grasp_optimize --viewer null --num-frames 20 [--plot out/grasp_optimize.png]
(also writes the before/after frames beside the plot: out/grasp_optimize_frames.png)
"""

import time
from pathlib import Path

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import render, scenes
from newton_vbd.apps.optimize import BFGS
from newton_vbd.apps.plots import plot_optimization

# The loss kernels below are differentiated (tape.backward) whatever wp.config.enable_backward says.
wp.set_module_options({"enable_backward": True})

LIFT = 0.05
"""The cube's lift goal [m]."""

LIFT_SCALE, SLIP_SCALE, SQUEEZE_SCALE = 1.0e-3, 0.5e-3, 1.0e-2
"""The loss's units: 1 mm of lift error, 0.5 mm of slip, 1 % of volume change cost 1 each."""

POWER = 8
"""The squeeze surrogate's power mean (even: (det F − 1)^POWER is smooth)."""

KNOT_SCALE = 1.0e-2
"""The optimizer's variables are the knots in cm: closing and lift targets alike."""


@wp.kernel
def squeeze_sum(
    q: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    poses: wp.array[wp.mat33],
    power: int,
    # Out:
    total: wp.array[float],
):
    """total[0] += (det F − 1)^power of every tet (one thread a tet; F = Ds Dm⁻¹, Ds's columns the edges)."""
    t = wp.tid()
    x0 = q[tets[t, 0]]
    Ds = wp.matrix_from_cols(q[tets[t, 1]] - x0, q[tets[t, 2]] - x0, q[tets[t, 3]] - x0)
    d = wp.determinant(Ds * poses[t]) - 1.0
    wp.atomic_add(total, 0, wp.pow(d, float(power)))


@wp.kernel
def heights(
    q: wp.array[wp.vec3],
    mass: wp.array[float],
    total_mass: float,
    body_q: wp.array[wp.transform],
    left: int,
    right: int,
    k: int,
    # Out:
    cube_z: wp.array[float],
    finger_z: wp.array[float],
):
    """cube_z[k] += m_i z_i / M (one thread a particle; zeroed before); thread 0 writes the fingers' mean height."""
    i = wp.tid()
    wp.atomic_add(cube_z, k, mass[i] / total_mass * q[i][2])
    if i == 0:
        zl = wp.transform_get_translation(body_q[left])[2]
        zr = wp.transform_get_translation(body_q[right])[2]
        finger_z[k] = 0.5 * (zl + zr)


@wp.kernel
def grasp_loss(
    cube_z: wp.array[float],
    finger_z: wp.array[float],
    squeeze: wp.array[float],
    count: float,
    lift: float,
    scales: wp.vec3,
    power: int,
    # Out:
    terms: wp.array[float],
    loss: wp.array[float],
):
    """One thread: the loss (module docstring) and its three terms (lift, slip, squeeze)."""
    steps = cube_z.shape[0] - 1
    e = (cube_z[steps] - cube_z[0] - lift) / scales[0]
    slip = float(0.0)
    for k in range(1, steps + 1):
        s = ((cube_z[k] - cube_z[0]) - (finger_z[k] - finger_z[0])) / scales[1]
        slip += s * s
    slip = slip / float(steps)
    S = wp.pow(squeeze[0] / count, 1.0 / float(power)) / scales[2]
    terms[0] = e * e
    terms[1] = slip
    terms[2] = S * S
    loss[0] = e * e + slip + S * S


def knot_weights(frames: int, dt: float, knots: int) -> np.ndarray:
    """(frames, knots): the target of step k (at its end, t = (k + 1) dt) as weights of the knots at
    t_j = j T / K, linear in between and from 0 at t = 0 (the last knot held past T)."""
    t_knots = np.arange(knots + 1) * frames * dt / knots
    W = np.zeros((frames, knots))
    eye = np.vstack([np.zeros(knots), np.eye(knots)])
    for k in range(frames):
        t = (k + 1) * dt
        W[k] = [np.interp(t, t_knots, eye[:, j]) for j in range(knots)]
    return W


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        scene = scenes.gripper(cells=args.cells)
        self.scene = scene
        self.model = model = scene.builder.finalize(requires_grad=True)
        model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scene.soft_contact
        self.dt = scene.dt
        self.pipeline = newton.CollisionPipeline(model)
        self.contacts = self.pipeline.contacts()
        self.solver = newton_vbd.SolverVBD(model, iterations=args.iterations)
        n = args.frames
        self.states = [model.state(requires_grad=True) for _ in range(n + 1)]
        self.controls = []
        for _ in range(n):
            control = model.control()
            control.joint_target_q = wp.zeros(model.joint_dof_count, dtype=float, requires_grad=True)
            self.controls.append(control)
        self.weights = knot_weights(n, self.dt, args.knots)
        self.mass = model.particle_mass.numpy().astype(np.float64)
        self.tets = model.tet_indices.numpy()
        self.rest_inv = model.tet_poses.numpy().astype(np.float64)
        self.cube_z = wp.zeros(n + 1, dtype=float, requires_grad=True)
        self.finger_z = wp.zeros(n + 1, dtype=float, requires_grad=True)
        self.squeeze = wp.zeros(1, dtype=float, requires_grad=True)
        self.terms = wp.zeros(3, dtype=float, requires_grad=True)
        self.loss = wp.zeros(1, dtype=float, requires_grad=True)
        self.wall = 0.0
        self.measures = {}
        """The last evaluation's lift [m], slip [m] (largest |s_k|), peak |det F − 1| and loss terms."""
        self.frames = None
        """Frame captures of the last evaluation (render.Frame at a few steps)."""
        start = np.concatenate([args.start_close, args.start_lift]) / KNOT_SCALE
        if start.size != 2 * args.knots:
            raise ValueError(f"--start-close and --start-lift need {args.knots} values each (--knots)")
        self.optimizer = BFGS(self.evaluate, start, max_step=args.max_step)
        self.before = (self.frames, dict(self.measures))
        self.history = [self.row()]
        self.print_row(self.history[-1])
        self.viewer.set_model(model)

    # ---------------------------------------------------------------- the loss and its gradient

    def knots(self, p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(closing knots, lift knots) [m] of p (default: the optimizer's current one)."""
        p = (self.optimizer.p if p is None else p) * KNOT_SCALE
        return p[: self.args.knots], p[self.args.knots :]

    def evaluate(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Loss and its gradient in p (the knots [cm]): one taped rollout and its backward."""
        start = time.perf_counter()
        close, lift = self.knots(p)
        c, z = self.weights @ close, self.weights @ lift
        model, n = self.model, self.args.frames
        # Each rollout from the model's rest state, without the adaptive guess's history: the loss is a
        # function of p alone.
        self.solver.reset(self.states[0])
        for k, control in enumerate(self.controls):
            control.joint_target_q.assign(np.array([z[k], c[k], c[k]], dtype=np.float32))
        for a in (self.cube_z, self.finger_z, self.squeeze, self.loss):
            a.zero_()
        left, right = scenes.GRIP_FINGERS
        total = float(self.mass.sum())
        tape = wp.Tape()
        for k in range(n + 1):
            s = self.states[k]
            with tape:
                if k:
                    wp.launch(
                        squeeze_sum,
                        dim=model.tet_count,
                        inputs=[s.particle_q, model.tet_indices, model.tet_poses, POWER],
                        outputs=[self.squeeze],
                    )
                wp.launch(
                    heights,
                    dim=model.particle_count,
                    inputs=[s.particle_q, model.particle_mass, total, s.body_q, left, right, k],
                    outputs=[self.cube_z, self.finger_z],
                )
            if k < n:
                self.pipeline.collide(s, self.contacts)  # off the tape: the contact set is held over a step
                with tape:
                    self.solver.step(s, self.states[k + 1], self.controls[k], self.contacts, self.dt)
        with tape:
            scales = wp.vec3(LIFT_SCALE, SLIP_SCALE, SQUEEZE_SCALE)
            wp.launch(
                grasp_loss,
                dim=1,
                inputs=[self.cube_z, self.finger_z, self.squeeze, float(n * model.tet_count), LIFT, scales, POWER],
                outputs=[self.terms, self.loss],
            )
        tape.backward(self.loss)
        g_lift = np.array([u.joint_target_q.grad.numpy()[0] for u in self.controls], dtype=np.float64)
        g_close = np.array([u.joint_target_q.grad.numpy()[1:].sum() for u in self.controls], dtype=np.float64)
        tape.zero()
        g = np.concatenate([self.weights.T @ g_close, self.weights.T @ g_lift]) * KNOT_SCALE
        self._measure()
        self.wall += time.perf_counter() - start
        return float(self.loss.numpy()[0]), g

    def _measure(self) -> None:
        """The last rollout's lift, slip, peak |det F − 1| (host reads, off the tape) and a few frames."""
        n = self.args.frames
        z, zf = self.cube_z.numpy().astype(np.float64), self.finger_z.numpy().astype(np.float64)
        slip = (z - z[0]) - (zf - zf[0])
        peak = 0.0
        for s in self.states[1:]:
            q = s.particle_q.numpy().astype(np.float64)
            x = q[self.tets]
            Ds = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=-1)
            peak = max(peak, float(np.abs(np.linalg.det(Ds @ self.rest_inv) - 1.0).max()))
        terms = self.terms.numpy().astype(np.float64)
        self.measures = {
            "lift [m]": float(z[-1] - z[0]),
            "slip [m]": float(np.abs(slip).max()),
            "peak |det F - 1|": peak,
            "lift term": terms[0],
            "slip term": terms[1],
            "squeeze term": terms[2],
        }
        picks = sorted({n // 3, (2 * n) // 3, n})
        self.frames = [render.Frame.capture(self.model, self.states[k], time=k * self.dt) for k in picks]

    # ---------------------------------------------------------------- the Example contract

    def row(self) -> dict:
        close, lift = self.knots()
        return {
            "iteration": self.optimizer.iterations,
            "evaluations": self.optimizer.evaluations,
            "loss": self.optimizer.f,
            **{f"close {j + 1} [cm]": 100.0 * v for j, v in enumerate(close)},
            **{f"lift {j + 1} [cm]": 100.0 * v for j, v in enumerate(lift)},
            **self.measures,
            "wall_s": self.wall,
        }

    @staticmethod
    def print_row(r: dict) -> None:
        close = ", ".join(f"{v:.3f}" for k, v in r.items() if k.startswith("close"))
        lift = ", ".join(f"{v:.3f}" for k, v in r.items() if k.startswith("lift ") and k.endswith("[cm]"))
        print(
            f"iteration {r['iteration']:2d}  evaluations {r['evaluations']:2d}  loss {r['loss']:.4e}  "
            f"close ({close}) cm  lift ({lift}) cm  cube lifted {r['lift [m]'] * 100:.2f} cm  "
            f"slip {r['slip [m]'] * 1e3:.2f} mm  peak |det F - 1| {r['peak |det F - 1|']:.4f}  "
            f"terms {r['lift term']:.3g} {r['slip term']:.3g} {r['squeeze term']:.3g}  {r['wall_s']:.1f} s",
            flush=True,
        )

    def step(self):
        if self.optimizer.step():
            self.history.append(self.row())
            self.print_row(self.history[-1])
            keys = [k for k in self.history[-1] if k.startswith(("close", "lift ")) and k.endswith("[cm]")]
            plot_optimization(
                self.history,
                keys,
                self.args.plot,
                ylabel="knots: closing and lift targets [cm]",
                title=f"grasp a soft cube and lift it 5 cm in {self.args.frames} frames (BFGS)",
            )
            self.save_frames()

    def save_frames(self) -> Path:
        """Before (the first evaluation) and after (the current one) frames side by side, beside the plot."""
        path = Path(self.args.plot)
        path = path.with_name(f"{path.stem}_frames{path.suffix or '.png'}")
        (before, b), (after, a) = self.before, (self.frames, self.measures)
        titles = [f"before, {f.time:.2f} s" for f in before] + [f"after, {f.time:.2f} s" for f in after]
        for i, m in ((len(before) - 1, b), (-1, a)):  # the lift and the peak |det F − 1|
            titles[i] += f": {m['lift [m]'] * 100:.1f} cm, {m['peak |det F - 1|']:.3f}"
        return render.save_frames(self.model, before + after, path, titles)

    def render(self):
        self.viewer.begin_frame(float(self.optimizer.iterations))
        self.viewer.log_state(self.states[-1])
        self.viewer.end_frame()

    def test_final(self):
        first, last = self.history[0], self.history[-1]
        assert np.isfinite(last["loss"]) and last["loss"] < first["loss"], f"the loss did not decrease: {last}"
        assert last["peak |det F - 1|"] < first["peak |det F - 1|"], f"the squeeze did not loosen: {first} -> {last}"
        goal = lambda r: abs(r["lift [m]"] - LIFT)  # noqa: E731
        assert goal(last) < max(goal(first), 2.0e-3), f"the lift moved away from {LIFT} m: {first} -> {last}"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.set_defaults(num_frames=20)
        parser.add_argument("--cells", type=int, default=scenes.GRIP_CUBE_CELLS, help="cells across the cube")
        parser.add_argument("--frames", type=int, default=36, help="steps of 1/60 s in the rollout")
        parser.add_argument("--iterations", type=int, default=scenes.GRIP_ITERATIONS, help="VBD sweeps per step")
        parser.add_argument("--knots", type=int, default=3, help="knots of each target trajectory")
        parser.add_argument(
            "--start-close", type=float, nargs="+", default=[0.035, 0.035, 0.035], help="closing knots [m]"
        )
        parser.add_argument("--start-lift", type=float, nargs="+", default=[0.0, 0.02, 0.045], help="lift knots [m]")
        parser.add_argument("--max-step", type=float, default=0.5, help="largest step of a knot [cm]")
        parser.add_argument("--plot", default="out/grasp_optimize.png", help="loss and knots against iteration (PNG)")
        return parser
