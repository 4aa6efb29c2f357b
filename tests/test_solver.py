"""The VBD step: descent, convergence to the float64 minimizer, closed-form physics, and the paper's studies."""

import newton
import numpy as np
import pytest
import warp as wp
from graphs import stepping

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

F32_POSITION = 1.2e-7  # float32 spacing relative to a coordinate (2⁻²³): the floor of every comparison


def _simulate(model, solver, state, dt, steps, control=None):
    """``steps`` steps from ``state``; returns the positions after each step, (steps, n, 3)."""
    loop = stepping(lambda a, b: solver.step(a, b, control, None, dt), state, model.state())
    out = []
    for _ in range(steps):
        loop.run()
        out.append(loop.s0.particle_q.numpy().copy())
    return np.array(out)


def _perturbed(model, scale, seed=0):
    """Initial state with free particles displaced by N(0, scale²) [m]."""
    state = model.state()
    q = state.particle_q.numpy()
    free = model.particle_mass.numpy() > 0.0
    rng = np.random.default_rng(seed)
    q[free] += rng.normal(scale=scale, size=q[free].shape)
    state.particle_q.assign(q)
    return state


def _tet_block(fix_left=True, damping=0.0):
    b = newton.ModelBuilder()
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=4,
        dim_y=2,
        dim_z=2,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=1000.0,
        k_mu=2e4,
        k_lambda=5e4,
        k_damp=damping,
        fix_left=fix_left,
    )
    return b


def _cloth():
    return scenes.hanging_cloth().finalize("cpu")


def _chain():
    return scenes.heavy_chain(links=12, mass_ratio=10.0, stiffness=1e5).finalize("cpu")


# ------------------------------------------------------------------ descent and convergence

DESCENT_CASES = {
    "tets": (lambda: _tet_block().finalize("cpu"), 0.02, 1.0 / 60.0),
    "cloth": (_cloth, 0.02, 1.0 / 600.0),
    "chain": (_chain, 0.02, 1.0 / 60.0),
}


@pytest.mark.parametrize("line_search", [False, True])
@pytest.mark.parametrize("case", DESCENT_CASES)
def test_merit_never_increases(case, line_search):
    """Without acceleration every vertex step lowers G, so G(x⁽ⁿ⁾) is non-increasing (paper Sec. 3.1).

    G is evaluated in float64 on the float32 iterates; the only slack is the rounding of the
    iterates themselves, bounded by ‖∇G‖ · (float32 spacing of the coordinates).
    """
    make_model, scale, dt = DESCENT_CASES[case]
    model = make_model()
    state = _perturbed(model, scale)
    problem = reference.StepProblem.from_model(model, state, dt)
    energies = []
    for iterations in range(1, 16):
        solver = newton_vbd.SolverVBD(model, iterations=iterations, line_search=line_search, initialization="previous")
        out = model.state()
        solver.step(state, out, None, None, dt)
        x = out.particle_q.numpy().astype(np.float64)
        slack = np.linalg.norm(problem.gradient(x)) * np.abs(x).max() * F32_POSITION * np.sqrt(x.size)
        energies.append((problem.energy(x), slack))
    for (g_prev, _), (g, slack) in zip(energies, energies[1:]):
        assert g <= g_prev + slack, (case, energies)
    assert energies[-1][0] < energies[0][0]  # it did descend


def test_converges_to_float64_minimizer():
    """Many iterations reach the float64 reference minimizer of the same step."""
    scene = scenes.beam(stiffness="soft")
    model = scene.finalize("cpu")
    state = model.state()
    problem, ref = reference.reference_step(model, state, scene.dt)
    solver = newton_vbd.SolverVBD(model, iterations=400)
    x = _simulate(model, solver, state, scene.dt, 1)[0].astype(np.float64)
    x0 = state.particle_q.numpy().astype(np.float64)
    error = reference.position_error(problem, x, x0, ref.x)
    assert error < 1e-4, error  # float32 iterates: the floor is ~1e-5 on this beam
    assert reference.relative_residual(problem, x, x0) < 1e-3


# ------------------------------------------------------------------ closed-form physics


