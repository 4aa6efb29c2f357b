"""The detected contact records as functions of the step's input state (issue 31: the taped step follows
the contact normals and points it detects).

Newton's collision pipeline (``create_soft_contacts``) detects a particle–shape record from the state it
runs on, the step's input (x_t, X_t) where the user collides each step: in the shape's frame
x_s = X_ws⁻¹ x_t (X_ws = X_t X_bs: the body's pose, then the shape's), the shape's distance d(x_s) and
outward normal n_s(x_s), the body-frame point P_b = X_bs (x_s − d n_s) and the world normal
n = R_ws n_s. A taped step's residual reads the slot's world point X_t P_b, its velocity (through the
point), the normal and, beside dynamic bodies, X* P_b (:mod:`.coupled`);
:mod:`newton_vbd.adjoint.bodies` carries those adjoints to the pose with P_b and R_t⁻¹ n held.
:func:`record_geometry` is the rest of the chain: P_b and the body-frame normal as functions of x_t
and X_t, Newton's own SDF functions
(:data:`newton_vbd._newton_private.SOFT_CONTACT_NORMALS`, ``newton.geometry.sdf_*``), so its Warp adjoint
has their feature logic. On a box: outside, P_b is the clamp of x_s onto the box (a face's, an edge's or
a corner's point), so ∂P_b/∂x_s is the feature's tangent projector (face: its plane, edge: its line,
corner: 0), and n = (x_s − P_b)/|x_s − P_b| turns as (I − nnᵀ)(I − ∂P_b/∂x_s)/|x_s − P_b| (0 on a face);
inside (a particle past the surface), the face of the largest qᵢ = |xᵢ| − hᵢ, P_b its projection, n fixed.
A sphere's and a capsule's normal turns as (I − nnᵀ)/|x_s − c| about the centre (segment point); a
plane's never does.

Which records follow x_t and X_t (``chained``, per slot, decided at the record's fill on the device:
:func:`match_records`): a particle record (not an edge or face record of full-surface contact) on a
sphere, box, capsule or plane whose point recomputed from the record's own input state is the recorded
one (to :data:`MATCH_TOLERANCE`): the records were detected at this step's input. The others hold the
record as detected, as every record was held before: meshes, convex meshes, SDFs, heightfields,
cylinders, cones and ellipsoids (not differentiated here yet), edge and face records, and records that
were detected at another state (the pipeline run once for several steps, a substep past the first of a
split step, re-detection inside the step): their dependence on that state is not this step's. Which
records exist (the contact set) is held, as the forward holds it over a step.
"""

import warp as wp
from newton import Axis, GeoType
from newton.geometry import sdf_box, sdf_capsule, sdf_plane, sdf_sphere

from .._newton_private import SOFT_CONTACT_NORMALS
from ..types import MODULE_OPTIONS

sdf_sphere_grad, sdf_box_grad, sdf_capsule_grad = SOFT_CONTACT_NORMALS

MATCH_TOLERANCE = 1.0e-6
"""A record follows its step's input state where the body point recomputed from it is within this of the
recorded one, relative to 1 + |x_t| [m]: float32 round-off of the same functions (0 on the CPU, measured),
far below a step's motion of a moving contact."""

_SPHERE = wp.constant(int(GeoType.SPHERE))
_BOX = wp.constant(int(GeoType.BOX))
_CAPSULE = wp.constant(int(GeoType.CAPSULE))
_PLANE = wp.constant(int(GeoType.PLANE))
_Z = wp.constant(int(Axis.Z))


@wp.func
def _shape_distance_normal(geo_type: int, scale: wp.vec3, x: wp.vec3):
    """(d, n_s, covered) at the shape-frame point x, as Newton's ``create_soft_contacts`` computes them;
    ``covered`` 0 for the shape types this module holds."""
    d = float(0.0)
    n = wp.vec3(0.0, 0.0, 1.0)
    covered = int(1)
    if geo_type == _SPHERE:
        d = sdf_sphere(x, scale[0])
        n = sdf_sphere_grad(x, scale[0])
    elif geo_type == _BOX:
        d = sdf_box(x, scale[0], scale[1], scale[2])
        n = sdf_box_grad(x, scale[0], scale[1], scale[2])
    elif geo_type == _CAPSULE:
        d = sdf_capsule(x, scale[0], scale[1], _Z)
        n = sdf_capsule_grad(x, scale[0], scale[1], _Z)
    elif geo_type == _PLANE:
        d = sdf_plane(x, scale[0] * 0.5, scale[1] * 0.5)
    else:  # meshes, convex meshes, SDFs, heightfields, cylinders, cones, ellipsoids: held as detected
        covered = 0
    return d, n, covered


