"""``newton-vbd sweep``: run every variant of a sweep file as a Ray task, into one results table.

    newton-vbd sweep FILE [--out DIR] [--workers N] [--address ADDR] [--gpus-per-run F]
                          [--retries R] [--keep-outputs] [--no-progress]

FILE is a TOML sweep (:mod:`newton_vbd.apps.sweep_file`) or the name of a shipped one
(``usd_scenes/sweeps/``: ``soft_cube_tolerance``, ``beam_stiffness``); it is checked completely before
anything runs. Without ``--address`` (or ``$RAY_ADDRESS``) an embedded local Ray with ``--workers``
CPUs runs the variants on this machine; with one, the sweep joins that cluster as it is (every
node needs this package installed; the scene travels with each task). Each run is one task of
one CPU (and ``--gpus-per-run`` GPUs, then on ``cuda:0`` of what Ray assigns it, else on the CPU).

A cluster takes the token its head node was started with (Ray's token authentication, on by
default since Ray 2.61), found as Ray finds it: ``$RAY_AUTH_TOKEN``, else the file
``$RAY_AUTH_TOKEN_PATH`` names, else ``~/.ray/auth_token`` (``ray get-auth-token`` on the head node
prints it). A missing, unreadable or refused token is one line saying which, and exit status 2.
The embedded local Ray uses the same sources, and Ray writes a new ``~/.ray/auth_token`` when none
holds a token.

DIR (default ``out/sweep_<name>``) receives, each file written to a temporary name and renamed:

    results.parquet, results.csv   one row per run (:data:`METRICS`, :data:`BOOKKEEPING`), rewritten as runs finish
    plots/<metric>.png             each metric against every axis that varies
    runs/<key>/                    with --keep-outputs: the run's USD, PNGs and JSON, as ``newton-vbd run``

A run's key hashes the scene file's content, its settings and overrides, the perturbation and the
package versions (:func:`newton_vbd.apps.sweep_file.run_key`). Rows of status ``ok``,
``not_finite`` and ``error`` are finished: running the sweep again skips them (``lost`` rows run
again). A run that raises is an ``error`` row with the message; a worker process that dies is
retried ``--retries`` times by Ray, then recorded as ``lost``. Ctrl-C cancels the running tasks and
keeps every finished row.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import platform
import socket
import sys
import tempfile
import time
import traceback
from contextlib import contextmanager
from pathlib import Path

from .cli import UserError

METRICS = (
    "frames_done",
    "steps",
    "time_per_step_s",
    "sweeps_per_step",
    "substeps_per_step",
    "unconverged_steps",
    "kinetic_energy_j",
    "potential_energy_j",
    "elastic_energy_j",
    "max_penetration_m",
    "max_volume_change",
    "com_x_m",
    "com_y_m",
    "com_z_m",
    "finite",
    "reference_error_m",
    "reference_converged",
)
"""Measured columns (:mod:`newton_vbd.apps.measures`): ``frames_done`` the frames simulated (fewer
than ``frames`` when the state turned non-finite); ``time_per_step_s`` is the mean wall time of a
solver step without the first frame (kernel loading); ``sweeps_per_step`` and ``substeps_per_step``
are means over the run's steps (counted on the device with a tolerance)."""

BOOKKEEPING = ("status", "error", "duration_s", "host", "device", "versions", "config")
"""``status``: ok, not_finite, error or lost; ``duration_s``: the task's wall time (load, run,
measures); ``config``: the run's effective VBDConfig as JSON."""

LEADING = ("key", "sweep", "run", "scene")
FINISHED = ("ok", "not_finite", "error")
"""Statuses a re-run skips."""

PLOTTED = tuple(m for m in METRICS if m not in ("frames_done", "steps", "finite", "reference_converged"))

DEFAULT_RETRIES = 2
"""Ray task retries when a worker process dies (``max_retries``)."""


# ---------------------------------------------------------------- arguments


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("file", help="a sweep file (TOML) or a shipped sweep's name (usd_scenes/sweeps/)")
    parser.add_argument("--out", default=None, help="output directory (default: out/sweep_<name>)")
    parser.add_argument(
        "--workers", type=_positive_int, default=None, help="runs at once (local Ray: its CPUs; default: all cores)"
    )
    parser.add_argument(
        "--address",
        default=None,
        help="a Ray cluster to join, HEAD:PORT (default: $RAY_ADDRESS, else a local Ray); its token from "
        "$RAY_AUTH_TOKEN, $RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token (`ray get-auth-token` on the head node)",
    )
    parser.add_argument(
        "--gpus-per-run", type=_fraction, default=0.0, help="GPUs per run (fractions share one; default 0: CPU)"
    )
    parser.add_argument(
        "--retries", type=_count, default=DEFAULT_RETRIES, help=f"retries of a dead worker (default {DEFAULT_RETRIES})"
    )
    parser.add_argument("--keep-outputs", action="store_true", help="write each run's USD, PNGs and JSON to DIR/runs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _positive_int(text: str) -> int:
    from .run import _positive_int as parse

    return parse(text)


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"expected a number of GPUs >= 0, got {text!r}")
    return value


