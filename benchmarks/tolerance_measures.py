"""Which convergence measure tracks the float64 position error: relative residual or relative loss.

On the ``soft_cube_drop`` trajectory (driven at tolerance 1e-5), selected steps are solved again
sweep by sweep from the same start (40 sweeps, no velocity history); after each sweep the
record's measures are compared with the mass-weighted RMS distance [m] to the float64 reference
of that step. For a stopping rule "stop at the first sweep whose measure ≤ τ", each τ gives a
worst step error and a sweep count: the better measure reaches a given worst error with fewer
sweeps and maps τ to the error predictably.

    python benchmarks/tolerance_measures.py
"""

import numpy as np
import warp as wp

import newton_vbd
from newton_vbd import reference
from newton_vbd.apps import scenes
from newton_vbd.apps import tolerance as study

wp.config.quiet = True
SWEEPS = 40


def measure_rows():
    scene = scenes.soft_cube_drop()
    model, pipeline, contacts = study.build(scene)
    driver = newton_vbd.SolverVBD(model, iterations=200, tolerance=1e-5)
    probe = newton_vbd.SolverVBD(model, iterations=SWEEPS, track_convergence=True)
    s0, s1, p1 = model.state(), model.state(), model.state()
    mass = model.particle_mass.numpy().astype(np.float64)
    rows = []
    for k in range(scene.steps):
        pipeline.collide(s0, contacts)
        if k % 4 == 0 or 8 <= k <= 24:  # every 4th step, and every step around the impact
            particles = probe.particles
            particles.initialize(s0, p1, contacts, scene.dt)
            xs = [p1.particle_q.numpy().astype(np.float64)]
            for n in range(SWEEPS):
                particles.iterate(n, s0, p1, scene.dt)
                xs.append(p1.particle_q.numpy().astype(np.float64))
            rec = particles.record.numpy()
            problem = reference.StepProblem.from_model(
                model, s0, scene.dt, contacts=reference.ShapeContacts.from_solver(probe)
            )
            x_star = reference.solve(problem).x
            for n in range(1, SWEEPS + 1):
                err = study.rms_error(mass, xs[n], x_star, problem.free)
                residual = np.sqrt(rec[n, 1] / rec[0, 1])
                loss = (rec[n - 1, 0] - rec[n, 0]) / max(rec[0, 0] - rec[n, 0], 1e-300)
                rows.append((k, n, err, residual, loss, np.sqrt(rec[n, 1]) <= np.sqrt(rec[n, 2])))
        driver.step(s0, s1, None, contacts, scene.dt)
        s0, s1 = s1, s0
    return np.array(rows)


def stopping(rows, column, tau):
    worst, total = 0.0, 0
    for k in np.unique(rows[:, 0]):
        r = rows[rows[:, 0] == k]
        done = (r[:, column] <= tau) | (r[:, 5] > 0)
        n = int(np.argmax(done)) if done.any() else len(r) - 1
        worst, total = max(worst, r[n, 2]), total + n + 1
    return worst, total


def main():
    rows = measure_rows()
    print("| τ | residual: worst error [m] | sweeps | loss: worst error [m] | sweeps |")
    print("|---|---|---|---|---|")
    for tau in (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 1e-5, 1e-6):
        (we, wn), (le, ln) = stopping(rows, 3, tau), stopping(rows, 4, tau)
        print(f"| {tau:g} | {we:.2e} | {wn} | {le:.2e} | {ln} |")
    steps = np.unique(rows[:, 0])
    print("\n| fixed sweeps | worst error [m] | sweeps |\n|---|---|---|")
    for n in (1, 2, 4, 8, 16, 24, 32):
        worst = max(rows[(rows[:, 0] == k) & (rows[:, 1] == n)][0, 2] for k in steps)
        print(f"| {n} | {worst:.2e} | {n * len(steps)} |")


if __name__ == "__main__":
    main()
