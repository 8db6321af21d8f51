"""Robust pose-fitting residuals of a contact cloud against a model mesh, with Gauss-Newton systems.

Import as ``from warp_touch.kernels import pose_loss``.

Conventions shared by every array here:

- A pose is a ``wp.transform`` (p, q) mapping object coordinates to world coordinates; the
  quaternion is Warp's (x, y, z, w). Lengths are metres, angles radians.
- A pose perturbation is a twist ``xi = (v, w)`` stored as a ``wp.spatial_vector`` with the
  LINEAR part first: (v_x, v_y, v_z, w_x, w_y, w_z). It acts on the left about a fixed world
  ``pivot`` c: ``T(xi) = Trans(c) * [Rot(w), v] * Trans(-c) * T``, so a world point y of the object
  moves to ``c + Rot(w) (y - c) + v``. Gradients and Jacobians are taken at xi = 0.
- Every residual r is standardised by its term's scale sigma and passed through the Cauchy loss
  rho(r) = 0.5 log(1 + r^2) (weight 1 / (1 + r^2) in iteratively reweighted least squares).

Terms (index into the ``(H, NUM_TERMS)`` outputs):

- ``TERM_POINT``: signed distance of each contact point to the model surface, minus the
  distance ``contact_offset`` at which the contacts were sensed in front of it.
- ``TERM_NORMAL``: difference of the model's outward normal at the contact and the measured one;
  the model's normal is the one, of the closest face's and those of the 8 grid nodes around the
  contact, that best matches the measured normal (at an edge either face's normal is right).
- ``TERM_FREE``: ``max(0, radius - signed distance)`` of free-space balls (space the hand swept
  through without touching), so model surface inside them is penalised.
- ``TERM_DEPTH``: render and compare: along each observed depth ray (camera centre to an observed
  front-most surface sample) the model's ray-cast depth minus the observed depth. A ray that
  misses the model costs the constant rho(``MISS_RESIDUAL``).

The model's distance comes from a baked signed-distance grid (trilinear; normals from the
nearest grid node), or, with ``exact`` set, from ``wp.mesh_query_point_sign_normal`` within
``max_dist`` (the grid is the fallback beyond it); the free-space term always uses the grid.
The grid's values are defined at the nodes
``lower + (i, j, k) * cell``; outside the grid the distance grows by the distance to the grid box.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

TERM_POINT = 0
TERM_NORMAL = 1
TERM_FREE = 2
TERM_DEPTH = 3
NUM_TERMS = 4

MISS_RESIDUAL = 3.0


@wp.kernel
def _bake_sdf_kernel(
    # model
    mesh: wp.uint64,
    lower: wp.vec3,
    cell: float,
    max_dist: float,
    # data out
    sdf_out: wp.array3d(dtype=float),
    normal_out: wp.array3d(dtype=wp.vec3),
):
    """Signed distance and outward normal of the closest surface point at every grid node.

    Launch with dim = sdf_out.shape.

    Args:
        mesh: id of a watertight ``wp.Mesh`` in object coordinates (metres).
        lower: position of node (0, 0, 0), metres.
        cell: node spacing, metres.
        max_dist: search radius, metres; nodes farther from the surface get +max_dist (outside).
        sdf_out: (nx, ny, nz) float32 signed distance, metres, negative inside.
        normal_out: (nx, ny, nz) vec3 unit outward normal of the closest face (zero if none found).
    """
    i, j, k = wp.tid()
    x = lower + wp.vec3(float(i), float(j), float(k)) * cell
    q = wp.mesh_query_point_sign_normal(mesh, x, max_dist)
    if q.result:
        closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        sdf_out[i, j, k] = q.sign * wp.length(x - closest)
        normal_out[i, j, k] = wp.mesh_eval_face_normal(mesh, q.face)
    else:
        sdf_out[i, j, k] = max_dist
        normal_out[i, j, k] = wp.vec3(0.0)


def bake_sdf(mesh: wp.Mesh, lower, cell: float, shape, max_dist: float, device=None):
    """Bake the signed-distance and normal grids of ``mesh`` (see ``_bake_sdf_kernel``).

    Returns (sdf (nx, ny, nz) float32 array3d, normal (nx, ny, nz) vec3 array3d) on ``device``.
    """
    sdf = wp.zeros(shape, dtype=float, device=device)
    normal = wp.zeros(shape, dtype=wp.vec3, device=device)
    wp.launch(
        _bake_sdf_kernel,
        dim=shape,
        inputs=[mesh.id, wp.vec3(*lower), float(cell), float(max_dist)],
        outputs=[sdf, normal],
        device=device,
    )
    return sdf, normal


@wp.func
def _grid_distance(sdf: wp.array3d(dtype=float), lower: wp.vec3, cell: float, x: wp.vec3):
    """Trilinear signed distance at x (object frame) and its exact gradient; returns (d, grad)."""
    nx = sdf.shape[0]
    ny = sdf.shape[1]
    nz = sdf.shape[2]
    u = (x - lower) / cell
    uc = wp.vec3(
        wp.clamp(u[0], 0.0, float(nx - 1) - 1.0e-4),
        wp.clamp(u[1], 0.0, float(ny - 1) - 1.0e-4),
        wp.clamp(u[2], 0.0, float(nz - 1) - 1.0e-4),
    )
    i = int(wp.floor(uc[0]))
    j = int(wp.floor(uc[1]))
    k = int(wp.floor(uc[2]))
    fx = uc[0] - float(i)
    fy = uc[1] - float(j)
    fz = uc[2] - float(k)
    c000 = sdf[i, j, k]
    c100 = sdf[i + 1, j, k]
    c010 = sdf[i, j + 1, k]
    c110 = sdf[i + 1, j + 1, k]
    c001 = sdf[i, j, k + 1]
    c101 = sdf[i + 1, j, k + 1]
    c011 = sdf[i, j + 1, k + 1]
    c111 = sdf[i + 1, j + 1, k + 1]
    c00 = c000 + fx * (c100 - c000)
    c10 = c010 + fx * (c110 - c010)
    c01 = c001 + fx * (c101 - c001)
    c11 = c011 + fx * (c111 - c011)
    c0 = c00 + fy * (c10 - c00)
    c1 = c01 + fy * (c11 - c01)
    d = c0 + fz * (c1 - c0)
    dx0 = (c100 - c000) + fy * ((c110 - c010) - (c100 - c000))
    dx1 = (c101 - c001) + fy * ((c111 - c011) - (c101 - c001))
    gx = (dx0 + fz * (dx1 - dx0)) / cell
    gy = ((c10 - c00) + fz * ((c11 - c01) - (c10 - c00))) / cell
    gz = (c1 - c0) / cell
    grad = wp.vec3(gx, gy, gz)
    out = (u - uc) * cell
    extra = wp.length(out)
    if extra > 0.0:
        # outside the box: d = d(xc) + |x - xc|; clamped axes take the outward direction.
        d = d + extra
        for a in range(3):
            if out[a] != 0.0:
                grad[a] = out[a] / extra
    return d, grad


@wp.func
def _matching_normal(normal: wp.array3d(dtype=wp.vec3), lower: wp.vec3, cell: float, x: wp.vec3, m: wp.vec3, n: wp.vec3):
    """The model normal at x that best matches the measured normal n (object frame): the candidate
    m or the normal stored at one of the 8 grid nodes around x, whichever has the largest n . m.

    At an edge or a crease the closest face of a noisy contact is either face; the measured normal
    belongs to one of them, so the model is compared with the face that matches it."""
    u = (x - lower) / cell
    i0 = wp.clamp(int(wp.floor(u[0])), 0, normal.shape[0] - 2)
    j0 = wp.clamp(int(wp.floor(u[1])), 0, normal.shape[1] - 2)
    k0 = wp.clamp(int(wp.floor(u[2])), 0, normal.shape[2] - 2)
    best = m
    best_dot = wp.dot(m, n)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                cand = normal[i0 + a, j0 + b, k0 + c]
                if wp.dot(cand, n) > best_dot:
                    best = cand
                    best_dot = wp.dot(cand, n)
    return best


@wp.func
def _grid_normal(normal: wp.array3d(dtype=wp.vec3), lower: wp.vec3, cell: float, x: wp.vec3):
    """Outward normal stored at the grid node nearest to x (object frame)."""
    u = (x - lower) / cell
    i = wp.clamp(int(wp.round(u[0])), 0, normal.shape[0] - 1)
    j = wp.clamp(int(wp.round(u[1])), 0, normal.shape[1] - 1)
    k = wp.clamp(int(wp.round(u[2])), 0, normal.shape[2] - 1)
    return normal[i, j, k]


@wp.kernel
def _pose_system_kernel(
    # model
    mesh: wp.uint64,
    sdf: wp.array3d(dtype=float),
    sdf_normal: wp.array3d(dtype=wp.vec3),
    grid_lower: wp.vec3,
    grid_cell: float,
    exact: int,
    max_dist: float,
    # data in
    poses_in: wp.array(dtype=wp.transform),
    pivot: wp.vec3,
    points_in: wp.array(dtype=wp.vec3),
    normals_in: wp.array(dtype=wp.vec3),
    contact_offset: float,
    free_in: wp.array(dtype=wp.vec4),
    ray_origin_in: wp.array(dtype=wp.vec3),
    ray_target_in: wp.array(dtype=wp.vec3),
    sigma: wp.vec4,
    weight: wp.vec4,
    # data out
    loss_out: wp.array2d(dtype=float),
    grad_out: wp.array2d(dtype=wp.spatial_vector),
    jtj_out: wp.array(dtype=wp.spatial_matrix),
):
    """Robust loss per term, its gradient w.r.t. the twist xi, and the Gauss-Newton matrix.

    One thread per hypothesis h (launch dim = H); each loops over all residuals.

    Args:
        mesh: id of the model ``wp.Mesh`` (object frame, metres), used when ``exact`` is 1 and
            for the depth rays.
        sdf: (nx, ny, nz) float32 signed distance grid of the model, metres.
        sdf_normal: (nx, ny, nz) vec3 outward unit normals of the grid nodes.
        grid_lower: object-frame position of grid node (0, 0, 0), metres.
        grid_cell: node spacing, metres.
        exact: 1 to take distances and normals from the mesh (within ``max_dist``), 0 for the grid.
        max_dist: search radius of the exact query, metres.
        poses_in: (H,) object-to-world transforms, quaternion xyzw.
        pivot: world point the twist's rotation acts about, metres.
        points_in: (N,) contact points, world, metres.
        normals_in: (N,) measured outward unit normals, world.
        contact_offset: the point residual's zero, metres: the contacts lie this far outside the
            surface.
        free_in: (M,) free-space balls (x, y, z, radius), world, metres.
        ray_origin_in: (Q,) depth ray origins (camera centres), world, metres.
        ray_target_in: (Q,) observed surface points seen along each ray, world, metres.
        sigma: scales of the (point, normal, free, depth) residuals (metres, unitless, metres, metres).
        weight: weights of the four terms (each already divided by its residual count).
        loss_out: (H, 4) float32 weighted robust loss per term.
        grad_out: (H, 4) spatial_vector gradient of each term's loss w.r.t. xi (linear first).
        jtj_out: (H,) spatial_matrix Gauss-Newton matrix sum_i w_i J_i^T J_i of the weighted total.
    """
    h = wp.tid()
    pose = poses_in[h]
    inv = wp.transform_inverse(pose)
    rot = wp.transform_get_rotation(pose)
    jtj = wp.spatial_matrix()
    jtj_normal = wp.mat33()

    # contact points and their normals
    lp = float(0.0)
    ln = float(0.0)
    gp = wp.spatial_vector()
    gn = wp.spatial_vector()
    for i in range(points_in.shape[0]):
        p = points_in[i]
        x = wp.transform_point(inv, p)
        d, g = _grid_distance(sdf, grid_lower, grid_cell, x)
        m = _grid_normal(sdf_normal, grid_lower, grid_cell, x)
        if exact == 1:
            q = wp.mesh_query_point_sign_normal(mesh, x, max_dist)
            if q.result:
                closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
                diff = x - closest
                dist = wp.length(diff)
                m = wp.mesh_eval_face_normal(mesh, q.face)
                d = q.sign * dist
                if dist > 1.0e-9:
                    g = diff * (q.sign / dist)
                else:
                    g = m
        m = _matching_normal(sdf_normal, grid_lower, grid_cell, x, m, wp.quat_rotate_inv(rot, normals_in[i]))
        gw = wp.quat_rotate(rot, g)
        jac = wp.spatial_vector(-gw, wp.cross(gw, p - pivot))
        r = (d - contact_offset) / sigma[0]
        w = 1.0 / (1.0 + r * r)
        lp += weight[0] * 0.5 * wp.log(1.0 + r * r)
        gp += jac * (weight[0] * w * r / sigma[0])
        jtj += wp.outer(jac, jac) * (weight[0] * w / (sigma[0] * sigma[0]))

        # d(mw)/d(xi) = [0, -[mw]x]: gradient (0, mw x e), Gauss-Newton block [mw]x [mw]x^T = I - mw mw^T
        mw = wp.quat_rotate(rot, m)
        e = (mw - normals_in[i]) / sigma[1]
        r2 = wp.dot(e, e)
        wn = weight[1] / (1.0 + r2)
        ln += weight[1] * 0.5 * wp.log(1.0 + r2)
        gn += wp.spatial_vector(wp.vec3(0.0), wp.cross(mw, e)) * (wn / sigma[1])
        jtj_normal += (wp.identity(n=3, dtype=float) * wp.dot(mw, mw) - wp.outer(mw, mw)) * (wn / (sigma[1] * sigma[1]))

    for a in range(3):
        for b in range(3):
            jtj[3 + a, 3 + b] = jtj[3 + a, 3 + b] + jtj_normal[a, b]

    # free-space balls: penalise model surface closer than the radius
    lf = float(0.0)
    gf = wp.spatial_vector()
    for i in range(free_in.shape[0]):
        ball = free_in[i]
        c = wp.vec3(ball[0], ball[1], ball[2])
        x = wp.transform_point(inv, c)
        d, g = _grid_distance(sdf, grid_lower, grid_cell, x)
        if d < ball[3]:
            gw = wp.quat_rotate(rot, g)
            jac = wp.spatial_vector(gw, -wp.cross(gw, c - pivot)) / sigma[2]
            r = (ball[3] - d) / sigma[2]
            w = weight[2] / (1.0 + r * r)
            lf += weight[2] * 0.5 * wp.log(1.0 + r * r)
            gf += jac * (w * r)
            jtj += wp.outer(jac, jac) * w

    # render and compare: model depth along observed rays
    ld = float(0.0)
    gd = wp.spatial_vector()
    for i in range(ray_origin_in.shape[0]):
        o = ray_origin_in[i]
        target = ray_target_in[i]
        s_obs = wp.length(target - o)
        dw = (target - o) / s_obs
        ol = wp.transform_point(inv, o)
        dl = wp.transform_vector(inv, dw)
        hit = wp.mesh_query_ray(mesh, ol, dl, 4.0 * s_obs)
        if hit.result:
            mw = wp.quat_rotate(rot, hit.normal)
            den = wp.dot(mw, dw)
            if wp.abs(den) > 1.0e-3:
                s = hit.t
                jac = wp.spatial_vector(mw / den, (wp.cross(mw, pivot - o) - wp.cross(mw, dw) * s) / den) / sigma[3]
                r = (s - s_obs) / sigma[3]
                w = weight[3] / (1.0 + r * r)
                ld += weight[3] * 0.5 * wp.log(1.0 + r * r)
                gd += jac * (w * r)
                jtj += wp.outer(jac, jac) * w
            else:
                ld += weight[3] * 0.5 * wp.log(1.0 + MISS_RESIDUAL * MISS_RESIDUAL)
        else:
            ld += weight[3] * 0.5 * wp.log(1.0 + MISS_RESIDUAL * MISS_RESIDUAL)

    loss_out[h, 0] = lp
    loss_out[h, 1] = ln
    loss_out[h, 2] = lf
    loss_out[h, 3] = ld
    grad_out[h, 0] = gp
    grad_out[h, 1] = gn
    grad_out[h, 2] = gf
    grad_out[h, 3] = gd
    jtj_out[h] = jtj


def pose_system(
    mesh: wp.Mesh,
    sdf: wp.array,
    sdf_normal: wp.array,
    grid_lower,
    grid_cell: float,
    exact: bool,
    max_dist: float,
    poses: wp.array,
    pivot,
    points: wp.array,
    normals: wp.array,
    contact_offset: float,
    free: wp.array,
    ray_origin: wp.array,
    ray_target: wp.array,
    sigma,
    weight,
    loss: wp.array,
    grad: wp.array,
    jtj: wp.array,
    device=None,
):
    """Launch ``_pose_system_kernel`` over the H hypotheses of ``poses`` (arguments as there)."""
    wp.launch(
        _pose_system_kernel,
        dim=poses.shape[0],
        inputs=[
            mesh.id,
            sdf,
            sdf_normal,
            wp.vec3(*grid_lower),
            float(grid_cell),
            int(exact),
            float(max_dist),
            poses,
            wp.vec3(*pivot),
            points,
            normals,
            float(contact_offset),
            free,
            ray_origin,
            ray_target,
            wp.vec4(*sigma),
            wp.vec4(*weight),
        ],
        outputs=[loss, grad, jtj],
        device=device,
    )
