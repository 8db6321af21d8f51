import json

import numpy as np
import pytest
import trimesh
import warp as wp
from scipy.spatial.transform import Rotation

from conftest import CONCAVE_MESHES, concave_mesh
from warp_touch.cli import main
from warp_touch.errors import InputError
from warp_touch.io import write_run
from warp_touch.kernels import pose_loss
from warp_touch.metrics import add_s, sample_model_points
from warp_touch.pose import estimate
from warp_touch.pose.estimator import (ContactCloud, PoseConfig, _prepare, apply_twist, distinct_best, distinct_placements,
                                       estimate_batch, prepare_model, to_transforms)
from warp_touch.pose.reconstruct import reconstruct_surface
from warp_touch.pose.synthetic import make_cloud

CUBE = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
TERMS = ("point", "normal", "free", "depth")


def _vec3(a, device):
    return wp.array(np.asarray(a, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)


def _cube_problem(rng):
    """Residual inputs on a 10 cm cube at a known pose: contacts, free balls and depth rays, all
    at least 2 cm from an edge, so the piecewise-constant model normals are constant around them."""
    rot = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    trans = np.array([0.01, 0.02, 0.15])
    pts, nrm = [], []
    for axis in range(3):
        uv = rng.uniform(-0.03, 0.03, (6, 2))
        x = np.insert(uv, axis, 0.05 + rng.uniform(-0.002, 0.002, 6), axis=1)
        n = np.zeros(3)
        n[axis] = 1.0
        pts.append(x)
        nrm.append(np.tile(n, (6, 1)) + rng.normal(0.0, 0.08, (6, 3)))
    pts, nrm = np.concatenate(pts), np.concatenate(nrm)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    free = np.concatenate([rng.uniform(-0.03, 0.03, (5, 2)), np.full((5, 1), 0.052)], axis=1)[:, [2, 0, 1]]
    free_r = np.full((5, 1), 0.004)
    origin = np.array([0.35, 0.0, 0.0])
    targets = np.concatenate([np.full((8, 1), 0.05), rng.uniform(-0.03, 0.03, (8, 2))], axis=1)
    targets += (targets - origin) * rng.uniform(-0.01, 0.01, (8, 1))
    world = lambda x: x @ rot.T + trans
    return rot, trans, world(pts), nrm @ rot.T, np.hstack([world(free), free_r]), np.tile(world(origin), (8, 1)), world(targets)


def _losses(model, rot, trans, inputs, exact, device, offset=0.0):
    pivot, pts, nrm, free, origins, targets = inputs
    h = len(rot)
    loss = wp.zeros((h, pose_loss.NUM_TERMS), dtype=float, device=device)
    grad = wp.zeros((h, pose_loss.NUM_TERMS), dtype=wp.spatial_vector, device=device)
    jtj = wp.zeros(h, dtype=wp.spatial_matrix, device=device)
    pose_loss.pose_system(
        model.sdf.data, exact, 0.05,
        to_transforms(rot, trans, device), pivot, _vec3(pts, device), _vec3(nrm, device), offset,
        wp.array(free.astype(np.float32), dtype=wp.vec4, device=device), _vec3(origins, device), _vec3(targets, device),
        (0.003, 0.2, 0.003, 0.004), (1.0, 1.0, 1.0, 1.0), loss, grad, jtj, device=device,
    )
    return loss.numpy().astype(np.float64), grad.numpy().astype(np.float64), jtj.numpy()


@pytest.mark.parametrize("exact, offset", [(False, 0.0), (True, 0.0), (True, 0.0015)])
def test_every_loss_term_gradient_matches_central_differences(device, exact, offset):
    rng = np.random.default_rng(0)
    model = prepare_model(CUBE.vertices, CUBE.faces, device=device)
    rot, trans, pts, nrm, free, origins, targets = _cube_problem(rng)
    inputs = (pts.mean(axis=0), pts, nrm, free, origins, targets)
    # evaluate slightly off the true pose so that every residual is non-zero
    rot, trans = apply_twist(rot[None], trans[None], np.array([[0.001, -0.0015, 0.001, 0.01, -0.02, 0.015]]), inputs[0])
    loss, grad, jtj = _losses(model, rot, trans, inputs, exact, device, offset)
    step = 1e-4
    plus = apply_twist(np.repeat(rot, 6, 0), np.repeat(trans, 6, 0), step * np.eye(6), inputs[0])
    minus = apply_twist(np.repeat(rot, 6, 0), np.repeat(trans, 6, 0), -step * np.eye(6), inputs[0])
    fd = (_losses(model, *plus, inputs, exact, device, offset)[0] - _losses(model, *minus, inputs, exact, device, offset)[0]) / (2 * step)
    for term, name in enumerate(TERMS):
        assert loss[0, term] > 1e-3, f"term {name} is inactive in this set-up"
        scale = np.abs(fd[:, term]).max()
        np.testing.assert_allclose(grad[0, term], fd[:, term], rtol=1e-2, atol=1e-2 * scale, err_msg=name)
    # the Gauss-Newton matrix is symmetric positive semi-definite
    np.testing.assert_allclose(jtj[0], jtj[0].T, rtol=1e-5, atol=1e-6 * np.abs(jtj[0]).max())
    assert np.linalg.eigvalsh(jtj[0].astype(np.float64)).min() > -1e-5 * np.abs(jtj[0]).max()


@pytest.mark.parametrize("offset", [0.0, 0.002])
def test_point_loss_matches_numpy_on_a_cube_face(device, offset):
    # contacts off the +x face of the 10 cm cube at the identity pose, away from the edges: their
    # exact signed distance is x - 0.05, and the point term is the Cauchy loss of (d - offset) / sigma
    rng = np.random.default_rng(5)
    model = prepare_model(CUBE.vertices, CUBE.faces, device=device)
    d = rng.uniform(-0.003, 0.006, 12)
    pts = np.column_stack([0.05 + d, rng.uniform(-0.03, 0.03, (12, 2))])
    nrm = np.tile([1.0, 0.0, 0.0], (12, 1))
    inputs = (pts.mean(axis=0), pts, nrm, np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)))
    loss = _losses(model, np.eye(3)[None], np.zeros((1, 3)), inputs, True, device, offset)[0]
    r = (d - offset) / 0.003
    assert loss[0, 0] == pytest.approx(np.sum(0.5 * np.log1p(r * r)), rel=1e-4)


