"""Contacts (paper Sec. 3.5–3.6): particle–shape through Newton's CollisionPipeline, self-contact
between deformables, smoothed friction. Measured numbers are printed (``pytest -s``)."""

import time
import warnings

import newton
import numpy as np
import pytest
import warp as wp
from graphs import GraphLoop

import newton_vbd
from newton_vbd.energies.contact import (
    ee_contact_energy,
    ee_contact_force_hessian,
    shape_contact_energy,
    shape_contact_force_hessian,
    vt_contact_energy,
    vt_contact_force_hessian,
)
from newton_vbd.energies.friction import friction_energy, friction_force_hessian
from newton_vbd.integrate import chebyshev_update
from newton_vbd.types import ContactData, SelfContactData, ShapeContactData

G = 9.81
RADIUS = 0.005  # [m] particle radius = particle–shape contact distance, the documented thickness
THICKNESS = 0.005  # [m] VBDConfig.self_contact_radius of the self-contact scenes
FD_STEP = 1.0e-4  # [m] central differences in float32: truncation ~1e-8, rounding ~1e-4 relative
FD_RTOL = 2.0e-3  # float32 energies of magnitude ~1e-2 J differenced over 2e-4 m


# ------------------------------------------------------------------ helpers


def _soft_cube(
    builder, corner, cell, dims=3, density=1000.0, k_mu=1.0e5, k_lambda=1.0e5, k_damp=1.0e-2, vel=(0.0, 0.0, 0.0)
):
    """A dims³-cell tet cube with its lower corner at ``corner``; returns its particle range."""
    start = builder.particle_count
    builder.add_soft_grid(
        pos=wp.vec3(*corner),
        rot=wp.quat_identity(),
        vel=wp.vec3(*vel),
        dim_x=dims,
        dim_y=dims,
        dim_z=dims,
        cell_x=cell,
        cell_y=cell,
        cell_z=cell,
        density=density,
        k_mu=k_mu,
        k_lambda=k_lambda,
        k_damp=k_damp,
        particle_radius=RADIUS,
    )
    return slice(start, builder.particle_count)


def _ground(builder, ke=1.0e4, kd=10.0, mu=0.5):
    cfg = builder.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = ke, kd, mu
    builder.add_ground_plane(cfg=cfg)
    return cfg


def _finalize(builder, ke=1.0e4, kd=10.0, mu=0.5, gravity=(0.0, 0.0, -G)):
    model = builder.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = ke, kd, mu
    model.gravity.assign([wp.vec3(*gravity)])
    return model


class _Sim:
    """Collide (Newton's pipeline) and step, replayed from CPU graphs (``graphs.GraphLoop``: the bits
    of launching every step); ``q`` / ``qd`` read the current state."""

    def __init__(self, model, dt, collide=True, **config):
        self.model, self.dt = model, dt
        self.solver = newton_vbd.SolverVBD(model, **config)
        self.pipeline = newton.CollisionPipeline(model) if collide else None
        self.contacts = self.pipeline.contacts() if collide else None
        self.loop = GraphLoop(self._step, model.state(), model.state())

    def _step(self, s0, s1):
        if self.pipeline is not None:
            self.pipeline.collide(s0, self.contacts)
        self.solver.step(s0, s1, None, self.contacts, self.dt)
        return s1, s0

    def step(self, n=1):
        self.loop.run(n)

    @property
    def s0(self):
        return self.loop.s0

    @property
    def s1(self):
        return self.loop.s1

    @property
    def q(self):
        return self.s0.particle_q.numpy()

    @property
    def qd(self):
        return self.s0.particle_qd.numpy()


def _inside_tets(points, q, tets):
    """Mask of ``points`` strictly inside any of ``tets`` (positions q)."""
    a = q[tets[:, 0]]
    frame = np.stack([q[tets[:, 1]] - a, q[tets[:, 2]] - a, q[tets[:, 3]] - a], axis=-1)
    local = np.einsum("mij,pmj->pmi", np.linalg.inv(frame), points[:, None, :] - a[None])
    return ((local > 1e-6).all(-1) & (local.sum(-1) < 1.0 - 1e-6)).any(axis=1)


def _tet_volume(q, tets):
    a, b, c, d = (q[tets[:, k]] for k in range(4))
    return float(np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a).sum() / 6.0)


def _edges(tris):
    return np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1), axis=0)


def _edge_triangle_crossings(q, tris):
    """Number of (edge, triangle) pairs, sharing no vertex, where the edge pierces the triangle."""
    edges = _edges(tris)
    p0, p1 = q[edges[:, 0]][:, None], q[edges[:, 1]][:, None]
    a, b, c = q[tris[:, 0]][None], q[tris[:, 1]][None], q[tris[:, 2]][None]
    n = np.cross(b - a, c - a)
    d0 = np.einsum("etk,etk->et", p0 - a, n)
    d1 = np.einsum("etk,etk->et", p1 - a, n)
    hit = p0 + (d0 / np.where(d0 == d1, 1.0, d0 - d1))[..., None] * (p1 - p0)

    def left(u, v):
        return np.einsum("etk,etk->et", np.cross(v - u, hit - u), n) >= 0.0

    inside = left(a, b) & left(b, c) & left(c, a)
    shared = (edges[:, None, :, None] == tris[None, :, None, :]).any(axis=(2, 3))
    return int((inside & (d0 * d1 < 0.0) & ~shared).sum())


# ------------------------------------------------------------------ energies against finite differences


@wp.kernel
def _eval_contact(
    kind: int,
    corner: int,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    data: ContactData,
    dt: float,
    probes: wp.array[wp.vec3],
    force_out: wp.array[wp.vec3],
    hessian_out: wp.array[wp.mat33],
    energy_out: wp.array[float],
):
    """Force/Hessian at x (thread 0) and the energy with the corner moved to each probe
    (particle–shape: one slot per particle, so the corner's slot is ``corner``)."""
    tid = wp.tid()
    if tid == 0:
        f = wp.vec3(0.0)
        h = wp.mat33(0.0)
        if kind == 0:
            f, h = shape_contact_force_hessian(corner, corner, x, x_prev, data, dt)
        elif kind == 1:
            f, h = vt_contact_force_hessian(0, corner, x, x_prev, data, dt)
        else:
            f, h = ee_contact_force_hessian(0, corner, x, x_prev, data, dt)
        force_out[0] = f
        hessian_out[0] = h
    e = float(0.0)
    if kind == 0:
        e = shape_contact_energy(corner, corner, probes[tid], x, x_prev, data, dt)
    elif kind == 1:
        e = vt_contact_energy(0, corner, probes[tid], x, x_prev, data, dt)
    else:
        e = ee_contact_energy(0, corner, probes[tid], x, x_prev, data, dt)
    energy_out[tid] = e


def _contact_data(kind, ke, kd, mu, eps_v, feature=(0, -1, -1), weights=(1.0, 0.0, 0.0), colors=(0, 1, 2, 3)):
    """One contact of ``kind``; for particle–shape (kind 0) a record over the soft particles
    ``feature`` at barycentric ``weights``, with a slot at each corner (capacity 1)."""
    data = ContactData()
    data.friction_epsilon = eps_v
    i32 = lambda values: wp.array(np.asarray(values, dtype=np.int32), dtype=wp.int32, device="cpu")  # noqa: E731
    if kind == 0:
        n = 4
        slots = [v for v in feature if v >= 0]
        shapes = ShapeContactData()
        shapes.capacity = 1
        shapes.count = i32([1 if v in slots else 0 for v in range(n)])
        shapes.point = wp.array([wp.vec3(0.0, 0.0, 0.0)] * n, dtype=wp.vec3, device="cpu")
        shapes.velocity = wp.array([wp.vec3(0.3, -0.1, 0.0)] * n, dtype=wp.vec3, device="cpu")
        shapes.normal = wp.array([wp.vec3(0.0, 0.6, 0.8)] * n, dtype=wp.vec3, device="cpu")
        shapes.material = wp.array([wp.vec4(ke, kd, mu, 0.05)] * n, dtype=wp.vec4, device="cpu")
        shapes.feature = wp.array([wp.vec3i(*feature)] * n, dtype=wp.vec3i, device="cpu")
        shapes.weights = wp.array([wp.vec3(*weights)] * n, dtype=wp.vec3, device="cpu")
        shapes.color = i32(colors)
        data.shapes = shapes
    else:
        s = SelfContactData()
        s.triangles = wp.array(np.array([[1, 2, 3]], np.int32), dtype=wp.int32, device="cpu")
        s.edges = wp.array(np.array([[0, 1], [2, 3]], np.int32), dtype=wp.int32, device="cpu")
        s.vt_capacity = s.ee_capacity = 1
        s.vt_triangle, s.ee_edge = i32([0]), i32([1])
        s.vt_side = wp.array([1.0], dtype=float, device="cpu")
        s.ee_side = wp.array([1.0], dtype=float, device="cpu")
        s.color = i32([0, 1, 2, 3])
        s.radius, s.ke, s.kd, s.mu = 0.05, ke, kd, mu
        data.surface = s
    return data


