"""Stable Neo-Hookean tetrahedra (the paper's volumetric model), with strain-rate damping.

    F = [x₁ − x₀, x₂ − x₀, x₃ − x₀] Dm⁻¹,  J = det F,  λ' = λ + μ,  α = 1 + μ/λ'
    E = V (½ μ (tr FᵀF − 3) + ½ λ' (J − α)² − μ²/(2λ')) + (2 k_d V / h) ‖G − Gᵗ‖²_F

(Smith et al. 2018 without the log term, with their Lamé mapping λ' = λ + μ; the constant
makes E = 0 at rest.) Corner c enters F through the 3-vector m (a row of Dm⁻¹, or minus
their sum for corner 0): ∂F/∂x_c = I ⊗ mᵀ, ∂J/∂x_c = cof(F) m, so

    ∂E/∂x_c = V (μ F m + λ' (J − α) cof(F) m)
    ∂²E/∂x_c² = V (μ ‖m‖² I + λ' (cof(F) m)(cof(F) m)ᵀ)

which is exact and PSD: the (J − α) ∂²J/∂x_c² term vanishes identically for a diagonal block.
The damping part is the membrane's on 3×3 F; its (mᵀ S_d m) I term is clamped at 0.
A tet with μ = λ = 0 carries no energy, its damping included (Newton's disabled element).
"""

import functools
import math

import numpy as np
import warp as wp

from ..checks import MIN_REST_MEASURE, check_finite_nonnegative, first_bad, host
from ..types import MODULE_OPTIONS, Elements, LayoutFunctions, TetData, TetRecord
from .float64 import (
    ElementBlock,
    Terms,
    chain_stress_hessian,
    corner_gradient,
    deformation,
    green_strain,
    norm,
    np64,
    strain_prev,
)


@wp.func
def _corner_weights(Dm_inv: wp.mat33, corner: int) -> wp.vec3:
    """m with ∂F/∂x_corner = I ⊗ mᵀ."""
    if corner == 0:
        return -(
            wp.vec3(Dm_inv[0, 0], Dm_inv[0, 1], Dm_inv[0, 2])
            + wp.vec3(Dm_inv[1, 0], Dm_inv[1, 1], Dm_inv[1, 2])
            + wp.vec3(Dm_inv[2, 0], Dm_inv[2, 1], Dm_inv[2, 2])
        )
    r = corner - 1
    return wp.vec3(Dm_inv[r, 0], Dm_inv[r, 1], Dm_inv[r, 2])


@wp.func
def _corner_weights_selected(Dm_inv: wp.mat33, corner: int) -> wp.vec3:
    """``_corner_weights`` without a branch or a run-time row index: the four candidates, then
    selects (the same expressions, so the same bits)."""
    r0 = wp.vec3(Dm_inv[0, 0], Dm_inv[0, 1], Dm_inv[0, 2])
    r1 = wp.vec3(Dm_inv[1, 0], Dm_inv[1, 1], Dm_inv[1, 2])
    r2 = wp.vec3(Dm_inv[2, 0], Dm_inv[2, 1], Dm_inv[2, 2])
    m0 = -(r0 + r1 + r2)
    return wp.where(corner == 0, m0, wp.where(corner == 1, r0, wp.where(corner == 2, r1, r2)))


@wp.func
def _deformation(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3, Dm_inv: wp.mat33) -> wp.mat33:
    return wp.matrix_from_cols(x1 - x0, x2 - x0, x3 - x0) * Dm_inv


@wp.func
def _green_strain(F: wp.mat33) -> wp.mat33:
    return 0.5 * (wp.transpose(F) * F - wp.identity(n=3, dtype=float))


@wp.func
def _frobenius_sq(A: wp.mat33) -> float:
    return wp.ddot(A, A)


@wp.func
def _coarse_m(Dm_inv: wp.mat33, w: wp.vec4) -> wp.vec3:
    """Σ_a w_a m_a: the move x_a += w_a u changes F by u (Σ_a w_a m_a)ᵀ."""
    return wp.transpose(Dm_inv) * wp.vec3(w[1] - w[0], w[2] - w[0], w[3] - w[0])