def _visible_cloud(vertices, faces, pose, n, rng):
    """Noise-free contacts: surface samples at ``pose`` whose normals face +x (the explorer's side)."""
    tm = trimesh.Trimesh(vertices, faces, process=False)
    samples, face = trimesh.sample.sample_surface(tm, 20000, seed=int(rng.integers(1 << 30)))
    world = samples @ pose[:3, :3].T + pose[:3, 3]
    normals = tm.face_normals[face] @ pose[:3, :3].T
    visible = np.flatnonzero(normals[:, 0] > 0.3)
    pick = rng.choice(visible, n, replace=False)
    return world[pick], normals[pick]


@pytest.mark.parametrize("name, weight_depth", [("tool", 0.0), ("tool", 0.1), ("035_power_drill", 0.0), ("011_banana", 0.0), ("035_power_drill", 0.1)])
def test_noise_free_cloud_is_recovered_below_1mm(device, name, weight_depth):
    mesh = concave_mesh(name)
    rng = np.random.default_rng(7)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = [0.02, -0.01, 0.15]
    points, normals = _visible_cloud(mesh.vertices, mesh.faces, pose, 150, rng)
    result = estimate(points, normals, mesh.vertices, mesh.faces, viewpoint_origin=[0.4, 0.0, 0.15], seed=1, device=device,
                      config=PoseConfig(weight_depth=weight_depth))
    assert (result.surface == "none") == (weight_depth == 0.0)  # the render-and-compare term runs only when weighted
    error = add_s(result.pose, pose, sample_model_points(mesh.vertices, mesh.faces))
    assert error < 1e-3, f"ADD-S {error * 1000:.2f} mm"
    assert result.pose.shape == (4, 4) and np.allclose(result.pose[:3, :3] @ result.pose[:3, :3].T, np.eye(3), atol=1e-9)
    assert 0.0 < result.score <= 1.0
    assert result.ranked[0][1] == result.score and all(a[1] >= b[1] for a, b in zip(result.ranked, result.ranked[1:]))


