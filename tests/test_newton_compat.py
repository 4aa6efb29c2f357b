"""Newton SolverVBD keywords (newton_vbd.newton_compat), and Newton's own examples with ours swapped in."""

import inspect
import math
import warnings
from pathlib import Path

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd import newton_compat
from newton_vbd.apps import cli, newton_example, scenes
from newton_vbd.newton_compat import TABLE, Converts, NoEffect, Unsupported

Slot, Frequency = newton.solvers.SolverBase.CollisionSlot, newton.solvers.SolverBase.CollisionFrequencyType


class _Model:
    """The little of a Model that translate() reads: particle_count, and Newton's scene attributes."""

    def __init__(self, particle_count=10, **scene):
        self.particle_count = particle_count
        if scene:
            self.vbd = type("vbd", (), {k: wp.array([v], dtype=float) for k, v in scene.items()})()


def overrides(**kwargs):
    return newton_compat.translate(_Model(), kwargs).overrides


@pytest.fixture(scope="module")
def cloth():
    return scenes.hanging_cloth().finalize("cpu")


# ------------------------------------------------------------------ the table


def test_table_covers_exactly_newtons_signature():
    """A Newton upgrade that adds, renames or drops a SolverVBD keyword fails here."""
    parameters = inspect.signature(newton.solvers.SolverVBD.__init__).parameters
    newton_keywords = set(parameters) - {"self", "model"}
    assert set(TABLE) == newton_keywords
    assert all(isinstance(entry, (Converts, NoEffect, Unsupported)) for entry in TABLE.values())
    # Every Unsupported entry accepts Newton's own default.
    for name, entry in TABLE.items():
        if isinstance(entry, Unsupported):
            assert entry.accepts(parameters[name].default), name


def test_markdown_table_has_a_row_per_keyword():
    rows = newton_compat.markdown_table().splitlines()[2:]
    assert [row.split("`")[1] for row in rows] == list(TABLE)


def test_unknown_keyword_still_names_the_fields(cloth):
    with pytest.raises(ValueError, match=r"unknown VBDConfig field\(s\) \['bogus'\]"):
        newton_vbd.SolverVBD(cloth, bogus=1)


# ------------------------------------------------------------------ converters


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"particle_self_contact_margin": 0.02, "particle_self_contact_gap": 0.01}, (0.02, 0.03)),
        ({"particle_self_contact_gap": 0.05}, (0.2, 0.25)),
        ({"particle_enable_self_contact": True}, (0.2, 0.2)),
        ({"particle_self_contact_margin": 0.3}, (0.2, 0.3)),  # legacy: margin is the query radius
        ({"particle_self_contact_margin": 0.1}, (0.2, 0.2)),  # legacy, below 0.2, self-contact off: gap 0
        ({"particle_self_contact_radius": 0.01}, (0.01, 0.2)),
        ({"particle_self_contact_radius": 0.01, "particle_self_contact_margin": 0.03}, (0.01, 0.03)),
    ],
)
def test_self_contact_distances(kwargs, expected):
    """Newton's margin is the interaction distance (our radius), margin + gap the detection reach."""
    out = overrides(**kwargs)
    assert (out["self_contact_radius"], out["self_contact_margin"]) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"particle_self_contact_radius": 0.01, "particle_self_contact_gap": 0.01}, "cannot be combined"),
        ({"particle_self_contact_radius": 0.05, "particle_self_contact_margin": 0.03}, "smaller than"),
        ({"particle_enable_self_contact": True, "particle_self_contact_margin": 0.1}, "legacy meaning"),
        ({"particle_self_contact_gap": -0.1}, "gap must be >= 0"),
    ],
)
def test_self_contact_distances_newton_rejects(kwargs, message):
    with pytest.raises(ValueError, match=message):
        overrides(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "interval"),
    [
        ({"particle_enable_self_contact": True}, 0),  # Newton's AUTO: PRE_POST_INIT
        ({"particle_collision_detection_interval": -1}, 0),
        ({"particle_collision_detection_interval": 0}, 0),
        ({"particle_collision_detection_interval": 3}, 3),
        ({"collision_frequency_type": {Slot.SOFT_SELF_CONTACT: Frequency.PRE_INIT}}, 0),
        ({"collision_frequency_type": {Slot.SOFT_SELF_CONTACT: Frequency.PRE_POST_INIT}}, 0),
        ({"collision_frequency_type": {Slot.SOFT_SELF_CONTACT: Frequency.ITERATIONS}}, 1),
        (
            {
                "collision_frequency": {Slot.SOFT_SELF_CONTACT: 4},
                "collision_frequency_type": {Slot.SOFT_SELF_CONTACT: Frequency.ITERATIONS},
            },
            4,
        ),
        ({"particle_self_contact_margin": 0.2, "particle_self_contact_gap": 0.1}, None),  # ours stays
        ({"iterations": 4}, None),
    ],
)
def test_self_contact_schedule(kwargs, interval):
    assert overrides(**kwargs).get("collision_interval") == interval


