"""Aerodynamic drag and lift on triangles, as Newton's semi-implicit solver defines them, taken
implicitly as a damping term of the step (``tri_materials[:, 3]`` = drag k_d, ``[:, 4]`` = lift k_l).

Newton's ``SolverSemiImplicit`` (``eval_triangle``) puts on each of a triangle's three vertices

    f = −k_d A |n·v̄| v̄ − k_l A (π/2 − acos(n·v̂)) |v̄|² n,   v̄ = 0.3333 (v₀ + v₁ + v₂),  v̂ = v̄/|v̄|

with A the triangle's current area and n its unit normal (x₁ − x₀) × (x₂ − x₀)/‖·‖ (0.3333 is
Newton's constant, kept so the force is the same). With c = n·v̂ and π/2 − acos c = asin c, the
force is linear in v̄ with a coefficient of v̄'s size and direction:

    f = −D v̄,   D = A (k_d |n·v̄| I + k_l |v̄| (asin c / c) n nᵀ)

D is symmetric positive semi-definite for k_d, k_l ≥ 0 (asin c / c ≥ 1): both forces only take
energy out (f·v̄ = −v̄ᵀDv̄ ≤ 0), drag against the velocity, lift along −n.

In the implicit step, D is evaluated at the step start (xᵗ, vᵗ: Newton's semi-implicit force there,
exactly) and v̄ at the step end, v̄(x) = 0.3333 Σ_c (x_c − xᵗ_c)/h. The term is then the gradient of
a convex quadratic, one per triangle,

    E = h/(2a) v̄(x)ᵀ D v̄(x),   a = 0.3333,   −∂E/∂x_c = −D v̄ (every corner),   ∂²E/∂x_c∂x_d = (a/h) D

so the step stays one minimization (the block solve's Newton step descends, the line search and
the convergence record see E), every Hessian block is exact and PSD, the step's Jacobian stays
symmetric (the adjoint keeps CG), and, like implicit damping, it cannot overshoot: a particle moving
face-on keeps v = m vᵗ/(m + hD) of its velocity instead of the explicit step's (1 − hD/m), which
flips sign once hD > 2m (a light cloth in a strong wind at VBD's large steps). Why not D at the
iterate, the fully implicit Euler of Newton's force: D(x) changes n, A and |v̄| with x, so the term
is no potential (the block solve would lose its descent guarantee) and its exact Jacobian is not
symmetric (the adjoint would need BiCGSTAB); the two differ by O(h) in D, as both differ from
Newton's explicit step.

asin c is evaluated as atan2(n·v̄, ‖v̄ − (n·v̄) n‖), exact and with a finite derivative at face-on
flow (|c| = 1, where asin's is infinite), and asin c / c by its series where |c| is small. A
triangle with k_d = k_l = 0 has no term (the kernels of a scene without drag and lift compile none).
"""

import numpy as np
import warp as wp

from ..checks import check_finite_nonnegative, host
from ..types import AeroData, Elements
from .float64 import ElementBlock, Terms, norm, np64

AERO_MEAN = 0.3333
"""Newton's v̄ = (v₀ + v₁ + v₂) · 0.3333 (``eval_triangle``), kept for the same force."""

SMALL_COSINE = 1.0e-3
"""|c| below which asin c / c = 1 + c²/6 (the series' next term, 3c⁴/40, is below 1e-13)."""

_MIN_SQ = 1.0e-30  # [m⁴, m²/s²] a degenerate triangle or a velocity of 0: no term


@wp.func
def aero_matrix(
    x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, drag: float, lift: float
) -> wp.mat33:
    """D with Newton's force −D v̄ at positions x and velocities v (module docstring)."""
    cross = wp.cross(x1 - x0, x2 - x0)
    v = (v0 + v1 + v2) * AERO_MEAN
    if wp.dot(cross, cross) <= _MIN_SQ or wp.dot(v, v) <= _MIN_SQ:
        return wp.mat33(0.0)
    length = wp.length(cross)
    area = 0.5 * length
    n = cross / length
    speed = wp.length(v)
    vn = wp.dot(n, v)
    c = vn / speed
    ratio = 1.0 + c * c / 6.0  # asin c / c
    if wp.abs(c) > SMALL_COSINE:
        ratio = wp.atan2(vn, wp.length(v - vn * n)) / c
    return area * (drag * wp.abs(vn) * wp.identity(n=3, dtype=float) + (lift * speed * ratio) * wp.outer(n, n))


