"""The holding hand and its scripted grasp expert, checked independently of the touch kernels:
trimesh distances to the object and link meshes, the link collision primitives' analytic signed
distances (``hand.shape_sdf``), the Ferrari-Canny epsilon recomputed from the reported contacts."""

import numpy as np
import pytest
import trimesh
import warp as wp

from warp_touch import grasp
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.hand import HandModel
from warp_touch.hand_links import link_meshes, link_poses
from warp_touch.kernels import touch as touch_kernels
from warp_touch.holder import NUM_HOLDER_TOUCH, SLOTS, HolderConfig, hand_distance, holder_contact_mask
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


def _hand_sdf(hand, wrist, bend, points):
    """Signed distance [m] of world points to ``hand``'s link boxes (``hand.shape_sdf``, NumPy)."""
    return hand_distance(hand, wrist, bend, points)


def _object_world(env, w, pose=None):
    """World ``w``'s object mesh at ``pose`` (4, 4) (default: its current pose)."""
    obj = env.model.objects[int(env.model.object_index.numpy()[w])].to_trimesh()
    return obj.apply_transform(env.object_pose_matrix(w) if pose is None else pose)


@wp.kernel
def _holder_distance_kernel(
    holder: touch_kernels.HolderGeometry, hw: wp.array(dtype=wp.int32), points: wp.array(dtype=wp.vec3),
    bound: wp.array(dtype=float), out: wp.array(dtype=float),
):
    i = wp.tid()
    out[i] = touch_kernels.holder_distance(holder, hw[i], points[i], bound[i])


def test_the_holder_distance_is_exact_near_its_links_and_a_lower_bound_beyond(held):
    """``kernels.touch.holder_distance`` against the description's link boxes in NumPy
    (``hand_distance`` at the holder's recorded wrist and bends): the lesser of the bound and the
    exact distance below ``HOLDER_EXACT``, never more than either beyond; the bound where a world
    has no holder."""
    geometry, hand = held.model.holder_geometry, held.holder.hand
    worlds = np.flatnonzero(geometry.active.numpy())
    rng = np.random.default_rng(0)
    hw, local, exact = [], [], []
    for w in worlds:
        wrist, bend = held.state.holder_wrist.numpy()[w], held.state.holder_bend.numpy()[w]
        points = _posed_link_points(hand, wrist, bend, count=1000, seed=int(w))
        points = points + rng.normal(0.0, 0.015, points.shape)  # inside the links, near them and beyond 1 cm
        pose = held.object_pose_matrix(w)
        hw.append(np.full(len(points), w))
        local.append((points - pose[:3, 3]) @ pose[:3, :3])
        exact.append(hand_distance(hand, wrist, bend, points))
    hw, local, exact = np.concatenate(hw), np.concatenate(local), np.concatenate(exact)
    bound = np.where(rng.random(len(hw)) < 0.5, 1.0e6, rng.uniform(0.0, 0.04, len(hw)))
    hw[:200] = -1  # no holder
    out = wp.zeros(len(hw), dtype=float, device="cpu")
    wp.launch(_holder_distance_kernel, len(hw), [geometry, wp.array(hw.astype(np.int32), dtype=wp.int32, device="cpu"),
              wp.array(local.astype(np.float32), dtype=wp.vec3, device="cpu"),
              wp.array(bound.astype(np.float32), dtype=float, device="cpu"), out], device="cpu")
    out = out.numpy().astype(np.float64)
    np.testing.assert_allclose(out[:200], bound[:200], rtol=1e-6)
    out, exact, bound = out[200:], exact[200:], bound[200:]
    reference = np.minimum(bound, exact)
    near = reference < float(touch_kernels.HOLDER_EXACT)
    assert near.sum() > 1000 and (~near).sum() > 1000 and (exact < 0.0).sum() > 100
    np.testing.assert_allclose(out[near], reference[near], atol=1e-5)
    assert (out <= reference + 1e-5).all()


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
    held = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu", holder=HolderConfig(adjust_steps=2, rounds=1, max_poses=1))
    held.reset()
    assert plain.state.holder_wrist is None and plain.holder is None
    for name in ("wrist", "object_pose", "finger_bend", "touch", "boundary", "memory"):
        np.testing.assert_array_equal(getattr(plain.state, name).numpy(), getattr(held.state, name).numpy())
    for w in range(WORLDS):
        for key, value in plain.contacts(w).items():
            np.testing.assert_array_equal(value, held.contacts(w)[key])


