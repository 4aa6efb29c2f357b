"""Optimize a grasp (issue 31, item 4): a two-finger gripper lifts a soft cube 5 cm without slipping,
squeezing it as little as it can.

The scene is :func:`newton_vbd.apps.scenes.gripper`, every body ours: a palm on a prismatic z joint
to the world (the lift), two fingers on prismatic x joints to the palm (the closing), each a position
drive, around a 6 cm Neo-Hookean tet cube (E = 3e4 Pa, 0.216 kg) resting on a table; the fingers hold
it by friction (μ = 0.8). The finger target trajectory is ``--knots`` knots of the closing target c
(both fingers, [m]; 5 mm touches) and of the lift target l ([m]), at t_j = j T / K, j = 1..K, linear
in between and from (0, 0) at t = 0. Each frame of the example is one BFGS iteration
(:class:`newton_vbd.apps.optimize.BFGS`) on

    L = ((z(T) − z(0) − 5 cm) / 1 mm)²  +  mean_{k,p} (|σ_p(k)| / 0.25 mm)²  +  (S / 1 %)²

over the ``--frames`` steps of 1/60 s: z the cube's centre of mass height; σ_p(k) the contact slip of
pair p, a finger and a cube particle in contact with it (its centre within its contact radius plus
0.25 mm of the finger's box) from step k₀ on: the particle's displacement in the finger's body frame
since k₀, x_f(k) − x_f(k₀), tangential to the finger face (the frame's y and z; 0 before k₀), the mean
over the steps and the pairs ever in contact; and S the squeeze, the 8-power mean of |det F − 1| over
the cube's tets and the rollout's steps, (mean (det F − 1)⁸)^(1/8): a smooth surrogate of the peak max
|det F − 1| (it is at most the peak and at least count^(−1/8) of it, the 135 tets × 36 steps: 0.35),
which the rows report beside it. The slip is the contact points' sliding over the fingers: the cube
settling on the table before the fingers touch it, its elastic sag once it hangs and the fingers'
rise before they touch move its centre of mass against the fingers but no contact point over a face
(at the optimum below: 0.86, 0.88 and 1.47 mm of the COM measure's 3.8 mm; the contact points' own
mean sliding, 0.62 mm, is the rest), so the slip term does not fight them. The contact set (each
pair's k₀) is read off the rollout's taped finger-frame points and held in the gradient, as the solver
holds a step's contacts. ``--slip com`` puts the earlier loss's term back: mean_k (s_k / 0.5 mm)², s_k = (z(k) − z(0))
− (z_f(k) − z_f(0)), the COM's height change against the fingers' (z_f). The gradient is one taped
rollout of ``SolverVBD.step`` and its backward (:mod:`newton_vbd.adjoint.coupled`: the particles, the
three bodies and their joints and drives, the fingers' and the table's contacts with friction in one
dense float64 solve a step), into each step's ``Control.joint_target_q`` and from there into the knots.

The start squeezes hard (c = 35 mm at every knot: about 8 N a finger) and lifts 4.5 cm, short; the optimizer
loosens the grip toward the least that holds the cube (friction must carry its weight: the lightly
pressed bottom row of contacts slides first as the load nears μ λ, which the slip term sees) and sets
the lift. The rows report the contact slip (largest |σ_p(T)| and its mean over the pairs), the COM
measure's largest |s_k| and the peak |det F − 1|.

Measured (CPU, 2 cores shared, load ~2–4; the defaults: 36 steps, 3 knots, 200 sweeps a step, 20
iterations): loss 109.7 → 11.9 (31 evaluations); the cube lifted 4.27 → 5.02 cm; peak |det F − 1|
0.112 → 0.050 (the surrogate S 7.5 % → 2.9 %); contact slip 0.31 → 1.24 mm (mean 0.15 → 0.64 mm: the
bottom row 1.08, the middle 0.52, the top 0.31, all downward); the COM measure 1.40 → 3.82 mm; closing
knots 3.5 cm → (2.05, 1.82, 1.58) cm (the fingers touch at 0.5 cm), lift knots (0, 2, 4.5) → (0.57,
2.63, 5.50) cm. The earlier loss (``--slip com``, same run otherwise) ends at loss 20.65, lift 4.98 cm,
peak 0.070 and COM measure 1.87 mm, but the same mean contact slip, 0.64 mm (largest 1.09 mm): it
spent 40 % more squeeze against COM motion that is no slip. A grip too weak to hold the cube (11 mm
closing target) slips 44 mm (mean 42 mm): the fingers rise past it; the optimized knots with the
fingers' μ 0.75 or 0.7 instead of 0.8 slip 2.3 mm or 15 mm (lifting the cube 4.9 or 3.6 cm): the least
squeeze that holds is at the edge of sliding. With ``friction_epsilon`` 1e-4
instead of 1e-3 the optimized knots' contact slip is 1.14 mm: it is Coulomb sliding at the lightly
pressed contacts, not the friction's regularized creep. 205 s of evaluations in all, 6.6 s each
(forward and backward; 3 min 53 s for the process, load ~2.5; the earlier loss's run: 232 s for 26).
At 200 sweeps a step the forward is within ~2e-6 m of the converged step and the gradient ~2e-3 of
the converged one's (tests/test_coupled_gradients.py's gripper case: at 1000 sweeps, within 5e-5 of
the float64 FD): a descent direction BFGS's line search checks.

python -m newton_vbd.examples grasp_optimize --viewer null --num-frames 20 [--plot out/grasp_optimize.png]
(also writes the before/after frames beside the plot: out/grasp_optimize_frames.png)
"""

