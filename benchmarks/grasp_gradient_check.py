"""Where does the sliding grasp's gradient go wrong? (issue 31, item 4: a diagnosis, CPU, minutes)

The grasp example's loss (examples/example_grasp_optimize.py: lift, contact slip, squeeze) on a short
rollout of the gripper (scenes.gripper) whose grip slips (2 cm closing knots), its gradient in the knots
from the taped rollout (the coupled adjoint) against central differences of the forward, to tell apart
the candidate causes of the 1.3–3× disagreement:

1. the contacts: the forward re-detects each step's contacts (the set, the body points, the normals) from
   the step start's positions, the adjoint holds them. "frozen": the forward with every step's contact
   records replayed from the unperturbed rollout (Newton's ``Contacts.soft_contact_*`` arrays, assigned
   instead of ``collide``): the function the adjoint differentiates, in that respect;
2. FD noise of stick–slip: the central difference at several steps (``--fd``, m), and its one-sided halves;
3. convergence: ``--sweeps`` (each a rollout of its own: adjoint and FD at that sweep count);
4. friction regularization: ``--friction-epsilon``.

The loss for the FD is evaluated in float64 on the host from the float32 states (the same function as
the taped float32 one; checked at the base point), its contact set (each finger–particle pair's first
contact step) held at the unperturbed rollout's, as the example's gradient holds it: the FD moves only
through the solver. The forward's own contact set changes are counted per perturbation: "set Δ" is the
number of (step, record) slots whose (particle, shape) differ from the unperturbed rollout's.

``--modes``: "real" (the forward as it is), "frozen" (every record replayed), "normal" (detected, then
only the normals replayed), "point" (only the body points and their velocities replayed).

Measured (benchmarks/RESULTS.md, issue 31 item 4): with the records held in the backward (as before
``VBDConfig.adjoint_contact_records``), the frozen and the normal-replayed forwards' FD matched the
adjoint to 0.4–4 %, the real forward's was 0.41–1.7× it, at any FD step, sweep count and
friction_epsilon: the cube's particle rows past the finger boxes' edges are edge contacts whose
re-detected normals turn with the step-start positions, a chain that adjoint held. The backward follows
the detected records now (:mod:`newton_vbd.adjoint.records`): the real forward's FD is 0.98–1.04× the
adjoint at FD 1e-5 m (18 steps), and the frozen forward's the other function.

    python benchmarks/grasp_gradient_check.py [--steps 18] [--cells 2] [--close 0.02 0.02 0.02]
        [--lift 0 0.02 0.045] [--sweeps 300] [--fd 1e-5 1e-4 1e-3] [--friction-epsilon 1e-3]
        [--components close1 close2 lift1 lift2] [--modes real frozen] [--finger-half-z 0.025]
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import warp as wp

from newton_vbd.apps import scenes

# This checkout's example (``newton_vbd.examples`` may map to another checkout's examples/).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
ex = importlib.import_module("example_grasp_optimize")

RECORD_FIELDS = (
    "soft_contact_count",
    "soft_contact_particle",
    "soft_contact_shape",
    "soft_contact_body_pos",
    "soft_contact_body_vel",
    "soft_contact_normal",
    "soft_contact_indices",
    "soft_contact_barycentric",
)
"""Newton's particle–shape contact records (the ones present are replayed)."""


