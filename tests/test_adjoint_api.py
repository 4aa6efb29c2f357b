"""The gradient API's contract around the numbers (tests/test_gradients.py checks the numbers):
a taped step computes the same forward as an untaped one, unsupported scenes and bad adjoint
settings raise errors that name the cause, and tape.zero() clears what the backward wrote."""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd.adjoint.assembled import SymmetricGaussSeidel
from newton_vbd.adjoint.cg import EXACT_BLOCKS_MIN_STIFFNESS

DT = 1.0 / 60.0


def _beam_model(device="cpu"):
    builder = newton.ModelBuilder()
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=1,
        dim_z=1,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=1000.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=0.0,
        fix_left=True,
    )
    newton_vbd.color(builder)
    return builder.finalize(device=device, requires_grad=True)


@wp.kernel(enable_backward=True)  # the suite compiles without backward (compile_settings.py)
def _sum_z(x: wp.array[wp.vec3], out: wp.array[float]):
    wp.atomic_add(out, 0, x[wp.tid()][2])


def _taped(model, solver, steps=2):
    states = [model.state(requires_grad=True) for _ in range(steps + 1)]
    loss = wp.zeros(1, dtype=float, requires_grad=True, device=model.device)
    tape = wp.Tape()
    with tape:
        for k in range(steps):
            solver.step(states[k], states[k + 1], None, None, DT)
        wp.launch(_sum_z, dim=model.particle_count, inputs=[states[-1].particle_q], outputs=[loss])
    return tape, loss, states


def test_taped_forward_equals_untaped_and_zero_clears():
    model = _beam_model()
    config = newton_vbd.VBDConfig(iterations=50)
    plain = newton_vbd.SolverVBD(model, config=config)
    s0, s1, s2 = model.state(), model.state(), model.state()
    plain.step(s0, s1, None, None, DT)
    plain.step(s1, s2, None, None, DT)
    solver = newton_vbd.SolverVBD(model, config=config)
    tape, loss, states = _taped(model, solver)
    np.testing.assert_array_equal(states[-1].particle_q.numpy(), s2.particle_q.numpy())
    tape.backward(loss)
    assert np.abs(model.tet_materials.grad.numpy()).max() > 0.0
    assert np.abs(states[0].particle_qd.grad.numpy()).max() > 0.0
    assert solver.adjoint.stats["steps"] == 2
    tape.zero()
    assert not model.tet_materials.grad.numpy().any()
    assert not states[0].particle_qd.grad.numpy().any()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("adjoint_tolerance", 0.0),
        ("adjoint_tolerance", float("nan")),
        ("adjoint_max_iterations", 0),
        ("adjoint_assemble", 1),
    ],
)
def test_bad_adjoint_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"VBDConfig.{field}"):
        newton_vbd.VBDConfig(**{field: value})


def test_adjoint_solve_cut_short_warns():
    model = _beam_model()
    solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(iterations=50, adjoint_max_iterations=2))
    tape, loss, _ = _taped(model, solver, steps=1)
    with pytest.warns(RuntimeWarning, match="adjoint_max_iterations=2"):
        tape.backward(loss)


def _cloth_model():
    builder = newton.ModelBuilder()
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=4,
        dim_y=4,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.01,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=0.0,
        edge_ke=1.0e-2,
        edge_kd=0.0,
        add_springs=True,
        spring_ke=10.0,
        spring_kd=0.0,
    )
    newton_vbd.color(builder)
    return builder.finalize(device="cpu", requires_grad=True)


