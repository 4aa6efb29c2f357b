"""The multilevel accuracy mode (``VBDConfig.multilevel``, issue 30): a smoothed-aggregation cycle
around the VBD sweep.

Each iteration is one cycle on the step objective G:

    VBD sweep                      (the fine smoother: nonlinear, every vertex's block descent)
    coarse correction d = P e      (linear: Galerkin problem Pᵀ H P e = Pᵀ f, f = −∇G, H the
                                    projected Hessian at x; line-searched on G, so G never rises)
    VBD sweep

**Coarse space** (Vaněk, Mandel, Brezina 1996; what PETSc GAMG and Trilinos ML do for elasticity).
Level 1 aggregates the free vertices (greedy aggregation of the vertex graph, per world, as
:func:`newton_vbd.coarse.aggregate`); each aggregate A carries the six rigid-body modes of its
vertices, a translation t and a linearized rotation θ about its centroid c_A:

    x_i += t_A + θ_A × (x_i − c_A)            (the tentative prolongator P̃, one 3×6 block per vertex)

smoothed once by damped block Jacobi on the step's Hessian, P = (I − ω D⁻¹ H) P̃, so a DOF moves its
aggregate and fades out over the ring around it (a DOF spans an aggregate and its neighbours, never
thousands of vertices). Coarser levels aggregate the aggregates, again with six rigid modes each,
P̃ₗ mapping a parent's (T, Θ) to a child's (T + Θ × (c_child − c_parent), Θ); every operator is
the Galerkin product of the level below, Aₗ₊₁ = Pₗᵀ Aₗ Pₗ (``warp.sparse``), down to a coarsest
problem of at most :data:`COARSEST_DOFS` per world, inverted densely at each rebuild (float64
Gauss–Jordan, one block of lanes per world: :func:`invert_worlds`), so each coarsest solve is a
dense product (:func:`coarsest_solve`). Level 1's problem is solved by CG preconditioned by a V-cycle
over the coarser levels (one damped block-Jacobi sweep down and up), stopped on the device once its
rᵀz has fallen by :data:`LEVEL1_CG_TOLERANCE`² (at most :data:`LEVEL1_CG_ITERATIONS` steps after the
first; the cap's remaining launches test the stop and do nothing: no host read).

**Measured design choices** (``benchmarks/RESULTS.md``, "Issue 30: multilevel"): rigid modes
against translations only and the smoothed against the tentative prolongator (the tentative one's
count grows with the mesh: 16 → 25 cycles to 1e-3 from 208 to 1,225 vertices, smoothed 10 → 10);
the projected Newton–Krylov alternative (issue item 3) needs 2.5× the cycles' work at 1,225
vertices, since the VBD sweep already handles the nonlinearity that makes Newton re-linearize.

**Descent is kept.** The correction's step α starts at the quadratic model's minimizer
(Pᵀf)·e / eᵀ(PᵀHP)e and is halved (:data:`LINE_SEARCH_TRIALS` tries) until G(x + α d) < G(x),
computed as a sum of per-element energy changes in float64; a correction that never decreases G
is dropped. Particle–shape contacts are in the correction (their block in H, force in f, energy
in the trials: :mod:`newton_vbd.multilevel_contacts`); vertices fixed at run time or with other
contact terms this step are held out (their rows of P are 0, and the direction is zeroed on those
held since the last rebuild: :func:`hold_direction`). All of it is launches on
fixed buffers: ``step()`` stays one capturable graph; the hierarchy is rebuilt on the device every
:data:`REBUILD_INTERVAL` iterations (the Hessian, P, every Galerkin product and the coarsest inverse).

**On a GPU** every kernel runs on many threads: a mat-vec with long rows on :data:`MV_LANES` lanes a
row, the coarsest inversion and solve on :data:`COARSEST_LANES` lanes a world, the line search's
sums by chunks with one atomic add per block; the V-cycle's smoothing steps ride on the kernels
before them (``cg_start``, ``cg_step``, the Pᵀ product, ``post_smooth``), so an iteration was about
50 launches with two fixed level-1 CG steps (``benchmarks/RESULTS.md``, "Issue 30: multilevel", for the
count and the profile); the cap of :data:`LEVEL1_CG_ITERATIONS` adds its steps' launches (≈ 9 a step
on three levels), which do nothing past the stop but still cost their latency on a GPU.

The coarse operator holds every elastic kind's Hessian with its corner-pair (off-diagonal) blocks:
tets (the eigen-projected Neo-Hookean of :func:`assemble_tets`), springs, and, through each kind's ``pair_hessian``
(:class:`~newton_vbd.energies.ElementKind`), triangles and bending, PSD approximations: the
Neo-Hookean membrane Gauss–Newton in its plane (the indefinite in-plane part of its area term's
s ∂²J dropped) and exact along its normal with the 2×2 coefficient clamped at its PSD part (the
block solve's normal term, kept only where s > 0, is too stiff out of the plane near rest: a bent
cloth's corrections moved too little), the StVK membrane with its stress S clamped at its PSD part
S₊, both with the damping's Gauss–Newton part, and bending (k + k_d/h) L₀ ∇θ∇θᵀ (the block
solve's). Measured on issue 30's cloth family: benchmarks/RESULTS.md, "Cloth family". Aero (drag
and lift) is smoothed by the fine sweeps only (its term is in G and f, so the line search and the
right-hand side still see it).
"""

import functools

import numpy as np
import scipy.sparse as sp
import warp as wp
from newton import ParticleFlags

from . import coloring
from .coarse import _graph, _held, aggregate  # _held: fixed now or in contact, as for coarse moves
from .energies import ElementKind
from .energies.spring import spring_force_hessian
from .particle_solve import make_lane_force_hessian, scene_kinds
from .types import MODULE_OPTIONS, ElementFlags, Elements, SpringData, TetData

mat36 = wp.types.matrix(shape=(3, 6), dtype=float)
mat63 = wp.types.matrix(shape=(6, 3), dtype=float)
mat66 = wp.types.matrix(shape=(6, 6), dtype=float)
vec6 = wp.types.vector(6, float)

SMOOTHING_OMEGA = 0.5
"""Damped block-Jacobi weight of the prolongator smoothing P = (I − ω D⁻¹ H) P̃. Measured on the
1,225-vertex bar (host prototype): 9 / 13 cycles to 1e-3 / 1e-4 with 0.5, 9 / 14 with 2/3 and with
4/(3 ρ(D⁻¹H)) (ρ from a Lanczos estimate, 0.44 there): a fixed weight needs no eigenvalue estimate."""

REBUILD_INTERVAL = 4
"""Iterations between rebuilds of the hierarchy (Hessian, P, Galerkin products, coarsest inverse) inside a
step. Measured on the 1,225-vertex bar: every 1 or every 4 iterations 10 / 14 cycles to 1e-3 / 1e-4,
once per step 10 / 18."""

COARSEST_DOFS = 108
"""Coarsening stops once every world's level has at most this many DOFs (18 aggregates): its dense
Gauss–Jordan inverse is ≤ 108³ ≈ 1.3·10⁶ updates per rebuild. Measured on issue 30's bars (CPU):
with 300 (the first choice) the 208- and 8,281-vertex bars ended on 114 and 210 DOFs, whose
inverse cost 4 and 26 ms a rebuild (at 208 vertices more than the rest of the step: slower than
fine sweeps with Chebyshev); with 96 the 60,625-vertex bar's last level (17 aggregates, 102 DOFs)
got a fourth level below it and needed 12 / 16 iterations to 1e-3 / 1e-4 instead of 10 / 14. With
108: 10 / 14 (208 v), 8 / 13 (1,225 v), 9 / 13 (8,281 v; 8 / 12 with its 210-DOF coarsest),
10 / 14 (60,625 v)."""

LEVEL1_CG_ITERATIONS = 8
"""The cap of level 1's CG: at most this many steps after the first, each preconditioned by one
V-cycle of the coarser levels, stopped earlier on the device by :data:`LEVEL1_CG_TOLERANCE`.
Measured (CPU, ``benchmarks/RESULTS.md``, "Cloth family"): two fixed steps were as good as an exact
level-1 solve on the bar (10 / 15 cycles to 1e-3 / 1e-4 at 1,225 vertices against 10 / 14; a single
V-cycle 17 / 25) but not on a cloth bent out of its plane (10 / 21 / > 256 cycles to 1e-3 at
64 / 128 / 256 cells); eight fixed steps fixed the cloth (9 at 128, 11 at 256) at 15–32 % more CPU
time an iteration on the bar for no fewer cycles. With the stop at 0.1 the bar takes 2–5 steps
(10 / 8 / 8 cycles to 1e-3 at n = 3 / 6 / 12, ≤ 8 % more CPU time an iteration than two fixed
steps), the bent cloth up to the cap: 9 / 11 cycles to 1e-3 at 128 / 256 cells."""

LEVEL1_CG_TOLERANCE = 0.1
"""Level 1's CG stops once rᵀz ≤ tol² r₀ᵀz₀ (the V-cycle-preconditioned residual down by tol), tested
on the device by every kernel of the steps after (:func:`_cg_stopped`): their launches stay in the
graph and do nothing once it has stopped, so a capped step costs about what its converged steps cost
(on a GPU each skipped launch still costs its latency). 0.2 measured no cheaper on the bar at
n = 12 (1–4 steps), 0.05 dearer (4–6 steps)."""

JACOBI_OMEGA = 0.7
"""Damping of the block-Jacobi smoother of the coarse levels' V-cycle."""

LINE_SEARCH_TRIALS = 4
"""Step lengths tried for a correction: α₀ (the quadratic model's), α₀/2, α₀/4, α₀/8."""

REGULARIZATION = 1.0e-6
"""Relative shift of a coarse diagonal block or the coarsest matrix before it is inverted: a
collinear aggregate's rotation about its own line moves nothing (a 0 eigenvalue)."""

# Device scalars of a correction (float64 sums, cleared once at its start): the model's (Pᵀf)·e and
# eᵀA₁e, the line search's trial changes of G, CG step k's rᵀz (slot _RZ + k) and, after the cap's
# cap + 1 of those, its pᵀAp (a slot per step; the layout per hierarchy: ``_Hierarchy.pap``).
_RE, _EAE = 0, 1
_TRIAL = 2
_RZ = _TRIAL + LINE_SEARCH_TRIALS


# ---------------------------------------------------------------------------------------
# Element Hessians, projected to PSD
# ---------------------------------------------------------------------------------------


