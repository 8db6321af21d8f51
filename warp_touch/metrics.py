"""Pose and coverage metrics shared by the simulator and the pose estimator (NumPy, float64).

Poses are 4x4 object-to-world matrices (float64); points are metres.

- ADD: mean distance between the model points under the estimated and the true pose.
- ADD-S: mean over the model points under the estimated pose of the distance to the closest
  model point under the true pose (symmetry-aware).
- AUC of ADD-S (PoseCNN / YCB-Video): area under the accuracy-vs-threshold curve for
  thresholds 0 to 0.10 m, normalised to 1. For one case it is 1 - min(ADD-S, 0.1) / 0.1.
- Coverage IoU (the paper's IoU, as AcTExplore computes it): the fraction of dense uniform
  ground-truth surface samples within 5 mm of some contact, contacts first de-duplicated on a
  2 mm grid.
- Voxel IoU: |C & S| / |C | S| over voxels in the object frame, C the voxels occupied by the
  contacts and S the voxels occupied by dense surface samples.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from warp_touch.errors import InputError

MODEL_POINTS = 2000
"""Number of uniform surface samples for ADD and ADD-S (fixed seed)."""

AUC_MAX_THRESHOLD = 0.1
"""Largest ADD-S threshold of the AUC curve, metres."""

COVERAGE_SAMPLES = 20000
"""Default number of dense ground-truth surface samples for the IoU metrics."""

VOXEL_SIZE = 0.005
"""Default voxel edge of the voxel IoU, metres."""


def sample_surface(vertices, faces, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on a triangle mesh and the normals of their triangles.

    Args:
        vertices: (V, 3) vertex positions, metres.
        faces: (F, 3) vertex indices of the triangles (counter-clockwise seen from outside).
        n: number of samples.
        seed: seed of the ``np.random.default_rng`` generator.

    Returns:
        points (n, 3) float64 and unit normals (n, 3) float64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"mesh arrays have shapes {v.shape} and {f.shape}; pass vertices (V, 3) and faces (F, 3) with F > 0")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    if not area2.sum() > 0.0:
        raise InputError("the mesh has zero surface area; pass a mesh with non-degenerate triangles")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=n, p=area2 / area2.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    wa, wb, wc = 1.0 - r1, r1 * (1.0 - r2), r1 * r2
    points = wa[:, None] * a[tri] + wb[:, None] * b[tri] + wc[:, None] * c[tri]
    normals = cross[tri] / np.maximum(area2[tri], 1e-300)[:, None]
    return points, normals


def sample_model_points(vertices, faces, n: int = MODEL_POINTS, seed: int = 0) -> np.ndarray:
    """Uniform surface samples (n, 3) float64 in the object frame for ADD / ADD-S, fixed seed."""
    return sample_surface(vertices, faces, n, seed)[0]


def transform_points(pose, points) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points; returns (N, 3) float64."""
    pose, points = np.asarray(pose, dtype=np.float64), np.asarray(points, dtype=np.float64)
    if pose.shape != (4, 4) or points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"pose {pose.shape} and points {points.shape}: pass a 4x4 pose and (N, 3) points")
    return points @ pose[:3, :3].T + pose[:3, 3]


def add(pose_est, pose_gt, model_points) -> float:
    """ADD, metres: mean ||T_est p - T_gt p|| over the model points p (object frame)."""
    diff = transform_points(pose_est, model_points) - transform_points(pose_gt, model_points)
    return float(np.linalg.norm(diff, axis=1).mean())


def add_s(pose_est, pose_gt, model_points) -> float:
    """ADD-S, metres: mean over p of min_q ||T_est p - T_gt q|| over the model points p, q."""
    tree = cKDTree(transform_points(pose_gt, model_points))
    dist, _ = tree.query(transform_points(pose_est, model_points), k=1)
    return float(dist.mean())


def auc_add_s(values, max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """Area under the ADD-S accuracy curve for thresholds 0..max_threshold, normalised to 1.

    The accuracy at threshold t is the fraction of cases with ADD-S <= t, a right-continuous
    step function of t; this integrates it exactly (as PoseCNN's VOCap does) between its steps
    at the sorted values. Non-finite values (failed estimates) count as never accurate.

    Args:
        values: ADD-S per case, metres (any shape, flattened).
        max_threshold: upper end of the threshold range, metres.

    Returns:
        AUC in [0, 1]; for one case 1 - min(ADD-S, max_threshold) / max_threshold.
    """
    d = np.asarray(values, dtype=np.float64).ravel()
    if d.size == 0:
        raise InputError("auc_add_s got no values; pass at least one ADD-S value")
    d = np.sort(np.where(np.isfinite(d), np.minimum(d, max_threshold), max_threshold))
    steps = np.append(d, max_threshold)
    accuracy = np.arange(1, d.size + 1) / d.size
    return float(np.sum(accuracy * np.diff(steps)) / max_threshold)


def _object_frame_contacts(contact_points_world, object_pose) -> np.ndarray:
    p = np.asarray(contact_points_world, dtype=np.float64).reshape(-1, 3)
    pose = np.asarray(object_pose, dtype=np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(pose))):
        raise InputError("contact points or object pose contain NaN or inf; pass finite values")
    return transform_points(np.linalg.inv(pose), p)


