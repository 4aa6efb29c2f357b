"""Preconditioned Krylov solves of H λ = b on the device: CG (symmetric H) and BiCGSTAB.

H is applied matrix-free (``apply``: the residual kernel's adjoint, :mod:`.residual`); the
preconditioner is :class:`BlockJacobi`, the inverse of each vertex's 3×3 block of the block
solve. Fixed particles are not unknowns: their rows of b, λ and every direction are zero. CG's
scalars (ρ = rᵀz, pᵀHp) are float64 atomics on the device and its step lengths are read there
too, so an iteration launches kernels only; the host reads ‖r‖² every ``check_every`` iterations.
"""

import numpy as np
import warp as wp

from ..types import MODULE_OPTIONS, is_free

# Slots of the scalar array: ρ = rᵀz (this and the previous iteration), pᵀHp, ‖r‖².
RHO, RHO_PREV, PHP, RR, BB = range(5)

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def invert_blocks(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    block: wp.array[wp.mat33],
    inv_out: wp.array[wp.mat33],
):
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        inv_out[i] = wp.inverse(block[i])
    else:
        inv_out[i] = wp.mat33(0.0)


@wp.kernel
def _free_rows(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    b: wp.array[wp.vec3],
    # Out:
    r_out: wp.array[wp.vec3],
    scalars: wp.array[wp.float64],
):
    """r = b on free rows (0 on fixed ones) and ‖r‖² into RR and BB."""
    i = wp.tid()
    r = wp.vec3(0.0)
    if is_free(i, mass, particle_flags):
        r = b[i]
    r_out[i] = r
    wp.atomic_add(scalars, RR, wp.float64(wp.dot(r, r)))
    wp.atomic_add(scalars, BB, wp.float64(wp.dot(r, r)))


@wp.kernel
def block_jacobi(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    inv_block: wp.array[wp.mat33],
    a: wp.array[wp.vec3],
    # Out:
    out: wp.array[wp.vec3],
):
    """out = D⁻¹ a on free rows, 0 on fixed ones (D the diagonal blocks)."""
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        out[i] = inv_block[i] * a[i]
    else:
        out[i] = wp.vec3(0.0)


@wp.kernel
def _dot_free(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    a: wp.array[wp.vec3],
    b: wp.array[wp.vec3],
    slot: int,
    scalars: wp.array[wp.float64],
):
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        wp.atomic_add(scalars, slot, wp.float64(wp.dot(a[i], b[i])))


@wp.kernel
def _begin_iteration(scalars: wp.array[wp.float64]):
    """Before an iteration: ρ becomes the previous ρ; pᵀHp, ρ and ‖r‖² are summed anew."""
    scalars[RHO_PREV] = scalars[RHO]
    scalars[PHP] = wp.float64(0.0)
    scalars[RHO] = wp.float64(0.0)
    scalars[RR] = wp.float64(0.0)


@wp.kernel
def _step(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    p: wp.array[wp.vec3],
    hp: wp.array[wp.vec3],
    scalars: wp.array[wp.float64],
    # In/out:
    lam: wp.array[wp.vec3],
    r: wp.array[wp.vec3],
):
    """α = ρ/pᵀHp: λ += α p, r −= α Hp (free rows); ‖r‖²."""
    i = wp.tid()
    if not is_free(i, mass, particle_flags):
        return
    php = scalars[PHP]
    alpha = float(0.0)
    if php > wp.float64(0.0):
        alpha = float(scalars[RHO_PREV] / php)
    lam[i] = lam[i] + alpha * p[i]
    ri = r[i] - alpha * hp[i]
    r[i] = ri
    wp.atomic_add(scalars, RR, wp.float64(wp.dot(ri, ri)))


@wp.kernel
def next_direction(z: wp.array[wp.vec3], scalars: wp.array[wp.float64], first: int, p: wp.array[wp.vec3]):
    """p = z + β p, β = ρ_new/ρ_old (p = z on the first iteration)."""
    i = wp.tid()
    beta = float(0.0)
    if first == 0 and scalars[RHO_PREV] > wp.float64(0.0):
        beta = float(scalars[RHO] / scalars[RHO_PREV])
    p[i] = z[i] + beta * p[i]


