"""The packed element records (``VBDConfig.tet_layout="packed"``, ``spring_layout="packed"``; a GPU
memory-traffic experiment, issue 32 item 4) compute what the arrays compute: the springs' bitwise (the
same values), the tets' to float32 rounding.

The tet record folds the rest volume into the moduli (V μ, V λ, V k_d), so it rounds once more than
the arrays do. One tiny tet cube falls onto the ground (contacts on, damping on, μ, λ, k_d different in
every tet, one tet disabled with μ = λ = 0 and k_d ≠ 0) beside a hanging spring cloth (k, k_d
different in every spring), both kinds packed in one kernel. Checked:

* the records are the arrays, V times each modulus (a modulus left out, swapped or multiplied by V
  twice fails here, and in the next check);
* every tet corner's force and Hessian from the records against the arrays' at a moving state
  (xᵗ ≠ x), to 1e-6 of the element's float64 gradient scale / largest Hessian entry; the damping term
  is checked to matter there by more than 100× that tolerance; ``"packed_v4"`` (the same records read
  four words at a time on CUDA) bitwise ``"packed"``'s;
* every spring corner's force and Hessian from its record, bitwise the arrays';
* the trajectory of the packed one-thread block solve against the arrays' to 1e-6 of |x|, with the
  block solve reading the records only (an edit of ``model.tet_materials`` and ``spring_stiffness``
  changes nothing until ``notify_model_changed`` packs again).
"""

import newton
import numpy as np
import warp as wp
from mixed_scene import cube_and_cloth, finalize

import newton_vbd
from newton_vbd.energies import KIND, RECORD_LAYOUTS, tet
from newton_vbd.types import SpringData, TetData

DT = 1.0 / 240.0
TOL = 1.0e-6
ARRAYS_FH = KIND["tets"].force_hessian
PACKED_FH = RECORD_LAYOUTS["tets"]["packed"].force_hessian
V4_FH = RECORD_LAYOUTS["tets"]["packed_v4"].force_hessian
SPRING_FH = KIND["springs"].force_hessian
PACKED_SPRING_FH = RECORD_LAYOUTS["springs"]["packed"].force_hessian


def _both_layouts(
    data: TetData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    f_out: wp.array2d[wp.vec3],
    h_out: wp.array2d[wp.mat33],
):
    e, c = wp.tid()
    f, h = ARRAYS_FH(e, c, x, x_prev, data, dt)
    f_out[0, e * 4 + c] = f
    h_out[0, e * 4 + c] = h
    f, h = PACKED_FH(e, c, x, x_prev, data, dt)
    f_out[1, e * 4 + c] = f
    h_out[1, e * 4 + c] = h
    f, h = V4_FH(e, c, x, x_prev, data, dt)
    f_out[2, e * 4 + c] = f
    h_out[2, e * 4 + c] = h


def _spring_layouts(
    data: SpringData,
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    f_out: wp.array2d[wp.vec3],
    h_out: wp.array2d[wp.mat33],
):
    e, c = wp.tid()
    f, h = SPRING_FH(e, c, x, x_prev, data, dt)
    f_out[0, e * 2 + c] = f
    h_out[0, e * 2 + c] = h
    f, h = PACKED_SPRING_FH(e, c, x, x_prev, data, dt)
    f_out[1, e * 2 + c] = f
    h_out[1, e * 2 + c] = h


BOTH_LAYOUTS = wp.kernel(_both_layouts, name="test_tet_layouts", module="unique")
SPRING_LAYOUTS = wp.kernel(_spring_layouts, name="test_spring_layouts", module="unique")


def _model():
    b = cube_and_cloth(density=500.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=1.0e-1, vel=(0.3, 0.0, -1.0))
    newton_vbd.color(b)
    model = finalize(b)
    rng = np.random.default_rng(7)
    m = model.tet_materials.numpy()
    m *= rng.uniform(0.5, 1.5, size=m.shape).astype(np.float32)  # every tet, every modulus its own
    m[0, :2] = 0.0  # disabled (Newton's convention), its damping left on: no energy either way
    model.tet_materials.assign(m)
    for name in ("spring_stiffness", "spring_damping", "spring_rest_length"):
        a = getattr(model, name)
        a.assign(a.numpy() * rng.uniform(0.8, 1.2, size=a.shape).astype(np.float32))
    return model


def _run(model, steps, solver=None, **config):
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    if solver is None:
        solver = newton_vbd.SolverVBD(model, iterations=5, block_split=False, **config)
    else:  # a rollout as a new solver's (the velocity history forgotten)
        solver.reset(s0)
    for _ in range(steps):
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, None, contacts, DT)
        s0, s1 = s1, s0
    return solver, s1, s0  # the solver, the state before the last step, the last


def _expected_records(tets: TetData) -> dict:
    volume = tets.rest_volume.numpy()
    return {
        "indices": tets.indices.numpy(),
        "Dm_inv": tets.Dm_inv.numpy(),
        "moduli": volume[:, None] * tets.materials.numpy(),  # float32 products, as the pack kernel rounds
    }


def _assert_records(tets: TetData, springs: SpringData):
    records = tets.records.numpy()
    expected = _expected_records(tets)
    assert records.dtype.itemsize == 64 and tets.records.strides == (64,)
    for name, value in expected.items():
        np.testing.assert_array_equal(records[name].reshape(value.shape), value, err_msg=name)
    records = springs.records.numpy()
    assert records.dtype.itemsize == 32 and springs.records.strides == (32,) and springs.records.ptr % 32 == 0
    for name in ("indices", "rest_length", "stiffness", "damping"):
        value = getattr(springs, name).numpy()
        np.testing.assert_array_equal(records[name].reshape(value.shape), value, err_msg=name)


