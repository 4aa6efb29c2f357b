"""Heavy chain (paper Fig. 21): a hanging spring chain whose last particle is 1000× heavier.

The top particle is fixed; 18 light particles (1 kg) and one heavy one (1000 kg) hang on stiff
springs (k = 1e8 N/m). A large mass ratio is where Jacobi-like and position-based solvers
over-stretch the light links; VBD's per-vertex Newton steps keep the chain near rest length.

    python -m newton_vbd.examples heavy_chain --viewer null --num-frames 120 [--solver newton.vbd]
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
        scene = scenes.heavy_chain(links=args.links, mass_ratio=args.mass_ratio)
        newton_vbd.color(scene.builder)
        self.model = scene.finalize()
        self.rest_length = 0.1  # [m] scenes.heavy_chain's spacing
        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.max_stretch = 0.0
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
        self.max_stretch = max(self.max_stretch, self.link_stretch())

    def link_stretch(self) -> float:
        """Largest relative link elongation (l − l₀)/l₀ now."""
        q = self.state_0.particle_q.numpy()
        return float(np.max(np.linalg.norm(np.diff(q, axis=0), axis=1)) / self.rest_length - 1.0)

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "chain state is not finite"
        print(f"heavy_chain [{self.args.solver}]: largest link stretch {self.max_stretch:.2%}")
        if self.args.solver in ("newton_vbd", "newton.vbd"):
            # The static stretch of the links under the heavy end is m g / k ≈ 1e-4 of a link;
            # XPBD, for comparison, over-stretches them many times over at this mass ratio.
            assert self.max_stretch < 0.05, f"a link stretched {self.max_stretch:.1%} (> 5 %)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--links", type=int, default=20, help="particles in the chain")
        parser.add_argument("--mass-ratio", type=float, default=1000.0, help="heavy end mass over link mass")
        parser.add_argument("--substeps", type=int, default=1)
        parser.add_argument("--iterations", type=int, default=100)
        return parser
