import warnings
"""The touch env against independent references: a NumPy bisection on the hand's kinematics for
a finger closing onto a plane or a rod (contact, blocked and iteration stops), Open3D's exact
signed distance (not ours) for penetration and contact accuracy over random steps, the
terminations and the full buffers' counts replayed in NumPy, determinism, and bad input."""

import numpy as np
import pytest
import open3d as o3d
from scipy.spatial.transform import Rotation

from conftest import CONCAVE_MESHES, concave_mesh
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import GridExplorer, RandomExplorer
from warp_touch.kernels import touch as touch_kernels
from warp_touch.objects import make_primitive


def _palm_down_pose(hand, height: float) -> np.ndarray:
    """Wrist pose (7,) whose palm normal points down (-z), fingers along +y, the palm centre at
    (0, -0.05, height)."""
    local = np.stack([hand.axis_right, hand.axis_up, hand.axis_forward], axis=1)
    world = np.stack([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], axis=1)
    R = world @ local.T
    palm = np.array([0.0, -0.05, height])  # fingers along +y, over the slab
    return np.concatenate([palm - R @ hand.palm_center, Rotation.from_matrix(R).as_quat()])


@pytest.mark.parametrize("exact", [True, False])
def test_finger_stops_where_numpy_bisection_predicts(device, exact):
    slab = make_primitive("cuboid", (0.3, 0.3, 0.02))
    cfg = TouchConfig(exact_queries=exact)
    env = TouchEnv([slab], 1, config=cfg, device=device)
    env.set_object_poses(np.eye(4)[None])
    env.reset()
    hand = env.model.hand
    top = 0.01  # the slab's top face is z = 0.01
    # a height at which the open hand clears the slab but the fingers reach it when bending
    open_pts, _ = hand.proxy_points_world(np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]]), hand.finger_s_min.numpy()[None])
    pose = _palm_down_pose(hand, 0.0)
    R = Rotation.from_quat(pose[3:]).as_matrix()
    lowest = ((open_pts[0] @ R.T)[:, 2] + pose[2]).min()
    pose[2] += top - lowest + 0.01  # the open hand 1 cm above the slab
    env.touch_at(pose[None])
    bend = env.state.finger_bend.numpy()[0]
    stop = env.state.finger_stop.numpy()[0]

    s_max = hand.finger_s_threshold.numpy()
    checked = 0
    for f in range(5):
        hit = _numpy_contact_bend(hand, pose, f, lambda p: p[:, 2] - top, cfg.contact_tol)
        if hit is None:  # this finger cannot reach the plane: it must stop at its threshold
            assert bend[f] == pytest.approx(s_max[f], abs=1e-6)
            continue
        assert abs(bend[f] - hit[0]) < np.radians(0.5), (f, bend[f], hit[0], stop[f])
        checked += 1
    assert checked >= 3


def _numpy_contact_bend(hand, pose, f: int, distance, contact_tol: float):
    """(bend, world proxy points there) where finger f, bending from open with the wrist at
    ``pose`` (7,) and the other fingers open, first brings a proxy within ``contact_tol`` of the
    surface, by a 400-sample scan and 40 bisections on the hand's kinematics; ``distance``
    maps (N, 3) world points to their distances [m]. None when it reaches its threshold first."""
    s_min, s_max = hand.finger_s_min.numpy(), hand.finger_s_threshold.numpy()
    finger = hand.proxy_finger.numpy()

    def points(s):
        bends = s_min.copy()
        bends[f] = s
        return hand.proxy_points_world(pose[None, :3], pose[None, 3:], bends[None])[0][0]

    def gap(s):
        return distance(points(s)[finger == f]).min() - contact_tol

    grid = np.linspace(s_min[f], s_max[f], 400)
    gaps = np.array([gap(s) for s in grid])
    if (gaps > 0).all():
        return None
    k = int(np.argmax(gaps <= 0))
    assert k > 0
    lo, hi = grid[k - 1], grid[k]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) > 0 else (lo, mid)
    return lo, points(lo)


