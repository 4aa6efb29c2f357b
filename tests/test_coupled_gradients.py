"""Gradients through ``SolverVBD.step`` of particles coupled to a dynamic body (issue 31, items 1–2,
"stage B": :mod:`newton_vbd.adjoint.coupled`) against float64 finite differences of the coupled
reference (:mod:`newton_vbd.reference.coupled`), which shares no arithmetic with the solver.

Five scenes, 3 steps of 1/60 s each (the gripper 1): a 2×2×1-cell tet pad (18 particles) whose bottom layer (9
particles) is softly attached to a free box, the two thrown and spinning under gravity; and a soft
cube (27 particles) on a free box that a constant force pushes up while it slides and turns under
the cube (9 body–particle contacts, all pressed through the 3 steps, sliding friction; each step's
contacts held as the forward detected them); and the pad's box on a position-driven joint to the
world instead of free (issue 31's gripper, item 4, in its smallest form; 66 unknowns with the joint's
6 multiplier slots): a prismatic along x (the "slider", a finger) or a hinge about y 0.25 m above it
(the "hinge", the pad hanging on it; Control.joint_target_q and joint_target_ke among the families); and
the gripper itself (scenes.gripper, examples/example_grasp_optimize.py) with a one-cell cube squeezed on
the table, one step: a palm on a prismatic z, two fingers on prismatic x joints to it, all position-driven,
the fingers' and the table's contacts with sticking friction (its lift and finger targets).
The loss weighs every final particle position and
velocity and the box's final pose and twist, so every unknown carries adjoint.
Error per family: |g·w − FD_w| / |FD_w| along one Gaussian direction w (the central difference of the
reference rollout, its step halving-checked when the scene was written: the FD moves by < 1e-6, by
< 1e-5 for the jointed pads' families in the suite).
"""

from __future__ import annotations

import functools

import newton
import numpy as np
import pytest
import warp as wp

import newton_vbd
from newton_vbd.apps import scenes
from newton_vbd.reference.coupled import BodyContacts, CoupledRollout

DT, STEPS = 1.0 / 60.0, 3
ITERATIONS = 200  # forward sweeps: x*, X* within 2e-7 of the float64 reference (measured, below)
FORWARD_ATOL = 1.0e-6  # [m] the forward's converged step against the reference's, every step
GRADIENT_RTOL = 1.0e-3  # issue 21's bound on a gradient's relative error
FD_STEP = {
    "particle_q": 1.0e-5,
    "particle_qd": 1.0e-4,
    "body_q": 1.0e-5,
    "body_qd": 1.0e-4,
    "attachment_particle_body_stiffness": 1.0e-1,
    "attachment_particle_body_damping": 1.0e-3,
    "joint_target_q": 1.0e-4,
    "joint_target_ke": 1.0e-1,
    "shape_material_ke": 1.0e-1,
    "shape_material_mu": 1.0e-4,
    "attachment_particle_body_body_point": 1.0e-5,
    "tet_materials": 1.0e-4,  # relative: the direction is scaled by |θ| (μ, λ ~ 1e4 Pa, k_d ~ 1e-2 s)
}


# The scenes (newton_vbd.apps.scenes, shared with benchmarks/coupled_adjoint.py) and their constants.
DRIVES, PIVOT = scenes.PAD_DRIVES, scenes.PAD_PIVOT
CONTACT_KE, CONTACT_MU, RADIUS = scenes.CUBE_CONTACT_KE, scenes.CUBE_CONTACT_MU, scenes.CUBE_RADIUS
PUSH = scenes.CUBE_PUSH
_attached_pad, _cube_on_box = scenes.attached_pad, scenes.cube_on_box


