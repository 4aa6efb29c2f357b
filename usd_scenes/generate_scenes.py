"""Regenerate the shipped .usda scenes of this directory (a maintenance tool; the .usda files are the source).

    python usd_scenes/generate_scenes.py            # rewrites every scene next to this file
    python usd_scenes/generate_scenes.py beam       # only the named ones

Meshes come from Newton's own grid builders (``add_soft_grid`` tets), written as plain USD:
UsdGeom.TetMesh / Mesh prims with the UsdPhysics deformable schemas Newton's ``add_usd``
reads, UsdPhysics colliders and rigid bodies, and the ``newton_vbd:*`` solver settings on the
PhysicsScene prim. SI units (metersPerUnit = kilogramsPerUnit = 1), z up, 60 frames per second
unless a scene says otherwise.
"""

from __future__ import annotations

import sys
from pathlib import Path

import newton
import numpy as np
import warp as wp

HERE = Path(__file__).resolve().parent


def lame(young: float, poisson: float) -> tuple[float, float]:
    return young / (2.0 * (1.0 + poisson)), young * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))


def tet_grid(origin, cells, size) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) and tets (m, 4) of a box of ``cells`` (nx, ny, nz) cells spanning ``size`` [m]."""
    b = newton.ModelBuilder()
    nx, ny, nz = cells
    b.add_soft_grid(
        pos=wp.vec3(*origin),
        rot=wp.quat_identity(),
        vel=wp.vec3(0.0, 0.0, 0.0),
        dim_x=nx,
        dim_y=ny,
        dim_z=nz,
        cell_x=size[0] / nx,
        cell_y=size[1] / ny,
        cell_z=size[2] / nz,
        density=1.0,
        k_mu=1.0,
        k_lambda=1.0,
        k_damp=0.0,
    )
    return np.asarray(b.particle_q, dtype=np.float64), np.asarray(b.tet_indices, dtype=np.int64).reshape(-1, 4)


def quad_grid(origin, cells, size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, faceVertexCounts and faceVertexIndices of a flat quad grid in the xy plane."""
    nx, ny = cells
    xs = np.linspace(0.0, size[0], nx + 1)
    ys = np.linspace(0.0, size[1], ny + 1)
    points = np.array([[origin[0] + x, origin[1] + y, origin[2]] for y in ys for x in xs])
    faces = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            faces += [a, a + 1, a + nx + 2, a + nx + 1]
    return points, np.full(nx * ny, 4), np.array(faces)


