"""Taped gradients (``warp_touch.kernels.enable_gradients``) of the pose loss, the depth render and
the signed-distance query, against central differences of the same float32 kernels taken in
float64 on the host, against the estimator's analytic gradient, against trimesh's closest points,
and, for the torch function, against ``torch.autograd.gradcheck``.

The set-ups keep every residual where the loss is smooth: contacts, free balls and ray hits on
the faces of a 10 cm cube at least 2 cm from its edges (the model normals are constant there
and the distance field is linear), residuals well inside the Cauchy loss's smooth range, render
samples at pixel centres (the z-buffer's winner cannot change under the steps used)."""

import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch import kernels
from warp_touch.kernels import pose_loss, pose_tape, render
from warp_touch.kernels import sdf as sdf_kernels
from warp_touch.objects import make_primitive
from warp_touch.pose.estimator import apply_twist, prepare_model, to_transforms
from warp_touch.sdf import ObjectSDF

TERMS = ("point", "normal", "free", "depth")
SIGMA = (0.003, 0.2, 0.003, 0.004)
WEIGHT = (1.0, 0.5, 1.0, 0.7)


@pytest.fixture(scope="module", autouse=True)
def gradients():
    kernels.enable_gradients()
    yield
    kernels.enable_gradients(False)


@pytest.fixture(scope="module")
def cube():
    box = make_primitive("cuboid", (0.1, 0.1, 0.1))
    return prepare_model(box.vertices, box.faces)


def _vec(a, dtype=wp.vec3, grad=False):
    width = {wp.vec3: 3, wp.vec4: 4}[dtype]
    return wp.array(np.asarray(a, dtype=np.float32).reshape(-1, width), dtype=dtype, requires_grad=grad)


def _cube_problem(rng):
    """A pose near a known one and, in the world frame: contacts 0.5 to 1.5 mm off three faces
    (noisy normals), free balls overlapping the +y face, depth rays from a camera on +x onto the
    +x face with observed depths 1 to 3 mm off."""
    rot = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    trans = np.array([0.01, 0.02, 0.15])
    pts, nrm = [], []
    for axis in range(3):
        uv = rng.uniform(-0.03, 0.03, (5, 2))
        pts.append(np.insert(uv, axis, 0.05 + rng.choice([-1, 1], 5) * rng.uniform(0.0005, 0.0015, 5), axis=1))
        n = np.zeros((5, 3))
        n[:, axis] = 1.0
        nrm.append(n + rng.normal(0.0, 0.1, (5, 3)))
    pts, nrm = np.concatenate(pts), np.concatenate(nrm)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    free = np.column_stack([rng.uniform(-0.03, 0.03, 4), np.full(4, 0.052), rng.uniform(-0.03, 0.03, 4), np.full(4, 0.004)])
    origin = np.array([0.35, 0.0, 0.0])
    targets = np.column_stack([np.full(6, 0.05), rng.uniform(-0.03, 0.03, (6, 2))])
    targets += (targets - origin) / np.linalg.norm(targets - origin, axis=1, keepdims=True) * rng.uniform(0.001, 0.003, (6, 1)) * rng.choice([-1, 1], (6, 1))
    world = lambda x: x @ rot.T + trans
    free[:, :3] = world(free[:, :3])
    return rot, trans, {"points": world(pts), "normals": nrm @ rot.T, "free": free,
                        "origins": np.tile(world(origin), (6, 1)), "targets": world(targets)}


def _arrays(data, grad=False):
    return {"points": _vec(data["points"], grad=grad), "normals": _vec(data["normals"], grad=grad),
            "free": _vec(data["free"], wp.vec4, grad=grad), "origins": _vec(data["origins"]),
            "targets": _vec(data["targets"], grad=grad)}


def _loss(model, poses, arr, exact, offset):
    return pose_loss.robust_loss(model.sdf.data, exact, 0.05, poses, arr["points"], arr["normals"], offset, arr["free"],
                                 arr["origins"], arr["targets"], SIGMA, WEIGHT)


def _loss_np(model, rot, trans, data, exact, offset):
    """(H, 4) float64 robust loss of poses (H, 3, 3), (H, 3) (forward only)."""
    return _loss(model, to_transforms(rot, trans), _arrays(data), exact, offset).numpy().astype(np.float64)


