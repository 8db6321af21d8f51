"""The hand model against PSYONIC's reference URDFs, Newton's eval_fk and float64 NumPy."""

import xml.etree.ElementTree as ET

import newton
import numpy as np
import open3d as o3d
import pytest
import trimesh
import warp as wp
from conftest import REFERENCE_HAND, require_shared
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from warp_touch.errors import InputError
from warp_touch.hand import URDF_FINGERS, HandModel
from warp_touch.kernels.hand import finger_link_transforms

SIDES = ("right", "left")
_HANDS = {}


def hand_for(side: str, device) -> HandModel:
    key = (side, str(device))
    if key not in _HANDS:
        _HANDS[key] = HandModel.build(side, device=device)
    return _HANDS[key]


def reference_urdf(side: str) -> ET.Element:
    return ET.parse(require_shared(REFERENCE_HAND) / f"ability_hand_{side}_large.urdf").getroot()


def reference_kinematic_xml(side: str) -> str:
    """The reference URDF without meshes; the right file's ``rrpy`` typo of fsr29 read as rpy."""
    root = reference_urdf(side)
    for link in root.findall("link"):
        for tag in ("visual", "collision", "inertial"):
            for element in link.findall(tag):
                link.remove(element)
    for origin in root.iter("origin"):
        if "rrpy" in origin.attrib:
            origin.set("rpy", origin.attrib.pop("rrpy"))
    return ET.tostring(root, encoding="unicode")


