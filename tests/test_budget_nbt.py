"""Touch-budget evaluation (``evaluate --steps 5,10,...``) and the next-best-touch explorer."""

import json

import numpy as np
import pytest

from warp_touch import cli
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.evaluate import evaluate_run, summarise, touch_budgets
from warp_touch.explore import explore, explore_budgets, hand_points, holder_config, parse_budgets
from warp_touch.explorers import LEFT, RIGHT, UP, DOWN, FORWARD, make_explorer
from warp_touch.nbt import NextBestTouchExplorer, outcome_entropy
from warp_touch.objects import load_object, make_primitive
from warp_touch.transforms import transform_to_matrix

RUN_FIELDS = ("points", "normals", "step", "finger", "region", "wrist_poses", "free_space", "viewpoint_origin", "object_pose")


def test_each_budget_is_the_run_cut_at_that_step():
    obj = load_object("box")
    budgets = [3, 9]
    runs = explore_budgets(obj, "grid", budgets, seed=2, progress=False)
    full = runs[-1]
    for budget, run in zip(budgets, runs):
        alone = explore(obj, "grid", budget, seed=2, progress=False)
        for name in RUN_FIELDS:
            np.testing.assert_array_equal(getattr(run, name), getattr(alone, name), err_msg=name)
        assert run.meta == alone.meta
        # the contacts of the budget are the full run's contacts up to that step (step 0: the approach)
        keep = full.step <= budget
        np.testing.assert_array_equal(run.points, full.points[keep])
        np.testing.assert_array_equal(run.step, full.step[keep])
        np.testing.assert_array_equal(run.wrist_poses, full.wrist_poses[: budget + 1])
    assert len(runs[0].points) < len(full.points)


