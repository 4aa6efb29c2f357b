"""Gradients (issue 21): backward time per step against forward time per step, memory per recorded
step, and the adjoint solve's method (block-Jacobi CG / BiCGSTAB against colored block Gauss–Seidel).

    python benchmarks/adjoint.py                       # CPU, the table of benchmarks/RESULTS.md
    python benchmarks/adjoint.py --device cuda:0       # the same on a GPU
    python benchmarks/adjoint.py --scenes beam --no-gs

Each scene runs ``--steps`` steps of 1/60 s three ways: plain (the forward alone), inside a
``wp.Tape`` (forward + what the record keeps), and ``tape.backward`` of a loss on the last
positions. The forward converges to ``VBDConfig.tolerance`` (relative residual; the gradient is
that of the converged step), the backward to ``adjoint_tolerance``. Times are the fastest of
``--repeats`` runs after a warm-up (kernels compiled); on CUDA every run synchronizes at its end.
Every rollout starts from ``solver.reset`` (a fresh initial-guess history, as the first one), unless
``--keep-history``: then a rollout's first guess comes from the previous rollout's last step, which
took the hanging cloth's third step to a saddle (H's lowest eigenvalue −7.9) where CG cannot converge.
"""

from __future__ import annotations

import argparse
import time

import newton
import numpy as np
import warp as wp

import newton_vbd

wp.config.quiet = True


def _beam(cells: tuple[int, int, int], device):
    builder = newton.ModelBuilder()
    nx, ny, nz = cells
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=nx,
        dim_y=ny,
        dim_z=nz,
        cell_x=0.4 / nx,
        cell_y=0.1 / ny,
        cell_z=0.1 / nz,
        density=1000.0,
        k_mu=2.0e5,
        k_lambda=5.0e5,
        k_damp=0.0,
        fix_left=True,
    )
    newton_vbd.color(builder)
    return builder.finalize(device=device, requires_grad=True), False


def _cloth(n: int, device):
    builder = newton.ModelBuilder()
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=n,
        dim_y=n,
        cell_x=0.5 / n,
        cell_y=0.5 / n,
        mass=0.5 / (n * n),
        fix_left=True,
        tri_ke=1.0e4,
        tri_ka=1.0e4,
        tri_kd=0.0,
        edge_ke=1.0e-2,
        edge_kd=0.0,
    )
    newton_vbd.color(builder)
    return builder.finalize(device=device, requires_grad=True), False


def _cube_on_ground(n: int, device):
    builder = newton.ModelBuilder()
    builder.add_ground_plane()
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 0.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.5, 0.2, 0.0),
        dim_x=n,
        dim_y=n,
        dim_z=n,
        cell_x=0.2 / n,
        cell_y=0.2 / n,
        cell_z=0.2 / n,
        density=500.0,
        k_mu=1.0e4,
        k_lambda=1.0e4,
        k_damp=0.0,
        particle_radius=0.01,
    )
    newton_vbd.color(builder)
    model = builder.finalize(device=device, requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 0.0, 0.5
    return model, True


def _attached_beam(device):
    """The beam's fixed end replaced by attachments to a kinematic body that moves and turns: its 9
    end particles hard-attached, the far end's 9 soft (k 2e3 N/m, k_d 10 N·s/m)."""
    builder = newton.ModelBuilder()
    nx, ny, nz = 8, 2, 2
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=nx,
        dim_y=ny,
        dim_z=nz,
        cell_x=0.4 / nx,
        cell_y=0.1 / ny,
        cell_z=0.1 / nz,
        density=1000.0,
        k_mu=2.0e5,
        k_lambda=5.0e5,
        k_damp=0.0,
    )
    holder = builder.add_body(
        xform=wp.transform_identity(), mass=1.0, inertia=wp.mat33(np.eye(3)), lock_inertia=True, is_kinematic=True
    )
    builder.body_qd[holder] = (0.2, 0.0, 0.1, 0.0, 0.5, 0.0)
    q = np.array(builder.particle_q)
    for p in np.flatnonzero(q[:, 0] < 1e-6):
        builder.add_attachment_particle_body(int(p), holder, body_point=q[p].tolist(), stiffness=float("inf"))
    for p in np.flatnonzero(q[:, 0] > 0.4 - 1e-6):
        builder.add_attachment_particle_body(int(p), holder, body_point=q[p].tolist(), stiffness=2.0e3, damping=10.0)
    newton_vbd.color(builder)
    return builder.finalize(device=device, requires_grad=True), False