@wp.func
def _cofactor(F: wp.mat33) -> wp.mat33:
    """∂J/∂F: columns f1×f2, f2×f0, f0×f1."""
    f0 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    return wp.matrix_from_cols(wp.cross(f1, f2), wp.cross(f2, f0), wp.cross(f0, f1))


@wp.func
def _stress_derivative(F: wp.mat33, cof: wp.mat33, mu: float, lam: float, s: float, E: wp.mat33) -> wp.mat33:
    """C : E for the stable Neo-Hookean C = μ I + λ' cof ⊗ cof + λ'(J − α) ∂²J/∂F² (s = λ'(J − α))."""
    f0 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    e0 = wp.vec3(E[0, 0], E[1, 0], E[2, 0])
    e1 = wp.vec3(E[0, 1], E[1, 1], E[2, 1])
    e2 = wp.vec3(E[0, 2], E[1, 2], E[2, 2])
    dcof = wp.matrix_from_cols(
        wp.cross(e1, f2) + wp.cross(f1, e2), wp.cross(e2, f0) + wp.cross(f2, e0), wp.cross(e0, f1) + wp.cross(f0, e1)
    )
    return mu * E + (lam * wp.ddot(cof, E)) * cof + s * dcof


@wp.func
def _corner_m(Dm_inv: wp.mat33, a: int) -> wp.vec3:
    """m_a with ∂F/∂x_a = I ⊗ m_aᵀ."""
    if a == 0:
        return -(
            wp.vec3(Dm_inv[0, 0], Dm_inv[0, 1], Dm_inv[0, 2])
            + wp.vec3(Dm_inv[1, 0], Dm_inv[1, 1], Dm_inv[1, 2])
            + wp.vec3(Dm_inv[2, 0], Dm_inv[2, 1], Dm_inv[2, 2])
        )
    return wp.vec3(Dm_inv[a - 1, 0], Dm_inv[a - 1, 1], Dm_inv[a - 1, 2])


vec9 = wp.types.vector(9, float)
mat99 = wp.types.matrix(shape=(9, 9), dtype=float)


@wp.func
def _add_mode(C: mat99, Q: wp.mat33, weight: float) -> mat99:
    """C + weight vec(Q) vec(Q)ᵀ (vec(Q)[3i + k] = Q[i, k]); a mode of weight ≤ 0 is clamped away."""
    if weight <= 0.0:
        return C
    q = vec9(Q[0, 0], Q[0, 1], Q[0, 2], Q[1, 0], Q[1, 1], Q[1, 2], Q[2, 0], Q[2, 1], Q[2, 2])
    return C + weight * wp.outer(q, q)


@wp.func
def _scatter_tet(H: wp.array[wp.mat33], slots: wp.array2d[wp.int32], e: int, C: mat99, Dm_inv: wp.mat33):
    """H_ab += ∂F/∂x_aᵀ C ∂F/∂x_b, i.e. [Σ_kl C[3i+k, 3j+l] m_a[k] m_b[l]]_ij, over the corner pairs
    with a slot: one atomic add per block (the modes summed in registers first)."""
    for b in range(4):
        mb = _corner_m(Dm_inv, b)
        # T[r, j] = Σ_l C[r, 3j + l] m_b[l]: the 9×3 of column corner b
        t0 = wp.vec3(0.0)
        t1 = wp.vec3(0.0)
        t2 = wp.vec3(0.0)
        t3 = wp.vec3(0.0)
        t4 = wp.vec3(0.0)
        t5 = wp.vec3(0.0)
        t6 = wp.vec3(0.0)
        t7 = wp.vec3(0.0)
        t8 = wp.vec3(0.0)
        for j in range(3):
            t0[j] = C[0, 3 * j] * mb[0] + C[0, 3 * j + 1] * mb[1] + C[0, 3 * j + 2] * mb[2]
            t1[j] = C[1, 3 * j] * mb[0] + C[1, 3 * j + 1] * mb[1] + C[1, 3 * j + 2] * mb[2]
            t2[j] = C[2, 3 * j] * mb[0] + C[2, 3 * j + 1] * mb[1] + C[2, 3 * j + 2] * mb[2]
            t3[j] = C[3, 3 * j] * mb[0] + C[3, 3 * j + 1] * mb[1] + C[3, 3 * j + 2] * mb[2]
            t4[j] = C[4, 3 * j] * mb[0] + C[4, 3 * j + 1] * mb[1] + C[4, 3 * j + 2] * mb[2]
            t5[j] = C[5, 3 * j] * mb[0] + C[5, 3 * j + 1] * mb[1] + C[5, 3 * j + 2] * mb[2]
            t6[j] = C[6, 3 * j] * mb[0] + C[6, 3 * j + 1] * mb[1] + C[6, 3 * j + 2] * mb[2]
            t7[j] = C[7, 3 * j] * mb[0] + C[7, 3 * j + 1] * mb[1] + C[7, 3 * j + 2] * mb[2]
            t8[j] = C[8, 3 * j] * mb[0] + C[8, 3 * j + 1] * mb[1] + C[8, 3 * j + 2] * mb[2]
        for a in range(4):
            k = slots[e, 4 * a + b]
            if k >= 0:
                ma = _corner_m(Dm_inv, a)
                block = wp.matrix_from_rows(
                    ma[0] * t0 + ma[1] * t1 + ma[2] * t2,
                    ma[0] * t3 + ma[1] * t4 + ma[2] * t5,
                    ma[0] * t6 + ma[1] * t7 + ma[2] * t8,
                )
                wp.atomic_add(H, k, block)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def assemble_tets(
    # Model:
    tets: TetData,
    slots: wp.array2d[wp.int32],  # (tets, 16): H's block of corner pair (a, b), −1 when a corner is fixed
    # State in:
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    # Out:
    h_out: wp.array[wp.mat33],
):
    """Each tet's Hessian V Dᵀ C₊ D into H, C₊ the stable Neo-Hookean ∂²Ψ/∂F² with its negative
    eigenvalues clamped at 0. C's eigenvectors are known in closed form (Smith et al. 2019, analytic
    eigensystems of isotropic energies): with F = U Σ Vᵀ, the six twist/flip matrices U (eᵢeⱼᵀ ± eⱼeᵢᵀ)
    Vᵀ/√2 and the 3-space of scalings U diag(·) Vᵀ; their eigenvalues come from Rayleigh quotients of
    C (exact: C maps each of these spaces to itself). The damping term adds its Gauss–Newton part."""
    e = wp.tid()
    mu = tets.materials[e, 0]
    lam = tets.materials[e, 1] + mu
    if mu == 0.0 and tets.materials[e, 1] == 0.0:
        return
    Dm_inv = tets.Dm_inv[e]
    i0 = tets.indices[e, 0]
    i1 = tets.indices[e, 1]
    i2 = tets.indices[e, 2]
    i3 = tets.indices[e, 3]
    F = wp.matrix_from_cols(x[i1] - x[i0], x[i2] - x[i0], x[i3] - x[i0]) * Dm_inv
    volume = tets.rest_volume[e]
    cof = _cofactor(F)
    s = float(0.0)
    if lam > 0.0:
        s = lam * (wp.determinant(F) - (1.0 + mu / lam))
    else:
        lam = 0.0
    U, sigma, V = wp.svd3(F)
    C = mat99(0.0)  # the projected ∂²Ψ/∂F², mode by mode
    r = 0.70710678
    for pair in range(3):
        i = pair
        j = (pair + 1) % 3
        for sign in range(2):
            B = wp.mat33(0.0)
            B[i, j] = r
            if sign == 0:
                B[j, i] = r
            else:
                B[j, i] = -r
            Q = U * B * wp.transpose(V)
            ev = wp.ddot(Q, _stress_derivative(F, cof, mu, lam, s, Q))
            C = _add_mode(C, Q, volume * ev)
    D0 = U * wp.diag(wp.vec3(1.0, 0.0, 0.0)) * wp.transpose(V)
    D1 = U * wp.diag(wp.vec3(0.0, 1.0, 0.0)) * wp.transpose(V)
    D2 = U * wp.diag(wp.vec3(0.0, 0.0, 1.0)) * wp.transpose(V)
    C0 = _stress_derivative(F, cof, mu, lam, s, D0)
    C1 = _stress_derivative(F, cof, mu, lam, s, D1)
    C2 = _stress_derivative(F, cof, mu, lam, s, D2)
    S = wp.mat33(
        wp.ddot(D0, C0),
        wp.ddot(D0, C1),
        wp.ddot(D0, C2),
        wp.ddot(D1, C0),
        wp.ddot(D1, C1),
        wp.ddot(D1, C2),
        wp.ddot(D2, C0),
        wp.ddot(D2, C1),
        wp.ddot(D2, C2),
    )
    S = 0.5 * (S + wp.transpose(S))
    evecs, evals = wp.eig3(S)
    for k in range(3):
        Q = evecs[0, k] * D0 + evecs[1, k] * D1 + evecs[2, k] * D2
        C = _add_mode(C, Q, volume * evals[k])
    kd = tets.materials[e, 2]
    if kd > 0.0:
        # Gauss–Newton part of the strain-rate damping 2 k_d V/h ‖G − Gᵗ‖²: 4 k_d V/h ‖sym(Fᵀ δF)‖², whose
        # entries are ⟨Q_pq, δF⟩ with Q_pq = ½ F (e_p e_qᵀ + e_q e_pᵀ) (weight 2 off the diagonal).
        c = 4.0 * kd * volume / dt
        for p in range(3):
            for q in range(p, 3):
                B = wp.mat33(0.0)
                B[p, q] = 0.5
                B[q, p] = B[q, p] + 0.5
                w = c
                if p != q:
                    w = 2.0 * c
                C = _add_mode(C, F * B, w)
    _scatter_tet(h_out, slots, e, C, Dm_inv)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def assemble_springs(
    springs: SpringData,
    slots: wp.array2d[wp.int32],  # (springs, 4): blocks (0,0), (0,1), (1,0), (1,1)
    x: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    dt: float,
    h_out: wp.array[wp.mat33],
):
    """A spring's Hessian [[K, −K], [−K, K]] with K its (PSD) corner block of the block solve."""
    e = wp.tid()
    f, K = spring_force_hessian(e, 0, x, x_prev, springs, dt)
    for k in range(4):
        slot = slots[e, k]
        if slot >= 0:
            if k == 0 or k == 3:
                wp.atomic_add(h_out, slot, K)
            else:
                wp.atomic_add(h_out, slot, -K)


