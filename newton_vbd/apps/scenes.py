"""Scenes generated in code, small by default and scalable by a size argument.

Each function returns a :class:`Scene`: a Newton ``ModelBuilder`` ready to finalize plus the
step settings the scene is meant for, and optionally a function that prepares the initial
state (e.g. the stretched body of stretch-and-release). The paper figure each one follows is
named in its docstring. SI units, z up, gravity −9.81 m/s² unless a scene says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from ..coloring import color

BEAM_STIFFNESS = {"soft": 1.0e5, "medium": 1.0e6, "stiff": 1.0e7}
"""Young's moduli [Pa] of the three beams of paper Fig. 13."""


def lame(young: float, poisson: float) -> tuple[float, float]:
    """Lamé parameters (μ, λ) [Pa] from Young's modulus [Pa] and Poisson's ratio."""
    mu = young / (2.0 * (1.0 + poisson))
    lam = young * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
    return mu, lam


@dataclass
class Scene:
    """A scene: its builder, the step it is meant for, and an optional initial-state edit."""

    name: str
    builder: newton.ModelBuilder
    dt: float
    """Step size [s] (one substep)."""
    substeps: int = 1
    iterations: int = 10
    prepare_state: Callable[[newton.Model, newton.State], None] | None = None
    """Edits the initial state in place after ``model.state()`` (e.g. a pre-stretch)."""
    description: str = ""
    soft_contact: tuple[float, float, float] | None = None
    """(``soft_contact_ke`` [N/m], ``soft_contact_kd`` [N·s/m], ``soft_contact_mu``) of the model;
    not ``None`` marks a contact scene, stepped with Newton's ``CollisionPipeline``."""
    drive: Callable[[newton.State, float], None] | None = None
    """Prescribes kinematic bodies before the step starting at time t [s] (``body_q``, ``body_qd``)."""
    steps: int = 0
    """Steps of the scene's trajectory (contact scenes)."""

    def finalize(self, device=None) -> newton.Model:
        model = self.builder.finalize(device=device)
        if self.soft_contact is not None:
            model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = self.soft_contact
        return model

    def initial_state(self, model: newton.Model) -> newton.State:
        state = model.state()
        if self.prepare_state is not None:
            self.prepare_state(model, state)
        return state


def beam(size: int = 1, stiffness: str = "medium", poisson: float = 0.3, damping: float = 0.0) -> Scene:
    """Cantilever of Neo-Hookean tets sagging under gravity (paper Fig. 13).

    1 m × 0.2 m × 0.2 m, the x = 0 face fixed, 10·size cells along x and 2·size across.
    ``stiffness`` is ``"soft"``, ``"medium"`` or
    ``"stiff"`` (Young's modulus 1e5, 1e6, 1e7 Pa), density 1000 kg/m³.
    """
    mu, lam = lame(BEAM_STIFFNESS[stiffness], poisson)
    n = 2 * size
    builder = newton.ModelBuilder()
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=5 * n,
        dim_y=n,
        dim_z=n,
        cell_x=1.0 / (5 * n),
        cell_y=0.2 / n,
        cell_z=0.2 / n,
        density=1000.0,
        k_mu=mu,
        k_lambda=lam,
        k_damp=damping,
        fix_left=True,
    )
    return Scene(
        f"beam_{stiffness}",
        builder,
        dt=1.0 / 60.0,
        substeps=1,
        iterations=20,
        description=f"cantilever, E = {BEAM_STIFFNESS[stiffness]:.0e} Pa, {5 * n}×{n}×{n} cells",
    )


def stretch_release(size: int = 1, stiffer: float = 1.0, stretch: float = 1.5) -> Scene:
    """A tet block pre-stretched along x and released: one large step h = 33 ms (paper Fig. 17).

    0.4 m × 0.2 m × 0.2 m, E = 1e5 Pa × ``stiffer``, no gravity and nothing fixed, so the
    step is pure elastic recoil. The initial state scales the rest shape by ``stretch`` in x
    and by 1/√stretch across (the fixed vertices that held it are gone at release).
    """
    mu, lam = lame(1.0e5 * stiffer, 0.3)
    n = 2 * size
    builder = newton.ModelBuilder(gravity=wp.vec3(0.0, 0.0, 0.0))
    builder.add_soft_grid(
        pos=wp.vec3(-0.2, -0.1, 0.9),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=2 * n,
        dim_y=n,
        dim_z=n,
        cell_x=0.4 / (2 * n),
        cell_y=0.2 / n,
        cell_z=0.2 / n,
        density=1000.0,
        k_mu=mu,
        k_lambda=lam,
        k_damp=0.0,
    )

    def prepare(model: newton.Model, state: newton.State) -> None:
        q = model.particle_q.numpy()
        center = q.mean(axis=0)
        scale = np.array([stretch, 1.0 / np.sqrt(stretch), 1.0 / np.sqrt(stretch)])
        state.particle_q.assign(((q - center) * scale + center).astype(np.float32))

    name = "stretch_release" + ("" if stiffer == 1.0 else f"_x{stiffer:g}")
    return Scene(
        name,
        builder,
        dt=1.0 / 30.0,
        substeps=1,
        iterations=50,
        prepare_state=prepare,
        description=f"stretched {stretch}× and released, E = {1e5 * stiffer:.0e} Pa, h = 33 ms",
    )


