"""Rerun recordings of runs (``warp-touch view``, ``explore --rrd``, ``evaluate --rrd``), read back
with Rerun's own tools, the hand's link meshes and poses, the per-step finger bends of the run
file and the run picture."""

import json
import os
import subprocess
import sys
from collections import defaultdict

import newton
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

rr = pytest.importorskip("rerun", reason="the viewer extra (pip install 'warp-touch[viewer]') is not installed")
from rerun.chunk import RrdReader  # noqa: E402

from warp_touch import metrics  # noqa: E402
from warp_touch.cli import main  # noqa: E402
from warp_touch.hand import HandModel  # noqa: E402
from warp_touch.holder import holder_keep_mask  # noqa: E402
from warp_touch.hand_links import LINK_NAMES, hand_for_run, link_meshes, link_poses, posed_link_vertices  # noqa: E402
from warp_touch.io import RunData, read_run, write_run  # noqa: E402
from warp_touch.objects import load_object  # noqa: E402
from warp_touch.transforms import transform_to_matrix  # noqa: E402
from warp_touch.viewer import REGION_NAMES, free_space_until, rerun_executable, viewer_env  # noqa: E402

STEPS = 12
EVERY = 4


def read_recordings(path) -> dict:
    """{recording id: {entity path: [(step or None for static, {column: value}), ...]}} of an
    .rrd, through Rerun's chunk reader."""
    reader = RrdReader(path)
    out = {}
    for entry in reader.recordings():
        rows = defaultdict(list)
        for chunk in reader.stream(store=entry).collect().stream():
            batch = chunk.to_record_batch()
            columns = {k: batch.column(k).to_pylist() for k in batch.schema.names if ":" in k or k == "step"}
            for i in range(chunk.num_rows):
                step = columns["step"][i] if "step" in columns else None
                rows[chunk.entity_path].append((step, {k: v[i] for k, v in columns.items() if ":" in k}))
        out[entry.recording_id] = rows
    return out


def rrd_verify(path) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_executable(), "rrd", "verify", str(path)], env=viewer_env(), capture_output=True, text=True)


@pytest.fixture(scope="module")
def explored(tmp_path_factory):
    """A short cylinder run written by ``explore --plot --rrd`` (the default set-up: the holder holds)."""
    folder = tmp_path_factory.mktemp("view")
    run, png, rrd = folder / "run.npz", folder / "run.png", folder / "explore.rrd"
    assert main(["explore", "--object", "cylinder", "--explorer", "random", "--steps", str(STEPS), "--seed", "2",
                 "--out", str(run), "--plot", str(png), "--rrd", str(rrd)]) == 0
    return folder, read_run(run)


@pytest.fixture(scope="module")
def hand():
    return HandModel.build("right", device="cpu")