@pytest.mark.parametrize("name", CONCAVE_MESHES)
def test_contact_offset_is_taken_off_the_contacts(device, name):
    # contacts sensed 2 mm in front of the surface, as a sensor under a skin reports them
    mesh = concave_mesh(name)
    rng = np.random.default_rng(3)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = [0.0, 0.01, 0.15]
    points, normals = _visible_cloud(mesh.vertices, mesh.faces, pose, 150, rng)
    points = points + 0.002 * normals
    model_points = sample_model_points(mesh.vertices, mesh.faces)
    errors = [
        add_s(estimate(points, normals, mesh.vertices, mesh.faces, viewpoint_origin=[0.4, 0.0, 0.15], seed=1, device=device,
                       contact_offset=offset).pose, pose, model_points)
        for offset in (0.002, 0.0)
    ]
    assert errors[0] < 1e-3 < errors[1], f"ADD-S {errors[0] * 1000:.2f} mm with the offset, {errors[1] * 1000:.2f} mm without"
    for bad in (-0.001, float("nan"), 0.05):
        with pytest.raises(InputError, match="contact_offset"):
            estimate(points, normals, mesh.vertices, mesh.faces, contact_offset=bad, device=device)


def test_same_seed_gives_the_same_pose(device):
    cloud = make_cloud(CUBE.vertices, CUBE.faces, "sparse", seed=4)
    runs = [
        estimate(cloud.points, cloud.normals, CUBE.vertices, CUBE.faces, cloud.viewpoint_origin, cloud.free_space, seed=2, device=device)
        for _ in range(2)
    ]
    assert np.array_equal(runs[0].pose, runs[1].pose)


def test_a_batch_of_clouds_gives_each_the_estimate_it_gets_alone(device):
    """``estimate_batch`` refines the hypotheses of clouds of different models (a cube, a seeded
    generated shape, the tool; sparse and local synthetic clouds, with free space and without) in
    the same launches;
    each result equals ``estimate`` on that cloud alone, bit for bit, and a cloud too small to
    estimate gets its InputError in its place with ``skip_invalid`` and raises it, named, without."""
    from warp_touch.shapes import random_shape

    shape, tool = random_shape(np.random.default_rng(4)), concave_mesh("tool")
    clouds = []
    for k, (mesh, density) in enumerate([(CUBE, "sparse"), (shape, "local"), (tool, "sparse"), (CUBE, "local")]):
        c = make_cloud(mesh.vertices, mesh.faces, density, seed=10 + k)
        clouds.append(ContactCloud(c.points, c.normals, mesh.vertices, mesh.faces, c.viewpoint_origin,
                                   c.free_space if k % 2 == 0 else None, contact_offset=0.001 * k))
    config = PoseConfig(grid_viewpoints=12, grid_inplane=6)
    alone = [estimate(c.points, c.normals, c.vertices, c.faces, c.viewpoint_origin, c.free_space, seed=5, device=device,
                      config=config, contact_offset=c.contact_offset) for c in clouds]
    small = ContactCloud(clouds[0].points[:5], clouds[0].normals[:5], CUBE.vertices, CUBE.faces)
    batch = estimate_batch(clouds[:2] + [small] + clouds[2:], seed=5, device=device, config=config, skip_invalid=True)
    assert isinstance(batch[2], InputError) and "has 5 points" in str(batch[2])
    batch = batch[:2] + batch[3:]
    for one, many in zip(alone, batch):
        np.testing.assert_array_equal(many.pose, one.pose)
        assert many.score == one.score and len(many.ranked) == len(one.ranked)
        np.testing.assert_array_equal(np.array([p for p, _ in many.ranked]), np.array([p for p, _ in one.ranked]))
        assert many.loss_terms == one.loss_terms and many.fit == one.fit
    with pytest.raises(InputError, match="cloud 1: the contact cloud has 5 points"):
        estimate_batch([clouds[0], small], device=device, config=config)


