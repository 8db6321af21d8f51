"""Poses moved by twists, differentiably, for taping the pose loss with respect to a twist.

Import as ``from warp_touch.kernels import pose_tape``; conventions (poses, twists) as in
``kernels.pose_loss``. ``apply_twist`` moves poses by twists xi = (v, w) about a pivot, so that a
``wp.Tape`` through it and ``pose_loss.robust_loss`` gives the gradient with respect to xi (at
xi = 0, ``pose_system``'s analytic ``grad``). Nothing in the estimator imports this module.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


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
