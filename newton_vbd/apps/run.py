"""``newton-vbd run`` and ``newton-vbd scenes``: simulate a USD scene headless and write what to look at.

    newton-vbd run [SCENE] [--frames N] [--substeps S] [--iterations K] [--device D] [--out DIR] [--solver NAME]
    newton-vbd scenes

SCENE is a ``.usda``/``.usd`` file or the name of a shipped scene (``newton-vbd scenes``);
without it the default scene (:data:`DEFAULT_SCENE`) runs. The scene is imported with Newton's
``ModelBuilder.add_usd`` (see :func:`newton_vbd.usd.add_usd`), stepped with the chosen solver
using the settings authored on the scene (command-line options win), and DIR receives:

    <scene>.usd            the animation (Newton's ViewerUSD, one time sample per frame)
    <scene>_last.png       the last frame
    <scene>_frames.png     a few frames side by side
    <scene>_summary.json   frames, time per step, colors, position bounds, finiteness, the solver's
                           work (``work``: sweeps and substeps per step) and final-state ``measures``
                           (:func:`newton_vbd.apps.measures.final_measures`)

Each file is written to a temporary name and renamed into place, so a reader never sees a
partial file. An interrupted run (Ctrl-C, SIGTERM) still writes all four, with the frames
simulated so far, and exits 130; a run whose state turns non-finite stops there and exits 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.resources
import json
import logging
import math
import os
import signal
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cli import UserError


def _shipped_scenes() -> Path:
    try:
        return Path(str(importlib.resources.files("newton_vbd.usd_scenes")))
    except ModuleNotFoundError:  # a source checkout on PYTHONPATH, not installed: the repository's folder
        return Path(__file__).resolve().parents[2] / "usd_scenes"


SCENES_DIR = _shipped_scenes()
"""The shipped scenes: the repository's ``usd_scenes/``, installed as the data package
``newton_vbd.usd_scenes`` (a source checkout on ``PYTHONPATH``, not installed: the folder itself);
override with ``$NEWTON_VBD_SCENES``."""

DEFAULT_SCENE = "beam"
"""The scene ``newton-vbd run`` simulates when none is given."""

REQUIRES_KEY = "newton_vbd:requires"
"""Layer ``customLayerData`` key naming what a scene needs beyond particles and elastic
elements: ``"contacts"`` (particle–shape contacts) or ``"rigid_bodies"``."""

SNAPSHOTS = 4
"""Frames shown side by side in ``<scene>_frames.png`` (first, last and evenly in between)."""

# Applied schemas the importer turns into something the runner steps. Other ``Physics*`` APIs
# (cables, attachments, ...) are reported as unsupported rather than silently dropped.
_SUPPORTED_PHYSICS_APIS = {
    "PhysicsDeformableBodyAPI",
    "PhysicsVolumeDeformableSimAPI",
    "PhysicsSurfaceDeformableSimAPI",
    "PhysicsVolumeDeformableMaterialAPI",
    "PhysicsSurfaceDeformableMaterialAPI",
    "PhysicsCollisionAPI",
    "PhysicsMeshCollisionAPI",
    "PhysicsMaterialAPI",
    "PhysicsRigidBodyAPI",
    "PhysicsMassAPI",
    "PhysicsArticulationRootAPI",
    "PhysicsFilteredPairsAPI",
    "PhysicsDriveAPI",
    "PhysicsLimitAPI",
    "PhysicsJointStateAPI",
}
_SIM_APIS_BY_TYPE = {"PhysicsVolumeDeformableSimAPI": "TetMesh", "PhysicsSurfaceDeformableSimAPI": "Mesh"}
_UNSUPPORTED_TYPES = {"PhysicsAttachment", "PhysicsElementCollisionFilter"}


# ---------------------------------------------------------------- arguments


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    if command == "scenes":
        return
    import newton_vbd

    parser.add_argument(
        "scene", nargs="?", default=None, help=f"a .usda file or a shipped scene name (default: {DEFAULT_SCENE})"
    )
    parser.add_argument("--frames", type=_positive_int, default=None, help="frames to simulate (default: the scene's)")
    parser.add_argument(
        "--substeps", type=_positive_int, default=None, help="solver steps per frame (default: the scene's)"
    )
    parser.add_argument(
        "--iterations", type=_positive_int, default=None, help="iterations per step (default: the scene's)"
    )
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's)")
    parser.add_argument("--out", default="out", help="output directory (default: out)")
    parser.add_argument(
        "--solver", default="newton_vbd", choices=sorted(newton_vbd.solvers()), help="solver (default: newton_vbd)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def main(args: argparse.Namespace, command: str) -> int:
    if command == "scenes":
        return list_scenes()
    return run(args)


# ---------------------------------------------------------------- scenes


def scenes_dir() -> Path:
    return Path(os.environ.get("NEWTON_VBD_SCENES", SCENES_DIR))


def shipped_scenes() -> dict[str, Path]:
    """Name → path of every shipped scene, sorted by name."""
    root = scenes_dir()
    return {p.stem: p for p in sorted(root.glob("*.usd*")) if p.suffix in (".usda", ".usd", ".usdc")}


@dataclass
class SceneInfo:
    name: str
    path: Path
    doc: str
    requires: str


def scene_info(path: Path) -> SceneInfo:
    """The layer's ``doc`` string and ``newton_vbd:requires`` entry, without composing the stage."""
    from pxr import Sdf, Tf

    try:
        layer = Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException as error:
        raise UserError(f"cannot read {path} as USD: {_usd_error(error)}") from None
    if layer is None:
        raise UserError(f"cannot read {path} as USD")
    requires = str(layer.customLayerData.get(REQUIRES_KEY, ""))
    return SceneInfo(path.stem, path, layer.documentation.strip(), requires)


