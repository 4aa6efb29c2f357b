"""Golden trajectories: the test scenes after a few steps are what was recorded (``tests/golden.py``).

The recording was made before the package was restructured; a change meant to keep behaviour must
keep every bit. The suite compiles for Warp's generic CPU target (``compile_settings.py``); where
this machine's fingerprint (architecture, Warp, settings, what its math library and NumPy return)
is one the recording lists, the comparison is bitwise. Elsewhere it is within
``golden.TOLERANCE_ULPS`` per value, a tolerance that a one-ulp change of one energy exceeds
(checked below), and the run's summary says which of the two it was: no machine runs without it.
"""

import golden
import numpy as np
import pytest


@pytest.fixture(scope="module")
def recorded():
    return golden.load()


def test_trajectories_match_the_recording(recorded, record_property):
    arrays, fingerprints = recorded
    this = golden.target_fingerprint()
    bitwise = this in fingerprints
    now = golden.trajectories()
    assert set(now) == set(arrays)
    changed = golden.compare(now, arrays, bitwise)
    worst = max(golden.ulps(v, arrays[k]) for k, v in now.items())
    how = (
        f"compared bitwise ({this} is recorded)"
        if bitwise
        else f"compared within {golden.TOLERANCE_ULPS} ulps ({this} is not among the {len(fingerprints)} "
        f"recorded); largest difference {worst:.1f} ulps"
    )
    record_property("golden", how)  # conftest.py prints it in the run's summary
    assert not changed, (
        f"trajectories changed ({how}):\n" + "\n".join(changed) + "\n(a change meant to change results "
        "re-records with python tests/golden.py; a machine that computes the recorded bits adds "
        "itself with python tests/golden.py --add-fingerprint)"
    )


def test_the_tolerance_catches_a_one_ulp_change_of_one_energy(recorded):
    """The beam with its Lamé μ one ulp up (its tet energy off by ~1 ulp at every step) fails the
    tolerance comparison; the unchanged beam passes it (the tolerance mode is what runs where the
    machine's fingerprint is not recorded, so it is exercised here too)."""
    arrays = recorded[0]

    def mu_one_ulp_up(model):
        materials = model.tet_materials.numpy()
        materials[:, 0] = np.nextafter(materials[:, 0], np.float32(np.inf))
        model.tet_materials.assign(materials)

    unchanged = golden.beam()
    assert not golden.compare(unchanged, arrays, bitwise=False)
    changed = golden.compare(golden.beam(mu_one_ulp_up), arrays, bitwise=False)
    assert changed, "a one-ulp change of μ stays within the tolerance"
