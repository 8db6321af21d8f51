"""The pose loss of ``kernels.pose_loss`` in the form ``wp.Tape`` differentiates, and a twist update.

Import as ``from warp_touch.kernels import pose_tape``; conventions (poses, twists, terms, the
model) as in ``kernels.pose_loss``, whose residual functions both kernels here call.

- ``robust_loss``: the weighted robust loss per term (H, 4), the values of ``pose_system``'s
  ``loss``, one thread per (hypothesis, residual) summed by atomic adds and nothing else. Taped
  (after ``warp_touch.kernels.enable_gradients()``), it gives the gradients with respect to the
  poses, the contact points, the measured normals, the free balls and the depth rays.
- ``apply_twist``: poses moved by twists xi = (v, w) about a pivot, differentiably, so that a
  tape through it gives the gradient with respect to xi (at xi = 0, ``pose_system``'s ``grad``).

Nothing in the estimator imports this module: its kernels compile only for a user who asks.
"""

import warp as wp

from warp_touch.kernels.pose_loss import (NUM_TERMS, TERM_DEPTH, TERM_FREE, TERM_NORMAL, TERM_POINT, _contact_residuals,
                                          _free_residual, _ray_residual, _robust)
from warp_touch.kernels.sdf import ObjectSDFData

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _robust_loss_kernel(
    # model
    sdf: ObjectSDFData,
    exact: int,
    max_dist: float,
    # data in
    poses_in: wp.array(dtype=wp.transform),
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
):
    """``pose_loss._pose_system_kernel``'s robust loss per term, one thread per (hypothesis, residual), summed
    by atomic adds: the form ``wp.Tape`` differentiates (arguments as there).

    Launch with dim = (H, N + M + Q): residual i < N is contact i (point and normal terms), the
    next M the free balls, the last Q the depth rays. ``loss_out`` (H, 4) float32 must be zero
    first.
    """
    h, i = wp.tid()
    pose = poses_in[h]
    inv = wp.transform_inverse(pose)
    rot = wp.transform_get_rotation(pose)
    n_points = points_in.shape[0]
    n_free = free_in.shape[0]
    if i < n_points:
        r, gw, e, mw = _contact_residuals(sdf, exact, max_dist, inv, rot, points_in[i], normals_in[i], contact_offset, sigma)
        wp.atomic_add(loss_out, h, TERM_POINT, _robust(weight[0], r * r))
        wp.atomic_add(loss_out, h, TERM_NORMAL, _robust(weight[1], wp.dot(e, e)))
    elif i < n_points + n_free:
        r, gw = _free_residual(sdf, inv, rot, free_in[i - n_points], sigma[2])
        if r > 0.0:
            wp.atomic_add(loss_out, h, TERM_FREE, _robust(weight[2], r * r))
    else:
        j = i - n_points - n_free
        hit, r, mw, dw, s = _ray_residual(sdf.mesh_id[0], inv, rot, ray_origin_in[j], ray_target_in[j], sigma[3])
        wp.atomic_add(loss_out, h, TERM_DEPTH, _robust(weight[3], r * r))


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
    loss: wp.array | None = None,
    device=None,
) -> wp.array:
    """Launch ``_robust_loss_kernel``: the weighted robust loss per term of each hypothesis,
    (H, 4) float32, the same values as ``pose_loss.pose_system``'s ``loss`` (arguments as there).

    ``loss``, when given, is zeroed and filled (pass one with ``requires_grad=True`` to tape it);
    otherwise a new array with ``requires_grad=True`` is returned. Under a ``wp.Tape`` (with
    ``warp_touch.kernels.enable_gradients()`` called first) the backward pass accumulates the
    gradients into ``poses.grad``, ``points.grad``, ``normals.grad``, ``free.grad``,
    ``ray_origin.grad`` and ``ray_target.grad`` of the arrays created with ``requires_grad=True``.
    """
    if loss is None:
        loss = wp.zeros((poses.shape[0], NUM_TERMS), dtype=float, device=device, requires_grad=True)
    else:
        loss.zero_()
    count = points.shape[0] + free.shape[0] + ray_origin.shape[0]
    wp.launch(
        _robust_loss_kernel,
        dim=(poses.shape[0], count),
        inputs=[
            sdf,
            int(exact),
            float(max_dist),
            poses,
            points,
            normals,
            float(contact_offset),
            free,
            ray_origin,
            ray_target,
            wp.vec4(*sigma),
            wp.vec4(*weight),
        ],
        outputs=[loss],
        device=device,
    )
    return loss


@wp.kernel
def _apply_twist_kernel(
    # data in
    twists_in: wp.array(dtype=wp.spatial_vector),
    pivot: wp.vec3,
    poses_in: wp.array(dtype=wp.transform),
    # data out
    poses_out: wp.array(dtype=wp.transform),
):
    """The left twist update of ``kernels.pose_loss``'s docstring, ``T(xi) = Trans(c) [Rot(w), v] Trans(-c) T``.

    One thread per pose (launch dim = H). twists_in: (H,) xi = (v, w), linear first (metres,
    radians; Rot(w) is the exponential of the rotation vector w); pivot: c, world, metres;
    poses_in, poses_out: (H,) object-to-world transforms, quaternion xyzw. Differentiable at
    w = 0 (below 1e-6 rad the quaternion is normalize(w / 2, 1), equal to the exponential to
    first order).
    """
    h = wp.tid()
    xi = twists_in[h]
    v = wp.vec3(xi[0], xi[1], xi[2])
    w = wp.vec3(xi[3], xi[4], xi[5])
    angle = wp.length(w)
    dq = wp.normalize(wp.quat(0.5 * w[0], 0.5 * w[1], 0.5 * w[2], 1.0))
    if angle > 1.0e-6:
        dq = wp.quat_from_axis_angle(w / angle, angle)
    pose = poses_in[h]
    t = wp.transform_get_translation(pose)
    poses_out[h] = wp.transform(pivot + wp.quat_rotate(dq, t - pivot) + v, dq * wp.transform_get_rotation(pose))


def apply_twist(twists: wp.array, pivot, poses: wp.array, device=None) -> wp.array:
    """Launch ``_apply_twist_kernel``; returns the moved poses (H,) ``wp.transform`` (with
    ``requires_grad`` when ``twists`` or ``poses`` has it, so that a tape reaches them)."""
    requires_grad = bool(twists.requires_grad or poses.requires_grad)
    out = wp.empty(poses.shape[0], dtype=wp.transform, device=device, requires_grad=requires_grad)
    wp.launch(_apply_twist_kernel, dim=poses.shape[0], inputs=[twists, wp.vec3(*pivot), poses], outputs=[out], device=device)
    return out
