"""Newton's penetration-free self-contact bound (Divide-and-Truncate, DAT): opt-in, for the drop-in.

Newton's SolverVBD keeps self-contact penetration-free by truncating each particle's displacement
d = x − xᵗ since the detection (the step start here) after the initial guess and after every
color's solve:

* planar: for each detected vertex–triangle or edge–edge pair, at gap s at xᵗ with normal n
  (from the triangle / second edge towards the vertex / first edge), a plane divides the two
  sides, placed so that each side's share of s is in proportion to how far it moves towards the
  other (at least 5 % each, as Newton's); a corner whose approach (−n·d on the first side, n·d on
  the other) exceeds its clearance c to the plane gets the factor t = γ c / approach (the
  smallest over its pairs), d ← t d;
* isotropic: |d| ≤ ½ γ r_q, r_q the detection distance (``self_contact_margin``), so no particle
  outruns the detection.

So pairs never close more than γ of their gap per step, and the approach speed a stack of cloth
layers can build up, and store in its contacts, is bounded: without it the 10 sweeps of a step
do not stop a falling stack of 52 stiff cards (Newton's cloth_poker_cards), which then bounces
back up. The truncation gives up part of the approach each step (it is not an energy: the
step's result is no longer the minimizer of G), which is why newton_vbd's own self-contact keeps
it off (``VBDConfig.self_contact_dat = False``); Newton's ``particle_enable_self_contact`` turns it on,
with Newton's γ (``dat_conservative_bound_relaxation`` → ``VBDConfig.dat_relaxation``, default 0.85).
"""

import warp as wp

from .geometry import ee_signed_distance, vt_signed_distance
from .types import MODULE_OPTIONS, SelfContactData

wp.set_module_options(MODULE_OPTIONS)


MIN_SHARE = 0.05
"""Each side of a pair keeps at least this fraction of the gap (as Newton's DAT plane placement)."""


@wp.func
def _plane_offset(gap: float, approach_pos: float, approach_neg: float) -> float:
    """Distance of the division plane from the negative side's support: the gap split in proportion to
    how far each side moves towards the other (a side that stays or recedes gets the least share)."""
    share = float(0.5)
    total = approach_pos + approach_neg
    if total > 0.0:
        share = wp.clamp(approach_neg / total, MIN_SHARE, 1.0 - MIN_SHARE)
    return share * gap


@wp.func
def _truncate_corner(t_out: wp.array[float], v: int, clearance: float, approach: float, gamma: float):
    """Shrink vertex v's factor so that it stops short of the plane: ``clearance`` [m] its distance to the
    plane at xᵗ (negative: on the wrong side), ``approach`` [m] its displacement towards it."""
    if approach <= 0.0:
        return
    if clearance <= 0.0:
        wp.atomic_min(t_out, v, 0.0)
    elif approach > clearance:
        wp.atomic_min(t_out, v, gamma * clearance / approach)


@wp.kernel
def truncate_vertex_triangle(
    data: SelfContactData,
    gamma: float,
    # State in (xᵗ, the displacements since):
    x_ref: wp.array[wp.vec3],
    d: wp.array[wp.vec3],
    # Out:
    t_out: wp.array[float],
):
    slot = wp.tid()
    v = slot // data.vt_capacity
    if slot - v * data.vt_capacity >= wp.min(data.vt_count[v], data.vt_capacity):
        return
    tri = data.vt_triangle[slot]
    a = data.triangles[tri, 0]
    b = data.triangles[tri, 1]
    c = data.triangles[tri, 2]
    gap, n, w = vt_signed_distance(x_ref[v], x_ref[a], x_ref[b], x_ref[c], data.vt_side[slot])
    # n points from the triangle (negative side) to the vertex (positive side).
    support = w[0] * x_ref[a] + w[1] * x_ref[b] + w[2] * x_ref[c]
    approach_v = -wp.dot(n, d[v])
    approach_t = wp.max(wp.max(wp.dot(n, d[a]), wp.dot(n, d[b])), wp.max(wp.dot(n, d[c]), 0.0))
    plane = support + _plane_offset(wp.max(gap, 0.0), wp.max(approach_v, 0.0), approach_t) * n
    _truncate_corner(t_out, v, wp.dot(n, x_ref[v] - plane), approach_v, gamma)
    _truncate_corner(t_out, a, wp.dot(n, plane - x_ref[a]), wp.dot(n, d[a]), gamma)
    _truncate_corner(t_out, b, wp.dot(n, plane - x_ref[b]), wp.dot(n, d[b]), gamma)
    _truncate_corner(t_out, c, wp.dot(n, plane - x_ref[c]), wp.dot(n, d[c]), gamma)


