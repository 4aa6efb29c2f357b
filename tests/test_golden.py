"""Golden trajectories: the test scenes after a few steps are bitwise what was recorded.

The recording (``tests/golden.py``) was made before the package was restructured; a change meant
to keep behaviour must keep every bit. The suite compiles for Warp's generic CPU target
(``compile_settings.py``), so the comparison is bitwise on every processor of the recording's
architecture; on another it cannot be bitwise by construction and is skipped with that reason.
"""

import golden
import numpy as np
import pytest


@pytest.fixture(scope="module")
def recorded():
    with np.load(golden.GOLDEN_PATH) as data:
        return {key: data[key] for key in data.files}


def test_trajectories_are_bitwise_unchanged(recorded):
    if str(recorded["_cpu"]) != golden.target_fingerprint():
        pytest.skip(
            f"golden file recorded for {recorded['_cpu']}, this is {golden.target_fingerprint()}: "
            "kernels of another architecture or compile settings differ in rounding; "
            "re-record with python tests/golden.py"
        )
    now = golden.trajectories()
    assert set(now) == set(recorded) - {"_cpu"}
    changed = []
    for key, value in now.items():
        ref = recorded[key]
        assert value.shape == ref.shape and value.dtype == ref.dtype, key
        if value.tobytes() != ref.tobytes():
            changed.append(f"{key}: max |Δ| = {np.nanmax(np.abs(value.astype(np.float64) - ref)):.3g}")
    assert not changed, "trajectories changed:\n" + "\n".join(changed)
