"""Mass–spring energy with length-rate damping (``model.spring_*``).

    E = ½ k (l − l₀)² + k_d / (2h) (l − lᵗ)²,   l = ‖x_a − x_b‖

The Hessian block is exact except that the transverse coefficient s / l, negative for a
compressed spring, is clamped at 0 (the block stays PSD).
"""

import functools

import numpy as np
import warp as wp

from ..checks import check_finite_nonnegative, host
from ..types import MODULE_OPTIONS, Elements, LayoutFunctions, SpringData, SpringRecord
from .float64 import ElementBlock, Terms, norm, np64

_MIN_LENGTH = 1.0e-12  # [m] coincident endpoints: no direction, no force


@wp.struct
class SpringGather:
    """What the branch-free force and Hessian of one spring corner reads (registers, not memory): x at
    the corner (``me``) and at the other end, xᵗ at ends a and b, the rest length, k and k_d."""

    x_me: wp.vec3
    x_other: wp.vec3
    p_a: wp.vec3
    p_b: wp.vec3
    rest_length: float
    stiffness: float
    damping: float


@wp.func
def spring_gathered_force_hessian(g: SpringGather, dt: float):
    """``spring_force_hessian``'s arithmetic on gathered numbers, its expressions in its order, with a
    select for coincident endpoints (length < ``_MIN_LENGTH``: no force, no Hessian) in place of the branch."""
    d = g.x_me - g.x_other
    length = wp.length(d)
    n = d / length
    k = g.stiffness
    kd_h = g.damping / dt
    s = k * (length - g.rest_length) + kd_h * (length - wp.length(g.p_a - g.p_b))
    nn = wp.outer(n, n)
    hessian = (k + kd_h) * nn + (wp.max(s, 0.0) / length) * (wp.identity(n=3, dtype=float) - nn)
    degenerate = length < _MIN_LENGTH
    return wp.where(degenerate, wp.vec3(0.0), -s * n), wp.where(degenerate, wp.mat33(0.0), hessian)


# ---------------------------------------------------------------- where a spring's numbers are read
# Two layouts of the same numbers (VBDConfig.spring_layout), one accessor each per number: "arrays",
# the model's spring_indices, spring_rest_length, spring_stiffness, spring_damping; "packed", one
# 32-byte SpringRecord per spring (the same values, so the same bits).


@wp.func
def _arrays_index(element: int, corner: int, data: SpringData) -> int:
    return data.indices[element, corner]


@wp.func
def _arrays_rest_length(element: int, data: SpringData) -> float:
    return data.rest_length[element]


@wp.func
def _arrays_stiffness(element: int, data: SpringData) -> float:
    return data.stiffness[element]


@wp.func
def _arrays_damping(element: int, data: SpringData) -> float:
    return data.damping[element]


@wp.func
def _packed_index(element: int, corner: int, data: SpringData) -> int:
    return data.records[element].indices[corner]


@wp.func
def _packed_rest_length(element: int, data: SpringData) -> float:
    return data.records[element].rest_length


@wp.func
def _packed_stiffness(element: int, data: SpringData) -> float:
    return data.records[element].stiffness


@wp.func
def _packed_damping(element: int, data: SpringData) -> float:
    return data.records[element].damping