import time
from pathlib import Path

import newton
import newton.examples
import numpy as np
import warp as wp

import newton_vbd
from newton_vbd.apps import render, scenes
from newton_vbd.apps.optimize import BFGS
from newton_vbd.apps.plots import plot_optimization

# The loss kernels below are differentiated (tape.backward) whatever wp.config.enable_backward says.
wp.set_module_options({"enable_backward": True})

LIFT = 0.05
"""The cube's lift goal [m]."""

LIFT_SCALE, SLIP_SCALE, SQUEEZE_SCALE = 1.0e-3, 0.25e-3, 1.0e-2
"""The loss's units: 1 mm of lift error, 0.25 mm of contact slip, 1 % of volume change cost 1 each."""

COM_SLIP_SCALE = 0.5e-3
"""``--slip com``'s unit (the earlier loss): 0.5 mm of the COM's height change against the fingers'."""

SLIP_LIMIT = 2.0e-3
"""[m] "without slipping": test_final's bound on the largest contact slip of the optimized grasp."""

POWER = 8
"""The squeeze surrogate's power mean (even: (det F − 1)^POWER is smooth)."""

KNOT_SCALE = 1.0e-2
"""The optimizer's variables are the knots in cm: closing and lift targets alike."""


@wp.kernel
def squeeze_sum(
    q: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    poses: wp.array[wp.mat33],
    power: int,
    # Out:
    total: wp.array[float],
):
    """total[0] += (det F − 1)^power of every tet (one thread a tet; F = Ds Dm⁻¹, Ds's columns the edges)."""
    t = wp.tid()
    x0 = q[tets[t, 0]]
    Ds = wp.matrix_from_cols(q[tets[t, 1]] - x0, q[tets[t, 2]] - x0, q[tets[t, 3]] - x0)
    d = wp.determinant(Ds * poses[t]) - 1.0
    wp.atomic_add(total, 0, wp.pow(d, float(power)))


@wp.kernel
def heights(
    q: wp.array[wp.vec3],
    mass: wp.array[float],
    total_mass: float,
    body_q: wp.array[wp.transform],
    left: int,
    right: int,
    k: int,
    # Out:
    cube_z: wp.array[float],
    finger_z: wp.array[float],
):
    """cube_z[k] += m_i z_i / M (one thread a particle; zeroed before); thread 0 writes the fingers' mean height."""
    i = wp.tid()
    wp.atomic_add(cube_z, k, mass[i] / total_mass * q[i][2])
    if i == 0:
        zl = wp.transform_get_translation(body_q[left])[2]
        zr = wp.transform_get_translation(body_q[right])[2]
        finger_z[k] = 0.5 * (zl + zr)