@wp.kernel(module="unique", module_options={"enable_backward": True})
def aero_coefficients(
    # Model:
    indices: wp.array2d[wp.int32],
    materials: wp.array2d[float],
    # State in (the step start):
    x_prev: wp.array[wp.vec3],
    v_prev: wp.array[wp.vec3],
    # Out:
    coefficients_out: wp.array[wp.mat33],
):
    """D of every triangle at the step start (its adjoint carries D̄ to xᵗ, vᵗ and the materials)."""
    t = wp.tid()
    i, j, k = indices[t, 0], indices[t, 1], indices[t, 2]
    coefficients_out[t] = aero_matrix(
        x_prev[i], x_prev[j], x_prev[k], v_prev[i], v_prev[j], v_prev[k], materials[t, 3], materials[t, 4]
    )


def begin_step(data: AeroData, x_prev: wp.array, v_prev: wp.array, device) -> None:
    """The step's D from its start state (the other kinds read xᵗ only, inside their functions)."""
    wp.launch(
        aero_coefficients,
        dim=data.indices.shape[0],
        inputs=[data.indices, data.materials, x_prev, v_prev],
        outputs=[data.coefficients],
        device=device,
    )


@wp.func
def _mean_velocity(element: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: AeroData, dt: float):
    """v̄(x) = a Σ_c (x_c − xᵗ_c)/h."""
    d = wp.vec3(0.0)
    for c in range(3):
        i = data.indices[element, c]
        d += x[i] - x_prev[i]
    return d * (AERO_MEAN / dt)


@wp.func
def aero_energy(
    element: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: AeroData,
    dt: float,
) -> float:
    v = _mean_velocity(element, x, x_prev, data, dt)
    if corner >= 0:
        i = data.indices[element, corner]
        v += (p - x[i]) * (AERO_MEAN / dt)
    return (0.5 * dt / AERO_MEAN) * wp.dot(v, data.coefficients[element] * v)


@wp.func
def aero_force_hessian(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: AeroData,
    dt: float,
):
    """−D v̄ (the same at every corner) and the exact block (a/h) D."""
    D = data.coefficients[element]
    return -(D * _mean_velocity(element, x, x_prev, data, dt)), (AERO_MEAN / dt) * D


@wp.func
def aero_coarse_force_hessian(
    element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: AeroData, dt: float
):
    """The move x_c += w_c u changes v̄ by (a/h) W u, W = Σ_c w_c: force W (−D v̄), block W² (a/h) D; and E."""
    D = data.coefficients[element]
    v = _mean_velocity(element, x, x_prev, data, dt)
    s = w[0] + w[1] + w[2]
    energy = (0.5 * dt / AERO_MEAN) * wp.dot(v, D * v)
    return -s * (D * v), (s * s * AERO_MEAN / dt) * D, energy


@wp.func
def aero_coarse_energy(
    element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: AeroData, dt: float
) -> float:
    v = _mean_velocity(element, x, x_prev, data, dt) + ((w[0] + w[1] + w[2]) * AERO_MEAN / dt) * u
    return (0.5 * dt / AERO_MEAN) * wp.dot(v, data.coefficients[element] * v)


# ---------------------------------------------------------------- model side (the element-kind table)


@wp.func
def aero_view(elements: Elements):
    """The triangles' aerodynamic terms and their per-vertex adjacency inside :class:`Elements`."""
    return elements.aero, elements.aero_adj


def aero_upload(model, device) -> AeroData:
    """Views of ``model.tri_indices`` / ``tri_materials`` and the step's D (one 3×3 per triangle)."""
    data = AeroData()
    data.indices = model.tri_indices
    data.materials = model.tri_materials
    data.coefficients = wp.zeros(model.tri_count, dtype=wp.mat33, device=device)
    return data