def test_self_contact_schedule_newton_rejects():
    with pytest.raises(ValueError, match="not both"):
        overrides(
            particle_collision_detection_interval=2,
            collision_frequency_type={Slot.SOFT_SELF_CONTACT: Frequency.PRE_INIT},
        )
    with pytest.raises(ValueError, match="NONE with particle_enable_self_contact=True"):
        overrides(particle_enable_self_contact=True, collision_frequency_type={Slot.SOFT_SELF_CONTACT: Frequency.NONE})


@pytest.mark.parametrize("kind", [Frequency.PRE_POST_INIT, Frequency.ITERATIONS])
def test_rigid_schedules_go_to_solver_base(kind):
    """Every rigid schedule is Newton's SolverBase's to keep (the step runs it, see test_solver)."""
    given = {"collision_frequency_type": {Slot.RIGID: kind}, "collision_frequency": {Slot.RIGID: 2}}
    translation = newton_compat.translate(_Model(), given)
    assert translation.solver_base == given


@pytest.mark.parametrize(
    ("kwargs", "capacity"),
    [
        ({"particle_vertex_contact_buffer_size": 16, "particle_edge_contact_buffer_size": 20}, 20),
        ({"particle_vertex_contact_buffer_size": 100}, 100),
        ({"particle_edge_contact_buffer_size": 8}, 32),  # Newton's vertex default 32 still needs room
    ],
)
def test_buffer_sizes_become_one_capacity(kwargs, capacity):
    out = overrides(**kwargs)
    assert out["self_contact_capacity"] == capacity
    assert out["self_contact_corner_capacity"] == newton_compat.CORNERS_PER_PAIR_SLOT * capacity


def test_iterations_none_reads_newtons_scene_setting():
    assert newton_compat.translate(_Model(), {"iterations": None}).overrides == {}
    assert newton_compat.translate(_Model(max_solver_iterations=-1), {"iterations": None}).overrides == {}
    assert newton_compat.translate(_Model(max_solver_iterations=7), {"iterations": None}).overrides == {"iterations": 7}
    assert newton_compat.translate(_Model(max_solver_iterations=7), {"iterations": 3}).overrides == {"iterations": 3}
    with pytest.raises(ValueError, match="maxSolverIterations must be positive or -1"):
        newton_compat.translate(_Model(max_solver_iterations=0), {"iterations": None})


def test_joint_stiffness_and_damping():
    assert overrides(rigid_joint_linear_ke=2e5, rigid_joint_angular_ke=3e4) == {
        "rigid": {"joint_linear_stiffness": 2e5, "joint_angular_stiffness": 3e4}
    }
    assert newton_compat.translate(_Model(rigid_joint_linear_ke=5e4), {"rigid_joint_linear_ke": None}).overrides == {
        "rigid": {"joint_linear_stiffness": 5e4}
    }
    assert overrides(rigid_joint_linear_kd=3.0, rigid_joint_angular_kd=-1.0) == {  # Newton clamps < 0 to 0
        "rigid": {"joint_linear_damping": 3.0, "joint_angular_damping": 0.0}
    }
    assert newton_compat.translate(_Model(rigid_joint_angular_kd=2.0), {"rigid_joint_angular_kd": None}).overrides == {
        "rigid": {"joint_angular_damping": 2.0}
    }
    for bad in (math.inf, math.nan):
        with pytest.raises(ValueError, match="rigid_joint_linear_kd must be finite"):
            overrides(rigid_joint_linear_kd=bad)


def test_omitted_keywords_read_authored_scene_values():
    """Newton's None default reads the scene: an omitted keyword takes an authored value, not the
    attribute's default, and an invalid joint value raises naming the USD attribute."""
    split = newton_compat.split
    assert split(_Model(max_solver_iterations=-1, rigid_joint_linear_ke=1e5), {}).overrides == {}
    assert split(_Model(max_solver_iterations=23), {}).overrides == {"iterations": 23}
    assert split(_Model(max_solver_iterations=23), {"iterations": 10}).overrides == {"iterations": 10}
    assert split(_Model(rigid_joint_linear_ke=1.2e5), {}).overrides == {"rigid": {"joint_linear_stiffness": 1.2e5}}
    with pytest.raises(ValueError, match="maxSolverIterations"):
        split(_Model(max_solver_iterations=0), {})
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="newton:vbd:rigid:jointAngularStiffness"):
            split(_Model(rigid_joint_angular_ke=bad), {})
        with pytest.raises(ValueError, match="newton:vbd:rigid:jointLinearDamping"):
            split(_Model(rigid_joint_linear_kd=bad), {})
        assert split(_Model(rigid_joint_angular_ke=bad), {"rigid_joint_angular_ke": 2.0}).overrides == {
            "rigid": {"joint_angular_stiffness": 2.0},
            "initialization": newton_compat.NEWTON_INITIALIZATION,  # a keyword only Newton's has
        }
    assert split(_Model(rigid_joint_linear_kd=14.0), {}).overrides == {"rigid": {"joint_linear_damping": 14.0}}


