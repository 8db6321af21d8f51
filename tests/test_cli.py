"""The simulator's command line: explore writes a valid run, bad input exits 2 with one line and
writes nothing, and the demo runs on its embedded defaults."""

import json

import numpy as np
import pytest
import trimesh

from warp_touch.cli import main
from warp_touch.env import TouchConfig
from warp_touch.explore import FREE_SPACE_MAX, free_space_points
from warp_touch.io import read_run
from warp_touch.objects import load_object


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warp-touch: error:"), err
    return err[0]


def test_explore_writes_a_run_that_lies_on_the_object(tmp_path, capsys):
    out = tmp_path / "run.npz"
    pose = "0.4 -0.3 0.2 0.0 0.0 0.3826834 0.9238795"  # far from the origin: the workspace follows
    code = main(["explore", "--object", "cylinder", "--explorer", "random", "--steps", "8", "--seed", "3",
                 "--object-pose", pose, "--out", str(out), "--plot", str(tmp_path / "run.png")])
    assert code == 0
    run = read_run(out)
    assert (tmp_path / "run.ply").exists() and (tmp_path / "run.png").exists()
    assert len(run.points) > 0 and run.wrist_poses.shape[1] == 7
    np.testing.assert_allclose(run.object_pose[:3, 3], [0.4, -0.3, 0.2], atol=1e-6)
    obj = load_object("cylinder")
    local = (run.points - run.object_pose[:3, 3]) @ run.object_pose[:3, :3]
    dist = np.abs(trimesh.proximity.signed_distance(trimesh.Trimesh(obj.vertices, obj.faces), local))
    assert dist.max() < 0.002
    # the FSRs fire contact_tol in front of the surface: the run says how far, for the estimator
    assert run.contact_offset == pytest.approx(TouchConfig().contact_offset, abs=1e-9)
    assert abs(np.median(dist) - run.contact_offset) < 1e-4
    assert np.all((run.finger >= 0) & (run.finger < 5)) and np.all((run.region >= 0) & (run.region < 4))
    # where the hand was is free space: outside the cylinder by the move margin (1 mm)
    free = (run.free_space - run.object_pose[:3, 3]) @ run.object_pose[:3, :3]
    assert 100 < len(free) <= FREE_SPACE_MAX
    assert trimesh.proximity.signed_distance(trimesh.Trimesh(obj.vertices, obj.faces), free).max() < -0.0009


def test_free_space_points_keep_one_per_voxel_nearest_the_contacts():
    rng = np.random.default_rng(0)
    steps = [rng.uniform(-0.1, 0.1, size=(300, 3)) for _ in range(4)]
    contacts = rng.uniform(-0.02, 0.02, size=(10, 3))
    voxel, limit = 0.01, 200
    free = free_space_points(steps, contacts, voxel, limit)
    everything = np.concatenate(steps)
    keys = np.floor(everything / voxel).astype(int)
    first = {}
    for i, k in enumerate(map(tuple, keys)):
        first.setdefault(k, i)
    kept = np.array(sorted(first.values()))
    nearest = np.linalg.norm(everything[kept][:, None] - contacts[None], axis=2).min(axis=1)
    expected = everything[kept[np.sort(np.argsort(nearest, kind="stable")[:limit])]]
    np.testing.assert_allclose(free, expected.astype(np.float32))


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--mesh", "no/such/mesh.obj"], "not found"),
        (["--object", "cylinder", "--object-pose", "nan 0 0 0 0 0 1"], "NaN"),
        (["--object", "cylinder", "--object-pose", "0 0 0 1"], "7 numbers"),
        (["--object", "cylinder", "--steps", "0"], "--steps"),
        (["--object", "no_such_object"], "unknown object"),
    ],
)
def test_explore_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, fragment):
    out = tmp_path / "run.npz"
    assert main(["explore", *args, "--out", str(out)]) == 2
    assert fragment in _one_line_error(capsys)
    assert list(tmp_path.iterdir()) == []


def test_explore_refuses_a_millimetre_mesh(tmp_path, capsys):
    mesh = tmp_path / "big.stl"
    trimesh.creation.box((80.0, 120.0, 160.0)).export(mesh)
    out = tmp_path / "run.npz"
    assert main(["explore", "--mesh", str(mesh), "--out", str(out)]) == 2
    assert "--scale 0.001" in _one_line_error(capsys)
    assert not out.exists()