def stretched_beam(cells: int = 3, stiffer: float = 1.0, stretch: float = 1.3, side: float = 0.3) -> Scene:
    """A cantilever released from a stretch (issue 18's beam): one step h = 33 ms, no gravity.

    4·side × side × side (1.2 m × 0.3 m × 0.3 m at the default; issue 30's bar: ``side=1``) of
    4·cells × cells × cells Neo-Hookean cells (12×3×3 at the default),
    μ = 1e5 Pa and λ = 1e6 Pa times ``stiffer``, density 1000 kg/m³, the x = 0 face fixed; the
    initial state stretches x by ``stretch`` away from the fixed face. Gauss–Seidel needs
    hundreds of sweeps for the 10× stiffer one: the recoil is the smoothest mode of the beam.
    """
    builder = newton.ModelBuilder(gravity=wp.vec3(0.0, 0.0, 0.0))
    cell = side / cells
    builder.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=4 * cells,
        dim_y=cells,
        dim_z=cells,
        cell_x=cell,
        cell_y=cell,
        cell_z=cell,
        density=1000.0,
        k_mu=1.0e5 * stiffer,
        k_lambda=1.0e6 * stiffer,
        k_damp=0.0,
        fix_left=True,
    )

    def prepare(model: newton.Model, state: newton.State) -> None:
        q = model.particle_q.numpy()
        q[:, 0] *= stretch  # the fixed face is x = 0
        state.particle_q.assign(q.astype(np.float32))

    name = "stretched_beam" + ("" if stiffer == 1.0 else f"_x{stiffer:g}") + ("" if side == 0.3 else f"_side{side:g}")
    return Scene(
        name,
        builder,
        dt=1.0 / 30.0,
        substeps=1,
        iterations=50,
        prepare_state=prepare,
        description=f"{4 * cells}×{cells}×{cells} cantilever released from {stretch}× stretch, "
        f"μ = {1e5 * stiffer:.0e} Pa",
    )


def stretched_cloth(cells: int = 64, stretch: float = 1.1, side: float = 1.0, bump: float = 0.0) -> Scene:
    """Issue 30's cloth family: a square cloth released from an in-plane stretch, one step h = 33 ms,
    no gravity (the bar's cloth counterpart, :func:`stretched_beam`).

    ``cells`` × ``cells`` cells of Newton's ``add_cloth_grid`` (membrane and dihedral bending), ``side``
    [m] square, the material of :func:`hanging_cloth` (membrane μ = λ = 1e3 Pa, k_d 1e-2, bending
    1e1, 10 kg/m²), the x = 0 edge fixed; the initial state scales both in-plane axes by
    ``stretch`` about the fixed edge's midpoint (the fixed edge too), so the minimizer is unique.
    ``bump`` [m] > 0 lifts it out of its plane by bump · sin(π x / (stretch · side)) cos(π (y/side − ½))
    as well (flat, the step stays in the plane and bending does nothing).
    """
    builder = newton.ModelBuilder(gravity=wp.vec3(0.0, 0.0, 0.0))
    cell = side / cells
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=cells,
        dim_y=cells,
        cell_x=cell,
        cell_y=cell,
        mass=10.0 * cell * cell,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0e1,
        edge_kd=0.0,
        particle_radius=0.5 * cell,
    )

    def prepare(model: newton.Model, state: newton.State) -> None:
        q = model.particle_q.numpy()
        q[:, 0] *= stretch  # the fixed edge is x = 0
        q[:, 1] = 0.5 * side + stretch * (q[:, 1] - 0.5 * side)
        q[:, 2] += bump * np.sin(np.pi * q[:, 0] / (stretch * side)) * np.cos(np.pi * (q[:, 1] / side - 0.5))
        state.particle_q.assign(q.astype(np.float32))

    return Scene(
        f"stretched_cloth_{cells}" + (f"_bump{bump:g}" if bump else ""),
        builder,
        dt=1.0 / 30.0,
        substeps=1,
        iterations=50,
        prepare_state=prepare,
        description=f"{cells}×{cells} cloth released from {stretch}× in-plane stretch"
        + (f" and a {bump} m bump" if bump else "")
        + ", one edge fixed",
    )


