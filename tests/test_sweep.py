"""``newton-vbd sweep``: a grid on Ray, resumed without re-running, failures as rows, a cluster by address.

The scene is the beam (``usd_scenes/beam.usda``, 99 particles, tets only) for 1 frame at its
authored settings but the iteration count, so the kernels are those ``tests/test_run.py``
compiles. One head node (``ray start --head``, 2 CPUs) serves the module: the first tests join
it by its address through the CLI (without its token, with a wrong one, then with the right one),
the tests that use ``local_ray`` join it from this process (one cluster start instead of two).
The tests that kill workers come last, in the order that keeps a worker which has imported Newton
alive for the next one (each fresh worker spends 6-13 s importing it on this project's 2-core machine).

The head node and this process take the module's own Ray token (``ray_token``), from a file in a
temporary directory: nothing here reads or writes the user's home directory, where Ray keeps its
default token (``~/.ray/auth_token``, which ``ray.init`` of a new local Ray would create).
"""

import faulthandler
import importlib
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import ray
from ray._common.utils import get_ray_address_file
from ray._raylet import AuthenticationTokenLoader

from newton_vbd.apps import cli, sweep, sweep_file

E = "/World/Materials/Beam.physics:youngsModulus"
FIXED = "/World/Beam/sim.newton_vbd:fixedPoints"
TEST_TIMEOUT_S = 300  # a hung Ray fails the test run (with a traceback) instead of hanging CI
RAY_START_TIMEOUT_S = 60  # `ray start --head` listening on its port
TOKEN_ERROR_S = 10.0  # a refused or missing token fails at once (measured: 0.1 s), not after the 20 tries
# 1 s apart with which Ray joins a GCS (ray_constants.NUM_REDIS_GET_RETRIES)
STOP_GRACE_S = 0.5  # after SIGTERM, then SIGKILL: what of the head node exits on SIGTERM does so within
# 0.1 s; `ray start --block`, its monitor and raylet never do (measured: alive 20 s on), so a longer wait is idle

# One pytest-xdist worker runs this module in file order (--dist loadgroup: conftest.GROUPED_MODULES;
# the mark alone no longer groups under pytest 9): its tests share one head node.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(TEST_TIMEOUT_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture(scope="module", autouse=True)
def ray_token(tmp_path_factory):
    """The module's Ray token, for its head node and for this process (the driver), in a file that
    RAY_AUTH_TOKEN_PATH names, so that Ray neither reads nor makes ``~/.ray/auth_token``; checks
    afterwards that the home directory got no ``.ray``. Yields the token."""
    home_ray = Path.home() / ".ray"
    had_home_ray = home_ray.exists()
    token = secrets.token_hex(32)  # as `ray get-auth-token --generate` makes one: 256 random bits
    path = tmp_path_factory.mktemp("ray_token") / "auth_token"
    path.write_text(token)
    path.chmod(0o600)
    with pytest.MonkeyPatch.context() as env:
        env.setenv("RAY_AUTH_MODE", "token")  # Ray's default, whatever the user's environment says
        env.setenv("RAY_AUTH_TOKEN_PATH", str(path))
        env.delenv("RAY_AUTH_TOKEN", raising=False)  # it would come before the file
        env.setenv("RAY_USAGE_STATS_ENABLED", "0")  # else Ray reads ~/.ray/config.json
        AuthenticationTokenLoader.instance().reset_cache()
        yield token
    AuthenticationTokenLoader.instance().reset_cache()
    assert had_home_ray or not home_ray.exists(), f"the sweep tests made {home_ray}"


