"""Generated object shapes with concave creases, thin parts and curved faces.

The built-in primitives (``objects.PRIMITIVES``) are convex. Real objects are not: a power drill
has creases where its handle meets its body, a thin trigger and round barrels. The shapes here
are made by constructive solid geometry (manifold3d: exact, watertight, outward-wound unions and
differences of boxes and cylinders), so that the project can test and train on such features
with data it makes itself.

Every shape is centred on its volume centroid, in metres, as the primitives are.
"""

from __future__ import annotations

import manifold3d as m3d
import numpy as np

from warp_touch.objects import ObjectMesh

CIRCLE_SEGMENTS = 64


def _box(size, centre, rot_deg=(0.0, 0.0, 0.0)) -> m3d.Manifold:
    return m3d.Manifold.cube(list(size), True).rotate(list(rot_deg)).translate(list(centre))


def _cylinder_x(radius: float, x0: float, x1: float, y: float, z: float) -> m3d.Manifold:
    """A cylinder along x from x0 to x1 whose axis passes through (y, z)."""
    c = m3d.Manifold.cylinder(x1 - x0, radius, radius, CIRCLE_SEGMENTS)  # along z from 0
    return c.rotate([0.0, 90.0, 0.0]).translate([x0, y, z])


def _to_object(solid: m3d.Manifold, name: str) -> ObjectMesh:
    mesh = solid.to_mesh64()
    vertices = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int32)
    shape = ObjectMesh(name, vertices, faces, f"generated:{name}")
    shape.vertices = shape.vertices - shape.centroid
    return shape


def tool_shape() -> ObjectMesh:
    """A drill-like tool, 20 x 7 x 19.5 cm: a barrel and chuck (cylinders), a handle tilted 15
    degrees, a battery block, a 4 mm thick trigger fin and a 1.25 cm deep slot cut into the
    battery block. Concave creases where the parts meet, thin parts (the fin, the slot's walls
    of 1 cm) and curved faces; 666 triangles."""
    barrel = _cylinder_x(0.030, -0.085, 0.065, 0.0, 0.07)
    chuck = _cylinder_x(0.018, 0.060, 0.115, 0.0, 0.07)
    handle = _box((0.040, 0.050, 0.120), (-0.030, 0.0, -0.005), (0.0, 15.0, 0.0))
    battery = _box((0.100, 0.070, 0.040), (-0.020, 0.0, -0.075))
    fin = _box((0.030, 0.004, 0.030), (0.012, 0.0, 0.035))
    slot = _box((0.050, 0.050, 0.015), (-0.020, 0.0, -0.090))
    return _to_object(barrel + chuck + handle + battery + fin - slot, "tool")