def heavy_chain(links: int = 20, mass_ratio: float = 1000.0, stiffness: float = 1.0e8, spacing: float = 0.1) -> Scene:
    """A hanging chain of ``links`` particles, the top fixed, the bottom ``mass_ratio``× heavier (Fig. 21).

    Particles of 1 kg on springs of ``stiffness`` [N/m] and rest length ``spacing`` [m];
    the chain starts at rest length, straight down.
    """
    builder = newton.ModelBuilder()
    for i in range(links):
        mass = 0.0 if i == 0 else (mass_ratio if i == links - 1 else 1.0)
        builder.add_particle(
            pos=wp.vec3(0.0, 0.0, 3.0 - i * spacing), vel=wp.vec3(0.0, 0.0, 0.0), mass=mass, radius=0.01
        )
    for i in range(links - 1):
        builder.add_spring(i, i + 1, stiffness, 0.0, 0)
    return Scene(
        "heavy_chain",
        builder,
        dt=1.0 / 60.0,
        substeps=1,
        iterations=100,
        description=f"{links} particles, end {mass_ratio:g}× heavier, k = {stiffness:.0e} N/m",
    )


def hanging_cloth(size: int = 1, bending: float = 1.0e1, spring_stiffness: float = 0.0) -> Scene:
    """Cloth fixed along one edge hanging under gravity (Newton's cloth_hanging without the ground).

    16·size × 8·size cells of 0.1 m/size, membrane μ = λ = 1e3 Pa, dihedral bending ``bending``.
    ``spring_stiffness`` > 0 [N/m] adds Newton's grid springs (structural, shear, bend) on top of
    the membrane: Newton's SolverXPBD has no triangle constraint, so a cloth it is to hold
    together needs them (as Newton's cloth examples give XPBD).
    """
    builder = newton.ModelBuilder()
    builder.add_cloth_grid(
        pos=wp.vec3(0.0, 0.0, 4.0),
        rot=wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), wp.pi * 0.5),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=16 * size,
        dim_y=8 * size,
        cell_x=0.1 / size,
        cell_y=0.1 / size,
        mass=0.1 / (size * size),
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=bending,
        edge_kd=0.0,
        particle_radius=0.05 / size,
        add_springs=spring_stiffness > 0.0,
        spring_ke=spring_stiffness,
        spring_kd=0.0,
    )
    name = "hanging_cloth" + ("_springs" if spring_stiffness > 0.0 else "")
    return Scene(
        name,
        builder,
        dt=1.0 / 600.0,
        substeps=10,
        iterations=10,
        description=f"{16 * size}×{8 * size} cloth fixed on one edge",
    )


def elastic_pendulum(links: int = 20, length: float = 1.0, stiffness: float = 1.0e7, mass: float = 0.01) -> Scene:
    """A stiff spring chain fixed at one end, released horizontal (the initialization study, Fig. 5).

    Under few iterations per step the initial guess decides how it moves: ``"previous"`` and
    ``"inertia"`` barely fall, ``"inertia_acceleration"`` over-stretches (sags), ``"adaptive"``
    swings with little stretch.
    """
    builder = newton.ModelBuilder()
    spacing = length / links
    for i in range(links + 1):
        builder.add_particle(
            pos=wp.vec3(i * spacing, 0.0, 2.0), vel=wp.vec3(0.0, 0.0, 0.0), mass=0.0 if i == 0 else mass, radius=0.01
        )
    for i in range(links):
        builder.add_spring(i, i + 1, stiffness, 0.0, 0)
    return Scene(
        "elastic_pendulum",
        builder,
        dt=1.0 / 60.0,
        substeps=1,
        iterations=20,
        description=f"{links}-link spring pendulum, k = {stiffness:.0e} N/m, released horizontal",
    )


def add_soft_cube(
    builder: newton.ModelBuilder,
    corner,
    size: float,
    cells: int,
    *,
    density: float,
    k_mu: float,
    k_lambda: float,
    k_damp: float,
    radius: float = 0.005,
    vel=(0.0, 0.0, 0.0),
) -> None:
    """A Neo-Hookean cube of edge ``size`` [m] and cells³ cells, moving at ``vel`` [m/s] (at rest by
    default), lower corner at ``corner``."""
    cell = size / cells
    builder.add_soft_grid(
        pos=wp.vec3(*corner),
        rot=wp.quat_identity(),
        vel=wp.vec3(*vel),
        dim_x=cells,
        dim_y=cells,
        dim_z=cells,
        cell_x=cell,
        cell_y=cell,
        cell_z=cell,
        density=density,
        k_mu=k_mu,
        k_lambda=k_lambda,
        k_damp=k_damp,
        particle_radius=radius,
    )


SHEET_RADIUS, SHEET_BOX_MARGIN, SHEET_BOX = 0.003, 0.005, 0.02
"""[m] particle radius, box shape margin and box half size of :func:`add_boxes_on_pinned_sheet`."""

