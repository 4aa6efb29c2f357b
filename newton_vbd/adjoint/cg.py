"""Preconditioned Krylov solves of H λ = b on the device: CG (symmetric H) and BiCGSTAB.

H is applied matrix-free (``apply``: the residual kernel's adjoint, :mod:`.residual`); the
preconditioner is :class:`BlockJacobi`, the inverse of each vertex's 3×3 block of the block
solve (or H's exact blocks, :class:`ExactBlockJacobi`; the solves take any operator and
preconditioner, e.g. :mod:`.assembled`'s blocks and Gauss–Seidel sweep; CG may switch to them
mid-solve, ``switch``). Fixed particles are not unknowns: their rows of b, λ and every direction
are zero.

Everything is decided on the device, so a solve is graph-capturable (``wp.ScopedCapture`` on CUDA
and the CPU) and reads nothing on the host: the scalars (ρ = rᵀz, pᵀHp, ‖r‖², …) are float64
atomics in a device array, the step lengths are read there by the kernels that use them, and the
iteration loop is ``wp.capture_while`` on a device flag that a one-thread kernel clears once
‖r‖² ≤ tolerance² ‖b‖², ‖r‖² is not finite, a breakdown (BiCGSTAB) or ``max_iterations``.
Each kernel of an iteration returns at once while the flag is clear, so the loop body may hold
several iterations (``check_every``) and the solve still stops at the first converged one: the
budget is exact and the result does not depend on the body's length. Uncaptured, the flag is
read after each body (directly on the CPU, so one iteration a body there; a synchronizing copy on
CUDA, so ``check_every`` iterations a body); inside a capture a body is one iteration (the
conditional node costs no synchronization). ``result`` holds the iterations and the final
relative residual ‖b − Hλ‖/‖b‖ (the recurrence's) of the last solve, on the device.
"""

import math

import numpy as np
import warp as wp

from ..types import MODULE_OPTIONS, is_free

# Slots of the CG scalar array: ρ = rᵀz (this and the previous iteration), pᵀHp, ‖r‖², ‖b‖².
RHO, RHO_PREV, PHP, RR, BB = range(5)
# Slots of a solve's ``result`` array (float64): iterations and the final relative residual.
ITERATIONS, RELATIVE_RESIDUAL = range(2)

UNCAPTURED_CUDA_CHECK_EVERY = 8
"""Iterations between the host's reads of the loop flag on CUDA without a graph (each read
synchronizes; on the CPU the flag is read in place after every iteration)."""

wp.set_module_options(MODULE_OPTIONS)


def body_iterations(device, check_every: int) -> int:
    """Iterations per ``wp.capture_while`` body: 1 on the CPU and inside a capture, else ``check_every``."""
    device = wp.get_device(device)
    return 1 if device.is_cpu or device.is_capturing else max(1, int(check_every))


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
    slot: int,
    # Out:
    r_out: wp.array[wp.vec3],
    scalars: wp.array[wp.float64],
):
    """r = b on free rows (0 on fixed ones) and ‖r‖² into ``slot``."""
    i = wp.tid()
    r = wp.vec3(0.0)
    if is_free(i, mass, particle_flags):
        r = b[i]
    r_out[i] = r
    wp.atomic_add(scalars, slot, wp.float64(wp.dot(r, r)))


@wp.kernel
def _dot_free(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    a: wp.array[wp.vec3],
    b: wp.array[wp.vec3],
    slot: int,
    active: wp.array[wp.int32],
    scalars: wp.array[wp.float64],
):
    """scalars[slot] += aᵀb over the free rows (nothing once the solve has stopped)."""
    if active[0] == 0:
        return
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        wp.atomic_add(scalars, slot, wp.float64(wp.dot(a[i], b[i])))


@wp.kernel
def _start(
    scalars: wp.array[wp.float64],
    bb_slot: int,
    # Out:
    active_out: wp.array[wp.int32],
    count_out: wp.array[wp.int32],
):
    """Iterate unless b = 0 (λ = 0 is exact) or ‖b‖² is not finite (λ stays 0; the result is NaN)."""
    bb = scalars[bb_slot]
    count_out[0] = 0
    active_out[0] = 0
    if bb > wp.float64(0.0) and wp.isfinite(bb):
        active_out[0] = 1


