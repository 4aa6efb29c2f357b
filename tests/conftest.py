"""Shared test setup: Warp on the CPU (CI has no GPU), quiet, with the suite's compile settings."""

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
