"""An 8-run sweep on 2 Ray workers against the same runs one after another, and Ray's start-up cost.

    python benchmarks/sweep_ray.py [--sweep usd_scenes/sweeps/soft_cube_tolerance.toml] [--frames N]
                                   [--workers 2] [--out out/bench_sweep]

* ``serial``: each run of the sweep through :func:`newton_vbd.apps.sweep.execute` (what a Ray task
  calls) in this process, one after another, after this process has imported the package.
* ``ray``: ``run_sweep(..., workers=2)`` into a fresh output folder: local Ray start-up, the
  workers' own imports and kernel loads, the runs, the results table; the plots are timed apart
  (the serial loop makes none).
* ``startup``: ``ray.init`` of a local 2-CPU instance, the first round trip of an empty task, a
  task importing newton_vbd in a fresh worker, and ``ray.shutdown``.

``--frames`` overrides the sweep's frames (a copy of the file in ``--out``), to see how Ray's fixed
cost is amortized by longer runs. Prints one JSON line with every time [s].
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import time
from pathlib import Path

DEFAULT_SWEEP = Path(__file__).resolve().parent.parent / "usd_scenes" / "sweeps" / "soft_cube_tolerance.toml"


def _with_frames(source: Path, frames: int | None, out: Path) -> Path:
    if frames is None:
        return source
    text = source.read_text()
    if re.search(r"^frames\s*=", text, flags=re.M):
        text = re.sub(r"^frames\s*=.*$", f"frames = {frames}", text, flags=re.M)
    elif re.search(r"^\[settings\]$", text, flags=re.M):
        text = re.sub(r"^\[settings\]$", f"[settings]\nframes = {frames}", text, count=1, flags=re.M)
    else:
        text += f"\n[settings]\nframes = {frames}\n"
    copy = out / f"{source.stem}_{frames}f.toml"
    copy.write_text(text)
    return copy


def startup_cost(workers: int) -> dict:
    import ray

    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    t1 = time.perf_counter()
    ray.get(ray.remote(lambda: None).remote())
    t2 = time.perf_counter()

    def import_package():
        start = time.perf_counter()
        import newton_vbd  # noqa: F401

        return time.perf_counter() - start

    in_worker = ray.get(ray.remote(max_calls=1)(import_package).remote())  # a fresh worker
    t3 = time.perf_counter()
    ray.shutdown()
    t4 = time.perf_counter()
    return {
        "ray_init_s": t1 - t0,
        "first_task_s": t2 - t1,
        "import_task_s": t3 - t2,
        "import_in_worker_s": in_worker,
        "shutdown_s": t4 - t3,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP)
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("out/bench_sweep"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    import warp as wp

    wp.config.quiet = True
    from newton_vbd.apps import plots, sweep, sweep_file

    file = _with_frames(args.sweep, args.frames, args.out)
    spec = sweep_file.load(file)
    result = {
        "sweep": str(args.sweep.name),
        "frames": args.frames,
        "runs": len(spec.runs),
        "workers": args.workers,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    result["startup"] = startup_cost(args.workers)

    scene_bytes = spec.scene.read_bytes()
    start = time.perf_counter()
    serial_runs = []
    for run in spec.runs:
        task = {
            "row": {"key": run.key},
            "variant": sweep_file.variant(spec, run, device="cpu"),
            "scene_path": str(spec.scene),
            "scene_sha256": spec.scene_sha256,
            "scene_bytes": scene_bytes,
            "keep_outputs": None,
        }
        row = sweep.execute(task)
        assert row["status"] == "ok", row
        serial_runs.append(row["duration_s"])
    result["serial_s"] = time.perf_counter() - start
    result["serial_run_s"] = serial_runs

    plot_time = {"s": 0.0}
    sweep_plots = plots.sweep_plots

    def timed_plots(*a, **k):
        t = time.perf_counter()
        written = sweep_plots(*a, **k)
        plot_time["s"] += time.perf_counter() - t
        return written

    plots.sweep_plots = timed_plots
    ray_out = args.out / f"ray_{int(time.time())}"
    start = time.perf_counter()
    summary = sweep.run_sweep(file, out=ray_out, workers=args.workers)
    total = time.perf_counter() - start
    assert summary["ok"] == len(spec.runs), summary
    result["ray_s"] = total - plot_time["s"]
    result["ray_plots_s"] = plot_time["s"]
    result["ratio"] = result["ray_s"] / result["serial_s"]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
