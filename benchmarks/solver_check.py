"""Check of the solver on one device, each figure next to Newton's SolverVBD in the same process:

- the test scenes run (finite) with their color counts,
- a step captured in a graph equals the same step launched directly (bitwise),
- iterations to a relative residual with and without Chebyshev (stiff beam),
- the heavy chain's largest stretch per initialization (paper Fig. 21),
- time per step of a tet beam and a cloth (particles) and of the rigid pile (bodies).

    python benchmarks/solver_check.py [--device cuda:0|cpu] [--out DIR]

Prints a report and writes ``solver_check.json`` into ``--out``.
"""

import argparse
import json
import os
import time

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes


def run_scene(scene, device, solver_name="newton_vbd", steps=30, iterations=None, **config):
    newton_vbd.color(scene.builder)
    model = scene.finalize(device)
    iterations = iterations or scene.iterations
    if solver_name == "newton_vbd":
        solver = newton_vbd.SolverVBD(model, iterations=iterations, **config)
    else:
        solver = newton_vbd.make_solver(solver_name, model, iterations=iterations)
    s0, s1 = scene.initial_state(model), model.state()
    for _ in range(steps):
        solver.step(s0, s1, model.control(), None, scene.dt)
        s0, s1 = s1, s0
    return model, solver, s0


def capture_equivalence(device):
    """One step direct vs the same step replayed from a CUDA graph: bitwise equal."""
    results = {}
    for scene_fn in (scenes.beam, scenes.hanging_cloth, scenes.heavy_chain):
        scene = scene_fn()
        newton_vbd.color(scene.builder)
        model = scene.finalize(device)
        config = newton_vbd.VBDConfig(iterations=10, chebyshev_rho=0.8, track_convergence=True)
        direct, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
        state = scene.initial_state(model)
        out_d, out_g = model.state(), model.state()
        direct.step(state, out_d, None, None, scene.dt)
        captured.step(state, out_g, None, None, scene.dt)  # warm-up: compile outside the capture
        captured.reset(model.state())  # ... and forget the warm-up's velocity history
        with wp.ScopedCapture(device=device) as capture:
            captured.step(state, out_g, None, None, scene.dt)
        out_g.particle_q.fill_(float("nan"))
        wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        same = bool(np.array_equal(out_g.particle_q.numpy(), out_d.particle_q.numpy()))
        results[scene.name] = {
            "bitwise_equal": same,
            "max_abs_diff": float(np.abs(out_g.particle_q.numpy() - out_d.particle_q.numpy()).max()),
        }
    return results


