"""The touch env against independent references: a NumPy bisection on the hand's kinematics for
a finger closing onto a plane, Open3D's exact signed distance (not ours) for penetration and
contact accuracy over random steps, determinism, and bad input."""

import numpy as np
import pytest
import open3d as o3d
from scipy.spatial.transform import Rotation

from conftest import CONCAVE_MESHES, concave_mesh
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import GridExplorer, RandomExplorer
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

    s_min, s_max = hand.finger_s_min.numpy(), hand.finger_s_threshold.numpy()
    finger = hand.proxy_finger.numpy()
    checked = 0
    for f in range(5):
        def gap(s):
            bends = s_min.copy()
            bends[f] = s
            pts, _ = hand.proxy_points_world(pose[None, :3], pose[None, 3:], bends[None])
            return pts[0][finger == f][:, 2].min() - top - cfg.contact_tol

        grid = np.linspace(s_min[f], s_max[f], 400)
        gaps = np.array([gap(s) for s in grid])
        if (gaps > 0).all():  # this finger cannot reach the plane: it must stop at its threshold
            assert bend[f] == pytest.approx(s_max[f], abs=1e-6)
            continue
        k = int(np.argmax(gaps <= 0))
        assert k > 0
        lo, hi = grid[k - 1], grid[k]
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if gap(mid) > 0 else (lo, mid)
        assert abs(bend[f] - lo) < np.radians(0.5), (f, bend[f], lo, stop[f])
        checked += 1
    assert checked >= 3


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
