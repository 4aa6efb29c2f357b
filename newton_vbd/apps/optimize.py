"""A small BFGS for the gradient examples: one :meth:`BFGS.step` is one optimizer iteration.

The examples fit a handful of parameters (two moduli, a velocity) by gradients through
``SolverVBD.step`` (:mod:`newton_vbd.adjoint`). Each evaluation is a rollout recorded on a
``wp.Tape`` and its backward, so the optimizer must be frugal with evaluations and steppable (the
Newton ``Example`` contract calls ``step()`` once per frame). Quasi-Newton BFGS on the inverse
Hessian (Nocedal & Wright, *Numerical Optimization*, 2nd ed., Alg. 6.1 and eq. 6.17) with a
backtracking Armijo line search (Alg. 3.1) does that in a few dozen lines: with two or three
parameters its curvature model is complete after as many iterations, which is what makes a long
narrow valley (the bulk modulus of a bending beam) cheap to follow.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

ARMIJO = 1.0e-4
"""Sufficient decrease: accept f(p + t d) ≤ f(p) + ARMIJO · t · ∇fᵀd (the usual c₁)."""

BACKTRACKS = 12
"""Most step halvings of one line search (t ≥ 2⁻¹² of the first trial)."""


class BFGS:
    """Minimize ``f`` over a parameter vector by BFGS with a backtracking line search.

    ``evaluate(p) -> (f, ∇f)`` is one forward and one backward. ``max_step`` bounds the first
    trial step's largest component (in the units of ``p``; for log-parameters, ``log 3`` means at
    most a factor 3 per iteration): the first iteration has no curvature yet and moves that far
    along −∇f; later ones take the quasi-Newton step, clipped to it. The inverse Hessian starts
    at (yᵀs / yᵀy) I after the first step (eq. 6.20) and is updated only where yᵀs > 0, which
    keeps it positive definite without a Wolfe curvature search. ``xtol``: an accepted step whose
    largest component is below it ends the run (for log-parameters, 1e-4 is a 0.01 % change).
    """

    def __init__(
        self, evaluate: Callable[[np.ndarray], tuple[float, np.ndarray]], p0, max_step: float = 1.0, xtol: float = 1e-4
    ):
        self.evaluate = evaluate
        self.max_step = float(max_step)
        self.xtol = float(xtol)
        self.p = np.asarray(p0, dtype=np.float64).copy()
        self.evaluations = 0
        self.iterations = 0
        self.converged = False
        """Set when an accepted step moved no component by more than ``xtol``, a line search found no
        decrease (the loss is at its float32 floor) or ∇f = 0."""
        self.f, self.g = self._evaluate(self.p)
        self.h = None  # the inverse Hessian, from the first pair (s, y) on

    def _evaluate(self, p):
        self.evaluations += 1
        f, g = self.evaluate(p)
        return float(f), np.asarray(g, dtype=np.float64)

    def direction(self) -> np.ndarray:
        """The trial step d (before the line search), clipped to ``max_step`` in its largest component."""
        d = -self.g if self.h is None else -self.h @ self.g
        largest = np.max(np.abs(d))
        if self.h is None or largest > self.max_step:
            d = d * (self.max_step / largest)
        return d

    def step(self) -> bool:
        """One iteration: line search along :meth:`direction`, then the BFGS update. Returns
        whether the parameters moved (``False`` once :attr:`converged`)."""
        if self.converged:
            return False
        if not np.any(self.g):
            self.converged = True
            return False
        d = self.direction()
        slope = float(self.g @ d)
        t = 1.0
        for _ in range(BACKTRACKS + 1):
            p = self.p + t * d
            f, g = self._evaluate(p)
            if np.isfinite(f) and f <= self.f + ARMIJO * t * slope:
                break
            t *= 0.5
        else:
            self.converged = True
            return False
        s, y = p - self.p, g - self.g
        sy = float(s @ y)
        if sy > 1.0e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            if self.h is None:
                self.h = (sy / float(y @ y)) * np.eye(len(s))
            rho = 1.0 / sy
            v = np.eye(len(s)) - rho * np.outer(s, y)
            self.h = v @ self.h @ v.T + rho * np.outer(s, s)
        self.p, self.f, self.g = p, f, g
        self.iterations += 1
        self.converged = bool(np.max(np.abs(s)) < self.xtol)
        return True
