"""The taped step's contact-record chain (issue 31, ``newton_vbd.adjoint.records``) on a CUDA device:
which slots follow their step's input state (``MATCH_TOLERANCE`` against the card's rounding of Newton's
detection), the gradients against the CPU's, and tests/test_contact_records.py's float64 oracles run on
the card. Falls back to the CPU alone where no CUDA device is. ``python benchmarks/records_device_check.py``
(RESULTS.md issue 31: the H100 row)."""
import sys, os
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import numpy as np, warp as wp
import test_contact_records as T
GPU = "cuda:0" if wp.get_cuda_device_count() else "cpu"
out = {}
for dev in (GPU, "cpu"):
    with wp.ScopedDevice(dev):
        sim = T.Sim()
        g = sim.gradients()
        out[dev] = (sim.chained, g)
        print(dev, "chained per step", sim.chained, flush=True)
for mode in ("detected", "held"):
    for fam in out["cpu"][1][mode]:
        a, b = out["cpu"][1][mode][fam], out[GPU][1][mode][fam]
        print(mode, fam, "max|cuda-cpu| / max|cpu| =", float(np.abs(a - b).max() / (np.abs(a).max() + 1e-30)))
with wp.ScopedDevice(GPU):
    T._measured.cache_clear()
    sim, rollout, errors = T._measured()
    print("cuda (detected, held) errors vs float64 FD:", errors, "chained", sim.chained)
    T.test_coupled_records_on_a_turning_dynamic_box_match_redetecting_finite_differences()
    print("cuda: coupled records test passes")
