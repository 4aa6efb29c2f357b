"""Bad input gets a ValueError naming the field or element and the fix, at construction; a model
term ours does not simulate warns naming it."""

import warnings

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import VBDConfig


def _tets():
    b = newton.ModelBuilder()
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=2,
        dim_y=1,
        dim_z=1,
        cell_x=0.1,
        cell_y=0.1,
        cell_z=0.1,
        density=1000.0,
        k_mu=1e4,
        k_lambda=1e4,
        k_damp=0.0,
    )
    return b.finalize("cpu")


def _edit(array, fn):
    values = array.numpy()
    fn(values)
    array.assign(values)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: _edit(m.particle_q, lambda q: q.__setitem__((3, 1), np.nan)), r"particle_q\[3\].*not finite"),
        (lambda m: _edit(m.particle_qd, lambda q: q.__setitem__((2, 0), np.inf)), r"particle_qd\[2\].*not finite"),
        (lambda m: _edit(m.particle_mass, lambda q: q.__setitem__(5, -1.0)), r"particle_mass\[5\].*>= 0.*mass 0"),
        (lambda m: _edit(m.tet_materials, lambda q: q.__setitem__((1, 0), -5.0)), r"tet_materials.*\[1\].*>= 0"),
        (lambda m: _edit(m.tet_poses, lambda q: q.__setitem__(2, -q[2])), r"tet 2 .*inverted.*swap two"),
        (lambda m: _edit(m.tet_poses, lambda q: q.__setitem__(4, np.inf)), r"tet 4 .*degenerate"),
        (lambda m: _edit(m.tet_indices, lambda q: q.__setitem__((0, 1), q[0, 0])), r"tet_indices row 0 .*repeats"),
        (lambda m: _edit(m.tet_indices, lambda q: q.__setitem__((3, 2), 10_000)), r"tet_indices row 3 .*outside"),
        (lambda m: _edit(m.tri_areas, lambda q: q.__setitem__(1, 0.0)), r"triangle 1 .*degenerate"),
    ],
)
def test_bad_model_content(edit, message):
    model = _tets()
    edit(model)
    with pytest.raises(ValueError, match=message):
        newton_vbd.SolverVBD(model)


def test_bad_springs_and_bending():
    b = newton.ModelBuilder()
    for i in range(3):
        b.add_particle(pos=wp.vec3(float(i), 0.0, 0.0), vel=wp.vec3(0.0, 0.0, 0.0), mass=1.0)
    b.add_spring(0, 1, -10.0, 0.0, 0)
    with pytest.raises(ValueError, match=r"spring_stiffness\[0\].*>= 0"):
        newton_vbd.SolverVBD(b.finalize("cpu"))
    b = newton.ModelBuilder()
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=2,
        dim_y=2,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.1,
        tri_ke=1e3,
        tri_ka=1e3,
        tri_kd=0.0,
        edge_ke=1.0,
    )
    model = b.finalize("cpu")
    _edit(model.edge_bending_properties, lambda p: p.__setitem__((2, 0), np.nan))
    with pytest.raises(ValueError, match=r"edge_bending_properties.*\[2\]"):
        newton_vbd.SolverVBD(model)


def test_bad_rigid_bodies_and_joints():
    """The rigid side validates at construction too: a dynamic body of non-finite mass, a limit it cannot model."""
    b = newton.ModelBuilder()
    b.add_body(label="ghost")
    ghost = b.finalize("cpu")
    ghost.body_mass.assign(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match=r"body 0 'ghost' is dynamic but has mass nan.*is_kinematic"):
        newton_vbd.SolverVBD(ghost)
    b = newton.ModelBuilder()
    body = b.add_link(mass=1.0, inertia=wp.mat33(np.eye(3, dtype=np.float32) * 0.01))
    dof = newton.ModelBuilder.JointDofConfig
    b.add_joint(
        newton.JointType.BALL,
        -1,
        body,
        label="rail",
        angular_axes=[dof(axis=a, limit_lower=-0.5, limit_upper=0.5) for a in newton.Axis],
    )
    with pytest.raises(
        ValueError, match=r"BALL joint 0 'rail' has a limit, drive or passive spring on DOF 0.*PRISMATIC, REVOLUTE"
    ):
        newton_vbd.SolverVBD(b.finalize("cpu"))


def test_invalid_coloring():
    model = _tets()
    tet = model.tet_indices.numpy()[0]
    groups = [np.array([v for v in range(model.particle_count) if v != tet[1]]), np.array([tet[1]])]
    groups = [np.array([v for v in g if v != tet[0]]) for g in groups]
    groups[1] = np.append(groups[1], tet[0])  # tet[0] and tet[1] now share color 1
    model.particle_color_groups = [wp.array(g, dtype=wp.int32) for g in groups]
    with pytest.raises(
        ValueError, match=r"particle_color_groups is invalid.*e\.g\. (triangles|tets) \d+ \(vertices .*newton_vbd.color"
    ):
        newton_vbd.SolverVBD(model)
    solver = newton_vbd.SolverVBD(model, coloring="recolor")  # the fix the message names works
    assert solver.coloring.num_colors > 2
    model.particle_color_groups = [wp.array(np.arange(model.particle_count - 1), dtype=wp.int32)]
    with pytest.raises(ValueError, match="no color group"):
        newton_vbd.SolverVBD(model)