@wp.kernel
def _finish(
    scalars: wp.array[wp.float64],
    rr_slot: int,
    bb_slot: int,
    count: wp.array[wp.int32],
    result_out: wp.array[wp.float64],
):
    """The solve's iterations and relative residual √(‖r‖²/‖b‖²) (0 for b = 0, NaN if not finite)."""
    bb = scalars[bb_slot]
    rel = wp.float64(0.0)
    if bb != wp.float64(0.0):
        rel = wp.sqrt(scalars[rr_slot] / bb)
        if not wp.isfinite(rel):
            rel = wp.float64(math.nan)
    result_out[ITERATIONS] = wp.float64(count[0])
    result_out[RELATIVE_RESIDUAL] = rel


# ---------------------------------------------------------------- CG


@wp.kernel
def _cg_begin_iteration(active: wp.array[wp.int32], scalars: wp.array[wp.float64]):
    """Before an iteration: ρ becomes the previous ρ; pᵀHp, ρ and ‖r‖² are summed anew."""
    if active[0] == 0:
        return
    scalars[RHO_PREV] = scalars[RHO]
    scalars[PHP] = wp.float64(0.0)
    scalars[RHO] = wp.float64(0.0)
    scalars[RR] = wp.float64(0.0)


@wp.kernel
def _cg_step(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    p: wp.array[wp.vec3],
    hp: wp.array[wp.vec3],
    active: wp.array[wp.int32],
    scalars: wp.array[wp.float64],
    # In/out:
    lam: wp.array[wp.vec3],
    r: wp.array[wp.vec3],
):
    """α = ρ/pᵀHp: λ += α p, r −= α Hp (free rows); ‖r‖²."""
    if active[0] == 0:
        return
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
def _check_stop(
    scalars: wp.array[wp.float64],
    rr_slot: int,
    bb_slot: int,
    tolerance_sq: wp.float64,
    max_iterations: int,
    # In/out:
    active: wp.array[wp.int32],
    count: wp.array[wp.int32],
):
    """After an iteration: count it; stop at ‖r‖² ≤ tol² ‖b‖², a non-finite ‖r‖², or the budget."""
    if active[0] == 0:
        return
    count[0] = count[0] + 1
    rr = scalars[rr_slot]
    if rr <= tolerance_sq * scalars[bb_slot] or not wp.isfinite(rr) or count[0] >= max_iterations:
        active[0] = 0


@wp.kernel
def _cg_next_direction(
    z: wp.array[wp.vec3], active: wp.array[wp.int32], scalars: wp.array[wp.float64], first: int, p: wp.array[wp.vec3]
):
    """p = z + β p, β = ρ_new/ρ_old (p = z on the first iteration)."""
    if active[0] == 0:
        return
    i = wp.tid()
    beta = float(0.0)
    if first == 0 and scalars[RHO_PREV] > wp.float64(0.0):
        beta = float(scalars[RHO] / scalars[RHO_PREV])
    p[i] = z[i] + beta * p[i]


@wp.kernel
def _resume(
    scalars: wp.array[wp.float64],
    tolerance_sq: wp.float64,
    count: wp.array[wp.int32],
    max_iterations: int,
    active_out: wp.array[wp.int32],
):
    """After a first budget: go on (with the switched operator) unless converged, not finite or done."""
    rr = scalars[RR]
    active_out[0] = 0
    if rr > tolerance_sq * scalars[BB] and wp.isfinite(rr) and count[0] < max_iterations:
        active_out[0] = 1


@wp.kernel
def _cg_restart_scalars(scalars: wp.array[wp.float64]):
    scalars[RR] = wp.float64(0.0)
    scalars[RHO] = wp.float64(0.0)


@wp.kernel
def _restart_residual(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    b: wp.array[wp.vec3],
    hp: wp.array[wp.vec3],
    # Out:
    r_out: wp.array[wp.vec3],
    scalars: wp.array[wp.float64],
):
    """r = b − Hλ on free rows (0 on fixed ones), ‖r‖²."""
    i = wp.tid()
    r = wp.vec3(0.0)
    if is_free(i, mass, particle_flags):
        r = b[i] - hp[i]
    r_out[i] = r
    wp.atomic_add(scalars, RR, wp.float64(wp.dot(r, r)))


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


