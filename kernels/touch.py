"""The batched touch step: wrist moves clipped against the object and the workspace, fingers
bending until an FSR region touches, contact recording, episode reset with the approach.

One thread owns one world (``w = world_start + tid``), so a CPU launch can be sharded over
Python threads by ``world_start`` and the launch dimension. Quasi-static: the object is held
still and nothing is integrated in time; motions are swept by conservative advancement on the
object's signed distance, so no hand proxy point crosses ``move_margin`` (moves) or
``contact_tol`` (finger bends).

Frames: the wrist is the hand's base link; ``HandData.axes`` are the action axes (right, up,
forward = palm normal; right-handed: right x up = forward) in the wrist frame. Transforms are Warp's (p, q) with q = (x, y, z, w).
"""

import numpy as np
import warp as wp

from warp_touch.errors import InputError
from warp_touch.kernels.hand import FingerChains, finger_bend_transforms, finger_chains
from warp_touch.kernels.memory import NUM_FINGERS, ContactBuffer, VoxelMemory, contact_append, contact_clear, voxel_clear, voxel_insert
from warp_touch.kernels.observe import boundary_distance
from warp_touch.kernels.sdf import ObjectSDFData, object_distance_bounds, object_distance_near, object_surface_within

wp.set_module_options({"enable_backward": False, "max_unroll": 4})

NUM_REGIONS = wp.constant(4)
NUM_ACTIONS = wp.constant(12)
_BIG = wp.constant(1.0e6)

MAX_FINGER_CLUSTERS = 64
"""Most bend-proxy clusters one finger may have (``warp_touch.env`` sizes the clusters to fit)."""
ClusterBounds = wp.types.vector(length=MAX_FINGER_CLUSTERS, dtype=float)

# stop reasons of a finger (``finger_stop`` array)
STOP_CONTACT = wp.constant(1)
STOP_THRESHOLD = wp.constant(2)
STOP_BLOCKED = wp.constant(3)
STOP_ITERATIONS = wp.constant(4)

ACTION_TOUCH = wp.constant(-1)
"""Action: touch in place (no move, the step count unchanged)."""
ACTION_SKIP = wp.constant(-2)
"""Action: leave the world as it is (no move, no touch, outputs unchanged)."""


@wp.struct
class HandData:
    """Static hand arrays for the touch kernels (one hand shared by all worlds).

    Proxies are surface samples of the link collision geometry in two sets, each ordered into
    small spatial clusters (bounding spheres); a cluster whose sphere is clear of the surface
    (grid-only distance bound) stands in for its proxies.

    - sweep proxies: all of the hand with the fingers open, in the wrist frame; they check the
      wrist moves.
    - bend proxies: the finger proxies in their link frames, for the finger bends; per finger,
      link 1's clusters, then link 2's.
    """

    sweep_pos: wp.array(dtype=wp.vec3)  # (S,) every proxy (palm and fingers) in the wrist frame, fingers open [m]
    sweep_cluster_start: wp.array(dtype=wp.int32)  # (Ks + 1,) sweep proxies of cluster k in [start[k], start[k + 1])
    sweep_cluster_center: wp.array(dtype=wp.vec3)  # (Ks,) bounding-sphere centre, wrist frame [m]
    sweep_cluster_radius: wp.array(dtype=float)  # (Ks,) [m]
    proxy_pos: wp.array(dtype=wp.vec3)  # (P,) bend proxy in its link frame [m]
    proxy_normal: wp.array(dtype=wp.vec3)  # (P,) outward unit normal, link frame
    proxy_region: wp.array(dtype=wp.int32)  # (P,) -1 no FSR, 0 tip, 1 bottom, 2 left, 3 right
    proxy_reach: wp.array(dtype=float)  # (P,) bound of |dp/ds| over the finger's range [m/rad]
    cluster_start: wp.array(dtype=wp.int32)  # (K + 1,) bend proxies of cluster k in [cluster_start[k], cluster_start[k + 1])
    cluster_link: wp.array(dtype=wp.int32)  # (K,) 1 or 2
    cluster_center: wp.array(dtype=wp.vec3)  # (K,) bounding-sphere centre, link frame [m]
    cluster_radius: wp.array(dtype=float)  # (K,) [m]
    cluster_reach: wp.array(dtype=float)  # (K,) max proxy_reach of the cluster [m/rad]
    finger_cluster_start: wp.array(dtype=wp.int32)  # (6,) finger f's clusters in [start[f], start[f + 1])
    fingers: FingerChains  # the five finger chains (kernels/hand.py)
    finger_s_open: wp.array(dtype=float)  # (5,) bend with the finger open [rad]
    finger_s_threshold: wp.array(dtype=float)  # (5,) bend threshold [rad]
    front_extent: float  # farthest reach of the open hand in front of the palm centre (along forward) [m]
    axes: wp.array(dtype=wp.vec3)  # (3,) right, up, forward in the wrist frame
    palm_center: wp.vec3  # centre of rotation of the rotation actions, wrist frame [m]


@wp.struct
class TouchParams:
    """Scalar settings (``warp_touch.env.TouchConfig`` documents the defaults)."""

    step_translate: float  # [m]
    step_rotate: float  # [rad]
    contact_tol: float  # an FSR region fires within this distance of the surface [m]
    move_margin: float  # wrist moves keep every proxy this far from the surface [m]
    sweep_resolution: float  # largest proxy displacement between two checked poses of a move [m]
    converge_tol: float  # bend search stops this close above contact_tol [m]
    cluster_refine: float  # bend clusters nearer than this to contact are resolved into their proxies [m]
    probe_travel: float  # a bend probe moves no proxy more than this beyond its safe distance [m]
    max_iterations: int  # conservative-advancement iterations per sweep
    exact_queries: int  # 1: distances near the surface are exact mesh queries; 0: grid interpolation (bends), grid lower bounds (moves)
    voxel_size: float  # memory voxel edge [m]
    max_rotation: float  # orientation limit relative to the episode start [rad]
    max_steps: int  # episode horizon
    no_contact_limit: int  # terminate after more steps than this without a touch
    approach_distance: float  # longest approach move at reset [m]
    start_clearance: float  # start gap between the palm centre and the object's bounding sphere [m]
    start_cone_cos: float  # cos of the half-angle of the start directions around explorer_side
    explorer_side: wp.vec3  # world direction of the explorer's side of the object
    seed: int