class BlockJacobi:
    """The preconditioner D⁻¹ of the diagonal 3×3 blocks (``setup(block)`` inverts them)."""

    def __init__(self, count: int, device):
        self.count, self.device = count, device
        self.inv_block = wp.zeros(count, dtype=wp.mat33, device=device)

    def setup(self, block, mass, particle_flags, hessian_product=None) -> None:
        del hessian_product
        wp.launch(
            invert_blocks,
            dim=self.count,
            inputs=[mass, particle_flags, block],
            outputs=[self.inv_block],
            device=self.device,
        )

    def apply(self, a, out, mass, particle_flags) -> None:
        wp.launch(
            block_jacobi,
            dim=self.count,
            inputs=[mass, particle_flags, self.inv_block, a],
            outputs=[out],
            device=self.device,
        )


@wp.kernel
def _probe_color(group: wp.array[wp.int32], axis: int, probe_out: wp.array[wp.vec3]):
    e = wp.vec3(0.0)
    e[axis] = 1.0
    probe_out[group[wp.tid()]] = e


@wp.kernel
def _take_column(group: wp.array[wp.int32], hp: wp.array[wp.vec3], axis: int, blocks: wp.array[wp.mat33]):
    i = group[wp.tid()]
    B = blocks[i]
    col = hp[i]
    for row in range(3):
        B[row, axis] = col[row]
    blocks[i] = B


@wp.kernel
def _invert_exact(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    exact: wp.array[wp.mat33],
    fallback: wp.array[wp.mat33],
    inv_out: wp.array[wp.mat33],
):
    """(B + Bᵀ)/2 inverted where positive definite (leading minors), else the fallback block's inverse."""
    i = wp.tid()
    if not is_free(i, mass, particle_flags):
        inv_out[i] = wp.mat33(0.0)
        return
    B = 0.5 * (exact[i] + wp.transpose(exact[i]))
    if B[0, 0] > 0.0 and B[0, 0] * B[1, 1] - B[0, 1] * B[1, 0] > 0.0 and wp.determinant(B) > 0.0:
        inv_out[i] = wp.inverse(B)
    else:
        inv_out[i] = wp.inverse(fallback[i])


class ExactBlockJacobi(BlockJacobi):
    """D⁻¹ of H's exact diagonal blocks, measured by probing: vertices of one color share no element,
    so one product H (Σ_{i ∈ color} e_i,k) holds column k of every block of the color (3 products
    per color). The block solve's blocks are PSD approximations (the Neo-Hookean membrane's
    projected); the exact ones halve the scaled condition number of a hanging cloth (13,500 → 6,300).
    Contacts can couple vertices of one color: a measured block that is not positive definite
    falls back to the block solve's."""

    def __init__(self, count: int, device, color_groups):
        super().__init__(count, device)
        self.groups = color_groups
        self._exact = wp.zeros(count, dtype=wp.mat33, device=device)
        self._probe = wp.zeros(count, dtype=wp.vec3, device=device)
        self._hp = wp.zeros(count, dtype=wp.vec3, device=device)

    @property
    def products(self) -> int:
        return 3 * len(self.groups)

    def setup(self, block, mass, particle_flags, hessian_product=None) -> None:
        dev = self.device
        for group in self.groups:
            for axis in range(3):
                self._probe.zero_()
                wp.launch(_probe_color, dim=group.shape[0], inputs=[group, axis], outputs=[self._probe], device=dev)
                hessian_product(self._probe, self._hp)
                wp.launch(
                    _take_column, dim=group.shape[0], inputs=[group, self._hp, axis], outputs=[self._exact], device=dev
                )
        wp.launch(
            _invert_exact,
            dim=self.count,
            inputs=[mass, particle_flags, self._exact, block],
            outputs=[self.inv_block],
            device=dev,
        )


