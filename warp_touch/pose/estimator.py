"""Pose estimation from a tactile contact cloud and the object's model mesh.

Pipeline (paper, Sec. Pose Estimation, with our own refinement in place of FoundationPose):

1. Reconstruct (when ``weight_depth`` > 0, off by default): ball-pivoting surface through the
   contacts, resampled densely (``reconstruct``).
2. Render (likewise): depth images of that surface from ``n_views`` pinhole viewpoints around the explorer's
   start position (``viewpoint_origin``), facing the cloud centre (``kernels/render.py``). Each
   front-most pixel becomes an observed depth ray.
3. Hypotheses: a rotation grid (``grid_viewpoints`` directions on a Fibonacci sphere x
   ``grid_inplane`` in-plane angles, rotated by a seeded random rotation), each with
   1 + ``anchors`` translations (``_hypotheses``): 42 x 12 x 4 = 2016 by default.
4. Refine all hypotheses in one batch by damped Gauss-Newton (Levenberg-Marquardt with
   per-hypothesis accept/reject) on an SE(3) twist, with analytic Jacobians
   (``kernels/pose_loss.py``): coarse stages on a baked signed-distance grid, pruning to the best
   distinct hypotheses, then the full loss with exact mesh distances and the render-and-compare
   depth rays. On the CPU a large batch is split over ``cpu_threads`` threads (one Warp launch
   runs on one thread); the split does not change any hypothesis's arithmetic. The finalists are
   distinct placements (``distinct_placements``: symmetric copies of one placement count once).
   ``estimate_batch`` refines the hypotheses of many clouds, each with its own model, in the
   same launches (``pose_loss.cloud_pose_system``); pruning and ranking stay per cloud, so each
   cloud comes out as it does alone (``estimate`` is the batch of one).
5. Rank the finalists by the loss (its free-space term counted ``free_rank_factor`` times) plus
   ``weight_coverage`` times the fraction of explorer-facing model surface near the cloud that no
   contact touched (``_Cloud.uncovered``), refine the best further, return it with a ranked
   list.

Poses are 4x4 object-to-world matrices (float64) at this interface; Warp transforms (quaternion
xyzw) inside. ``free_space`` marks space the hand swept through without touching: an (M, 3)
array of points known to lie outside the object (each the centre of a ball of radius
``config.free_space_radius`` free of the object) or an (M, 4) array (x, y, z, radius).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import warp as wp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from warp_touch.errors import InputError
from warp_touch.io import check_contact_offset
from warp_touch.kernels import pose_loss, render
from warp_touch.metrics import sample_surface
from warp_touch.objects import ObjectMesh
from warp_touch.pose.fit import FitVerdict, check_cloud_extent, downsample_cloud, fit_verdict
from warp_touch.pose.reconstruct import reconstruct_surface
from warp_touch.sdf import ObjectSDF

MIN_POINTS = 8
MIN_SHARD = 64
MAX_MESH_EXTENT_M = 2.0
MIN_MESH_EXTENT_M = 1.0e-3


@dataclass(frozen=True)
class Stage:
    """One refinement stage.

    keep: number of best distinct hypotheses entering the stage (ignored for the first stage);
    coverage_keep: number of further distinct hypotheses entering it, best by the loss plus the
    weighted uncovered fraction (``_Cloud.uncovered``);
    iterations: Gauss-Newton steps; sigma_point: scale of the point residuals, metres;
    sigma_normal: scale of the normal residuals; exact: exact mesh distances and the depth rays
    (else the baked grid, no rays); all_points: every contact (else the farthest-point subset of
    ``PoseConfig.coarse_points``).
    """

    keep: int
    iterations: int
    coverage_keep: int
    sigma_point: float
    sigma_normal: float
    exact: bool
    all_points: bool


@dataclass(frozen=True)
class PoseConfig:
    """Settings of ``estimate`` (lengths in metres, angles in degrees where named so)."""

    grid_viewpoints: int = 42
    grid_inplane: int = 12
    anchors: int = 3
    n_views: int = 4
    view_spread_deg: float = 25.0
    image_size: int = 48
    n_surface_samples: int = 1500
    max_rays: int = 128
    cpu_threads: int = 2
    coarse_points: int = 32
    coarse_free: int = 64
    """Free-space balls (farthest-point subset) the stages without ``all_points`` use; those stages
    refine thousands of hypotheses, and the free term's ball lookups were most of their cost."""
    model_samples: int = 256
    coverage_samples: int = 1024
    coverage_gap: float = 0.01
    coverage_cos: float = 0.5
    weight_coverage: float = 0.1
    sdf_nodes: int = 48
    sdf_margin: float = 0.03
    exact_max_dist: float = 0.05
    free_space_radius: float = 0.001
    distinct_deg: float = 8.0
    distinct_m: float = 0.005
    sigma_free: float = 0.003
    sigma_depth: float = 0.004
    weight_point: float = 1.0
    offset_along_normal: float = 0.5
    """Share of ``estimate``'s ``contact_offset`` taken off by moving each contact along its
    measured normal; the rest is the point residual's zero (signed distance minus it), which
    needs no direction. Measured on simulator runs (normal weight 0.1, ``docs/pose.md``): all
    as a move 0.985 / 0.983 AUC of ADD-S at 100 / 50 grid steps, all in the residual 0.984 /
    0.973, half of each 0.987 / 0.985 on the development objects; on 11 held-out shapes 0.928,
    0.951 and 0.944 at 100 steps."""
    weight_normal: float = 0.1
    """Weight of the normal term. Kinematic normals are poor (the simulator's are a median 34
    degrees off the surface normal, ``docs/sim.md``): measured against 0.3, weight 0.1 gave
    simulator runs (13 objects x 4 trials, grid explorer) an AUC of ADD-S of 0.985 against 0.982
    at 100 steps and 0.983 against 0.976 at 50, and the synthetic bench (5 degree normals, 10
    trials) the same sparse and dense AUC and 0.962 against 0.958 on local clouds."""
    weight_free: float = 1.0
    free_rank_factor: float = 30.0
    weight_depth: float = 0.0
    """Weight of the render-and-compare depth term (steps 1 and 2 run only when it is positive).
    Off by default: measured on the synthetic bench (10 trials, seeds 0 and 1) weight 0.1 gave
    local clouds an AUC of ADD-S of 0.949 and 0.949 against 0.958 and 0.953 without it, sparse
    and dense clouds and simulator runs the same to 0.001 (``docs/pose.md``)."""
    stages: tuple = field(
        default_factory=lambda: (
            Stage(keep=0, coverage_keep=0, iterations=3, sigma_point=0.010, sigma_normal=0.5, exact=False, all_points=False),
            Stage(keep=192, coverage_keep=0, iterations=5, sigma_point=0.006, sigma_normal=0.4, exact=False, all_points=False),
            Stage(keep=32, coverage_keep=8, iterations=5, sigma_point=0.004, sigma_normal=0.35, exact=False, all_points=True),
            Stage(keep=5, coverage_keep=2, iterations=6, sigma_point=0.002, sigma_normal=0.25, exact=True, all_points=True),
            Stage(keep=1, coverage_keep=0, iterations=8, sigma_point=0.0015, sigma_normal=0.25, exact=True, all_points=True),
        )
    )


