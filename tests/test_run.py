"""The ``newton-vbd run`` / ``newton-vbd scenes`` command line: outputs, interruption, bad input."""

import json
import textwrap
from pathlib import Path

import pytest
from pxr import Usd, UsdGeom

import newton_vbd
from newton_vbd.apps import cli, run

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _run(args, capsys):
    code = cli.main(args)
    out, err = capsys.readouterr()
    return code, out, err


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip())
    return path


def test_run_default_scene_writes_all_outputs(tmp_path, capsys):
    out_dir = tmp_path / "out"
    code, out, err = _run(["run", "--frames", "3", "--out", str(out_dir), "--no-progress"], capsys)
    assert code == 0, err
    stem = run.DEFAULT_SCENE
    files = {p.name for p in out_dir.iterdir()}
    assert files == {f"{stem}.usd", f"{stem}_last.png", f"{stem}_frames.png", f"{stem}_summary.json"}, files

    stage = Usd.Stage.Open(str(out_dir / f"{stem}.usd"))
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    sampled = [m for m in meshes if m.GetPointsAttr().GetNumTimeSamples() > 1]
    assert sampled, "the USD has no animated mesh"
    assert sampled[0].GetPointsAttr().GetNumTimeSamples() == 4  # the initial state + 3 frames
    assert stage.GetEndTimeCode() == 3

    for png in (f"{stem}_last.png", f"{stem}_frames.png"):
        data = (out_dir / png).read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 2000

    summary = json.loads((out_dir / f"{stem}_summary.json").read_text())
    assert summary["frames"] == 3 and summary["finite"] is True and summary["interrupted"] is False
    assert summary["time_per_step_s"] > 0.0 and summary["substeps"] >= 1
    assert summary["colors"]["count"] > 0 and sum(summary["colors"]["sizes"]) == summary["counts"]["particles"]
    lo, hi = summary["positions"]["min"], summary["positions"]["max"]
    assert len(lo) == 3 and all(a <= b for a, b in zip(lo, hi))
    assert summary["config"]["iterations"] == summary["iterations"]
    assert "wrote" in out
    assert not list(out_dir.glob(".*")), "temporary files were left behind"


def test_run_options_override_the_scene(tmp_path, capsys):
    code, _, err = _run(
        [
            "run",
            "heavy_chain",
            "--frames",
            "2",
            "--substeps",
            "2",
            "--iterations",
            "3",
            "--out",
            str(tmp_path),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "heavy_chain_summary.json").read_text())
    assert (summary["frames"], summary["substeps"], summary["iterations"]) == (2, 2, 3)
    assert summary["dt_s"] == pytest.approx(1.0 / 120.0)


def test_interrupted_run_keeps_the_frames_so_far(tmp_path, capsys, monkeypatch):
    step = newton_vbd.SolverVBD.step
    calls = {"n": 0}

    def interrupting_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return step(self, *args, **kwargs)

    monkeypatch.setattr(newton_vbd.SolverVBD, "step", interrupting_step)
    code, _, _ = _run(["run", "beam", "--frames", "10", "--out", str(tmp_path), "--no-progress"], capsys)
    assert code == 130
    summary = json.loads((tmp_path / "beam_summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames"] == 2
    assert (tmp_path / "beam_last.png").stat().st_size > 0
    stage = Usd.Stage.Open(str(tmp_path / "beam.usd"))
    assert stage.GetEndTimeCode() == 2


def test_scenes_lists_the_shipped_scenes(capsys):
    code, out, _ = _run(["scenes"], capsys)
    assert code == 0
    for name in run.shipped_scenes():
        assert name in out
    assert "[default]" in out


@pytest.mark.parametrize(
    "case",
    ["missing", "not_usd", "empty", "cable", "volume_on_mesh", "directory"],
)
def test_bad_input_is_one_line_and_nonzero(case, tmp_path, capsys):
    if case == "missing":
        scene = str(tmp_path / "nope.usda")
        expected = "not found"
    elif case == "not_usd":
        scene = str(_write(tmp_path, "bad.usda", "this is not usd\n"))
        expected = "as USD"
    elif case == "empty":
        scene = str(
            _write(
                tmp_path,
                "empty.usda",
                """
            #usda 1.0
            (
                upAxis = "Z"
            )
            def PhysicsScene "PhysicsScene"
            {
            }
            def Xform "World"
            {
            }
        """,
            )
        )
        expected = "nothing to simulate"
    elif case == "cable":
        scene = str(
            _write(
                tmp_path,
                "cable.usda",
                """
            #usda 1.0
            def Xform "Cable" (prepend apiSchemas = ["PhysicsDeformableBodyAPI"])
            {
                def BasisCurves "sim" (prepend apiSchemas = ["PhysicsCurvesDeformableSimAPI"])
                {
                    int[] curveVertexCounts = [2]
                    point3f[] points = [(0, 0, 1), (1, 0, 1)]
                }
            }
        """,
            )
        )
        expected = "PhysicsCurvesDeformableSimAPI"
    elif case == "volume_on_mesh":
        scene = str(
            _write(
                tmp_path,
                "wrong.usda",
                """
            #usda 1.0
            def Mesh "Body" (prepend apiSchemas = ["PhysicsVolumeDeformableSimAPI"])
            {
                point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
                int[] faceVertexCounts = [3]
                int[] faceVertexIndices = [0, 1, 2]
            }
        """,
            )
        )
        expected = "needs a TetMesh"
    else:
        scene = str(tmp_path)
        expected = "not a file"
    code, _, err = _run(["run", scene, "--frames", "1", "--out", str(tmp_path / "out"), "--no-progress"], capsys)
    assert code != 0
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert expected in lines[0] and "Traceback" not in err


def test_solver_error_is_one_line(tmp_path, capsys):
    """A ValueError from the solver (here: an invalid setting authored on the scene) is one line, exit 2."""
    path = tmp_path / "beam.usda"
    path.write_text(
        run.shipped_scenes()["beam"].read_text().replace("newton_vbd:iterations = 20", "newton_vbd:iterations = -1")
    )
    code, _, err = _run(["run", str(path), "--frames", "1", "--out", str(tmp_path / "out"), "--no-progress"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "newton_vbd:iterations" in lines[0]
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_shipped_scenes_come_from_the_checkout_where_newton_vbd_is_not_installed(monkeypatch):
    """Run from a source checkout on PYTHONPATH (not installed), ``newton_vbd.usd_scenes`` does not import:
    the scenes are the checkout's ``usd_scenes/`` folder, not a ModuleNotFoundError at the CLI's import."""

    def not_installed(package):
        raise ModuleNotFoundError(f"No module named {package!r}")

    monkeypatch.setattr(run.importlib.resources, "files", not_installed)
    folder = run._shipped_scenes()
    assert folder == Path(run.__file__).resolve().parents[2] / "usd_scenes"
    assert (folder / f"{run.DEFAULT_SCENE}.usda").is_file()