def test_evaluate_scores_every_budget_as_a_run_cut_there(capsys):
    budgets = [4, 12]
    assert cli.main(["evaluate", "--object", "box", "--explorer", "grid", "--trials", "1", "--seed", "3",
                     "--steps", ",".join(map(str, budgets)), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["trials"]
    assert [r["budget"] for r in rows] == budgets
    obj = load_object("box")
    holder = holder_config(cli.HOLDER_DEFAULT)  # the command's default set-up: the shipped holder policy holds
    assert rows[0]["holder_contacts"] > 0
    for row, budget in zip(rows, budgets):
        alone = evaluate_run(explore(obj, "grid", budget, seed=3, progress=False, holder=holder), obj, seed=3)
        for key, value in alone.items():
            if key != "pose_s":  # wall time
                assert row[key] == value, key
        assert row["explorer"] == "grid" and row["trial"] == 0
    assert {(r["budget"], r["object"]) for r in out["summary"]} == {(b, o) for b in budgets for o in ("box", "ALL")}


def _row(explorer, budget, add_s, obj="a"):
    return {"explorer": explorer, "budget": budget, "object": obj, "add_s_m": add_s, "add_m": add_s,
            "iou": 0.1, "voxel_iou": 0.05, "contacts": 10}


def test_summary_counts_failures_as_misses():
    # per budget: ADD-S of four trials, None a trial without an estimate
    trials = {5: [0.002, None, 0.008, 0.2], 10: [0.001, 0.004, 0.0049, 0.03]}
    rows = [_row("grid", b, d, obj=f"o{i % 2}") for b, ds in trials.items() for i, d in enumerate(ds)]
    summary = summarise(rows)
    for b, ds in trials.items():
        all_row = next(r for r in summary if r["budget"] == b and r["object"] == "ALL")
        d = np.array([np.inf if x is None else x for x in ds])
        assert all_row["trials"] == 4 and all_row["failures"] == int(np.isinf(d).sum())
        assert all_row["success_5mm"] == pytest.approx(np.mean(d < 0.005))
        assert all_row["success_1cm"] == pytest.approx(np.mean(d < 0.01))
        # AUC over thresholds 0..10 cm: the mean of each trial's 1 - min(d, 0.1) / 0.1, a failure 0
        assert all_row["auc_add_s"] == pytest.approx(np.mean(1.0 - np.minimum(d, 0.1) / 0.1))
        assert all_row["add_s_m"] == pytest.approx(np.mean(d[np.isfinite(d)]))
    assert touch_budgets(summary) == {"grid": None}
    assert touch_budgets(summary, success=0.75) == {"grid": 10}
    assert touch_budgets(summary, success=0.25) == {"grid": 5}


@pytest.mark.parametrize("text, message", [
    ("", "give one or more step counts"),
    ("10,5", "strictly increasing"),
    ("5,5", "strictly increasing"),
    ("0,5", "at least 1 step"),
    ("-5", "at least 1 step"),
    ("5,x", "must be an integer"),
    ("5,,10", "give one or more step counts"),
])
def test_bad_budget_lists_are_refused(text, message):
    with pytest.raises(InputError, match=message):
        parse_budgets(text)
    assert parse_budgets("5, 10,25") == [5, 10, 25]


@pytest.mark.parametrize("args, message", [
    (["--steps", "10,5"], "--steps 10,5: budgets must be strictly increasing"),
    (["--steps", "0"], "--steps 0: every budget must be at least 1 step"),
    (["--steps", ""], "--steps '': give one or more"),
    (["--explorer", "grid,nope"], "unknown explorer 'nope'"),
    (["--explorer", "grid,grid"], "names an explorer twice"),
    (["--explorer", "policy"], "no explorer policy is shipped"),  # with none installed (below)
    (["--plot", "x.nopicture"], "is not a picture format"),
])
def test_evaluate_bad_input_is_one_line_exit_2(capsys, monkeypatch, tmp_path, args, message):
    monkeypatch.setattr("warp_touch.explorers.SHIPPED_POLICY", tmp_path / "not_shipped.pt")
    assert cli.main(["evaluate", "--object", "box", *args]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], captured.err
    assert captured.out == ""


def test_outcome_entropy_against_the_definition():
    rng = np.random.default_rng(0)
    outcomes = rng.random((6, 5, 20)) < 0.1
    outcomes[0] = outcomes[0, :1]  # every hypothesis predicts the same outcome
    outcomes[1, 3] = outcomes[1, 1]  # two hypotheses agree
    weights = rng.random(5)
    weights /= weights.sum()
    gain = outcome_entropy(outcomes, weights)
    for a in range(6):
        p = {}
        for k in range(5):
            p[outcomes[a, k].tobytes()] = p.get(outcomes[a, k].tobytes(), 0.0) + weights[k]
        assert gain[a] == pytest.approx(-sum(v * np.log(v) for v in p.values()))
    assert gain[0] == 0.0


def _box_pose(rotation, centre):
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, centre
    return pose


@pytest.fixture(scope="module")
def resting_hand():
    """A hand resting on the front face of a large plate, its axes lined up with the plate's:
    the env (one world, at least 8 contacts), the plate's pose and the hand's right axis (world)."""
    plate = make_primitive("cuboid", (0.06, 0.3, 0.4), name="plate")
    starter = TouchEnv([plate], 1, config=TouchConfig(start_cone_deg=0.0), seed=4)
    starter.reset()  # only for a start pose of the wrist
    wrist = starter.state.wrist.numpy()[0].astype(np.float64)
    starter.close()
    env = TouchEnv([plate], 1, seed=4)
    rot = transform_to_matrix(wrist)[:3, :3]
    hand = env.model.hand
    right, up, forward = rot @ hand.axis_right, rot @ hand.axis_up, rot @ hand.axis_forward
    palm = rot @ hand.palm_center + wrist[:3]
    # the plate's x along the hand's forward, y right, z up; its front face 2 cm beyond the open hand
    gap = env.model.hand_data.front_extent + 0.02
    pose = _box_pose(np.stack([forward, right, up], axis=1), palm + (gap + 0.03) * forward)
    env.set_object_poses(pose[None])
    env.touch_at(wrist[None])
    for _ in range(10):  # move forward until the hand rests on the face
        if len(env.contacts(0)["points"]) >= 8:
            break
        env.step(np.array([FORWARD]), auto_reset=False)
    assert len(env.contacts(0)["points"]) >= 8
    yield env, pose, right
    env.close()


@pytest.mark.parametrize("side, across", [(LEFT, (UP, DOWN)), (DOWN, (RIGHT, LEFT))])
def test_nbt_moves_towards_the_side_where_the_hypotheses_differ(resting_hand, side, across):
    # (on the right the thumb, which bends sideways, wraps round an edge there: it is told apart
    # by other moves, so the constructed cases are the little finger's side and the bottom)
    env, pose, right = resting_hand
    direction = -right if side == LEFT else -pose[:3, 2]
    half = 0.15 if side == LEFT else 0.2  # the plate's half extent that way
    contacts = env.contacts(0)["points"]
    reach = (contacts @ direction).max()  # the farthest contact towards that side
    # hypothesis A: the plate's edge on that side 2 mm beyond the farthest contact; hypothesis B:
    # the plate 3 cm farther that way. Same front face, the other edges out of reach.
    centre_a = pose[:3, 3] + (reach + 0.002 - (pose[:3, 3] @ direction) - half) * direction
    hyps = np.stack([_box_pose(pose[:3, :3], centre_a), _box_pose(pose[:3, :3], centre_a + 0.03 * direction)])
    agent = NextBestTouchExplorer(env, seed=0, hypotheses=2)
    agent._weighted_hypotheses = lambda w: (hyps, np.array([0.5, 0.5]))
    action = agent.act()
    gain = agent.last_gain[0]
    assert agent.planned[0]
    assert action[0] == side
    assert gain[side] == pytest.approx(np.log(2.0))  # the two plates predict different touches
    assert gain[side ^ 1] == 0.0  # away from the edge they predict the same
    assert gain[across[0]] == 0.0 and gain[across[1]] == 0.0


def test_nbt_falls_back_to_the_grid_before_an_estimate():
    # a small sphere: the approach makes fewer contacts than an estimate needs
    env = TouchEnv([make_primitive("sphere", 0.01)], 1, seed=1)
    env.reset()
    grid = make_explorer("grid", env, seed=0)
    agent = make_explorer("nbt", env, seed=0)
    assert isinstance(agent, NextBestTouchExplorer)
    assert len(env.contacts(0)["points"]) < 8
    for _ in range(2):
        a, g = agent.act(), grid.act()
        assert not agent.planned[0] and a[0] == g[0] and not agent.last_gain.any()
        env.step(a, auto_reset=False)
    env.close()


def test_hand_points_are_the_open_and_stopped_proxies_of_every_world():
    env = TouchEnv([load_object("box")], 3, seed=0)
    env.reset()
    points = hand_points(env)
    hand = env.model.hand
    wrist = env.state.wrist.numpy()
    for w in range(3):
        bends = np.stack([hand.finger_s_min.numpy(), env.state.finger_bend.numpy()[w]])
        expected, _ = hand.proxy_points_world(np.tile(wrist[w, :3], (2, 1)), np.tile(wrist[w, 3:], (2, 1)), bends)
        np.testing.assert_allclose(points[w], expected.reshape(-1, 3), atol=1e-6)
    env.close()


def _evaluate_output(path, explorer, success, auc, budget_90):
    """A minimal ``evaluate --json`` output: the "ALL" row per budget (and one object row, ignored)."""
    rows = [{"explorer": explorer, "budget": b, "object": o, "success_5mm": s, "auc_add_s": a}
            for b, s, a in zip((5, 10), success, auc) for o in ("ALL", "box")]
    path.write_text(json.dumps({"trials": [], "summary": rows, "touch_budget_90": {explorer: budget_90}}))
    return str(path)


def test_budget_seeds_gives_each_arm_the_mean_and_spread_over_its_seeds(tmp_path, capsys):
    """scripts/budget_seeds.py: "+" pools one seed's evaluation seeds, "," separates training
    seeds; the table's cells are NumPy's mean and sample standard deviation over the seeds; a
    file that is no evaluate output, or holds two explorers, is one line and exit code 2."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("budget_seeds", Path(__file__).resolve().parents[1] / "scripts" / "budget_seeds.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    a = _evaluate_output(tmp_path / "a.json", "policy", (0.5, 0.7), (0.80, 0.90), None)
    a2 = _evaluate_output(tmp_path / "a2.json", "policy", (0.3, 0.9), (0.60, 0.94), 10)
    b = _evaluate_output(tmp_path / "b.json", "policy", (0.6, 1.0), (0.85, 0.99), 10)
    png = tmp_path / "seeds.png"
    assert script.main([f"pol={a}+{a2},{b}", f"grid={b}", "--plot", str(png)]) == 0
    out = capsys.readouterr().out.splitlines()
    seeds_5 = np.array([(0.5 + 0.3) / 2, 0.6])
    auc_5 = np.array([(0.80 + 0.60) / 2, 0.85])
    auc_10 = np.array([(0.90 + 0.94) / 2, 0.99])
    assert out[2] == f"| 5 | {seeds_5.mean():.2f} ± {seeds_5.std(ddof=1):.2f} / {auc_5.mean():.3f} ± {auc_5.std(ddof=1):.3f} | 0.60 / 0.850 |"
    assert f"/ {auc_10.mean():.3f} ± {auc_10.std(ddof=1):.3f} | 1.00 / 0.990 |" in out[3]
    assert out[4] == "pol: touch budget to 90 % per file: not reached, 10, 10" and png.stat().st_size > 0
    (tmp_path / "junk.json").write_text("{}")
    two = json.loads((tmp_path / "b.json").read_text())
    two["touch_budget_90"]["grid"] = 25
    (tmp_path / "two.json").write_text(json.dumps(two))
    for bad, fragment in (("junk.json", "not the --json output"), ("two.json", "holds 2 explorers"), ("none.json", "not the --json output")):
        assert script.main([f"x={tmp_path / bad}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0]
    assert script.main([f"x{a}"]) == 2 and "write NAME=" in capsys.readouterr().err


def _script(name: str):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_information_criterion_is_the_contacts_sensitivity_to_a_rigid_motion():
    """scripts/oracle_explorer_bound.py's ``information_logdet`` against finite differences: each
    contact's J is the change of its signed distance to its own tangent plane when the object
    (and the plane with it) moves by a small translation or rotation about the centre, the
    rotation in radians times the radius; and a closed form: contacts at the six face centres of
    a cube constrain the translation twice per axis and no rotation."""
    bound = _script("oracle_explorer_bound")
    rng = np.random.default_rng(3)
    points, center, radius, prior = rng.normal(size=(9, 3)) * 0.05, np.array([0.01, -0.02, 0.03]), 0.07, 0.01
    normals = rng.normal(size=(9, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    h, J = 1e-6, np.zeros((9, 6))
    for j in range(6):
        step = np.zeros(6)
        step[j] = h
        if j < 3:
            moved_p, moved_n = points + step[:3], normals
        else:
            axis = np.eye(3)[j - 3]
            angle = h / radius
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
            moved_p, moved_n = (points - center) @ R.T + center, normals @ R.T
        # the contact stays where it was sensed; the surface moved: its signed distance to the moved plane
        J[:, j] = -np.einsum("ij,ij->i", points - moved_p, moved_n) / h
    expected = np.linalg.slogdet(J.T @ J + prior * np.eye(6))[1]
    assert bound.information_logdet(points, normals, center, radius, prior) == pytest.approx(expected, rel=1e-5)
    faces = np.concatenate([np.eye(3), -np.eye(3)])
    assert bound.information_logdet(center + 0.02 * faces, faces, center, radius, prior) == pytest.approx(
        3 * np.log(2 + prior) + 3 * np.log(prior))


def test_the_bound_script_runs_the_trials_evaluate_runs_and_its_oracle_predicts_them():
    """The script's own loop gives ``explore_budgets``' runs for the grid search (same contacts,
    wrist poses and free space), and the oracle's predicted ADD-S of the action it took (its
    planning world at the true pose) is what ``evaluate`` then scores for the run, to float
    detail of the sweep (within 1 mm)."""
    bound = _script("oracle_explorer_bound")
    obj = load_object("box")
    runs, predicted = bound.run_trial(obj, "grid", [2, 5], seed=4)
    for run, ref in zip(runs, explore_budgets(obj, "grid", [2, 5], seed=4, progress=False)):
        for name in ("points", "normals", "wrist_poses", "free_space", "viewpoint_origin", "object_pose"):
            np.testing.assert_array_equal(getattr(run, name), getattr(ref, name), err_msg=name)
    assert np.isnan(predicted).all()
    runs, predicted = bound.run_trial(obj, "oracle", [3, 4], seed=4)
    scored = [r["add_s_m"] for r in bound.evaluate_runs(runs, obj, seed=4)]
    assert np.isfinite(predicted).all() and all(s is not None for s in scored)
    np.testing.assert_allclose(scored, predicted, atol=1e-3)