CONTACT_CONFIGS = {
    # kind, positions: the particle (or the shape-touching edge or face) / the vertex and the
    # triangle / the two edges, all in contact
    "shape": (0, [[0.1, 0.0, 0.02], [0, 0, 0], [0, 0, 0], [0, 0, 0]]),
    "shape_edge": (0, [[-0.2, 0.0, 0.02], [0.3, 0.05, 0.01], [0, 0, 0], [0, 0, 0]]),
    "shape_face": (0, [[0.0, 0.0, 0.02], [0.2, 0.0, 0.0], [0.0, 0.1, 0.03], [0, 0, 0]]),
    "vertex_triangle": (1, [[0.3, 0.3, 0.02], [0.0, 0.0, 0.0], [1.0, 0.1, 0.05], [0.1, 1.0, -0.05]]),
    "edge_edge": (2, [[-0.5, 0.1, 0.03], [0.6, 0.2, 0.01], [0.1, -0.4, -0.01], [0.2, 0.7, 0.0]]),
}


SHAPE_FEATURES = {  # full-surface records: soft particles, barycentric weights
    "shape_edge": ((0, 1, -1), (0.3, 0.7, 0.0)),
    "shape_face": ((0, 1, 2), (0.2, 0.5, 0.3)),
}


@pytest.mark.parametrize("case", CONTACT_CONFIGS)
def test_contact_force_is_energy_gradient(case):
    """Force = −∂E/∂x_c (finite differences) for the penalty energy; pair forces sum to zero; H is PSD."""
    kind, x = CONTACT_CONFIGS[case]
    x = np.array(x, dtype=np.float32)
    feature = SHAPE_FEATURES.get(case, ((0, -1, -1), (1.0, 0.0, 0.0)))
    data = _contact_data(kind, ke=1.0e3, kd=0.0, mu=0.0, eps_v=1e-2, feature=feature[0], weights=feature[1])
    dt = 0.01
    xs = wp.array(x, dtype=wp.vec3, device="cpu")
    corners = [v for v in feature[0] if v >= 0] if kind == 0 else [0, 1, 2, 3]
    total = np.zeros(3)
    blocks = {}
    for corner in corners:
        probes = np.repeat(x[corner][None], 7, axis=0)
        for axis in range(3):
            probes[1 + 2 * axis, axis] += FD_STEP
            probes[2 + 2 * axis, axis] -= FD_STEP
        force, hessian, energy = (wp.zeros(1, dtype=wp.vec3), wp.zeros(1, dtype=wp.mat33), wp.zeros(7, dtype=float))
        wp.launch(
            _eval_contact,
            dim=7,
            inputs=[kind, corner, xs, xs, data, dt, wp.array(probes, dtype=wp.vec3)],
            outputs=[force, hessian, energy],
            device="cpu",
        )
        e = energy.numpy().astype(np.float64)
        fd = -np.array([(e[1 + 2 * a] - e[2 + 2 * a]) / (2 * FD_STEP) for a in range(3)])
        f = force.numpy()[0].astype(np.float64)
        assert e[0] > 0.0, (case, corner)  # the configurations are in contact
        np.testing.assert_allclose(
            f, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(fd).max(), err_msg=f"{case} corner {corner}"
        )
        eig = np.linalg.eigvalsh(hessian.numpy()[0].astype(np.float64))
        assert eig.min() >= -1e-6 * eig.max()  # PSD up to float32 rounding
        total += f
        blocks[corner] = hessian.numpy()[0].astype(np.float64)
    if kind != 0:
        assert np.abs(total).max() < 1e-4 * np.abs(f).max() + 1e-5  # equal and opposite (weights sum to zero)
    if case in SHAPE_FEATURES:
        # The record is a particle contact at the soft point c = Σ b_k x_k: its corners share that
        # contact's force by weight (summing to it) and its Hessian by weight² (all colors distinct).
        b = np.array(feature[1])
        c = sum(b[k] * x[k].astype(np.float64) for k in corners)
        point = np.zeros_like(x)
        point[0] = c
        f_c, h_c = _eval_at(0, 0, point, _contact_data(0, ke=1.0e3, kd=0.0, mu=0.0, eps_v=1e-2), dt)
        np.testing.assert_allclose(total, f_c, rtol=1e-5, atol=1e-6 * np.abs(f_c).max())
        for k in corners:
            np.testing.assert_allclose(blocks[k], b[k] ** 2 * h_c, rtol=1e-5, atol=1e-6 * np.abs(h_c).max())


def _eval_at(kind, corner, x, data, dt):
    """(force, Hessian) of ``corner`` of the contact in ``data`` at positions ``x`` (float64)."""
    xs = wp.array(np.asarray(x, dtype=np.float32), dtype=wp.vec3, device="cpu")
    probes = wp.array(np.asarray(x, dtype=np.float32)[corner : corner + 1], dtype=wp.vec3, device="cpu")
    force, hessian, energy = (wp.zeros(1, dtype=wp.vec3), wp.zeros(1, dtype=wp.mat33), wp.zeros(1, dtype=float))
    wp.launch(_eval_contact, dim=1, inputs=[kind, corner, xs, xs, data, dt, probes], outputs=[force, hessian, energy])
    return force.numpy()[0].astype(np.float64), hessian.numpy()[0].astype(np.float64)


@pytest.mark.parametrize("plain", [False, True])
def test_self_contact_hessian_weight_of_corners_sharing_a_color(plain):
    """A vertex–triangle pair whose vertex and first triangle corner share a color: corner c's block
    is ω_c k_c nnᵀ with the Jacobi row sum ω_c = |w_c| (|w_0| + |w_1|) (ours), or Newton's ω_c = w_c²
    (``self_contact_jacobi_hessian=False``), w = (1, −b) from the closed-form projection onto the
    face; the forces are the same either way."""
    _kind, x = CONTACT_CONFIGS["vertex_triangle"]
    x = np.array(x, dtype=np.float64)
    ke = 1.0e3
    data = _contact_data(1, ke=ke, kd=0.0, mu=0.0, eps_v=1e-2)
    surface = data.surface
    surface.color = wp.array(np.array([0, 0, 2, 3], np.int32), dtype=wp.int32, device="cpu")
    surface.plain_hessian = int(plain)
    data.surface = surface
    # Closed form: the vertex projects inside the face, so n is the face normal on its side.
    p, a, b, c = x
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    n *= np.sign(np.dot(p - a, n))
    foot = p - np.dot(p - a, n) * n
    bary = np.linalg.lstsq(np.vstack([np.stack([a, b, c], axis=1), np.ones(3)]), np.append(foot, 1.0), rcond=None)[0]
    assert bary.min() > 0.0  # interior: a face contact
    w = np.array([1.0, -bary[0], -bary[1], -bary[2]])
    same = np.abs(w[0]) + np.abs(w[1])  # the corners of color 0
    for corner in range(4):
        f, h = _eval_at(1, corner, x, data, 0.01)
        omega = w[corner] ** 2 if plain or corner > 1 else np.abs(w[corner]) * same
        np.testing.assert_allclose(h, omega * ke * np.outer(n, n), rtol=1e-4, atol=1e-4 * ke)
        penetration = 0.05 - np.dot(p - foot, n)
        np.testing.assert_allclose(f, w[corner] * ke * penetration * n, rtol=1e-4, atol=1e-6)


@wp.kernel
def _eval_friction(
    deltas: wp.array[wp.vec3], n: wp.vec3, eps_u: float, f_out: wp.array[wp.vec3], e_out: wp.array[float]
):
    i = wp.tid()
    f, h = friction_force_hessian(0.5, 2.0, n, deltas[i], eps_u)
    f_out[i] = f
    e_out[i] = friction_energy(0.5, 2.0, n, deltas[i], eps_u)