class BlockJacobi:
    """The preconditioner D⁻¹ of the diagonal 3×3 blocks (``setup(block)`` inverts them)."""

    def __init__(self, count: int, device):
        self.count, self.device = count, device
        self.inv_block = wp.zeros(count, dtype=wp.mat33, device=device)

    def setup(self, block, mass, particle_flags, hessian_product=None, dt: float = 0.0) -> None:
        del hessian_product, dt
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


EXACT_BLOCKS_MIN_STIFFNESS = 1.0
"""Probe the exact blocks only where some free vertex's element block outweighs its inertia at the
step's h, max_i tr(K_i + C_i/h) h²/(3 m_i) > this (K, C: the element blocks' elastic and damping
parts at the rest state, measured once): below it the exact and the block solve's blocks differ by
less than the inertia they share, so the probing (3 products per color) cannot pay for itself in
saved iterations. Measured: Newton's diffsim_cloth (h = 1/960 s, ratio 0.01) takes 13 CG
iterations a step with either preconditioner, and its backward 2.2× longer with the probing; the
289-vertex hanging cloth of benchmarks/adjoint.py (h = 1/60 s) saves 27 % of its iterations."""


class ExactBlockJacobi(BlockJacobi):
    """D⁻¹ of H's exact diagonal blocks, measured by probing: vertices of one color share no element,
    so one product H (Σ_{i ∈ color} e_i,k) holds column k of every block of the color (3 products
    per color). The block solve's blocks are PSD approximations (the Neo-Hookean membrane's
    projected); the exact ones halve the scaled condition number of a hanging cloth (13,500 → 6,300).
    Contacts can couple vertices of one color: a measured block that is not positive definite
    falls back to the block solve's. Where inertia dominates every block at the step's h
    (:data:`EXACT_BLOCKS_MIN_STIFFNESS`, from ``stiffness``: per free vertex its mass and the traces
    of its rest element blocks' elastic and damping parts) the block solve's blocks are used unprobed,
    decided on the host from h (:attr:`probed`)."""

    def __init__(
        self, count: int, device, color_groups, stiffness: tuple[np.ndarray, np.ndarray, np.ndarray], always=False
    ):
        super().__init__(count, device)
        self.always = always
        """Probe at every step (``VBDConfig.adjoint_exact_blocks=True``), not only where it pays."""
        self.groups = color_groups
        self._mass, self._elastic, self._damping = stiffness
        self._exact = wp.zeros(count, dtype=wp.mat33, device=device)
        self._probe = wp.zeros(count, dtype=wp.vec3, device=device)
        self._hp = wp.zeros(count, dtype=wp.vec3, device=device)
        self.probed = False
        """Whether the last setup probed the exact blocks (else it kept the block solve's)."""

    @property
    def products(self) -> int:
        return 3 * len(self.groups) if self.probed else 0

    def stiffness_ratio(self, dt: float) -> float:
        """max over free vertices of tr(K + C/h) h² / (3 m) at step size ``dt``."""
        if not self._mass.size:
            return 0.0
        return float(np.max((self._elastic + self._damping / dt) * dt * dt / (3.0 * self._mass)))

    def setup(self, block, mass, particle_flags, hessian_product=None, dt: float = 0.0) -> None:
        self.probed = self.always or self.stiffness_ratio(dt) > EXACT_BLOCKS_MIN_STIFFNESS
        if not self.probed:
            super().setup(block, mass, particle_flags)
            return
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

    def setup_measured(self, exact, block, mass, particle_flags) -> None:
        """Set up from exact diagonal blocks measured elsewhere (an assembled operator's), no probing."""
        self.probed = True
        wp.copy(self._exact, exact)
        wp.launch(
            _invert_exact,
            dim=self.count,
            inputs=[mass, particle_flags, self._exact, block],
            outputs=[self.inv_block],
            device=self.device,
        )