def list_scenes() -> int:
    scenes = shipped_scenes()
    if not scenes:
        raise UserError(f"no scenes found in {scenes_dir()}")
    width = max(len(n) for n in scenes)
    for name, path in scenes.items():
        info = scene_info(path)
        first = info.doc.split(": ")[0].rstrip(".")
        tags = [
            tag
            for tag in ("default" if name == DEFAULT_SCENE else "", f"needs {info.requires}" if info.requires else "")
            if tag
        ]
        print(f"{name:<{width}}  {first}{'  [' + ', '.join(tags) + ']' if tags else ''}")
    print(f"\nrun one: newton-vbd run NAME (files in {scenes_dir()})")
    return 0


def resolve_scene(scene: str | None) -> Path:
    """The file of ``scene``: a path, or a shipped scene name (``None`` = the default scene)."""
    scene = scene or DEFAULT_SCENE
    path = Path(scene)
    if path.is_file():
        return path
    shipped = shipped_scenes()
    if scene in shipped:
        return shipped[scene]
    if path.exists():
        raise UserError(f"{scene} is not a file")
    hint = f"; shipped scenes: {', '.join(shipped)}" if shipped else ""
    raise UserError(f"scene {scene!r} not found: no such file{hint}")


# ---------------------------------------------------------------- loading


def check_supported(stage, path: Path) -> None:
    """Raise :class:`UserError` for prims whose physics the runner would silently drop."""
    for prim in stage.Traverse():
        type_name = str(prim.GetTypeName())
        where = f"{path}: prim {prim.GetPath()}"
        if type_name in _UNSUPPORTED_TYPES:
            raise UserError(f"{where} is a {type_name}, which newton-vbd run does not support")
        for api in prim.GetPrimTypeInfo().GetAppliedAPISchemas():  # also the unregistered ones
            base = str(api).split(":")[0]
            if base.startswith("Physics") and base not in _SUPPORTED_PHYSICS_APIS:
                raise UserError(f"{where} applies {base}, which newton-vbd run does not support")
            needed = _SIM_APIS_BY_TYPE.get(base)
            if needed and type_name != needed:
                raise UserError(f"{where} applies {base} to a {type_name or 'typeless prim'}; it needs a {needed}")


