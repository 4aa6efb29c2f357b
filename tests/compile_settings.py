"""Warp compile settings of the test suite, shared by ``conftest.py`` and the golden recorder.

Tests compile Warp's CPU kernels for the generic target of the processor's architecture (x86-64:
SSE2, no FMA contraction) instead of ``-march=native``, at ``-O2`` (Warp's CPU default), without backward passes:

* the same bits on every processor of one architecture, so the golden trajectories
  (``test_golden.py``) are compared bitwise on every machine CI lands on, not skipped where the
  recording's instruction set differs (as happened with ``-march=native``);
* less compile time on a cold kernel cache, most of a newcomer's first test run (one soft-cube
  drop on the ground: 116 s of compiles with Warp's defaults, 81 s with these, on this project's
  2-core machine under load); run time is mixed (that drop 1.3× slower, Newton's softbody_hanging
  example 2× faster: 20 s against 44 s);
* backward code only where a kernel asks for it: the gradient tests' loss kernels
  (``enable_backward=True``) and the adjoint's residual kernels (``newton_vbd.adjoint``), which
  set it in their own module options; every other kernel would compile it for nothing.

The package itself keeps Warp's defaults: these settings belong to the tests alone.
"""

import platform
from pathlib import Path

import warp as wp

CPU_COMPILER_FLAGS = ""
"""Warp's generic CPU target (``wp.config.cpu_compiler_flags``)."""

OPTIMIZATION_LEVEL = 2
"""``-O2`` (Warp's CPU default). ``-O1`` compiles in about 0.6× the time but ran Newton's
softbody_hanging example 2× slower (41 s against 20 s)."""


def configure() -> None:
    """Apply the settings; call before the first kernel launch."""
    wp.config.quiet = True
    wp.config.cpu_compiler_flags = CPU_COMPILER_FLAGS
    wp.config.optimization_level = OPTIMIZATION_LEVEL
    wp.config.enable_backward = False


def target_fingerprint() -> str:
    """What the compiled bits depend on: the architecture, these settings, and the processor
    features glibc's math library dispatches on (its FMA variants of exp, sin, … may round
    differently)."""
    features = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                features = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    libm = ",".join(sorted(features & {"avx2", "fma", "avx512f", "asimd"}))
    return f"{platform.machine()} flags={CPU_COMPILER_FLAGS!r} O{OPTIMIZATION_LEVEL} libm:{libm}"
