"""The float64 step problem G(x) (:class:`StepProblem`): energy, gradient and projected Hessian."""

from __future__ import annotations

import dataclasses
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import newton
import numpy as np
import scipy.sparse as sp

from ..config import VBDConfig
from ..energies import KINDS, kinds
from ..energies.float64 import ElementBlock, Terms, dot, norm, np64
from ..topology import ELEMENT_KINDS, ElementTopology
from .attachments import SoftAttachments
from .contacts import ShapeContacts, scatter_to_vertices

EPS = float(np.finfo(np.float64).eps)

GRADIENT_ROUNDOFF = 10.0
"""Multiple of eps·(sum of |summands|) below which ∇G is rounding noise (the sum already
bounds the error; the factor covers accumulation over a vertex's elements)."""

ENERGY_ROUNDOFF = 100.0
"""Multiple of eps·(sum of |summands|) below which a change of G is rounding noise; generous,
since the line search then also asks for a lower ‖∇G‖."""


HESSIAN_CHUNK = 1 << 14
"""Elements per thread-pool task in the Hessian (bounds the (chunk, 12, 12) temporaries)."""


def _read_elements(model) -> dict[str, ElementBlock]:
    """Element blocks of ``model``, dropping rows that carry no energy (see module docstring)."""
    topo = ElementTopology.from_model(model)
    return {kind.name: kind.reference.reference_block(model, topo.elements(kind.name)) for kind in KINDS}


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
    """Energy-carrying elements per kind (``springs``, ``triangles``, ``bending``, ``tets``, ``aero``)."""
    contacts: ShapeContacts | None = None
    """Particle–shape contacts of the step, or ``None``."""
    membrane: str = VBDConfig.membrane
    """The triangles' energy model (``VBDConfig.membrane``: ``"neo_hookean"`` or ``"stvk"``)."""
    attachments: SoftAttachments | None = None
    """Soft particle–body attachments of the step (:mod:`.attachments`), or ``None``."""
    fixed_at: np.ndarray | None = None
    """(N, 3) end-of-step positions of the fixed rows [m] where they are not xᵗ (particles a hard
    attachment holds at its anchor), or ``None``: every fixed row stays at xᵗ."""

    def __post_init__(self):
        # The energy terms per kind (raises ValueError for an unknown membrane), the step-start
        # damping quantities and the Hessian's block pattern, computed once.
        table = {kind.name: kind for kind in kinds(self.membrane)}
        terms = {name: kind.reference for name, kind in table.items()}
        object.__setattr__(self, "_reference", terms)
        prev = {}
        for kind, b in self.elements.items():
            args = (self.x_prev[b.indices], b.data)
            if table[kind].begin_step is not None:  # a kind whose step start reads vᵗ (aero's D)
                args += (self.v[b.indices],)
            prev[kind] = terms[kind].reference_prev(*args)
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
        """End-of-step positions of fixed rows (N, 3) [m]: xᵗ, or :attr:`fixed_at`."""
        return self.x_prev if self.fixed_at is None else self.fixed_at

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

    def _attachment_terms(self, x: np.ndarray):
        """Soft attachments' terms at ``x`` (:meth:`SoftAttachments.terms`), or ``None`` without them."""
        if self.attachments is None or not self.attachments.count:
            return None
        return self.attachments.terms(x, self.x_prev, self.dt)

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
        """G split into ``inertia``, ``springs``, ``triangles``, ``bending``, ``tets``, ``aero``,
        ``contacts``, ``attachments`` [J]."""
        x = np.asarray(x, dtype=np.float64)
        d = (x - self.y)[self.free]
        terms = {"inertia": float(np.sum(0.5 * self.mass[self.free] / self.dt**2 * dot(d, d)))}
        for kind in ELEMENT_KINDS:
            terms[kind] = float(np.sum(self._terms(x, kind).energy)) if self.elements[kind].count else 0.0
        contact = self._contact_terms(x)
        terms["contacts"] = float(np.sum(contact[0])) if contact is not None else 0.0
        attachment = self._attachment_terms(x)
        terms["attachments"] = float(np.sum(attachment[0])) if attachment is not None else 0.0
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
            g += scatter_to_vertices(self.num_particles, indices, terms.gradient)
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
        attachment = self._attachment_terms(x)
        if attachment is not None:
            energy, gradient, _, size = attachment
            element_energy["attachments"] = energy
            g += self.attachments.scatter(self.num_particles, gradient)
            energy_scale += float(np.sum(np.abs(energy)))
            gradient_scale += self.attachments.scatter(self.num_particles, size)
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
            g += scatter_to_vertices(self.num_particles, self.elements[kind].indices, self._terms(x, kind).gradient)
        contact = self._contact_terms(x)
        if contact is not None:
            g += self.contacts.scatter(self.num_particles, contact[1])
        attachment = self._attachment_terms(x)
        if attachment is not None:
            g += self.attachments.scatter(self.num_particles, attachment[1])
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
        diagonal = self.mass / self.dt**2
        attachment = self._attachment_terms(x)
        if attachment is not None:
            diagonal = diagonal + self.attachments.scatter(self.num_particles, attachment[2])
        values[diag_slots] = diagonal[self.free][:, None] * np.eye(3).reshape(1, 9)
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