def test_friction_force_is_gradient_of_smoothed_potential():
    """−∂D/∂Δ of D = μλ f₀(‖u‖) matches finite differences in both regimes of f₁; no normal component."""

    n = np.array([0.0, 0.6, 0.8], dtype=np.float32)
    eps_u = 1.0e-2
    step = 1.0e-5  # [m] well inside the smoothed band 1e-2
    for base in ([3e-3, 1e-3, 0.0], [4e-2, -1e-2, 5e-3]):  # |u| < ε_u (static) and |u| > ε_u (sliding)
        base = np.array(base, dtype=np.float32)
        deltas = np.repeat(base[None], 7, axis=0)
        for a in range(3):
            deltas[1 + 2 * a, a] += step
            deltas[2 + 2 * a, a] -= step
        f, e = wp.zeros(7, dtype=wp.vec3), wp.zeros(7, dtype=float)
        wp.launch(
            _eval_friction,
            dim=7,
            inputs=[wp.array(deltas, dtype=wp.vec3), wp.vec3(*n), eps_u],
            outputs=[f, e],
            device="cpu",
        )
        e = e.numpy().astype(np.float64)
        fd = -np.array([(e[1 + 2 * a] - e[2 + 2 * a]) / (2 * step) for a in range(3)])
        np.testing.assert_allclose(f.numpy()[0], fd, rtol=1e-2, atol=1e-3 * np.abs(fd).max())
        assert abs(float(np.dot(f.numpy()[0], n))) < 1e-6
        assert np.linalg.norm(f.numpy()[0]) <= 0.5 * 2.0 * (1 + 1e-5)  # never beyond μλ


# ------------------------------------------------------------------ particle–shape contact


DROP_DT = 1.0 / 240.0  # 60 Hz, 4 substeps
DRIFT_BOUND = 1.0e-4  # [m] over 2 s at rest: 2 % of the 5 mm thickness
DROP_KE = 1.0e5  # [N/m] stiff enough that the 1.4 m/s impact of the 8 kg cube stays inside the radius


def test_soft_cube_drop_comes_to_rest(record_property):
    """A soft cube dropped on the ground: no NaN, penetration below the particle radius, no drift at rest."""
    b = newton.ModelBuilder()
    _ground(b, ke=DROP_KE)
    _soft_cube(b, (0.0, 0.0, 0.1), cell=0.05)
    sim = _Sim(_finalize(b, ke=DROP_KE), DROP_DT, iterations=10)
    depth = 0.0
    for _ in range(240):  # 1 s: fall 0.1 m, bounce, settle
        sim.step()
        depth = max(depth, RADIUS - float(sim.q[:, 2].min()))
    com_start = sim.q.mean(axis=0)
    for _ in range(480):  # 2 s at rest
        sim.step()
        depth = max(depth, RADIUS - float(sim.q[:, 2].min()))
    q = sim.q
    drift = float(np.linalg.norm(q.mean(axis=0) - com_start))
    record_property("penetration_mm", 1e3 * depth)
    record_property("drift_mm", 1e3 * drift)
    print(
        f"drop: max penetration {1e3 * depth:.3f} mm of {1e3 * RADIUS} mm; drift at rest over 2 s {1e6 * drift:.2f} µm"
    )
    assert np.isfinite(q).all()
    assert 0.0 < depth < RADIUS
    assert drift < DRIFT_BOUND
    assert np.abs(sim.qd).max() < 0.01  # at rest [m/s]
    assert sim.solver.contact_flags == (True, False, False)  # shapes, no self-contact, no attachments
    _print_contact_cost(sim)


def test_line_search_includes_contact_energy():
    """With line search the contact energy is in each vertex's merit: the dropped cube rests on the ground."""
    b = newton.ModelBuilder()
    _ground(b, ke=DROP_KE)
    _soft_cube(b, (0.0, 0.0, 0.02), cell=0.05)
    sim = _Sim(_finalize(b, ke=DROP_KE), DROP_DT, iterations=10, line_search=True)
    lowest = np.inf
    for _ in range(6):  # 0.375 s: in contact from the first chunk, at rest (|v| < 0.01 m/s) from the fourth
        sim.step(15)
        lowest = min(lowest, float(sim.q[:, 2].min()))
    assert np.isfinite(sim.q).all()
    assert 0.0 < lowest < RADIUS  # in contact, not through the ground (without the contact term it falls through)
    assert np.abs(sim.qd).max() < 0.05


def _print_contact_cost(sim, steps=60):
    """Per-step cost of contact handling on the resting cube: solver with vs without contacts, and collide()."""
    free = newton.ModelBuilder()
    _soft_cube(free, (0.0, 0.0, 0.1), cell=0.05)
    free_sim = _Sim(_finalize(free), DROP_DT, collide=False, iterations=10)
    free_sim.step()

    def per_step(fn):
        start = time.perf_counter()
        for _ in range(steps):
            fn()
        return (time.perf_counter() - start) / steps

    s0, s1 = sim.s0, sim.s1
    with_contacts = per_step(lambda: sim.solver.step(s0, s1, None, sim.contacts, sim.dt))
    without = per_step(lambda: free_sim.solver.step(free_sim.s0, free_sim.s1, None, None, sim.dt))
    collide = per_step(lambda: sim.pipeline.collide(s0, sim.contacts))
    print(
        f"contact cost per step (CPU, 64-vertex cube on the ground, 10 iterations): solver "
        f"{1e3 * with_contacts:.2f} ms with contacts vs {1e3 * without:.2f} ms without "
        f"(+{1e3 * (with_contacts - without):.2f} ms), Newton collide() {1e3 * collide:.2f} ms"
    )


MU = 0.5
FRICTION_EPSILON = newton_vbd.VBDConfig().friction_epsilon  # [m/s]
SLIDE_RTOL = 0.10  # the bound on the sliding acceleration


def _incline(tan_theta, seconds):
    """Cube settled on the ground under vertical gravity, then gravity tilted by θ (an incline of angle θ)."""
    b = newton.ModelBuilder()
    _ground(b, mu=MU)
    _soft_cube(b, (0.0, 0.0, RADIUS), cell=0.05)
    model = _finalize(b, mu=MU)  # μ = √(μ_soft μ_shape) = MU
    sim = _Sim(model, DROP_DT, iterations=10)
    sim.step(120)  # 0.5 s: the contact load builds up
    theta = np.arctan(tan_theta)
    model.gravity.assign([wp.vec3(G * np.sin(theta), 0.0, -G * np.cos(theta))])
    x = [sim.q[:, 0].mean()]
    for _ in range(int(round(seconds / DROP_DT))):
        sim.step()
        x.append(sim.q[:, 0].mean())
    return theta, np.array(x) - x[0], sim


def test_incline_static_friction_holds(record_property):
    """tan θ = 0.6 μ: the cube sticks; it creeps slower than the documented bound ε_v per second."""
    tan_theta = 0.6 * MU
    theta, x, sim = _incline(tan_theta, seconds=2.0)
    per_second = int(round(1.0 / DROP_DT))
    creep = float(x[-1] - x[-1 - per_second])  # [m] in the last second
    bound = FRICTION_EPSILON * (1.0 - np.sqrt(1.0 - tan_theta / MU))  # uniform-load creep speed (friction.py)
    record_property("creep_mm_per_s", 1e3 * creep)
    print(
        f"incline tan θ = {tan_theta} < μ = {MU}: displacement after 2 s {1e3 * x[-1]:.3f} mm, creep "
        f"{1e3 * creep:.3f} mm/s (uniform-load estimate {1e3 * bound:.3f} mm/s, "
        f"bound ε_v = {1e3 * FRICTION_EPSILON} mm/s)"
    )
    assert np.isfinite(x).all()
    assert 0.0 <= creep < FRICTION_EPSILON * 1.0
    assert x[-1] < 2.0 * FRICTION_EPSILON * 2.0  # 2 s at the bound, with 2× for the elastic shear of the cube


def test_incline_slides_above_friction_angle(record_property):
    """tan θ = 1.4 μ: the cube slides with acceleration g (sin θ − μ cos θ) within 10 %."""
    theta, x, sim = _incline(1.4 * MU, seconds=1.5)
    t = DROP_DT * np.arange(len(x))
    window = t > 0.25  # past the onset of sliding
    accel = 2.0 * np.polyfit(t[window], x[window], 2)[0]
    expected = G * (np.sin(theta) - MU * np.cos(theta))
    record_property("slide_accel_error", accel / expected - 1.0)
    print(
        f"incline tan θ = {1.4 * MU}: sliding acceleration {accel:.4f} m/s², expected {expected:.4f} "
        f"({accel / expected - 1:+.2%})"
    )
    assert abs(accel / expected - 1.0) < SLIDE_RTOL


KINEMATIC_SPEED = 0.2  # [m/s] of the platform
DRAG_FRACTION = 0.9  # of the platform's travel the cube must follow (it sticks after ~0.05 s of slip)