# The gripper (scenes.gripper, examples/example_grasp_optimize.py) with a one-cell cube (8 particles, 4 a finger,
# 4 on the table): GRIPPER_WARMUP untaped steps toward GRIPPER_TARGETS (lift, left, right finger [m]: the fingers
# squeeze it on the table), then GRIPPER_STEPS taped ones, the fingers' and the table's friction sticking (slip
# within ε_v h = 1.7e-5 m). Sticking friction converges slowly: GRIPPER_ITERATIONS sweeps put the taped step within
# 1.2e-8 m of the reference (200: 1.7e-6 m, and the gradient 2.3e-3 off the FD; 1000: 3e-5 to 5e-5, measured). Its FD
# step is 1e-6: at 1e-4 the lift's perturbation moves the palm past ε_v h and the FD off by 20 % (2e-5: 5 %).
GRIPPER_CELLS, GRIPPER_WARMUP, GRIPPER_STEPS, GRIPPER_ITERATIONS = 1, 12, 1, 1000
GRIPPER_TARGETS = [0.0, scenes.GRIP_TOUCH + 0.02, scenes.GRIP_TOUCH + 0.02]
GRIPPER_FD_STEP = 1.0e-6


@wp.kernel(enable_backward=True)  # the suite compiles without backward (compile_settings.py); the loss needs it
def _loss(
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    w_q: wp.array[wp.vec3],
    w_qd: wp.array[wp.vec3],
    w_body_q: wp.array[wp.transform],
    w_body_qd: wp.array[wp.spatial_vector],
    loss: wp.array[float],
):
    i = wp.tid()
    value = wp.dot(w_q[i], q[i]) + wp.dot(w_qd[i], qd[i])
    if i < body_q.shape[0]:
        X, W = body_q[i], w_body_q[i]
        for j in range(7):
            value += W[j] * X[j]
        value += wp.dot(w_body_qd[i], body_qd[i])
    wp.atomic_add(loss, 0, value)


