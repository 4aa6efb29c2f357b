"""Rigid bodies into a bowl (paper Fig. 23): boxes and balls poured into a static bowl.

A static bowl (a ring of 14 tilted staves on the ground, 0.4 m floor, 0.9 m rim) receives a
column of rigid boxes and spheres dropped from above; they tumble in, collide with the bowl
and with each other, and settle at its bottom.

    python -m newton_vbd.examples bowl --viewer null --num-frames 120 [--solver newton.vbd]

Each body is a 6-DoF block of newton_vbd.SolverVBD (newton_vbd.rigid.system); ``--solver
newton.vbd`` swaps in Newton's AVBD solver for comparison.
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd

BOTTOM_RADIUS = 0.2  # [m] of the bowl's floor (the ground inside the staves)
RIM_RADIUS = 0.45  # [m]
DEPTH = 0.22  # [m]
STAVES = 14


def add_bowl(builder: newton.ModelBuilder) -> None:
    """A static bowl: a ring of thin boxes tilted outward from a floor circle to the rim."""
    tilt = float(np.arctan2(RIM_RADIUS - BOTTOM_RADIUS, DEPTH))  # from vertical
    length = float(np.hypot(RIM_RADIUS - BOTTOM_RADIUS, DEPTH))
    middle = 0.5 * (BOTTOM_RADIUS + RIM_RADIUS)
    width = 2.0 * np.pi * middle / STAVES
    for k in range(STAVES):
        azimuth = 2.0 * np.pi * k / STAVES
        rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), azimuth) * wp.quat_from_axis_angle(
            wp.vec3(0.0, 1.0, 0.0), tilt
        )
        pos = wp.vec3(middle * np.cos(azimuth), middle * np.sin(azimuth), 0.5 * DEPTH)
        builder.add_shape_box(-1, xform=wp.transform(pos, rot), hx=0.01, hy=0.55 * width, hz=0.5 * length)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        builder = newton.ModelBuilder()
        builder.add_ground_plane()
        add_bowl(builder)
        rng = np.random.default_rng(3)
        for k in range(args.bodies):
            pos = wp.vec3(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.35 + 0.13 * k)
            rot = wp.quat_from_axis_angle(
                wp.normalize(wp.vec3(*rng.normal(size=3).tolist())), float(rng.uniform(0, np.pi))
            )
            body = builder.add_body(xform=wp.transform(pos, rot), label=f"body_{k}")
            if k % 2:
                builder.add_shape_sphere(body, radius=0.05)
            else:
                builder.add_shape_box(body, hx=0.05, hy=0.04, hz=0.03)
        builder.color()
        self.model = builder.finalize()

        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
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
        self.viewer.log_contacts(self.contacts, self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        body_q = self.state_0.body_q.numpy()
        assert np.isfinite(body_q).all(), "body state is not finite"
        inside = (np.linalg.norm(body_q[:, :2], axis=1) < RIM_RADIUS) & (body_q[:, 2] < DEPTH + 0.2)
        print(
            f"bowl [{self.args.solver}]: {int(inside.sum())} of {len(body_q)} bodies inside the bowl, "
            f"lowest z {body_q[:, 2].min():.3f} m"
        )
        assert body_q[:, 2].min() > 0.0, "a body fell through the floor"
        if self.sim_time > 1.5:
            assert inside.all(), "not every body landed in the bowl"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--bodies", type=int, default=8)
        parser.add_argument("--substeps", type=int, default=10)
        parser.add_argument("--iterations", type=int, default=10)
        return parser