def test_contact_history_resolved_as_newton_does():
    """rigid_contact_history changes nothing here but is resolved and checked as in Newton."""

    def history(model, **kwargs):
        return newton_compat.split(model, kwargs).newton.get("rigid_contact_history", False)

    def bodies(n, **scene):
        model = _Model(**scene)
        model.body_count = n
        return model

    matching_off = type("Pipeline", (), {"contact_matching": "disabled"})()
    assert history(bodies(1)) is False
    assert history(bodies(1, rigid_contact_history=1.0)) is True
    assert history(bodies(0, rigid_contact_history=1.0), collision_pipeline=matching_off) is False
    assert history(bodies(1, rigid_contact_history=1.0), integrate_with_external_rigid_solver=True) is False
    assert history(bodies(1, rigid_contact_history=1.0), rigid_contact_history=False) is False
    with pytest.raises(ValueError, match="newton:vbd:rigid:contactHistory"):
        history(bodies(1, rigid_contact_history=1.0), collision_pipeline=matching_off)
    with pytest.raises(ValueError, match="contact_matching='latest'"):
        history(bodies(1), rigid_contact_history=True, collision_pipeline=matching_off)


def test_deprecated_keywords_are_validated_before_they_warn():
    """A bad value of a deprecated keyword raises (the warnings themselves, at construction as in
    Newton: ``test_deprecated_keywords_warn_as_newtons``)."""
    with pytest.raises(ValueError, match="must be in"):
        overrides(particle_conservative_bound_relaxation=2.0)
    with pytest.raises(ValueError, match="rigid_joint_angular_kd must be finite"):
        overrides(rigid_joint_angular_kd=math.nan)


def test_shape_materials_are_validated():
    """Negative or non-finite shape materials raise naming the field where the step reads them:
    with particles, or with bodies newton_vbd integrates (not for an external rigid solver)."""
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = builder.add_body(mass=1.0)
    builder.add_shape_box(body, hx=0.1, hy=0.1, hz=0.1)
    model = builder.finalize("cpu")
    for name in ("shape_material_ke", "shape_material_kd", "shape_material_mu"):
        original = getattr(model, name).numpy().copy()
        for bad in (-1.0, math.inf, math.nan):
            getattr(model, name).assign(np.full_like(original, bad))
            with pytest.raises(ValueError, match=f"model.{name}"):
                newton_vbd.SolverVBD(model)
            newton_vbd.SolverVBD(model, integrate_with_external_rigid_solver=True)
        getattr(model, name).assign(original)
    newton_vbd.SolverVBD(model)

    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    body = builder.add_link(mass=1.0)
    builder.add_shape_box(body, hx=0.1, hy=0.1, hz=0.1)
    joint = builder.add_joint_prismatic(-1, body, axis=(1.0, 0.0, 0.0), target_ke=100.0, limit_ke=100.0)
    builder.add_articulation([joint])
    model = builder.finalize("cpu")
    for name in ("joint_target_ke", "joint_target_kd", "joint_limit_ke", "joint_limit_kd"):
        original = getattr(model, name).numpy().copy()
        for bad in (-1.0, math.inf, math.nan):
            getattr(model, name).assign(np.full_like(original, bad))
            with pytest.raises(ValueError, match=f"model.{name}"):
                newton_vbd.SolverVBD(model)
            newton_vbd.SolverVBD(model, integrate_with_external_rigid_solver=True)
        getattr(model, name).assign(original)
    assert newton_vbd.SolverVBD(model, dat_conservative_bound_relaxation=0.7).dat_conservative_bound_relaxation == 0.7


def test_newton_attribute_names(cloth):
    solver = newton_vbd.SolverVBD(cloth, iterations=7, rigid_joint_linear_ke=3e5)
    assert solver.iterations == 7
    assert solver.rigid_joint_linear_ke == 3e5
    assert solver.rigid_joint_angular_ke == newton_vbd.VBDConfig().rigid.joint_angular_stiffness
    assert solver.rigid_joint_linear_kd == solver.rigid_joint_angular_kd == 0.0
    assert solver.rigid_contact_history is False


