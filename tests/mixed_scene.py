"""The tests' small mixed scene: a 2×2×2-cell soft cube dropped onto the ground beside a 4×3 cloth
hanging by its left edge (triangles, bending and springs), contacts on (ke 1e4, kd 10, μ 0.5)."""

import newton
import warp as wp

from newton_vbd.apps import scenes


def cube_and_cloth(*, density: float, k_mu: float, k_lambda: float, k_damp: float, vel) -> newton.ModelBuilder:
    """The builder (not finalized), the cube's material and velocity as given."""
    b = newton.ModelBuilder()
    cfg = b.default_shape_cfg.copy()
    cfg.ke, cfg.kd, cfg.mu = 1.0e4, 10.0, 0.5
    b.add_ground_plane(cfg=cfg)
    scenes.add_soft_cube(
        b, (0.0, 0.0, 0.004), 0.1, 2, density=density, k_mu=k_mu, k_lambda=k_lambda, k_damp=k_damp, vel=vel
    )
    b.add_cloth_grid(
        pos=wp.vec3(0.3, 0.0, 0.5),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=4,
        dim_y=3,
        cell_x=0.05,
        cell_y=0.05,
        mass=0.01,
        fix_left=True,
        tri_ke=1.0e3,
        tri_ka=1.0e3,
        tri_kd=1.0e-2,
        edge_ke=1.0,
        edge_kd=1.0e-3,
        add_springs=True,
        spring_ke=1.0e3,
        spring_kd=1.0e-2,
        particle_radius=0.01,
    )
    return b


def finalize(b: newton.ModelBuilder):
    """The CPU model with the contacts' soft parameters as the shapes'."""
    model = b.finalize("cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = 1.0e4, 10.0, 0.5
    return model
