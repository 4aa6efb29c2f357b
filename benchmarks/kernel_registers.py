"""Registers and spills of the one-thread-per-vertex block-solve kernel per adjacency layout, from
ptxas on Warp's sm_90 PTX (no GPU needed: NVRTC on the CPU, then ptxas -v).

    python benchmarks/kernel_registers.py                      # csr and sliced, membrane / tets / springs
    python benchmarks/kernel_registers.py --layouts csr,sliced --arch 90
    python benchmarks/kernel_registers.py --records arrays,packed,packed_v4   # VBDConfig.tet_layout / spring_layout

The PTX's ``.version`` is lowered to what the local ptxas reads (``--ptx-version``, 9.0 for ptxas
13.0 on NVRTC 13.4's PTX); the kernel specialization depends on the scene's kinds only, so tiny
scenes stand for the large ones (benchmarks/RESULTS.md, issue 32 item 4).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import subprocess
import tempfile

import warp as wp
from gpu_speed import build, part_cases  # noqa: E402 (run from benchmarks/ or with it on the path)

import newton_vbd
from newton_vbd.particles import ParticleSystem


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", default="csr,sliced")
    parser.add_argument(
        "--records",
        default="arrays",
        help="VBDConfig.tet_layout values, each but arrays with spring_layout='packed' (tet or spring scenes)",
    )
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--ptx-version", default="9.0")
    args = parser.parse_args()
    wp.config.quiet = True
    out = tempfile.mkdtemp()
    for name, (_kind, factory, copies) in part_cases(True).items():
        _, model, _ = build(factory, copies, "cpu")
        records = args.records.split(",") if model.tet_count or model.spring_count else ["arrays"]
        if not model.tet_count:  # the springs have one packed layout
            records = list(dict.fromkeys("packed" if r == "packed_v4" else r for r in records))
        for layout, tet_layout in [(a, t) for a in args.layouts.split(",") for t in records]:
            spring_layout = "arrays" if tet_layout == "arrays" else "packed"
            config = newton_vbd.VBDConfig(adjacency_layout=layout, tet_layout=tet_layout, spring_layout=spring_layout)
            kernel = ParticleSystem(model, config).block_solve
            folder = os.path.join(out, f"{name}_{layout}_{tet_layout}")
            wp.compile_aot_module(kernel.module, arch=args.arch, use_ptx=True, module_dir=folder)
            ptx = glob.glob(os.path.join(folder, "*.ptx"))[0]
            with open(ptx) as f:
                text = f.read().replace("\x00", "")
            fixed = ptx + ".local.ptx"
            with open(fixed, "w") as f:
                f.write(re.sub(r"^\.version \d+\.\d+", f".version {args.ptx_version}", text, flags=re.M))
            result = subprocess.run(
                ["ptxas", f"-arch=sm_{args.arch}", "-v", fixed, "-o", os.devnull], capture_output=True, text=True
            )
            log = result.stdout + result.stderr
            registers = re.search(r"Used (\d+) registers", log)
            loads = len(re.findall(r"^\s*ld\.global", text, flags=re.M))  # static count in the PTX
            spills = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", log)
            print(
                f"{name:14s} {layout:14s} {tet_layout:7s} {kernel.key}: {loads} ld.global, "
                + (f"{registers.group(1)} registers" if registers else f"ptxas failed: {log.strip()[:200]}")
                + (f", spill {spills.group(1)}/{spills.group(2)} B" if spills else ""),
                flush=True,
            )


if __name__ == "__main__":
    main()
