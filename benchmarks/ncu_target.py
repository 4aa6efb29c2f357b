"""A target for Nsight Compute (issue 32: what bounds a step's block solve): scene ``argv[2]`` (a gpu_speed
``part_cases`` name, default "tets_1m": the 1,064,800-vertex tet cube on the ground; "membrane_8k": the
8,385-vertex membrane cloth whose colors take the lanes), solver ``argv[1]`` (a gpu_speed solver name,
default "ours"; "newton": Newton's SolverVBD), 3 uncaptured steps. On the device, from the repository root:

    ncu -k regex:vbd_block_solve --launch-skip 8 --launch-count 1 --section SpeedOfLight --section Occupancy \
        --section WarpStateStats --section MemoryWorkloadAnalysis --section LaunchStats --section SchedulerStats \
        python benchmarks/ncu_target.py ours_packed_v4_sliced

(benchmarks/gpu/ncu_tets1m_h100_*.txt, RESULTS.md issue 32; Newton's per-color kernel:
``-k regex:solve_elasticity``.)"""

import sys

import newton
import warp as wp

import newton_vbd

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import gpu_speed as G


def main(which: str, case: str) -> None:
    kind, factory, copies = G.part_cases(small=False)[case]
    scene, model, _ = G.build(factory, copies, "cuda:0")
    spec = dict(G.SOLVERS.get(which) or G.UNROLL_SOLVERS.get(which) or G.SPLIT_SOLVERS[which])
    solver = newton_vbd.make_solver(spec.pop("cls"), model, iterations=G.ITERATIONS, **spec)
    collide = kind == "tets+ground"
    pipeline = newton.CollisionPipeline(model) if collide else None
    contacts = pipeline.contacts() if collide else None
    s0 = scene.initial_state(model) if scene.prepare_state else model.state()
    s1 = model.state()
    if collide:
        pipeline.collide(s0, contacts)
    for _ in range(3):
        solver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
    wp.synchronize()
    print("done", which, case)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "ours", sys.argv[2] if len(sys.argv) > 2 else "tets_1m")
