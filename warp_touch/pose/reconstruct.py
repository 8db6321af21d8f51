"""Surface reconstruction of a contact cloud: ball pivoting, uniform resampling, oriented splats.

As in the paper's Pose Estimation section: a ball-pivoting surface (Open3D's implementation)
through the contacts, with radii from the point spacing, resampled uniformly into a dense cloud
with normals. Contacts that no triangle uses, or the whole cloud when it is too small or the
pivoting fails, become oriented splats: discs in the plane normal to the measured normal.
All arrays are world-frame metres; normals are unit and outward (towards the explorer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

MIN_BPA_POINTS = 12
BPA_RADIUS_FACTORS = (1.5, 3.0, 6.0)
MIN_SPACING = 1.0e-4
"""Smallest point spacing the pivoting radii are derived from (duplicated contacts), metres."""


@dataclass
class Surface:
    """A dense resampling of the reconstructed surface.

    points: (S, 3) float64 metres; normals: (S, 3) float64 unit, outward; method: "ball_pivoting"
    or "splats"; triangles: number of ball-pivoting triangles (0 for splats); spacing: the
    contacts' median nearest-neighbour distance, metres.
    """

    points: np.ndarray
    normals: np.ndarray
    method: str
    triangles: int
    spacing: float


def point_spacing(points: np.ndarray) -> float:
    """Median distance of each point to its nearest other point, metres."""
    dist, _ = cKDTree(points).query(points, k=2)
    return float(np.median(dist[:, 1]))


def ball_pivoting(points: np.ndarray, normals: np.ndarray, spacing: float) -> np.ndarray:
    """Triangles (T, 3) int64 of Open3D's ball pivoting through the points, radii = spacing x factors."""
    import open3d as o3d  # about a second to import: only the surface reconstruction needs it

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    radii = o3d.utility.DoubleVector([spacing * f for f in BPA_RADIUS_FACTORS])
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, radii)
    return np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)


def _sample_triangles(points, normals, triangles, n, rng):
    """n area-uniform samples of the triangles, normals oriented by the vertices' measured normals."""
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    face_n = cross / np.maximum(2.0 * area, 1e-18)[:, None]
    measured = normals[triangles].sum(axis=1)
    face_n *= np.where(np.einsum("ij,ij->i", face_n, measured) < 0.0, -1.0, 1.0)[:, None]
    tri = rng.choice(len(triangles), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    return pts, face_n[tri]


def splats(points: np.ndarray, normals: np.ndarray, radius: float, per_point: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Discs of ``radius`` metres around each point, normal to its normal: (N * per_point, 3) each."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    r = radius * np.sqrt(rng.random((len(points), per_point)))
    phi = 2.0 * np.pi * rng.random((len(points), per_point))
    offset = (r * np.cos(phi))[..., None] * e1[:, None] + (r * np.sin(phi))[..., None] * e2[:, None]
    pts = points[:, None] + offset
    nrm = np.broadcast_to(normals[:, None], pts.shape)
    return pts.reshape(-1, 3), nrm.reshape(-1, 3).copy()


def reconstruct_surface(points: np.ndarray, normals: np.ndarray, n_samples: int = 2000, seed: int = 0) -> Surface:
    """Ball-pivoting surface of the contacts, resampled to about ``n_samples`` oriented points.

    Args:
        points: (N, 3) contact points, metres.
        normals: (N, 3) unit outward contact normals.
        n_samples: total number of samples to return (approximately, splats round per point).
        seed: seed of the resampling.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    rng = np.random.default_rng(seed)
    spacing = point_spacing(points)
    splat_radius = float(np.clip(spacing, 1.0e-3, 4.0e-3))
    enough = len(points) >= MIN_BPA_POINTS
    triangles = ball_pivoting(points, normals, max(spacing, MIN_SPACING)) if enough else np.zeros((0, 3), np.int64)
    edges = points[triangles[:, 1:]] - points[triangles[:, :1]]
    triangles = triangles[np.linalg.norm(np.cross(edges[:, 0], edges[:, 1]), axis=1) > 1e-12]
    if len(triangles) == 0:
        per_point = max(1, n_samples // len(points))
        pts, nrm = splats(points, normals, splat_radius, per_point, rng)
        return Surface(pts, nrm, "splats", 0, spacing)
    lonely = np.setdiff1d(np.arange(len(points)), np.unique(triangles))
    per_point = max(1, n_samples // len(points))
    n_tri = max(1, n_samples - per_point * len(lonely))
    pts, nrm = _sample_triangles(points, normals, triangles, n_tri, rng)
    if len(lonely):
        sp, sn = splats(points[lonely], normals[lonely], splat_radius, per_point, rng)
        pts, nrm = np.concatenate([pts, sp]), np.concatenate([nrm, sn])
    return Surface(pts, nrm, "ball_pivoting", len(triangles), spacing)
