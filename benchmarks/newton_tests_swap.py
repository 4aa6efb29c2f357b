"""pytest plugin of ``newton_tests.py``: ``newton.solvers.SolverVBD`` is newton_vbd's class.

Loaded with ``-p newton_tests_swap`` before any test module is imported, so a test file that
writes ``newton.solvers.SolverVBD(...)`` or ``from newton.solvers import SolverVBD`` gets ours,
as a user who swaps the class in a pipeline does.
"""

import newton.solvers

import newton_vbd


def pytest_configure(config):
    del config
    newton.solvers.SolverVBD = newton_vbd.SolverVBD
