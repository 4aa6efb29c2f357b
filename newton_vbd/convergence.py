"""Device-side convergence measure: the merit G(x) and the force residual ‖∇G(x)‖.

Both are accumulated in float64 with atomics into one row of a record array (one row per
iteration), so measuring needs no host synchronisation and stays inside a CUDA graph.
Only the free particles contribute to the residual (fixed ones have no unknowns).
"""

import functools

import warp as wp

from .energies import KINDS
from .particle_solve import make_vertex_force_hessian
from .types import MODULE_OPTIONS, ElementFlags, Elements, is_free

ENERGY, RESIDUAL_SQ = 0, 1  # columns of a record row

def _element_energy_kernel(energy_func, data_type, name: str):
    def element_energy(
        data: data_type,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        row: int,
        record_out: wp.array2d[wp.float64],
    ):
        e = wp.tid()
        energy = energy_func(e, -1, wp.vec3(0.0), x, x_prev, data, dt)
        wp.atomic_add(record_out, row, ENERGY, wp.float64(energy))

    return wp.kernel(element_energy, name=name, module="unique", module_options=MODULE_OPTIONS)

ELEMENT_ENERGY_KERNELS = {
    kind.name: _element_energy_kernel(kind.energy, kind.data_type, f"vbd_energy_{kind.name}") for kind in KINDS
}
"""Per element kind: a kernel adding Σ_e E_e(x) into a record row."""


@functools.cache
def make_residual_kernel(flags: ElementFlags):
    """Per vertex: inertia energy into G and ‖f_i‖² (f_i = −∂G/∂x_i) into the residual column."""
    vertex_force_hessian = make_vertex_force_hessian(flags)

    def inertia_and_residual(
        # Model:
        mass: wp.array[float],
        particle_flags: wp.array[wp.int32],
        elements: Elements,
        # State in:
        inertia_target: wp.array[wp.vec3],
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        row: int,
        # Out:
        record_out: wp.array2d[wp.float64],
    ):
        i = wp.tid()
        if not is_free(i, mass, particle_flags):
            return
        stiffness = mass[i] / (dt * dt)
        d = x[i] - inertia_target[i]
        f_el, h_el = vertex_force_hessian(i, x, x_prev, elements, dt)
        f = f_el - stiffness * d
        wp.atomic_add(record_out, row, ENERGY, wp.float64(0.5 * stiffness * wp.length_sq(d)))
        wp.atomic_add(record_out, row, RESIDUAL_SQ, wp.float64(wp.length_sq(f)))

    return wp.kernel(
        inertia_and_residual,
        name=f"vbd_residual_{flags.describe().replace('+', '_')}",
        module="unique",
        module_options=MODULE_OPTIONS,
    )
