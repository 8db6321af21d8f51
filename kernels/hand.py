"""Hand kinematics on the device: finger link transforms for a bend and proxy points in world.

Import as ``from warp_touch.kernels import hand``. The model arrays come from
``warp_touch.hand.HandModel`` (one hand shared by all worlds); every joint is revolute and its
child frame is the joint frame (URDF convention). Transforms are Warp's (p, q) with the
quaternion q = (x, y, z, w); units metres and radians.

Finger f in 0..4 (thumb, index, middle, ring, pinky) is a 2-joint chain driven by one bend s:
``q_j1 = j1_offset[f] + j1_rate[f] * s`` and ``q_j2 = j2_offset[f] + j2_rate[f] * s``; link 1
is at ``X_wrist * X_j1 * rot(axis_j1, q_j1)``, link 2 at ``X_link1 * X_j2 * rot(axis_j2, q_j2)``
(:class:`FingerChains`, one per hand).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class FingerChains:
    """The five finger chains of one hand, every array (5,) indexed by finger (module docstring)."""

    X_j1: wp.array(dtype=wp.transform)  # joint-1 frame in the wrist frame at q = 0
    axis_j1: wp.array(dtype=wp.vec3)  # joint-1 unit axis in the joint-1 frame
    X_j2: wp.array(dtype=wp.transform)  # joint-2 frame in the link-1 frame
    axis_j2: wp.array(dtype=wp.vec3)  # joint-2 unit axis in the joint-2 frame
    j1_offset: wp.array(dtype=float)  # q_j1 = j1_offset + j1_rate * s [rad]
    j1_rate: wp.array(dtype=float)
    j2_offset: wp.array(dtype=float)  # q_j2 = j2_offset + j2_rate * s [rad]
    j2_rate: wp.array(dtype=float)


def finger_chains(hand) -> FingerChains:
    """The :class:`FingerChains` of a ``warp_touch.hand.HandModel`` (its arrays, not copies)."""
    chains = FingerChains()
    for name in FingerChains.vars:
        setattr(chains, name, getattr(hand, f"finger_{name}"))
    return chains


@wp.func
def finger_link_transforms(
    X_wrist: wp.transform,
    X_j1: wp.transform,
    axis1: wp.vec3,
    X_j2: wp.transform,
    axis2: wp.vec3,
    q1: float,
    q2: float,
):
    """World transforms of a finger's two links.

    Args:
        X_wrist: wrist (hand base link) to world.
        X_j1: joint-1 frame in the wrist frame (parent offset including the origin rotation).
        axis1: joint-1 unit axis in the joint-1 frame.
        X_j2: joint-2 frame in the link-1 frame.
        axis2: joint-2 unit axis in the joint-2 frame.
        q1: joint-1 angle [rad].
        q2: joint-2 angle [rad].

    Returns:
        (X_world_link1, X_world_link2).
    """
    X1 = X_wrist * X_j1 * wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(axis1, q1))
    X2 = X1 * X_j2 * wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(axis2, q2))
    return X1, X2


@wp.func
def finger_bend_transforms(chains: FingerChains, X_wrist: wp.transform, f: int, s: float):
    """World transforms (X_world_link1, X_world_link2) of finger ``f`` at bend ``s`` [rad]."""
    return finger_link_transforms(
        X_wrist, chains.X_j1[f], chains.axis_j1[f], chains.X_j2[f], chains.axis_j2[f],
        chains.j1_offset[f] + chains.j1_rate[f] * s, chains.j2_offset[f] + chains.j2_rate[f] * s,
    )


@wp.func
def proxy_world(X_link: wp.transform, p: wp.vec3, n: wp.vec3):
    """Map a proxy point and its outward unit normal from its link frame to world.

    Returns:
        (position [m], unit normal) in world.
    """
    return wp.transform_point(X_link, p), wp.transform_vector(X_link, n)


@wp.func
def proxy_link_transform(chains: FingerChains, X_wrist: wp.transform, finger: int, link: int, s: float) -> wp.transform:
    """World transform of a proxy's link: the wrist for link 0 (palm), else finger ``finger``'s
    link ``link`` (1 or 2) at bend ``s`` [rad]."""
    if link == 0:
        return X_wrist
    X1, X2 = finger_bend_transforms(chains, X_wrist, finger, s)
    if link == 1:
        return X1
    return X2


@wp.kernel
def _proxy_world_kernel(
    # model
    chains: FingerChains, proxy_pos: wp.array(dtype=wp.vec3), proxy_normal: wp.array(dtype=wp.vec3),
    proxy_link: wp.array(dtype=wp.int32), proxy_finger: wp.array(dtype=wp.int32),
    # data in
    wrist_in: wp.array(dtype=wp.transform), bend_in: wp.array2d(dtype=float),
    # data out
    pos_out: wp.array2d(dtype=wp.vec3), normal_out: wp.array2d(dtype=wp.vec3),
):
    """World positions and normals of all proxies of all worlds; one thread per (world, proxy).

    Model (one hand): ``chains`` (:class:`FingerChains`); ``proxy_pos`` (P,) vec3 [m] and
    ``proxy_normal`` (P,) vec3 unit, both in the proxy's link frame; ``proxy_link`` (P,) int32
    (0 palm = wrist frame, 1 or 2 finger link); ``proxy_finger`` (P,) int32 (-1 for the palm).
    Data in: ``wrist_in`` (W,) transform, wrist to world, quaternion (x, y, z, w);
    ``bend_in`` (W, 5) float32, finger bends s [rad].
    Data out: ``pos_out`` (W, P) vec3 [m] and ``normal_out`` (W, P) vec3 unit, world frame.
    """
    w, i = wp.tid()
    f = proxy_finger[i]
    s = float(0.0)
    if f >= 0:
        s = bend_in[w, f]
    X = proxy_link_transform(chains, wrist_in[w], f, proxy_link[i], s)
    p, n = proxy_world(X, proxy_pos[i], proxy_normal[i])
    pos_out[w, i] = p
    normal_out[w, i] = n


def proxy_points_world(hand, wrist: wp.array, bend: wp.array, pos_out: wp.array, normal_out: wp.array) -> None:
    """Launch :func:`_proxy_world_kernel` for W worlds.

    Args:
        hand: a ``warp_touch.hand.HandModel`` (its device arrays are the kernel's model).
        wrist: (W,) wp.transform, wrist to world, quaternion (x, y, z, w).
        bend: (W, 5) float32 finger bends s [rad].
        pos_out: (W, P) wp.vec3, written: proxy positions in world [m].
        normal_out: (W, P) wp.vec3, written: proxy outward unit normals in world.
    """
    wp.launch(
        _proxy_world_kernel,
        dim=(wrist.shape[0], hand.proxy_pos.shape[0]),
        inputs=[finger_chains(hand), hand.proxy_pos, hand.proxy_normal, hand.proxy_link, hand.proxy_finger, wrist, bend],
        outputs=[pos_out, normal_out],
        device=wrist.device,
    )


@wp.kernel
def _link_world_kernel(
    # model
    chains: FingerChains,
    # data in
    wrist_in: wp.array(dtype=wp.transform), bend_in: wp.array2d(dtype=float),
    # data out
    link_out: wp.array2d(dtype=wp.transform),
):
    """World transforms of the hand's 11 links in all worlds; one thread per (world, link).

    Model: ``chains``, the hand's :class:`FingerChains`. Data in: ``wrist_in`` (W,) transform,
    wrist to world, quaternion (x, y, z, w); ``bend_in`` (W, 5) float32 finger bends s [rad].
    Data out: ``link_out`` (W, 11) transform, link to world: column 0 the palm (the wrist),
    column 1 + 2 f finger f's link 1 and 2 + 2 f its link 2.
    """
    w, k = wp.tid()
    f = int(-1)
    link = int(0)
    s = float(0.0)
    if k > 0:
        f = (k - 1) // 2
        link = 1 + (k - 1) % 2
        s = bend_in[w, f]
    link_out[w, k] = proxy_link_transform(chains, wrist_in[w], f, link, s)


def link_transforms_world(hand, wrist: wp.array, bend: wp.array, link_out: wp.array) -> None:
    """Launch :func:`_link_world_kernel` for W worlds.

    Args:
        hand: a ``warp_touch.hand.HandModel`` (its finger chains are the kernel's model).
        wrist: (W,) wp.transform, wrist to world, quaternion (x, y, z, w).
        bend: (W, 5) float32 finger bends s [rad].
        link_out: (W, 11) wp.transform, written: the palm's and the fingers' link-to-world
            transforms (palm, thumb link 1, thumb link 2, index link 1, ..., little link 2).
    """
    wp.launch(_link_world_kernel, dim=(wrist.shape[0], 11), inputs=[finger_chains(hand), wrist, bend],
              outputs=[link_out], device=wrist.device)
