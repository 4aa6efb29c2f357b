"""grasp_optimize's contact slip (examples/example_grasp_optimize.py) on a constructed motion.

Two fingers turn and rise over four steps; particles placed in their frames stick to a face, slide
over it, touch late, leave, or stay inside the cube away from both (elastic sag). The measure must
count exactly the tangential motion over the faces from each particle's first contact: closed form.
The finger frames are built from axis–angle by Rodrigues' formula, not by the example's quaternion
algebra; the float32 kernels (the loss's path on the tape) against the float64 host measure, and the
slip kernel's gradient against its closed form.
"""

import sys

import numpy as np
import warp as wp

from newton_vbd import examples

HALF = np.array([0.01, 0.04, 0.025])
RADIUS = 0.004
STEPS = 4


def module():
    return sys.modules[examples.load("grasp_optimize").__module__]


def rotation(axis, angle):
    """(R, quaternion xyzw) of a turn by ``angle`` about ``axis``: Rodrigues' formula for R."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    R = np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K
    return R, np.concatenate([a * np.sin(0.5 * angle), [np.cos(0.5 * angle)]])


def motion():
    """(particle_q (5, 5, 3), body_q (5, 3, 7), the particles' finger-frame paths (5, 2, 5, 3), slips).

    Body 0 is a palm (unused), bodies 1 and 2 the fingers (faces at local x = +hx for finger 1, −hx for
    finger 2). Particle 0 sticks to finger 1 from step 0; 1 slides 1 mm a step in −z over finger 1 from
    step 1 (2 mm before, out of contact: not counted); 2 touches finger 2 at step 2, slides 2 mm in +y and
    leaves it at step 4 (its slip counts up to the end); 3 stays far from both and sags 5 mm a step
    (interior); 4 presses into finger 2 (inside the box, by 1 mm) from step 3, sliding 0.5 mm in y and
    0.5 mm in z by the end.
    """
    touch = HALF[0] + 0.9 * RADIUS
    local = np.zeros((STEPS + 1, 2, 5, 3))
    local[:, :, :, 0] = 0.05  # far from both fingers unless set below
    local[:, 0, 0] = (touch, 0.01, -0.005)
    for k in range(STEPS + 1):
        local[k, 0, 1] = (touch if k >= 1 else touch + 0.002, -0.02, 0.01 - 0.001 * k)
        local[k, 1, 2] = (-touch if 2 <= k < 4 else -touch - 0.003, 0.002 * max(k - 2, 0), 0.0)
        local[k, 1, 4] = (-HALF[0] + 0.001 if k >= 3 else -0.05, 0.03 + 0.0005 * max(k - 3, 0), 0.0005 * (k == 4))
    slips = {(0, 0): (0.0, 0.0), (0, 1): (0.0, -0.003), (1, 2): (0.004, 0.0), (1, 4): (0.0005, 0.0005)}
    body_q = np.zeros((STEPS + 1, 3, 7))
    body_q[:, :, 6] = 1.0
    particle_q = np.zeros((STEPS + 1, 5, 3))
    for k in range(STEPS + 1):
        poses = []
        for f, (axis, side) in enumerate((((1.0, 2.0, 0.5), -1.0), ((-0.3, 1.0, 2.0), 1.0))):
            R, quat = rotation(axis, 0.1 * k + 0.2 * f)
            p = np.array([side * 0.05, 0.001 * k, 0.03 + 0.01 * k])
            body_q[k, 1 + f] = np.concatenate([p, quat])
            poses.append((R, p))
        for i in range(5):
            f = 1 if i in (2, 4) else 0
            R, p = poses[f]
            particle_q[k, i] = R @ local[k, f, i] + p
        # Particle 3, interior: away from both, sagging in the world.
        particle_q[k, 3] = (0.0, 0.0, 0.03 - 0.005 * k)
    expected = np.stack([finger_frame_of(particle_q[k], body_q[k]) for k in range(STEPS + 1)])
    return particle_q, body_q, expected, slips


def quat_rotation(quat):
    """R of a unit quaternion (xyzw) by Rodrigues' formula from its axis and angle."""
    angle = 2.0 * np.arctan2(np.linalg.norm(quat[:3]), quat[3])
    return rotation(quat[:3] if angle else (1.0, 0.0, 0.0), angle)[0]


def finger_frame_of(q, bq):
    """(2, particles, 3): q in the frames of bodies 1 and 2."""
    return np.stack([(q - bq[f, :3]) @ quat_rotation(bq[f, 3:]) for f in (1, 2)])


def test_contact_slip_counts_the_motion_over_the_faces():
    m = module()
    particle_q, body_q, expected, slips = motion()
    local = m.finger_frame_positions(particle_q, body_q, (1, 2))
    np.testing.assert_allclose(local, expected.reshape(STEPS + 1, 10, 3), atol=1e-12)
    first = m.first_contacts(local, HALF, RADIUS)
    n = 5
    want_first = np.full(10, -1)
    want_first[[0, 1, n + 2, n + 4]] = (0, 1, 2, 3)
    np.testing.assert_array_equal(first, want_first)  # particle 3 (interior) on neither finger
    r = m.contact_slip(local, HALF, RADIUS)
    np.testing.assert_array_equal(r["pairs"], [0, 1, n + 2, n + 4])
    want = np.array([slips[(0, 0)], slips[(0, 1)], slips[(1, 2)], slips[(1, 4)]])
    np.testing.assert_allclose(r["slip"], want, atol=1e-12)
    norms = np.linalg.norm(want, axis=1)
    assert np.isclose(r["max"], 0.004) and np.isclose(r["mean"], norms.mean())


def test_slip_kernels_match_the_host_measure_and_their_gradient():
    """finger_frame (float32) against finger_frame_positions (float64); contact_slip_sum's value and the
    tape's gradient in the particle positions against the closed form: the sum Σ_{k>k₀} |t(x_k − x_k₀)|² / s²
    over the pairs in contact, its gradient 2 t(x_k − x_k₀) / s² in x_k (minus their sum in x_k₀) and
    R_f times that in the world position q (x = R_fᵀ (q − p_f))."""
    m = module()
    particle_q, body_q, _, _ = motion()
    local64 = m.finger_frame_positions(particle_q, body_q, (1, 2))
    local = wp.zeros((STEPS + 1, 10), dtype=wp.vec3, requires_grad=True)
    total = wp.zeros(1, dtype=float, requires_grad=True)
    first = m.first_contacts(local64, HALF, RADIUS)
    scale = 2.5e-4
    qs = [wp.array(particle_q[k], dtype=wp.vec3, requires_grad=True) for k in range(STEPS + 1)]
    tape = wp.Tape()
    with tape:
        for k, q in enumerate(qs):
            bq = wp.array(body_q[k], dtype=wp.transform, requires_grad=True)
            wp.launch(m.finger_frame, dim=(2, 5), inputs=[q, bq, wp.vec2i(1, 2), k], outputs=[local])
        wp.launch(m.contact_slip_sum, dim=10, inputs=[local, wp.array(first, dtype=wp.int32), scale], outputs=[total])
    np.testing.assert_allclose(local.numpy(), local64, atol=1e-7)
    want_total, want_local = 0.0, np.zeros((STEPS + 1, 10, 3))
    for p in np.flatnonzero(first >= 0):
        k0 = first[p]
        d = local64[k0 + 1 :, p] - local64[k0, p]
        d[:, 0] = 0.0  # the face's normal
        want_total += float((d * d).sum()) / scale**2
        want_local[k0 + 1 :, p] += 2.0 * d / scale**2
        want_local[k0, p] -= 2.0 * d.sum(axis=0) / scale**2
    assert np.isclose(total.numpy()[0], want_total, rtol=1e-4)
    tape.backward(total)
    for k, q in enumerate(qs):
        want = np.zeros((5, 3))
        for f in (0, 1):
            want += want_local[k, 5 * f : 5 * f + 5] @ quat_rotation(body_q[k, 1 + f, 3:]).T
        np.testing.assert_allclose(q.grad.numpy(), want, rtol=1e-4, atol=1e-4 * np.abs(want_local).max())