def main(args: argparse.Namespace, command: str) -> int:
    summary = run_sweep(
        args.file,
        out=args.out,
        workers=args.workers,
        address=args.address or os.environ.get("RAY_ADDRESS") or None,
        gpus_per_run=args.gpus_per_run,
        retries=args.retries,
        keep_outputs=args.keep_outputs,
        progress=not args.no_progress,
    )
    print(
        f"{summary['name']}: {summary['runs']} runs, {summary['skipped']} finished before, "
        f"{summary['ok']} ok, {summary['failed']} failed (error, lost or not finite); "
        f"wrote {summary['parquet']}, {summary['csv']}, {summary['plots']} plots in {summary['plots_dir']}"
    )
    return 0 if summary["failed"] == 0 else 1


# ---------------------------------------------------------------- one run (in a Ray worker)


def execute(task: dict) -> dict:
    """Run one variant and return its row; what the run raises becomes an ``error`` row."""
    import warp as wp

    from . import run as runner

    wp.config.quiet = True
    start = time.perf_counter()
    row = dict(task["row"])
    row.update(host=socket.gethostname(), device=task["variant"].device)
    workdir = None
    try:
        scene = Path(task["scene_path"])
        if not (scene.is_file() and hashlib.sha256(scene.read_bytes()).hexdigest() == task["scene_sha256"]):
            # Not on this node's file system (a cluster): the scene travelled with the task.
            workdir = tempfile.mkdtemp(prefix="newton_vbd_sweep_")
            scene = Path(workdir) / scene.name
            scene.write_bytes(task["scene_bytes"])
        variant = dataclasses.replace(task["variant"], scene=scene)
        out = Path(task["keep_outputs"]) / row["key"] if task["keep_outputs"] else None
        result = runner.run_variant(variant, out=out, stem=Path(task["scene_path"]).stem)
        row.update(_metrics(result.summary))
        row["status"] = "ok" if result.record.finite else "not_finite"
    except Exception as error:  # noqa: BLE001 - every failure of a run is its row
        frames = traceback.extract_tb(error.__traceback__)
        where = f" ({Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
        row.update(status="error", error=f"{type(error).__name__}: {_first_line(error)}{where}")
    finally:
        if workdir is not None:
            for child in Path(workdir).iterdir():
                child.unlink()
            os.rmdir(workdir)
    row["duration_s"] = time.perf_counter() - start
    return row


def _first_line(error: BaseException) -> str:
    lines = [line for line in str(error).strip().splitlines() if line.strip()]
    return lines[0].strip() if lines else ""


def _metrics(summary: dict) -> dict:
    work, measured = summary["work"], summary["measures"]
    com = measured.get("com_m") or [None, None, None]
    return {
        "frames_done": summary["frames"],
        "steps": work["steps"],
        "time_per_step_s": summary["time_per_step_s"],
        "sweeps_per_step": work["sweeps_per_step"],
        "substeps_per_step": work["substeps_per_step"],
        "unconverged_steps": work["unconverged_steps"],
        "kinetic_energy_j": measured["kinetic_energy_j"],
        "potential_energy_j": measured["potential_energy_j"],
        "elastic_energy_j": measured["elastic_energy_j"],
        "max_penetration_m": measured["max_penetration_m"],
        "max_volume_change": measured["max_volume_change"],
        "com_x_m": com[0],
        "com_y_m": com[1],
        "com_z_m": com[2],
        "finite": measured["finite"],
        "reference_error_m": measured.get("reference_error_m"),
        "reference_converged": measured.get("reference_converged"),
        "config": json.dumps(summary["config"], sort_keys=True) if summary.get("config") else None,
    }


# ---------------------------------------------------------------- the results table