SHEET_SOFT_CONTACT = (1.0e3, 1.0, 0.8)
"""The model's ``soft_contact_ke``, ``soft_contact_kd``, ``soft_contact_mu`` for that scene."""


def add_boxes_on_pinned_sheet(builder: newton.ModelBuilder, resolution: int = 20, boxes: int = 1) -> list[int]:
    """Newton's vbd_soft_rigid_mix_contact in small: its bag's bottom as a 12 cm cloth sheet of
    ``resolution``² cells pinned along its border at z = 0.3 m (tri_ke 1e5), and ``boxes`` 4 cm boxes of
    density 100 (shape ke 1e3, kd 0.1, mu 0.5) stacked 5 cm apart from 1 cm above it; colored with
    bending. Returns the boxes' bodies; set the model's soft contact to :data:`SHEET_SOFT_CONTACT`."""
    size = 0.12
    builder.add_cloth_grid(
        pos=wp.vec3(-0.5 * size, -0.5 * size, 0.3),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=resolution,
        dim_y=resolution,
        cell_x=size / resolution,
        cell_y=size / resolution,
        mass=0.08 * size * size / (resolution + 1) ** 2,
        fix_left=True,
        fix_right=True,
        fix_top=True,
        fix_bottom=True,
        tri_ke=1e5,
        tri_ka=1e5,
        tri_kd=1e2,
        edge_ke=50.0,
        edge_kd=0.5,
        particle_radius=SHEET_RADIUS,
    )
    cfg = newton.ModelBuilder.ShapeConfig(density=100.0, ke=1e3, kd=0.1, mu=0.5, margin=SHEET_BOX_MARGIN)
    bodies = []
    for i in range(boxes):
        z = 0.3 + SHEET_BOX + 0.01 + 0.05 * i
        bodies.append(builder.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, z), wp.quat_identity())))
        builder.add_shape_box(bodies[-1], hx=SHEET_BOX, hy=SHEET_BOX, hz=SHEET_BOX, cfg=cfg)
    builder.color(include_bending=True)
    return bodies


def _contact_cfg(builder: newton.ModelBuilder, ke: float, kd: float, mu: float):
    cfg = builder.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = ke, kd, mu
    return cfg


def soft_cube_drop(cells: int = 2, height: float = 0.1, seconds: float = 2.0) -> Scene:
    """A soft tet cube (0.1 m, E ≈ 2.5e5 Pa) dropped ``height`` [m] on the ground at 60 Hz: impact, then rest."""
    builder = newton.ModelBuilder()
    contact = (1.0e5, 10.0, 0.5)
    builder.add_ground_plane(cfg=_contact_cfg(builder, *contact))
    add_soft_cube(builder, (0.0, 0.0, height), 0.1, cells, density=1000.0, k_mu=1.0e5, k_lambda=1.0e5, k_damp=1.0e-2)
    return Scene(
        "soft_cube_drop",
        builder,
        dt=1.0 / 60.0,
        iterations=10,
        soft_contact=contact,
        steps=int(round(seconds * 60)),
        description=f"{cells}³-cell soft cube dropped {height} m on the ground",
    )