def test_seeded_grasps_are_identical():
    cfg = HolderConfig(adjust_steps=3, rounds=2, max_poses=2)
    runs = []
    for seed in (2, 2, 3):
        env = TouchEnv(_objects()[:2], 2, TouchConfig(), seed=seed, device="cpu", holder=cfg)
        env.reset()
        runs.append((env.state.holder_wrist.numpy(), env.state.holder_touch.numpy(), env.holder_report["epsilon"].copy(),
                     env.holder_report["steps"].copy()))
        env.close()
    for a, b in zip(runs[0], runs[1]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_an_object_too_large_for_the_two_hands_is_refused():
    with pytest.raises(InputError, match="too large for the two hands"):
        TouchEnv([make_primitive("cuboid", (0.3, 0.3, 0.3))], 1, device="cpu", holder=HolderConfig())


@pytest.mark.parametrize("bad, message", [
    ({"rounds": 0}, "rounds"), ({"adjust_steps": -1}, "adjust_steps"), ({"mode": "bogus"}, "mode"),
    ({"policy": "holder.pt"}, "only with mode policy"),
])
def test_bad_holder_settings_are_refused(bad, message):
    with pytest.raises(InputError, match=message):
        TouchEnv(_objects()[:1], 1, device="cpu", holder=HolderConfig(**bad))




EXPLORE_WORLDS = 8
EXPLORE_STEPS = 250
CHECK_EVERY = 50
"""The link-surface checks look at every CHECK_EVERY-th step; the contacts are checked at every step."""


@pytest.fixture(scope="module")
def explored():
    """2,000 random explorer steps around the holder (8 worlds, one episode each, as ``explore``
    runs them); every step's wrist, bends and new contacts recorded."""
    env = TouchEnv(_objects(), EXPLORE_WORLDS, TouchConfig(), seed=4, device="cpu", holder=HolderConfig())
    env.reset()
    rng = np.random.default_rng(1)
    s = env.state
    log = {"wrist": [], "bend": [], "pose": [], "holder_wrist": [], "holder_bend": [], "active": []}
    contacts = []
    for _ in range(EXPLORE_STEPS):
        env.step(rng.integers(0, 12, EXPLORE_WORLDS), auto_reset=False)
        for key, a in (("wrist", s.wrist), ("bend", s.finger_bend), ("pose", s.object_pose),
                       ("holder_wrist", s.holder_wrist), ("holder_bend", s.holder_bend),
                       ("active", env.model.holder_geometry.active)):
            log[key].append(a.numpy().astype(np.float64))
        c = s.contacts
        count = c.count.numpy()
        for w in range(EXPLORE_WORLDS):  # the contacts added this step (the buffer restarts with an episode)
            new = c.step.numpy()[w, :count[w]] == s.step.numpy()[w]
            contacts.append((len(log["wrist"]) - 1, w, c.point.numpy()[w, :count[w]][new].astype(np.float64),
                             c.on_holder.numpy()[w, :count[w]][new].astype(bool)))
    yield env, {k: np.stack(v) for k, v in log.items()}, contacts
    env.close()


def test_no_explorer_link_enters_the_holder_and_no_proxy_the_object(explored):
    """The explorer's link surfaces (samples of its link meshes, bent at every step) stay out of
    the holder's boxes (their analytic signed distance); its proxies, which are what the kernel
    keeps clear, stay out of the object (trimesh). Link surface between proxies can reach
    further into an object's edge, as without a holder (``docs/holder.md`` measures it)."""
    env, log, _ = explored
    holder, hand = env.holder.hand, env.model.hand
    worst_holder, worst_object = np.inf, -np.inf
    for t in range(0, EXPLORE_STEPS, CHECK_EVERY):
        proxies, _ = hand.proxy_points_world(log["wrist"][t, :, :3], log["wrist"][t, :, 3:], log["bend"][t])
        for w in range(EXPLORE_WORLDS):
            pts = _posed_link_points(hand, log["wrist"][t, w], log["bend"][t, w], count=800, seed=t * EXPLORE_WORLDS + w)
            if log["active"][t, w]:
                worst_holder = min(worst_holder, _hand_sdf(holder, log["holder_wrist"][t, w], log["holder_bend"][t, w], pts).min())
            obj = _object_world(env, w, transform_to_matrix(log["pose"][t, w]))
            worst_object = max(worst_object, trimesh.proximity.signed_distance(obj, proxies[w].astype(np.float64)).max())
    assert worst_holder > -1e-3, f"an explorer link is {-1e3 * worst_holder:.2f} mm inside the holder"
    assert worst_object < 1e-3, f"an explorer proxy is {1e3 * worst_object:.2f} mm inside the object"
    # a world explores only from a stable grasp: one without keeps its start pose
    idle = log["active"][0] == 0
    assert idle.sum() <= 1
    np.testing.assert_array_equal(log["wrist"][:, idle], np.broadcast_to(log["wrist"][0, idle], log["wrist"][:, idle].shape))


def test_contacts_marked_on_holder_lie_on_its_links(explored):
    env, log, contacts = explored
    marked = 0
    for t, w, points, on_holder in contacts:
        if on_holder.any():
            d = _hand_sdf(env.holder.hand, log["holder_wrist"][t, w], log["holder_bend"][t, w], points[on_holder])
            assert np.abs(d).max() <= 2e-3
            marked += on_holder.sum()
    assert marked > 0, "no explorer contact landed on the holder: the check would be empty"


def test_the_drop_removes_every_contact_on_the_holder_and_few_others(explored):
    """``holder_contact_mask`` (the holder's description and recorded bends only) against the
    kernel's ground-truth marks of the same contacts."""
    env, log, contacts = explored
    dropped_marked = marked = dropped_unmarked = unmarked = 0
    for t, w, points, on_holder in contacts:
        if not len(points):
            continue
        drop = holder_contact_mask(env.holder.hand, log["holder_wrist"][t, w], log["holder_bend"][t, w], points)
        marked += on_holder.sum()
        dropped_marked += (drop & on_holder).sum()
        unmarked += (~on_holder).sum()
        dropped_unmarked += (drop & ~on_holder).sum()
    assert marked > 0 and dropped_marked == marked
    assert dropped_unmarked <= 0.03 * unmarked, f"{dropped_unmarked} of {unmarked} object contacts dropped"


def test_seeded_exploration_with_the_holder_is_identical():
    runs = []
    for _ in range(2):
        env = TouchEnv(_objects()[:2], 2, TouchConfig(), seed=9, device="cpu", holder=HolderConfig(adjust_steps=3))
        env.reset()
        rng = np.random.default_rng(3)
        for _ in range(10):
            env.step(rng.integers(0, 12, 2))
        runs.append([a.numpy() for a in (env.state.wrist, env.state.contacts.point, env.state.contacts.on_holder, env.state.holder_wrist)])
        env.close()
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)