def _box_distance(points, center, half):
    """Signed distance [m] of (N, 3) points to the axis-aligned box (centre, half extents)."""
    q = np.abs(points - center) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _rod_under_the_fingers(device, config):
    """A 20 cm rod (12 mm deep, 10 mm high) across the palm-down hand's first finger links, 4 mm
    below their lowest point and clear of the palm's front face; the env and its wrist pose."""
    half = np.array([0.1, 0.006, 0.005])
    center = np.array([0.0, 0.014, -0.019])
    env = TouchEnv([make_primitive("cuboid", tuple(2 * half))], 1, config=config, device=device)
    pose_obj = np.eye(4)
    pose_obj[:3, 3] = center
    env.set_object_poses(pose_obj[None])
    env.reset()
    pose = _palm_down_pose(env.model.hand, 0.0)
    return env, pose, center, half


def test_finger_stopped_by_a_link_without_sensors_is_blocked(device):
    """Each finger closing onto a rod under its first links stops where a NumPy bisection on the
    hand's kinematics puts its first contact; it stops blocked, with no touch state and no
    contact recorded, exactly where no FSR proxy lies within the contact band there (the
    analytic box distance), else at a contact."""
    cfg = TouchConfig()
    env, pose, center, half = _rod_under_the_fingers(device, cfg)
    hand = env.model.hand
    before = len(env.contacts(0)["finger"])  # those of the reset's approach
    env.touch_at(pose[None])
    bend, stop = env.state.finger_bend.numpy()[0], env.state.finger_stop.numpy()[0]
    touch = env.state.touch.numpy()[0].reshape(5, 4)
    fingers = env.contacts(0)["finger"][before:]
    finger, region = hand.proxy_finger.numpy(), hand.proxy_region.numpy()
    band = cfg.contact_tol + cfg.converge_tol
    blocked = 0
    for f in range(5):
        hit = _numpy_contact_bend(hand, pose, f, lambda p: _box_distance(p, center, half), cfg.contact_tol)
        if hit is None:
            assert stop[f] == touch_kernels.STOP_THRESHOLD
            continue
        s_hit, pts = hit
        assert abs(bend[f] - s_hit) < np.radians(0.5), (f, bend[f], s_hit)
        sensing = _box_distance(pts[(finger == f) & (region >= 0)], center, half)
        if sensing.min() > band + 2e-4:
            assert stop[f] == touch_kernels.STOP_BLOCKED, f
            assert not touch[f].any() and f not in fingers
            blocked += 1
        elif sensing.min() < band - 2e-4:
            assert stop[f] == touch_kernels.STOP_CONTACT, f
    assert blocked >= 3
    env.close()


def test_iteration_limit_stops_fingers_short_of_contact(device):
    """With one bend iteration every finger stops with reason iterations, never past the bend of
    its first contact (NumPy bisection) and without a touch or a contact."""
    env, pose, center, half = _rod_under_the_fingers(device, TouchConfig(max_iterations=1))
    hand = env.model.hand
    before = len(env.contacts(0)["points"])
    env.touch_at(pose[None])
    bend, stop = env.state.finger_bend.numpy()[0], env.state.finger_stop.numpy()[0]
    np.testing.assert_array_equal(stop, touch_kernels.STOP_ITERATIONS)
    assert not env.state.touch.numpy().any() and len(env.contacts(0)["points"]) == before
    s_max = hand.finger_s_threshold.numpy()
    for f in range(5):
        hit = _numpy_contact_bend(hand, pose, f, lambda p: _box_distance(p, center, half), env.config.contact_tol)
        assert bend[f] <= (s_max[f] if hit is None else hit[0]) + 1e-6
    assert (bend > hand.finger_s_min.numpy()).any()
    env.close()


