"""Kinematic bodies in the adjoint: their poses and velocities reach the loss through the shape
contacts of the particles and through their own motion.

A particle–shape slot on body b holds the shape point p = X_b ∘ p_local, its velocity
u = R_b u_local + v_b + ω_b × (p − c_b) and the normal n = R_b n_local at the step start
(:mod:`newton_vbd.contacts`); the contact energy measures against p + h u along n.
:func:`slot_motion` is that map as a differentiable kernel, so the adjoints of p, u and n (from
the residual's adjoint) become adjoints of ``state_in.body_q`` and ``state_in.body_qd`` with p_local and
n_local held (the contact turns with its body), and of p_local and n_local, which :mod:`.records` carries
on where the pipeline detected them from the step's input (their own dependence on the pose and x_t). A
kinematic body moves with its velocity, X_b(t + h) = kinematic_pose(X_b, v_b, ω_b)
(:mod:`newton_vbd.rigid.bodies`), and keeps it; :func:`kinematic_step` carries ``state_out``'s
body adjoints back to ``state_in``.

A particle–body attachment on a kinematic or static body holds its particle at the anchor
P = X_b(t + h) p_local, the body's step-end pose, and measures its damping from Pᵗ = X_b(t) p_local
(:mod:`newton_vbd.energies.attachment`); :func:`attachment_anchors` is that map, whose adjoint
takes the anchors' adjoints to ``state_in.body_q``, ``body_qd`` and the body points.
"""

import warp as wp

from ..rigid.bodies import kinematic_pose
from ..types import MODULE_OPTIONS

_DIFFERENTIABLE = {**MODULE_OPTIONS, "enable_backward": True}


@wp.func
def _twist_velocity(X: wp.transform, com: wp.vec3, twist: wp.spatial_vector, point: wp.vec3) -> wp.vec3:
    return wp.spatial_top(twist) + wp.cross(wp.spatial_bottom(twist), point - wp.transform_point(X, com))


@wp.kernel(module="unique", module_options=_DIFFERENTIABLE)
def slot_motion(
    count: wp.array[wp.int32],
    capacity: int,
    body: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    surface_local: wp.array[wp.vec3],
    normal_local: wp.array[wp.vec3],
    body_com: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    # Out:
    point_out: wp.array[wp.vec3],
    velocity_out: wp.array[wp.vec3],
    normal_out: wp.array[wp.vec3],
):
    """Shape point, velocity and normal of every slot in use on a body (others untouched)."""
    slot = wp.tid()
    i = slot // capacity
    b = body[slot]
    if slot - i * capacity >= wp.min(count[i], capacity) or b < 0:
        return
    X = body_q[b]
    point = wp.transform_point(X, local[slot])
    point_out[slot] = point
    own = wp.transform_vector(X, surface_local[slot])
    velocity_out[slot] = own + _twist_velocity(X, body_com[b], body_qd[b], point)
    normal_out[slot] = wp.transform_vector(X, normal_local[slot])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def surface_velocities(
    count: wp.array[wp.int32],
    capacity: int,
    body: wp.array[wp.int32],
    point: wp.array[wp.vec3],
    velocity: wp.array[wp.vec3],
    body_com: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    normal: wp.array[wp.vec3],
    # Out:
    surface_local_out: wp.array[wp.vec3],
    normal_local_out: wp.array[wp.vec3],
):
    """u_local = R⁻¹ (u − v − ω × (p − c)), the shape's own surface velocity, and n_local = R⁻¹ n of
    each body slot."""
    slot = wp.tid()
    i = slot // capacity
    b = body[slot]
    surface_local_out[slot] = wp.vec3(0.0)
    normal_local_out[slot] = wp.vec3(0.0)
    if slot - i * capacity >= wp.min(count[i], capacity) or b < 0:
        return
    X = body_q[b]
    q = wp.transform_get_rotation(X)
    own = velocity[slot] - _twist_velocity(X, body_com[b], body_qd[b], point[slot])
    surface_local_out[slot] = wp.quat_rotate_inv(q, own)
    normal_local_out[slot] = wp.quat_rotate_inv(q, normal[slot])


@wp.kernel(module="unique", module_options=_DIFFERENTIABLE)
def kinematic_step(
    solved: wp.array[wp.int32],
    body_com: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    dt: float,
    # Out:
    body_q_out: wp.array[wp.transform],
    body_qd_out: wp.array[wp.spatial_vector],
):
    """A kinematic body's step: its pose moved with its velocity, the velocity kept."""
    b = wp.tid()
    if solved[b] != 0:
        return
    body_q_out[b] = kinematic_pose(body_q[b], body_com[b], body_qd[b], dt)
    body_qd_out[b] = body_qd[b]


@wp.kernel(module="unique", module_options=_DIFFERENTIABLE)
def attachment_anchors(
    body: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    body_com: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    dt: float,
    # Out:
    anchor_out: wp.array[wp.vec3],
    anchor_start_out: wp.array[wp.vec3],
):
    """Each attachment's anchor at its (kinematic or static) body's step-end pose and at its step start."""
    a = wp.tid()
    b = body[a]
    X = body_q[b]
    anchor_start_out[a] = wp.transform_point(X, local[a])
    anchor_out[a] = wp.transform_point(kinematic_pose(X, body_com[b], body_qd[b], dt), local[a])