HOLDER_EXACT = wp.constant(0.01)
"""Distances to the holder are exact where they are below this [m] (bounding spheres beyond)."""
HOLDER_NEAR = wp.constant(0.03)
"""Beyond this distance of a holder link's bounding sphere, the sphere stands in for its boxes [m]."""


@wp.struct
class HolderGeometry:
    """The holding hand as an obstacle: its links' collision boxes, posed per world in the object's
    frame (the object and the holder are both still while the explorer explores).

    Link k's boxes are [link_box_start[k], link_box_start[k + 1]); a world whose ``active`` is 0
    has no holder (the touch kernel then never reads the other arrays of that world).
    """

    link_box_start: wp.array(dtype=wp.int32)  # (L + 1,) L = 11 links: palm, then link 1, link 2 per finger
    box_half: wp.array(dtype=wp.vec3)  # (B,) half extents [m]
    box_radius: wp.array(dtype=float)  # (B,) bounding-sphere radius (|half extents|) [m]
    box_center: wp.array2d(dtype=wp.vec3)  # (W, B) box centre, object frame [m]
    link_radius: wp.array(dtype=float)  # (L,) bounding-sphere radius of the link's boxes [m]
    link_center: wp.array2d(dtype=wp.vec3)  # (W, L) bounding-sphere centre, object frame [m]
    hand_center: wp.array(dtype=wp.vec3)  # (W,) centre of a sphere bounding every link's sphere, object frame [m]
    hand_radius: wp.array(dtype=float)  # (W,) its radius [m]
    box_inv: wp.array2d(dtype=wp.transform)  # (W, B) object frame to box frame
    active: wp.array(dtype=wp.int32)  # (W,) 1: the world's holder holds the object


@wp.func
def holder_distance(holder: HolderGeometry, hw: int, p: wp.vec3, bound: float) -> float:
    """The lesser of ``bound`` and the distance [m] from ``p`` (object frame) to the holder's links
    in world ``hw`` (``bound`` for ``hw < 0``: no holder). The distance is exact (the least box
    signed distance) wherever it is below ``HOLDER_EXACT``; beyond, a lower bound: a link's
    bounding sphere stands in for its boxes more than ``HOLDER_NEAR`` away, a box's bounding
    sphere for the box more than ``HOLDER_EXACT`` away; more than ``HOLDER_NEAR`` beyond the
    sphere that bounds all links, that sphere stands in for the whole hand. A link or box whose
    sphere is no nearer than the least distance so far (``bound`` to begin with: callers pass the
    object's distance, so the holder's links behind the object cost one sphere test) is passed
    over: where the distance is exact the result is the same as a search from infinity's, and
    beyond its lower bound is as tight or tighter."""
    d = float(bound)
    if hw < 0:
        return d
    dh = wp.length(p - holder.hand_center[hw]) - holder.hand_radius[hw]
    if dh >= d:
        return d
    if dh > HOLDER_NEAR:
        return dh
    for k in range(holder.link_radius.shape[0]):
        ds = wp.length(p - holder.link_center[hw, k]) - holder.link_radius[k]
        if ds >= d:
            continue
        if ds > HOLDER_NEAR:
            d = ds
            continue
        for b in range(holder.link_box_start[k], holder.link_box_start[k + 1]):
            db = wp.length(p - holder.box_center[hw, b]) - holder.box_radius[b]
            if db >= d:
                continue
            if db > HOLDER_EXACT:
                d = db
                continue
            q = wp.transform_point(holder.box_inv[hw, b], p)
            h = holder.box_half[b]
            e = wp.vec3(wp.abs(q[0]) - h[0], wp.abs(q[1]) - h[1], wp.abs(q[2]) - h[2])
            outside = wp.length(wp.vec3(wp.max(e[0], 0.0), wp.max(e[1], 0.0), wp.max(e[2], 0.0)))
            d = wp.min(d, outside + wp.min(wp.max(e[0], wp.max(e[1], e[2])), 0.0))
    return d


@wp.func
def _interp_pose(X: wp.transform, delta: wp.vec3, axis: wp.vec3, angle: float, pivot: wp.vec3, alpha: float) -> wp.transform:
    """Wrist pose after fraction ``alpha`` of a move: translate by alpha * delta and rotate by
    alpha * angle about the world ``axis`` through the world point ``pivot`` (both at X)."""
    q = wp.quat_from_axis_angle(axis, alpha * angle)
    p = wp.transform_get_translation(X)
    p_new = pivot + wp.quat_rotate(q, p - pivot) + alpha * delta
    return wp.transform(p_new, q * wp.transform_get_rotation(X))


@wp.func
def _cluster_clearance(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, T: wp.transform, k: int, margin: float,
    exact: bool,
) -> float:
    """A lower bound of (distance - ``margin``) over the sweep proxies of cluster k with the
    open hand's wrist at T in the object frame [m], the distance being to the object or to the
    holder of world ``hw`` (-1: none), whichever is nearer: the sphere's bound while that clears
    the margin, else the proxies' distances (exact within the margin, or with ``exact`` False
    the object's grid lower bounds), so a negative value means a proxy may be closer than ``margin``."""
    c = wp.transform_point(T, hand.sweep_cluster_center[k])
    gap, _upper = object_distance_bounds(sdf, obj, c)
    gap = holder_distance(holder, hw, c, gap) - hand.sweep_cluster_radius[k] - margin
    if gap >= 0.0:
        return gap
    gap = float(_BIG)
    for i in range(hand.sweep_cluster_start[k], hand.sweep_cluster_start[k + 1]):
        x = wp.transform_point(T, hand.sweep_pos[i])
        d = float(0.0)
        if exact:
            d = object_distance_near(sdf, obj, x, margin, True)
        else:
            d, _up = object_distance_bounds(sdf, obj, x)
        gap = wp.min(gap, holder_distance(holder, hw, x, d) - margin)
    return gap


