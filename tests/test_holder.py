"""The holding hand and its scripted grasp expert, checked independently of the touch kernels:
trimesh distances to the object and link meshes, the link collision primitives' analytic signed
distances (``hand.shape_sdf``), the Ferrari-Canny epsilon recomputed from the reported contacts."""

import newton
import numpy as np
import pytest
import trimesh

from warp_touch import grasp
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.hand import collision_shapes, link_label, shape_sdf
from warp_touch.hand_links import LINK_NAMES, link_meshes, link_poses
from warp_touch.holder import NUM_HOLDER_TOUCH, HolderConfig
from warp_touch.objects import make_primitive
from warp_touch.shapes import random_shape
from warp_touch.transforms import transform_to_matrix

WORLDS = 4


def _objects():
    return [
        make_primitive("cuboid", (0.08, 0.06, 0.1)),
        make_primitive("cylinder", (0.035, 0.12)),
        make_primitive("sphere", 0.045),
        random_shape(np.random.default_rng(5)),
    ]


@pytest.fixture(scope="module")
def held():
    env = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu", holder=HolderConfig())
    env.reset()
    yield env
    env.close()


def _posed_link_points(hand, wrist, bend, count=4000, seed=0):
    """Surface samples of every link mesh of ``hand`` at wrist (7,) and bends (5,), world [m]."""
    meshes = link_meshes(hand)
    poses = link_poses(hand, wrist[None], bend[None])
    rng = np.random.default_rng(seed)
    points = []
    for name, mesh in meshes.items():
        samples, _ = trimesh.sample.sample_surface(mesh, count // len(meshes), seed=int(rng.integers(1 << 30)))
        samples = np.concatenate([samples, mesh.vertices])
        m = transform_to_matrix(poses[name][0])
        points.append(samples @ m[:3, :3].T + m[:3, 3])
    return np.concatenate(points)


def _link_shapes(hand):
    """{link name: its collision primitives} of ``hand``'s URDF (link frames)."""
    builder = newton.ModelBuilder()
    builder.add_urdf(str(hand.urdf_path), floating=False)
    names = [link_label(n) for n in builder.body_label]
    return {names[b]: s for b, s in collision_shapes(builder).items() if names[b] in LINK_NAMES}


def _hand_sdf(hand, wrist, bend, points):
    """Signed distance [m] of world points (N, 3) to ``hand``'s links at wrist (7,), bends (5,)."""
    poses = link_poses(hand, wrist[None], bend[None])
    d = np.full(len(points), np.inf)
    for name, shapes in _link_shapes(hand).items():
        m = transform_to_matrix(poses[name][0])
        local = (points - m[:3, 3]) @ m[:3, :3]
        for shape in shapes:
            d = np.minimum(d, shape_sdf(shape, local))
    return d


def _object_world(env, w):
    obj = env.model.objects[int(env.model.object_index.numpy()[w])].to_trimesh()
    return obj.apply_transform(env.object_pose_matrix(w))


def test_the_expert_finds_stable_grasps(held):
    report = held.holder_report
    assert report["stable"].sum() >= WORLDS - 1
    assert (report["epsilon"][report["stable"]] > 0).all() and (report["epsilon"][~report["stable"]] == 0).all()
    assert held.state.holder_touch.numpy().shape == (WORLDS, NUM_HOLDER_TOUCH)


def test_reported_epsilon_is_that_of_both_hands_contacts(held):
    """The epsilon recomputed from the explorer's contacts and the holder's 24 touch states' contacts."""
    s = held.state
    touch, points, normals = s.holder_touch.numpy(), s.holder_contact_point.numpy(), s.holder_contact_normal.numpy()
    for w in np.flatnonzero(held.holder_report["stable"]):
        ex = held.contacts(w)
        fired = touch[w] > 0
        p = np.concatenate([ex["points"], points[w, fired]])
        n = np.concatenate([ex["normals"], normals[w, fired]])
        center = held.model.object_center.numpy()[w]
        radius = held.model.object_radius.numpy()[w]
        eps = grasp.grasp_epsilon(p, n, center, radius, mu=held.holder.config.friction)[0]
        assert eps == pytest.approx(held.holder_report["epsilon"][w], rel=1e-6)


def test_no_holder_link_inside_the_object_at_a_stable_grasp(held):
    s = held.state
    wrist, bend = s.holder_wrist.numpy().astype(np.float64), s.holder_bend.numpy().astype(np.float64)
    for w in np.flatnonzero(held.holder_report["stable"]):
        pts = _posed_link_points(held.holder.hand, wrist[w], bend[w], seed=w)
        depth = trimesh.proximity.signed_distance(_object_world(held, w), pts)  # positive inside
        assert depth.max() < 1e-3, f"world {w}: a holder link is {1e3 * depth.max():.2f} mm inside the object"


def test_the_two_hands_do_not_overlap(held):
    s = held.state
    hw, hb = s.holder_wrist.numpy().astype(np.float64), s.holder_bend.numpy().astype(np.float64)
    ew, eb = s.wrist.numpy().astype(np.float64), s.finger_bend.numpy().astype(np.float64)
    for w in np.flatnonzero(held.holder_report["stable"]):
        pts = _posed_link_points(held.holder.hand, hw[w], hb[w], seed=w)
        assert _hand_sdf(held.model.hand, ew[w], eb[w], pts).min() > 0.0


def test_holder_contacts_lie_on_the_object_and_on_the_holder(held):
    """Every firing touch state's contact is within the contact band of the object's surface
    (trimesh) and on the holder's link surface (its collision primitives)."""
    s = held.state
    touch, points = s.holder_touch.numpy(), s.holder_contact_point.numpy().astype(np.float64)
    wrist, bend = s.holder_wrist.numpy().astype(np.float64), s.holder_bend.numpy().astype(np.float64)
    band = held.config.contact_tol + held.config.converge_tol
    fired_any = 0
    for w in np.flatnonzero(held.holder_report["stable"]):
        fired = touch[w] > 0
        fired_any += fired.sum()
        p = points[w, fired]
        _, dist, _ = trimesh.proximity.closest_point(_object_world(held, w), p)
        assert dist.max() <= band + 2e-4
        assert np.abs(_hand_sdf(held.holder.hand, wrist[w], bend[w], p)).max() < 1e-4
    assert fired_any > 0


def test_the_holder_leaves_the_explorers_reset_unchanged():
    """Worlds whose grasp needed no new object pose keep the explorer's reset of an env without a
    holder bit for bit (the holder only adds its own state)."""
    plain = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu")
    plain.reset()
    held = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu", holder=HolderConfig(candidates=4, rounds=1, max_poses=1))
    held.reset()
    assert plain.state.holder_wrist is None and plain.holder is None
    for name in ("wrist", "object_pose", "finger_bend", "touch", "boundary", "memory"):
        np.testing.assert_array_equal(getattr(plain.state, name).numpy(), getattr(held.state, name).numpy())
    for w in range(WORLDS):
        for key, value in plain.contacts(w).items():
            np.testing.assert_array_equal(value, held.contacts(w)[key])


def test_seeded_grasps_are_identical():
    cfg = HolderConfig(candidates=4, rounds=2, max_poses=2)
    runs = []
    for seed in (2, 2, 3):
        env = TouchEnv(_objects()[:2], 2, TouchConfig(), seed=seed, device="cpu", holder=cfg)
        env.reset()
        runs.append((env.state.holder_wrist.numpy(), env.state.holder_touch.numpy(), env.holder_report["epsilon"].copy()))
        env.close()
    for a, b in zip(runs[0], runs[1]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_an_object_too_large_for_the_two_hands_is_refused():
    with pytest.raises(InputError, match="too large for the two hands"):
        TouchEnv([make_primitive("cuboid", (0.3, 0.3, 0.3))], 1, device="cpu", holder=HolderConfig())


def test_bad_holder_settings_are_refused():
    with pytest.raises(InputError, match="candidates"):
        TouchEnv(_objects()[:1], 1, device="cpu", holder=HolderConfig(candidates=0))


