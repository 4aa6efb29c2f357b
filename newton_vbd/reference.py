"""Float64 ground truth for accuracy: a projected-Newton minimizer of the implicit-Euler step.

One implicit-Euler step of size ``h`` [s] from (xᵗ, vᵗ) is the minimizer of

    G(x) = Σ_i m_i / (2h²) ‖x_i − y_i‖² + Σ_e E_e(x),
    y_i  = xᵗ_i + h vᵗ_i + h² (g_world(i) + f_ext,i / m_i)

over the free particles.  A particle is fixed when ``particle_mass == 0`` or its
``ParticleFlags.ACTIVE`` bit is clear; it stays at x_i = xᵗ_i (its velocity is ignored, as in
Newton's SolverVBD and in :class:`newton_vbd.SolverVBD`), and is not an unknown.  The element
energies E_e (springs, membranes — Neo-Hookean or StVK, as ``membrane`` says, the
solver's ``VBDConfig.membrane`` —, dihedral bending, stable Neo-Hookean tets, each with its
damping potential) are exactly those of :mod:`newton_vbd.energies`.  Rows that carry no
energy are dropped: triangles and tets with μ = λ = 0, bending rows with an opposite
vertex −1 or with stiffness = damping = 0.

Particle–shape contacts (:class:`ShapeContacts`, e.g. :meth:`ShapeContacts.from_solver`, the
contacts a :class:`newton_vbd.SolverVBD` step gathered) add the energies of
:mod:`newton_vbd.energies.contact` for the contact set held fixed over the step: penalty,
approach damping and friction. Friction's normal force λ is lagged (IPC): :func:`solve`
minimizes G with λ held, re-evaluates λ = k_c d at the minimizer and repeats until λ is
unchanged, so x* satisfies the block solve's equations with λ = k_c d(x*). Damping and
friction act where λ > 0 (held with it, which keeps G smooth; the block solve switches them
with d > 0, the same set at the fixed point).
Self-contact pairs are not modelled here.

Everything is NumPy float64 and vectorized over elements; the Newton loop is
:func:`solve`: analytic per-element Hessians, each projected to PSD, a sparse direct
solve (preconditioned CG on large systems), and an Armijo line search on G.
The metrics :func:`relative_loss`, :func:`relative_residual` and :func:`position_error`
measure an approximate step against the minimizer x*.  SI units throughout.
"""

from __future__ import annotations

import dataclasses
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import newton
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .config import VBDConfig
from .energies import KINDS, kinds
from .energies.bending import dihedral_angle, wrap_angle  # noqa: F401 (part of this module's API)
from .energies.contact import reference_shape_contact_terms
from .energies.float64 import ElementBlock, Terms, dot, norm, np64
from .topology import ELEMENT_KINDS, ElementTopology

EPS = float(np.finfo(np.float64).eps)

GRADIENT_ROUNDOFF = 10.0
"""Multiple of eps·(sum of |summands|) below which ∇G is rounding noise (the sum already
bounds the error; the factor covers accumulation over a vertex's elements)."""

ENERGY_ROUNDOFF = 100.0
"""Multiple of eps·(sum of |summands|) below which a change of G is rounding noise; generous,
since the line search then also asks for a lower ‖∇G‖."""

ARMIJO_C = 1.0e-4
"""Sufficient-decrease constant of the backtracking line search."""

MIN_STEP = 2.0**-40
"""Smallest line-search step before the Newton iteration gives up."""

DIRECT_SOLVE_MAX_DOFS = 20_000
"""Largest system (free DoFs) that ``solve(linear_solver="auto")`` factorizes; beyond it
SuperLU's fill makes preconditioned CG faster (see :func:`solve`)."""

CG_MIN_RTOL = 1.0e-12
"""Tightest CG relative residual asked for (float64 CG stagnates near 1e-14)."""

HESSIAN_CHUNK = 1 << 14
"""Elements per thread-pool task in the Hessian (bounds the (chunk, 12, 12) temporaries)."""


FRICTION_LAG_RTOL = 1.0e-5
"""Lagged friction: stop re-solving when max |Δλ| ≤ this × max λ between two solves."""

FRICTION_LAG_MAX = 30
"""Most re-solves for the lagged friction normal force."""

FRICTION_LAG_LOOSE = 1.0e3
"""While λ is still being lagged, each solve stops at this multiple of the final gradient target."""

FRICTION_LAG_RELAX = 3
"""From this re-solve on, λ is averaged with its previous value (a contact at the edge of its
active set otherwise flips on and off between re-solves)."""