@wp.func
def _bisect_move(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform, X: wp.transform, delta: wp.vec3, axis: wp.vec3,
    angle: float, pivot: wp.vec3, k: int, lo: float, hi: float, exact: bool, params: TouchParams,
) -> float:
    """The clear end of [lo, hi] (cluster k clear of ``move_margin`` at fraction lo, not at hi)
    after 8 bisections."""
    for _bisect in range(8):
        mid = 0.5 * (lo + hi)
        T_mid = X_obj_inv * _interp_pose(X, delta, axis, angle, pivot, mid)
        if _cluster_clearance(hand, sdf, holder, hw, obj, T_mid, k, params.move_margin, exact) >= 0.0:
            lo = mid
        else:
            hi = mid
    return lo


@wp.func
def _sweep_wrist(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform, X: wp.transform, delta: wp.vec3, axis: wp.vec3,
    angle: float, alpha_max: float, params: TouchParams,
) -> float:
    """Largest fraction in [0, alpha_max] of the move after which the open hand is clear of the
    surface (the object's, and the links of world ``hw``'s holder unless ``hw`` < 0) by
    ``move_margin`` (the start pose is taken as clear).

    Cluster by cluster: the cluster's proxies move at most ``rate`` per unit fraction (the
    translation plus the rotation times their lever about the pivot). Where its clearance c is
    positive the cluster cannot reach the margin within c / rate, so the check skips ahead by
    max(c, ``sweep_resolution``) / rate; the first pose where it is closer than the margin is
    bisected against the last clear one, and the move's fraction is the least over clusters,
    checked again for every cluster at the end."""
    pivot = wp.transform_point(X, hand.palm_center)
    speed = wp.length(delta)
    spin = wp.abs(angle)
    best = alpha_max
    T_start = X_obj_inv * X
    exact = params.exact_queries != 0
    last_stop = int(0)  # clusters before the one that last shortened the move are checked again
    for k in range(hand.sweep_cluster_radius.shape[0]):
        if best <= 0.0:
            return 0.0
        lever = wp.length(wp.transform_point(X, hand.sweep_cluster_center[k]) - pivot) + hand.sweep_cluster_radius[k]
        rate = speed + spin * lever
        if rate <= 0.0:
            continue
        alpha = float(0.0)
        clearance = _cluster_clearance(hand, sdf, holder, hw, obj, T_start, k, params.move_margin, exact)
        samples = int(wp.ceil(rate * best / params.sweep_resolution)) + 1
        for _it in range(samples):
            if alpha + clearance / rate >= best:
                break
            a = wp.min(alpha + wp.max(clearance, params.sweep_resolution) / rate, best)
            clearance = _cluster_clearance(
                hand, sdf, holder, hw, obj, X_obj_inv * _interp_pose(X, delta, axis, angle, pivot, a), k, params.move_margin,
                exact,
            )
            if clearance < 0.0:
                best = _bisect_move(hand, sdf, holder, hw, obj, X_obj_inv, X, delta, axis, angle, pivot, k, alpha, a, exact, params)
                last_stop = k
                break
            alpha = a
            if alpha >= best:
                break
    # A cluster swept before another one shortened the move may not have been checked at the final
    # pose (its checks are up to sweep_resolution of travel apart): check those clusters there,
    # bisect one that is too close between the start and there, and repeat over every cluster
    # while that shortens the move (at most 4 rounds, else the move is dropped).
    for _round in range(4):
        if best <= 0.0:
            return 0.0
        T_best = X_obj_inv * _interp_pose(X, delta, axis, angle, pivot, best)
        clear = bool(True)
        for k in range(last_stop):
            if _cluster_clearance(hand, sdf, holder, hw, obj, T_best, k, params.move_margin, exact) < 0.0:
                clear = False
                best = _bisect_move(hand, sdf, holder, hw, obj, X_obj_inv, X, delta, axis, angle, pivot, k, 0.0, best, exact, params)
                T_best = X_obj_inv * _interp_pose(X, delta, axis, angle, pivot, best)
        if clear:
            return best
        last_stop = hand.sweep_cluster_radius.shape[0]
    return 0.0


@wp.func
def _finger_links(hand: HandData, X_wrist: wp.transform, f: int, s: float):
    return finger_bend_transforms(hand.fingers, X_wrist, f, s)


