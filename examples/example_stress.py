"""Single-iteration stress test (paper Fig. 16): a soft body yanked around by one vertex.

A 0.4 m Neo-Hookean cube (8 × 8 × 8 cells, E = 1e6 Pa, 100 kg/m³) hangs from one corner vertex that is
moved kinematically: pulled 2 m up and away in half a second, then whirled on a 1 m circle.
Each 60 Hz frame is one step of one iteration (every vertex updated once), far from
converged: the body trails the grabbed vertex, stretched, but stays finite and bounded and
follows it (Newton's SolverVBD and SolverXPBD, swapped in with --solver, are reported too).

    python -m newton_vbd.examples stress --viewer null --num-frames 120 [--iterations 1] [--solver newton.vbd]
"""

import math

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes

PULL_TIME = 0.5  # [s] of the straight pull
CIRCLE_RADIUS = 1.0  # [m]
CIRCLE_PERIOD = 1.5  # [s]


@wp.kernel
def move_particle(index: int, target: wp.vec3, particle_q: wp.array[wp.vec3], particle_qd: wp.array[wp.vec3]):
    particle_q[index] = target
    particle_qd[index] = wp.vec3(0.0)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        mu, lam = scenes.lame(1.0e6, 0.3)
        n, size = args.cells, 0.4
        builder = newton.ModelBuilder()
        builder.add_soft_grid(
            pos=wp.vec3(-0.5 * size, -0.5 * size, 1.0),
            rot=wp.quat_identity(),
            vel=wp.vec3(0.0),
            dim_x=n,
            dim_y=n,
            dim_z=n,
            cell_x=size / n,
            cell_y=size / n,
            cell_z=size / n,
            density=100.0,
            k_mu=mu,
            k_lambda=lam,
            k_damp=0.0,
        )
        rest = np.asarray(builder.particle_q)
        # The grabbed vertex: the top corner with the largest x + y.
        top = np.flatnonzero(np.isclose(rest[:, 2], rest[:, 2].max()))
        self.grabbed = int(top[np.argmax(rest[top, 0] + rest[top, 1])])
        builder.particle_mass[self.grabbed] = 0.0
        builder.particle_flags[self.grabbed] = int(builder.particle_flags[self.grabbed]) & ~int(
            newton.ParticleFlags.ACTIVE
        )
        newton_vbd.color(builder)
        self.model = builder.finalize()
        self.start = rest[self.grabbed].astype(np.float64)
        self.frame_dt = 1.0 / 60.0
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.viewer.set_model(self.model)

    def target(self, t: float) -> np.ndarray:
        """Where the grabbed vertex is at time t [s]: a straight pull, then a circle."""
        pulled = self.start + np.array([1.0, 1.0, 1.4]) * 2.0 / math.sqrt(1.0 + 1.0 + 1.96)
        if t <= PULL_TIME:
            s = t / PULL_TIME
            return self.start + (pulled - self.start) * (3.0 * s * s - 2.0 * s * s * s)
        angle = 2.0 * math.pi * (t - PULL_TIME) / CIRCLE_PERIOD
        return pulled + CIRCLE_RADIUS * np.array([math.cos(angle) - 1.0, math.sin(angle), 0.0])

    def step(self):
        target = wp.vec3(*self.target(self.sim_time + self.frame_dt).tolist())
        wp.launch(
            move_particle,
            dim=1,
            inputs=[self.grabbed, target],
            outputs=[self.state_0.particle_q, self.state_0.particle_qd],
        )
        self.solver.step(self.state_0, self.state_1, self.control, None, self.frame_dt)
        self.state_0, self.state_1 = self.state_1, self.state_0
        self.sim_time += self.frame_dt

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "the body's state is not finite"
        grabbed = q[self.grabbed]
        center = np.delete(q, self.grabbed, axis=0).mean(axis=0)
        extent = float(np.max(q.max(axis=0) - q.min(axis=0)))
        followed = float(np.linalg.norm(center - grabbed))
        print(
            f"stress [{self.args.solver}]: body center {followed:.2f} m from the grabbed vertex, extent {extent:.2f} m"
        )
        if self.args.solver != "newton_vbd":
            return  # the comparison solvers are reported, not held to VBD's claim
        # One iteration leaves the body far from converged (visibly stretched behind the grabbed
        # vertex) but bounded: it neither explodes nor stops following.
        assert extent < 10.0, f"the 0.4 m body spread over {extent:.1f} m"
        if self.sim_time > PULL_TIME:
            moved = float(np.linalg.norm(center - (self.start - np.array([0.0, 0.0, 0.2]))))
            assert moved > 0.5, f"the body did not follow the grabbed vertex (its center moved {moved:.2f} m)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--cells", type=int, default=8, help="cells per side of the cube")
        parser.add_argument("--iterations", type=int, default=1)
        return parser