def _holder_run(**holder):
    from warp_touch.io import RunData

    n = 3
    entries = {"holder_wrist_pose": np.array([0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0], np.float32),
               "holder_finger_bends": np.zeros(5, np.float32), "holder_points": np.zeros((2, 3), np.float32),
               "holder_normals": np.tile([0.0, 0.0, 1.0], (2, 1)).astype(np.float32), "on_holder": np.array([0, 1, 0], np.int8)}
    entries.update(holder)
    return RunData(points=np.zeros((n, 3), np.float32), normals=np.tile([1.0, 0.0, 0.0], (n, 1)).astype(np.float32),
                   step=np.zeros(n, np.int32), finger=np.zeros(n, np.int8), region=np.zeros(n, np.int8),
                   wrist_poses=np.array([[0, 0, 0, 0, 0, 0, 1.0]], np.float32),
                   holder={k: v for k, v in entries.items() if v is not None})


def test_holder_run_keys_round_trip_and_older_files_still_read(tmp_path):
    from warp_touch.io import read_cloud, read_run, write_run

    path = write_run(tmp_path / "held.npz", _holder_run())
    run = read_run(path)
    np.testing.assert_array_equal(run.holder["on_holder"], [0, 1, 0])
    assert run.holder["holder_points"].shape == (2, 3) and read_cloud(path).holder["holder_finger_bends"].shape == (5,)
    old = write_run(tmp_path / "old.npz", _holder_run(holder_wrist_pose=None, holder_finger_bends=None, holder_points=None,
                                                        holder_normals=None, on_holder=None))
    assert read_run(old).holder == {} and read_cloud(old).holder == {}