class ResultsStore:
    """The rows of ``out/results.parquet`` by key; every :meth:`add` rewrites Parquet and CSV atomically."""

    def __init__(self, out: Path):
        self.parquet, self.csv = out / "results.parquet", out / "results.csv"
        self.rows: dict[str, dict] = {}
        if self.parquet.exists():
            import pyarrow.parquet as pq

            try:
                rows = pq.read_table(self.parquet).to_pylist()
            except Exception as error:  # noqa: BLE001 - any unreadable table
                raise UserError(f"cannot read {self.parquet} ({_first_line(error)}); move it away to start over")
            self.rows = {row["key"]: row for row in rows}

    def finished(self, key: str) -> bool:
        row = self.rows.get(key)
        return row is not None and row.get("status") in FINISHED

    def add(self, row: dict) -> None:
        self.rows[row["key"]] = row
        self.write()

    def columns(self) -> list[str]:
        seen = dict.fromkeys(LEADING)
        for row in self.rows.values():
            seen.update(dict.fromkeys(k for k in row if k not in METRICS and k not in BOOKKEEPING))
        return [*seen, *METRICS, *BOOKKEEPING]

    def write(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from .files import write_atomic

        columns = self.columns()
        rows = list(self.rows.values())
        arrays = {name: _arrow_column([row.get(name) for row in rows]) for name in columns}
        buffer = pa.BufferOutputStream()
        pq.write_table(pa.table(arrays), buffer)
        write_atomic(self.parquet, buffer.getvalue().to_pybytes())
        text = io.StringIO()
        writer = csv.writer(text)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_csv_value(row.get(name)) for name in columns])
        write_atomic(self.csv, text.getvalue())


def _arrow_column(values: list):
    """One typed column: bool, int64, float64 (ints mixed with floats), string; anything else as JSON."""
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, pa.bool_())
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, pa.int64())
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([v if v is None or isinstance(v, str) else json.dumps(v) for v in values], pa.string())


def _csv_value(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return value if isinstance(value, str) else json.dumps(value)


# ---------------------------------------------------------------- the sweep


@contextmanager
def ray_session(address: str | None, workers: int | None):
    """Ray for the sweep: a running one as it is, the cluster at ``address``, else a local one
    with ``workers`` CPUs (shut down afterwards)."""
    import ray
    from ray._raylet import AuthenticationTokenLoader

    if ray.is_initialized():
        yield ray
        return
    quiet = dict(logging_level=logging.WARNING, log_to_driver=False)
    # The token the environment names now: Ray keeps the first one it loaded for the process's life
    # (a notebook that sets RAY_AUTH_TOKEN after a refused sweep would send the refused one again).
    AuthenticationTokenLoader.instance().reset_cache()
    try:
        if address:
            with _stderr_dropped_on(ray.exceptions.AuthenticationError):
                ray.init(address=address, **quiet)
        else:
            # "local": a new instance even where `ray start` left one running (ray.init would join that).
            ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, **quiet)
    except ray.exceptions.AuthenticationError as error:
        raise UserError(token_trouble(address, error)) from None
    try:
        yield ray
    finally:
        ray.shutdown()


TOKEN_FIX = (
    "set RAY_AUTH_TOKEN to the head node's token (`ray get-auth-token` there) "
    "or RAY_AUTH_TOKEN_PATH to a file holding it"
)


def token_trouble(address: str | None, error: Exception) -> str:
    """The one line for Ray's ``AuthenticationError`` joining ``address`` (None: the local Ray): which
    token was wrong or missing, and what to set.

    Ray raises the one exception type for every case, so the case is read from this process's token
    sources (as Ray's ``AuthenticationTokenLoader`` reads them) and, for a token the cluster refused,
    from whether Ray's message says the cluster has token authentication disabled."""
    from ray._raylet import AuthenticationMode, AuthenticationTokenLoader, get_authentication_mode
    from ray.exceptions import AuthenticationError

    where = f"the cluster at {address}" if address else "the local Ray"
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    if get_authentication_mode() != AuthenticationMode.TOKEN:
        mode = os.environ.get("RAY_AUTH_MODE")
        return f"{where} requires a Ray token and this driver has RAY_AUTH_MODE={mode}: unset it and {TOKEN_FIX}"
    try:
        has_token = AuthenticationTokenLoader.instance().has_token(ignore_auth_mode=True)
    except AuthenticationError:  # RAY_AUTH_TOKEN_PATH names a file that is missing, unreadable or empty
        fix = (
            "write the head node's token there (`ray get-auth-token` on the head)"
            if address
            else "write a token there or unset it (a new local Ray then makes ~/.ray/auth_token)"
        )
        return f"cannot read a Ray token from RAY_AUTH_TOKEN_PATH={path} (a missing or empty file): {fix}"
    if not has_token:
        return (
            f"{where} requires a Ray token and this driver has none: {TOKEN_FIX} "
            "(or RAY_AUTH_MODE=disabled, if the cluster was started with it)"
        )
    if not address:  # a new local Ray makes a token where it finds none: this is none of the above
        return f"Ray: {_first_line(error)}"
    source = "RAY_AUTH_TOKEN" if os.environ.get("RAY_AUTH_TOKEN") else path or "~/.ray/auth_token"
    if "token authentication disabled" in str(error):
        return (
            f"{where} runs without token authentication and refused this driver's token (from {source}): "
            "set RAY_AUTH_MODE=disabled here too"
        )
    return f"{where} refused this driver's Ray token (from {source}): {TOKEN_FIX}"