def test_exact_blocks_precondition_the_same_gradient():
    """The probed exact diagonal blocks (the default for a cloth) are H's: the same gradient as with
    the block solve's blocks, to the adjoint tolerance, in fewer CG iterations."""
    results = {}
    for exact in (None, False):
        model = _cloth_model()
        config = newton_vbd.VBDConfig(iterations=300, adjoint_tolerance=1e-7, adjoint_exact_blocks=exact)
        solver = newton_vbd.SolverVBD(model, config=config)
        tape, loss, states = _taped(model, solver, steps=1)
        tape.backward(loss)
        results[exact] = (
            type(solver.adjoint.preconditioner).__name__,
            solver.adjoint.stats["iterations"],
            np.concatenate([model.tri_materials.grad.numpy().ravel(), states[0].particle_qd.grad.numpy().ravel()]),
        )
        if exact is None:  # the probed blocks are H's: compare with single-vertex products
            adjoint = solver.adjoint
            # Probed at h = 1/60 (the membranes outweigh inertia), not at a step so small that inertia
            # dominates every block (there the probing could not pay: EXACT_BLOCKS_MIN_STIFFNESS).
            assert adjoint.preconditioner.probed
            assert adjoint.preconditioner.stiffness_ratio(DT) > EXACT_BLOCKS_MIN_STIFFNESS
            assert adjoint.preconditioner.stiffness_ratio(1.0e-4) < EXACT_BLOCKS_MIN_STIFFNESS
            probed = adjoint.preconditioner._exact.numpy()
            rec_like = adjoint._last_record
            p = wp.zeros(model.particle_count, dtype=wp.vec3)
            hp = wp.zeros(model.particle_count, dtype=wp.vec3)
            for i in (5, 12, 24):
                for k in range(3):
                    e = np.zeros((model.particle_count, 3), dtype=np.float32)
                    e[i, k] = 1.0
                    p.assign(e)
                    adjoint._hessian_product(rec_like, p, hp)
                    np.testing.assert_allclose(probed[i][:, k], hp.numpy()[i], rtol=1e-5, atol=1e-6)
    (kind, its, g), (kind_off, its_off, g_off) = results[None], results[False]
    assert (kind, kind_off) == ("ExactBlockJacobi", "BlockJacobi")
    assert its < its_off
    # Both solves stop at ‖r‖ ≤ 1e-7 ‖b‖, so λ may differ by up to κ·1e-7 (κ ≈ 6e3 for this cloth).
    np.testing.assert_allclose(g, g_off, rtol=0.0, atol=1e-4 * np.abs(g_off).max())


@pytest.mark.parametrize("scene", ["cloth", "beam"])
def test_assembled_operator_is_the_matrix_free_product(scene):
    """The blocks probed per distance-2 color multiply as the matrix-free adjoint product does (random
    vectors, fixed rows included), and its Gauss–Seidel preconditioner is symmetric (CG needs it): on
    the cloth by default (where the exact blocks are probed), on a tet beam when asked; the beam's
    gradient is the matrix-free solve's to the adjoint tolerance."""
    grads = []
    for assemble in (True, False) if scene == "beam" else (None,):
        model = _cloth_model() if scene == "cloth" else _beam_model()
        config = newton_vbd.VBDConfig(iterations=300, adjoint_tolerance=1e-7, adjoint_assemble=assemble)
        solver = newton_vbd.SolverVBD(model, config=config)
        tape, loss, states = _taped(model, solver, steps=1)
        tape.backward(loss)
        adjoint = solver.adjoint
        grads.append(states[0].particle_qd.grad.numpy().copy())
        if assemble is False:
            assert adjoint.assembled is None and not adjoint.last_assembled
            continue
        assert adjoint.last_assembled
        n, rng = model.particle_count, np.random.default_rng(3)
        p, hp, ap = (wp.zeros(n, dtype=wp.vec3) for _ in range(3))
        for _ in range(2):
            p.assign(rng.standard_normal((n, 3)).astype(np.float32))
            adjoint._hessian_product(adjoint._last_record, p, hp)
            adjoint.assembled.multiply(p, ap)
            np.testing.assert_allclose(ap.numpy(), hp.numpy(), rtol=0.0, atol=1e-5 * np.abs(hp.numpy()).max())
        # The preconditioner's symmetry: uᵀ M⁻¹ v = vᵀ M⁻¹ u on the free rows.
        pre = SymmetricGaussSeidel(adjoint.assembled, adjoint._measured.inv_block)
        flags, mass = adjoint._last_record.flags, model.particle_mass
        u, v = (rng.standard_normal((n, 3)).astype(np.float32) for _ in range(2))
        mu, mv = wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3)
        pre.apply(wp.array(u, dtype=wp.vec3), mv, mass, flags)
        pre.apply(wp.array(v, dtype=wp.vec3), mu, mass, flags)
        free = (mass.numpy() > 0.0)[:, None]
        a, b = np.sum(u * free * mu.numpy()), np.sum(v * free * mv.numpy())
        assert abs(a - b) <= 1e-5 * max(abs(a), abs(b)) and abs(a) > 0.0
    if scene == "beam":  # κ·1e-7 apart at most, as the exact-blocks comparison
        np.testing.assert_allclose(grads[0], grads[1], rtol=0.0, atol=1e-4 * np.abs(grads[1]).max())


