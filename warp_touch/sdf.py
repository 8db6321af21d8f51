"""Signed-distance models of objects: baked grids (cached on disk) plus exact mesh refinement.

``ObjectSDF.build(meshes)`` bakes one regular grid per object with the project's own Warp kernel
(Newton's SDF builder needs CUDA) and packs everything into ``ObjectSDF.data``, a
``kernels.sdf.ObjectSDFData`` struct to pass to kernels that call ``sdf.object_distance`` (see
``warp_touch/kernels/sdf.py`` for the layout and the query's guarantees).

Grid parameters: node spacing ``DEFAULT_SPACING`` (2 mm); the grid covers the mesh's bounding box
plus ``DEFAULT_PADDING`` (3 cm) on every side, since the hand's proxy points query several
centimetres away; the spacing grows when an axis would need more than ``MAX_NODES_PER_AXIS``
nodes. Queries are exact within ``DEFAULT_BAND`` (3 mm) of the surface. The pose estimator
(``warp_touch.pose.estimator.prepare_model``) builds the same type with its own parameters (a
coarser grid, every node's closest-face normal baked beside its distance) and the same cache.

Cache: baked grids are stored as ``<cache>/sdf/<key>.npz`` (arrays ``values``, ``origin``,
``spacing`` and, baked with normals, ``normals``), the key hashing the mesh's vertices and
faces and the grid parameters. ``<cache>`` is ``$WARP_TOUCH_CACHE`` if set, else
``~/.cache/warp_touch``. Files are written to a temporary name and renamed into place.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from warp_touch.cache import CACHE_ENV, READ_ERRORS, cache_root, write_npz_atomic
from warp_touch.kernels import sdf as sdf_kernels
from warp_touch.objects import ObjectMesh
from warp_touch.errors import InputError

DEFAULT_SPACING = 0.002
DEFAULT_PADDING = 0.03
DEFAULT_BAND = 0.003
MAX_NODES_PER_AXIS = 256
_CACHE_FORMAT = 5


def cache_dir() -> Path:
    """Directory of cached grids: ``$WARP_TOUCH_CACHE/sdf`` or ``~/.cache/warp_touch/sdf``."""
    return cache_root() / "sdf"


@dataclass
class SDFGrid:
    """A baked signed-distance grid of one object.

    values: (nx, ny, nz) float32, metres, negative inside; node (i, j, k) at origin + spacing * (i, j, k).
    origin: (3,) float64, object frame, metres. spacing: metres. normals: (nx, ny, nz, 3) float32
    outward unit normals of each node's closest face, or None when baked without them.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    normals: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return int(self.values.nbytes)


def grid_layout(mesh: ObjectMesh, spacing: float = DEFAULT_SPACING, padding: float = DEFAULT_PADDING):
    """Origin (3,) float64, spacing (metres) and node counts (3,) int of the grid covering the
    mesh's bounding box plus ``padding``, centred on the box."""
    lo, hi = mesh.bounds
    size = hi - lo + 2.0 * padding
    spacing = max(float(spacing), float(size.max()) / (MAX_NODES_PER_AXIS - 1))
    dims = np.ceil(size / spacing).astype(np.int64) + 1
    origin = 0.5 * (lo + hi) - 0.5 * spacing * (dims - 1)
    return origin, spacing, dims


