"""The sweep file of ``newton-vbd sweep``: a TOML description of a grid of scene and solver variants.

    scene = "beam"                    # a shipped scene name, or a .usda path relative to this file
    name = "beam_stiffness"           # optional: the output folder's default name (default: the file's stem)
    reference_check = true            # optional: one step of each run against the float64 reference

    [settings]                        # every run
    frames = 30

    [grid]                            # the product of these axes
    iterations = [5, 10, 20]
    tolerance = ["none", 1e-3]
    "/World/Materials/Beam.physics:youngsModulus" = [1e5, 1e6]

    [[runs]]                          # explicit variants, each crossed with the grid
    solver = "newton_vbd"
    [[runs]]
    solver = "newton.vbd"

    [perturb]                         # a seeded random change of the initial state
    seeds = [0, 1, 2]                 # an axis: one run per seed
    position = 1e-3                   # normal std. dev. of each free particle coordinate [m]
    velocity = 0.0                    # ... of each velocity component [m/s]

A setting is ``solver`` (a name of :func:`newton_vbd.solvers`), a scalar :class:`newton_vbd.VBDConfig`
field (``"none"`` for ``None``: ``tolerance``, ``chebyshev_rho``), a :class:`newton_vbd.config.SceneSettings`
field (``frames``, ``substeps``, ``particle_radius``, ``soft_contact_ke`` / ``_kd`` / ``_mu``),
``initial_velocity`` ([vx, vy, vz] m/s added to every free particle), or a USD attribute as its property
path ``"/Prim/Path.attribute"`` (set on the stage before the import; material μ/λ via Young's modulus
and Poisson's ratio, density, friction, a collider's pose...). The runs are
``[settings] ⊕ run ⊕ grid point ⊕ seed`` for each ``[[runs]]`` entry (one empty run if there are none),
each grid point (the product of the ``[grid]`` axes in file order) and each seed; a setting may come
from one of those places only.

:func:`load` rejects what cannot run, before anything runs, with ``FILE:LINE: what; fix``:
unknown tables, settings, prims or attributes, values of the wrong type (tried on the stage), and
settings that VBDConfig or SceneSettings reject.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..config import SceneSettings, VBDConfig
from .cli import UserError

TOP_LEVEL = ("scene", "name", "reference_check", "settings", "grid", "runs", "perturb")
PERTURB_KEYS = ("seeds", "position", "velocity")
RUN_SETTINGS = ("solver", "initial_velocity")
"""Settings that are neither VBDConfig nor SceneSettings fields."""
NONE = "none"
"""The TOML spelling of ``None`` (TOML has no null) for the VBDConfig fields that accept it."""
SEED = "seed"
"""The parameter (and results column) of a perturbation's seed."""


class SweepFileError(UserError, ValueError):
    """A sweep file that cannot run: ``FILE:LINE: what; fix``."""


# ---------------------------------------------------------------- where a key is


class KeyLines:
    """Line numbers of the keys of a TOML text (tomllib reports none for values).

    Tracks ``[table]`` / ``[[array]]`` headers; a key is found as ``key =``, ``"key" =`` or
    ``'key' =`` at the start of a line of its table (the ``index``-th of an array of tables).
    """

    _HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
    _KEY = re.compile(r"""^\s*("(?:[^"\\]|\\.)*"|'[^']*'|[A-Za-z0-9_.-]+)\s*=""")

    def __init__(self, text: str):
        self.keys: dict[tuple[str, int, str], int] = {}
        self.headers: dict[tuple[str, int], int] = {}
        table, index, counts = "", 0, {}
        for number, line in enumerate(text.splitlines(), start=1):
            header = self._HEADER.match(line)
            if header and not self._KEY.match(line):
                table = header.group(2).strip().strip("\"'")
                index = counts.get(table, 0)
                counts[table] = index + 1 if header.group(1) == "[[" else 0
                index = index if header.group(1) == "[[" else 0
                self.headers[(table, index)] = number
                continue
            key = self._KEY.match(line)
            if key:
                name = key.group(1)
                if name[:1] in "\"'":
                    name = name[1:-1]
                self.keys.setdefault((table, index, name), number)

    def line(self, table: str, key: str | None = None, index: int = 0) -> int | None:
        """The line of ``key`` in ``table`` (its header if the key is not found there; a
        top-level ``key`` may be a table of its own), else of the first ``key`` anywhere."""
        if key is not None and (table, index, key) in self.keys:
            return self.keys[(table, index, key)]
        if table == "" and key is not None and (key, index) in self.headers:
            return self.headers[(key, index)]
        if (table, index) in self.headers:
            return self.headers[(table, index)]
        if key is not None:
            for (_, _, name), number in self.keys.items():
                if name == key:
                    return number
        return None


