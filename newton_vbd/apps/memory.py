"""Where a solver's device memory goes: its arrays by purpose, and the allocation growth of a run.

Two measures, both of allocation sizes (exact on the CPU, no GPU needed):

* :func:`solver_arrays`: every ``wp.array`` reachable from a solver object (attributes, lists,
  dicts, ``wp.struct`` fields) that owns its memory and is not the model's, each with the
  purpose :data:`PURPOSES` gives its attribute path; :func:`by_purpose` sums them.
* :func:`allocation_growth`: what ``benchmarks/gpu_speed.py`` reports as a solver's memory: the
  bytes allocated and still live over the solver's construction, a ``CollisionPipeline`` with
  its ``Contacts``, two states and two steps (the pool's growth on CUDA, a counting allocator on
  the CPU). It includes the pipeline and the states, which both solvers need alike.

Used by ``benchmarks/memory.py`` and ``tests/test_memory.py``; the solver never imports it.
"""

from __future__ import annotations

import contextlib
import gc
import re
from collections.abc import Iterator
from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from ..types import SweepStage

PURPOSES: tuple[tuple[str, str], ...] = (
    # ours (newton_vbd.SolverVBD): attribute paths from the solver
    (r"^\.body_particle_contact_overflow_max$", "contact counts"),
    (r"\.particles\.contacts\.(data\.shapes\.color|_colors)$", "coloring"),
    (r"\.particles\.contacts\.data\.shapes\.", "particle–shape contact slots"),
    (r"\.particles\.contacts\.(data\.surface|surface)\b", "self-contact"),
    (r"\.particles\.contacts\.data\.attachments\.", "attachments"),
    (r"\.particles\.contacts\.", "contact counts"),
    (r"\.particles\.elements\.\w+_adj\.sliced_", "adjacency (sliced)"),
    (r"\.particles\.elements\.\w+_adj\.", "adjacency"),
    (r"\.particles\.elements\.(tets|springs)\.records$", "packed element records"),
    (r"\.particles\.elements\.", "per-element caches"),
    (r"\.particles\.color_groups", "coloring"),
    (r"\.particles\.(record|iterating|used)$", "convergence record"),
    (r"\.particles\.coarse\.", "coarse levels"),
    (r"\.particles\.split\.", "split block solve"),
    (r"\.particles\.truncation\.|\.dat\.", "truncation"),
    (r"\.particles\._d_cheb", "acceleration"),
    (r"\.particles\.", "per-vertex step state"),
    (r"\.adjoint\.", "adjoint"),
    (r"\.adaptive\.", "adaptive substeps"),
    (r"\.rigid\.", "rigid bodies"),
    (r"\.coupling\.", "soft–rigid coupling"),
    # Newton's SolverVBD
    (r"\.particle_adjacency\.", "adjacency"),
    (r"\._particle_contact_|\.body_particle_contact_", "particle–shape contact slots"),
    (r"\.particle_(hessians|forces)$", "per-vertex scratch"),
    (
        r"\.(truncation_ts|particle_conservative_bounds|pos_prev_collision_detection|particle_displacements)$",
        "truncation",
    ),
    (r"\.(inertia|particle_q_prev|_coupling_particle_q_prev_snapshot)$", "per-vertex step state"),
    (r"\.(body_|joint_|_body_|_rigid_|_prev_contact_|_mimic_)", "rigid bodies"),
    (r"\.(trimesh_collision|_attachment_)", "self-contact"),
)
"""(regular expression on the attribute path, purpose): the first that matches names an array's purpose."""

OTHER = "other"

_SKIP = (
    newton.Model,
    newton.State,
    newton.Control,
    newton.Contacts,
    newton.CollisionPipeline,
    SweepStage.instance_type,
)
"""Objects a solver refers to but does not own: their arrays are the user's or the pipeline's (the
sweeps' stage: views of the model's, the states' and arrays the solver holds under their own names)."""


@dataclass(frozen=True)
class ArrayUse:
    path: str
    """Attribute path from the solver, e.g. ``.particles.contacts.data.shapes.point``."""
    nbytes: int
    """The allocation's size (``wp.array.capacity``)."""
    purpose: str


def purpose_of(path: str) -> str:
    for pattern, purpose in PURPOSES:
        if re.search(pattern, path):
            return purpose
    return OTHER


