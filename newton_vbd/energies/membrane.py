"""StVK membrane energy of triangles (the paper's cloth model), with strain-rate damping;
``VBDConfig.membrane = "stvk"`` (the default is Newton's Neo-Hookean membrane, :mod:`.membrane_nh`).

    F = [x₁ − x₀, x₂ − x₀] Dm⁻¹ (3×2),  G = ½ (FᵀF − I)
    E = A (μ ‖G‖²_F + ½ λ tr(G)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F

Corner c enters F as ∂F/∂x_c = I ⊗ dᵀ with the 2-vector d of Dm⁻¹ coefficients, so with the
total second Piola–Kirchhoff stress S = ∂E/∂G:

    ∂E/∂x_c = F S d
    ∂²E/∂x_c² = μ̃ (‖d‖² FFᵀ + (Fd)(Fd)ᵀ) + λ̃ (Fd)(Fd)ᵀ + (dᵀ S d) I

(μ̃ = Aμ + 2k_d A/h, λ̃ = Aλ). The last term is negative under compression; it is clamped at 0,
the rest is a sum of PSD outer products. The damping part vanishes for rigid motion (G is
invariant under rotation and translation). A triangle with μ = λ = 0 carries no energy, its
damping included (Newton's convention for a disabled element; tearing relies on it).

The model side (Newton's ``tri_*`` arrays, validation) and the strain helpers are shared with
the Neo-Hookean membrane.
"""

import math

import numpy as np
import warp as wp

from ..checks import MIN_REST_MEASURE, check_finite_nonnegative, first_bad, host
from ..types import Elements, TriangleData
from .float64 import (
    ElementBlock,
    Terms,
    chain_stress_hessian,
    corner_gradient,
    deformation,
    green_strain,
    norm,
    np64,
    strain_prev,
)


@wp.func
def corner_weights(Dm_inv: wp.mat22, corner: int) -> wp.vec2:
    """d with ∂F/∂x_corner = I ⊗ dᵀ."""
    if corner == 1:
        return wp.vec2(Dm_inv[0, 0], Dm_inv[0, 1])
    if corner == 2:
        return wp.vec2(Dm_inv[1, 0], Dm_inv[1, 1])
    return wp.vec2(-Dm_inv[0, 0] - Dm_inv[1, 0], -Dm_inv[0, 1] - Dm_inv[1, 1])


@wp.func
def triangle_strain(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, Dm_inv: wp.mat22):
    """Columns f0, f1 of F and the Green strain G (symmetric 2×2)."""
    e1 = x1 - x0
    e2 = x2 - x0
    f0 = e1 * Dm_inv[0, 0] + e2 * Dm_inv[1, 0]
    f1 = e1 * Dm_inv[0, 1] + e2 * Dm_inv[1, 1]
    g01 = 0.5 * wp.dot(f0, f1)
    G = wp.mat22(0.5 * (wp.dot(f0, f0) - 1.0), g01, g01, 0.5 * (wp.dot(f1, f1) - 1.0))
    return f0, f1, G


@wp.func
def frobenius_sq(A: wp.mat22) -> float:
    return A[0, 0] * A[0, 0] + A[0, 1] * A[0, 1] + A[1, 0] * A[1, 0] + A[1, 1] * A[1, 1]


@wp.func
def triangle_strain_prev(element: int, x_prev: wp.array[wp.vec3], data: TriangleData) -> wp.mat22:
    f0, f1, G = triangle_strain(
        x_prev[data.indices[element, 0]],
        x_prev[data.indices[element, 1]],
        x_prev[data.indices[element, 2]],
        data.Dm_inv[element],
    )
    return G


@wp.func
def corner_positions(element: int, corner: int, p: wp.vec3, x: wp.array[wp.vec3], data: TriangleData):
    """The triangle's corner positions with corner ``corner`` at ``p`` (−1: none replaced)."""
    x0 = x[data.indices[element, 0]]
    x1 = x[data.indices[element, 1]]
    x2 = x[data.indices[element, 2]]
    if corner == 0:
        x0 = p
    elif corner == 1:
        x1 = p
    elif corner == 2:
        x2 = p
    return x0, x1, x2