class _DeviceLoop:
    """The device flag, counter and result of one Krylov solve, and its ``wp.capture_while`` loop."""

    def __init__(self, count: int, device, scalars: int):
        self.count = count
        self.device = device
        self.scalars = wp.zeros(scalars, dtype=wp.float64, device=device)
        self.active = wp.zeros(1, dtype=wp.int32, device=device)
        """1 while the solve iterates (the loop's condition)."""
        self.counter = wp.zeros(1, dtype=wp.int32, device=device)
        self.result = wp.zeros(2, dtype=wp.float64, device=device)
        """Iterations and final relative residual of the last solve (:data:`ITERATIONS`, :data:`RELATIVE_RESIDUAL`)."""

    def _loop(self, iteration, check_every: int) -> None:
        """``iteration()`` until the device flag clears, ``check_every`` of them per loop body (see the module)."""
        per_body = body_iterations(self.device, check_every)

        def body():
            for _ in range(per_body):
                iteration()

        wp.capture_while(self.active, body)

    def _stop_check(self, rr_slot: int, bb_slot: int, tolerance: float, max_iterations: int) -> None:
        wp.launch(
            _check_stop,
            dim=1,
            inputs=[self.scalars, rr_slot, bb_slot, wp.float64(tolerance * tolerance), int(max_iterations)],
            outputs=[self.active, self.counter],
            device=self.device,
        )

    def _write_result(self, rr_slot: int, bb_slot: int) -> None:
        wp.launch(
            _finish,
            dim=1,
            inputs=[self.scalars, rr_slot, bb_slot, self.counter],
            outputs=[self.result],
            device=self.device,
        )

    @property
    def iterations(self) -> int:
        """Iterations of the last solve (reads the device)."""
        return int(self.result.numpy()[ITERATIONS])

    @property
    def relative_residual(self) -> float:
        """‖b − Hλ‖/‖b‖ of the last solve, the recurrence's (reads the device; NaN if it diverged)."""
        return float(self.result.numpy()[RELATIVE_RESIDUAL])


class BlockCG(_DeviceLoop):
    """Buffers of one preconditioned CG solve of ``count`` vertices on ``device``."""

    def __init__(self, count: int, device):
        super().__init__(count, device, scalars=5)
        self.lam = wp.zeros(count, dtype=wp.vec3, device=device)
        self.r = wp.zeros(count, dtype=wp.vec3, device=device)
        self.z = wp.zeros(count, dtype=wp.vec3, device=device)
        self.p = wp.zeros(count, dtype=wp.vec3, device=device)
        self.hp = wp.zeros(count, dtype=wp.vec3, device=device)

    def solve(
        self,
        apply,
        preconditioner,
        b,
        mass,
        particle_flags,
        tolerance: float,
        max_iterations: int,
        check_every: int = UNCAPTURED_CUDA_CHECK_EVERY,
        switch=None,
        switch_after: int = 0,
    ):
        """λ with ‖b − Hλ‖ ≤ tolerance ‖b‖ (or after ``max_iterations``); ``apply(p, hp)`` writes H p
        into hp, ``preconditioner`` (set up) applies M⁻¹. Returns :attr:`lam`; launches only.

        ``switch``: a callable returning another (apply, preconditioner) of the same H (the assembled
        blocks, :mod:`.assembled`): where the solve has not converged after ``switch_after``
        iterations, it is called (inside ``wp.capture_if`` on the device's verdict) and CG restarts
        from the current λ with them, the iterations counting on to ``max_iterations``."""
        n, dev = self.count, self.device
        self.scalars.zero_()
        self.lam.zero_()
        self.p.zero_()
        wp.launch(_free_rows, dim=n, inputs=[mass, particle_flags, b, BB], outputs=[self.r, self.scalars], device=dev)
        wp.copy(self.scalars, self.scalars, dest_offset=RR, src_offset=BB, count=1)
        wp.launch(_start, dim=1, inputs=[self.scalars, BB], outputs=[self.active, self.counter], device=dev)
        self._begin_directions(preconditioner, mass, particle_flags)
        switching = switch is not None and 0 < switch_after < max_iterations
        first = min(max_iterations, switch_after) if switching else max_iterations
        self._iterate(apply, preconditioner, mass, particle_flags, tolerance, first, check_every)
        if switching:
            wp.launch(
                _resume,
                dim=1,
                inputs=[self.scalars, wp.float64(tolerance * tolerance), self.counter, int(max_iterations)],
                outputs=[self.active],
                device=dev,
            )

            def restart():
                apply2, preconditioner2 = switch()
                apply2(self.lam, self.hp)
                wp.launch(_cg_restart_scalars, dim=1, inputs=[self.scalars], device=dev)
                wp.launch(
                    _restart_residual,
                    dim=n,
                    inputs=[mass, particle_flags, b, self.hp],
                    outputs=[self.r, self.scalars],
                    device=dev,
                )
                self._begin_directions(preconditioner2, mass, particle_flags)
                self._iterate(apply2, preconditioner2, mass, particle_flags, tolerance, max_iterations, check_every)

            wp.capture_if(self.active, on_true=restart)
        self._write_result(RR, BB)
        return self.lam

    def _begin_directions(self, preconditioner, mass, particle_flags) -> None:
        """z = M⁻¹ r, ρ = rᵀz, p = z (ρ's slot zero before)."""
        preconditioner.apply(self.r, self.z, mass, particle_flags)
        self._dot(mass, particle_flags, self.r, self.z, RHO)
        wp.launch(
            _cg_next_direction,
            dim=self.count,
            inputs=[self.z, self.active, self.scalars, 1],
            outputs=[self.p],
            device=self.device,
        )

    def _iterate(self, apply, preconditioner, mass, particle_flags, tolerance, max_iterations, check_every) -> None:
        n, dev = self.count, self.device

        def iteration():
            apply(self.p, self.hp)
            wp.launch(_cg_begin_iteration, dim=1, inputs=[self.active, self.scalars], device=dev)
            self._dot(mass, particle_flags, self.p, self.hp, PHP)
            wp.launch(
                _cg_step,
                dim=n,
                inputs=[mass, particle_flags, self.p, self.hp, self.active, self.scalars],
                outputs=[self.lam, self.r],
                device=dev,
            )
            self._stop_check(RR, BB, tolerance, max_iterations)
            preconditioner.apply(self.r, self.z, mass, particle_flags)
            self._dot(mass, particle_flags, self.r, self.z, RHO)
            wp.launch(
                _cg_next_direction, dim=n, inputs=[self.z, self.active, self.scalars, 0], outputs=[self.p], device=dev
            )

        self._loop(iteration, check_every)

    def _dot(self, mass, particle_flags, a, b, slot: int) -> None:
        wp.launch(
            _dot_free,
            dim=self.count,
            inputs=[mass, particle_flags, a, b, slot, self.active],
            outputs=[self.scalars],
            device=self.device,
        )


