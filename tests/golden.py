"""Golden trajectories: positions of the test scenes after a few steps, recorded on the CPU.

Used by ``test_golden.py`` to prove that a restructuring leaves results bitwise unchanged.
Record anew (only when a change is *meant* to change results, and say so in the commit):

    python tests/golden.py            # writes tests/data/golden.npz

The recording and the comparison compile with the test suite's settings
(``compile_settings.py``: Warp's generic CPU target, not ``-march=native``), so the bits are the
same on every processor of one architecture; the file stores that target's fingerprint, and the
comparison is skipped only on another architecture or other settings.
"""

from __future__ import annotations

from pathlib import Path

import newton
import newton.viewer
import numpy as np
import warp as wp
from compile_settings import configure, target_fingerprint

GOLDEN_PATH = Path(__file__).parent / "data" / "golden.npz"


def _usd_scene(name: str, frames: int, substeps: int, **overrides) -> dict[str, np.ndarray]:
    import newton_vbd
    from newton_vbd.apps import run

    scene = run.load_scene(run.shipped_scenes()[name], newton_vbd.SolverVBD, device="cpu")
    solver = newton_vbd.SolverVBD(scene.model, **overrides)
    sim = run.Simulation(scene, solver, substeps, "cpu")
    for _ in range(frames):
        sim.frame()
    out = {}
    if scene.model.particle_count:
        out["particle_q"] = sim.state_0.particle_q.numpy()
        out["particle_qd"] = sim.state_0.particle_qd.numpy()
    if scene.model.body_count:
        out["body_q"] = sim.state_0.body_q.numpy()
        out["body_qd"] = sim.state_0.body_qd.numpy()
    return out


def _code_scene(scene, steps: int, **overrides) -> dict[str, np.ndarray]:
    import newton_vbd

    model = scene.finalize(device="cpu")
    solver = newton_vbd.SolverVBD(model, iterations=scene.iterations, **overrides)
    s0, s1 = scene.initial_state(model), model.state()
    for _ in range(steps):
        s0.clear_forces()
        solver.step(s0, s1, model.control(), None, scene.dt)
        s0, s1 = s1, s0
    out = {"particle_q": s0.particle_q.numpy(), "particle_qd": s0.particle_qd.numpy()}
    if solver.config.track_convergence:
        out["convergence"] = solver.convergence()
    return out


def _example(name: str, frames: int, extra: list[str]) -> dict[str, np.ndarray]:
    import newton.examples

    from newton_vbd import examples

    example_class = examples.load(name)
    args = example_class.create_parser().parse_args(["--viewer", "null", "--num-frames", str(frames), *extra])
    example = example_class(newton.viewer.ViewerNull(num_frames=frames), args)
    for _ in range(frames):
        example.step()
    state = example.state_0
    out = {}
    if example.model.particle_count:
        out["particle_q"] = state.particle_q.numpy()
    if example.model.body_count:
        out["body_q"] = state.body_q.numpy()
    return out


def _soft_cube_on_dynamic_box(steps: int) -> dict[str, np.ndarray]:
    """Two-way particle–body contact: a soft cube dropped on a dynamic box on the ground."""
    import newton_vbd
    from newton_vbd.apps import scenes

    shape = newton.ModelBuilder.ShapeConfig(ke=1.0e5, kd=100.0, mu=0.5)
    b = newton.ModelBuilder()
    b.add_ground_plane(cfg=shape)
    box = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.1), wp.quat_identity()))
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.1, cfg=shape)
    scenes.add_soft_cube(b, (-0.05, -0.05, 0.21), 0.099, 3, density=500.0, k_mu=2e4, k_lambda=5e4, k_damp=0.0)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd = 1.0e4, 10.0
    solver = newton_vbd.SolverVBD(model, iterations=10)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    for _ in range(steps):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, 1.0 / 120.0)
        s0, s1 = s1, s0
    return {"particle_q": s0.particle_q.numpy(), "body_q": s0.body_q.numpy(), "body_qd": s0.body_qd.numpy()}


def trajectories() -> dict[str, np.ndarray]:
    """Every golden case, flattened to ``case/array`` keys."""
    from newton_vbd.apps import scenes

    with wp.ScopedDevice("cpu"):
        cases = {
            # tets, default adaptive initialization
            "beam": lambda: _usd_scene("beam", 3, 2),
            # tets + Chebyshev
            "stretch_release_chebyshev": lambda: _code_scene(scenes.stretch_release(), 2, chebyshev_rho=0.9),
            # springs + line search
            "heavy_chain_line_search": lambda: _code_scene(scenes.heavy_chain(), 5, line_search=True),
            # triangles + bending + springs, every initialization, the convergence record
            "cloth_springs_inertia": lambda: _code_scene(
                scenes.hanging_cloth(spring_stiffness=1.0e3), 3, initialization="inertia", track_convergence=True
            ),
            "cloth_previous": lambda: _code_scene(scenes.hanging_cloth(), 3, initialization="previous"),
            "cloth_inertia_acceleration": lambda: _code_scene(
                scenes.hanging_cloth(), 3, initialization="inertia_acceleration"
            ),
            # particle–shape contacts and friction
            "soft_cube": lambda: _usd_scene("soft_cube", 20, 5),
            "mass_ratio": lambda: _usd_scene("mass_ratio", 3, 5),
            # self-contact on a cloth falling on a sphere
            "cloth_drape": lambda: _usd_scene("cloth_drape", 8, 5),
            # rigid bodies with contacts
            "rigid_pile": lambda: _usd_scene("rigid_pile", 10, 5),
            # ball joints, a heavy end
            "rigid_chain": lambda: _example("rigid_chain", 5, ["--substeps", "5", "--links", "6"]),
            # tearing during the run
            "tearing_cloth": lambda: _example("tearing_cloth", 12, ["--resolution", "8"]),
            "soft_on_dynamic_box": lambda: _soft_cube_on_dynamic_box(30),
            # rigid bodies in a bowl of static staves
            "bowl": lambda: _example("bowl", 5, []),
        }
        out = {}
        for case, make in cases.items():
            for key, value in make().items():
                out[f"{case}/{key}"] = np.ascontiguousarray(value)
    return out


def record(path: Path = GOLDEN_PATH) -> None:
    data = trajectories()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, _cpu=np.array(target_fingerprint()), **data)
    tmp.replace(path)
    print(f"wrote {path}: {len(data)} arrays, target {target_fingerprint()}")


if __name__ == "__main__":
    configure()
    record()
