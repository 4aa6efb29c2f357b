"""Registers and spills of the one-thread-per-vertex block-solve kernel per adjacency layout (or of the
lane-parallel one, ``--kernel lanes``), from
ptxas on Warp's sm_90 PTX (no GPU needed: NVRTC on the CPU, then ptxas -v).

    python benchmarks/kernel_registers.py                      # csr and sliced, membrane / tets / springs
    python benchmarks/kernel_registers.py --layouts csr,sliced --arch 90
    python benchmarks/kernel_registers.py --records arrays,packed,packed_v4   # VBDConfig.tet_layout / spring_layout
    python benchmarks/kernel_registers.py --kernel lanes --cases membrane_8k --layouts csr --lane-gather off,on
                                                     # the lane-parallel kernel (32 lanes), VBDConfig.lane_gather
    python benchmarks/kernel_registers.py --cases tets_1m --unroll 1,2 --branch-free off,on --loops
                                                     # VBDConfig.block_unroll / branch_free; --loops: where
                                                     # each loop's loads are against its arithmetic (PTX; SASS
                                                     # with cuobjdump and nvdisasm on PATH)

The PTX's ``.version`` is lowered to what the local ptxas reads (``--ptx-version``, 9.0 for ptxas
13.0 on NVRTC 13.4's PTX); the kernel specialization depends on the scene's kinds only, so tiny
scenes stand for the large ones (benchmarks/RESULTS.md, issue 32 item 4).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shutil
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
    parser.add_argument("--cases", default="all", help="scenes of gpu_speed.part_cases(small=True), or all")
    parser.add_argument("--unroll", default="1", help="VBDConfig.block_unroll values")
    parser.add_argument("--branch-free", default="off", help="VBDConfig.branch_free: off, on or off,on")
    parser.add_argument("--kernel", default="block", choices=("block", "lanes"), help="one thread a vertex or 32 lanes")
    parser.add_argument("--lane-gather", default="off", help="VBDConfig.lane_gather (--kernel lanes): off, on, off,on")
    parser.add_argument("--keep", default=None, help="a folder to keep each kernel's PTX in (default: a temporary one)")
    parser.add_argument("--loops", action="store_true", help="each loop's loads against its arithmetic (PTX, SASS)")
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--ptx-version", default="9.0")
    args = parser.parse_args()
    wp.config.quiet = True
    out = args.keep or tempfile.mkdtemp()
    cases = part_cases(True)
    for name in cases if args.cases == "all" else args.cases.split(","):
        _kind, factory, copies = cases[name]
        _, model, _ = build(factory, copies, "cpu")
        records = args.records.split(",") if model.tet_count or model.spring_count else ["arrays"]
        if not model.tet_count:  # the springs have one packed layout
            records = list(dict.fromkeys("packed" if r == "packed_v4" else r for r in records))
        branch_free = (
            [b == "on" for b in args.branch_free.split(",")]
            if model.tet_count or model.spring_count or model.edge_count
            else [False]
        )
        gathers = [g == "on" for g in args.lane_gather.split(",")] if args.kernel == "lanes" else [False]
        variants = [
            (a, t, int(u), bf, g)
            for a in args.layouts.split(",")
            for t in records
            for u in args.unroll.split(",")
            for bf in branch_free
            for g in gathers
        ]
        for layout, tet_layout, unroll, bf, gather in variants:
            spring_layout = "arrays" if tet_layout == "arrays" else "packed"
            config = newton_vbd.VBDConfig(
                adjacency_layout=layout,
                tet_layout=tet_layout,
                spring_layout=spring_layout,
                block_unroll=unroll,
                branch_free=bf,
                lane_gather=gather,
            )
            system = ParticleSystem(model, config)
            kernel = system.lane_block_solve if args.kernel == "lanes" else system.block_solve
            if args.kernel == "lanes":
                kernel.module.options["block_dim"] = config.block_lanes  # the tiles' size is the block's
            tag = ("_bf" if bf else "") + ("_gather" if gather else "")
            folder = os.path.join(out, f"{name}_{args.kernel}_{layout}_{tet_layout}_u{unroll}{tag}")
            wp.compile_aot_module(kernel.module, arch=args.arch, use_ptx=True, module_dir=folder)
            ptx = glob.glob(os.path.join(folder, "*.ptx"))[0]
            with open(ptx) as f:
                text = f.read().replace("\x00", "")
            fixed = ptx + ".local.ptx"
            with open(fixed, "w") as f:
                f.write(re.sub(r"^\.version \d+\.\d+", f".version {args.ptx_version}", text, flags=re.M))
            cubin = os.path.join(folder, "kernel.cubin")
            result = subprocess.run(
                ["ptxas", f"-arch=sm_{args.arch}", "-v", fixed, "-o", cubin], capture_output=True, text=True
            )
            log = result.stdout + result.stderr
            registers = re.search(r"Used (\d+) registers", log)
            loads = len(re.findall(r"^\s*ld\.global", text, flags=re.M))  # static count in the PTX
            vector = len(re.findall(r"^\s*ld\.global\S*\.v4", text, flags=re.M))
            spills = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", log)
            stack = re.search(r"(\d+) bytes stack frame", log)
            print(
                f"{name:14s} {layout:14s} {tet_layout:9s} {kernel.key}: {loads} ld.global ({vector} .v4), "
                + (f"{registers.group(1)} registers" if registers else f"ptxas failed: {log.strip()[:200]}")
                + (f", spill {spills.group(1)}/{spills.group(2)} B" if spills else "")
                + (f", stack frame {stack.group(1)} B" if stack else ""),
                flush=True,
            )
            if args.loops:
                for line in loop_layouts(text.splitlines(), PTX_SYNTAX):
                    print("    PTX ", line)
                if shutil.which("cuobjdump") and shutil.which("nvdisasm"):
                    sass = subprocess.run(["cuobjdump", "-sass", cubin], capture_output=True, text=True).stdout
                    for line in loop_layouts(sass.splitlines(), SASS_SYNTAX):
                        print("    SASS", line)
                else:
                    print(
                        "    SASS: cuobjdump and nvdisasm not on PATH (pip nvidia-cuda-cuobjdump, nvidia-cuda-nvdisasm)"
                    )


PTX_SYNTAX = dict(
    label=r"^(\$L__\w+):",
    branch=r"\bbra(?:\.uni)?\s+(\$L__\w+);",
    load=r"^\s*ld\.global",
    math=r"^\s*(?:fma\.rn|mul|add|sub)(?:\.rn)?\.f32",
)
SASS_SYNTAX = dict(
    label=r"^\s*/\*([0-9a-f]{4,})\*/",  # every instruction is a target by its address
    branch=r"\bBRA\s+0x([0-9a-f]+)",
    load=r"\bLDG\b",
    math=r"\b(?:FFMA|FMUL|FADD)\b",
)


def loop_layouts(lines: list[str], syntax: dict, min_loads: int = 20) -> list[str]:
    """Per loop (a branch back to an earlier label) of at least ``min_loads`` global loads: its loads
    and f32 arithmetic per tenth of its body, and how many loads come before its first f32 operation
    (the unroll-2 group loop: are the second element's loads issued before the first's arithmetic?)."""
    targets, out = {}, []
    for i, line in enumerate(lines):
        m = re.match(syntax["label"], line)
        if m:
            key = m.group(1)
            targets[int(key, 16) if syntax is SASS_SYNTAX else key] = i
    for i, line in enumerate(lines):
        m = re.search(syntax["branch"], line)
        if not m:
            continue
        key = int(m.group(1), 16) if syntax is SASS_SYNTAX else m.group(1)
        start = targets.get(key)
        if start is None or start >= i:
            continue
        body = [line for line in lines[start : i + 1] if not (syntax is SASS_SYNTAX and "/*" not in line)]
        loads = [k for k, line in enumerate(body) if re.search(syntax["load"], line)]
        math = [k for k, line in enumerate(body) if re.search(syntax["math"], line)]
        branches = sum(bool(re.search(syntax["branch"], line)) for line in body)
        if len(loads) < min_loads:
            continue
        n = len(body)
        tenth = [[sum(b * n / 10 <= k < (b + 1) * n / 10 for k in ks) for b in range(10)] for ks in (loads, math)]
        tenths = " ".join(f"{a}/{b}" for a, b in zip(*tenth, strict=True))
        before = sum(k < math[0] for k in loads) if math else len(loads)
        out.append(
            f"loop of {n} lines, {branches} branches: {len(loads)} loads, {before} before its first f32 op; "
            f"loads/f32 ops a tenth: {tenths}"
        )
    return out


if __name__ == "__main__":
    main()