@wp.func
def _energy_of_strain(element: int, G: wp.mat22, x_prev: wp.array[wp.vec3], data: TriangleData, dt: float) -> float:
    mu = data.materials[element, 0]
    lam = data.materials[element, 1]
    if mu == 0.0 and lam == 0.0:
        return 0.0
    area = data.area[element]
    trace = G[0, 0] + G[1, 1]
    energy = area * (mu * frobenius_sq(G) + 0.5 * lam * trace * trace)
    kd = data.materials[element, 2]
    if kd > 0.0:
        energy += 2.0 * kd * area / dt * frobenius_sq(G - triangle_strain_prev(element, x_prev, data))
    return energy


@wp.func
def stvk_membrane_energy(
    element: int,
    corner: int,
    p: wp.vec3,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: TriangleData,
    dt: float,
) -> float:
    x0, x1, x2 = corner_positions(element, corner, p, x, data)
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return 0.0
    f0, f1, G = triangle_strain(x0, x1, x2, data.Dm_inv[element])
    return _energy_of_strain(element, G, x_prev, data, dt)


@wp.func
def _force_hessian_d(
    element: int,
    d: wp.vec2,
    f0: wp.vec3,
    f1: wp.vec3,
    G: wp.mat22,
    x_prev: wp.array[wp.vec3],
    data: TriangleData,
    dt: float,
):
    """−∂E/∂u and the PSD block of ∂²E/∂u² at F = [f0 f1] with strain G for the move δF = u dᵀ (a
    corner's d or a coarse Σ_a w_a d_a)."""
    S, mu, lam = _stress(element, G, x_prev, data, dt)
    Sd = S * d
    hessian = _gauss_newton(mu, lam, f0, f1, d, d)
    hessian += wp.max(wp.dot(d, Sd), 0.0) * wp.identity(n=3, dtype=float)
    return -(f0 * Sd[0] + f1 * Sd[1]), hessian


@wp.func
def _stress(element: int, G: wp.mat22, x_prev: wp.array[wp.vec3], data: TriangleData, dt: float):
    """The total second Piola–Kirchhoff stress S = ∂E/∂G, μ̃ = Aμ + 2k_d A/h and λ̃ = Aλ."""
    area = data.area[element]
    mu = area * data.materials[element, 0]
    lam = area * data.materials[element, 1]
    S = 2.0 * mu * G + lam * (G[0, 0] + G[1, 1]) * wp.identity(n=2, dtype=float)
    kd = data.materials[element, 2]
    if kd > 0.0:
        mu_d = 2.0 * kd * area / dt
        S += 2.0 * mu_d * (G - triangle_strain_prev(element, x_prev, data))
        mu += mu_d
    return S, mu, lam


@wp.func
def _gauss_newton(mu: float, lam: float, f0: wp.vec3, f1: wp.vec3, da: wp.vec2, db: wp.vec2) -> wp.mat33:
    """The block of μ̃ ‖δG‖²-type terms for the moves δF = u_a d_aᵀ, u_b d_bᵀ: μ̃ ((d_a·d_b) FFᵀ +
    (F d_b)(F d_a)ᵀ) + λ̃ (F d_a)(F d_b)ᵀ (a = b: the corner block's)."""
    Fda = f0 * da[0] + f1 * da[1]
    Fdb = f0 * db[0] + f1 * db[1]
    FFt = wp.outer(f0, f0) + wp.outer(f1, f1)
    return mu * (wp.dot(da, db) * FFt + wp.outer(Fdb, Fda)) + lam * wp.outer(Fda, Fdb)


@wp.func
def psd_part(S: wp.mat22) -> wp.mat22:
    """S (symmetric 2×2) with its negative eigenvalues clamped at 0."""
    half_trace = 0.5 * (S[0, 0] + S[1, 1])
    half_diff = 0.5 * (S[0, 0] - S[1, 1])
    radius = wp.sqrt(half_diff * half_diff + S[0, 1] * S[0, 1])
    high = half_trace + radius
    low = half_trace - radius
    if low >= 0.0:
        return S
    if high <= 0.0:
        return wp.mat22(0.0)
    return (high / (high - low)) * (S - low * wp.identity(n=2, dtype=float))  # high · its eigenprojector