# ---------------------------------------------------------------- BiCGSTAB (non-symmetric H)

# Slots of the BiCGSTAB scalar array.
(BI_RHO, BI_ALPHA, BI_OMEGA, BI_BETA, BI_RHO_NEW, BI_RV, BI_SS, BI_TS, BI_TT, BI_RR, BI_BB) = range(11)
# Stages of one BiCGSTAB iteration that the one-thread kernel :func:`_bicg_scalars` closes.
STAGE_RHO, STAGE_ALPHA, STAGE_HALF, STAGE_OMEGA = range(4)


@wp.kernel
def _bicg_init(scalars: wp.array[wp.float64]):
    """ρ = α = ω = 1 and ‖r‖² = ‖b‖² before the first iteration."""
    scalars[BI_RHO] = wp.float64(1.0)
    scalars[BI_ALPHA] = wp.float64(1.0)
    scalars[BI_OMEGA] = wp.float64(1.0)
    scalars[BI_RR] = scalars[BI_BB]
    scalars[BI_RHO_NEW] = wp.float64(0.0)


@wp.kernel
def _bicg_scalars(
    stage: int,
    tolerance_sq: wp.float64,
    # In/out:
    scalars: wp.array[wp.float64],
    active: wp.array[wp.int32],
    count: wp.array[wp.int32],
):
    """The scalar steps of an iteration, after the reduction each needs; zeroes the next one's sums.

    STAGE_RHO (ρ_new = r̂ᵀr summed): stop on breakdown (ρ_new = 0 or ω = 0), else β = (ρ_new/ρ)(α/ω).
    STAGE_ALPHA (r̂ᵀv summed): stop on r̂ᵀv = 0, else α = ρ/r̂ᵀv.
    STAGE_HALF (‖s‖² summed): converged at the half step when ‖s‖² ≤ tol² ‖b‖² (counted, ‖r‖² = ‖s‖²).
    STAGE_OMEGA (tᵀs, tᵀt summed): ω = tᵀs/tᵀt (0 if tᵀt = 0).
    """
    if active[0] == 0:
        return
    if stage == STAGE_RHO:
        rho_new = scalars[BI_RHO_NEW]
        if rho_new == wp.float64(0.0) or scalars[BI_OMEGA] == wp.float64(0.0):
            active[0] = 0
            return
        scalars[BI_BETA] = (rho_new / scalars[BI_RHO]) * (scalars[BI_ALPHA] / scalars[BI_OMEGA])
        scalars[BI_RHO] = rho_new
        scalars[BI_RV] = wp.float64(0.0)
    elif stage == STAGE_ALPHA:
        rv = scalars[BI_RV]
        if rv == wp.float64(0.0):
            active[0] = 0
            return
        scalars[BI_ALPHA] = scalars[BI_RHO] / rv
        scalars[BI_SS] = wp.float64(0.0)
    elif stage == STAGE_HALF:
        if scalars[BI_SS] <= tolerance_sq * scalars[BI_BB]:
            count[0] = count[0] + 1
            scalars[BI_RR] = scalars[BI_SS]
            active[0] = 0
            return
        scalars[BI_TS] = wp.float64(0.0)
        scalars[BI_TT] = wp.float64(0.0)
    else:
        tt = scalars[BI_TT]
        omega = wp.float64(0.0)
        if tt > wp.float64(0.0):
            omega = scalars[BI_TS] / tt
        scalars[BI_OMEGA] = omega
        scalars[BI_RR] = wp.float64(0.0)
        scalars[BI_RHO_NEW] = wp.float64(0.0)