# ---------------------------------------------------------------- where a tet's numbers are read
# Two layouts of the same numbers (VBDConfig.tet_layout), one accessor each per number, so the energy
# below is one code path read through either (STYLE: one definition). "arrays": the model's
# tet_indices, tet_poses, tet_materials and our rest volumes V, four arrays; "packed": one 64-byte
# TetRecord per tet with V folded into the moduli (V μ, V λ, V k_d), so its volume factor is 1.
# Every term of E is V times a modulus (the constant V μ²/λ' = (V μ)²/(V λ')), α = 1 + μ/λ' is a ratio
# of moduli, and μ = λ = 0 (a disabled tet) iff V μ = V λ = 0 (V > 0, validated).


@wp.func
def _arrays_index(element: int, corner: int, data: TetData) -> int:
    return data.indices[element, corner]


@wp.func
def _arrays_Dm_inv(element: int, data: TetData) -> wp.mat33:
    return data.Dm_inv[element]


@wp.func
def _arrays_modulus(element: int, k: int, data: TetData) -> float:
    """μ (k = 0), λ (1), k_d (2) [per m³ of rest volume]."""
    return data.materials[element, k]


@wp.func
def _arrays_volume(element: int, data: TetData) -> float:
    """The factor of every modulus: V."""
    return data.rest_volume[element]


@wp.func
def _packed_index(element: int, corner: int, data: TetData) -> int:
    return data.records[element].indices[corner]


@wp.func
def _packed_Dm_inv(element: int, data: TetData) -> wp.mat33:
    return data.records[element].Dm_inv


@wp.func
def _packed_modulus(element: int, k: int, data: TetData) -> float:
    """V μ (k = 0), V λ (1), V k_d (2)."""
    return data.records[element].moduli[k]


@wp.func
def _packed_volume(element: int, data: TetData) -> float:
    """The factor of every modulus: 1 (V is in the moduli)."""
    return 1.0


# "packed_v4": the same records read as four 16-byte loads (CUDA: ld.global.nc.v4, the record's 16
# words in 4 load instructions instead of one a word; the CPU reads the same words one by one). A
# record is 16-byte aligned (64 e bytes into a 256-byte aligned CUDA allocation). Words: 0-3 the
# indices, 4-12 Dm⁻¹ row-major, 13-15 the moduli.
_QUAD = """
#if defined(__CUDA_ARCH__)
    const {t}4 v = __ldg(reinterpret_cast<const {t}4*>(wp::address(records, i)) + q);
    return {r}(v.x, v.y, v.z, v.w);
#else
    const {t}* p = reinterpret_cast<const {t}*>(wp::address(records, i)) + 4 * q;
    return {r}(p[0], p[1], p[2], p[3]);
#endif
"""


@wp.func_native(_QUAD.format(t="float", r="wp::vec4"))
def _record_quad(records: wp.array(dtype=TetRecord), i: int, q: int) -> wp.vec4:
    """Words 4q … 4q + 3 of record i (q = 1, 2, 3)."""
    ...


@wp.func_native(_QUAD.format(t="int", r="wp::vec4i"))
def _record_indices(records: wp.array(dtype=TetRecord), i: int, q: int) -> wp.vec4i:
    """Words 0 … 3 of record i (q = 0): its indices."""
    ...


@wp.func
def _quad_index(element: int, corner: int, data: TetData) -> int:
    return _record_indices(data.records, element, 0)[corner]


@wp.func
def _quad_Dm_inv(element: int, data: TetData) -> wp.mat33:
    a = _record_quad(data.records, element, 1)
    b = _record_quad(data.records, element, 2)
    c = _record_quad(data.records, element, 3)
    return wp.mat33(a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3], c[0])


@wp.func
def _quad_modulus(element: int, k: int, data: TetData) -> float:
    """V μ (k = 0), V λ (1), V k_d (2): words 13 + k."""
    return _record_quad(data.records, element, 3)[1 + k]


