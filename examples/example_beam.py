"""Beam sag (paper Fig. 13): a Neo-Hookean cantilever fixed at one end sags under gravity.

python -m newton_vbd.examples beam --viewer null --num-frames 120 [--stiffness stiff] [--solver newton.vbd]
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        scene = scenes.beam(size=args.size, stiffness=args.stiffness)
        newton_vbd.color(scene.builder)
        self.model = scene.finalize()
        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.viewer.set_model(self.model)
        self.graph = None
        if wp.get_device().is_cuda:
            with wp.ScopedCapture() as capture:
                self.simulate()
            self.graph = capture.graph

    def simulate(self):
        for _ in range(self.substeps):
            self.solver.step(self.state_0, self.state_1, self.control, None, self.sim_dt)
            self.state_0, self.state_1 = self.state_1, self.state_0

    def step(self):
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self.simulate()
        self.sim_time += self.frame_dt

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        rest = self.model.particle_q.numpy()
        assert np.isfinite(q).all(), "beam state is not finite"
        tip = int(np.argmax(rest[:, 0]))
        sag = rest[tip, 2] - q[tip, 2]
        assert 0.0 < sag < 1.0, f"beam tip sag {sag:.3f} m is outside (0, 1) m"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--stiffness", choices=sorted(scenes.BEAM_STIFFNESS), default="medium")
        parser.add_argument("--size", type=int, default=1, help="resolution multiplier")
        parser.add_argument("--substeps", type=int, default=1)
        parser.add_argument("--iterations", type=int, default=20)
        return parser
