"""Headless PNG pictures of a Newton model's state with matplotlib (no GPU, no display).

Draws what a model simulates: the triangles of cloth and of soft-body surfaces (a tet model
without surface triangles gets its boundary faces), springs as lines, free particles as dots,
and collision shapes (box, sphere, capsule, cylinder, mesh, ground plane) at their poses.
Flat shading from one light; z is up (Newton's default up axis).

    frame = render.Frame.capture(model, state, time=t)
    render.save_frame(model, frame, "out/last.png")
    render.save_frames(model, [f0, f1, f2, f3], "out/frames.png")

PNG files are written atomically (a temporary file renamed into place).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import newton
import numpy as np

from .files import write_atomically

_LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
_DEFORMABLE_COLOR = np.array([0.30, 0.55, 0.85])
_SHAPE_COLOR = np.array([0.80, 0.55, 0.30])
_GROUND_COLOR = np.array([0.85, 0.85, 0.85])
_VIEW = {"elev": 20.0, "azim": -60.0}


@dataclass
class Frame:
    """Host copies of the positions a picture needs, taken at one simulation time [s]."""

    time: float
    particle_q: np.ndarray  # (n, 3) [m]
    body_q: np.ndarray  # (b, 7) position + quaternion (x, y, z, w)
    triangle_mask: np.ndarray | None = None  # triangles to draw (e.g. the untorn ones); None = all

    @classmethod
    def capture(cls, model, state, time: float = 0.0, triangle_mask: np.ndarray | None = None) -> Frame:
        q = state.particle_q.numpy().copy() if model.particle_count else np.zeros((0, 3))
        body_q = state.body_q.numpy().copy() if model.body_count else np.zeros((0, 7))
        return cls(float(time), q, body_q, triangle_mask)


# ---------------------------------------------------------------- geometry


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate points ``v`` (n, 3) by the unit quaternion ``q`` = (x, y, z, w)."""
    u, w = np.asarray(q[:3], dtype=np.float64), float(q[3])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _transform(xform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return _quat_rotate(xform[3:7], points) + xform[:3]


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ∘ b for transforms stored as (p, q)."""
    p = _transform(a, b[None, :3])[0]
    x1, y1, z1, w1 = a[3:7]
    x2, y2, z2, w2 = b[3:7]
    q = np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )
    return np.concatenate([p, q])


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return corners, np.array(tris)


def _lathe(profile: np.ndarray, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z of a (radius, z) profile, as triangles."""
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    rings = len(profile)
    verts = np.array([[r * np.cos(a), r * np.sin(a), z] for r, z in profile for a in angles])
    tris = []
    for i in range(rings - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            tris += [(a, b, d), (a, d, c)]
    return verts, np.array(tris)


def _sphere_profile(radius: float, z0: float, z1: float, lower: bool, n: int = 5) -> list[tuple[float, float]]:
    angles = np.linspace(-0.5 * np.pi, 0.0, n) if lower else np.linspace(0.0, 0.5 * np.pi, n)
    return [(radius * np.cos(a), (z0 if lower else z1) + radius * np.sin(a)) for a in angles]


def _shape_mesh(model, s: int, geo: int, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Local-frame triangles of shape ``s`` of type ``geo``; ``None`` for kinds not drawn."""
    if geo == newton.GeoType.BOX:
        return _box(scale)
    if geo == newton.GeoType.SPHERE:
        r = scale[0]
        return _lathe(np.array(_sphere_profile(r, 0.0, 0.0, True) + _sphere_profile(r, 0.0, 0.0, False)[1:]))
    if geo == newton.GeoType.CAPSULE:
        r, h = scale[0], scale[1]
        return _lathe(np.array(_sphere_profile(r, -h, h, True) + _sphere_profile(r, -h, h, False)))
    if geo == newton.GeoType.CYLINDER:
        r, h = scale[0], scale[1]
        return _lathe(np.array([(1e-6, -h), (r, -h), (r, h), (1e-6, h)]))
    if geo in (newton.GeoType.MESH, newton.GeoType.CONVEX_MESH):
        src = model.shape_source[s]
        if src is None:
            return None
        return np.asarray(src.vertices, dtype=np.float64) * scale, np.asarray(src.indices, dtype=np.int64).reshape(
            -1, 3
        )
    return None


def _surface_of_tets(tets: np.ndarray) -> np.ndarray:
    faces = np.concatenate([tets[:, [0, 2, 1]], tets[:, [0, 1, 3]], tets[:, [0, 3, 2]], tets[:, [1, 2, 3]]])
    keys = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.reshape(-1)] == 1]


@dataclass
class _Scene:
    """Triangles (world frame), lines and points of one frame, plus the ground height if any."""

    triangles: list[tuple[np.ndarray, np.ndarray]]  # (vertices (n, 3, 3), base color)
    lines: np.ndarray  # (m, 2, 3)
    points: np.ndarray  # (k, 3)
    ground: list[np.ndarray]  # plane transforms


def _scene(model, frame: Frame) -> _Scene:
    q = frame.particle_q
    triangles, lines, points, ground = [], np.zeros((0, 2, 3)), np.zeros((0, 3)), []
    used = np.zeros(len(q), dtype=bool)
    if model.tri_count:
        tris = model.tri_indices.numpy().reshape(-1, 3)
        if frame.triangle_mask is not None:
            tris = tris[np.asarray(frame.triangle_mask, dtype=bool)]
        triangles.append((q[tris], _DEFORMABLE_COLOR))
        used[tris.reshape(-1)] = True
    if model.tet_count:
        tets = model.tet_indices.numpy().reshape(-1, 4)
        if not model.tri_count:
            triangles.append((q[_surface_of_tets(tets)], _DEFORMABLE_COLOR))
        used[tets.reshape(-1)] = True
    if model.spring_count:
        springs = model.spring_indices.numpy().reshape(-1, 2)
        lines = q[springs]
        used[springs.reshape(-1)] = True
    points = q[~used]
    if model.shape_count:
        bodies = model.shape_body.numpy()
        xforms = model.shape_transform.numpy().astype(np.float64)
        flags = model.shape_flags.numpy()
        types = model.shape_type.numpy()
        scales = model.shape_scale.numpy().astype(np.float64)
        visible = int(newton.ShapeFlags.VISIBLE)
        for s in range(model.shape_count):
            if not flags[s] & visible and int(types[s]) != newton.GeoType.PLANE:
                continue  # collision-only twin of a visual shape, or a site
            world = xforms[s] if bodies[s] < 0 else _compose(frame.body_q[bodies[s]].astype(np.float64), xforms[s])
            if int(types[s]) == newton.GeoType.PLANE:
                ground.append(world)
                continue
            mesh = _shape_mesh(model, s, int(types[s]), scales[s])
            if mesh is not None:
                verts, tris = mesh
                triangles.append((_transform(world, verts)[tris], _SHAPE_COLOR))
    return _Scene(triangles, lines, points, ground)


def _bounds(scene: _Scene) -> tuple[np.ndarray, np.ndarray]:
    # Loose particles (e.g. shed by tearing) frame the picture only when nothing else is drawn.
    pts = [t.reshape(-1, 3) for t, _ in scene.triangles] + [scene.lines.reshape(-1, 3)]
    if not any(len(p) for p in pts):
        pts = [scene.points]
    pts = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 3))
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        pts = np.zeros((1, 3))
    return pts.min(axis=0), pts.max(axis=0)


def _shade(tris: np.ndarray, color: np.ndarray) -> np.ndarray:
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    intensity = 0.45 + 0.55 * np.abs(n @ _LIGHT)  # two-sided: cloth has no inside
    return np.clip(intensity[:, None] * color[None, :], 0.0, 1.0)


def _ground_tiles(z: float, center: np.ndarray, half: float, tiles: int = 12) -> np.ndarray:
    """A square of the ground plane under the scene, as triangles, so depth sorting works per tile."""
    edges = np.linspace(-half, half, tiles + 1)
    out = []
    for x0, x1 in itertools.pairwise(edges):
        for y0, y1 in itertools.pairwise(edges):
            a, b, c, d = (x0, y0), (x1, y0), (x1, y1), (x0, y1)
            out += [(a, b, c), (a, c, d)]
    tris = np.array(out, dtype=np.float64) + center[:2]
    return np.concatenate([tris, np.full(tris.shape[:2] + (1,), z)], axis=2)


def _draw(ax, model, frame: Frame, lo: np.ndarray, hi: np.ndarray, title: str | None) -> None:
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    scene = _scene(model, frame)
    center, half = 0.5 * (lo + hi), 0.5 * max(float(np.max(hi - lo)), 1e-3) * 1.05
    # One collection for every polygon: matplotlib depth-sorts within a collection, not across.
    polys, colors, edges = [], [], []
    for plane in scene.ground:
        if lo[2] - half <= plane[2] <= hi[2] + half:
            tiles = _ground_tiles(plane[2], center, half)
            polys.append(tiles)
            colors.append(np.tile(_GROUND_COLOR, (len(tiles), 1)))
            edges.append(np.zeros((len(tiles), 4)))
    for tris, color in scene.triangles:
        tris = tris[np.isfinite(tris).all(axis=(1, 2))]
        if len(tris):
            polys.append(tris)
            colors.append(_shade(tris, color))
            edges.append(np.tile([0.0, 0.0, 0.0, 0.15], (len(tris), 1)))
    if polys:
        ax.add_collection3d(
            Poly3DCollection(
                np.concatenate(polys),
                facecolors=np.concatenate(colors),
                edgecolors=np.concatenate(edges),
                linewidths=0.2,
            )
        )
    if len(scene.lines):
        ax.add_collection3d(Line3DCollection(scene.lines, colors=[_DEFORMABLE_COLOR], linewidths=1.5))
    if len(scene.points):
        ax.scatter(*scene.points.T, s=4, color=_DEFORMABLE_COLOR, depthshade=False)
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_zlim(center[2] - half, center[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.view_init(**_VIEW)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)


def _figure_bounds(model, frames: list[Frame]) -> tuple[np.ndarray, np.ndarray]:
    lows, highs = zip(*(_bounds(_scene(model, f)) for f in frames))
    return np.min(lows, axis=0), np.max(highs, axis=0)


def _save(fig, path) -> Path:
    return write_atomically(path, lambda f: fig.savefig(f, format="png", dpi=100))


def save_frame(model, frame: Frame, path, title: str | None = None) -> Path:
    """Write one frame as a PNG picture to ``path`` (atomically)."""
    return save_frames(model, [frame], path, [title or f"t = {frame.time:.2f} s"])


def save_frames(model, frames: list[Frame], path, titles: list[str] | None = None) -> Path:
    """Write ``frames`` side by side, on shared axes, as one PNG picture (atomically)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    if not frames:
        raise ValueError("save_frames needs at least one frame")
    titles = titles or [f"t = {f.time:.2f} s" for f in frames]
    fig = Figure(figsize=(3.2 * len(frames), 3.4))
    lo, hi = _figure_bounds(model, frames)
    for k, (frame, title) in enumerate(zip(frames, titles)):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        _draw(ax, model, frame, lo, hi, title)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.92, wspace=0.0)
    return _save(fig, path)