@wp.kernel
def truncate_edge_edge(
    data: SelfContactData,
    gamma: float,
    # State in:
    x_ref: wp.array[wp.vec3],
    d: wp.array[wp.vec3],
    # Out:
    t_out: wp.array[float],
):
    slot = wp.tid()
    e = slot // data.ee_capacity
    if slot - e * data.ee_capacity >= wp.min(data.ee_count[e], data.ee_capacity):
        return
    f = data.ee_edge[slot]
    p0 = data.edges[e, 0]
    p1 = data.edges[e, 1]
    q0 = data.edges[f, 0]
    q1 = data.edges[f, 1]
    gap, n, st = ee_signed_distance(x_ref[p0], x_ref[p1], x_ref[q0], x_ref[q1], data.ee_side[slot])
    # n points from edge q (negative side) to edge p (positive side).
    support = x_ref[q0] + st[1] * (x_ref[q1] - x_ref[q0])
    approach_p = wp.max(wp.max(-wp.dot(n, d[p0]), -wp.dot(n, d[p1])), 0.0)
    approach_q = wp.max(wp.max(wp.dot(n, d[q0]), wp.dot(n, d[q1])), 0.0)
    plane = support + _plane_offset(wp.max(gap, 0.0), approach_p, approach_q) * n
    _truncate_corner(t_out, p0, wp.dot(n, x_ref[p0] - plane), -wp.dot(n, d[p0]), gamma)
    _truncate_corner(t_out, p1, wp.dot(n, x_ref[p1] - plane), -wp.dot(n, d[p1]), gamma)
    _truncate_corner(t_out, q0, wp.dot(n, plane - x_ref[q0]), wp.dot(n, d[q0]), gamma)
    _truncate_corner(t_out, q1, wp.dot(n, plane - x_ref[q1]), wp.dot(n, d[q1]), gamma)


@wp.func
def _bounded(t: float, d: wp.vec3, max_displacement: float):
    """(t d cut to length ``max_displacement``, whether either changed d)."""
    di = d
    changed = False
    if t < 1.0:
        di = t * di
        changed = True
    length = wp.length(di)
    if length > max_displacement:
        di = di * (max_displacement / length)
        changed = True
    return di, changed


@wp.kernel
def apply_truncation(
    x_ref: wp.array[wp.vec3],
    max_displacement: float,
    # In / out:
    t: wp.array[float],
    x: wp.array[wp.vec3],
    d: wp.array[wp.vec3],
):
    """d ← t d, then |d| ≤ max_displacement; x = xᵗ + d; t reset to 1 for the next pass."""
    i = wp.tid()
    di, changed = _bounded(t[i], d[i], max_displacement)
    t[i] = 1.0
    if changed:  # untouched entries keep their bits
        d[i] = di
        x[i] = x_ref[i] + di


@wp.kernel
def displacement_since(d: wp.array[wp.vec3], d_ref: wp.array[wp.vec3], d_out: wp.array[wp.vec3]):
    """d_out = d − d_ref: the displacement since the reference x⁽⁰⁾ = xᵗ + d_ref."""
    i = wp.tid()
    d_out[i] = d[i] - d_ref[i]