@dataclass(frozen=True)
class ShapeContacts:
    """Particle–shape contacts of one step in float64, held fixed over the step (SI units).

    A contact's soft side is a particle, or with ``enable_rigid_soft_full_surface_contact`` the
    point of an edge or triangle at barycentric weights: its energy is that of a particle
    contact at the point c = Σ_k w_k x_k, so corner k gets w_k ∂E/∂c and the blocks w_k w_l ∂²E/∂c².
    """

    corners: np.ndarray
    """(m, 3) soft particles of each contact, −1 padded: (p, −1, −1), an edge (a, b, −1), a face (a, b, c)."""
    weights: np.ndarray
    """(m, 3) their barycentric weights ((1, 0, 0) for a particle; 0 where the corner is −1)."""
    point: np.ndarray
    """(m, 3) shape surface point at the step start [m]."""
    velocity: np.ndarray
    """(m, 3) shape surface velocity [m/s]; the point is at ``point + h·velocity`` at the step end."""
    normal: np.ndarray
    """(m, 3) unit normal out of the shape."""
    ke: np.ndarray
    kd: np.ndarray
    mu: np.ndarray
    radius: np.ndarray
    """(m,) contact distance r [m]."""
    friction_epsilon: float
    """ε_v [m/s] (``VBDConfig.friction_epsilon``)."""
    normal_force: np.ndarray
    """(m,) lagged friction normal force λ [N] (see the module docstring)."""

    @classmethod
    def from_solver(cls, solver) -> ShapeContacts | None:
        """The particle–shape contacts the last step of ``solver`` gathered (``None`` if none).

        λ starts at 0; :func:`solve` lags it to k_c d(x*). Reads the device.
        """
        particles = getattr(solver, "particles", None)
        if particles is None or not particles.contact_flags.shapes:
            return None
        data = particles.contacts.data.shapes
        cap = int(data.capacity)
        count = np.minimum(data.count.numpy(), cap)
        slots = (np.arange(count.size)[:, None] * cap + np.arange(cap)[None, :])[
            np.arange(cap)[None, :] < count[:, None]
        ]
        corners = data.feature.numpy().astype(np.int64)[slots]
        owner = corners[:, 0] == slots // cap  # an edge/face record once, at its first corner's slot
        slots, corners = slots[owner], corners[owner]
        weights = np.where(corners >= 0, data.weights.numpy().astype(np.float64)[slots], 0.0)
        material = data.material.numpy().astype(np.float64)[slots]
        return cls(
            corners=corners,
            weights=weights,
            point=data.point.numpy().astype(np.float64)[slots],
            velocity=data.velocity.numpy().astype(np.float64)[slots],
            normal=data.normal.numpy().astype(np.float64)[slots],
            ke=material[:, 0],
            kd=material[:, 1],
            mu=material[:, 2],
            radius=material[:, 3],
            friction_epsilon=float(solver.config.friction_epsilon),
            normal_force=np.zeros(slots.size),
        )

    @property
    def count(self) -> int:
        return int(self.corners.shape[0])

    def points(self, x: np.ndarray) -> np.ndarray:
        """(m, 3) soft contact points Σ_k w_k x[corners_k] of positions ``x`` (N, 3)."""
        return np.einsum("mk,mkj->mj", self.weights, x[np.maximum(self.corners, 0)])

    def terms(self, x: np.ndarray, x_prev: np.ndarray, dt: float):
        """(energy (m,), gradient (m, 3), Hessian (m, 3, 3), penetration (m,)) at positions ``x`` (N, 3),
        the gradient and Hessian in the contact point (see :meth:`scatter`, :meth:`corner_pairs`)."""
        return reference_shape_contact_terms(self.points(x), self.points(x_prev), self, dt)

    def scatter(self, num: int, values: np.ndarray) -> np.ndarray:
        """(num, 3): per-contact point vectors ``values`` (m, 3) spread onto the corners by weight."""
        valid = self.corners >= 0
        return _scatter(num, np.where(valid, self.corners, 0), self.weights[:, :, None] * values[:, None, :])

    def corner_pairs(self):
        """(contact, row particle, column particle, w_k w_l) of every pair of valid corners."""
        m = np.arange(self.count)
        pairs = [
            (m, self.corners[:, k], self.corners[:, l], self.weights[:, k] * self.weights[:, l])
            for k in range(3)
            for l in range(3)  # noqa: E741
        ]
        contact, row, col, weight = (np.concatenate(parts) for parts in zip(*pairs))
        keep = (row >= 0) & (col >= 0)
        return contact[keep], row[keep], col[keep], weight[keep]

    def lagged(self, x: np.ndarray, x_prev: np.ndarray, dt: float) -> ShapeContacts:
        """A copy with λ = k_c max(d(x), 0)."""
        d = self.terms(x, x_prev, dt)[3]
        return dataclasses.replace(self, normal_force=self.ke * np.maximum(d, 0.0))


class ReferenceConvergenceError(RuntimeError):
    """The reference Newton solve did not reach its tolerance."""


# ---------------------------------------------------------------------------------------
# The step problem.
# ---------------------------------------------------------------------------------------


def _read_elements(model) -> dict[str, ElementBlock]:
    """Element blocks of ``model``, dropping rows that carry no energy (see module docstring)."""
    topo = ElementTopology.from_model(model)
    return {kind.name: kind.reference.reference_block(model, topo.elements(kind.name)) for kind in KINDS}


