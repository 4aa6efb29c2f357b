"""Step loops of the tests replayed from CPU graphs.

On the CPU most of a small scene's step is Warp's per-launch Python cost (argument packing, a few
tens of µs a launch, hundreds of launches a step), not the kernels. A step captured once
(``wp.ScopedCapture``, Warp's CPU capture records the launches and ``capture_launch`` replays them
in C++) runs the same kernels on the same arrays: the same bits as launching every step (checked
for every loop that uses it against its direct run), 2 to 12 times faster (the rod chain of
test_joints: 5.6 s -> 0.44 s). ``step()`` is graph-capturable by contract (no host reads or
allocations, no data-dependent host branches), so every test that replays its steps checks that too.
"""

import warp as wp


class GraphLoop:
    """``unit(a, b)`` — one step (or frame) from state ``a`` into ``b``, returning the pair in the
    order it leaves them, ``(b, a)`` after one step — run directly the first time (kernels load,
    solvers allocate what they allocate lazily), then replayed from a graph captured once per
    order of the two states."""

    def __init__(self, unit, s0, s1, device="cpu"):
        self.unit, self.s0, self.s1, self.device = unit, s0, s1, device
        self._graphs = None

    def run(self, n: int = 1) -> None:
        """Advance ``n`` units; ``s0`` is the current state afterwards."""
        for _ in range(n):
            if self._graphs is None:
                self.s0, self.s1 = self.unit(self.s0, self.s1)
                self._graphs = {}
                continue
            key = (id(self.s0), id(self.s1))
            if key not in self._graphs:
                with wp.ScopedCapture(device=self.device) as capture:
                    after = self.unit(self.s0, self.s1)
                self._graphs[key] = (capture.graph, after)
            graph, (self.s0, self.s1) = self._graphs[key]
            wp.capture_launch(graph)


def stepping(step, s0, s1, device="cpu") -> GraphLoop:
    """A :class:`GraphLoop` of ``step(a, b)`` (one step from ``a`` into ``b``), the states swapped after each."""

    def unit(a, b):
        step(a, b)
        return b, a

    return GraphLoop(unit, s0, s1, device)
