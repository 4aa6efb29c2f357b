"""A target for Nsight Compute (issue 32 item 4: what bounds the 1M tet step): the 1,064,800-vertex tet
cube on the ground (gpu_speed's tets_1m), solver ``argv[1]`` (a gpu_speed SOLVERS / UNROLL_SOLVERS name,
default "ours"), 3 uncaptured steps. On the device, from the repository root:

    ncu -k regex:vbd_block_solve --launch-skip 8 --launch-count 1 --section SpeedOfLight --section Occupancy \
        --section WarpStateStats --section MemoryWorkloadAnalysis --section LaunchStats --section SchedulerStats \
        python benchmarks/ncu_target.py ours_packed_v4_sliced

(benchmarks/gpu/ncu_tets1m_h100_*.txt, RESULTS.md issue 32.)"""

import sys

import newton
import warp as wp

import newton_vbd

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import gpu_speed as G


def main(which: str) -> None:
    scene, model, _ = G.build(lambda: G.cube_scene(21), 100, "cuda:0")
    spec = dict(G.SOLVERS.get(which) or G.UNROLL_SOLVERS[which])
    spec.pop("cls", None)
    solver = newton_vbd.make_solver("newton_vbd", model, iterations=G.ITERATIONS, **spec)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    pipeline.collide(s0, contacts)
    for _ in range(3):
        solver.step(s0, s1, None, contacts, G.CUBE_DT)
        s0, s1 = s1, s0
    wp.synchronize()
    print("done", which)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "ours")
