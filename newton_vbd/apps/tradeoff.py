"""``newton-vbd tradeoff``: accuracy against iterations and wall time, ours next to Newton's solvers.

    newton-vbd tradeoff --scene beam_stiff --iterations 1,2,4,8,16,32,64 --out out/tradeoff
    newton-vbd tradeoff --scene hanging_cloth_springs --trajectory 30
    newton-vbd tradeoff --scene stretched_beam_x10 --solvers newton_vbd --init adaptive --coarse 0,2
    newton-vbd tradeoff --scene stretched_beam_x10 --solvers newton_vbd,newton.vbd --multilevel off,on

Each configuration (solver; for ours the initial guess, Chebyshev ρ, coarse levels and the multilevel
mode; substeps) runs one
step of the scene (``--trajectory N``: N steps) at each iteration count, from the same start
state, and is timed. Metrics compare the result x with ground truth, each 1 at the step
start x₀ and 0 at the truth:

* ``relative_loss``, ``relative_residual``: (G(x) − G(x*)) / (G(x₀) − G(x*)) and
  ‖∇G(x)‖ / ‖∇G(x₀)‖ of the float64 step objective G (:mod:`newton_vbd.reference`);
  single steps without substeps, for solvers that minimize our G.
* ``position_error``: ‖x − x*‖_M / ‖x₀ − x*‖_M against the float64 reference x* of the same
  step size and step count (:func:`reference.step_trajectory` for substeps and trajectories).
* ``self_position_error``: the same norm against the same solver run with
  ``--converged-iterations`` (its own converged result; ``self_reference_gap`` says how far
  that is from the run with half as many iterations).
* ``error``: the headline metric of a row, ``position_error`` where the solver minimizes our G
  (``energy = reference``: ours, and Newton's SolverVBD on undamped tets: the same stable
  Neo-Hookean), else ``self_position_error`` (``energy = own``: Newton's SolverVBD on cloth has
  our default Neo-Hookean membrane, but its bending is not checked to be ours; XPBD is another
  method). ``error_basis`` says which.

Outputs in ``--out``, each written to a temporary file and renamed into place:
``tradeoff_<scene>.csv`` (rewritten after every run, so an interrupted study keeps what it
measured), ``tradeoff_<scene>.png`` (metric against iterations and against ms per step, log
scale, the form of the paper's Fig. 17) and ``tradeoff_<scene>.md`` (per configuration the
time per step it needs to reach each ``--tolerances`` value).

Particle contacts are off for every solver (``elasticity_only``): this is a study of the
elastic solve, and Newton's XPBD would otherwise collide each particle with its mesh
neighbours (default radius 0.1 m ≥ the cell size).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from .. import make_solver
from ..coloring import color
from ..config import INITIALIZATIONS
from . import scenes
from .files import series, write_atomic

try:
    from .. import reference
except ModuleNotFoundError as _missing:  # SciPy: only the float64 reference (Study) needs it
    reference, _REFERENCE_MISSING = None, _missing

SOLVERS = ("newton_vbd", "newton.vbd", "newton.xpbd")
"""Solver names of :func:`newton_vbd.make_solver`, ours first."""

FIELDS = (
    "scene",
    "particles",
    "device",
    "mode",
    "dt",
    "solver",
    "settings",
    "initialization",
    "chebyshev_rho",
    "coarse_levels",
    "substeps",
    "iterations",
    "ms_per_step",
    "ns_per_vertex_iteration",
    "graph",
    "energy",
    "relative_loss",
    "relative_residual",
    "position_error",
    "self_position_error",
    "self_reference_gap",
    "own_vs_reference",
    "error",
    "error_basis",
    "status",
)
"""CSV columns, in order. ``ms_per_step`` is per step of ``dt`` [s], all its substeps included."""

DEFAULT_ITERATIONS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
DEFAULT_TOLERANCES = (1.0e-2, 1.0e-3)

GAP_LIMIT = 1.0e-3
"""A solver's own converged result counts as converged when it moves less than this (relative
position error) between ``--converged-iterations`` and half as many; else its self-error is
not reported in the summary (a method that does not converge has no converged result)."""

OWN_RESULT_LIMIT = 1.0
"""An own converged result farther from the float64 step result than the step start is
(``own_vs_reference`` > 1) is taken as diverged, however still it sits (a velocity clamp
can hold a blown-up state still)."""


# ---------------------------------------------------------------------------------------
# Configurations and runs
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Variant:
    """One solver configuration; the iteration count is swept separately."""

    solver: str
    substeps: int = 1
    initialization: str | None = None
    """Ours only (``None`` = our default)."""
    chebyshev_rho: float | None = None
    """Ours only (``None`` = off)."""
    coarse_levels: int = 0
    """Ours only: ``VBDConfig.coarse_levels`` (0 = fine sweeps only)."""
    multilevel: bool = False
    """Ours only: ``VBDConfig.multilevel`` (the accuracy mode's cycle around each sweep pair)."""

    def settings(self) -> str:
        parts = []
        if self.solver == "newton_vbd":
            parts.append(f"init={self.initialization or 'adaptive'}")
            parts.append(f"chebyshev={'off' if self.chebyshev_rho is None else f'{self.chebyshev_rho:g}'}")
            if self.coarse_levels:
                parts.append(f"coarse={self.coarse_levels}")
            if self.multilevel:
                parts.append("multilevel")
        parts.append(f"substeps={self.substeps}")
        return " ".join(parts)

    def label(self) -> str:
        return f"{self.solver} {self.settings()}"

    def make(self, model, iterations: int):
        kwargs = {}
        if self.solver == "newton_vbd":
            if self.initialization is not None:
                kwargs["initialization"] = self.initialization
            kwargs["chebyshev_rho"] = self.chebyshev_rho
            if self.coarse_levels:
                kwargs["coarse_levels"] = self.coarse_levels
            if self.multilevel:
                kwargs["multilevel"] = True
        return make_solver(self.solver, model, iterations=iterations, **kwargs)


def variants(solvers, initializations, chebyshev, substeps, coarse=(0,), multilevel=(False,)) -> list[Variant]:
    """Every requested configuration: ours for each initial guess × Chebyshev ρ × coarse level count
    × multilevel off/on (the multilevel mode once per initial guess and ρ, without coarse levels), the
    others once."""
    out = []
    for s in substeps:
        for name in solvers:
            if name == "newton_vbd":
                out += [
                    Variant(name, s, init, rho, levels, ml)
                    for ml in multilevel
                    for levels in ((0,) if ml else coarse)
                    for init in initializations
                    for rho in chebyshev
                ]
            else:
                out.append(Variant(name, s))
    return out


def elasticity_only(model) -> None:
    """Turn particle–particle contacts off for every solver (see the module docstring)."""
    model.particle_grid = None  # XPBD builds its contact grid only when there is one ...
    model.particle_max_radius = 0.0  # ... and solves particle contacts only for a radius > 0


class Runner:
    """One solver on one model, advancing steps of ``dt`` made of ``substeps`` substeps.

    Two states ping-pong; ``load`` writes the step start into the current one. Each solver
    gets fresh states: Newton's SolverVBD writes into ``state_in``.
    """

    def __init__(self, model, solver, dt: float, substeps: int):
        self.model, self.solver, self.substeps = model, solver, substeps
        self.h = dt / substeps
        self.states = [model.state(), model.state()]
        self.control = model.control()

    @property
    def state(self):
        return self.states[0]

    def load(self, q: np.ndarray, qd: np.ndarray) -> None:
        self.states[0].particle_q.assign(q.astype(np.float32))
        self.states[0].particle_qd.assign(qd.astype(np.float32))

    def step(self, steps: int = 1) -> None:
        for _ in range(steps * self.substeps):
            a, b = self.states
            self.solver.step(a, b, self.control, None, self.h)
            self.states.reverse()

    def positions(self) -> np.ndarray:
        return self.state.particle_q.numpy().astype(np.float64)

    def time_step(self, min_time_s: float, graph: bool) -> tuple[float, bool]:
        """Milliseconds per step after a warm-up, synchronized; replayed from a captured graph
        when ``graph`` (CUDA graph, or Warp's CPU graph), else launched directly, which is also the
        fallback when the capture fails. Batches double until one lasts a third of ``min_time_s``;
        the fastest of three such batches counts (robust to other load on the machine).
        Returns (ms, whether a graph was used)."""
        device = self.model.device
        self.step()  # warm-up: kernels are compiled and caches hot before timing
        wp.synchronize_device(device)
        run, per_call = self.step, 1
        if graph:
            per_call = 1 if self.substeps % 2 == 0 else 2  # an even count of swaps: replays line up
            try:
                with wp.ScopedCapture(device=device) as capture:
                    self.step(per_call)
                run = lambda: wp.capture_launch(capture.graph)  # noqa: E731
                run()
            except Exception:  # noqa: BLE001 (a solver that allocates in step cannot be captured)
                graph, run, per_call = False, self.step, 1
            wp.synchronize_device(device)

        def batch_seconds(count: int) -> float:
            start = time.perf_counter()
            for _ in range(count):
                run()
            wp.synchronize_device(device)
            return time.perf_counter() - start

        batch, elapsed = 1, batch_seconds(1)
        while elapsed < min_time_s / 3.0 and batch < 1 << 14:
            batch *= 2
            elapsed = batch_seconds(batch)
        best = min([elapsed] + [batch_seconds(batch) for _ in range(2)])
        return 1.0e3 * best / (batch * per_call), graph


def _finite(x) -> bool:
    return x is not None and isinstance(x, float) and math.isfinite(x)


class Study:
    """One scene on one device: start state, float64 references and runs of any :class:`Variant`.

    ``start_step`` > 0 starts from the reference trajectory after that many steps (with its
    velocities; ours also gets the previous step's velocity as history, so the initial
    guesses differ). ``trajectory`` > 0 measures ``trajectory`` steps instead of one.
    ``dt`` [s] replaces the scene's step size (e.g. its frame, ``scene.dt · scene.substeps``).
    """

    def __init__(
        self,
        scene: scenes.Scene,
        device=None,
        *,
        dt: float | None = None,
        start_step: int = 0,
        trajectory: int = 0,
        converged_iterations: int = 1000,
        min_time_s: float = 0.1,
        graph: bool = True,
    ):
        if reference is None:
            raise ModuleNotFoundError(f"the float64 reference needs SciPy: {_REFERENCE_MISSING}")
        self.scene, self.dt = scene, float(dt or scene.dt)
        self.trajectory, self.converged_iterations = trajectory, converged_iterations
        self.min_time_s = min_time_s
        color(scene.builder)
        self.model = scene.finalize(device)
        elasticity_only(self.model)
        self.device = wp.get_device(self.model.device)
        self.graph = graph
        self._start(scene.initial_state(self.model), start_step)
        self._references: dict[int, tuple] = {}
        self._ends: dict[int, tuple] = {}
        self._converged: dict[Variant, tuple[np.ndarray, float, float]] = {}
        problem = reference.StepProblem.from_model(self.model, self.model.state(), self.dt)
        kinds = [k for k, block in problem.elements.items() if block.count]
        damped = any(np.any(problem.elements[k].data["damping"] != 0.0) for k in kinds)
        self._tets_only_undamped = kinds == ["tets"] and not damped

    def _start(self, initial, start_step: int) -> None:
        q = initial.particle_q.numpy().astype(np.float64)
        qd = initial.particle_qd.numpy().astype(np.float64)
        self.q, self.qd, self.qd_before = q, qd, None
        if start_step > 0:
            xs = [q] + reference.step_trajectory(self.model, initial, self.dt, start_step)
            vs = [qd] + [(b - a) / self.dt for a, b in zip(xs, xs[1:])]
            self.q, self.qd, self.qd_before = xs[-1], vs[-1], vs[-2]

    @property
    def particles(self) -> int:
        return int(self.model.particle_count)

    @property
    def mode(self) -> str:
        return f"trajectory {self.trajectory} steps" if self.trajectory else "step"

    def energy(self, variant: Variant) -> str:
        """``reference`` where the solver minimizes our G (see the module docstring), else ``own``."""
        if variant.solver == "newton_vbd" or (variant.solver == "newton.vbd" and self._tets_only_undamped):
            return "reference"
        return "own"

    def start_state(self):
        state = self.model.state()
        state.particle_q.assign(self.q.astype(np.float32))
        state.particle_qd.assign(self.qd.astype(np.float32))
        return state

    def reference(self, substeps: int) -> tuple[reference.StepProblem, reference.ReferenceResult | None, np.ndarray]:
        """(problem of the first substep, its solve or None, float64 end positions) for ``substeps``."""
        if substeps not in self._references:
            h = self.dt / substeps
            start = self.start_state()
            problem = reference.StepProblem.from_model(self.model, start, h)
            steps = substeps * max(self.trajectory, 1)
            if steps == 1:
                result = reference.solve(problem)
                self._references[substeps] = (problem, result, result.x)
            else:
                self._references[substeps] = (problem, None, reference.step_trajectory(self.model, start, h, steps)[-1])
        return self._references[substeps]

    def _objective_metrics(self, substeps: int, x: np.ndarray) -> tuple[float, float]:
        """:func:`reference.relative_loss` and :func:`reference.relative_residual` of ``x``, with
        the end points' evaluations computed once per study (one evaluation of G per run)."""
        problem, _, x_star = self.reference(substeps)
        if substeps not in self._ends:
            start, end = problem.evaluate(self.q), problem.evaluate(x_star)
            self._ends[substeps] = (end, problem.difference(start, end), float(np.linalg.norm(start.gradient)))
        end, start_loss, start_gradient = self._ends[substeps]
        point = problem.evaluate(x)
        return problem.difference(point, end) / start_loss, float(np.linalg.norm(point.gradient)) / start_gradient

    def simulate(self, variant: Variant, iterations: int) -> tuple[np.ndarray, Runner]:
        """Positions after the measured step(s) from the start state, and the runner that made them."""
        runner = Runner(self.model, variant.make(self.model, iterations), self.dt, variant.substeps)
        if self.qd_before is not None:
            # Prime the velocity history: one discarded substep from a state whose velocity makes
            # (vᵗ − v_before)/h the acceleration of the reference's last step.
            v_before = self.qd - (self.qd - self.qd_before) / variant.substeps
            runner.load(self.q, v_before)
            runner.solver.step(runner.states[0], runner.states[1], runner.control, None, runner.h)
        runner.load(self.q, self.qd)
        runner.step(max(self.trajectory, 1))
        return runner.positions(), runner

    def converged(self, variant: Variant) -> tuple[np.ndarray, float, float]:
        """The variant's own converged result (plain ours for all of ours), its gap to half the
        iterations and its position error against the float64 reference."""
        if variant.solver == "newton_vbd":
            variant = Variant("newton_vbd", variant.substeps)
        if variant not in self._converged:
            n = self.converged_iterations
            x_full, _ = self.simulate(variant, n)
            x_half, _ = self.simulate(variant, max(n // 2, 1))
            problem, _, x_star = self.reference(variant.substeps)
            gap = off = math.inf
            if np.isfinite(x_full).all():
                gap = reference.position_error(problem, x_half, self.q, x_full)
                off = reference.position_error(problem, x_full, self.q, x_star)
            self._converged[variant] = (x_full, float(gap), float(off))
        return self._converged[variant]

    def run(self, variant: Variant, iterations: int) -> dict:
        """Simulate, measure and time ``variant`` at ``iterations``; one CSV row."""
        row = {
            "scene": self.scene.name,
            "particles": self.particles,
            "device": str(self.device),
            "mode": self.mode,
            "dt": self.dt,
            "solver": variant.solver,
            "settings": variant.settings(),
            "initialization": variant.initialization or ("adaptive" if variant.solver == "newton_vbd" else ""),
            "chebyshev_rho": "" if variant.chebyshev_rho is None else variant.chebyshev_rho,
            "coarse_levels": variant.coarse_levels if variant.solver == "newton_vbd" else "",
            "substeps": variant.substeps,
            "iterations": iterations,
            "energy": self.energy(variant),
            "status": "ok",
        }
        problem, result, x_star = self.reference(variant.substeps)
        x_own, gap, off = self.converged(variant)
        x, runner = self.simulate(variant, iterations)
        if not np.isfinite(x).all():
            row["status"] = "diverged (non-finite positions)"
        else:
            row["position_error"] = reference.position_error(problem, x, self.q, x_star)
            if np.isfinite(x_own).all():
                row["self_position_error"] = reference.position_error(problem, x, self.q, x_own)
            if result is not None and row["energy"] == "reference":
                row["relative_loss"], row["relative_residual"] = self._objective_metrics(variant.substeps, x)
        row["self_reference_gap"], row["own_vs_reference"] = gap, off
        if row["energy"] == "reference":
            row["error"], row["error_basis"] = row.get("position_error"), "float64 reference"
        else:
            row["error"] = row.get("self_position_error")
            row["error_basis"] = f"own converged ({self.converged_iterations} it)"
            if not off <= OWN_RESULT_LIMIT:
                row["error_basis"] += f", not converged (diverged: {off:.1e} from the float64 step)"
            elif not gap <= GAP_LIMIT:
                row["error_basis"] += f", not converged (gap {gap:.1e})"
        ms, used_graph = runner.time_step(self.min_time_s, self.graph)
        row["ms_per_step"], row["graph"] = ms, used_graph
        row["ns_per_vertex_iteration"] = ms * 1.0e6 / (self.particles * iterations * variant.substeps)
        return row


# ---------------------------------------------------------------------------------------
# Summaries
# ---------------------------------------------------------------------------------------


def reaches(group: list[dict], metric: str, tolerance: float) -> dict | None:
    """The fewest-iteration row from which ``metric`` stays ≤ ``tolerance`` for every larger
    iteration count measured (None if the last one is above it, or the basis did not converge)."""
    hit = None
    for row in reversed(group):
        value = row.get(metric)
        if not _finite(value) or value > tolerance:
            break
        if metric == "error" and "not converged" in str(row.get("error_basis", "")):
            break
        hit = row
    return hit


def within_budget(group: list[dict], budget_ms: float) -> dict | None:
    """The most-iteration row whose ms per step fits ``budget_ms`` (accuracy at equal time)."""
    fits = [r for r in group if _finite(r.get("ms_per_step")) and r["ms_per_step"] <= budget_ms]
    return fits[-1] if fits else None


def _fmt_reach(row: dict | None) -> str:
    return "not reached" if row is None else f"{row['ms_per_step']:.3g} ms ({row['iterations']} it)"


def summary_markdown(rows: list[dict], tolerances=DEFAULT_TOLERANCES, title: str = "") -> str:
    """Per configuration: ms per step (and iterations) to reach each tolerance, error and loss."""
    heads = [f"error ≤ {t:g}" for t in tolerances] + [f"rel. loss ≤ {t:g}" for t in tolerances]
    lines = [f"## {title}", ""] if title else []
    lines += [
        "| solver | settings | error basis | " + " | ".join(heads) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in heads) + " |",
    ]
    for (solver, settings), group in series(rows).items():
        cells = [_fmt_reach(reaches(group, "error", t)) for t in tolerances]
        if group[0].get("energy") == "reference" and any(_finite(r.get("relative_loss")) for r in group):
            cells += [_fmt_reach(reaches(group, "relative_loss", t)) for t in tolerances]
        else:
            cells += ["n/a" for _ in tolerances]
        basis = group[-1].get("error_basis", "")
        lines.append(f"| {solver} | {settings} | {basis} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------


def csv_text(rows: list[dict]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return out.getvalue()


def read_csv(path: str) -> list[dict]:
    """Rows of a tradeoff CSV with numbers parsed (empty cells dropped)."""
    rows = []
    with open(path, newline="") as f:
        for raw in csv.DictReader(f):
            row = {}
            for key, value in raw.items():
                if value == "":
                    continue
                try:
                    ints = ("particles", "substeps", "iterations", "coarse_levels")
                    row[key] = int(value) if key in ints else float(value)
                except ValueError:
                    row[key] = value
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------


def _switch_list(text: str) -> list[bool]:
    words = [w.strip() for w in text.split(",") if w.strip()]
    if not words or any(w not in ("off", "on") for w in words):
        raise argparse.ArgumentTypeError(f"expected off, on or off,on, got {text!r}")
    return [w == "on" for w in dict.fromkeys(words)]


def _int_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of ints >= 1, got {text!r}")
    return values


def _float_list(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _level_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of ints >= 0, got {text!r}")
    return values


def _rho_list(text: str) -> list[float | None]:
    out = []
    for v in text.split(","):
        v = v.strip()
        if v in ("off", "none", ""):
            out.append(None)
            continue
        rho = float(v)
        if not 0.0 < rho < 1.0:
            raise argparse.ArgumentTypeError(f"Chebyshev rho must be in (0, 1) or 'off', got {v!r}")
        out.append(rho)
    return out


def _name_list(choices):
    def parse(text: str) -> list[str]:
        names = [v.strip() for v in text.split(",") if v.strip()]
        bad = [n for n in names if n not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"unknown {bad or text!r}; choose from {', '.join(choices)}")
        return names

    return parse


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    del command
    parser.add_argument(
        "--scene",
        default="beam_medium",
        choices=sorted(scenes.PRESETS) + sorted(scenes.CONTACT_SCENES),
        help="scene preset (with --tolerance: a contact scene, default all of them)",
    )
    parser.add_argument("--size", type=int, default=1, help="scene size (cells scale with it)")
    parser.add_argument(
        "--iterations",
        type=_int_list,
        default=None,
        help=f"iteration counts per step (default {list(DEFAULT_ITERATIONS)}; --tolerance: its fixed counts)",
    )
    parser.add_argument("--solvers", type=_name_list(SOLVERS), default=list(SOLVERS), help="solvers (default: all)")
    parser.add_argument(
        "--init",
        type=_name_list(INITIALIZATIONS),
        default=list(INITIALIZATIONS),
        help="our initial guesses (default: all)",
    )
    parser.add_argument(
        "--chebyshev",
        type=_rho_list,
        default=[None, 0.9],
        help="our Chebyshev rho values, 'off' for none (default: off,0.9)",
    )
    parser.add_argument(
        "--coarse",
        type=_level_list,
        default=[0],
        help="our coarse level counts (VBDConfig.coarse_levels), each another curve (default 0)",
    )
    parser.add_argument(
        "--multilevel",
        type=_switch_list,
        default=[False],
        help="our multilevel mode (VBDConfig.multilevel) off, on or off,on: each another curve (default off)",
    )
    parser.add_argument(
        "--dt",
        type=float,
        default=None,
        help="step size [s] (default: the scene's; e.g. 0.016667 for hanging_cloth's frame)",
    )
    parser.add_argument("--substeps", type=_int_list, default=[1], help="substeps per step, every solver (default 1)")
    parser.add_argument(
        "--start-step",
        type=int,
        default=0,
        help="start from the reference trajectory after this many steps (with velocities)",
    )
    parser.add_argument(
        "--trajectory",
        type=int,
        default=0,
        metavar="N",
        help="measure the position error after N steps instead of one step",
    )
    parser.add_argument(
        "--converged-iterations", type=int, default=1000, help="iterations of a solver's own converged result"
    )
    parser.add_argument(
        "--tolerances",
        type=_float_list,
        default=None,
        help=f"errors to reach (default {list(DEFAULT_TOLERANCES)}; with --tolerance, that study's tolerances)",
    )
    parser.add_argument("--min-time", type=float, default=0.1, help="seconds of timing per run")
    parser.add_argument("--device", default=None, help="Warp device (default: Warp's default)")
    parser.add_argument(
        "--graph",
        choices=("on", "off"),
        default="on",
        help="time graph replays of the step (CPU and CUDA; a solver whose step cannot be "
        "captured falls back to direct launches, column 'graph')",
    )
    parser.add_argument("--out", default="out/tradeoff", help="output directory")
    parser.add_argument("--no-plot", action="store_true", help="write no PNG")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--tolerance",
        action="store_true",
        help="fixed counts (--iterations) against tolerances (--tolerances) over the contact scenes' "
        "trajectories (newton_vbd.apps.tolerance)",
    )
    parser.add_argument("--cap", type=int, default=100, help="with --tolerance: sweeps per step at most (default 100)")


def run_study(
    study: Study,
    runs: list[Variant],
    iterations: list[int],
    out_csv: str | None = None,
    progress: bool = True,
    rows: list[dict] | None = None,
) -> list[dict]:
    """Every variant at every iteration count; the CSV is rewritten (atomically) after each run."""
    from tqdm import tqdm  # noqa: PLC0415 (only the command line needs it)

    rows = [] if rows is None else rows
    with tqdm(
        total=len(runs) * len(iterations), desc=study.scene.name, unit="run", disable=not progress, file=sys.stderr
    ) as bar:
        for variant in runs:
            for n in iterations:
                bar.set_postfix_str(f"{variant.label()} {n} it", refresh=True)
                rows.append(study.run(variant, n))
                if out_csv:
                    write_atomic(out_csv, csv_text(rows))
                bar.update()
    return rows


def main(args: argparse.Namespace, command: str) -> int:
    del command
    if args.tolerance:
        from . import tolerance  # noqa: PLC0415

        return tolerance.main(args)
    if args.trajectory < 0 or args.start_step < 0 or args.converged_iterations < 2:
        raise ValueError("--trajectory and --start-step must be >= 0, --converged-iterations >= 2")
    iterations = list(args.iterations or DEFAULT_ITERATIONS)
    tolerances = list(args.tolerances or DEFAULT_TOLERANCES)
    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines between the progress bar's
    scene = scenes.preset(args.scene, args.size)
    study = Study(
        scene,
        args.device,
        dt=args.dt,
        start_step=args.start_step,
        trajectory=args.trajectory,
        converged_iterations=args.converged_iterations,
        min_time_s=args.min_time,
        graph=args.graph == "on",
    )
    runs = variants(args.solvers, args.init, args.chebyshev, args.substeps, args.coarse, args.multilevel)
    stem = os.path.join(args.out, f"tradeoff_{scene.name}" + (f"_traj{args.trajectory}" if args.trajectory else ""))
    print(
        f"{scene.name}: {scene.description}; {study.particles} particles, {study.mode}, "
        f"dt {study.dt:.4g} s, device {study.device}; {len(runs)} configurations × {len(iterations)} "
        f"iteration counts",
        file=sys.stderr,
    )
    rows = run_study(study, runs, iterations, stem + ".csv", progress=not args.quiet)
    title = (
        f"{scene.name} (size {args.size}, {study.particles} particles, {study.mode}, dt {study.dt:.4g} s, "
        f"{study.device})"
    )
    text = summary_markdown(rows, tolerances, title)
    write_atomic(stem + ".md", text)
    if not args.no_plot:
        from .plots import plot_tradeoff  # noqa: PLC0415 (matplotlib only when plotting)

        plot_tradeoff(rows, stem + ".png", title)
    print(text)
    print(f"wrote {stem}.csv, {stem}.md" + ("" if args.no_plot else f", {stem}.png"), file=sys.stderr)
    return 0
