import numpy as np
import pytest
import trimesh

from warp_touch import metrics
from warp_touch.errors import InputError


def _pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    pose = np.eye(4)
    axis = rotvec if np.any(rotvec) else (1.0, 0.0, 0.0)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(np.linalg.norm(rotvec), axis)[:3, :3]
    pose[:3, 3] = t
    return pose


def test_sample_model_points_on_surface_uniform_and_seeded():
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.4))
    p = metrics.sample_model_points(box.vertices, box.faces, n=20000, seed=3)
    assert p.shape == (20000, 3) and p.dtype == np.float64
    np.testing.assert_array_equal(p, metrics.sample_model_points(box.vertices, box.faces, n=20000, seed=3))
    assert not np.array_equal(p, metrics.sample_model_points(box.vertices, box.faces, n=20000, seed=4))
    # every sample lies on a face of the box: one coordinate at +-half extent
    half = np.array([0.05, 0.1, 0.2])
    on_face = np.isclose(np.abs(p), half, atol=1e-12)
    assert np.all(on_face.any(axis=1))
    # area-uniform: the share of samples on the x faces is their share of the area
    area = {0: 2 * 0.2 * 0.4, 1: 2 * 0.1 * 0.4, 2: 2 * 0.1 * 0.2}
    total = sum(area.values())
    for axis, a in area.items():
        assert abs(on_face[:, axis].mean() - a / total) < 0.015


def test_add_and_add_s_match_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 0.05
    est, gt = _pose((0.3, -0.2, 0.5), (0.01, 0.02, -0.03)), _pose((-0.1, 0.4, 0.2), (0.0, -0.01, 0.02))
    pe = pts @ est[:3, :3].T + est[:3, 3]
    pg = pts @ gt[:3, :3].T + gt[:3, 3]
    assert metrics.add(est, gt, pts) == pytest.approx(np.mean(np.sqrt(((pe - pg) ** 2).sum(1))), rel=1e-12)
    brute = np.sqrt(((pe[:, None, :] - pg[None, :, :]) ** 2).sum(-1)).min(axis=1).mean()
    assert metrics.add_s(est, gt, pts) == pytest.approx(brute, rel=1e-12)
    assert metrics.add_s(est, gt, pts) < metrics.add(est, gt, pts)


def test_translation_gives_add_equal_to_distance():
    pts = metrics.sample_model_points(*_mesh(trimesh.creation.box(extents=(0.05, 0.07, 0.09))))
    gt = _pose((0.2, 0.1, -0.4), (0.1, 0.0, 0.2))
    est = gt.copy()
    est[:3, 3] += np.array([0.003, -0.004, 0.0])  # |d| = 5 mm
    assert metrics.add(est, gt, pts) == pytest.approx(0.005, rel=1e-12)
    assert metrics.add_s(est, gt, pts) <= 0.005 + 1e-12
    assert metrics.add(gt, gt, pts) == 0.0 and metrics.add_s(gt, gt, pts) == 0.0


def _mesh(m):
    return m.vertices, m.faces


def test_rotated_sphere_has_near_zero_add_s_but_large_add():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    pts = metrics.sample_model_points(sphere.vertices, sphere.faces, n=20000)
    gt = _pose(t=(0.0, 0.0, 0.1))
    est = _pose((0.0, 0.0, np.pi / 2), (0.0, 0.0, 0.1))
    # what is left is the sampling floor: the mean nearest-neighbour distance of n uniform
    # points on area A is about 0.5 sqrt(A / n) = 0.63 mm here
    floor = 0.5 * np.sqrt(4 * np.pi * 0.05**2 / len(pts))
    assert metrics.add_s(est, gt, pts) < 1.2 * floor
    # ADD of a 90 degree turn about z: mean of |chord| = sqrt(2) * distance from the axis
    r_xy = np.linalg.norm(pts[:, :2], axis=1)
    assert metrics.add(est, gt, pts) == pytest.approx(np.sqrt(2.0) * r_xy.mean(), rel=1e-9)


def test_auc_single_case_closed_form():
    for d in (0.0, 0.001, 0.0234, 0.05, 0.0999, 0.1, 0.3):
        assert metrics.auc_add_s([d]) == pytest.approx(1.0 - min(d, 0.1) / 0.1, abs=1e-12)
    assert metrics.auc_add_s([np.nan]) == 0.0
    with pytest.raises(InputError):
        metrics.auc_add_s([])


def test_auc_matches_hand_integrated_curve():
    # values 0.01, 0.03, 0.03, 0.2: accuracy 0 on [0, .01), 1/4 on [.01, .03), 3/4 on [.03, .1]
    values = [0.03, 0.2, 0.01, 0.03]
    area = 0.25 * (0.03 - 0.01) + 0.75 * (0.1 - 0.03)
    assert metrics.auc_add_s(values) == pytest.approx(area / 0.1, abs=1e-12)
    # and a fine numerical integration of the accuracy curve
    rng = np.random.default_rng(1)
    v = rng.uniform(0.0, 0.15, 57)
    t = np.linspace(0.0, 0.1, 200001)
    accuracy = (v[None, :] <= t[:, None]).mean(axis=1)
    assert metrics.auc_add_s(v) == pytest.approx(np.trapezoid(accuracy, t) / 0.1, abs=1e-4)
    assert metrics.auc_add_s(v, max_threshold=0.05) == pytest.approx(np.mean(1 - np.minimum(v, 0.05) / 0.05), abs=1e-12)