def grid_key(mesh: ObjectMesh, spacing: float = DEFAULT_SPACING, padding: float = DEFAULT_PADDING, normals: bool = False) -> str:
    """Cache key of a mesh's grid: a hash of the mesh bytes and the grid parameters."""
    text = f"{_CACHE_FORMAT}|{mesh.sha}|{float(spacing)!r}|{float(padding)!r}|{MAX_NODES_PER_AXIS}" + ("|normals" if normals else "")
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def make_wp_mesh(mesh: ObjectMesh, device=None) -> wp.Mesh:
    """The object's ``wp.Mesh`` (float32 points, object frame) with winding-number support (baking needs it)."""
    return wp.Mesh(
        points=wp.array(mesh.vertices.astype(np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(mesh.faces.reshape(-1), dtype=wp.int32, device=device),
        support_winding_number=True,
    )


def _read_cached(path: Path, normals: bool) -> SDFGrid | None:
    try:
        with np.load(path) as f:
            normal = f["normals"].astype(np.float32) if normals else None
            return SDFGrid(f["values"].astype(np.float32), f["origin"].astype(np.float64), float(f["spacing"]), normal)
    except READ_ERRORS:
        return None


def _lipschitz_violations(values: np.ndarray, spacing: float) -> np.ndarray:
    """(nx, ny, nz) bool: nodes whose value differs from a neighbour's by more than the spacing.

    A signed distance is 1-Lipschitz, so exact node values never do that; a wrong sign does.
    """
    tol = spacing * (1.0 + 1e-4) + 1e-6
    bad = np.zeros(values.shape, dtype=bool)
    for axis in range(3):
        jump = np.abs(np.diff(values, axis=axis)) > tol
        lower = [slice(None)] * 3
        upper = [slice(None)] * 3
        lower[axis] = slice(None, -1)
        upper[axis] = slice(1, None)
        bad[tuple(lower)] |= jump
        bad[tuple(upper)] |= jump
    return bad


def bake_grid(
    mesh: ObjectMesh,
    spacing: float = DEFAULT_SPACING,
    padding: float = DEFAULT_PADDING,
    device=None,
    cache: bool = True,
    wp_mesh: wp.Mesh | None = None,
    normals: bool = False,
) -> SDFGrid:
    """Bake (or read from the cache) the signed-distance grid of one mesh.

    Every node gets the exact distance (one mesh query per node, searched up to the grid's
    diagonal). Signs: the angle-weighted normal test, which fails where opposite faces are
    equidistant within its tolerance (the symmetry planes of a box, where grid nodes lie);
    nodes that break the 1-Lipschitz property against a neighbour are re-queried with the
    generalised winding number (robust, but O(faces) per node on meshes of few large triangles)
    until none is left. Open meshes use the winding number everywhere. ``wp_mesh`` reuses an
    existing ``wp.Mesh`` of this mesh (built with ``support_winding_number=True``). ``normals``
    also stores each node's closest-face normal (``SDFGrid.normals``).
    """
    path = cache_dir() / f"{grid_key(mesh, spacing, padding, normals)}.npz"
    if cache and path.is_file():
        grid = _read_cached(path, normals)
        if grid is not None:
            return grid
    origin, step, dims = grid_layout(mesh, spacing, padding)
    if wp_mesh is None:
        wp_mesh = make_wp_mesh(mesh, device)
    max_dist = float(step * np.linalg.norm(dims - 1)) + 1e-3
    axes = [(origin[a] + step * np.arange(dims[a])).astype(np.float32) for a in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def bake(points: np.ndarray, winding: bool) -> tuple[np.ndarray, np.ndarray]:
        points = wp.array(points, dtype=wp.vec3, device=wp_mesh.device)
        values, normal = sdf_kernels.bake_grid(wp_mesh, points, max_dist, winding, normals)
        return values.numpy(), normal.numpy()

    values, normal = bake(nodes, winding=not mesh.watertight)
    redone = np.zeros(values.size, dtype=bool)
    while True:
        suspect = np.flatnonzero(_lipschitz_violations(values.reshape(tuple(dims)), step).reshape(-1) & ~redone)
        if suspect.size == 0:
            break
        values[suspect], redone_normal = bake(nodes[suspect], winding=True)
        if normals:
            normal[suspect] = redone_normal
        redone[suspect] = True
    grid = SDFGrid(values.reshape(tuple(dims)), origin, step, normal.reshape(*dims, 3) if normals else None)
    if cache:
        extra = {} if grid.normals is None else {"normals": grid.normals}
        try:
            write_npz_atomic(path, values=grid.values, origin=grid.origin, spacing=np.float64(grid.spacing), **extra)
        except OSError as e:
            warnings.warn(f"cannot cache the distance grid in {path.parent} ({e}); set {CACHE_ENV} to a writable folder", stacklevel=2)
    return grid


class ObjectSDF:
    """Signed distance to O objects at once; each world picks its object by index.

    Attributes (Warp arrays on ``device``, fields of ``data``): ``mesh_id`` (O,) uint64,
    ``grid`` (G,) float32, ``grid_start`` (O,) int32, ``grid_dims`` (O,)
    vec3i, ``grid_origin`` (O,) vec3, ``grid_spacing`` (O,) float32, ``grid_upper`` (O,) vec3,
    ``grid_inv_spacing`` (O,) float32, ``grid_normal`` (G,) vec3 (when every grid has normals,
    else (0,)), ``band`` (metres).
    ``meshes`` (the ``ObjectMesh`` list), ``wp_meshes`` (kept alive here: ``mesh_id`` refers to
    them) and ``grids`` (the ``SDFGrid`` list) are kept too.
    """

    def __init__(self, meshes: list[ObjectMesh], wp_meshes: list[wp.Mesh], grids: list[SDFGrid], band: float, device=None):
        self.meshes = list(meshes)
        self.wp_meshes = list(wp_meshes)
        self.grids = list(grids)
        self.band = float(band)
        self.device = wp.get_device(device)
        sizes = [g.values.size for g in grids]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        if sum(sizes) >= 2**31:
            raise InputError(f"{sum(sizes)} grid nodes in all: more than int32 offsets hold; use a coarser spacing")
        d = self.device
        self.mesh_id = wp.array([m.id for m in wp_meshes], dtype=wp.uint64, device=d)
        self.grid = wp.array(np.concatenate([g.values.reshape(-1) for g in grids]), dtype=wp.float32, device=d)
        self.grid_start = wp.array(starts, dtype=wp.int32, device=d)
        self.grid_dims = wp.array(np.array([g.values.shape for g in grids]), dtype=wp.vec3i, device=d)
        self.grid_origin = wp.array(np.array([g.origin for g in grids]), dtype=wp.vec3, device=d)
        self.grid_spacing = wp.array([g.spacing for g in grids], dtype=wp.float32, device=d)
        upper = [g.origin + g.spacing * (np.array(g.values.shape) - 1) for g in grids]
        self.grid_upper = wp.array(np.array(upper), dtype=wp.vec3, device=d)
        self.grid_inv_spacing = wp.array([1.0 / g.spacing for g in grids], dtype=wp.float32, device=d)
        with_normals = all(g.normals is not None for g in grids)
        normal = np.concatenate([g.normals.reshape(-1, 3) for g in grids]) if with_normals else np.zeros((0, 3), np.float32)
        self.grid_normal = wp.array(normal, dtype=wp.vec3, device=d)
        data = sdf_kernels.ObjectSDFData()
        data.mesh_id = self.mesh_id
        data.grid = self.grid
        data.grid_start = self.grid_start
        data.grid_dims = self.grid_dims
        data.grid_origin = self.grid_origin
        data.grid_spacing = self.grid_spacing
        data.grid_upper = self.grid_upper
        data.grid_inv_spacing = self.grid_inv_spacing
        data.grid_normal = self.grid_normal
        data.band = self.band
        self.data = data

    @classmethod
    def build(
        cls,
        meshes: list[ObjectMesh],
        spacing: float = DEFAULT_SPACING,
        padding: float = DEFAULT_PADDING,
        band: float = DEFAULT_BAND,
        device=None,
        cache: bool = True,
        normals: bool = False,
    ) -> ObjectSDF:
        """Bake (or read cached) grids for ``meshes`` (with their node normals when ``normals``) and
        pack them; ``band`` in metres."""
        if not meshes:
            raise InputError("ObjectSDF.build needs at least one mesh")
        if not 0.0 <= band < padding:
            raise InputError(f"band ({band} m) must be in [0, padding = {padding} m)")
        wp_meshes = [make_wp_mesh(m, device) for m in meshes]
        grids = [bake_grid(m, spacing, padding, device, cache, wm, normals) for m, wm in zip(meshes, wp_meshes)]
        return cls(meshes, wp_meshes, grids, band, device)

    @property
    def num_objects(self) -> int:
        return len(self.meshes)

    @property
    def nbytes(self) -> int:
        """Bytes of the concatenated grids."""
        return int(sum(g.nbytes for g in self.grids))

    def _inputs(self, object_index, points) -> tuple[wp.array, wp.array]:
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        index = np.broadcast_to(np.asarray(object_index, dtype=np.int32), (points.shape[0],))
        if index.size and (index.min() < 0 or index.max() >= self.num_objects):
            raise InputError(f"object indices must lie in [0, {self.num_objects})")
        return (
            wp.array(np.ascontiguousarray(index), dtype=wp.int32, device=self.device),
            wp.array(points, dtype=wp.vec3, device=self.device),
        )

    def query_distance(self, object_index, points) -> np.ndarray:
        """Signed distances (N,) float32, metres, of points (N, 3) (object frames) to objects
        ``object_index`` (N,) or one int; NumPy in and out."""
        index, pts = self._inputs(object_index, points)
        return sdf_kernels.query_distance(self.data, index, pts).numpy()

    def query_distance_grad(self, object_index, points) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N,) float32 and outward unit gradients (N, 3) float32."""
        index, pts = self._inputs(object_index, points)
        distance, grad = sdf_kernels.query_distance_grad(self.data, index, pts)
        return distance.numpy(), grad.numpy()
