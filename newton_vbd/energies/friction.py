"""Smoothed Coulomb friction of a contact (paper Sec. 3.6, after IPC, Li et al. 2020).

A contact with unit normal n, normal force λ and friction coefficient μ resists the tangential
part u = (I − nnᵀ) Δ of the relative displacement Δ of its two sides since the step start:

    D(u) = μ λ f₀(‖u‖),   −∂D/∂u = −μ λ f₁(‖u‖) u / ‖u‖

with IPC's C¹ mollifier of the slip-speed threshold ε_u = ε_v h (``friction_epsilon`` · dt):

    f₁(y) = 2y/ε_u − y²/ε_u²  (y < ε_u),   1  (y ≥ ε_u)
    f₀(y) = −y³/(3ε_u²) + y²/ε_u + ε_u/3  (y < ε_u),   y  (y ≥ ε_u)      (f₀′ = f₁)

λ is lagged: the caller evaluates it from the contact energy (λ = k_c d) and it is held
constant when differentiating, and the Hessian is μλ f₁(‖u‖)/‖u‖ (I − nnᵀ) without the term
that differentiates ‖u‖ (PSD; exact for the radial-free part). At u = 0 the Hessian is the
static stiffness 2μλ/ε_u (I − nnᵀ), the limit of f₁(y)/y.

Static friction: below the Coulomb limit a contact carrying the tangential load W settles at
f₁(‖u‖) = W/(μλ) < 1, i.e. it slips ‖u‖ = ε_u (1 − √(1 − W/(μλ))) per step; a sticking
contact therefore creeps at less than ε_v (1 − √(1 − W/(μλ))) < ε_v [m/s].
"""

import warp as wp


@wp.func
def _f1_over_y(y: float, eps_u: float) -> float:
    if y >= eps_u:
        return 1.0 / y
    return (2.0 - y / eps_u) / eps_u


@wp.func
def _f0(y: float, eps_u: float) -> float:
    if y >= eps_u:
        return y
    return y * y * (1.0 / eps_u - y / (3.0 * eps_u * eps_u)) + eps_u / 3.0


@wp.func
def friction_energy(mu: float, normal_force: float, n: wp.vec3, displacement: wp.vec3, eps_u: float) -> float:
    """D = μλ f₀(‖u‖) [J] of the tangential part u of ``displacement`` (relative, since step start)."""
    if mu <= 0.0 or normal_force <= 0.0:
        return 0.0
    u = displacement - wp.dot(n, displacement) * n
    return mu * normal_force * _f0(wp.length(u), eps_u)


@wp.func
def friction_force_hessian(mu: float, normal_force: float, n: wp.vec3, displacement: wp.vec3, eps_u: float):
    """−∂D/∂Δ and the lagged PSD Hessian μλ f₁(‖u‖)/‖u‖ (I − nnᵀ)."""
    if mu <= 0.0 or normal_force <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    u = displacement - wp.dot(n, displacement) * n
    scale = mu * normal_force * _f1_over_y(wp.length(u), eps_u)
    return -scale * u, scale * (wp.identity(n=3, dtype=float) - wp.outer(n, n))
