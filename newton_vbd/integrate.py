"""Initial guesses (paper Sec. 3.7) and Chebyshev acceleration (Sec. 3.8).

The inertial target ``y = xᵗ + h vᵗ + h² a_ext`` and the initial guess are written in one
pass; ``a_ext`` is the world's gravity (read from ``model.gravity`` every step) plus
``state.particle_f / m``. Fixed particles stay where ``state_in`` has them, as in Newton.

The iteration accumulates each vertex's displacement d = x − xᵗ in its own float32 array and
sets x = xᵗ + d after every update: small late updates add up in d with d's (small) magnitude's
precision instead of vanishing below the rounding of the absolute position, so the error can
fall further than the float32 spacing of |x| (measured in ``tests/test_displacements.py``).
"""

import warp as wp

from .config import INITIALIZATIONS
from .types import MODULE_OPTIONS, is_free, world_gravity

INIT_PREVIOUS, INIT_INERTIA, INIT_INERTIA_ACCELERATION, INIT_ADAPTIVE = range(4)
INIT_MODE = {name: index for index, name in enumerate(INITIALIZATIONS)}

wp.set_module_options(MODULE_OPTIONS)


@wp.func
def external_acceleration(
    i: int,
    mass: wp.array[float],
    particle_world: wp.array[wp.int32],
    gravity: wp.array[wp.vec3],
    f_ext: wp.array[wp.vec3],
) -> wp.vec3:
    """a_ext = g_world(i) + f_ext,i / m_i of a free particle (the inertial target's acceleration)."""
    return world_gravity(particle_world[i], gravity) + f_ext[i] / mass[i]


@wp.kernel
def predict_and_initialize(
    # Model:
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    particle_world: wp.array[wp.int32],
    gravity: wp.array[wp.vec3],
    # State in:
    x: wp.array[wp.vec3],
    v: wp.array[wp.vec3],
    f_ext: wp.array[wp.vec3],
    history_valid: wp.array[wp.int32],
    dt: float,
    mode: int,
    # Out:
    inertia_target_out: wp.array[wp.vec3],  # y, or empty (no convergence record reads it)
    target_displacement_out: wp.array[wp.vec3],
    x_out: wp.array[wp.vec3],
    displacement_out: wp.array[wp.vec3],
    v_history: wp.array[wp.vec3],  # in: vᵗ⁻¹, out: vᵗ
):
    """y and the initial guess x⁰, each also as a displacement from xᵗ (what the block solve iterates)."""
    i = wp.tid()
    xt = x[i]
    vt = v[i]
    v_before = v_history[i]
    v_history[i] = vt
    keep_y = inertia_target_out.shape[0] > 0
    if not is_free(i, mass, particle_flags):
        if keep_y:
            inertia_target_out[i] = xt
        target_displacement_out[i] = wp.vec3(0.0)
        x_out[i] = xt
        displacement_out[i] = wp.vec3(0.0)
        return
    a_ext = external_acceleration(i, mass, particle_world, gravity, f_ext)
    inertia = dt * vt
    y = inertia + (dt * dt) * a_ext
    if keep_y:
        inertia_target_out[i] = xt + y
    target_displacement_out[i] = y
    d0 = y
    if mode == INIT_PREVIOUS:
        d0 = wp.vec3(0.0)
    elif mode == INIT_INERTIA:
        d0 = inertia
    elif mode == INIT_ADAPTIVE:
        # ã = clamp(aᵗ · â_ext / ‖a_ext‖, 0, 1): how much of a_ext the vertex felt last step
        # (≈1 in free flight, ≈0 resting on a support or held by a stiff neighbour).
        a_sq = wp.length_sq(a_ext)
        ratio = float(1.0)
        if history_valid[i] != 0 and a_sq > 0.0:
            ratio = wp.clamp(wp.dot((vt - v_before) / dt, a_ext) / a_sq, 0.0, 1.0)
        d0 = inertia + (dt * dt * ratio) * a_ext
    x_out[i] = xt + d0
    displacement_out[i] = d0


@wp.kernel
def chebyshev_update(
    # Model:
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    omega: float,
    # State in:
    vertex_contacts: wp.array[wp.int32],  # (n,) contact slots in use per vertex, or empty
    x_start: wp.array[wp.vec3],
    # Out (the iterate in place, as x and as d = x − xᵗ, and the two previous d shifted by one):
    x: wp.array[wp.vec3],
    d: wp.array[wp.vec3],
    d_prev1: wp.array[wp.vec3],
    d_prev2: wp.array[wp.vec3],
):
    """x⁽ⁿ⁾ = ωₙ (x̄⁽ⁿ⁾ − x⁽ⁿ⁻²⁾) + x⁽ⁿ⁻²⁾ (paper Eq. 17), on displacements from xᵗ (the same
    affine map); fixed vertices are left alone.

    Vertices in contact are not extrapolated either (paper Sec. 3.8): the overshoot would push
    them into the contact, where the penalty energy is stiff and the iteration not smooth.
    """
    i = wp.tid()
    dn = d[i]
    in_contact = False
    if vertex_contacts.shape[0] > 0:
        in_contact = vertex_contacts[i] > 0
    if is_free(i, mass, particle_flags) and not in_contact:
        dn = omega * (dn - d_prev2[i]) + d_prev2[i]
        d[i] = dn
        x[i] = x_start[i] + dn
    d_prev2[i] = d_prev1[i]
    d_prev1[i] = dn


def chebyshev_weights(rho: float, iterations: int) -> list[float]:
    """ω₁ = 1, ω₂ = 2/(2 − ρ²), ωₙ = 4/(4 − ρ² ωₙ₋₁): the same every step (host-side, capturable)."""
    weights = []
    for n in range(1, iterations + 1):
        if n == 1:
            omega = 1.0
        elif n == 2:
            omega = 2.0 / (2.0 - rho * rho)
        else:
            omega = 4.0 / (4.0 - rho * rho * weights[-1])
        weights.append(omega)
    return weights


@wp.kernel
def finalize_velocity(
    # State in:
    d: wp.array[wp.vec3],
    dt: float,
    # Out:
    v_out: wp.array[wp.vec3],
    history_valid: wp.array[wp.int32],
):
    """v = (x − xᵗ)/h = d/h (implicit Euler); marks the velocity history valid for the adaptive guess."""
    i = wp.tid()
    v_out[i] = d[i] / dt
    history_valid[i] = 1


@wp.kernel
def reset_particles(
    # Model:
    particle_world: wp.array[wp.int32],
    model_q: wp.array[wp.vec3],
    model_qd: wp.array[wp.vec3],
    world_mask: wp.array[wp.bool],
    world_count: int,
    copy_q: int,
    copy_qd: int,
    # Out:
    q_out: wp.array[wp.vec3],
    qd_out: wp.array[wp.vec3],
    history_valid: wp.array[wp.int32],
):
    """Forget the adaptive guess's velocity history (and restore model state) in selected worlds.

    ``world_mask`` has ``world_count + 1`` entries, the last one for global particles
    (world −1); a null mask selects every particle.
    """
    i = wp.tid()
    if world_mask:
        w = particle_world[i]
        if w < 0:
            w = world_count
        if not world_mask[w]:
            return
    history_valid[i] = 0
    if copy_q != 0:
        q_out[i] = model_q[i]
    if copy_qd != 0:
        qd_out[i] = model_qd[i]
