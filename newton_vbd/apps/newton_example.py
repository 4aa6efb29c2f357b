"""``newton-vbd newton-example``: run one of Newton's installed examples with newton_vbd's SolverVBD.

    newton-vbd newton-example --list                      the examples that construct a SolverVBD
    newton-vbd newton-example NAME [ARGS...]              python -m newton.examples NAME ARGS..., ours swapped in
    newton-vbd newton-example --solver newton NAME ...    the same with Newton's own SolverVBD
    newton-vbd newton-example --compare NAME ...          both, one after the other; ms/frame of each
    newton-vbd newton-example --in-place-of SolverSemiImplicit diffsim_cloth ...
                                                          ours in place of another of Newton's solvers

The example runs unchanged, in this process (as ``python -m newton.examples`` runs it, with
``runpy``): ``newton.solvers.SolverVBD``, the name every example reaches the solver by (as
``newton.solvers.SolverVBD(...)`` or ``from newton.solvers import SolverVBD``), is
newton_vbd's class until the example returns; ``--in-place-of NAME`` replaces
``newton.solvers.NAME`` instead (Newton's diffsim examples build ``SolverSemiImplicit``; ``--list``
then lists the examples that construct that one, and ``--solver newton`` runs Newton's NAME).
ms/frame is the mean wall time of the example's ``step()`` (one frame: its substeps, collision
detection included; a diffsim example's training iteration) after the first frame; the summary
also gives the whole run's wall time (construction, a graph capture and ``test_final`` included).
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
    parser.add_argument(
        "--in-place-of",
        default="SolverVBD",
        metavar="CLASS",
        help="the newton.solvers class ours replaces (default SolverVBD; SolverSemiImplicit for the diffsim examples)",
    )
    parser.add_argument("name", nargs="?", help="example name, as python -m newton.examples --list prints it")
    parser.add_argument("example_args", nargs=argparse.REMAINDER, help="arguments of the example (e.g. --viewer null)")


def main(args: argparse.Namespace, command: str) -> int:
    from .cli import UserError

    replaced = args.in_place_of
    import newton.solvers

    if not isinstance(getattr(newton.solvers, replaced, None), type):
        raise UserError(f"--in-place-of {replaced}: newton.solvers has no such solver class")
    if args.list:
        for name in examples_using_solver(replaced):
            print(name)
        return 0
    if args.name is None:
        raise UserError("name an example (newton-vbd newton-example --list shows them)")
    solvers = SOLVERS[::-1] if args.compare else (args.solver,)
    for solver in solvers:
        result = ExampleRun()
        try:
            run_example(args.name, args.example_args, solver, replaced, record=result)
        except BaseException:
            print(f"{args.name} [{solver}]: failed after {result.summary()}", flush=True)
            raise
        print(f"{args.name} [{solver}]: {result.summary()}")
        if not any(name.endswith((".SolverVBD", f".{replaced}")) for name in result.solvers()):
            print(f"  note: {args.name} held no {replaced}; it may need an option that selects it (see its --help)")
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


def constructs_solver_vbd(source: str, solver: str = "SolverVBD") -> bool:
    """True when ``source`` calls ``SolverVBD(...)`` or ``<anything>.SolverVBD(...)`` (or ``solver``'s)."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
            if name == solver:
                return True
    return False


def examples_using_solver(solver: str = "SolverVBD") -> list[str]:
    """Names of Newton's installed examples whose source constructs ``solver`` (a SolverVBD), sorted."""
    return sorted(
        name for name, module in examples().items() if constructs_solver_vbd(_source(module).read_text(), solver)
    )


# ---------------------------------------------------------------- running one


@dataclass
class ExampleRun:
    """What one run of an example left: the example object and its frame times [s]."""

    example: object = None
    frame_seconds: list[float] = field(default_factory=list)
    frame_cpu_seconds: list[float] = field(default_factory=list)
    """This process's CPU time of each frame (``time.process_time``): on a shared machine the wall
    time also counts the other processes' turns."""
    total_seconds: float = float("nan")
    """Wall time of the whole run: construction (a graph capture), the frames and ``test_final``."""

    def ms_per_frame(self) -> float:
        """Mean frame time after the first frame (which may compile kernels) [ms]; nan with < 2 frames."""
        timed = self.frame_seconds[1:]
        return 1e3 * sum(timed) / len(timed) if timed else float("nan")

    def cpu_ms_per_frame(self) -> float:
        """As :meth:`ms_per_frame`, in this process's CPU time [ms]."""
        timed = self.frame_cpu_seconds[1:]
        return 1e3 * sum(timed) / len(timed) if timed else float("nan")

    def solvers(self) -> list[str]:
        """``module.Class`` of each solver the example holds as an attribute (``self.solver`` …)."""
        from newton.solvers import SolverBase

        held = vars(self.example).values() if self.example is not None else ()
        return sorted(
            {f"{type(v).__module__.split('.')[0]}.{type(v).__name__}" for v in held if isinstance(v, SolverBase)}
        )

    def losses(self) -> list[float]:
        """The example's ``loss_history`` (Newton's diffsim examples keep one), or ``[]``."""
        return [float(v) for v in getattr(self.example, "loss_history", ())]

    def summary(self) -> str:
        solvers = ", ".join(self.solvers()) or "no solver attribute"
        losses = self.losses()
        trained = f", loss {losses[0]:.6g} -> {losses[-1]:.6g} ({len(losses)} iterations)" if losses else ""
        return (
            f"{len(self.frame_seconds)} frames, {self.ms_per_frame():.1f} ms/frame (after the first; "
            f"{self.cpu_ms_per_frame():.1f} ms of CPU), "
            f"{self.total_seconds:.1f} s in all{trained}; {solvers}"
        )


MATCHING_KEYWORDS = {"enable_tri_contact": False}
"""Keywords of another Newton solver whose value here says what ours does anyway: SolverSemiImplicit's
``enable_tri_contact=False`` (ours has triangle contact only with ``VBDConfig.self_contact``)."""


def in_place_of(replaced: str):
    """Our solver class as ``newton.solvers.<replaced>``: ``newton_vbd.SolverVBD`` for SolverVBD; for another
    solver a subclass that takes that solver's own keywords (``SolverSemiImplicit(model, enable_tri_contact=...)``)
    where their value asks for nothing ours does not do (the solver's default, or :data:`MATCHING_KEYWORDS`),
    and raises ``TypeError`` naming any other."""
    import inspect

    import newton.solvers

    import newton_vbd

    if replaced == "SolverVBD":
        return newton_vbd.SolverVBD
    signature = inspect.signature(getattr(newton.solvers, replaced).__init__)
    defaults = {name: p.default for name, p in signature.parameters.items() if p.default is not inspect.Parameter.empty}

    class SolverVBD(newton_vbd.SolverVBD):
        __doc__ = newton_vbd.SolverVBD.__doc__

        def __init__(self, model, *args, **kwargs):
            for name in [k for k in kwargs if k in defaults]:
                value = kwargs.pop(name)
                if value != defaults[name] and MATCHING_KEYWORDS.get(name, object()) != value:
                    raise TypeError(
                        f"{replaced}({name}={value!r}) asks for something newton_vbd.SolverVBD does not do; "
                        f"run the example with {replaced} (newton-vbd newton-example --solver newton)"
                    )
            super().__init__(model, *args, **kwargs)

    SolverVBD.__module__ = newton_vbd.SolverVBD.__module__
    return SolverVBD


@contextlib.contextmanager
def solver_vbd_is(solver_class, replaced: str = "SolverVBD"):
    """``newton.solvers.SolverVBD`` (or ``replaced``) is ``solver_class`` inside the block, Newton's again after it."""
    import newton.solvers

    original = getattr(newton.solvers, replaced)  # resolves the lazy attribute before it is replaced
    setattr(newton.solvers, replaced, solver_class)
    try:
        yield
    finally:
        setattr(newton.solvers, replaced, original)


@contextlib.contextmanager
def _timed_run(record: ExampleRun):
    """Wrap ``newton.examples.run`` so the example's ``step()`` calls are timed into ``record``."""
    import newton.examples

    original = newton.examples.run

    def run(example, args):
        record.example = example
        step = example.step

        def timed_step():
            start, cpu = time.perf_counter(), time.process_time()
            step()
            record.frame_seconds.append(time.perf_counter() - start)
            record.frame_cpu_seconds.append(time.process_time() - cpu)

        example.step = timed_step
        return original(example, args)

    newton.examples.run = run
    try:
        yield
    finally:
        newton.examples.run = original


def run_example(
    name: str,
    argv: list[str],
    solver: str = "newton_vbd",
    replaced: str = "SolverVBD",
    record: ExampleRun | None = None,
) -> ExampleRun:
    """Run Newton's example ``name`` with ``argv`` (its command-line arguments) and ``solver``'s SolverVBD
    (``"newton"``: Newton's own ``replaced``) in place of ``newton.solvers.<replaced>``; ``record`` (returned)
    holds what the run left, also when it raised."""
    import newton.solvers

    from .cli import UserError

    table = examples()
    if name not in table:
        raise UserError(f"no Newton example {name!r}; newton-vbd newton-example --list shows those that use SolverVBD")
    solver_class = in_place_of(replaced) if solver == "newton_vbd" else getattr(newton.solvers, replaced)
    record = ExampleRun() if record is None else record
    saved_argv = sys.argv
    sys.argv = [table[name], *argv]
    start = time.perf_counter()
    try:
        with solver_vbd_is(solver_class, replaced), _timed_run(record):
            runpy.run_module(table[name], run_name="__main__")
    finally:
        sys.argv = saved_argv
        record.total_seconds = time.perf_counter() - start
    return record
