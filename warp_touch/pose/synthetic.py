"""Synthetic tactile contact clouds for tests and benchmarks (before real exploration runs).

The model of a short exploration:

- Pose: a uniformly random rotation; the centre of the mesh's bounding box lands within
  +-2 cm (uniform per axis) of ``WORKSPACE_CENTRE``.
- Reach: the explorer works from the ``EXPLORER_SIDE`` direction (+x world); the holder covers
  the other side. A surface point is reachable when its outward normal n satisfies
  n . EXPLORER_SIDE >= ``REACH_COS`` and the approach segment p + t n, 0 < t <= ``APPROACH``,
  does not hit the object (a fingertip can come in along the normal).
- Patches: K fingertip contacts (K = 20 'sparse', 60 'dense', anywhere on the reachable
  surface; 40 'local', all centres within ``LOCAL_RADIUS`` of one reachable anchor point), each
  an 8 mm disc (radius ``PATCH_RADIUS``) in the tangent plane at an area-uniform reachable
  centre, with 1 to 6 points drawn uniformly in the disc and moved to the closest point of the
  true surface (points not reachable there, by their closest triangle's normal, are dropped).
- Noise: positions + N(0, (1 mm)^2 I), each offset's length clipped to 3 mm; normals tilted by an
  angle |N(0, (5 deg)^2)| clipped to 15 deg, in a uniformly random tangent direction.
- Free space: per patch ``FREE_PER_PATCH`` points on the approach, the patch centre + t n with
  t uniform in [3 mm, 30 mm] and a lateral offset within the disc radius, kept only when the
  exact signed distance to the mesh is at least 2 mm outside.
- ``viewpoint_origin`` = WORKSPACE_CENTRE + ``EXPLORER_DISTANCE`` * EXPLORER_SIDE.

Everything is drawn from one ``np.random.default_rng(seed)``: the same seed gives the same
cloud. Exact mesh queries use Open3D's ``RaycastingScene`` (the mesh must be closed for the
signed distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from warp_touch.errors import InputError
from warp_touch.io import RunData
from warp_touch.metrics import sample_surface, transform_points

WORKSPACE_CENTRE = np.array([0.0, 0.0, 0.15])
"""World position the object is centred near, metres."""
EXPLORER_SIDE = np.array([1.0, 0.0, 0.0])
"""Unit world direction from the object towards the explorer."""
EXPLORER_DISTANCE = 0.3
"""Distance of the explorer's start position from the workspace centre, metres."""
REACH_COS = 0.3
"""Smallest n . EXPLORER_SIDE of a reachable surface point (normals within about 72.5 deg)."""
APPROACH = 0.03
"""Length of the clear approach segment along the normal a reachable point needs, metres."""
PATCHES = {"sparse": 20, "dense": 60, "local": 40}
"""Number of fingertip patches per density."""
PATCH_RADIUS = 0.004
"""Radius of a fingertip patch disc, metres (8 mm discs)."""
MAX_POINTS_PER_PATCH = 6
LOCAL_RADIUS = 0.05
"""'local': every patch centre lies within this distance of the anchor, metres."""
POSITION_SIGMA = 0.001
"""Standard deviation of the position noise per axis, metres (offsets clipped at 3 sigma)."""
NORMAL_SIGMA = np.deg2rad(5.0)
"""Standard deviation of the normal tilt angle, radians (clipped at 3 sigma)."""
OFFSET_RANGE = 0.02
"""Half-width of the uniform offset of the object's centre from the workspace centre, metres."""
FREE_PER_PATCH = 4
FREE_RANGE = (0.003, 0.03)
"""Distances of the free-space samples from the surface along the approach, metres."""
FREE_MARGIN = 0.002
"""Smallest signed distance (outside) of a kept free-space sample, metres."""
SURFACE_SAMPLES = 20000


