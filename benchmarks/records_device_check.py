"""The taped step's contact-record chain (issue 31, ``newton_vbd.adjoint.records``) on a CUDA device:
which slots follow their step's input state (``MATCH_TOLERANCE`` against the card's rounding of Newton's
detection), the gradients against the CPU's, and tests/test_contact_records.py's float64 oracles run on
the card. Falls back to the CPU alone where no CUDA device is. ``python benchmarks/records_device_check.py``
(RESULTS.md issue 31: the H100 row)."""

import sys

import numpy as np
import warp as wp

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
import test_contact_records as T


def main() -> None:
    gpu = "cuda:0" if wp.get_cuda_device_count() else "cpu"
    out = {}
    for dev in (gpu, "cpu"):
        with wp.ScopedDevice(dev):
            sim = T.Sim()
            out[dev] = (sim.chained, sim.gradients())
            print(dev, "chained per step", sim.chained, flush=True)
    for mode in ("detected", "held"):
        for fam, a in out["cpu"][1][mode].items():
            b = out[gpu][1][mode][fam]
            print(mode, fam, f"max|{gpu}-cpu| / max|cpu| =", float(np.abs(a - b).max() / (np.abs(a).max() + 1e-30)))
    with wp.ScopedDevice(gpu):
        T._measured.cache_clear()
        sim, _rollout, errors = T._measured()
        print(f"{gpu} (detected, held) errors vs float64 FD:", errors, "chained", sim.chained)
        T.test_coupled_records_on_a_turning_dynamic_box_match_redetecting_finite_differences()
        print(f"{gpu}: coupled records test passes")


if __name__ == "__main__":
    main()