def term_weights(config: PoseConfig, n_points: int, n_free: int, n_rays: int = 0) -> tuple:
    """The four loss terms' weights (point, normal, free, depth) for ``n_points`` contacts,
    ``n_free`` free balls and ``n_rays`` depth rays: each term's config weight over its count,
    so a term's loss is a mean."""
    return (config.weight_point / n_points, config.weight_normal / n_points,
            config.weight_free / max(n_free, 1), config.weight_depth / max(n_rays, 1))


def term_scales(config: PoseConfig, stage) -> tuple:
    """The four loss terms' scales of ``stage`` (point [m], normal, free [m], depth [m])."""
    return (stage.sigma_point, stage.sigma_normal, config.sigma_free, config.sigma_depth)


@dataclass
class PoseEstimate:
    """Result of ``estimate``.

    pose: (4, 4) float64 object-to-world; score: exp(-(final loss, its free-space term counted
    ``free_rank_factor`` times, + weighted uncovered fraction)), in (0, 1], higher is better; ranked: [(pose (4, 4), score), ...] best first (the
    final stage's hypotheses, the best one refined further); time_s: wall time of the estimate,
    seconds; loss_terms: the best pose's weighted loss per term {"point", "normal", "free",
    "depth"} and its weighted uncovered fraction "uncovered"; surface: reconstruction method
    ("none" when the depth term is off); fit: whether the pose explains the contacts
    (``warp_touch.pose.fit``: refused when too few contacts lie on the posed model).
    """

    pose: np.ndarray
    score: float
    ranked: list
    time_s: float
    loss_terms: dict
    surface: str
    fit: FitVerdict | None = None


@dataclass
class PoseModel:
    """A model prepared for estimation, object frame: its signed-distance model (``sdf``, one
    object: Warp mesh and grid with node normals) and surface samples with their normals,
    (``model_samples``, 3) and (``coverage_samples``, 3) float64."""

    sdf: ObjectSDF
    samples: np.ndarray
    sample_normals: np.ndarray
    coverage_samples: np.ndarray
    coverage_normals: np.ndarray


_MODEL_CACHE: dict = {}
_MODEL_CACHE_SIZE = 8


def validate_cloud(points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Check a contact cloud; return float64 (N, 3) points and unit normals or raise InputError."""
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[-1] != 3 or normals.shape != points.shape:
        raise InputError(f"points {points.shape} and normals {normals.shape} must both be (N, 3): pass one normal per contact point")
    if len(points) == 0:
        raise InputError("the contact cloud is empty: explore longer or pass a file with contacts")
    if len(points) < MIN_POINTS:
        raise InputError(f"the contact cloud has {len(points)} points, pose estimation needs at least {MIN_POINTS}: collect more contacts")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise InputError("the contact cloud holds NaN or infinite values: remove those contacts")
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] / np.sqrt(len(points)) < 1e-5:
        raise InputError("all contact points are the same point: a pose needs contacts that span a surface patch")
    if sv[1] < 1e-4 * max(sv[0], 1e-12) or sv[1] / np.sqrt(len(points)) < 1e-5:
        raise InputError("all contact points lie on one line: a pose needs contacts that span a surface patch")
    length = np.linalg.norm(normals, axis=1)
    if np.any(np.abs(length - 1.0) > 0.05):
        raise InputError("contact normals are not unit vectors (|n| off by more than 5 %): normalise them before estimating")
    return points, normals / length[:, None]


def validate_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check a model mesh; return float64 (V, 3) vertices and int32 (F, 3) faces or raise InputError."""
    if vertices is None or faces is None:
        raise InputError("the model mesh is missing: pass the object's mesh (--mesh PATH)")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[-1] != 3 or len(vertices) < 4 or faces.ndim != 2 or faces.shape[-1] != 3 or len(faces) < 4:
        raise InputError("the model mesh is empty or malformed (need (V, 3) vertices and (F, 3) triangles): pass a closed triangle mesh")
    if not np.isfinite(vertices).all():
        raise InputError("the model mesh has NaN or infinite vertices: repair the mesh")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError("the model mesh's faces index missing vertices: repair the mesh")
    extent = float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))
    if extent > MAX_MESH_EXTENT_M:
        raise InputError(f"the model mesh is {extent:.1f} units across, more than {MAX_MESH_EXTENT_M} m: it is probably in millimetres, pass --scale 0.001")
    if extent < MIN_MESH_EXTENT_M:
        raise InputError(f"the model mesh is only {extent:.2g} m across: pass its size in metres (--scale)")
    return vertices, faces.astype(np.int32)


