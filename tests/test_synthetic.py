import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import CONCAVE_MESHES, concave_mesh
from warp_touch import io
from warp_touch.errors import InputError
from warp_touch.pose import synthetic

RADIUS = 0.05


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)


@pytest.fixture(scope="module", params=CONCAVE_MESHES)
def drill(request):
    return concave_mesh(request.param).to_trimesh()


def _world(mesh, pose):
    return mesh.vertices @ pose[:3, :3].T + pose[:3, 3]


def _closest(vertices, faces, points, side=synthetic.EXPLORER_SIDE):
    """Exact closest points and triangle normals on a mesh (trimesh's per-triangle closest point,
    over every triangle whose centroid is near enough to hold the minimum). A point on an edge or
    a vertex belongs to all the triangles there: the normal returned is the one of those facing
    ``side`` most."""
    tri = vertices[faces]
    centroids = tri.mean(axis=1)
    reach = np.linalg.norm(tri - centroids[:, None], axis=2).max()
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    _, nearest = cKDTree(centroids).query(points)
    out_p, out_n = np.empty_like(points), np.empty_like(points)
    for i, p in enumerate(points):
        # the closest triangle's centroid is at most dist(p, nearest centroid) + reach from p
        cand = np.flatnonzero(np.linalg.norm(centroids - p, axis=1) <= np.linalg.norm(centroids[nearest[i]] - p) + reach)
        q = trimesh.triangles.closest_point(tri[cand], np.repeat(p[None], len(cand), 0))
        d = np.linalg.norm(q - p, axis=1)
        tied = cand[d <= d.min() + 1e-7]
        out_p[i] = q[np.argmin(d)]
        out_n[i] = normals[tied[np.argmax(normals[tied] @ side)]]
    return out_p, out_n


