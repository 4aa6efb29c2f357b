"""The lane-parallel block solve (GPU path for small colors) computes what the serial kernel computes.

On the CPU a tiled launch has one lane per block, so the lane kernel's own logic (the tile sums,
the free check, the Newton step) is compared bitwise with the serial kernel on whole
trajectories; the split of a vertex's elements and contacts over lanes is checked separately by
summing the shares of every lane, launched here as ordinary threads.
"""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.particle_solve import (
    _lane_gathered_force_hessian,
    make_lane_contact_force_hessian,
    make_lane_force_hessian,
    record_layouts,
    scene_kinds,
)
from newton_vbd.types import ContactData, Elements

LANES = 8  # shares of a vertex's element list; more lanes than most vertices have elements per kind
SHARE_RTOL = 1.0e-5  # float32 sums of ~20 terms in another order: a few ulps of the largest term


def _cube_on_ground(self_contact: bool):
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    b.add_ground_plane(cfg=cfg)
    scenes.add_soft_cube(
        b,
        (0.0, 0.0, 0.004),
        3 * 0.05,
        3,
        density=1000.0,
        k_mu=1.0e5,
        k_lambda=1.0e5,
        k_damp=1.0e-2,
        vel=(0.0, 0.0, -0.5),
    )
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 10.0, 0.5
    return model, dict(self_contact=self_contact)


def _run(model, steps, dt, lanes, **config):
    """``steps`` steps with every color on the lane kernel (``lanes``) or on the serial one (None)."""
    solver = newton_vbd.SolverVBD(model, iterations=6, **config)
    if lanes is not None:
        solver.particles.color_lanes = [lanes] * len(solver.particles.color_groups)
        solver.particles._sweep_vertices = None  # a launch per color, as on a card (not the CPU's one launch)
    pipeline = newton.CollisionPipeline(model) if model.shape_count else None
    contacts = pipeline.contacts() if pipeline else None
    s0, s1 = model.state(), model.state()
    launched, launch_tiled = [], wp.launch_tiled

    def recorded(kernel, *args, **kwargs):
        launched.append(kernel)
        return launch_tiled(kernel, *args, **kwargs)

    wp.launch_tiled = recorded
    try:
        for _ in range(steps):
            if pipeline:
                pipeline.collide(s0, contacts)
            solver.step(s0, s1, None, contacts, dt)
            s0, s1 = s1, s0
    finally:
        wp.launch_tiled = launch_tiled
    lane_launches = sum(kernel is solver.particles.lane_block_solve for kernel in launched)
    assert lane_launches == (0 if lanes is None else steps * 6 * len(solver.particles.color_groups))
    return solver, s0


