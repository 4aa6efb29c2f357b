"""Particle–body attachments (Newton's ``ModelBuilder.add_attachment_particle_body``).

Attachment a holds particle p at the point P = X_b p_local of body b (``body_point``, body frame),
with X_b the body's iterate: a dynamic body follows the particle and pulls it, a kinematic or
fixed one drags it along (its step-end pose). With C = x_p − P the gap and C₀ = x_pᵗ − Pᵗ the gap
at the step start (Pᵗ at the body's step-start pose), the attachment's energy in the step is

    soft (finite k):  E = ½ k ‖C‖² + k_d / (2h) ‖C − C₀‖²    (a spring and the damping of its rate)
    hard (k = +inf):  E = ½ ρ ‖C‖² + λ·C                      (augmented Lagrangian)

ρ [N/m] is this step's penalty and λ [N] (world) the multiplier, raised after every iteration
by the dual ascent λ ← λ + ρ C (:func:`newton_vbd.coupling.SoftRigidCoupling.update_multipliers`,
as the joints' in :mod:`newton_vbd.rigid.joints`). At its fixed point C = 0 and λ is the force the
particle exerts on the body; the particle feels −λ. A hard attachment ignores its damping, as
Newton's does. ρ is the effective mass of the two ends over a step,

    ρ = κ / (h² (w_p + w_b)),   w = 1/m of a solved end, 0 of a fixed or kinematic one,

(κ = ``VBDConfig.attachment_penalty``) at the step start: stiff enough that the gap closes in a
few iterations, soft enough not to dominate either end's block solve. The masses of the two ends
misjudge a chain (a light body between a pin and a heavy particle), so after each multiplier
update ρ grows by β ‖C‖ (``attachment_penalty_growth``, AVBD's ramp) up to the heavier solved
end's mass over a step (``attachment_penalty_max`` times its start against a fixed end). λ
carries over to the next step (``VBDConfig.attachment_multiplier_warm_start``), so a loaded
attachment starts the step with its load; ρ starts again from the masses.

E depends on x_p − P only, so the particle's block gets f = −∂E/∂x_p with the exact, PSD
Hessian (k + k_d/h) I or ρ I, and the body takes −f at P with the same 3×3 block
(:func:`newton_vbd.coupling.body_add_point_force`), as a particle–shape contact does.

Signatures follow the contact energies (habit 2): ``attachment_force_hessian(a, corner, x,
x_prev, data, dt)`` and ``attachment_energy(a, corner, p, x, x_prev, data, dt)`` with ``a`` the
attachment and ``corner`` 0 (its particle, replaced by ``p`` in the energy) or −1 (none).
"""

import warp as wp

from ..types import ContactData


@wp.func
def attachment_force_hessian(
    a: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
):
    """−∂E/∂x_p and ∂²E/∂x_p² of attachment ``a`` at ``x`` (``corner`` is 0: its one particle);
    zero when it is disabled."""
    att = data.attachments
    if not att.enabled[a]:
        return wp.vec3(0.0), wp.mat33(0.0)
    C = x[att.particle[a]] - att.anchor[a]
    k = att.stiffness[a]
    if wp.isinf(k):
        rho = att.rho[a]
        return -(rho * C + att.multiplier[a]), rho * wp.identity(n=3, dtype=float)
    kd_h = att.damping[a] / dt
    C0 = x_prev[att.particle[a]] - att.anchor_start[a]
    return -(k * C + kd_h * (C - C0)), (k + kd_h) * wp.identity(n=3, dtype=float)


@wp.func
def attachment_energy(
    a: int, corner: int, p: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: ContactData, dt: float
) -> float:
    """E of attachment ``a`` with its particle at ``p`` (``corner`` 0) or at ``x`` (``corner`` −1)."""
    att = data.attachments
    if not att.enabled[a]:
        return 0.0
    xp = x[att.particle[a]]
    if corner >= 0:
        xp = p
    C = xp - att.anchor[a]
    k = att.stiffness[a]
    if wp.isinf(k):
        return 0.5 * att.rho[a] * wp.length_sq(C) + wp.dot(att.multiplier[a], C)
    C0 = x_prev[att.particle[a]] - att.anchor_start[a]
    return 0.5 * k * wp.length_sq(C) + 0.5 * att.damping[a] / dt * wp.length_sq(C - C0)


@wp.func
def attachment_multiplier_force(a: int, x: wp.array[wp.vec3], data: ContactData) -> wp.vec3:
    """−ρ C of attachment ``a`` at ``x``: the change of the force on its particle that the next
    multiplier update λ ← λ + ρ C makes (zero on soft and disabled attachments, whose ρ is 0).
    The step's stop test adds it to the particle's residual: a particle just solved against the
    current λ has zero force, yet its hard attachment is not closed until this is zero too."""
    att = data.attachments
    return -att.rho[a] * (x[att.particle[a]] - att.anchor[a])