@wp.kernel
def _bicg_direction(
    r: wp.array[wp.vec3],
    v: wp.array[wp.vec3],
    active: wp.array[wp.int32],
    scalars: wp.array[wp.float64],
    p: wp.array[wp.vec3],
):
    """p = r + β (p − ω v)."""
    if active[0] == 0:
        return
    i = wp.tid()
    beta = float(scalars[BI_BETA])
    p[i] = r[i] + beta * (p[i] - float(scalars[BI_OMEGA]) * v[i])


@wp.kernel
def _bicg_half(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    r: wp.array[wp.vec3],
    v: wp.array[wp.vec3],
    y: wp.array[wp.vec3],
    active: wp.array[wp.int32],
    # In/out:
    scalars: wp.array[wp.float64],
    s_out: wp.array[wp.vec3],
    lam: wp.array[wp.vec3],
):
    """s = r − α v, λ += α y; ‖s‖² over the free rows."""
    if active[0] == 0:
        return
    i = wp.tid()
    alpha = float(scalars[BI_ALPHA])
    s = r[i] - alpha * v[i]
    s_out[i] = s
    lam[i] = lam[i] + alpha * y[i]
    if is_free(i, mass, particle_flags):
        wp.atomic_add(scalars, BI_SS, wp.float64(wp.dot(s, s)))


@wp.kernel
def _bicg_dots_ts_tt(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    t: wp.array[wp.vec3],
    s: wp.array[wp.vec3],
    active: wp.array[wp.int32],
    scalars: wp.array[wp.float64],
):
    if active[0] == 0:
        return
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        wp.atomic_add(scalars, BI_TS, wp.float64(wp.dot(t[i], s[i])))
        wp.atomic_add(scalars, BI_TT, wp.float64(wp.dot(t[i], t[i])))


@wp.kernel
def _bicg_update(
    mass: wp.array[float],
    particle_flags: wp.array[wp.int32],
    s: wp.array[wp.vec3],
    t: wp.array[wp.vec3],
    z: wp.array[wp.vec3],
    active: wp.array[wp.int32],
    # In/out:
    scalars: wp.array[wp.float64],
    lam: wp.array[wp.vec3],
    r_out: wp.array[wp.vec3],
):
    """λ += ω z, r = s − ω t; ‖r‖² over the free rows."""
    if active[0] == 0:
        return
    i = wp.tid()
    omega = float(scalars[BI_OMEGA])
    lam[i] = lam[i] + omega * z[i]
    r = s[i] - omega * t[i]
    r_out[i] = r
    if is_free(i, mass, particle_flags):
        wp.atomic_add(scalars, BI_RR, wp.float64(wp.dot(r, r)))


