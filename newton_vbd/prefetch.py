"""Software prefetch of an element's rows for the unrolled block solve (``VBDConfig.block_prefetch``).

The one-thread-per-vertex block solve is latency bound where a color holds too few vertices to
hide it (benchmarks/RESULTS.md, issue 32): a vertex walks its incident elements in turn, and each
element is a chain of dependent loads (adjacency entry → the element's rows → its corners'
positions), with branches between them (a disabled element, a damping term) that keep the
compiler from issuing the next element's loads early. :func:`prefetch` asks the memory system for
an address without waiting for it (PTX ``prefetch.global.L1`` / ``.L2``; nothing on the CPU), so
the unrolled loop can request the rows and corners of a group of elements at once and then run
each element's force and Hessian on cached data. A prefetch never changes a value: the results
are the same bits with or without it.

:func:`prefetch_rows` lists, per element struct, the rows its ``*_force_hessian`` reads (one
overload per struct of :mod:`newton_vbd.types`); the corner positions are prefetched by the
caller from the element's ``indices``. A row missing here only costs speed.
"""

from typing import Any

import warp as wp

from .types import AeroData, BendingData, SpringData, TetData, TriangleData

PREFETCH_LEVELS = {"off": 0, "L1": 1, "L2": 2}
"""``VBDConfig.block_prefetch`` → the ``level`` argument of :func:`prefetch` (0: none)."""

_SNIPPET = """
#if defined(__CUDA_ARCH__)
    const void* p = (const void*)wp::address(a, i);
    if (level == 1) asm volatile("prefetch.global.L1 [%0];" :: "l"(p));
    else if (level == 2) asm volatile("prefetch.global.L2 [%0];" :: "l"(p));
#endif
"""

_SNIPPET_ROW = _SNIPPET.replace("wp::address(a, i)", "wp::address(a, i, 0)")


@wp.func_native(_SNIPPET)
def prefetch(a: wp.array(dtype=Any), i: int, level: int):
    """Prefetch ``a[i]`` into L1 (level 1) or L2 (level 2) on CUDA; no-op on the CPU."""
    ...


@wp.func_native(_SNIPPET_ROW)
def prefetch_row(a: wp.array2d(dtype=Any), i: int, level: int):
    """Prefetch the start of row ``a[i]`` into L1 (level 1) or L2 (level 2) on CUDA; no-op on the CPU."""
    ...


@wp.func
def prefetch_rows(element: int, data: SpringData, level: int):
    """The rows ``spring_force_hessian`` reads."""
    prefetch(data.rest_length, element, level)
    prefetch(data.stiffness, element, level)
    prefetch(data.damping, element, level)


@wp.func
def prefetch_rows(element: int, data: TriangleData, level: int):  # noqa: F811 (an overload per struct)
    """The rows both membrane models' ``*_force_hessian`` read."""
    prefetch_row(data.materials, element, level)
    prefetch(data.Dm_inv, element, level)
    prefetch(data.area, element, level)


@wp.func
def prefetch_rows(element: int, data: BendingData, level: int):  # noqa: F811
    """The rows ``bending_force_hessian`` reads."""
    prefetch_row(data.properties, element, level)
    prefetch(data.rest_angle, element, level)
    prefetch(data.rest_length, element, level)


@wp.func
def prefetch_rows(element: int, data: TetData, level: int):  # noqa: F811
    """The rows ``tet_force_hessian`` reads."""
    prefetch_row(data.materials, element, level)
    prefetch(data.Dm_inv, element, level)
    prefetch(data.rest_volume, element, level)


@wp.func
def prefetch_rows(element: int, data: AeroData, level: int):  # noqa: F811
    """The rows ``aero_force_hessian`` reads."""
    prefetch(data.coefficients, element, level)