def aero_active(model, rows: np.ndarray) -> np.ndarray:
    """Triangles with drag or lift ≠ 0 (any triangle: Newton applies them whatever μ and λ are)."""
    if not rows.shape[0]:
        return np.zeros(0, dtype=bool)
    m = host(model.tri_materials).reshape(rows.shape[0], -1)
    if m.shape[1] < 5:
        return np.zeros(rows.shape[0], dtype=bool)
    return (m[:, 3] != 0.0) | (m[:, 4] != 0.0)


def aero_validate(model, rows: np.ndarray) -> None:
    m = host(model.tri_materials).reshape(rows.shape[0], -1)
    if m.shape[1] >= 5:
        check_finite_nonnegative(
            m[:, 3:5],
            "model.tri_materials[:, 3:5] (drag, lift)",
            "aerodynamic drag and lift coefficients must be >= 0 (0 disables them)",
        )


# ---------------------------------------------------------------- float64 reference
# The same term in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py).


def reference_block(model, rows: np.ndarray) -> ElementBlock:
    """The triangles of ``model`` with drag or lift ≠ 0, float64."""
    n = rows.shape[0]
    mat = np64(model.tri_materials, (n, -1)) if n else np.zeros((0, 5))
    data = {"drag": mat[:, 3].copy(), "lift": mat[:, 4].copy()}
    return ElementBlock(rows, data).subset((data["drag"] != 0.0) | (data["lift"] != 0.0))


def reference_matrix(X, V, data) -> np.ndarray:
    """D (n, 3, 3) at corner positions X and velocities V (n, 3, 3), float64."""
    cross = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    v = AERO_MEAN * V.sum(axis=1)
    length, speed = norm(cross), norm(v)
    live = (length**2 > _MIN_SQ) & (speed**2 > _MIN_SQ)
    n = cross / np.where(live, length, 1.0)[:, None]
    vn = np.sum(n * v, axis=1)
    c = vn / np.where(live, speed, 1.0)
    tangent = norm(v - vn[:, None] * n)
    big = np.abs(c) > SMALL_COSINE
    ratio = np.where(big, np.arctan2(vn, tangent) / np.where(big, c, 1.0), 1.0 + c * c / 6.0)
    area = 0.5 * length
    D = (area * data["drag"] * np.abs(vn))[:, None, None] * np.eye(3)
    D += (area * data["lift"] * speed * ratio)[:, None, None] * (n[:, :, None] * n[:, None, :])
    return np.where(live[:, None, None], D, 0.0)


def reference_prev(X_prev, data, V_prev) -> dict:
    """D of the step start and Σ_c xᵗ_c (v̄(x) = a (Σ_c x_c − Σ_c xᵗ_c)/h)."""
    return {"D": reference_matrix(X_prev, V_prev, data), "sum_prev": X_prev.sum(axis=1)}


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """E = h/(2a) v̄ᵀ D v̄, v̄ = a Σ_c (x_c − xᵗ_c)/h, D of the step start."""
    if prev is None:
        raise ValueError("the aerodynamic term needs the step-start velocities: pass prev=reference_prev(...)")
    D, sum_x = prev["D"], X.sum(axis=1)
    v = (AERO_MEAN / dt) * (sum_x - prev["sum_prev"])
    Dv = np.einsum("nij,nj->ni", D, v)
    energy = (0.5 * dt / AERO_MEAN) * np.sum(v * Dv, axis=1)
    terms = Terms(energy, np.repeat(Dv[:, None, :], 3, axis=1))
    if scales:
        size = norm(D, (1, 2)) * (AERO_MEAN / dt) * (norm(sum_x) + norm(prev["sum_prev"]))
        terms.energy_scale = (0.5 * dt / AERO_MEAN) * size * (AERO_MEAN / dt) * (norm(sum_x) + norm(prev["sum_prev"]))
        terms.gradient_scale = size
    return terms


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    """Every corner pair's block is (a/h) D."""
    block = (AERO_MEAN / dt) * prev["D"]
    return np.tile(block, (1, 3, 3))
