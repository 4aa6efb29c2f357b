"""The 6-DoF rigid-body variant of VBD (paper Sec. 6.2): one 6×6 Newton step per body.

Every dynamic body is a block with the unknowns (c, q): center of mass and orientation
(conventions in :mod:`newton_vbd.rigid.math`). Its local objective, with all other bodies
fixed, is the variational implicit-Euler rigid-body energy plus the potentials it takes part in:

    G_b(c, q) = m/(2h²) ‖c − c̃‖² + 1/(2h²) φᵀ Ĩ φ + Σ contacts + Σ joints + particle coupling,
    φ = log(q q̃⁻¹),  Ĩ = R̃ I_body R̃ᵀ,

with the inertial target c̃ = cᵗ + h vᵗ + h² (g + f/m) and q̃ the free rotation over the step
conserving the world angular momentum Lᵗ = Iᵗ ωᵗ (gyroscopic motion: ω̃ solves
I(exp(hω̃) qᵗ) ω̃ = Lᵗ by fixed-point iteration), turned further by the external torque
(h² Ĩ⁻¹ τ). The torque of the rotational term is −Ĩφ/h² (first order in |φ|), its
Hessian Ĩ/h². Each iteration sweeps the body colors; a body takes one Newton step
``[[A, B], [Bᵀ, C]] (Δc, δθ) = (f, τ)`` (SPD: the inertia blocks are SPD and every potential
adds a Gauss–Newton PSD block) and updates ``c += Δc``, ``q ← normalize(exp(δθ) q)``, so q
stays a unit quaternion. Velocities are v = (c − cᵗ)/h and ω = log(q qᵗ⁻¹)/h: with no torque
the next step's I ω equals Lᵗ, so a free body keeps its angular momentum.

Per-body kernels and validation: :mod:`newton_vbd.rigid.bodies`. Contacts:
:mod:`newton_vbd.rigid.contacts`. Joints: :mod:`newton_vbd.rigid.joints`. Coloring:
:mod:`newton_vbd.rigid.coloring`. Settings: :class:`newton_vbd.config.RigidConfig`.

How ``SolverVBD.step`` calls it (``self.rigid = RigidSystem(model, config.rigid,
config.initialization)`` when ``model.body_count > 0``; bodies and joints are validated here)::

    rigid.initialize(state_in, state_out, contacts, dt, control)  # targets, guesses (kinematic bodies:
                                            # their end pose), contacts, joint stiffness, drive targets
                                            # (control.joint_target_q/qd; None: the model's), colors
    coupling.begin_step(...)                              # attachments: anchors, penalties (newton_vbd.coupling)
    particles.initialize(...)                             # newton_vbd.particles
    for n in range(iterations):
        coupling.follow_bodies(...)                       # newton_vbd.coupling (particle–body contacts, attachments)
        particles.iterate(n, ...)                         # particle colors, bodies held at state_out.body_q
        coupling.push_to_bodies(...)                      # rigid.clear_coupling + body_add_point_force each
        rigid.iterate(state_in, state_out, contacts, dt)  # one sweep over the body colors (no Chebyshev)
        coupling.update_multipliers(...)                  # hard particle–body attachments
    particles.finalize(...)
    rigid.finalize(state_in, state_out, dt)               # body velocities

Every phase only launches kernels into buffers sized at construction (contacts: by
``rigid_contact_max``, see :class:`RigidSystem`), so a step can be captured in a graph.

Soft–rigid coupling (the accumulator :attr:`RigidSystem.coupling` that the body solve reads, and
what fills it): :mod:`newton_vbd.coupling`.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp
from newton import Contacts, Control, Model, State

from .._newton_private import estimated_rigid_contact_max
from ..config import INITIALIZATIONS, RigidConfig, VBDConfig
from ..coupling import body_coupling, clear_body_coupling
from .bodies import (
    _INIT_MODE,
    HOLD_PENDING,
    BodyModel,
    absorb_pose_updates,
    begin_accumulation,
    finalize_bodies,
    predict_bodies,
    reset_history_kernel,
    solve_color,
    solve_serial,
    validate_bodies,
)
from .coloring import BodyColoring
from .contacts import RigidContactData, contact_wrenches, fill_body_contacts, prepare_contacts
from .joint_axes import (
    LIMIT_SUPPORT_SCALE,
    axis_step_start,
    joint_force_inputs,
    joint_force_wrenches,
    reset_axis_winding,
)
from .joint_model import JointSet, dof_rows
from .joints import (
    JOINT_ROD,
    joint_stiffness,
    reset_joint_history,
    update_joint_duals,
    update_rod_friction,
)
from .mimic import MimicSet, mimic_stiffness, reset_mimic_winding, update_mimic_multipliers


class RigidSystem:
    """The rigid-body half of a VBD step: bodies, their contacts and joints (module docstring).

    Args:
        model: a finalized :class:`newton.Model` (its particles are ignored here).
        config: the :class:`RigidConfig`; ``None`` uses the defaults.
        initialization: the initial guess, one of ``newton_vbd.config.INITIALIZATIONS``.
        friction_epsilon: ε_v [m/s] of the smoothed contact friction (``VBDConfig.friction_epsilon``).
        rigid_contact_max: contact capacity; ``None`` takes ``model.rigid_contact_max``, which a
            :class:`newton.CollisionPipeline` built on the model before this publishes, or else the
            capacity such a pipeline will choose by default. Contacts with a larger
            ``rigid_contact_max`` grow the buffers at the first :meth:`initialize` (host work,
            refused inside a graph capture).

    Raises:
        ValueError: a dynamic body without mass or a valid inertia, an unsupported joint type
            (see :mod:`newton_vbd.rigid.joints`), or an unknown initialization.
    """

    def __init__(
        self,
        model: Model,
        config: RigidConfig | None = None,
        initialization: str = "adaptive",
        rigid_contact_max: int | None = None,
        friction_epsilon: float = VBDConfig.friction_epsilon,
    ):
        if initialization not in _INIT_MODE:
            raise ValueError(f"initialization must be one of {INITIALIZATIONS}, got {initialization!r}")
        self.model = model
        self.config = config if config is not None else RigidConfig()
        if not (math.isfinite(friction_epsilon) and friction_epsilon > 0.0):
            raise ValueError(f"friction_epsilon must be finite and > 0, got {friction_epsilon!r}")
        self.friction_epsilon = float(friction_epsilon)
        self.device = model.device
        self._init_mode = _INIT_MODE[initialization]
        solved = validate_bodies(model)
        self.body_count = n = model.body_count
        self.solved_count = int(solved.sum())
        self.joints = self._joint_set(solved)
        self.mimics = self._mimics(model, solved)

        device = self.device
        self.bodies = BodyModel()
        self.bodies.mass = model.body_mass
        self.bodies.inertia = model.body_inertia
        self.bodies.inv_inertia = model.body_inv_inertia
        self.bodies.com = model.body_com
        self.bodies.world = model.body_world
        self.bodies.solved = wp.array(solved, dtype=wp.int32, device=device)
        self.bodies.accumulate = int(self._accumulates(model))
        self.bodies.guess = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.transform, device=device)
        self.bodies.offset = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.spatial_vector, device=device)
        self.bodies.remainder = wp.zeros(n if self.bodies.accumulate else 0, dtype=wp.spatial_vector, device=device)

        self.target_com = wp.zeros(n, dtype=wp.vec3, device=device)
        self.target_rot = wp.zeros(n, dtype=wp.quat, device=device)
        self._v_history = wp.zeros(n, dtype=wp.vec3, device=device)
        self._history_valid = wp.zeros(n, dtype=wp.int32, device=device)
        self._body_q_end = wp.zeros(n, dtype=wp.transform, device=device)  # state_out.body_q of the last step
        self._pass_history = None  # (body_q_end, history_valid) of a coupler's first pass (absorb_pose_updates)
        self._body_qd_end = wp.zeros(n, dtype=wp.spatial_vector, device=device)  # its body_qd
        self._solved_host = solved
        # bodies.HOLD_PENDING where a body stopped being solved at the last refresh_bodies()
        self._turned_kinematic = wp.zeros(n, dtype=wp.int32, device=device)
        self.body_q_start = wp.zeros(n, dtype=wp.transform, device=device)
        # state.body_f plus the wrenches of Control.joint_f (joint_axes.joint_force_wrenches)
        self._body_f = wp.zeros(n if model.joint_dof_count else 0, dtype=wp.spatial_vector, device=device)
        self.coupling = body_coupling(n, device)
        # Dahl rod friction at the last step end, by model joint (Newton's SolverVBD names): the
        # stress σ [N·m] and the strain φ [rad] (bend x, bend y, twist z); zero elsewhere.
        self.joint_sigma_prev = wp.zeros(model.joint_count, dtype=wp.vec3, device=device)
        self.joint_kappa_prev = wp.zeros(model.joint_count, dtype=wp.vec3, device=device)
        # Colors tried per sweep: a proper greedy coloring never needs more than the solved bodies.
        self._color_launches = min(self.config.max_colors, self.solved_count)

        self.contact_capacity = -1
        if rigid_contact_max is None:
            rigid_contact_max = model.rigid_contact_max
        if rigid_contact_max is None:  # no pipeline yet: size for the one Newton will build by default
            rigid_contact_max = estimated_rigid_contact_max(model)
        self._allocate_contacts(rigid_contact_max)

    def _joint_set(self, solved: np.ndarray) -> JointSet:
        cfg = self.config
        return JointSet.from_model(
            self.model,
            solved,
            dual=cfg.joint_augmented_lagrangian,
            stabilization=cfg.joint_stabilization,
            damping=(cfg.joint_linear_damping, cfg.joint_angular_damping),
        )

    def _mimics(self, model: Model, solved: np.ndarray) -> MimicSet:
        cfg = self.config
        return MimicSet.from_model(
            model, solved, dof_rows(model), cfg.joint_linear_stiffness, cfg.joint_angular_stiffness
        )

    def _accumulates(self, model: Model) -> bool:
        """Whether sweeps sum their steps (BodyModel.accumulate): in scenes with a kept ROD joint only.
        Rods are where damping far above a link's inertia makes a sweep's rotation step round away;
        the other scenes keep the sweep-by-sweep update, bit for bit (tests/test_golden.py)."""
        return bool(self.joints.count) and bool(np.any(self.joints.data.kind.numpy() == JOINT_ROD))

    def _allocate_contacts(self, capacity: int) -> None:
        n, device = self.body_count, self.device
        data = RigidContactData()
        data.body = wp.full(capacity, wp.vec2i(-1, -1), dtype=wp.vec2i, device=device)
        for name in ("point0", "point1", "anchor0", "anchor1", "normal", "anchor0_start", "anchor1_start"):
            setattr(data, name, wp.zeros(capacity, dtype=wp.vec3, device=device))
        data.margin = wp.zeros(capacity, dtype=float, device=device)
        data.penetration_start = wp.zeros(capacity, dtype=float, device=device)
        data.material = wp.zeros(capacity, dtype=wp.vec3, device=device)
        data.body_offsets = wp.zeros(n, dtype=wp.int32, device=device)
        data.body_counts = wp.zeros(n, dtype=wp.int32, device=device)
        data.body_entries = wp.zeros(2 * capacity, dtype=wp.int32, device=device)
        self.contacts = data
        self._cursor = wp.zeros(n, dtype=wp.int32, device=device)
        self.coloring = BodyColoring(
            self.bodies.solved,
            np.concatenate([self.joints.edges, self.mimics.edges]),
            capacity,
            self.config.max_colors,
            self.config.coloring_rounds,
        )
        self.contact_capacity = capacity

    # ---------------------------------------------------------------- phases

    def refresh_bodies(self) -> None:
        """Re-read which bodies are solved after the model's body flags or masses changed (e.g. a body
        switched between kinematic and dynamic): host work, outside a captured step."""
        solved = validate_bodies(self.model)
        turned = (self._solved_host != 0) & (solved == 0)
        if turned.any():  # it holds its pose unless a velocity is prescribed (bodies.predict_bodies)
            flags = self._turned_kinematic.numpy()
            flags[turned] = HOLD_PENDING
            self._turned_kinematic.assign(flags)
        self._solved_host = solved
        self.solved_count = int(solved.sum())
        self.bodies.solved.assign(solved)
        self._history_valid.zero_()
        self._color_launches = min(self.config.max_colors, self.solved_count)
        self.refresh_joints()

    def refresh_joints(self) -> None:
        """Re-read the model's joints (frames, axes, gains, materials) after they changed: host work,
        outside a captured step; their multipliers start again from zero. ``joint_enabled`` needs no
        call: it is read every step."""
        self.joints = self._joint_set(self._solved_host)
        self.mimics = self._mimics(self.model, self._solved_host)
        self._allocate_contacts(self.contact_capacity)  # the coloring follows the new joint edges

    def initialize(
        self, state_in: State, state_out: State, contacts: Contacts | None, dt: float, control: Control | None = None
    ) -> None:
        """Inertial targets and initial guesses into ``state_out.body_q``, the step-start poses
        :attr:`body_q_start`, this step's contacts, joint stiffnesses and drive targets
        (``control.joint_target_q/qd``; ``None``: the model's), coloring.

        The terms that see the motion over the step (contact damping and friction, the joints'
        dampers and the multipliers' C₀) measure it from :attr:`body_q_start`: ``state_in.body_q``,
        except for a body that is not solved (kinematic or massless) and has a last step: it starts
        where that step ended. A pose assigned to such a body between steps (driving it by writing
        its ``body_q``, as Newton's examples drive rod ends and pulleys) is then its motion over this
        step; measured from ``state_in`` it would be a jump before the step, which no damper or
        friction resists. Otherwise the two are the same poses."""
        if self.body_count == 0:
            return
        if contacts is not None and contacts.rigid_contact_max > self.contact_capacity:
            if wp.get_device(self.device).is_capturing:
                raise RuntimeError(
                    f"newton_vbd.SolverVBD holds {self.contact_capacity} rigid contacts but the Contacts hold "
                    f"rigid_contact_max={contacts.rigid_contact_max}: it would allocate inside this graph capture. "
                    "Build the CollisionPipeline before the solver, or run one step before capturing"
                )
            self._allocate_contacts(contacts.rigid_contact_max)  # host allocation: first step only
        model = self.model
        wp.launch(
            predict_bodies,
            dim=self.body_count,
            inputs=[
                self.bodies,
                model.gravity,
                state_in.body_q,
                state_in.body_qd,
                self._external_wrenches(state_in, control),
                self._history_valid,
                self._body_q_end,
                self._body_qd_end,
                dt,
                self._init_mode,
            ],
            outputs=[
                self._turned_kinematic,
                self.target_com,
                self.target_rot,
                state_out.body_q,
                self._v_history,
                self.body_q_start,
            ],
            device=self.device,
        )
        if self.bodies.accumulate:
            wp.launch(
                begin_accumulation, dim=self.body_count, inputs=[self.bodies, state_out.body_q], device=self.device
            )
        self._prepare_contacts(self.body_q_start, contacts)
        self._prepare_joints(self.body_q_start, control, dt)
        self.coloring.color_bodies()
        wp.launch(
            clear_body_coupling,
            dim=self.body_count,
            inputs=[state_out.body_q],
            outputs=[self.coupling],
            device=self.device,
        )

    def _external_wrenches(self, state_in: State, control: Control | None) -> wp.array:
        """``state_in.body_f``, plus the body wrenches of ``control.joint_f`` where the model has joint
        DOFs (into a scratch copy: the user's state is not changed)."""
        joint_f = getattr(control, "joint_f", None)
        if joint_f is None or self._body_f.shape[0] == 0:
            return state_in.body_f
        model = self.model
        wp.copy(self._body_f, state_in.body_f)
        wp.launch(
            joint_force_wrenches,
            dim=model.joint_count,
            inputs=joint_force_inputs(model, state_in.body_q, joint_f),
            outputs=[self._body_f],
            device=self.device,
        )
        return self._body_f

    def _prepare_joints(self, body_q_start: wp.array, control: Control | None, dt: float) -> None:
        """This step's joint stiffnesses (and warm-started multipliers), the axes' start coordinates and
        targets, from the step-start poses ``body_q_start``."""
        joints, model, cfg = self.joints, self.model, self.config
        if joints.count:
            wp.launch(
                joint_stiffness,
                dim=joints.count,
                inputs=[
                    joints.data,
                    model.body_mass,
                    model.body_inv_inertia,
                    model.body_com,
                    self.bodies.solved,
                    cfg.joint_linear_stiffness,
                    cfg.joint_angular_stiffness,
                    cfg.joint_stiffness_cap,
                    cfg.joint_multiplier_warm_start,
                    cfg.joint_penalty_decay,
                    body_q_start,
                    dt,
                ],
                device=self.device,
            )
        if self.mimics.count:
            wp.launch(
                mimic_stiffness,
                dim=self.mimics.count,
                inputs=[
                    self.mimics.data,
                    model.body_mass,
                    model.body_inv_inertia,
                    model.body_com,
                    self.bodies.solved,
                    cfg.joint_stiffness_cap,
                    body_q_start,
                    dt,
                ],
                device=self.device,
            )
        if joints.axis_count:
            target_q = getattr(control, "joint_target_q", None)
            target_qd = getattr(control, "joint_target_qd", None)
            data = joints.data
            wp.launch(
                axis_step_start,
                dim=joints.axis_count,
                inputs=[
                    joints.axis_joint,
                    data.parent,
                    data.child,
                    data.X_p,
                    data.X_c,
                    data.axis_dir,
                    data.axis_perp,
                    data.axis_angular,
                    data.axis_euler,
                    data.axis_q_index,
                    data.axis_qd_index,
                    data.axis_limit,
                    model.body_mass,
                    model.body_inv_inertia,
                    model.body_com,
                    self.bodies.solved,
                    LIMIT_SUPPORT_SCALE if cfg.joint_augmented_lagrangian else 0.0,
                    cfg.joint_multiplier_warm_start,
                    body_q_start,
                    target_q if target_q is not None else model.joint_target_q,
                    target_qd if target_qd is not None else model.joint_target_qd,
                    dt,
                ],
                outputs=[data.axis_start, data.axis_lambda, data.axis_target, data.axis_compliance],
                device=self.device,
            )

    def _prepare_contacts(self, body_q_start: wp.array, contacts: Contacts | None) -> None:
        data, model, device = self.contacts, self.model, self.device
        data.body_counts.zero_()
        self._cursor.zero_()
        if self.contact_capacity == 0:
            return
        if contacts is None:
            data.body.fill_(wp.vec2i(-1, -1))
            self.coloring.edges[self.coloring.static_edge_count :].fill_(wp.vec2i(-1, -1))
            data.body_offsets.zero_()
            return
        wp.launch(
            prepare_contacts,
            dim=self.contact_capacity,
            inputs=[
                contacts.rigid_contact_count,
                contacts.rigid_contact_max,
                contacts.rigid_contact_shape0,
                contacts.rigid_contact_shape1,
                contacts.rigid_contact_point0,
                contacts.rigid_contact_point1,
                contacts.rigid_contact_offset0,
                contacts.rigid_contact_offset1,
                contacts.rigid_contact_normal,
                contacts.rigid_contact_margin0,
                contacts.rigid_contact_margin1,
                model.shape_body,
                model.shape_material_ke,
                model.shape_material_kd,
                model.shape_material_mu,
                self.config.contact_stiffness,
                self.bodies.solved,
                body_q_start,
                self.coloring.static_edge_count,
            ],
            outputs=[data, self.coloring.edges],
            device=device,
        )
        wp.utils.array_scan(data.body_counts, data.body_offsets, inclusive=False)
        wp.launch(
            fill_body_contacts,
            dim=self.contact_capacity,
            inputs=[self.bodies.solved, data],
            outputs=[self._cursor],
            device=device,
        )

    def refresh_contacts(self, contacts: Contacts) -> None:
        """Take the contacts of ``contacts`` again after the pipeline re-ran within the step (Newton's
        ``PRE_POST_INIT`` / ``ITERATIONS`` schedules): their step-start quantities still come from
        :attr:`body_q_start`, and the bodies are recolored for the new contact edges."""
        if self.body_count == 0:
            return
        self._prepare_contacts(self.body_q_start, contacts)
        self.coloring.color_bodies()

    def clear_coupling(self, state_out: State) -> None:
        """Zero the particle-coupling accumulators and record the current poses as their linearization point."""
        if self.body_count:
            wp.launch(
                clear_body_coupling,
                dim=self.body_count,
                inputs=[state_out.body_q],
                outputs=[self.coupling],
                device=self.device,
            )

    def iterate(self, state_in: State, state_out: State, contacts: Contacts | None, dt: float) -> None:
        """One Gauss–Seidel sweep over the body colors of this step: a 6×6 Newton step per body.

        ``contacts`` is the object given to :meth:`initialize` this step; its contacts were
        taken there (with the step-start data friction and damping need), so it is not read again.
        """
        if self.solved_count == 0:
            return
        args = [
            self.bodies,
            self.contacts,
            self.joints.data,
            self.mimics.data,
            self.coupling,
            self.target_com,
            self.target_rot,
            dt,
            self.friction_epsilon,
        ]
        coloring = self.coloring
        if coloring.conditional:  # only the colors this step uses: color c + 1 inside color c's branch
            if self._color_launches:
                wp.capture_if(coloring.used[0:1], on_true=self._solve_colors_from, c=0, args=args, state_out=state_out)
        else:
            for c in range(self._color_launches):
                self._solve_color(c, args, state_out)
        if coloring.conditional:  # only with bodies in the serial color
            wp.capture_if(coloring.report[1:2], on_true=self._solve_serial, args=args, state_out=state_out)
        else:
            self._solve_serial(args, state_out)
        if self.mimics.count:
            wp.launch(
                update_mimic_multipliers,
                dim=self.mimics.count,
                inputs=[self.mimics.data, self.model.body_com, state_out.body_q],
                device=self.device,
            )
        if self.joints.data.dual and self.joints.count:  # multiplier ascent after the sweep
            cfg = self.config
            wp.launch(
                update_joint_duals,
                dim=self.joints.count,
                inputs=[
                    self.joints.data,
                    self.model.body_com,
                    wp.vec2(cfg.joint_penalty_growth_linear, cfg.joint_penalty_growth_angular),
                    wp.vec2(cfg.joint_linear_stiffness, cfg.joint_angular_stiffness),
                    state_out.body_q,
                    dt,
                ],
                device=self.device,
            )

    def _solve_color(self, c: int, args: list, state_out: State) -> None:
        wp.launch(
            solve_color,
            dim=self.body_count,
            inputs=[c, self.coloring.color, *args],
            outputs=[state_out.body_q],
            device=self.device,
        )

    def _solve_colors_from(self, c: int, args: list, state_out: State) -> None:
        """Color c, then (where the step uses it) color c + 1 and on: the colors in use are 0 … k − 1,
        so a step of k colors evaluates k + 1 conditions, not max_colors."""
        self._solve_color(c, args, state_out)
        if c + 1 < self._color_launches:
            used = self.coloring.used[c + 1 : c + 2]
            wp.capture_if(used, on_true=self._solve_colors_from, c=c + 1, args=args, state_out=state_out)

    def _solve_serial(self, args: list, state_out: State) -> None:
        coloring = self.coloring
        wp.launch(
            solve_serial,
            dim=1,
            inputs=[coloring.serial, coloring.color, coloring.report, *args],
            outputs=[state_out.body_q],
            device=self.device,
        )

    def contact_wrenches(self, state_out: State, contacts: Contacts, dt: float, wrench_out: wp.array) -> None:
        """One wrench per rigid contact of ``contacts`` at the poses of ``state_out`` (Newton's
        ``contact_f`` rows ``[0, rigid_contact_max)``), see :func:`newton_vbd.rigid.contacts.contact_wrenches`."""
        rows = min(self.contact_capacity, contacts.rigid_contact_max)
        if rows <= 0:
            return
        wp.launch(
            contact_wrenches,
            dim=rows,
            inputs=[
                contacts.rigid_contact_count,
                self.contacts,
                state_out.body_q,
                self.model.body_com,
                dt,
                self.friction_epsilon,
            ],
            outputs=[wrench_out],
            device=self.device,
        )

    def finalize(self, state_in: State, state_out: State, dt: float) -> None:
        """Body velocities from the step's poses (implicit Euler) into ``state_out.body_qd``."""
        if self.body_count == 0:
            return
        wp.launch(
            finalize_bodies,
            dim=self.body_count,
            inputs=[self.bodies, state_in.body_q, state_in.body_qd, state_out.body_q, dt],
            outputs=[state_out.body_qd, self._history_valid, self._turned_kinematic, self._body_qd_end],
            device=self.device,
        )
        if self.bodies.accumulate:  # kept ROD joints: strains and Dahl stresses at the step end
            wp.launch(
                update_rod_friction,
                dim=self.joints.count,
                inputs=[self.joints.data, self.model.body_com, state_out.body_q],
                outputs=[self.joint_sigma_prev, self.joint_kappa_prev],
                device=self.device,
            )
        wp.copy(self._body_q_end, state_out.body_q)

    def step(
        self,
        state_in: State,
        state_out: State,
        contacts: Contacts | None,
        dt: float,
        iterations: int,
        control: Control | None = None,
    ) -> None:
        """A rigid-only step: :meth:`initialize`, ``iterations`` × :meth:`iterate`, :meth:`finalize`."""
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        self.initialize(state_in, state_out, contacts, dt, control)
        for _ in range(iterations):
            self.iterate(state_in, state_out, contacts, dt)
        self.finalize(state_in, state_out, dt)

    def absorb_pose_updates(self, state: State, dt: float, restart: bool) -> None:
        """A coupler wrote ``state.body_q`` (Newton's ``coupling_notify_input_state_update``): each solved
        body with a last step restarts from that step's end pose, the difference becoming velocity over
        ``dt`` (:func:`~newton_vbd.rigid.bodies.absorb_pose_updates`). A ``restart`` (the coupler solving
        the same step again) measures from the history of the first pass, saved by it."""
        if self.body_count == 0 or state.body_q is None or state.body_qd is None:
            return
        if self._pass_history is None:
            self._pass_history = (wp.empty_like(self._body_q_end), wp.empty_like(self._history_valid))
        saved_q, saved_valid = self._pass_history
        if restart:
            wp.copy(self._body_q_end, saved_q)
            wp.copy(self._history_valid, saved_valid)
        else:
            wp.copy(saved_q, self._body_q_end)
            wp.copy(saved_valid, self._history_valid)
        wp.launch(
            absorb_pose_updates,
            dim=self.body_count,
            inputs=[self.bodies, self._history_valid, self._body_q_end, dt],
            outputs=[state.body_q, state.body_qd],
            device=self.device,
        )

    def carried_state(self) -> list[wp.array]:
        """Every array a step reads of the last step's end, which a solve that is redone restores
        (:class:`newton_vbd.adaptive.AdaptiveStep`): the velocity history and its flags, the end poses
        and velocities (a kinematic body's step start, a turned-kinematic body's check), the joints'
        multipliers, grown penalties, Dahl stresses and hinge windings, the mimics' windings."""
        joints, mimics = self.joints.data, self.mimics.data
        return [
            self._v_history,
            self._history_valid,
            self._body_q_end,
            self._body_qd_end,
            self._turned_kinematic,
            self.joint_sigma_prev,
            self.joint_kappa_prev,
            joints.lambda_lin,
            joints.lambda_ang,
            joints.growth,
            joints.axis_lambda,
            joints.axis_start,
            joints.dahl_stress,
            joints.dahl_last,
            mimics.start,
        ]

    def reset_history(
        self,
        world_mask: wp.array | None = None,
        state: State | None = None,
        copy_q: bool = False,
        copy_qd: bool = False,
    ) -> None:
        """Forget what a step carries from the last one (per world; ``None``: all) and, into ``state``, copy
        ``model.body_q`` / ``body_qd`` where asked: the adaptive guess's velocity history, the joints'
        multipliers, grown penalties, limit multipliers and Dahl friction state
        (:func:`~newton_vbd.rigid.joints.reset_joint_history`; Newton's reset clears its duals and
        penalties too), and the hinge coordinates' winding, restarted from ``joint_q`` (as Newton's
        reset re-anchors it). Everything :meth:`carried_state` lists is then as at construction, so
        a rollout after a reset is the same, bit for bit, as a new solver's from the same state, and
        so is every replay of a graph that captured both. Graph-capturable."""
        if self.body_count:
            model = self.model
            q_out = state.body_q if copy_q and state is not None and state.body_q is not None else None
            qd_out = state.body_qd if copy_qd and state is not None and state.body_qd is not None else None
            wp.launch(
                reset_history_kernel,
                dim=self.body_count,
                inputs=[
                    model.body_world,
                    model.body_q,
                    model.body_qd,
                    world_mask,
                    int(model.world_count),
                    int(q_out is not None),
                    int(qd_out is not None),
                ],
                outputs=[self._history_valid, q_out, qd_out],
                device=self.device,
            )
        if self.joints.count:  # multipliers, grown penalties, Dahl stresses: a new solver's
            wp.launch(
                reset_joint_history,
                dim=self.joints.count,
                inputs=[self.joints.data, self.model.joint_world, world_mask, int(self.model.world_count)],
                outputs=[self.joint_sigma_prev, self.joint_kappa_prev],
                device=self.device,
            )
        if self.joints.axis_count:  # hinge rows start their winding again from joint_q
            data = self.joints.data
            wp.launch(
                reset_axis_winding,
                dim=self.joints.axis_count,
                inputs=[
                    self.joints.axis_joint,
                    data.model_joint,
                    self.model.joint_world,
                    data.axis_rest,
                    world_mask,
                    int(self.model.world_count),
                ],
                outputs=[data.axis_start],
                device=self.device,
            )

        if self.mimics.count:  # and the mimics' hinges
            wp.launch(
                reset_mimic_winding,
                dim=self.mimics.count,
                inputs=[self.mimics.data, world_mask, int(self.model.world_count)],
                device=self.device,
            )

    # ---------------------------------------------------------------- reports

    def color_report(self) -> dict[str, int]:
        """Body coloring of the last step and the maxima since construction (reads the device).

        ``colors``: parallel colors used; ``serial``: bodies swept in the serial color.
        """
        r = self.coloring.report.numpy()
        return {"colors": int(r[0]), "serial": int(r[1]), "max_colors": int(r[2]), "max_serial": int(r[3])}