@functools.cache
def make_assemble_kernel(kind: ElementKind):
    """Each element's corner-pair blocks ``kind.pair_hessian`` (triangles, bending: Gauss–Newton PSD
    approximations whose diagonal blocks are the block solve's) into H, the pairs with a slot."""
    pair_hessian, view = kind.pair_hessian, kind.view
    corners = kind.corners

    def assemble(
        elements: Elements,
        slots: wp.array2d[wp.int32],  # (elements, corners²): H's block of corner pair (a, b), −1 when not in H
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        h_out: wp.array[wp.mat33],
    ):
        e = wp.tid()
        data, adj = view(elements)
        for a in range(corners):
            for b in range(corners):
                k = slots[e, corners * a + b]
                if k >= 0:
                    wp.atomic_add(h_out, k, pair_hessian(e, a, b, x, x_prev, data, dt))

    return wp.kernel(
        assemble, name=f"vbd_multilevel_assemble_{kind.key}", module="unique", module_options=MODULE_OPTIONS
    )


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def assemble_diagonal(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    diag_slot: wp.array[wp.int32],
    dt: float,
    h_out: wp.array[wp.mat33],
):
    """H's diagonal blocks start at M/h² (free vertices) or I (fixed: a decoupled row)."""
    i = wp.tid()
    s = float(1.0)
    if mass[i] > 0.0 and (particle_flags[i] & ParticleFlags.ACTIVE) != 0:
        s = mass[i] / (dt * dt)
    h_out[diag_slot[i]] = s * wp.identity(n=3, dtype=float)


# ---------------------------------------------------------------------------------------
# Prolongators
# ---------------------------------------------------------------------------------------


@wp.func
def _skew(r: wp.vec3) -> wp.mat33:
    return wp.mat33(0.0, -r[2], r[1], r[2], 0.0, -r[0], -r[1], r[0], 0.0)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def centroids(
    offsets: wp.array[wp.int32],
    members: wp.array[wp.int32],
    member_weight: wp.array[float],
    points: wp.array[wp.vec3],
    c_out: wp.array[wp.vec3],
):
    """c_A = Σ w_j p_j / Σ w_j over the members j of node A (vertices, or child nodes weighted by size)."""
    a = wp.tid()
    c = wp.vec3(0.0)
    w = float(0.0)
    for k in range(offsets[a], offsets[a + 1]):
        j = members[k]
        c += member_weight[j] * points[j]
        w += member_weight[j]
    c_out[a] = c / wp.max(w, 1.0e-30)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def tentative_fine(
    rows: wp.array[wp.int32],
    cols: wp.array[wp.int32],
    x: wp.array[wp.vec3],
    c: wp.array[wp.vec3],
    p_out: wp.array[mat36],
):
    """P̃'s block of vertex i in aggregate A: [I, −[x_i − c_A]×] (x_i += t + θ × (x_i − c_A))."""
    k = wp.tid()
    S = -_skew(x[rows[k]] - c[cols[k]])
    out = mat36(0.0)
    for a in range(3):
        out[a, a] = 1.0
        for b in range(3):
            out[a, 3 + b] = S[a, b]
    p_out[k] = out


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def tentative_coarse(
    rows: wp.array[wp.int32],
    cols: wp.array[wp.int32],
    c_child: wp.array[wp.vec3],
    c_parent: wp.array[wp.vec3],
    p_out: wp.array[mat66],
):
    """P̃ₗ's block of child node j in parent A: (t, θ)_j = (T + Θ × (c_j − c_A), Θ)."""
    k = wp.tid()
    S = -_skew(c_child[rows[k]] - c_parent[cols[k]])
    out = mat66(0.0)
    for a in range(6):
        out[a, a] = 1.0
    for a in range(3):
        for b in range(3):
            out[a, 3 + b] = S[a, b]
    p_out[k] = out


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def invert_diagonal3(diag_slot: wp.array[wp.int32], h: wp.array[wp.mat33], inv_out: wp.array[wp.mat33]):
    i = wp.tid()
    inv_out[i] = wp.inverse(h[diag_slot[i]])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def smooth_prolongator(
    # Model:
    block_row: wp.array[wp.int32],  # row (vertex) of each block of W = H P̃ (and of P: same topology)
    tentative_slot: wp.array[wp.int32],  # P̃'s block at the same (row, column), or −1
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    in_contact: wp.array[wp.int32],
    omega: float,
    # In:
    inv_diag: wp.array[wp.mat33],
    tentative: wp.array[mat36],
    w: wp.array[mat36],
    # Out:
    p_out: wp.array[mat36],
):
    """P = (I − ω D⁻¹ H) P̃ on free vertices not held this step; held rows are 0 (they never move)."""
    k = wp.tid()
    i = block_row[k]
    if _held(i, mass, particle_flags, in_contact):
        p_out[k] = mat36(0.0)
        return
    out = -omega * (inv_diag[i] * w[k])
    t = tentative_slot[k]
    if t >= 0:
        out += tentative[t]
    p_out[k] = out


# ---------------------------------------------------------------------------------------
# Coarse levels: block Jacobi, dense coarsest
# ---------------------------------------------------------------------------------------


@wp.func
def _inverse66(A: mat66) -> mat66:
    """Inverse of an SPD 6×6 block (Gauss–Jordan without pivoting, shifted by REGULARIZATION tr/6)."""
    shift = float(REGULARIZATION) * wp.trace(A) / 6.0 + 1.0e-30
    M = A
    for a in range(6):
        M[a, a] = M[a, a] + shift
    inv = mat66(0.0)
    for a in range(6):
        inv[a, a] = 1.0
    for c in range(6):
        p = 1.0 / M[c, c]
        for j in range(6):
            M[c, j] = M[c, j] * p
            inv[c, j] = inv[c, j] * p
        for r in range(6):
            if r != c:
                q = M[r, c]
                for j in range(6):
                    M[r, j] = M[r, j] - q * M[c, j]
                    inv[r, j] = inv[r, j] - q * inv[c, j]
    return inv


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def invert_diagonal6(diag_slot: wp.array[wp.int32], a: wp.array[mat66], inv_out: wp.array[mat66]):
    i = wp.tid()
    inv_out[i] = _inverse66(a[diag_slot[i]])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def scatter_dense(
    block_row: wp.array[wp.int32],
    block_col: wp.array[wp.int32],
    node_world: wp.array[wp.int32],
    node_local: wp.array[wp.int32],
    world_offset: wp.array[wp.int32],  # start of each world's dense block in the flat array
    world_size: wp.array[wp.int32],  # DOFs of each world's block
    a: wp.array[mat66],
    dense_out: wp.array[wp.float64],
):
    """The coarsest matrix's blocks into each world's dense (row-major) block."""
    k = wp.tid()
    r = block_row[k]
    c = block_col[k]
    w = node_world[r]
    if node_world[c] != w:
        return
    n = world_size[w]
    base = world_offset[w]
    A = a[k]
    for p in range(6):
        for q in range(6):
            dense_out[base + (6 * node_local[r] + p) * n + 6 * node_local[c] + q] = wp.float64(A[p, q])


COARSEST_LANES = 128
"""Threads per world of the coarsest inversion and solve on a GPU (:func:`invert_worlds`,
:func:`coarsest_solve`): a world's dense block has at most :data:`COARSEST_DOFS` rows."""

vec6d = wp.types.vector(6, wp.float64)


@wp.func
def _barrier():
    """Every lane of the block waits here, and sees the others' writes before it (a tile sum syncs
    the block; on the CPU without blocks a block is one lane)."""
    wp.tile_sum(wp.tile(int(0)))


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def invert_worlds(world_offset: wp.array[wp.int32], world_size: wp.array[wp.int32], dense: wp.array[wp.float64]):
    """In place: each world's block A → (A + shift I)⁻¹, shift the relative REGULARIZATION.

    Gauss–Jordan without pivoting (A is SPD: every pivot is a Schur complement's diagonal, > 0),
    launched with ``wp.launch_tiled(dim=[worlds], block_dim=COARSEST_LANES)``: lane l owns the rows
    l, l + lanes, …; per pivot k the rows i ≠ k take a_ij −= a_ik a_kj / a_kk and a_ik = −a_ik / a_kk,
    then (after a barrier) row k is divided by a_kk and a_kk = 1 / a_kk. The solves then are a dense
    product (:func:`coarsest_solve`) instead of two serial triangular solves."""
    w, lane = wp.tid()
    lanes = wp.block_dim()
    n = world_size[w]
    base = world_offset[w]
    trace = wp.float64(0.0)
    for i in range(n):
        trace += dense[base + i * n + i]
    shift = wp.float64(REGULARIZATION) * trace / wp.float64(wp.max(n, 1)) + wp.float64(1.0e-30)
    _barrier()  # every lane has read the diagonal before any shifts it
    for i in range(lane, n, lanes):
        dense[base + i * n + i] = dense[base + i * n + i] + shift
    _barrier()
    for k in range(n):
        p = dense[base + k * n + k]
        p = wp.where(p > shift, p, shift)  # a pivot lost to rounding (A only semidefinite)
        for i in range(lane, n, lanes):
            if i != k:
                q = dense[base + i * n + k] / p
                row = base + i * n
                pivot_row = base + k * n
                for j in range(n):  # j = k too (a branch-free loop): a_ik is overwritten next
                    dense[row + j] = dense[row + j] - q * dense[pivot_row + j]
                dense[row + k] = -q
        _barrier()
        if lane == k % lanes:
            inv_p = wp.float64(1.0) / p
            for j in range(n):
                dense[base + k * n + j] = dense[base + k * n + j] * inv_p
            dense[base + k * n + k] = inv_p
        _barrier()


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def coarsest_solve(
    world_offset: wp.array[wp.int32],
    world_size: wp.array[wp.int32],
    world_node_start: wp.array[wp.int32],  # CSR offsets into world_nodes
    world_nodes: wp.array[wp.int32],  # the coarsest nodes, world by world, in their dense order
    node_world: wp.array[wp.int32],
    node_local: wp.array[wp.int32],
    inverse: wp.array[wp.float64],
    b: wp.array[vec6],
    scalars: wp.array[wp.float64],
    gate: int,
    gate_tol2: float,
    z_out: wp.array[vec6],
):
    """z = A⁻¹ b per world, the inverse from :func:`invert_worlds` (float64 sums): one block of
    lanes per coarsest node (``wp.launch_tiled(dim=[nodes], block_dim=COARSEST_LANES)``), lane l
    summing the world's nodes l, l + lanes, … and a tile sum adding the shares. Row i of the node
    is read as column i of the inverse (symmetric; consecutive in memory). Nothing once
    :func:`_cg_stopped` (``gate``)."""
    node, lane = wp.tid()
    if _cg_stopped(scalars, gate, gate_tol2):
        return
    lanes = wp.block_dim()
    w = node_world[node]
    n = world_size[w]
    base = world_offset[w]
    start = world_node_start[w]
    col = 6 * node_local[node]
    acc = vec6d(wp.float64(0.0))
    for jn in range(lane, world_node_start[w + 1] - start, lanes):
        bj = b[world_nodes[start + jn]]
        for q in range(6):
            row = base + (6 * jn + q) * n + col
            bq = wp.float64(bj[q])
            for c in range(6):
                acc[c] = acc[c] + inverse[row + c] * bq
    acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        z = vec6(0.0)
        for c in range(6):
            z[c] = float(acc[c])
        z_out[node] = z


