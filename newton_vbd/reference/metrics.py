"""Accuracy metrics of an approximate step against the minimizer x*: each is 1 at the start x₀ and 0 at x*."""

from __future__ import annotations

import math

import numpy as np

from ..energies.float64 import dot, norm
from .problem import StepProblem


def relative_loss(problem: StepProblem, x: np.ndarray, x0: np.ndarray, x_star: np.ndarray) -> float:
    """(G(x) − G(x*)) / (G(x₀) − G(x*)); x₀ must not be a minimizer."""
    return problem.energy_difference(x, x_star) / problem.energy_difference(x0, x_star)


def relative_residual(problem: StepProblem, x: np.ndarray, x0: np.ndarray) -> float:
    """‖∇G(x)‖ / ‖∇G(x₀)‖ over the free DoFs."""
    return float(norm(problem.gradient(x).reshape(-1)) / norm(problem.gradient(x0).reshape(-1)))


def position_error(problem: StepProblem, x: np.ndarray, x0: np.ndarray, x_star: np.ndarray) -> float:
    """‖x − x*‖_M / ‖x₀ − x*‖_M, ‖u‖²_M = Σ_free m_i ‖u_i‖²."""

    def mass_norm(u):
        u = np.asarray(u, dtype=np.float64)[problem.free]
        return math.sqrt(float(np.sum(problem.mass[problem.free] * dot(u, u))))

    return mass_norm(np.asarray(x) - x_star) / mass_norm(np.asarray(x0) - x_star)
