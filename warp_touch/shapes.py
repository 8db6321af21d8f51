"""Generated object shapes with concave creases, thin parts and curved faces.

The built-in primitives (``objects.PRIMITIVES``) are convex. Real objects are not: a power drill
has creases where its handle meets its body, a thin trigger and round barrels. The shapes here
are made by constructive solid geometry (manifold3d: exact, watertight, outward-wound unions and
differences of boxes and cylinders), so that the project can test and train on such features
with data it makes itself.

``random_shape`` draws seeded training shapes from four families (``SHAPE_FAMILIES``): unions
of two to four primitives, a body with a ring handle (genus one), a body with notches and
grooves cut into it, and a body bent, tapered and twisted by a smooth deformation. Each is one
connected watertight solid whose every extent lies in ``objects.PRIMITIVE_EXTENT_RANGE``.

Every shape is centred on its volume centroid, in metres, as the primitives are.
"""

from __future__ import annotations

import manifold3d as m3d
import numpy as np

from warp_touch.errors import InputError
from warp_touch.objects import PRIMITIVE_EXTENT_RANGE, ObjectMesh

CIRCLE_SEGMENTS = 64
SHAPE_FAMILIES = ("union", "handle", "notch", "deformed")
DEFORM_EDGE = 0.006
"""Longest edge [m] a shape is refined to before a smooth deformation bends its faces."""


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


def _random_part(rng: np.random.Generator, lo: float, hi: float) -> m3d.Manifold:
    """A box, cylinder (axis z) or sphere centred at the origin, every extent in [lo, hi] m,
    turned by a random rotation."""
    kind = int(rng.integers(3))
    if kind == 0:
        part = m3d.Manifold.cube(list(rng.uniform(lo, hi, 3)), True)
    elif kind == 1:
        height, diameter = rng.uniform(lo, hi, 2)
        part = m3d.Manifold.cylinder(height, diameter / 2, diameter / 2, CIRCLE_SEGMENTS, True)
    else:
        part = m3d.Manifold.sphere(rng.uniform(lo, hi) / 2, CIRCLE_SEGMENTS)
    return part.rotate(list(rng.uniform(-180.0, 180.0, 3)))


def _surface_point(rng: np.random.Generator, solid: m3d.Manifold) -> np.ndarray:
    """A point on the surface of ``solid``: a random vertex of its mesh."""
    vertices = np.asarray(solid.to_mesh64().vert_properties)[:, :3]
    return vertices[int(rng.integers(len(vertices)))]


def _deformation(rng: np.random.Generator, extent: float):
    """A smooth map of (n, 3) points: a bend about y, a taper along z and a twist about z, each
    of random strength."""
    bend = rng.uniform(-2.0, 2.0) / extent  # curvature [1/m]
    taper = rng.uniform(-0.4, 0.4) / extent  # relative change of the cross-section per metre of z
    twist = rng.uniform(-1.0, 1.0) / extent  # [rad/m]

    def warp(v: np.ndarray) -> np.ndarray:
        x, y, z = v[:, 0], v[:, 1], v[:, 2]
        scale = 1.0 + taper * z
        angle = twist * z
        c, s = np.cos(angle), np.sin(angle)
        x, y = scale * (c * x - s * y), scale * (s * x + c * y)
        x = x + 0.5 * bend * z * z
        return np.stack([x, y, z], axis=1)

    return warp


def _draw(rng: np.random.Generator, family: str) -> m3d.Manifold:
    body = _random_part(rng, 0.05, 0.14)
    if family == "union":
        for _ in range(int(rng.integers(1, 4))):
            body = body + _random_part(rng, 0.025, 0.10).translate(list(_surface_point(rng, body)))
    elif family == "handle":
        tube = rng.uniform(0.006, 0.012)
        radius = rng.uniform(0.025, 0.045)
        ring = m3d.Manifold.revolve(m3d.CrossSection.circle(tube, 24).translate([radius, 0.0]), 48)
        ring = ring.rotate([90.0, 0.0, 0.0]).rotate(list(rng.uniform(-180.0, 180.0, 3)))
        body = body + ring.translate(list(_surface_point(rng, body)))
    elif family == "notch":
        for _ in range(int(rng.integers(1, 4))):
            body = body - _random_part(rng, 0.015, 0.06).translate(list(_surface_point(rng, body)))
    else:
        if rng.random() < 0.5:
            body = body + _random_part(rng, 0.03, 0.08).translate(list(_surface_point(rng, body)))
        lo, hi = np.reshape(body.bounding_box(), (2, 3))
        body = body.refine_to_length(DEFORM_EDGE).warp_batch(_deformation(rng, float(np.max(hi - lo))))
    return body


def random_shape(rng: np.random.Generator, family: str | None = None) -> ObjectMesh:
    """A random training shape of ``family`` (default: drawn uniformly from ``SHAPE_FAMILIES``):
    one connected watertight solid, every extent in ``PRIMITIVE_EXTENT_RANGE`` (a draw that is
    larger is scaled down; one that falls apart or is smaller is drawn again, from the same
    generator, so a seed always gives the same shape). Named ``FAMILY_HASH``."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"random_shape needs a np.random.Generator, got {type(rng).__name__}: pass np.random.default_rng(seed)")
    if family is None:
        family = SHAPE_FAMILIES[int(rng.integers(len(SHAPE_FAMILIES)))]
    if family not in SHAPE_FAMILIES:
        raise InputError(f"unknown shape family {family!r}: use one of {', '.join(SHAPE_FAMILIES)}")
    lo, hi = PRIMITIVE_EXTENT_RANGE
    while True:
        solid = _draw(rng, family)
        if len(solid.decompose()) != 1:
            continue
        box = np.reshape(solid.bounding_box(), (2, 3))
        extent = box[1] - box[0]
        if extent.max() > hi:
            solid = solid.scale([hi / extent.max()] * 3)
            extent = extent * hi / extent.max()
        if extent.min() >= lo:
            break
    shape = _to_object(solid, family)
    shape.name = f"{family}_{shape.sha[:8]}"
    shape.source = f"generated:{shape.name}"
    return shape