def test_coloring_modes():
    """auto: Newton's default coloring (no bending pairs) is replaced with a warning; model: it raises."""
    b = newton.ModelBuilder()
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=4,
        dim_y=4,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.1,
        tri_ke=1e3,
        tri_ka=1e3,
        tri_kd=0.0,
        edge_ke=1.0,
    )
    b.color()  # Newton's coloring: bending opposite vertices may share a color
    model = b.finalize("cpu")
    with pytest.warns(UserWarning, match="recolored"):
        solver = newton_vbd.SolverVBD(model)
    assert solver.coloring.num_colors >= 4
    with pytest.raises(ValueError, match="particle_color_groups is invalid"):
        newton_vbd.SolverVBD(model, coloring="model")
    newton_vbd.color(model)  # ours: accepted as is, no warning
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        newton_vbd.SolverVBD(model, coloring="model")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"iterations": -1}, "iterations must be an int >= 0"),
        ({"initialization": "warm"}, "initialization must be one of"),
        ({"chebyshev_rho": 1.5}, r"chebyshev_rho must be None or in \(0, 1\)"),
        ({"coloring": "none"}, "coloring must be one of"),
        ({"line_search_steps": 0}, "line_search_steps"),
        ({"substeps": 4}, r"unknown VBDConfig field\(s\) \['substeps'\]"),
    ],
)
def test_bad_parameters(overrides, message):
    with pytest.raises(ValueError, match=message):
        newton_vbd.SolverVBD(_tets(), **overrides)


def test_bad_dt_and_config_object():
    model = _tets()
    solver = newton_vbd.SolverVBD(model, VBDConfig(iterations=3), initialization="previous")
    assert solver.config.iterations == 3 and solver.config.initialization == "previous"
    with pytest.raises(ValueError, match="dt must be > 0"):
        solver.step(model.state(), model.state(), None, None, 0.0)


def test_mimic_constraints_raise_instead_of_being_ignored():
    """Newton's mimic constraints (a joint following another) are not modeled: construction says so."""
    b = newton.ModelBuilder()
    inertia = wp.mat33(np.eye(3, dtype=np.float32) * 0.01)
    a = b.add_link(mass=1.0, inertia=inertia)
    c = b.add_link(mass=1.0, inertia=inertia)
    j0 = b.add_joint_revolute(-1, a, axis=(0.0, 0.0, 1.0))
    j1 = b.add_joint_revolute(-1, c, axis=(0.0, 0.0, 1.0))
    b.add_articulation([j0])
    b.add_articulation([j1])
    b.add_constraint_mimic(joint0=j1, joint1=j0, coef0=0.0, coef1=1.0)
    with pytest.raises(ValueError, match=r"constraint_mimic_count = 1.*mimic constraints"):
        newton_vbd.SolverVBD(b.finalize("cpu"))


def test_tendons_raise_instead_of_being_ignored():
    """Tendons are not modeled: a model with one raises at construction, also without particles (a
    rigid-only scene stepped them as if absent before, as Newton's test_tendon_state found)."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = b.add_body(mass=1.0, inertia=wp.mat33(np.eye(3, dtype=np.float32) * 0.01))
    b.add_tendon(
        [
            newton.TendonGuide(body=-1, offset=wp.vec3(0.0, 0.0, 1.0)),
            newton.TendonGuide(body=body, offset=wp.vec3(0.0), compliance=1.0e-5, rest_length=0.9),
        ]
    )
    model = b.finalize("cpu")
    assert model.particle_count == 0
    with pytest.raises(ValueError, match=r"tendon_count = 1: newton_vbd.SolverVBD does not model tendons"):
        newton_vbd.SolverVBD(model)


def _cloth():
    b = newton.ModelBuilder()
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=2,
        dim_y=2,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.1,
    )
    return b.finalize("cpu")


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m.tri_activations.fill_(0.2), "model.tri_activations"),
        (lambda m: setattr(m, "particle_max_velocity", 50.0), "model.particle_max_velocity = 50"),
        (lambda m: setattr(m, "soft_contact_restitution", 1.0), "model.soft_contact_restitution = 1"),
    ],
)
def test_unmodelled_terms_warn_naming_the_field(edit, field):
    """A Newton model term other solvers simulate and ours does not is never silently dropped."""
    model = _cloth()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        newton_vbd.SolverVBD(model)  # the defaults: nothing to warn about
    edit(model)
    with pytest.warns(UserWarning, match=f"ignores {field}"):
        newton_vbd.SolverVBD(model)


def test_drag_and_lift_must_be_nonnegative():
    model = _cloth()
    _edit(model.tri_materials, lambda m: m.__setitem__((1, 3), -1.0))
    with pytest.raises(ValueError, match=r"tri_materials\[:, 3:5\] \(drag, lift\)\[1\]"):
        newton_vbd.SolverVBD(model)
