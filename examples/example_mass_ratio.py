"""Mass ratio (paper Fig. 20): a heavy soft cube resting on a light one, 1000 : 1 in density.

Two 0.2 m Neo-Hookean cubes (E = 1e7 Pa) stand on the ground, the top one of density
1e5 kg/m³ on a bottom one of 100 kg/m³. The contact between them is the vertex–triangle and
edge–edge self-contact of the surfaces (``VBDConfig(self_contact=True)``), the one with the
ground a particle–shape contact. VBD carries the 800 kg cube on the 0.8 kg one without the
light cube collapsing or the pair bouncing apart.

    python -m newton_vbd.examples mass_ratio --viewer null --num-frames 60 [--solver newton.vbd]
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes

SIZE = 0.2  # [m] cube edge
GAP = 0.005  # [m] between the cubes and above the ground at the start


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        mu, lam = scenes.lame(args.young, 0.3)
        builder = newton.ModelBuilder()
        builder.add_ground_plane()
        n = args.cells
        self.bodies = []
        for k, density in enumerate((100.0, 100.0 * args.ratio)):
            start = builder.particle_count
            builder.add_soft_grid(
                pos=wp.vec3(-0.5 * SIZE, -0.5 * SIZE, GAP + k * (SIZE + GAP)),
                rot=wp.quat_identity(),
                vel=wp.vec3(0.0),
                dim_x=n,
                dim_y=n,
                dim_z=n,
                cell_x=SIZE / n,
                cell_y=SIZE / n,
                cell_z=SIZE / n,
                density=density,
                k_mu=mu,
                k_lambda=lam,
                k_damp=0.0,
                particle_radius=0.005,
            )
            self.bodies.append(slice(start, builder.particle_count))
        newton_vbd.color(builder)
        self.model = builder.finalize()
        # Contact stiffness [N/m] per vertex contact, of the scale of the heavy cube's weight per
        # bottom vertex over a millimetre of penetration.
        self.model.soft_contact_ke = args.contact_ke
        self.model.soft_contact_kd = 0.0
        self.model.soft_contact_mu = 0.5
        self.model.shape_material_ke.fill_(args.contact_ke)

        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        if args.solver == "newton_vbd":
            self.solver = newton_vbd.SolverVBD(
                self.model,
                iterations=args.iterations,
                self_contact=True,
                self_contact_radius=0.002,
                self_contact_margin=0.006,
            )
        else:
            self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.viewer.set_model(self.model)

    def simulate(self):
        for _ in range(self.substeps):
            self.state_0.clear_forces()
            self.pipeline.collide(self.state_0, self.contacts)
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, self.sim_dt)
            self.state_0, self.state_1 = self.state_1, self.state_0

    def step(self):
        self.simulate()
        self.sim_time += self.frame_dt

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def heights(self) -> tuple[float, float]:
        """Heights [m] of the light and heavy cubes (mean z of their vertices)."""
        q = self.state_0.particle_q.numpy()
        return tuple(float(q[b, 2].mean()) for b in self.bodies)

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "state is not finite"
        light, heavy = self.heights()
        light_top = float(q[self.bodies[0], 2].max())
        heavy_bottom = float(q[self.bodies[1], 2].min())
        print(
            f"mass_ratio [{self.args.solver}]: light cube center {light:.3f} m (rest {GAP + 0.5 * SIZE:.3f}), "
            f"heavy cube center {heavy:.3f} m, heavy bottom − light top {heavy_bottom - light_top:+.4f} m"
        )
        if self.args.solver != "newton_vbd":
            return
        assert light > 0.5 * 0.5 * SIZE, f"the light cube collapsed (center at {light:.3f} m)"
        assert heavy_bottom > light_top - 0.02, "the heavy cube sank into the light one"
        assert heavy < 2.0 * SIZE, f"the heavy cube bounced off (center at {heavy:.3f} m)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--ratio", type=float, default=1000.0, help="density ratio heavy / light")
        parser.add_argument("--cells", type=int, default=3, help="cells per cube side")
        parser.add_argument("--young", type=float, default=1.0e7, help="Young's modulus [Pa] of both cubes")
        parser.add_argument("--contact-ke", type=float, default=1.0e6, help="contact stiffness [N/m]")
        parser.add_argument("--substeps", type=int, default=4)
        parser.add_argument("--iterations", type=int, default=20)
        return parser