def test_kinematic_box_drags_resting_cube():
    """A kinematic box moving sideways under a resting soft cube carries it by friction."""
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, MU
    body = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.05), wp.quat_identity()), is_kinematic=True)
    b.add_shape_box(body, hx=0.3, hy=0.3, hz=0.05, cfg=cfg)
    cube = _soft_cube(b, (-0.075, -0.075, 0.1 + RADIUS), cell=0.05)
    sim = _Sim(_finalize(b, mu=MU), DROP_DT, iterations=10)
    sim.step(60)  # settle on the platform
    x0, box_x = sim.q[cube, 0].mean(), 0.0
    for _ in range(240):  # 1 s of platform motion, prescribed through state.body_q / body_qd
        sim.s0.body_q.assign([wp.transform(wp.vec3(box_x, 0.0, 0.05), wp.quat_identity())])
        sim.s0.body_qd.assign([wp.spatial_vector(KINEMATIC_SPEED, 0.0, 0.0, 0.0, 0.0, 0.0)])
        sim.step()
        box_x += KINEMATIC_SPEED * DROP_DT
    moved = sim.q[cube, 0].mean() - x0
    print(f"kinematic platform moved {box_x:.4f} m, the cube {moved:.4f} m")
    assert DRAG_FRACTION * box_x < moved < 1.05 * box_x
    assert sim.q[:, 2].min() > 0.1  # still on the platform
    # A kinematic body moves with its prescribed velocity over the step: it ends h·v past the set pose.
    np.testing.assert_allclose(sim.s0.body_q.numpy()[0, :3], [box_x, 0.0, 0.05], atol=1e-6)


SPHERE_RADIUS = 0.15  # [m]
CLOTH_DT = 1.0 / 600.0  # 60 Hz, 10 substeps


def _cloth(b, corner, radius):
    b.add_cloth_grid(
        pos=wp.vec3(*corner),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=10,
        dim_y=10,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0e-3,
        edge_kd=0.0,
        particle_radius=radius,
    )


def test_cloth_drapes_over_sphere(record_property):
    """A 10×10 cloth dropped on a sphere drapes over it without a vertex passing into the sphere."""
    radius = 0.01
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 1.0, MU
    b.add_shape_sphere(body=-1, xform=wp.transform_identity(), radius=SPHERE_RADIUS, cfg=cfg)
    _cloth(b, (-0.25, -0.25, SPHERE_RADIUS + 0.05), radius)
    sim = _Sim(_finalize(b, ke=1.0e4, kd=1.0, mu=MU), CLOTH_DT, iterations=10)
    clearance = np.inf
    for _ in range(10):
        sim.step(60)
        clearance = min(clearance, float(np.linalg.norm(sim.q, axis=1).min() - SPHERE_RADIUS))
    q = sim.q
    record_property("sphere_penetration_mm", 1e3 * (radius - clearance))
    print(
        f"cloth on sphere: min clearance {1e3 * clearance:.2f} mm (contact distance {1e3 * radius} mm, "
        f"penetration {1e3 * (radius - clearance):.2f} mm); lowest point z = {q[:, 2].min():.3f} m"
    )
    assert np.isfinite(q).all()
    assert clearance > 0.0  # no vertex inside the sphere
    assert q[:, 2].min() < 0.0  # the cloth hangs down past the sphere's equator: it draped
    assert q[:, 2].max() < SPHERE_RADIUS + 2 * radius  # and rests on top


def test_hanging_cloth_drop_in_rests_on_ground():
    """Newton's cloth_hanging example, long enough to reach its ground plane, stays above it (captured graph)."""
    import newton.examples
    from newton.examples.cloth.example_cloth_hanging import Example

    args = Example.create_parser().parse_args(["--viewer", "null", "--solver", "vbd", "--width", "48", "--height", "4"])
    example = Example(newton.viewer.ViewerNull(num_frames=1), args)
    example.solver = newton_vbd.SolverVBD(example.model, iterations=example.iterations)
    example.capture()
    lowest = np.inf
    for _ in range(75):  # 1.25 s: the 4.8 m cloth hanging from z = 4 m swings onto the ground by ~1 s
        example.step()
        lowest = min(lowest, float(example.state_0.particle_q.numpy()[:, 2].min()))
    print(f"hanging cloth: lowest particle z {lowest:.4f} m (particle radius 0.05 m)")
    example.test_final()  # every particle above the ground, in a reasonable volume
    assert lowest < 0.06  # it did reach the ground


# ------------------------------------------------------------------ self-contact


SELF_DT = 1.0 / 600.0  # 60 Hz, 10 substeps
MOMENTUM_RTOL = 0.05  # the bound


def test_head_on_soft_bodies_conserve_momentum(record_property):
    """Two soft cubes collide head-on without gravity: momentum kept within 5 %, no crossing of the surfaces."""
    b = newton.ModelBuilder()
    left = _soft_cube(b, (-0.17, 0.0, 1.0), cell=0.05, vel=(1.0, 0.0, 0.0))
    right = _soft_cube(b, (0.0, 0.0, 1.0), cell=0.05)
    model = _finalize(b, ke=1.0e4, kd=0.0, mu=0.0, gravity=(0.0, 0.0, 0.0))
    sim = _Sim(model, SELF_DT, collide=False, iterations=10, self_contact=True, self_contact_radius=THICKNESS)
    mass = model.particle_mass.numpy()[:, None]
    p0 = (mass * sim.qd).sum(axis=0)
    tets = model.tet_indices.numpy()
    left_tets, right_tets = tets[(tets < left.stop).all(axis=1)], tets[(tets >= right.start).all(axis=1)]
    gap, inside = np.inf, 0
    for _ in range(60):  # 0.1 s: approach (20 mm), contact, apart again by 0.07 s (then 0.27 and 0.73 m/s)
        sim.step()
        q = sim.q
        gap = min(gap, float(q[right, 0].min() - q[left, 0].max()))
        inside += int(_inside_tets(q[left], q, right_tets).sum() + _inside_tets(q[right], q, left_tets).sum())
    p1 = (mass * sim.qd).sum(axis=0)
    error = float(np.linalg.norm(p1 - p0) / np.linalg.norm(p0))
    v = sim.qd
    record_property("momentum_error", error)
    print(
        f"head-on: momentum error {error:.3%}, min gap between the faces {1e3 * gap:.2f} mm (thickness "
        f"{1e3 * THICKNESS} mm: penetration {1e3 * (THICKNESS - gap):.2f} mm); velocities after "
        f"{v[left, 0].mean():.3f}, {v[right, 0].mean():.3f} m/s"
    )
    assert error < MOMENTUM_RTOL
    assert gap > 0.0 and inside == 0  # the faces never crossed, no vertex inside the other body
    assert v[right, 0].mean() > v[left, 0].mean()  # they separated


MASS_RATIO = 2000.0
CHUNKS = 10
"""The scene's first 0.17 s, in chunks of 10 steps: the fall, the impact and its least volume (at 0.06-0.07 s:
98.99 % without and with a coarse level, 98.95 % multilevel, measured; the same over 0.33 s), the rebound and
the second touch-down, in contact at the end (multilevel: 0.9951 kept then). Where coarse moves ignored the
contact vertices, the cubes crossed at 0.06 s and the small one was crushed to 57 % at 0.1 s."""
VOLUME_KEPT = 0.9  # the bound


