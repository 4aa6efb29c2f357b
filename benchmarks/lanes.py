"""Lanes or one thread per vertex, per color, measured on the card (issue 32, item 1).

    python benchmarks/lanes.py                       # cuda:0; rows into $OUT/lanes.json and lanes.md
    python benchmarks/lanes.py --device cpu --small  # CPU smoke test of the whole script

For each scene kind (soft tet cube on the ground, hanging cloth with springs, hanging cloth with the
neo-Hookean membrane and dihedral bending) at sizes whose colors hold from ~100 to ~300k vertices,
every color's block solve is timed alone: ``ParticleSystem._solve_color`` launched ``REPEAT`` times in
one CUDA graph, replayed until a batch lasts ``--min-time``, best of three, for one thread per vertex
and 4, 8, 16, 32 lanes per vertex (``lane_vertices_per_sm`` lifted so every color takes the lanes asked for).
A row is one color: its vertex count, the mean number of element corners per vertex (the work one
vertex's solve has), and µs per launch of each variant. The crossover (the color size above which one
thread per vertex wins) is what ``VBDConfig`` then chooses by; see ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import newton
import numpy as np
import warp as wp
from gpu_speed import ALWAYS_LANES, build, cloth_scene, cube_scene  # the speed table's scenes (run in benchmarks/)

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.apps.files import write_atomic
from newton_vbd.energies import KINDS

ITERATIONS = 10
REPEAT = 20  # launches of one color per captured graph
VARIANTS = {"serial": dict(block_lanes=0)} | {
    f"lanes{n}": dict(block_lanes=n, lane_vertices_per_sm=ALWAYS_LANES) for n in (4, 8, 16, 32)
}


CASES = [  # (kind, scene factory, copies)
    ("tets", lambda: cube_scene(7), 1),
    ("tets", lambda: cube_scene(12), 1),
    ("tets", lambda: cube_scene(21), 1),
    ("tets", lambda: cube_scene(21), 4),
    ("tets", lambda: cube_scene(21), 10),
    ("tets", lambda: cube_scene(21), 30),
    ("springs", lambda: cloth_scene(2), 1),
    ("springs", lambda: cloth_scene(6), 1),
    ("springs", lambda: cloth_scene(9), 4),
    ("springs", lambda: cloth_scene(9), 10),
    ("springs", lambda: cloth_scene(9), 30),
    ("membrane", lambda: scenes.hanging_cloth(4), 1),
    ("membrane", lambda: scenes.hanging_cloth(11), 1),
    ("membrane", lambda: scenes.hanging_cloth(23), 1),
    ("membrane", lambda: scenes.hanging_cloth(23), 4),
    ("membrane", lambda: scenes.hanging_cloth(23), 10),
]
SMALL_CASES = [("tets", lambda: cube_scene(3), 1), ("membrane", lambda: scenes.hanging_cloth(1), 2)]


def corners_per_vertex(solver) -> np.ndarray:
    """Element corners incident to each vertex, over the kinds the model has."""
    particles, count = solver.particles, np.zeros(solver.model.particle_count, dtype=np.int64)
    for kind in KINDS:
        adj = getattr(particles.elements, f"{kind.name}_adj", None)
        if adj is not None and adj.offsets is not None and adj.offsets.shape[0] == count.shape[0] + 1:
            count += np.diff(adj.offsets.numpy())
    return count


def time_colors(model, scene: scenes.Scene, variant: dict, min_time: float, device) -> tuple[list[float], list[int]]:
    """µs per launch of each color's block solve, and the lanes each color took."""
    solver = newton_vbd.SolverVBD(model, iterations=ITERATIONS, **variant)
    pipeline = newton.CollisionPipeline(model) if model.shape_count else None
    contacts = pipeline.contacts() if pipeline else None
    s0, s1, control = model.state(), model.state(), model.control()
    if pipeline:
        pipeline.collide(s0, contacts)
    solver.step(s0, s1, control, contacts, scene.dt)  # compiles; leaves a valid target and iterate
    particles = solver.particles
    out = []
    for color in range(len(particles.color_groups)):
        with wp.ScopedCapture(device=device) as capture:
            for _ in range(REPEAT):
                particles._solve_color(color, s0, s1, scene.dt)
        graph = capture.graph

        def batch(count: int) -> float:
            wp.synchronize_device(device)
            start = time.perf_counter()
            for _ in range(count):
                wp.capture_launch(graph)
            wp.synchronize_device(device)
            return time.perf_counter() - start

        batch(1)
        count = 1
        while (elapsed := batch(count)) < min_time and count < 1 << 16:
            count *= 2
        best = min([elapsed] + [batch(count) for _ in range(2)])
        out.append(1e6 * best / (count * REPEAT))
    return out, list(particles.color_lanes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=os.environ.get("OUT") or os.path.join(os.path.dirname(__file__), "out"))
    parser.add_argument("--min-time", type=float, default=0.05, help="seconds per timing batch")
    parser.add_argument("--budget-s", type=float, default=420.0, help="no new scene starts after this")
    parser.add_argument("--small", action="store_true", help="tiny scenes (CPU smoke test)")
    args = parser.parse_args()
    wp.init()
    device = wp.get_device(args.device)
    if not device.is_cuda and not args.small:
        raise SystemExit("lanes.py times CUDA kernels; on the CPU run it with --small (a smoke test)")
    os.makedirs(args.out, exist_ok=True)
    meta = {
        "device": device.name,
        "sm_count": getattr(device, "sm_count", None),
        "host": platform.node(),
        "warp": wp.__version__,
        "newton": newton.__version__,
        "repeat": REPEAT,
    }
    rows, start = [], time.perf_counter()

    def flush() -> None:
        write_atomic(os.path.join(args.out, "lanes.json"), json.dumps({"meta": meta, "rows": rows}, indent=1))
        lines = [
            f"# lanes per color on {meta['device']} ({meta['sm_count']} SMs), µs per block-solve launch",
            "",
            "| kind | scene | vertices | color | color size | corners/vertex | " + " | ".join(VARIANTS) + " | best |",
            "|---" * (7 + len(VARIANTS)) + "|",
        ]
        for r in rows:
            times = " | ".join(f"{r[v]:.2f}" for v in VARIANTS)
            best = min(VARIANTS, key=lambda v: r[v])
            lines.append(
                f"| {r['kind']} | {r['scene']} | {r['vertices']:,} | {r['color']} | {r['color_size']:,} "
                f"| {r['corners_per_vertex']:.1f} | {times} | {best} |"
            )
        write_atomic(os.path.join(args.out, "lanes.md"), "\n".join(lines) + "\n")

    with wp.ScopedDevice(device):
        for kind, factory, copies in SMALL_CASES if args.small else CASES:
            if time.perf_counter() - start > args.budget_s:
                print("budget spent: stopping before", kind, flush=True)
                break
            scene, model, _ = build(factory, copies, device)
            name = f"{scene.name}x{copies}"
            per_variant = {}
            for label, variant in VARIANTS.items():
                per_variant[label], _ = time_colors(model, scene, variant, args.min_time, device)
            solver = newton_vbd.SolverVBD(model, iterations=ITERATIONS)
            corners = corners_per_vertex(solver)
            for color, group in enumerate(solver.particles.color_groups):
                vertices = group.numpy()
                row = {
                    "kind": kind,
                    "scene": name,
                    "vertices": model.particle_count,
                    "color": color,
                    "color_size": int(vertices.shape[0]),
                    "corners_per_vertex": float(corners[vertices].mean()) if vertices.size else 0.0,
                    "default_lanes": solver.particles.color_lanes[color],
                }
                row |= {label: per_variant[label][color] for label in VARIANTS}
                rows.append(row)
                print(json.dumps(row), flush=True)
            flush()
    meta["complete"] = True
    flush()
    print("done", flush=True)


if __name__ == "__main__":
    main()