@contextmanager
def _quiet_import():
    """Newton's importer warns per prim about optional attributes; keep the run's output short."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@dataclass
class LoadedScene:
    path: Path
    model: object
    settings: object  # newton_vbd.config.SceneSettings
    fps: float
    info: SceneInfo


def open_stage(path: Path, overrides: dict | None = None):
    """The USD stage of ``path`` with ``overrides`` ("/prim/path.attribute" → value) set in its
    session layer (the file is not changed).

    Raises:
        UserError: the file is not USD, or an override names no attribute or has the wrong type.
    """
    from pxr import Tf, Usd

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as error:
        raise UserError(f"cannot open {path} as USD: {_usd_error(error)}") from None
    if stage is None:
        raise UserError(f"cannot open {path} as USD")
    stage.SetEditTarget(stage.GetSessionLayer())
    for target, value in (overrides or {}).items():
        attribute = attribute_at(stage, target)
        if attribute is None:
            raise UserError(f"{path}: no attribute {target}")
        try:
            attribute.Set(value)
        except Tf.ErrorException as error:
            raise UserError(f"{path}: cannot set {target} to {value!r}: {_usd_error(error)}") from None
    return stage


def attribute_at(stage, target: str):
    """The attribute that the property path ``target`` ("/prim/path.attribute") names, or ``None``."""
    from pxr import Sdf

    valid, _ = Sdf.Path.IsValidPathString(target)
    path = Sdf.Path(target) if valid else None
    if path is None or not path.IsPropertyPath() or not path.IsAbsolutePath():
        return None
    prim = stage.GetPrimAtPath(path.GetPrimPath())
    if not prim or not prim.HasAttribute(path.name):
        return None
    return prim.GetAttribute(path.name)


def load_scene(path: Path, solver_class, device=None, overrides: dict | None = None) -> LoadedScene:
    """Import ``path`` with Newton's USD importer into a finalized, colored model; ``overrides``
    ("/prim/path.attribute" → value) are set on the stage before the import (see :func:`open_stage`)."""
    import newton
    from pxr import Tf

    import newton_vbd
    from newton_vbd import usd

    info = scene_info(path)
    stage = open_stage(path, overrides)
    check_supported(stage, path)
    builder = newton.ModelBuilder()
    solver_class.register_custom_attributes(builder)
    try:
        with _quiet_import():
            result = usd.add_usd(builder, stage)
    except (Tf.ErrorException, RuntimeError, TypeError, KeyError) as error:
        raise UserError(f"cannot import {path}: {_first_line(error)}") from None
    if builder.particle_count == 0 and builder.body_count == 0:
        raise UserError(f"{path}: nothing to simulate (no deformable TetMesh/Mesh or rigid body was imported)")
    if builder.body_count:
        builder.color(include_bending=True)
    if builder.particle_count:
        newton_vbd.color(builder)
    with _quiet_import():
        model = builder.finalize(device=device)
    fps = float(result.get("fps") or 60.0)
    return LoadedScene(path, model, usd.apply_scene_settings(model), fps, info)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _usd_error(error: BaseException) -> str:
    """The message of a pxr error without its C++ source location (``Error in '...' at line ...: msg``)."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    text = lines[-1] if lines else type(error).__name__
    return text.split(" : ", 1)[1].strip("' ") if " : " in text else text


# ---------------------------------------------------------------- the run


@dataclass
class Run:
    """What one run did: the frames simulated and what was measured on the way."""

    frames_done: int = 0
    frame_times: list[float] = field(default_factory=list)
    snapshots: list = field(default_factory=list)  # newton_vbd.apps.render.Frame
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    finite: bool = True
    interrupted: bool = False

    def observe(self, positions: np.ndarray) -> None:
        if not len(positions):
            return
        if not np.isfinite(positions).all():
            self.finite = False
            return
        lo, hi = positions.min(axis=0), positions.max(axis=0)
        self.lo = lo if self.lo is None else np.minimum(self.lo, lo)
        self.hi = hi if self.hi is None else np.maximum(self.hi, hi)

    @property
    def time_per_frame(self) -> float | None:
        """Mean wall time of a frame [s], without the first (which compiles the kernels)."""
        steady = self.frame_times[1:] if len(self.frame_times) > 1 else self.frame_times
        return float(np.mean(steady)) if steady else None


class Simulation:
    """The stepping loop of a loaded scene: states, collision pipeline, solver; one frame per call."""

    def __init__(self, scene: LoadedScene, solver, substeps: int, device):
        import newton

        model = self.model = scene.model
        self.solver, self.substeps, self.device = solver, substeps, device
        self.frame_dt = 1.0 / scene.fps
        self.dt = self.frame_dt / substeps
        self.state_0, self.state_1 = model.state(), model.state()
        if model.joint_count:
            newton.eval_fk(model, model.joint_q, model.joint_qd, self.state_0)
        self.control = model.control()
        self.pipeline = newton.CollisionPipeline(model) if model.shape_count else None
        self.contacts = self.pipeline.contacts() if self.pipeline is not None else None

    def frame(self) -> float:
        """Simulate one frame; returns its wall time [s] (synchronized with the device)."""
        import warp as wp

        start = time.perf_counter()
        for _ in range(self.substeps):
            self.state_0.clear_forces()
            if self.pipeline is not None:
                self.pipeline.collide(self.state_0, self.contacts)
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, self.dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
        wp.synchronize_device(self.device)
        return time.perf_counter() - start

    def positions(self) -> np.ndarray:
        """Particle and body positions now (host copy)."""
        parts = []
        if self.model.particle_count:
            parts.append(self.state_0.particle_q.numpy())
        if self.model.body_count:
            parts.append(self.state_0.body_q.numpy()[:, :3])
        return np.concatenate(parts) if parts else np.zeros((0, 3))