@pytest.mark.parametrize("exact", [True, False])
@pytest.mark.parametrize("action", [4, 5, 6, 7])
def test_move_is_clipped_where_numpy_predicts(device, action, exact):
    """The open hand 4 mm above a slab, palm down: +forward (down) and the two tilts about the
    right axis are clipped where the lowest proxy meets move_margin (NumPy bisection on the
    rigidly moved proxies), -forward (up) runs whole. The explorer's side is +z, so the
    workspace (the wrist above the slab's mid-plane) does not clip these moves. With the grid
    alone the move stops early by at most the grid's error bound (sqrt(3) node spacings)."""
    slab = make_primitive("cuboid", (0.3, 0.3, 0.02))
    cfg = TouchConfig(explorer_side=(0.0, 0.0, 1.0), exact_queries=exact)
    env = TouchEnv([slab], 1, config=cfg, device=device)
    env.set_object_poses(np.eye(4)[None])
    env.reset()
    hand = env.model.hand
    top = 0.01
    local = hand.proxy_positions_open()  # (P, 3) wrist frame
    pose = _palm_down_pose(hand, 0.0)
    R = Rotation.from_quat(pose[3:]).as_matrix()
    pose[2] = top + 0.004 - (local @ R.T)[:, 2].min()
    env.touch_at(pose[None])
    env.step(np.array([action]), auto_reset=False)
    alpha = float(env.state.move_fraction.numpy()[0])

    axes = R @ np.stack([hand.axis_right, hand.axis_up, hand.axis_forward], axis=1)
    axis = axes[:, (action % 6) // 2] * (1.0 if action % 2 == 0 else -1.0)
    pivot = R @ hand.palm_center + pose[:3]
    points = local @ R.T + pose[:3]

    def clearance(a):
        if action < 6:
            moved = points + a * cfg.step_translate * axis
        else:
            moved = pivot + (points - pivot) @ Rotation.from_rotvec(a * cfg.step_rotate * axis).as_matrix().T
        return moved[:, 2].min() - top - cfg.move_margin

    if clearance(1.0) >= 0:
        assert alpha == pytest.approx(1.0, abs=1e-6)
        return
    assert clearance(0.0) > 0.002
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clearance(mid) >= 0 else (lo, mid)
    assert lo > 0.1
    assert alpha <= lo + 1e-4
    if exact:
        assert alpha == pytest.approx(lo, abs=0.01)
    else:
        assert clearance(alpha) <= np.sqrt(3.0) * env.model.sdf.grids[0].spacing + 1e-4


def _signed_distance_scene(obj):
    """Open3D's ray-casting scene of the object: an exact signed distance independent of ours
    (its sign by a vote of 5 rays: a single axis-aligned ray can graze a box edge)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(obj.vertices, o3d.core.float32), o3d.core.Tensor(obj.faces, o3d.core.uint32))
    return scene


def _to_object_frame(points_world, pose_xyzw):
    """(W, N, 3) world points to each world's object frame; pose (W, 7) x y z qx qy qz qw."""
    R = Rotation.from_quat(pose_xyzw[:, 3:]).as_matrix()
    return np.einsum("wnj,wjk->wnk", points_world - pose_xyzw[:, None, :3], R)


def _check_steps(obj, steps: int, worlds: int, device, exact: bool):
    """Deepest penetration of any hand proxy (fingers open after each move and bent at each
    stop), the least distance of the open hand's proxies after a move, and the largest distance
    of a recorded contact from the surface, over random steps."""
    env = TouchEnv([obj], worlds, seed=1, device=device, config=TouchConfig(exact_queries=exact))
    env.reset()
    agent = RandomExplorer(env, seed=1)
    scene = _signed_distance_scene(obj)
    hand = env.model.hand
    s_open = np.broadcast_to(hand.finger_s_min.numpy(), (worlds, 5))
    deepest, closest_open, farthest, n_contacts = 0.0, np.inf, 0.0, 0
    for _ in range(steps):
        prev_count = env.state.contacts.count.numpy().copy()
        restarted = env.state.done.numpy().astype(bool)
        env.step(agent.act())
        wrist, pose = env.state.wrist.numpy(), env.state.object_pose.numpy()
        for bends in (s_open, env.state.finger_bend.numpy()):
            pts, _ = hand.proxy_points_world(wrist[:, :3], wrist[:, 3:], bends)
            local = _to_object_frame(pts, pose).reshape(-1, 3).astype(np.float32)
            d = scene.compute_signed_distance(o3d.core.Tensor(local), nsamples=5).numpy()
            deepest = max(deepest, -d.min())
            if bends is s_open:
                closest_open = min(closest_open, d.min())
        count, points = env.state.contacts.count.numpy(), env.state.contacts.point.numpy()
        for w in range(worlds):
            new = points[w, 0 if restarted[w] else prev_count[w]:count[w]]
            if len(new):
                local = _to_object_frame(new[None], pose[w:w + 1])[0].astype(np.float32)
                farthest = max(farthest, scene.compute_distance(o3d.core.Tensor(local)).numpy().max())
                n_contacts += len(new)
    env.close()
    return deepest, closest_open, farthest, n_contacts


@pytest.mark.parametrize("name, exact", [("box", False), ("cylinder", False)] + [(m, e) for m in CONCAVE_MESHES for e in (False, True)])
def test_random_steps_never_penetrate_and_contacts_lie_on_the_surface(device, name, exact):
    """Over 10,048 random steps: no proxy more than 1 mm inside, the open hand never nearer
    than ``move_margin`` after a move, and every contact within the contact band (1.6 mm) of
    the surface, in both query modes."""
    if name in CONCAVE_MESHES:
        obj = concave_mesh(name)
    elif name == "box":
        obj = make_primitive("cuboid", (0.08, 0.12, 0.16))
    else:
        obj = make_primitive("cylinder", (0.035, 0.14))
    worlds, steps = 64, 157  # 10,048 env steps
    pen, closest_open, contact, n = _check_steps(obj, steps, worlds, device, exact)
    cfg = TouchConfig()
    assert n > 100
    assert pen <= 0.001
    assert closest_open >= cfg.move_margin - 2e-5
    assert contact <= cfg.contact_tol + cfg.converge_tol + 2e-5


@pytest.mark.parametrize("condition", ["rotation", "workspace", "no_contact", "max_steps"])
def test_termination_matches_numpy(device, condition):
    """With one termination condition in reach and the others out of it, ``done`` after each of
    30 random steps (16 worlds, no resets) is that condition evaluated in NumPy on the state:
    the wrist turned more than ``max_rotation`` from its start (scipy's rotation angle), the
    wrist outside a workspace plane, more than ``no_contact_limit`` consecutive steps without a
    touch (counted from the touch states), the step count at ``max_steps``. Both outcomes occur."""
    settings = {"max_rotation": 100.0, "workspace_margin": 1.0, "no_contact_limit": 1000, "max_steps": 1000}
    settings.update({"rotation": {"max_rotation": 0.25}, "workspace": {"workspace_margin": 0.0},
                     "no_contact": {"no_contact_limit": 2}, "max_steps": {"max_steps": 12}}[condition])
    env = TouchEnv([make_primitive("cuboid", (0.08, 0.12, 0.16))], 16, config=TouchConfig(**settings), seed=3, device=device)
    env.reset()
    agent = RandomExplorer(env, seed=4)
    cfg = env.config
    planes = env.model.planes.numpy()
    no_touch = np.where(env.state.touch.numpy().any(axis=1), 0, 1)  # the reset's touch counts
    outcomes = []
    for step in range(1, 31):
        done = env.step(agent.act(), auto_reset=False).numpy().astype(bool)
        wrist, start = env.state.wrist.numpy(), env.state.wrist_start.numpy()
        no_touch = np.where(env.state.touch.numpy().any(axis=1), 0, no_touch + 1)
        if condition == "rotation":
            angle = (Rotation.from_quat(start[:, 3:]).inv() * Rotation.from_quat(wrist[:, 3:])).magnitude()
            expected, clear = angle > cfg.max_rotation, np.abs(angle - cfg.max_rotation) > 1e-4
        elif condition == "workspace":
            inside = np.einsum("wpi,wi->wp", planes[:, :, :3], wrist[:, :3]) + planes[:, :, 3]
            expected, clear = inside.min(axis=1) < 0.0, np.abs(inside).min(axis=1) > 1e-5
        elif condition == "no_contact":
            expected, clear = no_touch > cfg.no_contact_limit, np.ones(16, dtype=bool)
        else:
            expected, clear = np.full(16, step >= cfg.max_steps), np.ones(16, dtype=bool)
        np.testing.assert_array_equal(done[clear], expected[clear])
        outcomes += list(expected[clear])
    assert any(outcomes) and not all(outcomes)
    env.close()


def test_full_buffers_count_what_they_drop(device):
    """Contact buffers of 8 and voxel tables of 8 slots (6 voxels) filled by 20 random steps in
    16 worlds: each world keeps the first 8 contacts of the same run with room for all, counts the
    rest as dropped, and counts as turned away exactly the touches whose voxel (the finger's first
    contact of the step, NumPy voxel keys) is new once 6 voxels are in use; a reset clears both."""
    obj = make_primitive("cuboid", (0.08, 0.12, 0.16))

    def run(capacity):
        env = TouchEnv([obj], 16, config=TouchConfig(contact_capacity=capacity, voxel_capacity=capacity), seed=2, device=device)
        env.reset()
        agent = RandomExplorer(env, seed=2)
        for _ in range(20):
            env.step(agent.act(), auto_reset=False)
        out = [env.contacts(w) for w in range(16)], env.dropped(), env.model.voxel_origin.numpy()
        env.reset()  # a new episode starts both counts anew
        assert not any(v.any() for v in env.dropped().values())
        env.close()
        return out

    full, dropped, origin = run(8)
    every, none_dropped, _ = run(4096)
    np.testing.assert_array_equal(none_dropped["contacts"], 0)
    np.testing.assert_array_equal(none_dropped["voxel_visits"], 0)
    size = TouchConfig().voxel_size
    for w in range(16):
        n = len(every[w]["points"])
        np.testing.assert_array_equal(full[w]["points"], every[w]["points"][:8])
        assert dropped["contacts"][w] == max(n - 8, 0)
        voxels, rejected, seen = set(), 0, set()
        for p, step, finger in zip(every[w]["points"], every[w]["step"], every[w]["finger"]):
            if (step, finger) in seen:
                continue
            seen.add((step, finger))
            key = tuple(np.floor((p - origin[w]) / np.float32(size)).astype(int))
            if key not in voxels and len(voxels) * 4 >= 8 * 3:
                rejected += 1
            else:
                voxels.add(key)
        assert dropped["voxel_visits"][w] == rejected, w
    assert (dropped["contacts"] > 0).sum() >= 12 and (dropped["voxel_visits"] > 0).sum() >= 4


def test_explore_warns_about_what_it_dropped():
    """``explore`` with buffers too small for its steps warns and records the counts."""
    from warp_touch.explore import explore

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = explore(make_primitive("cuboid", (0.08, 0.12, 0.16)), "grid", 30,
                      config=TouchConfig(contact_capacity=16, voxel_capacity=8), progress=False)
    said = " | ".join(str(w.message) for w in caught)
    assert len(run.points) == 16 and run.meta["dropped"]["contacts"] > 0 and run.meta["dropped"]["voxel_visits"] > 0
    assert f"{run.meta['dropped']['contacts']} contacts past the contact buffer's capacity of 16" in said
    assert f"{run.meta['dropped']['voxel_visits']} touches are not in it" in said


def test_same_seed_same_run(device):
    obj = make_primitive("cuboid", (0.08, 0.12, 0.16))

    def run(seed):
        env = TouchEnv([obj], 8, seed=seed, device=device)
        env.reset()
        agent = GridExplorer(env)
        for _ in range(20):
            env.step(agent.act())
        out = (env.state.wrist.numpy().copy(), env.state.contacts.point.numpy().copy(), env.state.touch.numpy().copy())
        env.close()
        return out

    a, b, c = run(5), run(5), run(6)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_bad_input(device):
    obj = make_primitive("cuboid", (0.08, 0.12, 0.16))
    with pytest.raises(InputError, match="num_worlds"):
        TouchEnv([obj], 0, device=device)
    env = TouchEnv([obj], 2, device=device)
    env.reset()
    with pytest.raises(InputError, match="actions"):
        env.step(np.array([0, 12]))
    with pytest.raises(InputError, match="actions"):
        env.step(np.array([0.5, 1.0]))
    bad = np.tile(np.eye(4), (2, 1, 1))
    bad[0, 0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        env.set_object_poses(bad)
    env.close()