SUBSTEP_ITERATIONS = 40
"""Sweeps per (sub)step of "substepped beam": too few for a step of 1/60 s to reach the tolerance,
so it is redone as substeps (up to 4), each recorded on the tape."""


SCENES = {
    "beam": lambda d: _beam((8, 2, 2), d),
    "attached beam": _attached_beam,
    "substepped beam": lambda d: (*_beam((8, 2, 2), d), {"iterations": SUBSTEP_ITERATIONS, "max_substeps": 4}),
    "large beam": lambda d: _beam((32, 8, 8), d),
    "cloth": lambda d: _cloth(16, d),
    "large cloth": lambda d: _cloth(64, d),
    "cube on ground": lambda d: _cube_on_ground(4, d),
}


@wp.kernel(enable_backward=True)
def _loss(x: wp.array[wp.vec3], w: wp.array[wp.vec3], out: wp.array[float]):
    i = wp.tid()
    wp.atomic_add(out, 0, wp.dot(x[i], w[i]))


def _run(model, collide: bool, config, steps: int, dt: float, taped: bool, backward: bool):
    """(forward s, backward s, solver) of one rollout of ``steps`` steps."""
    device = model.device
    solver = _run.solvers.get(id(model))
    if solver is None:
        solver = _run.solvers[id(model)] = newton_vbd.SolverVBD(model, config=config)
    pipeline = newton.CollisionPipeline(model) if collide else None
    states = [model.state(requires_grad=taped) for _ in range(steps + 1)]
    weights = wp.array(
        np.random.default_rng(0).standard_normal((model.particle_count, 3)).astype(np.float32),
        dtype=wp.vec3,
        device=device,
    )
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=taped)
    contact_sets = [pipeline.contacts() if collide else None for _ in range(steps)]
    tape = wp.Tape() if taped else None
    if not _run.keep_history:  # every rollout from the model's state with a fresh initial-guess history
        solver.reset(states[0], flags=0)
    wp.synchronize_device(device)
    start = time.perf_counter()
    if tape is not None:
        tape.__enter__()
    try:
        for k in range(steps):
            if collide:
                pipeline.collide(states[k], contact_sets[k])
            solver.step(states[k], states[k + 1], None, contact_sets[k], dt)
        wp.launch(
            _loss, dim=model.particle_count, inputs=[states[-1].particle_q, weights], outputs=[loss], device=device
        )
    finally:
        if tape is not None:
            tape.__exit__(None, None, None)
    wp.synchronize_device(device)
    forward = time.perf_counter() - start
    back = 0.0
    if backward:
        start = time.perf_counter()
        tape.backward(loss)
        wp.synchronize_device(device)
        back = time.perf_counter() - start
    return forward, back, solver


_run.solvers = {}
_run.keep_history = False


