"""Identify a grasp (issue 31 item 4): a soft cube's Young's modulus and the finger–cube friction
coefficient from the finger joint forces and the cube's motion in a recorded grasp.

The scene is :func:`newton_vbd.apps.scenes.gripper`: a palm on a position-driven prismatic lift, two
finger boxes on position-driven prismatic joints to it, a soft Neo-Hookean tet cube on a table. The
fingers close on the cube over ``CLOSE_TIME`` (targets ``SQUEEZE`` past touching), then from
``LIFT_START`` the lift's target rises at ``--lift-speed``: the fingers slide up the cube's sides
(friction lifts it ~1 mm off its rest and lets it slip back), so the squeeze reads E and the sliding
μ. ``--frames`` steps of 1/60 s with the true E and μ (``scenes.GRIP_YOUNG``; the pair's
μ = √(``soft_contact_mu`` · the fingers' ``shape_material_mu``) = ``scenes.GRIP_MU``) are the
recording: per frame, each finger's joint force (its drive's ke (target − q) − kd q̇, q its slide on
the palm: what a joint-force sensor reads) and every cube particle's position (markers on the
object). Starting from E and μ at ``--start-young`` and ``--start-mu`` times the truth (2× and
0.5×), each frame of the example is one BFGS iteration (:class:`newton_vbd.apps.optimize.BFGS`) on
the mean squared mismatch, force residuals over ``FORCE_SCALE`` and position residuals over
``POSITION_SCALE``, in log-parameters (log E, log μ): the two differ by five orders of magnitude and
act multiplicatively (the squeeze's stiffness, the friction force), so equal log steps compare.
Why BFGS rather than Gauss–Newton: the residuals are frames × (2 + 3 × particles) numbers, and one
reverse pass gives the loss's gradient, not their Jacobian (that is one pass a residual); with two
parameters BFGS builds the curvature from a few gradients. Each gradient is one taped grasp through
``SolverVBD.step`` and its backward, the coupled adjoint (:mod:`newton_vbd.adjoint.coupled`:
particles beside the dynamic palm and fingers on their driven joints, body–particle contacts with
friction) into ``model.tet_materials.grad`` (k_mu, k_lambda ∝ E at fixed ν) and
``model.shape_material_mu.grad`` (:mod:`newton_vbd.adjoint.materials`).

Measured (CPU, 2 shared cores; the defaults: 2 cells a side, 27 particles and 40 tets, 30 frames,
200 sweeps a step): both estimates within 2 % after 6 iterations (E +0.005 %, μ −1.3 %), at
iteration 9 (10 evaluations, the BFGS step below 1e-4) E within 9.6e-7 and μ within 2.8e-6 of the
truth, loss 1.5e2 → 6.0e-8 (the same iterates on every run; before ``SolverVBD.reset`` cleared the
joints' carried multipliers, each evaluation's rollout started from the previous one's joint state,
and 11 evaluations ended at 2.6e-6 / 8.1e-7); 1.9–2.6 s an evaluation (30 steps and their backward;
19–23 s for the 10 on a quiet machine), 35 s in all.
The gradient: two taped steps of this grasp against float64 central differences of the coupled
reference (:mod:`newton_vbd.reference.coupled`, contacts held as detected) agree to ≤ 1e-4 while the
fingers squeeze and ≤ 5.3e-4 while they slide (``particle_qd``, ``body_qd``, ``shape_material_mu``,
``_ke``). Against central differences of this example's own float32 loss they differ by 0.07–0.7 % at
the 30-frame start and up to 20 % at some iterates: the forward re-detects each step's contact normals
and points (the finger boxes' edges graze the cube's top and bottom rows), which the adjoint holds
per step; the loss is still zero at the truth, which the fit reaches.

python -m newton_vbd.examples identify_grasp --viewer null --num-frames 12 [--plot out/identify_grasp.png]
"""

import time

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.apps.optimize import BFGS
from newton_vbd.apps.plots import plot_optimization

# The loss kernels below are differentiated (tape.backward) whatever wp.config.enable_backward says.
wp.set_module_options({"enable_backward": True})

