"""Depth rendering of oriented surface samples from pinhole viewpoints, with a z-buffer.

Import as ``from warp_touch.kernels import render``.

Cameras follow the OpenCV convention: x right, y down, z forward (depth). A view is a
``wp.transform`` (p, q with q = xyzw) mapping WORLD coordinates to CAMERA coordinates. The
intrinsics are ``wp.vec4(fx, fy, cx, cy)`` in pixels; pixel (row, col) covers
``col <= fx * x / z + cx < col + 1`` and ``row <= fy * y / z + cy < row + 1``. A sample is visible
when its normal faces the camera, the paper's test p . n < 0 in the view frame, and it lies in
front of the camera (z > 0). Empty pixels hold +inf.

The same kernel renders the reconstructed contact surface (one batch, identity pose) and the
model's surface samples at a batch of hypothesised object poses.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

EMPTY_DEPTH = float("inf")


@wp.func
def _project(to_cam: wp.transform, point: wp.vec3, normal: wp.vec3, intrinsics: wp.vec4, height: int, width: int):
    """(row, col, depth) of a sample seen by the camera: the paper's visibility test (p . n < 0
    in the camera frame), in front of the camera, pinhole projection; row = -1 when not seen."""
    p = wp.transform_point(to_cam, point)
    n = wp.transform_vector(to_cam, normal)
    if wp.dot(p, n) >= 0.0 or p[2] <= 0.0:
        return -1, -1, 0.0
    col = int(wp.floor(intrinsics[0] * p[0] / p[2] + intrinsics[2]))
    row = int(wp.floor(intrinsics[1] * p[1] / p[2] + intrinsics[3]))
    if row < 0 or row >= height or col < 0 or col >= width:
        return -1, -1, 0.0
    return row, col, p[2]


@wp.kernel
def _render_depth_kernel(
    # model
    points_in: wp.array(dtype=wp.vec3), normals_in: wp.array(dtype=wp.vec3), intrinsics: wp.vec4,
    # data in
    poses_in: wp.array(dtype=wp.transform), views_in: wp.array(dtype=wp.transform),
    # data out
    depth_out: wp.array4d(dtype=float),
):
    """Z-buffer the visible samples into one depth image per (pose, view).

    Launch with dim = (B, V, P); ``depth_out`` must be filled with +inf first.

    Args:
        points_in: (P,) sample positions in the frame the poses map from, metres.
        normals_in: (P,) unit outward normals of the samples, same frame.
        intrinsics: (fx, fy, cx, cy) pinhole intrinsics, pixels.
        poses_in: (B,) transforms sample frame -> world (quaternion xyzw); identity for a world cloud.
        views_in: (V,) transforms world -> camera (quaternion xyzw).
        depth_out: (B, V, H, W) float32 depth z along the optical axis, metres (atomic min).
    """
    b, v, i = wp.tid()
    row, col, z = _project(wp.transform_multiply(views_in[v], poses_in[b]), points_in[i], normals_in[i], intrinsics, depth_out.shape[2], depth_out.shape[3])
    if row >= 0:
        wp.atomic_min(depth_out, b, v, row, col, z)


@wp.kernel
def _depth_owner_kernel(
    # model
    points_in: wp.array(dtype=wp.vec3), normals_in: wp.array(dtype=wp.vec3), intrinsics: wp.vec4,
    # data in
    poses_in: wp.array(dtype=wp.transform), views_in: wp.array(dtype=wp.transform), depth_in: wp.array4d(dtype=float),
    # data out
    owner_out: wp.array4d(dtype=wp.int32),
):
    """Index of a sample whose depth won each pixel of ``depth_in`` (-1 where empty).

    Launch with dim = (B, V, P) after ``_render_depth_kernel``; arrays as there, ``owner_out``
    (B, V, H, W) int32 filled with -1 first. When several samples tie, the largest index wins.
    """
    b, v, i = wp.tid()
    row, col, z = _project(wp.transform_multiply(views_in[v], poses_in[b]), points_in[i], normals_in[i], intrinsics, depth_in.shape[2], depth_in.shape[3])
    if row >= 0 and z == depth_in[b, v, row, col]:
        wp.atomic_max(owner_out, b, v, row, col, i)


def render_depth(points, normals, poses, views, intrinsics, height: int, width: int, device=None, owners: bool = False):
    """Render depth images (B, V, H, W) of samples at B poses from V views (see the kernels).

    Args:
        points, normals: (P,) ``wp.vec3`` arrays, the samples' frame.
        poses: (B,) ``wp.transform`` sample frame -> world (xyzw).
        views: (V,) ``wp.transform`` world -> camera (xyzw).
        intrinsics: (fx, fy, cx, cy) in pixels.
        height, width: image size in pixels.
        owners: also return the (B, V, H, W) int32 index of the sample that won each pixel.

    Returns:
        depth ``wp.array4d`` float32 metres (+inf where empty), and the owners array if asked.
        The depth has ``requires_grad`` when any input array has: under a ``wp.Tape`` (with
        ``warp_touch.kernels.enable_gradients()`` called first) the gradient of a pixel's depth
        reaches the sample that won it (the atomic min's adjoint) and through it the points,
        the poses and the views; which sample wins, and so the set of filled pixels, is
        piecewise constant.
    """
    shape = (poses.shape[0], views.shape[0], int(height), int(width))
    k = wp.vec4(*intrinsics)
    requires_grad = any(a.requires_grad for a in (points, normals, poses, views))
    depth = wp.full(shape, EMPTY_DEPTH, dtype=float, device=device, requires_grad=requires_grad)
    dim = (poses.shape[0], views.shape[0], points.shape[0])
    wp.launch(_render_depth_kernel, dim=dim, inputs=[points, normals, k, poses, views], outputs=[depth], device=device)
    if not owners:
        return depth
    owner = wp.full(shape, -1, dtype=wp.int32, device=device)
    wp.launch(_depth_owner_kernel, dim=dim, inputs=[points, normals, k, poses, views, depth], outputs=[owner], device=device)
    return depth, owner