@pytest.mark.parametrize("bad, message", [
    ({"holder_wrist_pose": np.zeros(6, np.float32)}, "holder_wrist_pose"),
    ({"holder_wrist_pose": np.array([0, 0, 0, 0, 0, 0, 2.0], np.float32)}, "not unit"),
    ({"holder_finger_bends": None}, "come together"),
    ({"holder_normals": None}, "come together"),
    ({"on_holder": np.array([0, 2, 0], np.int8)}, "0 or 1"),
    ({"on_holder": np.zeros(2, np.int8)}, "on_holder"),
    ({"holder_points": np.full((2, 3), np.nan, np.float32)}, "NaN"),
])
def test_malformed_holder_keys_are_one_line_errors(tmp_path, bad, message):
    from warp_touch.io import read_run, write_run

    good = write_run(tmp_path / "good.npz", _holder_run())
    data = dict(np.load(good))
    for key, value in bad.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    path = tmp_path / "bad.npz"
    np.savez(path, **data)
    with pytest.raises(InputError, match=message) as err:
        read_run(path)
    assert "\n" not in str(err.value)
    with pytest.raises(InputError):
        write_run(tmp_path / "never.npz", _holder_run(**bad))
    assert not (tmp_path / "never.npz").exists()


def test_explore_with_the_scripted_holder_and_estimate_drops_its_contacts(tmp_path, capsys, monkeypatch):
    import json

    from warp_touch.cli import main
    from warp_touch.io import read_run
    from warp_touch.pose import command

    clouds = []

    def recording_estimate(points, normals, *args, **kwargs):
        clouds.append((np.array(points), np.array(normals)))
        return estimate(points, normals, *args, **kwargs)

    estimate = command.estimate
    monkeypatch.setattr(command, "estimate", recording_estimate)

    out = tmp_path / "held.npz"
    code = main(["explore", "--object", "box", "--holder", "scripted", "--steps", "40", "--seed", "1",
                 "--out", str(out), "--plot", str(tmp_path / "held.png")])
    assert code == 0 and (tmp_path / "held.png").exists()
    run = read_run(out)
    assert set(run.holder) == {"holder_wrist_pose", "holder_finger_bends", "holder_points", "holder_normals", "on_holder"}
    assert run.meta["holder"]["mode"] == "scripted" and run.meta["holder"]["epsilon"] > 0
    mesh = tmp_path / "box.obj"
    make_primitive("cuboid", (0.06, 0.08, 0.11)).to_trimesh().export(mesh)
    capsys.readouterr()
    code = main(["estimate-pose", str(out), "--mesh", str(mesh), "--json", "--accept-poor-fit"])
    assert code == 0
    record = json.loads(capsys.readouterr().out)
    hand = HandModel.build("left", device="cpu", thumb_rotator=run.meta["holder"]["thumb_rotator"])
    keep = ~holder_contact_mask(hand, run.holder["holder_wrist_pose"], run.holder["holder_finger_bends"], run.points)
    assert record["holder_dropped"] == int((~keep).sum()) >= int(run.holder["on_holder"].sum())
    # the estimate saw the explorer's kept contacts and then the holder's own, unless told not to
    holder_points, holder_normals = run.holder["holder_points"], run.holder["holder_normals"]
    assert record["holder_contacts"] == len(holder_points) > 0
    np.testing.assert_array_equal(clouds[-1][0], np.concatenate([run.points[keep], holder_points]))
    np.testing.assert_array_equal(clouds[-1][1], np.concatenate([run.normals[keep], holder_normals]))
    code = main(["estimate-pose", str(out), "--mesh", str(mesh), "--json", "--accept-poor-fit", "--no-holder-contacts"])
    assert code == 0 and json.loads(capsys.readouterr().out)["holder_contacts"] == 0
    np.testing.assert_array_equal(clouds[-1][0], run.points[keep])


