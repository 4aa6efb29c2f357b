"""The step's residual r(x; θ) = ∇ₓG as a differentiable kernel: one thread per vertex.

    r_i = s₀ m_i/h² (x_i − y_i) − Σ_k s_k f_k,i(x) − s_c f_c,i(x) − s_a f_a,i(x),
    y_i = xᵗ_i + h vᵗ_i + h² (g + f_ext,i/m_i)

with f_k the force of element kind k at vertex i, f_c its contact force and f_a its soft
particle–body attachments' (the block solve's functions, :mod:`newton_vbd.particle_solve`,
:mod:`newton_vbd.energies.attachment`), and r_i = 0 at fixed particles (and at particles a hard
attachment holds: the step's adjoint passes them as fixed, :mod:`.step`). The per-term
scales s (1 in use) exist for the tests: a term scaled by 0 drops out of the adjoint.

Warp's adjoint of this kernel is everything the implicit adjoint needs: seeded with v it returns
Jᵀ v in the x slot (J = ∂r/∂x: the step's Hessian H without contacts; with them friction's
normal force λ_c = k_c d(x) is differentiated too and J is not symmetric), and (∂r/∂θ)ᵀ v in the slots
of xᵗ, vᵗ, gravity, f_ext, the masses and the model's element arrays (which the element structs
view; their adjoints go to the arrays' ``.grad``; so do the attachments' stiffness and damping, and
their anchors', which :mod:`newton_vbd.adjoint.bodies` carries to the bodies' poses). The kernel also
writes the vertex's diagonal Hessian block of the block solve (inertia + PSD element and contact
blocks), the preconditioner.
"""

import functools

import warp as wp

from ..energies import ElementKind
from ..energies.attachment import attachment_force_hessian
from ..integrate import external_acceleration
from ..particle_solve import _kind_force_hessian, make_vertex_contact_force_hessian, scene_kinds
from ..types import MODULE_OPTIONS, ContactData, ContactFlags, ElementFlags, Elements, is_free

TERM_INERTIA = 0
"""Index of the inertia term in the scales array; element kinds follow in scene order, contacts last."""


def term_names(flags: ElementFlags, contacts: ContactFlags) -> tuple[str, ...]:
    """The scales array's entries: ``inertia``, the scene's element kinds, ``contacts`` and
    ``attachments`` (those the scene has)."""
    names = ("inertia", *(kind.name for kind in scene_kinds(flags)))
    names = (*names, "contacts") if contacts.shapes or contacts.self_contact else names
    return (*names, "attachments") if contacts.attachments else names


@wp.func
def _no_forces(
    i: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    elements: Elements,
    dt: float,
    scales: wp.array[float],
    f: wp.vec3,
    h: wp.mat33,
):
    return f, h


@functools.cache
def _scaled_forces(kinds_: tuple[ElementKind, ...]):
    """wp.func (i, x, x_prev, elements, dt, scales, f, h) -> (f + Σ_k s_k f_k, h + Σ_k H_k) over ``kinds_``
    (scale of kind n: ``scales[1 + n]``); a chain of closures for the cache-hash reason of
    :func:`newton_vbd.particle_solve._sum_force_hessian`."""
    if not kinds_:
        return _no_forces
    head, term, index = _scaled_forces(kinds_[:-1]), _kind_force_hessian(kinds_[-1]), len(kinds_)

    @wp.func
    def add_forces(
        i: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        elements: Elements,
        dt: float,
        scales: wp.array[float],
        f: wp.vec3,
        h: wp.mat33,
    ):
        f_head, h_head = head(i, x, x_prev, elements, dt, scales, f, h)
        f_k, h_k = term(i, 0, 1, x, x_prev, elements, dt, wp.vec3(0.0), wp.mat33(0.0))
        return f_head + scales[index] * f_k, h_head + h_k

    return add_forces


@functools.cache
def make_residual_kernel(flags: ElementFlags, contacts: ContactFlags):
    """The residual kernel of a scene with element kinds ``flags`` and contact kinds ``contacts``."""
    kinds_ = scene_kinds(flags)
    forces = _scaled_forces(kinds_)
    has_contacts = contacts.shapes or contacts.self_contact
    has_attachments = contacts.attachments
    # Contacts and attachments apart, each with its own scale (the attachments' list walked here).
    contact_force_hessian = make_vertex_contact_force_hessian(contacts._replace(attachments=False))
    contact_term = 1 + len(kinds_)
    attachment_term = contact_term + int(has_contacts)

    def step_residual(
        # Model:
        mass: wp.array[float],
        particle_flags: wp.array[wp.int32],
        particle_world: wp.array[wp.int32],
        gravity: wp.array[wp.vec3],
        elements: Elements,
        contact_data: ContactData,
        # State in (the step start) and the converged iterate:
        x_prev: wp.array[wp.vec3],
        v_prev: wp.array[wp.vec3],
        f_ext: wp.array[wp.vec3],
        x: wp.array[wp.vec3],
        dt: float,
        scales: wp.array[float],
        # Out:
        r_out: wp.array[wp.vec3],
        block_out: wp.array[wp.mat33],
    ):
        i = wp.tid()
        if not is_free(i, mass, particle_flags):
            r_out[i] = wp.vec3(0.0)
            block_out[i] = wp.identity(n=3, dtype=float)
            return
        stiffness = mass[i] / (dt * dt)
        # x − y as (x − xᵗ) − (y − xᵗ): the block solve's displacement form (same derivatives).
        target = dt * v_prev[i] + (dt * dt) * external_acceleration(i, mass, particle_world, gravity, f_ext)
        f, h = forces(i, x, x_prev, elements, dt, scales, wp.vec3(0.0), wp.mat33(0.0))
        if wp.static(has_contacts):
            f_c, h_c = contact_force_hessian(i, x, x_prev, contact_data, dt)
            f += scales[contact_term] * f_c
            h += h_c
        if wp.static(has_attachments):
            att = contact_data.attachments
            for k in range(att.offsets[i], att.offsets[i + 1]):
                f_a, h_a = attachment_force_hessian(att.entries[k], 0, x, x_prev, contact_data, dt)
                f += scales[attachment_term] * f_a
                h += h_a
        r_out[i] = scales[TERM_INERTIA] * stiffness * ((x[i] - x_prev[i]) - target) - f
        block_out[i] = stiffness * wp.identity(n=3, dtype=float) + h

    key = f"vbd_adjoint_residual_{flags.describe().replace('+', '_')}"
    if contacts.any:
        key += f"_contacts_{contacts.describe().replace('+', '_')}"
    return wp.kernel(
        step_residual, name=key, module="unique", module_options={**MODULE_OPTIONS, "enable_backward": True}
    )