def _scatter(num: int, indices: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Σ of per-corner ``values`` (n, c, 3) onto vertices ``indices`` (n, c): an (num, 3) array."""
    flat = indices.reshape(-1)
    out = np.empty((num, 3))
    for axis in range(3):
        out[:, axis] = np.bincount(flat, weights=values[..., axis].reshape(-1), minlength=num)
    return out


@dataclass
class Evaluation:
    """G's pieces at one point x, as the Newton loop needs them."""

    x: np.ndarray
    """(N, 3) [m]"""
    gradient: np.ndarray
    """∇G(x) (N, 3) [N], 0 on fixed rows."""
    element_energy: dict[str, np.ndarray]
    """Per-element energies E_e(x) [J] per kind."""
    gradient_floor: float
    """GRADIENT_ROUNDOFF · eps · √3 ‖s‖ [N], s_i the sum of |summands| of ∇G_i (inertia from
    absolute positions, elements before their internal cancellation): below it ∇G is noise."""
    energy_roundoff: float
    """ENERGY_ROUNDOFF · eps · (sum of |summands| of G) [J]: a change of G below it is noise."""


@dataclass(frozen=True)
class StepProblem:
    """One implicit-Euler step G(x) in float64 (see module docstring).

    Positions ``x`` passed to the methods are full (N, 3) arrays [m]; fixed rows are used as
    given (a step should hold them at :attr:`x_fixed`, as :func:`solve` does).  Frozen: use
    :func:`dataclasses.replace` (or :meth:`next_step`) for a variant.
    """

    dt: float
    """Step size h [s]."""
    x_prev: np.ndarray
    """Step-start positions xᵗ (N, 3) [m]."""
    v: np.ndarray
    """Step-start velocities vᵗ (N, 3) [m/s]."""
    mass: np.ndarray
    """Particle masses (N,) [kg]."""
    free: np.ndarray
    """(N,) bool: the particle is an unknown (mass > 0 and ACTIVE)."""
    accel: np.ndarray
    """g_world(i) + f_ext,i / m_i (N, 3) [m/s²] for free particles, 0 for fixed ones."""
    elements: dict[str, ElementBlock]
    """Energy-carrying elements per kind (``springs``, ``triangles``, ``bending``, ``tets``)."""
    contacts: ShapeContacts | None = None
    """Particle–shape contacts of the step, or ``None``."""
    membrane: str = VBDConfig.membrane
    """The triangles' energy model (``VBDConfig.membrane``: ``"neo_hookean"`` or ``"stvk"``)."""

    def __post_init__(self):
        # The energy terms per kind (raises ValueError for an unknown membrane), the step-start
        # damping quantities and the Hessian's block pattern, computed once.
        terms = {kind.name: kind.reference for kind in kinds(self.membrane)}
        object.__setattr__(self, "_reference", terms)
        prev = {kind: terms[kind].reference_prev(self.x_prev[b.indices], b.data) for kind, b in self.elements.items()}
        object.__setattr__(self, "_prev", prev)
        object.__setattr__(self, "_pattern", None)

    @classmethod
    def from_model(
        cls,
        model,
        state,
        dt: float,
        control=None,
        contacts: ShapeContacts | None = None,
        membrane: str = VBDConfig.membrane,
    ) -> StepProblem:
        """Read a finalized :class:`newton.Model` and the step-start :class:`newton.State`.

        ``state.particle_f`` [N] is the external force held over the step; ``contacts`` the
        step's particle–shape contacts (:meth:`ShapeContacts.from_solver`); ``membrane`` the
        triangles' model, as the solver's ``config.membrane``.  ``control`` is
        accepted for signature parity with ``Solver.step``; the energies have no activation
        terms, so it is not read.
        """
        del control
        n = int(model.particle_count)
        x_prev = np64(state.particle_q, (n, 3))
        v = np64(state.particle_qd, (n, 3))
        mass = np64(model.particle_mass, (n,))
        flags = np.asarray(model.particle_flags.numpy(), dtype=np.int64).reshape(n)
        free = (mass > 0.0) & ((flags & int(newton.ParticleFlags.ACTIVE)) != 0)

        gravity = np64(model.gravity, (-1, 3))
        if model.particle_world is not None:
            world = np.asarray(model.particle_world.numpy(), dtype=np.int64).reshape(n)
        else:
            world = np.zeros(n, dtype=np.int64)
        # Newton's convention (Model.gravity): world -1 (global) uses the last entry, which
        # for a single-world model (gravity of shape [1]) is world 0's.
        g = gravity[world]
        f_ext = np64(state.particle_f, (n, 3)) if state.particle_f is not None else np.zeros((n, 3))
        accel = np.zeros((n, 3))
        accel[free] = g[free] + f_ext[free] / mass[free, None]
        return cls(float(dt), x_prev, v, mass, free, accel, _read_elements(model), contacts, membrane)

    # -- derived quantities ------------------------------------------------------------

    @property
    def num_particles(self) -> int:
        return int(self.x_prev.shape[0])

    @property
    def num_free(self) -> int:
        return int(np.count_nonzero(self.free))

    @property
    def y(self) -> np.ndarray:
        """Inertial target y = xᵗ + h vᵗ + h² accel (N, 3) [m] (used on free rows only)."""
        return self.x_prev + self.dt * self.v + self.dt**2 * self.accel

    @property
    def x_fixed(self) -> np.ndarray:
        """End-of-step positions of fixed rows (N, 3) [m]: they stay at xᵗ."""
        return self.x_prev

    @property
    def free_index(self) -> np.ndarray:
        """(N,) index of each free particle among the free ones, −1 for fixed particles."""
        index = np.full(self.num_particles, -1, dtype=np.int64)
        index[self.free] = np.arange(self.num_free)
        return index

    def constrain(self, x: np.ndarray) -> np.ndarray:
        """Copy of ``x`` with fixed rows set to :attr:`x_fixed`."""
        x = np.array(x, dtype=np.float64).reshape(self.num_particles, 3)
        x[~self.free] = self.x_fixed[~self.free]
        return x

    def next_step(self, x: np.ndarray, contacts: ShapeContacts | None = None) -> StepProblem:
        """The problem of the following step after ending this one at ``x`` (v = (x − xᵗ)/h),
        with the following step's ``contacts``."""
        x = np.array(x, dtype=np.float64)
        return dataclasses.replace(self, x_prev=x, v=(x - self.x_prev) / self.dt, contacts=contacts)

    def _contact_terms(self, x: np.ndarray):
        """Contact terms at ``x`` (see :meth:`ShapeContacts.terms`), or ``None`` without contacts."""
        if self.contacts is None or not self.contacts.count:
            return None
        return self.contacts.terms(x, self.x_prev, self.dt)

    # -- objective ---------------------------------------------------------------------

    def _terms(self, x: np.ndarray, kind: str, scales: bool = False) -> Terms:
        block = self.elements[kind]
        return self._reference[kind].reference_terms(
            x[block.indices], None, block.data, self.dt, prev=self._prev[kind], scales=scales
        )

    def _kinds(self):
        return [kind for kind in ELEMENT_KINDS if self.elements[kind].count]

    def energy_terms(self, x: np.ndarray) -> dict[str, float]:
        """G split into ``inertia``, ``springs``, ``triangles``, ``bending``, ``tets`` [J]."""
        x = np.asarray(x, dtype=np.float64)
        d = (x - self.y)[self.free]
        terms = {"inertia": float(np.sum(0.5 * self.mass[self.free] / self.dt**2 * dot(d, d)))}
        for kind in ELEMENT_KINDS:
            terms[kind] = float(np.sum(self._terms(x, kind).energy)) if self.elements[kind].count else 0.0
        contact = self._contact_terms(x)
        terms["contacts"] = float(np.sum(contact[0])) if contact is not None else 0.0
        return terms

    def energy(self, x: np.ndarray) -> float:
        """G(x) [J]."""
        return float(sum(self.energy_terms(x).values()))

    def evaluate(self, x: np.ndarray) -> Evaluation:
        """G's pieces at ``x`` in one pass over the elements (see :class:`Evaluation`)."""
        x = np.asarray(x, dtype=np.float64)
        y, f = self.y, self.free
        g = (self.mass / self.dt**2)[:, None] * (x - y)
        inertia = 0.5 * self.mass[f] / self.dt**2 * norm((x - y)[f]) * (norm(x[f]) + norm(y[f]))
        energy_scale = float(np.sum(inertia))
        gradient_scale = self.mass / self.dt**2 * (norm(x) + norm(y))
        element_energy = {}
        for kind in self._kinds():
            indices = self.elements[kind].indices
            terms = self._terms(x, kind, scales=True)
            element_energy[kind] = terms.energy
            g += _scatter(self.num_particles, indices, terms.gradient)
            energy_scale += float(np.sum(terms.energy_scale))
            weights = np.repeat(terms.gradient_scale, indices.shape[1])
            gradient_scale += np.bincount(indices.reshape(-1), weights=weights, minlength=self.num_particles)
        contact = self._contact_terms(x)
        if contact is not None:
            energy, gradient, _, _ = contact
            c = self.contacts
            element_energy["contacts"] = energy
            g += c.scatter(self.num_particles, gradient)
            energy_scale += float(np.sum(np.abs(energy)))
            # ∇ of k d with d = r − n·(x_c − p): its summands are of size k (‖x_c‖ + ‖p‖), by weight.
            size = c.ke * (norm(c.points(x)) + norm(c.point)) + norm(gradient)
            gradient_scale += c.scatter(self.num_particles, size[:, None] * np.ones((1, 3)))[:, 0]
        g[~f] = 0.0
        return Evaluation(
            x=x,
            gradient=g,
            element_energy=element_energy,
            gradient_floor=GRADIENT_ROUNDOFF * EPS * math.sqrt(3.0) * float(norm(gradient_scale[f])),
            energy_roundoff=ENERGY_ROUNDOFF * EPS * energy_scale,
        )

    def difference(self, a: Evaluation, b: Evaluation) -> float:
        """G(a.x) − G(b.x) [J], summed term by term so that a large common G does not cancel."""
        f = self.free
        inertia = 0.5 * self.mass[f] / self.dt**2 * dot((a.x - b.x)[f], (a.x + b.x - 2.0 * self.y)[f])
        total = float(np.sum(inertia))
        for kind in a.element_energy:
            total += float(np.sum(a.element_energy[kind] - b.element_energy[kind]))
        return total

    def energy_difference(self, x_a: np.ndarray, x_b: np.ndarray) -> float:
        """G(x_a) − G(x_b) [J] (see :meth:`difference`)."""
        return self.difference(self.evaluate(x_a), self.evaluate(x_b))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """∇G(x) (N, 3) [N]; rows of fixed particles are 0."""
        x = np.asarray(x, dtype=np.float64)
        g = (self.mass / self.dt**2)[:, None] * (x - self.y)
        for kind in self._kinds():
            g += _scatter(self.num_particles, self.elements[kind].indices, self._terms(x, kind).gradient)
        contact = self._contact_terms(x)
        if contact is not None:
            g += self.contacts.scatter(self.num_particles, contact[1])
        g[~self.free] = 0.0
        return g

    def gradient_floor(self, x: np.ndarray) -> float:
        """‖∇G‖ [N] below which the float64 gradient at ``x`` is rounding noise (see :class:`Evaluation`)."""
        return self.evaluate(x).gradient_floor

    def energy_roundoff(self, x: np.ndarray) -> float:
        """Bound [J] on the rounding error of :meth:`energy_difference` near ``x``."""
        return self.evaluate(x).energy_roundoff

    # -- Hessian -----------------------------------------------------------------------

    def element_gradients(self, x: np.ndarray, kind: str) -> np.ndarray:
        """∂E_e/∂x of every element of ``kind``: (n, corners, 3) [N]."""
        return self._terms(np.asarray(x, dtype=np.float64), kind).gradient

    def element_hessians(self, x: np.ndarray, kind: str, project: bool = False) -> np.ndarray:
        """∂²E_e/∂x² of every element of ``kind``: (n, 3c, 3c) [N/m], DoF = 3·corner + axis.

        Analytic (bending: φ''(θ) ∇θ∇θᵀ + φ'(θ) ∇²θ with ∇²θ the Jacobian of the gradient
        formula), symmetrized; with ``project`` each block is projected to PSD (eigenvalues
        clamped at 0, eigenvectors kept).  Fixed corners are treated like free ones here.
        """
        x = np.asarray(x, dtype=np.float64)
        block = self.elements[kind]
        prev = self._prev[kind]
        return _element_hessians(self._reference[kind], x[block.indices], block.data, prev, self.dt, None, project)

    def _hessian_pattern(self):
        """BSR block pattern of the free-DoF Hessian, computed once.

        Returns (indptr, block columns, diagonal block slots, {kind: (active, scatter)}) with
        ``active`` the elements that touch a free particle and ``scatter`` the sparse 0/1
        (blocks × active·c·c) matrix that sums element corner-pair blocks into the pattern.
        """
        if self._pattern is not None:
            return self._pattern
        n_free = self.num_free
        free_index = self.free_index
        keys = [np.arange(n_free) * (n_free + 1)]
        corner_pairs = {}
        for kind in self._kinds():
            fi = free_index[self.elements[kind].indices]
            active = np.flatnonzero(np.any(fi >= 0, axis=1))
            fi = fi[active]
            c = fi.shape[1]
            r = np.repeat(fi[:, :, None], c, axis=2).reshape(-1)
            q = np.repeat(fi[:, None, :], c, axis=1).reshape(-1)
            keep = np.flatnonzero((r >= 0) & (q >= 0))
            corner_pairs[kind] = (active, r, q, keep)
            keys.append(r[keep] * n_free + q[keep])
        contact_pairs = None
        if self.contacts is not None and self.contacts.count:
            contact, row, col, weight = self.contacts.corner_pairs()
            r, q = free_index[row], free_index[col]
            keep = (r >= 0) & (q >= 0)
            contact_pairs = (contact[keep], r[keep] * n_free + q[keep], weight[keep])
            keys.append(contact_pairs[1])
        keys = np.unique(np.concatenate(keys))
        rows, cols = np.divmod(keys, n_free)
        indptr = np.zeros(n_free + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=n_free), out=indptr[1:])
        diag_slots = np.searchsorted(keys, np.arange(n_free) * (n_free + 1))
        per_kind = {}
        for kind, (active, r, q, keep) in corner_pairs.items():
            slots = np.searchsorted(keys, r[keep] * n_free + q[keep])
            scatter = sp.csr_matrix((np.ones(keep.size), (slots, keep)), shape=(keys.size, r.size))
            per_kind[kind] = (active, scatter)
        if contact_pairs is not None:
            contact_pairs = (contact_pairs[0], np.searchsorted(keys, contact_pairs[1]), contact_pairs[2])
        pattern = (indptr, cols, diag_slots, per_kind, contact_pairs)
        object.__setattr__(self, "_pattern", pattern)
        return pattern

    def hessian(self, x: np.ndarray, project: bool = True) -> sp.csr_matrix:
        """Hessian of G over the free DoFs: (3·n_free)², DoF = 3·free_index + axis [N/m].

        M/h² plus the per-element Hessians restricted to free DoFs, each projected to PSD
        (on its free block) when ``project``; then the matrix is SPD.
        """
        x = np.asarray(x, dtype=np.float64)
        indptr, cols, diag_slots, per_kind, contact_pairs = self._hessian_pattern()
        values = np.zeros((cols.size, 9))
        values[diag_slots] = (self.mass[self.free] / self.dt**2)[:, None] * np.eye(3).reshape(1, 9)
        free_index = self.free_index
        for kind, (active, scatter) in per_kind.items():
            block = self.elements[kind].subset(active)
            prev = {k: v[active] for k, v in self._prev[kind].items()}
            fixed = np.repeat(free_index[block.indices] < 0, 3, axis=1)
            H = _element_hessians(self._reference[kind], x[block.indices], block.data, prev, self.dt, fixed, project)
            n, c = block.indices.shape
            # (n, c·3, c·3) → (n·c·c, 9) with rows (element, corner_i, corner_j).
            H = H.reshape(n, c, 3, c, 3).transpose(0, 1, 3, 2, 4).reshape(n * c * c, 9)
            values += scatter @ H
        contact = self._contact_terms(x)
        if contact is not None:
            which, slots, weight = contact_pairs
            np.add.at(values, slots, weight[:, None] * contact[2][which].reshape(-1, 9))
        n_free = self.num_free
        bsr = sp.bsr_matrix((values.reshape(-1, 3, 3), cols, indptr), shape=(3 * n_free, 3 * n_free))
        return bsr.tocsr()