def test_a_bad_holder_mode_is_refused_with_exit_code_2(tmp_path, capsys):
    from warp_touch.cli import main

    assert main(["explore", "--object", "box", "--holder", "bogus", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--holder" in err[0] and not (tmp_path / "x.npz").exists()


# --- the signed grasp quality the expert ranks by, against closed-form hulls ---------------------

def _cross_polytope(dim=6):
    e = np.eye(6)[:dim]
    return np.concatenate([e, -e])


@pytest.mark.parametrize("shift", [np.zeros(6), np.array([0.3, 0.0, -0.2, 0.0, 0.1, 0.0]),
                                   np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.array([0.5, 0.5, 0.5, 0.0, 0.0, 0.0])])
def test_signed_distance_of_a_shifted_cross_polytope(shift):
    """The hull of c +- e_i has the facets s . x <= (1 + s . c) / sqrt(6) for s in {+-1}^6, so the
    origin's distance to the nearest facet plane is (1 - |c|_1) / sqrt(6): positive inside,
    negative outside; epsilon is its positive part."""
    w = _cross_polytope() + shift
    expected = (1.0 - np.abs(shift).sum()) / np.sqrt(6.0)
    assert grasp.wrench_distance(w) == pytest.approx(expected, abs=1e-8)
    assert grasp.wrench_epsilon(w) == pytest.approx(max(expected, 0.0), abs=1e-8)


def test_signed_distance_of_a_shifted_cube():
    """The cube [-1, 1]^6 shifted by c: the nearest facet plane is 1 - max |c_i| away."""
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 6)).reshape(6, -1).T
    for c in (np.array([0.2, -0.4, 0, 0, 0, 0.1]), np.array([0, 0, 1.5, 0, 0, 0])):
        assert grasp.wrench_distance(corners + c) == pytest.approx(1.0 - np.abs(c).max(), abs=1e-8)


def test_a_flat_hull_is_measured_in_its_span():
    """Wrenches in a 5-D slice x6 = h: minus the origin's distance h to the slice when the origin
    projects inside the slice's hull; beyond it, minus the in-slice distance when that is larger;
    one wrench: minus its norm. Never positive: a flat hull holds no ball."""
    flat = np.concatenate([_cross_polytope(5)[:, :5], np.zeros((10, 1))], axis=1)
    for h in (0.0, 0.3):
        assert grasp.wrench_distance(flat + [0, 0, 0, 0, 0, h]) == pytest.approx(-h, abs=1e-9)
    # shifted by 2 along x1 inside the slice: the origin lies (2 - 1) / sqrt(5) beyond a facet
    assert grasp.wrench_distance(flat + [2.0, 0, 0, 0, 0, 0.1]) == pytest.approx(-1.0 / np.sqrt(5.0), abs=1e-9)
    assert grasp.wrench_distance(np.array([[3.0, 4.0, 0, 0, 0, 0]])) == pytest.approx(-5.0)
    assert grasp.wrench_epsilon(flat) == 0.0


def test_the_batched_signed_distance_has_epsilon_as_its_positive_part():
    rng = np.random.default_rng(4)
    worlds = 6
    points = rng.normal(size=(30, 3)) * 0.04
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    world = rng.integers(0, worlds - 1, 30)  # the last world has no contacts
    d = grasp.grasp_distance(points, normals, np.zeros(3), 0.05, world, worlds)
    eps = grasp.grasp_epsilon(points, normals, np.zeros(3), 0.05, world, worlds)
    np.testing.assert_allclose(np.where(d > grasp.HULL_TOLERANCE, d, 0.0), eps, rtol=1e-12)
    assert d[-1] == -np.inf and eps[-1] == 0.0
    assert (d > 0).any() and (d < 0).any()


# --- the expert's lookahead and the holder's observation, independently of the Holder's code -----

@pytest.fixture(scope="module")
def started():
    """Four worlds whose explorers have touched and whose holders have just started (approached
    and closed), before any adjustment."""
    env = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=21, device="cpu",
                   holder=HolderConfig(mode="naive", rounds=1, max_poses=1))
    env.reset()
    worlds = np.arange(WORLDS)
    env.holder._launch(worlds * SLOTS)
    yield env
    env.close()