@wp.struct
class TetGather:
    """What the branch-free force and Hessian of one tet corner reads (registers, not memory): the corner
    positions x and xᵗ, Dm⁻¹, μ, λ, k_d and the volume factor in the layout's units, the corner."""

    x0: wp.vec3
    x1: wp.vec3
    x2: wp.vec3
    x3: wp.vec3
    p0: wp.vec3
    p1: wp.vec3
    p2: wp.vec3
    p3: wp.vec3
    Dm_inv: wp.mat33
    mu: float
    lam: float
    kd: float
    volume: float
    corner: int


@wp.func
def gathered_force_hessian(g: TetGather, dt: float):
    """The arithmetic of ``tet_force_hessian`` on gathered numbers, with no branch: every case computed,
    then selects for λ' > 0 (the elastic term; its α = 1 + μ/λ' divides by 1 where λ' ≤ 0, a value never
    selected), k_d > 0 (the damping term) and μ = λ = 0 (a disabled tet: 0, 0). Each selected value is
    the branching version's expressions in its order, so the same bits."""
    F = _deformation(g.x0, g.x1, g.x2, g.x3, g.Dm_inv)
    F_prev = _deformation(g.p0, g.p1, g.p2, g.p3, g.Dm_inv)
    m = _corner_weights_selected(g.Dm_inv, g.corner)
    mu = g.mu
    volume = g.volume
    lam = g.lam + mu
    elastic = lam > 0.0
    Fm = F * m
    f0 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    cof_m = m[0] * wp.cross(f1, f2) + m[1] * wp.cross(f2, f0) + m[2] * wp.cross(f0, f1)
    alpha = 1.0 + mu / wp.where(elastic, lam, 1.0)
    grad_e = volume * (mu * Fm + lam * (wp.determinant(F) - alpha) * cof_m)
    hessian_e = volume * (mu * wp.dot(m, m) * wp.identity(n=3, dtype=float) + lam * wp.outer(cof_m, cof_m))
    grad = wp.where(elastic, grad_e, wp.vec3(0.0))
    hessian = wp.where(elastic, hessian_e, wp.mat33(0.0))
    mu_d = 2.0 * g.kd * volume / dt
    S = 2.0 * mu_d * (_green_strain(F) - _green_strain(F_prev))
    Sm = S * m
    grad_d = grad + F * Sm
    hessian_d = hessian + mu_d * (wp.dot(m, m) * (F * wp.transpose(F)) + wp.outer(Fm, Fm))
    hessian_d = hessian_d + wp.max(wp.dot(m, Sm), 0.0) * wp.identity(n=3, dtype=float)
    damped = g.kd > 0.0
    grad = wp.where(damped, grad_d, grad)
    hessian = wp.where(damped, hessian_d, hessian)
    active = mu != 0.0 or g.lam != 0.0
    return wp.where(active, -grad, wp.vec3(0.0)), wp.where(active, hessian, wp.mat33(0.0))