@wp.func
def stvk_membrane_pair_hessian(
    element: int, a: int, b: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
) -> wp.mat33:
    """The PSD block ∂²E/∂x_a∂x_b of corners a, b: the Gauss–Newton terms and (d_aᵀ S₊ d_b) I, S₊ the
    stress with its negative eigenvalue clamped at 0 (a PSD 9×9 over the corner pairs; exact where S
    is PSD, where a = b gives the block solve's block)."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return wp.mat33(0.0)
    Dm_inv = data.Dm_inv[element]
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    S, mu, lam = _stress(element, G, x_prev, data, dt)
    da = corner_weights(Dm_inv, a)
    db = corner_weights(Dm_inv, b)
    return _gauss_newton(mu, lam, f0, f1, da, db) + wp.dot(da, psd_part(S) * db) * wp.identity(n=3, dtype=float)


@wp.func
def stvk_membrane_force_hessian(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: TriangleData,
    dt: float,
):
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    Dm_inv = data.Dm_inv[element]
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    return _force_hessian_d(element, corner_weights(Dm_inv, corner), f0, f1, G, x_prev, data, dt)


@wp.func
def coarse_weights(Dm_inv: wp.mat22, w: wp.vec4) -> wp.vec2:
    """Σ_a w_a d_a: the move x_a += w_a u changes F by u (Σ_a w_a d_a)ᵀ."""
    return wp.transpose(Dm_inv) * wp.vec2(w[1] - w[0], w[2] - w[0])


@wp.func
def moved_strain(element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], data: TriangleData):
    """Columns f0, f1 of F and the Green strain G after the move x_a += w_a u."""
    Dm_inv = data.Dm_inv[element]
    d = coarse_weights(Dm_inv, w)
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    f0 = f0 + d[0] * u
    f1 = f1 + d[1] * u
    g01 = 0.5 * wp.dot(f0, f1)
    return f0, f1, wp.mat22(0.5 * (wp.dot(f0, f0) - 1.0), g01, g01, 0.5 * (wp.dot(f1, f1) - 1.0))


@wp.func
def stvk_membrane_coarse_force_hessian(
    element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
):
    """−∂E/∂u and the PSD block of ∂²E/∂u² of the move x_a += w_a u (the corner formula with Σ_a w_a d_a),
    and E."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return wp.vec3(0.0), wp.mat33(0.0), 0.0
    Dm_inv = data.Dm_inv[element]
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    f, h = _force_hessian_d(element, coarse_weights(Dm_inv, w), f0, f1, G, x_prev, data, dt)
    return f, h, _energy_of_strain(element, G, x_prev, data, dt)