def test_translated_keywords_reach_the_config(cloth):
    solver = newton_vbd.SolverVBD(
        cloth,
        iterations=3,
        friction_epsilon=1e-2,
        particle_enable_self_contact=True,
        particle_self_contact_margin=0.01,
        particle_self_contact_gap=0.005,
        particle_vertex_contact_buffer_size=16,
        particle_edge_contact_buffer_size=24,
        rigid_joint_linear_ke=1e5,
        line_search=True,  # one of ours beside Newton's
    )
    c = solver.config
    assert (c.iterations, c.friction_epsilon, c.self_contact, c.line_search) == (3, 1e-2, True, True)
    assert (c.self_contact_radius, c.self_contact_margin) == pytest.approx((0.01, 0.015))
    assert (c.self_contact_capacity, c.self_contact_corner_capacity, c.collision_interval) == (24, 144, 0)
    assert c.self_contact_dat and c.dat_relaxation == 0.85  # Newton's DAT bound comes with its self-contact
    assert not c.self_contact_jacobi_hessian  # and so do its w_c² contact Hessian blocks
    assert c.rigid.joint_linear_stiffness == 1e5 and c.rigid.joint_angular_stiffness == 1e7


def test_no_effect_keywords_leave_the_config_alone(cloth):
    values = {
        name: inspect.signature(newton.solvers.SolverVBD.__init__).parameters[name].default
        for name, entry in TABLE.items()
        if isinstance(entry, NoEffect)
    }
    values.update(
        particle_enable_tile_solve=False,
        rigid_avbd_beta=1e5,
        rigid_contact_history=True,
        particle_topological_contact_filter_threshold=3,
        deterministic=wp.DeterministicMode.GPU_TO_GPU,
    )
    assert newton_compat.translate(cloth, values).overrides == {}
    with pytest.warns(newton.NewtonDeprecationWarning, match="rigid_avbd_beta"):  # as Newton's
        config = newton_vbd.SolverVBD(cloth, **values).config
    # Newton's vocabulary selects Newton's initial guess (test_newton_vocabulary_selects_newtons_guess), nothing else
    assert config == newton_vbd.SolverVBD(cloth, initialization=newton_compat.NEWTON_INITIALIZATION).config


def test_newton_vocabulary_selects_newtons_guess(cloth):
    """A keyword only Newton's SolverVBD has selects its initial guess; shared names, an explicit
    ``initialization`` or ``config=`` keep ours."""
    guess = lambda **kw: newton_vbd.SolverVBD(cloth, **kw).config.initialization  # noqa: E731
    assert guess(particle_enable_self_contact=False) == "inertia_acceleration"
    assert guess(rigid_body_particle_contact_buffer_size=64, iterations=3) == "inertia_acceleration"
    assert guess() == guess(iterations=3) == "adaptive"
    assert guess(particle_enable_self_contact=False, initialization="previous") == "previous"
    assert guess(config=newton_vbd.VBDConfig(), particle_enable_self_contact=False) == "adaptive"


@pytest.mark.parametrize(
    ("name", "value", "says"),
    [
        ("rigid_compliant_alm", False, "legacy AVBD"),
        ("rigid_soft_contact_use_log_barrier", True, "log barrier"),
    ],
)
def test_unsupported_physics_raises_with_the_alternative(cloth, name, value, says):
    assert isinstance(TABLE[name], Unsupported)
    with pytest.raises(
        ValueError, match=rf"does not model {name}=.*: in Newton's SolverVBD it .+\. Instead: .+"
    ) as error:
        newton_vbd.SolverVBD(cloth, **{name: value})
    assert says in str(error.value)


def test_unsupported_value_is_shown_cut_short(cloth):
    """A large value (Newton's tests pass filtering maps of thousands of sets) is named, not printed
    whole: an unsupported keyword's, and a malformed filtering map's."""
    big = {v: set(range(v, v + 10)) for v in range(0, 6000, 2)}
    with pytest.raises(ValueError, match=r"log_barrier=\{0: .*\.\.\. \(dict, \d+ characters\): in Newton") as error:
        newton_vbd.SolverVBD(cloth, rigid_soft_contact_use_log_barrier=big)
    assert len(str(error.value)) < 600
    with pytest.raises(ValueError, match=r"filtering_map must map an index to the indices") as error:
        newton_vbd.SolverVBD(cloth, particle_external_edge_contact_filtering_map=list(big.items()))
    assert len(str(error.value)) < 600


