"""Signed distance to objects (negative inside), for use inside other Warp kernels.

Import: ``from warp_touch.kernels import sdf``. All positions are in the object's frame, metres.

Model (``ObjectSDFData``, one struct argument; O objects, each world picks one by index):
    mesh_id       (O,) uint64      ``wp.Mesh.id`` of each object's triangle mesh
    winding       (O,) int32       1: inside/outside from the winding number (open mesh), 0: from
                                   the angle-weighted normal of the closest feature (closed mesh)
    grid          (G,) float32     all objects' baked signed distances, metres, concatenated
    grid_start    (O,) int32       offset of object o's first node in ``grid``
    grid_dims     (O,) vec3i       node counts (nx, ny, nz), each >= 2
    grid_origin   (O,) vec3        position of node (0, 0, 0), metres
    grid_spacing  (O,) float32     node spacing h, metres
    band          float32          distances are exact (mesh query) within ``band`` of the surface, metres

Grid layout: node (i, j, k) of object o sits at ``grid_origin[o] + h * (i, j, k)`` and its value at
``grid[grid_start[o] + (i * ny + j) * nz + k]`` (C order of a NumPy (nx, ny, nz) array).

Query (``object_distance``): trilinear interpolation of the grid; a point outside the grid box gets
the value at its clamp onto the box plus its distance to the box, which is continuous, never below
the true distance minus the grid error, and always positive there because the grid is padded
beyond the mesh. Trilinear interpolation of exact node values is within ``sqrt(3) * h`` of the
true distance, so wherever the grid value is within ``band + sqrt(3) * h`` of zero the result is
replaced by an exact ``wp.mesh_query_point_sign_*`` query bounded by ``|grid value| + sqrt(3) * h``.
"""

import warp as wp

GRID_ERROR_FACTOR = wp.constant(1.7320508)
"""Trilinear interpolation of exact node values is within this many node spacings of the truth."""


@wp.struct
class ObjectSDFData:
    mesh_id: wp.array(dtype=wp.uint64)
    winding: wp.array(dtype=wp.int32)
    grid: wp.array(dtype=wp.float32)
    grid_start: wp.array(dtype=wp.int32)
    grid_dims: wp.array(dtype=wp.vec3i)
    grid_origin: wp.array(dtype=wp.vec3)
    grid_spacing: wp.array(dtype=wp.float32)
    band: wp.float32


@wp.func
def _signed_direction(mesh: wp.uint64, p: wp.vec3, face: int, u: float, v: float, sign: float):
    """Signed distance and outward unit direction from the closest point (face, u, v)."""
    cp = wp.mesh_eval_position(mesh, face, u, v)
    e = p - cp
    dist = wp.length(e)
    if dist > 1.0e-9:
        return sign * dist, e * (sign / dist)
    return 0.0, wp.mesh_eval_face_normal(mesh, face)


@wp.func
def mesh_signed_distance(mesh: wp.uint64, winding: int, p: wp.vec3, max_dist: float):
    """Exact signed distance from p to the mesh, searched up to max_dist (metres).

    Returns (found, distance, direction): found is 0 when no surface lies within max_dist (then
    distance = max_dist, direction = 0); direction is the outward unit gradient of the distance.
    """
    if winding != 0:
        qw = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist, 2.0, 0.5)
        if qw.result:
            d, n = _signed_direction(mesh, p, qw.face, qw.u, qw.v, qw.sign)
            return 1, d, n
        return 0, max_dist, wp.vec3(0.0)
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if q.result:
        d, n = _signed_direction(mesh, p, q.face, q.u, q.v, q.sign)
        return 1, d, n
    return 0, max_dist, wp.vec3(0.0)


@wp.func
def _grid_value(grid: wp.array(dtype=wp.float32), start: int, dims: wp.vec3i, i: int, j: int, k: int):
    return grid[start + (i * dims[1] + j) * dims[2] + k]