class Coupled:
    """The taped rollout, its gradients and the float64 reference (one per module: compiles and rollouts)."""

    def __init__(
        self,
        contacts: bool = False,
        joint: str | None = None,
        dt: float = DT,
        density: float = 500.0,
        gripper: bool = False,
        steps: int = STEPS,
        stiffness: float = scenes.PAD_ATTACHMENT[0],
        substeps: int = 1,
        iterations: int = ITERATIONS,
        dat: dict | None = None,
        cells: int = 2,
        **config,
    ):
        """``gripper``: the gripper's fingers pressing the cube (``GRIPPER_WARMUP`` untaped steps), its lift
        starting; ``dat``: the cube's box at rest (``DAT_SCENE``), DAT on with the solver's own pipeline."""
        # The oracle holds each step's records as detected (its contacts): so does the adjoint here
        # (tests/test_contact_records.py checks the detected records against a re-detecting oracle).
        config.setdefault("adjoint_contact_records", "held")
        push, settle = PUSH, 0
        if gripper:
            builder = scenes.gripper(cells=GRIPPER_CELLS).builder
            contacts, joint = True, "gripper"
        else:
            builder = (
                _cube_on_box() if contacts else _attached_pad(cells, joint=joint, density=density, stiffness=stiffness)
            )
        if dat is not None:
            builder.body_qd[0] = dat["twist"]
            push, steps, settle = dat["push"], dat["steps"], dat["settle"]
        self.steps = steps
        model = self.model = builder.finalize(device="cpu", requires_grad=True)
        control = None
        if joint:
            control = model.control()
            target = GRIPPER_TARGETS if gripper else [DRIVES[joint][2]]
            control.joint_target_q = wp.array(target, dtype=float, device="cpu", requires_grad=True)
        pipeline = None
        if contacts:
            ke, mu = (scenes.GRIP_CONTACT_KE, scenes.GRIP_MU) if gripper else (CONTACT_KE, CONTACT_MU)
            model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = ke, 0.0, mu
            pipeline = newton.CollisionPipeline(model)
            detected = pipeline.contacts()
        if dat is not None:  # Divide and Truncate needs the solver's own pipeline (its planes at its poses)
            owned = newton.CollisionPipeline(model, soft_contact_gap=dat["gap"])
            config = {**config, "rigid_soft_dat": True, "collision_pipeline": owned}
            pipeline = None
        self.solver = newton_vbd.SolverVBD(model, iterations=GRIPPER_ITERATIONS if gripper else iterations, **config)
        states = [model.state(requires_grad=True) for _ in range(steps + 1)]
        if gripper:
            warm, solver = [model.state(), model.state()], newton_vbd.SolverVBD(model, iterations=ITERATIONS)
            for _ in range(GRIPPER_WARMUP):  # the start state only: its own sweeps need not converge
                pipeline.collide(warm[0], detected)
                solver.step(warm[0], warm[1], control, detected, dt)
                warm.reverse()
            for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
                getattr(states[0], name).assign(getattr(warm[0], name))
        for _ in range(settle):  # untaped steps first: the taped ones start from where they end
            states[0].body_f.assign(np.array([[0.0, 0.0, push, 0.0, 0.0, 0.0]]))
            self.solver.step(states[0], states[1], None, None, dt)
            for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
                wp.copy(getattr(states[0], name), getattr(states[1], name))
        n, nb = model.particle_count, model.body_count
        rng = np.random.default_rng(31)
        self.w = [rng.normal(size=(n, 3)), 0.1 * rng.normal(size=(n, 3))]
        self.w += [rng.normal(size=(nb, 7)), 0.1 * rng.normal(size=(nb, 6))]
        dtypes = (wp.vec3, wp.vec3, wp.transform, wp.spatial_vector)
        weights = [wp.array(w, dtype=t, device="cpu") for w, t in zip(self.w, dtypes, strict=True)]
        loss = wp.zeros(1, dtype=float, device="cpu", requires_grad=True)
        tape = wp.Tape()
        self.trajectory, held, self.cuts = [], [], []
        for k in range(steps):
            if contacts and not gripper:
                states[k].body_f.assign(np.array([[0.0, 0.0, push, 0.0, 0.0, 0.0]]))
            if pipeline is not None:
                pipeline.collide(states[k], detected)
            with tape:
                self.solver.step(states[k], states[k + 1], control, detected if pipeline else None, dt)
            if contacts:
                held.append(BodyContacts.from_solver(self.solver, states[k].body_q.numpy().astype(np.float64)))
            if self.solver.dat is not None:  # what DAT cut in the step, every pass
                self.cuts.append(int(self.solver.dat.step_truncated.numpy()[0]))
            s = states[k + 1]
            self.trajectory.append([a.numpy().astype(np.float64) for a in (s.particle_q, s.body_q)])
        # The oracle takes each of the forward's steps as ``substeps`` steps of dt / substeps (its kept level).
        self.substeps = substeps
        self.reference = CoupledRollout(
            self.solver,
            states[0],
            dt / substeps,
            steps * substeps,
            contacts=held if contacts else None,
            control=control,
        )
        if substeps == 1:
            self.reference.start_from(self.trajectory)  # Newton from the forward's steps: the same roots, sooner
        self.tape, self.loss_array, self.states = tape, loss, states
        with tape:
            s = states[-1]
            wp.launch(_loss, dim=n, inputs=[s.particle_q, s.particle_qd, s.body_q, s.body_qd, *weights], outputs=[loss])
        tape.backward(loss)
        self.gradients = {
            name: getattr(states[0], name).grad.numpy().astype(np.float64)
            for name in ("particle_q", "particle_qd", "body_q", "body_qd")
        }
        families = ("stiffness", "damping", "body_point")
        for name in [f"attachment_particle_body_{f}" for f in families] + ["tet_materials"]:
            if not contacts:
                self.gradients[name] = getattr(model, name).grad.numpy().astype(np.float64)
        for name in ("shape_material_ke", "shape_material_mu"):  # the box's, against the cube
            if contacts:
                self.gradients[name] = getattr(model, name).grad.numpy().astype(np.float64)
        if joint:
            self.control = control
            self.gradients["joint_target_q"] = control.joint_target_q.grad.numpy().astype(np.float64)
            self.gradients["joint_target_ke"] = model.joint_target_ke.grad.numpy().astype(np.float64)

    def loss(self, final) -> float:
        x, v, X, V = final
        return float(sum(np.sum(w * a) for w, a in zip(self.w, (x, v, X, V), strict=True)))