@wp.kernel
def apply_truncation_since(
    x_start: wp.array[wp.vec3],
    d_ref: wp.array[wp.vec3],
    max_displacement: float,
    # In / out:
    t: wp.array[float],
    d_rel: wp.array[wp.vec3],
    x: wp.array[wp.vec3],
    d: wp.array[wp.vec3],
):
    """:func:`apply_truncation` on d_rel = d − d_ref, the motion since the reference: d = d_ref + t d_rel
    (at most max_displacement from the reference), x = xᵗ + d."""
    i = wp.tid()
    di, changed = _bounded(t[i], d_rel[i], max_displacement)
    t[i] = 1.0
    if changed:
        d[i] = d_ref[i] + di
        x[i] = x_start[i] + d[i]


class SelfContactTruncation:
    """The DAT bound of one particle system: ``apply`` after the initial guess (against the step
    start xᵗ), ``rebase`` at the initial guess x⁽⁰⁾, then ``apply_since_rebase`` after each update of
    the iterate (against x⁽⁰⁾).

    The two references are Newton's default self-contact schedule (``PRE_POST_INIT``): it detects
    at xᵗ and again at x⁽⁰⁾ and resets its DAT reference there, so the sweeps may move a particle
    ½ γ r_q from x⁽⁰⁾ (a step at most γ r_q from xᵗ) and close γ of the gaps left at x⁽⁰⁾. With one
    reference at xᵗ, a stack of Newton's cards falling back onto itself after its first bounce
    landed at no more than ½ γ r_q / h = 0.77 m/s, Newton's at up to 1.1 m/s."""

    def __init__(self, surface, gamma: float, query_radius: float, particle_count: int, device):
        self.surface, self.gamma, self.device = surface, float(gamma), device
        self.max_displacement = 0.5 * self.gamma * float(query_radius)
        self.t = wp.ones(particle_count, dtype=float, device=device)
        self.x_ref = wp.zeros(particle_count, dtype=wp.vec3, device=device)  # x⁽⁰⁾
        self.d_ref = wp.zeros(particle_count, dtype=wp.vec3, device=device)  # x⁽⁰⁾ − xᵗ
        self.d_rel = wp.zeros(particle_count, dtype=wp.vec3, device=device)  # x − x⁽⁰⁾

    def rebase(self, x: wp.array, d: wp.array) -> None:
        """Take the iterate ``x`` (displacement ``d`` since xᵗ) as the reference of the sweeps' bound."""
        wp.copy(self.x_ref, x)
        wp.copy(self.d_ref, d)

    def apply_since_rebase(self, x_start: wp.array, x: wp.array, d: wp.array) -> None:
        """Truncate the motion since the reference x⁽⁰⁾ (``rebase``) against the detected pairs, at
        their gaps at x⁽⁰⁾; ``d`` (= x − xᵗ) and ``x`` are updated."""
        data, device = self.surface.data, self.device
        wp.launch(displacement_since, dim=x.shape[0], inputs=[d, self.d_ref], outputs=[self.d_rel], device=device)
        self._planar(data, self.x_ref, self.d_rel)
        wp.launch(
            apply_truncation_since,
            dim=x.shape[0],
            inputs=[x_start, self.d_ref, self.max_displacement],
            outputs=[self.t, self.d_rel, x, d],
            device=device,
        )

    def apply(self, x_ref: wp.array, x: wp.array, d: wp.array) -> None:
        """Truncate the displacements ``d = x − x_ref`` (and ``x``) against the detected pairs."""
        data, device = self.surface.data, self.device
        self._planar(data, x_ref, d)
        wp.launch(
            apply_truncation,
            dim=x.shape[0],
            inputs=[x_ref, self.max_displacement],
            outputs=[self.t, x, d],
            device=device,
        )

    def _planar(self, data, x_ref: wp.array, d: wp.array) -> None:
        """Each detected pair's factors t (smallest over a vertex's pairs) for the motion ``d`` from ``x_ref``."""
        device = self.device
        wp.launch(
            truncate_vertex_triangle,
            dim=data.vt_triangle.shape[0],
            inputs=[data, self.gamma, x_ref, d],
            outputs=[self.t],
            device=device,
        )
        wp.launch(
            truncate_edge_edge,
            dim=data.ee_edge.shape[0],
            inputs=[data, self.gamma, x_ref, d],
            outputs=[self.t],
            device=device,
        )
