"""The projected-Newton minimizer of the float64 step (:func:`solve`) and step helpers."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..config import VBDConfig
from ..energies.float64 import norm
from .contacts import ReferenceConvergenceError
from .problem import StepProblem

ARMIJO_C = 1.0e-4
"""Sufficient-decrease constant of the backtracking line search."""

MIN_STEP = 2.0**-40
"""Smallest line-search step before the Newton iteration gives up."""

DIRECT_SOLVE_MAX_DOFS = 20_000
"""Largest system (free DoFs) that ``solve(linear_solver="auto")`` factorizes; beyond it
SuperLU's fill makes preconditioned CG faster (see :func:`solve`)."""

CG_MIN_RTOL = 1.0e-12
"""Tightest CG relative residual asked for (float64 CG stagnates near 1e-14)."""


FRICTION_LAG_RTOL = 1.0e-5
"""Lagged friction: stop re-solving when max |Δλ| ≤ this × max λ between two solves."""

FRICTION_LAG_MAX = 30
"""Most re-solves for the lagged friction normal force."""

FRICTION_LAG_LOOSE = 1.0e3
"""While λ is still being lagged, each solve stops at this multiple of the final gradient target."""

FRICTION_LAG_RELAX = 3
"""From this re-solve on, λ is averaged with its previous value (a contact at the edge of its
active set otherwise flips on and off between re-solves)."""


@dataclass
class ReferenceResult:
    """Outcome of :func:`solve`."""

    x: np.ndarray
    """Minimizer x* (N, 3) [m], fixed rows at xᵗ."""
    iterations: int
    """Newton iterations taken."""
    gradient_norm: float
    """‖∇G(x*)‖ [N]."""
    relative_gradient: float
    """‖∇G(x*)‖ / ‖∇G(x_init)‖ (0 when ∇G(x_init) = 0)."""
    converged: bool
    """Whether the stopping test held (always True unless ``raise_on_failure=False``)."""
    initial_gradient_norm: float = 0.0
    """‖∇G(x_init)‖ [N]."""
    gradient_floor: float = 0.0
    """Rounding floor of ‖∇G‖ at x* [N] (see :meth:`StepProblem.gradient_floor`)."""


def _block_jacobi(K: sp.csr_matrix) -> sp.bsr_matrix:
    """Inverse of the 3×3 diagonal blocks of K, as a preconditioner."""
    B = K.tobsr(blocksize=(3, 3))
    nb = B.shape[0] // 3
    rows = np.repeat(np.arange(nb), np.diff(B.indptr))
    diag = np.zeros((nb, 3, 3))
    on_diag = rows == B.indices
    diag[rows[on_diag]] = B.data[on_diag]
    return sp.bsr_matrix((np.linalg.inv(diag), np.arange(nb), np.arange(nb + 1)), shape=K.shape)


def _solve_spd(K: sp.csr_matrix, b: np.ndarray, method: str, forcing: float) -> np.ndarray:
    """Newton direction: K d = b for SPD K.

    ``direct``: sparse LU in symmetric mode (no pivoting, minimum-degree ordering of Kᵀ + K),
    checked by its residual, else falls through to CG.  ``cg``: block-Jacobi preconditioned
    CG to relative residual ``forcing`` (inexact Newton).
    """
    if method == "direct":
        try:
            lu = spla.splu(
                K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
            )
            d = lu.solve(b)
            if np.all(np.isfinite(d)) and norm(K @ d - b) <= 1.0e-8 * norm(b):
                return d
        except (RuntimeError, MemoryError):
            pass
        forcing = CG_MIN_RTOL
    d, _ = spla.cg(K, b, rtol=max(forcing, CG_MIN_RTOL), atol=0.0, maxiter=10 * K.shape[0], M=_block_jacobi(K))
    return d


def solve(
    problem: StepProblem,
    x_init: np.ndarray | None = None,
    rtol: float = 1.0e-10,
    max_iterations: int = 200,
    linear_solver: str = "auto",
    raise_on_failure: bool = True,
) -> ReferenceResult:
    """Minimize G by projected Newton (:func:`minimize`); with friction contacts, lagged.

    With particle–shape contacts, λ starts at k_c max(d(x_init), 0) and each
    minimization is followed by λ = k_c max(d(x*), 0) (averaged with the last λ after
    FRICTION_LAG_RELAX re-solves) until λ changes by at most FRICTION_LAG_RTOL · max λ (at most
    FRICTION_LAG_MAX solves, each from the last x*, loose until λ settles, then one to the
    target rtol · ‖∇G(x_init)‖).
    ``result.iterations`` counts the Newton iterations of all solves.
    """
    contacts = problem.contacts
    if contacts is None or not contacts.count:
        return minimize(problem, x_init, rtol, max_iterations, linear_solver, raise_on_failure)
    x = problem.constrain(problem.y if x_init is None else x_init)
    target = rtol * float(norm(problem.gradient(x).reshape(-1)))
    contacts = contacts.lagged(x, problem.x_prev, problem.dt)
    iterations = 0
    for lag in range(FRICTION_LAG_MAX):
        held = dataclasses.replace(problem, contacts=contacts)
        # While λ still moves, solve loosely; the solve after λ settled goes to the target.
        loose = lag < FRICTION_LAG_MAX - 1
        result = minimize(
            held,
            x,
            rtol,
            max_iterations,
            linear_solver,
            raise_on_failure,
            FRICTION_LAG_LOOSE * target if loose else target,
        )
        iterations += result.iterations
        x = result.x
        new = contacts.lagged(x, problem.x_prev, problem.dt)
        settled = np.abs(new.normal_force - contacts.normal_force).max(initial=0.0) <= (
            FRICTION_LAG_RTOL * new.normal_force.max(initial=0.0)
        )
        if lag >= FRICTION_LAG_RELAX:  # a contact on the edge of its active set can flip each lag: average
            new = dataclasses.replace(new, normal_force=0.5 * (new.normal_force + contacts.normal_force))
        contacts = new
        if settled:
            if loose:
                held = dataclasses.replace(problem, contacts=contacts)
                result = minimize(held, x, rtol, max_iterations, linear_solver, raise_on_failure, target)
                iterations += result.iterations
            break
    result.iterations = iterations
    return result