class BlockCG:
    """Buffers of one preconditioned CG solve of ``count`` vertices on ``device``."""

    def __init__(self, count: int, device):
        self.count = count
        self.device = device
        self.lam = wp.zeros(count, dtype=wp.vec3, device=device)
        self.r = wp.zeros(count, dtype=wp.vec3, device=device)
        self.z = wp.zeros(count, dtype=wp.vec3, device=device)
        self.p = wp.zeros(count, dtype=wp.vec3, device=device)
        self.hp = wp.zeros(count, dtype=wp.vec3, device=device)
        self.scalars = wp.zeros(5, dtype=wp.float64, device=device)
        self.iterations = 0
        """Iterations of the last solve."""
        self.relative_residual = 0.0
        """‖b − Hλ‖/‖b‖ of the last solve (the recurrence's residual)."""

    def solve(
        self,
        apply,
        preconditioner,
        b,
        mass,
        particle_flags,
        tolerance: float,
        max_iterations: int,
        check_every: int = 8,
    ):
        """λ with ‖b − Hλ‖ ≤ tolerance ‖b‖ (or after ``max_iterations``); ``apply(p, hp)`` writes H p
        into hp, ``preconditioner`` (set up) applies M⁻¹. Returns :attr:`lam`."""
        n, dev = self.count, self.device
        self.scalars.zero_()
        self.lam.zero_()
        self.p.zero_()
        wp.launch(_free_rows, dim=n, inputs=[mass, particle_flags, b], outputs=[self.r, self.scalars], device=dev)
        bb = float(self.scalars.numpy()[BB])
        self.iterations, self.relative_residual = 0, 0.0
        if bb == 0.0:
            return self.lam
        target = tolerance * tolerance * bb
        preconditioner.apply(self.r, self.z, mass, particle_flags)
        wp.launch(_dot_free, dim=n, inputs=[mass, particle_flags, self.r, self.z, RHO, self.scalars], device=dev)
        wp.launch(next_direction, dim=n, inputs=[self.z, self.scalars, 1], outputs=[self.p], device=dev)
        rr = bb
        for k in range(1, max_iterations + 1):
            apply(self.p, self.hp)
            wp.launch(_begin_iteration, dim=1, inputs=[self.scalars], device=dev)
            wp.launch(_dot_free, dim=n, inputs=[mass, particle_flags, self.p, self.hp, PHP, self.scalars], device=dev)
            wp.launch(
                _step,
                dim=n,
                inputs=[mass, particle_flags, self.p, self.hp, self.scalars],
                outputs=[self.lam, self.r],
                device=dev,
            )
            self.iterations = k
            if k % check_every == 0 or k == max_iterations:
                rr = float(self.scalars.numpy()[RR])
                if rr <= target or not np.isfinite(rr):
                    break
            preconditioner.apply(self.r, self.z, mass, particle_flags)
            wp.launch(_dot_free, dim=n, inputs=[mass, particle_flags, self.r, self.z, RHO, self.scalars], device=dev)
            wp.launch(next_direction, dim=n, inputs=[self.z, self.scalars, 0], outputs=[self.p], device=dev)
        self.relative_residual = float(np.sqrt(rr / bb))
        return self.lam


# ---------------------------------------------------------------- BiCGSTAB (non-symmetric H)