# Adaptive substeps beside the bodies: at SUBSTEP_ITERATIONS sweeps no step of the hard-held pad on the
# hinge reaches SUBSTEP_TOLERANCE and each is redone as 2 substeps of h/2, which do (measured: 6
# substeps, 0 unconverged); the tape holds the kept substeps, the oracle 6 steps of h/2. A
# tolerance-driven substep stops at the tolerance, not after ITERATIONS sweeps: its x* is that much less
# exact (within 1.1e-6 m of the reference's, measured), which is the scene's gradient error (≤ 1.1e-5).
SUBSTEP_ITERATIONS, SUBSTEP_TOLERANCE = 20, 1.0e-6
SUBSTEP_FORWARD_ATOL = 2.0e-6  # [m] that forward against the reference


# Divide and Truncate beside a dynamic body: the cube at rest on its box, pushed up by the weight of
# both (held still, its 9 contacts pressed), DAT's planes from the solver's own pipeline (its 9 records
# at a 1 cm gap). One settling step, then 2 taped ones in which no pass of DAT cuts (measured: the first
# step's initial guess is cut, and from the fourth on the resting contact is): differentiated, as the
# step without DAT it then is.
DAT_SCENE = {"gap": 0.01, "push": 3.0 * 9.81, "twist": (0.0,) * 6, "settle": 1, "steps": 2}


@functools.cache
def _coupled(scene: str = "attached") -> Coupled:
    if scene == "gripper":
        return Coupled(gripper=True, steps=GRIPPER_STEPS)
    if scene == "dat":
        return Coupled(contacts=True, dat=DAT_SCENE)
    if scene == "large":
        return Coupled(cells=LARGE_CELLS, steps=LARGE_STEPS)
    hard = scene.startswith("hard")  # the pad's bottom layer held hard: a soft tool held by an arm
    joint = scene.removeprefix("hard_").removesuffix("_substeps")
    joint = joint if joint in DRIVES else None
    stiffness = float("inf") if hard else scenes.PAD_ATTACHMENT[0]
    if scene.endswith("_substeps"):
        return Coupled(
            joint=joint,
            stiffness=stiffness,
            substeps=2,
            iterations=SUBSTEP_ITERATIONS,
            tolerance=SUBSTEP_TOLERANCE,
            max_substeps=2,
        )
    return Coupled(contacts=scene == "contacts", joint=joint, stiffness=stiffness)


SCENES = ("attached", "contacts", "slider", "hinge", "hard", "hard_hinge_substeps", "dat", "gripper")


@pytest.mark.parametrize("scene", SCENES[:-1])  # the gripper's step meets it at 1.2e-8 m (measured; its FD case)
def test_forward_meets_the_coupled_reference(scene):
    """The design's premise: the solver's converged coupled step is the root of the stacked particle and
    body rows (action and reaction of the attachments' and contacts' potentials), to float32 round-off."""
    sim = _coupled(scene)
    reference = sim.reference.run()[sim.substeps - 1 :: sim.substeps]  # the steps' ends
    atol = SUBSTEP_FORWARD_ATOL if sim.substeps > 1 else FORWARD_ATOL
    for k, ((x, X), (x_ref, _, X_ref, _)) in enumerate(zip(sim.trajectory, reference, strict=True)):
        dx, dX = np.abs(x - x_ref).max(), np.abs(X - X_ref).max()
        print(f"step {k}: |x − x_ref| {dx:.1e} m, |X − X_ref| {dX:.1e}")
        assert dx < atol and dX < atol
    if scene == "dat":
        assert sim.cuts == [0] * sim.steps and sim.solver.adjoint.stats["truncated"] == 0
    if sim.substeps > 1:  # every step split, each substep on the tape
        stats = sim.solver.solve_stats()
        assert stats["total_substeps"] == STEPS * sim.substeps and stats["unconverged_steps"] == 0
        assert sim.solver.adjoint.stats["steps"] == STEPS * sim.substeps


