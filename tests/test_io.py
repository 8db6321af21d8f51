import json
import zipfile

import numpy as np
import open3d as o3d
import pytest

from warp_touch import io
from warp_touch.errors import InputError


def _run(n=25, s=7, seed=0) -> io.RunData:
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    quats = rng.normal(size=(s, 4))
    pose = np.eye(4)
    pose[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(pose[:3, :3]) < 0:
        pose[:3, 0] *= -1
    pose[:3, 3] = rng.normal(size=3)
    return io.RunData(
        points=rng.normal(size=(n, 3)) * 0.1,
        normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
        step=rng.integers(0, s, n),
        finger=rng.integers(0, 5, n),
        region=rng.integers(0, 4, n),
        wrist_poses=np.hstack([rng.normal(size=(s, 3)), quats / np.linalg.norm(quats, axis=1, keepdims=True)]),
        viewpoint_origin=np.array([0.3, 0.0, 0.15]),
        object_pose=pose,
        mesh="/some/mesh.obj",
        free_space=rng.normal(size=(9, 3)),
        contact_offset=0.00155,
        meta={"version": "0.1.0", "seed": seed, "explorer": "grid"},
    )


def test_run_round_trip_exact_dtypes_and_keys(tmp_path):
    run = _run()
    path = io.write_run(tmp_path / "run.npz", run)
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"points", "normals", "step", "finger", "region", "wrist_poses", "viewpoint_origin",
                                "object_pose", "mesh", "free_space", "contact_offset", "meta"}
        expected = {"points": (np.float32, (25, 3)), "normals": (np.float32, (25, 3)), "step": (np.int32, (25,)),
                    "finger": (np.int8, (25,)), "region": (np.int8, (25,)), "wrist_poses": (np.float32, (7, 7)),
                    "viewpoint_origin": (np.float32, (3,)), "object_pose": (np.float64, (4, 4)),
                    "contact_offset": (np.float32, ())}
        for key, (dtype, shape) in expected.items():
            assert z[key].dtype == dtype and z[key].shape == shape, key
        assert json.loads(str(z["meta"])) == run.meta and str(z["mesh"]) == run.mesh
    back = io.read_run(path)
    np.testing.assert_array_equal(back.points, run.points.astype(np.float32))
    np.testing.assert_array_equal(back.normals, run.normals.astype(np.float32))
    np.testing.assert_array_equal(back.step, run.step)
    np.testing.assert_array_equal(back.finger, run.finger)
    np.testing.assert_array_equal(back.region, run.region)
    np.testing.assert_array_equal(back.wrist_poses, run.wrist_poses.astype(np.float32))
    np.testing.assert_array_equal(back.object_pose, run.object_pose)
    np.testing.assert_array_equal(back.free_space, run.free_space.astype(np.float32))
    assert back.mesh == run.mesh and back.meta == run.meta
    assert back.contact_offset == float(np.float32(run.contact_offset))
    assert io.read_cloud(path).contact_offset == back.contact_offset
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def test_minimal_run_and_plain_savez_files_read(tmp_path):
    run = _run()
    minimal = io.RunData(run.points, run.normals, run.step, run.finger, run.region, run.wrist_poses)
    back = io.read_run(io.write_run(tmp_path / "min.npz", minimal))
    assert back.object_pose is None and back.viewpoint_origin is None and back.mesh is None and back.meta == {}
    assert back.contact_offset == 0.0
    # a cloud a user saved with plain np.savez (float64, points and normals only) is a valid cloud
    np.savez(tmp_path / "user.npz", points=run.points, normals=run.normals)
    cloud = io.read_cloud(tmp_path / "user.npz")
    assert cloud.points.dtype == np.float32 and cloud.object_pose is None
    np.testing.assert_allclose(cloud.normals, run.normals, atol=1e-7)
    with pytest.raises(InputError, match="lacks the keys step, finger, region, wrist_poses"):
        io.read_run(tmp_path / "user.npz")


def _write_raw(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _good_arrays():
    run = _run()
    return {k: getattr(run, k) for k in ("points", "normals", "step", "finger", "region", "wrist_poses", "object_pose")}


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: a.pop("normals"), "lacks the keys normals"),
        (lambda a: a.update(points=a["points"][:, :2]), "'points' has shape"),
        (lambda a: a.update(normals=a["normals"][:-1]), "'normals' has shape"),
        (lambda a: a.update(step=a["step"][:3]), "'step' has shape"),
        (lambda a: a.update(wrist_poses=a["wrist_poses"][:, :4]), "'wrist_poses' has shape"),
        (lambda a: a.update(object_pose=np.eye(3)), "'object_pose' has shape"),
        (lambda a: a.update(object_pose=np.diag([1.0, 2.0, 1.0, 1.0])), "not a rigid"),
        (lambda a: a.update(points=np.where(np.arange(75).reshape(25, 3) == 4, np.nan, a["points"])), "NaN or inf"),
        (lambda a: a.update(normals=np.where(np.arange(75).reshape(25, 3) == 4, np.inf, a["normals"])), "NaN or inf"),
        (lambda a: a.update(normals=2.0 * a["normals"]), "not unit"),
        (lambda a: a.update(wrist_poses=a["wrist_poses"] * 2.0), "not unit"),
        (lambda a: a.update(step=a["step"] + 0.5), "not int32 integers"),
        (lambda a: a.update(finger=a["finger"] + 300), "not int8 integers"),
        (lambda a: a.update(meta=np.array("{not json")), "not valid JSON"),
        (lambda a: a.update(mesh=np.arange(3)), "'mesh' must be a string"),
        (lambda a: a.update(contact_offset=np.float32(-0.001)), "'contact_offset' must be one finite number"),
        (lambda a: a.update(contact_offset=np.float32(np.nan)), "'contact_offset' must be one finite number"),
        (lambda a: a.update(contact_offset=np.float32(1.5)), "'contact_offset' must be one finite number"),
        (lambda a: a.update(contact_offset=np.zeros(2)), "'contact_offset' must be one finite number"),
    ],
)
def test_read_run_validation_errors(tmp_path, change, message):
    arrays = _good_arrays()
    change(arrays)
    path = _write_raw(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=message) as info:
        io.read_run(path)
    assert "\n" not in str(info.value)


