import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch.kernels import render


def _numpy_render(points, normals, poses, views, intr, height, width):
    """Reference: transform, normal test p . n < 0, pinhole projection, z-buffer by np.minimum.at."""
    fx, fy, cx, cy = intr
    depth = np.full((len(poses), len(views), height, width), np.inf)
    for b, (rb, tb) in enumerate(poses):
        for v, (rv, tv) in enumerate(views):
            p = (points @ rb.T + tb) @ rv.T + tv
            n = normals @ rb.T @ rv.T
            ok = (np.einsum("ij,ij->i", p, n) < 0.0) & (p[:, 2] > 0.0)
            col = np.floor(fx * p[:, 0] / p[:, 2] + cx).astype(int)
            row = np.floor(fy * p[:, 1] / p[:, 2] + cy).astype(int)
            ok &= (row >= 0) & (row < height) & (col >= 0) & (col < width)
            np.minimum.at(depth[b, v], (row[ok], col[ok]), p[ok, 2])
    return depth


def _transforms(pairs, device):
    data = [np.concatenate([t, Rotation.from_matrix(r).as_quat()]) for r, t in pairs]
    return wp.array(np.array(data, dtype=np.float32), dtype=wp.transform, device=device)


def test_depth_matches_numpy_projection_and_zbuffer(device):
    rng = np.random.default_rng(3)
    # a sphere of radius 5 cm: the far side fails the normal test, the near side occludes itself
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = 0.05 * normals
    poses = [(np.eye(3), np.zeros(3)), (Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([0.01, -0.02, 0.03]))]
    views = []
    for eye in (np.array([0.0, 0.0, -0.4]), np.array([0.3, 0.1, -0.25])):
        z = -eye / np.linalg.norm(eye)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        r_cw = np.stack([x, np.cross(z, x), z])
        views.append((r_cw, -r_cw @ eye))
    intr = (60.0, 55.0, 8.5, 6.0)
    depth, owner = render.render_depth(
        wp.array(points.astype(np.float32), dtype=wp.vec3, device=device),
        wp.array(normals.astype(np.float32), dtype=wp.vec3, device=device),
        _transforms(poses, device), _transforms(views, device), intr, 12, 16, device=device, owners=True,
    )
    ref = _numpy_render(points, normals, poses, views, intr, 12, 16)
    got = depth.numpy()
    assert np.isfinite(ref).sum() > 50 and np.isinf(ref).sum() > 50
    assert np.array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-5)
    # every pixel's owner is a visible sample whose depth is that pixel's depth
    own = owner.numpy()
    assert np.array_equal(own >= 0, np.isfinite(ref))
    for b, v, row, col in zip(*np.nonzero(own >= 0)):
        rb, tb = poses[b]
        rv, tv = views[v]
        p = (points[own[b, v, row, col]] @ rb.T + tb) @ rv.T + tv
        assert abs(p[2] - got[b, v, row, col]) < 1e-6
