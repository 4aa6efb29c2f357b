"""Robot gripper lifting a soft cube: MuJoCo drives the robot, VBD the soft body, coupled two-way.

A two-finger gantry gripper (``assets/gripper.xml``, imported with Newton's ``add_mjcf``) is
driven by joint position targets through Newton's SolverMuJoCo (MuJoCo Warp). A 0.1 m
Neo-Hookean cube on the ground is simulated by VBD. One Newton model holds both; Newton's
SolverCoupledProxy splits it into two entries and couples them two-way with lagged impulses:

    "mjc" entry  SolverMuJoCo owns the gripper's bodies and joints
    "vbd" entry  SolverVBD owns the cube's particles; the gripper's bodies enter it as proxies
                 (free bodies with scaled MuJoCo effective masses, re-posed from MuJoCo every step)

Every substep MuJoCo steps with last step's coupling wrench applied to the gripper; VBD steps the
cube against the proxies; the proxies' momentum change in VBD is harvested as the next coupling
wrench. So the robot feels the cube: while it holds it, the vertical part of the wrench on the
gripper balances the cube's weight, and the lift drive carries gripper and cube.

Two settings make the harvested feedback mean what it says. It is the proxies' momentum change
over one VBD step, so it is only as good as VBD's convergence of the pad–cube contact in the step.

- ``--mass-scale 30``: with MuJoCo's effective masses (about 1.5 kg per finger, m/h² ≈ 1e5 N/m at
  300 Hz) the squeezed contact (about 25 particles × 5e4 N/m) is ten times stiffer than the
  proxies' inertia; the particle / body sweeps barely move the proxies, a lagged force is nearly a
  fixed point and the feedback wanders (ours: 3.5× the cube's weight, 35× with the next setting
  off; Newton's: 1.4×). Proxies 30× heavier are led by their inertia and the sweeps converge.
- ``--friction-epsilon 1e-2`` (Newton's default, and its coupled example's): at our default 1e-3
  the static-friction stiffness μN/(ε_v h) that holds the cube is ten times higher, the sweeps leave
  it unconverged, and the load reads 6 % (5 substeps) to 13 % (10 substeps) high.

Measured (mean over the hold, downward force on the gripper / cube weight; the lift drive's force
beyond the gripper's weight agrees to 0.3 %):

    speed 2, 5 substeps (CI)   newton_vbd 1.00   newton.vbd 1.07
    speed 1, 10 substeps       newton_vbd 1.01   newton.vbd 1.00

The gripper descends, closes on the cube, lifts it and holds it.

    python -m newton_vbd.examples robot_gripper --viewer null --num-frames 150 [--solver newton.vbd]
"""

from pathlib import Path

import newton
import newton.examples
import numpy as np
import warp as wp
from newton.solvers import SolverMuJoCo
from newton.solvers.experimental.coupled import SolverCoupledProxy

import newton_vbd
from newton_vbd.apps import scenes

ASSET = Path(__file__).resolve().parent / "assets" / "gripper.xml"
CUBE = 0.1  # [m] edge of the soft cube
CUBE_DENSITY = 500.0  # [kg/m^3] (add_soft_grid lumps 0.864 kg onto the particles; the weight uses those)
CARRIAGE_HEIGHT = 0.30  # [m] of the carriage at joint position 0 (gripper.xml)
PAD_REACH = 0.135  # [m] from the carriage down to the bottom of the finger pads
FINGER_GAP = 0.08  # [m] from the center to a pad's inner face when the fingers are open
LIFT = 0.12  # [m] the cube is raised by

# Key frames (time [s], lift [m], finger closing [m]): descend, close, lift, hold.
KEYS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.6, 0.015 + PAD_REACH - CARRIAGE_HEIGHT, 0.0],
        [1.0, 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
        [1.8, LIFT + 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
        [10.0, LIFT + 0.015 + PAD_REACH - CARRIAGE_HEIGHT, FINGER_GAP - 0.5 * CUBE + 0.012],
    ]
)
HOLD_SETTLE = 0.25  # [s] after the lift ends before the held grip is measured (the cube stops swinging)
# Measured load / weight while held (module docstring): 1.00 to 1.07 over both solvers and both
# step sizes. 10 % passes those and fails a coupling that is one-way (0) or unconverged (3.5 at
# mass scale 1; 1.13 with our default friction_epsilon at 10 substeps).
WEIGHT_TOLERANCE = 0.10