@pytest.mark.parametrize(
    ("coarse_levels", "multilevel"), [(0, False), (1, False), (0, True)], ids=["0", "1", "multilevel"]
)
def test_mass_ratio_heavy_cube_on_small_cube(coarse_levels, multilevel, record_property):
    """Paper Fig. 20: a cube 2000× heavier dropped on a small cube: the small one keeps ≥ 90 % of its volume
    (also with a coarse level, issue 18's stress scenes: contact vertices are held out of coarse moves;
    and with the multilevel cycle, issue 30 item 5, whose corrections hold the self-contact vertices)."""
    b = newton.ModelBuilder()
    _ground(b, ke=1.0e6, kd=10.0)
    material = {"k_mu": 3.0e6, "k_lambda": 3.0e7, "k_damp": 0.0}
    small_cell, heavy_cell = 0.02, 0.015
    small = _soft_cube(b, (-1.5 * small_cell, -1.5 * small_cell, RADIUS), cell=small_cell, density=100.0, **material)
    heavy_density = 100.0 * MASS_RATIO * (small_cell / heavy_cell) ** 3
    heavy = _soft_cube(
        b,
        (-1.5 * heavy_cell, -1.5 * heavy_cell, RADIUS + 3 * small_cell + 0.01),
        cell=heavy_cell,
        density=heavy_density,
        **material,
    )
    model = _finalize(b, ke=1.0e6, kd=10.0)
    mass = model.particle_mass.numpy()
    assert mass[heavy].sum() / mass[small].sum() == pytest.approx(MASS_RATIO, rel=1e-4)
    sim = _Sim(
        model,
        SELF_DT,
        iterations=20,
        self_contact=True,
        self_contact_radius=0.002,
        self_contact_margin=0.004,
        coarse_levels=coarse_levels,
        multilevel=multilevel,
    )
    tets = model.tet_indices.numpy()
    small_tets, heavy_tets = tets[(tets < small.stop).all(axis=1)], tets[(tets >= heavy.start).all(axis=1)]
    rest_volume = _tet_volume(sim.q, small_tets)
    kept, inside = 1.0, 0
    for _ in range(CHUNKS):  # 0.17 s: fall 1 cm, impact, rebound, second touch-down
        sim.step(10)
        q = sim.q
        kept = min(kept, _tet_volume(q, small_tets) / rest_volume)
        inside += int(_inside_tets(q[heavy], q, small_tets).sum() + _inside_tets(q[small], q, heavy_tets).sum())
    q = sim.q
    record_property("small_cube_min_volume", kept)
    print(
        f"mass ratio {MASS_RATIO:g}, {coarse_levels} coarse levels, multilevel {multilevel}: small cube keeps "
        f"≥ {kept:.2%} of its volume; "
        f"heavy cube bottom at "
        f"{q[heavy, 2].min():.4f} m (rest 0.0670 m); vertices inside the other cube: {inside}"
    )
    assert np.isfinite(q).all()
    assert kept >= VOLUME_KEPT
    assert inside == 0
    assert q[heavy, 2].min() > 3 * small_cell * 0.8  # it rests on the small cube, not beside or through it
    if multilevel:  # resting on it: a correction moves no vertex of a vertex–triangle or edge–edge pair
        particles, s0, s1 = sim.solver.particles, sim.s0, sim.s1
        sim.pipeline.collide(s0, sim.contacts)
        particles.initialize(s0, s1, sim.contacts, SELF_DT)
        surface = particles.contacts.surface.data
        counts = (surface.vt_count, surface.corner_count, surface.endpoint_count)
        held = np.logical_or.reduce([c.numpy() > 0 for c in counts])
        before = s1.particle_q.numpy().copy()
        particles.multilevel.correct(particles, s0, s1, SELF_DT, 0)
        after = s1.particle_q.numpy()
        assert held[small].any() and held[heavy].any()
        np.testing.assert_array_equal(after[held], before[held])
        assert np.abs(after - before)[~held].max() > 0.0


def test_cloth_folding_on_itself_does_not_self_intersect(record_property):
    """Half a cloth leaning over the other half falls onto it: no edge pierces a triangle, layers stay apart."""
    radius = 0.01
    b = newton.ModelBuilder()
    _ground(b, ke=1.0e4, kd=1.0)
    _cloth(b, (-0.25, -0.25, radius), radius)
    model = _finalize(b, ke=1.0e4, kd=1.0, mu=MU)
    sim = _Sim(model, CLOTH_DT, iterations=10, self_contact=True, self_contact_radius=THICKNESS)
    q = sim.q
    rest = model.particle_q.numpy()
    upper = rest[:, 1] > 1e-6  # hinge along y = 0: the upper half starts leaning 110° over the lower half
    angle = np.deg2rad(110.0)
    q[upper, 1], q[upper, 2] = rest[upper, 1] * np.cos(angle), radius + rest[upper, 1] * np.sin(angle)
    sim.s0.particle_q.assign(q)
    tris = model.tri_indices.numpy()
    crossings = 0
    for _ in range(14):  # 0.7 s: the upper half lands on the lower half (by 0.65 s; its far edge at 15 mm)
        sim.step(30)
        crossings += _edge_triangle_crossings(sim.q, tris)
    q = sim.q
    far_top, far_bottom = rest[:, 1] > 0.1, rest[:, 1] < -0.1  # away from the fold
    separation = float(q[far_top, 2].min() - q[far_bottom, 2].max())
    record_property("layer_separation_mm", 1e3 * separation)
    print(
        f"cloth fold: layer separation {1e3 * separation:.2f} mm (thickness {1e3 * THICKNESS} mm), "
        f"edge–triangle crossings {crossings}"
    )
    assert np.isfinite(q).all()
    assert crossings == 0
    assert q[far_top, 2].max() < 0.05  # the upper half has landed
    assert separation > 0.5 * THICKNESS  # without self-contact the layers coincide (separation ≈ 0)


# ------------------------------------------------------------------ solver integration


def test_chebyshev_skips_vertices_in_contact():
    x = wp.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=wp.vec3)
    prev1 = wp.array([[0.5, 0.0, 0.0], [1.5, 0.0, 0.0]], dtype=wp.vec3)
    prev2 = wp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=wp.vec3)
    mass = wp.array([1.0, 1.0], dtype=float)
    flags = wp.array([int(newton.ParticleFlags.ACTIVE)] * 2, dtype=wp.int32)
    in_contact = wp.array([0, 3], dtype=wp.int32)
    x_start = wp.zeros(2, dtype=wp.vec3)  # displacements from the origin: d = x
    d = wp.clone(x)
    wp.launch(chebyshev_update, dim=2, inputs=[mass, flags, 1.5, in_contact, x_start], outputs=[x, d, prev1, prev2])
    np.testing.assert_allclose(x.numpy()[:, 0], [1.5, 2.0])  # vertex 0 extrapolated, vertex 1 (in contact) not


def test_adaptive_initialization_keeps_resting_cube_out_of_ground():
    """Paper Sec. 3.7: on a resting body the adaptive guess drops the gravity term (ã ≈ 0), so the
    initial guess is not pushed h²g into the ground; Chebyshev on a resting cube stays stable."""
    b = newton.ModelBuilder()
    _ground(b)
    _soft_cube(b, (0.0, 0.0, RADIUS), cell=0.05)
    model = _finalize(b)
    sim = _Sim(model, DROP_DT, iterations=10, chebyshev_rho=0.8)
    sim.step(120)
    bottom = sim.q[:, 2] < 0.5 * 0.05
    x_t = sim.q
    solver = sim.solver
    solver.particles.predict_and_initialize(sim.s0, sim.s1, DROP_DT)
    guess_drop = float((x_t[bottom, 2] - sim.s1.particle_q.numpy()[bottom, 2]).max())
    assert guess_drop < 0.05 * G * DROP_DT**2  # vs h²g for the inertia-and-acceleration guess
    assert np.isfinite(sim.q).all() and sim.q[:, 2].min() > 0.0
    assert np.abs(sim.qd).max() < 0.05


def _generated_source(kernel) -> str:
    import glob
    import os

    kernel.module.load(wp.get_device("cpu"))
    path = os.path.join(wp.config.kernel_cache_dir, kernel.module.get_module_identifier())
    (source,) = glob.glob(os.path.join(path, "*.cpp"))
    with open(source) as f:
        return f.read()


def test_contact_code_compiles_only_when_the_scene_has_contacts():
    b = newton.ModelBuilder()
    _soft_cube(b, (0.0, 0.0, 0.1), cell=0.05)
    bare = newton_vbd.SolverVBD(_finalize(b))
    assert bare.contact_flags == (False, False, False)
    assert "contact_force_hessian" not in _generated_source(bare.particles.block_solve)
    _ground(b)
    model = _finalize(b)
    shapes = newton_vbd.SolverVBD(model)
    src = _generated_source(shapes.particles.block_solve)
    assert "shape_contact_force_hessian" in src and "vt_contact_force_hessian" not in src
    both = newton_vbd.SolverVBD(model, self_contact=True)
    src = _generated_source(both.particles.block_solve)
    assert "vt_contact_force_hessian" in src and "ee_contact_force_hessian" in src


