"""Float64 ground truth for accuracy: a projected-Newton minimizer of the implicit-Euler step.

One implicit-Euler step of size ``h`` [s] from (xᵗ, vᵗ) is the minimizer of

    G(x) = Σ_i m_i / (2h²) ‖x_i − y_i‖² + Σ_e E_e(x),
    y_i  = xᵗ_i + h vᵗ_i + h² (g_world(i) + f_ext,i / m_i)

over the free particles.  A particle is fixed when ``particle_mass == 0`` or its
``ParticleFlags.ACTIVE`` bit is clear; it stays at x_i = xᵗ_i (its velocity is ignored, as in
Newton's SolverVBD and in :class:`newton_vbd.SolverVBD`), and is not an unknown.  The element
energies E_e (springs, membranes — Neo-Hookean or StVK, as ``membrane`` says, the
solver's ``VBDConfig.membrane`` —, dihedral bending, stable Neo-Hookean tets, each with its
damping potential) are exactly those of :mod:`newton_vbd.energies`.  Rows that carry no
energy are dropped: triangles and tets with μ = λ = 0, bending rows with an opposite
vertex −1 or with stiffness = damping = 0.

Particle–shape contacts (:class:`ShapeContacts`, e.g. :meth:`ShapeContacts.from_solver`, the
contacts a :class:`newton_vbd.SolverVBD` step gathered) add the energies of
:mod:`newton_vbd.energies.contact` for the contact set held fixed over the step: penalty,
approach damping and friction. Friction's normal force λ is lagged (IPC): :func:`solve`
minimizes G with λ held, re-evaluates λ = k_c d at the minimizer and repeats until λ is
unchanged, so x* satisfies the block solve's equations with λ = k_c d(x*). Damping and
friction act where λ > 0 (held with it, which keeps G smooth; the block solve switches them
with d > 0, the same set at the fixed point).
Self-contact pairs are not modelled here.

Everything is NumPy float64 and vectorized over elements; the Newton loop is
:func:`solve`: analytic per-element Hessians, each projected to PSD, a sparse direct
solve (preconditioned CG on large systems), and an Armijo line search on G.
The metrics :func:`relative_loss`, :func:`relative_residual` and :func:`position_error`
measure an approximate step against the minimizer x*.  SI units throughout.

Modules: :mod:`.contacts` (:class:`ShapeContacts`), :mod:`.problem` (:class:`StepProblem`),
:mod:`.solve` (:func:`solve`, :func:`minimize`, :func:`reference_step`, :func:`step_trajectory`),
:mod:`.metrics`, :mod:`.sensitivity` (:class:`Rollout`: float64 finite differences of a loss on
a rollout, the gradient oracle); everything public is importable from ``newton_vbd.reference``.
"""

from ..energies.bending import dihedral_angle, wrap_angle
from .contacts import ReferenceConvergenceError, ShapeContacts
from .metrics import position_error, relative_loss, relative_residual
from .problem import (
    ENERGY_ROUNDOFF,
    EPS,
    GRADIENT_ROUNDOFF,
    HESSIAN_CHUNK,
    Evaluation,
    StepProblem,
)
from .sensitivity import FD_RELATIVE_STEP, FD_STEP, Rollout
from .solve import (
    ARMIJO_C,
    CG_MIN_RTOL,
    DIRECT_SOLVE_MAX_DOFS,
    FRICTION_LAG_LOOSE,
    FRICTION_LAG_MAX,
    FRICTION_LAG_RELAX,
    FRICTION_LAG_RTOL,
    MIN_STEP,
    ReferenceResult,
    minimize,
    reference_step,
    solve,
    step_trajectory,
)

__all__ = [
    "ARMIJO_C",
    "CG_MIN_RTOL",
    "DIRECT_SOLVE_MAX_DOFS",
    "ENERGY_ROUNDOFF",
    "EPS",
    "FD_RELATIVE_STEP",
    "FD_STEP",
    "FRICTION_LAG_LOOSE",
    "FRICTION_LAG_MAX",
    "FRICTION_LAG_RELAX",
    "FRICTION_LAG_RTOL",
    "GRADIENT_ROUNDOFF",
    "HESSIAN_CHUNK",
    "MIN_STEP",
    "Evaluation",
    "ReferenceConvergenceError",
    "ReferenceResult",
    "Rollout",
    "ShapeContacts",
    "StepProblem",
    "dihedral_angle",
    "minimize",
    "position_error",
    "reference_step",
    "relative_loss",
    "relative_residual",
    "solve",
    "step_trajectory",
    "wrap_angle",
]
