"""Open3D registration baselines for contact-cloud pose estimation (the peers of our estimator).

Both register the contact cloud (source, world frame) onto dense samples of the model surface
(target, object frame, with the triangles' normals) and return the inverse of that transform,
the object-to-world pose. Registering the partial cloud onto the complete model (rather than the
other way round) gives every contact a true correspondence.

- :func:`fpfh_ransac_icp`: FPFH features on the voxel-filtered cloud and model samples, RANSAC
  global registration on feature matches, then coarse-to-fine point-to-plane ICP.
- :func:`multistart_icp`: point-to-plane ICP from ``starts`` seeded uniformly random rotations,
  each started with the cloud's centroid set back from the model's centre along the cloud's
  mean normal; the best start has the largest fitness (fraction of contacts within
  ``ICP_FINE`` of the model), ties broken by the smaller inlier RMSE.

Open3D uses all threads it is allowed; ``warp-touch bench pose`` sets one thread with
``open3d.utility.set_max_threads(1)`` for a single-core comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from warp_touch.errors import InputError
from warp_touch.metrics import sample_surface
from warp_touch.pose.synthetic import random_rotations

MODEL_SAMPLES = 12000
"""Area-uniform model surface samples used as the registration target."""
VOXEL = 0.005
"""FPFH voxel size, metres; the normal and feature radii are multiples of it."""
FPFH_RADIUS = 5.0 * VOXEL
FPFH_MAX_NN = 100
RANSAC_DISTANCE = 1.5 * VOXEL
RANSAC_ITERATIONS = 100000
RANSAC_CONFIDENCE = 1.0
"""Confidence 1.0: RANSAC runs all its iterations (no early stop on these small, partial clouds)."""
ICP_COARSE = 0.02
"""Coarse ICP correspondence distance, metres."""
ICP_FINE = 0.005
"""Fine ICP correspondence distance, metres (also the fitness threshold of multi-start ICP)."""
ICP_ITERATIONS = 30
STARTS = 64
"""Default number of initial rotations of :func:`multistart_icp`."""


@dataclass
class BaselineResult:
    """pose: (4, 4) float64 object-to-world; score: ICP fitness in [0, 1] (fraction of contacts
    within ICP_FINE of the model); rmse: inlier RMSE, metres; time_s: wall-clock seconds."""

    pose: np.ndarray
    score: float
    rmse: float
    time_s: float


def _cloud(points, normals) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def _inputs(points, normals, vertices, faces, seed: int):
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise InputError(f"points {p.shape} and normals {n.shape} must both be (N, 3)")
    if len(p) < 3:
        raise InputError(f"the cloud has {len(p)} points; registration needs at least 3")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
        raise InputError("the cloud contains NaN or inf values; remove those points")
    model_p, model_n = sample_surface(vertices, faces, MODEL_SAMPLES, seed)
    return _cloud(p, n), _cloud(model_p, model_n)


def _icp(source, target, init: np.ndarray):
    """Coarse-to-fine point-to-plane ICP of source onto target from ``init`` (4x4)."""
    method = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS)
    transform = init
    for distance in (ICP_COARSE, ICP_FINE):
        transform = o3d.pipelines.registration.registration_icp(source, target, distance, transform, method,
                                                                criteria).transformation
    return o3d.pipelines.registration.evaluate_registration(source, target, ICP_FINE, transform), transform


def _result(evaluation, transform, start: float) -> BaselineResult:
    return BaselineResult(pose=np.linalg.inv(np.asarray(transform)), score=float(evaluation.fitness),
                          rmse=float(evaluation.inlier_rmse), time_s=time.perf_counter() - start)


def _fpfh(pc: o3d.geometry.PointCloud):
    return o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=FPFH_RADIUS, max_nn=FPFH_MAX_NN))


def fpfh_ransac_icp(points, normals, vertices, faces, seed: int = 0) -> BaselineResult:
    """FPFH + RANSAC global registration, then point-to-plane ICP.

    Args:
        points: (N, 3) contacts, world frame, metres. normals: (N, 3) unit contact normals.
        vertices: (V, 3) model vertices, object frame, metres. faces: (F, 3) triangles.
        seed: seeds the model sampling and Open3D's RANSAC generator.

    Returns:
        :class:`BaselineResult` with the object-to-world pose.
    """
    start = time.perf_counter()
    source, target = _inputs(points, normals, vertices, faces, seed)
    source_down, target_down = source.voxel_down_sample(VOXEL), target.voxel_down_sample(VOXEL)
    o3d.utility.random.seed(int(seed) % 2**31)
    reg = o3d.pipelines.registration
    ransac = reg.registration_ransac_based_on_feature_matching(
        source_down, target_down, _fpfh(source_down), _fpfh(target_down), False, RANSAC_DISTANCE,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(RANSAC_DISTANCE)],
        reg.RANSACConvergenceCriteria(RANSAC_ITERATIONS, RANSAC_CONFIDENCE))
    evaluation, transform = _icp(source, target, ransac.transformation)
    return _result(evaluation, transform, start)


def multistart_icp(points, normals, vertices, faces, seed: int = 0, starts: int = STARTS) -> BaselineResult:
    """Point-to-plane ICP from ``starts`` random initial rotations; the best fitness wins.

    Each start rotates the cloud by R and translates it so that its centroid c sits at the
    model's bounding-box centre o plus R m * h, m the cloud's mean normal and h a quarter of the
    model's mean bounding-box extent: the contacts start on the model's side their normals point to.
    Arguments as :func:`fpfh_ransac_icp`; ``seed`` also seeds the rotations.
    """
    start = time.perf_counter()
    source, target = _inputs(points, normals, vertices, faces, seed)
    p = np.asarray(source.points)
    m = np.asarray(source.normals).mean(axis=0)
    m = m / max(np.linalg.norm(m), 1e-12)
    v = np.asarray(vertices, dtype=np.float64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    setback = 0.25 * float(np.mean(v.max(axis=0) - v.min(axis=0)))
    best = None
    for rotation in random_rotations(starts, np.random.default_rng(seed)):
        init = np.eye(4)
        init[:3, :3] = rotation
        init[:3, 3] = centre + setback * (rotation @ m) - rotation @ p.mean(axis=0)
        evaluation, transform = _icp(source, target, init)
        if best is None or (evaluation.fitness, -evaluation.inlier_rmse) > (best[0].fitness, -best[0].inlier_rmse):
            best = (evaluation, transform)
    return _result(*best, start)
