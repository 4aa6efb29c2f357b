"""Tearing (paper Sec. 3.9): removed elements carry no energy, the coloring stays valid, the model is untouched."""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import tearing

GRAVITY = -9.81
DT = 1.0 / 60.0


def cloth(nx=4, ny=2, fix_left=False, gravity=GRAVITY):
    builder = newton.ModelBuilder(gravity=wp.vec3(0.0, 0.0, gravity))
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=nx,
        dim_y=ny,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.01,
        fix_left=fix_left,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-3,
        edge_ke=1.0e-2,
        edge_kd=1.0e-3,
    )
    newton_vbd.color(builder)
    return builder.finalize(device="cpu")


def test_bending_triangles_pairs_each_hinge_with_its_two_triangles():
    model = cloth()
    topo = newton_vbd.topology.ElementTopology.from_model(model)
    pairs = tearing.bending_triangles(topo)
    for (o0, o1, v0, v1), (t0, t1) in zip(topo.bending.tolist(), pairs.tolist()):
        for o, t in ((o0, t0), (o1, t1)):
            if o < 0:
                assert t == -1
            else:
                assert set(topo.triangles[t].tolist()) == {o, v0, v1}


def test_boundary_edges_of_a_strip():
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    assert len(tearing.boundary_edges(tris)) == 4  # a quad: 4 boundary edges, the diagonal is interior
    assert len(tearing.boundary_edges(tris, [True, False])) == 3


def test_explicit_tear_uses_solver_copies_and_keeps_the_coloring():
    model = cloth()
    materials, bending = model.tri_materials.numpy().copy(), model.edge_bending_properties.numpy().copy()
    solver = newton_vbd.SolverVBD(model, iterations=2)
    groups = [g.numpy().copy() for g in solver.particles.color_groups]
    solver.tear()  # only sets up the solver-owned copies
    boundary = solver.tearing.boundary_edge_count()
    solver.tear(triangles=[2, 3])  # the second cell of the bottom row: a bite out of the edge
    active = solver.tearing.active_triangles()
    assert not active[2:4].any() and active[:2].all() and active[4:].all()
    assert solver.tearing.boundary_edge_count() == boundary + 2
    # The model is never written: a fresh solver starts untorn.
    np.testing.assert_array_equal(model.tri_materials.numpy(), materials)
    np.testing.assert_array_equal(model.edge_bending_properties.numpy(), bending)
    # Bending rows hinged on a torn triangle are off, the others keep their stiffness.
    pairs = tearing.bending_triangles(solver.topology)
    props = solver.tearing.edge_bending_properties.numpy()
    across = np.isin(pairs, [2, 3]).any(axis=1)
    assert np.all(props[across] == 0.0)
    np.testing.assert_array_equal(props[~across], bending[~across])
    # No recoloring, and the solver keeps stepping.
    assert [g.numpy().tolist() for g in solver.particles.color_groups] == [g.tolist() for g in groups]
    state_0, state_1 = model.state(), model.state()
    for _ in range(3):
        solver.step(state_0, state_1, None, None, DT)
        state_0, state_1 = state_1, state_0
    assert np.isfinite(state_0.particle_q.numpy()).all()


def test_a_fully_torn_cloth_falls_freely():
    model = cloth()
    solver = newton_vbd.SolverVBD(model, iterations=3, initialization="inertia_acceleration")
    solver.tear(triangles=np.arange(model.tri_count))
    state_0, state_1 = model.state(), model.state()
    solver.step(state_0, state_1, None, None, DT)
    # No element force is left: implicit Euler of a free particle, x = x₀ + h² g.
    expected = model.particle_q.numpy() + np.array([0.0, 0.0, GRAVITY * DT * DT])
    np.testing.assert_allclose(state_1.particle_q.numpy(), expected, atol=1e-6)


def test_tearing_by_stretch():
    model = cloth(nx=2, ny=1, gravity=0.0)
    solver = newton_vbd.SolverVBD(model)
    state = model.state()
    q = model.particle_q.numpy()
    solver.tear(state=state, max_stretch=1.2)
    assert solver.tearing.active_triangles().all(), "nothing is stretched at rest"
    right = q[:, 0] > 0.15
    q[right, 0] += 0.15  # stretch the right cell by 2.5x along x
    state.particle_q.assign(q)
    solver.tear(state=state, max_stretch=1.2)
    active = solver.tearing.active_triangles()
    centroids = q[model.tri_indices.numpy()].mean(axis=1)
    assert not active[centroids[:, 0] > 0.1].any() and active[centroids[:, 0] < 0.1].all()


def test_visible_indices_collapse_torn_triangles():
    model = cloth()
    solver = newton_vbd.SolverVBD(model)
    solver.tear(triangles=[3])
    flat = solver.tearing.visible_triangle_indices().numpy().reshape(-1, 3)
    tris = model.tri_indices.numpy()
    assert len(set(flat[3].tolist())) == 1
    np.testing.assert_array_equal(np.delete(flat, 3, axis=0), np.delete(tris, 3, axis=0))


def test_in_place_tearing_of_a_model():
    model = cloth()
    torn = tearing.Tearing(model, copy=False)
    torn.remove(triangles=[2])
    assert np.all(model.tri_materials.numpy()[2, :3] == 0.0)


def test_bad_tear_requests():
    model = cloth()
    solver = newton_vbd.SolverVBD(model)
    with pytest.raises(ValueError, match="cannot tear triangles"):
        solver.tear(triangles=[model.tri_count])
    with pytest.raises(ValueError, match="max_stretch"):
        solver.tear(state=model.state(), max_stretch=0.5)
    with pytest.raises(ValueError, match="both state= and max_stretch="):
        solver.tear(max_stretch=1.5)