def _holder_grasp(env, w):
    """World ``w``'s holder (slot 0): its wrist, bends, and the contacts of its firing touch
    states, read from the kernel's outputs and contact buffer; palm FSRs by trimesh distance."""
    h, s = env.holder, env.holder.state
    row = w * SLOTS
    wrist, bend = s.wrist.numpy()[row].astype(np.float64), s.finger_bend.numpy()[row].astype(np.float64)
    n = int(s.contacts.count.numpy()[row])
    points = list(s.contacts.point.numpy()[row, :n].astype(np.float64))
    normals = list(s.contacts.normal.numpy()[row, :n].astype(np.float64))
    pos, nrm = (a.reshape(-1, 3) for a in h.hand.proxy_points_world(wrist[:3], wrist[3:], bend))
    palm = h.hand.proxy_palm_region.numpy()
    mesh = _object_world(env, w, transform_to_matrix(s.object_pose.numpy()[row]))
    band = env.config.contact_tol + env.config.converge_tol
    palm_touch = np.zeros(NUM_HOLDER_TOUCH - 20)
    for k in range(len(palm_touch)):
        idx = np.flatnonzero(palm == k)
        _, dist, _ = trimesh.proximity.closest_point(mesh, pos[idx].astype(np.float64))
        if dist.min() <= band:
            palm_touch[k] = 1.0
            points.append(pos[idx[np.argmin(dist)]].astype(np.float64))
            normals.append(-nrm[idx[np.argmin(dist)]].astype(np.float64))
    touch = np.concatenate([s.touch.numpy()[row].astype(np.float64), palm_touch])
    return wrist, bend, touch, np.array(points).reshape(-1, 3), np.array(normals).reshape(-1, 3)


def _quality(env, w, points, normals):
    ex = env.contacts(w)
    p, n = np.concatenate([ex["points"], points]), np.concatenate([ex["normals"], normals])
    return grasp.grasp_distance(p, n, env.model.object_center.numpy()[w], env.model.object_radius.numpy()[w],
                                mu=env.holder.config.friction)[0]


def test_the_expert_takes_the_best_of_the_twelve_simulated_outcomes(started):
    """Each action stepped on the holder itself (not the lookahead slots), its outcome's quality
    recomputed from the kernel's contacts and the hands' gap with SciPy's cdist: the lookahead's
    qualities agree, and the expert's scores are the qualities of the clear outcomes that move
    (-inf elsewhere) and its action the best of them."""
    from scipy.spatial.distance import cdist

    env = started
    h, s = env.holder, env.holder.state
    worlds = np.arange(WORLDS)
    outcome = h.expert_outcomes(worlds)
    here = worlds * SLOTS
    start = {name: getattr(s, name).numpy().copy() for name in ("wrist", "wrist_start", "step", "last_action")}
    ex_wrist, ex_bend = env.state.wrist.numpy().astype(np.float64), env.state.finger_bend.numpy()
    checked = 0
    for a in range(12):
        for name, v in start.items():
            getattr(s, name).assign(v)
        h._launch(here, np.full(WORLDS, a))
        for w in worlds:
            wrist, bend, touch, points, normals = _holder_grasp(env, w)
            assert _quality(env, w, points, normals) == pytest.approx(outcome["quality"][w, a], rel=1e-6, abs=1e-9)
            hp, _ = h.hand.proxy_points_world(wrist[:3], wrist[3:], bend)
            ep = np.concatenate([env.model.hand.proxy_points_world(ex_wrist[w, :3], ex_wrist[w, 3:], b)[0]
                                 for b in (ex_bend[w], env.model.hand.finger_s_min.numpy())])
            assert cdist(hp.reshape(-1, 3), ep.reshape(-1, 3)).min() == pytest.approx(outcome["gap"][w, a], abs=1e-6)
            checked += 1
    for name, v in start.items():
        getattr(s, name).assign(v)
    valid = (outcome["gap"] >= h.config.hand_clearance) & outcome["moved"]
    assert valid.any(axis=1).sum() >= 2, "too few worlds with a clear move: the check would be weak"
    for w in np.flatnonzero(valid.any(axis=1)):
        np.testing.assert_array_equal(outcome["score"][w], np.where(valid[w], outcome["quality"][w], -np.inf))
        assert outcome["action"][w] == np.argmax(np.where(valid[w], outcome["quality"][w], -np.inf))
    assert checked == 12 * WORLDS