@wp.func
def _finger_gap(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform, X_wrist: wp.transform, f: int, s: float,
    exact: bool, params: TouchParams, bound: ClusterBounds, bound_at: ClusterBounds,
):
    """(min proxy distance to the surface [m], safe bend step, bold bend step [rad], bound,
    bound_at, firing) of finger f at bend s. In the safe step no proxy can reach ``contact_tol``;
    in the bold one no proxy travels more than ``probe_travel`` beyond its own safe distance.
    ``firing[r]`` is the FSR proxy of region r nearest to the surface within the contact band, or
    -1. Distances are to the object or to world ``hw``'s holder (-1: none), whichever is nearer
    (``holder_distance``). With ``exact`` a proxy's object distance is the grid's lower bound, or an exact mesh query within
    the contact band; without, the grid's trilinear interpolation (cluster spheres always take
    the grid's lower bound).

    ``bound[j]`` is a lower bound of the distance of the finger's cluster j, valid at bend
    ``bound_at[j]``; it decays by the cluster's reach per radian of bend away from there. A
    cluster whose decayed bound stays more than ``cluster_refine`` above the contact band
    (``contact_tol + converge_tol``) is not looked at again; otherwise its sphere is
    re-evaluated, and a sphere within ``cluster_refine`` of the band is resolved into its
    proxies, so only proxies decide contact. Returns the refreshed bounds."""
    X1, X2 = _finger_links(hand, X_wrist, f, s)
    T1 = X_obj_inv * X1
    T2 = X_obj_inv * X2
    exact_within = params.contact_tol + params.converge_tol
    near = exact_within + params.cluster_refine
    dmin = float(_BIG)
    safe = float(_BIG)
    bold = float(_BIG)
    firing = wp.vec4i(-1)
    firing_d = wp.vec4(exact_within)
    first = hand.finger_cluster_start[f]
    for k in range(first, hand.finger_cluster_start[f + 1]):
        j = k - first
        reach = hand.cluster_reach[k]
        gap = bound[j] - reach * wp.abs(s - bound_at[j])
        resolved = bool(False)
        if gap <= near:
            T = T1
            if hand.cluster_link[k] == 2:
                T = T2
            c = wp.transform_point(T, hand.cluster_center[k])
            gap, _upper = object_distance_bounds(sdf, obj, c)
            gap = holder_distance(holder, hw, c, gap) - hand.cluster_radius[k]
            if gap <= near:
                resolved = True
                gap = float(_BIG)
                for i in range(hand.cluster_start[k], hand.cluster_start[k + 1]):
                    x = wp.transform_point(T, hand.proxy_pos[i])
                    d = holder_distance(holder, hw, x, object_distance_near(sdf, obj, x, exact_within, exact))
                    gap = wp.min(gap, d)
                    r = hand.proxy_region[i]
                    if r >= 0 and d <= firing_d[r]:
                        firing_d[r] = d
                        firing[r] = i
                    step = (d - params.contact_tol) / hand.proxy_reach[i]
                    safe = wp.min(safe, step)
                    bold = wp.min(bold, wp.max(step, params.probe_travel / hand.proxy_reach[i]))
            bound[j] = gap
            bound_at[j] = s
        dmin = wp.min(dmin, gap)
        if not resolved:
            step = (gap - params.contact_tol) / reach
            safe = wp.min(safe, step)
            bold = wp.min(bold, wp.max(step, params.probe_travel / reach))
    return dmin, safe, bold, bound, bound_at, firing


@wp.func
def _bracketed_contact(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform, X_wrist: wp.transform, f: int,
    lo: float, g_lo: float, firing_lo: wp.vec4i, hi: float, g_hi: float, exact: bool, params: TouchParams, bound: ClusterBounds,
    bound_at: ClusterBounds,
):
    """The bend in [lo, hi] where finger f's gap minus ``contact_tol`` crosses zero (g_lo > 0 >=
    g_hi), by the Illinois variant of regula falsi. Returns the last bend with a positive gap,
    within ``converge_tol`` of contact or after 12 iterations, and its firing proxies
    (``firing_lo`` those of lo)."""
    side = int(0)
    for _it in range(12):
        mid = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        mid = wp.clamp(mid, lo + 0.01 * (hi - lo), hi - 0.01 * (hi - lo))
        d, _safe, _bold, bound, bound_at, firing = _finger_gap(
            hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, mid, exact, params, bound, bound_at
        )
        g = d - params.contact_tol
        if g > 0.0:
            lo = mid
            g_lo = g
            firing_lo = firing
            if g <= params.converge_tol:
                return lo, firing_lo
            if side == 1:
                g_hi = 0.5 * g_hi
            side = 1
        else:
            hi = mid
            g_hi = g
            if side == -1:
                g_lo = 0.5 * g_lo
            side = -1
    return lo, firing_lo


@wp.func
def _bend_search(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform, X_wrist: wp.transform, f: int, s_start: float,
    exact: bool, params: TouchParams,
):
    """Bend finger f from ``s_start`` until it comes within ``contact_tol`` of the surface or
    reaches its threshold (distances near contact exact with ``exact``, else interpolated).
    Returns (bend s [rad], stop reason, firing proxies per region at s).

    Conservative advancement (steps in which no proxy can cross ``contact_tol``); where the safe
    step is shorter than the bold one (near contact, or a proxy sliding along the surface), the
    bend probes the bold step ahead instead, and a probe that finds contact brackets it for
    regula falsi. A surface thinner than ``probe_travel`` could be passed over."""
    s = s_start
    s_max = hand.finger_s_threshold[f]
    bound = ClusterBounds(-_BIG)
    bound_at = ClusterBounds(0.0)
    d, safe, bold, bound, bound_at, firing = _finger_gap(hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, s, exact, params, bound, bound_at)
    for _it in range(params.max_iterations):
        if d <= params.contact_tol + params.converge_tol:
            return s, STOP_CONTACT, firing
        if s >= s_max:
            return s_max, STOP_THRESHOLD, firing
        if safe >= bold:
            s = wp.min(s + safe, s_max)
            d, safe, bold, bound, bound_at, firing = _finger_gap(
                hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, s, exact, params, bound, bound_at
            )
        else:
            s_probe = wp.min(s + bold, s_max)
            d_probe, safe, bold, bound, bound_at, firing_probe = _finger_gap(
                hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, s_probe, exact, params, bound, bound_at
            )
            if d_probe <= params.contact_tol:
                s_hit, firing_hit = _bracketed_contact(
                    hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, s, d - params.contact_tol, firing, s_probe, d_probe - params.contact_tol,
                    exact, params, bound, bound_at,
                )
                return s_hit, STOP_CONTACT, firing_hit
            s = s_probe
            d = d_probe
            firing = firing_probe
    return s, STOP_ITERATIONS, firing


