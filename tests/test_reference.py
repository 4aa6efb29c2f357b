"""The float64 reference minimizer of the implicit-Euler step against independent oracles.

∇G against central differences of G; element Hessians against Richardson-extrapolated
directional differences of the gradient and for symmetry; closed-form steps (a free particle,
a hanging spring) and a tet block at rest; the accuracy metrics at their end points.
Configurations are random and non-flat, with damping on and x ≠ xᵗ.
"""

import dataclasses

import newton
import numpy as np
import pytest
import warp as wp

from newton_vbd import VBDConfig, reference
from newton_vbd.reference import ReferenceConvergenceError, StepProblem

DT = 1.0e-2  # [s]

FD_STEP = 1.0e-6  # [m] on 0.1-m elements: truncation ~1e-10, rounding ~1e-10 of the gradient
GRADIENT_RTOL = 1.0e-6  # FD error of ∇G relative to max |∇G|, with 100× margin over the above
HESSIAN_FD_STEP = 1.0e-4  # [m] Richardson-extrapolated central differences of the gradient
HESSIAN_RTOL = 1.0e-6  # truncation ~(1e-4 / 0.02)⁴ ≈ 1e-9, rounding ~1e-12: 1000× margin
PSD_RTOL = 1.0e-12  # eigenvalue rounding of the projected blocks relative to their norm
ENERGY_RTOL = 1.0e-6  # hand-computed energies vs float32 model data (Dm⁻¹, areas, rest lengths)
CLOSED_FORM_RTOL = 1.0e-9  # the brief's accuracy for closed-form steps
REST_ATOL = 1.0e-7  # [m] float32 rest data (Dm⁻¹, xᵗ) moves the float64 rest state ~4e-9 m
SOLVER_AGREEMENT = 1.0e-7  # direct vs CG minimizers, both to ‖∇G‖ ≤ 1e-10 ‖∇G(y)‖


# ------------------------------------------------------------------------------ scenes


def _tet_model(fix_left=True, fix_bottom=False, gravity=None):
    builder = newton.ModelBuilder(gravity=gravity)
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=3,
        dim_y=2,
        dim_z=2,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=100.0,
        k_mu=1.0e4,
        k_lambda=1.0e4,
        k_damp=1.0e-2,
        fix_left=fix_left,
        fix_bottom=fix_bottom,
    )
    return builder.finalize(device="cpu")


def _cloth_model():
    builder = newton.ModelBuilder()
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=4,
        dim_y=4,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.1,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0,
        edge_kd=1.0e-2,
        tri_drag=2.0,
        tri_lift=3.0,
    )
    return builder.finalize(device="cpu")


def _bent_cloth_model():
    """A 4×4 sheet on z = 0.05 sin(2πx / 0.3): rest angles of both signs, up to ±1.2 rad."""
    n, size = 4, 0.3
    xs = np.linspace(0.0, size, n + 1)
    vertices = [wp.vec3(xi, yj, 0.05 * np.sin(2.0 * np.pi * xi / size)) for yj in xs for xi in xs]
    indices = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            b, c = a + 1, a + n + 1
            indices += [a, b, c + 1, a, c + 1, c]
    builder = newton.ModelBuilder()
    builder.add_cloth_mesh(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        scale=1.0,
        vel=wp.vec3(0.0, 0.0, 0.0),
        vertices=vertices,
        indices=indices,
        density=0.2,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0,
        edge_kd=1.0e-2,
    )
    model = builder.finalize(device="cpu")
    flags = model.particle_flags.numpy()
    flags[: n + 1] &= ~int(newton.ParticleFlags.ACTIVE)  # one edge held by the ACTIVE flag
    model.particle_flags.assign(flags)
    return model


def _spring_model():
    """A zig-zag chain of five springs, first particle fixed (mass 0)."""
    builder = newton.ModelBuilder()
    for i in range(6):
        mass = 0.0 if i == 0 else 0.05
        builder.add_particle((0.1 * i, 0.03 * (i % 2), 1.0), (0.0, 0.0, 0.0), mass)
    for i in range(5):
        builder.add_spring(i, i + 1, 200.0, 0.5, control=0.0)
    builder.add_spring(1, 3, 100.0, 0.2, control=0.0)
    return builder.finalize(device="cpu")