def squeeze(cells: int = 2, speed: float = 0.05, squeeze_time: float = 0.4, seconds: float = 1.0) -> Scene:
    """A soft cube on the ground squeezed between two kinematic boxes closing at ``speed`` [m/s] each.

    The boxes start touching the cube's sides, close for ``squeeze_time`` [s] (by 2 cm each at
    the defaults, 40 % of the cube's half width), then hold still; friction holds the cube.
    """
    builder = newton.ModelBuilder()
    contact = (1.0e5, 10.0, 0.5)
    cfg = _contact_cfg(builder, *contact)
    builder.add_ground_plane(cfg=cfg)
    size, radius, half = 0.1, 0.005, 0.05
    add_soft_cube(
        builder,
        (-0.5 * size, -0.5 * size, radius),
        size,
        cells,
        density=1000.0,
        k_mu=1.0e5,
        k_lambda=1.0e5,
        k_damp=1.0e-2,
        radius=radius,
    )
    start = 0.5 * size + radius + half
    bodies = []
    for side in (-1.0, 1.0):
        body = builder.add_body(
            xform=wp.transform(wp.vec3(side * start, 0.0, 0.5 * size + radius), wp.quat_identity()), is_kinematic=True
        )
        builder.add_shape_box(body, hx=half, hy=0.1, hz=0.1, cfg=cfg)
        bodies.append(side)

    def drive(state: newton.State, t: float) -> None:
        closing = t < squeeze_time - 1e-9
        travel = speed * min(t, squeeze_time)
        q = [
            wp.transform(wp.vec3(side * (start - travel), 0.0, 0.5 * size + radius), wp.quat_identity())
            for side in bodies
        ]
        qd = [wp.spatial_vector(-side * speed if closing else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for side in bodies]
        state.body_q.assign(q)
        state.body_qd.assign(qd)

    return Scene(
        "squeeze",
        builder,
        dt=1.0 / 60.0,
        iterations=10,
        soft_contact=contact,
        drive=drive,
        steps=int(round(seconds * 60)),
        description=f"{cells}³-cell soft cube squeezed by two kinematic boxes at {speed} m/s",
    )


def cloth_on_sphere(cells: int = 10, seconds: float = 1.0) -> Scene:
    """A 0.5 m cloth (``cells``² cells) dropped 5 cm onto a sphere of radius 0.15 m at 60 Hz: it drapes."""
    builder = newton.ModelBuilder()
    contact = (1.0e4, 1.0, 0.5)
    builder.add_shape_sphere(body=-1, xform=wp.transform_identity(), radius=0.15, cfg=_contact_cfg(builder, *contact))
    cell = 0.5 / cells
    builder.add_cloth_grid(
        pos=wp.vec3(-0.25, -0.25, 0.2),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0),
        dim_x=cells,
        dim_y=cells,
        cell_x=cell,
        cell_y=cell,
        mass=0.01 * (10.0 / cells) ** 2,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0e-3,
        edge_kd=0.0,
        particle_radius=0.01,
    )
    return Scene(
        "cloth_on_sphere",
        builder,
        dt=1.0 / 60.0,
        iterations=10,
        soft_contact=contact,
        steps=int(round(seconds * 60)),
        description=f"{cells}×{cells} cloth draped on a sphere",
    )


# ---- Particles coupled to a dynamic box (issue 31 stage B: tests/test_coupled_gradients.py,
#      benchmarks/coupled_adjoint.py)

PAD_ATTACHMENT = (300.0, 0.5)
"""The pad's soft attachments: stiffness [N/m], damping [N·s/m] (it hangs ~1 mm off its anchors under
1 g of relative load)."""
PAD_TWIST = (0.1, -0.05, 0.2, 0.3, -0.2, 0.4)  # the free box's (v [m/s], ω [rad/s]) at the start
# The jointed pads' position drives: (ke, kd, target) [N/m, N·s/m, m] or [N·m/rad, N·m·s/rad, rad].
PAD_DRIVES = {"slider": (60.0, 2.0, 0.03), "hinge": (5.0, 0.2, 0.1)}
PAD_PIVOT = 0.25  # [m] the hinge's axis above the box's COM
PAD_TWISTS = {
    "slider": (0.2, 0.0, 0.0, 0.0, 0.0, 0.0),
    "hinge": (-PAD_PIVOT, 0.0, 0.0, 0.0, 1.0, 0.0),
}  # along the joint