def test_contact_overflow_is_counted_and_warned():
    """Buffers are sized at construction; contacts beyond them are counted and reported, not lost silently."""
    b = newton.ModelBuilder()
    cfg = _ground(b)
    slab = wp.transform(wp.vec3(0.5, 0.0, -0.05), wp.quat_identity())  # its top face coincides with the ground
    b.add_shape_box(body=-1, xform=slab, hx=1.0, hy=1.0, hz=0.05, cfg=cfg)
    _soft_cube(b, (0.0, 0.0, RADIUS), cell=0.05)
    _soft_cube(b, (0.0, 0.0, RADIUS + 0.15 + THICKNESS), cell=0.05)
    model = _finalize(b)
    sim = _Sim(
        model,
        DROP_DT,
        iterations=2,
        shape_contact_capacity=1,
        self_contact=True,
        self_contact_capacity=1,
        self_contact_corner_capacity=2,
    )
    sim.step(2)
    with pytest.warns(UserWarning, match="dropped contacts"):
        dropped = sim.solver.contact_overflow(reset=True)
    print("overflow counts:", dropped)
    assert dropped["particle_shape"] > 0  # ground + box under the bottom particles, one slot each
    assert dropped["vertex_triangle"] > 0 and dropped["triangle_corner"] > 0
    default = _Sim(model, DROP_DT, iterations=2, self_contact=True)
    default.step(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not any(default.solver.contact_overflow().values())  # default capacities: nothing dropped
    assert not any(v for v in sim.solver.particles.contacts.shape_overflow.numpy())  # reset


def test_graph_capture_with_contacts_matches_direct_launch():
    """A step with shape contacts and self-contact (BVH refit, swept detection) replays from a graph."""
    b = newton.ModelBuilder()
    _ground(b)
    _soft_cube(b, (0.0, 0.0, RADIUS), cell=0.05, dims=2)
    _soft_cube(b, (0.02, 0.0, RADIUS + 0.1 + 0.004), cell=0.05, dims=2, vel=(0.0, 0.0, -0.5))
    model = _finalize(b)
    config = newton_vbd.VBDConfig(iterations=6, self_contact=True, collision_interval=2, chebyshev_rho=0.8)
    direct, captured = newton_vbd.SolverVBD(model, config), newton_vbd.SolverVBD(model, config)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    pipeline.collide(state, contacts)
    out_direct, out_graph = model.state(), model.state()
    direct.step(state, out_direct, None, contacts, DROP_DT)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(state, out_graph, None, contacts, DROP_DT)
    out_graph.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    assert direct.particles.contacts.vertex_contacts.numpy().sum() > 0  # the step had contacts of both kinds
    assert direct.particles.contacts.surface.data.vt_count.numpy().sum() > 0


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"friction_epsilon": 0.0}, "friction_epsilon must be a finite number > 0"),
        ({"self_contact_radius": -1.0}, "self_contact_radius must be"),
        ({"self_contact_margin": 0.001}, "self_contact_margin .* must be >= self_contact_radius"),
        ({"collision_interval": -1}, "collision_interval must be an int >= 0"),
        ({"shape_contact_capacity": 0}, "shape_contact_capacity must be an int >= 1"),
        ({"self_contact": 1}, "self_contact must be a bool"),
    ],
)
def test_bad_contact_parameters(overrides, message):
    with pytest.raises(ValueError, match=message):
        newton_vbd.VBDConfig(**overrides)


def test_kinematic_and_dynamic_bodies_accepted():
    """Kinematic bodies are colliders, dynamic ones 6-DoF blocks (newton_vbd.rigid.system)."""
    b = newton.ModelBuilder()
    b.add_body(mass=1.0, inertia=wp.mat33(np.eye(3, dtype=np.float32) * 0.01), is_kinematic=True)
    b.add_particle(pos=wp.vec3(0.0, 0.0, 1.0), vel=wp.vec3(0.0), mass=1.0)
    assert newton_vbd.SolverVBD(b.finalize("cpu")).rigid.solved_count == 0
    b.add_body(mass=1.0, inertia=wp.mat33(np.eye(3, dtype=np.float32) * 0.01))
    assert newton_vbd.SolverVBD(b.finalize("cpu")).rigid.solved_count == 1