SCENES = {
    "tets": _tet_model,
    "cloth": _cloth_model,  # the default Neo-Hookean membrane
    "cloth_stvk": _cloth_model,
    "bent_cloth": _bent_cloth_model,
    "springs": _spring_model,
}
MEMBRANE = {"cloth_stvk": "stvk"}  # scene → VBDConfig.membrane where not the default
KIND_SCENES = {
    "springs": "springs",
    "triangles": "cloth",
    "triangles_stvk": "cloth_stvk",
    "bending": "bent_cloth",
    "tets": "tets",
    "aero": "cloth",
}


def _perturbed(model, scale=0.02, seed=0, scene=None):
    """A step problem with random xᵗ, vᵗ and a random evaluation point x (fixed rows held at xᵗ)."""
    rng = np.random.default_rng(seed)
    problem = StepProblem.from_model(model, model.state(), DT, membrane=MEMBRANE.get(scene, VBDConfig.membrane))
    n = problem.num_particles
    x_prev = problem.x_prev + scale * rng.standard_normal((n, 3))
    v = (scale / DT) * rng.standard_normal((n, 3))
    problem = dataclasses.replace(problem, x_prev=x_prev, v=v)
    x = problem.constrain(x_prev + scale * rng.standard_normal((n, 3)))
    return problem, x


# ------------------------------------------------------------------------ derivatives


def _richardson(f, step=HESSIAN_FD_STEP):
    """f'(0) by central differences at steps t and t/2, Richardson-extrapolated (error O(t⁴))."""

    def central(t):
        return (f(t) - f(-t)) / (2.0 * t)

    return (4.0 * central(0.5 * step) - central(step)) / 3.0


@pytest.mark.parametrize("scene", SCENES)
def test_gradient_matches_central_differences_of_energy(scene):
    problem, x = _perturbed(SCENES[scene](), scene=scene)
    g = problem.gradient(x)
    fd = np.zeros_like(x)
    for i in np.flatnonzero(problem.free):
        for axis in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, axis] += FD_STEP
            xm[i, axis] -= FD_STEP
            fd[i, axis] = problem.energy_difference(xp, xm) / (2.0 * FD_STEP)
    assert np.all(g[~problem.free] == 0.0)
    assert np.abs(g).max() > 0.0
    np.testing.assert_allclose(g, fd, rtol=0.0, atol=GRADIENT_RTOL * np.abs(g).max())
    # energy_difference and energy agree (the former only avoids cancellation).
    x2 = x + 1.0e-3
    assert problem.energy_difference(x2, x) == pytest.approx(problem.energy(x2) - problem.energy(x), rel=1e-8)


@pytest.mark.parametrize("case", KIND_SCENES)
def test_element_hessian_is_symmetric_jacobian_of_gradient(case):
    kind, scene = case.removesuffix("_stvk"), KIND_SCENES[case]
    problem, x = _perturbed(SCENES[scene](), scene=scene)
    block = problem.elements[kind]
    assert block.count > 0
    rng = np.random.default_rng(1)
    H = problem.element_hessians(x, kind)
    n, c = block.indices.shape

    def directional(direction):
        """Directional derivative of the element gradients along Δ, flattened to (n, 3c)."""
        return _richardson(lambda t: problem.element_gradients(x + t * direction, kind)).reshape(n, 3 * c)

    d1, d2 = rng.standard_normal(x.shape), rng.standard_normal(x.shape)
    jd1, jd2 = directional(d1), directional(d2)
    e1, e2 = d1[block.indices].reshape(n, 3 * c), d2[block.indices].reshape(n, 3 * c)
    scale = np.abs(jd1).max()
    np.testing.assert_allclose(np.einsum("nij,nj->ni", H, e1), jd1, rtol=0.0, atol=HESSIAN_RTOL * scale)
    # Symmetry of the true Jacobian (independent of the reference's symmetrization).
    np.testing.assert_allclose(np.sum(e2 * jd1, 1), np.sum(e1 * jd2, 1), rtol=0.0, atol=HESSIAN_RTOL * scale * 3 * c)

    # The projection keeps the eigenvectors and clamps negative eigenvalues to 0.
    projected = problem.element_hessians(x, kind, project=True)
    w, w_exact = np.linalg.eigvalsh(projected), np.linalg.eigvalsh(H)
    tol = PSD_RTOL * np.abs(w_exact).max(axis=1, keepdims=True)
    if kind == "aero":  # a convex quadratic: exact and PSD, nothing to clamp
        assert np.all(w_exact >= -tol)
    else:
        assert np.any(w_exact < -tol)  # the scene exercises the clamp
    np.testing.assert_allclose(w, np.maximum(w_exact, 0.0), rtol=0.0, atol=tol.max())
    np.testing.assert_allclose(projected @ H, H @ projected, rtol=0.0, atol=1e-9 * np.abs(H).max() ** 2)