def make_run_solver(name: str, model, overrides: dict | None = None):
    """The solver ``name`` on ``model``: the scene's settings, ``overrides`` (VBDConfig fields)
    overriding theirs; Newton's solvers take ``iterations`` only. Returns (solver, iterations)."""
    import newton_vbd
    from newton_vbd import usd

    overrides = {k: v for k, v in (overrides or {}).items() if v is not None or k != "iterations"}
    if name == "newton_vbd":
        solver = newton_vbd.SolverVBD(model, **overrides)
        return solver, solver.config.iterations
    other = sorted(set(overrides) - {"iterations"})
    if other:
        raise UserError(f"solver {name} takes iterations only; {', '.join(other)} set newton_vbd's VBDConfig")
    iterations = overrides.get("iterations") or usd.config_from_model(model).iterations
    return newton_vbd.make_solver(name, model, iterations=iterations), iterations


@dataclass(frozen=True)
class Perturbation:
    """A seeded random change of the initial state of the free particles (SI units)."""

    seed: int = 0
    position: float = 0.0
    """Standard deviation [m] of a normal offset of each coordinate of each free particle."""
    velocity: float = 0.0
    """Standard deviation [m/s] of a normal change of each velocity component."""
    initial_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Added to every free particle's velocity [m/s] (before the random part)."""

    def apply(self, model) -> None:
        """Change ``model.particle_q`` / ``particle_qd`` in place (the states a run makes start there)."""
        import warp as wp

        from .measures import _free_particles

        if not model.particle_count:
            raise UserError("the perturbation and initial_velocity act on particles; this scene has none")
        free = _free_particles(model)
        rng = np.random.default_rng(self.seed)
        q, qd = model.particle_q.numpy(), model.particle_qd.numpy()
        q[free] += rng.normal(0.0, 1.0, (int(free.sum()), 3)) * self.position
        qd[free] += np.asarray(self.initial_velocity) + rng.normal(0.0, 1.0, (int(free.sum()), 3)) * self.velocity
        model.particle_q.assign(wp.array(q, dtype=wp.vec3, device="cpu"))
        model.particle_qd.assign(wp.array(qd, dtype=wp.vec3, device="cpu"))


@dataclass(frozen=True)
class Variant:
    """One run of a scene: its file, the solver, and what overrides the scene's own settings."""

    scene: Path
    solver: str = "newton_vbd"
    config: dict = field(default_factory=dict)
    """VBDConfig field → value (Newton's solvers: ``iterations`` only)."""
    settings: dict = field(default_factory=dict)
    """SceneSettings field → value (``frames``, ``substeps``, ``particle_radius``, ``soft_contact_*``)."""
    usd: dict = field(default_factory=dict)
    """"/prim/path.attribute" → value, set on the stage before the import."""
    perturbation: Perturbation | None = None
    device: str | None = None
    """Warp device (``None``: Warp's default)."""
    reference_check: bool = False
    """Also measure one step from the initial state against the float64 reference (:mod:`.measures`)."""


@dataclass
class VariantResult:
    scene: LoadedScene
    sim: Simulation
    record: Run
    summary: dict
    files: dict[str, Path]