def _ray_hits(vertices, faces, origins, directions, max_t):
    """Per ray: does it hit a triangle at 0 < t <= max_t (Moeller-Trumbore, brute force)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    hits = np.zeros(len(origins), dtype=bool)
    for i, (o, d) in enumerate(zip(origins, directions)):
        pvec = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - a
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ d) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        hits[i] = np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= max_t))
    return hits


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def test_same_seed_same_cloud_and_seeds_differ(drill):
    a = synthetic.make_cloud(drill.vertices, drill.faces, "sparse", seed=5)
    b = synthetic.make_cloud(drill.vertices, drill.faces, "sparse", seed=5)
    c = synthetic.make_cloud(drill.vertices, drill.faces, "sparse", seed=6)
    for key in ("points", "normals", "patch", "object_pose", "free_space"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert not np.array_equal(a.object_pose, c.object_pose)


def test_random_pose_is_rigid_and_near_the_workspace_centre(drill):
    for seed in range(5):
        cloud = synthetic.make_cloud(drill.vertices, drill.faces, "sparse", seed=seed)
        r = cloud.object_pose[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        centre = 0.5 * (drill.vertices.min(0) + drill.vertices.max(0))
        offset = r @ centre + cloud.object_pose[:3, 3] - synthetic.WORKSPACE_CENTRE
        assert np.all(np.abs(offset) <= synthetic.OFFSET_RANGE + 1e-12)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.3]
    assert np.array_equal(synthetic.make_cloud(drill.vertices, drill.faces, seed=1, object_pose=pose).object_pose, pose)


def _noise_free(monkeypatch, mesh, density, seed):
    monkeypatch.setattr(synthetic, "POSITION_SIGMA", 0.0)
    monkeypatch.setattr(synthetic, "NORMAL_SIGMA", 0.0)
    return synthetic.make_cloud(mesh.vertices, mesh.faces, density, seed=seed)


@pytest.mark.parametrize("density", ["sparse", "local"])
def test_points_on_surface_and_noise_bounds(monkeypatch, drill, density):
    noisy = synthetic.make_cloud(drill.vertices, drill.faces, density, seed=2)
    clean = _noise_free(monkeypatch, drill, density, seed=2)
    np.testing.assert_array_equal(clean.patch, noisy.patch)  # the noise does not change the draws
    v = _world(drill, clean.object_pose)
    closest, tri_normals = _closest(v, drill.faces, clean.points)
    # noise-free points lie on the true surface (Open3D works in float32)
    assert np.max(np.linalg.norm(closest - clean.points, axis=1)) < 1e-5
    # noisy points: within 3 mm of the true surface (position noise clipped at 3 sigma = 3 mm)
    noisy_closest, _ = _closest(v, drill.faces, noisy.points)
    assert np.max(np.linalg.norm(noisy_closest - noisy.points, axis=1)) <= 0.003 + 1e-6
    assert np.max(np.linalg.norm(noisy.points - clean.points, axis=1)) <= 0.003 + 1e-9
    # about 1 mm per axis
    assert np.std(noisy.points - clean.points) == pytest.approx(0.001, rel=0.25)
    # normals: unit, tilted by |N(0, 5 deg)| clipped at 15 deg from the true triangle normals
    np.testing.assert_allclose(np.linalg.norm(noisy.normals, axis=1), 1.0, atol=1e-12)
    tilt = _angles_deg(noisy.normals, clean.normals)
    assert tilt.max() <= 15.0 + 1e-6
    assert tilt.mean() == pytest.approx(5.0 * np.sqrt(2 / np.pi), rel=0.3)


def test_normals_match_true_sphere_normals(sphere):
    cloud = synthetic.make_cloud(sphere.vertices, sphere.faces, "dense", seed=3)
    centre = cloud.object_pose[:3, 3]
    radial = (cloud.points - centre) / np.linalg.norm(cloud.points - centre, axis=1, keepdims=True)
    # bound: 15 deg noise + asin(3 mm / R) from the position noise + 1.2 deg facet deviation
    angles = _angles_deg(cloud.normals, radial)
    assert angles.max() <= 15.0 + np.degrees(np.arcsin(0.003 / RADIUS)) + 1.2
    assert np.all(np.abs(np.linalg.norm(cloud.points - centre, axis=1) - RADIUS) <= 0.003 + 1e-4)


@pytest.mark.parametrize("density", ["sparse", "dense", "local"])
def test_only_the_reachable_side_is_touched(monkeypatch, drill, density):
    clean = _noise_free(monkeypatch, drill, density, seed=4)
    v = _world(drill, clean.object_pose)
    _, true_normals = _closest(v, drill.faces, clean.points)
    side = synthetic.EXPLORER_SIDE
    assert np.all(true_normals @ side >= synthetic.REACH_COS - 1e-6)
    # every point has a clear approach along its true normal
    clear = ~_ray_hits(v, drill.faces, clean.points + 1e-4 * true_normals, true_normals, synthetic.APPROACH)
    assert np.all(clear)
    # K patches of at most 6 points (points on unreachable faces are dropped)
    counts = np.bincount(clean.patch, minlength=synthetic.PATCHES[density])
    assert len(counts) == synthetic.PATCHES[density] and counts.max() <= 6
    assert np.count_nonzero(counts) >= 0.8 * synthetic.PATCHES[density]
    # free space: outside the object, 2 mm or more from the surface, on the explorer's side
    free_closest, _ = _closest(v, drill.faces, clean.free_space)
    assert len(clean.free_space) >= synthetic.PATCHES[density]
    assert np.all(np.linalg.norm(clean.free_space - free_closest, axis=1) >= synthetic.FREE_MARGIN - 1e-5)
    assert not trimesh.Trimesh(v, drill.faces, process=False).contains(clean.free_space).any()


def test_dense_cloud_covers_more_than_sparse(drill):
    sparse = synthetic.make_cloud(drill.vertices, drill.faces, "sparse", seed=7)
    dense = synthetic.make_cloud(drill.vertices, drill.faces, "dense", seed=7)
    assert len(np.unique(dense.patch)) > 2 * len(np.unique(sparse.patch))
    np.testing.assert_allclose(sparse.viewpoint_origin, synthetic.WORKSPACE_CENTRE + 0.3 * synthetic.EXPLORER_SIDE)


def test_local_patches_surround_one_reachable_anchor():
    big = trimesh.creation.box(extents=(0.06, 0.16, 0.21))  # the size of a cereal box
    spans = {}
    for density in ("local", "dense"):
        cloud = synthetic.make_cloud(big.vertices, big.faces, density, seed=8)
        spans[density] = np.max(np.linalg.norm(cloud.points[:, None] - cloud.points[None], axis=2))
        if density == "local":
            v = _world(big, cloud.object_pose)
            anchor_closest, anchor_normal = _closest(v, big.faces, cloud.anchor[None])
            assert np.linalg.norm(anchor_closest[0] - cloud.anchor) < 1e-5
            assert anchor_normal[0] @ synthetic.EXPLORER_SIDE >= synthetic.REACH_COS - 1e-6
            # centre within 5 cm, disc points within 2 * 4 mm of their centre, 3 mm noise
            assert np.max(np.linalg.norm(cloud.points - cloud.anchor, axis=1)) <= 0.05 + 0.008 + 0.003
        else:
            assert cloud.anchor is None
    assert spans["local"] < spans["dense"]


def test_to_run_writes_a_valid_run_file(tmp_path, sphere):
    cloud = synthetic.make_cloud(sphere.vertices, sphere.faces, "sparse", seed=9)
    run = io.read_run(io.write_run(tmp_path / "syn.npz", cloud.to_run(mesh="sphere.obj", seed=9)))
    np.testing.assert_allclose(run.points, cloud.points, atol=1e-7)
    np.testing.assert_array_equal(run.step, cloud.patch)
    np.testing.assert_allclose(run.object_pose, cloud.object_pose)
    assert run.meta["density"] == "sparse" and run.wrist_poses.shape == (0, 7)


def test_unknown_density_is_an_input_error(sphere):
    with pytest.raises(InputError, match="density"):
        synthetic.make_cloud(sphere.vertices, sphere.faces, "medium")


def test_random_rotations_are_haar_uniform():
    r = synthetic.random_rotations(20000, np.random.default_rng(0))
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    # Haar measure: E[R] = 0, E[R_ij^2] = 1/3, and the rotation angle has density (1 - cos a) / pi
    np.testing.assert_allclose(r.mean(axis=0), 0.0, atol=0.02)
    np.testing.assert_allclose((r**2).mean(axis=0), 1 / 3, atol=0.01)
    angle = np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.mean(angle) == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.02)