@pytest.mark.parametrize("scene", ["tets", "bent_cloth", "springs"])
def test_assembled_hessian_matches_gradient_differences(scene):
    """The free-DoF sparse Hessian (unprojected) is the Jacobian of the free rows of ∇G."""
    problem, x = _perturbed(SCENES[scene]())
    K = problem.hessian(x, project=False)
    n_free = problem.num_free
    assert K.shape == (3 * n_free, 3 * n_free)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    direction = problem.constrain(np.random.default_rng(2).standard_normal(x.shape))
    direction[~problem.free] = 0.0
    jd = _richardson(lambda t: problem.gradient(x + t * direction))
    kd = K @ direction[problem.free].reshape(-1)
    np.testing.assert_allclose(kd, jd[problem.free].reshape(-1), rtol=0.0, atol=HESSIAN_RTOL * np.abs(kd).max())
    eigs = np.linalg.eigvalsh(problem.hessian(x).toarray())
    assert eigs.min() > 0.0  # projected elements + M/h² is SPD


# ------------------------------------------------------------------------ conventions


def test_dihedral_angle_convention_matches_newton():
    flat = _cloth_model()
    problem = StepProblem.from_model(flat, flat.state(), DT)
    bending = problem.elements["bending"]
    assert bending.count > 0
    np.testing.assert_allclose(reference.dihedral_angle(problem.x_prev[bending.indices]), 0.0, atol=1e-6)
    np.testing.assert_allclose(bending.data["rest_angle"], 0.0, atol=1e-6)

    bent = _bent_cloth_model()
    problem = StepProblem.from_model(bent, bent.state(), DT)
    bending = problem.elements["bending"]
    theta = reference.dihedral_angle(problem.x_prev[bending.indices])
    assert theta.max() > 0.5 and theta.min() < -0.5
    np.testing.assert_allclose(theta, bending.data["rest_angle"], atol=1e-5)  # float32 rest angles

    # Lifting o₀ along +n₁ folds the hinge to a negative angle, in Newton's rest angle too.
    builder = newton.ModelBuilder()
    for p in [(0.5, 1.0, 0.2), (0.5, -1.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)]:
        builder.add_particle(wp.vec3(*p), wp.vec3(0.0, 0.0, 0.0), 1.0)
    builder.add_edge(0, 1, 2, 3, edge_ke=1.0, edge_kd=0.0)
    hinge = builder.finalize(device="cpu")
    X = hinge.particle_q.numpy().astype(np.float64)[None]
    theta = reference.dihedral_angle(X)[0]
    assert theta < -0.1
    assert theta == pytest.approx(float(hinge.edge_rest_angle.numpy()[0]), abs=1e-6)