@wp.func
def grid_distance_grad(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """Grid-only signed distance of object ``obj`` at p and its gradient (not normalised).

    Trilinear inside the grid box; outside, the clamped value plus the distance to the box.
    """
    dims = sdf.grid_dims[obj]
    h = sdf.grid_spacing[obj]
    start = sdf.grid_start[obj]
    lo = sdf.grid_origin[obj]
    hi = lo + h * wp.vec3(float(dims[0] - 1), float(dims[1] - 1), float(dims[2] - 1))
    q = wp.vec3(wp.clamp(p[0], lo[0], hi[0]), wp.clamp(p[1], lo[1], hi[1]), wp.clamp(p[2], lo[2], hi[2]))
    u = (q - lo) / h
    i = wp.min(int(u[0]), dims[0] - 2)
    j = wp.min(int(u[1]), dims[1] - 2)
    k = wp.min(int(u[2]), dims[2] - 2)
    fx = u[0] - float(i)
    fy = u[1] - float(j)
    fz = u[2] - float(k)
    c000 = _grid_value(sdf.grid, start, dims, i, j, k)
    c001 = _grid_value(sdf.grid, start, dims, i, j, k + 1)
    c010 = _grid_value(sdf.grid, start, dims, i, j + 1, k)
    c011 = _grid_value(sdf.grid, start, dims, i, j + 1, k + 1)
    c100 = _grid_value(sdf.grid, start, dims, i + 1, j, k)
    c101 = _grid_value(sdf.grid, start, dims, i + 1, j, k + 1)
    c110 = _grid_value(sdf.grid, start, dims, i + 1, j + 1, k)
    c111 = _grid_value(sdf.grid, start, dims, i + 1, j + 1, k + 1)
    c00 = c000 + fz * (c001 - c000)
    c01 = c010 + fz * (c011 - c010)
    c10 = c100 + fz * (c101 - c100)
    c11 = c110 + fz * (c111 - c110)
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    d = c0 + fx * (c1 - c0)
    gx = (c1 - c0) / h
    gy = ((1.0 - fx) * (c01 - c00) + fx * (c11 - c10)) / h
    gz = (
        (1.0 - fx) * ((1.0 - fy) * (c001 - c000) + fy * (c011 - c010))
        + fx * ((1.0 - fy) * (c101 - c100) + fy * (c111 - c110))
    ) / h
    g = wp.vec3(gx, gy, gz)
    e = p - q
    de = wp.length(e)
    if de > 0.0:
        for c in range(3):
            if e[c] != 0.0:
                g[c] = 0.0
        d = d + de
        g = g + e / de
    return d, g


@wp.func
def object_distance_grad(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """Signed distance (metres, negative inside) of point p (object frame) to object ``obj``,
    and its outward unit gradient.

    Exact within ``sdf.band`` of the surface (mesh query), grid interpolation elsewhere (see the
    module docstring). The gradient is the ground-truth surface normal near the surface: use it
    to resolve penetration, never as a recorded contact normal.
    """
    d, g = grid_distance_grad(sdf, obj, p)
    err = GRID_ERROR_FACTOR * sdf.grid_spacing[obj]
    if wp.abs(d) < sdf.band + err:
        found, de, ge = mesh_signed_distance(sdf.mesh_id[obj], sdf.winding[obj], p, wp.abs(d) + err)
        if found != 0:
            return de, ge
    return d, wp.normalize(g)


@wp.func
def object_distance(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """Signed distance (metres, negative inside) of point p (object frame) to object ``obj``.

    Exact within ``sdf.band`` of the surface; see ``object_distance_grad`` and the module docstring.
    """
    d, g = object_distance_grad(sdf, obj, p)
    return d


@wp.kernel
def _bake_grid_kernel(
    # model
    mesh_id: wp.uint64,
    origin: wp.vec3,
    spacing: float,
    max_dist: float,
    # data out
    values_out: wp.array3d(dtype=wp.float32),
):
    """Exact signed distance at every grid node, signed by the winding number.

    The winding number (mesh built with ``support_winding_number=True``) is used even for closed
    meshes: the normal test returns the wrong sign where opposite faces are equidistant within
    its tolerance, which happens on the symmetry planes of primitives, where grid nodes lie.
    values_out: (nx, ny, nz) float32, metres; node (i, j, k) at origin + spacing * (i, j, k).
    max_dist bounds the search (metres); nodes with no surface within it get +max_dist.
    """
    i, j, k = wp.tid()
    p = origin + spacing * wp.vec3(float(i), float(j), float(k))
    found, d, n = mesh_signed_distance(mesh_id, 1, p, max_dist)
    values_out[i, j, k] = d


@wp.kernel
def _query_distance_kernel(
    # model
    sdf: ObjectSDFData,
    # data in
    object_index_in: wp.array(dtype=wp.int32),
    points_in: wp.array(dtype=wp.vec3),
    # data out
    distance_out: wp.array(dtype=wp.float32),
):
    """distance_out[n] = object_distance(sdf, object_index_in[n], points_in[n]).

    object_index_in: (N,) int32 in [0, O); points_in: (N,) vec3, object frame, metres;
    distance_out: (N,) float32, metres, negative inside.
    """
    n = wp.tid()
    distance_out[n] = object_distance(sdf, object_index_in[n], points_in[n])


@wp.kernel
def _query_distance_grad_kernel(
    # model
    sdf: ObjectSDFData,
    # data in
    object_index_in: wp.array(dtype=wp.int32),
    points_in: wp.array(dtype=wp.vec3),
    # data out
    distance_out: wp.array(dtype=wp.float32),
    grad_out: wp.array(dtype=wp.vec3),
):
    """object_distance_grad for each point: distance_out (N,) float32 metres, grad_out (N,) vec3 unit.

    object_index_in: (N,) int32 in [0, O); points_in: (N,) vec3, object frame, metres.
    """
    n = wp.tid()
    d, g = object_distance_grad(sdf, object_index_in[n], points_in[n])
    distance_out[n] = d
    grad_out[n] = g


def bake_grid(mesh: wp.Mesh, origin, spacing: float, dims, max_dist: float) -> wp.array:
    """Launch ``_bake_grid_kernel`` on the mesh's device; returns the (nx, ny, nz) float32 grid.

    ``mesh`` must have been built with ``support_winding_number=True``.
    """
    values = wp.empty(tuple(int(n) for n in dims), dtype=wp.float32, device=mesh.device)
    wp.launch(
        _bake_grid_kernel,
        dim=values.shape,
        inputs=[mesh.id, wp.vec3(*origin), float(spacing), float(max_dist)],
        outputs=[values],
        device=mesh.device,
    )
    return values


def query_distance(sdf: ObjectSDFData, object_index: wp.array, points: wp.array, distance: wp.array | None = None) -> wp.array:
    """Launch ``_query_distance_kernel`` on the points' device; returns distance (N,) float32."""
    if distance is None:
        distance = wp.empty(points.shape[0], dtype=wp.float32, device=points.device)
    wp.launch(
        _query_distance_kernel,
        dim=points.shape[0],
        inputs=[sdf, object_index, points],
        outputs=[distance],
        device=points.device,
    )
    return distance


def query_distance_grad(sdf: ObjectSDFData, object_index: wp.array, points: wp.array) -> tuple[wp.array, wp.array]:
    """Launch ``_query_distance_grad_kernel``; returns distance (N,) float32 and grad (N,) vec3."""
    distance = wp.empty(points.shape[0], dtype=wp.float32, device=points.device)
    grad = wp.empty(points.shape[0], dtype=wp.vec3, device=points.device)
    wp.launch(
        _query_distance_grad_kernel,
        dim=points.shape[0],
        inputs=[sdf, object_index, points],
        outputs=[distance, grad],
        device=points.device,
    )
    return distance, grad