def targets(t: float) -> np.ndarray:
    """Joint position targets (lift, left, right) at time t [s]."""
    lift = np.interp(t, KEYS[:, 0], KEYS[:, 1])
    close = np.interp(t, KEYS[:, 0], KEYS[:, 2])
    return np.array([lift, close, close], dtype=np.float32)


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0

        # One model: the robot from its MJCF, then the ground and the soft cube.
        builder = newton.ModelBuilder()
        SolverMuJoCo.register_custom_attributes(builder)
        builder.add_mjcf(str(ASSET))
        for dof in range(builder.joint_dof_count):
            builder.joint_target_mode[dof] = int(newton.JointTargetMode.POSITION)
            builder.joint_target_ke[dof] = 2.0e4
            builder.joint_target_kd[dof] = 5.0e2
        # gripper.xml's geoms take no MuJoCo contacts (contype = conaffinity = 0), so add_mjcf
        # imports them without collision flags; they touch particles only, in VBD.
        for shape in range(builder.shape_count):
            builder.shape_flags[shape] |= int(newton.ShapeFlags.COLLIDE_PARTICLES)
        robot_bodies = list(range(builder.body_count))
        robot_joints = list(range(builder.joint_count))
        builder.add_ground_plane()
        mu, lam = scenes.lame(args.young, 0.4)
        n = args.cells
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
            density=CUBE_DENSITY,
            k_mu=mu,
            k_lambda=lam,
            k_damp=1.0e-2,
            particle_radius=0.003,
        )
        builder.color()  # body colors, which Newton's SolverVBD asks for
        newton_vbd.color(builder)  # particle colors of every element kind
        self.model = builder.finalize()
        self.model.soft_contact_ke = args.contact_ke
        self.model.soft_contact_kd = 0.0
        self.model.soft_contact_mu = 1.0
        self.model.shape_material_ke.fill_(args.contact_ke)
        self.model.shape_material_mu.fill_(1.0)
        self.robot_bodies = robot_bodies
        self.cube_mass = float(self.model.particle_mass.numpy().sum())

        self.solver = SolverCoupledProxy(
            model=self.model,
            entries=[
                SolverCoupledProxy.Entry(
                    name="mjc",
                    solver=lambda view: SolverMuJoCo(view, use_mujoco_cpu=args.mujoco_cpu),
                    bodies=robot_bodies,
                    joints=robot_joints,
                ),
                SolverCoupledProxy.Entry(
                    name="vbd",
                    solver=lambda view: newton_vbd.make_solver(
                        args.solver, view, iterations=args.iterations, friction_epsilon=args.friction_epsilon
                    ),
                    particles=list(range(self.model.particle_count)),
                ),
            ],
            coupling=SolverCoupledProxy.Config(
                proxies=[
                    SolverCoupledProxy.Proxy(
                        source="mjc",
                        destination="vbd",
                        bodies=robot_bodies,
                        collision_pipeline=lambda view: newton.CollisionPipeline(view, soft_contact_gap=0.01),
                        collide_interval=1,
                        mass_scale=args.mass_scale,
                        mode=args.coupling_mode,
                    )
                ],
                iterations=args.proxy_iterations,
            ),
        )
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)
        self.rest_center = self.cube_center()
        self.held = []  # per frame while holding: (coupling force z [N], lift drive [N], cube - pad height [m])
        self.viewer.set_model(self.model)

    def cube_center(self) -> np.ndarray:
        return self.state_0.particle_q.numpy().mean(axis=0)

    def coupling_wrench(self) -> np.ndarray:
        """The wrench [N, N m] the cube applies to the gripper, summed over its bodies (world frame).

        The proxy coupler feeds it to MuJoCo as the gripper bodies' applied wrench (body_f), so it
        is read from the MuJoCo entry's input state; the example's own body_f is zero.
        """
        return self.solver.entry_state("mjc", "input").body_f.numpy().sum(axis=0)

    def pad_height(self) -> float:
        return float(self.state_0.body_q.numpy()[self.robot_bodies[1:], 2].mean())

    def lift_drive_force(self) -> float:
        """MuJoCo's actuator force on the lift joint [N]: it carries the gripper and what it holds."""
        mjc = self.solver.solver("mjc")
        if self.args.mujoco_cpu:
            return float(mjc.mj_data.qfrc_actuator[0])
        return float(mjc.mjw_data.qfrc_actuator.numpy()[0, 0])

    def step(self):
        self.control.joint_target_q.assign(targets(self.args.speed * (self.sim_time + self.frame_dt)))
        force_z = drive = 0.0
        for _ in range(self.substeps):
            self.state_0.clear_forces()
            self.solver.step(self.state_0, self.state_1, self.control, None, self.sim_dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            force_z += self.coupling_wrench()[2] / self.substeps
            drive += self.lift_drive_force() / self.substeps
        self.sim_time += self.frame_dt
        if self.args.speed * self.sim_time >= KEYS[3, 0] + HOLD_SETTLE:
            self.held.append((force_z, drive, self.cube_center()[2] - self.pad_height()))

    def render(self):
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def grip_ratios(self) -> tuple[float, float]:
        """The cube's load on the robot while held, over the cube's weight, measured two ways:
        the downward coupling force on the gripper bodies, and the lift drive's force beyond the
        gripper's own weight (MuJoCo's side of the same load). Means over the held frames."""
        g = float(np.linalg.norm(self.model.gravity.numpy()[0]))
        force_z, drive, _ = np.mean(self.held, axis=0)
        gripper_weight = float(self.model.body_mass.numpy()[self.robot_bodies].sum()) * g
        weight = self.cube_mass * g
        return -float(force_z) / weight, (float(drive) - gripper_weight) / weight

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "soft body state is not finite"
        assert np.isfinite(self.state_0.body_q.numpy()).all(), "robot state is not finite"
        moved = self.cube_center() - self.rest_center
        print(
            f"robot_gripper [{self.args.solver}]: soft cube center moved {np.round(moved, 3).tolist()} m "
            f"at t = {self.sim_time:.2f} s"
        )
        if self.args.speed * self.sim_time >= KEYS[2, 0]:
            assert float(np.abs(moved).max()) > 0.003, "the gripper did not move the soft body"
        if self.args.speed * self.sim_time >= KEYS[3, 0]:
            assert moved[2] > 0.8 * LIFT, f"the cube was not lifted (center rose {moved[2]:.3f} m)"
        if self.held:
            coupling, drive = self.grip_ratios()
            offset = np.array(self.held)[:, 2]
            print(
                f"robot_gripper [{self.args.solver}]: held {len(self.held)} frames; cube's load on the robot / "
                f"its weight: coupling force {coupling:.3f}, lift drive {drive:.3f}; "
                f"cube - pad height {offset.min():.4f}..{offset.max():.4f} m"
            )
            for name, ratio in (("coupling force", coupling), ("lift drive", drive)):
                assert abs(ratio - 1.0) < WEIGHT_TOLERANCE, f"the robot does not carry the cube ({name}: {ratio:.3f})"
            assert np.ptp(offset) < 0.005, f"the cube slips in the grip (height offset spans {np.ptp(offset):.4f} m)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=["newton_vbd", "newton.vbd"], default="newton_vbd")
        parser.add_argument("--cells", type=int, default=5, help="cells per cube side")
        parser.add_argument("--young", type=float, default=5.0e4, help="Young's modulus of the cube [Pa]")
        parser.add_argument("--contact-ke", type=float, default=5.0e4, help="particle contact stiffness [N/m]")
        parser.add_argument(
            "--friction-epsilon", type=float, default=1.0e-2, help="VBD's static-friction slip speed [m/s]"
        )
        parser.add_argument("--substeps", type=int, default=10)
        parser.add_argument("--iterations", type=int, default=10)
        parser.add_argument("--speed", type=float, default=1.0, help="play the robot's key frames this much faster")
        parser.add_argument("--coupling-mode", choices=["lagged", "staggered"], default="lagged")
        parser.add_argument("--proxy-iterations", type=int, default=1, help="proxy relaxation passes per substep")
        parser.add_argument("--mass-scale", type=float, default=30.0, help="proxy mass over MuJoCo's effective mass")
        parser.add_argument("--mujoco-cpu", action="store_true", help="MuJoCo's C library instead of MuJoCo Warp")
        return parser