def test_energies_match_their_definitions():
    """One element of each kind at a hand-computed configuration.

    Tet and triangle (both membranes): F = s I from rest, xᵗ = rest (Gᵗ = 0).  Spring: l₀ = 1, lᵗ = 1.05,
    l = s.  Hinge (flat at rest, θ₀ = 0, L₀ = 1): o₀ rotated about the edge by π − 0.1 at xᵗ
    and by π + 0.1 at x, so θ − θᵗ wraps to ±0.2 while |θ − θ₀| = π − 0.1.
    """
    mu, lam, kd, k, s = 300.0, 200.0, 0.5, 40.0, 1.1
    builder = newton.ModelBuilder()
    for p in [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (2, 0, 0), (3, 0, 0), (2.5, 1, 0), (2.5, -1, 0)]:
        builder.add_particle(wp.vec3(*p), wp.vec3(0.0, 0.0, 0.0), 1.0)
    builder.add_tetrahedron(0, 1, 2, 3, k_mu=mu, k_lambda=lam, k_damp=kd)
    builder.add_triangle(0, 1, 2, tri_ke=mu, tri_ka=lam, tri_kd=kd)
    builder.add_spring(4, 5, k, kd, control=0.0)
    builder.add_edge(6, 7, 4, 5, edge_ke=k, edge_kd=kd)
    model = builder.finalize(device="cpu")
    problem = StepProblem.from_model(model, model.state(), DT)
    x_prev = problem.x_prev.copy()
    x_prev[5, 0] = 3.05
    x_prev[6] = (2.5, np.cos(np.pi - 0.1), np.sin(np.pi - 0.1))
    problem = dataclasses.replace(problem, x_prev=x_prev)
    x = x_prev.copy()
    x[:4] *= s
    x[5, 0] = 2.0 + s
    x[6] = (2.5, np.cos(np.pi + 0.1), np.sin(np.pi + 0.1))
    terms = problem.energy_terms(x)

    lam_p = lam + mu
    alpha = 1.0 + mu / lam_p
    strain = 0.5 * (s**2 - 1.0)  # G = strain · I
    volume, area = 1.0 / 6.0, 0.5
    tet = volume * (0.5 * mu * (3 * s**2 - 3) + 0.5 * lam_p * (s**3 - alpha) ** 2 - mu**2 / (2 * lam_p))
    tet += 2 * kd * volume / DT * 3 * strain**2
    tri_damping = 2 * kd * area / DT * 2 * strain**2
    tri_stvk = area * (mu * 2 * strain**2 + 0.5 * lam * (2 * strain) ** 2) + tri_damping
    tri = area * 0.5 * lam_p * (s**2 - 1.0) ** 2 + tri_damping  # Neo-Hookean: ½‖F‖² = J = s², no shear
    spring = 0.5 * k * (s - 1.0) ** 2 + 0.5 * kd / DT * (s - 1.05) ** 2
    bending = 0.5 * k * (np.pi - 0.1) ** 2 + 0.5 * kd / DT * 0.2**2
    assert terms["tets"] == pytest.approx(tet, rel=ENERGY_RTOL)
    assert terms["triangles"] == pytest.approx(tri, rel=ENERGY_RTOL)
    stvk = dataclasses.replace(problem, membrane="stvk").energy_terms(x)
    assert stvk["triangles"] == pytest.approx(tri_stvk, rel=ENERGY_RTOL)
    assert stvk["tets"] == terms["tets"]
    assert terms["springs"] == pytest.approx(spring, rel=ENERGY_RTOL)
    assert terms["bending"] == pytest.approx(bending, rel=ENERGY_RTOL)
    assert terms["inertia"] == pytest.approx(0.5 / DT**2 * float(np.sum((x - problem.y) ** 2)), rel=1e-12)


def test_rows_without_energy_are_skipped():
    tets = StepProblem.from_model(_tet_model(), _tet_model().state(), DT)
    # add_soft_grid adds surface triangles and edges with zero stiffness: no energy.
    assert tets.elements["triangles"].count == 0 and tets.elements["bending"].count == 0
    assert tets.elements["tets"].count > 0
    model = _cloth_model()
    cloth = StepProblem.from_model(model, model.state(), DT)
    rows = model.edge_indices.numpy()
    assert cloth.elements["bending"].count == np.count_nonzero((rows[:, 0] >= 0) & (rows[:, 1] >= 0))
    assert cloth.elements["bending"].count < model.edge_count


# ------------------------------------------------------------------------ closed forms


def test_free_particle_lands_on_inertial_target():
    builder = newton.ModelBuilder()
    builder.add_particle((0.1, 0.2, 1.0), (1.0, -2.0, 0.5), 2.0)  # free
    builder.add_particle((0.0, 0.0, 2.0), (0.3, 0.0, -1.0), 1.0)  # inactive: fixed
    builder.add_particle((0.0, 1.0, 2.0), (0.0, 0.4, 0.0), 0.0)  # massless: fixed
    model = builder.finalize(device="cpu")
    flags = model.particle_flags.numpy()
    flags[1] = 0
    model.particle_flags.assign(flags)
    state = model.state()
    state.particle_f.assign(np.array([[3.0, 0.0, -1.0], [5.0, 5.0, 5.0], [1.0, 1.0, 1.0]], np.float32))
    problem, result = reference.reference_step(model, state, DT, x_init=state.particle_q.numpy())

    x0, v0 = np.array([0.1, 0.2, 1.0]), np.array([1.0, -2.0, 0.5])
    g = np.array([0.0, 0.0, -9.81])
    y = x0 + DT * v0 + DT**2 * (g + np.array([3.0, 0.0, -1.0]) / 2.0)
    np.testing.assert_allclose(result.x[0], y, rtol=1e-6)  # float32 model data
    np.testing.assert_allclose(result.x[0], problem.y[0], rtol=1e-15)  # exact: G is quadratic
    np.testing.assert_array_equal(result.x[1:], problem.x_prev[1:])  # held: their velocity is ignored
    assert result.converged and result.iterations == 1