def attached_pad(
    cells: int = 2, stiffness: float = PAD_ATTACHMENT[0], joint: str | None = None, density: float = 500.0
) -> newton.ModelBuilder:
    """A ``cells``×``cells``×1-cell tet pad whose bottom layer is softly attached to a box: free
    (``joint`` None), on a prismatic joint along x to the world ("slider", a gripper's finger) or
    hanging from a hinge about y ``PAD_PIVOT`` above it ("hinge"), position-driven."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    pose = wp.transform((0.025 * cells, 0.025 * cells, 0.95), wp.quat_identity())
    add = b.add_link if joint else b.add_body  # add_body: a free joint
    box = add(xform=pose, mass=0.5, inertia=wp.mat33(np.diag([2.0e-3, 2.0e-3, 3.0e-3])), lock_inertia=True)
    b.body_qd[box] = PAD_TWISTS[joint] if joint else PAD_TWIST
    if joint:
        ke, kd, _ = PAD_DRIVES[joint]
        drive = {"target_ke": ke, "target_kd": kd, "actuator_mode": newton.JointTargetMode.POSITION}
        if joint == "slider":
            j = b.add_joint_prismatic(-1, box, axis=(1.0, 0.0, 0.0), parent_xform=pose, **drive)
        else:
            pivot = wp.vec3(0.0, 0.0, PAD_PIVOT)
            j = b.add_joint_revolute(
                -1,
                box,
                axis=(0.0, 1.0, 0.0),
                parent_xform=wp.transform(wp.transform_get_translation(pose) + pivot, wp.quat_identity()),
                child_xform=wp.transform(pivot, wp.quat_identity()),
                **drive,
            )
        b.add_articulation([j])
    b.add_soft_grid(
        pos=wp.vec3(0.0, 0.0, 1.0),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.3),
        dim_x=cells,
        dim_y=cells,
        dim_z=1,
        cell_x=0.05,
        cell_y=0.05,
        cell_z=0.05,
        density=density,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=1.0e-2,
    )
    q = np.array(b.particle_q)
    X_inv = wp.transform_inverse(b.body_q[box])
    for p in np.flatnonzero(q[:, 2] < 1.0 + 1.0e-6):
        local = wp.transform_point(X_inv, wp.vec3(*q[p]))
        b.add_attachment_particle_body(int(p), box, body_point=local, stiffness=stiffness, damping=PAD_ATTACHMENT[1])
    b.color()
    return b


CUBE_CONTACT_KE, CUBE_CONTACT_MU, CUBE_RADIUS = 1.0e4, 0.5, 0.005
CUBE_PUSH = 70.0  # [N] up on the 2 kg box under the 1 kg cube: the 9 contacts stay pressed (d ≥ 3e-5 m, measured)
CUBE_SLIDE = (2.0, 0.0, 0.3, 0.0, 0.0, 0.2)  # the box's twist: it slides under the cube (friction slides too)


def cube_on_box() -> newton.ModelBuilder:
    """A 27-particle soft cube on a free 2 kg box that slides and turns under it (``CUBE_SLIDE``); pushed
    up by ``CUBE_PUSH`` (``body_f``, the caller's) its 9 body–particle contacts stay pressed."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = CUBE_CONTACT_KE, 0.0, CUBE_CONTACT_MU
    box = b.add_body(
        xform=wp.transform((0.0, 0.0, 0.9), wp.quat_identity()),
        mass=2.0,
        inertia=wp.mat33(np.diag([0.01, 0.01, 0.015])),
        lock_inertia=True,
    )
    b.add_shape_box(box, hx=0.1, hy=0.1, hz=0.05, cfg=cfg)
    b.body_qd[box] = CUBE_SLIDE
    add_soft_cube(
        b,
        (-0.05, -0.05, 0.95 + CUBE_RADIUS - 1.0e-3),
        0.1,
        2,
        density=1000.0,
        k_mu=2.0e4,
        k_lambda=5.0e4,
        k_damp=1.0e-2,
        radius=CUBE_RADIUS,
    )
    b.color()
    return b


# ---- A two-finger gripper, all bodies ours (issue 31 item 4: examples/example_grasp_optimize.py)

GRIP_DT, GRIP_ITERATIONS = 1.0 / 60.0, 200
"""The gripper's step [s] and VBD sweeps per step."""
GRIP_CUBE_SIZE, GRIP_CUBE_CELLS, GRIP_CUBE_RADIUS = 0.06, 3, 0.004
"""[m] the soft cube's edge, its cells a side (3: 64 particles, 162 tets), its particles' contact radius [m]."""
GRIP_CUBE_DENSITY, GRIP_YOUNG, GRIP_POISSON, GRIP_DAMP = 1000.0, 3.0e4, 0.3, 1.0e-2
"""The cube's material: density [kg/m³] (0.216 kg), Young's modulus [Pa], Poisson's ratio, k_damp."""
GRIP_CONTACT_KE, GRIP_CONTACT_KD = 1.0e4, 0.0
"""Contact stiffness [N/m] and damping [N·s/m] of every shape and of the model's particle side."""
GRIP_MU, GRIP_GROUND_MU = 0.8, 0.5
"""Friction coefficients: the fingers' and the model's particle side (μ = √(0.8 · 0.8)), the ground's
(μ = √(0.8 · 0.5))."""
GRIP_PALM_MASS, GRIP_FINGER_MASS = 0.5, 0.1
"""[kg] the palm (carriage) and each finger."""
GRIP_FINGER_HALF = (0.01, 0.04, 0.025)
"""[m] the finger boxes' half extents (x: the closing axis; they span the cube's 6 cm face in y)."""
GRIP_CLEARANCE = 0.005
"""[m] each finger's gap to the cube's particles' contact surface at the start (open)."""
GRIP_PALM_HEIGHT = 0.12
"""[m] the palm's height above the table at the start."""
GRIP_LIFT_DRIVE = (2.0e4, 50.0)
"""The lift's position drive (ke [N/m], kd [N·s/m]): the 0.7 kg carriage sags 0.34 mm under gravity."""
GRIP_FINGER_DRIVE = (300.0, 5.0)
"""Each finger's position drive (ke [N/m], kd [N·s/m]): squeezing the cube by target − q ≈ 5 mm is 1.5 N."""
GRIP_LIFT_JOINT, GRIP_FINGER_JOINTS = 0, (1, 2)
"""Joint indices (= their DoF indices in ``Control.joint_target_q``, one DoF each): the palm's prismatic z
to the world, the fingers' prismatic x to the palm (left +x, right −x: a positive coordinate closes both)."""
GRIP_PALM, GRIP_FINGERS = 0, (1, 2)
"""Body indices: the palm and the two fingers (left at −x, right at +x)."""
GRIP_TOUCH = GRIP_CLEARANCE
"""[m] the finger coordinate at which a finger touches the cube's contact surface (q = 0 is open)."""


def gripper(
    cells: int = GRIP_CUBE_CELLS,
    young: float = GRIP_YOUNG,
    mu: float = GRIP_MU,
    finger_drive: tuple[float, float] = GRIP_FINGER_DRIVE,
    lift_drive: tuple[float, float] = GRIP_LIFT_DRIVE,
) -> Scene:
    """A two-finger gripper over a soft cube on a table, every body ours (no MuJoCo).

    A palm (carriage, ``GRIP_PALM_MASS``) on a prismatic z joint to the world with a position drive
    (the lift, joint ``GRIP_LIFT_JOINT``), two finger boxes (``GRIP_FINGER_HALF``) on prismatic x
    joints to the palm with position drives (the closing, ``GRIP_FINGER_JOINTS``; a positive
    coordinate moves a finger toward the cube, 0 is open with ``GRIP_CLEARANCE`` to the cube), around a
    ``GRIP_CUBE_SIZE`` Neo-Hookean tet cube of cells³ cells (density ``GRIP_CUBE_DENSITY``, Young's
    modulus ``young``, ν ``GRIP_POISSON``) resting on a ground plane (the table). The fingers touch the
    cube only (their shapes collide with particles, not with shapes: no body–body contacts), with
    friction √(``mu`` · ``mu``) against the particles; the ground's is √(``mu`` · ``GRIP_GROUND_MU``).
    The cube's particles start ``GRIP_CUBE_RADIUS`` above the table (touching). The palm has no shape
    that collides. Step ``GRIP_DT``, ``GRIP_ITERATIONS`` sweeps; the Scene's ``soft_contact`` sets the
    model's particle side (ke, kd, μ). Drive the joints through ``Control.joint_target_q`` (3 DoFs).
    """
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
    ground = b.default_shape_cfg.copy()
    ground.ke, ground.kd, ground.mu = GRIP_CONTACT_KE, GRIP_CONTACT_KD, GRIP_GROUND_MU
    b.add_ground_plane(cfg=ground)
    half = 0.5 * GRIP_CUBE_SIZE
    k_mu, k_lambda = lame(young, GRIP_POISSON)
    add_soft_cube(
        b,
        (-half, -half, GRIP_CUBE_RADIUS),
        GRIP_CUBE_SIZE,
        cells,
        density=GRIP_CUBE_DENSITY,
        k_mu=k_mu,
        k_lambda=k_lambda,
        k_damp=GRIP_DAMP,
        radius=GRIP_CUBE_RADIUS,
    )
    palm_pose = wp.transform((0.0, 0.0, GRIP_PALM_HEIGHT), wp.quat_identity())
    palm = b.add_link(
        xform=palm_pose, mass=GRIP_PALM_MASS, inertia=wp.mat33(np.diag([2.0e-3, 2.0e-3, 2.0e-3])), lock_inertia=True
    )
    visual = b.default_shape_cfg.copy()
    visual.density, visual.has_shape_collision, visual.has_particle_collision = 0.0, False, False
    b.add_shape_box(
        palm, hx=half + GRIP_CUBE_RADIUS + GRIP_CLEARANCE + 2.0 * GRIP_FINGER_HALF[0], hy=0.02, hz=0.01, cfg=visual
    )
    finger_cfg = b.default_shape_cfg.copy()
    finger_cfg.density, finger_cfg.ke, finger_cfg.kd, finger_cfg.mu = 0.0, GRIP_CONTACT_KE, GRIP_CONTACT_KD, mu
    finger_cfg.margin, finger_cfg.has_shape_collision = 0.0, False
    hx, hy, hz = GRIP_FINGER_HALF
    z = GRIP_CUBE_RADIUS + half  # the fingers' centres at the cube's mid height
    joints = [
        b.add_joint_prismatic(
            -1,
            palm,
            axis=(0.0, 0.0, 1.0),
            parent_xform=palm_pose,
            target_ke=lift_drive[0],
            target_kd=lift_drive[1],
            actuator_mode=newton.JointTargetMode.POSITION,
        )
    ]
    finger_inertia = GRIP_FINGER_MASS / 3.0 * np.array([hy * hy + hz * hz, hx * hx + hz * hz, hx * hx + hy * hy])
    for side in (-1.0, 1.0):
        x = side * (half + GRIP_CUBE_RADIUS + GRIP_CLEARANCE + hx)
        pose = wp.transform((x, 0.0, z), wp.quat_identity())
        finger = b.add_link(
            xform=pose, mass=GRIP_FINGER_MASS, inertia=wp.mat33(np.diag(finger_inertia)), lock_inertia=True
        )
        b.add_shape_box(finger, hx=hx, hy=hy, hz=hz, cfg=finger_cfg)
        joints.append(
            b.add_joint_prismatic(
                palm,
                finger,
                axis=(-side, 0.0, 0.0),
                parent_xform=wp.transform((x, 0.0, z - GRIP_PALM_HEIGHT), wp.quat_identity()),
                target_ke=finger_drive[0],
                target_kd=finger_drive[1],
                actuator_mode=newton.JointTargetMode.POSITION,
            )
        )
    b.add_articulation(joints)
    b.color()
    return Scene(
        "gripper",
        b,
        dt=GRIP_DT,
        iterations=GRIP_ITERATIONS,
        soft_contact=(GRIP_CONTACT_KE, GRIP_CONTACT_KD, mu),
        description=f"two-finger gripper over a {cells}³-cell soft cube (E = {young:.0e} Pa) on a table",
    )


CONTACT_SCENES = {"soft_cube_drop": soft_cube_drop, "squeeze": squeeze, "cloth_on_sphere": cloth_on_sphere}
"""Contact scenes of ``newton-vbd tradeoff --tolerance`` (trajectories with Newton's collision pipeline)."""


SCENES = {
    "beam": beam,
    "stretch_release": stretch_release,
    "stretched_beam": stretched_beam,
    "heavy_chain": heavy_chain,
    "hanging_cloth": hanging_cloth,
    "elastic_pendulum": elastic_pendulum,
}
"""Scene name → factory, for command lines and benchmarks."""


PRESETS: dict[str, Callable[[int], Scene]] = {
    "beam_soft": lambda size: beam(size, "soft"),
    "beam_medium": lambda size: beam(size, "medium"),
    "beam_stiff": lambda size: beam(size, "stiff"),
    "stretch_release": lambda size: stretch_release(size, 1.0),
    "stretch_release_x10": lambda size: stretch_release(size, 10.0),
    "stretched_beam": lambda size: stretched_beam(3 * size),
    "stretched_beam_x10": lambda size: stretched_beam(3 * size, 10.0),
    "stiff_bar": lambda size: stretched_beam(3 * size, 10.0, side=1.0),
    "hanging_cloth": lambda size: hanging_cloth(size),
    "hanging_cloth_springs": lambda size: hanging_cloth(size, spring_stiffness=1.0e3),
    "heavy_chain": lambda size: heavy_chain(links=20 * size),
    "elastic_pendulum": lambda size: elastic_pendulum(links=20 * size),
}
"""Named scene variants for studies, each scaled by one ``size`` (chains: 20·size links):
the three beams of Fig. 13, the soft and 10× stiffer stretch-and-release of Fig. 17, issue 30's
4 × 1 × 1 m bar (μ 1e6 / λ 1e7 Pa, 12·size × 3·size × 3·size cells), the cloth
(with springs, for XPBD), the heavy chain of Fig. 21 and the pendulum of Fig. 5."""


def preset(name: str, size: int = 1) -> Scene:
    """The :data:`PRESETS` scene ``name`` at ``size``; an unknown name raises ``ValueError``."""
    if name not in PRESETS:
        raise ValueError(f"unknown scene {name!r}; choose one of {sorted(PRESETS)}")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"scene size must be an int >= 1, got {size!r}")
    return PRESETS[name](size)