@contextmanager
def _stderr_dropped_on(kind: type[BaseException]):
    """Hold what the block writes to file descriptor 2; write it back unless the block raises ``kind``.

    Ray's C++ GCS client logs a refused token on stderr before Python raises the error (gcs_client.cc,
    in a process whose Ray logging has not started yet), a line the user's one line would follow."""
    sys.stderr.flush()
    saved = os.dup(2)
    held = tempfile.TemporaryFile()
    os.dup2(held.fileno(), 2)
    keep = True
    try:
        yield
    except kind:
        keep = False
        raise
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        if keep:
            held.seek(0)
            data = held.read()
            while data:
                data = data[os.write(2, data) :]
        held.close()


def run_sweep(
    file,
    out=None,
    workers: int | None = None,
    address: str | None = None,
    gpus_per_run: float = 0.0,
    retries: int = DEFAULT_RETRIES,
    keep_outputs: bool = False,
    progress: bool = False,
    task=execute,
) -> dict:
    """Run the sweep ``file`` (see the module docstring); returns counts and the written paths.

    ``task``: the function a Ray task calls with each run's task dict (a test seam; default :func:`execute`).
    """
    from . import sweep_file

    sweep = sweep_file.load(file)  # everything checked before Ray starts
    out = Path(out or Path("out") / f"sweep_{sweep.name}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    store = ResultsStore(out)
    todo = [r for r in sweep.runs if not store.finished(r.key)]
    skipped = len(sweep.runs) - len(todo)
    counts = {"ok": 0, "failed": 0}
    if todo:
        scene_bytes = sweep.scene.read_bytes()
        device = "cuda:0" if gpus_per_run > 0 else "cpu"
        package_versions = "; ".join(
            f"{k} {v}" for k, v in {**sweep_file.versions(), "python": platform.python_version()}.items()
        )

        def task_of(run) -> dict:
            row = {"key": run.key, "sweep": sweep.name, "run": run.index, "scene": sweep.scene.name, **run.params}
            row["versions"] = package_versions
            return {
                "row": row,
                "variant": sweep_file.variant(sweep, run, device=device),
                "scene_path": str(sweep.scene),
                "scene_sha256": sweep.scene_sha256,
                "scene_bytes": scene_bytes,
                "keep_outputs": str(out / "runs") if keep_outputs else None,
            }

        with ray_session(address, workers) as ray:
            remote = ray.remote(task).options(num_cpus=1, num_gpus=gpus_per_run, max_retries=retries)
            _drive(ray, remote, [task_of(r) for r in todo], store, counts, workers if address else None, progress)
    from . import plots

    written = []
    if todo or not (out / "plots").is_dir():  # a sweep with nothing left to run has its plots already
        written = plots.sweep_plots(list(store.rows.values()), sweep.axes, PLOTTED, out / "plots", title=sweep.name)
    return {
        "name": sweep.name,
        "runs": len(sweep.runs),
        "skipped": skipped,
        **counts,
        "parquet": store.parquet,
        "csv": store.csv,
        "plots": len(written),
        "plots_dir": out / "plots",
        "out": out,
    }


def _drive(ray, remote, tasks: list[dict], store: ResultsStore, counts: dict, limit: int | None, progress: bool):
    """Submit ``tasks`` (at most ``limit`` at once), record each row as it finishes."""
    from tqdm import tqdm

    queue, pending = list(tasks), {}
    limit = limit or len(queue)
    bar = tqdm(total=len(queue), unit="run", disable=not progress, leave=False)

    def submit():
        while queue and len(pending) < limit:
            task = queue.pop(0)
            pending[remote.remote(task)] = task

    def record(task, ref):
        try:
            row = ray.get(ref)
        except ray.exceptions.RayTaskError as error:  # the task raised outside execute's own handling
            row = {**task["row"], "status": "error", "error": _first_line(error.cause or error)}
        except ray.exceptions.RayError as error:  # the worker died (retried by Ray), its node, memory, ...
            row = {**task["row"], "status": "lost", "error": f"{type(error).__name__}: {_first_line(error)}"}
        store.add(row)
        counts["ok" if row["status"] == "ok" else "failed"] += 1
        bar.update(1)
        bar.set_postfix(done=counts["ok"], failed=counts["failed"], left=len(queue) + len(pending))

    submit()
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in done:
                record(pending.pop(ref), ref)
            submit()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()