DEPRECATED_KEYWORDS = [
    ({"particle_self_contact_radius": 0.01}, "particle_self_contact_radius is deprecated"),
    ({"particle_self_contact_margin": 0.3}, "margin without particle_self_contact_gap retains its deprecated"),
    ({"particle_collision_detection_interval": 2}, "particle_collision_detection_interval is deprecated"),
    ({"particle_conservative_bound_relaxation": 0.5}, "particle_conservative_bound_relaxation is deprecated"),
    ({"rigid_avbd_beta": 0.0}, "VBD options rigid_avbd_beta are deprecated as of Newton 1.6"),
    ({"rigid_contact_hard": False, "rigid_joint_angular_k_start": 10.0}, "rigid_contact_hard, rigid_joint_angular"),
    ({"rigid_avbd_linear_beta": 1.0, "rigid_avbd_angular_beta": 1.0}, "rigid_avbd_linear_beta, rigid_avbd_angular"),
    ({"rigid_contact_k_start": 1e2, "rigid_joint_linear_k_start": 1e2}, "rigid_contact_k_start, rigid_joint_linear"),
]


@pytest.mark.parametrize(("kwargs", "says"), DEPRECATED_KEYWORDS)
def test_deprecated_keywords_warn_as_newtons(cloth, kwargs, says):
    """Where Newton's SolverVBD emits a NewtonDeprecationWarning for a keyword, ours emits one with its
    wording (the patterns of Newton's own tests and messages), pointing at the caller's line."""
    with pytest.warns(newton.NewtonDeprecationWarning, match=says) as record:
        newton_vbd.SolverVBD(cloth, **kwargs)
    assert [w.filename for w in record if issubclass(w.category, DeprecationWarning)] == [__file__]


def test_current_keywords_do_not_warn(cloth):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        newton_vbd.SolverVBD(
            cloth, particle_enable_self_contact=True, particle_self_contact_margin=0.01, particle_self_contact_gap=0.005
        )


def _jointed_bodies(joint_is_hard: int):
    b = newton.ModelBuilder()
    newton_vbd.SolverVBD.register_custom_attributes(b)
    for _ in range(2):
        b.add_body(mass=1.0, inertia=wp.mat33(np.eye(3)))
    b.add_joint_fixed(parent=0, child=1, custom_attributes={"vbd:joint_is_hard": joint_is_hard})
    return b.finalize("cpu")