def test_a_slow_solve_switches_to_the_assembled_operator():
    """A matrix-free CG solve not converged after ``switch_after`` iterations assembles the operator
    and restarts on it (decided on the device, inside ``wp.capture_if``): the beam's gradient is the
    unswitched one's to the adjoint tolerance, converged, and a captured replay gives it bit for bit."""
    runs = []
    for switch_after, record in ((0, _direct), (3, _direct), (3, _captured)):
        model = _beam_model()
        config = newton_vbd.VBDConfig(iterations=300, adjoint_tolerance=1e-7, adjoint_assemble="switch")
        solver = newton_vbd.SolverVBD(model, config=config)
        solver.adjoint.switch_after = switch_after  # 0: never (a solve of ~20 iterations)
        states, loss, graph = _rollout(model, solver, None, 1, record)
        if graph is not None:
            _captured.tape.zero()
            wp.capture_launch(graph)
        stats = solver.adjoint_stats()
        assert stats["unconverged"] == stats["diverged"] == 0
        runs.append((states[0].particle_qd.grad.numpy().copy(), stats["iterations"]))
    (g_plain, its_plain), (g_switched, its_switched), (g_replayed, _) = runs
    assert its_switched != its_plain and its_switched > 3
    np.testing.assert_allclose(g_switched, g_plain, rtol=0.0, atol=1e-4 * np.abs(g_plain).max())
    np.testing.assert_array_equal(g_replayed, g_switched)


# ------------------------------------------------------------------ a captured backward (issue 31 item 5)


def _ball_model():
    """One particle 5 cm above the ground plane, falling onto it: shape contacts, so BiCGSTAB."""
    builder = newton.ModelBuilder()
    builder.add_particle(pos=wp.vec3(0.0, 0.0, 0.05), vel=wp.vec3(0.3, 0.0, -2.0), mass=1.0, radius=0.01)
    builder.add_ground_plane()
    model = builder.finalize(device="cpu", requires_grad=True)
    model.soft_contact_ke, model.soft_contact_mu = 1.0e4, 0.5
    return model


def _attached_model():
    """The 2-cell beam held at one end by a kinematic body that moves and turns: two hard and two soft
    attachments (the held particles are fixed rows of the adjoint), so CG."""
    builder = newton.ModelBuilder()
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=1,
        dim_z=1,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=1000.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=0.0,
    )
    holder = builder.add_body(mass=1.0, inertia=wp.mat33(np.eye(3)), lock_inertia=True, is_kinematic=True)
    builder.body_qd[holder] = (0.1, 0.0, 0.2, 0.3, 0.0, 0.5)
    q = np.array(builder.particle_q)
    for n, p in enumerate(np.flatnonzero(q[:, 0] < 1e-6)):
        k = float("inf") if n < 2 else 1.0e3
        builder.add_attachment_particle_body(int(p), holder, body_point=q[p].tolist(), stiffness=k, damping=1.0)
    newton_vbd.color(builder)
    return builder.finalize(device="cpu", requires_grad=True)


def _rollout(model, solver, contacts, steps, record):
    """``steps`` taped steps and the loss from the model's state; ``record(body)`` runs ``body`` directly
    or inside a graph capture and returns the graph (or ``None``). The states, the loss and the graph."""
    states = [model.state(requires_grad=True) for _ in range(steps + 1)]
    loss = wp.zeros(1, dtype=float, requires_grad=True, device="cpu")

    def forward_backward():
        loss.zero_()
        solver.reset(states[0], flags=0)  # each replay from a fresh initial-guess history, as the direct run
        tape = wp.Tape()
        with tape:
            for k in range(steps):
                solver.step(states[k], states[k + 1], None, contacts, DT)
            wp.launch(_sum_z, dim=model.particle_count, inputs=[states[-1].particle_q], outputs=[loss])
        tape.backward(loss)
        return tape

    return states, loss, record(forward_backward)


