"""Per-step coloring of the body graph on the device (Jones–Plassmann, largest degree first).

Two solved bodies that share a contact or a joint must not be solved in one parallel launch.
Contacts change every step, so the graph ``edges`` (joint edges fixed at construction, contact
edges rewritten by :func:`newton_vbd.rigid.contacts.prepare_contacts`) is colored every step
with a fixed number of launches, so a step stays graph-capturable:

* priority of a body: (degree, hash of its index, index), compared lexicographically;
* each round colors every uncolored body whose uncolored neighbours all have lower priority,
  with the smallest color no colored neighbour has (a 32-bit mask per body). Two bodies
  colored in one round are never adjacent, so the coloring is proper.

Bodies left uncolored after the last round, or whose neighbours already use every color, get
the color ``SERIAL = max_colors``, which the solver sweeps with one thread, body after body:
still a Gauss–Seidel step, so the result is correct whatever the graph.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

UNSOLVED = -2  # static, kinematic or massless: never solved, never colored
UNCOLORED = -1


@wp.func
def _higher_priority(u: int, v: int, degree: wp.array[wp.int32]) -> bool:
    du = degree[u]
    dv = degree[v]
    if du != dv:
        return du > dv
    hu = wp.randi(wp.rand_init(7919, u))
    hv = wp.randi(wp.rand_init(7919, v))
    if hu != hv:
        return hu > hv
    return u > v


@wp.kernel
def _reset(
    body_solved: wp.array[wp.int32],
    color_out: wp.array[wp.int32],
    forbidden_out: wp.array[wp.int32],
    candidate_out: wp.array[wp.int32],
    degree_out: wp.array[wp.int32],
):
    b = wp.tid()
    color = UNCOLORED
    if body_solved[b] == 0:
        color = UNSOLVED
    color_out[b] = color
    forbidden_out[b] = 0
    candidate_out[b] = 1
    degree_out[b] = 0


@wp.kernel
def _count_degree(edges: wp.array[wp.vec2i], degree: wp.array[wp.int32]):
    e = edges[wp.tid()]
    if e[0] >= 0:
        wp.atomic_add(degree, e[0], 1)
        wp.atomic_add(degree, e[1], 1)


@wp.kernel
def _scan_edges(
    max_colors: int,
    edges: wp.array[wp.vec2i],
    degree: wp.array[wp.int32],
    color: wp.array[wp.int32],
    forbidden: wp.array[wp.int32],
    candidate: wp.array[wp.int32],
):
    """Per edge: the lower-priority end of two uncolored bodies waits; a colored end forbids its color.

    The serial color forbids nothing: it is swept after every parallel color."""
    e = edges[wp.tid()]
    u = e[0]
    v = e[1]
    if u < 0:
        return
    cu = color[u]
    cv = color[v]
    if cu == UNCOLORED and cv == UNCOLORED:
        if _higher_priority(u, v, degree):
            candidate[v] = 0
        else:
            candidate[u] = 0
    elif cv == UNCOLORED and cu >= 0 and cu < max_colors:
        wp.atomic_or(forbidden, v, 1 << cu)
    elif cu == UNCOLORED and cv >= 0 and cv < max_colors:
        wp.atomic_or(forbidden, u, 1 << cv)


@wp.kernel
def _assign(
    max_colors: int,
    round: int,
    last_round: int,
    color: wp.array[wp.int32],
    forbidden: wp.array[wp.int32],
    candidate: wp.array[wp.int32],
    pending: wp.array[wp.int32],  # [rounds]: bodies left uncolored after each round
):
    b = wp.tid()
    if color[b] != UNCOLORED:
        return
    if candidate[b] != 0:
        mask = forbidden[b]
        chosen = max_colors  # SERIAL unless a free color is found
        for c in range(max_colors):
            if chosen == max_colors and (mask & (1 << c)) == 0:
                chosen = c
        color[b] = chosen
    elif last_round != 0:
        color[b] = max_colors
    else:
        wp.atomic_add(pending, round, 1)
    candidate[b] = 1


@wp.kernel
def _report(max_colors: int, color: wp.array[wp.int32], report: wp.array[wp.int32]):
    """report[0] = colors used by the parallel sweep, report[1] = bodies in the serial color;
    report[2], report[3]: their maxima over all steps since construction."""
    b = wp.tid()
    c = color[b]
    if c >= 0 and c < max_colors:
        wp.atomic_max(report, 0, c + 1)
        wp.atomic_max(report, 2, c + 1)
    elif c == max_colors:
        wp.atomic_add(report, 1, 1)


@wp.kernel
def _report_serial_max(report: wp.array[wp.int32], used: wp.array[wp.int32]):
    """report[3]; used[c] = 1 for each parallel color c this step uses (they are 0 … report[0] − 1: each
    body takes the smallest color free among its neighbours)."""
    report[3] = wp.max(report[3], report[1])
    for c in range(used.shape[0]):
        used[c] = wp.where(c < report[0], 1, 0)


class BodyColoring:
    """Device buffers and launches of the per-step body coloring; see the module docstring."""

    def __init__(
        self, body_solved: wp.array, static_edges: np.ndarray, contact_capacity: int, max_colors: int, rounds: int
    ):
        device = body_solved.device
        n = body_solved.shape[0]
        self.max_colors = max_colors
        self.serial = max_colors
        self.rounds = rounds
        self.static_edge_count = len(static_edges)
        self._body_solved = body_solved
        self.color = wp.full(n, UNSOLVED, dtype=wp.int32, device=device)
        self._forbidden = wp.zeros(n, dtype=wp.int32, device=device)
        self._candidate = wp.zeros(n, dtype=wp.int32, device=device)
        self._degree = wp.zeros(n, dtype=wp.int32, device=device)
        self.report = wp.zeros(4, dtype=wp.int32, device=device)
        self.used = wp.zeros(max_colors, dtype=wp.int32, device=device)  # by parallel color: used this step
        self._pending = wp.zeros(rounds, dtype=wp.int32, device=device)
        # On the CPU, rounds after the one that colored every body, and the sweeps' launches of colors
        # no body has, are skipped on the device (wp.capture_if: a host read there, a conditional node of
        # a CPU graph): a step of bodies that touch nothing launches one color, not max_colors.
        self.conditional = device.is_cpu
        edges = np.full((self.static_edge_count + contact_capacity, 2), -1, np.int32)
        edges[: self.static_edge_count] = static_edges
        self.edges = wp.array(edges, dtype=wp.vec2i, device=device)

    def color_bodies(self) -> None:
        """Color the current graph (``edges`` as written for this step); launches only."""
        n, device = self.color.shape[0], self.color.device
        if n == 0:
            return
        wp.launch(
            _reset,
            dim=n,
            inputs=[self._body_solved],
            outputs=[self.color, self._forbidden, self._candidate, self._degree],
            device=device,
        )
        m = self.edges.shape[0]
        if m:
            wp.launch(_count_degree, dim=m, inputs=[self.edges], outputs=[self._degree], device=device)
        self._pending.zero_()
        for r in range(self.rounds):
            if r and self.conditional:  # a round only while some body is left
                wp.capture_if(self._pending[r - 1 : r], on_true=self._round, r=r)
            else:
                self._round(r)
        self.report[0:2].zero_()
        wp.launch(_report, dim=n, inputs=[self.max_colors, self.color], outputs=[self.report], device=device)
        wp.launch(_report_serial_max, dim=1, inputs=[], outputs=[self.report, self.used], device=device)

    def _round(self, r: int) -> None:
        n, m, device = self.color.shape[0], self.edges.shape[0], self.color.device
        if m:
            wp.launch(
                _scan_edges,
                dim=m,
                inputs=[self.max_colors, self.edges, self._degree],
                outputs=[self.color, self._forbidden, self._candidate],
                device=device,
            )
        wp.launch(
            _assign,
            dim=n,
            inputs=[self.max_colors, r, int(r == self.rounds - 1)],
            outputs=[self.color, self._forbidden, self._candidate, self._pending],
            device=device,
        )
