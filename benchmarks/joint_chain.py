"""The hanging chain of issue 12, ours (penalty, augmented Lagrangian) against Newton's SolverVBD.

Five 0.1 kg links (0.1 m) on REVOLUTE joints under a 10 kg end body, 60 Hz, 10 iterations, 2 s,
hanging at rest (tilt 0) or released at a tilt. Prints the largest and the final anchor separation
of any joint. Run: ``python benchmarks/joint_chain.py [tilt_deg ...]``.
"""

import sys

import newton
import numpy as np

from newton_vbd.config import RigidConfig

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
from test_joints import hanging_chain, simulate_chain

from newton_vbd.rigid.system import RigidSystem


def main(tilts):
    for tilt in tilts:
        model = hanging_chain(tilt=np.radians(tilt))
        solvers = {
            "newton_vbd penalty": RigidSystem(model, RigidConfig(joint_augmented_lagrangian=False)),
            "newton_vbd augmented Lagrangian (default)": RigidSystem(model),
            "newton.solvers.SolverVBD": newton.solvers.SolverVBD(model, iterations=10),
        }
        for name, solver in solvers.items():
            worst, final = simulate_chain(model, solver)
            print(f"tilt {tilt:4.0f}°  {name:32s} max {worst * 1e3:8.3f} mm  final {final * 1e3:8.3f} mm", flush=True)


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or [0.0, 30.0])
