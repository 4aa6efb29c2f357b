"""Golden trajectories: positions of the test scenes after a few steps, recorded on the CPU.

Used by ``test_golden.py`` to prove that a restructuring leaves results bitwise unchanged.
Record anew (only when a change is *meant* to change results, and say so in the commit):

    python tests/golden.py                    # writes tests/data/golden.npz
    python tests/golden.py --add-fingerprint  # this machine computes the recorded bits: say so

The recording and the comparison compile with the test suite's settings
(``compile_settings.py``: Warp's generic CPU target, not ``-march=native``). The file stores the
fingerprints (``compile_settings.target_fingerprint``: architecture, Warp, settings, a digest of
what the math library and NumPy return) of every machine variant shown to compute its bits; the
test compares bitwise there and within ``TOLERANCE_ULPS`` elsewhere. Recorded (2026-12-24, one
AMD EPYC with AVX-512, glibc 2.36, NumPy 2.4.6): the default dispatch (glibc's FMA variants,
NumPy's AVX-512 loops), glibc's SSE2 variants (``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F``:
the double-precision exp, log, sin, cos, asin of Warp's kernels return other bits), NumPy's AVX2
and baseline loops (``NPY_DISABLE_CPU_FEATURES``), and their combinations: the trajectories are the
same bits in all of them, and the same as the AVX2 machine's that first recorded them.
"""

from __future__ import annotations

from pathlib import Path

import newton
import newton.viewer
import numpy as np
import warp as wp
from compile_settings import configure, target_fingerprint

GOLDEN_PATH = Path(__file__).parent / "data" / "golden.npz"


TOLERANCE_ULPS = 4
"""Largest difference that the comparison accepts on a machine whose fingerprint is not recorded,
in units in the last place of each recorded array's largest value (``ulps``). Measured: every
machine variant that can be produced here computes the recorded bits (0 ulps; the module
docstring); a one-ulp change of one energy moves an array of every scene that has that energy by
44 ulps or more (velocities, or the convergence record; positions by 0.3-600): the tet force scaled by 1 + 2⁻²³ (beam,
Chebyshev stretch, soft cube, mass ratio, cube on a box), the spring force (heavy chain, hanging
cloth with springs; ``benchmarks/RESULTS.md``, "Golden trajectories"). ``test_golden.py`` checks
that the beam with its μ one ulp up fails this tolerance."""


def ulps(value: np.ndarray, ref: np.ndarray) -> float:
    """The largest difference between two float arrays of one dtype in units in the last place of
    the recording's largest magnitude (a value near 0 differs by as many of those as a large one
    would for the same |Δ|; counted in its own ulps, 1e-30 against 0 would be 10⁸). NaN excluded."""
    assert value.dtype == ref.dtype and value.dtype.kind == "f", (value.dtype, ref.dtype)
    diff = np.abs(value.astype(np.float64) - ref.astype(np.float64))
    if not np.any(diff > 0):
        return 0.0
    scale = np.spacing(ref.dtype.type(np.nanmax(np.abs(ref))))
    return float(np.nanmax(diff) / scale)


def compare(now: dict, recorded: dict, bitwise: bool) -> list[str]:
    """The arrays of ``now`` that differ from the recording: any bit (``bitwise``), else by more
    than ``TOLERANCE_ULPS`` or in where they are NaN. Empty when they match."""
    changed = []
    for key, value in now.items():
        ref = recorded[key]
        if value.shape != ref.shape or value.dtype != ref.dtype:
            changed.append(f"{key}: {value.dtype}{value.shape}, recorded {ref.dtype}{ref.shape}")
            continue
        if value.tobytes() == ref.tobytes():
            continue
        off = ulps(value, ref)
        worst = f"max |Δ| = {np.nanmax(np.abs(value.astype(np.float64) - ref)):.3g} ({off:.1f} ulps)"
        if bitwise or not np.array_equal(np.isnan(value), np.isnan(ref)) or off > TOLERANCE_ULPS:
            changed.append(f"{key}: {worst}")
    return changed


def _usd_scene(name: str, frames: int, substeps: int, perturb=None, **overrides) -> dict[str, np.ndarray]:
    import newton_vbd
    from newton_vbd.apps import run

    scene = run.load_scene(run.shipped_scenes()[name], newton_vbd.SolverVBD, device="cpu")
    if perturb is not None:
        perturb(scene.model)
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


def _beam(perturb=None) -> dict[str, np.ndarray]:
    """The beam case: 3 frames of 2 substeps (one definition for the recording and ``beam``)."""
    return _usd_scene("beam", 3, 2, perturb)


def trajectories() -> dict[str, np.ndarray]:
    """Every golden case, flattened to ``case/array`` keys."""
    from newton_vbd.apps import scenes

    with wp.ScopedDevice("cpu"):
        cases = {
            # tets, default adaptive initialization
            "beam": _beam,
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


def beam(perturb=None) -> dict[str, np.ndarray]:
    """The golden case "beam" alone (``perturb(model)`` first, if given), keyed as in ``trajectories``."""
    with wp.ScopedDevice("cpu"):
        return {f"beam/{key}": np.ascontiguousarray(v) for key, v in _beam(perturb).items()}


def load(path: Path = GOLDEN_PATH) -> tuple[dict[str, np.ndarray], list[str]]:
    """The recorded arrays and the fingerprints of the machines shown to compute them."""
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files if not key.startswith("_")}
        return arrays, [str(f) for f in data["_fingerprints"]]


def _write(path: Path, data: dict, fingerprints: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, _fingerprints=np.array(sorted(set(fingerprints))), **data)
    tmp.replace(path)


def record(path: Path = GOLDEN_PATH) -> None:
    data = trajectories()
    _write(path, data, [target_fingerprint()])
    print(f"wrote {path}: {len(data)} arrays, target {target_fingerprint()}")


def add_fingerprint(path: Path = GOLDEN_PATH) -> int:
    """Add this machine's fingerprint to the recording if it computes the recorded bits."""
    recorded, fingerprints = load(path)
    now = trajectories()
    changed = compare(now, recorded, bitwise=True) if set(now) == set(recorded) else ["the cases differ"]
    if changed:
        print("this machine does not compute the recorded bits:\n" + "\n".join(changed))
        return 1
    _write(path, recorded, [*fingerprints, target_fingerprint()])
    print(f"{path}: the recorded bits, now also for {target_fingerprint()}")
    return 0


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--add-fingerprint", action="store_true", help="record that this machine computes the bits")
    args = parser.parse_args()
    configure()
    raise SystemExit(add_fingerprint() if args.add_fingerprint else record())
