"""``warp-touch bench holder``: its JSON's figures against an independent recomputation (an env
built the same way, trimesh distances to the holder's posed link meshes, ADD-S against the true
pose), and bad input as one line, exit 2."""

import json

import numpy as np
import pytest
import trimesh

from warp_touch import bench_holder
from warp_touch.cli import main
from warp_touch.env import TouchEnv
from warp_touch.hand_links import link_meshes, link_poses, posed_link_vertices
from warp_touch.holder import HolderConfig
from warp_touch.metrics import add_s, sample_model_points, sample_surface, transform_points
from warp_touch.objects import load_object

OBJECTS = ["cube", "cylinder"]
POSES = 3
SEED = 4


def _bench(capsys, tmp_path, objects, poses, *extra):
    """The bench's JSON on ``objects`` (no YCB meshes: an empty --ycb-dir), the expert only."""
    argv = ["bench", "holder", "--json", "--poses", str(poses), "--objects", ",".join(objects), "--ycb-dir", str(tmp_path),
            "--holders", "expert", "--seed", str(SEED), "--device", "cpu", *extra]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def _env():
    """The expert's env built as the bench builds it: object i's poses in worlds i * POSES + p."""
    objects = [load_object(n) for n in OBJECTS]
    env = TouchEnv(objects, len(objects) * POSES, seed=SEED, device="cpu",
                   object_index=np.repeat(np.arange(len(objects)), POSES), holder=HolderConfig(max_poses=1))
    env.reset()
    return objects, env


def _trimesh_cover(env, obj, w, distances):
    """Share of the posed object surface samples within each distance of the holder's posed link
    meshes, by trimesh's closest points (unsigned distance to the link surfaces)."""
    hand = env.holder.hand
    s = env.state
    poses = link_poses(hand, s.holder_wrist.numpy()[w][None], s.holder_bend.numpy()[w][None])
    meshes = link_meshes(hand)
    posed = posed_link_vertices(meshes, poses, 0)
    links = trimesh.util.concatenate([trimesh.Trimesh(posed[n], meshes[n].faces, process=False) for n in meshes])
    points = transform_points(env.object_pose_matrix(w), sample_surface(obj.vertices, obj.faces, bench_holder.SURFACE_SAMPLES, SEED)[0])
    _, d, _ = trimesh.proximity.closest_point(links, points)
    return np.array([(d <= r).mean() for r in distances])