def run_variant(variant: Variant, out: Path | None = None, stem: str | None = None, progress: bool = False):
    """Load, simulate and measure ``variant``; with ``out``, write the four files of a run there
    (named ``stem``, default the scene's) as ``newton-vbd run`` does. Returns a :class:`VariantResult`
    whose ``summary`` is the JSON summary (``measures``: :func:`.measures.final_measures`)."""
    import warp as wp

    import newton_vbd
    from newton_vbd import usd

    from . import measures

    try:
        device = wp.get_device(variant.device) if variant.device else wp.get_device()
    except (ValueError, RuntimeError) as error:
        raise UserError(f"unknown device {variant.device!r}: {_first_line(error)}") from None
    path = variant.scene
    scene = load_scene(path, newton_vbd.solvers()[variant.solver], device=device, overrides=variant.usd)
    if variant.settings:
        scene.settings = dataclasses.replace(scene.settings, **variant.settings)
        usd.apply_model_settings(scene.model, scene.settings)
    if variant.perturbation is not None:
        variant.perturbation.apply(scene.model)
    frames, substeps = scene.settings.frames, scene.settings.substeps
    solver, iterations = make_run_solver(variant.solver, scene.model, variant.config)
    sim = Simulation(scene, solver, substeps, device)

    stem = stem or path.stem
    outputs = Outputs(out, stem) if out is not None else None
    with (
        outputs.recording(scene.model, scene.fps) if outputs else _null_viewer() as viewer,
        _progress(frames, stem, not progress) as bar,
    ):
        record = simulate(sim, frames, viewer, bar)
    files = outputs.files if outputs else {}
    summary = _summary(scene, variant.solver, sim, iterations, device, frames, record, files)
    summary["work"] = _work(solver, iterations, record.frames_done * substeps)
    summary["measures"] = measures.final_measures(scene.model, sim.state_0, solver)
    if variant.reference_check:
        summary["measures"].update(
            measures.reference_step_error(
                scene.model, lambda: make_run_solver(variant.solver, scene.model, variant.config)[0], sim.dt
            )
        )
    if outputs:
        outputs.write_pictures_and_summary(scene.model, record, summary)
    return VariantResult(scene, sim, record, summary, files)


def _work(solver, iterations: int, steps: int) -> dict:
    """Sweeps and (adaptive) substeps per solver step: counted on the device with a tolerance."""
    config = getattr(solver, "config", None)
    if steps and config is not None and config.tolerance is not None and solver.adaptive is not None:
        stats = solver.solve_stats()
        return {
            "steps": steps,
            "sweeps_per_step": stats["total_iterations"] / stats["steps"] if stats["steps"] else None,
            "substeps_per_step": stats["total_substeps"] / stats["steps"] if stats["steps"] else None,
            "unconverged_steps": stats["unconverged_steps"],
        }
    return {"steps": steps, "sweeps_per_step": float(iterations), "substeps_per_step": 1.0, "unconverged_steps": 0}


@contextmanager
def _null_viewer():
    import newton.viewer

    yield newton.viewer.ViewerNull(num_frames=0)


def simulate(sim: Simulation, frames: int, viewer, progress) -> Run:
    """Step ``frames`` frames, logging each to ``viewer``; stops early on a non-finite state or Ctrl-C."""
    from newton_vbd.apps import render

    record = Run(snapshots=[render.Frame.capture(sim.model, sim.state_0, 0.0)])
    snapshot_at = set(np.linspace(0, frames, SNAPSHOTS).round().astype(int).tolist())
    record.observe(sim.positions())
    _log(viewer, sim.state_0, 0.0)
    try:
        with _sigterm_as_interrupt():
            for frame in range(1, frames + 1):
                record.frame_times.append(sim.frame())
                record.frames_done, t = frame, frame * sim.frame_dt
                record.observe(sim.positions())
                _log(viewer, sim.state_0, t)
                if frame in snapshot_at or not record.finite:
                    record.snapshots.append(render.Frame.capture(sim.model, sim.state_0, t))
                progress.update(1)
                if not record.finite:
                    break
    except KeyboardInterrupt:
        record.interrupted = True
    t = record.frames_done * sim.frame_dt
    if record.snapshots[-1].time != t:
        record.snapshots.append(render.Frame.capture(sim.model, sim.state_0, t))
    return record


def _log(viewer, state, t: float) -> None:
    viewer.begin_frame(t)
    viewer.log_state(state)
    viewer.end_frame()