@functools.cache
def spring_functions(layout: str) -> LayoutFunctions:
    """The spring energy read from ``layout`` (``VBDConfig.spring_layout``: "arrays" or "packed")."""
    index, rest_length_of, stiffness_of, damping_of = {
        "arrays": (_arrays_index, _arrays_rest_length, _arrays_stiffness, _arrays_damping),
        "packed": (_packed_index, _packed_rest_length, _packed_stiffness, _packed_damping),
    }[layout]

    @wp.func
    def spring_energy(
        element: int,
        corner: int,
        p: wp.vec3,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: SpringData,
        dt: float,
    ) -> float:
        a = index(element, 0, data)
        b = index(element, 1, data)
        xa = x[a]
        xb = x[b]
        if corner == 0:
            xa = p
        elif corner == 1:
            xb = p
        length = wp.length(xa - xb)
        stretch = length - rest_length_of(element, data)
        rate = length - wp.length(x_prev[a] - x_prev[b])
        return (
            0.5 * stiffness_of(element, data) * stretch * stretch + 0.5 * damping_of(element, data) / dt * rate * rate
        )

    @wp.func
    def spring_force_hessian(
        element: int,
        corner: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: SpringData,
        dt: float,
    ):
        a = index(element, 0, data)
        b = index(element, 1, data)
        other = b
        if corner == 1:
            other = a
        me = a + b - other
        d = x[me] - x[other]
        length = wp.length(d)
        if length < _MIN_LENGTH:
            return wp.vec3(0.0), wp.mat33(0.0)
        n = d / length
        k = stiffness_of(element, data)
        kd_h = damping_of(element, data) / dt
        # s = dE/dl: elastic tension plus the damping "tension" of the length change this step.
        s = k * (length - rest_length_of(element, data)) + kd_h * (length - wp.length(x_prev[a] - x_prev[b]))
        nn = wp.outer(n, n)
        hessian = (k + kd_h) * nn + (wp.max(s, 0.0) / length) * (wp.identity(n=3, dtype=float) - nn)
        return -s * n, hessian

    @wp.func
    def spring_gather(
        element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: SpringData
    ) -> SpringGather:
        """Every number the branch-free force and Hessian of ``corner`` reads (the two indices once)."""
        g = SpringGather()
        a = index(element, 0, data)
        b = index(element, 1, data)
        other = wp.where(corner == 1, a, b)
        me = a + b - other
        g.rest_length = rest_length_of(element, data)
        g.stiffness = stiffness_of(element, data)
        g.damping = damping_of(element, data)
        g.x_me = x[me]
        g.x_other = x[other]
        g.p_a = x_prev[a]
        g.p_b = x_prev[b]
        return g

    @wp.func
    def spring_force_hessian_branch_free(
        element: int,
        corner: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: SpringData,
        dt: float,
    ):
        """``spring_force_hessian`` with no data-dependent branch (``VBDConfig.branch_free``): every load
        first (``spring_gather``), then ``spring_gathered_force_hessian``."""
        return spring_gathered_force_hessian(spring_gather(element, corner, x, x_prev, data), dt)

    @wp.func
    def spring_coarse_force_hessian(
        element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: SpringData, dt: float
    ):
        """−∂E/∂u and the PSD block of ∂²E/∂u² of the move x_a += w_a u, x_b += w_b u: E depends on
        x_a − x_b only, which moves by (w_a − w_b) u, so both are corner 0's times (w_a − w_b)ⁿ; and E."""
        s = w[0] - w[1]
        f, h = spring_force_hessian(element, 0, x, x_prev, data, dt)
        return s * f, (s * s) * h, spring_energy(element, -1, wp.vec3(0.0), x, x_prev, data, dt)

    @wp.func
    def spring_coarse_energy(
        element: int,
        w: wp.vec4,
        u: wp.vec3,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: SpringData,
        dt: float,
    ) -> float:
        """E of ``element`` after the move x_a += w_a u (corner 0 carries the relative move)."""
        a = index(element, 0, data)
        return spring_energy(element, 0, x[a] + (w[0] - w[1]) * u, x, x_prev, data, dt)

    return LayoutFunctions(
        spring_energy,
        spring_force_hessian,
        spring_coarse_force_hessian,
        spring_coarse_energy,
        spring_force_hessian_branch_free,
        spring_gather,
    )


# The springs of every path but the packed one-thread block solve (VBDConfig.spring_layout="arrays" everywhere).
spring_energy, spring_force_hessian, spring_coarse_force_hessian, spring_coarse_energy, _, _ = spring_functions(
    "arrays"
)


# ---------------------------------------------------------------- model side (the element-kind table)


@wp.func
def spring_view(elements: Elements):
    """The springs and their per-vertex adjacency inside :class:`Elements`."""
    return elements.springs, elements.springs_adj


def spring_upload(model, device) -> SpringData:
    """Views of ``model.spring_*`` (no copies)."""
    data = SpringData()
    data.indices = model.spring_indices.reshape((model.spring_count, 2))
    data.rest_length = model.spring_rest_length
    data.stiffness = model.spring_stiffness
    data.damping = model.spring_damping
    return data