def _element_hessians(terms, X, data, prev, dt, fixed_dofs, project) -> np.ndarray:
    """Symmetrized Hessians (n, 3c, 3c) of one element kind (``terms``: its float64 module,
    :attr:`~newton_vbd.energies.ElementKind.reference`), optionally projected to PSD,
    in chunks of HESSIAN_CHUNK elements on a thread pool (NumPy releases the GIL).

    ``fixed_dofs`` (n, 3c) bool: those rows/columns are zeroed before the projection, which
    then projects the free block (the projection of a matrix with zero rows and columns is
    that of its nonzero principal block).
    """
    n = X.shape[0]
    chunks = [slice(s, min(s + HESSIAN_CHUNK, n)) for s in range(0, n, HESSIAN_CHUNK)]

    def run(sl):
        sub_data = {k: v[sl] for k, v in data.items()}
        sub_prev = {k: v[sl] for k, v in prev.items()}
        sub_fixed = None if fixed_dofs is None else fixed_dofs[sl]
        return _element_hessian_chunk(terms, X[sl], sub_data, sub_prev, dt, sub_fixed, project)

    if len(chunks) <= 1:
        return run(slice(0, n))
    with ThreadPoolExecutor(max_workers=min(len(chunks), os.cpu_count() or 1)) as pool:
        return np.concatenate(list(pool.map(run, chunks)))


