"""diffsim_cloth's cloth under ours, Newton's SolverVBD and SolverSemiImplicit, drag and lift off (issue 31).

    python benchmarks/diffsim_cloth_peer.py [--steps 1920] [--lift 0 --drag 0 --ke 1e4 --kd 100]

Newton's ``example_diffsim_cloth`` builds its 17×17 cloth (tri_ke = tri_ka = 1e4, tri_kd = 100, mass 1
a particle, thrown at (0, 0.1, 0.1) m/s) for SolverSemiImplicit and steps it at h = 1/960 s. Ours in its
place fails the example's ``loss < 300`` at the harness's frames (benchmarks/RESULTS.md). This runs the
same cloth, without the aerodynamic terms Newton's SolverVBD does not model, through both VBD solvers
and through SolverSemiImplicit, and prints how far apart they end: whether the difference from
SolverSemiImplicit is VBD's physics (its damping k_d/h · H) or ours alone.
"""

from __future__ import annotations

import argparse

import newton
import numpy as np
import warp as wp

import newton_vbd


def cloth(lift: float = 0.0, drag: float = 0.0, ke: float = 1.0e4, kd: float = 100.0) -> newton.Model:
    """The example's cloth (its ``add_cloth_grid`` call), by default with tri_lift = tri_drag = 0, colored,
    on the CPU."""
    scene = newton.ModelBuilder()
    scene.default_particle_radius = 0.01
    scene.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 0.0),
        vel=wp.vec3(0.0, 0.1, 0.1),
        rot=wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), -wp.pi * 0.75),
        dim_x=16,
        dim_y=16,
        cell_x=1.0 / 16,
        cell_y=1.0 / 16,
        mass=1.0,
        tri_ke=ke,
        tri_ka=ke,
        tri_kd=kd,
        tri_lift=lift,
        tri_drag=drag,
    )
    scene.color(include_bending=True)
    return scene.finalize("cpu")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1920, help="steps of h = 1/960 s (1,920: the example's 2 s)")
    parser.add_argument("--lift", type=float, default=0.0, help="tri_lift (the example's: 10)")
    parser.add_argument("--drag", type=float, default=0.0, help="tri_drag (the example's: 5)")
    parser.add_argument("--ke", type=float, default=1.0e4, help="tri_ke = tri_ka (the example's: 1e4)")
    parser.add_argument("--kd", type=float, default=100.0, help="tri_kd (the example's: 100)")
    args = parser.parse_args()
    wp.config.quiet = True
    dt = 1.0 / 960.0
    final = {}
    solvers = (
        ("ours", newton_vbd.SolverVBD),
        ("Newton's SolverVBD", newton.solvers.SolverVBD),
        ("Newton's SolverSemiImplicit", newton.solvers.SolverSemiImplicit),  # the example's own
    )
    if args.lift or args.drag:  # Newton's SolverVBD ignores tri_lift and tri_drag
        solvers = solvers[:1] + solvers[2:]
    for name, make in solvers:
        model = cloth(args.lift, args.drag, args.ke, args.kd)
        solver = make(model)
        s0, s1 = model.state(), model.state()
        for _ in range(args.steps):
            s0.clear_forces()
            solver.step(s0, s1, None, None, dt)
            s0, s1 = s1, s0
        final[name] = s0.particle_q.numpy().astype(np.float64)
        moved = np.abs(final[name] - model.particle_q.numpy()).max()
        print(f"{name}: centre of mass {np.round(final[name].mean(axis=0), 5)} m, largest move {moved:.4f} m")
    names = list(final)
    for a, b in ((0, 1), (0, 2), (1, 2)) if len(names) == 3 else ((0, 1),):
        gap = np.abs(final[names[a]] - final[names[b]]).max()
        print(f"after {args.steps} steps ({args.steps * dt:.3f} s): {names[a]} against {names[b]}: at most {gap:.2e} m")


if __name__ == "__main__":
    main()
