"""Objects to touch: triangle meshes in metres, the built-in training primitives, mesh loading.

Object frame: a loaded mesh keeps the frame of its file (no re-centring, no re-orientation),
so that poses estimated against ``--mesh PATH`` are poses of that file. ``ObjectMesh.centroid``
gives the volume centroid in that frame for whoever needs it. Primitives are centred on their
centroid with their axes along the object frame's axes (a cylinder's axis is z).

Training primitives (the paper trains on cuboids, cylinders and spheres, which together cover
flat, edge, corner and curved surfaces) are hand-sized: every extent lies in
``PRIMITIVE_EXTENT_RANGE`` = 4 to 20 cm. ``PRIMITIVES`` names a few fixed ones; ``DEMO_OBJECT``
("box") is the one ``warp-touch demo`` explores.

Non-watertight rule: ``load_mesh`` merges duplicate vertices, drops degenerate faces, fills
small holes and makes the winding consistent and outward. A mesh that is still not watertight
after that is accepted with a warning and ``ObjectMesh.watertight = False`` (real scans often
have a few holes): its volume is then only approximate, and its signed distance stays reliable
away from the holes (the distance grid takes its sign from the generalised winding number).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from warp_touch.errors import InputError

PRIMITIVE_EXTENT_RANGE = (0.04, 0.20)
"""Range of every extent (box side, cylinder diameter and height, sphere diameter), metres."""

MAX_EXTENT = 2.0
MIN_EXTENT = 0.01
"""Meshes are refused when their largest extent (after ``scale``) exceeds MAX_EXTENT (a file
in millimetres) or falls below MIN_EXTENT (smaller than a fingertip pad, or scaled twice) [m]."""

CYLINDER_SECTIONS = 64
SPHERE_SUBDIVISIONS = 3

YCB_ENV = "WARP_TOUCH_YCB"
"""Environment variable naming a YCB folder in which ``--object ID`` is looked up."""


@dataclass
class ObjectMesh:
    """A closed triangle mesh in its object frame.

    Attributes:
        name: display name ("box", "003_cracker_box", a file stem, ...).
        vertices: (V, 3) float64, metres, object frame.
        faces: (F, 3) int32 vertex indices, counter-clockwise seen from outside.
        source: the file path, or "primitive:<name>" for a generated primitive.
        watertight: False when the mesh stayed open after repair (see the module docstring).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    source: str
    watertight: bool = True

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: the axis-aligned bounding box (min row, max row), metres."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extent(self) -> np.ndarray:
        """(3,) float64: the bounding box side lengths, metres."""
        lo, hi = self.bounds
        return hi - lo

    @property
    def volume(self) -> float:
        """Enclosed volume, m^3 (divergence theorem; meaningful for watertight meshes)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    @property
    def centroid(self) -> np.ndarray:
        """(3,) float64: the volume centroid (surface centroid if not watertight), object frame, metres."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        if self.watertight:
            w = np.einsum("ij,ij->i", a, np.cross(b, c))
            return (w[:, None] * (a + b + c)).sum(axis=0) / (4.0 * w.sum())
        w = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        return (w[:, None] * (a + b + c)).sum(axis=0) / (3.0 * w.sum())

    @property
    def sha(self) -> str:
        """SHA-256 hex digest of the vertex (float64) and face (int32) bytes: a cache key."""
        h = hashlib.sha256()
        h.update(self.vertices.tobytes())
        h.update(self.faces.tobytes())
        return h.hexdigest()

    def to_trimesh(self) -> trimesh.Trimesh:
        """The mesh as a ``trimesh.Trimesh`` (copies, no processing)."""
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)


@dataclass(frozen=True)
class PrimitiveSpec:
    """A named primitive: ``kind`` in ("cuboid", "cylinder", "sphere") and its ``size``.

    size, metres: cuboid (x, y, z) side lengths; cylinder (radius, height), axis z; sphere (radius,).
    """

    kind: str
    size: tuple[float, ...]


PRIMITIVES: dict[str, PrimitiveSpec] = {
    "box": PrimitiveSpec("cuboid", (0.06, 0.08, 0.11)),
    "cube": PrimitiveSpec("cuboid", (0.07, 0.07, 0.07)),
    "flat_box": PrimitiveSpec("cuboid", (0.16, 0.11, 0.045)),
    "cylinder": PrimitiveSpec("cylinder", (0.035, 0.12)),
    "disc": PrimitiveSpec("cylinder", (0.05, 0.05)),
    "sphere": PrimitiveSpec("sphere", (0.04,)),
}
"""Built-in objects by name. All are inside ``PRIMITIVE_EXTENT_RANGE``."""

DEMO_OBJECT = "box"
"""The primitive ``warp-touch demo`` explores: flat faces, edges and corners, no rotational symmetry axis."""

_SIZE_ARITY = {"cuboid": 3, "cylinder": 2, "sphere": 1}