def _element_hessian_chunk(terms, X, data, prev, dt, fixed_dofs, project) -> np.ndarray:
    H = terms.reference_hessian(X, data, prev, dt)
    H = 0.5 * (H + np.swapaxes(H, 1, 2))  # exact in theory; removes rounding asymmetry
    if fixed_dofs is not None:
        H[fixed_dofs[:, :, None] | fixed_dofs[:, None, :]] = 0.0
    if project:
        w, V = np.linalg.eigh(H)
        H = (V * np.maximum(w, 0.0)[:, None, :]) @ np.swapaxes(V, 1, 2)
    return H


# ---------------------------------------------------------------------------------------
# Projected Newton.
# ---------------------------------------------------------------------------------------


@dataclass
class ReferenceResult:
    """Outcome of :func:`solve`."""

    x: np.ndarray
    """Minimizer x* (N, 3) [m], fixed rows at xᵗ."""
    iterations: int
    """Newton iterations taken."""
    gradient_norm: float
    """‖∇G(x*)‖ [N]."""
    relative_gradient: float
    """‖∇G(x*)‖ / ‖∇G(x_init)‖ (0 when ∇G(x_init) = 0)."""
    converged: bool
    """Whether the stopping test held (always True unless ``raise_on_failure=False``)."""
    initial_gradient_norm: float = 0.0
    """‖∇G(x_init)‖ [N]."""
    gradient_floor: float = 0.0
    """Rounding floor of ‖∇G‖ at x* [N] (see :meth:`StepProblem.gradient_floor`)."""