class SceneWriter:
    """A small USD authoring helper: one stage, SI units, z up."""

    def __init__(self, name: str, doc: str, frames: int, fps: float = 60.0, requires: str = ""):
        from pxr import Sdf, Usd, UsdGeom, UsdPhysics

        self.Sdf, self.UsdGeom, self.UsdPhysics = Sdf, UsdGeom, UsdPhysics
        self.path = HERE / f"{name}.usda"
        layer = Sdf.Layer.CreateAnonymous(".usda")
        self.stage = Usd.Stage.Open(layer)
        self.stage.GetRootLayer().documentation = doc
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        UsdPhysics.SetStageKilogramsPerUnit(self.stage, 1.0)
        self.stage.SetTimeCodesPerSecond(fps)
        self.stage.SetFramesPerSecond(fps)
        self.stage.SetStartTimeCode(0)
        self.stage.SetEndTimeCode(frames)
        if requires:
            self.stage.GetRootLayer().customLayerData = {"newton_vbd:requires": requires}
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        self.scene = UsdPhysics.Scene.Define(self.stage, "/World/PhysicsScene")
        UsdGeom.Scope.Define(self.stage, "/World/Materials")
        self.settings(frames=frames)

    def settings(self, **values) -> None:
        """Author ``newton_vbd:<name>`` solver / run settings on the PhysicsScene prim."""
        Sdf = self.Sdf
        for name, value in values.items():
            if isinstance(value, bool):
                kind = Sdf.ValueTypeNames.Bool
            elif isinstance(value, int):
                kind = Sdf.ValueTypeNames.Int
            elif isinstance(value, float):
                kind = Sdf.ValueTypeNames.Double
            else:
                kind = Sdf.ValueTypeNames.Token
            self.scene.GetPrim().CreateAttribute(f"newton_vbd:{name}", kind, custom=True).Set(value)

    def gravity(self, magnitude: float) -> None:
        self.scene.CreateGravityDirectionAttr((0.0, 0.0, -1.0))
        self.scene.CreateGravityMagnitudeAttr(magnitude)

    def volume_material(self, name: str, young: float, poisson: float, density: float) -> str:
        from pxr import UsdShade

        path = f"/World/Materials/{name}"
        material = UsdShade.Material.Define(self.stage, path)
        prim = material.GetPrim()
        prim.AddAppliedSchema("PhysicsVolumeDeformableMaterialAPI")
        for attr, value in (("youngsModulus", young), ("poissonsRatio", poisson), ("density", density)):
            prim.CreateAttribute(f"physics:{attr}", self.Sdf.ValueTypeNames.Float).Set(value)
        return path

    def surface_material(self, name: str, stretch: float, bend: float, density: float) -> str:
        from pxr import UsdShade

        path = f"/World/Materials/{name}"
        material = UsdShade.Material.Define(self.stage, path)
        prim = material.GetPrim()
        prim.AddAppliedSchema("PhysicsSurfaceDeformableMaterialAPI")
        for attr, value in (("surfaceStretchStiffness", stretch), ("surfaceBendStiffness", bend), ("density", density)):
            prim.CreateAttribute(f"physics:{attr}", self.Sdf.ValueTypeNames.Float).Set(value)
        return path

    def _bind(self, prim, material: str) -> None:
        rel = prim.CreateRelationship("material:binding:physics")
        rel.SetTargets([self.Sdf.Path(material)])

    def _deformable_body(self, name: str):
        body = self.UsdGeom.Xform.Define(self.stage, f"/World/{name}")
        body.GetPrim().AddAppliedSchema("PhysicsDeformableBodyAPI")
        return body

    def tetmesh(self, name: str, points, tets, material: str, fixed=(), rest_points=None, masses=None):
        from pxr import Vt

        self._deformable_body(name)
        mesh = self.UsdGeom.TetMesh.Define(self.stage, f"/World/{name}/sim")
        prim = mesh.GetPrim()
        for api in ("PhysicsVolumeDeformableSimAPI", "PhysicsCollisionAPI", "MaterialBindingAPI"):
            prim.AddAppliedSchema(api)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
        mesh.GetTetVertexIndicesAttr().Set(Vt.Vec4iArray.FromNumpy(np.asarray(tets, dtype=np.int32)))
        if rest_points is not None:
            prim.CreateAttribute("physics:restShapePoints", self.Sdf.ValueTypeNames.Point3fArray).Set(
                Vt.Vec3fArray.FromNumpy(np.asarray(rest_points, dtype=np.float32))
            )
        if masses is not None:
            prim.CreateAttribute("physics:masses", self.Sdf.ValueTypeNames.FloatArray).Set(
                Vt.FloatArray.FromNumpy(np.asarray(masses, dtype=np.float32))
            )
            prim.CreateAttribute(
                "physics:masses:elementType", self.Sdf.ValueTypeNames.Token, variability=self.Sdf.VariabilityUniform
            ).Set("point")
        self._fixed(prim, fixed)
        self._bind(prim, material)
        return prim

    def cloth(self, name: str, points, counts, indices, material: str, thickness: float, fixed=()):
        from pxr import Vt

        self._deformable_body(name)
        mesh = self.UsdGeom.Mesh.Define(self.stage, f"/World/{name}/sim")
        prim = mesh.GetPrim()
        for api in ("PhysicsSurfaceDeformableSimAPI", "PhysicsCollisionAPI", "MaterialBindingAPI"):
            prim.AddAppliedSchema(api)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
        mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32)))
        mesh.CreateDoubleSidedAttr(True)
        prim.CreateAttribute("physics:thicknesses", self.Sdf.ValueTypeNames.FloatArray).Set([thickness])
        prim.CreateAttribute(
            "physics:thicknesses:elementType", self.Sdf.ValueTypeNames.Token, variability=self.Sdf.VariabilityUniform
        ).Set("constant")
        self._fixed(prim, fixed)
        self._bind(prim, material)
        return prim

    def _fixed(self, prim, fixed) -> None:
        if len(fixed):
            prim.CreateAttribute("newton_vbd:fixedPoints", self.Sdf.ValueTypeNames.IntArray, custom=True).Set(
                [int(i) for i in fixed]
            )

    def contact_material(self, name: str, stiffness: float, friction: float) -> str:
        """A physics material for colliders: UsdPhysics friction, Newton's contact stiffness [N/m]."""
        from pxr import UsdShade

        path = f"/World/Materials/{name}"
        prim = UsdShade.Material.Define(self.stage, path).GetPrim()
        material = self.UsdPhysics.MaterialAPI.Apply(prim)
        material.CreateStaticFrictionAttr(friction)
        material.CreateDynamicFrictionAttr(friction)
        prim.AddAppliedSchema("NewtonMaterialAPI")
        prim.CreateAttribute("newton:contactStiffness", self.Sdf.ValueTypeNames.Float).Set(stiffness)
        return path

    def ground(self, material: str | None = None) -> None:
        plane = self.UsdGeom.Plane.Define(self.stage, "/World/Ground")
        plane.CreateAxisAttr("Z")
        plane.CreateWidthAttr(10.0)
        plane.CreateLengthAttr(10.0)
        self.UsdPhysics.CollisionAPI.Apply(plane.GetPrim())
        if material:
            self._bind(plane.GetPrim(), material)

    def sphere_collider(self, name: str, center, radius: float, material: str | None = None) -> None:
        sphere = self.UsdGeom.Sphere.Define(self.stage, f"/World/{name}")
        sphere.CreateRadiusAttr(radius)
        sphere.AddTranslateOp().Set(tuple(float(c) for c in center))
        self.UsdPhysics.CollisionAPI.Apply(sphere.GetPrim())
        if material:
            self._bind(sphere.GetPrim(), material)

    def rigid_box(self, name: str, center, half, density: float, rotate_z: float = 0.0) -> None:
        cube = self.UsdGeom.Cube.Define(self.stage, f"/World/{name}")
        cube.CreateSizeAttr(2.0)
        cube.AddTranslateOp().Set(tuple(float(c) for c in center))
        if rotate_z:
            cube.AddRotateZOp().Set(float(rotate_z))
        cube.AddScaleOp().Set(tuple(float(h) for h in half))
        prim = cube.GetPrim()
        self.UsdPhysics.RigidBodyAPI.Apply(prim)
        self.UsdPhysics.CollisionAPI.Apply(prim)
        self.UsdPhysics.MassAPI.Apply(prim).CreateDensityAttr(density)

    def save(self) -> Path:
        self.stage.GetRootLayer().Export(str(self.path))
        return self.path


