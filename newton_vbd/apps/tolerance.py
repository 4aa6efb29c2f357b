"""``newton-vbd tradeoff --tolerance``: fixed iteration counts against tolerances, over a trajectory.

    newton-vbd tradeoff --tolerance --scene soft_cube_drop --iterations 2,4,8,16 --tolerances 1e-2,1e-3,1e-4

Per contact scene (:data:`newton_vbd.apps.scenes.CONTACT_SCENES`), each mode (a fixed count, or
a tolerance with ``--cap`` sweeps at most) runs the scene's trajectory with Newton's collision
pipeline. Every step is checked against the float64 reference minimizer of the same step
(:func:`newton_vbd.reference.solve`, from the solver's own step start, with the contacts the
solver gathered; started from the solver's result): ``reference_max_gradient_n`` and
``reference_unconverged`` say how well
the references themselves converged. ``worst_error_m`` is the largest mass-weighted RMS distance
√(Σ m_i ‖x_i − x*_i‖² / Σ m_i) [m] over the steps. ``total_iterations`` is the sweeps of the
whole trajectory, ``seconds`` its wall time with the reference checks excluded (the fastest of
TIMED_RUNS unchecked runs; the checked run is the same trajectory). Steps are launched directly,
with Newton's collision pipeline each step, as an application would without graph capture.

Outputs in ``--out``: ``tolerance_<scene>.csv`` and ``tolerance_<scene>.png`` (worst error
against total time, one curve per mode).
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from .. import SolverVBD, reference
from ..coloring import color
from . import scenes
from .files import write_atomic

TIMED_RUNS = 3
"""Timed trajectories per mode; the fastest counts (robust to other load on the machine)."""

REFERENCE_MAX_ITERATIONS = 400
"""Newton iterations per reference solve (cloth in compression converges linearly: the
membrane's projected Hessian); a step still above its target is counted in ``reference_unconverged``."""

REFERENCE_RTOL = 1.0e-8
"""Relative gradient of the reference solves, from the solver's result (the float64 floor binds first)."""

DEFAULT_FIXED = (2, 4, 8, 16, 32)
DEFAULT_TOLERANCE_SWEEP = (1.0e-1, 1.0e-2, 1.0e-3, 1.0e-4)

FIELDS = (
    "scene",
    "particles",
    "steps",
    "mode",
    "iterations",
    "tolerance",
    "total_iterations",
    "seconds",
    "worst_error_m",
    "mean_error_m",
    "unconverged_steps",
    "reference_max_gradient_n",
    "reference_unconverged",
)


@dataclass(frozen=True)
class Mode:
    """A fixed count (``tolerance`` None) or a tolerance with ``iterations`` as its cap."""

    iterations: int
    tolerance: float | None = None
    max_substeps: int = 1

    @property
    def kind(self) -> str:
        return "fixed" if self.tolerance is None else "tolerance"

    def overrides(self) -> dict:
        out = {"iterations": self.iterations}
        if self.tolerance is not None:
            out.update(tolerance=self.tolerance, max_substeps=self.max_substeps)
        return out


@dataclass
class Result:
    mode: Mode
    total_iterations: int
    seconds: float
    errors: list[float]
    unconverged_steps: int = 0
    reference_gradient: float = 0.0
    """Largest ‖∇G(x*)‖ [N] of the step references."""
    reference_unconverged: int = 0
    """Steps whose reference stopped at REFERENCE_MAX_ITERATIONS above its target (then x* is its last iterate)."""

    @property
    def worst_error(self) -> float:
        return max(self.errors) if self.errors else math.nan


def build(scene: scenes.Scene, device="cpu"):
    """(model, pipeline, contacts) of a contact scene, colored for VBD."""
    color(scene.builder)
    model = scene.finalize(device)
    pipeline = newton.CollisionPipeline(model)
    return model, pipeline, pipeline.contacts()


def rms_error(mass: np.ndarray, x: np.ndarray, x_star: np.ndarray, free: np.ndarray) -> float:
    """√(Σ m ‖x − x*‖² / Σ m) over the free particles [m]."""
    u = (np.asarray(x, dtype=np.float64) - x_star)[free]
    m = mass[free]
    return math.sqrt(float(np.sum(m[:, None] * u * u) / np.sum(m)))


def run(scene: scenes.Scene, mode: Mode, device="cpu", check: bool = True, built=None) -> Result:
    """The scene's trajectory in ``mode``; with ``check`` each step against the float64 reference."""
    model, pipeline, contacts = built or build(scene, device)
    solver = SolverVBD(model, **mode.overrides())
    s0, s1 = scene.initial_state(model), model.state()
    errors = []
    reference_gradient, reference_unconverged = 0.0, 0
    mass = model.particle_mass.numpy().astype(np.float64)
    start = time.perf_counter()
    for k in range(scene.steps):
        if scene.drive is not None:
            scene.drive(s0, k * scene.dt)
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, scene.dt)
        if check:
            problem = reference.StepProblem.from_model(
                model, s0, scene.dt, contacts=reference.ShapeContacts.from_solver(solver)
            )
            x = s1.particle_q.numpy()
            # From the solver's result: Newton then starts inside the friction's sharp smoothing zone
            # (ε_v h = 17 µm wide) instead of creeping towards it from y with tiny steps.
            solved = reference.solve(
                problem, x_init=x, rtol=REFERENCE_RTOL, max_iterations=REFERENCE_MAX_ITERATIONS, raise_on_failure=False
            )
            errors.append(rms_error(mass, x, solved.x, problem.free))
            reference_gradient = max(reference_gradient, solved.gradient_norm)
            reference_unconverged += int(not solved.converged)
        s0, s1 = s1, s0
    wp.synchronize_device(model.device)
    seconds = time.perf_counter() - start
    if mode.tolerance is None:
        total, unconverged = mode.iterations * scene.steps, 0
    else:
        stats = solver.solve_stats()
        total, unconverged = stats["total_iterations"], stats["unconverged_steps"]
    return Result(mode, total, seconds, errors, unconverged, reference_gradient, reference_unconverged)