def _block_jacobi(K: sp.csr_matrix) -> sp.bsr_matrix:
    """Inverse of the 3×3 diagonal blocks of K, as a preconditioner."""
    B = K.tobsr(blocksize=(3, 3))
    nb = B.shape[0] // 3
    rows = np.repeat(np.arange(nb), np.diff(B.indptr))
    diag = np.zeros((nb, 3, 3))
    on_diag = rows == B.indices
    diag[rows[on_diag]] = B.data[on_diag]
    return sp.bsr_matrix((np.linalg.inv(diag), np.arange(nb), np.arange(nb + 1)), shape=K.shape)


def _solve_spd(K: sp.csr_matrix, b: np.ndarray, method: str, forcing: float) -> np.ndarray:
    """Newton direction: K d = b for SPD K.

    ``direct``: sparse LU in symmetric mode (no pivoting, minimum-degree ordering of Kᵀ + K),
    checked by its residual, else falls through to CG.  ``cg``: block-Jacobi preconditioned
    CG to relative residual ``forcing`` (inexact Newton).
    """
    if method == "direct":
        try:
            lu = spla.splu(
                K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
            )
            d = lu.solve(b)
            if np.all(np.isfinite(d)) and norm(K @ d - b) <= 1.0e-8 * norm(b):
                return d
        except (RuntimeError, MemoryError):
            pass
        forcing = CG_MIN_RTOL
    d, _ = spla.cg(K, b, rtol=max(forcing, CG_MIN_RTOL), atol=0.0, maxiter=10 * K.shape[0], M=_block_jacobi(K))
    return d


