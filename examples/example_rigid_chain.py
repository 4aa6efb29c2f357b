"""Rigid chain (paper Fig. 22): rigid links on ball joints, released horizontal, with a heavy end.

Twelve capsule links (0.12 m, 0.13 kg) hang from a world anchor on ball joints and carry a
7 kg steel ball at the free end (mass ratio ≈ 50). Released horizontal, the chain whips down
and swings; the joints must hold (anchors stay together) despite the heavy end.

    python -m newton_vbd.examples rigid_chain --viewer null --num-frames 120 [--solver newton.vbd]

Each body is a 6-DoF block of newton_vbd.SolverVBD (newton_vbd.rigid.system); ``--solver
newton.vbd`` swaps in Newton's AVBD solver for comparison.
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd

LINK = 0.12  # [m] joint-to-joint length of a link
RADIUS = 0.02  # [m] capsule radius
ANCHOR = wp.vec3(0.0, 0.0, 2.0)  # [m] world anchor of the first joint


def _transform_point(body_q: np.ndarray, p: np.ndarray) -> np.ndarray:
    x, y, z, w = body_q[3:7]
    u = np.array([x, y, z])
    t = 2.0 * np.cross(u, p)
    return body_q[:3] + p + w * t + np.cross(u, t)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        builder = newton.ModelBuilder()
        along_x = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), 0.5 * wp.pi)  # capsule z axis → world x
        joints, parent = [], -1
        half = 0.5 * LINK
        for i in range(args.links):
            center = ANCHOR + wp.vec3((i + 0.5) * LINK, 0.0, 0.0)
            body = builder.add_link(xform=wp.transform(center, wp.quat_identity()), label=f"link_{i}")
            builder.add_shape_capsule(
                body, xform=wp.transform(wp.vec3(0.0), along_x), radius=RADIUS, half_height=half - RADIUS
            )
            parent_xform = wp.transform(ANCHOR if parent < 0 else wp.vec3(half, 0.0, 0.0), wp.quat_identity())
            child_xform = wp.transform(wp.vec3(-half, 0.0, 0.0), wp.quat_identity())
            joints.append(builder.add_joint_ball(parent, body, parent_xform=parent_xform, child_xform=child_xform))
            parent = body
        steel = newton.ModelBuilder.ShapeConfig(density=8000.0)
        builder.add_shape_sphere(
            parent, xform=wp.transform(wp.vec3(half + 0.06, 0.0, 0.0), wp.quat_identity()), radius=0.06, cfg=steel
        )
        builder.add_articulation(joints, label="chain")
        builder.add_ground_plane()
        builder.color()
        self.model = builder.finalize()
        self.joints = joints

        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.max_gap = 0.0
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
        self.max_gap = max(self.max_gap, self.joint_gap())

    def joint_gap(self) -> float:
        """Largest distance [m] between the two anchors of a joint."""
        body_q = self.state_0.body_q.numpy()
        parent = self.model.joint_parent.numpy()
        child = self.model.joint_child.numpy()
        x_p = self.model.joint_X_p.numpy()
        x_c = self.model.joint_X_c.numpy()
        gaps = []
        for j in self.joints:
            a = x_p[j, :3] if parent[j] < 0 else _transform_point(body_q[parent[j]], x_p[j, :3])
            b = _transform_point(body_q[child[j]], x_c[j, :3])
            gaps.append(np.linalg.norm(a - b))
        return float(max(gaps))

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        body_q = self.state_0.body_q.numpy()
        assert np.isfinite(body_q).all(), "body state is not finite"
        end_drop = float(ANCHOR[2] - body_q[-1, 2])
        print(
            f"rigid_chain [{self.args.solver}]: end {end_drop:.2f} m below the anchor, "
            f"largest joint gap {self.max_gap * 1e3:.1f} mm"
        )
        assert self.max_gap < 0.02, f"a joint opened by {self.max_gap * 1e3:.1f} mm"
        if self.sim_time > 0.3:
            assert end_drop > 0.3, "the chain did not swing down"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--links", type=int, default=12)
        parser.add_argument("--substeps", type=int, default=10)
        parser.add_argument("--iterations", type=int, default=10)
        return parser