@functools.cache
def tet_functions(layout: str) -> LayoutFunctions:
    """The tet energy read from ``layout`` (``VBDConfig.tet_layout``: "arrays", "packed" or "packed_v4")."""
    index, Dm_inv_of, modulus, volume_of = {
        "arrays": (_arrays_index, _arrays_Dm_inv, _arrays_modulus, _arrays_volume),
        "packed": (_packed_index, _packed_Dm_inv, _packed_modulus, _packed_volume),
        "packed_v4": (_quad_index, _quad_Dm_inv, _quad_modulus, _packed_volume),
    }[layout]

    @wp.func
    def _element_F(element: int, x: wp.array[wp.vec3], data: TetData) -> wp.mat33:
        return _deformation(
            x[index(element, 0, data)],
            x[index(element, 1, data)],
            x[index(element, 2, data)],
            x[index(element, 3, data)],
            Dm_inv_of(element, data),
        )

    @wp.func
    def _strain_prev(element: int, x_prev: wp.array[wp.vec3], data: TetData) -> wp.mat33:
        return _green_strain(_element_F(element, x_prev, data))

    @wp.func
    def _energy_of_F(element: int, F: wp.mat33, x_prev: wp.array[wp.vec3], data: TetData, dt: float) -> float:
        """E of ``element`` at deformation gradient F (a disabled element: 0)."""
        mu = modulus(element, 0, data)
        lam = modulus(element, 1, data) + mu
        if mu == 0.0 and modulus(element, 1, data) == 0.0:
            return 0.0
        volume = volume_of(element, data)
        energy = float(0.0)
        if lam > 0.0:
            alpha = 1.0 + mu / lam
            dJ = wp.determinant(F) - alpha
            energy = volume * (0.5 * mu * (wp.ddot(F, F) - 3.0) + 0.5 * lam * dJ * dJ - 0.5 * mu * mu / lam)
        kd = modulus(element, 2, data)
        if kd > 0.0:
            energy += 2.0 * kd * volume / dt * _frobenius_sq(_green_strain(F) - _strain_prev(element, x_prev, data))
        return energy

    @wp.func
    def tet_energy(
        element: int,
        corner: int,
        p: wp.vec3,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: TetData,
        dt: float,
    ) -> float:
        x0 = x[index(element, 0, data)]
        x1 = x[index(element, 1, data)]
        x2 = x[index(element, 2, data)]
        x3 = x[index(element, 3, data)]
        if corner == 0:
            x0 = p
        elif corner == 1:
            x1 = p
        elif corner == 2:
            x2 = p
        elif corner == 3:
            x3 = p
        return _energy_of_F(element, _deformation(x0, x1, x2, x3, Dm_inv_of(element, data)), x_prev, data, dt)

    @wp.func
    def _force_hessian_m(element: int, m: wp.vec3, F: wp.mat33, x_prev: wp.array[wp.vec3], data: TetData, dt: float):
        """−∂E/∂u and ∂²E/∂u² at F for the move δF = u mᵀ (a corner's m, or a coarse direction's Σ_a w_a m_a)."""
        volume = volume_of(element, data)
        mu = modulus(element, 0, data)
        lam = modulus(element, 1, data) + mu
        Fm = F * m
        grad = wp.vec3(0.0)
        hessian = wp.mat33(0.0)
        if lam > 0.0:
            f0 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
            f1 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
            f2 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
            # cof(F) m = Σ_a m_a ∂J/∂f_a with ∂J/∂f0 = f1 × f2 and cyclic.
            cof_m = m[0] * wp.cross(f1, f2) + m[1] * wp.cross(f2, f0) + m[2] * wp.cross(f0, f1)
            alpha = 1.0 + mu / lam
            grad = volume * (mu * Fm + lam * (wp.determinant(F) - alpha) * cof_m)
            hessian = volume * (mu * wp.dot(m, m) * wp.identity(n=3, dtype=float) + lam * wp.outer(cof_m, cof_m))
        kd = modulus(element, 2, data)
        if kd > 0.0:
            mu_d = 2.0 * kd * volume / dt
            S = 2.0 * mu_d * (_green_strain(F) - _strain_prev(element, x_prev, data))
            Sm = S * m
            grad += F * Sm
            hessian += mu_d * (wp.dot(m, m) * (F * wp.transpose(F)) + wp.outer(Fm, Fm))
            hessian += wp.max(wp.dot(m, Sm), 0.0) * wp.identity(n=3, dtype=float)
        return -grad, hessian

    @wp.func
    def tet_force_hessian(
        element: int,
        corner: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: TetData,
        dt: float,
    ):
        if modulus(element, 0, data) == 0.0 and modulus(element, 1, data) == 0.0:
            return wp.vec3(0.0), wp.mat33(0.0)
        F = _element_F(element, x, data)
        return _force_hessian_m(element, _corner_weights(Dm_inv_of(element, data), corner), F, x_prev, data, dt)

    @wp.func
    def tet_gather(
        element: int, corner: int, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TetData
    ) -> TetGather:
        """Every number the branch-free force and Hessian of ``corner`` reads (the four indices once)."""
        g = TetGather()
        i0 = index(element, 0, data)
        i1 = index(element, 1, data)
        i2 = index(element, 2, data)
        i3 = index(element, 3, data)
        g.Dm_inv = Dm_inv_of(element, data)
        g.mu = modulus(element, 0, data)
        g.lam = modulus(element, 1, data)
        g.kd = modulus(element, 2, data)
        g.volume = volume_of(element, data)
        g.x0 = x[i0]
        g.x1 = x[i1]
        g.x2 = x[i2]
        g.x3 = x[i3]
        g.p0 = x_prev[i0]
        g.p1 = x_prev[i1]
        g.p2 = x_prev[i2]
        g.p3 = x_prev[i3]
        g.corner = corner
        return g

    @wp.func
    def tet_force_hessian_branch_free(
        element: int,
        corner: int,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        data: TetData,
        dt: float,
    ):
        """``tet_force_hessian`` with no data-dependent branch (``VBDConfig.branch_free``): every load
        first (``tet_gather``), then ``gathered_force_hessian``."""
        return gathered_force_hessian(tet_gather(element, corner, x, x_prev, data), dt)

    @wp.func
    def tet_coarse_force_hessian(
        element: int, w: wp.vec4, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TetData, dt: float
    ):
        """−∂E/∂u and ∂²E/∂u² of the move x_a += w_a u (the corner formulas with m = Σ_a w_a m_a, exact
        for the same reason: δF = u mᵀ is rank one, so det(F + u mᵀ) is affine in u), and E."""
        if modulus(element, 0, data) == 0.0 and modulus(element, 1, data) == 0.0:
            return wp.vec3(0.0), wp.mat33(0.0), 0.0
        F = _element_F(element, x, data)
        f, h = _force_hessian_m(element, _coarse_m(Dm_inv_of(element, data), w), F, x_prev, data, dt)
        return f, h, _energy_of_F(element, F, x_prev, data, dt)

    @wp.func
    def tet_coarse_energy(
        element: int, w: wp.vec4, u: wp.vec3, x: wp.array[wp.vec3], x_prev: wp.array[wp.vec3], data: TetData, dt: float
    ) -> float:
        """E of ``element`` after the move x_a += w_a u."""
        F = _element_F(element, x, data) + wp.outer(u, _coarse_m(Dm_inv_of(element, data), w))
        return _energy_of_F(element, F, x_prev, data, dt)

    return LayoutFunctions(
        tet_energy,
        tet_force_hessian,
        tet_coarse_force_hessian,
        tet_coarse_energy,
        tet_force_hessian_branch_free,
        tet_gather,
    )


