"""The observation kernels (B, M, R) and the voxel memory against NumPy implementations of the
paper's formulas."""

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch.env import TouchConfig, workspace_planes
from warp_touch.kernels import memory, observe

W, H = 6, 64
PALM = np.array([0.01, 0.05, 0.02])  # palm centre in the wrist frame
AXES = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # right, up, forward (right-handed)


@wp.kernel
def _insert_kernel(
    points: wp.array2d(dtype=wp.vec3),
    fingers: wp.array2d(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3),
    voxel_size: float,
    voxels: memory.VoxelMemory,
    visits_out: wp.array2d(dtype=wp.int32),
):
    w = wp.tid()
    for i in range(points.shape[1]):
        visits_out[w, i] = memory.voxel_insert(w, voxels, points[w, i], fingers[w, i], origin[w], voxel_size)


def _insert(points, fingers, origin, size, capacity, device):
    """Insert (W, N) points of (W, N) fingers into fresh voxel tables of ``capacity`` slots, in
    order; returns the tables and the (W, N) visit counts voxel_insert returned."""
    W, n = fingers.shape
    voxels = memory.voxel_memory(W, capacity, device)
    visits = wp.zeros((W, n), dtype=wp.int32, device=device)
    wp.launch(
        _insert_kernel, W,
        [wp.array(points, dtype=wp.vec3, device=device), wp.array(fingers, dtype=wp.int32, device=device),
         wp.array(origin, dtype=wp.vec3, device=device), size, voxels, visits],
        device=device,
    )
    return voxels, visits


def _numpy_voxels(points, size, origin):
    cells = {}
    for p in points:
        key = tuple(np.floor((p - origin) / size).astype(int))
        cells.setdefault(key, []).append(p)
    return cells


def _numpy_boundary(w, d, planes):
    best = 1.0
    for a, b, c, h in planes:
        n = np.array([a, b, c])
        if n @ d < 0:
            best = min(best, max(-(n @ w + h) / (n @ d), 0.0) * np.linalg.norm(d))
    return best


def _numpy_memory(w, d, centroids, radius):
    rel = centroids - w
    rel = rel[np.linalg.norm(rel, axis=1) < radius]
    proj = rel @ d
    return proj[proj > 0].sum()


