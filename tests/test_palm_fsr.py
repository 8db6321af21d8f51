"""The holding (left) hand's four palm FSRs against PSYONIC's reference palm hull, Newton's FK and
the proxies' geometry."""

import xml.etree.ElementTree as ET

import newton
import numpy as np
import pytest
import trimesh
from conftest import REFERENCE_HAND, require_shared
from scipy.spatial.transform import Rotation

from warp_touch.assets import ASSET_DIR
from warp_touch.errors import InputError
from warp_touch.hand import PALM_FSR_RADIUS, HandModel

_HANDS = {}


def hand_for(side: str, **kwargs) -> HandModel:
    key = (side, tuple(sorted(kwargs.items())))
    if key not in _HANDS:
        _HANDS[key] = HandModel.build(side, device="cpu", **kwargs)
    return _HANDS[key]


def reference_palm_hull() -> trimesh.Trimesh:
    """The left reference URDF's palm collision hull in its base (wrist) frame."""
    root = ET.parse(require_shared(REFERENCE_HAND) / "ability_hand_left_large.urdf").getroot()
    collision = root.find("link[@name='base']/collision")
    origin = collision.find("origin")
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in origin.get("rpy").split()]).as_matrix()
    m[:3, 3] = [float(v) for v in origin.get("xyz").split()]
    mesh = trimesh.load(REFERENCE_HAND / collision.find("geometry/mesh").get("filename"))
    mesh.apply_transform(m)
    return mesh


def frames(hand: HandModel) -> tuple[np.ndarray, np.ndarray]:
    X = hand.palm_fsr_X.numpy().astype(np.float64)
    return X[:, 0:3], Rotation.from_quat(X[:, 3:7]).as_matrix()


def test_palm_fsrs_lie_on_the_reference_palm_front():
    hand = hand_for("left")
    pos, rot = frames(hand)
    assert pos.shape == (4, 3)
    normal = rot[:, :, 2]
    np.testing.assert_allclose(hand.palm_fsr_normal.numpy(), normal, atol=1e-6)
    hull = reference_palm_hull()
    closest, distance, face = trimesh.proximity.closest_point(hull, pos)
    assert distance.max() < 2e-4
    # +z is the hull's outward normal there: a step along it leaves the hull, one back enters it
    cos = np.einsum("kj,kj->k", normal, hull.face_normals[face])
    assert cos.min() > np.cos(np.radians(1.0))
    assert not hull.contains(pos + 1e-3 * normal).any() and hull.contains(pos - 1e-3 * normal).all()
    # on the palm's front (the palm normal is +y), two proximal and two distal, two a side,
    # their sensing areas apart
    assert (normal[:, 1] > np.cos(np.radians(30.0))).all()
    assert sorted(np.sign(pos[:, 0]).tolist()) == [-1.0, -1.0, 1.0, 1.0]
    assert np.ptp(pos[:, 2]) > 0.04 and len(np.unique(pos[:, 2].round(6))) == 2
    gaps = np.linalg.norm(pos[:, None] - pos[None], axis=2)[np.triu_indices(4, 1)]
    assert gaps.min() > 2.0 * PALM_FSR_RADIUS


def test_palm_fsr_frames_follow_the_wrist_through_newton():
    hand = hand_for("left")
    newton_hand = hand.to_newton_model(3)
    rng = np.random.default_rng(0)
    wrist_pos = rng.normal(size=(3, 3)) * 0.1
    wrist_quat = Rotation.random(3, random_state=1).as_quat()
    state = newton_hand.model.state()
    q = newton_hand.joint_q(wrist_pos, wrist_quat, {})
    newton.eval_fk(newton_hand.model, q, newton_hand.model.joint_qd, state)
    body_q = state.body_q.numpy().reshape(3, newton_hand.bodies_per_world, 7).astype(np.float64)
    pos, rot = frames(hand)
    for w in range(3):
        wrist = Rotation.from_quat(wrist_quat[w]).as_matrix()
        for k in range(4):
            b = body_q[w, newton_hand.body_index[f"palm_fsr{k}"]]
            np.testing.assert_allclose(b[0:3], wrist @ pos[k] + wrist_pos[w], atol=1e-5)
            angle = (Rotation.from_quat(b[3:7]).inv() * Rotation.from_matrix(wrist @ rot[k])).magnitude()
            assert angle < 1e-4
    # the explorer has none
    assert hand_for("right").palm_fsr_X.shape == (0,) and (hand_for("right").proxy_palm_region.numpy() == -1).all()


SPACING = 0.002  # dense palm proxies for the sensing-area tests [m]


def test_palm_regions_are_discs_of_the_sensing_radius():
    hand = hand_for("left", spacing_palm=SPACING)
    region = hand.proxy_palm_region.numpy()
    palm = np.arange(len(region)) < hand.finger_proxy_start.numpy()[0]
    assert (region[~palm] == -1).all()
    p, n = hand.proxy_pos.numpy().astype(np.float64), hand.proxy_normal.numpy().astype(np.float64)
    pos, rot = frames(hand)
    for k in range(4):
        mine = region == k
        d = p[mine] - pos[k]
        lateral = np.linalg.norm(d - np.outer(d @ rot[k][:, 2], rot[k][:, 2]), axis=1)
        assert lateral.max() <= PALM_FSR_RADIUS + 1e-6
        assert (n[mine] @ rot[k][:, 2] > np.cos(np.radians(45.0))).all()
        # the area is a disc of the sensing radius seen along the normal: the proxies, one per
        # spacing^2 of box surface, cover about pi r^2 (a little more where the boxes step)
        area = mine.sum() * SPACING**2
        assert 0.8 * np.pi * PALM_FSR_RADIUS**2 < area < 1.5 * np.pi * PALM_FSR_RADIUS**2
    # nothing off the palm front: every region proxy faces the palm's way
    assert (n[region >= 0][:, 1] > 0.5).all()


def test_palm_regions_lie_over_the_reference_palm_front():
    hand = hand_for("left", spacing_palm=SPACING)
    region = hand.proxy_palm_region.numpy()
    p = hand.proxy_pos.numpy().astype(np.float64)
    hull = reference_palm_hull()
    for k in range(4):
        # on the collision boxes over the reference palm's front: outside the hull but for the
        # box fit's 1 mm grid (trimesh: negative outside), close to it (the palm boxes lie up to
        # 15 mm out at their corners)
        depth = trimesh.proximity.signed_distance(hull, p[region == k])
        assert depth.max() < 1e-3 and np.median(depth) > -3e-3 and depth.min() > -1e-2


def test_palm_fsr_not_on_the_base_is_input_error(tmp_path):
    text = (ASSET_DIR / "ability_hand_left.urdf").read_text()
    old = '<parent link="base"/>\n    <child link="palm_fsr2"/>'
    assert old in text
    bad = tmp_path / "hand.urdf"
    bad.write_text(text.replace(old, '<parent link="index_L2"/>\n    <child link="palm_fsr2"/>'))
    with pytest.raises(InputError, match="palm_fsr2 is not fixed to the base"):
        HandModel.build("left", device="cpu", urdf_path=bad)