def minimize(
    problem: StepProblem,
    x_init: np.ndarray | None = None,
    rtol: float = 1.0e-10,
    max_iterations: int = 200,
    linear_solver: str = "auto",
    raise_on_failure: bool = True,
    gradient_target: float | None = None,
) -> ReferenceResult:
    """Minimize G (friction's λ held as given) by projected Newton with an Armijo line search.

    ``gradient_target`` [N], if given, replaces rtol · ‖∇G(x_init)‖ as the stopping target.

    Starts from ``x_init`` (default: y) with fixed rows held at xᵗ.
    Stops when ‖∇G(x)‖ ≤ max(rtol · ‖∇G(x_init)‖, gradient_floor(x)), the floor being the
    level where the float64 gradient is rounding noise (it binds only when rtol asks for
    more than float64 resolves, e.g. a start already at the minimizer).

    ``linear_solver``: ``direct`` (sparse LU of the projected Hessian), ``cg`` (inexact
    Newton: preconditioned CG to relative residual min(0.1, √(‖∇G‖/‖∇G(x_init)‖))) or
    ``auto`` (direct up to DIRECT_SOLVE_MAX_DOFS free DoFs).  The stopping test, hence the
    accuracy of x*, is the same for all three.

    Raises :class:`ReferenceConvergenceError` when ``max_iterations`` pass or the line
    search stalls, unless ``raise_on_failure`` is False.
    """
    if linear_solver == "auto":
        linear_solver = "direct" if 3 * problem.num_free <= DIRECT_SOLVE_MAX_DOFS else "cg"
    if linear_solver not in ("direct", "cg"):
        raise ValueError(f"linear_solver must be 'auto', 'direct' or 'cg', not {linear_solver!r}")
    x = problem.constrain(problem.y if x_init is None else x_init)
    free = problem.free
    point = problem.evaluate(x)
    g0_norm = float(norm(point.gradient.reshape(-1)))
    target = rtol * g0_norm if gradient_target is None else gradient_target
    iterations = 0
    failure = None
    while True:
        g_norm = float(norm(point.gradient.reshape(-1)))
        if g_norm <= max(target, point.gradient_floor):
            break
        if iterations >= max_iterations:
            failure = f"no convergence in {max_iterations} iterations"
            break
        iterations += 1
        g_free = point.gradient[free].reshape(-1)
        forcing = min(0.1, math.sqrt(g_norm / g0_norm))
        d_free = _solve_spd(problem.hessian(point.x), -g_free, linear_solver, forcing)
        slope = float(d_free @ g_free)
        if not slope < 0.0:
            d_free, slope = -g_free, -float(g_free @ g_free)
        d = np.zeros_like(point.x)
        d[free] = d_free.reshape(-1, 3)

        # A step whose change of G is below rounding is accepted if it lowers ‖∇G‖.
        alpha = 1.0
        while True:
            trial = problem.evaluate(point.x + alpha * d)
            change = problem.difference(trial, point)
            if np.isfinite(change) and change <= ARMIJO_C * alpha * slope:
                break
            if np.isfinite(change) and change <= point.energy_roundoff:
                if norm(trial.gradient.reshape(-1)) < g_norm:
                    break
            alpha *= 0.5
            if alpha < MIN_STEP:
                failure = f"line search stalled at ‖∇G‖ = {g_norm:.3e} N (floor {point.gradient_floor:.3e} N)"
                break
        if failure:
            break
        point = trial

    g_norm = float(norm(point.gradient.reshape(-1)))
    result = ReferenceResult(
        x=point.x,
        iterations=iterations,
        gradient_norm=g_norm,
        relative_gradient=g_norm / g0_norm if g0_norm > 0.0 else 0.0,
        converged=failure is None,
        initial_gradient_norm=g0_norm,
        gradient_floor=point.gradient_floor,
    )
    if failure and raise_on_failure:
        raise ReferenceConvergenceError(
            f"reference Newton solve failed: {failure}; target ‖∇G‖ ≤ {target:.3e} N "
            f"(rtol {rtol:g} × ‖∇G(x_init)‖ = {g0_norm:.3e} N)"
        )
    return result


def reference_step(
    model, state_in, dt: float, control=None, membrane: str = VBDConfig.membrane, **solve_kwargs
) -> tuple[StepProblem, ReferenceResult]:
    """Build the step problem of ``model`` at ``state_in`` (triangles: ``membrane``) and solve it
    (see :func:`solve`)."""
    problem = StepProblem.from_model(model, state_in, dt, control, membrane=membrane)
    return problem, solve(problem, **solve_kwargs)


def step_trajectory(
    model, state, dt: float, steps: int, control=None, membrane: str = VBDConfig.membrane, **solve_kwargs
) -> list[np.ndarray]:
    """Positions (N, 3) [m] after each of ``steps`` reference steps from ``state``.

    After a step ending at x the next starts from xᵗ = x, vᵗ = (x − xᵗ)/h; the external
    force ``state.particle_f`` is held for all steps.  The initial positions are not included.
    """
    problem = StepProblem.from_model(model, state, dt, control, membrane=membrane)
    positions = []
    for _ in range(steps):
        x = solve(problem, **solve_kwargs).x
        positions.append(x)
        problem = problem.next_step(x)
    return positions
