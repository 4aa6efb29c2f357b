"""Particle–shape contacts of the float64 reference step (:class:`ShapeContacts`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..energies.contact import reference_shape_contact_terms


def scatter_to_vertices(num: int, indices: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Σ of per-corner ``values`` (n, c, 3) onto vertices ``indices`` (n, c): an (num, 3) array."""
    flat = indices.reshape(-1)
    out = np.empty((num, 3))
    for axis in range(3):
        out[:, axis] = np.bincount(flat, weights=values[..., axis].reshape(-1), minlength=num)
    return out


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
    body: np.ndarray | None = None
    """(m,) the shape's body (−1: static), as the solver gathered it; ``None`` when unknown. The
    oracle of :mod:`.sensitivity` moves a kinematic body's contacts with its pose."""
    shape: np.ndarray | None = None
    """(m,) the contact's shape (Newton's ``soft_contact_shape`` of its record); ``None`` when unknown.
    With it the oracles recompute ke, kd, μ from the shapes' materials (:meth:`with_materials`)."""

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
        if data.feature.shape[0]:
            corners = data.feature.numpy().astype(np.int64)[slots]
            weights = data.weights.numpy().astype(np.float64)[slots]
        else:  # particle records only (no full-surface records came): (p, -1, -1) at weights (1, 0, 0)
            corners = np.stack([slots // cap, np.full_like(slots, -1), np.full_like(slots, -1)], axis=1)
            weights = np.tile(np.array([1.0, 0.0, 0.0]), (slots.size, 1))
        owner = corners[:, 0] == slots // cap  # an edge/face record once, at its first corner's slot
        slots, corners = slots[owner], corners[owner]
        weights = np.where(corners >= 0, weights[owner], 0.0)
        material = data.material.numpy().astype(np.float64)[slots]
        records = particles.contacts.shape_records
        shape = None
        if records is not None:
            shape = records.soft_contact_shape.numpy().astype(np.int64)[data.record.numpy()[slots]]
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
            body=data.body.numpy().astype(np.int64)[slots],
            shape=shape,
        )

    def with_materials(self, soft: tuple[float, float, float], ke, kd, mu) -> ShapeContacts:
        """A copy whose pair materials combine the particle side ``soft`` = (ke, kd, μ) of the model with
        the shapes' ``ke``, ``kd``, ``mu`` (per shape) as the solver's gather does: ½ (soft + shape) for
        k_c and k_d, √(soft · shape) for μ."""
        if self.shape is None:
            raise ValueError("ShapeContacts.with_materials needs each contact's shape (ShapeContacts.shape)")
        s = self.shape
        return dataclasses.replace(
            self, ke=0.5 * (soft[0] + ke[s]), kd=0.5 * (soft[1] + kd[s]), mu=np.sqrt(soft[2] * mu[s])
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
        return scatter_to_vertices(num, np.where(valid, self.corners, 0), self.weights[:, :, None] * values[:, None, :])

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


def box_closest_point(local: np.ndarray, half) -> tuple[np.ndarray, np.ndarray]:
    """(point, normal) (m, 3) on an origin-centred box of half extents ``half`` (3,) for points ``local``
    (m, 3) in its frame, as Newton's pipeline finds them: outside, the point clamped onto the box (its face,
    edge or corner) and the unit normal from it to the point; inside, the face of the largest |xᵢ| − hᵢ
    (the point projected on it) and its outward axis. float64, independent of the solver."""
    h = np.broadcast_to(np.asarray(half, dtype=np.float64), local.shape)
    q = np.abs(local) - h
    outside = (q > 0.0).any(axis=1)
    clamped = np.clip(local, -h, h)
    m, axis = np.arange(local.shape[0]), np.argmax(q, axis=1)
    face = local.copy()
    face[m, axis] = np.sign(local[m, axis]) * h[m, axis]
    out = local - clamped
    n_out = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    n_in = np.zeros_like(local)
    n_in[m, axis] = np.sign(local[m, axis])
    return np.where(outside[:, None], clamped, face), np.where(outside[:, None], n_out, n_in)


def redetect_on_boxes(contacts: ShapeContacts, x: np.ndarray, half, pose, twist: np.ndarray) -> ShapeContacts:
    """``contacts`` (particle records on box shapes centred on their kinematic bodies' origins) with each
    point, normal and surface velocity detected again (:func:`box_closest_point`, half extents ``half``)
    from the positions ``x`` (N, 3) and the bodies' ``pose`` ((B, 3) positions, (B, 3, 3) rotations,
    (B, 3) COMs) and ``twist`` (B, 6). The contact set is ``contacts``'."""
    if (contacts.corners[:, 1:] >= 0).any() or contacts.body is None or (contacts.body < 0).any():
        raise ValueError("redetect_on_boxes: particle records on bodies' boxes only")
    positions, rotations, coms = pose
    b = contacts.body
    R = rotations[b]
    local = np.einsum("mji,mj->mi", R, x[contacts.corners[:, 0]] - positions[b])  # Rᵀ (x − t)
    point_local, normal_local = box_closest_point(local, half)
    point = positions[b] + np.einsum("mij,mj->mi", R, point_local)
    normal = np.einsum("mij,mj->mi", R, normal_local)
    velocity = twist[b, :3] + np.cross(twist[b, 3:], point - coms[b])
    return dataclasses.replace(contacts, point=point, normal=normal, velocity=velocity)