CASES = {
    "tets": lambda: (scenes.beam(1).finalize("cpu"), {}),
    "cloth_springs": lambda: (scenes.hanging_cloth(spring_stiffness=1.0e3).finalize("cpu"), {}),
    "cube_on_ground": lambda: _cube_on_ground(False),
    "cube_self_contact": lambda: _cube_on_ground(True),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_lane_kernel_matches_serial_kernel_bitwise_on_cpu(case):
    model, config = CASES[case]()
    _, serial = _run(model, 4, 1.0 / 240.0, None, **config)
    _, lanes = _run(model, 4, 1.0 / 240.0, 16, **config)
    assert np.isfinite(serial.particle_q.numpy()).all()
    assert serial.particle_q.numpy().tobytes() == lanes.particle_q.numpy().tobytes()
    assert serial.particle_qd.numpy().tobytes() == lanes.particle_qd.numpy().tobytes()


def _share_kernel(flags, contact_flags, gather=False):
    if gather:  # VBDConfig.lane_gather's walk
        records = record_layouts(flags, "arrays", "arrays", True)
        lane_force_hessian = _lane_gathered_force_hessian(scene_kinds(flags, records))
    else:
        lane_force_hessian = make_lane_force_hessian(flags)
    lane_contact_force_hessian = make_lane_contact_force_hessian(contact_flags)

    def shares(
        elements: Elements,
        contacts: ContactData,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        lanes: int,
        f_out: wp.array2d[wp.vec3],
        h_out: wp.array2d[wp.mat33],
    ):
        i, lane = wp.tid()
        f, h = lane_force_hessian(i, lane, lanes, x, x_prev, elements, dt)
        f_c, h_c = lane_contact_force_hessian(i, lane, lanes, x, x_prev, contacts, dt)
        f_out[i, lane] = f + f_c
        h_out[i, lane] = h + h_c

    return wp.kernel(shares, module="unique")


def _mixed_scene():
    from mixed_scene import cube_and_cloth, finalize

    b = cube_and_cloth(density=1000.0, k_mu=1.0e5, k_lambda=1.0e5, k_damp=1.0e-2, vel=(0.0, 0.0, -0.5))
    return finalize(b), {}


@pytest.mark.parametrize("case", sorted(CASES))
def test_lane_shares_sum_to_the_whole(case):
    """Every incident element and contact lands in exactly one lane's share."""
    _check_shares(*CASES[case](), gather=False, lane_counts=(1, LANES))


@pytest.mark.parametrize("membrane", ["neo_hookean", "stvk"])
def test_gathered_lane_shares_sum_to_the_whole(membrane):
    """``VBDConfig.lane_gather``'s walk (every kind's first element of a lane gathered before any
    arithmetic, an absent one selected away) on a scene of every gathered kind (springs, Neo-Hookean
    triangles, bending, tets) and contacts: with 1 lane (each kind's first element, then the rest), 8
    (bending's ~12 a vertex take a second round) and 64 (most lanes have no element: their shares must
    be zero) the shares sum to the one-lane walk of the default kernel. With the StVK membrane the
    triangles have no gather and are walked one by one between the gathered kinds."""
    model, config = _mixed_scene()
    _check_shares(model, config | {"membrane": membrane}, gather=True, lane_counts=(1, LANES, 64))


def _check_shares(model, config, gather, lane_counts):
    solver, state = _run(model, 3, 1.0 / 240.0, None, **config)
    p = solver.particles
    n = model.particle_count
    reference = _share_kernel(p.flags, p.contact_flags)
    kernel = _share_kernel(p.flags, p.contact_flags, gather)
    x = wp.array(state.particle_q.numpy() + 1.0e-3 * np.random.default_rng(0).standard_normal((n, 3)), dtype=wp.vec3)
    outputs = {}
    for lanes in (0,) + lane_counts:  # 0: the default walk with one lane, the reference
        count = max(lanes, 1)
        f = wp.full((n, count), wp.vec3(np.nan), dtype=wp.vec3)  # an unwritten share fails
        h = wp.full((n, count), wp.mat33(np.nan), dtype=wp.mat33)
        wp.launch(
            reference if lanes == 0 else kernel,
            dim=(n, count),
            inputs=[p.elements, p.contacts.data, x, state.particle_q, 1.0 / 240.0, count],
            outputs=[f, h],
        )
        outputs[lanes] = (f.numpy().astype(np.float64), h.numpy().astype(np.float64))
    f1, h1 = outputs[0][0][:, 0], outputs[0][1][:, 0]
    assert np.abs(f1).max() > 0.0 and np.abs(h1).max() > 0.0
    for lanes in lane_counts:
        f_sum, h_sum = outputs[lanes][0].sum(axis=1), outputs[lanes][1].sum(axis=1)
        # Rounding is relative to the largest term that enters a sum, bounded by the sum of |shares|.
        f_scale = np.abs(outputs[lanes][0]).sum(axis=1).max() + 1e-30
        h_scale = np.abs(outputs[lanes][1]).sum(axis=1).max() + 1e-30
        assert np.abs(f_sum - f1).max() <= SHARE_RTOL * f_scale, lanes
        assert np.abs(h_sum - h1).max() <= SHARE_RTOL * h_scale, lanes
    data = p.contacts.data
    if p.contact_flags.shapes:
        assert data.shapes.count.numpy().sum() > 0, "the case must exercise shape contacts"
    if p.contact_flags.self_contact:
        assert data.surface.vt_count.numpy().sum() + data.surface.ee_count.numpy().sum() > 0, "and self-contacts"


def test_gathered_lane_kernel_matches_serial_kernel_on_cpu():
    """The ``lane_gather`` kernel (its walk, the one tile sum of 12 numbers unpacked, the Newton step) on
    every color of the mixed scene, one lane a block on the CPU: the serial kernel's trajectory to
    float32 rounding (the same terms in another order; not bitwise by design). Bounds: ~16 float32 ulps
    of the scene's 0.5 m in position, and that ulp over dt (1.4e-5 m/s) times 7 in velocity; measured
    4.5e-13 m and 1.5e-8 m/s."""
    model, config = _mixed_scene()
    _, serial = _run(model, 4, 1.0 / 240.0, None, **config)
    _, lanes = _run(model, 4, 1.0 / 240.0, 16, lane_gather=True, **config)
    q_serial, q_lanes = serial.particle_q.numpy(), lanes.particle_q.numpy()
    moved = np.abs(q_serial - model.particle_q.numpy()).max()
    assert np.isfinite(q_lanes).all() and moved > 1.0e-3
    assert np.abs(q_lanes - q_serial).max() <= 1.0e-6
    assert np.abs(lanes.particle_qd.numpy() - serial.particle_qd.numpy()).max() <= 1.0e-4


def test_lane_crossover_is_the_first_kind_the_scene_has():
    """The lane rule's crossover (vertices per SM) by element kind, first match in the table's order,
    else its last entry; a malformed table is refused naming the field."""
    from newton_vbd.particles import lane_crossover
    from newton_vbd.types import ElementFlags

    config = newton_vbd.VBDConfig(lane_vertices_per_sm=(("tets", 3), ("springs", 2), ("triangles", 1)))
    flags = dict(springs=False, triangles=False, bending=False, tets=False, membrane="")
    assert lane_crossover(ElementFlags(**(flags | {"tets": True, "triangles": True})), config) == 3
    assert lane_crossover(ElementFlags(**(flags | {"springs": True, "triangles": True})), config) == 2
    assert lane_crossover(ElementFlags(**(flags | {"triangles": True, "bending": True})), config) == 1
    assert lane_crossover(ElementFlags(**(flags | {"bending": True})), config) == 1  # none listed: the last
    for bad in ((), (("tet", 3),), (("tets", -1),), (("tets", 1.5),), ("tets", 3)):
        with pytest.raises(ValueError, match="lane_vertices_per_sm"):
            newton_vbd.VBDConfig(lane_vertices_per_sm=bad)
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="VBDConfig.lane_gather"):
            newton_vbd.VBDConfig(lane_gather=bad)
