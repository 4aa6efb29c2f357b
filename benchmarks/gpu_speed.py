"""GPU speed at every scene size (issue 13): ours against Newton's SolverVBD, one process, one card.

    python benchmarks/gpu_speed.py                      # cuda:0, results into $OUT (or benchmarks/out)
    python benchmarks/gpu_speed.py --device cpu --small # CPU smoke test of the whole script

Measured, each row flushed to ``gpu_speed.json`` / ``gpu_speed.md`` as it is taken:

* **sizes**: a soft tet cube resting on a ground plane (contacts on) and a hanging cloth with
  springs, from ~500 to ~1M vertices (the large ones as copies of a ~10k body, one world each);
  ours with the lane-parallel block solve for small colors and the split block solve on a membrane
  cloth's larger colors (the defaults), ours with one thread per vertex (``block_lanes=0``,
  ``block_split=False``), and Newton's SolverVBD, 10 iterations per step (``--kinds`` picks the scene
  kinds, ``--solvers`` the solvers);
* **batched worlds**: ``--worlds`` (default 4,096) worlds of a 343-vertex soft cube on the ground:
  vertex-steps per second;
* **contact cost**: a ≥100k-vertex pile of cubes on the ground, with and without contacts;
* **lanes**: the lane rule (``VBDConfig.lane_vertices_per_sm``) on whole steps whose colors hold
  ~5k-17k vertices (tets, spring cloth, membrane cloth): the rule against one thread per vertex
  and 32 lanes on every color;
* **unroll** (issue 32): the one-thread-per-vertex block solve walking each vertex's elements in
  groups (``VBDConfig.block_unroll``) with and without a software prefetch of each group's rows and
  corners (``block_prefetch``), on the membrane cloth at 68k and 8,385 vertices, tets and spring
  cloth at ~106k and ~1M: ours, ours with the groups, ours_serial with and without them, Newton's
  (``--cases`` picks scenes, ``--solvers`` solvers from ``SOLVERS`` and ``UNROLL_SOLVERS``, e.g.
  ``ours_sliced`` / ``ours_serial_sliced``: the adjacency in the sliced layout,
  ``VBDConfig.adjacency_layout="sliced"``, ``ours_sliced_sorted``: its colors ordered by degree,
  ``ours_sorted``: the CSR on those colors, ``ours_r80`` / ``_r72`` / ``_r64``: the one-thread kernel
  under a CUDA register cap, ``ours_packed`` / ``ours_packed_sliced``: the tets and springs read from one
  record each (64 / 32 B), ``VBDConfig.tet_layout="packed"``, ``spring_layout="packed"``, with the CSR /
  sliced adjacency, ``ours_packed_v4`` / ``ours_packed_v4_sliced``: the tet records read in four 16-byte
  loads each (``"packed_v4"``), ``ours_bf`` / ``ours_bf_unroll2`` / ``ours_packed_v4_sliced_bf`` /
  ``ours_packed_v4_sliced_bf_unroll2``: the branch-free spring and tet force and Hessian (``VBDConfig.branch_free``)
  plain and with ``block_unroll=2`` (``ours_packed_v4_sliced_unroll2``: the branching twin;
  ``ours_packed_sliced_bf_unroll2`` / ``ours_packed_sliced_unroll2``: the same for the spring cloth's
  ``spring_layout="packed"``); below ~1M vertices a
  note gives each layout's largest position difference from the CSR solver on the arrays after 3
  uncaptured steps from the same start);
* **split** (issue 32 item 3): the split block solve (``VBDConfig.block_split``: per color one
  thread per incident element corner into a column slot, then one thread per vertex summing its
  slots) against the one-thread-per-vertex solve: ``ours`` (the default, ``block_split="auto"``: a
  membrane cloth's one-thread colors of ≤ 256 vertices per SM), ``ours_unsplit``
  (``block_split=False``), ``ours_split`` (``True``: every one-thread color), without lanes
  (``ours_serial`` unsplit / ``ours_serial_split``), and Newton's, on the ``--cases`` of the unroll
  part (default: membrane cloth 68k and 8,385, tets and spring cloth ~106k); each split row records
  its slot memory per vertex and its largest position difference from the unsplit solver after a
  few uncaptured steps from the same start (``--device cpu``: ``block_split="always"``);
  ``ours_split_p1`` / ``_p4`` / ``_p9`` / ``_p12``: the default's split with
  ``VBDConfig.block_split_prefix`` 1 (a slot per entry), 4, 9, 12 (the default, 6 on the membrane, is ``ours``);
* **device memory** per vertex of each solver (the pool's growth over construction and a step);
* **coarse levels** (issue 18): the 10× stiffer stretched beam at 12,825 vertices, fine sweeps,
  Chebyshev, two levels (64 lanes per coarse DOF, and one thread per DOF), three levels every
  4th sweep with Chebyshev, and Newton's: ms per 10-iteration step (iterations to 1e-3 are the
  CPU's, ``benchmarks/coarse.py``).

Timing: one warm-up step (compiles), contacts from one collision pass, ``--steps`` solver steps
captured in a CUDA graph, replayed until a batch lasts ``--min-time``; best of three batches,
synchronized around the clock. Collision detection is outside the clock for both solvers.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import time

import newton
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.apps.files import write_atomic

ITERATIONS = 10
ALWAYS_LANES = tuple((kind, 1 << 30) for kind in newton_vbd.config.LANE_KINDS)  # lanes on every color
CUBE_DT = 1.0 / 240.0  # [s] a soft cube at rest on the ground, 4 substeps of a 60 Hz frame
SOLVERS = {
    "ours": dict(cls="newton_vbd"),
    "ours_serial": dict(cls="newton_vbd", block_lanes=0, block_split=False),  # one thread per vertex
    # the defaults before the tets' branch-free walk (VBDConfig.branch_free="tets", block_unroll="auto")
    "ours_branching": dict(cls="newton_vbd", branch_free=False, block_unroll=1),
    # every kind walked branch-free (springs, Neo-Hookean triangles, bending too), in pairs; the rest default
    "ours_bf_all": dict(cls="newton_vbd", branch_free=True),
    # one cloth kind besides the tets walked branch-free (VBDConfig.branch_free="tets+KIND"), the rest default
    "ours_bf_springs": dict(cls="newton_vbd", branch_free="tets+springs"),
    "ours_bf_triangles": dict(cls="newton_vbd", branch_free="tets+triangles"),
    "ours_bf_bending": dict(cls="newton_vbd", branch_free="tets+bending"),
    "ours_bf_tets": dict(cls="newton_vbd", branch_free="tets"),  # the tets only (the default before "auto")
    # the lanes' colors with every kind's first element of a lane gathered first, one tile sum (VBDConfig.lane_gather)
    "ours_lane_gather": dict(cls="newton_vbd", lane_gather=True),
    # the default walk (branch-free tets in pairs) on the sliced adjacency: 479 B/vertex on tets, under 1.5x Newton's
    "ours_default_sliced": dict(cls="newton_vbd", adjacency_layout="sliced"),
    "newton": dict(cls="newton.vbd"),
}
SIZES_DEFAULT = ("ours", "ours_serial", "newton")
# the one-thread kernel wherever it runs (unroll's subject), branching and one element at a time unless an
# entry says otherwise (the recorded rows' meaning from before the defaults walked the tets branch-free)
NO_SPLIT = dict(cls="newton_vbd", block_split=False, branch_free=False, block_unroll=1)
UNROLL_SOLVERS = {  # the unroll part: name -> VBDConfig overrides (ours, ours_serial and newton from SOLVERS)
    "ours_unroll2": dict(NO_SPLIT, block_unroll=2),
    "ours_unroll4": dict(NO_SPLIT, block_unroll=4),
    "ours_unroll1_L1": dict(NO_SPLIT, block_prefetch="L1"),
    "ours_unroll2_L1": dict(NO_SPLIT, block_unroll=2, block_prefetch="L1"),
    "ours_unroll2_L2": dict(NO_SPLIT, block_unroll=2, block_prefetch="L2"),
    "ours_unroll4_L1": dict(NO_SPLIT, block_unroll=4, block_prefetch="L1"),
    "ours_unroll4_L2": dict(NO_SPLIT, block_unroll=4, block_prefetch="L2"),
    "ours_serial_unroll2": dict(NO_SPLIT, block_lanes=0, block_unroll=2),
    "ours_serial_unroll2_L1": dict(NO_SPLIT, block_lanes=0, block_unroll=2, block_prefetch="L1"),
    # the adjacency sliced per 32 vertices of a color, entry-major (VBDConfig.adjacency_layout): coalesced entries
    "ours_sliced": dict(NO_SPLIT, adjacency_layout="sliced"),
    "ours_serial_sliced": dict(NO_SPLIT, block_lanes=0, adjacency_layout="sliced"),
    # sliced, each color's vertices ordered by degree first (SELL-C-sigma): like-degree slices, ~no padding
    "ours_sliced_sorted": dict(NO_SPLIT, adjacency_layout="sliced_sorted"),
    "ours_sorted": dict(NO_SPLIT, adjacency_layout="csr_sorted"),  # the sorting alone, CSR
    # one 64-byte record per tet, one 32-byte record per spring (VBDConfig.tet_layout, spring_layout): 2
    # sectors a tet corner instead of ~5, 1 a spring corner instead of 4 (a scene packs the kinds it has)
    "ours_packed": dict(NO_SPLIT, tet_layout="packed", spring_layout="packed"),
    "ours_packed_sliced": dict(NO_SPLIT, tet_layout="packed", spring_layout="packed", adjacency_layout="sliced"),
    # the tet records in four 16-byte loads each (ld.global.nc.v4: 4 load instructions a record, not 16)
    "ours_packed_v4": dict(NO_SPLIT, tet_layout="packed_v4", spring_layout="packed"),
    "ours_packed_v4_sliced": dict(NO_SPLIT, tet_layout="packed_v4", spring_layout="packed", adjacency_layout="sliced"),
    # the spring and tet force and Hessian without a data-dependent branch (VBDConfig.branch_free): every load of
    # an element corner before its arithmetic, so with block_unroll=2 the next element's loads can overlap its math
    "ours_bf": dict(NO_SPLIT, branch_free=True),
    "ours_bf_unroll2": dict(NO_SPLIT, branch_free=True, block_unroll=2),
    "ours_packed_v4_sliced_bf": dict(
        NO_SPLIT, tet_layout="packed_v4", spring_layout="packed", adjacency_layout="sliced", branch_free=True
    ),
    "ours_packed_v4_sliced_bf_unroll2": dict(
        NO_SPLIT,
        tet_layout="packed_v4",
        spring_layout="packed",
        adjacency_layout="sliced",
        branch_free=True,
        block_unroll=2,
    ),
    "ours_packed_v4_sliced_bf_unroll2_r80": dict(  # its 119 registers capped at 80 (spills 200 B), as "packed_v4"'s
        NO_SPLIT,
        tet_layout="packed_v4",
        spring_layout="packed",
        adjacency_layout="sliced",
        branch_free=True,
        block_unroll=2,
        max_registers=80,
    ),
    "ours_packed_v4_sliced_unroll2": dict(
        NO_SPLIT, tet_layout="packed_v4", spring_layout="packed", adjacency_layout="sliced", block_unroll=2
    ),
    # the spring cloth's best layout (springs in 32-byte records, the sliced adjacency) with its springs (and
    # any tets) branch-free in pairs (VBDConfig.branch_free + block_unroll=2), and its branching twin
    "ours_packed_sliced_bf_unroll2": dict(
        NO_SPLIT,
        tet_layout="packed",
        spring_layout="packed",
        adjacency_layout="sliced",
        branch_free=True,
        block_unroll=2,
    ),
    "ours_packed_sliced_unroll2": dict(
        NO_SPLIT, tet_layout="packed", spring_layout="packed", adjacency_layout="sliced", block_unroll=2
    ),
    # the one-thread kernel under a register cap (tets + ground 94, springs 80 registers uncapped; 256
    # threads a block: 2 / 3 resident blocks per SM uncapped, 3 at 80, 4 at 64): occupancy against spills
    "ours_r80": dict(NO_SPLIT, max_registers=80),
    "ours_r72": dict(NO_SPLIT, max_registers=72),
    "ours_r64": dict(NO_SPLIT, max_registers=64),
}
SPLIT_SOLVERS = {  # the split part: the split block solve with the lane rule and without lanes
    "ours_unsplit": dict(NO_SPLIT),  # without the split (block_split=False), branching, one element at a time
    "ours_split": dict(cls="newton_vbd", block_split=True),  # the split on every one-thread color
    # block_split="auto", the default (= "ours"): the split only on a membrane cloth's colors of
    # split_solve.AUTO_VERTICES_PER_SM (none elsewhere)
    "ours_split_auto": dict(cls="newton_vbd", block_split="auto"),
    "ours_serial_split": dict(cls="newton_vbd", block_lanes=0, block_split=True),
    # the default's split ("auto") with other VBDConfig.block_split_prefix values (the default None, 6 here: "ours"):
    # the entries a vertex's first pass-1 thread sums itself; p1: a slot per entry, as before the prefix
    **{f"ours_split_p{m}": dict(cls="newton_vbd", block_split="auto", block_split_prefix=m) for m in (1, 4, 9, 12)},
}
SPLIT_DEFAULT = ("ours", "ours_unsplit", "ours_split", "ours_serial", "ours_serial_split", "newton")
SPLIT_CASES = ("membrane_68k", "membrane_8k", "tets_106k", "springs_106k")
UNROLL_DEFAULT = (
    "ours",
    "ours_unroll2",
    "ours_unroll1_L1",
    "ours_unroll2_L1",
    "ours_unroll4_L1",
    "ours_serial",
    "ours_serial_unroll2",
    "ours_serial_unroll2_L1",
    "newton",
)


def cube_scene(cells: int, name: str = "cube") -> scenes.Scene:
    """A soft Neo-Hookean cube of cells³ cells (5 cm, (cells+1)³ vertices) just above a ground plane."""
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    b.add_ground_plane(cfg=cfg)
    scenes.add_soft_cube(b, (0.0, 0.0, 0.005), 0.5, cells, density=500.0, k_mu=2.0e4, k_lambda=5.0e4, k_damp=1.0e-3)
    return scenes.Scene(f"{name}_{cells}", b, CUBE_DT, 1, ITERATIONS)


def cloth_scene(size: int) -> scenes.Scene:
    return scenes.hanging_cloth(size, spring_stiffness=1.0e3)


SIZES = [  # (kind, scene factory, copies)
    ("tets+ground", lambda: cube_scene(7), 1),  # 512 vertices
    ("tets+ground", lambda: cube_scene(16), 1),  # 4,913
    ("tets+ground", lambda: cube_scene(21), 1),  # 10,648
    ("tets+ground", lambda: cube_scene(21), 10),  # 106,480
    ("tets+ground", lambda: cube_scene(21), 100),  # 1,064,800
    ("cloth", lambda: cloth_scene(2), 1),  # 561
    ("cloth", lambda: cloth_scene(6), 1),  # 4,753
    ("cloth", lambda: cloth_scene(9), 1),  # 10,585
    ("cloth", lambda: cloth_scene(9), 10),  # 105,850
    ("cloth", lambda: cloth_scene(9), 100),  # 1,058,500
    # membrane + bending, no springs (issue 32: where ours was slower than Newton's)
    ("membrane", lambda: scenes.hanging_cloth(4), 1),  # 2,145
    ("membrane", lambda: scenes.hanging_cloth(8), 1),  # 8,385
    ("membrane", lambda: scenes.hanging_cloth(23), 1),  # 68,265
    ("membrane", lambda: scenes.hanging_cloth(23), 4),  # 273,060
]
SMALL_SIZES = [
    ("tets+ground", lambda: cube_scene(3), 1),
    ("cloth", lambda: cloth_scene(1), 2),
    ("membrane", lambda: scenes.hanging_cloth(1), 1),
]


class Results:
    def __init__(self, out_dir: str, meta: dict):
        self.out_dir, self.data = out_dir, {**meta, "rows": [], "notes": []}
        os.makedirs(out_dir, exist_ok=True)

    def add(self, row: dict) -> None:
        self.data["rows"].append(row)
        print(" ", "  ".join(f"{k}={v}" for k, v in row.items() if k not in ("kind",)), flush=True)
        self.flush()

    def flush(self) -> None:
        write_atomic(os.path.join(self.out_dir, "gpu_speed.json"), json.dumps(self.data, indent=1) + "\n")
        write_atomic(os.path.join(self.out_dir, "gpu_speed.md"), markdown(self.data))


def markdown(data: dict) -> str:
    lines = [
        f"# gpu_speed on {data.get('device_name')} ({data.get('commit')})",
        "",
        "| part | scene | vertices | solver | ms/step | ns/(vertex·it) | vs newton | MiB | B/vertex |",
        "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    newton_ms = {
        (r["part"], r["scene"], r["vertices"]): r["ms_per_step"]
        for r in data["rows"]
        if r.get("solver") == "newton" and r.get("ms_per_step")
    }
    for r in data["rows"]:
        ms = r.get("ms_per_step")
        base = newton_ms.get((r["part"], r["scene"], r["vertices"]))
        ratio = f"{base / ms:.2f}×" if ms and base and r.get("solver") != "newton" else ""
        lines.append(
            f"| {r['part']} | {r['scene']} | {r['vertices']:,} | {r['solver']} | "
            f"{ms if ms is None else f'{ms:.3f}'} | {r.get('ns_per_vertex_iteration', '')} | {ratio} | "
            f"{r.get('memory_mib', '')} | {r.get('bytes_per_vertex', '')} |"
        )
    lines += [""] + [f"- {n}" for n in data["notes"]]
    return "\n".join(lines) + "\n"


def _pool_bytes(device) -> int | None:
    try:
        return int(wp.get_mempool_used_mem_current(device))
    except Exception:  # noqa: BLE001 (no mempool on this device: memory is not reported)
        return None


def _make_solver(name: str, model):
    spec = dict(SOLVERS[name])
    cls = spec.pop("cls")
    registers = spec.pop("max_registers", None)
    solver = newton_vbd.make_solver(cls, model, iterations=ITERATIONS, **spec)
    if registers is not None:  # the one-thread block solve recompiled under a CUDA register cap
        solver.particles.block_solve = _register_capped(solver.particles.block_solve, registers)
    return solver


def _register_capped(kernel, registers: int):
    """``kernel``'s function compiled again with ``cuda_max_registers`` (ptxas' ``__maxnreg__``): the
    same code and values (the CPU ignores the cap); more resident warps per SM on a card."""
    from newton_vbd.types import MODULE_OPTIONS

    return wp.kernel(
        kernel.func,
        name=f"{kernel.key}_r{registers}",
        module="unique",
        module_options=MODULE_OPTIONS,
        cuda_max_registers=registers,
    )


def time_solver(name: str, model, dt: float, collide: bool, steps: int, min_time: float, start=None) -> dict:
    """ms per solver step from a captured graph (contacts from one collision pass before the clock);
    ``start``: a callable making the first state (default ``model.state()``)."""
    device = model.device
    gc.collect()  # the previous solver's arrays (and its graph's) back in the pool before the baseline
    wp.synchronize_device(device)
    before = _pool_bytes(device)
    solver = _make_solver(name, model)
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    s0, s1 = (start() if start else model.state()), model.state()
    control = model.control()
    if collide:
        pipeline.collide(s0, contacts)

    def run(n):
        nonlocal s0, s1
        for _ in range(n):
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0

    run(2)  # compile, allocate what the first step allocates
    wp.synchronize_device(device)
    after = _pool_bytes(device)
    graph = device.is_cuda
    if graph:
        with wp.ScopedCapture(device=device) as capture:
            run(steps)
        go = lambda: wp.capture_launch(capture.graph)  # noqa: E731
    else:
        go = lambda: run(steps)  # noqa: E731

    def batch(count):
        start = time.perf_counter()
        for _ in range(count):
            go()
        wp.synchronize_device(device)
        return time.perf_counter() - start

    count, elapsed = 1, batch(1)
    while elapsed < min_time / 3.0 and count < 1 << 14:
        count *= 2
        elapsed = batch(count)
    best = min([elapsed] + [batch(count) for _ in range(2)])
    ms = 1.0e3 * best / (count * steps)
    q = s0.particle_q.numpy()
    row = {
        "solver": name,
        "ms_per_step": round(ms, 4),
        "ns_per_vertex_iteration": round(ms * 1.0e6 / (model.particle_count * ITERATIONS), 3),
        "finite": bool(np.isfinite(q).all()),
        "graph": graph,
    }
    if before is not None and after is not None:
        row["memory_mib"] = round((after - before) / 2**20, 1)
        row["bytes_per_vertex"] = round((after - before) / model.particle_count)
    if name.startswith("ours"):
        row["colors"] = len(solver.particles.color_groups)
        row["lane_colors"] = sum(1 for lanes in solver.particles.color_lanes if lanes > 1)
        row["branch_free_colors"] = sum(solver.particles.color_branch_free)  # branch_free="auto"'s cloth colors
        split = solver.particles.split
        if split is not None:
            row["split_colors"] = sum(split.split_colors)
            row["split_bytes_per_vertex"] = round(split.nbytes() / model.particle_count, 1)
            row["split_prefix"] = split.prefix
    return row


def trajectory_difference(name: str, reference: str, model, dt: float, collide: bool, steps: int, start=None) -> float:
    """Largest |x_name − x_reference| [m] after ``steps`` uncaptured steps of both from the same start."""
    final = []
    for solver_name in (name, reference):
        solver = _make_solver(solver_name, model)
        pipeline = newton.CollisionPipeline(model) if collide else None
        contacts = pipeline.contacts() if collide else None
        s0, s1 = (start() if start else model.state()), model.state()
        control = model.control()
        for _ in range(steps):
            if collide:
                pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0
        final.append(s0.particle_q.numpy().astype(np.float64))
    return float(np.abs(final[0] - final[1]).max())


def git_commit() -> str:
    """The checkout's short HEAD ("" without git)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def build(factory, copies, device):
    scene = factory()
    scene = scenes.replicate(scene, copies) if copies > 1 else scene
    if copies == 1:
        newton_vbd.color(scene.builder)
    t0 = time.perf_counter()
    model = scene.finalize(device)
    return scene, model, time.perf_counter() - t0


