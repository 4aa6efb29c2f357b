"""Neo-Hookean membrane energy of triangles (Newton 1.8's SolverVBD cloth model, the default
``VBDConfig.membrane``), with the StVK membrane's strain-rate damping.

    F = [x₁ − x₀, x₂ − x₀] Dm⁻¹ (3×2) = [f₀, f₁],  J = ‖f₀ × f₁‖ (area ratio),  λ' = λ + μ
    E = A (μ (½ ‖F‖²_F − J) + ½ λ' (J − 1)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F

This is Smith et al.'s stable Neo-Hookean energy on the membrane's 2-D stretch, as Newton writes
it, ψ = ½ μ (tr FᵀF − 2) + ½ λ' (J − α)² with α = 1 + μ/λ' and Newton's Lamé mapping λ' = λ + μ
(μ, λ = ``tri_materials[:, 0:2]``), less the rest value μ²/(2λ'); expanding (J − α)² gives the
form above, which has no cancelling constant. In the singular values, ½ ‖F‖² − J = ½ (σ₁ − σ₂)²,
so the rest state F = R (orthonormal columns) has E = 0 and zero stress. Under a uniaxial stretch
s with a free transverse side the area ratio is J = λ' s² (1 + μ/λ') / (μ + λ' s²) (Newton's
cloth_stiff_material_stretch checks it); StVK's is s √(1 − λ (s² − 1)/(2μ + λ)).

Corner c enters F as ∂F/∂x_c = I ⊗ dᵀ (d: the 2-vector of Dm⁻¹ coefficients), so with n̂ the
unit normal f₀ × f₁ / J and w = d₀ f₁ − d₁ f₀, moving x_c by u moves f₀ × f₁ by u × w (affine in
x_c: the term d₀d₁ u × u vanishes), hence

    ∂J/∂x_c = w × n̂,   ∂²J/∂x_c² = (‖w‖² I − w wᵀ − (w × n̂)(w × n̂)ᵀ) / J = (‖w‖² / J) n̂ n̂ᵀ
    ∂E/∂x_c = A (μ F d + s ∂J/∂x_c),  s = λ' (J − α) = λ' (J − 1) − μ
    ∂²E/∂x_c² = A (μ ‖d‖² I + λ' (w × n̂)(w × n̂)ᵀ + (s ‖w‖² / J) n̂ n̂ᵀ)

(w and w × n̂ lie in the triangle's plane, orthogonal, of equal length, so {ŵ, n̂ × ŵ, n̂} is an
eigenbasis). The block's eigenvalues are A μ ‖d‖² (along w), A (μ ‖d‖² + λ' ‖w‖²) (along w × n̂)
and A (μ ‖d‖² + s ‖w‖² / J) (along n̂): only the last can go negative, when the area ratio J is
below α (s < 0). The block keeps that term only for s > 0, as Newton's does (max(0, s)): exact for
J ≥ α, otherwise the exact block plus the PSD correction −s (‖w‖² / J) n̂ n̂ᵀ along the normal.

The damping is the StVK membrane's (and Newton's: its metric-rate damping on C = FᵀF = 2G + I is
this potential), with its force exact and, as in Newton's, the Gauss–Newton part of its Hessian,
(4 k_d A / h)·¼ Σ ∂C∂Cᵀ = μ_d (‖d‖² FFᵀ + (Fd)(Fd)ᵀ) (μ_d = 2 k_d A / h): the exact block less its
isotropic (dᵀ S_d d) I term (S_d = 2 μ_d (G − Gᵗ)). The block is the one Newton's SolverVBD
solves with, so a swapped scene iterates as with Newton's solver, not only ends at the same
minimizer: the exact projection (the normal eigenvalue clamped at 0, the damping term kept) lets
Newton's vbd_gripper_soft_grid slip out of its grip after 2 s at the example's 5 iterations,
where this block holds it as Newton's does. The price: on a cloth near its rest shape (J ≈ 1 < α)
the stiffer normal slows the first sweeps (hanging cloth, 600 Hz: ‖∇G‖ 1.30 after one sweep
against 0.35 with the exact projection, equal from the fourth). A triangle with μ = λ = 0 carries
no energy, its damping included (Newton's convention for a disabled element).
"""

import math

import numpy as np
import warp as wp

from ..types import TriangleData
from .float64 import (
    Terms,
    chain_stress_hessian,
    corner_gradient,
    deformation,
    green_strain,
    norm,
    strain_prev,
)
from .membrane import (
    coarse_weights,
    corner_positions,
    corner_weights,
    frobenius_sq,
    moved_strain,
    psd_part,
    reference_block,  # noqa: F401 (the same triangles carry energy as for StVK)
    triangle_strain,
    triangle_strain_prev,
)