def _start(rng):
    rot, trans, data = _cube_problem(rng)
    pivot = data["points"].mean(axis=0)
    # slightly off the set-up's pose so that every residual is non-zero
    rot, trans = apply_twist(rot[None], trans[None], np.array([[0.0005, -0.0007, 0.0004, 0.004, -0.006, 0.005]]), pivot)
    return rot, trans, data, pivot


def _taped(model, rot, trans, data, pivot, exact, offset):
    """Tape apply_twist(0) -> robust_loss; returns the gradient per term and of the sum, each a
    dict of float64 arrays w.r.t. the twist (6,), points, normals, free balls and ray targets."""
    xi = wp.zeros(1, dtype=wp.spatial_vector, requires_grad=True)
    arr = _arrays(data, grad=True)
    tape = wp.Tape()
    with tape:
        loss = _loss(model, pose_tape.apply_twist(xi, pivot, to_transforms(rot, trans)), arr, exact, offset)
    out = {}
    for k, seed in enumerate([np.eye(4)[t] for t in range(4)] + [np.ones(4)]):
        tape.backward(grads={loss: wp.array(seed[None].astype(np.float32))})
        out[k] = {"twist": xi.grad.numpy()[0].astype(np.float64),
                  **{key: arr[key].grad.numpy().astype(np.float64) for key in ("points", "normals", "free", "targets")}}
        tape.zero()
    return loss.numpy().astype(np.float64), out


def _fd_inputs(model, rot, trans, data, exact, offset, key, step):
    """Central differences (4 terms) of the loss w.r.t. each coordinate of data[key]: (n, width, 4)."""
    base = data[key]
    fd = np.zeros(base.shape + (4,))
    for i in np.ndindex(base.shape):
        plus, minus = dict(data), dict(data)
        plus[key], minus[key] = base.copy(), base.copy()
        plus[key][i] += step
        minus[key][i] -= step
        fd[i] = (_loss_np(model, rot, trans, plus, exact, offset)[0] - _loss_np(model, rot, trans, minus, exact, offset)[0]) / (2 * step)
    return fd


def _close(taped, fd, what):
    scale = np.abs(fd).max()
    np.testing.assert_allclose(taped, fd, rtol=2e-3, atol=2e-3 * scale, err_msg=what)