FAMILIES = tuple(FD_STEP)
# The cube's particle_q is left to the pad (each of the cube's FD rollouts costs ~1.3 s: its contacting
# particles' Newton columns are differences); its body_q reaches the loss through the contact points.
CASES = [("attached", f) for f in FAMILIES[:6]] + [("contacts", f) for f in ("particle_qd", "body_q", "body_qd")]
# The box's contact materials (the cube slides on it: μ through sliding friction, |v_t| ≫ ε_v).
CASES += [("contacts", "shape_material_mu")]  # ke (measured once: 3.8e-5) takes the same path
# The jointed pads (all four families measured once on both, within 1.5e-4; the suite keeps five): the
# slider (a gripper's finger: its gradients do not read λ*) and the hinge (whose do, through the pad
# its multipliers carry: leaving G out of their fit moves these ~1 %, 1000× the FD agreement).
CASES += [("slider", f) for f in ("particle_qd", "joint_target_ke")]
CASES += [("hinge", f) for f in ("particle_qd", "body_qd", "joint_target_q")]
CASES += [("gripper", "joint_target_q")]  # the grasp example's parameters (lift and finger targets)
# The hard pads: their 9 held particles ride the box (x_p = X p_local), their forces −R_p its wrench;
# free (leaving out the lever's turn [f]×[r]× moves body_q 5 %, r's share of the body point's adjoint
# body_point 4 %) and on the hinge, substepped (the held wrenches among the multipliers' forces; body_q
# measured once, 8.5e-6; unsplit at 200 sweeps, "hard_hinge", measured once: joint_target_q 2.6e-6,
# particle_qd, body_qd, joint_target_ke, body points ≤ 6e-5). Halving-checked when written: every FD
# within 5e-5 of its half step's.
HARD = ("particle_q", "particle_qd", "body_q", "body_qd", "attachment_particle_body_body_point", "tet_materials")
CASES += [("hard", f) for f in HARD]
CASES += [("hard_hinge_substeps", f) for f in ("particle_q", "joint_target_q")]
CASES += [("dat", "body_qd")]  # (its particle_qd measured once at a 0.1 m gap, 27 records: 2.3e-4)


@pytest.mark.parametrize(("scene", "family"), CASES)
def test_gradient_matches_float64_finite_differences(scene, family):
    sim = _coupled(scene)
    g = sim.gradients[family]
    direction = np.random.default_rng(FAMILIES.index(family)).normal(size=g.shape)
    if family == "body_q":  # the position only: a quaternion's 4 components are not independent
        direction[:, 3:] = 0.0
    if family == "tet_materials":  # relative: μ, λ and k_d differ by 6 orders
        direction *= np.abs(sim.reference.parameters[family])
    fd = sim.reference.directional(
        sim.loss, family, direction, GRIPPER_FD_STEP if scene == "gripper" else FD_STEP[family]
    )
    ad = float(np.sum(g * direction))
    error = abs(ad - fd) / abs(fd)
    print(f"{family}: adjoint {ad:.6e}, FD {fd:.6e}, relative error {error:.1e}")
    assert error < GRADIENT_RTOL


def test_dat_that_cut_beside_a_dynamic_body_raises_though_its_last_iteration_did_not():
    """The DAT scene's first step, untaped before: DAT cuts its initial guess and no pass of its last
    iteration, yet the sweeps left do not make it the step without DAT; beside dynamic bodies any cut
    of the step refuses its backward, naming DAT."""
    model = _cube_on_box().finalize(device="cpu", requires_grad=True)
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = CONTACT_KE, 0.0, CONTACT_MU
    pipeline = newton.CollisionPipeline(model, soft_contact_gap=DAT_SCENE["gap"])
    solver = newton_vbd.SolverVBD(model, iterations=ITERATIONS, rigid_soft_dat=True, collision_pipeline=pipeline)
    s0, s1 = model.state(requires_grad=True), model.state(requires_grad=True)
    s0.body_qd.zero_()
    s0.body_f.assign(np.array([[0.0, 0.0, DAT_SCENE["push"], 0.0, 0.0, 0.0]]))
    loss = wp.zeros(1, dtype=float, device="cpu", requires_grad=True)
    tape = wp.Tape()
    with tape:
        solver.step(s0, s1, None, None, DT)
        wp.launch(
            _loss,
            dim=model.particle_count,
            inputs=[
                s1.particle_q,
                s1.particle_qd,
                s1.body_q,
                s1.body_qd,
                *[
                    wp.zeros_like(a, requires_grad=False)
                    for a in (s1.particle_q, s1.particle_qd, s1.body_q, s1.body_qd)
                ],
            ],
            outputs=[loss],
        )
    assert int(solver.dat.truncated.numpy()[0]) == 0 and int(solver.dat.step_truncated.numpy()[0]) > 0
    with pytest.raises(NotImplementedError, match=r"Divide and Truncate \(VBDConfig.rigid_soft_dat\) was active"):
        tape.backward(loss)


