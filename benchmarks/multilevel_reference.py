"""The float64 steps of issue 30's scenes, cached on disk: the bar (``scenes.stretched_beam(3 n, 10,
side=1)``), the tetrahedralized bunny dropped on the ground and the cloth family
(``scenes.stretched_cloth(cells)``).

    python benchmarks/multilevel_reference.py 24     # solve and cache n = 24 (60,625 vertices)
    python benchmarks/multilevel_reference.py cloth256   # the 256×256 cloth (66,049 vertices)
    python benchmarks/multilevel_reference.py cloth128:0.05   # the 128×128 cloth with a 5 cm bump

:func:`bar_reference` is what ``benchmarks/multilevel.py`` reads: the minimizer x* of the step
(``reference.solve``, projected Newton to ‖∇G‖ ≤ 1e-10 ‖∇G(y)‖), kept in
``~/.cache/newton_vbd/multilevel`` by n, since it costs 0.2 s / 1 s / 28 s at n = 3 / 6 / 12 on
this CPU and minutes at n = 24.
"""

from __future__ import annotations

import os
import sys
import time

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes

CACHE = os.path.join(os.path.expanduser("~"), ".cache", "newton_vbd", "multilevel")


def bar(n: int, stiffer: float = 1.0) -> scenes.Scene:
    """Issue 30's bar: 4n × n × n cells of 4 × 1 × 1 m, μ 1e6 / λ 1e7 Pa (times ``stiffer``), x = 0
    end fixed, 30 % stretch."""
    return scenes.stretched_beam(n, 10.0 * stiffer, side=1.0)


BUNNY_CONTACT = (1.0e6, 0.0, 0.5)
"""Ground contact of the bunny: stiffness [N/m] per particle, damping, friction."""
BUNNY_SPEED = 2.0
"""[m/s] downward at the step's start, the lowest vertices touching the ground."""


def bunny(edge_length_fac: float) -> scenes.Scene:
    """Issue 30 item 6: Newton's ``bunny.usd`` tetrahedralized by fTetWild (pytetwild) at
    ``edge_length_fac`` (0.036: ~10k tets, 0.0167: ~100k), 0.8 m tall, the bar's material (μ 1e6 /
    λ 1e7 Pa, 1000 kg/m³), its lowest vertices touching the ground (k 1e6 N/m, μ 0.5) and falling
    at 2 m/s: one 33 ms step into the ground, with gravity."""
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from usd_scenes.generate_scenes import bunny_mesh

    points, tets = bunny_mesh(edge_length_fac)
    builder = newton.ModelBuilder()
    cfg = builder.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = BUNNY_CONTACT
    builder.add_ground_plane(cfg=cfg)
    radius = 0.005
    points = points - np.array([0.0, 0.0, points[:, 2].min() - radius])
    builder.add_soft_mesh(
        pos=wp.vec3(0.0, 0.0, 0.0),
        rot=wp.quat_identity(),
        scale=1.0,
        vel=wp.vec3(0.0, 0.0, -BUNNY_SPEED),
        vertices=[wp.vec3(*p) for p in points],
        indices=tets.reshape(-1).tolist(),
        density=1000.0,
        k_mu=1.0e6,
        k_lambda=1.0e7,
        k_damp=0.0,
        particle_radius=radius,
    )
    return scenes.Scene(
        f"bunny_{tets.shape[0]}",
        builder,
        dt=1.0 / 30.0,
        iterations=10,
        soft_contact=BUNNY_CONTACT,
        description=f"bunny of {tets.shape[0]:,} tets dropped into the ground at {BUNNY_SPEED} m/s",
    )


def cloth(cells: int, bump: float = 0.0) -> scenes.Scene:
    """Issue 30's cloth family: ``cells`` × ``cells`` (64, 128, 256), 10 % in-plane stretch, one edge
    fixed; ``bump`` [m] lifts it out of its plane too (``scenes.stretched_cloth``)."""
    return scenes.stretched_cloth(cells, bump=bump)


def bar_reference(n: int, model, start, dt: float, stiffer: float = 1.0, contacts=None, name: str = ""):
    """(problem, x*) of one step of the bar at ``n`` from ``start`` (cached by n), or of the scene
    ``name`` with its step-start ``contacts`` (:class:`reference.ShapeContacts`)."""
    problem = reference.StepProblem.from_model(model, start, dt, contacts=contacts)
    path = os.path.join(
        CACHE, name + ".npz" if name else f"bar_n{n}" + ("" if stiffer == 1.0 else f"_x{stiffer:g}") + ".npz"
    )
    x0 = start.particle_q.numpy().astype(np.float64)
    if os.path.exists(path):
        data = np.load(path)
        if data["x0"].shape == x0.shape and np.array_equal(data["x0"], x0):
            return problem, data["x"]
    begin = time.perf_counter()
    result = reference.solve(problem)
    print(f"reference n={n}: {result.iterations} Newton iterations, {time.perf_counter() - begin:.1f} s", flush=True)
    os.makedirs(CACHE, exist_ok=True)
    np.savez(path, x=result.x, x0=x0)
    return problem, result.x


if __name__ == "__main__":
    wp.config.quiet = True
    for arg in sys.argv[1:]:
        is_cloth = arg.startswith("cloth")
        cells, _, bump = arg[5:].partition(":")
        scene = cloth(int(cells), float(bump or 0.0)) if is_cloth else bar(int(arg))
        newton_vbd.color(scene.builder)
        model = scene.finalize("cpu")
        n = 0 if is_cloth else int(arg)
        bar_reference(n, model, scene.initial_state(model), scene.dt, name=scene.name if is_cloth else "")