@wp.kernel
def _free_only(mass: wp.array[float], particle_flags: wp.array[wp.int32], a: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    """out = a on free rows, 0 on fixed ones."""
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        out[i] = a[i]
    else:
        out[i] = wp.vec3(0.0)


@wp.kernel
def _combine(
    a: wp.array[wp.vec3], alpha: float, b: wp.array[wp.vec3], beta: float, c: wp.array[wp.vec3], out: wp.array[wp.vec3]
):
    """out = a + alpha b + beta c."""
    i = wp.tid()
    out[i] = a[i] + alpha * b[i] + beta * c[i]


class BlockBiCGSTAB:
    """Right-preconditioned BiCGSTAB on A λ = b for a non-symmetric A (friction's normal force
    differentiated makes the step's Jacobian non-symmetric; the adjoint needs Jᵀ, which is what
    the residual kernel's adjoint applies). Same preconditioner and fixed-row handling as
    :class:`BlockCG`; its scalars are read on the host (two operator products per iteration)."""

    def __init__(self, count: int, device):
        self.count, self.device = count, device
        names = ("lam", "r", "r_hat", "p", "v", "s", "t", "y", "z")
        for name in names:
            setattr(self, name, wp.zeros(count, dtype=wp.vec3, device=device))
        self.scalars = wp.zeros(4, dtype=wp.float64, device=device)
        self.iterations = 0
        self.relative_residual = 0.0

    def _dots(self, mass, particle_flags, *pairs) -> list[float]:
        """aᵀb over the free rows of each pair, read on the host."""
        self.scalars.zero_()
        for slot, (a, b) in enumerate(pairs):
            wp.launch(
                _dot_free, dim=self.count, inputs=[mass, particle_flags, a, b, slot, self.scalars], device=self.device
            )
        return [float(v) for v in self.scalars.numpy()[: len(pairs)]]

    def solve(self, apply, preconditioner, b, mass, particle_flags, tolerance: float, max_iterations: int):
        """λ with ‖b − Aλ‖ ≤ tolerance ‖b‖ (or after ``max_iterations``); ``apply(p, ap)`` writes A p,
        ``preconditioner`` (set up) applies M⁻¹."""
        n, dev = self.count, self.device

        def precondition(a, out):  # M⁻¹ a, 0 on fixed rows
            preconditioner.apply(a, out, mass, particle_flags)

        def masked_apply(a, out):  # A a on the free rows
            apply(a, out)
            wp.launch(_free_only, dim=n, inputs=[mass, particle_flags, out], outputs=[out], device=dev)

        # r = b on free rows (λ₀ = 0).
        wp.launch(_free_only, dim=n, inputs=[mass, particle_flags, b], outputs=[self.r], device=dev)
        wp.copy(self.r_hat, self.r)
        self.lam.zero_()
        self.p.zero_()
        self.v.zero_()
        (bb,) = self._dots(mass, particle_flags, (self.r, self.r))
        self.iterations, self.relative_residual = 0, 0.0
        if bb == 0.0:
            return self.lam
        rho = alpha = omega = 1.0
        rr = bb
        for k in range(1, max_iterations + 1):
            (rho_new,) = self._dots(mass, particle_flags, (self.r_hat, self.r))
            if rho_new == 0.0 or omega == 0.0:
                break
            beta = (rho_new / rho) * (alpha / omega)
            rho = rho_new
            # p = r + β (p − ω v)
            wp.launch(
                _combine, dim=n, inputs=[self.r, beta, self.p, -beta * omega, self.v], outputs=[self.p], device=dev
            )
            precondition(self.p, self.y)
            masked_apply(self.y, self.v)
            (rv,) = self._dots(mass, particle_flags, (self.r_hat, self.v))
            if rv == 0.0:
                break
            alpha = rho / rv
            wp.launch(_combine, dim=n, inputs=[self.r, -alpha, self.v, 0.0, self.v], outputs=[self.s], device=dev)
            wp.launch(_combine, dim=n, inputs=[self.lam, alpha, self.y, 0.0, self.y], outputs=[self.lam], device=dev)
            (ss,) = self._dots(mass, particle_flags, (self.s, self.s))
            if ss <= tolerance * tolerance * bb:
                self.iterations, rr = k, ss
                break
            precondition(self.s, self.z)
            masked_apply(self.z, self.t)
            ts, tt = self._dots(mass, particle_flags, (self.t, self.s), (self.t, self.t))
            omega = ts / tt if tt > 0.0 else 0.0
            wp.launch(_combine, dim=n, inputs=[self.lam, omega, self.z, 0.0, self.z], outputs=[self.lam], device=dev)
            wp.launch(_combine, dim=n, inputs=[self.s, -omega, self.t, 0.0, self.t], outputs=[self.r], device=dev)
            (rr,) = self._dots(mass, particle_flags, (self.r, self.r))
            self.iterations = k
            if rr <= tolerance * tolerance * bb or not np.isfinite(rr):
                break
        self.relative_residual = float(np.sqrt(rr / bb))
        return self.lam
