"""Tearing cloth (paper Fig. 10, Sec. 3.9): a sheet pulled apart tears, with no recoloring.

A vertical 1 m × 0.5 m cloth (membrane + bending) is held by its left column, and its
right column is pulled to the right at 0.4 m/s. A notch is cut at the top middle with the
explicit API (``solver.tear(triangles=...)``), and after every step the triangles stretched
beyond ``--max-stretch`` are torn (``solver.tear(state=..., max_stretch=...)``): the tear runs
down from the notch and the sheet comes apart in two, while the solver keeps its coloring.

    python -m newton_vbd.examples tearing_cloth --viewer null --num-frames 150 [--solver newton.vbd]

With ``--solver newton.vbd`` the same tearing is applied to the model's arrays in place
(``newton_vbd.tearing.Tearing(model, copy=False)``), which Newton's SolverVBD reads every step.
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.tearing import Tearing

PULL_SPEED = 0.4  # [m/s] of the right column, along +x


@wp.kernel
def pull_particles(
    indices: wp.array[wp.int32], rest: wp.array[wp.vec3], offset: wp.vec3, particle_q: wp.array[wp.vec3]
):
    i = indices[wp.tid()]
    particle_q[i] = rest[i] + offset


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        nx, nz, cell = 2 * args.resolution, args.resolution, 0.5 / args.resolution
        builder = newton.ModelBuilder()
        builder.add_cloth_grid(
            pos=wp.vec3(0.0, 0.0, 0.5),
            rot=wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), 0.5 * wp.pi),  # grid y → world z
            vel=wp.vec3(0.0),
            dim_x=nx,
            dim_y=nz,
            cell_x=cell,
            cell_y=cell,
            mass=0.1 / ((nx + 1) * (nz + 1)),
            fix_left=True,
            fix_right=True,
            tri_ke=2.0e3,
            tri_ka=2.0e3,
            tri_kd=1.0e-3,
            edge_ke=1.0e-3,
            edge_kd=0.0,
            particle_radius=0.5 * cell,
        )
        newton_vbd.color(builder)
        self.model = builder.finalize()
        rest = self.model.particle_q.numpy()
        self.pulled = wp.array(
            np.flatnonzero(np.isclose(rest[:, 0], rest[:, 0].max())).astype(np.int32), dtype=wp.int32
        )
        self.rest = wp.clone(self.model.particle_q)

        self.frame_dt = 1.0 / 60.0
        self.substeps = args.substeps
        self.sim_dt = self.frame_dt / self.substeps
        self.sim_time = 0.0
        self.solver = newton_vbd.make_solver(args.solver, self.model, iterations=args.iterations)
        if isinstance(self.solver, newton_vbd.SolverVBD):
            self.solver.tear()  # the solver's own copies of the material arrays
            self.tearing = self.solver.tearing
        else:
            self.tearing = Tearing(self.model, copy=False)  # Newton's SolverVBD reads the model's
        self.tearing.remove(triangles=self.notch(rest, depth=args.notch * cell, width=cell))
        self.initial_boundary = self.tearing.boundary_edge_count()  # with the notch

        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.indices = self.tearing.visible_triangle_indices()
        self.viewer.set_model(self.model)
        self.viewer.show_triangles = False  # drawn by render() with the torn triangles removed
        self.graph = None
        if wp.get_device().is_cuda:
            with wp.ScopedCapture() as capture:
                self.simulate()
            self.graph = capture.graph

    def notch(self, rest: np.ndarray, depth: float, width: float) -> np.ndarray:
        """Triangles whose centroid lies in a slit of ``depth`` down from the top middle."""
        tris = self.model.tri_indices.numpy()
        centroid = rest[tris].mean(axis=1)
        middle = 0.5 * (rest[:, 0].min() + rest[:, 0].max())
        top = rest[:, 2].max()
        return np.flatnonzero((np.abs(centroid[:, 0] - middle) < 0.5 * width) & (centroid[:, 2] > top - depth))

    def simulate(self):
        for _ in range(self.substeps):
            self.sim_time += self.sim_dt
            offset = wp.vec3(PULL_SPEED * self.sim_time, 0.0, 0.0)
            wp.launch(
                pull_particles,
                dim=self.pulled.shape[0],
                inputs=[self.pulled, self.rest, offset],
                outputs=[self.state_0.particle_q],
            )
            self.solver.step(self.state_0, self.state_1, self.control, None, self.sim_dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            self.tearing.remove_stretched(self.state_0, self.args.max_stretch)

    def step(self):
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self.simulate()

    def render(self):
        self.tearing.visible_triangle_indices(self.indices)
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.log_mesh("cloth", self.state_0.particle_q, self.indices, backface_culling=False, dynamic=True)
        self.viewer.end_frame()

    def test_final(self):
        q = self.state_0.particle_q.numpy()
        assert np.isfinite(q).all(), "cloth state is not finite"
        torn = int(np.count_nonzero(~self.tearing.active_triangles()))
        boundary = self.tearing.boundary_edge_count()
        print(
            f"tearing_cloth [{self.args.solver}]: {torn} triangles torn, "
            f"boundary edges {self.initial_boundary} → {boundary}"
        )
        assert boundary > self.initial_boundary, "the cloth did not tear beyond the notch (no new boundary edges)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=["newton_vbd", "newton.vbd"], default="newton_vbd")
        parser.add_argument("--resolution", type=int, default=16, help="cells along the short side")
        parser.add_argument(
            "--max-stretch", type=float, default=1.3, help="tear a triangle stretched beyond this ratio"
        )
        parser.add_argument("--notch", type=int, default=2, help="depth of the initial cut, in cells (0: none)")
        parser.add_argument("--substeps", type=int, default=5)
        parser.add_argument("--iterations", type=int, default=10)
        return parser