@wp.func
def _close_finger(
    hand: HandData, sdf: ObjectSDFData, holder: HolderGeometry, hw: int, obj: int, X_obj_inv: wp.transform,
    X_wrist: wp.transform, f: int, params: TouchParams,
):
    """Bend finger f from open until an FSR region fires or it reaches its threshold. Returns
    (bend s [rad], stop reason, firing proxies per region at s).

    With ``params.exact_queries`` the search uses exact distances throughout. Without, it uses
    the grid's interpolation near contact, and at a stop at a contact each region's firing proxy
    is checked with an exact distance: a region fires only where that proxy lies within the
    contact band of the surface (an exact unsigned mesh query, or the holder's exact distance), and where every region fails the
    check the search goes on with exact distances from there."""
    exact = params.exact_queries != 0
    s, stop, firing = _bend_search(hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, hand.finger_s_open[f], exact, params)
    if stop != STOP_CONTACT or exact:
        return s, stop, firing
    _X1, X2 = _finger_links(hand, X_wrist, f, s)
    T2 = X_obj_inv * X2
    kept = int(0)
    dropped = int(0)
    for r in range(NUM_REGIONS):
        i = firing[r]
        if i >= 0:
            x = wp.transform_point(T2, hand.proxy_pos[i])
            band = params.contact_tol + params.converge_tol
            if object_surface_within(sdf, obj, x, band) or holder_distance(holder, hw, x, _BIG) <= band:
                kept += 1
            else:
                firing[r] = -1
                dropped += 1
    if kept == 0 and dropped > 0:
        return _bend_search(hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, s, True, params)
    return s, stop, firing


@wp.func
def _touch_finger(
    w: int,
    hand: HandData,
    sdf: ObjectSDFData,
    holder: HolderGeometry,
    hw: int,
    obj: int,
    X_obj_inv: wp.transform,
    X_wrist: wp.transform,
    f: int,
    step_index: int,
    params: TouchParams,
    voxel_origin: wp.vec3,
    finger_bend_out: wp.array2d(dtype=float),
    finger_stop_out: wp.array2d(dtype=wp.int32),
    touch_out: wp.array2d(dtype=float),
    visits_out: wp.array2d(dtype=wp.int32),
    contacts_io: ContactBuffer,
    voxels_io: VoxelMemory,
) -> int:
    """Close finger f, record its touch states and one contact per firing region (marked
    on-holder where world ``hw``'s holder is nearer to the firing proxy than the object), reopen.
    Returns 1 when a region fired."""
    s, stop, firing = _close_finger(hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, params)
    for r in range(NUM_REGIONS):
        touch_out[w, f * NUM_REGIONS + r] = 0.0
    visits_out[w, f] = 0
    finger_bend_out[w, f] = s
    fired = int(0)
    if stop == STOP_CONTACT:
        _X1, X2 = _finger_links(hand, X_wrist, f, s)
        first_point = wp.vec3(0.0)
        for r in range(NUM_REGIONS):
            i = firing[r]
            if i >= 0:
                p = wp.transform_point(X2, hand.proxy_pos[i])
                n = -wp.transform_vector(X2, hand.proxy_normal[i])
                touch_out[w, f * NUM_REGIONS + r] = 1.0
                if fired == 0:
                    first_point = p
                fired = 1
                on_holder = int(0)
                if hw >= 0:
                    x = wp.transform_point(X_obj_inv, p)
                    band = params.contact_tol + params.converge_tol
                    d_object = object_distance_near(sdf, obj, x, band, True)
                    if holder_distance(holder, hw, x, d_object) < d_object:
                        on_holder = 1
                contact_append(w, contacts_io, p, n, step_index, f, r, on_holder)
        if fired == 1:
            visits_out[w, f] = voxel_insert(w, voxels_io, first_point, f, voxel_origin, params.voxel_size)
        else:
            stop = STOP_BLOCKED
    finger_stop_out[w, f] = stop
    return fired


@wp.func
def _random_quat(state: wp.uint32) -> wp.quat:
    """Uniform random rotation (Shoemake), xyzw."""
    u1 = wp.randf(state)
    u2 = wp.randf(state) * 2.0 * wp.pi
    u3 = wp.randf(state) * 2.0 * wp.pi
    a = wp.sqrt(1.0 - u1)
    b = wp.sqrt(u1)
    return wp.quat(a * wp.sin(u2), a * wp.cos(u2), b * wp.sin(u3), b * wp.cos(u3))


@wp.func
def _start_wrist(hand: HandData, center: wp.vec3, radius: float, state: wp.uint32, params: TouchParams) -> wp.transform:
    """A random wrist pose on the explorer's side whose palm faces the object's centre, the open
    hand ``start_clearance`` clear of the object's bounding sphere."""
    side = wp.normalize(params.explorer_side)
    helper = wp.vec3(0.0, 0.0, 1.0)
    if wp.abs(side[2]) > 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    e1 = wp.normalize(wp.cross(side, helper))
    e2 = wp.cross(side, e1)
    cos_t = 1.0 - wp.randf(state) * (1.0 - params.start_cone_cos)
    sin_t = wp.sqrt(wp.max(1.0 - cos_t * cos_t, 0.0))
    phi = wp.randf(state) * 2.0 * wp.pi
    u = cos_t * side + sin_t * (wp.cos(phi) * e1 + wp.sin(phi) * e2)
    forward = -u
    roll = wp.randf(state) * 2.0 * wp.pi
    h2 = wp.vec3(0.0, 0.0, 1.0)
    if wp.abs(forward[2]) > 0.9:
        h2 = wp.vec3(1.0, 0.0, 0.0)
    r0 = wp.normalize(wp.cross(forward, h2))
    u0 = wp.cross(r0, forward)
    right = wp.cos(roll) * r0 + wp.sin(roll) * u0
    up = wp.cross(forward, right)
    world = wp.matrix_from_cols(right, up, forward)
    local = wp.matrix_from_cols(hand.axes[0], hand.axes[1], hand.axes[2])
    q = wp.normalize(wp.quat_from_matrix(world * wp.transpose(local)))
    palm = center + u * (radius + hand.front_extent + params.start_clearance)
    return wp.transform(palm - wp.quat_rotate(q, hand.palm_center), q)