def test_authored_soft_joint_slot_and_joint_mode_setter_warn_as_newtons():
    """``model.vbd.joint_is_hard`` with a soft (0) slot warns, as in Newton (the all-hard default does not);
    ``set_joint_constraint_mode`` warns once per solver and checks the index; neither changes the step."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        newton_vbd.SolverVBD(_jointed_bodies(1))
    with pytest.warns(newton.NewtonDeprecationWarning, match=r"model\.vbd\.joint_is_hard .* deprecated"):
        newton_vbd.SolverVBD(_jointed_bodies(0))
    solver = newton_vbd.SolverVBD(_jointed_bodies(1))
    with pytest.warns(newton.NewtonDeprecationWarning, match="set_joint_constraint_mode .* is deprecated"):
        solver.set_joint_constraint_mode(2, hard=False)  # the bodies' free joints are 0 and 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        solver.set_joint_constraint_mode(0, hard=True)  # once per solver
        with pytest.raises(ValueError, match="joint_index=3 out of range"):
            solver.set_joint_constraint_mode(3, hard=True)


def test_field_set_twice_raises(cloth):
    with pytest.raises(ValueError, match=r"\['self_contact'\] are set both directly and through Newton"):
        newton_vbd.SolverVBD(cloth, self_contact=True, particle_enable_self_contact=False)


# ------------------------------------------------------------------ SolverBase level: an owned pipeline


def _cloth_on_ground():
    b = newton.ModelBuilder()
    b.add_ground_plane()
    b.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 0.06),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, -1.0),
        dim_x=4,
        dim_y=4,
        cell_x=0.1,
        cell_y=0.1,
        mass=0.1,
        tri_ke=1e3,
        tri_ka=1e3,
        tri_kd=0.0,
        particle_radius=0.05,
    )
    newton_vbd.color(b)
    return b.finalize("cpu")


def test_owned_collision_pipeline_matches_external_detection():
    """SolverVBD(collision_pipeline=...) and step(contacts=None): the same steps as collide() before step()."""
    model, dt = _cloth_on_ground(), 1.0 / 120.0
    results = []
    for owned in (False, True):
        pipeline = newton.CollisionPipeline(model)
        solver = newton_vbd.SolverVBD(model, iterations=4, **({"collision_pipeline": pipeline} if owned else {}))
        contacts = None if owned else pipeline.contacts()
        s0, s1 = model.state(), model.state()
        for _ in range(5):
            if not owned:
                pipeline.collide(s0, contacts)
            solver.step(s0, s1, None, contacts, dt)
            s0, s1 = s1, s0
        results.append(s0.particle_q.numpy())
    np.testing.assert_array_equal(results[0], results[1])
    assert results[1][:, 2].min() > 0.0  # the ground held it: detection ran


def test_newton_solver_methods(cloth):
    """rebuild_bvh (Newton's cloth_twist calls it every frame) and set_rigid_history_update."""
    state = cloth.state()
    newton_vbd.SolverVBD(cloth).rebuild_bvh(state)  # no self-contact: nothing to rebuild
    solver = newton_vbd.SolverVBD(cloth, self_contact=True, self_contact_radius=0.01, self_contact_margin=0.02)
    s0, s1 = state, cloth.state()
    solver.step(s0, s1, None, None, 1e-3)
    solver.rebuild_bvh(s1)
    solver.set_rigid_history_update(False)
    solver.step(s1, s0, None, None, 1e-3)
    assert np.isfinite(s0.particle_q.numpy()).all()


# ------------------------------------------------------------------ iterations=0


@pytest.mark.parametrize("extra", [{}, {"chebyshev_rho": 0.9, "track_convergence": True}])
def test_zero_iterations_is_prediction_and_velocity_update(cloth, extra):
    """x⁺ = x + h v + h² g for free particles (the initial guess), v⁺ = (x⁺ − x)/h; fixed ones stay."""
    solver = newton_vbd.SolverVBD(cloth, iterations=0, initialization="inertia_acceleration", **extra)
    s0, s1, h = cloth.state(), cloth.state(), 1.0 / 60.0
    v0 = np.tile(np.array([[0.3, -0.2, 0.1]], dtype=np.float32), (cloth.particle_count, 1))
    s0.particle_qd.assign(v0)
    solver.step(s0, s1, None, None, h)
    x0, x1, v1 = s0.particle_q.numpy(), s1.particle_q.numpy(), s1.particle_qd.numpy()
    free = cloth.particle_inv_mass.numpy() > 0.0
    g = cloth.gravity.numpy()[0]
    np.testing.assert_allclose(x1[free], x0[free] + h * v0[free] + h * h * g, atol=1e-6)
    np.testing.assert_allclose(v1, (x1 - x0) / h, atol=1e-4)
    np.testing.assert_array_equal(x1[~free], x0[~free])
    if extra:
        assert solver.convergence().shape == (1, 2)


# ------------------------------------------------------------------ Newton's examples, ours swapped in

# Example → (frames, its own arguments), with Newton's own --test checks (its test_final and the NaN checks).
# A few frames each on the CPU, Newton's harness's CPU settings where it has them (newton/tests/test_examples.py:
# cloth_hanging at 32 x 16 cells, softbody_hanging 2 frames); cloth_bending (14 particles) long enough to settle
# on the ground, as its test_final demands (ours settles by frame ~450, Newton's by ~350).
NEWTON_EXAMPLES = {
    "cloth_bending": (500, []),  # a solver-owned CollisionPipeline
    "cloth_hanging": (10, ["--width", "32", "--height", "16"]),  # self-contact, margin + gap
    "cloth_stiff_material_hanging": (10, []),
    "cloth_twist": (2, []),  # rebuild_bvh (every frame), buffer sizes (at construction)
    "softbody_hanging": (2, []),  # tets, particle_enable_tile_solve
    # Full-surface (edge/face) soft contacts and a PRISMATIC gripper on near-massless gantry links;
    # test_final checks the grid is still held at the end (all 360 frames); it holds with Newton's
    # membrane block only (energies/membrane_nh.py). Not its triangle twin: ours holds the triangle
    # lower than Newton's, near the example's threshold (0.317 m against 0.3, docs/newton.md).
    "vbd_gripper_soft_grid": (360, []),
}


@pytest.mark.parametrize("name", sorted(NEWTON_EXAMPLES))
def test_newton_example_runs_with_ours(name):
    frames, extra = NEWTON_EXAMPLES[name]
    run = newton_example.run_example(name, ["--viewer", "null", "--test", "--num-frames", str(frames), *extra])
    assert type(run.example.solver) is newton_vbd.SolverVBD and run.solvers() == ["newton_vbd.SolverVBD"]
    assert len(run.frame_seconds) == frames and math.isfinite(run.ms_per_frame())
    assert newton.solvers.SolverVBD is not newton_vbd.SolverVBD  # restored afterwards


DIFFSIM_EXAMPLES = {"diffsim_spring_cage": 60}
"""Newton's diffsim examples (SolverSemiImplicit) whose test_final passes with ours in its place, at the CPU
frame count of Newton's harness (two training iterations); the spring cage's test_final compares the
captured backward's rest-length gradient with its own central differences of the forward."""


@pytest.fixture
def example_backward(monkeypatch):
    """The example's own kernels (its loss) compiled with backward passes: the suite turns them off
    (compile_settings.py), and a diffsim example differentiates them. Every example runs as
    ``__main__``, whose Warp module an earlier example may have created already, with its options."""
    monkeypatch.setattr(wp.config, "enable_backward", True)
    before = wp.get_module_options("__main__").get("enable_backward", False)
    wp.set_module_options({"enable_backward": True}, module="__main__")
    yield
    wp.set_module_options({"enable_backward": before}, module="__main__")


@pytest.mark.parametrize("name", sorted(DIFFSIM_EXAMPLES))
def test_newton_diffsim_example_passes_with_ours(name, example_backward):
    args = ["--viewer", "null", "--test", "--num-frames", str(DIFFSIM_EXAMPLES[name])]
    run = newton_example.run_example(name, args, replaced="SolverSemiImplicit")
    assert run.solvers() == ["newton_vbd.SolverVBD"] and len(run.losses()) == 2
    assert newton.solvers.SolverSemiImplicit is not newton_vbd.SolverVBD  # restored afterwards


def test_newton_diffsim_drone_passes_with_ours(example_backward):
    """diffsim_drone (16 rigid quadrotor rollouts, no particles; forward and backward of 30 steps captured
    as one graph, replayed 20 times a frame): its test_final passes with ours (the losses fall, below 2)."""
    args = ["--viewer", "null", "--test", "--num-frames", "2"]
    run = newton_example.run_example("diffsim_drone", args, replaced="SolverSemiImplicit")
    assert run.solvers() == ["newton_vbd.SolverVBD"] and len(run.example.cost_history) == 2
    assert run.example.solver_rollouts.adjoint is not None  # the rigid adjoint differentiated the rollouts


BALL_GRADIENT_TOL = 5.0e-2  # diffsim_ball's own tolerance (test_final's assert_np_equal)


def test_newton_diffsim_ball_gradient_matches_its_differences(capsys, example_backward):
    """diffsim_ball (a particle bouncing off a wall and the ground, forward and backward captured as one
    graph): the captured backward through shape contacts gives its own central differences of the forward
    (check_grad). Its test_final then fails on the loss bound (< 10): implicit Euler keeps less of each
    penalty bounce than Newton's explicit step (its first loss 13.1 against Newton's 9.1)."""
    with pytest.raises(AssertionError):
        newton_example.run_example(
            "diffsim_ball", ["--viewer", "null", "--test", "--num-frames", "2"], replaced="SolverSemiImplicit"
        )
    out = capsys.readouterr().out
    grads = {kind: None for kind in ("numeric", "analytic")}
    for line in out.splitlines():
        for kind in grads:
            if line.startswith(f"{kind} grad:"):
                grads[kind] = np.array([float(v) for v in line.split("[", 1)[1].strip(" ]").split()])
    assert np.abs(grads["analytic"]).max() > 1.0
    np.testing.assert_allclose(grads["analytic"], grads["numeric"], rtol=0.0, atol=BALL_GRADIENT_TOL)


def test_newton_example_command(capsys):
    assert cli.main(["newton-example", "--list"]) == 0
    listed = capsys.readouterr().out.split()
    assert {"cloth_hanging", "softbody_hanging", "cloth_twist"} <= set(listed)
    assert "basic_pendulum" not in listed  # uses another solver
    assert cli.main(["newton-example", "cloth_bending", "--viewer", "null", "--test", "--num-frames", "2"]) == 0
    assert "cloth_bending [newton_vbd]: 2 frames" in capsys.readouterr().out
    assert cli.main(["newton-example", "no_such_example"]) == 2


def test_integrate_with_external_rigid_solver_moves_colliders_from_state_in_to_state_out():
    """Newton's one-way mode: another solver writes state_out.body_q; ours leaves the bodies alone and
    its particles meet the body's shapes as colliders moving state_in → state_out over each step."""
    b = newton.ModelBuilder()
    shape = newton.ModelBuilder.ShapeConfig(ke=1.0e4, kd=10.0, mu=0.5)
    plate = b.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, 0.0), wp.quat_identity()))
    b.add_shape_box(plate, hx=0.3, hy=0.3, hz=0.05, cfg=shape)
    scenes.add_soft_cube(b, (-0.05, -0.05, 0.06), 0.1, 2, density=500.0, k_mu=2e4, k_lambda=5e4, k_damp=0.0)
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd = 1.0e4, 10.0
    solver = newton_vbd.SolverVBD(model, iterations=10, integrate_with_external_rigid_solver=True)
    assert solver.config.external_rigid_bodies and solver.rigid is None
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    dt, lift = 1.0 / 120.0, 0.25  # [s], [m/s]: the external solver raises the plate at 0.25 m/s
    for step in range(60):
        pipeline.collide(s0, contacts)
        q = s0.body_q.numpy()
        q[plate, 2] += lift * dt  # "the other solver" integrates the body
        s1.body_q.assign(q)
        s1.body_qd.assign(np.array([[0.0, 0.0, lift, 0.0, 0.0, 0.0]], dtype=np.float32))
        solver.step(s0, s1, None, contacts, dt)
        assert np.array_equal(s1.body_q.numpy(), q)  # ours never writes the bodies
        s0, s1 = s1, s0
    plate_top = float(s0.body_q.numpy()[plate, 2]) + 0.05
    x = s0.particle_q.numpy()
    assert plate_top > 0.1  # it rose 0.125 m
    assert x[:, 2].min() > plate_top - 0.005  # the cube rides on it (within the contact radius)
    assert abs(float(s0.particle_qd.numpy()[:, 2].mean()) - lift) < 0.05 * lift


