"""Memory per vertex (issue 32): ours against Newton's SolverVBD, by purpose, on the scenes of gpu_speed.py.

    python benchmarks/memory.py                     # CPU: allocation sizes, exact without a GPU
    python benchmarks/memory.py --device cuda:0     # the same on a GPU (the mempool's growth)
    python benchmarks/memory.py --quick             # the smallest size of each scene only

For each scene (gpu_speed.py's builders: a soft tet cube on the ground with contacts, the hanging
spring cloth, batched worlds of the 343-vertex cube on the ground, and the membrane cloth of the split
part, ours with ``block_split`` off and on: ``"always"``, which on CUDA splits gpu_speed's
``membrane_68k`` as the default ``"auto"`` does; the tet cube and the spring cloth also with their
packed element records, ``VBDConfig.tet_layout`` / ``spring_layout="packed"``) and size, both solvers,
10 iterations, bytes per vertex:

* by purpose: the arrays each solver holds (``newton_vbd.apps.memory.solver_arrays``: reachable
  from the solver object, owning their memory, not the model's), grouped by
  ``newton_vbd.apps.memory.PURPOSES``;
* ``solver-held``: their sum;
* ``gpu_speed measure``: the live allocation growth over the solver's construction, a
  ``CollisionPipeline`` with its ``Contacts`` (contact scenes), two states and two steps, which is
  what ``gpu_speed.py`` reports as memory; the pipeline and states (``shared``: the measure less
  the solver-held, the same for both solvers) are in it;
* ``model: Newton's adjacency``: what ``ModelBuilder.finalize`` builds on the model for Newton's
  solver (``soft_mesh_adjacency_device``); neither measure counts it, though only Newton's reads it.

Writes ``memory.json`` and ``memory.md`` into ``--out`` (``$OUT`` or ``benchmarks/out``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gpu_speed import CUBE_DT, ITERATIONS, build, cloth_scene, cube_scene  # noqa: E402

import newton_vbd  # noqa: E402
from newton_vbd.apps import memory, scenes  # noqa: E402
from newton_vbd.apps.files import write_atomic  # noqa: E402

SOLVERS = ("ours", "newton")
CLASSES = {"ours": "newton_vbd", "newton": "newton.vbd"}
UNSPLIT, SPLIT = {"block_split": False}, {"block_split": "always"}  # "always": the split on the CPU too
SCENES = [  # (kind, label, factory, copies, collide[, ours' VBDConfig overrides])
    ("tets+ground", "cube_7", lambda: cube_scene(7), 1, True),  # 512 vertices
    ("tets+ground", "cube_16", lambda: cube_scene(16), 1, True),  # 4,913
    ("tets+ground", "cube_21", lambda: cube_scene(21), 1, True),  # 10,648
    # VBDConfig.tet_layout="packed" (issue 32 item 4): one 64-byte record per tet on top of the arrays
    ("tets+ground", "cube_7, packed", lambda: cube_scene(7), 1, True, {"tet_layout": "packed"}),
    ("tets+ground", "cube_21, packed", lambda: cube_scene(21), 1, True, {"tet_layout": "packed"}),
    ("cloth, springs", "cloth_2", lambda: cloth_scene(2), 1, False),  # 561
    ("cloth, springs", "cloth_6", lambda: cloth_scene(6), 1, False),  # 4,753
    ("cloth, springs", "cloth_9", lambda: cloth_scene(9), 1, False),  # 10,585
    ("cloth, springs", "cloth_9, packed", lambda: cloth_scene(9), 1, False, {"spring_layout": "packed"}),
    ("batched worlds", "cube_6 × 16 worlds", lambda: cube_scene(6), 16, True),  # 5,488
    ("batched worlds", "cube_6 × 256 worlds", lambda: cube_scene(6), 256, True),  # 87,808
    # gpu_speed's membrane_68k: block_split="auto" (the default) splits its 4 colors on CUDA
    ("cloth, membrane + bending", "membrane_1, unsplit", lambda: scenes.hanging_cloth(1), 1, False, UNSPLIT),
    ("cloth, membrane + bending", "membrane_1, split", lambda: scenes.hanging_cloth(1), 1, False, SPLIT),
    ("cloth, membrane + bending", "membrane_23, unsplit", lambda: scenes.hanging_cloth(23), 1, False, UNSPLIT),
    ("cloth, membrane + bending", "membrane_23, split", lambda: scenes.hanging_cloth(23), 1, False, SPLIT),
]
QUICK = {"cube_7", "cube_7, packed", "cloth_2", "cube_6 × 16 worlds", "membrane_1, unsplit", "membrane_1, split"}


def measure(model, name: str, dt: float, collide: bool, options: dict | None = None) -> dict:
    """Bytes per vertex of solver ``name`` on ``model`` (``options``: its config overrides): by purpose,
    solver-held, gpu_speed's measure."""
    n = model.particle_count
    make = lambda m: newton_vbd.make_solver(CLASSES[name], m, iterations=ITERATIONS, **(options or {}))  # noqa: E731
    growth, solver = memory.allocation_growth(make, model, dt, collide)
    arrays = memory.solver_arrays(solver, model)
    held = sum(a.nbytes for a in arrays)
    return {
        "purposes": {k: v / n for k, v in memory.by_purpose(arrays).items()},
        "solver-held": held / n,
        "gpu_speed measure": growth / n,
        "pipeline + states (shared)": (growth - held) / n,
    }


