"""Shared test setup: Warp on the CPU (CI has no GPU), quiet, with the suite's compile settings;
the ``--dist loadgroup`` scheduler of the README's test command."""

import numpy as np
import pytest
import warp as wp
from compile_settings import configure

configure()
wp.init()


@pytest.fixture
def record_property(record_property):
    """pytest's ``record_property`` taking NumPy scalars too: the suite runs in pytest-xdist workers,
    which send recorded properties to the controller with execnet, which serializes Python numbers only."""

    def record(name: str, value) -> None:
        record_property(name, value.item() if isinstance(value, np.generic) else value)

    return record


GROUPED_MODULES = (
    "test_sweep.py",
    "test_gradients.py",
    "test_coupled_gradients.py",
    "test_rigid_gradients.py",
)
"""Modules whose tests run in one pytest-xdist worker, in file order (``--dist loadgroup``): the
sweep tests share one Ray head node, and its first test must join it before the others connect;
the gradient tests share one cached simulation per scene (a forward, its backward and the oracle's
finite differences), which two workers would each compute (test_coupled_gradients.py: 51 s of CPU
over two workers against 39 s in one)."""


@pytest.hookimpl(optionalhook=True)  # an xdist hook: runs with -p no:xdist must not fail on it
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadgroup``: every test its own unit of work but a grouped module's tests together.

    pytest-xdist 3.8 groups ``xdist_group`` tests by a suffix it writes to ``item._nodeid``, which
    pytest 9 no longer reads (a node's id is ``item._id``): the group's tests were spread over both
    workers, each starting its own Ray, and ran last. Scopes with more tests are sent first, so the
    sweep module (about 80 s, most of it in Ray's processes) starts with the run."""
    if config.getvalue("dist") != "loadgroup":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class ModuleGroups(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            module = nodeid.split("::", 1)[0]
            return module if module.endswith(GROUPED_MODULES) else nodeid

    return ModuleGroups(config, log)


_SUMMARY_PROPERTIES = ("golden",)
"""``record_property`` names whose values the run's summary prints (the golden test says whether it
compared bitwise or within its tolerance): ``-q`` and pytest-xdist hide a passing test's output."""
_summary: list[str] = []


def pytest_runtest_logreport(report):
    if report.when == "call":
        _summary.extend(f"{name}: {value}" for name, value in report.user_properties if name in _SUMMARY_PROPERTIES)


def pytest_terminal_summary(terminalreporter):
    for line in _summary:
        terminalreporter.write_line(line)