# ---------------------------------------------------------------- the scenes


def beam() -> Path:
    w = SceneWriter(
        "beam",
        "Beam sag (paper Fig. 13): a 1 m x 0.2 m x 0.2 m Neo-Hookean cantilever, E = 1e6 Pa, nu = 0.3, "
        "1000 kg/m^3, its x = 0 face fixed, sagging under gravity. 10 x 2 x 2 cells, 200 tets.",
        frames=120,
    )
    w.settings(iterations=20, substeps=1, initialization="adaptive")
    points, tets = tet_grid((0.0, -0.1, 0.9), (10, 2, 2), (1.0, 0.2, 0.2))
    material = w.volume_material("Beam", 1.0e6, 0.3, 1000.0)
    w.tetmesh("Beam", points, tets, material, fixed=np.flatnonzero(np.isclose(points[:, 0], 0.0)))
    return w.save()


def heavy_chain() -> Path:
    w = SceneWriter(
        "heavy_chain",
        "Heavy chain (paper Fig. 21): a hanging 1 m strand of 20 stiff tet cells (E = 1e8 Pa), fixed at the top, "
        "carrying a weight 1000x heavier than a strand vertex at its bottom (point masses 0.01 kg and 10 kg). "
        "VBD keeps the light strand from over-stretching under the heavy end.",
        frames=120,
    )
    w.settings(iterations=100, substeps=1, initialization="adaptive")
    points, tets = tet_grid((-0.01, -0.01, 1.0), (1, 1, 20), (0.02, 0.02, 1.0))
    masses = np.full(len(points), 0.01)
    masses[np.isclose(points[:, 2], points[:, 2].min())] = 10.0
    material = w.volume_material("Strand", 1.0e8, 0.3, 1000.0)
    top = np.flatnonzero(np.isclose(points[:, 2], points[:, 2].max()))
    w.tetmesh("Chain", points, tets, material, fixed=top, masses=masses)
    return w.save()