def markdown(data: dict) -> str:
    lines = [
        f"# Memory per vertex [B/vertex] on {data['device']} ({data['commit']})",
        "",
        "| scene | vertices | ours | Newton | ours / Newton | ours solver-held | Newton solver-held |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for scene in data["scenes"]:
        ours, newton = scene["solvers"]["ours"], scene["solvers"]["newton"]
        lines.append(
            f"| {scene['kind']}: {scene['label']} | {scene['vertices']:,} | {ours['gpu_speed measure']:.0f} | "
            f"{newton['gpu_speed measure']:.0f} | {ours['gpu_speed measure'] / newton['gpu_speed measure']:.2f}× | "
            f"{ours['solver-held']:.0f} | {newton['solver-held']:.0f} |"
        )
    lines.append("")
    for scene in data["scenes"]:
        rows = scene["solvers"]
        # Purposes under 0.05 B/vertex in both (a few counters) are left out of the table, not of the sums.
        purposes = [
            p
            for p in dict.fromkeys(p for s in SOLVERS for p in rows[s]["purposes"])
            if max(rows[s]["purposes"].get(p, 0.0) for s in SOLVERS) >= 0.05
        ]
        purposes.sort(key=lambda p: -max(rows[s]["purposes"].get(p, 0.0) for s in SOLVERS))
        lines += [
            f"## {scene['kind']}: {scene['label']}, {scene['vertices']:,} vertices",
            "",
            "| purpose | ours | Newton |",
            "| --- | ---: | ---: |",
        ]
        for p in purposes:
            lines.append(
                f"| {p} | {rows['ours']['purposes'].get(p, 0.0):.1f} | {rows['newton']['purposes'].get(p, 0.0):.1f} |"
            )
        for total in ("solver-held", "pipeline + states (shared)", "gpu_speed measure"):
            b = "**" if total == "gpu_speed measure" else ""
            ours, newton = rows["ours"][total], rows["newton"][total]
            lines.append(f"| {b}{total}{b} | {b}{ours:.1f}{b} | {b}{newton:.1f}{b} |")
        ratio = rows["ours"]["gpu_speed measure"] / rows["newton"]["gpu_speed measure"]
        lines += [
            f"| ours / Newton (gpu_speed measure) | {ratio:.2f}× | |",
            f"| model: Newton's adjacency (neither measure) | | {scene['newton_model_adjacency']:.1f} |",
            "",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=os.environ.get("OUT") or os.path.join(os.path.dirname(__file__), "out"))
    parser.add_argument("--quick", action="store_true", help="the smallest size of each scene only")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    data = {"device": device.name if device.is_cuda else str(device), "commit": commit, "scenes": []}
    os.makedirs(args.out, exist_ok=True)
    for kind, label, factory, copies, collide, *ours_options in SCENES:
        if args.quick and label not in QUICK:
            continue
        _scene, model, _ = build(factory, copies, device)
        dt = CUBE_DT if collide else _scene.dt
        row = {"kind": kind, "label": label, "vertices": int(model.particle_count), "solvers": {}}
        for name in SOLVERS:
            options = ours_options[0] if name == "ours" and ours_options else None
            row["solvers"][name] = measure(model, name, dt, collide, options)
        row["newton_model_adjacency"] = memory.model_held_adjacency(model) / model.particle_count
        data["scenes"].append(row)
        print(markdown({**data, "scenes": [row]}), flush=True)
        write_atomic(os.path.join(args.out, "memory.json"), json.dumps(data, indent=1) + "\n")
        write_atomic(os.path.join(args.out, "memory.md"), markdown(data))


if __name__ == "__main__":
    main()