def origin_matrix(element) -> np.ndarray:
    origin = element.find("origin")
    m = np.eye(4)
    if origin is not None:
        m[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in origin.get("rpy", "0 0 0").split()]).as_matrix()
        m[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
    return m


def transform_matrix(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(X[3:7]).as_matrix()
    m[:3, 3] = X[0:3]
    return m


def random_joints(rng, n: int) -> dict[str, np.ndarray]:
    """Random joint angles within the reference limits, q2 = mimic * q1 for index..pinky."""
    joints = {"thumb_q1": rng.uniform(-1.74, 0.0, n), "thumb_q2": rng.uniform(0.0, 1.74, n)}
    for name in URDF_FINGERS[1:]:
        joints[f"{name}_q1"] = rng.uniform(0.0, 1.74, n)
        joints[f"{name}_q2"] = 1.05851325 * joints[f"{name}_q1"]
    return joints


@wp.kernel
def _links_kernel(
    X_j1: wp.array(dtype=wp.transform),
    axis1: wp.array(dtype=wp.vec3),
    X_j2: wp.array(dtype=wp.transform),
    axis2: wp.array(dtype=wp.vec3),
    wrist: wp.array(dtype=wp.transform),
    q1: wp.array2d(dtype=float),
    q2: wp.array2d(dtype=float),
    X1_out: wp.array2d(dtype=wp.transform),
    X2_out: wp.array2d(dtype=wp.transform),
):
    w, f = wp.tid()
    X1, X2 = finger_link_transforms(wrist[w], X_j1[f], axis1[f], X_j2[f], axis2[f], q1[w, f], q2[w, f])
    X1_out[w, f] = X1
    X2_out[w, f] = X2


def kernel_links(hand: HandModel, wrist: np.ndarray, q1: np.ndarray, q2: np.ndarray):
    """Link-1 and link-2 world transforms (W, 5, 7) from kernels/hand.py for joint angles (W, 5)."""
    d = hand.device
    n = len(wrist)
    X1 = wp.empty((n, 5), dtype=wp.transform, device=d)
    X2 = wp.empty((n, 5), dtype=wp.transform, device=d)
    wp.launch(
        _links_kernel,
        dim=(n, 5),
        inputs=[
            hand.finger_X_j1,
            hand.finger_axis_j1,
            hand.finger_X_j2,
            hand.finger_axis_j2,
            wp.array(wrist, dtype=wp.transform, device=d),
            wp.array(q1, dtype=float, device=d),
            wp.array(q2, dtype=float, device=d),
        ],
        outputs=[X1, X2],
        device=d,
    )
    return X1.numpy(), X2.numpy()


def raycasting_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    vertices = o3d.core.Tensor(mesh.vertices.astype(np.float32))
    scene.add_triangles(vertices, o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    cos = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


@pytest.mark.parametrize("side", SIDES)
def test_fsr_frames_match_reference(side, device):
    """All 30 FSR frames (position and orientation) equal the reference's over 20 random joint
    configurations, through the HandModel arrays + kernels/hand.py FK and through Newton on our URDF."""
    hand = hand_for(side, device)
    n = 20
    joints = random_joints(np.random.default_rng(0), n)

    ref = newton.ModelBuilder()
    ref.add_urdf(reference_kinematic_xml(side), floating=False)
    ref_index = {name.rsplit("/", 1)[-1]: i for i, name in enumerate(ref.joint_label)}
    ref_body = {name.rsplit("/", 1)[-1]: i for i, name in enumerate(ref.body_label)}
    worlds = newton.ModelBuilder()
    worlds.replicate(ref, n)
    ref_model = worlds.finalize(device=device)
    q = np.zeros((n, len(ref.joint_q)))
    for name, value in joints.items():
        q[:, ref.joint_q_start[ref_index[name]]] = value
    state = ref_model.state()
    newton.eval_fk(ref_model, wp.array(q.reshape(-1), dtype=float, device=device), ref_model.joint_qd, state)
    ref_q = state.body_q.numpy().reshape(n, ref.body_count, 7)
    ref_fsr = np.stack([[transform_matrix(ref_q[w, ref_body[f"fsr{k}"]]) for k in range(30)] for w in range(n)])

    # HandModel arrays through kernels/hand.py
    q1 = np.stack([joints[f"{name}_q1"] for name in URDF_FINGERS], axis=1)
    q2 = np.stack([joints[f"{name}_q2"] for name in URDF_FINGERS], axis=1)
    wrist = np.tile([0.0, 0, 0, 0, 0, 0, 1], (n, 1))
    _, X2 = kernel_links(hand, wrist, q1, q2)
    fsr_finger = hand.fsr_finger.numpy()
    fsr_X = hand.fsr_link_X.numpy()
    ours = np.stack(
        [[transform_matrix(X2[w, fsr_finger[k]]) @ transform_matrix(fsr_X[k]) for k in range(30)] for w in range(n)]
    )
    assert np.abs(ours[..., :3, 3] - ref_fsr[..., :3, 3]).max() < 1e-3
    assert rotation_angle(ours[..., :3, :3], ref_fsr[..., :3, :3]).max() < 2e-3

    # our URDF through Newton
    newton_hand = hand.to_newton_model(n)
    state = newton_hand.model.state()
    joint_q = newton_hand.joint_q(np.zeros((n, 3)), wrist[:, 3:], joints)
    newton.eval_fk(newton_hand.model, joint_q, newton_hand.model.joint_qd, state)
    body_q = state.body_q.numpy().reshape(n, newton_hand.bodies_per_world, 7)
    fsr_body = [newton_hand.body_index[f"fsr{k}"] for k in range(30)]
    urdf_fsr = np.stack([[transform_matrix(body_q[w, b]) for b in fsr_body] for w in range(n)])
    assert np.abs(urdf_fsr[..., :3, 3] - ref_fsr[..., :3, 3]).max() < 1e-3
    assert rotation_angle(urdf_fsr[..., :3, :3], ref_fsr[..., :3, :3]).max() < 2e-3


@pytest.mark.parametrize("side", SIDES)
def test_kernel_fk_matches_newton(side, device):
    """Link transforms and proxy points from kernels/hand.py equal Newton's eval_fk on our description
    for random wrist poses and bends."""
    hand = hand_for(side, device)
    n = 8
    rng = np.random.default_rng(1)
    wrist_pos = rng.uniform(-0.5, 0.5, (n, 3))
    wrist_quat = Rotation.random(n, random_state=2).as_quat()  # x, y, z, w
    s = rng.uniform(hand.finger_s_min.numpy(), hand.finger_s_max.numpy(), (n, 5))

    newton_hand = hand.to_newton_model(n)
    state = newton_hand.model.state()
    joint_q = newton_hand.joint_q(wrist_pos, wrist_quat, hand.finger_joints(s))
    newton.eval_fk(newton_hand.model, joint_q, newton_hand.model.joint_qd, state)
    body_q = state.body_q.numpy().reshape(n, newton_hand.bodies_per_world, 7)

    links = [["base", "base"]] + [[f"{name}_L1", f"{name}_L2"] for name in URDF_FINGERS]
    q1 = hand.finger_j1_offset.numpy() + hand.finger_j1_rate.numpy() * s
    q2 = hand.finger_j2_offset.numpy() + hand.finger_j2_rate.numpy() * s
    X1, X2 = kernel_links(hand, np.concatenate([wrist_pos, wrist_quat], axis=1), q1, q2)
    for f in range(5):
        for X, name in ((X1, links[f + 1][0]), (X2, links[f + 1][1])):
            ref = np.stack([transform_matrix(body_q[w, newton_hand.body_index[name]]) for w in range(n)])
            got = np.stack([transform_matrix(X[w, f]) for w in range(n)])
            assert np.abs(got[:, :3, 3] - ref[:, :3, 3]).max() < 1e-5
            assert rotation_angle(got[:, :3, :3], ref[:, :3, :3]).max() < 1e-4

    pos, normal = hand.proxy_points_world(wrist_pos, wrist_quat, s)
    assert pos.shape == normal.shape == (n, hand.proxy_pos.shape[0], 3)
    finger, link = hand.proxy_finger.numpy(), hand.proxy_link.numpy()
    local_p, local_n = hand.proxy_pos.numpy().astype(np.float64), hand.proxy_normal.numpy().astype(np.float64)
    for i in range(len(finger)):
        name = links[finger[i] + 1][link[i] - 1] if link[i] > 0 else "base"
        for w in range(n):
            m = transform_matrix(body_q[w, newton_hand.body_index[name]])
            assert np.allclose(pos[w, i], m[:3, :3] @ local_p[i] + m[:3, 3], atol=1e-5)
            assert np.allclose(normal[w, i], m[:3, :3] @ local_n[i], atol=1e-5)


def finger_points_f64(hand: HandModel, f: int, s: np.ndarray) -> np.ndarray:
    """float64 NumPy FK: wrist-frame positions (S, P_f, 3) of finger f's proxies at bends s (S,)."""
    start = hand.finger_proxy_start.numpy()
    sl = slice(start[f], start[f + 1])
    p = hand.proxy_pos.numpy()[sl].astype(np.float64)
    link = hand.proxy_link.numpy()[sl]
    Xj1 = transform_matrix(hand.finger_X_j1.numpy()[f])
    Xj2 = transform_matrix(hand.finger_X_j2.numpy()[f])
    a1, a2 = hand.finger_axis_j1.numpy()[f], hand.finger_axis_j2.numpy()[f]
    out = np.zeros((len(s), len(p), 3))
    for k, sk in enumerate(s):
        q1 = hand.finger_j1_offset.numpy()[f] + hand.finger_j1_rate.numpy()[f] * sk
        q2 = hand.finger_j2_offset.numpy()[f] + hand.finger_j2_rate.numpy()[f] * sk
        R1, R2 = np.eye(4), np.eye(4)
        R1[:3, :3] = Rotation.from_rotvec(q1 * a1).as_matrix()
        R2[:3, :3] = Rotation.from_rotvec(q2 * a2).as_matrix()
        M1 = Xj1 @ R1
        M2 = M1 @ Xj2 @ R2
        for lk, M in ((1, M1), (2, M2)):
            on = link == lk
            out[k, on] = p[on] @ M[:3, :3].T + M[:3, 3]
    return out


@pytest.mark.parametrize("side", SIDES)
def test_finger_reach_bounds_speed(side, device):
    """finger_reach and proxy_reach bound |dp/ds| (central differences in float64 over the range)."""
    hand = hand_for(side, device)
    start = hand.finger_proxy_start.numpy()
    proxy_reach = hand.proxy_reach()
    for f in range(5):
        s = np.linspace(float(hand.finger_s_min.numpy()[f]), float(hand.finger_s_max.numpy()[f]), 60)
        h = 1e-5
        speed = np.linalg.norm(finger_points_f64(hand, f, s + h) - finger_points_f64(hand, f, s - h), axis=2) / (2 * h)
        assert (speed <= proxy_reach[start[f] : start[f + 1]][None, :] * (1 + 1e-5) + 1e-7).all()
        assert speed.max() <= hand.finger_reach.numpy()[f] * (1 + 1e-5)
        assert speed.max() > 0.5 * hand.finger_reach.numpy()[f]  # a bound, not a vacuous one


def reference_hulls(side: str) -> dict[str, trimesh.Trimesh]:
    """Each reference link's collision hull in its link frame (trimesh)."""
    root = reference_urdf(side)
    out = {}
    for link in root.findall("link"):
        collision = link.find("collision")
        if collision is None:
            continue
        mesh = trimesh.load(REFERENCE_HAND / collision.find("geometry/mesh").get("filename"))
        mesh.apply_transform(origin_matrix(collision))
        out[link.get("name")] = mesh
    return out


@pytest.mark.parametrize("side", SIDES)
def test_primitives_cover_reference_hulls(side):
    """Our collision boxes enclose the reference hulls and lie close to them."""
    dense = HandModel.build(side, device="cpu", spacing=0.001, spacing_link1=0.001, spacing_palm=0.001)
    pos, finger, link = dense.proxy_pos.numpy(), dense.proxy_finger.numpy(), dense.proxy_link.numpy()
    names = ["base"] + [f"{name}_L{k}" for name in URDF_FINGERS for k in (1, 2)]
    selections = [finger == -1] + [(finger == f) & (link == k) for f in range(5) for k in (1, 2)]
    near_all = []
    hulls = reference_hulls(side)
    assert sorted(hulls) == sorted(names)
    for name, sel in zip(names, selections):
        mesh = hulls[name]
        ours = pos[sel]
        samples, _ = trimesh.sample.sample_surface(mesh, 4000, seed=3)
        hull_to_ours = cKDTree(ours).query(samples)[0]
        scene = raycasting_scene(mesh)
        ours_to_hull = scene.compute_distance(o3d.core.Tensor(ours.astype(np.float32))).numpy()
        assert np.median(hull_to_ours) < 2.0e-3, name
        assert (hull_to_ours < 3.0e-3).mean() > 0.75, name
        assert np.percentile(ours_to_hull, 90) < 7.0e-3, name
        # the boxes enclose the hull: our surface lies outside it (open3d: negative inside)
        signed = scene.compute_signed_distance(o3d.core.Tensor(ours.astype(np.float32))).numpy()
        assert (signed > -1.0e-3).mean() > 0.99, name
        near_all.append(hull_to_ours < 3.0e-3)
    assert np.concatenate(near_all).mean() > 0.9


def test_fsr_outward_axis_is_z_on_reference_hull():
    """Each FSR's +z is, of its frame's six axis directions, the one whose ray leaves the
    reference fingertip hull soonest (so +z is the outward normal used for the regions)."""
    for side in SIDES:
        hulls = reference_hulls(side)
        root = ET.fromstring(reference_kinematic_xml(side))
        for joint in root.findall("joint"):
            if not joint.get("name").startswith("fsr"):
                continue
            mesh = hulls[joint.find("parent").get("link")]
            scene = raycasting_scene(mesh)
            m = origin_matrix(joint)
            dirs = np.concatenate([m[:3, :3].T, -m[:3, :3].T])
            rays = np.concatenate([np.tile(m[:3, 3], (6, 1)), dirs], axis=1).astype(np.float32)
            t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            assert np.argmin(t_hit) == 2, (side, joint.get("name"), t_hit)


@pytest.mark.parametrize("side", SIDES)
def test_regions_partition_fingertips(side, device):
    hand = hand_for(side, device)
    region, finger, link = hand.proxy_region.numpy(), hand.proxy_finger.numpy(), hand.proxy_link.numpy()
    pos, normal = hand.proxy_pos.numpy(), hand.proxy_normal.numpy()
    fsr_finger, fsr_region = hand.fsr_finger.numpy(), hand.fsr_region.numpy()
    fsr_pos, fsr_normal = hand.fsr_link_X.numpy()[:, :3], hand.fsr_normal.numpy()
    boxes = link2_boxes(hand.urdf_path)
    assert (region[link != 2] == -1).all()
    assert (finger[: hand.finger_proxy_start.numpy()[0]] == -1).all()
    for f in range(5):
        assert sorted(fsr_region[fsr_finger == f].tolist()) == [0, 1, 2, 2, 3, 3]
        tip = (finger == f) & (link == 2)
        for r in range(4):
            assert (region[tip] == r).sum() > 0
        # every pad-side proxy of the fingertip (normal within 45 degrees of the bottom FSR's) has a region
        bottom_n = fsr_normal[(fsr_finger == f) & (fsr_region == 1)][0]
        pad = tip & (normal @ bottom_n > np.cos(np.radians(45.0)))
        ids = np.flatnonzero(fsr_finger == f)
        span = (fsr_pos[ids] @ (fsr_pos[ids].mean(axis=0) / np.linalg.norm(fsr_pos[ids].mean(axis=0)))).min()
        along = pos @ (fsr_pos[ids].mean(axis=0) / np.linalg.norm(fsr_pos[ids].mean(axis=0)))
        assert (region[pad & (along > span - 0.01)] >= 0).all()
        # the proxy at each FSR's spot (where its +z ray leaves our boxes, open3d) carries its region
        for k in ids:
            facing = tip & (normal @ fsr_normal[k] > 0.0)
            spot = fsr_pos[k] + ray_exit(boxes[URDF_FINGERS[f]], fsr_pos[k], fsr_normal[k]) * fsr_normal[k]
            i = np.flatnonzero(facing)[np.argmin(np.linalg.norm(pos[facing] - spot, axis=1))]
            assert region[i] == fsr_region[k], (f, k)


def link2_boxes(urdf_path) -> dict[str, trimesh.Trimesh]:
    """Each finger's link-2 collision boxes from our URDF (trimesh), keyed by URDF finger name."""
    root = ET.parse(urdf_path).getroot()
    out = {}
    for name in URDF_FINGERS:
        link = root.find(f"link[@name='{name}_L2']")
        boxes = []
        for c in link.findall("collision"):
            size = [float(v) for v in c.find("geometry/box").get("size").split()]
            boxes.append(trimesh.creation.box(extents=size, transform=origin_matrix(c)))
        out[name] = trimesh.util.concatenate(boxes)
    return out


def ray_exit(mesh: trimesh.Trimesh, origin: np.ndarray, direction: np.ndarray) -> float:
    """Distance along a ray from inside a union of boxes to its last intersection (open3d)."""
    scene = raycasting_scene(mesh)
    ray = np.concatenate([origin, direction]).astype(np.float32)[None]
    return float(scene.list_intersections(o3d.core.Tensor(ray))["t_hit"].numpy().max())


@pytest.mark.parametrize("side", SIDES)
def test_wrist_axes_convention(side, device):
    """+z along the open fingers, +y the palm normal (fingers close toward it), right/left regions
    face axis_right = -x (seen from in front of the palm)."""
    hand = hand_for(side, device)
    n = 2
    s = np.array([hand.finger_s_min.numpy(), 0.5 * (hand.finger_s_min.numpy() + hand.finger_s_max.numpy())])
    pos, _ = hand.proxy_points_world(np.zeros((n, 3)), np.tile([0.0, 0, 0, 1], (n, 1)), s)
    finger, link = hand.proxy_finger.numpy(), hand.proxy_link.numpy()
    for f in range(1, 5):
        tip = (finger == f) & (link == 2)
        assert pos[0, tip, 2].mean() > 0.13  # open fingertips far along +z
        move = pos[1, tip].mean(axis=0) - pos[0, tip].mean(axis=0)
        assert move[1] > 0.03 and move[1] > 2 * abs(move[0])
    assert np.allclose(hand.palm_normal, [0, 1, 0]) and np.allclose(hand.finger_direction, [0, 0, 1])
    assert np.allclose(np.cross(hand.axis_right, hand.axis_up), hand.axis_forward)
    # FSR normals at rest in the wrist frame
    rest_q1 = hand.finger_j1_offset.numpy()[None, :]
    X2 = kernel_links(hand, np.array([[0.0, 0, 0, 0, 0, 0, 1]]), rest_q1, np.zeros((1, 5)))[1][0]
    fsr_finger, fsr_region, fsr_normal = hand.fsr_finger.numpy(), hand.fsr_region.numpy(), hand.fsr_normal.numpy()
    for k in range(30):
        f = fsr_finger[k]
        if f == 0 or fsr_region[k] < 2:
            continue
        n_wrist = Rotation.from_quat(X2[f, 3:7]).apply(fsr_normal[k])
        assert np.sign(n_wrist @ hand.axis_right) == (1 if fsr_region[k] == 3 else -1)


@pytest.mark.parametrize("side", SIDES)
def test_mimic_and_limits_equal_reference(side, device):
    hand = hand_for(side, device)
    ref = reference_urdf(side)
    ours = ET.parse(hand.urdf_path).getroot()
    joints = {j.get("name"): j for j in ref.findall("joint")}
    for name in [f"{f}_q{k}" for f in URDF_FINGERS for k in (1, 2)]:
        mine = ours.find(f"joint[@name='{name}']")
        for key in ("lower", "upper"):
            assert float(mine.find("limit").get(key)) == float(joints[name].find("limit").get(key))
        if joints[name].find("mimic") is not None:
            assert float(mine.find("mimic").get("multiplier")) == float(joints[name].find("mimic").get("multiplier"))
    limit = {
        name: [float(j.find("limit").get(k)) for k in ("lower", "upper")]
        for name, j in joints.items()
        if j.find("limit") is not None
    }
    for f, name in enumerate(URDF_FINGERS):
        if name == "thumb":
            assert hand.finger_j1_rate.numpy()[0] == 0.0 and hand.finger_j2_rate.numpy()[0] == 1.0
            assert hand.finger_j1_offset.numpy()[0] == pytest.approx(limit["thumb_q1"][0])
            assert hand.finger_s_min.numpy()[0] == pytest.approx(limit["thumb_q2"][0])
            assert hand.finger_s_max.numpy()[0] == pytest.approx(limit["thumb_q2"][1])
        else:
            mimic = float(joints[f"{name}_q2"].find("mimic").get("multiplier"))
            assert hand.finger_j1_rate.numpy()[f] == 1.0
            assert hand.finger_j2_rate.numpy()[f] == pytest.approx(mimic)
            assert hand.finger_s_min.numpy()[f] == pytest.approx(limit[f"{name}_q1"][0])
            s_max = min(limit[f"{name}_q1"][1], limit[f"{name}_q2"][1] / mimic)
            assert hand.finger_s_max.numpy()[f] == pytest.approx(s_max)
    assert (hand.finger_s_threshold.numpy() <= hand.finger_s_max.numpy()).all()


def test_reference_urdf_loads_with_mesh_proxies():
    """--hand-urdf: PSYONIC's own URDF builds a hand whose proxies sample its hull meshes."""
    path = require_shared(REFERENCE_HAND) / "ability_hand_left_large.urdf"
    hand = HandModel.build("left", device="cpu", urdf_path=path)
    ours = hand_for("left", "cpu")
    assert np.allclose(hand.fsr_link_X.numpy()[:, :3], ours.fsr_link_X.numpy()[:, :3], atol=1e-6)
    assert (hand.fsr_region.numpy() == ours.fsr_region.numpy()).all()
    assert hand.proxy_pos.shape[0] > 300
    region, finger, link = hand.proxy_region.numpy(), hand.proxy_finger.numpy(), hand.proxy_link.numpy()
    for f in range(5):
        for r in range(4):
            assert ((finger == f) & (link == 2) & (region == r)).any()


def test_bad_input_raises_input_error(tmp_path):
    with pytest.raises(InputError):
        HandModel.build("middle")
    with pytest.raises(InputError):
        HandModel.build("right", urdf_path=tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='base'/></robot>")
    with pytest.raises(InputError):
        HandModel.build("right", urdf_path=bad)