def test_a_fixed_particle_hard_attached_to_a_dynamic_body_names_what_is_unsupported():
    """A hard attachment of a fixed particle pins the body (no particle rides it): named, not differentiated."""
    builder = _attached_pad(stiffness=float("inf"))
    builder.particle_flags[0] = builder.particle_flags[0] & ~int(newton.ParticleFlags.ACTIVE)
    model = builder.finalize(device="cpu", requires_grad=True)
    solver = newton_vbd.SolverVBD(model, iterations=2)
    s0, s1 = model.state(requires_grad=True), model.state(requires_grad=True)
    with pytest.raises(NotImplementedError, match="a fixed particle hard-attached to a dynamic body"):
        with wp.Tape():
            solver.step(s0, s1, None, None, DT)


# The Schur solve (newton_vbd.adjoint.schur) against the dense one on the scenes above: the same Mᵀ μ = b, its
# particle solves to adjoint_tolerance 1e-6 in float32 and one pass of refinement. Measured: ≤ 1.2e-5 of the family's
# largest entry (the hard pad's body points; the others ≤ 6e-6); μ itself agrees to 8e-7, and at tolerance 1e-9 the
# body points still differ by 1.0e-5 (a held particle's contraction sums its elements' terms, larger than their
# total, in float32).
SCHUR_RTOL = 3.0e-5
SCHUR_SCENES = ("attached", "contacts", "hard", "hinge", "gripper")
# Past the dense solve's 600 unknowns (VBDConfig.adjoint_coupled_solve "auto" switches to the Schur solve there): the
# 9×9×1-cell pad, 200 particles (100 attached) on its free box, 606 unknowns, 2 steps (its FD: 1.3 s).
LARGE_CELLS, LARGE_STEPS = 9, 2


def _families(sim) -> dict[str, np.ndarray]:
    """The gradients the loss put in every array of ``sim.gradients``'s families (after a backward)."""
    arrays = {name: getattr(sim.states[0], name) for name in ("particle_q", "particle_qd", "body_q", "body_qd")}
    arrays.update({name: getattr(sim.model, name) for name in sim.gradients if name not in arrays})
    if "joint_target_q" in sim.gradients:
        arrays["joint_target_q"] = sim.control.joint_target_q
    return {name: a.grad.numpy().astype(np.float64).copy() for name, a in arrays.items()}


@pytest.mark.parametrize("scene", SCHUR_SCENES)
def test_schur_solve_matches_the_dense_solve(scene):
    """The Schur complement onto the body unknowns (one particle Krylov solve per coupled body row: the soft
    attachments' and the contacts' rows of C, the held particles' folds, the joints' rows as the rigid Jacobian's)
    gives the dense solve's gradients, every family; leaving its correction Bcᵀ A⁻ᵀ Cᵀ out moves some by ≥ 10 %."""
    sim = _coupled(scene)
    adjoint = sim.solver.adjoint
    assert adjoint.solve == "dense"  # (auto: ≤ 600 unknowns)
    try:
        adjoint.use("schur")
        sim.tape.zero()
        sim.tape.backward(sim.loss_array)
        schur = _families(sim)
        stats = adjoint.stats
        assert stats["solves"] > 0 and stats["unconverged"] == 0 and stats["diverged"] == 0
        if scene == "hard":
            adjoint.drop("complement")
            sim.tape.zero()
            sim.tape.backward(sim.loss_array)
            dropped = _families(sim)
            adjoint.drop("complement", dropped=False)
    finally:
        adjoint.use("dense")
    for name, dense in sim.gradients.items():
        error = np.abs(schur[name] - dense).max() / np.abs(dense).max() if np.any(dense) else np.abs(schur[name]).max()
        print(f"{name}: Schur against dense {error:.1e} of its largest entry")
        assert error < SCHUR_RTOL, name
    if scene == "hard":
        change = max(np.linalg.norm(dropped[k] - d) / np.linalg.norm(d) for k, d in sim.gradients.items() if np.any(d))
        print(f"without the complement's correction: {change:.2f}")
        assert change >= DROP_MIN_CHANGE