class Check(ex.Example):
    """The example's scene and taped loss, without the optimizer; plus an untaped float64-loss forward."""

    def __init__(self, args, **config):
        self.args = args
        self.build(args, **config)
        self.records = None

    def _measure(self) -> None:  # the example's host measures and frames: not needed here
        pass

    def host_loss(self, qs: np.ndarray, bqs: np.ndarray, first: np.ndarray) -> float:
        """The example's loss in float64 from the rollout's particle_q (n+1, P, 3) and body_q (n+1, B, 7)
        with the contact set ``first`` held."""
        n = self.args.frames
        z = qs[:, :, 2] @ self.mass / self.mass.sum()
        e = (z[-1] - z[0] - ex.LIFT) / ex.LIFT_SCALE
        local = ex.finger_frame_positions(qs, bqs, scenes.GRIP_FINGERS)
        total = 0.0
        for p in np.flatnonzero(first >= 0):
            d = (local[first[p] + 1 :, p, 1:] - local[first[p], p, 1:]) / ex.SLIP_SCALE
            total += float((d * d).sum())
        slip = total / float(n * max(int((first >= 0).sum()), 1))
        x = qs[1:][:, self.tets]  # (n, T, 4, 3)
        Ds = np.stack([x[..., 1, :] - x[..., 0, :], x[..., 2, :] - x[..., 0, :], x[..., 3, :] - x[..., 0, :]], -1)
        d = np.linalg.det(Ds @ self.rest_inv) - 1.0
        S = np.mean(d**ex.POWER) ** (1.0 / ex.POWER) / ex.SQUEEZE_SCALE
        return e * e + slip + S * S

    def forward(self, p: np.ndarray, replay=(), record: bool = False):
        """Untaped rollout at knots p [cm]: (particle_q, body_q) float64 stacks and each step's contact
        (particle, shape) pairs. ``replay``: the record fields (:data:`MODES`) taken from :attr:`records`
        instead of the pipeline's (all of them: no detection; some: detected, those overwritten, where
        the records are the same (particle, shape) in the same order, else ValueError); ``record``: keep
        this rollout's records there."""
        close, lift = self.knots(p)
        c, z = self.weights @ close, self.weights @ lift
        self.solver.reset(self.states[0])
        for k, control in enumerate(self.controls):
            control.joint_target_q.assign(np.array([z[k], c[k], c[k]], dtype=np.float32))
        fields = [f for f in RECORD_FIELDS if getattr(self.contacts, f, None) is not None]
        if record:
            self.records = []
        pairs = []
        for k in range(self.args.frames):
            s = self.states[k]
            if set(replay) >= set(fields):
                for f in fields:
                    getattr(self.contacts, f).assign(self.records[k][f])
            else:
                self.pipeline.collide(s, self.contacts)
                if replay:
                    for f in ("soft_contact_count", "soft_contact_particle", "soft_contact_shape"):
                        if not np.array_equal(getattr(self.contacts, f).numpy(), self.records[k][f]):
                            raise ValueError(f"step {k}: {f} differs from the recorded rollout's")
                    for f in replay:
                        getattr(self.contacts, f).assign(self.records[k][f])
                if record:
                    self.records.append({f: getattr(self.contacts, f).numpy().copy() for f in fields})
            count = int(self.contacts.soft_contact_count.numpy()[0])
            pairs.append(
                set(
                    zip(
                        self.contacts.soft_contact_particle.numpy()[:count].tolist(),
                        self.contacts.soft_contact_shape.numpy()[:count].tolist(),
                        strict=True,
                    )
                )
            )
            self.solver.step(s, self.states[k + 1], self.controls[k], self.contacts, self.dt)
        qs = np.stack([s.particle_q.numpy() for s in self.states]).astype(np.float64)
        bqs = np.stack([s.body_q.numpy() for s in self.states]).astype(np.float64)
        return qs, bqs, pairs


MODES = {
    "real": (),
    "frozen": RECORD_FIELDS,
    "normal": ("soft_contact_normal",),
    "point": ("soft_contact_body_pos", "soft_contact_body_vel"),
}
"""FD modes: the forward as it is; every contact record replayed from the unperturbed rollout; only the
normals replayed (points re-detected); only the body points (and their velocities) replayed."""


def set_changes(a, b) -> int:
    """(step, pair) contacts in one rollout and not the other."""
    return sum(len(x ^ y) for x, y in zip(a, b, strict=True))


