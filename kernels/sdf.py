"""Signed distance to objects (negative inside), for use inside other Warp kernels.

Import: ``from warp_touch.kernels import sdf``. All positions are in the object's frame, metres
(transform world points first, e.g. ``wp.transform_point(wp.transform_inverse(X_wo), p)``, Warp
quaternions x, y, z, w). Object indices must lie in [0, O): they are not range-checked in kernels.

Model (``ObjectSDFData``, one struct argument; O objects, each world picks one by index):
    mesh_id       (O,) uint64      ``wp.Mesh.id`` of each object's triangle mesh
    grid          (G,) float32     all objects' baked signed distances, metres, concatenated
    grid_start    (O,) int32       offset of object o's first node in ``grid``
    grid_dims     (O,) vec3i       node counts (nx, ny, nz), each >= 2
    grid_origin   (O,) vec3        position of node (0, 0, 0), metres
    grid_spacing  (O,) float32     node spacing h, metres
    grid_upper    (O,) vec3        position of the last node, grid_origin + h * (dims - 1), metres
    grid_inv_spacing (O,) float32  1 / h, per metre
    grid_normal   (G,) or (0,) vec3  outward unit normal of each node's closest face, laid out as ``grid``;
                                   empty when the grids were baked without normals (``object_node_normal``
                                   and ``object_matching_normal`` need them)
    band          float32          distances are exact (mesh query) within ``band`` of the surface, metres

Grid layout: node (i, j, k) of object o sits at ``grid_origin[o] + h * (i, j, k)`` and its value at
``grid[grid_start[o] + (i * ny + j) * nz + k]`` (C order of a NumPy (nx, ny, nz) array).

Query (``object_distance``):
- inside the grid box, trilinear interpolation of the exact node values, which is within
  ``sqrt(3) * h`` of the true distance;
- outside the grid box, the value at the point's clamp onto the box plus its distance to the box:
  continuous, an upper bound of the true distance up to the grid error, and always positive
  (the grid is padded beyond the mesh by more than ``band``);
- exact near the surface: d is 1-Lipschitz, so each corner c of the point's cell bounds it,
  d(c) - |p - c| <= d(p) <= d(c) + |p - c|. Where that interval comes within ``band`` of zero,
  the result is an exact ``wp.mesh_query_point_sign_normal`` query searched up to the interval's
  largest magnitude. The value jumps by at most the grid error where that switch happens.
- ``object_distance_bounds`` returns the interval itself (grid only, never the mesh);
  ``object_distance_near`` returns its lower end unless that is within a given distance of the
  surface, and ``object_distance`` otherwise, from one cell lookup (or, on request, the grid's
  interpolation everywhere).
- grid only, never the mesh (the pose estimator's coarse stages): ``object_grid_distance_grad``,
  the interpolation (plus the distance to the grid box outside it) and its exact gradient;
  ``object_node_normal`` and ``object_matching_normal``, the baked normals of the nearest node
  and of the cell's node that best matches a measured normal.

One bake (``_bake_grid_kernel``, ``bake_grid``) fills the simulator's and the estimator's grids
alike; ``warp_touch.sdf.bake_grid`` repairs its signs and caches the result.

Signs: the grid's are robust (see ``warp_touch.sdf.bake_grid``: normal test, winding number where
a node breaks the Lipschitz property, winding number throughout for open meshes); the exact
query takes the sign from the angle-weighted normal of the closest feature, which is reliable
near a closed surface (not near the rim of a hole in an open mesh). The winding-number query is
kept out of ``object_distance``: its inlined code made the grid-only path 2.5x slower.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

GRID_ERROR_FACTOR = wp.constant(1.7320508)
"""Trilinear interpolation of exact node values is within this many node spacings of the truth."""


@wp.struct
class ObjectSDFData:
    mesh_id: wp.array(dtype=wp.uint64)
    grid: wp.array(dtype=wp.float32)
    grid_start: wp.array(dtype=wp.int32)
    grid_dims: wp.array(dtype=wp.vec3i)
    grid_origin: wp.array(dtype=wp.vec3)
    grid_spacing: wp.array(dtype=wp.float32)
    grid_upper: wp.array(dtype=wp.vec3)
    grid_inv_spacing: wp.array(dtype=wp.float32)
    grid_normal: wp.array(dtype=wp.vec3)
    band: wp.float32


@wp.func
def _closest_point(mesh: wp.uint64, face: int, u: float, v: float):
    """The position of a closest-point query's result (face, u, v), object frame, metres."""
    return wp.mesh_eval_position(mesh, face, u, v)


