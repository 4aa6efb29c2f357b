"""Gradients through the VBD step: the implicit adjoint of the converged minimizer (issue 21).

A converged step is x* = argmin_x G(x; θ), so r(x*; θ) = ∇ₓG = 0 and, by the implicit function
theorem, dx*/dθ = −H⁻¹ ∂r/∂θ with H = ∂²G/∂x² the step's Hessian. For a loss L on x* the
backward is one linear solve and one contraction,

    H λ = ∂L/∂x*,     ∂L/∂θ = −λᵀ ∂r/∂θ,

with no tape through the sweeps (which overwrite x in place and would be slow and memory hungry
to unroll). Both H λ products and the contraction are Warp's adjoint of one per-vertex residual
kernel (:mod:`.residual`); the solve is block-Jacobi preconditioned CG on the device (:mod:`.cg`);
:mod:`.step` records it on the user's ``wp.Tape`` in the step's place.

What is differentiated: every element kind's energy (springs, membranes, bending, tets, with their
damping), inertia (so xᵗ, vᵗ, gravity, f_ext and masses), particle–shape and self-contact
penalties, approach damping and friction, particle–body attachments on kinematic or static bodies
(soft: their stiffness and damping; hard: the particle held at the anchor), and kinematic bodies'
poses and velocities through the shape contacts, the attachments' anchors and their own motion
(:mod:`.bodies`). A step that adaptive substeps split is the kept substeps' adjoints in reverse
(:class:`.step.SubstepRecords`). Held at the step start, as the forward holds them: the contact set
(which records exist). Each contact's normal and shape point are the collision pipeline's functions of
the step's input state where it detected them from it (:mod:`.records`: spheres, boxes, capsules,
planes; ``VBDConfig.adjoint_contact_records``), else held. Friction's normal force λ_c = k_c d(x*) is
the one the converged step satisfies, and it is differentiated: holding it (the block solve's lag)
would drop dλ_c/dθ, which on a sliding cube is most of the gradient (measured: 2.4× off in ∂L/∂μ).
With it, J = ∂r/∂x is not symmetric, and the
adjoint solve is BiCGSTAB on Jᵀ (CG on H when the scene has no contacts).
"""

from __future__ import annotations

import warp as wp

from .residual import make_residual_kernel, term_names
from .step import StepAdjoint

__all__ = ["StepAdjoint", "active_tape", "make_residual_kernel", "suspended_tape", "term_names"]


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` being recorded, or ``None`` (Warp keeps it on its runtime while ``with tape:``)."""
    runtime = wp._src.context.runtime
    return getattr(runtime, "tape", None) if runtime is not None else None


class suspended_tape:  # noqa: N801 (a context manager, named as one)
    """``with suspended_tape(tape):`` launches are not recorded on ``tape`` (the forward sweeps)."""

    def __init__(self, tape: wp.Tape):
        self.tape = tape

    def __enter__(self):
        wp._src.context.runtime.tape = None
        return self.tape

    def __exit__(self, *exc):
        wp._src.context.runtime.tape = self.tape
        return False