def part_cases(small: bool) -> dict:
    """The scenes of the unroll and split parts: name -> (kind, scene factory, copies)."""
    if small:
        return {
            "membrane_68k": ("membrane", lambda: scenes.hanging_cloth(1), 1),
            "tets_1m": ("tets+ground", lambda: cube_scene(3), 1),
            "springs_1m": ("cloth", lambda: cloth_scene(1), 2),
        }
    return {
        "membrane_2k": ("membrane", lambda: scenes.hanging_cloth(4), 1),  # 2,145
        "membrane_68k": ("membrane", lambda: scenes.hanging_cloth(23), 1),  # 4 colors of ~17k (serial)
        "membrane_8k": ("membrane", lambda: scenes.hanging_cloth(8), 1),  # 8,385: ~2k colors (lanes in "ours")
        "membrane_273k": ("membrane", lambda: scenes.hanging_cloth(23), 4),  # 273,060
        "membrane_137k": ("membrane", lambda: scenes.hanging_cloth(23), 2),  # 136,530
        "membrane_546k": ("membrane", lambda: scenes.hanging_cloth(23), 8),  # 546,120
        "springs_5k": ("cloth", lambda: cloth_scene(6), 1),  # 4,753: lanes' colors
        "springs_10k": ("cloth", lambda: cloth_scene(9), 1),  # 10,585: lanes' colors
        "tets_5k": ("tets+ground", lambda: cube_scene(16), 1),  # 4,913: lanes' colors
        "tets_10k": ("tets+ground", lambda: cube_scene(21), 1),  # 10,648: lanes' colors
        "springs_42k": ("cloth", lambda: cloth_scene(9), 4),  # 42,340
        "springs_318k": ("cloth", lambda: cloth_scene(9), 30),  # 317,550
        "tets_1m": ("tets+ground", lambda: cube_scene(21), 100),  # 1,064,800
        "tets_106k": ("tets+ground", lambda: cube_scene(21), 10),  # 106,480
        "springs_1m": ("cloth", lambda: cloth_scene(9), 100),  # 1,058,500
        "springs_106k": ("cloth", lambda: cloth_scene(9), 10),  # 105,850
    }