@pytest.fixture(scope="module")
def head_node(ray_token):
    """A `ray start --head` cluster of 2 CPUs on a free port (its own process group), started with the
    module's token; yields the port."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--node-ip-address=127.0.0.1"]
        + [f"--port={port}", "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats", "--block"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,  # its own process group: stopped below by that group's id
    )
    try:
        _wait_for_port(port, RAY_START_TIMEOUT_S)
        yield port
    finally:
        _stop_group(head)
        _forget_cluster(port)


def _runtime_env() -> dict:
    """Ray's worker processes compile with the suite's Warp settings too (tests/compile_settings.py), so
    they load the kernels the suite compiles instead of compiling a -march=native set of their own."""
    tests_dir = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    return {"worker_process_setup_hook": "compile_settings.configure", "env_vars": {"PYTHONPATH": tests_dir}}


@pytest.fixture(scope="module")
def local_ray(head_node):
    """This process connected to the module's head node (as a sweep finds Ray already initialized)."""
    AuthenticationTokenLoader.instance().reset_cache()  # the module's token: the token tests left theirs
    ray.init(address=f"127.0.0.1:{head_node}", log_to_driver=False, logging_level="WARNING", runtime_env=_runtime_env())
    try:
        yield ray
    finally:
        ray.shutdown()


def _write(tmp_path, text, name="sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip())
    return path


GRID = f"""
    scene = "beam"

    [settings]
    frames = 1

    [grid]
    iterations = [4, 8]
    "{E}" = [1e5, 1e6]
"""


def _rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "results.parquet").to_pylist()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.5)
    raise TimeoutError(f"ray start --head did not listen on port {port} within {timeout} s")


TOKENS = {
    "missing": "requires a Ray token and this driver has none: set RAY_AUTH_TOKEN",
    "wrong": "refused this driver's Ray token (from RAY_AUTH_TOKEN): set RAY_AUTH_TOKEN",
    "unreadable": "cannot read a Ray token from RAY_AUTH_TOKEN_PATH=",
}
"""The driver's token → what its one line says."""


@pytest.mark.parametrize(
    ("token", "via"),
    [
        ("missing", "--address"),
        ("missing", "RAY_ADDRESS"),
        ("wrong", "--address"),
        ("wrong", "RAY_ADDRESS"),
        ("unreadable", "--address"),
    ],
)
def test_a_driver_without_the_clusters_token_gets_one_line(token, via, head_node, tmp_path, capfd, monkeypatch):
    """Before the first test that connects: in a process not yet connected to Ray, Ray's C++ client logs a
    refused token on stderr, a line the sweep holds back (later its logging goes to the session's files)."""
    address = f"127.0.0.1:{head_node}"
    home = tmp_path / "home"  # Ray's default token file would be read from here
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    if token == "missing":
        monkeypatch.delenv("RAY_AUTH_TOKEN_PATH")
    elif token == "wrong":
        monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    else:
        monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "no_token"))
    args = ["sweep", str(_write(tmp_path, GRID)), "--out", str(tmp_path / "out"), "--no-progress"]
    if via == "RAY_ADDRESS":
        monkeypatch.setenv("RAY_ADDRESS", address)
    else:
        args += ["--address", address]
    start = time.monotonic()
    assert cli.main(args) == 2
    assert time.monotonic() - start < TOKEN_ERROR_S
    out, err = capfd.readouterr()
    assert out == "" and err.count("\n") == 1, err
    assert err.startswith("newton-vbd sweep: error: ") and TOKENS[token] in err, err
    if token != "unreadable":
        assert f"the cluster at {address} " in err, err
    assert not ray.is_initialized() and not list(home.iterdir())
    assert not (tmp_path / "out" / "results.parquet").exists()


def test_sweep_through_the_address_of_a_head_node(head_node, tmp_path, capsys, monkeypatch):
    """The first test that connects: it joins the head node before this process connects to it (``local_ray``)."""
    assert not ray.is_initialized()
    # The CLI's ray.init takes the suite's runtime env the way `ray job submit` hands one to a driver.
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps({"runtime_env": _runtime_env()}))
    file = _write(tmp_path, GRID.replace("[4, 8]", "[4]").replace("[1e5, 1e6]", "[1e6]"))
    args = ["sweep", str(file), "--out", str(tmp_path / "out"), "--address", f"127.0.0.1:{head_node}", "--no-progress"]
    assert cli.main(args) == 0, capsys.readouterr().err
    assert "1 runs, 0 finished before, 1 ok" in capsys.readouterr().out
    assert not ray.is_initialized()  # the sweep disconnected
    (row,) = _rows(tmp_path / "out")
    assert row["status"] == "ok" and row[E] == 1e6 and math.isfinite(row["time_per_step_s"])