def test_explore_out_must_be_npz(tmp_path, capsys):
    assert main(["explore", "--object", "cylinder", "--out", str(tmp_path / "run.txt")]) == 2
    assert ".npz" in _one_line_error(capsys)


def test_explore_never_overwrites_its_mesh_and_checks_outputs_first(tmp_path, capsys):
    """The contact cloud goes beside the run as RUN.ply: a mesh of that name is refused, not
    overwritten; a --plot into a missing folder is refused before the run is written."""
    mesh = tmp_path / "run.ply"
    trimesh.creation.box((0.06, 0.05, 0.04)).export(mesh)
    before = mesh.read_bytes()
    assert main(["explore", "--mesh", str(mesh), "--steps", "2", "--out", str(tmp_path / "run.npz")]) == 2
    assert "would overwrite the input" in _one_line_error(capsys)
    assert mesh.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["run.ply"]
    assert main(["explore", "--mesh", str(mesh), "--steps", "2", "--out", str(tmp_path / "a.npz"),
                 "--plot", str(tmp_path / "missing" / "a.png")]) == 2
    assert "does not exist" in _one_line_error(capsys)
    assert main(["explore", "--mesh", str(mesh), "--steps", "2", "--out", str(tmp_path / "a.npz"),
                 "--plot", str(tmp_path / "a.xyz")]) == 2
    assert "not a picture format" in _one_line_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.ply"]


def test_warnings_are_one_line_in_a_fresh_process(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    mesh = tmp_path / "open.obj"
    cylinder = trimesh.creation.cylinder(0.04, 0.1)
    trimesh.Trimesh(cylinder.vertices, cylinder.faces[:-10], process=False).export(mesh)  # an open cap
    script = Path(sys.executable).with_name("warp-touch")
    proc = subprocess.run([str(script), "explore", "--mesh", str(mesh), "--steps", "1", "--out", str(tmp_path / "run.npz")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    warned = [line for line in proc.stderr.splitlines() if "warning" in line.lower()]
    assert len(warned) == 1 and warned[0].startswith("warp-touch: warning: mesh") and "watertight" in warned[0], proc.stderr
    assert "load_mesh(" not in proc.stderr


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["evaluate", "--object", "box", "--trials", "0"], "--trials: 0 is less than 1"),
        (["estimate-pose", "run.npz", "--mesh", "m.obj", "--seed", "-3"], "--seed: -3 is less than 0"),
        (["explore", "--object", "box", "--steps", "abc", "--out", "r.npz"], "invalid int value"),
        (["explore", "--object", "box", "--nonsense", "--out", "r.npz"], "unrecognized arguments"),
        (["no-such-command"], "invalid choice"),
    ],
)
def test_usage_errors_are_one_line(capsys, argv, fragment):
    assert main(argv) == 2
    assert fragment in _one_line_error(capsys)


def test_bench_sim_bad_worlds(capsys):
    assert main(["bench", "sim", "--worlds", "0"]) == 2
    assert "--worlds" in _one_line_error(capsys)
    assert main(["bench", "sim", "--worlds", "a,b"]) == 2
    assert "--worlds" in _one_line_error(capsys)


def test_demo_runs_on_embedded_defaults(tmp_path, capsys):
    png = tmp_path / "demo.png"
    assert main(["demo", "--out", str(png)]) == 0
    out = capsys.readouterr().out
    result = json.loads(out[: out.rindex("}") + 1])
    assert result["contacts"] > 0 and 0.0 < result["iou"] <= 1.0
    assert result["auc_add_s"] is not None and 0.0 <= result["auc_add_s"] <= 1.0
    assert png.exists()


def test_bad_input_in_a_fresh_process_prints_one_line(tmp_path):
    """Through the installed console script, stderr holds our line only (Warp's native start-up
    warning on machines without a CUDA driver is muted) and nothing is written."""
    import subprocess
    import sys
    from pathlib import Path

    box = load_object("box")
    mesh = tmp_path / "box.obj"
    trimesh.Trimesh(box.vertices, box.faces).export(mesh)
    points = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    points[4, 1] = np.nan
    normals = np.tile(np.float32([0.0, 0.0, 1.0]), (20, 1))
    run = tmp_path / "run.npz"
    np.savez(run, points=points, normals=normals)
    out = tmp_path / "pose.json"
    script = Path(sys.executable).with_name("warp-touch")
    proc = subprocess.run([str(script), "estimate-pose", str(run), "--mesh", str(mesh), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warp-touch: error:") and "NaN" in lines[0], proc.stderr
    assert proc.stdout == "" and not out.exists()