@wp.func
def _shear(f0: wp.vec3, f1: wp.vec3, J: float) -> float:
    """½ ‖F‖² − J = ½ (σ₁ − σ₂)² without its cancellation near rest: with C = FᵀF,
    (½ tr C)² − J² = ¼ ((C₀₀ − C₁₁)² + 4 C₀₁²), and C₀₀ − C₁₁ = (f₀ − f₁)·(f₀ + f₁) is computed
    from differences, so the float32 rounding is relative to the shear, not to ‖F‖²."""
    diff = wp.dot(f0 - f1, f0 + f1)
    c01 = wp.dot(f0, f1)
    denominator = 2.0 * (wp.dot(f0, f0) + wp.dot(f1, f1)) + 4.0 * J
    if denominator <= 0.0:
        return 0.0
    return (diff * diff + 4.0 * c01 * c01) / denominator


@wp.func
def _energy_of(
    element: int, f0: wp.vec3, f1: wp.vec3, G: wp.mat22, x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
) -> float:
    """E of ``element`` at F = [f0 f1] with Green strain G."""
    mu = data.materials[element, 0]
    lam = data.materials[element, 1]
    J = wp.length(wp.cross(f0, f1))
    area = data.area[element]
    energy = area * (mu * _shear(f0, f1, J) + 0.5 * (lam + mu) * (J - 1.0) * (J - 1.0))
    kd = data.materials[element, 2]
    if kd > 0.0:
        energy += 2.0 * kd * area / dt * frobenius_sq(G - triangle_strain_prev(element, x_prev, data))
    return energy


