"""Robot gripper lifting a soft cube: MuJoCo drives the robot, VBD the soft body, in one loop.

A two-finger gantry gripper (``assets/gripper.xml``, imported with Newton's ``add_mjcf``) is
driven by joint position targets through Newton's SolverMuJoCo (MuJoCo Warp). A 0.1 m
Neo-Hookean cube on the ground is simulated by VBD. The coupling is one-way: the robot's links
are mirrored into the soft model as kinematic bodies carrying the same collision shapes, and
every substep copies the robot's body poses and velocities onto them, so the particles collide
with (and, by friction, are carried by) the moving fingers while the robot does not feel the cube.

    robot model ── SolverMuJoCo.step ──► body_q, body_qd ──copy──► soft model's kinematic bodies
    soft model  ── CollisionPipeline.collide ──► SolverVBD.step (particles)

The gripper descends, closes on the cube, lifts it and holds it.

    python -m newton_vbd.examples robot_gripper --viewer null --num-frames 150 [--solver newton.vbd]
"""

from pathlib import Path

import newton
import newton.examples
import numpy as np
import warp as wp
from newton.solvers import SolverMuJoCo

import newton_vbd
from newton_vbd.apps import scenes

ASSET = Path(__file__).resolve().parent / "assets" / "gripper.xml"
CUBE = 0.1  # [m] edge of the soft cube
CARRIAGE_HEIGHT = 0.30  # [m] of the carriage at joint position 0 (gripper.xml)
PAD_REACH = 0.135  # [m] from the carriage down to the bottom of the finger pads
FINGER_GAP = 0.08  # [m] from the center to a pad's inner face when the fingers are open