@wp.func
def detected_point_normal(
    x: wp.vec3, body: int, body_q: wp.array[wp.transform], X_bs: wp.transform, geo_type: int, scale: wp.vec3
):
    """(P_b, n_b, covered): the body-frame point and normal Newton's pipeline detects for a particle at x
    against the shape (pose X_bs on its body, which is at ``body_q[body]``, or static: ``body`` −1)."""
    X_wb = wp.transform_identity()
    if body >= 0:
        X_wb = body_q[body]
    x_s = wp.transform_point(wp.transform_inverse(wp.transform_multiply(X_wb, X_bs)), x)
    d, n, covered = _shape_distance_normal(geo_type, scale, x_s)
    point = wp.transform_point(X_bs, x_s - n * d)
    normal = wp.normalize(wp.transform_vector(X_bs, n))
    return point, normal, covered


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def match_records(
    # Model:
    shape_transform: wp.array[wp.transform],
    shape_type: wp.array[wp.int32],
    shape_scale: wp.array[wp.vec3],
    # The record's slots and state in:
    count: wp.array[wp.int32],
    capacity: int,
    feature: wp.array[wp.vec3i],  # empty: particle records only
    slot_body: wp.array[wp.int32],
    slot_shape: wp.array[wp.int32],
    point: wp.array[wp.vec3],  # world (a static shape's: its body-frame point)
    local: wp.array[wp.vec3],  # body frame (empty in a scene without bodies)
    x_prev: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    # Out:
    chained_out: wp.array[wp.int32],
):
    """1 where a slot's record follows its step's input state (see the module docstring), else 0."""
    slot = wp.tid()
    chained_out[slot] = 0
    i = slot // capacity
    if slot - i * capacity >= wp.min(count[i], capacity):
        return
    if feature.shape[0] > 0:
        if feature[slot][1] >= 0:
            return
    s = slot_shape[slot]
    if s < 0:
        return
    b = slot_body[slot]
    P, _n, covered = detected_point_normal(x_prev[i], b, body_q, shape_transform[s], shape_type[s], shape_scale[s])
    recorded = point[slot]
    if b >= 0:
        recorded = local[slot]
    if covered != 0 and wp.length(P - recorded) <= MATCH_TOLERANCE * (1.0 + wp.length(x_prev[i])):
        chained_out[slot] = 1


@wp.kernel(module="unique", module_options={**MODULE_OPTIONS, "enable_backward": True})
def record_geometry(
    # Model:
    shape_transform: wp.array[wp.transform],
    shape_type: wp.array[wp.int32],
    shape_scale: wp.array[wp.vec3],
    # The record's slots and state in:
    capacity: int,
    chained: wp.array[wp.int32],
    slot_body: wp.array[wp.int32],
    slot_shape: wp.array[wp.int32],
    x_prev: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    # Out (a static shape's slot: its world point and normal; a body's: body-frame):
    point_out: wp.array[wp.vec3],
    normal_out: wp.array[wp.vec3],
    local_out: wp.array[wp.vec3],
    normal_local_out: wp.array[wp.vec3],
):
    """The chained slots' detected point and normal as functions of x_t and X_t; its adjoint, seeded with
    the slots' point and normal adjoints, is their share of x̄_t and X̄_t."""
    slot = wp.tid()
    if chained[slot] == 0:
        return
    s = slot_shape[slot]
    b = slot_body[slot]
    P, n, _covered = detected_point_normal(
        x_prev[slot // capacity], b, body_q, shape_transform[s], shape_type[s], shape_scale[s]
    )
    if b >= 0:
        local_out[slot] = P
        normal_local_out[slot] = n
    else:
        point_out[slot] = P
        normal_out[slot] = n