# ---------------------------------------------------------------------------------------
# Vector kernels of the cycle (device scalars, float64 sums)
# ---------------------------------------------------------------------------------------


@wp.func
def _cg_stopped(scalars: wp.array[wp.float64], gate: int, tol2: float) -> bool:
    """Level 1's CG has stopped by the step whose rᵀz is in slot ``gate``: rᵀz ≤ tol² |r₀ᵀz₀| (gate < 0:
    never). A stopped step's V-cycle is skipped too, leaving the next step's rᵀz at 0: it stays stopped."""
    if gate < 0:
        return False
    return scalars[gate] <= wp.float64(tol2) * wp.abs(scalars[_RZ])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def jacobi(inv_diag: wp.array[mat66], b: wp.array[vec6], omega: float, z_out: wp.array[vec6]):
    i = wp.tid()
    z_out[i] = omega * (inv_diag[i] * b[i])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def dot6(a: wp.array[vec6], b: wp.array[vec6], slot: int, scalars: wp.array[wp.float64]):
    i = wp.tid()
    wp.atomic_add(scalars, slot, wp.float64(wp.dot(a[i], b[i])))


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def cg_start(
    inv_diag: wp.array[mat66],
    b: wp.array[vec6],
    omega: float,
    x_out: wp.array[vec6],
    r_out: wp.array[vec6],
    z_out: wp.array[vec6],
):
    """x = 0, r = b, and the V-cycle's first smoothing z = ω D⁻¹ r."""
    i = wp.tid()
    x_out[i] = vec6(0.0)
    r_out[i] = b[i]
    z_out[i] = omega * (inv_diag[i] * b[i])


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def cg_step(
    scalars: wp.array[wp.float64],
    rz_slot: int,
    pap_slot: int,
    p: wp.array[vec6],
    ap: wp.array[vec6],
    inv_diag: wp.array[mat66],
    omega: float,
    smooth: int,
    b: wp.array[vec6],
    re_slot: int,
    gate: int,
    gate_tol2: float,
    x_out: wp.array[vec6],
    r_out: wp.array[vec6],
    z_out: wp.array[vec6],
):
    """α = rᵀz / pᵀAp: x += α p, r −= α Ap; with ``smooth`` the next V-cycle's first smoothing
    z = ω D⁻¹ r, with re_slot ≥ 0 (the last step) scalars[re_slot] += b · x. Once
    :func:`_cg_stopped` (``gate``) only the last step's b · x, of x as it is."""
    i = wp.tid()
    if _cg_stopped(scalars, gate, gate_tol2):
        if re_slot >= 0:
            wp.atomic_add(scalars, re_slot, wp.float64(wp.dot(b[i], x_out[i])))
        return
    alpha = float(0.0)
    if scalars[pap_slot] > wp.float64(0.0):
        alpha = float(scalars[rz_slot] / scalars[pap_slot])
    x = x_out[i] + alpha * p[i]
    r = r_out[i] - alpha * ap[i]
    x_out[i] = x
    r_out[i] = r
    if smooth != 0:
        z_out[i] = omega * (inv_diag[i] * r)
    if re_slot >= 0:
        wp.atomic_add(scalars, re_slot, wp.float64(wp.dot(b[i], x)))


@functools.cache
def make_force_kernel(flags: ElementFlags):
    """f = −∇G at the vertices a correction moves (0 elsewhere): elastic force and inertia.

    Launched with ``wp.launch_tiled(dim=[vertices], block_dim=MV_LANES)``: lane l of vertex i's
    block sums every lanes-th element of i from the l-th, a tile sum adds the shares (one lane on
    the CPU: the sum of :func:`~newton_vbd.particle_solve.make_vertex_force_hessian`, bitwise). All
    vertices at once, one thread each, filled ~5 % of an H100 (42 µs a pass on the 12,825-vertex beam)."""
    lane_force_hessian = make_lane_force_hessian(flags)

    def force(
        mass: wp.array[float],
        particle_flags: wp.array[wp.int32],
        in_contact: wp.array[wp.int32],
        elements: Elements,
        target_displacement: wp.array[wp.vec3],
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        d: wp.array[wp.vec3],
        dt: float,
        f_out: wp.array[wp.vec3],
    ):
        i, lane = wp.tid()
        if _held(i, mass, particle_flags, in_contact):  # alike for every lane of the block
            if lane == 0:
                f_out[i] = wp.vec3(0.0)
            return
        f_el, h_el = lane_force_hessian(i, lane, wp.block_dim(), x, x_prev, elements, dt)
        f_el = wp.tile_sum(wp.tile(f_el, preserve_type=True))[0]
        if lane == 0:
            f_out[i] = f_el - (mass[i] / (dt * dt)) * (d[i] - target_displacement[i])

    return wp.kernel(
        force,
        name=f"vbd_multilevel_force_{flags.describe().replace('+', '_')}",
        module="unique",
        module_options=MODULE_OPTIONS,
    )


@wp.func
def _alpha0(scalars: wp.array[wp.float64]) -> wp.float64:
    """α₀ = (Pᵀf)·e / eᵀ(PᵀHP)e (the quadratic model's minimizer along d), 0 when the model has none."""
    a = wp.float64(0.0)
    if scalars[_EAE] > wp.float64(0.0) and scalars[_RE] > wp.float64(0.0):
        a = scalars[_RE] / scalars[_EAE]
    return a


@wp.func
def _trial_alpha(a0: wp.float64, trial: int) -> float:
    return float(a0) * wp.pow(0.5, float(trial))


SUM_CHUNK = 256
"""Items (vertices, elements) per block of the line search's sums: a block adds its items' terms
(lanes striding over the chunk, then a tile sum) and makes one atomic add per trial, where one per
item (55k tets into one float64 slot) serialized on the GPU."""

SUM_LANES = 256
"""Lanes of such a block on a GPU (on the CPU a block is one lane walking its chunk)."""

vec4d = wp.types.vector(LINE_SEARCH_TRIALS, wp.float64)


@wp.func
def _chunk_end(block: int, count: int) -> int:
    """The end of block's items [block · SUM_CHUNK, end) (its lanes stride over them)."""
    return wp.min((block + 1) * SUM_CHUNK, count)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def trial_positions(
    scalars: wp.array[wp.float64],
    mass: wp.array[float],
    target_displacement: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    disp: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    dt: float,
    x_trial_out: wp.array2d[wp.vec3],
):
    """Every trial's x + α d, and the inertia's change Σ m/h² (α rᵢ·dᵢ + ½ α² ‖dᵢ‖²) into its slot,
    r = (x − xᵗ) − (y − xᵗ). ``wp.launch_tiled(dim=[⌈n / SUM_CHUNK⌉], block_dim=SUM_LANES)``."""
    block, lane = wp.tid()
    a0 = _alpha0(scalars)
    if a0 == wp.float64(0.0):
        return
    acc = vec4d(wp.float64(0.0))
    for i in range(block * SUM_CHUNK + lane, _chunk_end(block, x.shape[0]), wp.block_dim()):
        r = disp[i] - target_displacement[i]
        s = mass[i] / (dt * dt)
        for trial in range(LINE_SEARCH_TRIALS):
            step = _trial_alpha(a0, trial) * direction[i]
            x_trial_out[trial, i] = x[i] + step
            if mass[i] > 0.0:
                acc[trial] = acc[trial] + wp.float64(s * (wp.dot(r, step) + 0.5 * wp.dot(step, step)))
    acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        for trial in range(LINE_SEARCH_TRIALS):
            wp.atomic_add(scalars, _TRIAL + trial, acc[trial])


