"""Does an estimate fit? The cloud's size against the model's, and the contacts' distances to the
posed model (``docs/pose.md``, "When an estimate is refused").

The estimator always returns its best pose, however badly the model fits: a cloud in
millimetres, a random cloud or the wrong model still gets one, with a low score. Two checks
turn that into a verdict:

- ``check_cloud_extent``: contacts lie on the object, so the cloud cannot be wider than the
  model (its bounding-box diagonal, plus ``EXTENT_SLACK``); a wider cloud is a unit error, bad
  input, refused before the search.
- ``fit_verdict``: the fraction of contacts whose distance to the posed model's surface lies
  within ``FIT_TOLERANCE`` of the contact offset (the distance the sensors fire in front of the
  surface). Below ``FIT_FLOOR`` the estimate is refused: no pose of the model explains the
  contacts. Distances are exact (closest points on the triangles, a Warp mesh query),
  independent of the estimator's grids.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_touch.errors import InputError

FIT_TOLERANCE = 0.002
"""A contact fits when its distance to the posed model's surface is within this of the contact
offset [m]: above the residuals of good estimates (simulated runs: 90 % of contacts within
0.4 mm; the noisy synthetic clouds: median 0.6 mm), below the gaps of a wrong model."""
FIT_FLOOR = 0.9
"""Smallest fraction of fitting contacts of an accepted estimate (calibrated in ``docs/pose.md``)."""
MAX_CLOUD_POINTS = 20_000
"""Most contacts ``estimate`` fits; a larger cloud is voxel-downsampled to at most this many
(``downsample_cloud``), with a warning (docs/hostile.md)."""
EXTENT_SLACK = 0.01
"""A cloud may be this much wider than the model's bounding-box diagonal [m] (contact offset, noise)."""

_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1],
                        [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], dtype=np.float64)
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)


@dataclass
class FitVerdict:
    """Whether an estimated pose explains the contacts.

    accepted: ``inlier_fraction >= FIT_FLOOR``; inlier_fraction: the fraction of contacts within
    ``FIT_TOLERANCE`` of the contact offset from the posed model's surface; median_residual_m:
    the median over the contacts of | distance to the surface - contact offset | [m]; reason:
    why it was refused (one line naming the fix), None when accepted.
    """

    accepted: bool
    inlier_fraction: float
    median_residual_m: float
    reason: str | None = None

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "inlier_fraction": self.inlier_fraction,
                "median_residual_m": self.median_residual_m, "reason": self.reason}


def cloud_width(points: np.ndarray) -> float:
    """A lower bound of the cloud's diameter [m]: its largest extent along 13 directions (the
    axes, face and body diagonals), within 1 - cos(27 degrees) of the true diameter."""
    proj = np.asarray(points, dtype=np.float64) @ _DIRECTIONS.T
    return float((proj.max(axis=0) - proj.min(axis=0)).max())