@wp.func
def _inside(p: wp.vec3, w: int, planes: wp.array2d(dtype=wp.vec4)) -> bool:
    for i in range(planes.shape[1]):
        pl = planes[w, i]
        if wp.dot(wp.vec3(pl[0], pl[1], pl[2]), p) + pl[3] < -1.0e-6:
            return False
    return True


@wp.kernel
def touch_step_kernel(
    # model
    hand: HandData,
    sdf: ObjectSDFData,
    holder: HolderGeometry,
    params: TouchParams,
    world_start: int,
    object_index: wp.array(dtype=wp.int32),
    object_centroid: wp.array(dtype=wp.vec3),
    object_center: wp.array(dtype=wp.vec3),
    object_radius: wp.array(dtype=float),
    planes: wp.array2d(dtype=wp.vec4),
    voxel_origin: wp.array(dtype=wp.vec3),
    fixed_pose: wp.array(dtype=wp.int32),
    # data in
    action_in: wp.array(dtype=wp.int32),
    reset_in: wp.array(dtype=wp.int32),
    # data in / out (state)
    episode_io: wp.array(dtype=wp.int32),
    step_io: wp.array(dtype=wp.int32),
    no_contact_io: wp.array(dtype=wp.int32),
    object_pose_io: wp.array(dtype=wp.transform),
    wrist_io: wp.array(dtype=wp.transform),
    wrist_start_io: wp.array(dtype=wp.transform),
    contacts_io: ContactBuffer,
    voxels_io: VoxelMemory,
    # data out
    move_fraction_out: wp.array(dtype=float),
    last_action_out: wp.array(dtype=wp.int32),
    finger_bend_out: wp.array2d(dtype=float),
    finger_stop_out: wp.array2d(dtype=wp.int32),
    touch_out: wp.array2d(dtype=float),
    visits_out: wp.array2d(dtype=wp.int32),
    done_out: wp.array(dtype=wp.int32),
):
    """One touch step of world ``w = world_start + tid``.

    ``holder`` is the holding hand of each world, an obstacle and a contact surface like the
    object wherever ``holder.active[w]`` (not during a reset: the explorer's approach comes
    before the holder's grasp). ``object_index`` (W,) picks the object of each world; ``object_centroid`` (O,) is each
    object's centroid in its own frame, ``object_center`` (W,) the world point it is placed at
    and ``object_radius`` (W,) its bounding radius about the centroid [m].

    With ``reset_in[w] != 0`` the world starts a new episode instead of acting: a random object
    rotation about ``object_center[w]`` (stored in ``object_pose_io``; kept as given there when
    ``fixed_pose[w] != 0``), a random wrist pose on the explorer's side facing the object,
    cleared buffers, and the approach: the wrist moves forward (palm normal) up to
    ``approach_distance`` until the hand meets the object. Otherwise action
    ``action_in[w]`` in [0, 12) moves the wrist: 0..5 translate by ``step_translate`` along
    +right, -right, +up, -up, +forward, -forward; 6..11 rotate by ``step_rotate`` about the same
    axes (through the palm centre), clipped to the largest safe fraction (object and workspace);
    ``ACTION_TOUCH`` (-1) touches in place (no move, the step count unchanged) and ``ACTION_SKIP``
    (-2) leaves the world untouched (its outputs keep their values). ``last_action_out`` (W,)
    holds the last action in [0, 12) carried out, -1 after a reset (a touch in place keeps it).
    Then every finger bends until an FSR region fires or it reaches its threshold, contacts are
    recorded, and the termination is evaluated into ``done_out`` (orientation limit, leaving the
    workspace, more than ``no_contact_limit`` steps without a touch, ``max_steps``).

    Shapes: W worlds, C contact capacity, H voxel slots; ``planes`` (W, 6) vec4; ``touch_out``
    (W, 20) in {0, 1}, finger-major (tip, bottom, left, right per finger); ``finger_bend_out``,
    ``finger_stop_out``, ``visits_out`` (W, 5); ``contacts_io`` and ``voxels_io`` as in
    ``warp_touch.kernels.memory``.
    """
    w = world_start + wp.tid()
    if reset_in[w] == 0 and action_in[w] == ACTION_SKIP:
        return
    obj = object_index[w]
    hw = int(-1)  # the holder of this world, an obstacle while it holds (never during a reset's approach)
    if reset_in[w] == 0 and holder.active[w] != 0:
        hw = w
    X_wrist = wrist_io[w]
    step_index = step_io[w]
    X_obj_inv = wp.transform_inverse(object_pose_io[w])
    if reset_in[w] != 0:
        episode = episode_io[w] + 1
        episode_io[w] = episode
        state = wp.rand_init(params.seed, w + episode * object_index.shape[0])
        q_obj = _random_quat(state)
        X_obj = wp.transform(object_center[w] - wp.quat_rotate(q_obj, object_centroid[obj]), q_obj)
        if fixed_pose[w] != 0:
            X_obj = object_pose_io[w]
        object_pose_io[w] = X_obj
        X_wrist = _start_wrist(hand, object_center[w], object_radius[w], state, params)
        contact_clear(w, contacts_io)
        voxel_clear(w, voxels_io)
        forward = wp.transform_vector(X_wrist, hand.axes[2])
        delta = forward * params.approach_distance
        X_obj_inv = wp.transform_inverse(X_obj)
        alpha = _sweep_wrist(hand, sdf, holder, -1, obj, X_obj_inv, X_wrist, delta, forward, 0.0, 1.0, params)
        X_wrist = _interp_pose(X_wrist, delta, forward, 0.0, wp.vec3(0.0), alpha)
        wrist_start_io[w] = X_wrist
        step_index = 0
        no_contact_io[w] = 0
        move_fraction_out[w] = alpha
        last_action_out[w] = -1
    elif action_in[w] >= 0:
        a = action_in[w]
        axis = wp.transform_vector(X_wrist, hand.axes[(a % 6) // 2])
        sign = 1.0
        if a % 2 == 1:
            sign = -1.0
        delta = wp.vec3(0.0)
        angle = float(0.0)
        alpha_max = float(1.0)
        if a < 6:
            delta = axis * (sign * params.step_translate)
            room = boundary_distance(wp.transform_get_translation(X_wrist), axis * sign, w, planes, _BIG)
            alpha_max = wp.min(1.0, room / params.step_translate)
        else:
            angle = sign * params.step_rotate
        alpha = _sweep_wrist(hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, delta, axis, angle, alpha_max, params)
        X_wrist = _interp_pose(X_wrist, delta, axis, angle, wp.transform_point(X_wrist, hand.palm_center), alpha)
        step_index = step_index + 1
        move_fraction_out[w] = alpha
        last_action_out[w] = a
    else:
        move_fraction_out[w] = 0.0
    wrist_io[w] = X_wrist
    step_io[w] = step_index

    touched = int(0)
    for f in range(NUM_FINGERS):
        touched += _touch_finger(
            w, hand, sdf, holder, hw, obj, X_obj_inv, X_wrist, f, step_index, params, voxel_origin[w],
            finger_bend_out, finger_stop_out, touch_out, visits_out, contacts_io, voxels_io,
        )
    if touched > 0:
        no_contact_io[w] = 0
    else:
        no_contact_io[w] = no_contact_io[w] + 1

    q_rel = wp.quat_inverse(wp.transform_get_rotation(wrist_start_io[w])) * wp.transform_get_rotation(X_wrist)
    axis_rel, angle_rel = wp.quat_to_axis_angle(q_rel)
    done = int(0)
    if wp.abs(angle_rel) > params.max_rotation:
        done = 1
    if no_contact_io[w] > params.no_contact_limit:
        done = 1
    if step_index >= params.max_steps:
        done = 1
    if not _inside(wp.transform_get_translation(X_wrist), w, planes):
        done = 1
    done_out[w] = done


def _split_clusters(points: np.ndarray, max_size: int) -> list[np.ndarray]:
    """Index sets of at most ``max_size`` points by recursive median splits along the widest axis."""
    todo, done = [np.arange(len(points))], []
    while todo:
        idx = todo.pop()
        if len(idx) <= max_size:
            done.append(idx)
            continue
        p = points[idx]
        axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
        order = idx[np.argsort(p[:, axis], kind="stable")]
        todo += [order[len(order) // 2:], order[: len(order) // 2]]
    return done


def _clustered(points: np.ndarray, groups: np.ndarray, max_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Order points into clusters of at most ``max_size`` that never mix groups (groups in
    ascending order). Returns (order, cluster_start)."""
    clusters = []
    for g in np.unique(groups):
        members = np.flatnonzero(groups == g)
        clusters += [members[c] for c in _split_clusters(points[members], max_size)]
    sizes = np.array([len(c) for c in clusters])
    return np.concatenate(clusters), np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)


def _spheres(points: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding spheres (centre = mean, radius) of the clusters [start[k], start[k + 1])."""
    centers, radii = [], []
    for a, b in zip(start[:-1], start[1:]):
        c = points[a:b].mean(axis=0)
        centers.append(c)
        radii.append(np.linalg.norm(points[a:b] - c, axis=1).max())
    return np.array(centers), np.array(radii)


def hand_data(hand, device=None, cluster_size: int = 16) -> HandData:
    """Pack a ``warp_touch.hand.HandModel`` into :class:`HandData`: the sweep proxies (all,
    wrist frame, open) and the bend proxies (the finger proxies, link frames), each ordered into
    spatial clusters of at most ``cluster_size`` with bounding spheres, plus the derived motion
    bounds. A second hand (the holder) is a second :class:`HandData`.

    Raises ``InputError`` for a hand description the kernels cannot use (a link without collision
    geometry, FSR regions off the fingers' second links)."""
    finger_all = hand.proxy_finger.numpy()
    link_all = hand.proxy_link.numpy()
    open_all = hand.proxy_positions_open()  # (P, 3) wrist frame, fingers open
    reach_all = np.maximum(hand.proxy_reach(), 1e-4)  # (P,) m/rad
    group_all = np.where(finger_all < 0, 0, 1 + 2 * finger_all + link_all - 1)
    if np.any(np.bincount(group_all, minlength=1 + 2 * NUM_FINGERS) == 0):
        raise InputError("hand description: the palm and every finger link need collision geometry")
    if np.any((hand.proxy_region.numpy() >= 0) & (link_all != 2)):
        raise InputError("hand description: FSR regions must lie on the fingers' second links")

    sweep_order, sweep_start = _clustered(open_all, group_all, cluster_size)
    sweep_pos = open_all[sweep_order]
    sweep_center, sweep_radius = _spheres(sweep_pos, sweep_start)

    bend = np.flatnonzero(finger_all >= 0)
    bend_size = cluster_size
    while True:  # fit every finger's clusters into the bend search's fixed-size bounds
        local_order, start = _clustered(hand.proxy_pos.numpy()[bend], group_all[bend], bend_size)
        per_finger = np.bincount(finger_all[bend][local_order][start[:-1]], minlength=NUM_FINGERS)
        if per_finger.max() <= MAX_FINGER_CLUSTERS:
            break
        bend_size *= 2
    order = bend[local_order]
    pos, link, finger, reach = hand.proxy_pos.numpy()[order], link_all[order], finger_all[order], reach_all[order]
    center, radius = _spheres(pos, start)  # a rigid cluster's mean maps to its mean
    cluster_finger = finger[start[:-1]]
    palm_center = np.asarray(hand.palm_center, dtype=np.float64)

    def arr(a, dtype):
        return wp.array(a, dtype=dtype, device=device)

    d = HandData()
    d.sweep_pos = arr(sweep_pos, wp.vec3)
    d.sweep_cluster_start = arr(sweep_start, wp.int32)
    d.sweep_cluster_center = arr(sweep_center, wp.vec3)
    d.sweep_cluster_radius = arr(sweep_radius, float)
    d.proxy_pos = arr(pos, wp.vec3)
    d.proxy_normal = arr(hand.proxy_normal.numpy()[order], wp.vec3)
    d.proxy_region = arr(hand.proxy_region.numpy()[order], wp.int32)
    d.proxy_reach = arr(reach, float)
    d.cluster_start = arr(start, wp.int32)
    d.cluster_link = arr(link[start[:-1]], wp.int32)
    d.cluster_center = arr(center, wp.vec3)
    d.cluster_radius = arr(radius, float)
    d.cluster_reach = arr(np.array([reach[a:b].max() for a, b in zip(start[:-1], start[1:])]), float)
    d.finger_cluster_start = arr(np.searchsorted(cluster_finger, np.arange(NUM_FINGERS + 1)), wp.int32)
    d.fingers = finger_chains(hand)
    d.finger_s_open = hand.finger_s_min
    d.finger_s_threshold = hand.finger_s_threshold
    d.front_extent = float(max(((open_all - palm_center) @ hand.axis_forward).max(), 0.0))
    d.axes = arr(np.stack([hand.axis_right, hand.axis_up, hand.axis_forward]), wp.vec3)
    d.palm_center = wp.vec3(*palm_center)
    return d


def holder_geometry(num_worlds: int, link_boxes=(), device=None) -> HolderGeometry:
    """An inactive :class:`HolderGeometry` for W worlds (``warp_touch.holder.Holder.place`` poses
    and activates it). ``link_boxes``: per link, its boxes' half extents (n_k, 3) [m] and their
    corners' bounding-sphere radius about the centres ``place`` gets (set here: radius only);
    empty (the default): no holder."""
    halves = [np.asarray(h, dtype=np.float32).reshape(-1, 3) for h, _r in link_boxes]
    g = HolderGeometry()
    g.link_box_start = wp.array(np.concatenate([[0], np.cumsum([len(h) for h in halves])]).astype(np.int32), dtype=wp.int32, device=device)
    g.box_half = wp.array(np.concatenate(halves) if halves else np.zeros((0, 3)), dtype=wp.vec3, device=device)
    g.box_radius = wp.array(np.linalg.norm(g.box_half.numpy(), axis=1), dtype=float, device=device)
    g.box_center = wp.zeros((num_worlds, g.box_half.shape[0]), dtype=wp.vec3, device=device)
    g.link_radius = wp.array(np.array([r for _h, r in link_boxes], dtype=np.float32), dtype=float, device=device)
    g.link_center = wp.zeros((num_worlds, len(halves)), dtype=wp.vec3, device=device)
    g.hand_center = wp.zeros(num_worlds, dtype=wp.vec3, device=device)
    g.hand_radius = wp.zeros(num_worlds, dtype=float, device=device)
    g.box_inv = wp.zeros((num_worlds, g.box_half.shape[0]), dtype=wp.transform, device=device)
    g.active = wp.zeros(num_worlds, dtype=wp.int32, device=device)
    return g


def touch_params(config, seed: int) -> TouchParams:
    """:class:`TouchParams` from a ``warp_touch.env.TouchConfig``: every field of the config's
    name, except those the kernel takes in another form (the start cone as its cosine, the
    explorer side as a vec3, the exact-query switch as an int) and ``seed`` (31 bits kept)."""
    derived = {
        "exact_queries": int(config.exact_queries),
        "start_cone_cos": float(np.cos(np.radians(config.start_cone_deg))),
        "explorer_side": wp.vec3(*config.explorer_side),
        "seed": int(seed) & 0x7FFFFFFF,
    }
    params = TouchParams()
    for name in TouchParams.vars:
        setattr(params, name, derived[name] if name in derived else getattr(config, name))
    return params


def touch_step(model, state, reset: wp.array, action: wp.array, world_start: int = 0, world_count: int | None = None) -> None:
    """Launch :func:`touch_step_kernel` for the worlds [world_start, world_start + world_count)
    (all worlds by default); one CPU launch runs on one thread, so disjoint world ranges may be
    launched from threads at once.

    Args:
        model: a ``warp_touch.env.TouchModel`` (its ``hand_data``, ``sdf``, ``holder_geometry``, ``params``, the
            per-object and per-world placement arrays, ``planes``, ``voxel_origin``,
            ``fixed_pose``).
        state: a ``warp_touch.env.TouchState``, updated in place.
        reset: (W,) int32, nonzero: the world starts a new episode instead of acting.
        action: (W,) int32, the action of each world (``touch_step_kernel``).
    """
    s = state
    wp.launch(
        touch_step_kernel,
        dim=model.object_index.shape[0] - world_start if world_count is None else world_count,
        inputs=[
            model.hand_data, model.sdf.data, model.holder_geometry, model.params, world_start, model.object_index, model.object_centroid,
            model.object_center, model.object_radius, model.planes, model.voxel_origin, model.fixed_pose, action, reset,
            s.episode, s.step, s.no_contact, s.object_pose, s.wrist, s.wrist_start, s.contacts, s.voxels,
        ],
        outputs=[s.move_fraction, s.last_action, s.finger_bend, s.finger_stop, s.touch, s.visits, s.done],
        device=model.object_index.device,
    )