def test_packed_records_compute_what_the_arrays_compute():
    model = _model()
    arrays_solver, _, arrays = _run(model, 3)
    packed_solver, before, packed = _run(model, 3, tet_layout="packed", spring_layout="packed")
    assert packed_solver.particles.block_solve.key.endswith("_springs_packed_tets_packed_branch_free")
    assert "packed" not in arrays_solver.particles.block_solve.key
    p = packed_solver.particles
    assert p.flags.springs and p.flags.tets and p.flags.triangles and p.flags.bending
    assert p.contacts.data.shapes.count.numpy().sum() > 0, "the case must exercise ground contacts"
    tets, springs = p.elements.tets, p.elements.springs
    default = arrays_solver.particles.elements
    assert default.tets.records is None and default.springs.records is None  # the default packs nothing
    _assert_records(tets, springs)
    assert tets.records.ptr % 64 == 0

    # Every spring corner at a moving state: the same values, the same bits.
    ns = springs.indices.shape[0]
    f = wp.zeros((2, 2 * ns), dtype=wp.vec3)
    h = wp.zeros((2, 2 * ns), dtype=wp.mat33)
    wp.launch(SPRING_LAYOUTS, dim=(ns, 2), inputs=[springs, packed.particle_q, before.particle_q, DT], outputs=[f, h])
    f, h = f.numpy(), h.numpy()
    assert np.abs(f[0]).max() > 0.0 and np.abs(h[0]).max() > 0.0
    assert f[1].tobytes() == f[0].tobytes() and h[1].tobytes() == h[0].tobytes()

    # Every corner of every tet at a moving state, both layouts in one kernel.
    n = tets.indices.shape[0]
    f = wp.zeros((3, 4 * n), dtype=wp.vec3)
    h = wp.zeros((3, 4 * n), dtype=wp.mat33)
    wp.launch(BOTH_LAYOUTS, dim=(n, 4), inputs=[tets, packed.particle_q, before.particle_q, DT], outputs=[f, h])
    f, h = f.numpy().reshape(3, n, 4, 3), h.numpy().reshape(3, n, 4, 9)
    # "packed_v4" reads the same words (four at a time on CUDA; on the CPU one by one): the same bits
    assert f[2].tobytes() == f[1].tobytes() and h[2].tobytes() == h[1].tobytes()
    X, X_prev = packed.particle_q.numpy().astype(np.float64), before.particle_q.numpy().astype(np.float64)
    block = tet.reference_block(model, tets.indices.numpy())
    assert block.count == n - 1  # tet 0 is disabled
    corners = block.indices  # of tets 1 .. n - 1, in order
    scale = np.zeros(n)
    scale[1:] = tet.reference_terms(X[corners], X_prev[corners], block.data, DT).gradient_scale
    assert np.all(f[:, 0] == 0.0) and np.all(h[:, 0] == 0.0)  # the disabled tet, its damping included
    force_error = np.abs(f[1] - f[0]).max(axis=(1, 2))[1:] / scale[1:]
    h_scale = np.abs(h[0]).max(axis=(1, 2))[1:]
    hessian_error = np.abs(h[1] - h[0]).max(axis=(1, 2))[1:] / h_scale
    assert force_error.max() <= TOL, force_error.max()
    assert hessian_error.max() <= TOL, hessian_error.max()

    # The damping term's share of the Hessian at this state is far above the tolerance (a lost k_d fails).
    undamped = TetData()
    undamped.indices, undamped.Dm_inv, undamped.rest_volume = tets.indices, tets.Dm_inv, tets.rest_volume
    m = tets.materials.numpy().copy()
    m[:, 2] = 0.0
    undamped.materials = wp.array(m, dtype=float)
    undamped.records = tets.records
    f0 = wp.zeros((3, 4 * n), dtype=wp.vec3)
    h0 = wp.zeros((3, 4 * n), dtype=wp.mat33)
    wp.launch(BOTH_LAYOUTS, dim=(n, 4), inputs=[undamped, packed.particle_q, before.particle_q, DT], outputs=[f0, h0])
    damping = np.abs(h0.numpy().reshape(3, n, 4, 9)[0] - h[0]).max(axis=(1, 2))[1:] / h_scale
    assert damping.min() > 100.0 * TOL, damping.min()

    # The trajectories, to float32 rounding of the positions.
    x0 = model.particle_q.numpy()
    qa, qp = arrays.particle_q.numpy().astype(np.float64), packed.particle_q.numpy().astype(np.float64)
    assert np.isfinite(qp).all() and np.abs(qa - x0).max() > 1.0e-3  # it moved
    assert np.abs(qp - qa).max() <= TOL * np.abs(qa).max(), np.abs(qp - qa).max()

    # The block solve reads the records only: an edit of the model's materials is seen after a repack.
    tet_rows, spring_rows = model.tet_indices.numpy(), model.spring_indices.numpy().reshape(-1, 2)
    for name, rows in (("tet_materials", tet_rows), ("spring_stiffness", spring_rows)):
        a = getattr(model, name)
        a.assign(a.numpy() * np.float32(2.0))
        _, _, unchanged = _run(model, 3, solver=packed_solver)
        assert unchanged.particle_q.numpy().tobytes() == packed.particle_q.numpy().tobytes(), name
        packed_solver.notify_model_changed(newton.ModelFlags.MODEL_PROPERTIES)
        _assert_records(tets, springs)
        _, _, stiffer = _run(model, 3, solver=packed_solver)
        moved = np.abs(stiffer.particle_q.numpy() - packed.particle_q.numpy()).max(axis=1)
        assert moved[np.unique(rows)].max() > 1.0e-5, name  # the edited kind's vertices move differently
        packed = stiffer