def replicate(scene: Scene, copies: int) -> Scene:
    """``copies`` copies of ``scene``, one Newton world each, colored for VBD.

    The base builder is colored once (:func:`newton_vbd.color`) and its color groups are
    tiled over the copies, which share no element; ``ModelBuilder.replicate`` merges the
    copies in one batched pass. Building a 1M-vertex body cell by cell takes minutes in
    Python, a 10k-vertex body replicated 100 times seconds; the kernels see the same work.
    """
    color(scene.builder)
    base = scene.builder
    n = base.particle_count
    builder = newton.ModelBuilder(gravity=base.gravity)
    builder.replicate(base, copies)
    offsets = np.arange(copies, dtype=np.int64)[:, None] * n
    builder.set_coloring([(offsets + np.asarray(g, dtype=np.int64)).reshape(-1) for g in base.particle_color_groups])

    prepare = None
    if scene.prepare_state is not None:
        # The copies coincide (spacing 0, one world each): each starts as the prepared base.
        base_model = base.finalize(device="cpu")
        base_state = scene.initial_state(base_model)
        start = np.tile(base_state.particle_q.numpy(), (copies, 1))

        def prepare(model: newton.Model, state: newton.State) -> None:
            state.particle_q.assign(start)

    return Scene(
        f"{scene.name}_{copies}copies",
        builder,
        scene.dt,
        scene.substeps,
        scene.iterations,
        prepare,
        f"{copies} copies of: {scene.description}",
    )