@wp.kernel
def finger_frame(
    q: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    fingers: wp.vec2i,
    k: int,
    # Out:
    local: wp.array2d[wp.vec3],
):
    """local[k, f n + i]: particle i in finger f's body frame (one thread a finger and particle; n particles)."""
    f, i = wp.tid()
    local[k, f * q.shape[0] + i] = wp.transform_point(wp.transform_inverse(body_q[fingers[f]]), q[i])


@wp.kernel
def contact_slip_sum(
    local: wp.array2d[wp.vec3],
    first: wp.array[wp.int32],
    scale: float,
    # Out:
    total: wp.array[float],
):
    """total[0] += Σ_{k > k₀} |t(local[k, p] − local[k₀, p])|² / scale² for each finger–particle pair p in
    contact from step k₀ = first[p] on (−1: never), t the finger face's tangential (y, z) part; one
    thread a pair."""
    p = wp.tid()
    k0 = first[p]
    if k0 >= 0:
        x0 = local[k0, p]
        for k in range(k0 + 1, local.shape[0]):
            d = (local[k, p] - x0) / scale
            wp.atomic_add(total, 0, d[1] * d[1] + d[2] * d[2])


@wp.kernel
def com_slip_sum(
    cube_z: wp.array[float],
    finger_z: wp.array[float],
    scale: float,
    # Out:
    total: wp.array[float],
):
    """total[0] += Σ_k s_k² / scale², s_k = (z(k) − z(0)) − (z_f(k) − z_f(0)) (one thread; ``--slip com``)."""
    for k in range(1, cube_z.shape[0]):
        s = ((cube_z[k] - cube_z[0]) - (finger_z[k] - finger_z[0])) / scale
        wp.atomic_add(total, 0, s * s)


@wp.kernel
def grasp_loss(
    cube_z: wp.array[float],
    slip_sum: wp.array[float],
    slip_count: float,
    squeeze: wp.array[float],
    count: float,
    lift: float,
    scales: wp.vec2,
    power: int,
    # Out:
    terms: wp.array[float],
    loss: wp.array[float],
):
    """One thread: the loss (module docstring) and its three terms (lift, slip: slip_sum's mean over its
    slip_count items, already in its units; squeeze); ``scales``: the lift's and the squeeze's units."""
    steps = cube_z.shape[0] - 1
    e = (cube_z[steps] - cube_z[0] - lift) / scales[0]
    slip = slip_sum[0] / slip_count
    S = wp.pow(squeeze[0] / count, 1.0 / float(power)) / scales[1]
    terms[0] = e * e
    terms[1] = slip
    terms[2] = S * S
    loss[0] = e * e + slip + S * S


CONTACT_TOLERANCE = 2.5e-4
"""[m] a particle is in contact with a finger while its centre is within its contact radius plus this of
the finger's box (the contact's force acts from the radius in: this catches the particles that press
lightly, at the float32 and sweep-count noise of the contact gap)."""


def finger_frame_positions(particle_q: np.ndarray, body_q: np.ndarray, fingers) -> np.ndarray:
    """(steps + 1, fingers · particles, 3) float64: the particles in each finger's body frame, Rᵀ (x − p),
    from a rollout's ``particle_q`` (steps + 1, particles, 3) and ``body_q`` (steps + 1, bodies, 7: p and
    quaternion xyzw); pair f n + i is finger f's particle i (the order of :func:`finger_frame`)."""
    x, pose = np.asarray(particle_q, np.float64), np.asarray(body_q, np.float64)[:, list(fingers)]
    p, (qx, qy, qz, qw) = pose[..., :3], np.moveaxis(pose[..., 3:], -1, 0)
    R = np.stack(
        [
            np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], -1),
            np.stack([2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)], -1),
            np.stack([2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)], -1),
        ],
        -2,
    )  # (steps + 1, fingers, 3, 3)
    local = np.einsum("kfji,kfnj->kfni", R, x[:, None] - p[:, :, None])
    return local.reshape(local.shape[0], -1, 3)