def test_damped_free_fall_matches_undamped_implicit_euler():
    """Damping does not act on rigid motion: a damped body falls exactly as implicit Euler predicts.

    x_n = x_0 + n h v_0 + h² g n(n+1)/2, i.e. ½ g t² plus the O(h) implicit-Euler lag.
    """
    b = _tet_block(fix_left=False, damping=5.0)
    b.add_cloth_grid(
        pos=wp.vec3(2.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=3,
        dim_y=3,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.05,
        tri_ke=1e3,
        tri_ka=1e3,
        tri_kd=5.0,
        edge_ke=1.0,
        edge_kd=1.0,
    )
    b.add_spring(0, 1, 1e3, 10.0, 0)
    model = b.finalize("cpu")
    state = model.state()
    v0 = np.array([0.3, -0.2, 1.0], dtype=np.float32)
    state.particle_qd.assign(np.tile(v0, (model.particle_count, 1)))
    dt, steps = 1.0 / 60.0, 30
    q = _simulate(model, newton_vbd.SolverVBD(model, iterations=5), state, dt, steps)
    x0 = model.particle_q.numpy().astype(np.float64)
    g = np.array([0.0, 0.0, -9.81])
    n = np.arange(1, steps + 1)[:, None, None]
    expected = x0[None] + n * dt * v0 + dt * dt * g * n * (n + 1) / 2
    t = steps * dt
    assert np.abs(q - expected).max() < 20 * F32_POSITION * np.abs(expected).max()
    assert abs(expected[-1, 0, 2] - (x0[0, 2] + v0[2] * t - 0.5 * 9.81 * t * t)) < 9.81 * t * dt  # O(h) lag only


def test_held_body_stays_at_rest_shape():
    """A body at rest on nothing but its fixed vertices, no gravity, does not move."""
    b = _tet_block(fix_left=True, damping=1.0)
    b.gravity = wp.vec3(0.0, 0.0, 0.0)
    model = b.finalize("cpu")
    model.gravity.assign([wp.vec3(0.0, 0.0, 0.0)])
    q = _simulate(model, newton_vbd.SolverVBD(model), model.state(), 1.0 / 60.0, 20)
    assert np.abs(q[-1] - model.particle_q.numpy()).max() < 10 * F32_POSITION


def test_fixed_particles_state_in_and_gravity():
    """Fixed particles stay, state_in is untouched, and a gravity edit between steps takes effect."""
    model = _tet_block(fix_left=True).finalize("cpu")
    solver = newton_vbd.SolverVBD(model)
    s0, s1 = model.state(), model.state()
    before = s0.particle_q.numpy().copy()
    solver.step(s0, s1, None, None, 1.0 / 60.0)
    np.testing.assert_array_equal(s0.particle_q.numpy(), before)
    fixed = model.particle_mass.numpy() == 0.0
    assert fixed.any()
    np.testing.assert_array_equal(s1.particle_q.numpy()[fixed], before[fixed])
    np.testing.assert_array_equal(s1.particle_qd.numpy()[fixed], 0.0)
    assert (s1.particle_q.numpy()[~fixed, 2] < before[~fixed, 2]).all()  # fell under gravity
    # Clear ACTIVE on one particle: it is fixed too.
    flags = model.particle_flags.numpy()
    k = int(np.flatnonzero(~fixed)[0])
    flags[k] &= ~int(newton.ParticleFlags.ACTIVE)
    model.particle_flags.assign(flags)
    model.gravity.assign([wp.vec3(0.0, 0.0, 9.81)])  # gravity flipped: the free particles now rise
    solver.step(s0, s1, None, None, 1.0 / 60.0)
    assert s1.particle_q.numpy()[k].tolist() == before[k].tolist()
    free = ~fixed
    free[k] = False
    assert (s1.particle_q.numpy()[free, 2] > before[free, 2]).all()


def test_per_world_gravity():
    """Each world falls with its own gravity, read from model.gravity every step."""
    b = newton.ModelBuilder()
    for _ in range(2):
        w = newton.ModelBuilder()
        w.add_particle(pos=wp.vec3(0.0, 0.0, 1.0), vel=wp.vec3(0.0, 0.0, 0.0), mass=1.0, radius=0.01)
        b.add_world(w)
    model = b.finalize("cpu")
    model.gravity.assign([wp.vec3(0.0, 0.0, -9.81), wp.vec3(0.0, 0.0, -1.62)])
    q = _simulate(model, newton_vbd.SolverVBD(model), model.state(), 0.01, 1)[0]
    np.testing.assert_allclose(q[:, 2], [1.0 - 9.81e-4, 1.0 - 1.62e-4], rtol=1e-6)


# ------------------------------------------------------------------ the paper's studies


def _max_spring_stretch(model, q):
    idx = model.spring_indices.numpy().reshape(-1, 2)
    lengths = np.linalg.norm(q[..., idx[:, 0], :] - q[..., idx[:, 1], :], axis=-1)
    return float((lengths / model.spring_rest_length.numpy() - 1.0).max())


HEAVY_CHAIN_MAX_STRETCH = 0.007  # the bound: 0.7 %


@pytest.mark.parametrize("initialization", ["previous", "inertia", "inertia_acceleration", "adaptive"])
def test_heavy_chain(initialization, record_property):
    """Paper Fig. 21: 20 particles, the end 1000× heavier, stiff springs, 100 iterations: ≤ 0.7 % stretch."""
    scene = scenes.heavy_chain()
    model = scene.finalize("cpu")
    solver = newton_vbd.SolverVBD(model, iterations=100, initialization=initialization)
    q = _simulate(model, solver, model.state(), scene.dt, 120)
    stretch = _max_spring_stretch(model, q)
    record_property("max_stretch_percent", 100 * stretch)
    print(f"heavy chain, {initialization}: max stretch {100 * stretch:.3f} %")
    assert np.isfinite(q).all()
    assert stretch < HEAVY_CHAIN_MAX_STRETCH


def test_adaptive_initialization_pendulum():
    """Paper Fig. 5: with 20 iterations a stiff pendulum falls only with the acceleration-aware guesses,
    and the adaptive one stretches (sags) less than the full inertia-and-acceleration guess."""
    scene = scenes.elastic_pendulum()
    model = scene.finalize("cpu")
    frames = 15  # 0.25 s
    exact = reference.step_trajectory(model, model.state(), scene.dt, frames)
    drop_exact = exact[0][0, 2] - exact[-1][-1, 2]
    drop, stretch = {}, {}
    for mode in ("previous", "inertia", "inertia_acceleration", "adaptive"):
        solver = newton_vbd.SolverVBD(model, iterations=20, initialization=mode)
        q = _simulate(model, solver, model.state(), scene.dt, 60)
        drop[mode] = model.particle_q.numpy()[-1, 2] - q[frames - 1, -1, 2]
        stretch[mode] = _max_spring_stretch(model, q)
    print("tip drop at 0.25 s [m]:", drop, "exact", drop_exact, "max stretch:", stretch)
    assert drop["adaptive"] > 0.9 * drop_exact
    assert drop["previous"] < 0.5 * drop_exact
    assert drop["inertia"] < 0.9 * drop_exact
    assert stretch["adaptive"] < 0.5 * stretch["inertia_acceleration"]


def _iterations_to(residuals, tolerance):
    hit = np.flatnonzero(residuals <= tolerance)
    return int(hit[0]) if hit.size else None


def test_chebyshev_needs_fewer_iterations():
    """On the stiff beam, Chebyshev (ρ = 0.9) reaches a 1e-2 and 1e-3 relative residual in fewer iterations."""
    scene = scenes.beam(stiffness="stiff")
    model = scene.finalize("cpu")
    counts = {}
    for rho in (None, 0.9):
        solver = newton_vbd.SolverVBD(model, iterations=300, chebyshev_rho=rho, track_convergence=True)
        _simulate(model, solver, model.state(), scene.dt, 1)
        record = solver.convergence()
        residual = record[:, 1] / record[0, 1]
        counts[rho] = [_iterations_to(residual, tol) for tol in (1e-2, 1e-3)]
    print("iterations to relative residual 1e-2, 1e-3:", counts)
    plain, accelerated = counts[None], counts[0.9]
    assert accelerated[0] is not None and accelerated[0] < plain[0]
    assert accelerated[1] is not None and (plain[1] is None or accelerated[1] < plain[1])


# ------------------------------------------------------------------ convergence record, capture, reset


def test_convergence_record_matches_float64():
    """The device record (G, ‖∇G‖) agrees with the float64 evaluation of the final iterate."""
    model = _tet_block(damping=0.5).finalize("cpu")
    state = _perturbed(model, 0.01)
    dt = 1.0 / 60.0
    solver = newton_vbd.SolverVBD(model, iterations=8, track_convergence=True)
    out = model.state()
    solver.step(state, out, None, None, dt)
    record = solver.convergence()
    assert record.shape == (9, 2) and np.isfinite(record).all()
    problem = reference.StepProblem.from_model(model, state, dt)
    x = out.particle_q.numpy().astype(np.float64)
    assert record[-1, 0] == pytest.approx(problem.energy(x), rel=1e-4)
    assert record[-1, 1] == pytest.approx(np.linalg.norm(problem.gradient(x)), rel=1e-2)
    with pytest.raises(RuntimeError, match="track_convergence"):
        newton_vbd.SolverVBD(model).convergence()


def test_graph_capture_matches_direct_launch():
    """A step captured in a graph gives the same result as the same step launched directly."""
    model = _tet_block().finalize("cpu")
    config = newton_vbd.VBDConfig(iterations=5, chebyshev_rho=0.8, track_convergence=True)
    direct = newton_vbd.SolverVBD(model, config)
    captured = newton_vbd.SolverVBD(model, config)
    state = _perturbed(model, 0.01)
    out_direct, out_graph = model.state(), model.state()
    direct.step(state, out_direct, None, None, 1.0 / 60.0)
    with wp.ScopedCapture(device="cpu") as capture:
        captured.step(state, out_graph, None, None, 1.0 / 60.0)
    out_graph.particle_q.fill_(np.nan)  # nothing of the capture-time run may leak into the check
    wp.capture_launch(capture.graph)
    np.testing.assert_array_equal(out_graph.particle_q.numpy(), out_direct.particle_q.numpy())
    np.testing.assert_array_equal(out_graph.particle_qd.numpy(), out_direct.particle_qd.numpy())


def test_reset_forgets_velocity_history():
    """After reset() the adaptive guess behaves as on a fresh solver."""
    model = _tet_block().finalize("cpu")
    dt = 1.0 / 60.0
    fresh = _simulate(model, newton_vbd.SolverVBD(model), model.state(), dt, 3)
    solver = newton_vbd.SolverVBD(model)
    state = model.state()
    _simulate(model, solver, state, dt, 5)
    solver.reset(state)  # restores model.particle_q/qd into state and forgets the history
    np.testing.assert_array_equal(state.particle_q.numpy(), model.particle_q.numpy())
    again = _simulate(model, solver, state, dt, 3)
    np.testing.assert_array_equal(again, fresh)


# ------------------------------------------------------------------ specialization and drop-in


def _generated_source(kernel) -> str:
    import glob
    import os

    kernel.module.load(wp.get_device("cpu"))
    path = os.path.join(wp.config.kernel_cache_dir, kernel.module.get_module_identifier())
    (source,) = glob.glob(os.path.join(path, "*.cpp"))
    with open(source) as f:
        return f.read()


def test_kernels_compile_only_the_scene_terms():
    cloth = newton_vbd.SolverVBD(_cloth())
    assert cloth.flags == (False, True, True, False, "neo_hookean", False)  # the default membrane, no drag or lift
    src = _generated_source(cloth.particles.block_solve)
    assert "nh_membrane_force_hessian" in src and "bending_force_hessian" in src
    assert "stvk_membrane_force_hessian" not in src  # one membrane model per kernel
    assert "tet_force_hessian" not in src and "spring_force_hessian" not in src
    assert "aero_force_hessian" not in src  # no drag or lift in the scene
    chain = newton_vbd.SolverVBD(_chain(), membrane="stvk")
    assert chain.flags == (True, False, False, False, "", False)  # no triangles: the membrane does not key it
    src = _generated_source(chain.particles.block_solve)
    assert "spring_force_hessian" in src and "membrane_force_hessian" not in src and "tet_force_hessian" not in src