def _hanging_spring(damping, anchor_velocity=0.3, mass=0.2, stiffness=50.0, rest=0.25):
    builder = newton.ModelBuilder()
    builder.add_particle(wp.vec3(0.0, 0.0, 1.0), wp.vec3(0.0, 0.0, anchor_velocity), 0.0)  # fixed anchor
    builder.add_particle(wp.vec3(0.0, 0.0, 1.0 - rest), wp.vec3(0.0, 0.0, -0.5), mass)
    builder.add_spring(0, 1, stiffness, damping, control=0.0)
    return builder.finalize(device="cpu")


def _hanging_closed_form(z_a, z, v, mass, k, kd, l0, g, h, steps):
    """Implicit Euler of a mass hanging on a spring below an anchor held at z_a.

    The anchor is fixed (mass 0): it stays put whatever its velocity, as in Newton's SolverVBD.

    With l = z_a − z (motion along gravity only) E = ½ k (l − l0)² + kd/(2h) (l − lᵗ)² is
    quadratic in z, so the stationarity m/h² (z − y) − k (l − l0) − kd/h (l − lᵗ) = 0 is
    linear: z = (m/h² y + k (z_a − l0) + kd/h (z_a − lᵗ)) / (m/h² + k + kd/h).
    """
    out = []
    for _ in range(steps):
        l_prev = z_a - z
        y = z + h * v - h**2 * g
        c = mass / h**2
        z_new = (c * y + k * (z_a - l0) + kd / h * (z_a - l_prev)) / (c + k + kd / h)
        v, z = (z_new - z) / h, z_new
        out.append((z_a, z_new))
    return out


@pytest.mark.parametrize("damping", [0.0, 0.8])
def test_hanging_spring_step_matches_closed_form(damping):
    model = _hanging_spring(damping)
    state = model.state()
    problem, result = reference.reference_step(model, state, DT)
    x0 = problem.x_prev
    l0 = float(model.spring_rest_length.numpy()[0])
    mass = float(model.particle_mass.numpy()[1])
    k, kd = float(model.spring_stiffness.numpy()[0]), float(model.spring_damping.numpy()[0])
    g = -float(model.gravity.numpy()[0][2])
    args = (x0[0, 2], x0[1, 2], problem.v[1, 2], mass, k, kd, l0, g, DT)
    ((z_a, z),) = _hanging_closed_form(*args, 1)
    assert result.x[0, 2] == pytest.approx(z_a, rel=CLOSED_FORM_RTOL)
    assert result.x[1, 2] == pytest.approx(z, rel=CLOSED_FORM_RTOL)
    np.testing.assert_allclose(result.x[:, :2], x0[:, :2], atol=1e-15)
    assert abs(result.x[1, 2] - problem.y[1, 2]) > 1e-4  # the spring force mattered

    steps = reference.step_trajectory(model, state, DT, 5)
    expected = _hanging_closed_form(*args, 5)
    assert len(steps) == 5
    for x, (z_a, z) in zip(steps, expected):
        assert x[0, 2] == pytest.approx(z_a, rel=CLOSED_FORM_RTOL)
        assert x[1, 2] == pytest.approx(z, rel=CLOSED_FORM_RTOL)