@wp.func_grad(_closest_point)
def _adj_closest_point(mesh: wp.uint64, face: int, u: float, v: float, adj_ret: wp.vec3):
    """No gradient through the closest point: it moves along the surface, orthogonally to p - cp,
    so the distance's gradient is the unit direction alone (Warp's query adjoint differentiates
    (u, v) as if the point were inside the face, which is wrong on an edge or a vertex)."""
    wp.adjoint[u] += 0.0


@wp.func
def _signed_direction(mesh: wp.uint64, p: wp.vec3, face: int, u: float, v: float, sign: float):
    """Signed distance and outward unit direction from the closest point (face, u, v); taped, the
    distance's gradient with respect to p is that direction."""
    cp = _closest_point(mesh, face, u, v)
    e = p - cp
    dist = wp.length(e)
    if dist > 1.0e-9:
        return sign * dist, e * (sign / dist)
    return 0.0, wp.mesh_eval_face_normal(mesh, face)


@wp.func
def mesh_signed_distance(mesh: wp.uint64, p: wp.vec3, max_dist: float):
    """Exact signed distance from p to the mesh, searched up to max_dist (metres); the sign from
    the angle-weighted normal of the closest feature.

    Returns (found, distance, direction, face): found is 0 when no surface lies within max_dist
    (then distance = max_dist, direction = 0, face = -1); direction is the outward unit gradient
    of the distance, face the index of the closest triangle.
    """
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if q.result:
        d, n = _signed_direction(mesh, p, q.face, q.u, q.v, q.sign)
        return 1, d, n, q.face
    return 0, max_dist, wp.vec3(0.0), -1


