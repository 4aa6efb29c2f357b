"""Runnable examples in Newton's example style, one scene per file.

    python -m newton_vbd.examples                       # list them
    python -m newton_vbd.examples NAME --viewer null --num-frames 100 [--solver newton.vbd]

Each module defines ``Example(viewer, args)`` with ``step``, ``render`` and ``test_final``
and ``Example.create_parser()``; :func:`main` runs one with Newton's example harness.
"""

import importlib
import sys

EXAMPLES = {
    "beam": "example_beam",
    "bowl": "example_bowl",
    "fit_moduli": "example_fit_moduli",
    "grasp_optimize": "example_grasp_optimize",
    "heavy_chain": "example_heavy_chain",
    "identify_grasp": "example_identify_grasp",
    "mass_ratio": "example_mass_ratio",
    "pendulum": "example_pendulum",
    "rigid_chain": "example_rigid_chain",
    "robot_gripper": "example_robot_gripper",
    "stress": "example_stress",
    "tearing_cloth": "example_tearing_cloth",
    "throw_ball": "example_throw_ball",
}
"""Example name → module in this package."""


def load(name: str):
    """The ``Example`` class of example ``name``."""
    if name not in EXAMPLES:
        raise SystemExit(f"unknown example {name!r}; available: {', '.join(sorted(EXAMPLES))}")
    return importlib.import_module(f"{__name__}.{EXAMPLES[name]}").Example


def main(argv: list[str] | None = None) -> None:
    import newton.examples

    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        print("examples:", ", ".join(sorted(EXAMPLES)))
        print("run one: python -m newton_vbd.examples NAME --viewer null --num-frames 100")
        return
    name, rest = argv[0], argv[1:]
    example_class = load(name)
    parser = example_class.create_parser()
    sys.argv = [f"newton_vbd.examples {name}", *rest]
    viewer, args = newton.examples.init(parser)
    newton.examples.run(example_class(viewer, args), args)