def test_docs_table_is_the_translation_table():
    """The keyword table of docs/newton.md is generated from the code (docs match the code)."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "newton.md").read_text()
    assert newton_compat.markdown_table().rstrip() in page


def test_newtons_vbd_attributes_are_declared_and_dahl_friction_is_read():
    """Builders and USD written for Newton's SolverVBD find its vbd:* attributes; authored Dahl
    friction is read (ROD joints only: tests/test_joints.py), a negative value raises."""
    b = newton.ModelBuilder()
    newton_vbd.SolverVBD.register_custom_attributes(b)
    newton_vbd.SolverVBD.register_custom_attributes(b)  # idempotent
    assert set(newton_compat.NEWTON_ATTRIBUTES) <= {
        k.split(":", 1)[1] for k in b.custom_attributes if k.startswith("vbd:")
    }
    body = b.add_link(mass=1.0, inertia=wp.mat33(np.eye(3, dtype=np.float32) * 0.01))
    b.add_articulation([b.add_joint_revolute(-1, body, axis=(0.0, 1.0, 0.0))])
    model = b.finalize("cpu")
    assert model.vbd.dahl_eps_max.shape == (1,)
    newton_vbd.SolverVBD(model)  # unauthored: fine
    model.vbd.dahl_eps_max.fill_(0.1)
    model.vbd.dahl_tau.fill_(0.05)
    assert not newton_vbd.SolverVBD(model).rigid.joints.dahl  # on a REVOLUTE joint: no rod friction
    model.vbd.dahl_tau.fill_(-1.0)
    with pytest.raises(ValueError, match=r"model.vbd.dahl_tau\[0\] = -1.0 .*finite and >= 0"):
        newton_vbd.SolverVBD(model)


def test_register_custom_attributes_while_swapped_in(monkeypatch):
    """With ours swapped in for newton.solvers.SolverVBD (newton-vbd newton-example), declaring Newton's
    attributes must reach Newton's class, not ours again (it recursed once)."""
    monkeypatch.setattr(newton.solvers, "SolverVBD", newton_vbd.SolverVBD)
    b = newton.ModelBuilder()
    newton.solvers.SolverVBD.register_custom_attributes(b)
    assert "vbd:joint_is_hard" in b.custom_attributes and "newton_vbd:iterations" in b.custom_attributes


def test_an_explicit_config_wins_over_newtons_scene_values():
    """Newton's authored scene value (newton:maxSolverIterations) stands in for an omitted keyword,
    but not against an explicit ``config=``, and a VBDConfig field given directly is no conflict."""
    builder = newton.ModelBuilder()
    newton_vbd.newton_compat.register_newton_attributes(builder)
    builder.add_particle((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 1.0)
    model = builder.finalize("cpu")
    values = model.vbd.max_solver_iterations.numpy()
    values[:] = 23
    model.vbd.max_solver_iterations.assign(values)
    assert newton_vbd.SolverVBD(model).config.iterations == 23
    assert newton_vbd.SolverVBD(model, iterations=5).config.iterations == 5
    assert newton_vbd.SolverVBD(model, newton_vbd.VBDConfig(iterations=7)).config.iterations == 7