# ---------------------------------------------------------------- the parsed sweep


@dataclass(frozen=True)
class Source:
    """Where a setting's value comes from: its table ("" top level), key and array index."""

    table: str
    key: str
    index: int = 0


@dataclass(frozen=True)
class Run:
    """One variant of a sweep: its parameters (setting → value, as in the file) and its key."""

    index: int
    params: dict
    key: str


@dataclass
class Sweep:
    path: Path
    name: str
    scene: Path
    scene_sha256: str
    reference_check: bool
    position: float
    velocity: float
    runs: list[Run]
    axes: list[str]
    """Parameters that vary between runs, in file order (the plots' x axes)."""
    sources: dict = field(default_factory=dict)


def versions() -> dict[str, str]:
    """Package versions a run's result depends on (part of its key and of its row)."""
    import newton
    import warp

    import newton_vbd

    return {"newton_vbd": newton_vbd.__version__, "newton": newton.__version__, "warp": warp.__version__}


def run_key(scene_sha256: str, params: dict, reference_check: bool, perturb: dict, package_versions: dict) -> str:
    """The first 16 hex digits of SHA-256 over the scene file's content, the run's settings and
    overrides, the perturbation and the package versions: equal keys, equal results."""
    payload = {
        "scene_sha256": scene_sha256,
        "params": params,
        "reference_check": reference_check,
        "perturb": perturb,
        "versions": package_versions,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


# ---------------------------------------------------------------- settings


def _setting_types() -> dict[str, tuple[type, bool, str]]:
    """Setting → (type, accepts None, owner) for every non-USD setting."""
    from .. import usd

    types = {name: (kind, optional, "VBDConfig") for name, (kind, optional) in usd.SOLVER_FIELDS.items()}
    types.update({name: (kind, False, "SceneSettings") for name, (kind, _) in usd.SCENE_FIELDS.items()})
    types["solver"] = (str, False, "run")
    types["initial_velocity"] = (list, False, "run")
    return types


def is_usd_attribute(name: str) -> bool:
    return name.startswith("/")


def _describe(value) -> str:
    return json.dumps(value) if isinstance(value, str) else repr(value)


class _Checker:
    def __init__(self, path: Path, text: str):
        self.path, self.lines = path, KeyLines(text)
        self.types = _setting_types()

    def fail(self, source: Source | None, what: str, fix: str):
        line = self.lines.line(source.table, source.key, source.index) if source else None
        where = f"{self.path}:{line}" if line else str(self.path)
        raise SweepFileError(f"{where}: {what}; {fix}")

    def setting_name(self, name: str, source: Source) -> None:
        if is_usd_attribute(name):
            return
        if name == SEED:
            self.fail(source, f"{name!r} is set by [perturb] seeds", "list the seeds there")
        if name not in self.types:
            close = difflib.get_close_matches(name, self.types, n=3)
            hint = f"did you mean {', '.join(close)}? " if close else ""
            self.fail(
                source,
                f"unknown setting {name!r}",
                f"{hint}a setting is solver, initial_velocity, a VBDConfig field, a SceneSettings field "
                f"({', '.join(sorted(n for n, t in self.types.items() if t[2] == 'SceneSettings'))}) "
                'or a USD attribute as "/Prim/Path.attribute"',
            )

    def value(self, name: str, value, source: Source):
        """``value`` of setting ``name`` converted to its type (ints to floats, "none" to None)."""
        import newton_vbd

        if is_usd_attribute(name):
            if isinstance(value, dict):
                self.fail(source, f"{name}: a table is not an attribute value", "give a number, string or list")
            return value
        kind, optional, owner = self.types[name]
        if name == "solver":
            solvers = sorted(newton_vbd.solvers())
            if value not in solvers:
                self.fail(source, f"unknown solver {_describe(value)}", f"use one of {', '.join(solvers)}")
            return value
        if name == "initial_velocity":
            if not (
                isinstance(value, list)
                and len(value) == 3
                and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)
            ):
                self.fail(source, f"initial_velocity = {value!r} is not a vector", "give [vx, vy, vz] in m/s")
            return [float(c) for c in value]
        if optional and value == NONE:
            return None
        expected = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}[kind]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, bool) != (kind is bool) or not isinstance(value, kind):
            none = f' or "{NONE}"' if optional else ""
            self.fail(source, f"{owner}.{name} = {_describe(value)} has the wrong type", f"give {expected}{none}")
        return value