def test_past_600_unknowns_the_schur_solve_matches_float64_finite_differences():
    """A pad of 200 particles on its box (606 unknowns): the backward solves by the Schur complement
    (VBDConfig.adjoint_coupled_solve "auto"), and its gradient meets the reference's float64 FD."""
    sim = _coupled("large")
    assert sim.solver.adjoint.n > 600 and sim.solver.adjoint.solve == "schur"
    g = sim.gradients["body_qd"]
    direction = np.random.default_rng(FAMILIES.index("body_qd")).normal(size=g.shape)
    fd = sim.reference.directional(sim.loss, "body_qd", direction, FD_STEP["body_qd"])
    ad = float(np.sum(g * direction))
    print(f"body_qd: adjoint {ad:.6e}, FD {fd:.6e}, relative error {abs(ad - fd) / abs(fd):.1e}")
    assert abs(ad - fd) < GRADIENT_RTOL * abs(fd)
    solver = newton_vbd.SolverVBD(sim.model, iterations=1, adjoint_coupled_solve="dense")
    s0, s1 = sim.model.state(requires_grad=True), sim.model.state(requires_grad=True)
    with pytest.raises(NotImplementedError, match=r"606 coupled unknowns > 600.*adjoint_coupled_solve='dense'"):
        with wp.Tape():
            solver.step(s0, s1, None, None, DT)


DROP_DT, DROP_DENSITY = 0.1, 2000.0  # [s], [kg/m³]: the hinge's load (a 1 kg pad on the 0.5 kg box) against its inertia
DROP_MIN_CHANGE = 0.1


DROP_TERMS = {"soft": ("coupling", "multipliers"), "hard": ("coupling", "turn", "lever")}


@pytest.mark.parametrize("held", tuple(DROP_TERMS))
def test_each_coupled_joint_term_matters(held):
    """Leaving the coupling wrenches G out of the multipliers' fit (λ* then carries the box, not the pad
    it holds), or λ* altogether, moves some gradient family by ≥ 10 % (the hinge at 10 Hz steps with a
    heavy pad: the multipliers' curvature λ·r, the pendulum's gravity stiffness, is comparable to the
    inertia over a step; at 60 Hz it moves the gradients ~1 %, which the FD cases resolve to 1e-5). With
    the pad held hard, so do a held particle's lever turning with the box ("turn") and the lever's share
    of the body point's adjoint ("lever"; 37 % and 30 % measured)."""
    stiffness = float("inf") if held == "hard" else scenes.PAD_ATTACHMENT[0]
    sim = Coupled(joint="hinge", dt=DROP_DT, density=DROP_DENSITY, stiffness=stiffness)
    adjoint = sim.solver.adjoint
    assert adjoint.stats["steps"] == STEPS and adjoint.stats["diverged"] == 0

    def families():
        s0 = sim.states[0]
        arrays = {
            "particle_q": s0.particle_q,
            "particle_qd": s0.particle_qd,
            "body_qd": s0.body_qd,
            "joint_target_q": sim.control.joint_target_q,
            "joint_target_ke": sim.model.joint_target_ke,
            "attachment_particle_body_body_point": sim.model.attachment_particle_body_body_point,
        }
        return {name: a.grad.numpy().astype(np.float64).ravel().copy() for name, a in arrays.items()}

    full = families()
    for term in DROP_TERMS[held]:
        sim.tape.zero()
        adjoint.drop(term)
        sim.tape.backward(sim.loss_array)
        adjoint.drop(term, dropped=False)
        dropped = families()
        change = {name: np.linalg.norm(dropped[name] - full[name]) / np.linalg.norm(full[name]) for name in full}
        name = max(change, key=change.get)
        print(f"without {term}: {name} moves {change[name]:.2f}")
        assert change[name] >= DROP_MIN_CHANGE, f"dropping {term} moved no family by 10 %: {change}"