@functools.cache
def make_trial_energy_kernel(kind: ElementKind):
    """Σ_e E_e(x + α d) − E_e(x) of one element kind into the slots of trials first … first + count − 1,
    skipped when an earlier trial decreased G already (launched for trial 0, then for the rest);
    chunked as :func:`trial_positions`."""
    energy, view = kind.energy, kind.view

    def trial_energy(
        scalars: wp.array[wp.float64],
        first: int,
        count: int,
        count_elements: int,
        elements: Elements,
        x: wp.array[wp.vec3],
        x_trial: wp.array2d[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
    ):
        block, lane = wp.tid()
        if _alpha0(scalars) == wp.float64(0.0):
            return
        for trial in range(first):
            if scalars[_TRIAL + trial] < wp.float64(0.0):
                return
        data, adj = view(elements)
        p = wp.vec3(0.0)
        acc = vec4d(wp.float64(0.0))
        for e in range(block * SUM_CHUNK + lane, _chunk_end(block, count_elements), wp.block_dim()):
            before = energy(e, -1, p, x, x_prev, data, dt)
            for trial in range(first, first + count):
                acc[trial] = acc[trial] + wp.float64(energy(e, -1, p, x_trial[trial], x_prev, data, dt) - before)
        acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == 0:
            for trial in range(first, first + count):
                wp.atomic_add(scalars, _TRIAL + trial, acc[trial])

    return wp.kernel(
        trial_energy, name=f"vbd_multilevel_trial_energy_{kind.key}", module="unique", module_options=MODULE_OPTIONS
    )


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def hold_direction(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    in_contact: wp.array[wp.int32],
    direction: wp.array[wp.vec3],
):
    """direction = 0 on the vertices held now: P's rows are 0 on those held at the last rebuild, and
    this holds the ones held since (self-contact re-detected, contacts regathered, a vertex fixed)."""
    i = wp.tid()
    if _held(i, mass, particle_flags, in_contact):
        direction[i] = wp.vec3(0.0)


@wp.kernel(module="unique", module_options=MODULE_OPTIONS)
def apply_correction(
    scalars: wp.array[wp.float64],
    direction: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    x_out: wp.array[wp.vec3],
    d_out: wp.array[wp.vec3],
):
    """The first trial that decreased G (each thread judges the sums alike): d += α direction, x = xᵗ + d."""
    i = wp.tid()
    a0 = _alpha0(scalars)
    if a0 == wp.float64(0.0):
        return
    accepted = int(-1)
    for trial in range(LINE_SEARCH_TRIALS):
        if accepted < 0 and scalars[_TRIAL + trial] < wp.float64(0.0):
            accepted = trial
    if accepted < 0:
        return
    d = d_out[i] + _trial_alpha(a0, accepted) * direction[i]
    d_out[i] = d
    x_out[i] = x_prev[i] + d


# ---------------------------------------------------------------------------------------
# Block-sparse matrices and their products (fixed patterns, gathered: no atomics, no allocation)
# ---------------------------------------------------------------------------------------


@functools.cache
def _product_kernel(x_type, y_type, z_type, transpose_x: bool, lanes: bool = False):
    """Z[k] = Σ X[a]ᵀ? Y[b] over block k's pairs (a, b): one thread per block of Z, or (``lanes``,
    blocks of many pairs) ``wp.launch_tiled(dim=[blocks], block_dim=MV_LANES)`` with lane l summing
    every lanes-th pair from the l-th and a tile sum (one lane: the same order, bitwise)."""

    def product(
        pair_offsets: wp.array[wp.int32],
        pair_x: wp.array[wp.int32],
        pair_y: wp.array[wp.int32],
        x: wp.array[x_type],
        y: wp.array[y_type],
        z_out: wp.array[z_type],
    ):
        if wp.static(lanes):
            k, lane = wp.tid()
            count = wp.block_dim()
        else:
            k = wp.tid()
            lane = int(0)
            count = int(1)
        acc = z_type(0.0)
        for p in range(pair_offsets[k] + lane, pair_offsets[k + 1], count):
            if wp.static(transpose_x):
                acc += wp.transpose(x[pair_x[p]]) * y[pair_y[p]]
            else:
                acc += x[pair_x[p]] * y[pair_y[p]]
        if wp.static(lanes):
            acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == 0:
            z_out[k] = acc

    name = f"vbd_multilevel_product_{x_type._shape_[0]}{x_type._shape_[1]}_{y_type._shape_[1]}_{int(transpose_x)}"
    name += "_lanes" if lanes else ""
    return wp.kernel(product, name=name, module="unique", module_options=MODULE_OPTIONS)


MV_LANES = 32
"""Threads per row of a block mat-vec whose rows are long (:func:`_mv_kernel` with ``lanes=True``):
a level-1 row of the 12,825-vertex beam holds 44 blocks (at most 70), a column of P 56 (at most
103), while the level has only 903 rows: one thread per row walking them serially left the GPU
latency bound (62 µs a product on an H100, where the block reads take ~2 µs in parallel)."""

MV_LANES_MIN_BLOCKS = 8
"""Mean blocks per row from which a mat-vec runs on :data:`MV_LANES` lanes per row (shorter rows,
such as P's ~4 per fine vertex, keep one thread per row)."""

PRODUCT_LANES_MIN_PAIRS = 8
"""Mean block pairs per block of a Galerkin product from which it runs on :data:`MV_LANES` lanes a
block (the beam's A₁ = Pᵀ(HP): 16 pairs a block, at most 103; HP: 4.6)."""


@functools.cache
def _mv_kernel(block_type, x_type, y_type, transpose: bool, lanes: bool = False):
    """y_r = α Σ_k B_kᵀ? x_c(k) + β y_in_r over row r's blocks (for a transpose: over column r's,
    listed); with ``dot_slot`` ≥ 0 also scalars[dot_slot] += x_r · y_r (a square B: the pᵀAp of CG);
    with ``smooth`` ≠ 0 also z_r = ω D_r⁻¹ y_r (the next level's first Jacobi smoothing of y = Pᵀ r);
    nothing once :func:`_cg_stopped` (``gate`` ≥ 0, in ``scalars``: a V-cycle of a stopped CG).

    ``lanes=False``: one thread per row (``wp.launch``). ``lanes=True``: launched with
    ``wp.launch_tiled(dim=[rows], block_dim=MV_LANES)``; lane l sums every lanes-th block of the
    row from the l-th and a tile sum adds the shares. For one lane both sum in the same order, so
    on the CPU (``block_dim`` 1) they are bitwise equal (``tests/test_multilevel.py``)."""
    square = x_type == y_type
    six = y_type == vec6

    def mv(
        offsets: wp.array[wp.int32],
        blocks: wp.array[wp.int32],
        other: wp.array[wp.int32],
        values: wp.array[block_type],
        x: wp.array[x_type],
        alpha: float,
        beta: float,
        y_in: wp.array[y_type],
        dot_slot: int,
        scalars: wp.array[wp.float64],
        smooth: int,
        smooth_inv_diag: wp.array[mat66],
        smooth_omega: float,
        gate: int,
        gate_tol2: float,
        y_out: wp.array[y_type],
        z_out: wp.array[y_type],
    ):
        if wp.static(lanes):
            r, lane = wp.tid()
            count = wp.block_dim()
        else:
            r = wp.tid()
            lane = int(0)
            count = int(1)
        if _cg_stopped(scalars, gate, gate_tol2):
            return
        acc = y_type(0.0)
        for k in range(offsets[r] + lane, offsets[r + 1], count):
            if wp.static(transpose):
                acc += wp.transpose(values[blocks[k]]) * x[other[k]]
            else:
                acc += values[blocks[k]] * x[other[k]]
        if wp.static(lanes):
            acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == 0:
            y = alpha * acc
            if beta != 0.0:
                y = alpha * acc + beta * y_in[r]
            y_out[r] = y
            if wp.static(square):
                if dot_slot >= 0:
                    wp.atomic_add(scalars, dot_slot, wp.float64(wp.dot(x[r], y)))
            if wp.static(six):
                if smooth != 0:
                    z_out[r] = smooth_omega * (smooth_inv_diag[r] * y)

    name = (
        f"vbd_multilevel_mv_{block_type._shape_[0]}{block_type._shape_[1]}_{int(transpose)}{'_lanes' if lanes else ''}"
    )
    return wp.kernel(mv, name=name, module="unique", module_options=MODULE_OPTIONS)


@wp.func
def _prolonged(p_values: wp.array[mat66], parent: wp.array[wp.int32], zt: wp.array[vec6], zc: wp.array[vec6], k: int):
    """z_k + P_k z_c(parent k): a node's iterate after the coarse correction (P̃ₗ: one block a row)."""
    return 1.0 * (p_values[k] * zc[parent[k]]) + 1.0 * zt[k]


@functools.cache
def _post_smooth_kernel(lanes: bool):
    """The V-cycle's way up on level ℓ in one pass: z₂ = z + P z_c, r = b − A z₂, z = z₂ + ω D⁻¹ r
    (z₂ of the neighbours recomputed per block rather than stored: no second launch); with
    ``dot_slot`` ≥ 0 also scalars[dot_slot] += b · z (the rᵀz of CG); nothing once :func:`_cg_stopped`
    (``gate``). Lanes as :func:`_mv_kernel`."""

    def post_smooth(
        offsets: wp.array[wp.int32],
        blocks: wp.array[wp.int32],
        cols: wp.array[wp.int32],
        values: wp.array[mat66],
        p_values: wp.array[mat66],
        parent: wp.array[wp.int32],
        zt: wp.array[vec6],
        zc: wp.array[vec6],
        b: wp.array[vec6],
        inv_diag: wp.array[mat66],
        omega: float,
        dot_slot: int,
        scalars: wp.array[wp.float64],
        gate: int,
        gate_tol2: float,
        z_out: wp.array[vec6],
    ):
        if wp.static(lanes):
            r, lane = wp.tid()
            count = wp.block_dim()
        else:
            r = wp.tid()
            lane = int(0)
            count = int(1)
        if _cg_stopped(scalars, gate, gate_tol2):
            return
        acc = vec6(0.0)
        for k in range(offsets[r] + lane, offsets[r + 1], count):
            acc += values[blocks[k]] * _prolonged(p_values, parent, zt, zc, cols[k])
        if wp.static(lanes):
            acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == 0:
            residual = -1.0 * acc + 1.0 * b[r]
            z = _prolonged(p_values, parent, zt, zc, r) + omega * (inv_diag[r] * residual)
            z_out[r] = z
            if dot_slot >= 0:
                wp.atomic_add(scalars, dot_slot, wp.float64(wp.dot(b[r], z)))

    name = f"vbd_multilevel_post_smooth{'_lanes' if lanes else ''}"
    return wp.kernel(post_smooth, name=name, module="unique", module_options=MODULE_OPTIONS)


@wp.func
def _direction(z: wp.array[vec6], p_old: wp.array[vec6], beta: float, first: int, k: int) -> vec6:
    """CG's p_k = z_k + β p_k (the first step: z_k)."""
    if first != 0:
        return z[k]
    return z[k] + beta * p_old[k]


@functools.cache
def _direction_product_kernel(lanes: bool):
    """CG's new direction and its product in one pass: p = z + β p_old (β = rᵀz / the previous rᵀz;
    the first step p = z), Ap, and scalars[pap_slot] += p · Ap (p of the neighbours recomputed per
    block, written to a second buffer); nothing once :func:`_cg_stopped` (``gate``). Lanes as
    :func:`_mv_kernel`."""

    def direction_product(
        offsets: wp.array[wp.int32],
        blocks: wp.array[wp.int32],
        cols: wp.array[wp.int32],
        values: wp.array[mat66],
        scalars: wp.array[wp.float64],
        rz_slot: int,
        first: int,
        z: wp.array[vec6],
        p_old: wp.array[vec6],
        pap_slot: int,
        gate: int,
        gate_tol2: float,
        p_out: wp.array[vec6],
        ap_out: wp.array[vec6],
    ):
        if wp.static(lanes):
            r, lane = wp.tid()
            count = wp.block_dim()
        else:
            r = wp.tid()
            lane = int(0)
            count = int(1)
        if _cg_stopped(scalars, gate, gate_tol2):
            return
        beta = float(0.0)
        if first == 0 and scalars[rz_slot - 1] > wp.float64(0.0):
            beta = float(scalars[rz_slot] / scalars[rz_slot - 1])
        acc = vec6(0.0)
        for k in range(offsets[r] + lane, offsets[r + 1], count):
            acc += values[blocks[k]] * _direction(z, p_old, beta, first, cols[k])
        if wp.static(lanes):
            acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == 0:
            p = _direction(z, p_old, beta, first, r)
            y = 1.0 * acc
            p_out[r] = p
            ap_out[r] = y
            wp.atomic_add(scalars, pap_slot, wp.float64(wp.dot(p, y)))

    name = f"vbd_multilevel_direction_product{'_lanes' if lanes else ''}"
    return wp.kernel(direction_product, name=name, module="unique", module_options=MODULE_OPTIONS)


_VECTORS = {3: wp.vec3, 6: vec6}
_BLOCKS = {(3, 3): wp.mat33, (3, 6): mat36, (6, 6): mat66}


class _Bsr:
    """A block matrix of fixed pattern: rows, cols (CSR order) on the host, values on the device."""

    def __init__(self, shape: tuple[int, int], block: tuple[int, int], rows: np.ndarray, cols: np.ndarray, device):
        order = np.lexsort((cols, rows))
        self.rows, self.cols = rows[order].astype(np.int64), cols[order].astype(np.int64)
        self.shape, self.block, self.device = shape, block, device
        self.nnz = self.rows.size
        self.dtype = _BLOCKS[block]
        self.values = wp.zeros(self.nnz, dtype=self.dtype, device=device)
        counts = np.bincount(self.rows, minlength=shape[0])
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._d_offsets = wp.array(self.offsets.astype(np.int32), device=device)
        self._d_blocks = wp.array(np.arange(self.nnz, dtype=np.int32), device=device)
        self._d_cols = wp.array(self.cols.astype(np.int32), device=device)
        t = np.lexsort((self.rows, self.cols))
        t_counts = np.bincount(self.cols, minlength=shape[1])
        self._t_offsets = wp.array(np.concatenate([[0], np.cumsum(t_counts)]).astype(np.int32), device=device)
        self._t_blocks = wp.array(t.astype(np.int32), device=device)
        self._t_rows = wp.array(self.rows[t].astype(np.int32), device=device)
        self._no_scalars = wp.zeros(1, dtype=wp.float64, device=device)
        self._no_blocks = wp.zeros(1, dtype=mat66, device=device)

    def index(self) -> sp.csr_matrix:
        """The pattern with data = block index + 1."""
        return sp.csr_matrix((np.arange(1, self.nnz + 1, dtype=np.float64), (self.rows, self.cols)), shape=self.shape)

    def slots(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return _slots(self.offsets, self.cols, rows, cols)

    def lanes(self, transpose: bool) -> bool:
        """Whether a product walks the rows (columns) on :data:`MV_LANES` lanes each: long ones."""
        return self.nnz >= MV_LANES_MIN_BLOCKS * max(self.shape[1 if transpose else 0], 1)

    def mv(
        self,
        x: wp.array,
        y: wp.array,
        alpha: float = 1.0,
        beta: float = 0.0,
        transpose: bool = False,
        y_in: wp.array | None = None,
        dot: tuple[int, wp.array] | None = None,
        smooth: tuple[wp.array, float, wp.array] | None = None,
        gate: tuple[int, float, wp.array] | None = None,
    ) -> None:
        """y = α B x + β y_in (Bᵀ with ``transpose``; y_in defaults to y); ``dot`` = (slot, scalars):
        also scalars[slot] += x · y (B square); ``smooth`` = (D⁻¹, ω, z): also z = ω D⁻¹ y; ``gate`` =
        (slot, tol², scalars): nothing once :func:`_cg_stopped` (scalars the dot's, if both)."""
        rows, cols = self.block
        if transpose:
            key = (self.dtype, _VECTORS[rows], _VECTORS[cols], True)
            inputs = [self._t_offsets, self._t_blocks, self._t_rows]
            dim = self.shape[1]
        else:
            key = (self.dtype, _VECTORS[cols], _VECTORS[rows], False)
            inputs = [self._d_offsets, self._d_blocks, self._d_cols]
            dim = self.shape[0]
        lanes = self.lanes(transpose)
        slot, scalars = dot if dot is not None else (-1, self._no_scalars)
        gate_slot, tol2 = -1, 0.0
        if gate is not None:
            gate_slot, tol2, gate_scalars = gate
            assert dot is None or gate_scalars is scalars, "a gated product sums into its gate's scalars"
            scalars = gate_scalars
        inv_diag, omega, z = smooth if smooth is not None else (self._no_blocks, 0.0, y)
        args = dict(
            inputs=[*inputs, self.values, x, alpha, beta, y if y_in is None else y_in, slot, scalars]
            + [int(smooth is not None), inv_diag, omega, gate_slot, tol2],
            outputs=[y, z],
            device=self.device,
        )
        if lanes:
            wp.launch_tiled(_mv_kernel(*key, True), dim=[dim], block_dim=MV_LANES, **args)
        else:
            wp.launch(_mv_kernel(*key, False), dim=dim, **args)


class _Product:
    """Z = Xᵀ? Y on fixed patterns: Z's pattern and, per block of Z, its (X block, Y block) pairs."""

    def __init__(self, x: _Bsr, y: _Bsr, transpose_x: bool = False):
        xi = x.index().T.tocsr() if transpose_x else x.index()
        yi = y.index().tocsr()
        # Every pair (X block (i, j), Y block (j, k)) → Z block (i, k).
        ycounts = np.diff(yi.indptr)
        xcoo = xi.tocoo()
        reps = ycounts[xcoo.col]
        zi = np.repeat(xcoo.row, reps)
        xb = np.repeat(xcoo.data.astype(np.int64) - 1, reps)
        starts = yi.indptr[xcoo.col]
        within = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
        pos = np.repeat(starts, reps) + within
        zk = yi.indices[pos]
        yb = yi.data[pos].astype(np.int64) - 1
        shape = (xi.shape[0], yi.shape[1])
        block = (x.block[1] if transpose_x else x.block[0], y.block[1])
        key = zi.astype(np.int64) * shape[1] + zk
        unique, inverse = np.unique(key, return_inverse=True)
        self.z = _Bsr(shape, block, unique // shape[1], unique % shape[1], x.device)
        order = np.argsort(inverse, kind="stable")
        counts = np.bincount(inverse, minlength=unique.size)
        dev = x.device
        self.pair_offsets = wp.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32), device=dev)
        self.pair_x = wp.array(xb[order].astype(np.int32), device=dev)
        self.pair_y = wp.array(yb[order].astype(np.int32), device=dev)
        self.x, self.y = x, y
        self.lanes = xb.size >= PRODUCT_LANES_MIN_PAIRS * max(self.z.nnz, 1)
        self.kernel = _product_kernel(x.dtype, y.dtype, self.z.dtype, transpose_x, self.lanes)

    def run(self) -> None:
        args = dict(
            inputs=[self.pair_offsets, self.pair_x, self.pair_y, self.x.values, self.y.values],
            outputs=[self.z.values],
            device=self.x.device,
        )
        if self.lanes:
            wp.launch_tiled(self.kernel, dim=[self.z.nnz], block_dim=MV_LANES, **args)
        else:
            wp.launch(self.kernel, dim=self.z.nnz, **args)


# ---------------------------------------------------------------------------------------
# Host: the hierarchy's structure, built once
# ---------------------------------------------------------------------------------------


def _aggregates(graph: sp.csr_matrix, eligible: np.ndarray) -> np.ndarray:
    """Aggregate per node (−1: ineligible or alone), by :func:`newton_vbd.coarse.aggregate`."""
    inside = (sp.diags(eligible.astype(np.float64)) @ graph @ sp.diags(eligible.astype(np.float64))).tocsr()
    inside.eliminate_zeros()
    return aggregate(inside, eligible)


def _node_graph(graph: sp.csr_matrix, agg: np.ndarray) -> sp.csr_matrix:
    keep = np.flatnonzero(agg >= 0)
    count = int(agg.max()) + 1
    t = sp.csr_matrix((np.ones(keep.size), (keep, agg[keep])), shape=(graph.shape[0], count))
    g = (t.T @ graph @ t).tocsr()
    g.setdiag(0.0)
    g.eliminate_zeros()
    g.data[:] = 1.0
    return g


class _Level:
    """One coarse level ℓ ≥ 1: its operator Aₗ (6×6 blocks), smoother and prolongator to ℓ + 1."""


def _slots(offsets: np.ndarray, columns: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Position of each (row, col) in a CSR pattern with sorted columns per row (−1 where absent)."""
    n = offsets.size - 1
    width = int(max(cols.max(initial=0), columns.max(initial=0))) + 1
    keys = np.repeat(np.arange(n, dtype=np.int64), np.diff(offsets)) * width + columns.astype(np.int64)
    query = rows.astype(np.int64) * width + cols.astype(np.int64)
    pos = np.minimum(np.searchsorted(keys, query), max(keys.size - 1, 0))
    return np.where(keys[pos] == query, pos, -1)


class Multilevel:
    """The hierarchy of a :class:`~newton_vbd.particles.ParticleSystem` and its cycle (module docstring)."""

    def __init__(self, model, topology, active: dict[str, np.ndarray], flags: ElementFlags, device):
        self.device = device
        n = int(model.particle_count)
        self.n = n
        mass = model.particle_mass.numpy()
        pflags = model.particle_flags.numpy()
        free = (mass > 0.0) & ((pflags & int(ParticleFlags.ACTIVE)) != 0)
        world = model.particle_world.numpy() if model.particle_world is not None else np.zeros(n, np.int32)
        world = np.unique(world, return_inverse=True)[1].reshape(n)  # 0, 1, … (world −1, global, too)
        edges = coloring.graph_edges(topology.restricted(active))
        if len(edges):
            edges = edges[world[edges[:, 0]] == world[edges[:, 1]]]
        graph = _graph(n, edges)
        self.flags = flags
        self.kinds = [k for k in scene_kinds(flags)]

        # ---- level 1 aggregates of the free vertices, then aggregates of aggregates
        agg = _aggregates(graph, free)
        if not (agg >= 0).any():
            raise ValueError(
                "VBDConfig.multilevel needs free vertices joined by elements to aggregate; this model has none "
                "(leave multilevel off)"
            )
        aggs = [agg]
        node_world = [np.zeros(int(agg.max()) + 1, np.int64)]
        node_world[0][agg[agg >= 0]] = world[agg >= 0]
        g = _node_graph(graph, agg)
        while True:
            count = g.shape[0]
            per_world = np.bincount(node_world[-1], minlength=1)
            if 6 * per_world.max() <= COARSEST_DOFS:
                break
            nxt = _aggregates(g, np.ones(count, dtype=bool))
            alone = np.flatnonzero(nxt < 0)  # a node no aggregate took: its own parent
            base = int(nxt.max()) + 1 if (nxt >= 0).any() else 0
            nxt[alone] = base + np.arange(alone.size)
            if int(nxt.max()) + 1 >= count:
                break
            w = np.zeros(int(nxt.max()) + 1, np.int64)
            w[nxt] = node_world[-1]
            aggs.append(nxt)
            node_world.append(w)
            g = _node_graph(g, nxt)
        self.aggs = aggs
        self.dof_counts = [6 * (int(a.max()) + 1) for a in aggs]
        dev = device

        # ---- the fine Hessian H: pattern = diagonal + corner pairs of free corners
        rows, cols = [np.arange(n)], [np.arange(n)]
        pairs = {}
        self.assembled = [k for k in self.kinds if k.name in ("tets", "springs") or k.pair_hessian is not None]
        for kind in self.assembled:
            ids = np.flatnonzero(active[kind.name])
            elem = topology.elements(kind.name)[ids]
            c = kind.corners
            r = elem[:, np.repeat(np.arange(c), c)]
            q = elem[:, np.tile(np.arange(c), c)]
            ok = (r >= 0) & (q >= 0) & free[np.maximum(r, 0)] & free[np.maximum(q, 0)]
            pairs[kind.name] = (ids, r, q, ok)
            rows.append(r[ok])
            cols.append(q[ok])
        key = np.unique(np.concatenate(rows).astype(np.int64) * n + np.concatenate(cols))
        self.H = _Bsr((n, n), (3, 3), key // n, key % n, dev)
        self.diag_slot = wp.array(self.H.slots(np.arange(n), np.arange(n)).astype(np.int32), device=dev)
        self.element_slots = {}
        for name, (ids, r, q, ok) in pairs.items():
            slot = np.full(r.shape, -1, dtype=np.int64)
            slot[ok] = self.H.slots(r[ok], q[ok])
            full = np.full((topology.elements(name).shape[0], slot.shape[1]), -1, dtype=np.int32)
            full[ids] = slot
            self.element_slots[name] = wp.array(full, dtype=wp.int32, device=dev)

        # ---- level 1: tentative P̃ (one block per aggregated vertex), W = H P̃, P (W's pattern)
        na = int(agg.max()) + 1
        members = np.flatnonzero(agg >= 0)
        self.tentative = _Bsr((n, na), (3, 6), members, agg[members], dev)
        self.fine_rows = wp.array(self.tentative.rows.astype(np.int32), device=dev)
        self.fine_cols = wp.array(self.tentative.cols.astype(np.int32), device=dev)
        order = np.argsort(agg[members], kind="stable")
        counts = np.bincount(agg[members], minlength=na)
        self.agg_offsets = wp.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32), device=dev)
        self.agg_members = wp.array(members[order].astype(np.int32), device=dev)
        self.vertex_weight = wp.array(np.ones(n, np.float32), device=dev)
        self.centroid = [wp.zeros(na, dtype=wp.vec3, device=dev)]
        self.W = _Product(self.H, self.tentative)
        W = self.W.z
        self.W_row = wp.array(W.rows.astype(np.int32), device=dev)
        self.W_tentative_slot = wp.array(self.tentative.slots(W.rows, W.cols).astype(np.int32), device=dev)
        self.P = _Bsr((n, na), (3, 6), W.rows, W.cols, dev)  # W's pattern, in the same order
        self.HP = _Product(self.H, self.P)
        self.inv_diag3 = wp.zeros(n, dtype=wp.mat33, device=dev)

        # ---- coarse levels ℓ = 1..L: A₁ = Pᵀ H P, Aₗ₊₁ = P̃ₗᵀ Aₗ P̃ₗ
        self.levels = []
        self.A1 = _Product(self.P, self.HP.z, transpose_x=True)
        A = self.A1.z
        child_weight = counts.astype(np.float32)
        for li in range(len(aggs)):
            lv = _Level()
            lv.A = A
            m = A.shape[0]
            lv.count = m
            lv.diag_slot = wp.array(A.slots(np.arange(m), np.arange(m)).astype(np.int32), device=dev)
            lv.inv_diag = wp.zeros(m, dtype=mat66, device=dev)
            lv.z = wp.zeros(m, dtype=vec6, device=dev)
            lv.zt = wp.zeros(m, dtype=vec6, device=dev)  # the iterate before the way up
            lv.b = wp.zeros(m, dtype=vec6, device=dev)
            lv.r = wp.zeros(m, dtype=vec6, device=dev)
            lv.weight = wp.array(child_weight, device=dev)  # fine vertices per node
            self.levels.append(lv)
            if li + 1 < len(aggs):
                nxt = aggs[li + 1]
                mc = int(nxt.max()) + 1
                lv.P = _Bsr((m, mc), (6, 6), np.arange(m), nxt, dev)
                lv.rows = wp.array(lv.P.rows.astype(np.int32), device=dev)
                lv.cols = wp.array(lv.P.cols.astype(np.int32), device=dev)
                order = np.argsort(nxt, kind="stable")
                c_counts = np.bincount(nxt, minlength=mc)
                lv.child_offsets = wp.array(np.concatenate([[0], np.cumsum(c_counts)]).astype(np.int32), device=dev)
                lv.children = wp.array(order.astype(np.int32), device=dev)
                lv.AP = _Product(A, lv.P)
                lv.galerkin = _Product(lv.P, lv.AP.z, transpose_x=True)
                A = lv.galerkin.z
                self.centroid.append(wp.zeros(mc, dtype=wp.vec3, device=dev))
                child_weight = np.bincount(nxt, weights=child_weight, minlength=mc).astype(np.float32)

        # ---- the coarsest level: dense per world
        last = self.levels[-1]
        worlds = node_world[-1]
        m = last.count
        order = np.argsort(worlds, kind="stable")
        wids, size = np.unique(worlds, return_counts=True)
        start = np.concatenate([[0], np.cumsum(size)])
        dofs = 6 * size
        self.world_count = int(wids.size)
        self.world_node_start = wp.array(start.astype(np.int32), device=dev)
        self.world_nodes = wp.array(order.astype(np.int32), device=dev)
        self.world_size = wp.array(dofs.astype(np.int32), device=dev)
        offsets = np.concatenate([[0], np.cumsum(dofs.astype(np.int64) ** 2)[:-1]])
        self.world_offset = wp.array(offsets.astype(np.int32), device=dev)
        local = np.empty(m, dtype=np.int64)
        local[order] = np.arange(m) - start[np.searchsorted(wids, worlds[order])]
        self.node_world = wp.array(np.searchsorted(wids, worlds).astype(np.int32), device=dev)
        self.node_local = wp.array(local.astype(np.int32), device=dev)
        self.dense = wp.zeros(int((dofs.astype(np.int64) ** 2).sum()), dtype=wp.float64, device=dev)
        self.coarsest_row = wp.array(last.A.rows.astype(np.int32), device=dev)
        self.coarsest_col = wp.array(last.A.cols.astype(np.int32), device=dev)

        # ---- cycle buffers
        self.force = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.direction = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.x_trials = wp.zeros((LINE_SEARCH_TRIALS, n), dtype=wp.vec3, device=dev)
        m1 = self.levels[0].count
        self.cg = {name: wp.zeros(m1, dtype=vec6, device=dev) for name in ("x", "r", "z", "p", "p_old", "ap")}
        self.rhs = wp.zeros(m1, dtype=vec6, device=dev)
        self.rhs_scratch = wp.zeros(m1, dtype=vec6, device=dev)

        self.cg_cap = LEVEL1_CG_ITERATIONS  # read when built (tests and probes set the module's constants)
        self.cg_tol2 = LEVEL1_CG_TOLERANCE**2
        self.pap = _RZ + self.cg_cap + 1  # CG step k's pᵀAp in slot pap + k
        self.scalars = wp.zeros(self.pap + self.cg_cap + 1, dtype=wp.float64, device=dev)
        self.force_kernel = make_force_kernel(flags)
        self.trial_kernels = [make_trial_energy_kernel(kind) for kind in self.kinds]
        from .multilevel_contacts import ContactTerms  # particle–shape contacts in the correction (its hooks)

        self.contact_terms = ContactTerms(n, dev)

    # ------------------------------------------------------------------ device: rebuild

    def rebuild(self, system, state_in, state_out, dt: float) -> None:
        """The hierarchy at the iterate: H, P̃, P, every Galerkin product, block inverses, the coarsest inverse."""
        dev, model = self.device, system.model
        x, x_prev = state_out.particle_q, state_in.particle_q
        in_contact = self.contact_terms.held(system)  # > 0: contact terms not in H (multilevel_contacts)
        self.H.values.zero_()
        wp.launch(
            assemble_diagonal,
            dim=self.n,
            inputs=[model.particle_mass, model.particle_flags, self.diag_slot, dt],
            outputs=[self.H.values],
            device=dev,
        )
        self.contact_terms.assemble(system, in_contact, self.diag_slot, x, x_prev, dt, self.H.values)  # H_ii += H_c
        if "tets" in self.element_slots:
            tets = system.elements.tets
            wp.launch(
                assemble_tets,
                dim=tets.indices.shape[0],
                inputs=[tets, self.element_slots["tets"], x, x_prev, dt],
                outputs=[self.H.values],
                device=dev,
            )
        if "springs" in self.element_slots:
            springs = system.elements.springs
            wp.launch(
                assemble_springs,
                dim=springs.indices.shape[0],
                inputs=[springs, self.element_slots["springs"], x, x_prev, dt],
                outputs=[self.H.values],
                device=dev,
            )
        for kind in self.assembled:
            if kind.pair_hessian is not None:
                wp.launch(
                    make_assemble_kernel(kind),
                    dim=self.element_slots[kind.name].shape[0],
                    inputs=[system.elements, self.element_slots[kind.name], x, x_prev, dt],
                    outputs=[self.H.values],
                    device=dev,
                )
        # P̃ at the iterate's centroids, then P = (I − ω D⁻¹ H) P̃
        wp.launch(
            centroids,
            dim=self.centroid[0].shape[0],
            inputs=[self.agg_offsets, self.agg_members, self.vertex_weight, x],
            outputs=[self.centroid[0]],
            device=dev,
        )
        wp.launch(
            tentative_fine,
            dim=self.fine_rows.shape[0],
            inputs=[self.fine_rows, self.fine_cols, x, self.centroid[0]],
            outputs=[self.tentative.values],
            device=dev,
        )
        wp.launch(
            invert_diagonal3, dim=self.n, inputs=[self.diag_slot, self.H.values], outputs=[self.inv_diag3], device=dev
        )
        self.W.run()
        wp.launch(
            smooth_prolongator,
            dim=self.P.nnz,
            inputs=[
                self.W_row,
                self.W_tentative_slot,
                model.particle_mass,
                model.particle_flags,
                in_contact,
                SMOOTHING_OMEGA,
                self.inv_diag3,
                self.tentative.values,
                self.W.z.values,
            ],
            outputs=[self.P.values],
            device=dev,
        )
        self.HP.run()
        self.A1.run()
        for li, lv in enumerate(self.levels):
            wp.launch(
                invert_diagonal6, dim=lv.count, inputs=[lv.diag_slot, lv.A.values], outputs=[lv.inv_diag], device=dev
            )
            if li + 1 < len(self.levels):
                wp.launch(
                    centroids,
                    dim=self.centroid[li + 1].shape[0],
                    inputs=[lv.child_offsets, lv.children, lv.weight, self.centroid[li]],
                    outputs=[self.centroid[li + 1]],
                    device=dev,
                )
                wp.launch(
                    tentative_coarse,
                    dim=lv.count,
                    inputs=[lv.rows, lv.cols, self.centroid[li], self.centroid[li + 1]],
                    outputs=[lv.P.values],
                    device=dev,
                )
                lv.AP.run()
                lv.galerkin.run()
        last = self.levels[-1]
        self.dense.zero_()
        wp.launch(
            scatter_dense,
            dim=last.A.nnz,
            inputs=[
                self.coarsest_row,
                self.coarsest_col,
                self.node_world,
                self.node_local,
                self.world_offset,
                self.world_size,
                last.A.values,
            ],
            outputs=[self.dense],
            device=dev,
        )
        wp.launch_tiled(
            invert_worlds,
            dim=[self.world_count],
            block_dim=COARSEST_LANES,
            inputs=[self.world_offset, self.world_size, self.dense],
            device=dev,
        )

    # ------------------------------------------------------------------ device: cycle

    def _vcycle(
        self, li: int, b: wp.array, z: wp.array, presmoothed: bool = False, rz_slot: int = -1, gate: int = -1
    ) -> None:
        """z ≈ Aₗ⁻¹ b: damped block Jacobi, the next level's correction, damped block Jacobi; exact at the coarsest.

        ``presmoothed``: the level's zt holds the first smoothing ω D⁻¹ b already (fused into the
        kernel that made b); ``rz_slot`` ≥ 0: the last smoothing also sums b · z there (the rᵀz of CG);
        ``gate`` ≥ 0: every launch does nothing once level 1's CG has stopped (:func:`_cg_stopped`)."""
        dev = self.device
        lv = self.levels[li]
        gated = (gate, self.cg_tol2)
        if li == len(self.levels) - 1:
            wp.launch_tiled(
                coarsest_solve,
                dim=[lv.count],
                block_dim=COARSEST_LANES,
                inputs=[
                    self.world_offset,
                    self.world_size,
                    self.world_node_start,
                    self.world_nodes,
                    self.node_world,
                    self.node_local,
                    self.dense,
                    b,
                    self.scalars,
                    *gated,
                ],
                outputs=[z],
                device=dev,
            )
            if rz_slot >= 0:
                wp.launch(dot6, dim=lv.count, inputs=[b, z, rz_slot, self.scalars], device=dev)
            return
        nxt = self.levels[li + 1]
        coarsest = li + 1 == len(self.levels) - 1
        if not presmoothed:
            wp.launch(jacobi, dim=lv.count, inputs=[lv.inv_diag, b, JACOBI_OMEGA], outputs=[lv.zt], device=dev)
        lv.A.mv(lv.zt, lv.r, alpha=-1.0, beta=1.0, y_in=b, gate=(*gated, self.scalars))
        smooth = None if coarsest else (nxt.inv_diag, JACOBI_OMEGA, nxt.zt)
        lv.P.mv(lv.r, nxt.b, transpose=True, smooth=smooth, gate=(*gated, self.scalars))
        self._vcycle(li + 1, nxt.b, nxt.z, presmoothed=not coarsest, gate=gate)
        A = lv.A
        args = dict(
            inputs=[A._d_offsets, A._d_blocks, A._d_cols, A.values, lv.P.values, lv.cols, lv.zt, nxt.z, b]
            + [lv.inv_diag, JACOBI_OMEGA, rz_slot, self.scalars, *gated],
            outputs=[z],
            device=dev,
        )
        if A.lanes(transpose=False):
            wp.launch_tiled(_post_smooth_kernel(True), dim=[lv.count], block_dim=MV_LANES, **args)
        else:
            wp.launch(_post_smooth_kernel(False), dim=lv.count, **args)

    def _level1_solve(self, b: wp.array) -> wp.array:
        """e ≈ A₁⁻¹ b: CG preconditioned by the V-cycle, at most ``cg_cap`` (LEVEL1_CG_ITERATIONS)
        steps after the first, stopped on the device at rᵀz ≤ tol² r₀ᵀz₀ (LEVEL1_CG_TOLERANCE): step k's
        launches and the V-cycle after it test step k's rᵀz (:func:`_cg_stopped`) and do nothing once
        stopped, the last step still summing scalars[_RE] += b · e (the scalars cleared before)."""
        dev, cg, s = self.device, self.cg, self.scalars
        lv = self.levels[0]
        m = lv.count
        if len(self.levels) == 1:  # one level: the dense solve is exact
            self._vcycle(0, b, cg["x"])
            wp.launch(dot6, dim=m, inputs=[b, cg["x"], _RE, s], device=dev)
            return cg["x"]
        wp.launch(cg_start, dim=m, inputs=[lv.inv_diag, b, JACOBI_OMEGA], outputs=[cg["x"], cg["r"], lv.zt], device=dev)
        if self.cg_cap == 0:
            self._vcycle(0, cg["r"], cg["x"], presmoothed=True)
            wp.launch(dot6, dim=m, inputs=[b, cg["x"], _RE, s], device=dev)
            return cg["x"]
        self._vcycle(0, cg["r"], cg["z"], presmoothed=True, rz_slot=_RZ)
        A = lv.A
        for k in range(self.cg_cap + 1):
            last = k == self.cg_cap
            gate = _RZ + k if k > 0 else -1  # step 0 always runs
            p, p_old = (cg["p"], cg["p_old"]) if k % 2 == 0 else (cg["p_old"], cg["p"])
            args = dict(
                inputs=[A._d_offsets, A._d_blocks, A._d_cols, A.values, s, _RZ + k, int(k == 0), cg["z"], p_old]
                + [self.pap + k, gate, self.cg_tol2],
                outputs=[p, cg["ap"]],
                device=dev,
            )
            if A.lanes(transpose=False):
                wp.launch_tiled(_direction_product_kernel(True), dim=[m], block_dim=MV_LANES, **args)
            else:
                wp.launch(_direction_product_kernel(False), dim=m, **args)
            wp.launch(
                cg_step,
                dim=m,
                inputs=[s, _RZ + k, self.pap + k, p, cg["ap"], lv.inv_diag, JACOBI_OMEGA, int(not last), b]
                + [_RE if last else -1, gate, self.cg_tol2],
                outputs=[cg["x"], cg["r"], lv.zt],
                device=dev,
            )
            if last:
                break
            self._vcycle(0, cg["r"], cg["z"], presmoothed=True, rz_slot=_RZ + k + 1, gate=gate)
        return cg["x"]

    def correct(self, system, state_in, state_out, dt: float, iteration: int) -> None:
        """One coarse correction of the iterate (launches only; rebuilds every REBUILD_INTERVAL)."""
        dev, model = self.device, system.model
        if iteration % REBUILD_INTERVAL == 0:
            self.rebuild(system, state_in, state_out, dt)
        x, x_prev = state_out.particle_q, state_in.particle_q
        in_contact = self.contact_terms.held(system)  # > 0: contact terms not in f (multilevel_contacts)
        wp.launch_tiled(
            self.force_kernel,
            dim=[self.n],
            block_dim=MV_LANES,
            inputs=[
                model.particle_mass,
                model.particle_flags,
                in_contact,
                system.elements,
                system._target_d,
                x,
                x_prev,
                system._d,
                dt,
            ],
            outputs=[self.force],
            device=dev,
        )
        self.contact_terms.add_force(system, in_contact, x, x_prev, dt, self.force)  # f += f_c
        lv = self.levels[0]
        b, ae = self.rhs, self.rhs_scratch
        self.scalars.zero_()
        self.P.mv(self.force, b, transpose=True)
        e = self._level1_solve(b)  # and (Pᵀf)·e
        lv.A.mv(e, ae, dot=(_EAE, self.scalars))  # eᵀ A₁ e
        self.P.mv(e, self.direction)
        wp.launch(
            hold_direction,
            dim=self.n,
            inputs=[model.particle_mass, model.particle_flags, in_contact, self.direction],
            device=dev,
        )
        chunks = (self.n + SUM_CHUNK - 1) // SUM_CHUNK
        wp.launch_tiled(
            trial_positions,
            dim=[chunks],
            block_dim=SUM_LANES,
            inputs=[self.scalars, model.particle_mass, system._target_d, x, system._d, self.direction, dt],
            outputs=[self.x_trials],
            device=dev,
        )
        for first, count in ((0, 1), (1, LINE_SEARCH_TRIALS - 1)):  # α₀ is taken mostly: its pass alone first
            for kind, kernel in zip(self.kinds, self.trial_kernels):
                elements = getattr(system.elements, kind.name).indices.shape[0]
                wp.launch_tiled(
                    kernel,
                    dim=[(elements + SUM_CHUNK - 1) // SUM_CHUNK],
                    block_dim=SUM_LANES,
                    inputs=[self.scalars, first, count, elements, system.elements, x, self.x_trials, x_prev, dt],
                    device=dev,
                )
            self.contact_terms.trial_energy(system, first, count, self.scalars, x, self.x_trials, x_prev, dt)  # + ΔE_c
        wp.launch(
            apply_correction,
            dim=self.n,
            inputs=[self.scalars, self.direction, x_prev],
            outputs=[x, system._d],
            device=dev,
        )
