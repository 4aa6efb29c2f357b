"""Newton's self-contact DAT bound (newton_vbd.truncation) against its closed form."""

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd

GAMMA = 0.85  # Newton's default dat_conservative_bound_relaxation
MIN_SHARE = 0.05  # a side that does not approach keeps 5 % of the gap
H = 1.0e-2  # [s]
GAP = 4.0e-3  # [m] the small triangle's height above the large one at the step start
MARGIN = 2.0e-2  # [m] detection distance: the isotropic bound is ½ γ MARGIN = 8.5 mm


def _triangle_over_triangle(speed: float):
    """A small free triangle GAP above the middle of a large fixed one, moving down at ``speed``."""
    b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    big = [(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (0.0, 1.0, 0.0)]
    small = [(-0.05, -0.05, GAP), (0.05, -0.05, GAP), (0.0, 0.05, GAP)]
    for p in big:
        b.add_particle(pos=wp.vec3(p), vel=wp.vec3(0.0), mass=0.0)
    for p in small:
        b.add_particle(pos=wp.vec3(p), vel=wp.vec3(0.0, 0.0, -speed), mass=0.01)
    b.add_triangle(0, 1, 2, tri_ke=1e3, tri_ka=1e3, tri_kd=0.0)
    b.add_triangle(3, 4, 5, tri_ke=1e3, tri_ka=1e3, tri_kd=0.0)
    b.color()
    return b.finalize("cpu")


def _heights_after_one_step(speed: float, **config):
    model = _triangle_over_triangle(speed)
    solver = newton_vbd.SolverVBD(
        model, iterations=4, self_contact=True, self_contact_radius=1.0e-4, self_contact_margin=MARGIN, **config
    )
    s0, s1 = model.state(), model.state()
    solver.step(s0, s1, None, None, H)
    return s1.particle_q.numpy()[3:, 2], s1.particle_qd.numpy()[3:]


def test_approach_of_a_pair_stops_at_its_share_of_the_gap():
    """8 mm of approach against a 4 mm gap whose other side stays: each vertex keeps its side of the plane
    at 95 % of the gap and may cover γ of that, so the initial guess leaves GAP (1 − 0.95 γ) = 0.77 mm;
    the sweeps, bounded from there (Newton's PRE_POST_INIT reference), close as much of what is left:
    GAP (1 − 0.95 γ)² = 0.15 mm."""
    z, _v = _heights_after_one_step(0.8, self_contact_dat=True, dat_relaxation=GAMMA)
    np.testing.assert_allclose(z, GAP * (1.0 - (1.0 - MIN_SHARE) * GAMMA) ** 2, rtol=1e-3)
    z_free, _v = _heights_after_one_step(0.8)  # without it the initial guess crosses and the contact pushes back
    assert np.abs(z_free - z).min() > 0.1 * z.min()


def test_no_particle_moves_more_than_gamma_margin_in_a_step():
    """Moving up (away from the pair), the isotropic bound applies alone: ½ γ MARGIN for the initial
    guess from xᵗ and ½ γ MARGIN for the sweeps from there, |d| = γ MARGIN, v = |d| / h."""
    z, v = _heights_after_one_step(-5.0, self_contact_dat=True, dat_relaxation=GAMMA)
    cap = 2.0 * 0.5 * GAMMA * MARGIN
    np.testing.assert_allclose(z, GAP + cap, rtol=1e-5)
    np.testing.assert_allclose(v[:, 2], cap / H, rtol=1e-4)


def test_newton_keywords_turn_the_bound_on():
    model = _triangle_over_triangle(0.0)
    on = newton_vbd.SolverVBD(model, particle_enable_self_contact=True, dat_conservative_bound_relaxation=0.5)
    assert on.config.self_contact_dat and on.config.dat_relaxation == 0.5
    assert not on.config.self_contact_jacobi_hessian  # Newton's contact Hessian blocks with it
    ours = newton_vbd.SolverVBD(model, self_contact=True).config
    assert not ours.self_contact_dat and ours.self_contact_jacobi_hessian  # ours: off, Jacobi row sums
    with pytest.raises(ValueError, match=r"dat_conservative_bound_relaxation must be in \(0, 1\)"):
        newton_vbd.SolverVBD(model, particle_enable_self_contact=True, dat_conservative_bound_relaxation=1.0)