def test_view_recording_reads_back(explored, capsys):
    folder, run = explored
    out = folder / "view.rrd"
    assert main(["view", str(folder / "run.npz"), "--out", str(out), "--estimate-every", str(EVERY)]) == 0
    assert "recorded" in capsys.readouterr().out
    verify = rrd_verify(out)
    assert verify.returncode == 0, verify.stderr
    (rows,) = read_recordings(out).values()

    expected = {"world/object", "world/estimate", "world/free_space", "world/wrist_path", "estimate/score",
                "estimate/add_s_m", "estimate/contacts"} | {f"world/hand/{name}" for name in LINK_NAMES}
    assert expected <= {path.lstrip("/") for path in rows}
    # one pose per link and step, the timeline as long as the run's rows (start + STEPS steps)
    for name in LINK_NAMES:
        posed = [(s, c) for s, c in rows[f"/world/hand/{name}"] if s is not None]
        assert sorted(s for s, _ in posed) == list(range(STEPS + 1))
    base = sorted((s, c["Transform3D:translation"][0]) for s, c in rows["/world/hand/base"] if s is not None)
    assert np.allclose([t for _, t in base], run.wrist_poses[:, :3], atol=1e-6)  # the palm is the wrist
    # every contact once, at its step, coloured by its finger
    logged = []
    for path, entries in rows.items():
        if path.startswith("/world/contacts/"):
            assert path.rsplit("/", 1)[-1] in REGION_NAMES + ("none",)
            for step, comp in entries:
                for p, c in zip(comp["Points3D:positions"], comp["Points3D:colors"]):
                    logged.append((step, *np.round(p, 6), c))
    assert len(logged) == len(run.points) > 0
    expected_contacts = [(int(s), *np.round(p.astype(np.float64), 6)) for s, p in zip(run.step, run.points)]
    assert sorted(x[:4] for x in logged) == sorted(expected_contacts)
    # estimates at steps 4, 8, 12; the logged ADD-S is that of the logged pose against the truth
    poses = {s: c for s, c in rows["/world/estimate"] if s is not None}
    add_s = {s: c["Scalars:scalars"][0] for s, c in rows["/estimate/add_s_m"]}
    counts = {s: c["Scalars:scalars"][0] for s, c in rows["/estimate/contacts"]}
    assert set(poses) == set(add_s) <= {4, 8, 12} and 12 in poses
    obj = load_object("cylinder")
    model_points = metrics.sample_model_points(obj.vertices, obj.faces)
    for s, comp in poses.items():
        pose = transform_to_matrix(np.concatenate([comp["Transform3D:translation"][0], comp["Transform3D:quaternion"][0]]))
        assert add_s[s] == pytest.approx(metrics.add_s(pose, run.object_pose, model_points), abs=1e-5)
        # the cloud estimate-pose and evaluate use: the explorer's contacts less those on the holder, plus the holder's
        keep = holder_keep_mask(run.points[run.step <= s], run.holder, run.meta)
        assert counts[s] == keep.sum() + len(run.holder["holder_points"])
    # the holding hand: its links at its recorded grasp, its own contacts
    assert len(run.holder["holder_points"]) > 0
    left = HandModel.build("left", device="cpu", thumb_rotator=run.meta["holder"]["thumb_rotator"])
    held = link_poses(left, run.holder["holder_wrist_pose"][None], run.holder["holder_finger_bends"][None])
    for name in LINK_NAMES:
        (comp,) = [c for _, c in rows[f"/world/holder/{name}"] if "Transform3D:translation" in c]
        np.testing.assert_allclose(comp["Transform3D:translation"][0], held[name][0, :3], atol=1e-6)
    (comp,) = [c for _, c in rows["/world/holder/contacts"]]
    np.testing.assert_allclose(comp["Points3D:positions"], run.holder["holder_points"], atol=1e-6)
    # the explore --rrd recording holds the same hand poses
    (explore_rows,) = read_recordings(folder / "explore.rrd").values()
    assert len([s for s, _ in explore_rows["/world/hand/index_L2"] if s is not None]) == STEPS + 1


