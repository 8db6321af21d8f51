"""The holding hand and its scripted grasp expert, checked independently of the touch kernels:
trimesh distances to the object and link meshes, the link collision primitives' analytic signed
distances (``hand.shape_sdf``), the Ferrari-Canny epsilon recomputed from the reported contacts."""

import numpy as np
import pytest
import trimesh

from warp_touch import grasp
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.hand import HandModel
from warp_touch.hand_links import link_meshes, link_poses
from warp_touch.holder import NUM_HOLDER_TOUCH, HolderConfig, hand_distance, holder_contact_mask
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
        env = TouchEnv(_objects()[:2], 2, TouchConfig(), seed=9, device="cpu", holder=HolderConfig(candidates=4))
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

    assert main(["explore", "--object", "box", "--holder", "policy", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--holder" in err[0] and not (tmp_path / "x.npz").exists()