SQUEEZE = 0.006
"""[m] the fingers' closed target past the touching coordinate (``scenes.GRIP_TOUCH``)."""
CLOSE_TIME, LIFT_START = 0.08, 0.15
"""[s] the fingers' targets ramp from open to closed over CLOSE_TIME; the palm rises from LIFT_START."""
FORCE_SCALE, POSITION_SCALE = 0.01, 1.0e-4
"""[N], [m] the residuals' units in the loss: a 10 mN force error weighs as a 0.1 mm position error."""


@wp.kernel
def finger_force_error(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    palm: int,
    finger: wp.vec2i,
    rest_x: wp.vec2,  # the fingers' x relative to the palm at q = 0 (open)
    target: wp.vec2,  # this frame's joint targets [m]
    drive: wp.vec2,  # (ke [N/m], kd [N·s/m])
    recorded: wp.array[wp.vec2],
    frame: int,
    weight: float,
    # Out:
    force_out: wp.array[wp.vec2],
    loss: wp.array[float],
):
    """Each finger's drive force f = ke (target − q) − kd q̇ (q its slide on the palm along its closing
    axis: +x for the left finger, −x for the right), and loss += weight · |f − recorded|²; one thread."""
    f = wp.vec2(0.0)
    x_palm = wp.transform_get_translation(body_q[palm])[0]
    v_palm = wp.spatial_top(body_qd[palm])[0]
    for i in range(2):
        side = 1.0 - 2.0 * float(i)  # the left finger (i = 0) closes along +x, the right along −x
        b = finger[i]
        q = side * (wp.transform_get_translation(body_q[b])[0] - x_palm - rest_x[i])
        qd = side * (wp.spatial_top(body_qd[b])[0] - v_palm)
        f[i] = drive[0] * (target[i] - q) - drive[1] * qd
    force_out[frame] = f
    d = f - recorded[frame]
    wp.atomic_add(loss, 0, weight * wp.dot(d, d))


@wp.kernel
def position_error(q: wp.array[wp.vec3], target: wp.array[wp.vec3], weight: float, loss: wp.array[float]):
    """loss += weight · |q_i − target_i|² (one thread per particle)."""
    i = wp.tid()
    d = q[i] - target[i]
    wp.atomic_add(loss, 0, weight * wp.dot(d, d))


@wp.kernel
def set_materials(young_scale: float, base: wp.array2d[float], materials: wp.array2d[float]):
    """Every tet's (k_mu, k_lambda) = young_scale × the scene's (both are linear in E at fixed ν)."""
    t = wp.tid()
    materials[t, 0] = young_scale * base[t, 0]
    materials[t, 1] = young_scale * base[t, 1]