def test_old_run_file_warns_and_records_the_wrist(explored, tmp_path, capsys):
    folder, run = explored
    with np.load(folder / "run.npz") as z:
        data = {k: z[k] for k in z.files if k != "finger_bends"}
    old = tmp_path / "old.npz"
    np.savez(old, **data)
    assert read_run(old).finger_bends is None
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"pose": run.object_pose.tolist()}))
    out = tmp_path / "old.rrd"
    assert main(["view", str(old), "--out", str(out), "--estimate", str(pose)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warp-touch: warning:") and "finger_bends" in err[0] and "wrist" in err[0]
    (rows,) = read_recordings(out).values()
    hand_paths = {p for p in rows if p.startswith("/world/hand/")}
    assert hand_paths == {"/world/hand/base"}
    assert len([s for s, _ in rows["/world/hand/base"] if s is not None]) == STEPS + 1
    (static_pose,) = [c for s, c in rows["/world/estimate"] if "Transform3D:translation" in c]
    assert np.allclose(static_pose["Transform3D:translation"][0], run.object_pose[:3, 3])


@pytest.mark.parametrize("name, fragment", [("run.txt", "must end in .rrd"), ("missing/run.rrd", "does not exist")])
def test_view_bad_out_exits_2_and_writes_nothing(explored, tmp_path, capsys, name, fragment):
    folder, _ = explored
    assert main(["view", str(folder / "run.npz"), "--out", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0]
    assert list(tmp_path.iterdir()) == []


def test_explore_bad_rrd_exits_2_before_exploring(tmp_path, capsys):
    out = tmp_path / "run.npz"
    assert main(["explore", "--object", "box", "--steps", "2", "--out", str(out), "--rrd", str(tmp_path / "run.rerun")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rrd" in err[0] and "must end in .rrd" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_view_unwritable_out_exits_2(explored, capsys):
    folder, _ = explored
    assert main(["view", str(folder / "run.npz"), "--out", "/proc/warp_touch_view.rrd"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable" in err[0]


def test_view_bad_pose_file_exits_2(explored, tmp_path, capsys):
    folder, _ = explored
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"pose": [[1, 0, 0], [0, 1, 0]]}))
    assert main(["view", str(folder / "run.npz"), "--estimate", str(pose), "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "4x4" in err[0]
    assert not (tmp_path / "x.rrd").exists()


def test_view_without_the_sdk_says_how_to_install(explored, tmp_path, capsys, monkeypatch):
    folder, _ = explored
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    assert main(["view", str(folder / "run.npz"), "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'warp-touch[viewer]'" in err[0]


def test_evaluate_rrd_holds_one_recording_per_trial(tmp_path, capsys):
    out = tmp_path / "eval.rrd"
    assert main(["evaluate", "--object", "box", "--trials", "2", "--steps", "6", "--json", "--rrd", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert rrd_verify(out).returncode == 0
    recordings = read_recordings(out)
    assert sorted(recordings) == ["grid_box_trial0", "grid_box_trial1"]
    for trial, rows in zip(result["trials"], (recordings["grid_box_trial0"], recordings["grid_box_trial1"])):
        assert sum(len(c["Points3D:positions"]) for p, e in rows.items() if p.startswith("/world/contacts/")
                   for _, c in e) == trial["contacts"]
        if trial["pose"] is not None:
            (pose,) = [c for _, c in rows["/world/estimate"] if "Transform3D:translation" in c]
            assert np.allclose(pose["Transform3D:translation"][0], np.array(trial["pose"])[:3, 3], atol=1e-6)


def test_viewer_env_turns_rerun_analytics_off(tmp_path, monkeypatch):
    """Under the environment of the rerun processes the project starts, Rerun reports analytics
    off, and running its command line records no usage event anywhere under that environment."""
    monkeypatch.setenv("WARP_TOUCH_CACHE", str(tmp_path))
    env = viewer_env()
    code = "import rerun_bindings; print(rerun_bindings.analytics_allowed())"
    allowed = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert allowed.stdout.strip() == "False"
    details = subprocess.run([rerun_executable(), "analytics", "details"], env=env, capture_output=True, text=True)
    assert details.returncode == 0
    subprocess.run([rerun_executable(), "--version"], env=env, capture_output=True, check=True)
    written = [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()]
    assert written == ["rerun/config/rerun/analytics.json"]


def test_links_hold_the_proxies_and_match_newton(hand):
    """The posed link meshes pass through every proxy point (kernels/hand.py) and the link poses
    equal Newton's eval_fk of the same URDF, at random wrist poses and bends."""
    n = 4
    rng = np.random.default_rng(5)
    wrist = np.concatenate([rng.uniform(-0.3, 0.3, (n, 3)), Rotation.random(n, random_state=6).as_quat()], axis=1)
    bends = rng.uniform(hand.finger_s_min.numpy(), hand.finger_s_max.numpy(), (n, 5))
    meshes = link_meshes(hand)
    poses = link_poses(hand, wrist, bends)
    assert set(meshes) == set(poses) == set(LINK_NAMES)
    proxies, _ = hand.proxy_points_world(wrist[:, :3], wrist[:, 3:], bends)
    for k in range(n):
        posed = posed_link_vertices(meshes, poses, k)
        whole = trimesh.util.concatenate([trimesh.Trimesh(posed[name], meshes[name].faces, process=False) for name in LINK_NAMES])
        assert np.abs(trimesh.proximity.signed_distance(whole, proxies[k])).max() < 1e-5

    newton_hand = hand.to_newton_model(n)
    state = newton_hand.model.state()
    joint_q = newton_hand.joint_q(wrist[:, :3], wrist[:, 3:], hand.finger_joints(bends))
    newton.eval_fk(newton_hand.model, joint_q, newton_hand.model.joint_qd, state)
    body_q = state.body_q.numpy().reshape(n, newton_hand.bodies_per_world, 7)
    for name in LINK_NAMES:
        ref = transform_to_matrix(body_q[:, newton_hand.body_index[name]])
        got = transform_to_matrix(poses[name])
        assert np.abs(got[:, :3, 3] - ref[:, :3, 3]).max() < 1e-5
        assert np.abs(got[:, :3, :3] - ref[:, :3, :3]).max() < 1e-4


def test_finger_bends_give_back_the_runs_free_space(explored):
    """The recorded bends are the ones explore swept the hand with: rebuilding the free space from
    the wrist poses and bends with the run's hand gives the run file's free space."""
    _, run = explored
    hand = hand_for_run(run, device="cpu")
    assert run.finger_bends.shape == (STEPS + 1, 5)
    lo, hi = hand.finger_s_min.numpy(), hand.finger_s_max.numpy()
    assert np.all(run.finger_bends[1:] >= lo - 1e-6) and np.all(run.finger_bends[1:] <= hi + 1e-6)
    assert np.array_equal(free_space_until(run, hand, STEPS), run.free_space)


def test_run_file_finger_bends_round_trip_and_shape_check(tmp_path):
    wrist = np.tile(np.array([0.0, 0, 0, 0, 0, 0, 1], np.float32), (3, 1))
    empty = dict(points=np.zeros((0, 3)), normals=np.zeros((0, 3)), step=np.zeros(0), finger=np.zeros(0),
                 region=np.zeros(0), wrist_poses=wrist)
    bends = np.arange(15, dtype=np.float32).reshape(3, 5) * 0.1
    write_run(tmp_path / "a.npz", RunData(**empty, finger_bends=bends))
    assert np.array_equal(read_run(tmp_path / "a.npz").finger_bends, bends)
    write_run(tmp_path / "b.npz", RunData(**empty))
    assert read_run(tmp_path / "b.npz").finger_bends is None
    from warp_touch.errors import InputError

    with pytest.raises(InputError, match="finger_bends"):
        write_run(tmp_path / "c.npz", RunData(**empty, finger_bends=bends[:2]))
    assert not (tmp_path / "c.npz").exists()



def test_view_spawn_opens_the_written_recording(explored, tmp_path, capsys, monkeypatch):
    """``--spawn`` starts Rerun's viewer on the recording it has just written, detached and with the
    analytics-off environment (the viewer needs a display, so the process start is recorded here)."""
    from warp_touch import viewer

    started = []

    class FakeProcess:
        pid = 4242

        def __init__(self, command, **kwargs):
            assert os.path.isfile(command[1])  # the recording exists before the viewer opens it
            started.append((command, kwargs))

    monkeypatch.setattr(viewer.subprocess, "Popen", FakeProcess)
    folder, _ = explored
    out = tmp_path / "spawned.rrd"
    assert main(["view", str(folder / "run.npz"), "--out", str(out), "--spawn"]) == 0
    ((command, kwargs),) = started
    assert command == [rerun_executable(), str(out)]
    assert kwargs["start_new_session"] and kwargs["env"]["XDG_CONFIG_HOME"] == viewer_env()["XDG_CONFIG_HOME"]
    assert f"process {FakeProcess.pid}" in capsys.readouterr().out
    monkeypatch.undo()
    assert rrd_verify(out).returncode == 0