def make_primitive(kind: str, size, name: str | None = None) -> ObjectMesh:
    """Generate a watertight primitive centred at the origin of its object frame.

    Args:
        kind: "cuboid", "cylinder" (axis z, 64 sections) or "sphere" (icosphere, 1280 faces).
        size: metres; cuboid (x, y, z) side lengths, cylinder (radius, height), sphere (radius,)
            or a plain radius.
        name: display name; default "<kind>_<sizes in mm>".
    """
    if kind not in _SIZE_ARITY:
        raise InputError(f"unknown primitive kind {kind!r}: use one of {', '.join(_SIZE_ARITY)}")
    size = tuple(float(s) for s in np.atleast_1d(size))
    if len(size) != _SIZE_ARITY[kind]:
        raise InputError(f"a {kind} takes {_SIZE_ARITY[kind]} size values (see PrimitiveSpec), got {len(size)}")
    if not all(np.isfinite(s) and s > 0.0 for s in size):
        raise InputError(f"primitive sizes must be positive finite metres, got {size}")
    if kind == "cuboid":
        tm = trimesh.creation.box(extents=size)
    elif kind == "cylinder":
        tm = trimesh.creation.cylinder(radius=size[0], height=size[1], sections=CYLINDER_SECTIONS)
    else:
        tm = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=size[0])
    if name is None:
        name = kind + "_" + "x".join(f"{1000.0 * s:.0f}" for s in size) + "mm"
    return ObjectMesh(name, tm.vertices, tm.faces, f"primitive:{name}")


def random_primitive(rng: np.random.Generator) -> ObjectMesh:
    """A random training primitive: kind uniform over cuboid / cylinder / sphere, every extent
    uniform in ``PRIMITIVE_EXTENT_RANGE`` (radii are half of a sampled diameter)."""
    lo, hi = PRIMITIVE_EXTENT_RANGE
    kind = ("cuboid", "cylinder", "sphere")[int(rng.integers(3))]
    if kind == "cuboid":
        size = tuple(rng.uniform(lo, hi, 3))
    elif kind == "cylinder":
        size = (0.5 * rng.uniform(lo, hi), rng.uniform(lo, hi))
    else:
        size = (0.5 * rng.uniform(lo, hi),)
    return make_primitive(kind, size)


def _check_scale(scale: float) -> float:
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 0.0):
        raise InputError(f"--scale must be a positive number, got {scale}")
    return scale


def check_extent(what: str, extent: float, scale: float) -> None:
    """InputError unless an object's largest ``extent`` [m] (after ``scale``) lies within
    [MIN_EXTENT, MAX_EXTENT]; the message suggests the fix (``--scale 0.001`` only for an
    unscaled object that it would bring into range: a file in millimetres)."""
    if extent > MAX_EXTENT:
        if scale == 1.0 and MIN_EXTENT <= extent * 1e-3 <= MAX_EXTENT:
            fix = "which looks like millimetres: pass --scale 0.001"
        else:
            fix = f"larger than the {MAX_EXTENT:g} m the hand can explore: check --scale (the object must be in metres after scaling)"
        raise InputError(f"{what} is {extent:.3g} m across (scaled by {scale:g}), {fix}")
    if extent < MIN_EXTENT:
        raise InputError(f"{what} is {extent:.2g} m across (scaled by {scale:g}), smaller than the {MIN_EXTENT} m the hand "
                         "can touch: check --scale (the object must be in metres after scaling)")


def _read_trimesh(path: Path) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InputError(f"cannot read mesh {path} ({type(e).__name__}: {e}): pass an OBJ, PLY, STL or GLB file") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(f"mesh {path} has no triangles: pass a surface mesh (OBJ, PLY, STL, GLB), not a point cloud or an empty file")
    return loaded