def test_the_holders_observation_is_its_bends_rotation_touches_and_last_action(started):
    """After a few rotations, (F, R, T, A) against NumPy: the kernel's bends, the rotation vector
    of R_start^T R (matrix logarithm by hand) on the action axes, the kernel's finger touches,
    the palm FSRs by trimesh distance, and the last action taken one-hot (all zeros at a start)."""
    env = started
    h, s = env.holder, env.holder.state
    worlds = np.arange(WORLDS)
    saved = {name: getattr(s, name).numpy().copy() for name in ("wrist", "wrist_start", "step", "last_action")}
    np.testing.assert_array_equal(h.observation(h.touches(worlds * SLOTS))[:, 32:], np.zeros((WORLDS, 12)))
    for a in (6, 9, 10):
        h._launch(worlds * SLOTS, np.full(WORLDS, a))
    obs = h.observation(h.touches(worlds * SLOTS))
    assert obs.shape == (WORLDS, 44) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[:, 32:], np.tile(np.eye(12)[10], (WORLDS, 1)))
    axes = np.stack([h.hand.axis_right, h.hand.axis_up, h.hand.axis_forward]).astype(np.float64)
    turned = 0
    for w in worlds:
        wrist, bend, touch, _, _ = _holder_grasp(env, w)
        R = transform_to_matrix(wrist)[:3, :3]
        R0 = transform_to_matrix(s.wrist_start.numpy()[w * SLOTS].astype(np.float64))[:3, :3]
        rel = R0.T @ R
        angle = np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))
        axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
        rotvec = np.zeros(3) if angle < 1e-9 else axis / (2.0 * np.sin(angle)) * angle
        np.testing.assert_allclose(obs[w, :5], bend, atol=1e-6)
        np.testing.assert_allclose(obs[w, 5:8], axes @ rotvec, atol=1e-5)
        np.testing.assert_array_equal(obs[w, 8:32], touch)
        turned += angle > 0.05
    assert turned >= 2
    for name, v in saved.items():
        getattr(s, name).assign(v)


def test_the_naive_baseline_takes_no_action_and_steps_are_reported(held):
    assert (held.holder_report["steps"] >= 0).all() and held.holder_report["steps"].dtype == np.int64
    env = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu", holder=HolderConfig(mode="naive", max_poses=2))
    env.reset()
    assert (env.holder_report["steps"] == 0).all() and env.holder_report["rounds"].min() >= 1
    env.close()


def test_the_random_baseline_takes_the_seeded_uniform_draws():
    """Mode "random" takes, at every state in which it acts, the next draws of the Holder's
    generator (``default_rng([seed, 2])``, uniform over the 12 actions), so a policy's gain over
    it is what its observation told it; its steps count like a policy's."""
    env = TouchEnv(_objects(), WORLDS, TouchConfig(), seed=11, device="cpu", holder=HolderConfig(mode="random", max_poses=2))
    env.holder.trace = []
    env.reset()
    draws = np.random.default_rng([11, 2])
    taken = [actions for _worlds, _starts, _obs, actions in env.holder.trace]
    assert sum(map(len, taken)) == env.holder_report["steps"].sum() > 0
    for actions in taken:
        np.testing.assert_array_equal(actions, draws.integers(0, 12, len(actions)))
    assert len(np.unique(np.concatenate(taken))) > 6
    env.close()


def test_next_best_touch_plans_and_estimates_with_the_holder(held, monkeypatch):
    """Next-best-touch around the holder: every planning world holds its env world's holder links
    at the same place in the world under every hypothesis (link centres mapped to the world by
    each world's own object pose agree), worlds without a grasp have none, and its estimates get
    the explorer's contacts less those on the holder's links (``holder_contact_mask`` at the
    recorded pose) plus the holder's own contacts."""
    from warp_touch import nbt

    env = held
    agent = nbt.NextBestTouchExplorer(env, seed=0, hypotheses=2)
    true = np.stack([env.object_pose_matrix(w) for w in range(WORLDS)])
    shift = np.eye(4)
    shift[:3, 3] = (0.01, -0.02, 0.005)
    agent._simulate([(np.stack([t, shift @ t]), np.array([0.5, 0.5])) for t in true])
    g, pg = env.model.holder_geometry, agent.plan.model.holder_geometry
    per = 12 * 2
    rep = np.repeat(np.arange(WORLDS), per)
    np.testing.assert_array_equal(pg.active.numpy(), g.active.numpy()[rep])
    assert g.active.numpy().sum() >= 2, "too few worlds hold: the check would be weak"
    env_centres = np.einsum("wij,wkj->wki", true[:, :3, :3], g.link_center.numpy()) + true[:, None, :3, 3]
    plan_pose = transform_to_matrix(agent.plan.state.object_pose.numpy())
    plan_centres = np.einsum("wij,wkj->wki", plan_pose[:, :3, :3], pg.link_center.numpy()) + plan_pose[:, None, :3, 3]
    on = pg.active.numpy() > 0
    np.testing.assert_allclose(plan_centres[on], env_centres[rep][on], atol=2e-5)
    # the shifted hypothesis holds the links elsewhere in its object frame
    assert np.abs(pg.link_center.numpy()[1::2][on[1::2]] - pg.link_center.numpy()[0::2][on[0::2]]).max() > 5e-3

    seen = {}

    def capture(points, normals, *args, **kwargs):
        seen["points"] = np.asarray(points)
        raise InputError("captured")  # no estimate: the world is left to the grid

    monkeypatch.setattr(nbt, "estimate", capture)
    s = env.state
    for w in np.flatnonzero(g.active.numpy() > 0):
        seen.clear()
        assert agent._weighted_hypotheses(int(w)) is None
        c = env.contacts(int(w))
        on_holder = holder_contact_mask(env.holder.hand, s.holder_wrist.numpy()[w], s.holder_bend.numpy()[w], c["points"])
        fired = s.holder_touch.numpy()[w] > 0
        expected = np.concatenate([c["points"][~on_holder], s.holder_contact_point.numpy()[w][fired]])
        if len(expected) >= 8:
            np.testing.assert_allclose(seen["points"], expected, atol=1e-6)