def test_voxel_memory_and_observations_match_numpy(device):
    rng = np.random.default_rng(3)
    size = 0.01
    n_points = 40
    # contacts clustered so that voxels repeat
    pts = rng.normal(0.0, 0.03, (W, n_points, 3)).round(2) + rng.uniform(-0.004, 0.004, (W, n_points, 3))
    fingers = rng.integers(0, 5, (W, n_points))
    origin = np.full((W, 3), -0.5)
    voxels, visits = _insert(pts, fingers, origin, size, H, device)

    center = np.zeros((W, 3))
    radius = np.full(W, 0.05)
    cfg = TouchConfig(workspace_margin=0.1)
    planes = workspace_planes(center, radius, cfg)
    wrist_pos = rng.uniform(0.0, 0.1, (W, 3))
    wrist_q = Rotation.random(W, random_state=4).as_quat()  # xyzw
    start_q = Rotation.random(W, random_state=5).as_quat()
    wrist = np.concatenate([wrist_pos, wrist_q], axis=1)
    start = np.concatenate([wrist_pos, start_q], axis=1)
    rot = wp.zeros((W, 3), dtype=float, device=device)
    bnd = wp.zeros((W, 6), dtype=float, device=device)
    mem = wp.zeros((W, 4), dtype=float, device=device)
    mem_radius = 0.06
    wp.launch(
        observe.observe_kernel, W,
        [wp.array(AXES, dtype=wp.vec3, device=device), wp.vec3(*PALM), wp.array(planes, dtype=wp.vec4, device=device),
         mem_radius, 1.0, 0, wp.array(wrist, dtype=wp.transform, device=device),
         wp.array(start, dtype=wp.transform, device=device), voxels],
        outputs=[rot, bnd, mem], device=device,
    )
    visits_np, used_np = visits.numpy(), voxels.used.numpy()
    rot_np, bnd_np, mem_np = rot.numpy(), bnd.numpy(), mem.numpy()
    for w in range(W):
        cells = _numpy_voxels(pts[w], size, origin[w])
        assert used_np[w] == len(cells)
        # visit counts: the k-th contact of finger f in a voxel reports k
        seen = {}
        for i in range(n_points):
            k = (tuple(np.floor((pts[w, i] - origin[w]) / size).astype(int)), fingers[w, i])
            seen[k] = seen.get(k, 0) + 1
            assert visits_np[w, i] == seen[k]
        centroids = np.array([np.mean(v, axis=0) for v in cells.values()])
        R = Rotation.from_quat(wrist_q[w]).as_matrix()
        right, up = R @ AXES[0], R @ AXES[1]
        palm = wrist_pos[w] + R @ PALM
        expected_m = [_numpy_memory(palm, d, centroids, mem_radius) for d in (-right, right, up, -up)]
        np.testing.assert_allclose(mem_np[w], expected_m, atol=1e-5)
        dirs = [s * (R @ AXES[i]) for i in range(3) for s in (1.0, -1.0)]
        expected_b = [_numpy_boundary(wrist_pos[w], d, planes[w]) for d in dirs]
        np.testing.assert_allclose(bnd_np[w], expected_b, atol=1e-5)
        rel = Rotation.from_quat(start_q[w]).inv() * Rotation.from_quat(wrist_q[w])
        np.testing.assert_allclose(rot_np[w], AXES @ rel.as_rotvec(), atol=1e-4)


def test_full_voxel_table_turns_new_voxels_away_and_counts_them(device):
    """A table of 16 slots takes 12 voxels: later contacts in a known voxel still count their
    visits, those in a new voxel return 0 and are counted in ``rejected`` (NumPy replay)."""
    rng = np.random.default_rng(5)
    size, capacity, n_points = 0.01, 16, 60
    pts = rng.integers(-4, 4, (W, n_points, 3)) * size + 0.5 * size  # voxel centres, 512 voxels
    fingers = rng.integers(0, 5, (W, n_points))
    origin = np.zeros((W, 3))
    voxels, visits = _insert(pts, fingers, origin, size, capacity, device)
    visits_np, rejected = visits.numpy(), voxels.rejected.numpy()
    for w in range(W):
        counts, turned_away = {}, 0
        for i in range(n_points):
            key = tuple(np.floor(pts[w, i] / size).astype(int))
            if key not in counts and len(counts) * 4 >= capacity * 3:
                turned_away += 1
                assert visits_np[w, i] == 0
                continue
            per_finger = counts.setdefault(key, np.zeros(5, dtype=int))
            per_finger[fingers[w, i]] += 1
            assert visits_np[w, i] == per_finger[fingers[w, i]]
        assert voxels.used.numpy()[w] == len(counts) == 12
        assert rejected[w] == turned_away > 0


def test_workspace_planes_bound_the_explorers_half():
    center = np.array([[0.1, -0.2, 0.3]])
    cfg = TouchConfig(workspace_margin=0.1, explorer_side=(1.0, 0.0, 0.0))
    planes = workspace_planes(center, np.array([0.05]), cfg)[0]
    inside = lambda x: np.all(planes[:, :3] @ x + planes[:, 3] >= -1e-7)  # noqa: E731
    assert inside(center[0] + [0.01, 0.0, 0.0])
    assert not inside(center[0] - [0.01, 0.0, 0.0])  # the holder's half
    assert inside(center[0] + [0.149, 0.149, -0.149])
    assert not inside(center[0] + [0.151, 0.0, 0.0])
    np.testing.assert_allclose(np.linalg.norm(planes[:, :3], axis=1), 1.0)