@wp.kernel
def set_friction(shapes: wp.vec2i, mu: float, shape_mu: wp.array[float]):
    shape_mu[shapes[0]] = mu
    shape_mu[shapes[1]] = mu


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        scene = scenes.gripper(cells=args.cells)
        self.model = model = scene.builder.finalize(requires_grad=True)
        model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scene.soft_contact
        self.dt = scene.dt
        finger_shapes = [s for s, b in enumerate(model.shape_body.numpy()) if b in scenes.GRIP_FINGERS]
        self.finger_shapes = wp.vec2i(*finger_shapes)
        self.truth = np.array([scenes.GRIP_YOUNG, np.sqrt(model.soft_contact_mu * scenes.GRIP_MU)])
        """(E [Pa], the finger–cube pair's μ) of the recording."""
        self.base_materials = wp.clone(model.tet_materials, requires_grad=False)  # at E = GRIP_YOUNG
        self.pipeline = newton.CollisionPipeline(model)
        self.contacts = self.pipeline.contacts()
        config = newton_vbd.VBDConfig(iterations=args.iterations)
        self.solver = newton_vbd.SolverVBD(model, config=config)
        self.states = [model.state(requires_grad=True) for _ in range(args.frames + 1)]
        rest = model.body_q.numpy()
        self.rest_x = wp.vec2(*(float(rest[b, 0] - rest[scenes.GRIP_PALM, 0]) for b in scenes.GRIP_FINGERS))
        self.drive = wp.vec2(*scenes.GRIP_FINGER_DRIVE)
        self.targets, self.controls = [], []
        for k in range(args.frames):
            t = (k + 1) * self.dt  # the targets at the step's end
            closing = (scenes.GRIP_TOUCH + SQUEEZE) * min(1.0, t / CLOSE_TIME)
            lift = args.lift_speed * max(t - LIFT_START, 0.0)
            self.targets.append(wp.vec2(closing, closing))
            control = model.control()
            control.joint_target_q = wp.array([lift, closing, closing], dtype=float)
            self.controls.append(control)
        self.loss = wp.zeros(1, dtype=float, requires_grad=True)
        self.forces = wp.zeros(args.frames, dtype=wp.vec2, requires_grad=True)
        self.weight_f = 1.0 / (args.frames * 2 * FORCE_SCALE**2)
        self.weight_x = 1.0 / (args.frames * model.particle_count * POSITION_SCALE**2)

        self.recording = self.rollout(self.truth)
        start = self.truth * np.array([args.start_young, args.start_mu])
        self.wall = 0.0
        self.optimizer = BFGS(self.evaluate, np.log(start), max_step=args.max_step)
        self.history = [self.row()]
        self.print_row(self.history[-1])
        self.viewer.set_model(model)

    # ---------------------------------------------------------------- the grasp, its loss and gradient

    def set_parameters(self, theta) -> None:
        """E [Pa] into the tets, the pair's μ into the fingers' ``shape_material_mu`` (μ² / soft_contact_mu)."""
        young, mu = (float(v) for v in theta)
        model = self.model
        wp.launch(
            set_materials,
            dim=model.tet_count,
            inputs=[young / scenes.GRIP_YOUNG, self.base_materials],
            outputs=[model.tet_materials],
        )
        mu_finger = mu * mu / model.soft_contact_mu
        wp.launch(set_friction, dim=1, inputs=[self.finger_shapes, mu_finger], outputs=[model.shape_material_mu])

    def _simulate(self, tape=None) -> None:
        """The grasp from the model's rest state; the steps on ``tape`` where given (detection is not
        differentiated)."""
        self.solver.reset(self.states[0])  # rest state, no velocity history from the previous rollout
        for k in range(self.args.frames):
            state = self.states[k]
            self.pipeline.collide(state, self.contacts)
            if tape is None:
                self.solver.step(state, self.states[k + 1], self.controls[k], self.contacts, self.dt)
            else:
                with tape:
                    self.solver.step(state, self.states[k + 1], self.controls[k], self.contacts, self.dt)

    def _measure(self, recorded_forces, recorded_q) -> None:
        """loss += the mismatch of every frame's finger forces and particle positions (on the tape)."""
        model = self.model
        for k in range(self.args.frames):
            s = self.states[k + 1]
            wp.launch(
                finger_force_error,
                dim=1,
                inputs=[
                    s.body_q,
                    s.body_qd,
                    scenes.GRIP_PALM,
                    wp.vec2i(*scenes.GRIP_FINGERS),
                    self.rest_x,
                    self.targets[k],
                    self.drive,
                    recorded_forces,
                    k,
                    self.weight_f,
                ],
                outputs=[self.forces, self.loss],
            )
            if recorded_q is not None:
                wp.launch(
                    position_error,
                    dim=model.particle_count,
                    inputs=[s.particle_q, recorded_q[k], self.weight_x],
                    outputs=[self.loss],
                )

    def rollout(self, theta) -> dict:
        """Simulate the grasp with ``theta`` = (E, μ) (no tape): the recording, copies."""
        self.set_parameters(theta)
        self._simulate()
        zeros = wp.zeros(self.args.frames, dtype=wp.vec2)
        self._measure(zeros, None)
        return {
            "forces": wp.clone(self.forces, requires_grad=False),
            "q": [wp.clone(s.particle_q, requires_grad=False) for s in self.states[1:]],
            "center": np.array([s.particle_q.numpy().mean(axis=0) for s in self.states[1:]]),
            "fingers_z": np.array([s.body_q.numpy()[scenes.GRIP_FINGERS[0], 2] for s in self.states[1:]]),
        }

    def evaluate(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Loss and its gradient in p = (log E, log μ): one taped grasp and its backward."""
        start = time.perf_counter()
        theta = np.exp(p)
        self.set_parameters(theta)
        self.loss.zero_()
        tape = wp.Tape()
        self._simulate(tape)
        with tape:
            self._measure(self.recording["forces"], self.recording["q"])
        tape.backward(self.loss)
        model = self.model
        materials, grad = model.tet_materials.numpy(), model.tet_materials.grad.numpy()
        # k_mu, k_lambda ∝ E: d/dlog E = Σ (∂L/∂k_mu k_mu + ∂L/∂k_lambda k_lambda).
        d_log_young = float(np.sum(grad[:, :2] * materials[:, :2]))
        # μ_finger = μ² / soft_contact_mu: d/dlog μ = 2 μ_finger ∂L/∂μ_finger (both fingers).
        shapes = list(self.finger_shapes)
        mu_finger = model.shape_material_mu.numpy()[shapes]
        d_log_mu = float(np.sum(2.0 * mu_finger * model.shape_material_mu.grad.numpy()[shapes]))
        tape.zero()
        self.wall += time.perf_counter() - start
        return float(self.loss.numpy()[0]), np.array([d_log_young, d_log_mu])

    # ---------------------------------------------------------------- the Example contract

    def row(self) -> dict:
        young, mu = np.exp(self.optimizer.p)
        return {
            "iteration": self.optimizer.iterations,
            "evaluations": self.optimizer.evaluations,
            "loss": self.optimizer.f,
            "E": young,
            "mu": mu,
            "E / E*": young / self.truth[0],
            "μ / μ*": mu / self.truth[1],
            "wall_s": self.wall,
        }

    @staticmethod
    def print_row(r: dict) -> None:
        print(
            f"iteration {r['iteration']:2d}  evaluations {r['evaluations']:2d}  loss {r['loss']:.3e}  "
            f"E {r['E']:.4e} Pa ({r['E / E*'] - 1.0:+.3%})  μ {r['mu']:.4f} ({r['μ / μ*'] - 1.0:+.3%})  "
            f"{r['wall_s']:.1f} s",
            flush=True,
        )

    def step(self):
        if self.optimizer.step():
            self.history.append(self.row())
            self.print_row(self.history[-1])
            plot_optimization(
                self.history,
                ["E / E*", "μ / μ*"],
                self.args.plot,
                truth={"E / E*": 1.0, "μ / μ*": 1.0},
                ylabel="estimate / truth",
                log_params=True,
                title=f"identify E and μ of a grasp from {self.args.frames} frames (BFGS, log-parameters)",
            )

    def render(self):
        self.viewer.begin_frame(float(self.optimizer.iterations))
        self.viewer.log_state(self.states[-1])
        self.viewer.log_points("/recording", self.recording["q"][-1], 0.003, (1.0, 0.3, 0.1))
        self.viewer.end_frame()

    def errors(self) -> np.ndarray:
        """|θ/θ* − 1| of (E, the pair's μ) now."""
        r = self.row()
        return np.abs(np.array([r["E / E*"], r["μ / μ*"]]) - 1.0)

    def test_final(self):
        first, last = self.history[0], self.history[-1]
        start_errors = np.abs(np.array([first["E / E*"], first["μ / μ*"]]) - 1.0)
        assert np.isfinite(last["loss"]) and last["loss"] < first["loss"], f"the loss did not decrease: {last}"
        errors = self.errors()
        assert np.all(errors < start_errors), f"(E, μ) errors {errors} not below the start's {start_errors}"
        if self.args.num_frames >= FULL_ITERATIONS:  # the full fit: both within 2 %
            assert np.all(errors < 0.02), f"(E, μ) errors {errors} after {self.optimizer.iterations} iterations"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.set_defaults(num_frames=FULL_ITERATIONS)
        parser.add_argument("--cells", type=int, default=2, help="the cube's cells a side")
        parser.add_argument("--frames", type=int, default=30, help="recorded steps of 1/60 s")
        parser.add_argument("--iterations", type=int, default=200, help="VBD sweeps per step")
        parser.add_argument("--lift-speed", type=float, default=0.1, help="the palm's lift [m/s]")
        parser.add_argument("--start-young", type=float, default=2.0, help="start E as a multiple of the truth")
        parser.add_argument("--start-mu", type=float, default=0.5, help="start μ as a multiple of the truth")
        parser.add_argument("--max-step", type=float, default=0.7, help="largest log-parameter step per iteration")
        parser.add_argument("--plot", default="out/identify_grasp.png", help="loss and estimates per iteration (PNG)")
        return parser


FULL_ITERATIONS = 12
"""BFGS iterations of the full fit (the default --num-frames), after which both estimates must be within 2 %."""


if __name__ == "__main__":
    viewer, args = newton.examples.init(Example.create_parser())
    newton.examples.run(Example(viewer, args), args)