@wp.func
def nh_membrane_energy(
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
    return _energy_of(element, f0, f1, G, x_prev, data, dt)


@wp.func
def nh_membrane_force_hessian(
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
    """−∂E/∂u and the block of ∂²E/∂u² (module docstring) at F = [f0 f1] for the move δF = u dᵀ: a
    corner's d, or a coarse degree of freedom's Σ_a w_a d_a (F is linear in x, and u × u = 0 keeps
    the area terms' formulas exact for any d)."""
    area = data.area[element]
    mu = area * data.materials[element, 0]
    lam = area * (data.materials[element, 1] + data.materials[element, 0])  # A λ'
    Fd = f0 * d[0] + f1 * d[1]
    force = -mu * Fd
    normal = wp.cross(f0, f1)
    J = wp.length(normal)
    if J > 0.0:  # a collapsed triangle (J = 0) has no area gradient
        w = f1 * d[0] - f0 * d[1]
        force -= (lam * (J - 1.0) - mu) * wp.cross(w, normal / J)  # s ∂J/∂x, s = A λ' (J − α)
    kd = data.materials[element, 2]
    if kd > 0.0:
        Sd = (2.0 * (2.0 * kd * area / dt) * (G - triangle_strain_prev(element, x_prev, data))) * d
        force -= f0 * Sd[0] + f1 * Sd[1]
    return force, _pair_hessian(element, d, d, f0, f1, data, dt)


@wp.func
def _pair_hessian(element: int, da: wp.vec2, db: wp.vec2, f0: wp.vec3, f1: wp.vec3, data: TriangleData, dt: float):
    """The block ∂²E/∂u_a∂u_b of the moves δF = u_a d_aᵀ and u_b d_bᵀ, Gauss–Newton (module docstring):
    A (μ (d_a·d_b) I + λ' ∂J_a ∂J_bᵀ + max(s, 0) (w_a·w_b / J) n̂ n̂ᵀ) + μ_d ((d_a·d_b) FFᵀ + (F d_b)(F d_a)ᵀ),
    the out-of-plane part of s ∂²J only, the damping's strain-rate stress dropped. For d_a = d_b it is
    the corner (or coarse) block; over the corner pairs a PSD 9×9 (a sum of Gram matrices)."""
    area = data.area[element]
    mu = area * data.materials[element, 0]
    lam = area * (data.materials[element, 1] + data.materials[element, 0])  # A λ'
    dd = wp.dot(da, db)
    hessian = mu * dd * wp.identity(n=3, dtype=float)
    normal = wp.cross(f0, f1)
    J = wp.length(normal)
    if J > 0.0:  # a collapsed triangle (J = 0) has no area gradient
        normal = normal / J
        wa = f1 * da[0] - f0 * da[1]
        wb = f1 * db[0] - f0 * db[1]
        s = lam * (J - 1.0) - mu  # A λ' (J − α)
        # s ∂²J/∂x² = (s ‖w‖²/J) n̂ n̂ᵀ only where s > 0 (module docstring).
        hessian += lam * wp.outer(wp.cross(wa, normal), wp.cross(wb, normal)) + (
            wp.max(s, 0.0) * wp.dot(wa, wb) / J
        ) * wp.outer(normal, normal)
    kd = data.materials[element, 2]
    if kd > 0.0:
        mu_d = 2.0 * kd * area / dt
        Fda = f0 * da[0] + f1 * da[1]
        Fdb = f0 * db[0] + f1 * db[1]
        hessian += mu_d * (dd * (wp.outer(f0, f0) + wp.outer(f1, f1)) + wp.outer(Fdb, Fda))  # Gauss–Newton
    return hessian


@wp.struct
class TriangleGather:
    """What the branch-free force and Hessian of one triangle corner reads (registers, not memory): x and
    xᵗ at its three corners, Dm⁻¹, μ, λ, k_d, the rest area, the corner."""

    x0: wp.vec3
    x1: wp.vec3
    x2: wp.vec3
    p0: wp.vec3
    p1: wp.vec3
    p2: wp.vec3
    Dm_inv: wp.mat22
    mu: float
    lam: float
    kd: float
    area: float
    corner: int


@wp.func
def nh_membrane_gather(
    element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData
) -> TriangleGather:
    """Every number the branch-free force and Hessian of ``corner`` reads (the three indices once)."""
    g = TriangleGather()
    i0 = data.indices[element, 0]
    i1 = data.indices[element, 1]
    i2 = data.indices[element, 2]
    g.Dm_inv = data.Dm_inv[element]
    g.mu = data.materials[element, 0]
    g.lam = data.materials[element, 1]
    g.kd = data.materials[element, 2]
    g.area = data.area[element]
    g.x0 = x[i0]
    g.x1 = x[i1]
    g.x2 = x[i2]
    g.p0 = x_prev[i0]
    g.p1 = x_prev[i1]
    g.p2 = x_prev[i2]
    g.corner = corner
    return g


@wp.func
def nh_membrane_gathered_force_hessian(g: TriangleGather, dt: float):
    """:func:`nh_membrane_force_hessian`'s arithmetic on gathered numbers (``corner_weights``,
    :func:`_force_hessian_d`, :func:`_pair_hessian` with d_a = d_b: their expressions in their order),
    selects in place of the branches: the corner's d among its three, J > 0, k_d > 0, μ = λ = 0."""
    Dm_inv = g.Dm_inv
    f0, f1, G = triangle_strain(g.x0, g.x1, g.x2, Dm_inv)
    d1 = wp.vec2(Dm_inv[0, 0], Dm_inv[0, 1])
    d2 = wp.vec2(Dm_inv[1, 0], Dm_inv[1, 1])
    d0 = wp.vec2(-Dm_inv[0, 0] - Dm_inv[1, 0], -Dm_inv[0, 1] - Dm_inv[1, 1])
    d = wp.where(g.corner == 1, d1, wp.where(g.corner == 2, d2, d0))
    area = g.area
    mu = area * g.mu
    lam = area * (g.lam + g.mu)  # A λ'
    Fd = f0 * d[0] + f1 * d[1]
    force = -mu * Fd
    normal = wp.cross(f0, f1)
    J = wp.length(normal)
    spread = J > 0.0  # a collapsed triangle (J = 0) has no area gradient
    w = f1 * d[0] - f0 * d[1]
    force = wp.where(spread, force - (lam * (J - 1.0) - mu) * wp.cross(w, normal / J), force)
    damped = g.kd > 0.0
    f0p, f1p, Gp = triangle_strain(g.p0, g.p1, g.p2, Dm_inv)
    Sd = (2.0 * (2.0 * g.kd * area / dt) * (G - Gp)) * d
    force = wp.where(damped, force - (f0 * Sd[0] + f1 * Sd[1]), force)
    # _pair_hessian(element, d, d, f0, f1, data, dt)
    dd = wp.dot(d, d)
    hessian = mu * dd * wp.identity(n=3, dtype=float)
    n_hat = normal / J
    wa = f1 * d[0] - f0 * d[1]
    wb = f1 * d[0] - f0 * d[1]
    s = lam * (J - 1.0) - mu  # A λ' (J − α)
    hessian_J = hessian + (
        lam * wp.outer(wp.cross(wa, n_hat), wp.cross(wb, n_hat))
        + (wp.max(s, 0.0) * wp.dot(wa, wb) / J) * wp.outer(n_hat, n_hat)
    )
    hessian = wp.where(spread, hessian_J, hessian)
    mu_d = 2.0 * g.kd * area / dt
    Fda = f0 * d[0] + f1 * d[1]
    Fdb = f0 * d[0] + f1 * d[1]
    hessian_d = hessian + mu_d * (dd * (wp.outer(f0, f0) + wp.outer(f1, f1)) + wp.outer(Fdb, Fda))
    hessian = wp.where(damped, hessian_d, hessian)
    active = not (g.mu == 0.0 and g.lam == 0.0)
    return wp.where(active, force, wp.vec3(0.0)), wp.where(active, hessian, wp.mat33(0.0))


@wp.func
def nh_membrane_force_hessian_branch_free(
    element: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: TriangleData,
    dt: float,
):
    """:func:`nh_membrane_force_hessian` with no data-dependent branch (``VBDConfig.branch_free``): every
    load first (:func:`nh_membrane_gather`), then :func:`nh_membrane_gathered_force_hessian`."""
    return nh_membrane_gathered_force_hessian(nh_membrane_gather(element, corner, x, x_prev, data), dt)


@wp.func
def nh_membrane_pair_hessian(
    element: int, a: int, b: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
) -> wp.mat33:
    """The block ∂²E/∂x_a∂x_b of corners a, b of a PSD approximation of the element Hessian (the
    multilevel Hessian). The exact Hessian splits into an in-plane and a normal part (∂²J couples
    no in-plane move with a normal one; ∂J and the damping's Gauss–Newton terms lie in the plane).
    In the plane it is :func:`_pair_hessian`'s (the indefinite in-plane part of s ∂²J and the
    damping's stress term dropped); along the normal the exact (d_aᵀ K d_b) n̂ n̂ᵀ (less the
    damping's stress term), K = A μ I + (s/J) Rᵀ FᵀF R (w = F R d), K clamped at its PSD part, where
    the block solve keeps A μ ‖d‖² + max(s, 0) ‖w‖²/J: near rest (s < 0) that is stiffer than the
    cloth is out of its plane, and a coarse correction of a bent cloth built on it moves too little
    (the 64×64 cloth with a 5 cm bump: 36 / 79 cycles to 1e-3 / 1e-4 with the block solve's normal
    term, 10 / 18 with this one; benchmarks/RESULTS.md, "Cloth family")."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return wp.mat33(0.0)
    Dm_inv = data.Dm_inv[element]
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    da = corner_weights(Dm_inv, a)
    db = corner_weights(Dm_inv, b)
    hessian = _pair_hessian(element, da, db, f0, f1, data, dt)
    normal = wp.cross(f0, f1)
    J = wp.length(normal)
    if J > 0.0:  # the normal part: exact, its 2×2 coefficient projected (docstring)
        normal = normal / J
        area = data.area[element]
        mu = area * data.materials[element, 0]
        s = area * (data.materials[element, 1] + data.materials[element, 0]) * (J - 1.0) - mu
        c00 = wp.dot(f0, f0)
        c01 = wp.dot(f0, f1)
        c11 = wp.dot(f1, f1)
        rcr = wp.mat22(c11, -c01, -c01, c00)  # Rᵀ FᵀF R: w = F R d
        eye = wp.identity(n=2, dtype=float)
        K = mu * eye + (s / J) * rcr
        K_gn = mu * eye + (wp.max(s, 0.0) / J) * rcr  # the normal part of _pair_hessian
        hessian += wp.dot(da, (psd_part(K) - K_gn) * db) * wp.outer(normal, normal)
    return hessian


@wp.func
def nh_membrane_coarse_force_hessian(
    element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
):
    """−∂E/∂u and the block of ∂²E/∂u² of the move x_a += w_a u (the corner formula with Σ_a w_a d_a),
    and E."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return wp.vec3(0.0), wp.mat33(0.0), 0.0
    Dm_inv = data.Dm_inv[element]
    f0, f1, G = triangle_strain(
        x[data.indices[element, 0]], x[data.indices[element, 1]], x[data.indices[element, 2]], Dm_inv
    )
    f, h = _force_hessian_d(element, coarse_weights(Dm_inv, w), f0, f1, G, x_prev, data, dt)
    return f, h, _energy_of(element, f0, f1, G, x_prev, data, dt)


@wp.func
def nh_membrane_coarse_energy(
    element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TriangleData, dt: float
) -> float:
    """E of ``element`` after the move x_a += w_a u."""
    if data.materials[element, 0] == 0.0 and data.materials[element, 1] == 0.0:
        return 0.0
    f0, f1, G = moved_strain(element, w, u, x, data)
    return _energy_of(element, f0, f1, G, x_prev, data, dt)


# ---------------------------------------------------------------- float64 reference
# The same energy in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py);
# reference_block (the triangles that carry energy) is the StVK membrane's.


def _area_terms(F):
    """J = ‖f₀ × f₁‖, n̂ and ∂J/∂F = [f₁ × n̂, n̂ × f₀] (n, 3, 2) of F (n, 3, 2)."""
    f0, f1 = F[:, :, 0], F[:, :, 1]
    cross = np.cross(f0, f1)
    J = norm(cross)
    normal = cross / np.where(J > 0.0, J, 1.0)[:, None]
    dJ = np.stack([np.cross(f1, normal), np.cross(normal, f0)], axis=2)
    return J, normal, dJ


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """Neo-Hookean membrane: E = A (μ (½‖F‖² − J) + ½ λ' (J − 1)²) + (2 k_d A / h) ‖G − Gᵗ‖²_F."""
    prev = strain_prev(X_prev, data) if prev is None else prev
    inv_dm, area = data["inv_dm"], data["area"]
    mu, lam_p, kd = data["mu"], data["lam"] + data["mu"], data["damping"]
    F = deformation(X, inv_dm)
    J, _, dJ = _area_terms(F)
    dG = green_strain(F) - prev["strain"]
    norm_F = norm(F, (1, 2))
    c_damp = 2.0 * kd * area / dt
    energy = area * (mu * (0.5 * norm_F**2 - J) + 0.5 * lam_p * (J - 1.0) ** 2) + c_damp * norm(dG, (1, 2)) ** 2
    P = (area * mu)[:, None, None] * F + (area * (lam_p * (J - 1.0) - mu))[:, None, None] * dJ
    P += (2.0 * c_damp)[:, None, None] * (F @ dG)
    terms = Terms(energy, corner_gradient(P @ np.swapaxes(inv_dm, 1, 2)))
    if scales:
        g_abs = 0.5 * (norm_F**2 + math.sqrt(2.0))
        gt_abs = 0.5 * (prev["norm_F"] ** 2 + math.sqrt(2.0))
        terms.energy_scale = (
            area * (mu * (0.5 * norm_F**2 + J) + 0.5 * lam_p * (J + 1.0) ** 2) + c_damp * (g_abs + gt_abs) ** 2
        )
        p_abs = area * (mu * norm_F + (lam_p * (J + 1.0) + mu) * norm(dJ, (1, 2)))
        p_abs += 2.0 * c_damp * norm_F * (g_abs + gt_abs)
        terms.gradient_scale = norm(inv_dm, (1, 2)) * p_abs
    return terms


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    """Exact ∂²E/∂x² (n, 9, 9) from the directional derivative of P = ∂E/∂F."""
    inv_dm, area = data["inv_dm"], data["area"]
    mu, lam_p, kd = data["mu"], data["lam"] + data["mu"], data["damping"]
    F = deformation(X, inv_dm)
    f0, f1 = F[:, :, 0], F[:, :, 1]
    J, normal, dJ = _area_terms(F)
    inv_J = 1.0 / np.where(J > 0.0, J, 1.0)
    Ft = np.swapaxes(F, 1, 2)
    c_damp = (2.0 * (2.0 * kd * area / dt))[:, None, None]  # S_d = c_damp (G − Gᵗ)
    S_d = c_damp * (green_strain(F) - prev["strain"])
    c_mu = (area * mu)[:, None, None]
    c_lam = area * lam_p
    c_s = (area * (lam_p * (J - 1.0) - mu))[:, None, None]

    def stress_derivative(E):
        e0, e1 = E[:, 0], E[:, 1]
        d_cross = np.cross(e0, f1) + np.cross(f0, e1)
        d_J = np.sum(normal * d_cross, axis=1)
        d_normal = (d_cross - normal * d_J[:, None]) * inv_J[:, None]
        d_dJ = np.stack(
            [np.cross(e1, normal) + np.cross(f1, d_normal), np.cross(d_normal, f0) + np.cross(normal, e0)], 2
        )
        dP = c_mu * E + (c_lam * d_J)[:, None, None] * dJ + c_s * d_dJ
        return dP + E @ S_d + F @ (c_damp * 0.5 * (E.T @ F + Ft @ E))

    return chain_stress_hessian(F, inv_dm, stress_derivative)


reference_prev = strain_prev