def prepare_model(vertices: np.ndarray, faces: np.ndarray, config: PoseConfig | None = None, device=None) -> PoseModel:
    """The model's signed-distance grid with node normals (``warp_touch.sdf``: ``sdf_nodes`` nodes
    across its largest side plus ``sdf_margin`` on every side, baked once and read from the same
    disk cache as the simulator's grids) and its surface samples (seed 0); kept in memory per
    mesh and device."""
    config = config or PoseConfig()
    vertices, faces = validate_mesh(vertices, faces)
    device = wp.get_device(device)
    mesh = ObjectMesh("model", vertices, faces, source="estimate")
    key = (mesh.sha, str(device), config.sdf_nodes, config.sdf_margin, config.model_samples, config.coverage_samples)
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    spacing = float(np.max(mesh.extent) + 2.0 * config.sdf_margin) / (config.sdf_nodes - 1)
    sdf = ObjectSDF.build([mesh], spacing=spacing, padding=config.sdf_margin, device=device, normals=True)
    model = PoseModel(sdf, *sample_surface(vertices, faces, config.model_samples), *sample_surface(vertices, faces, config.coverage_samples))
    if len(_MODEL_CACHE) >= _MODEL_CACHE_SIZE:
        _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
    _MODEL_CACHE[key] = model
    return model