def _direct(body):
    body()


def _captured(body):
    with wp.ScopedCapture(device="cpu") as capture:
        _captured.tape = body()
    return capture.graph


def _coupled_model(**pad):
    """tests/test_coupled_gradients.py's pad softly attached to a free box (the coupled dense adjoint)."""
    from test_coupled_gradients import _attached_pad  # noqa: PLC0415

    return _attached_pad(**pad).finalize(device="cpu", requires_grad=True)


# The coupled scenes: the pad softly attached to the free box, the box hanging on the driven hinge instead
# (the joint's multipliers and grown penalty carry from step to step: reset must clear them, or the second
# replay starts from the first's: 7e-7 relative in x, up to 2.8e-6 in the gradients at 20 sweeps, measured),
# and held hard by it with adaptive substeps (20 sweeps miss the tolerance at h: every step redone as 2
# substeps, each recorded).
_COUPLED = {
    "coupled": ({}, {}),
    "coupled_hinge": ({"joint": "hinge"}, {"iterations": 20}),
    "coupled_substeps": ({"stiffness": float("inf")}, {"iterations": 20, "tolerance": 1.0e-6, "max_substeps": 2}),
    "coupled_schur": ({"stiffness": float("inf")}, {"adjoint_coupled_solve": "schur"}),  # its Krylov solves, folds
}


@pytest.mark.parametrize("scene", ["cloth", "ball", "attached", *_COUPLED])
def test_captured_forward_and_backward_replay_the_direct_gradients(scene):
    """Newton's diffsim pattern: a taped rollout and its backward captured as one CPU graph, replayed
    with capture_launch (twice, tape.zero() between), give the direct run's gradients bit for bit (the
    solves iterate on a device flag: same kernels, same order). CG on the cloth, BiCGSTAB on the ball,
    CG on the attached beam (hard and soft attachments to a moving kinematic body), the dense coupled
    solve on the pad attached to a free box (and on a hinge, whose multipliers ``reset`` clears: each replay
    starts from the same joint state; held hard by the free box, substepped; held hard, by the Schur solve)."""
    steps = 3
    runs = []
    for record in (_direct, _captured):
        models = {"cloth": _cloth_model, "ball": _ball_model, "attached": _attached_model}
        model = models[scene]() if scene in models else _coupled_model(**_COUPLED[scene][0])
        contacts = None
        if scene == "ball":
            pipeline = newton.CollisionPipeline(model, soft_contact_gap=0.1)
            contacts = pipeline.contacts()
            pipeline.collide(model.state(), contacts)
        config = {"iterations": 50, **(_COUPLED[scene][1] if scene in _COUPLED else {})}
        solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(**config))
        assert solver.adjoint is not None  # built at construction for a requires_grad model
        if scene not in _COUPLED:
            assert type(solver.adjoint.cg).__name__ == ("BlockBiCGSTAB" if scene == "ball" else "BlockCG")
        states, loss, graph = _rollout(model, solver, contacts, steps, record)
        grads = []
        for _ in range(1 if graph is None else 2):
            if graph is not None:
                _captured.tape.zero()  # the backward adds into the grads, as Newton's examples zero them
                wp.capture_launch(graph)
            body = states[0].body_qd.grad.numpy().copy() if model.body_count else None
            if scene == "ball":  # the ground's contact stiffness, through the slots' material (adjoint/materials.py)
                body = model.shape_material_ke.grad.numpy().copy()
            grads.append((loss.numpy().copy(), states[0].particle_qd.grad.numpy().copy(), body))
        runs.append((grads, solver.adjoint_stats()))
    (direct, direct_stats), (replayed, replay_stats) = runs
    assert np.abs(direct[0][1]).max() > 0.0
    for loss_value, grad, body in replayed:
        np.testing.assert_array_equal(loss_value, direct[0][0])
        np.testing.assert_array_equal(grad, direct[0][1])
        if body is not None:  # the holder's velocity, through the anchors (the ball: the ground's ke)
            assert np.abs(direct[0][2]).max() > 0.0
            np.testing.assert_array_equal(body, direct[0][2])
    # The device counters saw every solve: the direct run's 3 (6 substeps) and the two replays', none failed.
    solves = 2 * steps if scene == "coupled_substeps" else steps
    assert (direct_stats["steps"], replay_stats["steps"]) == (solves, 2 * solves)
    assert replay_stats["iterations"] == 2 * direct_stats["iterations"]
    assert replay_stats["unconverged"] == replay_stats["diverged"] == 0