def solve(
    problem: StepProblem,
    x_init: np.ndarray | None = None,
    rtol: float = 1.0e-10,
    max_iterations: int = 200,
    linear_solver: str = "auto",
    raise_on_failure: bool = True,
) -> ReferenceResult:
    """Minimize G by projected Newton (:func:`minimize`); with friction contacts, lagged.

    With particle–shape contacts, λ starts at k_c max(d(x_init), 0) and each
    minimization is followed by λ = k_c max(d(x*), 0) (averaged with the last λ after
    FRICTION_LAG_RELAX re-solves) until λ changes by at most FRICTION_LAG_RTOL · max λ (at most
    FRICTION_LAG_MAX solves, each from the last x*, loose until λ settles, then one to the
    target rtol · ‖∇G(x_init)‖).
    ``result.iterations`` counts the Newton iterations of all solves.
    """
    contacts = problem.contacts
    if contacts is None or not contacts.count:
        return minimize(problem, x_init, rtol, max_iterations, linear_solver, raise_on_failure)
    x = problem.constrain(problem.y if x_init is None else x_init)
    target = rtol * float(norm(problem.gradient(x).reshape(-1)))
    contacts = contacts.lagged(x, problem.x_prev, problem.dt)
    iterations = 0
    for lag in range(FRICTION_LAG_MAX):
        held = dataclasses.replace(problem, contacts=contacts)
        # While λ still moves, solve loosely; the solve after λ settled goes to the target.
        loose = lag < FRICTION_LAG_MAX - 1
        result = minimize(
            held,
            x,
            rtol,
            max_iterations,
            linear_solver,
            raise_on_failure,
            FRICTION_LAG_LOOSE * target if loose else target,
        )
        iterations += result.iterations
        x = result.x
        new = contacts.lagged(x, problem.x_prev, problem.dt)
        settled = np.abs(new.normal_force - contacts.normal_force).max(initial=0.0) <= (
            FRICTION_LAG_RTOL * new.normal_force.max(initial=0.0)
        )
        if lag >= FRICTION_LAG_RELAX:  # a contact on the edge of its active set can flip each lag: average
            new = dataclasses.replace(new, normal_force=0.5 * (new.normal_force + contacts.normal_force))
        contacts = new
        if settled:
            if loose:
                held = dataclasses.replace(problem, contacts=contacts)
                result = minimize(held, x, rtol, max_iterations, linear_solver, raise_on_failure, target)
                iterations += result.iterations
            break
    result.iterations = iterations
    return result