def _pack_records(
    indices: wp.array2d[wp.int32],
    rest_length: wp.array[float],
    stiffness: wp.array[float],
    damping: wp.array[float],
    records_out: wp.array[SpringRecord],
):
    e = wp.tid()
    record = SpringRecord()
    record.indices = wp.vec2i(indices[e, 0], indices[e, 1])
    record.rest_length = rest_length[e]
    record.stiffness = stiffness[e]
    record.damping = damping[e]
    record.padding = wp.vec3(0.0)
    records_out[e] = record


@functools.cache
def _pack_kernel():
    """Compiled only where ``VBDConfig.spring_layout="packed"`` asks for it."""
    return wp.kernel(_pack_records, name="vbd_pack_spring_records", module="unique", module_options=MODULE_OPTIONS)


def pack_spring_records(data: SpringData, device) -> None:
    """``data.records`` (allocated on the first call) from ``data``'s arrays: one :class:`SpringRecord`
    per spring (``VBDConfig.spring_layout="packed"``). Launches only after the first call (capturable)."""
    n = data.indices.shape[0]
    if data.records is None or data.records.shape[0] != n:
        data.records = wp.empty(n, dtype=SpringRecord, device=device)
    wp.launch(
        _pack_kernel(),
        dim=n,
        inputs=[data.indices, data.rest_length, data.stiffness, data.damping],
        outputs=[data.records],
        device=device,
    )


def spring_active(model, rows: np.ndarray) -> np.ndarray:
    """Every spring carries energy."""
    return np.ones(rows.shape[0], dtype=bool)


def spring_validate(model, rows: np.ndarray) -> None:
    check_finite_nonnegative(host(model.spring_rest_length), "model.spring_rest_length", "rest lengths are distances")
    check_finite_nonnegative(host(model.spring_stiffness), "model.spring_stiffness", "use 0 to disable a spring")
    check_finite_nonnegative(host(model.spring_damping), "model.spring_damping", "use 0 for no damping")


# ---------------------------------------------------------------- float64 reference
# The same energy in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py).


def reference_block(model, rows: np.ndarray) -> ElementBlock:
    """Every spring of ``model`` (all carry energy), float64."""
    n = rows.shape[0]
    data = {
        name: np64(getattr(model, f"spring_{name}"), (n,)) if n else np.zeros(0)
        for name in ("rest_length", "stiffness", "damping")
    }
    return ElementBlock(rows, data)


def reference_prev(X_prev, data) -> dict:
    return {"length": norm(X_prev[:, 0] - X_prev[:, 1])}


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """E = ½ k (l − l₀)² + k_d / (2h) (l − lᵗ)², l = ‖x_a − x_b‖."""
    prev = reference_prev(X_prev, data) if prev is None else prev
    k, kd, l0, lt = data["stiffness"], data["damping"], data["rest_length"], prev["length"]
    d = X[:, 0] - X[:, 1]
    length = norm(d)
    stretch, rate = length - l0, length - lt
    energy = 0.5 * k * stretch**2 + 0.5 * kd / dt * rate**2
    dE_dl = k * stretch + kd / dt * rate
    g_a = (dE_dl / np.where(length > 0.0, length, 1.0))[:, None] * d
    terms = Terms(energy, np.stack([g_a, -g_a], axis=1))
    if scales:
        terms.energy_scale = 0.5 * k * (length + l0) ** 2 + 0.5 * kd / dt * (length + lt) ** 2
        terms.gradient_scale = k * (length + l0) + kd / dt * (length + lt)
    return terms


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    k, kd, l0, lt = data["stiffness"], data["damping"], data["rest_length"], prev["length"]
    d = X[:, 0] - X[:, 1]
    length = norm(d)
    safe_l = np.where(length > 0.0, length, 1.0)
    n_hat = d / safe_l[:, None]
    dE_dl = k * (length - l0) + kd / dt * (length - lt)
    nn = n_hat[:, :, None] * n_hat[:, None, :]
    H_aa = (k + kd / dt)[:, None, None] * nn + (dE_dl / safe_l)[:, None, None] * (np.eye(3) - nn)
    return np.block([[H_aa, -H_aa], [-H_aa, H_aa]])