def first_contacts(local: np.ndarray, half, radius: float, tol: float = CONTACT_TOLERANCE) -> np.ndarray:
    """(pairs,) int32: each finger–particle pair's first step in contact, −1 if never. ``local``: the
    particles in the finger frames (:func:`finger_frame_positions`); in contact at step k: the particle's
    distance to the finger's box (half extents ``half``, at the body frame) is below ``radius + tol``."""
    gap = np.linalg.norm(np.maximum(np.abs(local) - np.asarray(half), 0.0), axis=-1)  # 0 inside the box
    touching = gap < radius + tol  # (steps + 1, pairs)
    return np.where(touching.any(axis=0), touching.argmax(axis=0), -1).astype(np.int32)


def contact_slip(local: np.ndarray, half, radius: float, tol: float = CONTACT_TOLERANCE) -> dict:
    """The cube's contact slip: its contact points' motion over the finger faces.

    Each particle that is ever in contact with a finger (:func:`first_contacts`) is followed from its
    first contact step k₀ to the end T: its slip is its displacement in that finger's body frame,
    x_f(T) − x_f(k₀), tangential to the finger face (the frame's y and z; the face's normal is x).
    Elastic sag of the cube's interior moves no contact point over the face; sliding (or the cube
    dropping out of the grip) does. Returns {"first": (pairs,) first contact steps, "pairs": the pairs in
    contact, "slip": their tangential displacements (count, 2) [m], "max", "mean": of |slip| [m]}.
    """
    first = first_contacts(local, half, radius, tol)
    pairs = np.flatnonzero(first >= 0)
    slip = local[-1, pairs, 1:] - local[first[pairs], pairs, 1:]
    norms = np.linalg.norm(slip, axis=-1) if pairs.size else np.zeros(1)
    return {"first": first, "pairs": pairs, "slip": slip, "max": float(norms.max()), "mean": float(norms.mean())}


def knot_weights(frames: int, dt: float, knots: int) -> np.ndarray:
    """(frames, knots): the target of step k (at its end, t = (k + 1) dt) as weights of the knots at
    t_j = j T / K, linear in between and from 0 at t = 0 (the last knot held past T)."""
    t_knots = np.arange(knots + 1) * frames * dt / knots
    W = np.zeros((frames, knots))
    eye = np.vstack([np.zeros(knots), np.eye(knots)])
    for k in range(frames):
        t = (k + 1) * dt
        W[k] = [np.interp(t, t_knots, eye[:, j]) for j in range(knots)]
    return W


