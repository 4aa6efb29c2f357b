"""Elastic pendulum initialization study (paper Fig. 5): one stiff spring chain per initial guess.

Four 20-link chains (k = 1e7 N/m) fixed at one end are released horizontal, each stepped by
its own solver with 10 iterations per step and a different initialization (Sec. 3.7):
``previous`` barely falls, ``inertia`` falls too slowly, ``inertia_acceleration`` overshoots
and stretches the springs, ``adaptive`` swings like a pendulum with little stretch.

    python -m newton_vbd.examples pendulum --viewer null --num-frames 60 [--initialization adaptive]
    python -m newton_vbd.examples pendulum --solver newton.vbd    # one chain with another solver
"""

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.config import INITIALIZATIONS

SPACING = 0.3  # [m] between the chains along y


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        if args.solver != "newton_vbd":
            self.modes = [args.solver]  # Newton's solvers have no initialization choice
        elif args.initialization == "all":
            self.modes = list(INITIALIZATIONS)
        else:
            self.modes = [args.initialization]
        self.frame_dt = 1.0 / 60.0
        self.sim_time = 0.0
        self.runs = []
        for k, mode in enumerate(self.modes):
            scene = scenes.elastic_pendulum(links=args.links)
            newton_vbd.color(scene.builder)
            model = scene.finalize()
            q = model.particle_q.numpy()
            q[:, 1] += k * SPACING
            model.particle_q.assign(q)
            if mode in INITIALIZATIONS:
                solver = newton_vbd.SolverVBD(model, iterations=args.iterations, initialization=mode)
            else:
                solver = newton_vbd.make_solver(mode, model, iterations=args.iterations)
            self.runs.append((mode, model, solver, model.state(), model.state()))
        self.rest_length = 1.0 / args.links  # scenes.elastic_pendulum: 1 m chain
        self.max_stretch = dict.fromkeys(self.modes, 0.0)

        # One model holding every chain, for the viewer only.
        display = newton.ModelBuilder()
        for _, model, *_ in self.runs:
            q = model.particle_q.numpy()
            for p in q:
                display.add_particle(pos=wp.vec3(*p.tolist()), vel=wp.vec3(0.0), mass=0.0, radius=0.01)
        offset = 0
        for _, model, *_ in self.runs:
            for a, b in model.spring_indices.numpy().reshape(-1, 2):
                display.add_spring(offset + int(a), offset + int(b), 0.0, 0.0, 0)
            offset += model.particle_count
        self.model = display.finalize()
        self.state_0 = self.model.state()
        self.viewer.set_model(self.model)

    def step(self):
        for k, (mode, model, solver, state_0, state_1) in enumerate(self.runs):
            solver.step(state_0, state_1, None, None, self.frame_dt)
            self.runs[k] = (mode, model, solver, state_1, state_0)
            q = state_1.particle_q.numpy()
            stretch = float(np.max(np.linalg.norm(np.diff(q, axis=0), axis=1)) / self.rest_length - 1.0)
            self.max_stretch[mode] = max(self.max_stretch[mode], stretch)
        self.sim_time += self.frame_dt

    def render(self):
        offset = 0
        for _, model, _, state, _ in self.runs:
            wp.copy(self.state_0.particle_q, state.particle_q, dest_offset=offset, count=model.particle_count)
            offset += model.particle_count
        self.viewer.begin_frame(self.sim_time)
        self.viewer.log_state(self.state_0)
        self.viewer.end_frame()

    def tip(self, mode: str) -> np.ndarray:
        for m, _, _, state, _ in self.runs:
            if m == mode:
                return state.particle_q.numpy()[-1]
        raise KeyError(mode)

    def test_final(self):
        for mode, _, _, state, _ in self.runs:
            assert np.isfinite(state.particle_q.numpy()).all(), f"{mode}: state is not finite"
            x, _, z = self.tip(mode)
            print(
                f"pendulum [{mode:>20}]: tip at x = {x:+.3f} m, z = {z:.3f} m, "
                f"largest stretch {self.max_stretch[mode]:.1%}"
            )
        if len(self.modes) < 4 or self.sim_time < 0.9:
            return
        # After ~1 s a 1 m pendulum released horizontal has swung past the bottom (x < 0).
        assert self.tip("previous")[2] > 1.7, "'previous' should barely fall (it keeps x at xᵗ)"
        assert self.tip("inertia")[0] > 0.0, "'inertia' should lag behind (it ignores gravity in the guess)"
        assert self.tip("adaptive")[0] < 0.0, "'adaptive' should have swung past the bottom"
        assert self.max_stretch["adaptive"] < 0.1, f"'adaptive' stretched {self.max_stretch['adaptive']:.1%}"
        assert self.max_stretch["inertia_acceleration"] > 2.0 * self.max_stretch["adaptive"], (
            "'inertia_acceleration' should over-stretch compared with 'adaptive'"
        )

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.add_argument("--solver", choices=sorted(newton_vbd.solvers()), default="newton_vbd")
        parser.add_argument("--initialization", choices=["all", *INITIALIZATIONS], default="all")
        parser.add_argument("--links", type=int, default=20)
        parser.add_argument("--iterations", type=int, default=10)
        return parser