def minimize(
    problem: StepProblem,
    x_init: np.ndarray | None = None,
    rtol: float = 1.0e-10,
    max_iterations: int = 200,
    linear_solver: str = "auto",
    raise_on_failure: bool = True,
    gradient_target: float | None = None,
) -> ReferenceResult:
    """Minimize G (friction's λ held as given) by projected Newton with an Armijo line search.

    ``gradient_target`` [N], if given, replaces rtol · ‖∇G(x_init)‖ as the stopping target.

    Starts from ``x_init`` (default: y) with fixed rows held at xᵗ.
    Stops when ‖∇G(x)‖ ≤ max(rtol · ‖∇G(x_init)‖, gradient_floor(x)), the floor being the
    level where the float64 gradient is rounding noise (it binds only when rtol asks for
    more than float64 resolves, e.g. a start already at the minimizer).

    ``linear_solver``: ``direct`` (sparse LU of the projected Hessian), ``cg`` (inexact
    Newton: preconditioned CG to relative residual min(0.1, √(‖∇G‖/‖∇G(x_init)‖))) or
    ``auto`` (direct up to DIRECT_SOLVE_MAX_DOFS free DoFs).  The stopping test, hence the
    accuracy of x*, is the same for all three.

    Raises :class:`ReferenceConvergenceError` when ``max_iterations`` pass or the line
    search stalls, unless ``raise_on_failure`` is False.
    """
    if linear_solver == "auto":
        linear_solver = "direct" if 3 * problem.num_free <= DIRECT_SOLVE_MAX_DOFS else "cg"
    if linear_solver not in ("direct", "cg"):
        raise ValueError(f"linear_solver must be 'auto', 'direct' or 'cg', not {linear_solver!r}")
    x = problem.constrain(problem.y if x_init is None else x_init)
    free = problem.free
    point = problem.evaluate(x)
    g0_norm = float(norm(point.gradient.reshape(-1)))
    target = rtol * g0_norm if gradient_target is None else gradient_target
    iterations = 0
    failure = None
    while True:
        g_norm = float(norm(point.gradient.reshape(-1)))
        if g_norm <= max(target, point.gradient_floor):
            break
        if iterations >= max_iterations:
            failure = f"no convergence in {max_iterations} iterations"
            break
        iterations += 1
        g_free = point.gradient[free].reshape(-1)
        forcing = min(0.1, math.sqrt(g_norm / g0_norm))
        d_free = _solve_spd(problem.hessian(point.x), -g_free, linear_solver, forcing)
        slope = float(d_free @ g_free)
        if not slope < 0.0:
            d_free, slope = -g_free, -float(g_free @ g_free)
        d = np.zeros_like(point.x)
        d[free] = d_free.reshape(-1, 3)

        # A step whose change of G is below rounding is accepted if it lowers ‖∇G‖.
        alpha = 1.0
        while True:
            trial = problem.evaluate(point.x + alpha * d)
            change = problem.difference(trial, point)
            if np.isfinite(change) and change <= ARMIJO_C * alpha * slope:
                break
            if np.isfinite(change) and change <= point.energy_roundoff:
                if norm(trial.gradient.reshape(-1)) < g_norm:
                    break
            alpha *= 0.5
            if alpha < MIN_STEP:
                failure = f"line search stalled at ‖∇G‖ = {g_norm:.3e} N (floor {point.gradient_floor:.3e} N)"
                break
        if failure:
            break
        point = trial

    g_norm = float(norm(point.gradient.reshape(-1)))
    result = ReferenceResult(
        x=point.x,
        iterations=iterations,
        gradient_norm=g_norm,
        relative_gradient=g_norm / g0_norm if g0_norm > 0.0 else 0.0,
        converged=failure is None,
        initial_gradient_norm=g0_norm,
        gradient_floor=point.gradient_floor,
    )
    if failure and raise_on_failure:
        raise ReferenceConvergenceError(
            f"reference Newton solve failed: {failure}; target ‖∇G‖ ≤ {target:.3e} N "
            f"(rtol {rtol:g} × ‖∇G(x_init)‖ = {g0_norm:.3e} N)"
        )
    return result


def reference_step(
    model, state_in, dt: float, control=None, membrane: str = VBDConfig.membrane, **solve_kwargs
) -> tuple[StepProblem, ReferenceResult]:
    """Build the step problem of ``model`` at ``state_in`` (triangles: ``membrane``) and solve it
    (see :func:`solve`)."""
    problem = StepProblem.from_model(model, state_in, dt, control, membrane=membrane)
    return problem, solve(problem, **solve_kwargs)


def step_trajectory(
    model, state, dt: float, steps: int, control=None, membrane: str = VBDConfig.membrane, **solve_kwargs
) -> list[np.ndarray]:
    """Positions (N, 3) [m] after each of ``steps`` reference steps from ``state``.

    After a step ending at x the next starts from xᵗ = x, vᵗ = (x − xᵗ)/h; the external
    force ``state.particle_f`` is held for all steps.  The initial positions are not included.
    """
    problem = StepProblem.from_model(model, state, dt, control, membrane=membrane)
    positions = []
    for _ in range(steps):
        x = solve(problem, **solve_kwargs).x
        positions.append(x)
        problem = problem.next_step(x)
    return positions


# ---------------------------------------------------------------------------------------
# Accuracy metrics: each is 1 at the start x₀ and 0 at the minimizer x*.
# ---------------------------------------------------------------------------------------


def relative_loss(problem: StepProblem, x: np.ndarray, x0: np.ndarray, x_star: np.ndarray) -> float:
    """(G(x) − G(x*)) / (G(x₀) − G(x*)); x₀ must not be a minimizer."""
    return problem.energy_difference(x, x_star) / problem.energy_difference(x0, x_star)


def relative_residual(problem: StepProblem, x: np.ndarray, x0: np.ndarray) -> float:
    """‖∇G(x)‖ / ‖∇G(x₀)‖ over the free DoFs."""
    return float(norm(problem.gradient(x).reshape(-1)) / norm(problem.gradient(x0).reshape(-1)))


def position_error(problem: StepProblem, x: np.ndarray, x0: np.ndarray, x_star: np.ndarray) -> float:
    """‖x − x*‖_M / ‖x₀ − x*‖_M, ‖u‖²_M = Σ_free m_i ‖u_i‖²."""

    def mass_norm(u):
        u = np.asarray(u, dtype=np.float64)[problem.free]
        return math.sqrt(float(np.sum(problem.mass[problem.free] * dot(u, u))))

    return mass_norm(np.asarray(x) - x_star) / mass_norm(np.asarray(x0) - x_star)