def run(args, sweeps: int, eps: float) -> list[dict]:
    opts = SimpleNamespace(
        cells=args.cells, frames=args.steps, iterations=sweeps, knots=len(args.close), slip="contact"
    )
    check = Check(opts, friction_epsilon=eps)
    p0 = np.concatenate([args.close, args.lift]) / ex.KNOT_SCALE
    t0 = time.perf_counter()
    f32, g = check.evaluate(p0)  # the taped rollout and the adjoint (the contact set first held)
    t_adj = time.perf_counter() - t0
    first = check.first.copy()
    t0 = time.perf_counter()
    qs, bqs, pairs0 = check.forward(p0, record=True)
    t_fwd = time.perf_counter() - t0
    f64 = check.host_loss(qs, bqs, first)
    qs_r, bqs_r, _ = check.forward(p0, replay=RECORD_FIELDS)
    replay_dx = float(np.abs(qs_r - qs).max())
    print(
        f"\nsweeps {sweeps}, friction_epsilon {eps:g}: loss float32 taped {f32:.6g}, float64 host {f64:.6g}; "
        f"forward {t_fwd:.1f} s, taped+backward {t_adj:.1f} s; replayed base rollout max |dx| {replay_dx:.1e} m; "
        f"contact pairs per step by shape {[dict(sorted(Counter(sh for _, sh in s).items())) for s in pairs0]} "
        f"(shapes: {dict(enumerate(check.model.shape_body.numpy().tolist()))} their bodies)",
        flush=True,
    )
    tilted, angles = [], []
    for rec in check.records:  # finger contacts whose normal is not the face's (±x): edge and corner records
        count = int(rec["soft_contact_count"][0])
        body = check.model.shape_body.numpy()[rec["soft_contact_shape"][:count]]
        n = rec["soft_contact_normal"][:count]
        tilted.append(int(((body > 0) & (np.abs(n[:, 0]) < 1.0 - 1.0e-4)).sum()))
        angles.append(np.degrees(np.arccos(np.minimum(np.abs(n[body > 0, 0]), 1.0))))
    print(f"finger records with a tilted normal (|n_x| < 1 - 1e-4: on an edge of the finger box) per step: {tilted}")
    for k in sorted({0, len(angles) // 2, len(angles) - 1}):
        print(
            f"  step {k}: the finger records' normals' angles to ±x [deg]: "
            f"{np.round(np.sort(angles[k]).astype(np.float64), 1).tolist()}"
        )
    names = [f"close{j + 1}" for j in range(len(args.close))] + [f"lift{j + 1}" for j in range(len(args.lift))]
    rows = []
    for name in args.components:
        j = names.index(name)
        row = {"component": name, "sweeps": sweeps, "eps": eps, "adjoint": g[j] / ex.KNOT_SCALE}  # dL/d(knot [m])
        for h in args.fd:
            for mode in args.modes:
                vals, changes = [], 0
                for sign in (1.0, -1.0):
                    p = p0.copy()
                    p[j] += sign * h / ex.KNOT_SCALE
                    try:
                        q, b, pairs = check.forward(p, replay=MODES[mode])
                    except ValueError:  # a partial replay where the detected set moved: no such forward
                        vals.append(np.nan)
                        continue
                    vals.append(check.host_loss(q, b, first))
                    changes += set_changes(pairs, pairs0)
                plus, minus = vals
                row[(mode, h)] = ((plus - minus) / (2 * h), (plus - f64) / h, (f64 - minus) / h, changes)
        rows.append(row)
        print_row(row, args)
    return rows


def print_row(r: dict, args) -> None:
    for h in args.fd:
        cells = []
        for mode in args.modes:
            c, fwd, bwd, ch = r[(mode, h)]
            cells.append(f"{mode} {c:+.4e} ({fwd:+.3e} / {bwd:+.3e}, Δ {ch}) {r['adjoint'] / c:.3f}")
        print(f"  {r['component']:7s} {r['adjoint']:+.4e}  {h:.0e}  " + "  | ".join(cells), flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=18)
    parser.add_argument("--cells", type=int, default=2)
    parser.add_argument("--close", type=float, nargs="+", default=[0.02, 0.02, 0.02], help="closing knots [m]")
    parser.add_argument("--lift", type=float, nargs="+", default=[0.0, 0.02, 0.045], help="lift knots [m]")
    parser.add_argument("--sweeps", type=int, nargs="+", default=[300])
    parser.add_argument("--friction-epsilon", type=float, nargs="+", default=[1.0e-3])
    parser.add_argument("--fd", type=float, nargs="+", default=[1.0e-5, 1.0e-4, 1.0e-3], help="FD steps [m]")
    parser.add_argument("--components", nargs="+", default=["close1", "close2", "lift1", "lift2"])
    parser.add_argument(
        "--finger-half-z",
        type=float,
        default=None,
        help="the finger boxes' half height [m] (scenes.GRIP_FINGER_HALF's z, 0.025: the cube's top and bottom"
        " particle rows lie past the boxes' edges; 0.04 puts every finger contact on a face)",
    )
    parser.add_argument("--modes", nargs="+", default=["real", "frozen"], choices=list(MODES), help="FD forwards")
    args = parser.parse_args()
    wp.init()
    if args.finger_half_z is not None:  # read by scenes.gripper and by the loss's contact set (first_contacts)
        hx, hy, _ = scenes.GRIP_FINGER_HALF
        scenes.GRIP_FINGER_HALF = (hx, hy, args.finger_half_z)
        print(f"finger half extents {scenes.GRIP_FINGER_HALF} m")
    print(f"gripper, {args.cells}-cell cube, {args.steps} steps, knots close {args.close} lift {args.lift} [m]")
    print(
        "component, adjoint, FD step [m], then per forward: central difference (forward one-sided / backward"
        " one-sided, set Δ: contact slots that moved), adjoint / central; dL/d(knot) in 1/m"
    )
    for sweeps in args.sweeps:
        for eps in args.friction_epsilon:
            run(args, sweeps, eps)


if __name__ == "__main__":
    main()
