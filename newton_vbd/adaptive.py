"""Accuracy on demand: iterate to a tolerance, and split a step that misses it (issue 14).

Everything is decided on the device, so a step stays one graph with no host synchronisation:

* Iterations: the step's ``iterations`` sweeps are launched as conditional graph nodes
  (``wp.capture_if`` on :attr:`ParticleSystem.iterating <newton_vbd.particles.ParticleSystem>`),
  and each sweep ends with :func:`newton_vbd.convergence.check_tolerance`, which clears the
  flag once the record says the step is solved. Sweeps after that are skipped whole.
* Substeps: the step is solved at h; if it missed the tolerance in ``iterations`` sweeps, it is
  redone from its start as 2 substeps of h/2, then 4 of h/4, … up to ``max_substeps`` (each
  level a conditional node on :attr:`AdaptiveStep.pending`); the last level is kept whether or
  not it converged. Newton's ``Contacts`` of the step are reused by every substep (re-gathered
  at each substep start, so contact overflow is counted per substep and per tried level). Each
  substep is a full implicit-Euler step of its size: predict, initial
  guess, contacts gathered from the substep's start state (shape points moved by the bodies'
  pose there, friction displacements measured from the substep start, shape motion over h/m),
  and velocities v = (x − xᵗ)/(h/m), so the step's end velocity is its last substep's. A redone
  level starts from what the first try started from (saved at the step start: the adaptive-guess
  history, the bodies' end poses, the multipliers, Dahl stresses and windings kept across steps);
  the first substep of a level estimates the previous acceleration over h/m from the step's
  velocity history, which only shapes the initial guess (clamped), not the solution.

Inside a ``wp.Tape`` (:class:`newton_vbd.adjoint.step.SubstepRecords`) each substep is recorded as it
ends and each level marks, on the device, whether it is the kept one; the backward differentiates
the kept level's substeps only, so the redo logic stays off the tape.

Why conditional nodes and not a ``wp.capture_while`` loop: the sweeps of a step differ by their
index on the host (Chebyshev weight ωₙ, self-contact re-detection every ``collision_interval``),
which a while-body recorded once cannot see; on the CPU both cost about the same per skipped
sweep (see benchmarks/TOLERANCE.md). Uncaptured, ``wp.capture_if`` reads the flag directly on
the CPU (no copy); on CUDA it synchronizes, so capture the step there.

:meth:`AdaptiveStep.stats` reports the work: sweeps and substeps of the last step, and totals.
"""

from __future__ import annotations

import warp as wp

from .types import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)

STAT_NAMES = ("iterations", "substeps", "total_iterations", "total_substeps", "steps", "unconverged_steps")
"""Entries of the device stats array, in order (see :meth:`newton_vbd.SolverVBD.solve_stats`)."""
ITERATIONS, SUBSTEPS, TOTAL_ITERATIONS, TOTAL_SUBSTEPS, STEPS, UNCONVERGED = range(len(STAT_NAMES))


@wp.kernel
def begin_step(pending_out: wp.array[wp.int32], stats_out: wp.array[wp.int32]):
    pending_out[0] = 1
    stats_out[ITERATIONS] = 0
    stats_out[SUBSTEPS] = 0


@wp.kernel
def begin_level(level_ok_out: wp.array[wp.int32]):
    level_ok_out[0] = 1


@wp.kernel
def end_solve(
    active: wp.array[wp.int32],
    used: wp.array[wp.int32],
    # Out:
    level_ok_out: wp.array[wp.int32],
    stats_out: wp.array[wp.int32],
):
    """After one (sub)step: count its sweeps; a (sub)step still active missed the tolerance."""
    stats_out[ITERATIONS] += used[0]
    stats_out[TOTAL_ITERATIONS] += used[0]
    if active[0] != 0:
        level_ok_out[0] = 0


@wp.kernel
def end_level(
    substeps: int,
    last: int,
    level_ok: wp.array[wp.int32],
    # Out:
    pending_out: wp.array[wp.int32],
    stats_out: wp.array[wp.int32],
):
    """Keep this level when all its substeps converged, or when it is the last one allowed."""
    if level_ok[0] != 0 or last != 0:
        pending_out[0] = 0
        stats_out[SUBSTEPS] = substeps
        stats_out[TOTAL_SUBSTEPS] += substeps
        stats_out[STEPS] += 1
        if level_ok[0] == 0:
            stats_out[UNCONVERGED] += 1