def _reachable_arrays(root, skip: tuple[type, ...] = ()) -> Iterator[tuple[str, wp.array]]:
    """(path, array) of every ``wp.array`` reachable from ``root``, depth first, each object once."""
    seen, stack = set(), [(root, "")]
    while stack:
        obj, path = stack.pop()
        if id(obj) in seen or obj is None:
            continue
        seen.add(id(obj))
        if isinstance(obj, wp.array):
            yield path, obj
            continue
        if isinstance(obj, skip) or isinstance(obj, (str, bytes, int, float, bool, type, np.ndarray)):
            continue
        if isinstance(obj, dict):
            stack += [(v, f"{path}[{k!r}]") for k, v in obj.items()]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack += [(v, f"{path}[{i}]") for i, v in enumerate(obj)]
        elif hasattr(obj, "_cls") and hasattr(obj._cls, "vars"):  # a wp.struct instance
            stack += [(getattr(obj, name), f"{path}.{name}") for name in obj._cls.vars]
        elif hasattr(obj, "__dict__") and not (type(obj).__module__ or "").startswith("warp"):
            stack += [(v, f"{path}.{k}") for k, v in vars(obj).items()]


def _owned_ptrs(root) -> set[int]:
    return {a.ptr for _, a in _reachable_arrays(root) if a.ptr is not None and a.deleter is not None}


def solver_arrays(solver, model: newton.Model | None = None) -> list[ArrayUse]:
    """The arrays ``solver`` holds that own their memory, not counting the model's (views of
    ``model.*`` arrays and what the model holds, e.g. Newton's ``soft_mesh_adjacency_device``)."""
    model = model if model is not None else solver.model
    models = _owned_ptrs(model)
    out, seen = [], set()
    for path, a in _reachable_arrays(solver, _SKIP):
        if a.ptr is None or a.deleter is None or a.ptr in models or a.ptr in seen:
            continue
        seen.add(a.ptr)
        out.append(ArrayUse(path, int(a.capacity), purpose_of(path)))
    return out


def model_held_adjacency(model: newton.Model) -> int:
    """Bytes of the per-vertex adjacency ``ModelBuilder.finalize`` builds on the model for Newton's
    SolverVBD (``model.soft_mesh_adjacency_device``): Newton's solver reads it, ours does not."""
    adjacency = getattr(model, "soft_mesh_adjacency_device", None)
    return sum(int(a.capacity) for _, a in _reachable_arrays(adjacency) if a.deleter is not None)


def by_purpose(arrays: list[ArrayUse]) -> dict[str, int]:
    """Bytes per purpose, largest first."""
    sums: dict[str, int] = {}
    for a in arrays:
        sums[a.purpose] = sums.get(a.purpose, 0) + a.nbytes
    return dict(sorted(sums.items(), key=lambda kv: -kv[1]))


class _CountingAllocator:
    """Wraps a CPU device's allocator to count live bytes (Warp's CPU device has no pool statistics)."""

    def __init__(self, inner):
        self.inner, self.live = inner, 0
        self.deallocate_requires_context_guard = inner.deallocate_requires_context_guard
        self.memory_kind = inner.memory_kind

    def allocate(self, size_in_bytes: int) -> int:
        ptr = self.inner.allocate(size_in_bytes)
        self.live += size_in_bytes
        return ptr

    def deallocate(self, ptr: int, size_in_bytes: int) -> None:
        self.live -= size_in_bytes
        self.inner.deallocate(ptr, size_in_bytes)


@contextlib.contextmanager
def live_bytes(device) -> Iterator:
    """A callable returning the bytes live on ``device`` (CUDA: the mempool's use; CPU: counted
    from entry into the block)."""
    device = wp.get_device(device)
    if device.is_cuda:
        yield lambda: int(wp.get_mempool_used_mem_current(device))
        return
    counting = _CountingAllocator(device.default_allocator)
    device.default_allocator = counting
    try:
        yield lambda: counting.live
    finally:
        device.default_allocator = counting.inner  # arrays made inside keep counting's deleter: harmless


def allocation_growth(make_solver, model: newton.Model, dt: float, collide: bool, steps: int = 2) -> tuple[int, object]:
    """(bytes, solver): the live allocation growth of ``benchmarks/gpu_speed.py``'s measure over
    ``make_solver(model)``, a ``CollisionPipeline`` and its ``Contacts`` (with ``collide``), two
    states, a control and ``steps`` steps."""
    device = model.device
    gc.collect()
    wp.synchronize_device(device)
    with live_bytes(device) as live:
        before = live()
        solver = make_solver(model)
        pipeline = newton.CollisionPipeline(model) if collide else None
        contacts = pipeline.contacts() if collide else None
        s0, s1, control = model.state(), model.state(), model.control()
        if collide:
            pipeline.collide(s0, contacts)
        for _ in range(steps):
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0
        wp.synchronize_device(device)
        return live() - before, solver