def rotation_grid(n_viewpoints: int, n_inplane: int, seed: int) -> np.ndarray:
    """(n_viewpoints * n_inplane, 3, 3) rotations: Fibonacci-sphere z axes x in-plane angles, seeded offset."""
    k = np.arange(n_viewpoints) + 0.5
    z = 1.0 - 2.0 * k / n_viewpoints
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    helper = np.where(np.abs(dirs[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    ax = np.cross(helper, dirs)
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ay = np.cross(dirs, ax)
    frames = np.stack([ax, ay, dirs], axis=2)
    spins = Rotation.from_euler("z", (np.arange(n_inplane) * 2.0 * np.pi / n_inplane)[:, None]).as_matrix()
    grid = np.einsum("vij,sjk->vsik", frames, spins).reshape(-1, 3, 3)
    offset = Rotation.random(random_state=np.random.default_rng(seed)).as_matrix()
    return np.einsum("ij,njk->nik", offset, grid)


def look_at_views(origin: np.ndarray, centre: np.ndarray, n_views: int, spread_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (V,3,3), t (V,3)) of n_views cameras facing ``centre``.

    The first camera sits at ``origin``; the others on a cone of half-angle ``spread_deg`` about
    the centre-origin axis, same distance, evenly spaced in azimuth. OpenCV axes (z forward).
    """
    axis = origin - centre
    dist = np.linalg.norm(axis)
    axis = axis / dist
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    a = np.radians(spread_deg)
    eyes = [origin]
    for k in range(n_views - 1):
        phi = 2.0 * np.pi * k / max(n_views - 1, 1)
        d = np.cos(a) * axis + np.sin(a) * (np.cos(phi) * e1 + np.sin(phi) * e2)
        eyes.append(centre + dist * d)
    rots, trans = [], []
    for eye in eyes:
        zc = (centre - eye) / np.linalg.norm(centre - eye)
        up = np.array([0.0, 0.0, 1.0]) if abs(zc[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        xc = np.cross(zc, up)
        xc /= np.linalg.norm(xc)
        yc = np.cross(zc, xc)
        r_wc = np.stack([xc, yc, zc])
        rots.append(r_wc)
        trans.append(-r_wc @ eye)
    return np.array(rots), np.array(trans)


def to_transforms(rot: np.ndarray, trans: np.ndarray, device=None) -> wp.array:
    """(H,) wp.transform array (p, q xyzw) from rotations (H,3,3) and translations (H,3)."""
    q = Rotation.from_matrix(rot).as_quat()
    return wp.array(np.concatenate([trans, q], axis=1).astype(np.float32), dtype=wp.transform, device=device)


def apply_twist(rot, trans, xi, pivot):
    """Left twist update about a world pivot: R' = Rot(w) R, t' = c + Rot(w) (t - c) + v; xi (H, 6) = (v, w)."""
    dr = Rotation.from_rotvec(xi[:, 3:]).as_matrix()
    return dr @ rot, pivot + (dr @ (trans - pivot)[:, :, None])[:, :, 0] + xi[:, :3]


def _farthest_points(points, k, rng):
    """Indices of k farthest-point samples (seeded start)."""
    if len(points) <= k:
        return np.arange(len(points))
    idx = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[idx[0]], axis=1)
    for _ in range(k - 1):
        idx.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[-1]], axis=1))
    return np.array(idx)


@dataclass
class _Cloud:
    """One estimate's validated inputs and what the search derives from them once.

    model: its ``PoseModel``; points, normals: (N, 3) contacts moved against their normals by the
    offset's share and their unit normals, world, metres; contacts: (N, 3) the contacts as given
    (for the fit verdict); free: (M, 4) free-space balls; rays: (origins, targets), each (Q, 3),
    the depth rays; viewpoint_origin: (3,); contact_offset: the given offset, metres, and
    residual_offset the point residual's zero; surface: the reconstruction method.
    """

    model: PoseModel
    points: np.ndarray
    normals: np.ndarray
    contacts: np.ndarray
    free: np.ndarray
    rays: tuple
    viewpoint_origin: np.ndarray
    contact_offset: float
    residual_offset: float
    surface: str

    def __post_init__(self):
        self.pivot = self.points.mean(axis=0)
        self.tree = cKDTree(self.points)
        self.radius = float(np.max(np.linalg.norm(self.points - self.pivot, axis=1)))
        self.toward = (self.viewpoint_origin - self.pivot) / np.linalg.norm(self.viewpoint_origin - self.pivot)

    def subset(self, config, coarse: bool) -> tuple:
        """(points, normals, free) of the stages without ``all_points`` (farthest-point subsets of
        ``coarse_points`` contacts and ``coarse_free`` balls) or of the others (all)."""
        if not coarse:
            return self.points, self.normals, self.free
        idx = _farthest_points(self.points, config.coarse_points, np.random.default_rng(0))
        free = self.free[_farthest_points(self.free[:, :3], config.coarse_free, np.random.default_rng(0))]
        return self.points[idx], self.normals[idx], free

    def uncovered(self, config, rot, trans, coarse=False):
        """(H,) fraction of the model's coverage samples, at each pose, that face the explorer
        (normal within acos(coverage_cos) of the direction to ``viewpoint_origin``), lie within the
        cloud's radius of its centroid, and are farther than ``coverage_gap`` from every contact:
        surface the explorer would have touched had the object been there. ``coarse``: the
        ``model_samples`` surface samples instead (4x fewer, for pruning large batches)."""
        m = self.model
        samples, normals = (m.samples, m.sample_normals) if coarse else (m.coverage_samples, m.coverage_normals)
        # facing and nearness in the object frame: the explorer direction and the cloud centre mapped back
        toward = np.einsum("hji,j->hi", rot, self.toward)
        centre = np.einsum("hji,hj->hi", rot, self.pivot - trans)
        near = ((samples[None] - centre[:, None]) ** 2).sum(axis=2) < self.radius**2
        candidate = (toward @ normals.T > config.coverage_cos) & near
        h, s = np.nonzero(candidate)
        world = np.einsum("nij,nj->ni", rot[h], samples[s]) + trans[h]
        uncovered = np.zeros_like(candidate)
        uncovered[h, s] = np.isinf(self.tree.query(world, distance_upper_bound=config.coverage_gap)[0])
        return uncovered.mean(axis=1)


_SDF_CACHE: list = []
"""The last few packed model sets of ``_packed_sdf``: [(models, ObjectSDF)], newest last."""


def _packed_sdf(models: list) -> ObjectSDF:
    """One ``ObjectSDF`` holding the grids and meshes of ``models`` (``PoseModel``s, object i the
    i-th); a single model's own. Kept for the last two sets (a training's worlds ask for the same
    set every time)."""
    if len(models) == 1:
        return models[0].sdf
    for cached, sdf in _SDF_CACHE:
        if len(cached) == len(models) and all(a is b for a, b in zip(cached, models)):
            return sdf
    sdfs = [m.sdf for m in models]
    sdf = ObjectSDF([s.meshes[0] for s in sdfs], [s.wp_meshes[0] for s in sdfs], [s.grids[0] for s in sdfs], sdfs[0].band, sdfs[0].device)
    _SDF_CACHE.append((list(models), sdf))
    del _SDF_CACHE[:-2]
    return sdf


class _Problem:
    """The Warp arrays of one batch of clouds (``_Cloud``) and the batched Levenberg-Marquardt
    refinement of hypotheses of all of them at once: hypothesis h explains cloud ``owner[h]``."""

    def __init__(self, clouds: list, config, device, pool):
        self.clouds, self.config, self.device, self.pool = clouds, config, device, pool
        self.threads = config.cpu_threads if device.is_cpu else 1
        models = list({id(c.model): c.model for c in clouds}.values())
        self.sdf = _packed_sdf(models)
        self.object_index = np.array([next(i for i, m in enumerate(models) if m is c.model) for c in clouds])
        self.pivot = np.array([c.pivot for c in clouds])
        vec = lambda parts, n: wp.array(np.concatenate(parts).astype(np.float32).reshape(-1, n), dtype=wp.vec3 if n == 3 else wp.vec4, device=device)
        self.data, self.layouts = {}, {}
        for coarse in (True, False):
            pts, nrm, free = zip(*(c.subset(config, coarse) for c in clouds))
            self.data[coarse] = (vec(pts, 3), vec(nrm, 3), vec(free, 4))
            for exact in (False, True):
                # the depth rays count in the exact stages only
                n_rays = [len(c.rays[0]) if exact else 0 for c in clouds]
                weight = [term_weights(config, len(p), len(f), q) for p, f, q in zip(pts, free, n_rays)]
                self.layouts[coarse, exact] = pose_loss.cloud_layout(
                    self.object_index, self.pivot, [c.residual_offset for c in clouds], weight,
                    [len(p) for p in pts], [len(f) for f in free], n_rays, device)
        self.rays = {False: (vec([np.zeros((0, 3))], 3), vec([np.zeros((0, 3))], 3)),
                     True: (vec([c.rays[0] for c in clouds], 3), vec([c.rays[1] for c in clouds], 3))}

    def evaluate(self, rot, trans, owner, stage):
        """Per-hypothesis loss per term (H, 4), gradient (H, 4, 6) and Gauss-Newton matrix (H, 6, 6)."""
        pts, nrm, free = self.data[not stage.all_points]
        layout = self.layouts[not stage.all_points, stage.exact]
        rays = self.rays[stage.exact]
        sigma = term_scales(self.config, stage)

        def launch(part):
            r, t, o = part
            loss = wp.zeros((len(r), pose_loss.NUM_TERMS), dtype=float, device=self.device)
            grad = wp.zeros((len(r), pose_loss.NUM_TERMS), dtype=wp.spatial_vector, device=self.device)
            jtj = wp.zeros(len(r), dtype=wp.spatial_matrix, device=self.device)
            pose_loss.cloud_pose_system(
                self.sdf.data, stage.exact, self.config.exact_max_dist, layout, to_transforms(r, t, self.device),
                wp.array(o.astype(np.int32), dtype=wp.int32, device=self.device), pts, nrm, free, rays[0], rays[1],
                sigma, loss, grad, jtj, device=self.device,
            )
            return loss.numpy(), grad.numpy(), jtj.numpy()

        # a CPU launch runs on one thread and releases the GIL: shard large batches over threads
        h = len(rot)
        shards = self.threads if h >= MIN_SHARD * self.threads else 1
        parts = list(zip(np.array_split(rot, shards), np.array_split(trans, shards), np.array_split(owner, shards)))
        results = list(self.pool.map(launch, parts)) if shards > 1 else [launch(parts[0])]
        return tuple(np.concatenate([res[k] for res in results]).astype(np.float64) for k in range(3))

    def refine(self, rot, trans, owner, stage):
        """``stage.iterations`` damped Gauss-Newton steps on every hypothesis; returns rot, trans, loss (H, 4)."""
        pivot = self.pivot[owner]
        loss, grad, jtj = self.evaluate(rot, trans, owner, stage)
        lam = np.full(len(rot), 1e-3)
        eye = np.eye(6)
        for _ in range(stage.iterations):
            diag = np.einsum("hii->hi", jtj)
            a = jtj + (lam[:, None] * diag + 1e-9 + 1e-6 * diag.mean(axis=1, keepdims=True))[:, :, None] * eye
            xi = -np.linalg.solve(a, grad.sum(axis=1)[:, :, None])[:, :, 0]
            rot_new, trans_new = apply_twist(rot, trans, xi, pivot)
            loss_new, grad_new, jtj_new = self.evaluate(rot_new, trans_new, owner, stage)
            ok = loss_new.sum(axis=1) < loss.sum(axis=1)
            rot, trans = np.where(ok[:, None, None], rot_new, rot), np.where(ok[:, None], trans_new, trans)
            loss = np.where(ok[:, None], loss_new, loss)
            grad = np.where(ok[:, None, None], grad_new, grad)
            jtj = np.where(ok[:, None, None], jtj_new, jtj)
            lam = np.where(ok, lam * 0.3, lam * 8.0)
        return rot, trans, loss


def distinct_best(rot, trans, loss, keep: int, min_angle: float, min_dist: float) -> np.ndarray:
    """Indices of up to ``keep`` lowest-loss hypotheses, greedily skipping near-duplicates.

    A hypothesis is a duplicate of an accepted one when both its rotation differs by less than
    ``min_angle`` radians and its translation by less than ``min_dist`` metres.
    """
    order = np.argsort(loss, kind="stable")
    quat = Rotation.from_matrix(rot[order]).as_quat()
    t = trans[order]
    cos_half = np.cos(0.5 * min_angle)
    accepted = np.zeros(keep, dtype=np.int64)
    count = 0
    for i in range(len(order)):
        a = accepted[:count]
        if count and np.any((np.abs(quat[a] @ quat[i]) > cos_half) & (((t[a] - t[i]) ** 2).sum(axis=1) < min_dist**2)):
            continue
        accepted[count] = i
        count += 1
        if count == keep:
            break
    return order[accepted[:count]]


def distinct_placements(rot, trans, loss, keep: int, model, min_dist: float) -> np.ndarray:
    """Indices of up to ``keep`` lowest-loss hypotheses that place the object differently.

    Like ``distinct_best``, but a hypothesis is a duplicate of an accepted one when its model
    surface samples lie within ``min_dist`` (mean |signed distance| on the grid,
    ``pose_loss.placement_gap``) of the accepted pose's surface: poses that differ by a symmetry
    of the object count as one placement. Poses whose surface-sample centroids are more than 4
    ``min_dist`` apart are taken as distinct without the test (a symmetry keeps the surface's
    centroid in place). Every close pair is measured at once (memory quadratic in the number of
    hypotheses: meant for the few entering the exact stages).
    """
    order = np.argsort(loss, kind="stable")
    centroid = (rot @ model.samples.mean(axis=0) + trans)[order]
    # the gap of every close pair (a later hypothesis against an earlier one) in one launch
    close = np.tril(((centroid[:, None] - centroid[None]) ** 2).sum(axis=2) < (4.0 * min_dist) ** 2, -1)
    later, earlier = np.nonzero(close)
    gap = np.full(close.shape, np.inf)
    if len(later):
        device = model.sdf.device
        poses = to_transforms(rot[order], trans[order], device).numpy()
        samples = wp.array(model.samples.astype(np.float32), dtype=wp.vec3, device=device)
        pair = lambda idx: wp.array(poses[idx], dtype=wp.transform, device=device)
        gap[later, earlier] = pose_loss.placement_gap(model.sdf.data, samples, pair(later), pair(earlier), device=device).numpy()
    accepted = []
    for i in range(len(order)):
        if np.any(gap[i, accepted] < min_dist):
            continue
        accepted.append(i)
        if len(accepted) == keep:
            break
    return order[np.array(accepted, dtype=np.int64)]


def free_balls(free_space, radius) -> np.ndarray:
    """(M, 4) float64 free-space balls from an (M, 3) or (M, 4) array (see the module docstring)."""
    if free_space is None:
        return np.zeros((0, 4))
    free = np.asarray(free_space, dtype=np.float64)
    if free.ndim != 2 or free.shape[1] not in (3, 4) or not np.isfinite(free).all():
        raise InputError("free_space must be a finite (M, 3) array of points outside the object or (M, 4) with radii: fix the run file")
    if free.shape[1] == 3:
        free = np.concatenate([free, np.full((len(free), 1), radius)], axis=1)
    return free


def _hypotheses(rot, model, points, normals, n_anchors, rng):
    """Rotations with translations: per rotation, one that puts the model's cloud-facing side onto
    the cloud, and ``n_anchors`` that put a random model sample whose normal faces the cloud's mean
    normal (within 45 degrees) at the cloud centroid. Returns rot (H, 3, 3), trans (H, 3)."""
    mean_n = normals.sum(axis=0)
    mean_n = mean_n / np.linalg.norm(mean_n) if np.linalg.norm(mean_n) > 1e-6 else np.array([0.0, 0.0, 1.0])
    centroid = points.mean(axis=0)
    samples = model.samples @ rot.transpose(0, 2, 1)
    cos = (model.sample_normals @ rot.transpose(0, 2, 1)) @ mean_n
    w = (cos > 0.0) + 1e-3
    centre = (samples * w[..., None]).sum(axis=1) / w.sum(axis=1, keepdims=True)
    lateral = centroid - centre
    lateral -= (lateral @ mean_n)[:, None] * mean_n
    along = (points @ mean_n).max() - (samples @ mean_n).max(axis=1)
    trans = [lateral + along[:, None] * mean_n]
    keys = np.where(cos > np.cos(np.pi / 4), rng.random(cos.shape), -1.0)
    picks = np.argsort(-keys, axis=1, kind="stable")[:, :n_anchors]
    for a in range(n_anchors):
        trans.append(centroid - samples[np.arange(len(rot)), picks[:, a]])
    return np.concatenate([rot] * (n_anchors + 1)), np.concatenate(trans)


def _observed_rays(surface, viewpoint_origin, config, device):
    """Front-most pixels of the reconstructed surface seen from the viewpoints, as (origins, targets)."""
    centre = surface.points.mean(axis=0)
    radius = float(np.max(np.linalg.norm(surface.points - centre, axis=1))) + 1e-3
    rot, trans = look_at_views(viewpoint_origin, centre, config.n_views, config.view_spread_deg)
    dist = np.linalg.norm(viewpoint_origin - centre)
    f = 0.5 * config.image_size * max(dist - radius, radius) / (1.1 * radius)
    intr = (f, f, 0.5 * config.image_size, 0.5 * config.image_size)
    vec3 = lambda a: wp.array(a.astype(np.float32), dtype=wp.vec3, device=device)
    identity = to_transforms(np.eye(3)[None], np.zeros((1, 3)), device)
    _, owner = render.render_depth(
        vec3(surface.points), vec3(surface.normals), identity, to_transforms(rot, trans, device),
        intr, config.image_size, config.image_size, device=device, owners=True,
    )
    owner = owner.numpy()[0].reshape(config.n_views, -1)
    eyes = -np.einsum("vji,vj->vi", rot, trans)
    view_idx, pix = np.nonzero(owner >= 0)
    origins, targets = eyes[view_idx], surface.points[owner[view_idx, pix]]
    if len(origins) > config.max_rays:
        keep = np.linspace(0, len(origins) - 1, config.max_rays).astype(np.int64)
        origins, targets = origins[keep], targets[keep]
    return origins, targets


def _prune(cloud, config, rot, trans, total, stage):
    """Indices of one cloud's hypotheses entering ``stage``: its ``keep`` best distinct ones by
    loss, then up to ``coverage_keep`` more by loss plus the weighted uncovered fraction. Entering
    an exact stage, distinctness is by placement (symmetric copies count once)."""
    def distinct(score, keep):
        if stage.exact:  # few finalists: spend none on symmetric copies of one placement
            return distinct_placements(rot, trans, score, keep, cloud.model, config.distinct_m)
        return distinct_best(rot, trans, score, keep, np.radians(config.distinct_deg), config.distinct_m)

    order = distinct(total, stage.keep)
    if stage.coverage_keep:
        # the ones already chosen first (in their order), then the rest by the covered score
        score = total + config.weight_coverage * cloud.uncovered(config, rot, trans, coarse=not stage.exact)
        score[order] = score.min() - len(order) + np.arange(len(order))
        order = distinct(score, len(order) + stage.coverage_keep)
    return order


def _ranking_loss(terms, config):
    """(K,) sum of the weighted terms (K, >= 4) with the free-space term counted
    ``free_rank_factor`` times: among finalists that fit the contacts about equally well, one
    that puts model surface where the hand has been is ruled out, while the refinement keeps the
    gentler weight (a strong free term there traps hypotheses on clouds with few free balls)."""
    return terms.sum(axis=1) + (config.free_rank_factor - 1.0) * terms[:, pose_loss.TERM_FREE]


def _search(problem, config, seed):
    """Rotation-grid hypotheses of every cloud of ``problem``, refined stage by stage in one batch;
    returns per cloud ranked poses (K, 4, 4), scores (K,) and the best one's terms (5,): the four
    loss terms and the weighted uncovered fraction. Each cloud's hypotheses and choices are its
    own: a cloud comes out as it would alone."""
    clouds = problem.clouds
    grid = rotation_grid(config.grid_viewpoints, config.grid_inplane, seed)
    starts = [_hypotheses(grid, c.model, c.points, c.normals, config.anchors, np.random.default_rng(seed)) for c in clouds]
    rot, trans = np.concatenate([s[0] for s in starts]), np.concatenate([s[1] for s in starts])
    owner = np.repeat(np.arange(len(clouds)), [len(s[0]) for s in starts])
    *search, final = config.stages
    loss = None
    for stage in search:
        if loss is not None:
            total = loss.sum(axis=1)
            keep = []
            for k, cloud in enumerate(clouds):
                mine = np.flatnonzero(owner == k)
                keep.append(mine[_prune(cloud, config, rot[mine], trans[mine], total[mine], stage)])
            order = np.concatenate(keep)
            rot, trans, owner = rot[order], trans[order], owner[order]
        rot, trans, loss = problem.refine(rot, trans, owner, stage)

    # refine each cloud's best further; rank it among its other finalists under the final stage's
    # loss plus the weighted uncovered fraction (which of the poses that fit the contacts equally
    # well leaves the least explorer-facing surface untouched)
    mine = [np.flatnonzero(owner == k) for k in range(len(clouds))]
    best = np.array([m[np.argmin(_ranking_loss(loss[m], config) + config.weight_coverage * c.uncovered(config, rot[m], trans[m]))]
                     for m, c in zip(mine, clouds)])
    rot_best, trans_best, loss_best = problem.refine(rot[best], trans[best], owner[best], final)
    others = np.setdiff1d(np.arange(len(rot)), best)
    loss_others = problem.evaluate(rot[others], trans[others], owner[others], final)[0]
    results = []
    for k, cloud in enumerate(clouds):
        theirs = others[owner[others] == k]
        rot_all = np.concatenate([rot_best[k : k + 1], rot[theirs]])
        trans_all = np.concatenate([trans_best[k : k + 1], trans[theirs]])
        terms = np.concatenate([loss_best[k : k + 1], loss_others[owner[others] == k]])
        terms = np.concatenate([terms, config.weight_coverage * cloud.uncovered(config, rot_all, trans_all)[:, None]], axis=1)
        total = _ranking_loss(terms, config)
        order = np.argsort(total, kind="stable")
        poses = np.tile(np.eye(4), (len(order), 1, 1))
        poses[:, :3, :3], poses[:, :3, 3] = rot_all[order], trans_all[order]
        results.append((poses, np.exp(-total[order]), terms[order[0]]))
    return results


def default_viewpoint(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """A viewpoint on the side the normals face, 4 cloud radii (at least 0.3 m) from the centre."""
    centre = points.mean(axis=0)
    mean_n = normals.sum(axis=0)
    mean_n = mean_n / np.linalg.norm(mean_n) if np.linalg.norm(mean_n) > 1e-6 else np.array([0.0, 0.0, 1.0])
    radius = float(np.max(np.linalg.norm(points - centre, axis=1)))
    return centre + mean_n * max(0.3, 4.0 * radius)


@dataclass(frozen=True)
class ContactCloud:
    """One cloud for ``estimate_batch``: the arguments of ``estimate`` that belong to one cloud
    (points, normals, vertices, faces, viewpoint_origin, free_space, contact_offset; as there)."""

    points: np.ndarray
    normals: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    viewpoint_origin: np.ndarray | None = None
    free_space: np.ndarray | None = None
    contact_offset: float = 0.0


def _prepare(cloud: ContactCloud, seed: int, device, config: PoseConfig) -> _Cloud:
    """Validate one cloud and its model and derive what the search needs (raises InputError)."""
    points, normals = validate_cloud(cloud.points, cloud.normals)
    points, normals = downsample_cloud(points, normals, seed=seed)
    contact_offset = check_contact_offset(cloud.contact_offset)
    model = prepare_model(cloud.vertices, cloud.faces, config, device)
    check_cloud_extent(points, cloud.vertices)
    contacts = points
    points = points - config.offset_along_normal * contact_offset * normals
    free = free_balls(cloud.free_space, config.free_space_radius)
    viewpoint_origin = cloud.viewpoint_origin
    if viewpoint_origin is None:
        viewpoint_origin = default_viewpoint(points, normals)
    viewpoint_origin = np.asarray(viewpoint_origin, dtype=np.float64).reshape(-1)
    if viewpoint_origin.shape != (3,) or not np.isfinite(viewpoint_origin).all():
        raise InputError("viewpoint_origin must be a finite (3,) position in metres: fix the run file or omit it")
    if np.linalg.norm(viewpoint_origin - points.mean(axis=0)) < 1e-3:
        raise InputError("viewpoint_origin coincides with the cloud centre: pass the explorer's start position")
    surface_method, rays = "none", (np.zeros((0, 3)), np.zeros((0, 3)))
    if config.weight_depth > 0.0:  # the render-and-compare term: reconstruct and render the cloud
        surface = reconstruct_surface(points, normals, config.n_surface_samples, seed)
        surface_method, rays = surface.method, _observed_rays(surface, viewpoint_origin, config, device)
    return _Cloud(model, points, normals, contacts, free, rays, viewpoint_origin, contact_offset,
                  (1.0 - config.offset_along_normal) * contact_offset, surface_method)


def estimate_batch(clouds, seed: int = 0, device=None, config: PoseConfig | None = None,
                   skip_invalid: bool = False) -> list[PoseEstimate | InputError]:
    """``estimate`` for many clouds at once: the hypotheses of all of them, each cloud with its
    own model, are refined in the same launches, and every cloud's result is the one ``estimate``
    gives it alone (the same seed, rotation grid and choices).

    Args:
        clouds: a sequence of ``ContactCloud``.
        seed, device, config: as ``estimate``'s, shared by every cloud.
        skip_invalid: a cloud that ``estimate`` would refuse gets that ``InputError`` (not
            raised) in its place; the others are estimated.

    Returns:
        A list of ``PoseEstimate`` (or, with ``skip_invalid``, ``InputError``), one per cloud in
        order; each estimate's ``time_s`` is the batch's wall time over its number of clouds.

    Raises:
        InputError: as ``estimate`` (the cloud's index named first when there are several), unless
        ``skip_invalid``.
    """
    start = time.perf_counter()
    config = config or PoseConfig()
    device = wp.get_device(device)
    clouds = list(clouds)
    prepared = []
    for k, cloud in enumerate(clouds):
        try:
            prepared.append(_prepare(cloud, seed, device, config))
        except InputError as err:
            if not skip_invalid:
                raise InputError(f"cloud {k}: {err}" if len(clouds) > 1 else str(err)) from None
            prepared.append(err)
    valid = [c for c in prepared if not isinstance(c, InputError)]
    results = []
    if valid:
        with ThreadPoolExecutor(max_workers=config.cpu_threads) as pool:
            results = _search(_Problem(valid, config, device, pool), config, seed)
    time_s = (time.perf_counter() - start) / max(len(clouds), 1)
    out, found = [], iter(results)
    for cloud, prep in zip(clouds, prepared):
        if isinstance(prep, InputError):
            out.append(prep)
            continue
        poses, scores, best_terms = next(found)
        out.append(PoseEstimate(
            pose=poses[0],
            score=float(scores[0]),
            ranked=[(p, float(sc)) for p, sc in zip(poses, scores)],
            time_s=time_s,
            loss_terms={
                "point": float(best_terms[pose_loss.TERM_POINT]),
                "normal": float(best_terms[pose_loss.TERM_NORMAL]),
                "free": float(best_terms[pose_loss.TERM_FREE]),
                "depth": float(best_terms[pose_loss.TERM_DEPTH]),
                "uncovered": float(best_terms[pose_loss.NUM_TERMS]),
            },
            surface=prep.surface,
            fit=fit_verdict(poses[0], prep.contacts, cloud.vertices, cloud.faces, prep.contact_offset, mesh=prep.model.sdf.wp_meshes[0]),
        ))
    return out


def estimate(
    points,
    normals,
    vertices,
    faces,
    viewpoint_origin=None,
    free_space=None,
    seed: int = 0,
    device=None,
    config: PoseConfig | None = None,
    contact_offset: float = 0.0,
) -> PoseEstimate:
    """Estimate the object-to-world pose of a model mesh from a contact cloud.

    Args:
        points: (N, 3) contact points, world frame, metres (N >= ``MIN_POINTS``).
        normals: (N, 3) unit outward surface normals at the contacts (from the hand's kinematics).
        vertices: (V, 3) model vertices, object frame, metres; faces: (F, 3) triangle indices.
        viewpoint_origin: (3,) explorer start position, world, metres; None derives one from the
            side the normals face (``default_viewpoint``).
        free_space: None, (M, 3) points known to be outside the object (balls of
            ``config.free_space_radius``), or (M, 4) balls (x, y, z, radius), world, metres.
        seed: seeds the rotation grid and the resampling; the same seed gives the same result.
        device: Warp device (None: Warp's default).
        config: ``PoseConfig`` (None: defaults).
        contact_offset: distance [m] from each contact, along its normal, to the surface it
            sensed (a sensor that fires before it touches, or sits under a skin; the simulated
            FSRs fire ``contact_tol`` in front of the surface, ``RunData.contact_offset``). The
            share ``config.offset_along_normal`` of it moves the contacts against their normals
            before the fit; the rest is the point residual's zero.

    Returns:
        ``PoseEstimate`` (pose (4, 4) float64 object-to-world, score, ranked, time_s, ...).

    Raises:
        InputError: empty, too small, non-finite, collinear cloud; non-unit normals; missing,
        malformed or millimetre mesh; a cloud wider than the model (``check_cloud_extent``);
        malformed viewpoint or free space. A pose that explains too few contacts is returned
        with ``fit.accepted`` False (``fit_verdict``), not raised.
    """
    cloud = ContactCloud(points, normals, vertices, faces, viewpoint_origin, free_space, contact_offset)
    return estimate_batch([cloud], seed=seed, device=device, config=config)[0]
