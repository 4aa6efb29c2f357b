"""NumPy float64 pieces shared by the element kinds' reference terms (:mod:`newton_vbd.reference`).

Each energy file (``spring.py``, ``membrane.py``, ``bending.py``, ``tet.py``) holds, next to its
float32 Warp functions, the same energy in float64 NumPy, vectorized over elements:

    reference_block(model, rows) -> ElementBlock     the rows that carry energy, float64 parameters
    reference_prev(X_prev, data) -> dict             step-start quantities the damping needs
    reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms
    reference_hessian(X, data, prev, dt) -> (n, 3c, 3c) analytic Hessian

Element energies.  ``_<kind>_terms(X, X_prev, data, dt, prev=None, scales=True)`` takes the
corner positions X, X_prev (n, corners, 3) and the element parameters ``data`` (float64
arrays over the n elements) and returns a :class:`Terms`.  ``prev`` holds the
quantities of X_prev that the damping needs (``_<kind>_prev``), precomputed once per step.
The scales are sums of |summands| before cancellation: eps·scale bounds the rounding
error of the energy and of each corner's gradient (None unless ``scales``).





Element Hessians (n, 3c, 3c), DoF = 3·corner + axis, all analytic.  For the F = Ds Dm⁻¹
energies ∂²E/∂x² = Bᵀ (∂P/∂F) B with P = ∂E/∂F and ∂F_aj/∂x_cb = δ_ab b_cj,
b = [−1ᵀDm⁻¹; Dm⁻¹]; ∂P/∂F is built column by column from the directional derivative dP[E].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Terms:
    energy: np.ndarray
    """(n,) [J]"""
    gradient: np.ndarray
    """(n, corners, 3) ∂E/∂x [N]"""
    energy_scale: np.ndarray | None = None
    """(n,) [J]"""
    gradient_scale: np.ndarray | None = None
    """(n,) [N], per corner"""


def norm(a: np.ndarray, axes=-1) -> np.ndarray:
    return np.sqrt(np.sum(a * a, axis=axes))


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def corner_gradient(H: np.ndarray) -> np.ndarray:
    """Corner gradients (n, k+1, 3) from H = ∂E/∂Ds (n, 3, k): x₀ gets −Σ columns."""
    cols = np.swapaxes(H, 1, 2)
    return np.concatenate([-np.sum(cols, axis=1, keepdims=True), cols], axis=1)


def deformation(X: np.ndarray, inv_dm: np.ndarray) -> np.ndarray:
    """F = Ds Dm⁻¹ with Ds columns x_c − x₀ (c ≥ 1)."""
    ds = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)
    return ds @ inv_dm


def green_strain(F: np.ndarray) -> np.ndarray:
    """G = ½(FᵀF − I)."""
    return 0.5 * (np.swapaxes(F, 1, 2) @ F - np.eye(F.shape[-1]))


def strain_prev(X_prev, data) -> dict:
    F_prev = deformation(X_prev, data["inv_dm"])
    return {"strain": green_strain(F_prev), "norm_F": norm(F_prev, (1, 2))}


def chain_stress_hessian(F, inv_dm, stress_derivative) -> np.ndarray:
    """Bᵀ (∂P/∂F) B from ``stress_derivative(E) = dP[E]`` (n, 3, k) for constant E (3, k)."""
    n, _, k = F.shape
    dP_dF = np.empty((n, 3, k, 3, k))
    for a in range(3):
        for j in range(k):
            E = np.zeros((3, k))
            E[a, j] = 1.0
            dP_dF[:, :, :, a, j] = stress_derivative(E)
    b = np.concatenate([-np.sum(inv_dm, axis=1, keepdims=True), inv_dm], axis=1)  # (n, k+1, k)
    H = np.einsum("ncj,najel,ndl->ncade", b, dP_dF, b, optimize=True)
    return H.reshape(n, 3 * (k + 1), 3 * (k + 1))


def skew(a: np.ndarray) -> np.ndarray:
    """[a]× (n, 3, 3), [a]× b = a × b."""
    z = np.zeros(a.shape[0])
    return np.stack(
        [np.stack([z, -a[:, 2], a[:, 1]], 1), np.stack([a[:, 2], z, -a[:, 0]], 1), np.stack([-a[:, 1], a[:, 0], z], 1)],
        axis=1,
    )


@dataclass
class ElementBlock:
    """The elements of one kind that carry energy: vertex indices and float64 parameters.

    ``data`` keys (arrays over the n elements, SI units):
    springs ``rest_length, stiffness, damping``; triangles ``inv_dm`` (n, 2, 2), ``area, mu,
    lam, damping``; bending ``rest_angle, rest_length, stiffness, damping``; tets ``inv_dm``
    (n, 3, 3), ``volume`` (= 1 / (6 det Dm⁻¹)), ``mu, lam, damping``.
    """

    indices: np.ndarray
    """(n, corners) vertex indices (bending: o₀, o₁, v₀, v₁)."""
    data: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def count(self) -> int:
        return int(self.indices.shape[0])

    def subset(self, mask: np.ndarray) -> ElementBlock:
        return ElementBlock(self.indices[mask], {k: v[mask] for k, v in self.data.items()})


def np64(array, shape=None) -> np.ndarray:
    out = np.asarray(array.numpy() if hasattr(array, "numpy") else array, dtype=np.float64)
    return out.reshape(shape) if shape is not None else out