def test_body_particle_contact_counts_lists_each_dynamic_bodys_contacts():
    """Newton's ``solver.body_particle_contact_counts``, as its coupled solvers read it: this step's soft
    contact records on each dynamic body (3 particles pressing on one), none on a kinematic body."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    radius, depth = 0.05, 0.01
    plates = []
    for x, kinematic, count in ((0.0, False, 3), (3.0, True, 2)):
        body = b.add_body(
            xform=wp.transform(wp.vec3(x, 0.0, 0.0), wp.quat_identity()),
            mass=1.0e3,
            inertia=wp.mat33(np.eye(3) * 1.0e3),
            is_kinematic=kinematic,
        )
        b.add_shape_box(body, hx=0.5, hy=0.5, hz=0.1)
        plates.append(body)
        for i in range(count):
            b.add_particle(
                pos=(x + 0.2 * (i - 1), 0.0, 0.1 + radius - depth), vel=(0.0, 0.0, 0.0), mass=1.0, radius=radius
            )
    model = b.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=2)
    assert solver.body_particle_contact_counts.numpy().tolist() == [0, 0]  # before any step
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    pipeline.collide(s0, contacts)
    solver.step(s0, s1, None, contacts, 1.0 / 60.0)
    n = int(contacts.soft_contact_count.numpy()[0])
    shape_body = model.shape_body.numpy()[contacts.soft_contact_shape.numpy()[:n]]
    assert [int(np.sum(shape_body == p)) for p in plates] == [3, 2]  # the pipeline's records
    assert solver.body_particle_contact_counts.numpy().tolist() == [3, 0]


# ------------------------------------------------------------------ full-surface (edge/face) contacts

BAR_TOP = 0.05  # [m] the top of the static bar under the cloth
PARTICLE_MASS = 0.1  # [kg] add_cloth_grid's mass is per particle
SURFACE_DT = 1.0 / 600.0


def _cloth_on_bar(full_surface: bool):
    """A 0.2 m square of cloth (two triangles) lying flat just above a thin static bar (4 cm square,
    10 cm tall) under its middle: no vertex is over the bar; only the diagonal edge and the two
    faces cross it, so only full-surface contacts can hold the cloth."""
    model = _cloth_on_bar_model()
    return (model, *_bar_pipeline(model, full_surface))


def _bar_pipeline(model, full_surface: bool):
    pipeline = newton.CollisionPipeline(
        model, soft_contact_gap=0.01, enable_rigid_soft_full_surface_contact=full_surface
    )
    return pipeline, pipeline.contacts()


def _cloth_on_bar_model():
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    cfg = newton.ModelBuilder.ShapeConfig(ke=1.0e3, kd=10.0, mu=1.0)
    b.add_shape_box(-1, xform=wp.transform((0.0, 0.0, 0.0), wp.quat_identity()), hx=0.02, hy=0.02, hz=BAR_TOP, cfg=cfg)
    b.add_cloth_grid(
        pos=wp.vec3(-0.1, -0.1, BAR_TOP + 0.01),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=1,
        dim_y=1,
        cell_x=0.2,
        cell_y=0.2,
        mass=PARTICLE_MASS,
        particle_radius=0.01,
        tri_ke=5.0e2,
        tri_kd=1.0e-1,
    )
    b.color()
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e3, 10.0, 1.0
    return model


@pytest.mark.parametrize("full_surface", [True, False])
def test_cloth_rests_on_a_bar_by_its_edge_and_faces(full_surface, record_property):
    """With full-surface contacts the cloth rests on the bar between its vertices, and the contact
    forces carry its weight (m g, the static balance); with particle contacts only it falls past."""
    model, pipeline, contacts = _cloth_on_bar(full_surface)
    solver = newton_vbd.SolverVBD(model, iterations=10)
    observables = solver.observables({"contact_f"}, contacts=contacts)

    def step(s0, s1):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, SURFACE_DT, observables=observables)
        return s1, s0

    loop = GraphLoop(step, model.state(), model.state())
    loop.run(600)  # 1 s
    s0 = loop.s0
    z = s0.particle_q.numpy()[:, 2]
    if not full_surface:
        assert z.max() < 0.0  # nothing under a vertex: the cloth slid off the bar and fell
        return
    indices = contacts.soft_contact_indices.numpy()[: int(contacts.soft_contact_count.numpy()[0])]
    assert (indices[:, 1] >= 0).all() and (indices[:, 0] >= 0).all()  # edge and face records only
    assert z.min() > BAR_TOP  # resting on the bar (the contact distance is the 1 cm radius)
    # At rest but for a lightly damped rocking about the bar (±1 cm/s at the diagonal's ends),
    # which moves no mass up or down on average:
    assert np.abs(s0.particle_qd.numpy().mean(axis=0)).max() < 1e-3
    soft = observables.contact_f.numpy()[contacts.rigid_contact_max :]
    on_bar = soft[: len(indices), :3].sum(axis=0)  # the force on the bar: the cloth's weight, downwards
    weight = float(model.particle_mass.numpy().sum()) * G
    record_property("support_over_weight", float(-on_bar[2] / weight))
    assert -on_bar[2] == pytest.approx(weight, rel=0.02)
    assert np.abs(on_bar[:2]).max() < 0.02 * weight
    assert not soft[len(indices) :].any()


def test_full_surface_records_get_the_full_capacity():
    """Slots are sized for vertex records (one a particle–shape pair: the bar's, here) unless a pipeline
    built before the solver reserved room for edge and face records; a solver built first grows them to
    shape_contact_capacity at its first step with full-surface Contacts, inside a graph capture too
    (as Newton's SolverVBD, where the device can allocate there: the CPU, CUDA's memory pool), and its
    replay is the direct step of a solver sized at construction."""
    model = _cloth_on_bar_model()
    grown = newton_vbd.SolverVBD(model, iterations=2)
    stage = grown.particles.contacts
    assert stage.data.shapes.capacity == 1 and stage.data.shapes.feature.shape[0] == 0
    pipeline, contacts = _bar_pipeline(model, True)
    sized = newton_vbd.SolverVBD(model, iterations=2)  # after the pipeline: room at construction
    cap = sized.config.shape_contact_capacity
    assert sized.particles.contacts.data.shapes.capacity == cap
    s0, direct, replayed = model.state(), model.state(), model.state()
    pipeline.collide(s0, contacts)
    with wp.ScopedCapture(device="cpu") as capture:
        grown.step(s0, replayed, None, contacts, SURFACE_DT)
    replayed.particle_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    sized.step(s0, direct, None, contacts, SURFACE_DT)
    assert stage.data.shapes.capacity == cap and stage.data.shapes.feature.shape[0] == stage.data.shapes.point.shape[0]
    np.testing.assert_array_equal(replayed.particle_q.numpy(), direct.particle_q.numpy())
    records = contacts.soft_contact_indices.numpy()[: int(contacts.soft_contact_count.numpy()[0])]
    assert stage.data.shapes.count.numpy().sum() == (records >= 0).sum() > model.particle_count
    assert not any(stage.shape_overflow.numpy())


def test_full_surface_growth_is_refused_where_a_capture_cannot_allocate(monkeypatch):
    """Where the device cannot allocate inside a capture (CUDA without the memory pool), the first
    step with full-surface Contacts says what to do instead of recording a stale buffer."""
    import newton_vbd.contacts as stage_module  # noqa: PLC0415

    model = _cloth_on_bar_model()
    solver = newton_vbd.SolverVBD(model, iterations=2)
    pipeline, contacts = _bar_pipeline(model, True)
    s0, s1 = model.state(), model.state()
    pipeline.collide(s0, contacts)
    monkeypatch.setattr(stage_module, "can_allocate_in_capture", lambda device: False)
    with pytest.raises(RuntimeError, match="before capturing"), wp.ScopedCapture(device="cpu"):
        solver.step(s0, s1, None, contacts, SURFACE_DT)
    solver.step(s0, s1, None, contacts, SURFACE_DT)  # outside a capture it grows
    assert solver.particles.contacts.data.shapes.capacity == solver.config.shape_contact_capacity


def test_full_surface_contact_step_is_the_float64_minimizer():
    """One step in edge/face contact (the cloth pressed onto the bar and sliding), solved to
    convergence by the block solve, is the float64 reference minimizer of G with the same
    contacts (penalty, damping, lagged friction)."""
    from newton_vbd import reference  # noqa: PLC0415

    model, pipeline, contacts = _cloth_on_bar(True)
    s0, s1 = model.state(), model.state()
    solver = newton_vbd.SolverVBD(model, iterations=10)
    for _ in range(60):  # 0.1 s: landed on the bar, still moving
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, SURFACE_DT)
        s0, s1 = s1, s0
    s0.particle_qd.assign(np.tile([0.2, 0.0, -0.5], (model.particle_count, 1)).astype(np.float32))  # sliding, pressing
    converged = newton_vbd.SolverVBD(model, iterations=400, initialization="inertia")
    pipeline.collide(s0, contacts)
    converged.step(s0, s1, None, contacts, SURFACE_DT)
    shape = reference.ShapeContacts.from_solver(converged)
    assert shape.count == int(contacts.soft_contact_count.numpy()[0]) > 0 and (shape.corners[:, 1] >= 0).all()
    problem = reference.StepProblem.from_model(model, s0, SURFACE_DT, contacts=shape)
    x_star = reference.solve(problem).x
    x = s1.particle_q.numpy().astype(np.float64)
    assert (shape.lagged(x_star, problem.x_prev, SURFACE_DT).normal_force > 0.0).any()  # in contact
    moved = np.abs(x_star - problem.x_prev).max()
    print(f"edge/face step: |x - x*| {np.abs(x - x_star).max():.2e} m of a {moved:.2e} m move")
    assert np.abs(x - x_star).max() < 1e-3 * moved + 1e-7


def test_full_surface_contact_energy_in_record_matches_reference():
    """The convergence record counts each edge/face record once (at its owner slot): its G equals the
    float64 reference's G with the same contacts, and its ‖∇G‖ the reference gradient's norm."""
    import dataclasses  # noqa: PLC0415

    from newton_vbd import reference  # noqa: PLC0415

    model, pipeline, contacts = _cloth_on_bar(True)
    solver = newton_vbd.SolverVBD(model, iterations=4, track_convergence=True)
    s0, s1 = model.state(), model.state()
    for _ in range(30):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, SURFACE_DT)
        s0, s1 = s1, s0
    pipeline.collide(s0, contacts)
    solver.step(s0, s1, None, contacts, SURFACE_DT)
    shape = reference.ShapeContacts.from_solver(solver)
    problem = reference.StepProblem.from_model(model, s0, SURFACE_DT, contacts=shape)
    x = s1.particle_q.numpy().astype(np.float64)
    problem = dataclasses.replace(problem, contacts=shape.lagged(x, problem.x_prev, problem.dt))
    terms = problem.energy_terms(x)
    assert (shape.corners[:, 1] >= 0).all() and terms["contacts"] > 0.0
    assert solver.convergence()[-1, 0] == pytest.approx(sum(terms.values()), rel=1e-4)
    assert np.linalg.norm(problem.gradient(x)) == pytest.approx(solver.convergence()[-1, 1], rel=1e-2)


MESH_BOX_TOP = 0.05  # [m] the top face of the 10 cm box under the particles
# Resting spots on the box's top face: its centre (on the diagonal two triangles share), inside one
# triangle, an edge midpoint (a top and a side triangle share it) and a corner (a mesh vertex).
MESH_BOX_SPOTS = ((0.0, 0.0), (0.01, -0.005), (0.05, 0.0), (0.05, 0.05))


def _particles_on_box(mesh: bool):
    """Four particles (0.1 kg, 1 cm radius) just above a static box, as a triangle mesh or analytic."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    cfg = newton.ModelBuilder.ShapeConfig(ke=1.0e3, kd=10.0, mu=0.0, margin=0.0, gap=0.0)
    if mesh:
        box = newton.Mesh.create_box(0.05, 0.05, MESH_BOX_TOP, compute_inertia=False)
        b.add_shape_mesh(-1, mesh=box, cfg=cfg)
    else:
        b.add_shape_box(-1, hx=0.05, hy=0.05, hz=MESH_BOX_TOP, cfg=cfg)
    for x, y in MESH_BOX_SPOTS:
        b.add_particle(wp.vec3(x, y, MESH_BOX_TOP + 0.011), wp.vec3(0.0), mass=PARTICLE_MASS, radius=0.01)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e3, 10.0, 0.0
    pipeline = newton.CollisionPipeline(model, soft_contact_gap=0.01, enable_rigid_soft_full_surface_contact=True)
    return model, pipeline, pipeline.contacts()


def test_particles_rest_on_a_triangle_mesh_box_as_on_the_analytic_box():
    """Against a triangle mesh the pipeline reports every vertex–face pair in the band, so a particle
    over a shared mesh edge or vertex appears in several records; each contact is counted once
    (one slot per particle), and every particle rests where the penalty carries its weight,
    k_c d = m g (closed form, d = 0.981 mm), as on the analytic box. Counting the centre's two
    records would halve its depth."""
    heights = {}
    for mesh in (True, False):
        model, pipeline, contacts = _particles_on_box(mesh)
        solver = newton_vbd.SolverVBD(model, iterations=5)
        s0, s1 = model.state(), model.state()
        for _ in range(300):  # 1 s: settled (contact damping ratio 0.5, period 63 ms)
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, None, contacts, 1.0 / 300.0)
            s0, s1 = s1, s0
        records = int(contacts.soft_contact_count.numpy()[0])
        slots = solver.particles.contacts.data.shapes.count.numpy()
        if mesh:
            assert records > len(MESH_BOX_SPOTS)  # overlapping records of the shared features
        np.testing.assert_array_equal(slots, 1)
        heights[mesh] = s0.particle_q.numpy()[:, 2]
    depth = PARTICLE_MASS * G / 1.0e3  # [m] k_c = ½ (model + shape) ke = 1e3 N/m
    np.testing.assert_allclose(heights[True], MESH_BOX_TOP + 0.01 - depth, atol=1e-3 * depth)
    np.testing.assert_allclose(heights[True], heights[False], atol=1e-7)


