"""USD scenes: every shipped scene imports through Newton's add_usd and runs; authored settings reach the solver."""

import shutil

import newton
import numpy as np
import pytest
import warp as wp
from pxr import Sdf, Usd

import newton_vbd
from newton_vbd import usd
from newton_vbd.apps import run

SCENES = run.shipped_scenes()
FRAMES = 3  # a few frames: the point is import + finite stepping, not the motion
MAX_SUBSTEPS = 2  # keeps the contact scenes cheap on CPU


def _author(path, **values) -> None:
    """Set ``newton_vbd:<name>`` attributes on the PhysicsScene prim of the scene file at ``path``."""
    stage = Usd.Stage.Open(str(path))
    scene = next(p for p in stage.Traverse() if p.GetTypeName() == "PhysicsScene")
    for name, value in values.items():
        kind = {bool: Sdf.ValueTypeNames.Bool, int: Sdf.ValueTypeNames.Int, float: Sdf.ValueTypeNames.Double}.get(
            type(value), Sdf.ValueTypeNames.Token
        )
        scene.CreateAttribute(f"newton_vbd:{name}", kind, custom=True).Set(value)
    stage.GetRootLayer().Save()


def test_the_shipped_scenes_are_there():
    expected = {
        "beam",
        "heavy_chain",
        "stretch_release",
        "soft_cube",
        "cloth_drape",
        "mass_ratio",
        "rigid_pile",
        "bunny_drop",
    }
    assert expected <= set(SCENES)
    assert run.DEFAULT_SCENE in SCENES
    for path in SCENES.values():
        assert path.suffix == ".usda" and path.stat().st_size < 100_000, f"{path.name} should be small text USD"
        info = run.scene_info(path)
        assert info.doc, f"{path.name} has no doc string"
        assert info.requires in ("", "contacts", "rigid_bodies")


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scene_imports_and_runs(name):
    path = SCENES[name]
    scene = run.load_scene(path, newton_vbd.SolverVBD, device="cpu")
    model = scene.model
    assert model.particle_count + model.body_count > 0
    solver = newton_vbd.SolverVBD(model)
    assert solver.config == usd.config_from_model(model)
    state_0, state_1, control = model.state(), model.state(), model.control()
    pipeline = newton.CollisionPipeline(model) if model.shape_count else None
    contacts = pipeline.contacts() if pipeline else None
    substeps = min(scene.settings.substeps, MAX_SUBSTEPS)
    dt = 1.0 / (scene.fps * scene.settings.substeps)
    for _ in range(FRAMES * substeps):
        state_0.clear_forces()
        if pipeline:
            pipeline.collide(state_0, contacts)
        solver.step(state_0, state_1, control, contacts, dt)
        state_0, state_1 = state_1, state_0
    if model.particle_count:
        q = state_0.particle_q.numpy()
        assert np.isfinite(q).all()
        assert not np.allclose(q, model.particle_q.numpy()), f"{name}: nothing moved"
    if model.body_count:
        assert np.isfinite(state_0.body_q.numpy()).all()


def test_plain_newton_pipeline_lands_settings_on_the_model():
    builder = newton.ModelBuilder()
    newton_vbd.SolverVBD.register_custom_attributes(builder)
    builder.add_usd(str(SCENES["beam"]))
    model = builder.finalize(device="cpu")
    assert int(model.newton_vbd.iterations.numpy()[0]) == 20
    assert newton_vbd.SolverVBD(model).config.iterations == 20
    # Without newton_vbd.usd.add_usd, the authored fixed points are not applied (documented).
    assert np.count_nonzero(model.particle_mass.numpy() == 0.0) == 0


def test_authored_settings_reach_the_solver(tmp_path):
    path = tmp_path / "beam.usda"
    shutil.copy(SCENES["beam"], path)
    _author(path, iterations=7, chebyshev_rho=0.85, initialization="inertia", line_search=True, substeps=3, frames=11)
    scene = run.load_scene(path, newton_vbd.SolverVBD, device="cpu")
    solver = newton_vbd.SolverVBD(scene.model)
    assert solver.config.iterations == 7
    assert solver.config.chebyshev_rho == 0.85
    assert solver.config.initialization == "inertia"
    assert solver.config.line_search is True
    assert (scene.settings.substeps, scene.settings.frames) == (3, 11)
    # Explicit constructor arguments win over the scene.
    assert newton_vbd.SolverVBD(scene.model, iterations=2).config.iterations == 2
    assert newton_vbd.SolverVBD(scene.model, iterations=2).config.chebyshev_rho == 0.85
    assert newton_vbd.SolverVBD(scene.model, config=newton_vbd.VBDConfig()).config == newton_vbd.VBDConfig()