def test_evaluate_counts_a_trial_without_a_grasp_as_a_failure(monkeypatch, capsys):
    """A trial whose holder finds no stable grasp runs no exploration: evaluate records it as a
    failure at every budget (no estimate, the holder's message as its error), warns, and goes on
    with the other trials."""
    import json

    from warp_touch import cli, evaluate

    monkeypatch.setattr(evaluate, "holder_config", lambda mode, policy=None: HolderConfig(mode="naive", rounds=1, max_poses=1))
    args = ["evaluate", "--object", "sphere", "--object", "box", "--explorer", "grid", "--trials", "3", "--steps", "3,6",
            "--holder", "naive", "--json"]
    assert cli.main(args) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert "no stable grasp" in captured.err and "counts as a failure at every budget" in captured.err
    rows = out["trials"]
    assert len(rows) == 2 * 3 * 2  # every object, trial and budget has its row
    none = [r for r in rows if r["error"] is not None and "no stable grasp" in r["error"]]
    assert none and len(none) < len(rows), "the check needs trials with and without a grasp"
    for r in none:
        assert r["add_s_m"] is None and r["contacts"] is None and r["steps"] == 0
        # the same trial has the failure row at both budgets
        assert sum(o["object"] == r["object"] and o["trial"] == r["trial"] for o in none) == 2
    for s in out["summary"]:
        sel = [r for r in rows if r["budget"] == s["budget"] and s["object"] in ("ALL", r["object"])]
        assert s["failures"] == sum(r["add_s_m"] is None for r in sel)
        assert s["success_5mm"] <= 1.0 - sum(r["add_s_m"] is None for r in sel) / len(sel) + 1e-12


def test_explore_without_a_grasp_is_one_line_exit_2_and_writes_nothing(monkeypatch, capsys, tmp_path):
    from warp_touch import cli, explore

    monkeypatch.setattr(explore, "holder_config", lambda mode, policy=None: HolderConfig(mode="naive", rounds=1, max_poses=1))
    out = tmp_path / "run.npz"
    assert cli.main(["explore", "--object", "sphere", "--steps", "3", "--holder", "naive", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no stable grasp of sphere" in err[0] and "Traceback" not in err[0]
    assert list(tmp_path.iterdir()) == []


def test_the_holder_closes_in_only_once_the_explorer_has_touched():
    """The paper's order: the explorer's approach stops at its first contact, then the holder
    closes in. An explorer whose approach cannot reach the object (an approach of 1 mm from a
    start 5 cm clear of it) approaches again, and at a pose where it never touched the holder
    never starts; with the usual approach every stable grasp has the explorer's support."""
    objects = _objects()
    short = TouchEnv(objects, WORLDS, TouchConfig(approach_distance=0.001), seed=11, device="cpu",
                     holder=HolderConfig(mode="naive", max_poses=2))
    short.reset()
    report = short.holder_report
    assert (short.state.contacts.count.numpy() == 0).all()
    assert not report["stable"].any() and (report["rounds"] == 0).all() and (report["resets"] == 2).all()
    short.close()
    env = TouchEnv(objects * 4, 4 * WORLDS, TouchConfig(), seed=3, device="cpu", holder=HolderConfig(mode="naive", max_poses=1))
    env.reset()
    stable = env.holder_report["stable"]
    assert stable.any()
    assert (env.state.contacts.count.numpy()[stable] > 0).all()
    env.close()
