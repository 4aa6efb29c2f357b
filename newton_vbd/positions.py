"""Where the element energies read corner positions (``VBDConfig.position_layout``).

Every element energy reads the iterate x and the step-start xᵗ through :func:`position`, from the
array it is given: the step's ``wp.vec3`` arrays (``"vec3"``, every path), or their 16-byte mirrors
(``"vec4"``: a ``wp.vec4`` per particle, its w unused), which only the one-thread-per-vertex block
solve reads. A ``wp.vec3`` is 12 bytes, 4-byte aligned, so a corner position is three scalar load
instructions; a mirror entry is 16-byte aligned (16 B apart in a 256-byte aligned CUDA allocation),
one ``ld.global.v4.f32`` on CUDA. The same three words either way: the same values, so the same bits
(the CPU reads them one by one).

An ordinary (coherent) vector load, not ``__ldg``'s ``ld.global.nc``: measured on the sm_90 PTX of the
one-thread kernels (``benchmarks/kernel_registers.py --positions vec3,vec4``), ``__ldg``'s inline asm
keeps the compiler from reusing a tet's index and Dm⁻¹ loads across its damping term's xᵗ gather, so
it reloads them (tets + ground 105 → 106 load instructions, where the plain vector load gives 92).
Nothing is read that the launch writes: a vertex reads the positions of its elements' other corners,
which are of other colors (the coloring), and its own entry before its own thread writes it.

The mirrors are exact copies: :class:`newton_vbd.particles.ParticleSystem` refreshes them
(:func:`mirror_kernels`) where another kernel wrote x or xᵗ, and the one-thread block solve writes
its vertex's entry after the move (``newton_vbd.particle_solve.make_block_solve_kernel``).
"""

import functools
from typing import Any

import warp as wp

from .types import MODULE_OPTIONS

Positions = wp.array(dtype=Any)
"""The annotation of an element energy's ``x`` / ``x_prev``: ``wp.array[wp.vec3]`` or ``wp.array[wp.vec4]``."""


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
    const float4 v = *reinterpret_cast<const float4*>(wp::address(x, j));  // one 16-byte load
    return wp::vec3(v.x, v.y, v.z);
#else
    const float* p = reinterpret_cast<const float*>(wp::address(x, j));
    return wp::vec3(p[0], p[1], p[2]);
#endif
"""
)
def _load_xyz(x: wp.array[wp.vec4], j: int) -> wp.vec3:
    """x, y, z of ``x[j]`` in one 16-byte load on CUDA (16-byte aligned: the allocation is 256-byte aligned)."""
    ...


@wp.func
def position(x: wp.array[wp.vec3], j: int) -> wp.vec3:
    """Position of particle ``j`` in ``x``."""
    return x[j]


@wp.func
def position(x: wp.array[wp.vec4], j: int) -> wp.vec3:  # noqa: F811 (an overload per layout)
    """Position of particle ``j`` in the 16-byte mirror ``x`` (one vector load on CUDA)."""
    return _load_xyz(x, j)


@wp.func
def mirrored(p: wp.vec3) -> wp.vec4:
    """The mirror entry of position ``p`` (w = 0, unused)."""
    return wp.vec4(p[0], p[1], p[2], 0.0)


def _mirror(x: wp.array[wp.vec3], x_out: wp.array[wp.vec4]):
    i = wp.tid()
    x_out[i] = mirrored(x[i])


def _mirror_pair(
    x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], x_out: wp.array[wp.vec4], x_prev_out: wp.array[wp.vec4]
):
    i = wp.tid()
    x_out[i] = mirrored(x[i])
    x_prev_out[i] = mirrored(x_prev[i])


def _mirror_vertices(vertices: wp.array[wp.int32], x: wp.array[wp.vec3], x_out: wp.array[wp.vec4]):
    i = vertices[wp.tid()]
    x_out[i] = mirrored(x[i])


class MirrorKernels:
    """The refresh kernels: ``all`` (x, x_out), ``pair`` (x, x_prev, x_out, x_prev_out) and ``vertices``
    (vertices, x, x_out: those entries only, e.g. a color the lanes or the split solve moved)."""

    def __init__(self):
        def kernel(func, name):
            return wp.kernel(func, name=name, module="unique", module_options=MODULE_OPTIONS)

        self.all = kernel(_mirror, "vbd_mirror_positions")
        self.pair = kernel(_mirror_pair, "vbd_mirror_positions_pair")
        self.vertices = kernel(_mirror_vertices, "vbd_mirror_positions_vertices")


@functools.cache
def mirror_kernels() -> MirrorKernels:
    """Compiled only where ``VBDConfig.position_layout="vec4"`` asks for them."""
    return MirrorKernels()
