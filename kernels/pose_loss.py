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

``placement_gap`` measures how far apart two placements of the model are (``distinct_placements``
in the estimator: symmetric copies of one placement count once).

Each model is an object of a ``kernels.sdf.ObjectSDFData`` baked with node normals
(``warp_touch.sdf.ObjectSDF.build(..., normals=True)``): its distance comes from the grid
(``sdf.object_grid_distance_grad``: trilinear, plus the distance to the grid box outside it;
normals from the nearest node), or, with ``exact`` set, from ``sdf.mesh_signed_distance`` within
``max_dist`` (the grid is the fallback beyond it); the free-space term always uses the grid.
``cloud_pose_system`` refines hypotheses of many clouds, each with its own model, in one launch
(a ``CloudLayout`` says where each cloud's contacts, free balls and rays lie in flat arrays);
``pose_system`` is the one-cloud case against object 0.

The residuals are functions (``_contact_residuals``, ``_free_residual``, ``_ray_residual``,
``_robust``). After ``warp_touch.kernels.enable_gradients()`` a ``wp.Tape`` differentiates
``pose_system``'s loss with respect to the poses, the contact points, the measured normals, the
free balls and the depth rays (``robust_loss`` launches it for that, loss only);
``kernels.pose_tape.apply_twist`` gives the gradient with respect to a twist.
"""

import numpy as np
import warp as wp

from warp_touch.kernels.sdf import (ObjectSDFData, mesh_signed_distance, object_grid_distance_grad, object_matching_normal,
                                    object_node_normal)

wp.set_module_options({"enable_backward": False})

TERM_POINT = 0
TERM_NORMAL = 1
TERM_FREE = 2
TERM_DEPTH = 3
NUM_TERMS = 4

MISS_RESIDUAL = 3.0


@wp.func
def _robust(weight: float, r2: float):
    """Weighted Cauchy loss ``weight * 0.5 * log(1 + r2)`` of a squared standardised residual."""
    return weight * 0.5 * wp.log(1.0 + r2)


@wp.func
def _contact_residuals(
    sdf: ObjectSDFData, obj: int, exact: int, max_dist: float, inv: wp.transform, rot: wp.quat, p: wp.vec3, n: wp.vec3,
    contact_offset: float, sigma: wp.vec4,
):
    """Residuals of contact p (world, metres) with measured normal n (world, unit) against model
    ``obj`` at the pose whose inverse is ``inv`` and rotation ``rot``.

    Returns (r, gw, e, mw): the point residual (signed distance - contact_offset) / sigma[0], the
    distance's gradient in the world frame (vec3, 1 per metre), the normal residual
    (mw - n) / sigma[1] (vec3) and the matched model normal mw (world). The distance is the grid's
    or, with ``exact`` 1, the mesh's within ``max_dist``; its gradient with respect to p is the
    tape's through either (the closest point's motion is tangent to the surface, so the direction
    to it is the gradient even though the query's own adjoint ignores the sign).
    """
    x = wp.transform_point(inv, p)
    d, g = object_grid_distance_grad(sdf, obj, x)
    m = object_node_normal(sdf, obj, x)
    if exact == 1:
        mesh = sdf.mesh_id[obj]
        found, de, ge, face = mesh_signed_distance(mesh, x, max_dist)
        if found == 1:
            d = de
            g = ge
            m = wp.mesh_eval_face_normal(mesh, face)
    m = object_matching_normal(sdf, obj, x, m, wp.quat_rotate_inv(rot, n))
    mw = wp.quat_rotate(rot, m)
    return (d - contact_offset) / sigma[0], wp.quat_rotate(rot, g), (mw - n) / sigma[1], mw


@wp.func
def _free_residual(sdf: ObjectSDFData, obj: int, inv: wp.transform, rot: wp.quat, ball: wp.vec4, sigma_free: float):
    """(r, gw): the overlap (radius - grid signed distance of the ball's centre to model ``obj``) /
    sigma_free of a free-space ball (x, y, z, radius; world, metres), positive when model surface
    lies inside it, and the distance's gradient in the world frame."""
    d, g = object_grid_distance_grad(sdf, obj, wp.transform_point(inv, wp.vec3(ball[0], ball[1], ball[2])))
    return (ball[3] - d) / sigma_free, wp.quat_rotate(rot, g)


@wp.func
def _ray_residual(mesh: wp.uint64, inv: wp.transform, rot: wp.quat, o: wp.vec3, target: wp.vec3, sigma_depth: float):
    """Render and compare along the ray from camera centre o to the observed surface point target
    (world, metres).

    Returns (hit, r, mw, dw, s): hit 1 when the model's ray cast hits at a usable angle
    (|mw . dw| > 1e-3), else 0 with r = ``MISS_RESIDUAL``; r = (s - |target - o|) / sigma_depth;
    the hit face's world normal mw; the unit ray direction dw; the model's depth s along the ray
    (metres). The tape differentiates s through ``wp.mesh_query_ray``'s ray/triangle intersection.
    """
    s_obs = wp.length(target - o)
    dw = (target - o) / s_obs
    hit = wp.mesh_query_ray(mesh, wp.transform_point(inv, o), wp.transform_vector(inv, dw), 4.0 * s_obs)
    if hit.result:
        mw = wp.quat_rotate(rot, hit.normal)
        if wp.abs(wp.dot(mw, dw)) > 1.0e-3:
            return 1, (hit.t - s_obs) / sigma_depth, mw, dw, hit.t
    return 0, MISS_RESIDUAL, wp.vec3(0.0), dw, 0.0


@wp.struct
class CloudLayout:
    """Where each of C contact clouds lies in the flat arrays of ``cloud_pose_system``, and its settings.

    object_index: (C,) int32, the cloud's model in the ``ObjectSDFData``; pivot: (C,) vec3, the
    world point its twists rotate about, metres; contact_offset: (C,) float32, its point
    residual's zero, metres (the contacts lie this far outside the surface); weight: (C,) vec4,
    its four terms' weights (each already divided by the cloud's residual count);
    point_start, free_start, ray_start: (C + 1,) int32, cloud c's contacts are
    ``points[point_start[c]:point_start[c + 1]]`` (likewise its free balls and depth rays).
    """

    object_index: wp.array(dtype=wp.int32)
    pivot: wp.array(dtype=wp.vec3)
    contact_offset: wp.array(dtype=wp.float32)
    weight: wp.array(dtype=wp.vec4)
    point_start: wp.array(dtype=wp.int32)
    free_start: wp.array(dtype=wp.int32)
    ray_start: wp.array(dtype=wp.int32)


def cloud_layout(object_index, pivot, contact_offset, weight, n_points, n_free, n_rays, device=None) -> CloudLayout:
    """A ``CloudLayout`` from NumPy: (C,) object indices, (C, 3) pivots [m], (C,) offsets [m],
    (C, 4) weights and the (C,) counts of each cloud's contacts, free balls and depth rays."""
    starts = lambda n: wp.array(np.concatenate([[0], np.cumsum(n)]).astype(np.int32), dtype=wp.int32, device=device)
    layout = CloudLayout()
    layout.object_index = wp.array(np.asarray(object_index, dtype=np.int32), dtype=wp.int32, device=device)
    layout.pivot = wp.array(np.asarray(pivot, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)
    layout.contact_offset = wp.array(np.asarray(contact_offset, dtype=np.float32), dtype=wp.float32, device=device)
    layout.weight = wp.array(np.asarray(weight, dtype=np.float32).reshape(-1, 4), dtype=wp.vec4, device=device)
    layout.point_start, layout.free_start, layout.ray_start = starts(n_points), starts(n_free), starts(n_rays)
    return layout


@wp.kernel
def _pose_system_kernel(
    # model
    sdf: ObjectSDFData,
    exact: int,
    max_dist: float,
    layout: CloudLayout,
    # data in
    poses_in: wp.array(dtype=wp.transform),
    cloud_in: wp.array(dtype=wp.int32),
    points_in: wp.array(dtype=wp.vec3),
    normals_in: wp.array(dtype=wp.vec3),
    free_in: wp.array(dtype=wp.vec4),
    ray_origin_in: wp.array(dtype=wp.vec3),
    ray_target_in: wp.array(dtype=wp.vec3),
    sigma: wp.vec4,
    # data out
    loss_out: wp.array2d(dtype=float),
    grad_out: wp.array2d(dtype=wp.spatial_vector),
    jtj_out: wp.array(dtype=wp.spatial_matrix),
):
    """Robust loss per term, its gradient w.r.t. the twist xi, and the Gauss-Newton matrix.

    One thread per hypothesis h (launch dim = H); each loops over the residuals of its cloud.

    Args:
        sdf: the models (grids with node normals; a model's mesh, object frame, metres, is used
            when ``exact`` is 1 and for the depth rays).
        exact: 1 to take distances and normals from the mesh (within ``max_dist``), 0 for the grid.
        max_dist: search radius of the exact query, metres.
        layout: the clouds' model, pivot, offset, weights and spans in the flat arrays below.
        poses_in: (H,) object-to-world transforms, quaternion xyzw.
        cloud_in: (H,) int32, the cloud hypothesis h explains.
        points_in: (N,) contact points of all clouds, world, metres.
        normals_in: (N,) measured outward unit normals, world.
        free_in: (M,) free-space balls (x, y, z, radius), world, metres.
        ray_origin_in: (Q,) depth ray origins (camera centres), world, metres.
        ray_target_in: (Q,) observed surface points seen along each ray, world, metres.
        sigma: scales of the (point, normal, free, depth) residuals (metres, unitless, metres, metres).
        loss_out: (H, 4) float32 weighted robust loss per term.
        grad_out: (H, 4) spatial_vector gradient of each term's loss w.r.t. xi (linear first).
        jtj_out: (H,) spatial_matrix Gauss-Newton matrix sum_i w_i J_i^T J_i of the weighted total.
    """
    h = wp.tid()
    c = cloud_in[h]
    obj = layout.object_index[c]
    pivot = layout.pivot[c]
    weight = layout.weight[c]
    contact_offset = layout.contact_offset[c]
    mesh = sdf.mesh_id[obj]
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
    for i in range(layout.point_start[c], layout.point_start[c + 1]):
        p = points_in[i]
        r, gw, e, mw = _contact_residuals(sdf, obj, exact, max_dist, inv, rot, p, normals_in[i], contact_offset, sigma)
        jac = wp.spatial_vector(-gw, wp.cross(gw, p - pivot))
        w = 1.0 / (1.0 + r * r)
        lp += _robust(weight[0], r * r)
        gp += jac * (weight[0] * w * r / sigma[0])
        jtj += wp.outer(jac, jac) * (weight[0] * w / (sigma[0] * sigma[0]))

        # d(mw)/d(xi) = [0, -[mw]x]: gradient (0, mw x e), Gauss-Newton block [mw]x [mw]x^T = I - mw mw^T
        r2 = wp.dot(e, e)
        wn = weight[1] / (1.0 + r2)
        ln += _robust(weight[1], r2)
        gn += wp.spatial_vector(wp.vec3(0.0), wp.cross(mw, e)) * (wn / sigma[1])
        jtj_normal += (wp.identity(n=3, dtype=float) * wp.dot(mw, mw) - wp.outer(mw, mw)) * (wn / (sigma[1] * sigma[1]))

    for a in range(3):
        for b in range(3):
            jtj[3 + a, 3 + b] = jtj[3 + a, 3 + b] + jtj_normal[a, b]

    # free-space balls: penalise model surface closer than the radius
    lf = float(0.0)
    gf = wp.spatial_vector()
    for i in range(layout.free_start[c], layout.free_start[c + 1]):
        ball = free_in[i]
        r, gw = _free_residual(sdf, obj, inv, rot, ball, sigma[2])
        if r > 0.0:
            jac = wp.spatial_vector(gw, -wp.cross(gw, wp.vec3(ball[0], ball[1], ball[2]) - pivot)) / sigma[2]
            w = weight[2] / (1.0 + r * r)
            lf += _robust(weight[2], r * r)
            gf += jac * (w * r)
            jtj += wp.outer(jac, jac) * w

    # render and compare: model depth along observed rays
    ld = float(0.0)
    gd = wp.spatial_vector()
    for i in range(layout.ray_start[c], layout.ray_start[c + 1]):
        o = ray_origin_in[i]
        hit, r, mw, dw, s = _ray_residual(mesh, inv, rot, o, ray_target_in[i], sigma[3])
        ld += _robust(weight[3], r * r)
        if hit == 1:
            den = wp.dot(mw, dw)
            jac = wp.spatial_vector(mw / den, (wp.cross(mw, pivot - o) - wp.cross(mw, dw) * s) / den) / sigma[3]
            w = weight[3] / (1.0 + r * r)
            gd += jac * (w * r)
            jtj += wp.outer(jac, jac) * w

    loss_out[h, 0] = lp
    loss_out[h, 1] = ln
    loss_out[h, 2] = lf
    loss_out[h, 3] = ld
    grad_out[h, 0] = gp
    grad_out[h, 1] = gn
    grad_out[h, 2] = gf
    grad_out[h, 3] = gd
    jtj_out[h] = jtj


def cloud_pose_system(
    sdf: ObjectSDFData,
    exact: bool,
    max_dist: float,
    layout: CloudLayout,
    poses: wp.array,
    cloud: wp.array,
    points: wp.array,
    normals: wp.array,
    free: wp.array,
    ray_origin: wp.array,
    ray_target: wp.array,
    sigma,
    loss: wp.array,
    grad: wp.array,
    jtj: wp.array,
    device=None,
):
    """Launch ``_pose_system_kernel`` over the H hypotheses of ``poses``, hypothesis h explaining
    cloud ``cloud[h]`` of ``layout`` (arguments as there): many clouds, each with its own model,
    in one launch."""
    wp.launch(
        _pose_system_kernel,
        dim=poses.shape[0],
        inputs=[sdf, int(exact), float(max_dist), layout, poses, cloud, points, normals, free, ray_origin, ray_target, wp.vec4(*sigma)],
        outputs=[loss, grad, jtj],
        device=device,
    )


def pose_system(
    sdf: ObjectSDFData,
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
    """``cloud_pose_system`` for one cloud against object 0 of ``sdf``: every hypothesis of
    ``poses`` explains all of ``points``, ``free`` and the rays; ``pivot`` (3,) metres,
    ``contact_offset`` metres, ``weight`` the four terms' weights."""
    layout = cloud_layout([0], [pivot], [contact_offset], [weight], [points.shape[0]], [free.shape[0]], [ray_origin.shape[0]], device)
    cloud = wp.zeros(poses.shape[0], dtype=wp.int32, device=device)
    cloud_pose_system(sdf, exact, max_dist, layout, poses, cloud, points, normals, free, ray_origin, ray_target, sigma,
                      loss, grad, jtj, device)


def robust_loss(
    sdf: ObjectSDFData,
    exact: bool,
    max_dist: float,
    poses: wp.array,
    points: wp.array,
    normals: wp.array,
    contact_offset: float,
    free: wp.array,
    ray_origin: wp.array,
    ray_target: wp.array,
    sigma,
    weight,
    device=None,
) -> wp.array:
    """``pose_system``'s weighted robust loss per term alone, (H, 4) float32 with
    ``requires_grad`` (arguments as there; its gradient and Gauss-Newton outputs are made here
    and dropped), for taping: under a ``wp.Tape`` (with ``warp_touch.kernels.enable_gradients()``
    called first) the backward pass accumulates the gradients into the ``.grad`` of ``poses``,
    ``points``, ``normals``, ``free``, ``ray_origin`` and ``ray_target``, those created with
    ``requires_grad=True``."""
    h = poses.shape[0]
    loss = wp.zeros((h, NUM_TERMS), dtype=float, device=device, requires_grad=True)
    grad = wp.zeros((h, NUM_TERMS), dtype=wp.spatial_vector, device=device, requires_grad=True)
    jtj = wp.zeros(h, dtype=wp.spatial_matrix, device=device, requires_grad=True)
    pose_system(sdf, exact, max_dist, poses, (0.0, 0.0, 0.0), points, normals, contact_offset, free, ray_origin, ray_target,
                sigma, weight, loss, grad, jtj, device=device)
    return loss


@wp.kernel
def _placement_gap_kernel(
    # model
    sdf: ObjectSDFData,
    samples_in: wp.array(dtype=wp.vec3),
    # data in
    poses_in: wp.array(dtype=wp.transform),
    others_in: wp.array(dtype=wp.transform),
    # data out
    gap_out: wp.array(dtype=float),
):
    """How far apart pairs of placements of the model are: the mean |signed distance| (grid
    only, ``sdf.object_grid_distance_grad``) of the model's surface samples placed at
    ``poses_in[k]`` to the model placed at ``others_in[k]``.

    One thread per pair (launch dim = K). sdf: the model as object 0; samples_in: (S,) surface
    samples, object frame, metres; poses_in, others_in: (K,) object-to-world transforms,
    quaternion xyzw; gap_out: (K,) float32, metres.
    """
    k = wp.tid()
    relative = wp.transform_multiply(wp.transform_inverse(others_in[k]), poses_in[k])
    total = float(0.0)
    for s in range(samples_in.shape[0]):
        d, _g = object_grid_distance_grad(sdf, 0, wp.transform_point(relative, samples_in[s]))
        total += wp.abs(d)
    gap_out[k] = total / float(samples_in.shape[0])


def placement_gap(sdf: ObjectSDFData, samples: wp.array, poses: wp.array, others: wp.array, device=None) -> wp.array:
    """Launch ``_placement_gap_kernel`` over the K pairs (``poses``, ``others``); returns gap (K,) float32, metres."""
    gap = wp.empty(poses.shape[0], dtype=float, device=device)
    wp.launch(_placement_gap_kernel, dim=poses.shape[0], inputs=[sdf, samples, poses, others], outputs=[gap], device=device)
    return gap