@wp.kernel
def _free_only(mass: wp.array[float], particle_flags: wp.array[wp.int32], a: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    """out = a on free rows, 0 on fixed ones."""
    i = wp.tid()
    if is_free(i, mass, particle_flags):
        out[i] = a[i]
    else:
        out[i] = wp.vec3(0.0)


class BlockBiCGSTAB(_DeviceLoop):
    """Right-preconditioned BiCGSTAB on A λ = b for a non-symmetric A (friction's normal force
    differentiated makes the step's Jacobian non-symmetric; the adjoint needs Jᵀ, which is what
    the residual kernel's adjoint applies). Same preconditioner, fixed-row handling and device
    loop as :class:`BlockCG` (two operator products per iteration)."""

    def __init__(self, count: int, device):
        super().__init__(count, device, scalars=11)
        for name in ("lam", "r", "r_hat", "p", "v", "s", "t", "y", "z"):
            setattr(self, name, wp.zeros(count, dtype=wp.vec3, device=device))

    def solve(
        self,
        apply,
        preconditioner,
        b,
        mass,
        particle_flags,
        tolerance: float,
        max_iterations: int,
        check_every: int = UNCAPTURED_CUDA_CHECK_EVERY,
    ):
        """λ with ‖b − Aλ‖ ≤ tolerance ‖b‖ (or after ``max_iterations``); ``apply(p, ap)`` writes A p,
        ``preconditioner`` (set up) applies M⁻¹. Returns :attr:`lam`; launches only."""
        n, dev = self.count, self.device
        tol_sq = wp.float64(tolerance * tolerance)
        free = [mass, particle_flags]

        def masked_apply(a, out):  # A a on the free rows
            apply(a, out)
            wp.launch(_free_only, dim=n, inputs=[*free, out], outputs=[out], device=dev)

        def scalars(stage):
            wp.launch(
                _bicg_scalars,
                dim=1,
                inputs=[stage, tol_sq],
                outputs=[self.scalars, self.active, self.counter],
                device=dev,
            )

        # r = b on free rows (λ₀ = 0), r̂ = r.
        self.scalars.zero_()
        wp.launch(_free_rows, dim=n, inputs=[*free, b, BI_BB], outputs=[self.r, self.scalars], device=dev)
        wp.copy(self.r_hat, self.r)
        self.lam.zero_()
        self.p.zero_()
        self.v.zero_()
        wp.launch(_bicg_init, dim=1, inputs=[self.scalars], device=dev)
        wp.launch(_start, dim=1, inputs=[self.scalars, BI_BB], outputs=[self.active, self.counter], device=dev)

        def iteration():
            wp.launch(
                _dot_free,
                dim=n,
                inputs=[*free, self.r_hat, self.r, BI_RHO_NEW, self.active],
                outputs=[self.scalars],
                device=dev,
            )
            scalars(STAGE_RHO)
            wp.launch(
                _bicg_direction, dim=n, inputs=[self.r, self.v, self.active, self.scalars], outputs=[self.p], device=dev
            )
            preconditioner.apply(self.p, self.y, mass, particle_flags)
            masked_apply(self.y, self.v)
            wp.launch(
                _dot_free,
                dim=n,
                inputs=[*free, self.r_hat, self.v, BI_RV, self.active],
                outputs=[self.scalars],
                device=dev,
            )
            scalars(STAGE_ALPHA)
            wp.launch(
                _bicg_half,
                dim=n,
                inputs=[*free, self.r, self.v, self.y, self.active],
                outputs=[self.scalars, self.s, self.lam],
                device=dev,
            )
            scalars(STAGE_HALF)
            preconditioner.apply(self.s, self.z, mass, particle_flags)
            masked_apply(self.z, self.t)
            wp.launch(_bicg_dots_ts_tt, dim=n, inputs=[*free, self.t, self.s, self.active, self.scalars], device=dev)
            scalars(STAGE_OMEGA)
            wp.launch(
                _bicg_update,
                dim=n,
                inputs=[*free, self.s, self.t, self.z, self.active],
                outputs=[self.scalars, self.lam, self.r],
                device=dev,
            )
            self._stop_check(BI_RR, BI_BB, tolerance, max_iterations)

        self._loop(iteration, check_every)
        self._write_result(BI_RR, BI_BB)
        return self.lam