def test_not_an_npz_and_missing_file(tmp_path):
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(InputError, match="not an .npz"):
        io.read_run(tmp_path / "text.npz")
    with zipfile.ZipFile(tmp_path / "zip.npz", "w") as z:
        z.writestr("points.npy", b"garbage")
    with pytest.raises(InputError, match="not a readable .npz"):
        io.read_run(tmp_path / "zip.npz")
    np.savez(tmp_path / "obj.npz", points=np.array([object()], dtype=object))
    with pytest.raises(InputError, match="not a readable .npz"):
        io.read_run(tmp_path / "obj.npz")
    with pytest.raises(InputError, match="does not exist"):
        io.read_run(tmp_path / "nope.npz")
    with pytest.raises(InputError, match="suffix"):
        io.read_cloud(tmp_path / "cloud.xyz")


def test_write_run_validates_before_writing(tmp_path):
    run = _run()
    run.normals = run.normals * 3.0
    with pytest.raises(InputError, match="not unit"):
        io.write_run(tmp_path / "run.npz", run)
    run = _run()
    run.meta = {"bad": object()}
    with pytest.raises(InputError, match="JSON"):
        io.write_run(tmp_path / "run.npz", run)
    assert list(tmp_path.iterdir()) == []


def test_empty_cloud_is_rejected_by_read_cloud(tmp_path):
    np.savez(tmp_path / "empty.npz", points=np.zeros((0, 3)), normals=np.zeros((0, 3)))
    with pytest.raises(InputError, match="no contact points"):
        io.read_cloud(tmp_path / "empty.npz")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_read_by_open3d_and_round_trip(tmp_path, binary):
    run = _run(n=40)
    path = io.write_ply(tmp_path / "cloud.ply", run.points, run.normals,
                        extras={"step": run.step.astype(np.int32), "finger": run.finger.astype(np.int8)}, binary=binary)
    pc = o3d.io.read_point_cloud(str(path))
    assert pc.has_normals()
    np.testing.assert_allclose(np.asarray(pc.points), run.points.astype(np.float32), atol=1e-7)
    np.testing.assert_allclose(np.asarray(pc.normals), run.normals.astype(np.float32), atol=1e-7)
    points, normals, extras = io.read_ply(path)
    np.testing.assert_array_equal(points, run.points.astype(np.float32))
    np.testing.assert_allclose(normals, run.normals.astype(np.float32), atol=1e-7)
    np.testing.assert_array_equal(extras["step"], run.step)
    np.testing.assert_array_equal(extras["finger"], run.finger)
    cloud = io.read_cloud(path)
    np.testing.assert_array_equal(cloud.points, points)


def test_read_ply_written_by_open3d_and_errors(tmp_path):
    run = _run(n=30)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(run.points))
    pc.normals = o3d.utility.Vector3dVector(run.normals)
    o3d.io.write_point_cloud(str(tmp_path / "o3d.ply"), pc)
    points, normals, _ = io.read_ply(tmp_path / "o3d.ply")
    np.testing.assert_allclose(points, run.points, atol=1e-12)
    np.testing.assert_allclose(normals, run.normals, atol=1e-6)
    bare = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(run.points))
    o3d.io.write_point_cloud(str(tmp_path / "bare.ply"), bare)
    with pytest.raises(InputError, match="nx ny nz"):
        io.read_ply(tmp_path / "bare.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply\n")
    with pytest.raises(InputError, match="not a PLY"):
        io.read_ply(tmp_path / "junk.ply")
    data = (tmp_path / "o3d.ply").read_bytes()
    (tmp_path / "short.ply").write_bytes(data[:-20])
    with pytest.raises(InputError, match="truncated"):
        io.read_ply(tmp_path / "short.ply")


def test_atomic_write_leaves_nothing_half_written(tmp_path):
    target = tmp_path / "out.txt"
    io.atomic_write_text(target, "old")

    def failing(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        io.atomic_write(target, failing)
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    # the temporary file is in the target's folder and has the target's suffix
    seen = []
    io.atomic_write(tmp_path / "x.npz", lambda tmp: (seen.append(tmp), tmp.write_bytes(b"1")))
    assert seen[0].parent == tmp_path and seen[0].suffix == ".npz" and (tmp_path / "x.npz").read_bytes() == b"1"
    with pytest.raises(InputError, match="does not exist"):
        io.atomic_write_text(tmp_path / "missing" / "out.txt", "x")
    # an invalid run never replaces a good file
    good = io.write_run(tmp_path / "run.npz", _run())
    before = good.read_bytes()
    bad = _run()
    bad.points = bad.points[:, :2]
    with pytest.raises(InputError):
        io.write_run(good, bad)
    assert good.read_bytes() == before
