"""Rotation and 6×6 block helpers of the rigid-body kernels (``wp.func`` only).

Conventions, shared by every rigid file:

* A body's unknowns are its center-of-mass position ``c`` (world) and its orientation
  ``q`` (unit quaternion, body → world). A block step is ``(Δc, δθ)`` with ``δθ`` a
  world-frame rotation vector applied on the left: ``q ← exp(δθ) q``.
* A potential's contribution to a body is its force ``f`` [N] and torque about the COM
  ``τ`` [N·m] (both −∂E/∂(Δc, δθ)) and the 6×6 Hessian in blocks
  ``[[A, B], [Bᵀ, C]]``: ``A = ∂²E/∂c²``, ``B = ∂²E/∂c∂θ``, ``C = ∂²E/∂θ²``.
* Body transforms are Newton's ``body_q`` (body origin); ``body_com`` is the COM in the
  body frame, so ``c = p + R com``.
"""

import warp as wp

_SMALL_ANGLE = 1.0e-8  # [rad] below this the series forms of exp/log are exact in float32


@wp.func
def quat_exp(theta: wp.vec3) -> wp.quat:
    """The unit quaternion of the rotation vector ``theta`` [rad]."""
    angle = wp.length(theta)
    if angle < _SMALL_ANGLE:
        return wp.normalize(wp.quat(0.5 * theta[0], 0.5 * theta[1], 0.5 * theta[2], 1.0))
    return wp.quat_from_axis_angle(theta / angle, angle)


@wp.func
def quat_log(q: wp.quat) -> wp.vec3:
    """The rotation vector [rad] of the unit quaternion ``q``, angle in [0, π]."""
    v = wp.vec3(q[0], q[1], q[2])
    w = q[3]
    if w < 0.0:  # q and −q are one rotation: take the short way
        v = -v
        w = -w
    s = wp.length(v)
    if s < _SMALL_ANGLE:
        return 2.0 * v
    return v * (2.0 * wp.atan2(s, w) / s)


@wp.func
def body_com_world(X: wp.transform, com: wp.vec3) -> wp.vec3:
    return wp.transform_point(X, com)


@wp.func
def world_inertia(q: wp.quat, inertia_body: wp.mat33) -> wp.mat33:
    """R I_body Rᵀ."""
    R = wp.quat_to_matrix(q)
    return R * inertia_body * wp.transpose(R)


@wp.func
def point_block(r: wp.vec3, force: wp.vec3, stiffness: wp.mat33):
    """Wrench and Hessian blocks of a force applied at a point ``r`` from the COM.

    The point moves by ``δp = Δc + δθ × r = J (Δc, δθ)`` with ``J = [I, −[r]×]``; a point
    potential with force ``force`` and 3×3 Hessian ``K`` gives ``(f, τ) = Jᵀ force =
    (force, r × force)`` and ``Jᵀ K J`` (Gauss–Newton: the change of ``r`` with δθ is dropped,
    which keeps the block PSD). Returns ``(f, τ, A, B, C)``.
    """
    rx = wp.skew(r)
    return force, wp.cross(r, force), stiffness, -stiffness * rx, -rx * stiffness * rx


@wp.func
def solve_block6(A: wp.mat33, B: wp.mat33, C: wp.mat33, f: wp.vec3, tau: wp.vec3):
    """(Δc, δθ) solving [[A, B], [Bᵀ, C]] (Δc, δθ) = (f, τ) by the Schur complement on A.

    A ⊇ m/h² I and C ⊇ I_world/h² of the inertia term, so A and the complement are SPD.
    """
    A_inv = wp.inverse(A)
    Bt = wp.transpose(B)
    S = C - Bt * A_inv * B
    dtheta = wp.inverse(S) * (tau - Bt * (A_inv * f))
    dc = A_inv * (f - B * dtheta)
    return dc, dtheta
