"""Particle–body attachments in the float64 reference (:mod:`newton_vbd.energies.attachment`).

A soft attachment of stiffness k and damping k_d adds to the step

    E = ½ k ‖C‖² + k_d / (2h) ‖C − C₀‖²,   C = x_p − P,   C₀ = x_pᵗ − Pᵗ,

with P = X_b(t + h) p_local the anchor at the body's step-end pose and Pᵗ = X_b(t) p_local at its
start: ∇ₓ E = k C + k_d/h (C − C₀) at the particle, Hessian (k + k_d/h) I. A hard one (k = +inf)
holds its particle at P: the reference takes that particle out of the unknowns, at P (what the
solver's augmented Lagrangian converges to).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SoftAttachments:
    """The soft attachments of one step."""

    particle: np.ndarray
    """(M,) particle index."""
    anchor: np.ndarray
    """(M, 3) P [m]."""
    anchor_start: np.ndarray
    """(M, 3) Pᵗ [m]."""
    stiffness: np.ndarray
    """(M,) k [N/m]."""
    damping: np.ndarray
    """(M,) k_d [N·s/m]."""

    @property
    def count(self) -> int:
        return int(self.particle.shape[0])

    def terms(self, x: np.ndarray, x_prev: np.ndarray, dt: float):
        """(energy (M,) [J], gradient at the particle (M, 3) [N], Hessian scale (M,) [N/m], gradient
        summand size (M,) [N]) at ``x``."""
        C = x[self.particle] - self.anchor
        D = C - (x_prev[self.particle] - self.anchor_start)
        kd_h = self.damping / dt
        energy = 0.5 * self.stiffness * np.sum(C * C, axis=1) + 0.5 * kd_h * np.sum(D * D, axis=1)
        gradient = self.stiffness[:, None] * C + kd_h[:, None] * D
        size = np.linalg.norm(x[self.particle], axis=1) + np.linalg.norm(self.anchor, axis=1)
        start = np.linalg.norm(x_prev[self.particle], axis=1) + np.linalg.norm(self.anchor_start, axis=1)
        return energy, gradient, self.stiffness + kd_h, self.stiffness * size + kd_h * (size + start)

    def scatter(self, n: int, values: np.ndarray) -> np.ndarray:
        """Per-attachment ``values`` (M, …) summed onto their particles: (n, …)."""
        out = np.zeros((n, *values.shape[1:]))
        np.add.at(out, self.particle, values)
        return out