def test_first_taped_step_inside_a_capture_says_what_to_do():
    """A model finalized without requires_grad has no adjoint until its first taped step; inside a
    capture that step refuses (its buffers' zeroing would wait for the graph's launch)."""
    builder = newton.ModelBuilder()
    builder.add_particle(pos=wp.vec3(0.0, 0.0, 1.0), vel=wp.vec3(0.0), mass=1.0)
    model = builder.finalize(device="cpu")
    solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(iterations=2))
    assert solver.adjoint is None
    with pytest.raises(RuntimeError, match="requires_grad=True"), wp.ScopedCapture(device="cpu"):
        _rollout(model, solver, None, 1, _direct)


def test_captured_solve_cut_short_is_counted_not_warned():
    """Inside a capture the host cannot read the residual: a solve that stops at its budget warns
    nothing at capture time and is counted in adjoint_stats() at each replay."""
    model = _beam_model()
    solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(iterations=50, adjoint_max_iterations=2))
    import warnings  # noqa: PLC0415

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, graph = _rollout(model, solver, None, 1, _captured)
    assert solver.adjoint_stats()["steps"] == 0
    wp.capture_launch(graph)
    stats = solver.adjoint_stats(reset=True)
    assert (stats["steps"], stats["iterations"], stats["unconverged"]) == (1, 2, 1)
    assert solver.adjoint_stats()["steps"] == 0


# ------------------------------------------------------------------ substeps, DAT, attachments, couplers


def _substep_solver(model, max_substeps, iterations=200):
    config = newton_vbd.VBDConfig(iterations=iterations, tolerance=1.0e-6, max_substeps=max_substeps)
    return newton_vbd.SolverVBD(model, config=config)


@pytest.mark.parametrize("record", [_direct, _captured], ids=["direct", "captured"])
def test_substeps_replay_and_an_unsplit_level_is_the_unsplit_gradient(record):
    """Adaptive substeps on the tape: steps that are solved at once (level 1 kept) give the gradients of
    the same solver without substeps bit for bit (the redone levels' records stay off the tape), and
    steps that split (3 sweeps: each redone as 2 substeps, the last level, kept) backward through both
    substeps; a captured forward + backward (the levels and their backward conditional nodes) replays
    the direct run's gradients bit for bit (tests/test_gradients.py checks the numbers by FD)."""
    steps = 2
    grads, stats = {}, {}
    for name, max_substeps, iterations in (("plain", 1, 200), ("kept1", 2, 200), ("split", 2, 3)):
        model = _beam_model()
        solver = _substep_solver(model, max_substeps, iterations)
        states, loss, graph = _rollout(model, solver, None, steps, record if name == "split" else _direct)
        if graph is not None:
            _captured.tape.zero()
            wp.capture_launch(graph)
        grads[name] = (states[0].particle_qd.grad.numpy().copy(), model.tet_materials.grad.numpy().copy())
        stats[name] = (solver.solve_stats()["substeps"], solver.adjoint_stats()["steps"])
    for a, b in zip(grads["kept1"], grads["plain"], strict=True):
        np.testing.assert_array_equal(a, b)
    assert stats["kept1"] == (1, steps)
    assert stats["split"] == (2, 2 * steps)  # captured: one replay
    assert np.abs(grads["split"][0]).max() > 0.0 and not np.allclose(grads["split"][0], grads["plain"][0])
    if record is _captured:
        direct_model = _beam_model()
        direct = _substep_solver(direct_model, 2, 3)
        states, _, _ = _rollout(direct_model, direct, None, steps, _direct)
        np.testing.assert_array_equal(grads["split"][0], states[0].particle_qd.grad.numpy())