# ---------------------------------------------------------------- loading


def load(file) -> Sweep:
    """Read and check the sweep ``file`` (a path, or the name of a shipped sweep); every run is checked
    against VBDConfig, SceneSettings and the scene's stage (its prims and attributes, each override
    value set on it) before returning.

    Raises:
        SweepFileError: naming the file, the line and the fix.
    """
    from . import run as runner

    path = Path(file)
    if not path.is_file():
        shipped = shipped_sweeps()
        if str(file) not in shipped:
            hint = f"; shipped sweeps: {', '.join(shipped)}" if shipped else ""
            raise SweepFileError(f"sweep file {path} not found{hint}")
        path = shipped[str(file)]
    text = path.read_text()
    check = _Checker(path, text)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise SweepFileError(f"{path}: not valid TOML: {error}; fix the syntax (https://toml.io)") from None

    for key in data:
        if key not in TOP_LEVEL:
            check.fail(Source("", key), f"unknown entry {key!r}", f"the entries are {', '.join(TOP_LEVEL)}")
    if "scene" not in data or not isinstance(data["scene"], str):
        check.fail(Source("", "scene"), "no scene", 'add scene = "NAME" (newton-vbd scenes) or a .usda path')
    scene = _resolve_scene(path, data["scene"], check)
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        check.fail(Source("", "name"), f"name = {name!r}", "use letters, digits, '_', '-' and '.'")
    reference_check = data.get("reference_check", True)
    if not isinstance(reference_check, bool):
        check.fail(Source("", "reference_check"), f"reference_check = {reference_check!r}", "give true or false")

    sources: dict[str, Source] = {}

    def table(key: str, value, index: int = 0) -> dict:
        if not isinstance(value, dict):
            where = Source("", key) if key == "runs" else Source(key, None, index)
            check.fail(where, f"{key} is not a table", f"write [{key}] (runs: [[runs]]) with key = value lines")
        out = {}
        for name, item in value.items():
            source = Source(key, name, index)
            check.setting_name(name, source)
            if name in sources and sources[name].table != key:
                first = check.lines.line(sources[name].table, name, sources[name].index)
                what = f"{name!r} is also set in [{sources[name].table}] (line {first})"
                check.fail(source, what, "set it in one place")
            sources.setdefault(name, source)
            out[name] = item
        return out

    settings = {n: check.value(n, v, sources[n]) for n, v in table("settings", data.get("settings", {})).items()}
    runs_data = data.get("runs", [])
    if not isinstance(runs_data, list):
        check.fail(Source("", "runs"), "runs is not a list of tables", "write each run as [[runs]]")
    explicit = []
    for i, entry in enumerate(runs_data):
        entry = table("runs", entry, i)
        explicit.append({n: check.value(n, v, Source("runs", n, i)) for n, v in entry.items()})
    grid = {}
    for axis, values in table("grid", data.get("grid", {})).items():
        if not isinstance(values, list) or not values:
            check.fail(sources[axis], f"grid axis {axis!r} is not a list", f"write {axis} = [value, ...]")
        grid[axis] = [check.value(axis, v, sources[axis]) for v in values]
    perturb = data.get("perturb", {})
    if not isinstance(perturb, dict):
        check.fail(Source("", "perturb"), "perturb is not a table", "write [perturb]")
    for key in perturb:
        if key not in PERTURB_KEYS:
            check.fail(Source("perturb", key), f"unknown [perturb] entry {key!r}", f"use {', '.join(PERTURB_KEYS)}")
    seeds = perturb.get("seeds", [0] if perturb else [])
    seeds_ok = isinstance(seeds, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    if not seeds_ok or (perturb and not seeds):
        check.fail(Source("perturb", "seeds"), f"seeds = {seeds!r}", "give a list of integers, e.g. seeds = [0, 1, 2]")
    spread = {}
    for key in ("position", "velocity"):
        value = perturb.get(key, 0.0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0.0:
            check.fail(Source("perturb", key), f"{key} = {value!r}", "give a standard deviation >= 0 (SI units)")
        spread[key] = float(value)

    package_versions = versions()
    content = scene.read_bytes()
    scene_sha256 = hashlib.sha256(content).hexdigest()
    stage = runner.open_stage(scene)
    runs, seen = [], set()
    axis_values = [grid[a] for a in grid]
    for run_settings in explicit or [{}]:
        for point in itertools.product(*axis_values):
            for seed in seeds or [None]:
                params = {**settings, **run_settings, **dict(zip(grid, point))}
                if seed is not None:
                    params[SEED] = seed
                perturbation = spread if seed is not None else {}
                key = run_key(scene_sha256, params, reference_check, perturbation, package_versions)
                if key in seen:
                    continue  # the same run twice (e.g. a repeated grid value): run it once
                seen.add(key)
                _check_run(check, stage, scene, params, sources)
                runs.append(Run(len(runs), params, key))
    varying = [a for a in [*sources, SEED] if len({json.dumps(r.params.get(a)) for r in runs}) > 1]
    return Sweep(
        path, name, scene, scene_sha256, reference_check, spread["position"], spread["velocity"], runs, varying, sources
    )


def shipped_sweeps() -> dict[str, Path]:
    """Name → path of the sweeps shipped with the scenes (``usd_scenes/sweeps/*.toml``)."""
    from . import run as runner

    return {p.stem: p for p in sorted((runner.scenes_dir() / "sweeps").glob("*.toml"))}


def _resolve_scene(path: Path, scene: str, check: _Checker) -> Path:
    from . import run as runner

    candidate = (path.parent / scene) if not Path(scene).is_absolute() else Path(scene)
    if scene.endswith((".usda", ".usd", ".usdc")) and candidate.is_file():
        return candidate.resolve()
    shipped = runner.shipped_scenes()
    if scene in shipped:
        return shipped[scene]
    check.fail(
        Source("", "scene"),
        f"scene {scene!r} not found",
        f"give a shipped scene ({', '.join(shipped)}) or a .usda path relative to {path.parent}",
    )


def _check_run(check: _Checker, stage, scene: Path, params: dict, sources: dict) -> None:
    """Reject a run that VBDConfig, SceneSettings, the solver or the stage would reject."""
    from pxr import Tf

    from . import run as runner

    solver = params.get("solver", "newton_vbd")
    config, settings = split(params)[0:2]
    if solver != "newton_vbd":
        other = sorted(set(config) - {"iterations"})
        if other:
            check.fail(
                sources[other[0]],
                f"{other[0]} is a setting of solver newton_vbd, not {solver}",
                "sweep Newton's solvers over iterations only",
            )
    for cls, values in ((VBDConfig, config), (SceneSettings, settings)):
        try:
            cls(**values)
        except (ValueError, TypeError) as error:
            culprit = next((n for n in values if n in str(error)), next(iter(values), None))
            check.fail(sources.get(culprit), f"{error}", f"change {culprit}")
    for name, value in params.items():
        if not is_usd_attribute(name):
            continue
        attribute = runner.attribute_at(stage, name)
        if attribute is None:
            check.fail(sources[name], f"{scene.name} has no attribute {name}", _attribute_hint(stage, name))
        if isinstance(value, bool) and attribute.GetTypeName().type.typeName not in ("bool",):
            check.fail(sources[name], f"{name} = {value!r}: a bool for a {attribute.GetTypeName()}", "give a number")
        try:
            attribute.Set(value)
        except Tf.ErrorException:
            check.fail(
                sources[name],
                f"{name} is a {attribute.GetTypeName()}, not {_describe(value)}",
                f"give a value of type {attribute.GetTypeName()}",
            )


def _attribute_hint(stage, name: str) -> str:
    from pxr import Sdf

    valid, _ = Sdf.Path.IsValidPathString(name)
    if not valid or not Sdf.Path(name).IsPropertyPath():
        return 'write a USD attribute as "/Prim/Path.attribute", e.g. "/World/Materials/Beam.physics:density"'
    path = Sdf.Path(name)
    prim = stage.GetPrimAtPath(path.GetPrimPath())
    if not prim:
        prims = [str(p.GetPath()) for p in stage.Traverse()]
        close = difflib.get_close_matches(str(path.GetPrimPath()), prims, n=3)
        return f"no prim {path.GetPrimPath()}" + (f"; did you mean {', '.join(close)}?" if close else "")
    names = [a.GetName() for a in prim.GetAttributes()]
    close = difflib.get_close_matches(path.name, names, n=3)
    return f"{prim.GetPath()} has " + (f"{', '.join(close)} (close matches)" if close else ", ".join(names[:12]))


def split(params: dict) -> tuple[dict, dict, dict, dict]:
    """(VBDConfig fields, SceneSettings fields, USD overrides, the rest) of a run's parameters."""
    from .. import usd

    config = {k: v for k, v in params.items() if k in usd.SOLVER_FIELDS}
    settings = {k: v for k, v in params.items() if k in usd.SCENE_FIELDS}
    overrides = {k: v for k, v in params.items() if is_usd_attribute(k)}
    rest = {k: v for k, v in params.items() if k not in config and k not in settings and k not in overrides}
    return config, settings, overrides, rest


def variant(sweep: Sweep, run: Run, scene: Path | None = None, device: str | None = None):
    """The :class:`newton_vbd.apps.run.Variant` of ``run`` (``scene``: where the file is on this machine)."""
    from . import run as runner

    config, settings, overrides, rest = split(run.params)
    perturbation = None
    if SEED in rest or "initial_velocity" in rest:
        perturbation = runner.Perturbation(
            seed=int(rest.get(SEED, 0)),
            position=sweep.position if SEED in rest else 0.0,
            velocity=sweep.velocity if SEED in rest else 0.0,
            initial_velocity=tuple(rest.get("initial_velocity", (0.0, 0.0, 0.0))),
        )
    return runner.Variant(
        scene or sweep.scene,
        solver=rest.get("solver", "newton_vbd"),
        config=config,
        settings=settings,
        usd=overrides,
        perturbation=perturbation,
        device=device,
        reference_check=sweep.reference_check,
    )
