"""The gradient API's contract around the numbers (tests/test_gradients.py checks the numbers):
a taped step computes the same forward as an untaped one, unsupported scenes and bad adjoint
settings raise errors that name the cause, and tape.zero() clears what the backward wrote."""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd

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


def test_taped_step_with_dynamic_bodies_raises():
    builder = newton.ModelBuilder()
    builder.add_particle(pos=wp.vec3(0.0, 0.0, 1.0), vel=wp.vec3(0.0), mass=1.0)
    body = builder.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 2.0), wp.quat_identity()))
    builder.add_shape_box(body, hx=0.1, hy=0.1, hz=0.1)
    model = builder.finalize(device="cpu", requires_grad=True)
    solver = newton_vbd.SolverVBD(model, config=newton_vbd.VBDConfig(iterations=2))
    with pytest.raises(NotImplementedError, match="dynamic rigid bodies"):
        _taped(model, solver, steps=1)


@pytest.mark.parametrize(
    ("field", "value"),
    [("adjoint_tolerance", 0.0), ("adjoint_tolerance", float("nan")), ("adjoint_max_iterations", 0)],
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
