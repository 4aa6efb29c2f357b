"""The speed–accuracy study: ``newton-vbd tradeoff`` end to end, and the measurements it rests on.

The float64 reference and the metrics' end points are tested in test_reference.py.
"""

import argparse
import math
import os

import numpy as np
import pytest

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import cli, scenes, tradeoff
from newton_vbd.apps.tradeoff import Study, Variant

LOSS_FLOOR = 1.0e-6  # float32 iterates: the converged relative loss on these beams is 1e-10–1e-7
DESCENT_SLACK = 1.0e-9  # relative rounding of G(x) − G(x*) in float64 at these magnitudes


def test_cli_writes_csv_with_all_solvers_and_png(tmp_path):
    out = tmp_path / "study"
    argv = [
        "tradeoff",
        "--scene",
        "stretch_release",
        "--iterations",
        "1,4",
        "--init",
        "adaptive",
        "--chebyshev",
        "off",
        "--converged-iterations",
        "64",
        "--min-time",
        "0.005",
        "--out",
        str(out),
        "--quiet",
    ]
    assert cli.main(argv) == 0
    rows = tradeoff.read_csv(str(out / "tradeoff_stretch_release.csv"))
    assert {r["solver"] for r in rows} == set(tradeoff.SOLVERS)
    assert len(rows) == 2 * len(tradeoff.SOLVERS)
    for row in rows:
        assert row["status"] == "ok", row
        assert row["ms_per_step"] > 0.0 and math.isfinite(row["error"]), row
    ours = [r for r in rows if r["solver"] == "newton_vbd"]
    assert all(r["energy"] == "reference" and 0.0 < r["relative_loss"] < 1.0 for r in ours)
    xpbd = [r for r in rows if r["solver"] == "newton.xpbd"]
    assert all(r["error_basis"].startswith("own converged") and "relative_loss" not in r for r in xpbd)
    with open(out / "tradeoff_stretch_release.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert "| newton.xpbd |" in (out / "tradeoff_stretch_release.md").read_text()
    assert not [name for name in os.listdir(out) if name.endswith(".tmp")]  # renamed into place


@pytest.mark.parametrize("stiffness", ["soft", "medium", "stiff"])
def test_relative_loss_falls_monotonically_with_iterations_on_beam(stiffness):
    """Without acceleration each extra sweep lowers G (paper Sec. 3.1): the relative loss of the
    step falls with the iteration count until float32 rounding of the iterate takes over."""
    study = Study(scenes.beam(stiffness=stiffness), "cpu", start_step=3)
    problem, result, x_star = study.reference(1)
    variant = Variant("newton_vbd", initialization="adaptive")
    losses = [reference.relative_loss(problem, study.simulate(variant, n)[0], study.q, x_star) for n in range(1, 31)]
    for n, (before, after) in enumerate(zip(losses, losses[1:]), start=1):
        if before > LOSS_FLOOR:
            assert after < before * (1.0 + DESCENT_SLACK), (stiffness, n, losses)
    assert losses[-1] < 0.1 * losses[0]


def test_multilevel_is_a_curve_of_its_own_and_beats_fine_sweeps_per_iteration(tmp_path):
    """``--multilevel off,on`` adds ours with ``VBDConfig.multilevel`` as another configuration; on the
    10× stiffer stretched beam (208 vertices) its error after 8 iterations is below the fine sweeps'
    after 8 (issue 30's table: 10 cycles to 1e-3, fine sweeps with Chebyshev 119)."""
    out = tmp_path / "ml"
    argv = ["tradeoff", "--scene", "stretched_beam_x10", "--solvers", "newton_vbd", "--iterations", "8"]
    argv += ["--init", "inertia", "--chebyshev", "off", "--multilevel", "off,on", "--min-time", "0.005"]
    argv += ["--no-plot", "--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    rows = tradeoff.read_csv(str(out / "tradeoff_stretched_beam_x10.csv"))
    by = {r["settings"]: r for r in rows}
    assert set(by) == {"init=inertia chebyshev=off substeps=1", "init=inertia chebyshev=off multilevel substeps=1"}
    fine, ml = by["init=inertia chebyshev=off substeps=1"], by["init=inertia chebyshev=off multilevel substeps=1"]
    assert fine["status"] == ml["status"] == "ok"
    assert ml["position_error"] < 0.1 * fine["position_error"], (ml["position_error"], fine["position_error"])
    with pytest.raises(argparse.ArgumentTypeError, match="off, on or off,on"):
        tradeoff._switch_list("maybe")


def test_trajectory_error_falls_with_iterations():
    """Trajectory mode: the position error after N steps against the float64 reference trajectory."""
    study = Study(scenes.stretch_release(), "cpu", trajectory=3, converged_iterations=64, min_time_s=0.005)
    few, many = (study.run(Variant("newton_vbd"), n) for n in (2, 64))
    assert few["mode"] == "trajectory 3 steps" and "relative_loss" not in few
    assert many["error"] < 1.0e-3 < few["error"] < 1.0


def test_time_to_tolerance_needs_every_larger_count_to_stay_below():
    rows = [
        {"solver": "s", "settings": "", "iterations": n, "ms_per_step": float(n), "error": e}
        for n, e in ((1, 0.5), (2, 0.005), (4, 0.02), (8, 0.004), (16, 0.0005))
    ]
    group = tradeoff.series(rows)[("s", "")]
    assert tradeoff.reaches(group, "error", 1e-2)["iterations"] == 8  # 2 hits it, 4 leaves it again
    assert tradeoff.reaches(group, "error", 1e-3)["iterations"] == 16
    assert tradeoff.reaches(group, "error", 1e-4) is None
    assert tradeoff.within_budget(group, 5.0)["iterations"] == 4


def test_replicated_scene_keeps_a_valid_coloring():
    scene = scenes.replicate(scenes.stretch_release(), 3)
    model = scene.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, coloring="model")  # raises on a conflict
    assert model.world_count == 3 and solver.coloring.num_colors >= 1
    q = scene.initial_state(model).particle_q.numpy().reshape(3, -1, 3)
    np.testing.assert_array_equal(q[0], q[2])  # every copy starts stretched