class Outputs:
    """The four files of a run in ``out``; the animation is recorded under a temporary name."""

    def __init__(self, out: Path, stem: str):
        out.mkdir(parents=True, exist_ok=True)
        self.stem = stem
        self.files = {
            "usd": out / f"{stem}.usd",
            "last_png": out / f"{stem}_last.png",
            "frames_png": out / f"{stem}_frames.png",
            "summary": out / f"{stem}_summary.json",
        }
        # ViewerUSD picks the file format from the extension, so the temporary name ends in .usd.
        self._partial_usd = out / f".{stem}.{os.getpid()}.partial.usd"

    @contextmanager
    def recording(self, model, fps: float):
        """A ViewerUSD writing to the temporary file; renamed into place on success, removed on error."""
        import newton.viewer

        viewer = newton.viewer.ViewerUSD(str(self._partial_usd), fps=round(fps), up_axis="Z", num_frames=None)
        viewer.set_model(model)
        try:
            yield viewer
            with _quiet_logger("newton"):  # ViewerUSD logs the temporary path it saved
                viewer.close()
            os.replace(self._partial_usd, self.files["usd"])
        finally:
            if self._partial_usd.exists():
                self._partial_usd.unlink()

    def write_pictures_and_summary(self, model, record: Run, summary: dict) -> None:
        from newton_vbd.apps import render

        last = record.snapshots[-1]
        render.save_frame(
            model, last, self.files["last_png"], f"{self.stem}: frame {record.frames_done}, t = {last.time:.2f} s"
        )
        render.save_frames(model, _pick(record.snapshots, SNAPSHOTS), self.files["frames_png"])
        write_json(self.files["summary"], summary)


def run(args: argparse.Namespace) -> int:
    settings = {k: v for k, v in (("frames", args.frames), ("substeps", args.substeps)) if v is not None}
    variant = Variant(
        resolve_scene(args.scene),
        solver=args.solver,
        config={"iterations": args.iterations} if args.iterations else {},
        settings=settings,
        device=args.device,
    )
    result = run_variant(variant, out=Path(args.out), progress=not args.no_progress)
    record, summary = result.record, result.summary
    per_step = summary["time_per_step_s"]
    print(
        f"{variant.scene.stem}: {record.frames_done} frames × {result.sim.substeps} substeps"
        f"{'' if per_step is None else f', {per_step * 1e3:.2f} ms/step'}"
        f"{'' if record.finite else ', NOT FINITE'}{', interrupted' if record.interrupted else ''}; "
        f"wrote {', '.join(str(p) for p in result.files.values())}"
    )
    if record.interrupted:
        return 130
    return 0 if record.finite else 1


@contextmanager
def _quiet_logger(name: str):
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


@contextmanager
def _sigterm_as_interrupt():
    """Treat SIGTERM like Ctrl-C during the loop so the frames so far are written."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _progress(total: int, name: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="frame", disable=disable, leave=False)


def _pick(snapshots: list, count: int) -> list:
    if len(snapshots) <= count:
        return snapshots
    keep = np.linspace(0, len(snapshots) - 1, count).round().astype(int)
    return [snapshots[k] for k in keep]


def _coloring(model, solver) -> dict:
    report = getattr(solver, "coloring", None)
    if report is not None and hasattr(report, "sizes"):
        sizes = list(report.sizes)
    else:
        sizes = [len(g) for g in (model.particle_color_groups or [])]
    return {"count": len(sizes), "sizes": sizes}


def _summary(scene, solver_name, sim, iterations, device, frames, record: Run, files) -> dict:
    model, config = scene.model, getattr(sim.solver, "config", None)
    per_frame = record.time_per_frame

    def vec(v):
        return None if v is None else [float(c) for c in v]

    return {
        "scene": str(scene.path),
        "solver": solver_name,
        "device": str(device),
        "frames": record.frames_done,
        "frames_requested": frames,
        "substeps": sim.substeps,
        "iterations": iterations,
        "fps": scene.fps,
        "dt_s": sim.dt,
        "time_per_frame_s": per_frame,
        "time_per_step_s": None if per_frame is None else per_frame / sim.substeps,
        "first_frame_s": record.frame_times[0] if record.frame_times else None,
        "total_s": float(sum(record.frame_times)),
        "colors": _coloring(model, sim.solver),
        "counts": {
            "particles": int(model.particle_count),
            "springs": int(model.spring_count),
            "triangles": int(model.tri_count),
            "bending_edges": int(model.edge_count),
            "tets": int(model.tet_count),
            "bodies": int(model.body_count),
            "shapes": int(model.shape_count),
        },
        "positions": {"min": vec(record.lo), "max": vec(record.hi)},
        "finite": record.finite,
        "interrupted": record.interrupted,
        "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else None,
        "outputs": {k: str(v) for k, v in files.items()},
    }


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON to ``path`` atomically (non-finite floats become null)."""
    from .files import write_atomically

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    write_atomically(path, lambda f: (json.dump(clean(data), f, indent=2), f.write("\n")), binary=False)