def test_chebyshev_zero_means_off(tmp_path):
    path = tmp_path / "beam.usda"
    shutil.copy(SCENES["beam"], path)
    _author(path, chebyshev_rho=0.0)
    model = run.load_scene(path, newton_vbd.SolverVBD, device="cpu").model
    assert usd.authored_settings(model)["chebyshev_rho"] is None
    assert newton_vbd.SolverVBD(model).config.chebyshev_rho is None


def test_invalid_authored_setting_names_the_attribute(tmp_path):
    path = tmp_path / "beam.usda"
    shutil.copy(SCENES["beam"], path)
    _author(path, iterations=-1)  # 0 is valid (prediction + velocity update)
    model = run.load_scene(path, newton_vbd.SolverVBD, device="cpu").model
    with pytest.raises(ValueError, match="newton_vbd:iterations"):
        newton_vbd.SolverVBD(model)


def test_model_settings_are_applied(tmp_path):
    scene = run.load_scene(SCENES["mass_ratio"], newton_vbd.SolverVBD, device="cpu")
    assert scene.settings.particle_radius == pytest.approx(0.005)
    assert scene.model.soft_contact_ke == pytest.approx(1.0e6)
    np.testing.assert_allclose(scene.model.particle_radius.numpy(), 0.005)
    assert newton_vbd.SolverVBD(scene.model).config.self_contact is True


def test_fixed_points_and_rest_shape():
    beam = run.load_scene(SCENES["beam"], newton_vbd.SolverVBD, device="cpu").model
    q, mass = beam.particle_q.numpy(), beam.particle_mass.numpy()
    fixed = mass == 0.0
    assert fixed.any() and np.allclose(q[fixed, 0], 0.0) and not np.isclose(q[~fixed, 0], 0.0).any()
    flags = beam.particle_flags.numpy()
    assert not (flags[fixed] & int(newton.ParticleFlags.ACTIVE)).any()

    # stretch_release: authored 1.5× stretched, rest shape from physics:restShapePoints.
    block = run.load_scene(SCENES["stretch_release"], newton_vbd.SolverVBD, device="cpu").model
    q = block.particle_q.numpy()
    assert np.ptp(q[:, 0]) == pytest.approx(0.6, rel=1e-5)
    poses = block.tet_poses.numpy()
    tets = block.tet_indices.numpy()
    rest_edges = np.linalg.inv(poses)  # columns: rest edge vectors x1-x0, x2-x0, x3-x0
    live_edges = np.stack([q[tets[:, k]] - q[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    assert np.abs(live_edges[:, 0, :]).sum() > 1.4 * np.abs(rest_edges[:, 0, :]).sum()


def test_fixed_points_out_of_range(tmp_path):
    path = tmp_path / "beam.usda"
    shutil.copy(SCENES["beam"], path)
    stage = Usd.Stage.Open(str(path))
    stage.GetPrimAtPath("/World/Beam/sim").GetAttribute(usd.FIXED_POINTS_ATTRIBUTE).Set([0, 10_000])
    stage.GetRootLayer().Save()
    with pytest.raises(ValueError, match="fixedPoints index 10000"):
        usd.add_usd(newton.ModelBuilder(), path)


def test_register_is_idempotent_and_namespaced():
    builder = newton.ModelBuilder()
    newton_vbd.SolverVBD.register_custom_attributes(builder)
    newton_vbd.SolverVBD.register_custom_attributes(builder)
    newton.solvers.SolverVBD.register_custom_attributes(builder)  # Newton's own "vbd" namespace
    keys = [k for k in builder.custom_attributes if k.startswith(f"{usd.NAMESPACE}:")]
    assert f"{usd.NAMESPACE}:iterations" in keys and f"{usd.NAMESPACE}:substeps" in keys
    model = builder.finalize(device="cpu")
    assert usd.authored_settings(model) == {}
    assert usd.scene_settings(model) == usd.SceneSettings()
    assert wp.types.is_array(model.newton_vbd.iterations)