@wp.func
def stvk_membrane_coarse_energy(
    element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
) -> float:
    """E of ``element`` after the move x_a += w_a u."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return 0.0
    f0, f1, G = moved_strain(element, w, u, x, data)
    return _energy_of_strain(element, G, x_prev, data, dt)


# ---------------------------------------------------------------- model side (the element-kind table)


@wp.func
def membrane_view(elements: Elements):
    """The triangles and their per-vertex adjacency inside :class:`Elements`."""
    return elements.triangles, elements.triangles_adj


def membrane_upload(model, device) -> TriangleData:
    """Views of ``model.tri_*`` (no copies)."""
    data = TriangleData()
    data.indices = model.tri_indices
    data.Dm_inv = model.tri_poses
    data.area = model.tri_areas
    data.materials = model.tri_materials
    return data


def membrane_active(model, rows: np.ndarray) -> np.ndarray:
    """Triangles with μ or λ ≠ 0 (Newton's convention for a disabled element)."""
    if not rows.shape[0]:
        return np.zeros(0, dtype=bool)
    m = host(model.tri_materials).reshape(rows.shape[0], -1)
    return (m[:, 0] != 0.0) | (m[:, 1] != 0.0)


def membrane_validate(model, rows: np.ndarray) -> None:
    area = host(model.tri_areas).astype(np.float64)
    poses = host(model.tri_poses).reshape(-1, 4)
    bad = first_bad(~(area > MIN_REST_MEASURE) | ~np.isfinite(poses).all(axis=1))
    if bad is not None:
        raise ValueError(
            f"triangle {bad} (vertices {rows[bad].tolist()}) is degenerate at rest "
            f"(area {area[bad]:.3g} m²); remove it or separate its vertices"
        )
    check_finite_nonnegative(
        host(model.tri_materials)[:, :3],
        "model.tri_materials[:, :3] (mu, lambda, damping)",
        "Lamé parameters and damping must be >= 0",
    )


# ---------------------------------------------------------------- float64 reference
# The same energy in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py).


def reference_block(model, rows: np.ndarray) -> ElementBlock:
    """The triangles of ``model`` with μ or λ ≠ 0, float64."""
    n = rows.shape[0]
    mat = np64(model.tri_materials, (n, -1)) if n else np.zeros((0, 5))
    data = {
        "inv_dm": np64(model.tri_poses, (n, 2, 2)) if n else np.zeros((0, 2, 2)),
        "area": np64(model.tri_areas, (n,)) if n else np.zeros(0),
        "mu": mat[:, 0].copy(),
        "lam": mat[:, 1].copy(),
        "damping": mat[:, 2].copy(),
    }
    return ElementBlock(rows, data).subset((data["mu"] != 0.0) | (data["lam"] != 0.0))


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """StVK membrane: E = A (μ ‖G‖²_F + ½ λ tr(G)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F."""
    prev = strain_prev(X_prev, data) if prev is None else prev
    inv_dm, area = data["inv_dm"], data["area"]
    mu, lam, kd = data["mu"], data["lam"], data["damping"]
    F = deformation(X, inv_dm)
    G = green_strain(F)
    dG = G - prev["strain"]
    trG = G[:, 0, 0] + G[:, 1, 1]
    c_damp = 2.0 * kd * area / dt
    energy = area * (mu * norm(G, (1, 2)) ** 2 + 0.5 * lam * trG**2) + c_damp * norm(dG, (1, 2)) ** 2
    # S = ∂E/∂G (symmetric), ∂E/∂F = F S, ∂E/∂Ds = F S Dm⁻ᵀ.
    S = (2.0 * area * mu)[:, None, None] * G + (area * lam * trG)[:, None, None] * np.eye(2)
    S += (2.0 * c_damp)[:, None, None] * dG
    terms = Terms(energy, corner_gradient(F @ S @ np.swapaxes(inv_dm, 1, 2)))
    if scales:
        norm_F = norm(F, (1, 2))
        g_abs = 0.5 * (norm_F**2 + math.sqrt(2.0))
        gt_abs = 0.5 * (prev["norm_F"] ** 2 + math.sqrt(2.0))
        terms.energy_scale = area * (mu + lam) * g_abs**2 + c_damp * (g_abs + gt_abs) ** 2
        s_abs = 2.0 * area * (mu + lam) * g_abs + 2.0 * c_damp * (g_abs + gt_abs)
        terms.gradient_scale = norm_F * norm(inv_dm, (1, 2)) * s_abs
    return terms


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    inv_dm, area = data["inv_dm"], data["area"]
    mu, lam, kd = data["mu"], data["lam"], data["damping"]
    F = deformation(X, inv_dm)
    G = green_strain(F)
    c_damp = 2.0 * kd * area / dt
    coef_G = (2.0 * area * mu + 2.0 * c_damp)[:, None, None]
    coef_tr = (area * lam)[:, None, None]
    S = coef_G * G - (2.0 * c_damp)[:, None, None] * prev["strain"]
    S += coef_tr * (G[:, 0, 0] + G[:, 1, 1])[:, None, None] * np.eye(2)
    Ft = np.swapaxes(F, 1, 2)

    def stress_derivative(E):
        dG = 0.5 * (E.T @ F + Ft @ E)
        dS = coef_G * dG + coef_tr * (dG[:, 0, 0] + dG[:, 1, 1])[:, None, None] * np.eye(2)
        return E @ S + F @ dS

    return chain_stress_hessian(F, inv_dm, stress_derivative)


reference_prev = strain_prev