SCHEDULE_DT = 0.01  # [s]
SCHEDULE_K = 1.0e4  # [N/m] particle–ground and box–ground penalty stiffness (both shapes' ke)
SCHEDULE_SPEED = 2.0  # [m/s] downwards: the step-start pose is 2 cm above the contact band, x⁽⁰⁾ 1 cm in


def _falling_onto_ground(kind, every: int):
    """A particle (0.1 kg, 1 cm radius) and a 1 kg box, each 2 cm above the ground and falling at
    2 m/s: out of the 5 mm detection band at the step start, 1.1 cm into contact at the inertial guess."""
    Slot, Frequency = newton.solvers.SolverBase.CollisionSlot, newton.solvers.SolverBase.CollisionFrequencyType
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -G))
    cfg = newton.ModelBuilder.ShapeConfig(ke=SCHEDULE_K, kd=0.0, mu=0.0, gap=0.005)
    b.add_ground_plane(cfg=cfg)
    body = b.add_body(xform=wp.transform((0.5, 0.0, 0.07), wp.quat_identity()))
    b.add_shape_box(body, hx=0.05, hy=0.05, hz=0.05, cfg=cfg)  # 1 kg at density 1000
    b.add_particle(wp.vec3(0.0, 0.0, 0.03), wp.vec3(0.0, 0.0, -SCHEDULE_SPEED), mass=PARTICLE_MASS, radius=0.01)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = SCHEDULE_K, 0.0, 0.0
    pipeline = newton.CollisionPipeline(model, broad_phase="nxn", soft_contact_gap=0.005, contact_matching="latest")

    class CountingSolver(newton_vbd.SolverVBD):
        passes = 0

        def _run_rigid_collision(self, state, dt=None):
            self.passes += 1
            super()._run_rigid_collision(state, dt)

    solver = CountingSolver(
        model,
        iterations=4,
        collision_pipeline=pipeline,
        collision_frequency={Slot.RIGID: every},
        collision_frequency_type={Slot.RIGID: Frequency[kind]},
    )
    s0, s1 = model.state(), model.state()
    s0.body_qd.assign(np.array([[0.0, 0.0, -SCHEDULE_SPEED, 0.0, 0.0, 0.0]], dtype=np.float32))
    return solver, s0, s1


@pytest.mark.parametrize(
    ("kind", "every", "passes", "caught"),
    [
        ("PRE_INIT", 1, 1, False),
        ("PRE_POST_INIT", 1, 2, True),  # again on the initial guess
        ("ITERATIONS", 2, 3, True),  # before iterations 2 and 4 (1-based)
        ("ITERATIONS", 10, 1, False),  # k > iterations: the step-start pass only
    ],
)
def test_rigid_collision_schedule_catches_contact_of_the_initial_guess(kind, every, passes, caught):
    """Newton's rigid collision schedules: the owned pipeline runs on state_in (PRE_INIT), again on
    the initial guess (PRE_POST_INIT) or on the iterate before every k-th iteration (ITERATIONS);
    the step takes the new contacts. Detected at the step start only, both fall freely,
    y = z + v h − g h²; detected in the step, each stops where its penalty balances inertia,
    x* = (M/h² y + k_n r)/(M/h² + k_n): the particle k_n = k at the 1 cm radius, the box four
    corner contacts, k_n = 4k at its half height (closed forms of the quadratic step energy)."""
    solver, s0, s1 = _falling_onto_ground(kind, every)
    solver.step(s0, s1, None, None, SCHEDULE_DT)
    assert solver.passes == passes
    h = SCHEDULE_DT
    for z, mass, stiffness, rest, actual in (
        (0.03, PARTICLE_MASS, SCHEDULE_K, 0.01, s1.particle_q.numpy()[0, 2]),
        (0.07, 1.0, 4.0 * SCHEDULE_K, 0.05, s1.body_q.numpy()[0, 2]),
    ):
        y = z - SCHEDULE_SPEED * h - G * h * h
        expected = (mass / h**2 * y + stiffness * rest) / (mass / h**2 + stiffness) if caught else y
        assert actual == pytest.approx(expected, abs=1e-6)


def test_rigid_iterations_schedule_replays_from_a_graph():
    """The in-step pipeline passes and the retaken contacts only launch kernels: a captured step
    replays the direct one bitwise."""
    direct, s0, out_direct = _falling_onto_ground("ITERATIONS", 2)
    captured, c0, out_graph = _falling_onto_ground("ITERATIONS", 2)
    direct.step(s0, out_direct, None, None, SCHEDULE_DT)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(c0, out_graph, None, None, SCHEDULE_DT)
    out_graph.particle_q.fill_(np.nan)
    out_graph.body_q.fill_(np.nan)
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    np.testing.assert_array_equal(out_graph.body_q.numpy(), out_direct.body_q.numpy())
    assert out_direct.particle_q.numpy()[0, 2] > 0.0095  # caught in the step (free flight ends at 9.02 mm)


def _self_pairs(solver):
    """This step's (vertex, collision triangle) and (edge, edge) self-contact pairs, as sets."""
    data = solver.particles.contacts.surface.data
    vt = {
        (v, int(t))
        for v, n in enumerate(data.vt_count.numpy())
        for t in data.vt_triangle.numpy()[v * data.vt_capacity : v * data.vt_capacity + n]
    }
    ee = {
        (e, int(f))
        for e, n in enumerate(data.ee_count.numpy())
        for f in data.ee_edge.numpy()[e * data.ee_capacity : e * data.ee_capacity + n]
    }
    return vt, ee


def test_self_contact_exclusion_maps_drop_exactly_the_listed_pairs():
    """Newton's external filtering maps (``particle_external_{vertex,edge}_contact_filtering_map``, by
    rows of model.tri_indices / edge_indices): two sheets 4 mm apart detect the same pairs with a
    map as without, minus exactly the listed ones (a third of them, of each kind)."""
    b = newton.ModelBuilder()
    _cloth(b, (0.0, 0.0, 1.0), 0.002)
    _cloth(b, (0.01, 0.01, 1.004), 0.002)
    model = _finalize(b, gravity=(0.0, 0.0, 0.0))
    config = {"iterations": 1, "self_contact": True, "collision_interval": 0, "self_contact_radius": 0.002}

    def detect(**exclusions):
        solver = newton_vbd.SolverVBD(model, **config, **exclusions)
        solver.step(model.state(), model.state(), None, None, CLOTH_DT)
        return solver, _self_pairs(solver)

    solver, (vt, ee) = detect()
    data = solver.particles.contacts.surface.data
    tri_row = {tuple(sorted(t)): i for i, t in enumerate(model.tri_indices.numpy().tolist())}
    ours_tri = [tri_row[tuple(sorted(t))] for t in data.triangles.numpy().tolist()]  # ours → model row
    edge_row = {tuple(sorted(e[2:])): i for i, e in enumerate(model.edge_indices.numpy().tolist())}
    ours_edge = [edge_row[tuple(e)] for e in data.edges.numpy().tolist()]
    rng = np.random.default_rng(7)
    drop_vt = {p for p in sorted(vt) if rng.random() < 1 / 3}
    drop_ee = {p for p in sorted(ee) if rng.random() < 1 / 3}
    assert len(vt) > 100 and len(ee) > 100 and drop_vt and drop_ee
    vertex_map, edge_map = {}, {}
    for v, t in drop_vt:
        vertex_map.setdefault(v, set()).add(ours_tri[t])
    for e, f in drop_ee:  # listed under either edge: a pair is excluded whichever edge lists it
        a, c = (ours_edge[e], ours_edge[f]) if (e + f) % 2 else (ours_edge[f], ours_edge[e])
        edge_map.setdefault(a, set()).add(c)
    translated = newton_vbd.newton_compat.translate(
        model,
        {
            "particle_external_vertex_contact_filtering_map": vertex_map,
            "particle_external_edge_contact_filtering_map": edge_map,
        },
    ).overrides
    _, (vt_kept, ee_kept) = detect(**translated)
    assert vt_kept == vt - drop_vt
    assert ee_kept == ee - drop_ee
    with pytest.raises(ValueError, match=r"self_contact_exclude_vertex_triangle: \(0, 9999\) is out of range"):
        newton_vbd.SolverVBD(model, **config, self_contact_exclude_vertex_triangle=((0, 9999),))
