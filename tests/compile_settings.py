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

import hashlib
import platform

import numpy as np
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


PROBE_SIZE = 4096
"""Inputs per function of the math probe: enough that two variants of glibc's double functions
(its FMA and SSE2 code paths) differ on hundreds of them."""


@wp.kernel
def _math_probe(
    # In:
    x: wp.array[float],
    xd: wp.array[wp.float64],
    # Out:
    out: wp.array2d[float],
    out_d: wp.array2d[wp.float64],
):
    """Every transcendental function Warp's CPU kernels take from the C math library, float32 and
    float64 (``warp/native/builtin.h``): what a kernel's bits can depend on beyond IEEE arithmetic."""
    i = wp.tid()
    a = x[i]  # in [-8, 8)
    u = a / 8.0  # in [-1, 1)
    p = wp.abs(a) + 0.001  # in (0, 8]
    out[0, i] = wp.exp(a)
    out[1, i] = wp.log(p)
    out[2, i] = wp.log2(p)
    out[3, i] = wp.log10(p)
    out[4, i] = wp.sin(a)
    out[5, i] = wp.cos(a)
    out[6, i] = wp.tan(a)
    out[7, i] = wp.asin(u)
    out[8, i] = wp.acos(u)
    out[9, i] = wp.atan(a)
    out[10, i] = wp.atan2(a, 1.3)
    out[11, i] = wp.pow(p, 1.37)
    out[12, i] = wp.sinh(u)
    out[13, i] = wp.cosh(u)
    out[14, i] = wp.tanh(a)
    out[15, i] = wp.cbrt(a)
    b = xd[i]
    v = b / wp.float64(8.0)
    q = wp.abs(b) + wp.float64(0.001)
    out_d[0, i] = wp.exp(b)
    out_d[1, i] = wp.log(q)
    out_d[2, i] = wp.log2(q)
    out_d[3, i] = wp.log10(q)
    out_d[4, i] = wp.sin(b)
    out_d[5, i] = wp.cos(b)
    out_d[6, i] = wp.tan(b)
    out_d[7, i] = wp.asin(v)
    out_d[8, i] = wp.acos(v)
    out_d[9, i] = wp.atan(b)
    out_d[10, i] = wp.atan2(b, wp.float64(1.3))
    out_d[11, i] = wp.pow(q, wp.float64(1.37))
    out_d[12, i] = wp.sinh(v)
    out_d[13, i] = wp.cosh(v)
    out_d[14, i] = wp.tanh(b)
    out_d[15, i] = wp.cbrt(b)


def math_digest() -> str:
    """A digest of what this machine's math returns on a fixed probe: Warp's CPU kernels' calls into
    the C math library (``_math_probe``) and NumPy's own SIMD ufuncs (scene set-up runs on the host).

    Both dispatch on the processor at run time (glibc's FMA / SSE2 variants of exp, sin, …; NumPy's
    AVX-512 / AVX2 / baseline loops), so two machines with equal digests compute the same bits in
    the suite's kernels and host code; the processor's feature flags alone do not say that (an
    AVX-512 machine runs glibc's FMA variants, as an AVX2 one does)."""
    x = np.random.default_rng(0).uniform(-8.0, 8.0, PROBE_SIZE)
    x32 = x.astype(np.float32)
    out = wp.empty((16, PROBE_SIZE), dtype=float, device="cpu")
    out_d = wp.empty((16, PROBE_SIZE), dtype=wp.float64, device="cpu")
    wp.launch(
        _math_probe,
        dim=PROBE_SIZE,
        inputs=[wp.array(x32, dtype=float, device="cpu"), wp.array(x, dtype=wp.float64, device="cpu")],
        outputs=[out, out_d],
        device="cpu",
    )
    digest = hashlib.sha256(out.numpy().tobytes() + out_d.numpy().tobytes())
    for values in (x32, x):
        positive, unit = np.abs(values) + values.dtype.type(0.001), values / values.dtype.type(8.0)
        for result in (
            np.exp(values), np.log(positive), np.log2(positive), np.log10(positive), np.log1p(positive),
            np.expm1(unit), np.sin(values), np.cos(values), np.tan(values), np.arcsin(unit), np.arccos(unit),
            np.arctan(values), np.arctan2(values, values.dtype.type(1.3)), np.power(positive, values.dtype.type(1.37)),
            np.sinh(unit), np.cosh(unit), np.tanh(values), np.cbrt(values),
        ):  # fmt: skip
            digest.update(result.tobytes())
    return digest.hexdigest()[:12]


def target_fingerprint() -> str:
    """What the compiled bits depend on: the architecture, Warp (its bundled LLVM compiles the
    kernels), these settings, and the math the kernels and NumPy call (``math_digest``)."""
    return (
        f"{platform.machine()} warp {wp.__version__} flags={CPU_COMPILER_FLAGS!r} O{OPTIMIZATION_LEVEL}"
        f" math:{math_digest()}"
    )