def time_per_step(scene_fn, device, solver_name, iterations, steps=50, **scene_kwargs):
    """ms per step, steps captured in one CUDA graph, after a warm-up; the same for both solvers."""
    scene = scene_fn(**scene_kwargs)
    newton_vbd.color(scene.builder)
    model = scene.finalize(device)
    solver = newton_vbd.make_solver(solver_name, model, iterations=iterations)
    s0, s1 = scene.initial_state(model), model.state()
    control = model.control()

    def simulate():
        nonlocal s0, s1
        for _ in range(10):
            solver.step(s0, s1, control, None, scene.dt)
            s0, s1 = s1, s0

    simulate()  # compile and warm up
    with wp.ScopedCapture(device=device) as capture:
        simulate()
    wp.capture_launch(capture.graph)
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(steps // 10):
        wp.capture_launch(capture.graph)
    wp.synchronize_device(device)
    ms = (time.perf_counter() - t0) * 1e3 / (steps // 10 * 10)
    q = s0.particle_q.numpy()
    return {
        "ms_per_step": ms,
        "particles": model.particle_count,
        "iterations": iterations,
        "ns_per_vertex_iteration": ms * 1e6 / (model.particle_count * iterations),
        "finite": bool(np.isfinite(q).all()),
    }


def chebyshev_study(device):
    scene = scenes.beam(stiffness="stiff")
    model = scene.finalize(device)
    result = {}
    for rho in (None, 0.9):
        solver = newton_vbd.SolverVBD(model, iterations=300, chebyshev_rho=rho, track_convergence=True)
        solver.step(model.state(), model.state(), None, None, scene.dt)
        record = solver.convergence()
        residual = record[:, 1] / record[0, 1]
        result[f"rho={rho}"] = [int(np.argmax(residual <= t)) if (residual <= t).any() else None for t in (1e-2, 1e-3)]
    return result


def heavy_chain_study(device):
    result = {}
    for mode in ("previous", "inertia", "inertia_acceleration", "adaptive"):
        scene = scenes.heavy_chain()
        model = scene.finalize(device)
        solver = newton_vbd.SolverVBD(model, iterations=100, initialization=mode)
        s0, s1 = model.state(), model.state()
        idx = model.spring_indices.numpy().reshape(-1, 2)
        rest = model.spring_rest_length.numpy()
        worst = 0.0
        for _ in range(120):
            solver.step(s0, s1, None, None, scene.dt)
            s0, s1 = s1, s0
            q = s0.particle_q.numpy()
            worst = max(worst, float((np.linalg.norm(q[idx[:, 0]] - q[idx[:, 1]], axis=1) / rest - 1.0).max()))
        result[mode] = round(100.0 * worst, 4)
    return result


def rigid_pile_timing(device, frames=60):
    """The shipped rigid_pile scene (12 boxes falling on the ground), ms per step, both solvers."""
    from newton_vbd import usd
    from newton_vbd.apps import run

    result = {}
    for name in ("newton_vbd", "newton.vbd"):
        scene = run.load_scene(run.scenes_dir() / "rigid_pile.usda", newton_vbd.solvers()[name], device=device)
        model = scene.model
        solver = newton_vbd.make_solver(name, model, iterations=usd.config_from_model(model).iterations)
        pipeline = newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
        s0, s1 = model.state(), model.state()
        dt = 1.0 / (scene.fps * scene.settings.substeps)
        steps = frames * scene.settings.substeps
        for k in range(steps + 10):
            if k == 10:  # the first steps compile and warm up
                wp.synchronize_device(device)
                t0 = time.perf_counter()
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, model.control(), contacts, dt)
            s0, s1 = s1, s0
        wp.synchronize_device(device)
        result[name] = 1e3 * (time.perf_counter() - t0) / steps
        if name == "newton_vbd":
            result["body_colors"] = solver.rigid.color_report()
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--out", default=os.environ.get("OUT", "."))
    args = parser.parse_args()
    wp.config.quiet = True
    device = wp.get_device(args.device)
    report = {"device": device.name, "warp": wp.__version__, "newton": newton.__version__}
    print("device:", device.name)

    runs = {}
    for fn in (scenes.beam, scenes.stretch_release, scenes.heavy_chain, scenes.hanging_cloth, scenes.elastic_pendulum):
        scene = fn()
        model, solver, state = run_scene(scene, args.device)
        runs[scene.name] = {"finite": bool(np.isfinite(state.particle_q.numpy()).all()), "colors": str(solver.coloring)}
        print(f"{scene.name}: finite={runs[scene.name]['finite']} {solver.coloring}")
    report["scenes"] = runs
    report["capture"] = capture_equivalence(args.device)
    print("capture:", report["capture"])

    timing = {}
    for label, fn, kwargs in (
        ("beam size 8 (tets)", scenes.beam, {"size": 8}),
        ("cloth size 8", scenes.hanging_cloth, {"size": 8}),
    ):
        timing[label] = {}
        for name in ("newton_vbd", "newton.vbd"):
            timing[label][name] = time_per_step(fn, args.device, name, iterations=10, **kwargs)
            t = timing[label][name]
            print(
                f"{label:20s} {name:12s} {t['particles']:7d} particles  {t['ms_per_step']:.3f} ms/step  "
                f"{t['ns_per_vertex_iteration']:.3f} ns/(vertex·iter)"
            )
        ratio = timing[label]["newton.vbd"]["ms_per_step"] / timing[label]["newton_vbd"]["ms_per_step"]
        timing[label]["speedup_vs_newton_vbd"] = ratio
        print(f"{label}: newton_vbd is {ratio:.2f}x Newton's SolverVBD speed")
    report["timing"] = timing
    report["chebyshev"] = chebyshev_study(args.device)
    print("iterations to relative residual 1e-2, 1e-3 (stiff beam):", report["chebyshev"])
    report["heavy_chain"] = heavy_chain_study(args.device)
    print("heavy chain max stretch [%] per initialization:", report["heavy_chain"])
    report["rigid_pile"] = rigid_pile_timing(args.device)
    print("rigid pile ms/step:", report["rigid_pile"])
    with open(os.path.join(args.out, "solver_check.json"), "w") as f:
        json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