def test_ball_pivoting_surface_and_splat_fallback():
    g = np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2) * 0.003
    plane = np.hstack([g, np.zeros((100, 1))])
    up = np.tile([0.0, 0.0, 1.0], (100, 1))
    surface = reconstruct_surface(plane, up, 500, seed=0)
    assert surface.method == "ball_pivoting" and surface.triangles > 50
    assert np.allclose(surface.points[:, 2], 0.0, atol=1e-9) and np.allclose(surface.normals, up[:1], atol=1e-9)
    # inside the grid, up to one splat radius (the spacing, 3 mm) for contacts no triangle uses
    assert surface.points[:, :2].min() >= -0.003 - 1e-9 and surface.points[:, :2].max() <= 0.030 + 1e-9
    few, few_n = plane[[0, 33, 66, 99, 9]], up[:5]
    splats = reconstruct_surface(few, few_n, 100, seed=0)
    assert splats.method == "splats" and len(splats.points) == 100
    disc = splats.points.reshape(5, 20, 3) - few[:, None]
    assert np.allclose(disc[..., 2], 0.0) and np.linalg.norm(disc, axis=2).max() <= 0.004 + 1e-12


def _cloud(n=40):
    rng = np.random.default_rng(0)
    return rng.uniform(-0.03, 0.03, (n, 3)) + [0.0, 0.0, 0.15], np.tile([1.0, 0.0, 0.0], (n, 1))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p, n, v: (p[:0], n[:0], v), "empty"),
        (lambda p, n, v: (p[:5], n[:5], v), "at least 8"),
        (lambda p, n, v: (np.where(np.arange(len(p))[:, None] == 3, np.nan, p), n, v), "NaN"),
        (lambda p, n, v: (np.linspace(0, 1, len(p))[:, None] * [0.1, 0.02, 0.0], n, v), "line"),
        (lambda p, n, v: (p, 2.0 * n, v), "unit"),
        (lambda p, n, v: (p, n, None), "missing"),
        (lambda p, n, v: (p, n, 1000.0 * v), "millimetres"),
    ],
)
def test_bad_input_raises_input_error(change, message):
    points, normals, vertices = change(*_cloud(), CUBE.vertices)
    with pytest.raises(InputError, match=message):
        estimate(points, normals, vertices, CUBE.faces)


def test_malformed_free_space_and_viewpoint_raise():
    points, normals = _cloud()
    with pytest.raises(InputError, match="free_space"):
        estimate(points, normals, CUBE.vertices, CUBE.faces, free_space=np.zeros((4, 2)))
    with pytest.raises(InputError, match="viewpoint_origin"):
        estimate(points, normals, CUBE.vertices, CUBE.faces, viewpoint_origin=[np.inf, 0.0, 0.0])