def stretch_release() -> Path:
    w = SceneWriter(
        "stretch_release",
        "Stretch and release (paper Fig. 17): a 0.4 m x 0.2 m x 0.2 m block, E = 1e5 Pa, authored stretched 1.5x "
        "along x (points) with its rest shape in physics:restShapePoints, no gravity, released at t = 0 and "
        "stepped with one large step h = 1/30 s per frame.",
        frames=30,
        fps=30.0,
    )
    w.gravity(0.0)
    w.settings(iterations=50, substeps=1, initialization="adaptive")
    rest, tets = tet_grid((-0.2, -0.1, 0.9), (4, 2, 2), (0.4, 0.2, 0.2))
    center = rest.mean(axis=0)
    stretch = 1.5
    points = (rest - center) * np.array([stretch, stretch**-0.5, stretch**-0.5]) + center
    material = w.volume_material("Block", 1.0e5, 0.3, 1000.0)
    w.tetmesh("Block", points, tets, material, rest_points=rest)
    return w.save()


def soft_cube() -> Path:
    w = SceneWriter(
        "soft_cube",
        "Soft cube on the ground: a 0.2 m Neo-Hookean cube (E = 1e5 Pa, nu = 0.4, 1000 kg/m^3, 4 x 4 x 4 cells) "
        "dropped from 0.3 m onto a ground plane collider.",
        frames=90,
        requires="contacts",
    )
    w.settings(
        iterations=10,
        substeps=4,
        particle_radius=0.005,
        soft_contact_ke=1.0e4,
        soft_contact_kd=0.0,
        soft_contact_mu=0.5,
    )
    points, tets = tet_grid((-0.1, -0.1, 0.3), (4, 4, 4), (0.2, 0.2, 0.2))
    w.tetmesh("Cube", points, tets, w.volume_material("Rubber", 1.0e5, 0.4, 1000.0))
    w.ground(w.contact_material("Floor", stiffness=1.0e4, friction=0.5))
    return w.save()


def cloth_drape() -> Path:
    w = SceneWriter(
        "cloth_drape",
        "Cloth drape: a 1 m x 1 m sheet (20 x 20 quads, StVK membrane + dihedral bending) falling onto a "
        "0.25 m sphere collider resting on the ground.",
        frames=90,
        requires="contacts",
    )
    w.settings(
        iterations=10,
        substeps=10,
        soft_contact_ke=1.0e3,
        soft_contact_kd=0.0,
        soft_contact_mu=0.3,
        self_contact=True,
        self_contact_radius=0.005,
        self_contact_margin=0.01,
    )
    points, counts, indices = quad_grid((-0.5, -0.5, 0.8), (20, 20), (1.0, 1.0))
    material = w.surface_material("Cotton", stretch=1.0e3, bend=1.0e-4, density=200.0)
    w.cloth("Cloth", points, counts, indices, material, thickness=1.0e-3)
    surface = w.contact_material("Surface", stiffness=1.0e3, friction=0.3)
    w.sphere_collider("Sphere", (0.0, 0.0, 0.25), 0.25, surface)
    w.ground(surface)
    return w.save()


def mass_ratio() -> Path:
    w = SceneWriter(
        "mass_ratio",
        "Mass ratio (paper Fig. 20): a 0.2 m cube of density 1e5 kg/m^3 resting on a 0.2 m cube of density "
        "100 kg/m^3 (ratio 1000:1), both E = 1e7 Pa, on the ground; the cubes touch through self-contact.",
        frames=90,
        requires="contacts",
    )
    w.settings(
        iterations=20,
        substeps=4,
        particle_radius=0.005,
        soft_contact_ke=1.0e6,
        soft_contact_kd=0.0,
        soft_contact_mu=0.5,
        self_contact=True,
        self_contact_radius=0.002,
        self_contact_margin=0.006,
    )
    points, tets = tet_grid((-0.1, -0.1, 0.005), (3, 3, 3), (0.2, 0.2, 0.2))
    w.tetmesh("Light", points, tets, w.volume_material("Light", 1.0e7, 0.3, 100.0))
    points, tets = tet_grid((-0.1, -0.1, 0.21), (3, 3, 3), (0.2, 0.2, 0.2))
    w.tetmesh("Heavy", points, tets, w.volume_material("Heavy", 1.0e7, 0.3, 1.0e5))
    w.ground(w.contact_material("Floor", stiffness=1.0e6, friction=0.5))
    return w.save()


def rigid_pile() -> Path:
    w = SceneWriter(
        "rigid_pile",
        "Rigid pile: twelve 0.1 m rigid boxes (UsdPhysics rigid bodies, 500 kg/m^3) dropped in a loose "
        "column onto the ground; they tumble and settle into a pile.",
        frames=90,
        requires="rigid_bodies",
    )
    w.settings(iterations=10, substeps=10)
    rng = np.random.default_rng(7)
    for k in range(12):
        center = (rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.1 + 0.13 * k)
        w.rigid_box(f"Box{k:02d}", center, (0.05, 0.05, 0.05), 500.0, rotate_z=float(rng.uniform(0.0, 90.0)))
    w.ground()
    return w.save()