# The tets of every path but the packed one-thread block solve (VBDConfig.tet_layout="arrays" everywhere).
tet_energy, tet_force_hessian, tet_coarse_force_hessian, tet_coarse_energy, _, _ = tet_functions("arrays")


# ---------------------------------------------------------------- model side (the element-kind table)


@wp.func
def tet_view(elements: Elements):
    """The tets and their per-vertex adjacency inside :class:`Elements`."""
    return elements.tets, elements.tets_adj


def rest_volumes(tet_poses: np.ndarray) -> np.ndarray:
    """Rest volume V = 1 / (6 det Dm⁻¹) of each tet [m³] (negative: inverted)."""
    poses = np.asarray(tet_poses, dtype=np.float64).reshape(-1, 3, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = np.linalg.det(poses)
        return 1.0 / (6.0 * det)


def tet_upload(model, device) -> TetData:
    """Views of ``model.tet_*`` plus the derived rest volumes."""
    data = TetData()
    data.indices = model.tet_indices
    data.Dm_inv = model.tet_poses
    volume = rest_volumes(model.tet_poses.numpy()).astype(np.float32)
    data.rest_volume = wp.array(volume, dtype=float, device=device)
    data.materials = model.tet_materials
    return data


def _pack_records(
    indices: wp.array2d[wp.int32],
    Dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    materials: wp.array2d[float],
    records_out: wp.array[TetRecord],
):
    e = wp.tid()
    volume = rest_volume[e]
    record = TetRecord()
    record.indices = wp.vec4i(indices[e, 0], indices[e, 1], indices[e, 2], indices[e, 3])
    record.Dm_inv = Dm_inv[e]
    record.moduli = wp.vec3(volume * materials[e, 0], volume * materials[e, 1], volume * materials[e, 2])
    records_out[e] = record


@functools.cache
def _pack_kernel():
    """Compiled only where ``VBDConfig.tet_layout="packed"`` asks for it."""
    return wp.kernel(_pack_records, name="vbd_pack_tet_records", module="unique", module_options=MODULE_OPTIONS)


def pack_tet_records(data: TetData, device) -> None:
    """``data.records`` (allocated on the first call) from ``data``'s arrays: one :class:`TetRecord` per
    tet (``VBDConfig.tet_layout="packed"``). Launches only after the first call (capturable: tearing)."""
    n = data.indices.shape[0]
    if data.records is None or data.records.shape[0] != n:
        data.records = wp.empty(n, dtype=TetRecord, device=device)
        if data.records.ptr % 64:  # "packed_v4" reads 16-byte words; a record is to fill two sectors
            raise RuntimeError(
                f"the tet records' allocation is at {data.records.ptr:#x}, not 64-byte aligned (Warp allocates "
                '64-byte aligned on the CPU, 256 on CUDA); use VBDConfig.tet_layout="arrays"'
            )
    wp.launch(
        _pack_kernel(),
        dim=n,
        inputs=[data.indices, data.Dm_inv, data.rest_volume, data.materials],
        outputs=[data.records],
        device=device,
    )


def tet_active(model, rows: np.ndarray) -> np.ndarray:
    """Tets with μ or λ ≠ 0 (Newton's convention for a disabled element)."""
    if not rows.shape[0]:
        return np.zeros(0, dtype=bool)
    m = host(model.tet_materials).reshape(rows.shape[0], -1)
    return (m[:, 0] != 0.0) | (m[:, 1] != 0.0)


def tet_validate(model, rows: np.ndarray) -> None:
    volume = rest_volumes(host(model.tet_poses))
    bad = first_bad(~np.isfinite(volume) | (np.abs(volume) < MIN_REST_MEASURE))
    if bad is not None:
        raise ValueError(
            f"tet {bad} (vertices {rows[bad].tolist()}) is degenerate at rest (volume {volume[bad]:.3g} m³); "
            "remove it or move its vertices off a common plane"
        )
    bad = first_bad(volume < 0.0)
    if bad is not None:
        raise ValueError(
            f"tet {bad} (vertices {rows[bad].tolist()}) is inverted at rest (signed volume {volume[bad]:.3g} m³, "
            f"{np.count_nonzero(volume < 0.0)} inverted tets); swap two of its vertices so the rest volume is positive"
        )
    check_finite_nonnegative(
        host(model.tet_materials),
        "model.tet_materials (mu, lambda, damping)",
        "Lamé parameters and damping must be >= 0",
    )


# ---------------------------------------------------------------- float64 reference
# The same energy in NumPy float64 for newton_vbd.reference (conventions in energies/float64.py).


def reference_block(model, rows: np.ndarray) -> ElementBlock:
    """The tets of ``model`` with μ or λ ≠ 0, float64; V = 1 / (6 det Dm⁻¹)."""
    n = rows.shape[0]
    mat = np64(model.tet_materials, (n, 3)) if n else np.zeros((0, 3))
    inv_dm = np64(model.tet_poses, (n, 3, 3)) if n else np.zeros((0, 3, 3))
    data = {
        "inv_dm": inv_dm,
        "volume": 1.0 / (6.0 * np.linalg.det(inv_dm)) if n else np.zeros(0),
        "mu": mat[:, 0].copy(),
        "lam": mat[:, 1].copy(),
        "damping": mat[:, 2].copy(),
    }
    return ElementBlock(rows, data).subset((data["mu"] != 0.0) | (data["lam"] != 0.0))


def reference_terms(X, X_prev, data, dt, prev=None, scales=True) -> Terms:
    """Stable Neo-Hookean, λ' = λ + μ, α = 1 + μ/λ':
    E = V (½ μ (tr FᵀF − 3) + ½ λ' (J − α)² − μ²/(2λ')) + (2 k_d V / h) ‖G − Gᵗ‖²_F."""
    prev = strain_prev(X_prev, data) if prev is None else prev
    inv_dm, vol = data["inv_dm"], data["volume"]
    mu, lam, kd = data["mu"], data["lam"], data["damping"]
    lam_p = lam + mu
    alpha = 1.0 + mu / lam_p
    F = deformation(X, inv_dm)
    dG = green_strain(F) - prev["strain"]
    J = np.linalg.det(F)
    f0, f1, f2 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
    cof = np.stack([np.cross(f1, f2), np.cross(f2, f0), np.cross(f0, f1)], axis=2)  # ∂J/∂F
    norm_F = norm(F, (1, 2))
    c_damp = 2.0 * kd * vol / dt
    energy = vol * (0.5 * mu * (norm_F**2 - 3.0) + 0.5 * lam_p * (J - alpha) ** 2 - mu**2 / (2.0 * lam_p))
    energy += c_damp * norm(dG, (1, 2)) ** 2
    P = (vol * mu)[:, None, None] * F + (vol * lam_p * (J - alpha))[:, None, None] * cof
    P += (2.0 * c_damp)[:, None, None] * (F @ dG)
    terms = Terms(energy, corner_gradient(P @ np.swapaxes(inv_dm, 1, 2)))
    if scales:
        g_abs = 0.5 * (norm_F**2 + prev["norm_F"] ** 2) + math.sqrt(3.0)
        terms.energy_scale = (
            vol * (0.5 * mu * (norm_F**2 + 3.0) + 0.5 * lam_p * (np.abs(J) + alpha) ** 2 + mu**2 / (2.0 * lam_p))
            + c_damp * g_abs**2
        )
        p_abs = vol * (mu * norm_F + lam_p * (np.abs(J) + alpha) * norm(cof, (1, 2))) + 2.0 * c_damp * norm_F * g_abs
        terms.gradient_scale = norm(inv_dm, (1, 2)) * p_abs
    return terms


def reference_hessian(X, data, prev, dt) -> np.ndarray:
    inv_dm, vol = data["inv_dm"], data["volume"]
    mu, lam, kd = data["mu"], data["lam"], data["damping"]
    lam_p = lam + mu
    alpha = 1.0 + mu / lam_p
    F = deformation(X, inv_dm)
    Ft = np.swapaxes(F, 1, 2)
    dG_t = green_strain(F) - prev["strain"]
    f0, f1, f2 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
    cof = np.stack([np.cross(f1, f2), np.cross(f2, f0), np.cross(f0, f1)], axis=2)
    J = np.sum(f0 * cof[:, :, 0], axis=1)
    c_mu = (vol * mu)[:, None, None]
    c_lam = (vol * lam_p)[:, None, None]
    c_J = (vol * lam_p * (J - alpha))[:, None, None]
    c_damp = (2.0 * (2.0 * kd * vol / dt))[:, None, None]

    def stress_derivative(E):
        e0, e1, e2 = E[:, 0], E[:, 1], E[:, 2]
        dcof = [np.cross(e1, f2) + np.cross(f1, e2), np.cross(e2, f0) + np.cross(f2, e0)]
        dcof = np.stack(dcof + [np.cross(e0, f1) + np.cross(f0, e1)], axis=2)
        dJ = np.sum(cof * E, axis=(1, 2))[:, None, None]
        dG = 0.5 * (E.T @ F + Ft @ E)
        return c_mu * E + c_lam * dJ * cof + c_J * dcof + c_damp * (E @ dG_t + F @ dG)

    return chain_stress_hessian(F, inv_dm, stress_derivative)


reference_prev = strain_prev