def test_cli_prints_one_json_object_and_writes_pose(tmp_path, capsys):
    mesh_path = tmp_path / "cube.obj"
    CUBE.export(mesh_path)
    cloud = make_cloud(CUBE.vertices, CUBE.faces, "dense", seed=5)
    write_run(tmp_path / "run.npz", cloud.to_run(mesh=str(mesh_path), seed=5))
    out = tmp_path / "pose.json"
    plot = tmp_path / "p.png"
    rc = main(["estimate-pose", str(tmp_path / "run.npz"), "--mesh", str(mesh_path), "--json", "--out", str(out), "--plot", str(plot)])
    assert rc == 0
    record = json.loads(capsys.readouterr().out)
    assert set(record) == {"pose", "score", "time_s", "add_s_m", "auc_add_s", "add_m", "fit", "holder_dropped", "holder_contacts"}
    assert record["holder_dropped"] == record["holder_contacts"] == 0  # no holder in the run
    assert np.array(record["pose"]).shape == (4, 4) and record["fit"]["accepted"] is True
    assert record["add_s_m"] < 0.005 and record["auc_add_s"] == pytest.approx(1.0 - record["add_s_m"] / 0.1)
    saved = json.loads(out.read_text())
    assert saved["pose"] == record["pose"] and len(saved["ranked"]) >= 1
    assert plot.stat().st_size > 0


