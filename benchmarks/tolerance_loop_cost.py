"""Cost on the CPU of skipping converged sweeps: conditional nodes (ours) against a capture_while loop.

The soft cube of ``soft_cube_drop`` resting on the ground is solved in one sweep; with a cap of
100 sweeps, 99 are skipped on the device. Captured CPU graphs, best of 5 batches:

    python benchmarks/tolerance_loop_cost.py
"""

import time

import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.apps import tolerance as study

wp.config.quiet = True
CAP = 100


def rest_state(model, pipeline, contacts, dt):
    settle = newton_vbd.SolverVBD(model, iterations=20)
    s0, s1 = model.state(), model.state()
    for _ in range(60):
        pipeline.collide(s0, contacts)
        settle.step(s0, s1, None, contacts, dt)
        s0, s1 = s1, s0
    return s0


@wp.kernel
def count_and_cap(cap: int, count: wp.array[wp.int32], active: wp.array[wp.int32], used: wp.array[wp.int32]):
    count[0] += 1
    used[0] = count[0]
    if count[0] >= cap:
        active[0] = 0


def while_solve(solver):
    """_solve with the sweeps as one wp.capture_while loop (valid here: no Chebyshev, no
    self-contact, whose sweeps depend on their index); a timing stand-in, not a solver mode."""
    particles = solver.particles
    count = wp.zeros(1, dtype=wp.int32, device=solver.device)

    def body(state_in, state_out, contacts, dt):
        solver._iterate(0, state_in, state_out, contacts, dt)
        wp.launch(count_and_cap, dim=1, inputs=[CAP, count, particles.active, particles.used], device=solver.device)

    def solve(state_in, state_out, contacts, dt):
        particles.initialize(state_in, state_out, contacts, dt)
        count.zero_()
        wp.capture_while(particles.active, body, state_in=state_in, state_out=state_out, contacts=contacts, dt=dt)
        particles.finalize(state_in, state_out, dt)

    return solve


def time_captured(step, device="cpu", batches=5, count=200):
    step()  # warm-up: modules load outside the capture
    with wp.ScopedCapture(device=device) as capture:
        step()
    wp.capture_launch(capture.graph)
    best = float("inf")
    for _ in range(batches):
        start = time.perf_counter()
        for _ in range(count):
            wp.capture_launch(capture.graph)
        best = min(best, (time.perf_counter() - start) / count)
    return 1e6 * best


def main():
    scene = scenes.soft_cube_drop()
    model, pipeline, contacts = study.build(scene)
    state = rest_state(model, pipeline, contacts, scene.dt)
    pipeline.collide(state, contacts)
    out = model.state()
    fixed1 = newton_vbd.SolverVBD(model, iterations=1)
    cond = newton_vbd.SolverVBD(model, iterations=CAP, tolerance=1e-3)
    loop = newton_vbd.SolverVBD(model, iterations=CAP, tolerance=1e-3)
    loop._solve = while_solve(loop)
    fixed_cap = newton_vbd.SolverVBD(model, iterations=CAP)
    results = {}
    for name, solver in (
        ("fixed 1 sweep", fixed1),
        ("tolerance, conditional nodes", cond),
        ("tolerance, capture_while", loop),
        (f"fixed {CAP} sweeps", fixed_cap),
    ):
        results[name] = time_captured(lambda s=solver: s.step(state, out, None, contacts, scene.dt))
    used = cond.solve_stats()["iterations"], loop.solve_stats()["iterations"]
    print(f"sweeps used at rest (conditional, while): {used}")
    for name, us in results.items():
        print(f"{name:32s} {us:8.1f} µs per captured step")


if __name__ == "__main__":
    main()