BUNNY_CACHE = Path.home() / ".cache" / "newton_vbd" / "bunny"
BUNNY_HEIGHT = 0.8
"""[m] the tetrahedralized bunny's height (Newton's asset is 1.6 units tall, y up)."""


def bunny_mesh(edge_length_fac: float = 0.036, epsilon: float = 1.0e-3) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) [m] and tets (m, 4) of Newton's ``bunny.usd`` surface tetrahedralized by fTetWild
    (``pytetwild.tetrahedralize``, what Newton's remeshing uses; the ``scenes`` extra), turned z up,
    scaled to :data:`BUNNY_HEIGHT`, centered over the origin, resting on z = 0. ``edge_length_fac``
    is fTetWild's target edge length over the bounding-box diagonal (0.036: 17k tets, 0.0167: 81k; the
    surface's 12k triangles bound the count from below), ``epsilon`` its surface envelope (larger
    simplifies the surface: 0.08 at 5e-3 gives the shipped scene's small bunny).
    Cached in ``~/.cache/newton_vbd/bunny`` (fTetWild takes minutes on one core)."""
    path = BUNNY_CACHE / (f"bunny_{edge_length_fac:g}" + ("" if epsilon == 1.0e-3 else f"_eps{epsilon:g}") + ".npz")
    if path.exists():
        data = np.load(path)
        return data["points"], data["tets"]
    try:
        import pytetwild
    except ImportError as error:
        raise ImportError(
            "tetrahedralizing the bunny needs pytetwild (and its pyvista): pip install -e '.[scenes]'"
        ) from error
    import newton.examples
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(newton.examples.get_asset("bunny.usd"))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    surface = np.ascontiguousarray(np.array(mesh.GetPointsAttr().Get(), dtype=np.float64))
    faces = np.ascontiguousarray(np.array(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32).reshape(-1, 3))
    points, tets = pytetwild.tetrahedralize(
        surface, faces, edge_length_fac=edge_length_fac, epsilon=epsilon, coarsen=True, num_threads=1, num_opt_iter=20
    )
    points = points[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # y up -> z up (a proper rotation)
    points = points * (BUNNY_HEIGHT / np.ptp(points[:, 2]))
    points -= np.array([*(0.5 * (points.min(0) + points.max(0)))[:2], points[:, 2].min()])
    tets = np.asarray(tets, dtype=np.int64)
    a, b, c, d = (points[tets[:, k]] for k in range(4))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0.0  # positive orientation for Newton
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    BUNNY_CACHE.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, points=points, tets=tets)
    return points, tets


def bunny_drop() -> Path:
    points, tets = bunny_mesh(0.08, 5.0e-3)
    w = SceneWriter(
        "bunny_drop",
        f"Bunny drop: Newton's bunny.usd tetrahedralized by fTetWild ({tets.shape[0]:,} tets, "
        f"{points.shape[0]:,} vertices), {BUNNY_HEIGHT} m tall, a stiff rubber (E = 2.9e6 Pa, nu = 0.45, "
        "1000 kg/m^3), dropped from 0.2 m onto a ground plane collider.",
        frames=60,
        requires="contacts",
    )
    w.settings(
        iterations=10,
        substeps=2,
        particle_radius=0.005,
        soft_contact_ke=1.0e6,
        soft_contact_kd=0.0,
        soft_contact_mu=0.5,
    )
    points = np.round(points + np.array([0.0, 0.0, 0.2]), 4)  # 0.1 mm: the file stays small text
    w.tetmesh("Bunny", points, tets, w.volume_material("StiffRubber", 2.9e6, 0.45, 1000.0))
    w.ground(w.contact_material("Floor", stiffness=1.0e6, friction=0.5))
    return w.save()


SCENES = {
    "beam": beam,
    "heavy_chain": heavy_chain,
    "stretch_release": stretch_release,
    "soft_cube": soft_cube,
    "cloth_drape": cloth_drape,
    "mass_ratio": mass_ratio,
    "rigid_pile": rigid_pile,
    "bunny_drop": bunny_drop,
}


def main(names: list[str]) -> None:
    wp.config.quiet = True
    for name in names or SCENES:
        print(SCENES[name]())


if __name__ == "__main__":
    main(sys.argv[1:])