def test_grasp_figures_equal_an_env_built_the_same_way(capsys, tmp_path):
    out = _bench(capsys, tmp_path, OBJECTS, POSES, "--skip-explore")
    objects, env = _env()
    try:
        report = env.holder_report
        steps = report["steps"]
        stable, eps = report["stable"], report["epsilon"]
        rows = {r["object"]: r for r in out["grasp"]}
        assert [r["setup"] for r in out["grasp"]] == ["expert"] * (len(OBJECTS) + 1)
        assert set(rows) == {*OBJECTS, "ALL"}
        assert stable.any(), "no stable grasp to compare covered shares on"
        distances = list(out["cover_distances_m"].values())
        cover = np.full((env.num_worlds, len(distances)), np.nan)
        for w in np.flatnonzero(stable):
            cover[w] = _trimesh_cover(env, objects[w // POSES], int(w), distances)
        for name, sel in [(n, np.arange(env.num_worlds) // POSES == i) for i, n in enumerate(OBJECTS)] + [
                ("ALL", np.ones(env.num_worlds, bool))]:
            row, ok = rows[name], sel & stable
            assert row["attempts"] == sel.sum() and row["stable"] == ok.sum()
            assert row["stable_rate"] == pytest.approx(stable[sel].mean())
            if ok.any():
                assert row["mean_epsilon"] == pytest.approx(eps[ok].mean())
                assert row["mean_steps"] == pytest.approx(steps[ok].mean())
                assert row["steps_ratio"] is None if steps[ok].mean() == 0 else row["steps_ratio"] == pytest.approx(1.0)
                # a sample within float rounding of a threshold may fall either side: 2 per attempt
                for k, key in enumerate(out["cover_distances_m"]):
                    assert row[key] == pytest.approx(np.mean(cover[ok, k]), abs=2.0 / bench_holder.SURFACE_SAMPLES)
                assert 0.0 < row["cover_contact"] <= row["cover_5mm"] < 1.0
            else:
                assert row["mean_epsilon"] is None and row["cover_contact"] is None
        speed = out["speed"]
        assert speed["setup"] == "expert" and speed["worlds_held"] == int(stable.sum()) and speed["worlds"] == env.num_worlds
        assert len(speed["with"]) == len(speed["without"]) == bench_holder.SPEED_REPEATS
        assert speed["ratio"] == pytest.approx(np.median(speed["with"]) / np.median(speed["without"]))
        assert speed["median_pair_ratio"] == pytest.approx(np.median(np.divide(speed["with"], speed["without"])))
        assert out["explore"] is None
    finally:
        env.close()


def test_explore_part_scores_the_same_poses_three_ways(capsys, tmp_path):
    out = _bench(capsys, tmp_path, ["cube"], 1)
    explore = out["explore"]
    assert explore["setup"] == "expert" and explore["budgets"] == list(bench_holder.EXPLORE_BUDGETS)
    trials = explore["trials"]
    if explore["no_grasp"]:
        assert trials == []
        pytest.skip("the one-world holder found no grasp at this pose")
    assert [(r["setup"], r["budget"]) for r in trials] == [
        (s, b) for b in bench_holder.EXPLORE_BUDGETS for s in bench_holder.EXPLORE_SETUPS]
    # the true pose of every trial is the bench's object pose of world 0 (its explorer's reset)
    cube = load_object("cube")
    env = TouchEnv([cube], 1, seed=SEED, device="cpu")
    env.reset()
    truth = env.object_pose_matrix(0)
    env.close()
    model = sample_model_points(cube.vertices, cube.faces)
    for r in trials:
        if r["pose"] is not None:
            assert r["add_s_m"] == pytest.approx(add_s(np.array(r["pose"]), truth, model), rel=1e-9)
        assert r["holder_dropped"] == 0 or r["setup"] != "none"
    by = {(r["setup"], r["budget"]): r for r in trials}
    for b in bench_holder.EXPLORE_BUDGETS:
        assert by[("none", b)]["holder_contacts"] == by[("holder", b)]["holder_contacts"] == 0
        assert by[("holder+contacts", b)]["holder_contacts"] > 0
        assert by[("holder+contacts", b)]["contacts"] == by[("holder", b)]["contacts"]
    summary = {(r["setup"], r["budget"]): r for r in explore["summary"] if r["object"] == "ALL"}
    assert set(summary) == set(by)
    for key, r in summary.items():
        d = by[key]["add_s_m"]
        assert r["success_5mm"] == float(d is not None and d < 0.005)


@pytest.mark.parametrize("args, fragment", [
    (["--objects", "no_such_object"], "unknown objects no_such_object"),
    (["--poses", "0"], "--poses"),
    (["--bc", "missing_bc.pt"], "--bc missing_bc.pt is not a file"),
    (["--holders", "expert,bc"], "needs --bc"),
    (["--holders", "expert,oracle"], "unknown holder set-up 'oracle'"),
    (["--dagger", "missing.pt", "--holders", "expert"], "leaves out dagger"),
    (["--ycb-dir", "FILE"], "is not a folder"),
])
def test_bad_input_is_one_line_exit_2(capsys, tmp_path, args, fragment):
    file = tmp_path / "not_a_folder.txt"
    file.write_text("x")
    args = [str(file) if a == "FILE" else a for a in args]
    base = ["bench", "holder", "--objects", "cube", "--ycb-dir", str(tmp_path)]
    assert main(base + args) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert captured.out == ""
    assert len(err) == 1 and err[0].startswith("warp-touch: error:") and fragment in err[0], err


def test_table_output_names_what_it_measured(capsys, tmp_path):
    argv = ["bench", "holder", "--poses", "1", "--objects", "cube", "--ycb-dir", str(tmp_path), "--holders", "expert",
            "--skip-explore", "--seed", str(SEED), "--device", "cpu"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("setup"))
    assert header.split() == bench_holder.GRASP_COLUMNS
    assert "mean_steps in holder actions" in out
    assert "measured: cube" in out and ("ratio" in out or "nothing measured" in out)


def test_a_holder_that_cannot_be_built_is_refused_before_any_work(capsys, tmp_path, monkeypatch):
    """A set-up whose holder refuses its env (here: objects too large for the two hands; with the
    policy set-ups, a policy file that does not load) is one line, exit 2, before any progress."""
    monkeypatch.setattr(bench_holder, "holder_setups", lambda names, bc=None, dagger=None: [
        ("expert", HolderConfig(max_object_radius=0.01))])
    assert main(["bench", "holder", "--objects", "cube", "--ycb-dir", str(tmp_path), "--holders", "expert",
                 "--skip-explore", "--device", "cpu"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert captured.out == ""
    assert len(err) == 1 and "too large for the two hands" in err[0], err