def test_defaults_stay_forward_only():
    # a fresh process that imports the estimator and the simulator compiles nothing with adjoints,
    # and does not load the twist update
    code = ("import sys, warp as wp, warp_touch.pose.estimator, warp_touch.env, warp_touch.kernels as k\n"
            "print('warp_touch.kernels.pose_tape' in sys.modules)\n"
            "from warp_touch.kernels import hand, memory, observe, pose_loss, pose_tape, render, sdf, touch\n"
            "print([wp.get_module_options(m)['enable_backward'] for m in (hand, memory, observe, pose_tape, render, sdf, touch, pose_loss)])\n"
            "k.enable_gradients()\n"
            "print([wp.get_module_options(m)['enable_backward'] for m in (hand, memory, observe, pose_tape, render, sdf, touch, pose_loss)])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "False"
    before, after = eval(out[1]), eval(out[2])
    assert before[3:6] + before[7:] == [False] * 4 and after[3:6] + after[7:] == [True] * 4
    assert before[:3] + before[6:7] == after[:3] + after[6:7]  # the other modules are left as they were


@pytest.mark.parametrize("exact, offset", [(False, 0.0), (True, 0.0), (True, 0.001)])
def test_taped_pose_gradient_equals_the_estimators_analytic_one(cube, exact, offset):
    rot, trans, data, pivot = _start(np.random.default_rng(0))
    arr = _arrays(data)
    loss = wp.zeros((1, 4), dtype=float)
    grad = wp.zeros((1, 4), dtype=wp.spatial_vector)
    jtj = wp.zeros(1, dtype=wp.spatial_matrix)
    pose_loss.pose_system(cube.sdf.data, exact, 0.05, to_transforms(rot, trans), pivot, arr["points"], arr["normals"], offset,
                          arr["free"], arr["origins"], arr["targets"], SIGMA, WEIGHT, loss, grad, jtj)
    taped_loss, taped = _taped(cube, rot, trans, data, pivot, exact, offset)
    analytic = grad.numpy()[0].astype(np.float64)
    np.testing.assert_allclose(taped_loss, loss.numpy(), rtol=1e-5)
    for term, name in enumerate(TERMS):
        assert taped_loss[0, term] > 1e-3, f"term {name} is inactive in this set-up"
        np.testing.assert_allclose(taped[term]["twist"], analytic[term], rtol=1e-3, atol=1e-4 * np.abs(analytic[term]).max(), err_msg=name)
    np.testing.assert_allclose(taped[4]["twist"], analytic.sum(axis=0), rtol=1e-3, atol=1e-4 * np.abs(analytic).max())


@pytest.mark.parametrize("exact, offset", [(False, 0.0), (True, 0.001)])
def test_taped_gradients_match_central_differences(cube, exact, offset):
    rot, trans, data, pivot = _start(np.random.default_rng(1))
    _loss0, taped = _taped(cube, rot, trans, data, pivot, exact, offset)
    # the pose: twists applied on the host in float64 (the estimator's apply_twist), all 12 in one launch
    step = 1e-4
    rot12 = np.repeat(rot, 12, axis=0)
    trans12 = np.repeat(trans, 12, axis=0)
    r, t = apply_twist(rot12, trans12, np.concatenate([step * np.eye(6), -step * np.eye(6)]), pivot)
    values = _loss_np(cube, r, t, data, exact, offset)
    fd_twist = (values[:6] - values[6:]) / (2 * step)  # (6, 4)
    fd = {"twist": fd_twist,
          "points": _fd_inputs(cube, rot, trans, data, exact, offset, "points", 2e-5),
          "normals": _fd_inputs(cube, rot, trans, data, exact, offset, "normals", 1e-4),
          "free": _fd_inputs(cube, rot, trans, data, exact, offset, "free", 2e-5),
          "targets": _fd_inputs(cube, rot, trans, data, exact, offset, "targets", 2e-5)}
    for term, name in list(enumerate(TERMS)) + [(4, "sum")]:
        for key, value in fd.items():
            reference = value[..., term] if term < 4 else value.sum(axis=-1)
            _close(taped[term][key], reference, f"{name} w.r.t. {key}")
    # each term reaches the inputs it depends on, and only those
    assert np.abs(taped[0]["points"]).max() > 1.0 and np.abs(taped[0]["normals"]).max() == 0.0
    assert np.abs(taped[1]["normals"]).max() > 1.0 and np.abs(taped[1]["points"]).max() == 0.0
    assert np.abs(taped[2]["free"]).max() > 1.0 and np.abs(taped[3]["targets"]).max() > 1.0


def test_render_depth_gradient_matches_central_differences():
    # 24 samples at the centres of distinct pixels of a 32 x 32 camera looking down +z, on slanted
    # planes facing it; the sample frame is moved by a twist about its centroid
    rng = np.random.default_rng(2)
    k = (100.0, 100.0, 16.0, 16.0)
    pix = rng.choice(32 * 32, 24, replace=False)
    row, col = pix // 32, pix % 32
    z = rng.uniform(0.25, 0.35, 24)
    pts = np.column_stack([(col + 0.5 - k[2]) * z / k[0], (row + 0.5 - k[3]) * z / k[1], z])
    nrm = np.column_stack([rng.uniform(-0.3, 0.3, (24, 2)), -np.ones(24)])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    views = wp.array([wp.transform_identity()], dtype=wp.transform)
    pivot = pts.mean(axis=0)
    weights = rng.uniform(0.5, 1.5, (1, 1, 32, 32))

    def objective(points, twist):
        poses = pose_tape.apply_twist(twist, pivot, wp.array([wp.transform_identity()], dtype=wp.transform))
        return render.render_depth(points, _vec(nrm), poses, views, k, 32, 32)

    points = _vec(pts, grad=True)
    xi = wp.zeros(1, dtype=wp.spatial_vector, requires_grad=True)
    tape = wp.Tape()
    with tape:
        depth = objective(points, xi)
    filled = np.isfinite(depth.numpy())
    assert filled.sum() == 24
    tape.backward(grads={depth: wp.array(np.where(filled, weights, 0.0).astype(np.float32))})

    def value(points_np, twist_np):
        d = objective(_vec(points_np), wp.array(twist_np[None].astype(np.float32), dtype=wp.spatial_vector)).numpy()
        assert np.array_equal(np.isfinite(d), filled)
        return float(np.sum(np.where(filled, d.astype(np.float64) * weights, 0.0)))

    step = 1e-4
    fd_twist = np.array([(value(pts, step * e) - value(pts, -step * e)) / (2 * step) for e in np.eye(6)])
    fd_points = np.zeros_like(pts)
    for i in np.ndindex(pts.shape):
        plus, minus = pts.copy(), pts.copy()
        plus[i] += step
        minus[i] -= step
        fd_points[i] = (value(plus, np.zeros(6)) - value(minus, np.zeros(6))) / (2 * step)
    _close(xi.grad.numpy()[0], fd_twist, "render w.r.t. the twist")
    _close(points.grad.numpy(), fd_points, "render w.r.t. the points")
    # analytic: a pixel's depth is its sample's z
    np.testing.assert_allclose(fd_points, np.column_stack([np.zeros((24, 2)), weights[0, 0, row, col]]), atol=2e-3)


def test_sdf_query_gradient_matches_central_differences_and_trimesh():
    # points 1 mm (exact mesh query) and 8 to 12 mm (grid) outside and inside a 5 cm icosphere;
    # the grid ones kept away from cell faces, where the trilinear slope jumps, the exact ones
    # inside kept over the middle of a facet: inside a polyhedron every edge has a medial surface
    # (two facets equidistant), where the distance has a kink
    sphere = make_primitive("sphere", 0.05)
    tm = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
    model = ObjectSDF.build([sphere])
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius = 0.05 + np.concatenate([rng.choice([-1, 1], 200) * 0.001, rng.choice([-1, 1], 200) * rng.uniform(0.008, 0.012, 200)])
    pts = dirs * radius[:, None]
    grid = model.grids[0]
    frac = (pts - grid.origin) / grid.spacing % 1.0
    closest, _dist, tri = trimesh.proximity.closest_point(tm, pts)
    bary = trimesh.triangles.points_to_barycentric(tm.triangles[tri], closest)
    near = np.arange(400) < 200
    keep = np.where(near, (radius > 0.05) | (bary.min(axis=1) > 0.15), np.all((frac > 0.2) & (frac < 0.8), axis=1))
    pts, near, radius, closest = pts[keep], near[keep], radius[keep], closest[keep]
    index = wp.zeros(len(pts), dtype=wp.int32)
    points = _vec(pts, grad=True)
    tape = wp.Tape()
    with tape:
        distance = sdf_kernels.query_distance(model.data, index, points)
    tape.backward(grads={distance: wp.ones(len(pts), dtype=wp.float32)})
    taped = points.grad.numpy().astype(np.float64)
    step = 1e-5
    fd = np.zeros_like(pts)
    for axis in range(3):  # each distance depends on its own point only: shift them all at once
        e = np.zeros(3)
        e[axis] = step
        plus = sdf_kernels.query_distance(model.data, index, _vec(pts + e)).numpy().astype(np.float64)
        minus = sdf_kernels.query_distance(model.data, index, _vec(pts - e)).numpy().astype(np.float64)
        fd[:, axis] = (plus - minus) / (2 * step)
    np.testing.assert_allclose(taped, fd, atol=5e-3)
    # exact near the surface: the unit direction away from trimesh's closest point (inward inside)
    direction = (pts[near] - closest[near]) * np.sign(radius[near] - 0.05)[:, None]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    np.testing.assert_allclose(taped[near], direction, atol=2e-3)
    # the grid's slope away from it: within a few degrees of the radial direction
    radial = pts[~near] / np.linalg.norm(pts[~near], axis=1, keepdims=True)
    cos = np.sum(taped[~near] * radial, axis=1) / np.linalg.norm(taped[~near], axis=1)
    assert near.sum() > 120 and (~near).sum() > 20 and cos.min() > np.cos(np.radians(5.0))


def test_torch_pose_loss_passes_gradcheck(cube):
    from warp_touch.differentiable import LossSetup, pose_loss as torch_pose_loss

    rot, trans, data, pivot = _start(np.random.default_rng(4))
    arr = _arrays(data)
    setup = LossSetup(cube.sdf.data, pivot, arr["free"], arr["origins"], arr["targets"], SIGMA, WEIGHT, exact=True)
    q = Rotation.from_matrix(rot[0]).as_quat()
    tensor = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, requires_grad=True)
    inputs = (tensor(np.zeros((1, 6))), tensor(np.concatenate([trans[0], q])[None]), tensor(data["points"]), tensor(data["normals"]))
    loss = torch_pose_loss(setup, *inputs)
    np.testing.assert_allclose(loss.detach().numpy(), _loss_np(cube, rot, trans, data, True, 0.0), rtol=1e-5)
    # the kernels are float32 and so are the inputs (the zero-copy path), so gradcheck's central
    # differences (step eps, absolute tolerance on each Jacobian entry) need a loss whose third
    # derivative is small at that step: scales of 1 cm (0.5 for the normals) and the weights
    # divided by the residual counts, as the estimator's are; step 1e-4 (metres, radians,
    # quaternion and normal components), float32 rounding then under 1e-3
    n, m, k = len(data["points"]), len(data["free"]), len(data["targets"])
    setup.sigma, setup.weight = (0.01, 0.5, 0.01, 0.01), (1.0 / n, 0.5 / n, 1.0 / m, 0.7 / k)
    assert np.all(torch_pose_loss(setup, *inputs).detach().numpy() > 1e-3)
    with pytest.warns(UserWarning, match="not a double precision"):
        assert torch.autograd.gradcheck(lambda *x: torch_pose_loss(setup, *x), inputs, eps=1e-4, atol=1e-2, rtol=1e-2)