@dataclass
class SyntheticCloud:
    """A synthetic contact cloud (world frame, metres, float64).

    Attributes:
        points: (N, 3) noisy contact positions.
        normals: (N, 3) noisy unit contact normals.
        patch: (N,) int32 patch index of each point (0..K-1, in touch order).
        object_pose: (4, 4) ground-truth object-to-world pose.
        viewpoint_origin: (3,) the explorer's start position.
        free_space: (M, 3) points outside the object on the explorer's approach paths.
        density: 'sparse', 'dense' or 'local'.
        anchor: (3,) the reachable point the 'local' patches surround; None otherwise.
    """

    points: np.ndarray
    normals: np.ndarray
    patch: np.ndarray
    object_pose: np.ndarray
    viewpoint_origin: np.ndarray
    free_space: np.ndarray
    density: str
    anchor: np.ndarray | None = None

    def to_run(self, mesh: str | None = None, seed: int | None = None) -> RunData:
        """The cloud as a run file record: ``step`` = patch index, ``finger`` and ``region`` = -1
        (unknown), no wrist poses (shape (0, 7)), ``meta`` naming the generator."""
        n = len(self.points)
        return RunData(points=self.points, normals=self.normals, step=self.patch,
                       finger=np.full(n, -1, np.int8), region=np.full(n, -1, np.int8),
                       wrist_poses=np.zeros((0, 7), np.float32), viewpoint_origin=self.viewpoint_origin,
                       object_pose=self.object_pose, mesh=mesh, free_space=self.free_space,
                       meta={"generator": "warp_touch.pose.synthetic", "density": self.density, "seed": seed})


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) uniformly random rotations (normalised 4-D Gaussian quaternions, x y z w)."""
    q = rng.normal(size=(n, 4))
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_pose(vertices, rng: np.random.Generator) -> np.ndarray:
    """A random object-to-world pose: uniform rotation, bounding-box centre within
    +-OFFSET_RANGE of WORKSPACE_CENTRE."""
    v = np.asarray(vertices, dtype=np.float64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    pose = np.eye(4)
    pose[:3, :3] = random_rotations(1, rng)[0]
    pose[:3, 3] = WORKSPACE_CENTRE + rng.uniform(-OFFSET_RANGE, OFFSET_RANGE, 3) - pose[:3, :3] @ centre
    return pose


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (N, 3) orthogonal to unit normals n (N, 3) and to each other."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = _unit(np.cross(n, helper))
    return u, np.cross(n, u)


class _Scene:
    """Exact closest-point, ray and signed-distance queries on a world-frame mesh (Open3D)."""

    def __init__(self, vertices_world: np.ndarray, faces: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices_world.astype(np.float32)),
                                 o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))

    def closest(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
        return r["points"].numpy().astype(np.float64), _unit(r["primitive_normals"].numpy().astype(np.float64))

    def clear(self, p: np.ndarray, d: np.ndarray, length: float) -> np.ndarray:
        rays = np.hstack([p + 1e-4 * d, d]).astype(np.float32)
        return self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() > length

    def signed_distance(self, q: np.ndarray) -> np.ndarray:
        return self.scene.compute_signed_distance(o3d.core.Tensor(q.astype(np.float32))).numpy().astype(np.float64)


def _reachable(scene: _Scene, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    mask = n @ EXPLORER_SIDE >= REACH_COS
    mask[mask] = scene.clear(p[mask], n[mask], APPROACH)
    return mask


def make_cloud(vertices, faces, density: str = "sparse", seed: int = 0, object_pose=None) -> SyntheticCloud:
    """A seeded synthetic tactile cloud of a mesh (see the module docstring for the model).

    Args:
        vertices: (V, 3) model vertices, object frame, metres.
        faces: (F, 3) triangle vertex indices (a closed mesh).
        density: 'sparse' (20 patches), 'dense' (60) or 'local' (40 within 5 cm of an anchor).
        seed: seed of the ``np.random.default_rng`` generator.
        object_pose: (4, 4) object-to-world pose, or None for a random one.

    Returns:
        A :class:`SyntheticCloud`.
    """
    if density not in PATCHES:
        raise InputError(f"unknown density '{density}'; choose one of {', '.join(PATCHES)}")
    rng = np.random.default_rng(seed)
    pose = random_pose(vertices, rng) if object_pose is None else np.asarray(object_pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise InputError(f"object_pose must be a finite 4x4 object-to-world matrix, got shape {pose.shape}")
    v_world = transform_points(pose, vertices)
    scene = _Scene(v_world, faces)
    samples, sample_normals = sample_surface(v_world, faces, SURFACE_SAMPLES, int(rng.integers(2**31)))
    reachable = np.flatnonzero(_reachable(scene, samples, sample_normals))
    if len(reachable) == 0:
        raise InputError("no surface of this mesh is reachable from the explorer's side; "
                         "check that the mesh is closed and in metres")
    k = PATCHES[density]
    anchor = None
    if density == "local":
        anchor = samples[rng.choice(reachable)]
        reachable = reachable[np.linalg.norm(samples[reachable] - anchor, axis=1) <= LOCAL_RADIUS]
    centres_idx = rng.choice(reachable, size=k, replace=len(reachable) < k)
    centres, centre_normals = samples[centres_idx], sample_normals[centres_idx]

    counts = rng.integers(1, MAX_POINTS_PER_PATCH + 1, size=k)
    patch = np.repeat(np.arange(k, dtype=np.int32), counts)
    u, w = _tangent_basis(centre_normals)
    r = PATCH_RADIUS * np.sqrt(rng.random(len(patch)))
    phi = rng.uniform(0.0, 2.0 * np.pi, len(patch))
    disc = centres[patch] + (r * np.cos(phi))[:, None] * u[patch] + (r * np.sin(phi))[:, None] * w[patch]
    points, normals = scene.closest(disc)
    keep = _reachable(scene, points, normals)
    points, normals, patch = points[keep], normals[keep], patch[keep]

    offset = rng.normal(0.0, POSITION_SIGMA, points.shape)
    length = np.linalg.norm(offset, axis=1, keepdims=True)
    points = points + offset * np.minimum(1.0, 3.0 * POSITION_SIGMA / np.maximum(length, 1e-300))
    tu, tw = _tangent_basis(normals)
    tilt = np.minimum(np.abs(rng.normal(0.0, NORMAL_SIGMA, len(points))), 3.0 * NORMAL_SIGMA)
    psi = rng.uniform(0.0, 2.0 * np.pi, len(points))
    direction = np.cos(psi)[:, None] * tu + np.sin(psi)[:, None] * tw
    normals = _unit(np.cos(tilt)[:, None] * normals + np.sin(tilt)[:, None] * direction)

    fi = np.repeat(np.arange(k), FREE_PER_PATCH)
    fu, fw = u[fi], w[fi]
    fr = PATCH_RADIUS * np.sqrt(rng.random(len(fi)))
    fphi = rng.uniform(0.0, 2.0 * np.pi, len(fi))
    ft = rng.uniform(*FREE_RANGE, len(fi))
    free = (centres[fi] + ft[:, None] * centre_normals[fi]
            + (fr * np.cos(fphi))[:, None] * fu + (fr * np.sin(fphi))[:, None] * fw)
    free = free[scene.signed_distance(free) >= FREE_MARGIN]

    origin = WORKSPACE_CENTRE + EXPLORER_DISTANCE * EXPLORER_SIDE
    return SyntheticCloud(points=points, normals=normals, patch=patch, object_pose=pose, viewpoint_origin=origin,
                          free_space=free, density=density, anchor=anchor)
