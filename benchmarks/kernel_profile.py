"""Where a step's GPU time goes, kernel by kernel: Warp's CUDA activity timing around plain
(uncaptured) steps, for the scenes the GPU issues name.

    python benchmarks/kernel_profile.py --out $OUT              # cuda:0
    python benchmarks/kernel_profile.py --device cpu --small    # smoke test (no kernel times on the CPU)

For each case: two warm-up steps (compile, first allocations), then ``--steps`` steps inside
``wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)``; per kernel name the launches and µs per step,
largest first, into ``kernel_profile.json`` / ``kernel_profile.md`` as each case is taken. The
sum of the kernels' times is the GPU's busy time; the step's wall time (synchronized) beside it
shows the launch overhead a graph replay removes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import newton
import warp as wp

sys.path.insert(0, os.path.dirname(__file__))
import gpu_speed  # noqa: E402 (the scenes and solver settings of the speed benchmark)

import newton_vbd  # noqa: E402
from newton_vbd.apps import scenes  # noqa: E402
from newton_vbd.apps.files import write_atomic  # noqa: E402

CASES = {  # name: (scene factory, copies, collide, solvers: {label: make_solver keywords})
    "membrane_68k": (
        lambda: scenes.hanging_cloth(23),
        1,
        False,
        {
            "ours": {},  # the default: block_split="auto" splits this cloth's 4 colors (issue 32 item 3)
            "ours_split_p1": {"block_split_prefix": 1},  # a slot per entry (the default sums 6 in pass 1's row 0)
            "ours_unsplit": {"block_split": False},
            "ours_serial": {"block_lanes": 0, "block_split": False},
            "newton": {"cls": "newton.vbd"},
        },
    ),
    "tets_1m": (lambda: gpu_speed.cube_scene(21), 100, True, {"ours": {}, "newton": {"cls": "newton.vbd"}}),
    "cloth_1m": (lambda: gpu_speed.cloth_scene(9), 100, False, {"ours": {}, "newton": {"cls": "newton.vbd"}}),
    "beam_12825": (
        lambda: scenes.stretched_beam(14, 10.0),
        1,
        False,
        {"ours": {}, "ours_multilevel": {"multilevel": True}},
    ),
}
SMALL = {
    "membrane_small": (lambda: scenes.hanging_cloth(2), 1, False, {"ours": {}}),
    "beam_small": (lambda: scenes.stretched_beam(2, 10.0), 1, False, {"ours_multilevel": {"multilevel": True}}),
}


def profile(model, dt, collide, keywords, steps, start=None) -> dict:
    keywords = dict(keywords)
    cls = keywords.pop("cls", "newton_vbd")
    solver = newton_vbd.make_solver(cls, model, iterations=gpu_speed.ITERATIONS, **keywords)
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    s0, s1 = (start() if start else model.state()), model.state()
    control = model.control()
    if collide:
        pipeline.collide(s0, contacts)
    for _ in range(2):
        solver.step(s0, s1, control, contacts, dt)
        s0, s1 = s1, s0
    wp.synchronize_device(model.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    t0 = time.perf_counter()
    for _ in range(steps):
        solver.step(s0, s1, control, contacts, dt)
        s0, s1 = s1, s0
    wp.synchronize_device(model.device)
    wall = time.perf_counter() - t0
    results = wp.timing_end()
    kernels: dict[str, list] = {}
    for r in results:
        entry = kernels.setdefault(r.name, [0, 0.0])
        entry[0] += 1
        entry[1] += r.elapsed  # ms
    rows = sorted(
        (
            {"kernel": k, "launches_per_step": n / steps, "us_per_step": 1.0e3 * ms / steps}
            for k, (n, ms) in kernels.items()
        ),
        key=lambda r: -r["us_per_step"],
    )
    return {
        "wall_ms_per_step": 1.0e3 * wall / steps,
        "kernel_ms_per_step": sum(r["us_per_step"] for r in rows) / 1.0e3,
        "launches_per_step": sum(r["launches_per_step"] for r in rows),
        "kernels": rows,
    }


def markdown(data: dict) -> str:
    lines = [f"# kernel_profile on {data['device_name']} ({data.get('commit', '')})", ""]
    for case in data["cases"]:
        lines += [
            f"## {case['case']} — {case['solver']}: {case['vertices']:,} vertices",
            "",
            f"wall {case['wall_ms_per_step']:.3f} ms/step (uncaptured), kernels {case['kernel_ms_per_step']:.3f} ms, "
            f"{case['launches_per_step']:.0f} launches",
            "",
            "| kernel | launches/step | µs/step | share |",
            "| --- | ---: | ---: | ---: |",
        ]
        total = max(case["kernel_ms_per_step"] * 1.0e3, 1e-9)
        for r in case["kernels"][:25]:
            lines.append(
                f"| `{r['kernel'][:70]}` | {r['launches_per_step']:.1f} | {r['us_per_step']:.1f} | "
                f"{100.0 * r['us_per_step'] / total:.1f} % |"
            )
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=os.environ.get("OUT") or os.path.join(os.path.dirname(__file__), "out"))
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--small", action="store_true")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    os.makedirs(args.out, exist_ok=True)
    data = {"device_name": device.name, "commit": gpu_speed.git_commit(), "warp": wp.config.version, "cases": []}
    table = SMALL if args.small else CASES
    for name in SMALL if args.small else args.cases.split(","):
        factory, copies, collide, solvers = table[name]
        scene, model, _ = gpu_speed.build(factory, copies, device)
        for label, keywords in solvers.items():
            start = (lambda m=model: scene.initial_state(m)) if scene.prepare_state else None
            try:
                row = profile(model, scene.dt, collide, keywords, args.steps, start)
            except Exception as error:  # noqa: BLE001 (record and go on)
                row = {"wall_ms_per_step": 0.0, "kernel_ms_per_step": 0.0, "launches_per_step": 0, "kernels": []}
                row["error"] = str(error)[:300]
            data["cases"].append({"case": name, "solver": label, "vertices": int(model.particle_count), **row})
            print(
                f"{name} {label}: wall {row['wall_ms_per_step']:.3f} ms kernels {row['kernel_ms_per_step']:.3f} ms "
                f"{row.get('error', '')}",
                flush=True,
            )
            for r in row["kernels"][:8]:
                print(f"    {r['us_per_step']:9.1f} us  x{r['launches_per_step']:.0f}  {r['kernel'][:80]}", flush=True)
            write_atomic(os.path.join(args.out, "kernel_profile.json"), json.dumps(data, indent=1) + "\n")
            write_atomic(os.path.join(args.out, "kernel_profile.md"), markdown(data))
        del model
    print("done", flush=True)


if __name__ == "__main__":
    main()
