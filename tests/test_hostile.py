"""Hostile input and faults (issue 12): special and unwritable output paths, hostile PLY headers,
clouds that fit no pose, far poses, oversized objects, outputs written as a unit, bad devices and
checkpoints, the umask, bounded memory of long runs. Each bad input exits 2 with one line on
stderr and writes nothing."""

import json
import os
import stat
import subprocess
import tracemalloc

import numpy as np
import pytest
import torch
import trimesh

from warp_touch import io
from warp_touch.cli import main
from warp_touch.errors import InputError
from warp_touch.explore import FreeSpaceRecord, explore, free_space_points
from warp_touch.objects import load_object
from warp_touch.pose import estimate
from warp_touch.pose.fit import FIT_FLOOR, FIT_TOLERANCE, check_cloud_extent, fit_verdict
from warp_touch.pose.synthetic import make_cloud


def _one_line_error(capsys, fragment=None):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warp-touch: error:"), err
    if fragment is not None:
        assert fragment in err[0], err[0]
    return err[0]


def _box_mesh(tmp_path):
    box = load_object("box")
    path = tmp_path / "box.obj"
    trimesh.Trimesh(box.vertices, box.faces).export(path)
    return box, path


def _box_run(tmp_path, name="run.npz", transform=None):
    """A synthetic dense cloud on the box (true pose known) as a run file; ``transform`` maps
    its points first."""
    box, mesh = _box_mesh(tmp_path)
    cloud = make_cloud(box.vertices, box.faces, "dense", seed=0)
    run = cloud.to_run()
    if transform is not None:
        run.points = transform(run.points)
    return io.write_run(tmp_path / name, run), mesh, cloud


def _mknod(path, minor):
    """A character device like /dev/null (minor 3) or /dev/full (minor 7) at ``path``."""
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, minor))
    except PermissionError:
        pytest.skip("creating device nodes needs root")
    return path


def _immutable(path):
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here")
    return path


def _mutable(path):
    subprocess.run(["chattr", "-i", str(path)], capture_output=True)


# 1. special files are written in place, never replaced