def deduplicate(points, cell: float) -> np.ndarray:
    """Voxel-grid filter: one point per occupied cell of edge ``cell`` (metres), the centroid of its points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return p
    _, inverse, counts = np.unique(np.floor(p / cell).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), p)
    return sums / counts[:, None]


def coverage_iou(contact_points_world, vertices, faces, object_pose, n_samples: int = COVERAGE_SAMPLES,
                 radius: float = 0.005, dedup: float = 0.002, seed: int = 0) -> float:
    """The paper's IoU: fraction of ground-truth surface samples within ``radius`` of some contact.

    Contacts (world frame) are taken to the object frame with the inverse of ``object_pose``,
    de-duplicated on a ``dedup`` grid (cell centroids), and ``n_samples`` area-uniform surface
    samples (fixed ``seed``) count as covered when a de-duplicated contact lies within
    ``radius`` (metres, inclusive). Returns a value in [0, 1]; 0 for no contacts.
    """
    contacts = deduplicate(_object_frame_contacts(contact_points_world, object_pose), dedup)
    if len(contacts) == 0:
        return 0.0
    samples = sample_model_points(vertices, faces, n_samples, seed)
    dist, _ = cKDTree(contacts).query(samples, k=1)
    return float(np.mean(dist <= radius))


def voxel_iou(contact_points_world, vertices, faces, object_pose, voxel: float = VOXEL_SIZE,
              n_samples: int = COVERAGE_SAMPLES, seed: int = 0) -> float:
    """Voxel IoU in the object frame on a grid of edge ``voxel`` (metres) anchored at the origin.

    C is the set of voxels (integer cells floor(p / voxel)) holding at least one contact
    (contacts taken to the object frame with the inverse of ``object_pose``); S is the set of
    voxels holding at least one of ``n_samples`` area-uniform surface samples (fixed ``seed``).
    Returns |C & S| / |C | S| in [0, 1]: contacts off the surface's voxels only enlarge the union.
    """
    contacts = _object_frame_contacts(contact_points_world, object_pose)
    if len(contacts) == 0:
        return 0.0
    samples = sample_model_points(vertices, faces, n_samples, seed)
    cells_c = {tuple(c) for c in np.floor(contacts / voxel).astype(np.int64)}
    cells_s = {tuple(c) for c in np.floor(samples / voxel).astype(np.int64)}
    return len(cells_c & cells_s) / len(cells_c | cells_s)


def mean_rows(rows: list[dict], group_keys: list[str], value_keys: list[str], label_key: str = "object",
              label: str = "ALL") -> list[dict]:
    """Mean rows over ``label_key``: one row per distinct combination of ``group_keys``.

    Each returned row has ``label_key`` = ``label``, the group keys, and the arithmetic mean of
    every key in ``value_keys`` over the rows of its group (in order of first appearance).
    """
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in group_keys), []).append(row)
    out = []
    for key, members in groups.items():
        row = {label_key: label, **dict(zip(group_keys, key))}
        for k in value_keys:
            row[k] = float(np.mean([m[k] for m in members]))
        out.append(row)
    return out


def _format_cell(value) -> str:
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4f}" if abs(value) >= 1e-3 or value == 0.0 else f"{value:.2e}"
    return str(value)


def summary_table(rows: list[dict], columns: list[str] | None = None) -> str:
    """Format rows (dicts) as an aligned plain-text table, one line per row, header first.

    ``columns`` picks and orders the keys (default: the keys of the first row). Floats get four
    decimals (scientific below 1e-3), everything else ``str``. Text columns are left-aligned,
    numbers right-aligned.
    """
    if not rows:
        return "(no rows)"
    columns = list(rows[0]) if columns is None else columns
    cells = [[_format_cell(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    numeric = [all(isinstance(row.get(c), (int, float)) for row in rows) for c in columns]

    def line(values):
        return "  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(values, widths, numeric)).rstrip()

    header = line(columns)
    return "\n".join([header, "-" * len(header), *(line(r) for r in cells)])