def study(scene: scenes.Scene, modes: list[Mode], device="cpu") -> list[Result]:
    """Each mode run twice, once timed (no checks) and once checked; kernels compiled before timing."""
    built = build(scene, device)
    results = []
    for mode in modes:
        run(dataclass_replace_steps(scene, 2), mode, device, check=False, built=built)  # compile and warm up
        seconds = min(run(scene, mode, device, check=False, built=built).seconds for _ in range(TIMED_RUNS))
        checked = run(scene, mode, device, check=True, built=built)
        checked.seconds = seconds
        results.append(checked)
    return results


def dataclass_replace_steps(scene: scenes.Scene, steps: int) -> scenes.Scene:
    import dataclasses  # noqa: PLC0415

    return dataclasses.replace(scene, steps=steps)


def matched_saving(results: list[Result]) -> dict | None:
    """For the tolerance run with the lowest worst error, the smallest fixed count at least as
    accurate and the ratio of their total iterations (``None`` when no fixed count is)."""
    tolerance = [r for r in results if r.mode.tolerance is not None]
    fixed = sorted((r for r in results if r.mode.tolerance is None), key=lambda r: r.mode.iterations)
    best = None
    for t in tolerance:
        match = next((f for f in fixed if f.worst_error <= t.worst_error), None)
        if match is None:
            continue
        ratio = match.total_iterations / max(t.total_iterations, 1)
        if best is None or ratio > best["ratio"]:
            best = {"tolerance": t, "fixed": match, "ratio": ratio}
    return best


def rows(scene: scenes.Scene, particles: int, results: list[Result]) -> list[dict]:
    out = []
    for r in results:
        out.append(
            {
                "scene": scene.name,
                "particles": particles,
                "steps": scene.steps,
                "mode": r.mode.kind,
                "iterations": r.mode.iterations,
                "tolerance": "" if r.mode.tolerance is None else f"{r.mode.tolerance:g}",
                "total_iterations": r.total_iterations,
                "seconds": f"{r.seconds:.4f}",
                "worst_error_m": f"{r.worst_error:.4e}",
                "mean_error_m": f"{float(np.mean(r.errors)):.4e}",
                "unconverged_steps": r.unconverged_steps,
                "reference_max_gradient_n": f"{r.reference_gradient:.3e}",
                "reference_unconverged": r.reference_unconverged,
            }
        )
    return out


def title(scene: scenes.Scene, particles: int) -> str:
    return (
        f"{scene.name}: {scene.description}; {particles} particles, {scene.steps} steps of "
        f"{scene.dt:.4g} s (CPU, direct launches)"
    )


def read_csv(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_csv(path, table: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=FIELDS)
    writer.writeheader()
    writer.writerows(table)
    write_atomic(path, buffer.getvalue())


def main(args) -> int:
    """Entry of ``newton-vbd tradeoff --tolerance`` (arguments of :mod:`newton_vbd.apps.tradeoff`)."""
    import os  # noqa: PLC0415

    from . import plots  # noqa: PLC0415

    wp.config.log_level = wp.LOG_WARNING
    names = [args.scene] if args.scene in scenes.CONTACT_SCENES else list(scenes.CONTACT_SCENES)
    iterations = list(args.iterations or DEFAULT_FIXED)
    tolerances = list(args.tolerances or DEFAULT_TOLERANCE_SWEEP)
    device = args.device or "cpu"
    os.makedirs(args.out, exist_ok=True)
    for name in names:
        scene = scenes.CONTACT_SCENES[name]()
        modes = [Mode(n) for n in iterations] + [Mode(args.cap, t) for t in tolerances]
        results = study(scene, modes, device)
        particles = int(scene.builder.particle_count)
        table = rows(scene, particles, results)
        write_csv(os.path.join(args.out, f"tolerance_{name}.csv"), table)
        plots.tolerance_plot(os.path.join(args.out, f"tolerance_{name}.png"), title(scene, particles), table)
        for row in table:
            print(
                ", ".join(
                    f"{k}={row[k]}"
                    for k in ("mode", "iterations", "tolerance", "total_iterations", "seconds", "worst_error_m")
                )
            )
        saving = matched_saving(results)
        if saving:
            t, f = saving["tolerance"], saving["fixed"]
            print(
                f"{name}: tolerance {t.mode.tolerance:g} (worst {t.worst_error:.2e} m, {t.total_iterations} sweeps) "
                f"vs fixed {f.mode.iterations} (worst {f.worst_error:.2e} m, {f.total_iterations} sweeps): "
                f"{saving['ratio']:.2f}x fewer sweeps"
            )
    return 0