def _stop_group(process: subprocess.Popen) -> None:
    """SIGTERM the head node's process group (only what this test started), SIGKILL what is left."""
    group = os.getpgid(process.pid)
    os.killpg(group, signal.SIGTERM)
    try:
        process.wait(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(group, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()


def _forget_cluster(port: int) -> None:
    """Remove Ray's note of the latest `ray start` cluster if it is this test's (stopped) one."""
    note = Path(get_ray_address_file(None))  # in Ray's temp dir: $RAY_TMPDIR, else $TMPDIR, else /tmp
    if note.is_file() and note.read_text().strip().endswith(f":{port}"):
        note.unlink()


def test_grid_runs_each_variant_once(local_ray, tmp_path):
    file, out = _write(tmp_path, GRID), tmp_path / "out"
    summary = sweep.run_sweep(file, out=out, workers=2)
    assert (summary["runs"], summary["skipped"], summary["ok"], summary["failed"]) == (4, 0, 4, 0)

    rows = _rows(out)
    assert sorted((r["iterations"], r[E]) for r in rows) == [(4, 1e5), (4, 1e6), (8, 1e5), (8, 1e6)]
    for r in rows:
        assert r["status"] == "ok" and r["error"] is None and r["finite"] is True
        assert r["frames_done"] == 1 and r["sweeps_per_step"] == r["iterations"] and r["substeps_per_step"] == 1
        assert r["time_per_step_s"] > 0 and r["duration_s"] > 0 and r["device"] == "cpu"
        assert r["max_volume_change"] > 0 and r["max_penetration_m"] is None  # tets, no colliders
        assert r["reference_converged"] is True and 0 <= r["reference_error_m"] < 1e-2
        assert "newton_vbd 0.1.0" in r["versions"]
    # The override reached the model: the same iterations at another modulus give another motion.
    by = {(r["iterations"], r[E]): r for r in rows}
    for n in (4, 8):
        assert by[(n, 1e5)]["elastic_energy_j"] != by[(n, 1e6)]["elastic_energy_j"]
        assert by[(n, 1e5)]["com_z_m"] != by[(n, 1e6)]["com_z_m"]
    assert len((out / "results.csv").read_text().strip().splitlines()) == 1 + 4
    assert (out / "plots" / "elastic_energy_j.png").stat().st_size > 0
    assert not list(out.glob(".*")), "temporary files left behind"

    again = sweep.run_sweep(file, out=out, workers=2, task=_must_not_run)
    assert (again["skipped"], again["ok"], again["failed"]) == (4, 0, 0)
    assert sorted(r["key"] for r in _rows(out)) == sorted(r["key"] for r in rows)


def _must_not_run(task):
    raise AssertionError(f"run {task['row']['key']} ran again")


def test_a_run_that_raises_is_an_error_row(local_ray, tmp_path):
    file = _write(
        tmp_path,
        f"""
        scene = "beam"
        reference_check = false
        [settings]
        frames = 1
        [grid]
        "{FIXED}" = [[0, 11, 22, 33, 44, 55, 66, 77, 88], [0, 999]]
        """,
    )
    summary = sweep.run_sweep(file, out=tmp_path / "out", workers=2, keep_outputs=True)
    assert (summary["ok"], summary["failed"]) == (1, 1)
    rows = {r["status"]: r for r in _rows(tmp_path / "out")}
    assert set(rows) == {"ok", "error"}
    assert "999 is outside" in rows["error"]["error"] and rows["error"]["time_per_step_s"] is None
    assert rows["ok"]["finite"] is True
    kept = {p.name for p in (tmp_path / "out" / "runs" / rows["ok"]["key"]).iterdir()}
    assert kept == {"beam.usd", "beam_last.png", "beam_frames.png", "beam_summary.json"}


def test_ctrl_c_keeps_the_finished_rows(local_ray, tmp_path, monkeypatch):
    """Before the dead-worker test: both workers have imported Newton in the tests above, so the run
    with 4 iterations and the re-run after the cancel take one of them."""

    def slow_three(task):
        """The run with 3 iterations outlasts the test (until it is cancelled)."""
        if task["row"].get("iterations") == 3:
            time.sleep(TEST_TIMEOUT_S)
        return importlib.import_module("newton_vbd.apps.sweep").execute(task)

    add = sweep.ResultsStore.add

    def add_then_interrupt(self, row):
        add(self, row)
        raise KeyboardInterrupt  # as if Ctrl-C came right after the first row was written

    file = _write(tmp_path, GRID.replace(f'"{E}" = [1e5, 1e6]', "").replace("[4, 8]", "[3, 4]"))
    monkeypatch.setattr(sweep.ResultsStore, "add", add_then_interrupt)
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(file, out=tmp_path / "out", workers=2, task=slow_three)
    assert time.monotonic() - start < TEST_TIMEOUT_S / 2  # the sleeping run was cancelled, not waited for
    (row,) = _rows(tmp_path / "out")
    assert row["iterations"] == 4 and row["status"] == "ok"

    monkeypatch.setattr(sweep.ResultsStore, "add", add)
    again = sweep.run_sweep(file, out=tmp_path / "out", workers=2)
    assert (again["skipped"], again["ok"]) == (1, 1)


def test_a_dead_worker_is_retried_then_lost(local_ray, tmp_path, monkeypatch):
    """Last of the Ray tests: the run with 4 iterations is submitted first, to a worker that has imported
    Newton already, and the crashing run with 3 dies in fresh ones (each of which imports Newton first, to
    unpickle the task's run.Variant: 4-12 s on this project's 2-core machine)."""
    attempts = str(tmp_path / "attempts.txt")

    def crash_on_three(task):
        """Exit the worker process abruptly in the run with 3 iterations, after noting the attempt."""
        if task["row"].get("iterations") == 3:
            with open(attempts, "a") as f:
                f.write("attempt\n")
            os._exit(1)
        return importlib.import_module("newton_vbd.apps.sweep").execute(task)

    file = _write(
        tmp_path,
        """
        scene = "beam"
        reference_check = false
        [settings]
        frames = 1
        [grid]
        iterations = [4, 3]
        """,
    )
    summary = sweep.run_sweep(file, out=tmp_path / "out", workers=2, retries=1, task=crash_on_three)
    assert (summary["ok"], summary["failed"]) == (1, 1)
    rows = {r["iterations"]: r for r in _rows(tmp_path / "out")}
    assert rows[4]["status"] == "ok"
    assert rows[3]["status"] == "lost" and "WorkerCrashedError" in rows[3]["error"]
    assert Path(attempts).read_text().count("attempt") == 2  # the first try and one retry

    # A lost run is not finished: the next sweep submits it again, and only it (to no worker: a third
    # crash would start another fresh one to die the way the two above did).
    submitted = []

    def drive(ray, remote, tasks, store, counts, limit, progress):
        submitted.extend(task["row"]["iterations"] for task in tasks)

    monkeypatch.setattr(sweep, "_drive", drive)
    again = sweep.run_sweep(file, out=tmp_path / "out", workers=2, retries=0, task=crash_on_three)
    assert again["skipped"] == 1 and submitted == [3]


def test_shipped_sweeps_are_valid():
    shipped = sweep_file.shipped_sweeps()
    assert {"soft_cube_tolerance", "beam_stiffness"} <= set(shipped)
    for name in shipped:
        loaded = sweep_file.load(name)
        assert len(loaded.runs) == 8 and len(loaded.axes) >= 2, name
        assert len({r.key for r in loaded.runs}) == len(loaded.runs)


KE_RTOL = 1e-6  # float32 masses and velocities summed in float64
VOLUME_ATOL = 1e-5  # det F of float32 positions and rest matrices


def test_measures_and_perturbation_against_closed_forms():
    """The final-state measures on states whose values are known, and the seeded perturbation."""
    import numpy as np

    import newton_vbd
    from newton_vbd.apps import measures, run

    beam = run.load_scene(run.resolve_scene("beam"), newton_vbd.SolverVBD).model
    free = measures._free_particles(beam)
    mass, x0 = beam.particle_mass.numpy().astype(np.float64), beam.particle_q.numpy().astype(np.float64)
    at_rest = measures.final_measures(beam, beam.state())
    assert at_rest["kinetic_energy_j"] == 0.0 and abs(at_rest["elastic_energy_j"]) < 1e-9  # rest shape
    assert at_rest["potential_energy_j"] == pytest.approx(9.81 * np.sum(mass[free] * x0[free, 2]), rel=KE_RTOL)
    assert at_rest["max_volume_change"] < VOLUME_ATOL
    assert at_rest["com_m"] == pytest.approx(list((mass[:, None] * x0).sum(0) / mass.sum()), rel=1e-6)

    run.Perturbation(seed=7, position=1e-3, initial_velocity=(0.0, 0.0, 2.0)).apply(beam)
    x, v = beam.particle_q.numpy(), beam.particle_qd.numpy()
    moved = measures.final_measures(beam, beam.state())
    assert moved["kinetic_energy_j"] == pytest.approx(0.5 * 4.0 * mass[free].sum(), rel=KE_RTOL)
    assert moved["elastic_energy_j"] > 0.0 and moved["max_volume_change"] > VOLUME_ATOL
    assert np.array_equal(x[~free], x0[~free]) and np.all(v[~free] == 0.0)  # fixed points stay
    offsets = (x - x0)[free]
    assert 0.8e-3 < offsets.std() < 1.2e-3  # 270 normal samples (90 free points) of σ = 1 mm
    again = run.load_scene(run.resolve_scene("beam"), newton_vbd.SolverVBD).model
    run.Perturbation(seed=7, position=1e-3, initial_velocity=(0.0, 0.0, 2.0)).apply(again)
    assert np.array_equal(again.particle_q.numpy(), x)  # the same seed, the same state

    # Scaled by 1.1 about the origin: every tet's volume is 1.1³ its rest volume.
    scaled = beam.state()
    scaled.particle_q.assign((1.1 * x0).astype(np.float32))
    assert measures.final_measures(beam, scaled)["max_volume_change"] == pytest.approx(1.1**3 - 1, abs=VOLUME_ATOL)
    # Authored stretched 1.5x along x and 1/√1.5 across: strained, at its rest volume.
    block = run.load_scene(run.resolve_scene("stretch_release"), newton_vbd.SolverVBD).model
    stretched = measures.final_measures(block, block.state())
    assert stretched["max_volume_change"] < VOLUME_ATOL and stretched["elastic_energy_j"] > 0.0


BAD = {
    "unknown field": ("[grid]\niteration = [1, 2]\n", ":3: unknown setting 'iteration'; did you mean iterations"),
    "wrong type": ("[settings]\niterations = 2.5\n", ":3: VBDConfig.iterations = 2.5 has the wrong type; give an"),
    "invalid value": ("[grid]\ntolerance = [1e-3, -1.0]\n", ":3: VBDConfig.tolerance"),
    "unknown attribute": (f'[grid]\n"{E[:-7]}" = [1e5]\n', "has no attribute /World/Materials/Beam.physics:youngs"),
    "unknown prim": (
        '[grid]\n"/World/Beem.physics:density" = [1.0]\n',
        "no prim /World/Beem; did you mean /World/Beam",
    ),
    "attribute type": (f'[grid]\n"{E}" = ["stiff"]\n', f':3: {E} is a float, not "stiff"'),
    "solver field": ('[settings]\nsolver = "newton.xpbd"\ntolerance = 1e-3\n', ":4: tolerance is a setting of"),
    "two places": ("[settings]\niterations = 2\n[grid]\niterations = [1, 2]\n", ":5: 'iterations' is also set in"),
    "unknown table": ("[grids]\niterations = [1]\n", ":2: unknown entry 'grids'"),
}
"""Case → (sweep file after its first line ``scene = "beam"``, what the error says)."""


@pytest.mark.parametrize("case", BAD)
def test_bad_sweep_files_are_rejected_before_ray_starts(case, tmp_path, monkeypatch, capsys):
    body, message = BAD[case]

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray was started for a bad sweep file")

    monkeypatch.setattr(sweep, "ray_session", no_ray)
    file = tmp_path / "bad.toml"
    file.write_text('scene = "beam"\n' + body)
    with pytest.raises(sweep_file.SweepFileError) as error:
        sweep.run_sweep(file, out=tmp_path / "out")
    assert str(error.value).startswith(str(file)) and message in str(error.value), str(error.value)
    assert cli.main(["sweep", str(file), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