# Key frames (time [s], lift [m], finger closing [m]): descend, close, lift, hold.
KEYS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.6, 0.015 + PAD_REACH - CARRIAGE_HEIGHT, 0.0],
        [1.0, 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
        [1.8, 0.12 + 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
        [10.0, 0.12 + 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
    ]
)


def targets(t: float) -> np.ndarray:
    """Joint position targets (lift, left, right) at time t [s]."""
    lift = np.interp(t, KEYS[:, 0], KEYS[:, 1])
    close = np.interp(t, KEYS[:, 0], KEYS[:, 2])
    return np.array([lift, close, close], dtype=np.float32)


def build_robot() -> newton.ModelBuilder:
    builder = newton.ModelBuilder()
    SolverMuJoCo.register_custom_attributes(builder)
    builder.add_mjcf(str(ASSET))
    for dof in range(builder.joint_dof_count):
        builder.joint_target_mode[dof] = int(newton.JointTargetMode.POSITION)
        builder.joint_target_ke[dof] = 2.0e4
        builder.joint_target_kd[dof] = 5.0e2
    return builder


def add_robot_proxies(builder: newton.ModelBuilder, robot: newton.Model) -> None:
    """Kinematic twins of the robot's bodies, with its collision boxes, spheres and capsules."""
    body_q = robot.body_q.numpy()
    shape_body = robot.shape_body.numpy()
    shape_type = robot.shape_type.numpy()
    shape_scale = robot.shape_scale.numpy()
    shape_xform = robot.shape_transform.numpy()
    for b in range(robot.body_count):
        proxy = builder.add_body(xform=wp.transform(*np.split(body_q[b], [3])), is_kinematic=True, label=f"robot_{b}")
        for s in np.flatnonzero(shape_body == b):
            xform = wp.transform(*np.split(shape_xform[s], [3]))
            hx, hy, hz = (float(v) for v in shape_scale[s])
            if shape_type[s] == newton.GeoType.BOX:
                builder.add_shape_box(proxy, xform=xform, hx=hx, hy=hy, hz=hz)
            elif shape_type[s] == newton.GeoType.SPHERE:
                builder.add_shape_sphere(proxy, xform=xform, radius=hx)
            elif shape_type[s] == newton.GeoType.CAPSULE:
                builder.add_shape_capsule(proxy, xform=xform, radius=hx, half_height=hy)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0

        # The robot: MJCF → Newton model → MuJoCo Warp.
        self.robot = build_robot().finalize()
        self.robot_solver = SolverMuJoCo(self.robot, use_mujoco_cpu=args.mujoco_cpu)
        self.robot_state_0 = self.robot.state()
        self.robot_state_1 = self.robot.state()
        self.robot_control = self.robot.control()
        newton.eval_fk(self.robot, self.robot.joint_q, self.robot.joint_qd, self.robot_state_0)

        # The soft side: a tet cube on the ground and the robot's links as kinematic colliders.
        mu, lam = scenes.lame(args.young, 0.4)
        n = args.cells
        builder = newton.ModelBuilder()
        builder.add_ground_plane()
        builder.add_soft_grid(
            pos=wp.vec3(-0.5 * CUBE, -0.5 * CUBE, 0.001),
            rot=wp.quat_identity(),
            vel=wp.vec3(0.0),
            dim_x=n,
            dim_y=n,
            dim_z=n,
            cell_x=CUBE / n,
            cell_y=CUBE / n,
            cell_z=CUBE / n,
            density=500.0,
            k_mu=mu,
            k_lambda=lam,
            k_damp=1.0e-2,
            particle_radius=0.003,
        )
        add_robot_proxies(builder, self.robot)
        builder.color()  # body colors, which Newton's SolverVBD asks for
        newton_vbd.color(builder)  # particle colors of every element kind
        self.model = builder.finalize()
        self.model.soft_contact_ke = args.contact_ke
        self.model.soft_contact_kd = 0.0
        self.model.soft_contact_mu = 1.0
        self.model.shape_material_ke.fill_(args.contact_ke)
        self.model.shape_material_mu.fill_(1.0)
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        self.pipeline = newton.CollisionPipeline(self.model, soft_contact_gap=0.01)
        self.contacts = self.pipeline.contacts()
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.rest_center = self.cube_center()
        self.viewer.set_model(self.model)

    def cube_center(self) -> np.ndarray:
        return self.state_0.particle_q.numpy().mean(axis=0)

    def mirror_robot(self) -> None:
        """One-way coupling: the soft model's kinematic twins take the robot's poses and twists."""
        for state in (self.state_0, self.state_1):
            wp.copy(state.body_q, self.robot_state_0.body_q)
            wp.copy(state.body_qd, self.robot_state_0.body_qd)

    def step(self):
        self.robot_control.joint_target_q.assign(targets(self.args.speed * (self.sim_time + self.frame_dt)))
        for _ in range(self.substeps):
            self.robot_solver.step(self.robot_state_0, self.robot_state_1, self.robot_control, None, self.sim_dt)
            self.robot_state_0, self.robot_state_1 = self.robot_state_1, self.robot_state_0
            self.mirror_robot()
            self.state_0.clear_forces()
            self.pipeline.collide(self.state_0, self.contacts)
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, self.sim_dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
        self.sim_time += self.frame_dt

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "soft body state is not finite"
        assert np.isfinite(self.robot_state_0.body_q.numpy()).all(), "robot state is not finite"
        moved = self.cube_center() - self.rest_center
        print(
            f"robot_gripper [{self.args.solver}]: soft cube center moved {np.round(moved, 3).tolist()} m "
            f"at t = {self.sim_time:.2f} s"
        )
        if self.args.speed * self.sim_time >= KEYS[2, 0]:
            assert float(np.abs(moved).max()) > 0.003, "the gripper did not move the soft body"
        if self.args.speed * self.sim_time >= KEYS[3, 0]:
            assert moved[2] > 0.05, f"the cube was not lifted (center rose {moved[2]:.3f} m)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=["newton_vbd", "newton.vbd"], default="newton_vbd")
        parser.add_argument("--cells", type=int, default=5, help="cells per cube side")
        parser.add_argument("--young", type=float, default=5.0e4, help="Young's modulus of the cube [Pa]")
        parser.add_argument("--contact-ke", type=float, default=5.0e4, help="particle contact stiffness [N/m]")
        parser.add_argument("--substeps", type=int, default=10)
        parser.add_argument("--iterations", type=int, default=10)
        parser.add_argument("--speed", type=float, default=1.0, help="play the robot's key frames this much faster")
        parser.add_argument("--mujoco-cpu", action="store_true", help="MuJoCo's C library instead of MuJoCo Warp")
        return parser
