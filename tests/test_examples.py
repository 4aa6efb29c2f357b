"""Every example runs a few frames in Newton's test mode (its test_final and the NaN checks)."""

import sys
from pathlib import Path

import newton.examples
import newton.viewer
import numpy as np
import pytest

from newton_vbd import examples

# Example → (frames, extra arguments): a few frames each, enough for its test_final to check
# the behaviour it demonstrates (the tear to grow past the notch, the gripper to lift the cube and
# hold it for 19 frames, over which its test_final checks the load the robot feels).
CASES = {
    "beam": (10, []),
    "bowl": (10, []),
    "fit_moduli": (3, ["--cells", "3", "--frames", "8", "--iterations", "100"]),
    "grasp_optimize": (2, ["--cells", "2", "--frames", "18", "--iterations", "50"]),
    "heavy_chain": (10, []),
    "identify_grasp": (3, ["--frames", "12", "--iterations", "100"]),
    "mass_ratio": (10, []),
    "pendulum": (60, []),
    "rigid_chain": (20, ["--substeps", "5"]),
    "robot_gripper": (80, ["--speed", "2", "--substeps", "5"]),
    "stress": (40, ["--cells", "4"]),
    "tearing_cloth": (40, ["--resolution", "8"]),
    "throw_ball": (3, ["--cells", "2", "--frames", "10", "--iterations", "100"]),
}
"""Gradient examples: frames are optimizer iterations; their test_final checks that 3 iterations
lower the loss and move the parameters toward the truth (fit_moduli: both moduli, from 5× too
soft; throw_ball: v toward the closed-form free-body throw; identify_grasp: E and μ from 2× and 0.5×,
measured on 12 frames, 3 of them lifting, 100 sweeps a step: to −4.6 % and −39 %); grasp_optimize's
that 2 iterations lower the loss and the peak squeeze, move the lift toward 5 cm and keep the cube's
contact slip under 2 mm (measured: 0.64 → 0.71 mm), and :func:`check_grasp_slip` the slip itself."""

PLOTS = {"fit_moduli", "grasp_optimize", "identify_grasp", "throw_ball"}
"""Examples that write a plot (given a path under the test's tmp_path)."""


def run_example(name: str, frames: int, extra: list[str]):
    example_class = examples.load(name)
    args = example_class.create_parser().parse_args(["--viewer", "null", "--num-frames", str(frames), "--test", *extra])
    example = example_class(newton.viewer.ViewerNull(num_frames=frames), args)
    newton.examples.run(example, args)
    return example


def test_every_example_is_registered_and_tested():
    files = {p.stem.removeprefix("example_") for p in Path(examples.__file__).parent.glob("example_*.py")}
    assert set(examples.EXAMPLES) == files
    assert set(CASES) == files


@pytest.mark.parametrize("name", sorted(CASES))
def test_example_runs_in_test_mode(name, capsys, tmp_path):
    frames, extra = CASES[name]
    plot = tmp_path / f"{name}.png"
    example = run_example(name, frames, extra + (["--plot", str(plot)] if name in PLOTS else []))
    out = capsys.readouterr().out
    if name == "tearing_cloth":
        assert example.tearing.boundary_edge_count() > example.initial_boundary
        assert "triangles torn" in out
    if name == "robot_gripper":
        lifted = example.cube_center() - example.rest_center
        assert lifted[2] > 0.05, f"the gripper did not lift the soft cube ({lifted})"
        assert example.held, "the run ended before the hold, so the robot's load was not checked"
        assert "load on the robot" in out
    if name == "grasp_optimize":
        check_grasp_slip(example)
    if name in PLOTS:
        assert plot.stat().st_size > 0, "the example wrote no plot"
        assert example.optimizer.iterations == frames, "the optimizer stopped early"


def check_grasp_slip(example):
    """grasp_optimize's slip (on its test-mode run): the loss's slip term, the float32 finger-frame points on
    the tape, is the float64 host measure's mean of |t(x_f(k) − x_f(k₀))|² / (0.25 mm)² over the steps and
    the contact pairs; and a grip too weak to hold the cube (11 mm closing target: the fingers rise past
    it, RESULTS) slips by far more than the optimized one (2-cell cube, 18 steps: 43 mm, one extra rollout)."""
    module = sys.modules[type(example).__module__]
    states = example.states
    local = module.finger_frame_positions(
        np.stack([s.particle_q.numpy() for s in states]),
        np.stack([s.body_q.numpy() for s in states]),
        module.scenes.GRIP_FINGERS,
    )
    first, n = example.first, len(states) - 1
    pairs = np.flatnonzero(first >= 0)
    assert pairs.size >= 4, f"the fingers touch {pairs.size} particles: no grasp"
    total = 0.0
    for p in pairs:
        d = local[first[p] + 1 :, p, 1:] - local[first[p], p, 1:]
        total += float((d * d).sum())
    expected = total / module.SLIP_SCALE**2 / (n * pairs.size)
    assert np.isclose(example.measures["slip term"], expected, rtol=1e-3), (example.measures, expected)
    held = example.measures["contact slip [m]"]
    weak = np.array([0.011, 0.011, 0.011, 0.0, 0.02, 0.045]) / module.KNOT_SCALE
    example.evaluate(weak)
    slipped = example.measures["contact slip [m]"]
    assert slipped > 0.02 and slipped > 20.0 * held, f"a weak grip slipped {slipped} m, the optimized one {held} m"
    assert example.measures["lift [m]"] < 0.005, "the weak grip lifted the cube"


def test_swapping_in_newtons_solvers():
    """The --solver swap: Newton's SolverVBD and SolverXPBD run a particle example too."""
    for solver in ("newton.vbd", "newton.xpbd"):
        example = run_example("heavy_chain", 5, ["--solver", solver])
        assert type(example.solver).__module__.startswith("newton")