@wp.func
def _grid_cell(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """The grid cell holding q, the clamp of p onto object ``obj``'s grid box.

    Returns (base, stride_i, stride_j, f, h, e): ``sdf.grid`` index of the cell's (0, 0, 0) corner,
    index strides along i and j, q's fractional position in the cell (each in [0, 1]), the
    spacing and the offset e = p - q (zero inside the box; NaN for a NaN point, whose cell
    indices are clamped so that it never reads out of bounds).
    """
    dims = sdf.grid_dims[obj]
    h = sdf.grid_spacing[obj]
    lo = sdf.grid_origin[obj]
    hi = sdf.grid_upper[obj]
    q = wp.vec3(wp.clamp(p[0], lo[0], hi[0]), wp.clamp(p[1], lo[1], hi[1]), wp.clamp(p[2], lo[2], hi[2]))
    u = (q - lo) * sdf.grid_inv_spacing[obj]
    i = wp.clamp(int(u[0]), 0, dims[0] - 2)
    j = wp.clamp(int(u[1]), 0, dims[1] - 2)
    k = wp.clamp(int(u[2]), 0, dims[2] - 2)
    f = wp.vec3(u[0] - float(i), u[1] - float(j), u[2] - float(k))
    base = sdf.grid_start[obj] + (i * dims[1] + j) * dims[2] + k
    return base, dims[1] * dims[2], dims[2], f, h, p - q


@wp.func
def _cell_corners(grid: wp.array(dtype=wp.float32), base: int, si: int, sj: int):
    """Corner values (c000, c001, c010, c011) and (c100, c101, c110, c111) of a cell (c_ijk)."""
    a = wp.vec4(grid[base], grid[base + 1], grid[base + sj], grid[base + sj + 1])
    b = wp.vec4(grid[base + si], grid[base + si + 1], grid[base + si + sj], grid[base + si + sj + 1])
    return a, b


@wp.func
def _trilinear(a: wp.vec4, b: wp.vec4, f: wp.vec3):
    a0 = a[0] + f[2] * (a[1] - a[0])
    a1 = a[2] + f[2] * (a[3] - a[2])
    b0 = b[0] + f[2] * (b[1] - b[0])
    b1 = b[2] + f[2] * (b[3] - b[2])
    c0 = a0 + f[1] * (a1 - a0)
    c1 = b0 + f[1] * (b1 - b0)
    return c0 + f[0] * (c1 - c0)


@wp.func
def _trilinear_grad(a: wp.vec4, b: wp.vec4, f: wp.vec3, h: float):
    """Gradient of ``_trilinear`` with respect to the position (value units per metre)."""
    a0 = a[0] + f[2] * (a[1] - a[0])
    a1 = a[2] + f[2] * (a[3] - a[2])
    b0 = b[0] + f[2] * (b[1] - b[0])
    b1 = b[2] + f[2] * (b[3] - b[2])
    gx = (b0 + f[1] * (b1 - b0)) - (a0 + f[1] * (a1 - a0))
    gy = (1.0 - f[0]) * (a1 - a0) + f[0] * (b1 - b0)
    za = (1.0 - f[1]) * (a[1] - a[0]) + f[1] * (a[3] - a[2])
    zb = (1.0 - f[1]) * (b[1] - b[0]) + f[1] * (b[3] - b[2])
    return wp.vec3(gx, gy, (1.0 - f[0]) * za + f[0] * zb) / h


@wp.func
def _corner_bounds(a: wp.vec4, b: wp.vec4, f: wp.vec3, h: float):
    """Interval (lower, upper) holding the signed distance at the point: d is 1-Lipschitz, so
    d(c) - |p - c| <= d(p) <= d(c) + |p - c| for every corner c of its cell. Written out corner
    by corner (a: i = 0, b: i = 1; lanes jk = 00, 01, 10, 11) so that the compiler can keep the
    lanes in vector registers."""
    fy0 = f[1] * f[1]
    fy1 = (1.0 - f[1]) * (1.0 - f[1])
    fz0 = f[2] * f[2]
    fz1 = (1.0 - f[2]) * (1.0 - f[2])
    fx0 = f[0] * f[0]
    fx1 = (1.0 - f[0]) * (1.0 - f[0])
    y0z0 = fy0 + fz0
    y0z1 = fy0 + fz1
    y1z0 = fy1 + fz0
    y1z1 = fy1 + fz1
    ra = h * wp.vec4(wp.sqrt(fx0 + y0z0), wp.sqrt(fx0 + y0z1), wp.sqrt(fx0 + y1z0), wp.sqrt(fx0 + y1z1))
    rb = h * wp.vec4(wp.sqrt(fx1 + y0z0), wp.sqrt(fx1 + y0z1), wp.sqrt(fx1 + y1z0), wp.sqrt(fx1 + y1z1))
    la = a - ra
    lb = b - rb
    ua = a + ra
    ub = b + rb
    lower = wp.max(wp.max(wp.max(la[0], la[1]), wp.max(la[2], la[3])), wp.max(wp.max(lb[0], lb[1]), wp.max(lb[2], lb[3])))
    upper = wp.min(wp.min(wp.min(ua[0], ua[1]), wp.min(ua[2], ua[3])), wp.min(wp.min(ub[0], ub[1]), wp.min(ub[2], ub[3])))
    return lower, upper


@wp.func
def _exact_near_surface(sdf: ObjectSDFData, obj: int, p: wp.vec3, d: float, n: wp.vec3, lower: float, upper: float):
    """(d, n), the grid's distance and direction at p, or where the corner interval [lower, upper]
    comes within ``sdf.band`` of the surface the exact query's, searched up to the interval's
    largest magnitude. The exact sign is overruled where the interval is one-signed: the
    angle-weighted normal test can flip it near sharp concave features, while the baked grid's
    signs are checked with the winding number."""
    if lower >= sdf.band or upper <= -sdf.band:
        return d, n
    found, dm, nm, _face = mesh_signed_distance(sdf.mesh_id[obj], p, wp.max(wp.abs(lower), wp.abs(upper)) + 1.0e-5)
    if found == 0:
        return d, n
    if (lower > 0.0 and dm < 0.0) or (upper < 0.0 and dm > 0.0):
        return -dm, -nm
    return dm, nm


@wp.func
def object_distance_bounds(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """Grid-only interval (lower, upper), metres, holding the exact signed distance of p (object
    frame) to object ``obj`` (up to float32 rounding). Never queries the mesh: a cheap,
    conservative test for broad phases (e.g. skip a proxy group while lower > its radius + margin).

    From the cell's corners (see ``_corner_bounds``); outside the grid box, the clamp's interval
    widened by the distance e to the box, and lower >= e since the mesh lies inside the box.
    """
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    a, b = _cell_corners(sdf.grid, base, si, sj)
    lower, upper = _corner_bounds(a, b, f, h)
    de = wp.length(e)
    if de != 0.0:
        return wp.max(lower - de, de), upper + de
    return lower, upper


@wp.func
def object_distance(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """Signed distance (metres, negative inside) of point p (object frame) to object ``obj``.

    Exact (mesh query) within ``sdf.band`` of the surface, grid interpolation elsewhere, the
    clamped value plus the distance to the box outside the grid box (see the module docstring).
    """
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    a, b = _cell_corners(sdf.grid, base, si, sj)
    d = _trilinear(a, b, f)
    de = wp.length(e)
    if de != 0.0:  # outside the grid box (or a NaN point, which then gives NaN)
        return d + de
    if wp.abs(d) - GRID_ERROR_FACTOR * h >= sdf.band:  # far from the surface: no corner bounds needed
        return d
    lower, upper = _corner_bounds(a, b, f, h)
    dist, _n = _exact_near_surface(sdf, obj, p, d, wp.vec3(0.0), lower, upper)
    return dist


@wp.func
def object_distance_near(sdf: ObjectSDFData, obj: int, p: wp.vec3, exact_within: float, exact: bool):
    """With ``exact``: ``object_distance`` of p where the grid's lower bound is within
    ``exact_within`` of the surface, else that lower bound [m]. Without: the grid's trilinear
    interpolation (plus the distance to the grid box outside it), within ``GRID_ERROR_FACTOR * h``
    of the truth and exact where the surface is a plane across the cell's neighbourhood. The
    cell is looked up once."""
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    a, b = _cell_corners(sdf.grid, base, si, sj)
    if not exact:
        return _trilinear(a, b, f) + wp.length(e)
    lower, upper = _corner_bounds(a, b, f, h)
    de = wp.length(e)
    if de != 0.0:
        lower = wp.max(lower - de, de)
        if lower > exact_within:
            return lower
        return _trilinear(a, b, f) + de
    if lower > exact_within:
        return lower
    d = _trilinear(a, b, f)
    if wp.abs(d) - GRID_ERROR_FACTOR * h >= sdf.band:
        return d
    dist, _n = _exact_near_surface(sdf, obj, p, d, wp.vec3(0.0), lower, upper)
    return dist


@wp.func
def object_surface_within(sdf: ObjectSDFData, obj: int, p: wp.vec3, radius: float) -> bool:
    """Whether the surface of object ``obj`` comes within ``radius`` [m] of p (object frame), by an
    exact unsigned mesh query searched up to ``radius``."""
    q = wp.mesh_query_point_no_sign(sdf.mesh_id[obj], p, radius)
    return q.result


@wp.func
def object_grid_distance_grad(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """The grid's trilinear interpolation at p (object frame) plus the distance to the grid box
    outside it [m], and its exact gradient (vec3, not normalised: the interpolation's slope, 1 per
    metre along the clamped axes outside the box). Never queries the mesh."""
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    a, b = _cell_corners(sdf.grid, base, si, sj)
    d = _trilinear(a, b, f)
    g = _trilinear_grad(a, b, f, h)
    de = wp.length(e)
    if de != 0.0:  # outside the grid box (or a NaN point, which then gives NaN)
        inside = wp.vec3(wp.where(e[0] == 0.0, 1.0, 0.0), wp.where(e[1] == 0.0, 1.0, 0.0), wp.where(e[2] == 0.0, 1.0, 0.0))
        return d + de, wp.cw_mul(g, inside) + e / de
    return d, g


@wp.func
def object_distance_grad(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """``object_distance`` and its outward unit gradient (vec3), as a pair.

    Near the surface the gradient is the ground-truth surface normal direction: use it to resolve
    penetration, never as a recorded contact normal.
    """
    d, g = object_grid_distance_grad(sdf, obj, p)
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    if wp.length(e) != 0.0 or wp.abs(d) - GRID_ERROR_FACTOR * h >= sdf.band:
        return d, wp.normalize(g)
    a, b = _cell_corners(sdf.grid, base, si, sj)
    lower, upper = _corner_bounds(a, b, f, h)
    return _exact_near_surface(sdf, obj, p, d, wp.normalize(g), lower, upper)


@wp.func
def object_node_normal(sdf: ObjectSDFData, obj: int, p: wp.vec3):
    """The baked normal (``grid_normal``) of the grid node nearest to p's clamp onto the grid box."""
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    i = wp.where(f[0] >= 0.5, si, 0)
    j = wp.where(f[1] >= 0.5, sj, 0)
    k = wp.where(f[2] >= 0.5, 1, 0)
    return sdf.grid_normal[base + i + j + k]


@wp.func
def object_matching_normal(sdf: ObjectSDFData, obj: int, p: wp.vec3, m: wp.vec3, n: wp.vec3):
    """The model normal at p that best matches a measured normal n (object frame): the candidate m
    or the baked normal of one of the 8 nodes of p's cell, whichever has the largest dot product
    with n. At an edge or a crease a noisy contact's closest face is either face; the measured
    normal belongs to one of them, so the model is compared with the face that matches it."""
    base, si, sj, f, h, e = _grid_cell(sdf, obj, p)
    best = m
    best_dot = wp.dot(m, n)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                cand = sdf.grid_normal[base + a * si + b * sj + c]
                if wp.dot(cand, n) > best_dot:
                    best = cand
                    best_dot = wp.dot(cand, n)
    return best


@wp.kernel
def _bake_grid_kernel(
    # model
    mesh_id: wp.uint64,
    max_dist: float,
    winding: int,
    # data in
    nodes_in: wp.array(dtype=wp.vec3),
    # data out
    values_out: wp.array(dtype=wp.float32),
    normals_out: wp.array(dtype=wp.vec3),
):
    """Exact signed distance at grid nodes, and the outward normal of each node's closest face.

    nodes_in: (N,) vec3 node positions, object frame, metres; values_out: (N,) float32, metres,
    negative inside; normals_out: (N,) vec3 unit, or (0,) to skip them (zero where no surface
    was found). max_dist bounds the search (metres): nodes with no surface within it get
    +max_dist. Signs: ``winding`` 0 the angle-weighted normal test (fast, wrong where opposite
    faces are equidistant within its tolerance), 1 the generalised winding number (threshold
    0.5; robust for open meshes and ties, O(faces) per node on meshes of few large triangles;
    the mesh needs ``support_winding_number=True``). (Node positions come in an array:
    computing them in the kernel made the winding query 5x slower on CPU.)
    """
    n = wp.tid()
    p = nodes_in[n]
    d = max_dist
    face = int(-1)
    if winding == 1:
        q = wp.mesh_query_point_sign_winding_number(mesh_id, p, max_dist, 2.0, 0.5)
        if q.result:
            d = q.sign * wp.length(p - wp.mesh_eval_position(mesh_id, q.face, q.u, q.v))
            face = q.face
    else:
        found, dn, g, fn = mesh_signed_distance(mesh_id, p, max_dist)
        d = dn
        face = fn
    values_out[n] = d
    if normals_out.shape[0] > 0:
        normal = wp.vec3(0.0)
        if face >= 0:
            normal = wp.mesh_eval_face_normal(mesh_id, face)
        normals_out[n] = normal


@wp.kernel
def _query_kernel(
    # model
    sdf: ObjectSDFData,
    # data in
    object_index_in: wp.array(dtype=wp.int32),
    points_in: wp.array(dtype=wp.vec3),
    # data out
    distance_out: wp.array(dtype=wp.float32),
    grad_distance_out: wp.array(dtype=wp.float32),
    grad_out: wp.array(dtype=wp.vec3),
    lower_out: wp.array(dtype=wp.float32),
    upper_out: wp.array(dtype=wp.float32),
):
    """``object_distance``, ``object_distance_grad`` and ``object_distance_bounds`` of each point.

    object_index_in: (N,) int32 in [0, O); points_in: (N,) vec3, object frame, metres;
    distance_out (``object_distance``) and grad_distance_out (``object_distance_grad``'s): (N,)
    float32, metres, negative inside; grad_out: (N,) vec3 unit; lower_out, upper_out: (N,)
    float32, metres.
    """
    n = wp.tid()
    p = points_in[n]
    d, g = object_distance_grad(sdf, object_index_in[n], p)
    lower, upper = object_distance_bounds(sdf, object_index_in[n], p)
    distance_out[n] = object_distance(sdf, object_index_in[n], p)
    grad_distance_out[n] = d
    grad_out[n] = g
    lower_out[n] = lower
    upper_out[n] = upper


def bake_grid(mesh: wp.Mesh, nodes: wp.array, max_dist: float, winding: bool = False, normals: bool = False) -> tuple[wp.array, wp.array]:
    """Launch ``_bake_grid_kernel`` on the mesh's device over nodes (N,) vec3; returns the values
    (N,) float32 and the normals, (N,) vec3 with ``normals``, else (0,)."""
    values = wp.empty(nodes.shape[0], dtype=wp.float32, device=mesh.device)
    normal = wp.zeros(nodes.shape[0] if normals else 0, dtype=wp.vec3, device=mesh.device)
    wp.launch(
        _bake_grid_kernel,
        dim=nodes.shape[0],
        inputs=[mesh.id, float(max_dist), int(winding), nodes],
        outputs=[values, normal],
        device=mesh.device,
    )
    return values, normal


def query(sdf: ObjectSDFData, object_index: wp.array, points: wp.array) -> tuple[wp.array, ...]:
    """Launch ``_query_kernel`` on the points' device; returns distance (N,) float32, the
    gradient query's distance (N,) float32 and grad (N,) vec3, lower (N,) and upper (N,) float32.

    The outputs have ``requires_grad`` when ``points`` has: under a ``wp.Tape`` (with
    ``warp_touch.kernels.enable_gradients()`` called first) the distances' gradient with respect
    to the points is the outward unit normal direction near the surface (the exact query's) and
    the interpolation's slope elsewhere."""
    n, device = points.shape[0], points.device
    out = [wp.empty(n, dtype=dtype, device=device, requires_grad=points.requires_grad) for dtype in (wp.float32, wp.float32, wp.vec3, wp.float32, wp.float32)]
    wp.launch(_query_kernel, dim=n, inputs=[sdf, object_index, points], outputs=out, device=device)
    return tuple(out)


def query_distance(sdf: ObjectSDFData, object_index: wp.array, points: wp.array) -> wp.array:
    """``object_distance`` of each point (``query``): distance (N,) float32."""
    return query(sdf, object_index, points)[0]


def query_distance_grad(sdf: ObjectSDFData, object_index: wp.array, points: wp.array) -> tuple[wp.array, wp.array]:
    """``object_distance_grad`` of each point (``query``): distance (N,) float32 and grad (N,) vec3."""
    return query(sdf, object_index, points)[1:3]


def query_distance_bounds(sdf: ObjectSDFData, object_index: wp.array, points: wp.array) -> tuple[wp.array, wp.array]:
    """``object_distance_bounds`` of each point (``query``): lower (N,) and upper (N,) float32."""
    return query(sdf, object_index, points)[3:]