def _dat_drop(speed, kinematic=False):
    """A particle over a static box (or one on a kinematic body), thrown down at ``speed`` (8 m/s: 13 cm
    a step, past DAT's budget)."""
    builder = newton.ModelBuilder()
    cfg = newton.ModelBuilder.ShapeConfig(ke=1.0e4, kd=0.0, mu=0.0)
    body = builder.add_body(xform=wp.transform_identity(), is_kinematic=True) if kinematic else -1
    builder.add_shape_box(body=body, xform=wp.transform_identity(), hx=0.5, hy=0.5, hz=0.1, cfg=cfg)
    builder.add_particle(wp.vec3(0.0, 0.0, 0.3), wp.vec3(0.0, 0.0, -speed), mass=0.01, radius=0.01)
    model = builder.finalize(device="cpu", requires_grad=True)
    pipeline = newton.CollisionPipeline(model, soft_contact_gap=0.02)
    solver = newton_vbd.SolverVBD(model, iterations=20, rigid_soft_enable_dat=True, collision_pipeline=pipeline)
    return model, solver


def test_taped_step_that_dat_truncates_says_so_at_backward():
    """DAT active at the end of a taped step: the backward (where the host may read) raises, naming it;
    inside a capture it is counted in adjoint_stats()["truncated"]. Inactive: tests/test_gradients.py."""
    model, solver = _dat_drop(8.0)
    tape, loss, _ = _taped(model, solver, steps=1)
    with pytest.raises(NotImplementedError, match=r"Divide and Truncate \(VBDConfig.rigid_soft_dat\) was active"):
        tape.backward(loss)
    model, solver = _dat_drop(8.0)
    _, _, graph = _rollout(model, solver, None, 1, _captured)
    assert solver.adjoint_stats()["truncated"] == 0  # captured: nothing ran yet
    wp.capture_launch(graph)
    assert solver.adjoint_stats()["truncated"] == 1


def test_dat_beside_a_kinematic_body_counts_the_particle_pass():
    """With bodies the step's iteration ends with a pass after the body sweep, which sees the particles
    truncated already: the count is the iteration's (both passes'), so the cut step still raises."""
    model, solver = _dat_drop(8.0, kinematic=True)
    tape, loss, _ = _taped(model, solver, steps=1)
    assert solver.rigid is not None and int(solver.dat.truncated.numpy()[0]) > 0
    with pytest.raises(NotImplementedError, match=r"Divide and Truncate \(VBDConfig.rigid_soft_dat\) was active"):
        tape.backward(loss)


def test_taped_attachment_to_a_dynamic_body_and_a_coupled_step_raise():
    """Attachments (soft and hard) and body–particle contacts differentiate on dynamic bodies too
    (tests/test_coupled_gradients.py), a fixed particle hard-attached to one (a pin of the body) not
    yet: the taped step names it. A step driven by a Newton coupler (its hooks called) is not
    differentiated, and says so."""
    builder = newton.ModelBuilder()
    body = builder.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 1.0), wp.quat_identity()), mass=1.0)
    builder.add_shape_sphere(body, radius=0.05)
    p = builder.add_particle(pos=wp.vec3(0.0, 0.0, 0.9), vel=wp.vec3(0.0), mass=0.0)
    builder.add_attachment_particle_body(p, body, body_point=(0.0, 0.0, -0.1), stiffness=float("inf"))
    model = builder.finalize(device="cpu", requires_grad=True)
    solver = newton_vbd.SolverVBD(model, iterations=2)
    with pytest.raises(NotImplementedError, match="a fixed particle hard-attached to a dynamic body") as raised:
        _taped(model, solver, steps=1)
    assert "contacts" not in str(raised.value).split("this solver has")[1]
    model = _beam_model()
    solver = newton_vbd.SolverVBD(model, iterations=2)
    solver.coupling_notify_input_state_update(model.state(), newton.StateFlags.PARTICLE_Q, dt=DT)
    with pytest.raises(NotImplementedError, match="coupled steps are not differentiated"):
        _taped(model, solver, steps=1)