def _repair(tm: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate faces, fill small holes, orient faces outward."""
    tm = trimesh.Trimesh(tm.vertices, tm.faces, process=False)
    tm.merge_vertices()
    tm.update_faces(tm.nondegenerate_faces())
    tm.update_faces(tm.unique_faces())
    tm.remove_unreferenced_vertices()
    if not tm.is_watertight:
        trimesh.repair.fill_holes(tm)
    trimesh.repair.fix_normals(tm)
    return tm


def load_mesh(path, scale: float = 1.0, name: str | None = None) -> ObjectMesh:
    """Load a mesh file trimesh reads (OBJ, PLY, STL, GLB, ...; scenes are concatenated) in metres.

    The file's frame is kept; coordinates are multiplied by ``scale``. Raises ``InputError`` for a
    missing or unreadable file, an empty mesh, NaN/inf coordinates, an extent over 2 m (a
    millimetre file) or under 1 cm (scaled twice), or zero volume. A mesh still open after repair loads with a warning (see
    the module docstring).
    """
    path = Path(path).expanduser()
    scale = _check_scale(scale)
    if not path.is_file():
        raise InputError(f"mesh file {path} not found: check the path given to --mesh")
    tm = _read_trimesh(path)
    vertices = np.asarray(tm.vertices, dtype=np.float64) * scale
    if not np.all(np.isfinite(vertices)):
        raise InputError(f"mesh {path} has NaN or infinite vertex coordinates: fix or re-export the file")
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    check_extent(f"mesh {path}", float(extent.max()), scale)
    tm = _repair(trimesh.Trimesh(vertices, tm.faces, process=False))
    obj = ObjectMesh(name or path.stem, tm.vertices, tm.faces, str(path), watertight=bool(tm.is_watertight))
    flat = len(obj.faces) == 0 or extent.min() < 1e-6
    if flat or abs(obj.volume if obj.watertight else tm.convex_hull.volume) < 1e-9:
        raise InputError(f"mesh {path} encloses no volume (flat or degenerate): pass a closed solid mesh")
    if not obj.watertight:
        warnings.warn(
            f"mesh {path} is not watertight after repair: inside/outside near its holes is approximate; "
            "close the mesh for exact results",
            stacklevel=2,
        )
    return obj


def load_ycb_folder(root) -> dict[str, Path]:
    """Map YCB ids to mesh files in a YCB folder.

    Layouts: the standard one, ``<root>/<id>/google_16k/textured.obj`` (or ``nontextured.ply``),
    and the flat one, ``<root>/<id>.obj`` (as in ``shared/assets/ycb_dev``, e.g.
    ``003_cracker_box.obj``). Ids are the folder names or file stems, sorted.
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise InputError(f"YCB folder {root} not found: pass a folder holding <id>/google_16k/textured.obj or <id>.obj files")
    found: dict[str, Path] = {}
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        for candidate in ("textured.obj", "nontextured.ply"):
            f = sub / "google_16k" / candidate
            if f.is_file():
                found[sub.name] = f
                break
    for f in sorted(root.glob("*.obj")):
        found.setdefault(f.stem, f)
    return dict(sorted(found.items()))


def _match_ycb(name: str, ids: dict[str, Path]) -> Path | None:
    """Match "003_cracker_box", "003" or "cracker_box" to a YCB id."""
    if name in ids:
        return ids[name]
    hits = [p for key, p in ids.items() if key.split("_", 1)[0] == name or key.split("_", 1)[-1] == name]
    return hits[0] if len(hits) == 1 else None


def load_object(name_or_path: str, scale: float = 1.0, ycb_root=None) -> ObjectMesh:
    """Resolve an object given by name or path.

    Order: a ``PRIMITIVES`` name (``scale`` multiplies its size); an existing mesh file; a YCB id
    ("003_cracker_box", "003" or "cracker_box") in ``ycb_root`` or, when that is None, in the
    folder named by the ``WARP_TOUCH_YCB`` environment variable.
    """
    scale = _check_scale(scale)
    if name_or_path in PRIMITIVES:
        spec = PRIMITIVES[name_or_path]
        obj = make_primitive(spec.kind, tuple(scale * s for s in spec.size), name=name_or_path)
        check_extent(f"object {name_or_path}", float(obj.extent.max()), scale)
        return obj
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return load_mesh(path, scale)
    root = ycb_root if ycb_root is not None else os.environ.get(YCB_ENV)
    if root:
        found = _match_ycb(name_or_path, load_ycb_folder(root))
        if found is not None:
            return load_mesh(found, scale, name=found.parent.parent.name if found.parent.name == "google_16k" else found.stem)
    raise InputError(
        f"unknown object {name_or_path!r}: use a built-in name ({', '.join(PRIMITIVES)}), --mesh PATH, "
        f"or set {YCB_ENV}=<YCB folder> for YCB ids"
    )


def objects_from_args(args) -> list[ObjectMesh]:
    """The objects named on a command line: ``args.object`` and ``args.mesh`` (each None, a
    string or a list of them, as the CLI's ``--object`` / ``--mesh`` give; primitives first) and
    ``args.scale``."""

    def listed(names):
        return [] if names is None else [names] if isinstance(names, str) else list(names)

    objects = [load_object(n, args.scale) for n in listed(args.object)]
    objects += [load_mesh(n, args.scale) for n in listed(args.mesh)]
    if not objects:
        raise InputError("no object given: pass --object NAME or --mesh PATH")
    return objects


def run_list(args) -> int:
    """``warp-touch objects``: print the built-in primitives (name, kind, size in metres)."""
    print(f"{'name':<10} {'kind':<9} {'size (m)':<26} extent (m)")
    for name, spec in PRIMITIVES.items():
        mesh = make_primitive(spec.kind, spec.size, name=name)
        size = ", ".join(f"{s:.3f}" for s in spec.size)
        extent = " x ".join(f"{e:.3f}" for e in mesh.extent)
        tag = "  (demo default)" if name == DEMO_OBJECT else ""
        print(f"{name:<10} {spec.kind:<9} {size:<26} {extent}{tag}")
    print("size: cuboid (x, y, z) sides; cylinder (radius, height), axis z; sphere (radius)")
    return 0
