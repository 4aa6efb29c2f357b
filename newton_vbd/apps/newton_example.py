"""``newton-vbd newton-example``: run one of Newton's installed examples with newton_vbd's SolverVBD.

    newton-vbd newton-example --list                      the examples that construct a SolverVBD
    newton-vbd newton-example NAME [ARGS...]              python -m newton.examples NAME ARGS..., ours swapped in
    newton-vbd newton-example --solver newton NAME ...    the same with Newton's own SolverVBD
    newton-vbd newton-example --compare NAME ...          both, one after the other; ms/frame of each

The example runs unchanged, in this process (as ``python -m newton.examples`` runs it, with
``runpy``): ``newton.solvers.SolverVBD``, the name every example reaches the solver by (as
``newton.solvers.SolverVBD(...)`` or ``from newton.solvers import SolverVBD``), is
newton_vbd's class until the example returns. ms/frame is the mean wall time of the example's
``step()`` (one frame: its substeps, collision detection included) after the first frame.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import runpy
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

SOLVERS = ("newton_vbd", "newton")


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--list", action="store_true", help="list Newton's examples that construct a SolverVBD")
    parser.add_argument("--solver", choices=SOLVERS, default="newton_vbd", help="whose SolverVBD (default: newton_vbd)")
    parser.add_argument("--compare", action="store_true", help="run with Newton's SolverVBD, then ours; print ms/frame")
    parser.add_argument("name", nargs="?", help="example name, as python -m newton.examples --list prints it")
    parser.add_argument("example_args", nargs=argparse.REMAINDER, help="arguments of the example (e.g. --viewer null)")


def main(args: argparse.Namespace, command: str) -> int:
    from .cli import UserError

    if args.list:
        for name in examples_using_solver():
            print(name)
        return 0
    if args.name is None:
        raise UserError("name an example (newton-vbd newton-example --list shows them)")
    solvers = SOLVERS[::-1] if args.compare else (args.solver,)
    for solver in solvers:
        result = run_example(args.name, args.example_args, solver)
        print(f"{args.name} [{solver}]: {result.summary()}")
        if not any(name.endswith(".SolverVBD") for name in result.solvers()):
            print(f"  note: {args.name} held no SolverVBD; it may need an option that selects it (see its --help)")
    return 0


# ---------------------------------------------------------------- finding examples


def examples() -> dict[str, str]:
    """Name → module of every installed Newton example (``python -m newton.examples --list``)."""
    import newton.examples

    return newton.examples.get_examples()


def _source(module: str) -> Path:
    import newton.examples

    relative = module.removeprefix("newton.examples.").split(".")
    return Path(newton.examples.get_source_directory()).joinpath(*relative).with_suffix(".py")


def constructs_solver_vbd(source: str) -> bool:
    """True when ``source`` calls ``SolverVBD(...)`` or ``<anything>.SolverVBD(...)``."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
            if name == "SolverVBD":
                return True
    return False


def examples_using_solver() -> list[str]:
    """Names of Newton's installed examples whose source constructs a SolverVBD, sorted."""
    return sorted(name for name, module in examples().items() if constructs_solver_vbd(_source(module).read_text()))


# ---------------------------------------------------------------- running one


@dataclass
class ExampleRun:
    """What one run of an example left: the example object and its frame times [s]."""

    example: object = None
    frame_seconds: list[float] = field(default_factory=list)

    def ms_per_frame(self) -> float:
        """Mean frame time after the first frame (which may compile kernels) [ms]; nan with < 2 frames."""
        timed = self.frame_seconds[1:]
        return 1e3 * sum(timed) / len(timed) if timed else float("nan")

    def solvers(self) -> list[str]:
        """``module.Class`` of each solver the example holds as an attribute (``self.solver`` …)."""
        from newton.solvers import SolverBase

        held = vars(self.example).values() if self.example is not None else ()
        return sorted(
            {f"{type(v).__module__.split('.')[0]}.{type(v).__name__}" for v in held if isinstance(v, SolverBase)}
        )

    def summary(self) -> str:
        solvers = ", ".join(self.solvers()) or "no solver attribute"
        return f"{len(self.frame_seconds)} frames, {self.ms_per_frame():.1f} ms/frame (after the first); {solvers}"


@contextlib.contextmanager
def solver_vbd_is(solver_class):
    """``newton.solvers.SolverVBD`` is ``solver_class`` inside the block, Newton's again after it."""
    import newton.solvers

    original = newton.solvers.SolverVBD  # resolves the lazy attribute before it is replaced
    newton.solvers.SolverVBD = solver_class
    try:
        yield
    finally:
        newton.solvers.SolverVBD = original


@contextlib.contextmanager
def _timed_run(record: ExampleRun):
    """Wrap ``newton.examples.run`` so the example's ``step()`` calls are timed into ``record``."""
    import newton.examples

    original = newton.examples.run

    def run(example, args):
        record.example = example
        step = example.step

        def timed_step():
            start = time.perf_counter()
            step()
            record.frame_seconds.append(time.perf_counter() - start)

        example.step = timed_step
        return original(example, args)

    newton.examples.run = run
    try:
        yield
    finally:
        newton.examples.run = original


def run_example(name: str, argv: list[str], solver: str = "newton_vbd") -> ExampleRun:
    """Run Newton's example ``name`` with ``argv`` (its command-line arguments) and ``solver``'s SolverVBD."""
    import newton.solvers

    import newton_vbd

    from .cli import UserError

    table = examples()
    if name not in table:
        raise UserError(f"no Newton example {name!r}; newton-vbd newton-example --list shows those that use SolverVBD")
    solver_class = newton_vbd.SolverVBD if solver == "newton_vbd" else newton.solvers.SolverVBD
    record = ExampleRun()
    saved_argv = sys.argv
    sys.argv = [table[name], *argv]
    try:
        with solver_vbd_is(solver_class), _timed_run(record):
            runpy.run_module(table[name], run_name="__main__")
    finally:
        sys.argv = saved_argv
    return record