@pytest.mark.parametrize("target", ["run", "mesh"])
def test_cli_refuses_to_overwrite_its_inputs(tmp_path, capsys, target):
    mesh_path = tmp_path / "cube.obj"
    CUBE.export(mesh_path)
    run = tmp_path / "run.npz"
    points, normals = _cloud()
    np.savez(run, points=points.astype(np.float32), normals=normals.astype(np.float32))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    victim = run if target == "run" else mesh_path
    assert main(["estimate-pose", str(run), "--mesh", str(mesh_path), "--out", str(victim)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "would overwrite the input" in lines[0]
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize("case", ["no_keys", "too_few", "mm_mesh", "no_mesh", "bad_device", "bad_offset"])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, case):
    mesh_path = tmp_path / "cube.obj"
    (CUBE if case != "mm_mesh" else CUBE.copy().apply_scale(1000.0)).export(mesh_path)
    run = tmp_path / "run.npz"
    points, normals = _cloud()
    if case == "no_keys":
        np.savez(run, pts=points)
    elif case == "too_few":
        np.savez(run, points=points[:4].astype(np.float32), normals=normals[:4].astype(np.float32))
    else:
        np.savez(run, points=points.astype(np.float32), normals=normals.astype(np.float32))
    argv = ["estimate-pose", str(run), "--mesh", str(tmp_path / "absent.obj") if case == "no_mesh" else str(mesh_path), "--json"]
    extra = {"bad_device": ["--device", "nodevice:7"], "bad_offset": ["--contact-offset", "-0.002"]}.get(case, [])
    rc = main(argv + extra)
    captured = capsys.readouterr()
    assert rc == 2
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warp-touch: error:")


def test_symmetric_copies_are_one_placement(device):
    model = prepare_model(CUBE.vertices, CUBE.faces, device=device)
    base = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    quarter = base @ Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix()
    rot = np.stack([base, quarter, base, base])
    trans = np.array([[0.0, 0.0, 0.15], [0.0, 0.0, 0.15], [0.02, 0.0, 0.15], [0.0, 0.0, 0.151]])
    # a quarter turn of a cube and a 1 mm shift are the same placement; a 2 cm shift is not
    picked = distinct_placements(rot, trans, np.array([0.1, 0.2, 0.3, 0.15]), 4, model, 0.005)
    assert picked.tolist() == [0, 2]
    assert distinct_best(rot, trans, np.array([0.1, 0.2, 0.3, 0.15]), 4, np.radians(8.0), 0.005).tolist() == [0, 1, 2]


def test_uncovered_fraction_prefers_the_pose_the_contacts_cover(device):
    """Contacts over the whole +x face of the cube: at the true pose no explorer-facing surface is
    left untouched; shifted by 4 cm along y, part of the face near the cloud is."""
    model = prepare_model(CUBE.vertices, CUBE.faces, device=device)
    g = np.stack(np.meshgrid(np.linspace(-0.045, 0.045, 10), np.linspace(-0.045, 0.045, 10)), -1).reshape(-1, 2)
    points = np.hstack([np.full((100, 1), 0.05), g]) + [0.0, 0.0, 0.15]
    normals = np.tile([1.0, 0.0, 0.0], (100, 1))
    cloud = _prepare(ContactCloud(points, normals, CUBE.vertices, CUBE.faces, np.array([0.4, 0.0, 0.15])), 0, wp.get_device(device), PoseConfig())
    assert cloud.model is model
    frac = cloud.uncovered(PoseConfig(), np.stack([np.eye(3)] * 2), np.array([[0.0, 0.0, 0.15], [0.0, 0.04, 0.15]]))
    assert frac[0] == 0.0 and frac[1] > 0.0


def test_model_grid_is_baked_once_into_the_disk_cache(tmp_path, monkeypatch, device):
    """A fresh process (empty memory cache) reads the model's grid and node normals from the
    simulator's disk cache instead of baking them again; the grid is the cube's signed distance."""
    from warp_touch import sdf
    from warp_touch.kernels import sdf as sdf_kernels
    from warp_touch.pose import estimator

    monkeypatch.setenv(sdf.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(estimator, "_MODEL_CACHE", {})
    first = prepare_model(CUBE.vertices, CUBE.faces, device=device).sdf.grids[0]
    assert len(list(sdf.cache_dir().iterdir())) == 1
    axes = [first.origin[a] + first.spacing * np.arange(first.values.shape[a]) for a in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = np.abs(nodes) - 0.05
    box = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    np.testing.assert_allclose(first.values.reshape(-1), box, atol=2e-6)

    monkeypatch.setattr(estimator, "_MODEL_CACHE", {})
    monkeypatch.setattr(sdf_kernels, "bake_grid", lambda *a, **k: pytest.fail("baked again"))
    second = prepare_model(CUBE.vertices, CUBE.faces, device=device).sdf.grids[0]
    np.testing.assert_array_equal(second.values, first.values)
    np.testing.assert_array_equal(second.normals, first.normals)


def test_placement_gap_matches_numpy(device):
    """``pose_loss.placement_gap``: mean |trilinear grid distance| (SciPy's interpolation of the
    baked nodes, plus the distance to the grid box outside it) of the model's samples at one pose,
    seen from the model at other poses."""
    from scipy.ndimage import map_coordinates

    model = prepare_model(CUBE.vertices, CUBE.faces, device=device)
    grid = model.sdf.grids[0]
    rng = np.random.default_rng(2)
    rot = Rotation.random(5, random_state=rng).as_matrix()
    trans = rng.uniform(-0.01, 0.01, (5, 3))
    samples = wp.array(model.samples.astype(np.float32), dtype=wp.vec3, device=device)
    poses = to_transforms(rot, trans, device).numpy()
    gap = pose_loss.placement_gap(model.sdf.data, samples, wp.array(poses[[0] * 4], dtype=wp.transform, device=device),
                                  wp.array(poses[1:], dtype=wp.transform, device=device), device=device).numpy()
    world = model.samples @ rot[0].T + trans[0]
    local = np.einsum("kji,ksj->ksi", rot[1:], world[None] - trans[1:, None, :])
    upper = grid.origin + grid.spacing * (np.array(grid.values.shape) - 1)
    clamped = np.clip(local.reshape(-1, 3), grid.origin, upper)
    d = map_coordinates(grid.values.astype(np.float64), ((clamped - grid.origin) / grid.spacing).T, order=1)
    d += np.linalg.norm(local.reshape(-1, 3) - clamped, axis=1)
    ref = np.abs(d).reshape(4, -1).mean(axis=1)
    assert np.all(ref > 1e-3)  # the poses differ: a real gap to compare
    np.testing.assert_allclose(gap, ref, rtol=1e-3, atol=2e-6)