def _gauss_seidel_hvps(solver, model, dt: float, tolerance: float, max_sweeps: int) -> tuple[int, float]:
    """H products a colored block Gauss–Seidel needs for the last step's adjoint (b = random), to
    ‖b − Hλ‖ ≤ tolerance ‖b‖: λ_c += D_c⁻¹ (b − Hλ)_c color by color, one full H product per color
    (the matrix-free H has no per-color restriction). Returns (products, relative residual)."""
    adjoint = solver.adjoint
    state_in, state_out = model.state(), model.state()
    solver.step(state_in, state_out, None, None, dt)
    rec = adjoint.allocate()
    adjoint.fill(rec, state_in, state_out, dt)
    n = model.particle_count
    rng = np.random.default_rng(1)
    free = model.particle_mass.numpy() > 0.0
    b = rng.standard_normal((n, 3)) * free[:, None]
    blocks = adjoint.diagonal_blocks(rec).numpy().astype(np.float64)
    inv = np.linalg.inv(blocks)
    lam = np.zeros((n, 3))
    p, hp = wp.zeros(n, dtype=wp.vec3, device=model.device), wp.zeros(n, dtype=wp.vec3, device=model.device)
    groups = [g.numpy() for g in solver.particles.color_groups]
    products, bn = 0, np.linalg.norm(b)

    def residual():
        nonlocal products
        p.assign(lam.astype(np.float32))
        adjoint._hessian_product(rec, p, hp)
        products += 1
        return (b - hp.numpy().astype(np.float64)) * free[:, None]

    for _ in range(max_sweeps):
        for group in groups:
            r = residual()
            lam[group] += np.einsum("nij,nj->ni", inv[group], r[group])
        rel = np.linalg.norm(residual()) / bn
        products -= 1  # the check is not part of the method
        if rel <= tolerance:
            break
    return products, rel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--scenes", default="beam,attached beam,substepped beam,cloth,cube on ground,large beam,large cloth"
    )
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tolerance", type=float, default=1.0e-5, help="the forward's VBDConfig.tolerance")
    parser.add_argument("--adjoint-tolerance", type=float, default=1.0e-6)
    parser.add_argument("--no-gs", action="store_true", help="skip the Gauss–Seidel comparison")
    parser.add_argument(
        "--exact-blocks", choices=("auto", "on", "off"), default="auto", help="VBDConfig.adjoint_exact_blocks"
    )
    parser.add_argument(
        "--assemble", choices=("auto", "on", "off", "switch"), default="auto", help="VBDConfig.adjoint_assemble"
    )
    parser.add_argument(
        "--keep-history",
        action="store_true",
        help="start each rollout with the previous rollout's initial-guess history (no solver.reset)",
    )
    args = parser.parse_args()
    _run.keep_history = args.keep_history
    dt = 1.0 / 60.0
    print(
        f"device {args.device}; {args.steps} steps of 1/60 s; tolerances {args.tolerance:g}, {args.adjoint_tolerance:g}"
        + f"; exact diagonal blocks: {args.exact_blocks}; assembled operator: {args.assemble}"
    )
    header = (
        "| scene | particles | forward ms/step | taped forward ms/step | backward ms/step | backward / forward "
        "| adjoint its/step | recorded KiB/step | GS H-products vs Krylov | substeps/step |"
    )
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    config = newton_vbd.VBDConfig(
        iterations=3000,
        tolerance=args.tolerance,
        adjoint_tolerance=args.adjoint_tolerance,
        adjoint_exact_blocks={"auto": None, "on": True, "off": False}[args.exact_blocks],
        adjoint_assemble={"auto": None, "on": True, "off": False, "switch": "switch"}[args.assemble],
    )
    base = config
    for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        model, collide, *overrides = SCENES[name](args.device)
        config = base.replace(**overrides[0]) if overrides else base
        _run.solvers.clear()
        _run(model, collide, config, args.steps, dt, taped=True, backward=True)  # compile
        plain = min(_run(model, collide, config, args.steps, dt, False, False)[0] for _ in range(args.repeats))
        taped, back = np.inf, np.inf
        for _ in range(args.repeats):
            solver = _run.solvers[id(model)]
            before = solver.adjoint.stats["iterations"]
            f, b, solver = _run(model, collide, config, args.steps, dt, True, True)
            its = (solver.adjoint.stats["iterations"] - before) / args.steps
            taped, back = min(taped, f), min(back, b)
        kib = solver.adjoint.last_record_nbytes / 1024.0
        gs = ""
        substeps = solver.solve_stats()["substeps"] if config.max_substeps > 1 else 1
        if not args.no_gs and not collide and config.max_substeps == 1 and model.particle_count <= 2000:
            products, rel = _gauss_seidel_hvps(solver, model, dt, args.adjoint_tolerance, 400)
            gs = f"{products} (rel {rel:.1e}) vs {its:.0f}"
        ms = 1000.0 / args.steps
        print(
            f"| {name} | {model.particle_count} | {plain * ms:.1f} | {taped * ms:.1f} | {back * ms:.1f} | "
            f"{back / plain:.2f} | {its:.0f} | {kib:.0f} | {gs} | {substeps} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