def case_names(arg: str, cases: dict, default: list[str]) -> list[str]:
    """``--cases`` resolved against a part's scenes ("all": the part's default list)."""
    names = default if arg == "all" else arg.split(",")
    unknown = sorted(set(names) - set(cases))
    if unknown:
        raise SystemExit(f"--cases: unknown {unknown}; choose from {list(cases)}")
    return names


def solver_names(arg: str | None, default: tuple[str, ...]) -> tuple[str, ...]:
    """``--solvers`` (or a part's default) checked against ``SOLVERS``."""
    names = tuple(arg.split(",")) if arg else default
    unknown = sorted(set(names) - set(SOLVERS))
    if unknown:
        raise SystemExit(f"--solvers: unknown {unknown}; choose from {sorted(SOLVERS)}")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=os.environ.get("OUT") or os.path.join(os.path.dirname(__file__), "out"))
    parser.add_argument("--budget-s", type=float, default=480.0, help="no new measurement starts after this")
    parser.add_argument("--steps", type=int, default=4, help="solver steps per captured graph")
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per timing batch")
    parser.add_argument("--small", action="store_true", help="tiny scenes (CPU smoke test)")
    parser.add_argument("--parts", default="sizes,batched,contacts,lanes,coarse")
    parser.add_argument(
        "--kinds",
        default="all",
        help="scene kinds of the sizes part, comma-separated: tets+ground, cloth, membrane (default all)",
    )
    parser.add_argument("--worlds", default="4096", help="world counts of the batched part, comma-separated")
    parser.add_argument(
        "--cases",
        default="all",
        help="scenes of the unroll and split parts, comma-separated: membrane_2k, membrane_68k, membrane_8k, "
        "membrane_137k, membrane_273k, membrane_546k, tets_5k, tets_10k, tets_1m, tets_106k, springs_5k, springs_10k, "
        "springs_42k, springs_106k, springs_318k, springs_1m (--small: the first of each kind, tiny; default all for "
        "unroll but the membrane's 137k-546k, the 5k / 10k scenes and springs_42k / 318k, "
        f"{','.join(SPLIT_CASES)} for split)",
    )
    parser.add_argument(
        "--solvers",
        default=None,
        help="solvers of the sizes, unroll or split part, comma-separated, from "
        f"{sorted(SOLVERS) + sorted(UNROLL_SOLVERS) + sorted(SPLIT_SOLVERS)} (default: sizes "
        f"{','.join(SIZES_DEFAULT)}; unroll {','.join(UNROLL_DEFAULT)}; split {','.join(SPLIT_DEFAULT)})",
    )
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    commit = git_commit()
    results = Results(
        args.out,
        {
            "device_name": device.name,
            "device": str(device),
            "commit": commit,
            "warp": wp.config.version,
            "newton": newton.__version__,
            "host": platform.node(),
            "iterations": ITERATIONS,
        },
    )
    t_end = time.perf_counter() + args.budget_s
    parts = args.parts.split(",")
    SOLVERS.update(UNROLL_SOLVERS)  # the experiments' solvers, for the parts' --solvers
    SOLVERS.update(SPLIT_SOLVERS)
    if not device.is_cuda:  # block_split=True is CUDA only: the smoke run takes the split on the CPU too
        for name, spec in SPLIT_SOLVERS.items():
            if spec.get("block_split"):
                SOLVERS[name] = {**spec, "block_split": "always"}

    def measure(part, label, factory, copies, dt, collide, solvers=SIZES_DEFAULT, after=None):
        """Time ``solvers`` on the scene; ``after(scene, model)`` then runs on the same model."""
        if time.perf_counter() > t_end:
            results.data["notes"].append(f"{part} {label} ×{copies}: not measured (budget)")
            results.flush()
            return
        try:
            scene, model, build_s = build(factory, copies, device)
        except Exception as error:  # noqa: BLE001 (record and go on)
            results.data["notes"].append(f"{part} {label} ×{copies}: build failed: {error}")
            results.flush()
            return
        print(f"{part} {label} ×{copies}: {model.particle_count:,} vertices (built in {build_s:.1f} s)", flush=True)
        for name in solvers:
            base = {
                "part": part,
                "scene": f"{label}" + (f"×{copies}" if copies > 1 else ""),
                "vertices": int(model.particle_count),
                "collide": collide,
            }
            try:
                start = (lambda m=model: scene.initial_state(m)) if scene.prepare_state else None
                results.add({**base, **time_solver(name, model, dt, collide, args.steps, args.min_time, start)})
            except Exception as error:  # noqa: BLE001 (one solver failing must not stop the others)
                results.add({**base, "solver": name, "ms_per_step": None, "status": f"failed: {error}"[:300]})
        if after is not None:
            after(scene, model)
        del model
        gc.collect()

    def compare(label, dt, collide, names, steps=3, part="split"):
        """``after`` for ``measure``: each split solver of ``names`` against the same solver unsplit, the
        largest position difference after ``steps`` uncaptured steps from the same start (a note)."""

        def after(scene, model):
            for name in names:
                if time.perf_counter() > t_end:
                    return
                reference = "ours_serial" if SOLVERS[name].get("block_lanes") == 0 else "ours_unsplit"
                try:
                    start = (lambda m=model: scene.initial_state(m)) if scene.prepare_state else None
                    diff = trajectory_difference(name, reference, model, dt, collide, steps, start)
                    note = f"{part} {label}: {name} vs {reference} after {steps} steps: max |dx| = {diff:.3e} m"
                except Exception as error:  # noqa: BLE001 (record and go on)
                    note = f"{part} {label}: {name} vs {reference}: comparison failed: {error}"[:300]
                print(" ", note, flush=True)
                results.data["notes"].append(note)
                results.flush()

        return after

    if "sizes" in parts:
        sweep = solver_names(args.solvers, SIZES_DEFAULT)
        sizes = SMALL_SIZES if args.small else SIZES
        kinds = sorted({kind for kind, _, _ in SIZES} | {kind for kind, _, _ in sizes})
        chosen = kinds if args.kinds == "all" else args.kinds.split(",")
        if set(chosen) - set(kinds):
            raise SystemExit(f"--kinds: unknown {sorted(set(chosen) - set(kinds))}; choose from {kinds}")
        for kind, factory, copies in sizes:
            if kind not in chosen:
                continue
            probe = factory()
            dt = probe.dt
            measure("size", f"{kind}:{probe.name}", factory, copies, dt, collide=kind == "tets+ground", solvers=sweep)
    if "batched" in parts:  # the throughput curve over world counts (vertex-steps per second)
        for worlds in [8] if args.small else [int(w) for w in args.worlds.split(",")]:
            measure(
                "batched",
                f"cube_6 (343 vertices) per world, {worlds} worlds",
                lambda: cube_scene(6),
                worlds,
                CUBE_DT,
                collide=True,
                solvers=("ours", "newton"),
            )
    if "contacts" in parts:
        copies = 2 if args.small else 10
        for collide in (True, False):
            measure(
                "contacts",
                f"cube_21 pile, contacts {'on' if collide else 'off'}",
                lambda: cube_scene(21),
                copies,
                CUBE_DT,
                collide=collide,
                solvers=("ours", "newton"),
            )
    if "lanes" in parts:  # the lane rule checked on whole steps: colors of ~5k-17k vertices, forced either way
        SOLVERS["ours_lanes32"] = dict(cls="newton_vbd", block_lanes=32, lane_vertices_per_sm=ALWAYS_LANES)
        sweep = ("ours", "ours_serial", "ours_lanes32")
        cases = [
            ("tets+ground", lambda: cube_scene(21), 2),  # colors of ~5.3k vertices
            ("tets+ground", lambda: cube_scene(21), 3),  # ~8k
            ("tets+ground", lambda: cube_scene(21), 5),  # ~13.3k
            ("cloth", lambda: cloth_scene(9), 2),
            ("cloth", lambda: cloth_scene(9), 3),
            ("cloth", lambda: cloth_scene(9), 5),
            ("membrane", lambda: scenes.hanging_cloth(12), 1),  # ~4.8k
            ("membrane", lambda: scenes.hanging_cloth(16), 1),  # ~8.3k
            ("membrane", lambda: scenes.hanging_cloth(19), 1),  # ~11.7k
            ("membrane", lambda: scenes.hanging_cloth(21), 1),  # ~14.3k
            ("membrane", lambda: scenes.hanging_cloth(23), 1),  # ~17k
        ]
        for kind, factory, copies in cases[:1] if args.small else cases:
            probe = factory()
            collide = kind == "tets+ground"
            measure("lanes", f"{kind}:{probe.name}", factory, copies, probe.dt, collide=collide, solvers=sweep)
    if "unroll" in parts:  # issue 32: the serial block solve's elements in groups, with and without prefetch
        sweep = solver_names(args.solvers, UNROLL_DEFAULT)
        cases = part_cases(args.small)
        default = [name for name in cases if name not in ("membrane_273k", "membrane_137k", "membrane_546k")]
        default = [name for name in default if name not in ("springs_42k", "springs_318k")]
        default = [name for name in default if name not in ("springs_5k", "springs_10k", "tets_5k", "tets_10k")]
        for name in case_names(args.cases, cases, default):
            kind, factory, copies = cases[name]
            probe = factory()
            collide = kind == "tets+ground"
            label = f"{kind}:{probe.name}"
            # the adjacency and tet layouts (and the branch-free tets) against the CSR on the arrays (the same
            # sums; the packed tets to float32 rounding): a note, below ~1M vertices (time)
            layouts = [
                n
                for n in sweep
                if SOLVERS[n].get("adjacency_layout", "csr") != "csr"
                or SOLVERS[n].get("tet_layout", "arrays") != "arrays"
                or SOLVERS[n].get("spring_layout", "arrays") != "arrays"
                or SOLVERS[n].get("branch_free", False)
            ]
            after = compare(label, probe.dt, collide, layouts, part="unroll") if layouts and copies <= 10 else None
            measure("unroll", label, factory, copies, probe.dt, collide=collide, solvers=sweep, after=after)
    if "split" in parts:  # issue 32 item 3: the split block solve (corners, then vertices) against one pass
        sweep = solver_names(args.solvers, SPLIT_DEFAULT)
        cases = part_cases(args.small)
        default = list(cases) if args.small else list(SPLIT_CASES)
        for name in case_names(args.cases, cases, default):
            kind, factory, copies = cases[name]
            probe = factory()
            collide = kind == "tets+ground"
            label = f"{kind}:{probe.name}"
            # the solvers that may split ("ours": the default "auto"), each against its unsplit reference
            split = [
                n for n in sweep if SOLVERS[n].get("cls") == "newton_vbd" and SOLVERS[n].get("block_split", "auto")
            ]
            after = compare(label, probe.dt, collide, split)
            measure("split", label, factory, copies, probe.dt, collide=collide, solvers=sweep, after=after)
    if "coarse" in parts:  # issue 18: coarse levels per step at >= 10k vertices (iterations to 1e-3: the CPU's)
        SOLVERS["ours_coarse2"] = dict(cls="newton_vbd", coarse_levels=2)
        SOLVERS["ours_coarse2_serial"] = dict(cls="newton_vbd", coarse_levels=2, block_lanes=0)
        SOLVERS["ours_coarse3_every4_cheb"] = dict(
            cls="newton_vbd", coarse_levels=3, coarse_interval=4, chebyshev_rho=0.9
        )
        SOLVERS["ours_cheb"] = dict(cls="newton_vbd", chebyshev_rho=0.9)
        sweep = ("ours", "ours_cheb", "ours_coarse2", "ours_coarse2_serial", "ours_coarse3_every4_cheb", "newton")
        factory = (lambda: scenes.stretched_beam(2, 10.0)) if args.small else (lambda: scenes.stretched_beam(14, 10.0))
        measure("coarse", "stretched_beam stiff", factory, 1, factory().dt, collide=False, solvers=sweep)
    results.data["complete"] = True
    results.flush()
    print("done", flush=True)


if __name__ == "__main__":
    main()