class Example:
    def __init__(self, viewer, args):
        self.viewer = viewer
        self.args = args
        self.build(args)
        self.measures = {}
        """The last evaluation's lift [m], slips [m] (contact: :func:`contact_slip`'s max and mean; COM: the
        largest |s_k|), peak |det F − 1| and loss terms."""
        self.contact = None
        """The last evaluation's :func:`contact_slip` (float64, from its states)."""
        self.first = None
        """The last evaluation's contact set as the loss holds it (:func:`first_contacts` of ``local``)."""
        self.frames = None
        """Frame captures of the last evaluation (render.Frame at a few steps)."""
        start = np.concatenate([args.start_close, args.start_lift]) / KNOT_SCALE
        if start.size != 2 * args.knots:
            raise ValueError(f"--start-close and --start-lift need {args.knots} values each (--knots)")
        self.optimizer = BFGS(self.evaluate, start, max_step=args.max_step)
        self.before = (self.frames, dict(self.measures))
        self.history = [self.row()]
        self.print_row(self.history[-1])
        self.viewer.set_model(self.model)

    def build(self, args, **config) -> None:
        """The scene, its solver (``config``: more ``SolverVBD`` keywords) and the rollout's taped buffers:
        what an evaluation needs, without the optimizer and the viewer."""
        scene = scenes.gripper(cells=args.cells)
        self.scene = scene
        self.model = model = scene.builder.finalize(requires_grad=True)
        model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = scene.soft_contact
        self.dt = scene.dt
        self.pipeline = newton.CollisionPipeline(model)
        self.contacts = self.pipeline.contacts()
        self.solver = newton_vbd.SolverVBD(model, iterations=args.iterations, **config)
        n = args.frames
        self.states = [model.state(requires_grad=True) for _ in range(n + 1)]
        self.controls = []
        for _ in range(n):
            control = model.control()
            control.joint_target_q = wp.zeros(model.joint_dof_count, dtype=float, requires_grad=True)
            self.controls.append(control)
        self.weights = knot_weights(n, self.dt, args.knots)
        self.mass = model.particle_mass.numpy().astype(np.float64)
        self.tets = model.tet_indices.numpy()
        self.rest_inv = model.tet_poses.numpy().astype(np.float64)
        self.cube_z = wp.zeros(n + 1, dtype=float, requires_grad=True)
        self.finger_z = wp.zeros(n + 1, dtype=float, requires_grad=True)
        self.squeeze = wp.zeros(1, dtype=float, requires_grad=True)
        self.local = wp.zeros((n + 1, 2 * model.particle_count), dtype=wp.vec3, requires_grad=True)
        """Each step's particles in the two fingers' body frames (:func:`finger_frame`)."""
        self.slip_sum = wp.zeros(1, dtype=float, requires_grad=True)
        self.terms = wp.zeros(3, dtype=float, requires_grad=True)
        self.loss = wp.zeros(1, dtype=float, requires_grad=True)
        self.wall = 0.0

    # ---------------------------------------------------------------- the loss and its gradient

    def knots(self, p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(closing knots, lift knots) [m] of p (default: the optimizer's current one)."""
        p = (self.optimizer.p if p is None else p) * KNOT_SCALE
        return p[: self.args.knots], p[self.args.knots :]

    def evaluate(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Loss and its gradient in p (the knots [cm]): one taped rollout and its backward."""
        start = time.perf_counter()
        close, lift = self.knots(p)
        c, z = self.weights @ close, self.weights @ lift
        model, n = self.model, self.args.frames
        # Each rollout from the model's rest state, without the adaptive guess's history: the loss is a
        # function of p alone.
        self.solver.reset(self.states[0])
        for k, control in enumerate(self.controls):
            control.joint_target_q.assign(np.array([z[k], c[k], c[k]], dtype=np.float32))
        for a in (self.cube_z, self.finger_z, self.squeeze, self.slip_sum, self.loss):
            a.zero_()
        left, right = scenes.GRIP_FINGERS
        total = float(self.mass.sum())
        tape = wp.Tape()
        for k in range(n + 1):
            s = self.states[k]
            with tape:
                if k:
                    wp.launch(
                        squeeze_sum,
                        dim=model.tet_count,
                        inputs=[s.particle_q, model.tet_indices, model.tet_poses, POWER],
                        outputs=[self.squeeze],
                    )
                wp.launch(
                    heights,
                    dim=model.particle_count,
                    inputs=[s.particle_q, model.particle_mass, total, s.body_q, left, right, k],
                    outputs=[self.cube_z, self.finger_z],
                )
                wp.launch(
                    finger_frame,
                    dim=(2, model.particle_count),
                    inputs=[s.particle_q, s.body_q, wp.vec2i(left, right), k],
                    outputs=[self.local],
                )
            if k < n:
                self.pipeline.collide(s, self.contacts)  # off the tape: the contact set is held over a step
                with tape:
                    self.solver.step(s, self.states[k + 1], self.controls[k], self.contacts, self.dt)
        # The contact set (each finger–particle pair's first contact step) off the tape, from this rollout:
        # the loss is differentiated with it held, as the solver holds each step's contact set.
        first = first_contacts(self.local.numpy(), scenes.GRIP_FINGER_HALF, scenes.GRIP_CUBE_RADIUS)
        self.first = first
        with tape:
            if self.args.slip == "contact":
                wp.launch(
                    contact_slip_sum,
                    dim=first.size,
                    inputs=[self.local, wp.array(first, dtype=wp.int32), SLIP_SCALE],
                    outputs=[self.slip_sum],
                )
                slip_count = float(n * max(int((first >= 0).sum()), 1))
            else:
                wp.launch(
                    com_slip_sum, dim=1, inputs=[self.cube_z, self.finger_z, COM_SLIP_SCALE], outputs=[self.slip_sum]
                )
                slip_count = float(n)
            scales, tets = wp.vec2(LIFT_SCALE, SQUEEZE_SCALE), float(n * model.tet_count)
            wp.launch(
                grasp_loss,
                dim=1,
                inputs=[self.cube_z, self.slip_sum, slip_count, self.squeeze, tets, LIFT, scales, POWER],
                outputs=[self.terms, self.loss],
            )
        tape.backward(self.loss)
        g_lift = np.array([u.joint_target_q.grad.numpy()[0] for u in self.controls], dtype=np.float64)
        g_close = np.array([u.joint_target_q.grad.numpy()[1:].sum() for u in self.controls], dtype=np.float64)
        tape.zero()
        g = np.concatenate([self.weights.T @ g_close, self.weights.T @ g_lift]) * KNOT_SCALE
        self._measure()
        self.wall += time.perf_counter() - start
        return float(self.loss.numpy()[0]), g

    def _measure(self) -> None:
        """The last rollout's lift, slip, peak |det F − 1| (host reads, off the tape) and a few frames."""
        n = self.args.frames
        z, zf = self.cube_z.numpy().astype(np.float64), self.finger_z.numpy().astype(np.float64)
        slip = (z - z[0]) - (zf - zf[0])
        qs = np.stack([s.particle_q.numpy() for s in self.states]).astype(np.float64)
        local = finger_frame_positions(qs, np.stack([s.body_q.numpy() for s in self.states]), scenes.GRIP_FINGERS)
        self.contact = contact_slip(local, scenes.GRIP_FINGER_HALF, scenes.GRIP_CUBE_RADIUS)
        peak = 0.0
        for q in qs[1:]:
            x = q[self.tets]
            Ds = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=-1)
            peak = max(peak, float(np.abs(np.linalg.det(Ds @ self.rest_inv) - 1.0).max()))
        terms = self.terms.numpy().astype(np.float64)
        self.measures = {
            "lift [m]": float(z[-1] - z[0]),
            "COM slip [m]": float(np.abs(slip).max()),
            "contact slip [m]": self.contact["max"],
            "mean contact slip [m]": self.contact["mean"],
            "peak |det F - 1|": peak,
            "lift term": terms[0],
            "slip term": terms[1],
            "squeeze term": terms[2],
        }
        picks = sorted({n // 3, (2 * n) // 3, n})
        self.frames = [render.Frame.capture(self.model, self.states[k], time=k * self.dt) for k in picks]

    # ---------------------------------------------------------------- the Example contract

    def row(self) -> dict:
        close, lift = self.knots()
        return {
            "iteration": self.optimizer.iterations,
            "evaluations": self.optimizer.evaluations,
            "loss": self.optimizer.f,
            **{f"close {j + 1} [cm]": 100.0 * v for j, v in enumerate(close)},
            **{f"lift {j + 1} [cm]": 100.0 * v for j, v in enumerate(lift)},
            **self.measures,
            "wall_s": self.wall,
        }

    @staticmethod
    def print_row(r: dict) -> None:
        close = ", ".join(f"{v:.3f}" for k, v in r.items() if k.startswith("close"))
        lift = ", ".join(f"{v:.3f}" for k, v in r.items() if k.startswith("lift ") and k.endswith("[cm]"))
        print(
            f"iteration {r['iteration']:2d}  evaluations {r['evaluations']:2d}  loss {r['loss']:.4e}  "
            f"close ({close}) cm  lift ({lift}) cm  cube lifted {r['lift [m]'] * 100:.2f} cm  "
            f"slip: contact {r['contact slip [m]'] * 1e3:.2f} mm (mean {r['mean contact slip [m]'] * 1e3:.2f}), "
            f"COM {r['COM slip [m]'] * 1e3:.2f} mm  peak |det F - 1| {r['peak |det F - 1|']:.4f}  "
            f"terms {r['lift term']:.3g} {r['slip term']:.3g} {r['squeeze term']:.3g}  {r['wall_s']:.1f} s",
            flush=True,
        )

    def step(self):
        if self.optimizer.step():
            self.history.append(self.row())
            self.print_row(self.history[-1])
            keys = [k for k in self.history[-1] if k.startswith(("close", "lift ")) and k.endswith("[cm]")]
            plot_optimization(
                self.history,
                keys,
                self.args.plot,
                ylabel="knots: closing and lift targets [cm]",
                title=f"grasp a soft cube and lift it 5 cm in {self.args.frames} frames (BFGS)",
            )
            self.save_frames()

    def save_frames(self) -> Path:
        """Before (the first evaluation) and after (the current one) frames side by side, beside the plot."""
        path = Path(self.args.plot)
        path = path.with_name(f"{path.stem}_frames{path.suffix or '.png'}")
        (before, b), (after, a) = self.before, (self.frames, self.measures)
        titles = [f"before, {f.time:.2f} s" for f in before] + [f"after, {f.time:.2f} s" for f in after]
        for i, m in ((len(before) - 1, b), (-1, a)):  # the lift and the peak |det F − 1|
            titles[i] += f": {m['lift [m]'] * 100:.1f} cm, {m['peak |det F - 1|']:.3f}"
        return render.save_frames(self.model, before + after, path, titles)

    def render(self):
        self.viewer.begin_frame(float(self.optimizer.iterations))
        self.viewer.log_state(self.states[-1])
        self.viewer.end_frame()

    def test_final(self):
        first, last = self.history[0], self.history[-1]
        assert np.isfinite(last["loss"]) and last["loss"] < first["loss"], f"the loss did not decrease: {last}"
        assert last["peak |det F - 1|"] < first["peak |det F - 1|"], f"the squeeze did not loosen: {first} -> {last}"
        goal = lambda r: abs(r["lift [m]"] - LIFT)  # noqa: E731
        assert goal(last) < max(goal(first), 2.0e-3), f"the lift moved away from {LIFT} m: {first} -> {last}"
        slip = last["contact slip [m]"]
        assert slip < SLIP_LIMIT, f"the cube slipped {slip * 1e3:.2f} mm over the fingers (limit {SLIP_LIMIT * 1e3} mm)"

    @staticmethod
    def create_parser():
        parser = newton.examples.create_parser()
        parser.set_defaults(num_frames=20)
        parser.add_argument("--cells", type=int, default=scenes.GRIP_CUBE_CELLS, help="cells across the cube")
        parser.add_argument("--frames", type=int, default=36, help="steps of 1/60 s in the rollout")
        parser.add_argument("--iterations", type=int, default=scenes.GRIP_ITERATIONS, help="VBD sweeps per step")
        parser.add_argument("--knots", type=int, default=3, help="knots of each target trajectory")
        parser.add_argument(
            "--start-close", type=float, nargs="+", default=[0.035, 0.035, 0.035], help="closing knots [m]"
        )
        parser.add_argument("--start-lift", type=float, nargs="+", default=[0.0, 0.02, 0.045], help="lift knots [m]")
        parser.add_argument(
            "--slip",
            choices=("contact", "com"),
            default="contact",
            help="the loss's slip: the contact points' over the finger faces, or the COM's height against the fingers'",
        )
        parser.add_argument("--max-step", type=float, default=0.5, help="largest step of a knot [cm]")
        parser.add_argument("--plot", default="out/grasp_optimize.png", help="loss and knots against iteration (PNG)")
        return parser