def _example(*args):
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "docs" / "examples" / "gradient_refine.py"
    return subprocess.run([sys.executable, str(script), *map(str, args)], capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory):
    """A simulator run (``warp_touch.explore``: the grid explorer, 60 steps, seed 0) on the
    built-in cylinder, written as a run file, and the cylinder's mesh file."""
    from warp_touch.explore import explore
    from warp_touch.io import write_run
    from warp_touch.objects import load_object

    folder = tmp_path_factory.mktemp("refine")
    cylinder = load_object("cylinder")
    trimesh.Trimesh(cylinder.vertices, cylinder.faces, process=False).export(folder / "cylinder.obj")
    write_run(folder / "run.npz", explore(cylinder, "grid", steps=60, seed=0, progress=False))
    return folder, cylinder


def test_gradient_refine_example_converges_to_the_estimators_pose(simulated_run):
    import json

    from warp_touch.io import read_run
    from warp_touch.metrics import add_s, sample_model_points
    from warp_touch.pose import estimate

    folder, cylinder = simulated_run
    done = _example(folder / "run.npz", "--mesh", folder / "cylinder.obj", "--out", folder / "pose.json")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert sum(line.startswith("iteration ") for line in lines) == 600
    record = json.loads((folder / "pose.json").read_text())
    assert set(record) == {"pose", "score", "time_s", "add_s_m", "auc_add_s", "add_m", "fit", "ranked"}
    run = read_run(folder / "run.npz")
    # the estimator is deterministic: the same call gives the pose the example started from
    reference = estimate(run.points, run.normals, cylinder.vertices, cylinder.faces, viewpoint_origin=run.viewpoint_origin,
                         free_space=run.free_space, seed=0, contact_offset=run.contact_offset).pose
    points = sample_model_points(cylinder.vertices, cylinder.faces)
    start = [line for line in lines if line.startswith("start:")][0]
    assert float(start.split("estimator's pose ")[1].split(" mm")[0]) > 5.0  # 1 cm and 10 degrees off
    assert add_s(np.array(record["pose"]), reference, points) < 0.001
    assert record["add_s_m"] == pytest.approx(add_s(np.array(record["pose"]), run.object_pose, points))


@pytest.mark.parametrize("case", ["missing mesh", "no true pose", "iterations"])
def test_gradient_refine_bad_input_is_one_line_exit_2(simulated_run, tmp_path, case):
    folder, _cylinder = simulated_run
    run, mesh, extra = folder / "run.npz", folder / "cylinder.obj", []
    if case == "missing mesh":
        mesh = tmp_path / "absent.obj"
    elif case == "no true pose":
        data = dict(np.load(run, allow_pickle=False))
        data.pop("object_pose")
        run = tmp_path / "run.npz"
        np.savez(run, **data)
        extra = ["--start", "true"]
    else:
        extra = ["--iterations", "0"]
    done = _example(run, "--mesh", mesh, "--out", tmp_path / "pose.json", *extra)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "pose.json").exists()
