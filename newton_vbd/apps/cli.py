"""The ``newton-vbd`` command line: one subcommand per module that owns the job.

    newton-vbd run [SCENE.usda] ...    simulate a USD scene headless (newton_vbd.apps.run)
    newton-vbd scenes                  list the shipped USD scenes
    newton-vbd tradeoff ...            speed–accuracy trade-off study (newton_vbd.apps.tradeoff)
    newton-vbd sweep FILE ...          a grid of scene and solver variants on Ray (newton_vbd.apps.sweep)
    newton-vbd newton-example NAME ... one of Newton's examples with our SolverVBD (newton_vbd.apps.newton_example)

Errors the user can fix (a missing file, a bad option) print one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "run": ("newton_vbd.apps.run", "simulate a USD scene headless and write its outputs"),
    "scenes": ("newton_vbd.apps.run", "list the shipped USD scenes"),
    "tradeoff": ("newton_vbd.apps.tradeoff", "measure accuracy against time for several solvers"),
    "sweep": ("newton_vbd.apps.sweep", "run a sweep file's grid of scene and solver variants on Ray"),
    "newton-example": ("newton_vbd.apps.newton_example", "run one of Newton's examples with newton_vbd's SolverVBD"),
}
"""Subcommand → (module, help). Each module provides ``add_arguments(parser, command)`` and
``main(args, command)`` returning an exit code."""


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="newton-vbd", description="Vertex Block Descent for Newton")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(p, name)
    return parser


def main(argv: list[str] | None = None) -> int:
    import warp as wp

    # No Warp banner or per-module compile lines on a command's output (as newton.examples --quiet).
    wp.config.quiet = True
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    module = importlib.import_module(SUBCOMMANDS[args.command][0])
    try:
        return int(module.main(args, args.command) or 0)
    except (UserError, FileNotFoundError, ValueError) as error:
        print(f"newton-vbd {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"newton-vbd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Run the package module, not this __main__ copy, so UserError is the class the
    # subcommands raise (python -m newton_vbd.apps.cli would otherwise print tracebacks).
    from newton_vbd.apps.cli import main as package_main

    sys.exit(package_main())