def test_a_device_output_stays_a_device(tmp_path, capsys):
    null = _mknod(tmp_path / "null", 3)
    run, mesh, _ = _box_run(tmp_path)
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--out", str(null)]) == 0
    assert stat.S_ISCHR(null.stat().st_mode)
    io.write_run(null, io.read_run(run))  # the API as well
    assert stat.S_ISCHR(null.stat().st_mode)
    # a full device reports the full disk: exit 2, one line, the device still a device
    full = _mknod(tmp_path / "full", 7)
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--out", str(full)]) == 2
    _one_line_error(capsys, "No space left on device")
    assert stat.S_ISCHR(full.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.obj", "full", "null", "run.npz"]


def test_a_link_is_written_through(tmp_path):
    target = tmp_path / "target.txt"
    target.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    io.atomic_write_text(link, "new")
    assert link.is_symlink() and target.read_text() == "new"


# 2. hostile PLY headers


@pytest.mark.parametrize("header, fragment", [
    ("format ascii 1.0\nelement vertex 2000000000", "claims 2000000000 rows"),
    ("format binary_little_endian 1.0\nelement vertex 2000000000", "claims 2000000000 rows"),
    ("format ascii 1.0\nelement vertex -5", "malformed PLY element line"),
    ("format ascii 1.0\nelement vertex abc", "malformed PLY element line"),
    ("format ascii 1.0\nelement vertex 1\nproperty float", "malformed PLY property line"),
    ("format ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x", "twice"),
])
def test_hostile_ply_headers_are_refused_before_allocating(tmp_path, capsys, header, fragment):
    props = "" if "property" in header else "\n" + "\n".join(f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz"))
    path = tmp_path / "cloud.ply"
    path.write_bytes(f"ply\n{header}{props}\nend_header\n0 0 0 0 0 1\n".encode())
    assert path.stat().st_size < 250
    with pytest.raises(InputError, match=fragment):
        io.read_ply(path)
    _, mesh = _box_mesh(tmp_path)
    assert main(["estimate-pose", str(path), "--mesh", str(mesh), "--out", str(tmp_path / "pose.json")]) == 2
    _one_line_error(capsys, fragment)
    assert not (tmp_path / "pose.json").exists()


def test_read_run_on_a_folder_says_so(tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        io.read_run(tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        io.read_run(tmp_path / "missing.npz")


# 3. a cloud that fits nothing gets no confident pose


def test_a_millimetre_cloud_is_a_unit_error(tmp_path, capsys):
    run, mesh, cloud = _box_run(tmp_path, transform=lambda p: p * 1000.0)
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--out", str(tmp_path / "pose.json")]) == 2
    _one_line_error(capsys, "multiply its points by 0.001")
    assert not (tmp_path / "pose.json").exists()
    box = load_object("box")
    with pytest.raises(InputError, match="millimetres"):
        estimate(cloud.points * 1000.0, cloud.normals, box.vertices, box.faces)
    check_cloud_extent(cloud.points, box.vertices)  # the true cloud passes


def test_a_random_cloud_and_a_wrong_model_are_refused_unless_asked(tmp_path, capsys):
    box, mesh = _box_mesh(tmp_path)
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(200, 3))
    run = io.write_run(tmp_path / "random.npz", io.RunData(
        points=rng.uniform(-0.035, 0.035, size=(200, 3)), normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
        step=np.zeros(200), finger=np.zeros(200), region=np.zeros(200), wrist_poses=np.zeros((0, 7))))
    out = tmp_path / "pose.json"
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--out", str(out)]) == 2
    _one_line_error(capsys, "--accept-poor-fit")
    assert not out.exists()
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--out", str(out), "--accept-poor-fit", "--json"]) == 0
    captured = capsys.readouterr()
    record = json.loads(captured.out)
    assert record["fit"]["accepted"] is False and record["fit"]["inlier_fraction"] < FIT_FLOOR
    assert json.loads(out.read_text())["fit"] == record["fit"]
    assert captured.err.count("warp-touch: warning:") == 1
    # a box's contacts against a 10 micrometre sheet: no pose of the sheet explains them
    sheet = tmp_path / "sheet.obj"
    trimesh.creation.box((0.1, 0.1, 1e-5)).export(sheet)
    good, _, _ = _box_run(tmp_path, "good.npz")
    assert main(["estimate-pose", str(good), "--mesh", str(sheet)]) == 2
    _one_line_error(capsys, "fits the contacts nowhere")
    # and the right model fits (the API says so in the result)
    cloud = make_cloud(box.vertices, box.faces, "dense", seed=0)
    est = estimate(cloud.points, cloud.normals, box.vertices, box.faces, viewpoint_origin=cloud.viewpoint_origin,
                   free_space=cloud.free_space)
    assert est.fit.accepted and est.fit.reason is None


def test_fit_verdict_counts_contacts_within_the_tolerance_of_the_offset():
    """Against analytic distances: points at known heights above a cube's top face."""
    cube = load_object("cube")  # 7 cm sides, centred
    offset = 0.0015
    heights = np.array([0.0, 0.5, 1.0, 1.9, 2.1, 3.0, 5.0, 10.0]) * 1e-3 + offset
    xy = np.random.default_rng(1).uniform(-0.02, 0.02, size=(len(heights), 2))
    points = np.column_stack([xy, 0.035 + heights])
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.1, 0.2]
    verdict = fit_verdict(pose, points + pose[:3, 3], cube.vertices, cube.faces, offset)
    expected = np.mean(np.abs(heights - offset) <= FIT_TOLERANCE)
    assert verdict.inlier_fraction == pytest.approx(expected)
    assert verdict.median_residual_m == pytest.approx(np.median(np.abs(heights - offset)), abs=1e-7)  # float32 queries
    assert verdict.accepted == (expected >= FIT_FLOOR)


def test_surface_distance_matches_trimesh():
    import warp as wp

    from warp_touch.pose.fit import surface_distance

    cylinder = load_object("cylinder")
    points = np.random.default_rng(2).uniform(-0.08, 0.08, size=(300, 3))
    mesh = wp.Mesh(points=wp.array(cylinder.vertices.astype(np.float32), dtype=wp.vec3),
                   indices=wp.array(cylinder.faces.reshape(-1), dtype=wp.int32))
    _, expected, _ = trimesh.proximity.closest_point(cylinder.to_trimesh(), points)
    np.testing.assert_allclose(surface_distance(mesh, points, 1.0), expected, atol=1e-6)


def test_identical_points_are_not_called_a_line():
    box = load_object("box")
    with pytest.raises(InputError, match="same point"):
        estimate(np.zeros((20, 3)), np.tile([0.0, 0.0, 1.0], (20, 1)), box.vertices, box.faces)


# 4. far object poses are bad input, before any work


@pytest.mark.parametrize("pose", ["1e7 0 0 0 0 0 1", "1e39 0 0 0 0 0 1", "0 0 11 0 0 0 1"])
def test_a_far_object_pose_is_refused_before_the_run(tmp_path, capsys, pose):
    assert main(["explore", "--object", "box", "--object-pose", pose, "--out", str(tmp_path / "run.npz")]) == 2
    _one_line_error(capsys, "outside the 10 m workspace")
    assert list(tmp_path.iterdir()) == []
    far = np.eye(4)
    far[0, 3] = 1e7
    with pytest.raises(InputError, match="workspace"):
        explore(load_object("box"), steps=1, object_pose=far, progress=False)


# 5. oversized built-in objects; runs without a contact say so


@pytest.mark.parametrize("scale, fragment", [("100", "larger than the 2 m"), ("1e300", "larger than the 2 m"),
                                             ("1000", "larger than the 2 m"), ("0.01", "smaller than")])
def test_built_in_objects_get_the_size_checks(tmp_path, capsys, scale, fragment):
    assert main(["explore", "--object", "box", "--scale", scale, "--out", str(tmp_path / "run.npz")]) == 2
    err = _one_line_error(capsys, fragment)
    assert "millimetres" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_millimetre_mesh_still_gets_the_millimetre_advice(tmp_path, capsys):
    mesh = tmp_path / "mm.stl"
    trimesh.creation.box((60.0, 80.0, 110.0)).export(mesh)
    assert main(["explore", "--mesh", str(mesh), "--out", str(tmp_path / "run.npz")]) == 2
    _one_line_error(capsys, "--scale 0.001")


def test_a_run_without_a_contact_says_so(tmp_path, capsys, monkeypatch):
    import warp_touch.explore as explore_module

    real = explore_module.explore

    def cut(run):  # a run that touched nothing (a huge object, a far start)
        for key in ("points", "normals", "step", "finger", "region"):
            setattr(run, key, getattr(run, key)[:0])
        if "on_holder" in run.holder:  # the holder's per-contact mark, one per contact
            run.holder["on_holder"] = run.holder["on_holder"][:0]
        return run

    def without_contacts(*args, **kwargs):
        return cut(real(*args, **kwargs))

    monkeypatch.setattr(explore_module, "explore", without_contacts)
    out = tmp_path / "run.npz"
    assert main(["explore", "--object", "box", "--steps", "2", "--out", str(out)]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warp-touch:")]
    assert len(err) == 1 and err[0].startswith("warp-touch: warning:") and "without a contact" in err[0], err
    assert len(io.read_run(out).points) == 0  # still a valid run file
    # evaluate says which trials had no estimate instead of reporting AUC 0 as a result
    real_budgets = explore_module.explore_budgets

    def budgets_without_contacts(*args, **kwargs):
        return [cut(run) for run in real_budgets(*args, **kwargs)]

    monkeypatch.setattr("warp_touch.evaluate.explore_budgets", budgets_without_contacts)
    assert main(["evaluate", "--object", "box", "--trials", "1", "--steps", "2", "--json"]) == 0
    captured = capsys.readouterr()
    warned = [line for line in captured.err.splitlines() if line.startswith("warp-touch: warning:")]
    assert len(warned) == 1 and "no estimate" in warned[0] and "counts as a failure" in warned[0], captured.err
    assert json.loads(captured.out)["trials"][0]["add_s_m"] is None


# 6. explore's two outputs are one unit


def test_explore_writes_both_outputs_or_neither(tmp_path, capsys):
    ply = tmp_path / "pair.ply"
    ply.write_text("old cloud")
    _immutable(ply)
    try:
        assert main(["explore", "--object", "box", "--steps", "2", "--out", str(tmp_path / "pair.npz")]) == 2
        _one_line_error(capsys, "pair.ply")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["pair.ply"] and ply.read_text() == "old cloud"
    finally:
        _mutable(ply)


def test_atomic_write_all_writes_nothing_when_one_writer_fails(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")

    def failing(tmp):
        tmp.write_text("half")
        raise RuntimeError("writer failed")

    with pytest.raises(RuntimeError, match="writer failed"):
        io.atomic_write_all({a: lambda tmp: tmp.write_text("new a"), b: failing})
    assert a.read_text() == "old a" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    io.atomic_write_all({a: lambda tmp: tmp.write_text("new a"), b: lambda tmp: tmp.write_text("new b")})
    assert a.read_text() == "new a" and b.read_text() == "new b"


# 7. unwritable output folders are found before the work


def test_an_immutable_output_folder_is_refused_up_front(tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    _immutable(folder)
    try:
        assert main(["explore", "--object", "box", "--steps", "2", "--out", str(folder / "x.npz")]) == 2
        _one_line_error(capsys, "is not writable")
        assert list(folder.iterdir()) == []
    finally:
        _mutable(folder)


# 8. bad devices and checkpoints are bad input


@pytest.mark.parametrize("argv", [["explore", "--object", "box", "--out", "x.npz"], ["evaluate", "--object", "box"],
                                  ["demo"], ["bench", "sim"]])
@pytest.mark.parametrize("device", ["bogus", "cuda:7"])
def test_a_bad_device_exits_2(tmp_path, capsys, monkeypatch, argv, device):
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--device", device]) == 2
    _one_line_error(capsys, f"--device {device}")
    assert list(tmp_path.iterdir()) == []


def _checkpoint(path, obs_terms="BFTRM", hidden=(32, 32), saved_hidden=None):
    from tensordict import TensorDict
    from rsl_rl.models import MLPModel

    from warp_touch.rl import train_config

    cfg = {k: v for k, v in train_config(hidden_dims=hidden)["actor"].items() if k != "class_name"}
    dim = 38  # BFTRM's width, whatever terms the checkpoint claims
    actor = MLPModel(TensorDict({"policy": torch.zeros(1, dim)}, batch_size=[1]), {"actor": ["policy"]}, "actor", 12, **cfg)
    info = {"obs_terms": obs_terms, "actor": train_config(hidden_dims=saved_hidden or hidden)["actor"]}
    torch.save({"actor_state_dict": actor.state_dict(), "infos": {"warp_touch": info}}, path)
    return path


@pytest.mark.parametrize("kwargs, fragment", [({"obs_terms": "BFTRQ"}, "observation terms"),
                                              ({"saved_hidden": (64, 64)}, "does not match")])
def test_a_mismatched_checkpoint_exits_2(tmp_path, capsys, kwargs, fragment):
    ckpt = _checkpoint(tmp_path / "explorer.pt", **kwargs)
    out = tmp_path / "run.npz"
    assert main(["explore", "--object", "box", "--explorer", "policy", "--policy", str(ckpt), "--out", str(out)]) == 2
    _one_line_error(capsys, fragment)
    assert not out.exists()


# 9. outputs respect the umask


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_outputs_respect_the_umask(tmp_path, umask):
    saved = os.umask(umask)
    try:
        run, _, cloud = _box_run(tmp_path)
        ply = io.write_ply(tmp_path / "cloud.ply", cloud.points, cloud.normals)
        text = io.atomic_write_text(tmp_path / "pose.json", "{}")
    finally:
        os.umask(saved)
    for path in (run, ply, text):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path


# 10. the free-space record of a run is bounded


def test_the_free_space_record_keeps_one_point_per_voxel_as_it_goes():
    rng = np.random.default_rng(0)
    steps = [rng.uniform(-0.05, 0.05, size=(500, 3)) for _ in range(40)]
    record = FreeSpaceRecord(voxel=0.01)
    for points in steps:
        record.add(points)
    assert len(record) <= 10**3 + 3 * 10**2  # the 10 cm cube holds at most 11^3 cells of 1 cm, offset
    assert len(record) == len(np.unique(np.floor(np.concatenate(steps) / 0.01), axis=0))
    contacts = rng.uniform(-0.01, 0.01, size=(5, 3))
    np.testing.assert_array_equal(record.select(contacts, 100), free_space_points(steps, contacts, 0.01, 100))


def test_memory_of_a_long_run_is_bounded():
    """Python-side allocations at the peak of a run of 60 and of 600 steps: a run that kept each
    step's hand proxies (37 KB a step) would need 20 MB more for the longer one; the record of
    the voxels visited grows only while the hand reaches new space (flat later: the soak of
    ``scripts/soak_explore.py``, ``docs/sim.md``)."""
    box = load_object("box")
    explore(box, steps=2, progress=False)  # warm: kernels, grids, caches
    peaks = []
    for steps in (60, 600):
        tracemalloc.start()
        explore(box, steps=steps, progress=False)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] - peaks[0] < 540 * 5000, peaks  # under 5 KB a step


# 11. the benchmarks take the development meshes' folder


def test_bench_takes_the_ycb_folder_and_refuses_a_wrong_one(tmp_path, capsys):
    assert main(["bench", "sim", "--ycb-dir", str(tmp_path), "--worlds", "1", "--steps", "1"]) == 2
    _one_line_error(capsys, "--ycb-dir")
    assert main(["bench", "pose", "--ycb-dir", str(tmp_path / "missing")]) == 2
    _one_line_error(capsys, "--ycb-dir")


def test_bench_sim_says_what_it_measured(capsys, monkeypatch):
    from warp_touch import bench_sim

    monkeypatch.setattr(bench_sim, "_ycb_dev_dir", lambda: None)  # as from an installed package: no meshes found
    assert main(["bench", "sim", "--worlds", "1", "--steps", "1", "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["objects"] == ["box"] and result["ycb_dir"] is None
    assert "--ycb-dir" in captured.err


def test_bench_sim_bounds_its_worlds_before_any_work(capsys, monkeypatch):
    from warp_touch import bench_sim

    monkeypatch.setattr(bench_sim, "TouchEnv", lambda *a, **k: pytest.fail("an env was built"))
    assert main(["bench", "sim", "--worlds", f"1,{bench_sim.MAX_WORLDS + 1}"]) == 2
    _one_line_error(capsys, f"{bench_sim.MAX_WORLDS:,}")


def test_bench_sim_refuses_worlds_whose_state_does_not_fit(capsys, monkeypatch):
    from warp_touch import bench_sim
    from warp_touch.env import TouchEnv

    one, four = (TouchEnv([load_object("box")], n, seed=0) for n in (1, 4))
    per_world = bench_sim._state_bytes(one)
    assert bench_sim._state_bytes(four) == 4 * per_world  # the state grows by whole worlds: the estimate is exact for it
    one.close(), four.close()
    monkeypatch.setattr(bench_sim, "available_memory", lambda device: int(3.5 * per_world))
    assert bench_sim.check_memory(3) == 3 * per_world
    monkeypatch.setattr(bench_sim, "bench_one", lambda *a, **k: pytest.fail("a configuration ran"))
    assert main(["bench", "sim", "--worlds", "1,4", "--steps", "1"]) == 2
    _one_line_error(capsys, "--worlds 4 needs")


def test_available_memory_reads_meminfo_or_sysconf(monkeypatch):
    from warp_touch import bench_sim

    free_pages = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert 0.9 * free_pages <= bench_sim.available_memory("cpu") <= total  # MemAvailable counts free and reclaimable pages

    def no_proc(*args, **kwargs):
        raise OSError("no /proc")

    monkeypatch.setattr(bench_sim, "open", no_proc, raising=False)
    assert bench_sim.available_memory("cpu") == pytest.approx(free_pages, rel=0.1)


# 12. smaller: one line for a warning and an error, the flag's name, repeated objects


def test_a_warning_then_an_error_is_one_line(tmp_path, capsys):
    mesh = tmp_path / "open.obj"
    cylinder = trimesh.creation.cylinder(0.04, 0.1)
    trimesh.Trimesh(cylinder.vertices, cylinder.faces[:-10], process=False).export(mesh)  # warns: not watertight
    assert main(["explore", "--mesh", str(mesh), "--object-pose", "1e7 0 0 0 0 0 1", "--out", str(tmp_path / "r.npz")]) == 2
    _one_line_error(capsys, "workspace")


def test_the_contact_offset_error_names_the_flag(tmp_path, capsys):
    run, mesh, _ = _box_run(tmp_path)
    assert main(["estimate-pose", str(run), "--mesh", str(mesh), "--contact-offset", "0.5"]) == 2
    _one_line_error(capsys, "--contact-offset must be")


def test_a_repeated_object_is_refused(capsys):
    assert main(["evaluate", "--object", "box", "--object", "cube", "--object", "box", "--trials", "1"]) == 2
    _one_line_error(capsys, "given twice")


# 12. API misuse raises the project's InputError (a ValueError, so callers catching ValueError keep working)


def test_api_misuse_raises_input_error():
    from warp_touch.env import TouchEnv
    from warp_touch.metrics import add_s, transform_points
    from warp_touch.observations import observe
    from warp_touch.rewards import RewardConfig
    from warp_touch.sdf import ObjectSDF
    from warp_touch.shapes import random_shape
    from warp_touch.transforms import parse_pose

    assert issubclass(InputError, ValueError)
    box = load_object("box")
    for worlds in (0, 2.5, "2", True):
        with pytest.raises(InputError, match="num_worlds"):
            TouchEnv([box], worlds)
    env = TouchEnv([box], 2, seed=0)
    try:
        env.reset()
        assert env.contacts(np.int64(1))["points"].shape[1:] == (3,)  # the last world, as a NumPy integer, is valid
        for world in (2, -1, 1.0, None):
            with pytest.raises(InputError, match=r"\[0, 2\)"):
                env.contacts(world)
        with pytest.raises(InputError, match="observation terms"):
            observe(env, "BQ")
    finally:
        env.close()
    with pytest.raises(InputError, match="7 numbers"):
        parse_pose("1 2 3")
    with pytest.raises(InputError, match="reward terms"):
        RewardConfig(terms="MB")
    with pytest.raises(InputError, match="at least one mesh"):
        ObjectSDF.build([])
    points = np.zeros((5, 3))
    for pose, pts in ((np.eye(3), points), (np.eye(4), points[:, :2]), (np.eye(4)[:3], points)):
        with pytest.raises(InputError, match="4x4 pose"):
            transform_points(pose, pts)
    with pytest.raises(InputError, match="4x4 pose"):
        add_s(np.eye(4), np.eye(3), points)
    with pytest.raises(InputError, match="default_rng"):
        random_shape(3)


# 10. a large cloud is downsampled, with a warning


def test_downsample_cloud_keeps_input_contacts_with_their_normals():
    from warp_touch.pose.fit import downsample_cloud

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.05, 0.05, (3000, 3))
    normals = rng.normal(size=(3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    with pytest.warns(UserWarning, match=r"3,000 contacts were voxel-downsampled .* to (\d+) \(at most 500\)") as record:
        kept, kept_normals = downsample_cloud(points, normals, max_points=500, seed=1)
    assert 0 < len(kept) <= 500 and f"to {len(kept):,} " in str(record[0].message)
    rows = {tuple(p): i for i, p in enumerate(points)}
    index = np.array([rows[tuple(p)] for p in kept])  # every kept point is an input contact ...
    assert np.array_equal(kept_normals, normals[index]) and np.all(np.diff(index) > 0)  # ... with its normal, in order
    with pytest.warns(UserWarning):
        again = downsample_cloud(points, normals, max_points=500, seed=1)[0]
    assert np.array_equal(again, kept)  # seeded: the same cloud
    same = downsample_cloud(points, normals, max_points=3000)
    assert same[0] is points and same[1] is normals


def test_a_200k_point_cloud_is_downsampled_and_still_fits():
    from scipy.spatial.transform import Rotation

    from warp_touch.metrics import add_s, sample_model_points, sample_surface, transform_points
    from warp_touch.pose.fit import MAX_CLOUD_POINTS
    from warp_touch.shapes import random_shape

    shape = random_shape(np.random.default_rng(2), "deformed")  # no symmetry: ADD-S has no sampling floor
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    pose[:3, 3] = [0.1, -0.05, 0.3]
    points, normals = sample_surface(transform_points(pose, shape.vertices), shape.faces, 200_000, seed=3)
    with pytest.warns(UserWarning, match=f"200,000 contacts were voxel-downsampled .* \\(at most {MAX_CLOUD_POINTS:,}\\)"):
        result = estimate(points, normals, shape.vertices, shape.faces, seed=0)
    assert result.fit.accepted
    assert add_s(result.pose, pose, sample_model_points(shape.vertices, shape.faces)) < 0.002