def downsample_cloud(points: np.ndarray, normals: np.ndarray, max_points: int = MAX_CLOUD_POINTS,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` of the contacts, one per occupied cell of a cubic voxel grid.

    The cell grows by 1.25 from a quarter of width / sqrt(max_points) (the cloud's width) until at most ``max_points``
    cells are occupied; each cell keeps one of its contacts (the first of a permutation seeded
    by ``seed``) with that contact's own normal, so the normals stay unit and consistent.
    points, normals: (N, 3) float64, metres; returns the kept (M, 3) points and normals in
    their original order, M <= ``max_points``, with a warning saying how many were kept when
    any were dropped; a cloud of at most ``max_points`` comes back unchanged.
    """
    n = len(points)
    if n <= max_points:
        return points, normals
    lo = points.min(axis=0)
    cell = max(cloud_width(points), 1e-9) / 4.0 / np.sqrt(max_points)
    order = np.random.default_rng(seed).permutation(n)
    while True:
        keys = np.floor((points[order] - lo) / cell).astype(np.int64)
        dims = keys.max(axis=0) + 1
        _, first = np.unique((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2], return_index=True)
        if len(first) <= max_points:
            break
        cell *= 1.25
    kept = np.sort(order[first])
    warnings.warn(f"the cloud's {n:,} contacts were voxel-downsampled ({cell * 1000:.3g} mm cells) to {len(kept):,} "
                  f"(at most {max_points:,}) for the estimate", stacklevel=3)
    return points[kept], normals[kept]


def check_cloud_extent(points, vertices) -> None:
    """InputError when the contact cloud (N, 3) [m] is wider than the model with vertices (V, 3)
    [m] can be at any pose (its bounding-box diagonal plus ``EXTENT_SLACK``): a unit error, and
    the message says which scale would fix it."""
    width = cloud_width(points)
    vertices = np.asarray(vertices, dtype=np.float64)
    diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    if width <= diagonal + EXTENT_SLACK:
        return
    ratio = width / diagonal
    if ratio > 100.0:
        fix = "it looks like millimetres: multiply its points by 0.001"
    elif ratio > 10.0:
        fix = "it looks like centimetres: multiply its points by 0.01"
    else:
        fix = "check that the cloud and the model (--mesh, --scale) are the same object, both in metres"
    raise InputError(f"the contact cloud is {width:.3g} m across, {ratio:.3g} times the model's {diagonal:.3g} m, "
                     f"but contacts lie on the object; {fix}")


@wp.kernel
def _surface_distance_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float,
                             distance: wp.array(dtype=wp.float32)):
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[i], max_dist)
    distance[i] = max_dist
    if q.result:
        distance[i] = wp.length(points[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))


def surface_distance(mesh: wp.Mesh, points: np.ndarray, max_dist: float) -> np.ndarray:
    """(N,) float64 unsigned distances [m] of object-frame ``points`` (N, 3) to the triangles of
    ``mesh``, capped at ``max_dist`` [m] (exact closest-point queries on the mesh's BVH)."""
    x = wp.array(np.asarray(points, dtype=np.float32), dtype=wp.vec3, device=mesh.device)
    out = wp.empty(len(points), dtype=wp.float32, device=mesh.device)
    wp.launch(_surface_distance_kernel, dim=len(points), inputs=[mesh.id, x, float(max_dist)], outputs=[out],
              device=mesh.device)
    return out.numpy().astype(np.float64)


def fit_verdict(pose, points, vertices, faces, contact_offset: float = 0.0, mesh: wp.Mesh | None = None) -> FitVerdict:
    """The verdict on ``pose`` (4, 4) object-to-world for contacts ``points`` (N, 3) world [m]
    on the model ``vertices`` (V, 3) [m], ``faces`` (F, 3), whose sensors fire
    ``contact_offset`` [m] in front of the surface (see the module docstring). ``mesh``: the
    model as a ``wp.Mesh`` when one is built already (the estimator's), else one is built on
    Warp's default device."""
    pose = np.asarray(pose, dtype=np.float64)
    local = (np.asarray(points, dtype=np.float64) - pose[:3, 3]) @ pose[:3, :3]
    if mesh is None:
        mesh = wp.Mesh(points=wp.array(np.asarray(vertices, dtype=np.float32), dtype=wp.vec3),
                       indices=wp.array(np.asarray(faces, dtype=np.int32).reshape(-1), dtype=wp.int32))
    distance = surface_distance(mesh, local, max_dist=1.0e6)
    residual = np.abs(distance - contact_offset)
    inliers = float(np.mean(residual <= FIT_TOLERANCE))
    median = float(np.median(residual))
    reason = None
    if inliers < FIT_FLOOR:
        reason = (f"the model fits the contacts nowhere: at the best pose only {100 * inliers:.0f} % of them lie within "
                  f"{1000 * FIT_TOLERANCE:g} mm of its surface (median {1000 * median:.1f} mm off; an accepted estimate "
                  f"needs {100 * FIT_FLOOR:.0f} %); check the mesh, its --scale and the cloud's units")
    return FitVerdict(inliers >= FIT_FLOOR, inliers, median, reason)