def _cap_contacts(radius, theta, spacing, pose):
    """Points on a sphere's cap of half-angle theta about +z, about ``spacing`` apart, world frame."""
    n = int(4 * np.pi * radius**2 / spacing**2)
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    p = radius * np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    p = p[p[:, 2] >= radius * np.cos(theta)]
    return p @ pose[:3, :3].T + pose[:3, 3]


def test_coverage_iou_on_sphere_cap_equals_cap_area_fraction():
    radius, theta, r_cov = 0.05, np.deg2rad(60.0), 0.005
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    pose = _pose((0.5, -0.3, 0.8), (0.1, -0.2, 0.3))
    contacts = _cap_contacts(radius, theta, 0.0005, pose)
    iou = metrics.coverage_iou(contacts, sphere.vertices, sphere.faces, pose, n_samples=40000)
    # covered: surface within 5 mm (chord) of the cap, i.e. the cap widened by 2 asin(r / 2R)
    expected = (1 - np.cos(theta + 2 * np.arcsin(r_cov / (2 * radius)))) / 2
    # sampling error ~ sqrt(p(1-p)/n) = 0.002; de-duplication moves the boundary by < 1 mm (0.01)
    assert iou == pytest.approx(expected, abs=0.012)
    # the pose matters: with the identity pose the contacts are 0.3 m away from the surface
    assert metrics.coverage_iou(contacts, sphere.vertices, sphere.faces, np.eye(4)) == 0.0


def test_coverage_iou_dedup_and_radius():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    top = np.array([[0.0, 0.0, 0.05]])
    # one contact covers a disc of chord radius 5 mm: area fraction (1 - cos a) / 2, a = 2 asin(r / 2R)
    a = 2 * np.arcsin(0.005 / 0.1)
    iou = metrics.coverage_iou(top, sphere.vertices, sphere.faces, np.eye(4), n_samples=200000)
    assert iou == pytest.approx((1 - np.cos(a)) / 2, rel=0.1)
    # repeated contacts in one 2 mm cell count once
    assert metrics.coverage_iou(np.repeat(top, 50, 0), sphere.vertices, sphere.faces, np.eye(4), n_samples=200000) == iou
    assert metrics.coverage_iou(np.zeros((0, 3)), sphere.vertices, sphere.faces, np.eye(4)) == 0.0


def test_deduplicate_is_a_voxel_centroid_filter():
    p = np.array([[0.0001, 0.0001, 0.0001], [0.0011, 0.0003, 0.0005], [0.0031, 0.0, 0.0]])
    out = metrics.deduplicate(p, 0.002)
    np.testing.assert_allclose(np.sort(out[:, 0]), [0.0006, 0.0031])
    assert len(out) == 2


def test_voxel_iou_against_set_reference():
    # faces off the voxel boundaries, so that the pose round trip cannot move a sample across one
    box = trimesh.creation.box(extents=(0.0612, 0.0833, 0.0974))
    pose = _pose((0.1, 0.2, 0.3), (0.0, 0.05, 0.1))
    samples = metrics.sample_model_points(box.vertices, box.faces, metrics.COVERAGE_SAMPLES, 0)
    cells_s = {tuple(c) for c in np.floor(samples / 0.005).astype(int)}
    # all surface samples as contacts: IoU 1; half of them plus far-away points: reference count
    world = samples @ pose[:3, :3].T + pose[:3, 3]
    assert metrics.voxel_iou(world, box.vertices, box.faces, pose) == pytest.approx(1.0, abs=1e-3)
    half = samples[samples[:, 0] > 0.0]
    far = np.array([[1.0, 1.0, 1.0], [1.0, 1.01, 1.0]])
    contacts = np.vstack([half, far])
    cells_c = {tuple(c) for c in np.floor(contacts / 0.005).astype(int)}
    expected = len(cells_c & cells_s) / len(cells_c | cells_s)
    got = metrics.voxel_iou(contacts @ pose[:3, :3].T + pose[:3, 3], box.vertices, box.faces, pose)
    assert got == pytest.approx(expected, abs=1e-12)
    assert 0.3 < got < 0.7


def test_summary_table_and_mean_rows():
    rows = [
        {"object": "box", "method": "a", "auc_add_s": 0.9, "trials": 2},
        {"object": "can", "method": "a", "auc_add_s": 0.5, "trials": 2},
        {"object": "box", "method": "b", "auc_add_s": 0.25, "trials": 2},
    ]
    means = metrics.mean_rows(rows, ["method"], ["auc_add_s"])
    assert means == [{"object": "ALL", "method": "a", "auc_add_s": 0.7}, {"object": "ALL", "method": "b", "auc_add_s": 0.25}]
    text = metrics.summary_table(rows + means, ["object", "method", "auc_add_s"])
    lines = text.splitlines()
    assert lines[0].split() == ["object", "method", "auc_add_s"]
    assert len(lines) == 2 + 5
    assert lines[2].split() == ["box", "a", "0.9000"] and lines[-1].split() == ["ALL", "b", "0.2500"]
    assert len({len(line) for line in lines[2:]}) == 1
