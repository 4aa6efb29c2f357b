"""The gradient examples' BFGS (newton_vbd.apps.optimize) against closed-form minimizers."""

import numpy as np

from newton_vbd.apps.optimize import BFGS

TOLERANCE = 1e-6
"""Distance to the known minimizer after convergence (float64 arithmetic, xtol 1e-8)."""


def test_bfgs_minimizes_an_ill_conditioned_quadratic():
    """Curvatures 1 and 1e4 (the K valley of fit_moduli in miniature): the minimizer A⁻¹b in a few iterations."""
    a = np.array([[1.0e4, 30.0], [30.0, 1.0]])
    b = np.array([1.0, 2.0])
    opt = BFGS(lambda p: (0.5 * p @ a @ p - b @ p, a @ p - b), [3.0, -4.0], max_step=1.0, xtol=1e-8)
    for _ in range(60):
        opt.step()
    assert opt.converged
    assert np.linalg.norm(opt.p - np.linalg.solve(a, b)) < TOLERANCE
    assert opt.iterations <= 30, f"{opt.iterations} iterations on a 2-D quadratic"


def test_bfgs_minimizes_rosenbrock_and_never_raises_the_loss():
    def rosenbrock(p):
        x, y = p
        f = (1.0 - x) ** 2 + 100.0 * (y - x * x) ** 2
        return f, np.array([-2.0 * (1.0 - x) - 400.0 * x * (y - x * x), 200.0 * (y - x * x)])

    opt = BFGS(rosenbrock, [-1.2, 1.0], max_step=0.5, xtol=1e-10)
    losses = [opt.f]
    for _ in range(200):
        if opt.step():
            losses.append(opt.f)
    assert np.all(np.diff(losses) <= 0.0)
    assert np.linalg.norm(opt.p - 1.0) < TOLERANCE
    assert opt.evaluations >= opt.iterations + 1