def substep_levels(max_substeps: int) -> list[int]:
    """1, 2, 4, … ≤ ``max_substeps``: the substep counts tried in turn."""
    levels = [1]
    while levels[-1] * 2 <= max_substeps:
        levels.append(levels[-1] * 2)
    return levels


class AdaptiveStep:
    """The device flags, counters and scratch states of tolerance-driven steps for one solver.

    ``solve(state_in, state_out, dt)`` is the solver's single implicit-Euler step (initialize,
    conditional sweeps, finalize); ``histories`` are the arrays a step reads of the last step's end
    (the initial guess's history, multipliers kept across steps, …), saved at the step start and
    restored before a level is redone, so a redone level is the same substeps taken fresh.
    """

    def __init__(self, model, config, particles, histories: list[wp.array]):
        device = model.device
        self.model, self.particles, self.device = model, particles, device
        self.levels = substep_levels(config.max_substeps)
        self.stats_array = wp.zeros(len(STAT_NAMES), dtype=wp.int32, device=device)
        self.pending = wp.ones(1, dtype=wp.int32, device=device)
        self.level_ok = wp.ones(1, dtype=wp.int32, device=device)
        self.rebind(histories)
        # Intermediate states of a split step, ping-ponged (allocated once, here).
        self._scratch = [model.state(), model.state()] if len(self.levels) > 1 else []

    def rebind(self, histories: list[wp.array]) -> None:
        """Save and restore these arrays from now on (the solver's rebuilt ones after a model change):
        host allocation, outside a captured step."""
        self._histories = [(a, wp.empty_like(a)) for a in histories if a is not None and a.shape[0]]

    def step(self, solve, state_in, state_out, dt: float, recorder=None) -> None:
        """``recorder`` (a taped step, :class:`newton_vbd.adjoint.step.SubstepRecords`): told of every
        substep as it ends and of each level's end, inside the level's conditional node."""
        wp.launch(begin_step, dim=1, outputs=[self.pending, self.stats_array], device=self.device)
        if len(self.levels) > 1:
            for live, saved in self._histories:
                wp.copy(saved, live)
            for scratch in self._scratch:
                for name in ("particle_f", "body_f"):
                    src, dst = getattr(state_in, name, None), getattr(scratch, name, None)
                    if src is not None and dst is not None:
                        wp.copy(dst, src)
        for k, substeps in enumerate(self.levels):
            last = int(k == len(self.levels) - 1)
            if k == 0:
                self._level(solve, state_in, state_out, dt, substeps, last, restore=False, recorder=recorder)
            else:
                wp.capture_if(
                    self.pending,
                    on_true=self._level,
                    solve=solve,
                    state_in=state_in,
                    state_out=state_out,
                    dt=dt,
                    substeps=substeps,
                    last=last,
                    restore=True,
                    level=k,
                    recorder=recorder,
                )

    def _level(
        self, solve, state_in, state_out, dt: float, substeps: int, last: int, restore: bool, level=0, recorder=None
    ) -> None:
        if restore:
            for live, saved in self._histories:
                wp.copy(live, saved)
        wp.launch(begin_level, dim=1, outputs=[self.level_ok], device=self.device)
        h = dt / substeps
        src = state_in
        for j in range(substeps):
            dst = state_out if j == substeps - 1 else self._scratch[j % 2]
            solve(src, dst, h)
            wp.launch(
                end_solve,
                dim=1,
                inputs=[self.particles.iterating, self.particles.used],
                outputs=[self.level_ok, self.stats_array],
                device=self.device,
            )
            if recorder is not None:
                recorder.substep(level, j, src, dst, h)
            src = dst
        wp.launch(
            end_level,
            dim=1,
            inputs=[substeps, last, self.level_ok],
            outputs=[self.pending, self.stats_array],
            device=self.device,
        )
        if recorder is not None:
            recorder.level_end(level, self.pending)

    def stats(self, reset: bool = False) -> dict[str, int]:
        values = dict(zip(STAT_NAMES, (int(v) for v in self.stats_array.numpy())))
        if reset:
            self.stats_array.zero_()
        return values