def test_triangle_in_a_wind_step_matches_closed_form():
    """A lone triangle (no membrane energy, no gravity) moving obliquely through still air: every
    corner gets the same drag and lift −D v̄ (D of the step start, v̄ = 0.3333 · 3v), so it translates
    with (m/h + 0.9999 D) v = (m/h) vᵗ; D vᵗ is Newton's eval_triangle force, written out here."""
    drag, lift, mass = 3.0, 7.0, 0.1
    v0 = np.array([0.4, -0.3, 2.0])
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    for p in [(0.0, 0.0, 1.0), (0.2, 0.0, 1.0), (0.05, 0.15, 1.05)]:
        builder.add_particle(wp.vec3(*p), wp.vec3(*v0), mass)
    builder.add_triangle(0, 1, 2, tri_ke=0.0, tri_ka=0.0, tri_kd=0.0, tri_drag=drag, tri_lift=lift)
    model = builder.finalize(device="cpu")
    problem, result = reference.reference_step(model, model.state(), DT)
    X, v = problem.x_prev, problem.v[0]
    n = np.cross(X[1] - X[0], X[2] - X[0])
    area = 0.5 * np.linalg.norm(n)
    n /= np.linalg.norm(n)
    v_bar = 0.3333 * 3.0 * v
    newton_force = -v_bar * (drag * area * abs(n @ v_bar))
    newton_force -= n * (lift * area * (0.5 * np.pi - np.arccos(n @ v_bar / np.linalg.norm(v_bar)))) * (v_bar @ v_bar)
    D = problem._prev["aero"]["D"][0]
    np.testing.assert_allclose(-D @ v_bar, newton_force, rtol=CLOSED_FORM_RTOL)
    v_end = np.linalg.solve(mass / DT * np.eye(3) + 0.3333 * 3.0 * D, mass / DT * v)
    np.testing.assert_allclose(result.x, X + DT * v_end, rtol=0.0, atol=CLOSED_FORM_RTOL * DT * np.linalg.norm(v))
    assert np.linalg.norm(v_end - v) > 1e-3 * np.linalg.norm(v)  # drag and lift mattered


def test_tet_block_at_rest_stays_at_rest():
    model = _tet_model(fix_left=False, fix_bottom=True, gravity=(0.0, 0.0, 0.0))
    problem, result = reference.reference_step(model, model.state(), DT)
    assert problem.num_free > 0 and np.count_nonzero(~problem.free) > 0
    assert result.converged
    np.testing.assert_allclose(result.x, problem.x_prev, rtol=0.0, atol=REST_ATOL)


def test_tet_block_under_gravity_is_a_minimizer():
    model = _tet_model(fix_left=False, fix_bottom=True)
    problem, result = reference.reference_step(model, model.state(), 0.05)
    x_star = result.x
    g_star = np.linalg.norm(problem.gradient(x_star))
    assert g_star <= 1e-10 * np.linalg.norm(problem.gradient(problem.y))
    assert np.abs(x_star - problem.y)[problem.free].max() > 1e-4  # elasticity held it up
    rng = np.random.default_rng(3)
    for _ in range(20):
        delta = 1e-5 * rng.standard_normal(x_star.shape)
        delta[~problem.free] = 0.0
        assert problem.energy_difference(x_star + delta, x_star) > 0.0


def test_direct_and_cg_reach_the_same_minimizer():
    problem, _ = _perturbed(_bent_cloth_model(), scale=0.01)
    direct = reference.solve(problem, linear_solver="direct")
    cg = reference.solve(problem, linear_solver="cg")
    assert direct.relative_gradient <= 1e-10 and cg.relative_gradient <= 1e-10
    y = problem.y
    assert reference.position_error(problem, cg.x, y, direct.x) <= SOLVER_AGREEMENT


def test_non_convergence_raises():
    problem, _ = _perturbed(_tet_model())
    with pytest.raises(ReferenceConvergenceError, match="no convergence in 1 iterations"):
        reference.solve(problem, max_iterations=1)
    result = reference.solve(problem, max_iterations=1, raise_on_failure=False)
    assert not result.converged and result.iterations == 1


# ------------------------------------------------------------------------------ metrics


def test_metrics_are_one_at_start_and_zero_at_minimizer():
    problem, _ = _perturbed(_cloth_model(), scale=0.01)
    x0 = problem.y
    x_star = reference.solve(problem).x
    assert reference.relative_loss(problem, x0, x0, x_star) == pytest.approx(1.0, rel=1e-12)
    assert reference.relative_residual(problem, x0, x0) == 1.0
    assert reference.position_error(problem, x0, x0, x_star) == pytest.approx(1.0, rel=1e-12)
    assert reference.relative_loss(problem, x_star, x0, x_star) == 0.0
    assert reference.relative_residual(problem, x_star, x0) <= 1e-10
    assert reference.position_error(problem, x_star, x0, x_star) == 0.0
    midpoint = 0.5 * (x0 + x_star)
    assert reference.position_error(problem, midpoint, x0, x_star) == pytest.approx(0.5, rel=1e-12)
    assert 0.0 < reference.relative_loss(problem, midpoint, x0, x_star) < 1.0
