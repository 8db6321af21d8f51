"""Observation kernels: hand rotation R, workspace boundary distances B and local contact
memory M of the paper's state {F, R, T, B, M} (F and T come from the touch step).

Action axes ``axes`` (3,) vec3 are right, up, forward in the wrist frame; the translation
directions are ordered as the actions 0..5: +right, -right, +up, -up, +forward, -forward.
"""

import warp as wp

from warp_touch.kernels.memory import VoxelMemory, local_contact_memory

wp.set_module_options({"enable_backward": False})


@wp.func
def boundary_distance(wrist_pos: wp.vec3, direction: wp.vec3, w: int, planes: wp.array2d(dtype=wp.vec4), far: float) -> float:
    """The paper's boundary distance D^a along a unit world ``direction`` [m].

    ``planes[w, i] = (a, b, c, h)`` with inward unit normal n = (a, b, c): the workspace is
    n . x + h >= 0 for every plane. D^a = min over planes with n . d < 0 of
    -(n . w + h) / (n . d); ``far`` when no plane lies ahead.
    """
    best = far
    for i in range(planes.shape[1]):
        pl = planes[w, i]
        n = wp.vec3(pl[0], pl[1], pl[2])
        nd = wp.dot(n, direction)
        if nd < 0.0:
            k = -(wp.dot(n, wrist_pos) + pl[3]) / nd
            best = wp.min(best, wp.max(k, 0.0))
    return best


@wp.kernel
def observe_kernel(
    # model
    axes: wp.array(dtype=wp.vec3),
    palm_center: wp.vec3,
    planes: wp.array2d(dtype=wp.vec4),
    memory_radius: float,
    far: float,
    world_start: int,
    # data in
    wrist_in: wp.array(dtype=wp.transform),
    wrist_start_in: wp.array(dtype=wp.transform),
    voxels_in: VoxelMemory,
    # data out
    rotation_out: wp.array2d(dtype=float),
    boundary_out: wp.array2d(dtype=float),
    memory_out: wp.array2d(dtype=float),
):
    """R, B and M of world ``w = world_start + tid``.

    - ``rotation_out`` (W, 3) [rad]: rotation vector of the wrist relative to the episode start,
      in the start wrist frame, as components about (right, up, forward).
    - ``boundary_out`` (W, 6) [m]: D^a for the 6 translation directions (``far`` if unbounded).
    - ``memory_out`` (W, 4) [m]: M^a for LEFT (-right), RIGHT (+right), UP (+up), DOWN (-up),
      over voxel centroids within ``memory_radius`` of the hand's reference point w_t, the palm
      centre (``palm_center`` in the wrist frame): the fingertips lie about 15 cm from the wrist
      joint, so the palm centre keeps the memory local to the hand.
    """
    w = world_start + wp.tid()
    X = wrist_in[w]
    q = wp.transform_get_rotation(X)
    q_rel = wp.quat_inverse(wp.transform_get_rotation(wrist_start_in[w])) * q
    if q_rel[3] < 0.0:
        q_rel = -q_rel
    axis, angle = wp.quat_to_axis_angle(q_rel)
    rotvec = axis * angle
    p = wp.transform_get_translation(X)
    for i in range(3):
        rotation_out[w, i] = wp.dot(rotvec, axes[i])
        d = wp.quat_rotate(q, axes[i])
        boundary_out[w, 2 * i] = boundary_distance(p, d, w, planes, far)
        boundary_out[w, 2 * i + 1] = boundary_distance(p, -d, w, planes, far)
    right = wp.quat_rotate(q, axes[0])
    up = wp.quat_rotate(q, axes[1])
    c = wp.transform_point(X, palm_center)
    memory_out[w, 0] = local_contact_memory(w, voxels_in, c, -right, memory_radius)
    memory_out[w, 1] = local_contact_memory(w, voxels_in, c, right, memory_radius)
    memory_out[w, 2] = local_contact_memory(w, voxels_in, c, up, memory_radius)
    memory_out[w, 3] = local_contact_memory(w, voxels_in, c, -up, memory_radius)


def observe(model, state, world_start: int = 0, world_count: int | None = None) -> None:
    """Launch :func:`observe_kernel` for the worlds [world_start, world_start + world_count) (all
    by default), writing ``state.rotation``, ``state.boundary`` and ``state.memory``.

    Args:
        model: a ``warp_touch.env.TouchModel`` (its ``hand_data`` axes and palm centre,
            ``planes``, and ``config.memory_radius`` and ``config.boundary_far``).
        state: a ``warp_touch.env.TouchState`` after the touch step.
    """
    s = state
    wp.launch(
        observe_kernel,
        dim=model.planes.shape[0] - world_start if world_count is None else world_count,
        inputs=[
            model.hand_data.axes, model.hand_data.palm_center, model.planes, model.config.memory_radius,
            model.config.boundary_far, world_start, s.wrist, s.wrist_start, s.voxels,
        ],
        outputs=[s.rotation, s.boundary, s.memory],
        device=model.planes.device,
    )
