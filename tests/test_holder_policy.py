"""The holder's imitation-trained policy: the shipped file loads and grasps on a fresh install,
bad policy files and flags are one-line errors with exit code 2, seeded runs are identical, and
the training script writes its checkpoints, curve and demonstrations."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from warp_touch import holder_policy
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.holder import HolderConfig
from warp_touch.holder_policy import OBS_SIZE, HolderPolicy, load_holder_policy, save_holder_policy, soft_targets
from warp_touch.objects import random_primitive

REPO = Path(__file__).resolve().parents[1]


def _primitives(seed, n):
    rng = np.random.default_rng(seed)
    return [random_primitive(rng) for _ in range(n)]


def test_the_shipped_policy_is_installed_small_and_loads():
    assert holder_policy.SHIPPED_POLICY.is_file()
    assert holder_policy.SHIPPED_POLICY.stat().st_size < 300_000
    policy = load_holder_policy()
    assert isinstance(policy, HolderPolicy) and not policy.training
    actions = policy.act(np.zeros((3, OBS_SIZE), np.float32))
    assert actions.shape == (3,) and ((0 <= actions) & (actions < 12)).all()


def test_the_shipped_policy_grasps_primitives_it_was_not_trained_on():
    """Six worlds of random primitives from a seed the training did not use: the shipped policy
    reaches a stable grasp in most of them. docs/holder.md measures 0.7 of the attempts on one
    object pose on held-out primitives; with the default 8 poses all six held when this test
    was written, so the bar of 4 leaves room for unlucky poses."""
    env = TouchEnv(_primitives(1234, 6), 6, TouchConfig(), seed=5, device="cpu", holder=HolderConfig(mode="policy"))
    env.reset()
    report = env.holder_report
    assert report["stable"].sum() >= 4, report
    assert (report["epsilon"][report["stable"]] > 0).all()
    assert report["steps"].sum() > 0  # it acts (not the naive baseline's zero actions)
    env.close()


def test_seeded_policy_grasps_are_identical():
    runs = []
    for seed in (3, 3):
        env = TouchEnv(_primitives(7, 2), 2, TouchConfig(), seed=seed, device="cpu",
                       holder=HolderConfig(mode="policy", rounds=2, max_poses=1))
        env.reset()
        runs.append((env.state.holder_wrist.numpy(), env.holder_report["steps"].copy(), env.holder_report["epsilon"].copy()))
        env.close()
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


def _bad_files(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    other = tmp_path / "other.pt"
    torch.save({"something": 1}, other)
    wrong = tmp_path / "wrong_size.pt"
    save_holder_policy(wrong, HolderPolicy((8,)))
    saved = torch.load(wrong, weights_only=True)
    saved["warp_touch_holder"]["obs_size"] = 38
    torch.save(saved, wrong)
    actions = tmp_path / "wrong_actions.pt"
    saved["warp_touch_holder"].update(obs_size=OBS_SIZE, num_actions=6)
    torch.save(saved, actions)
    mismatch = tmp_path / "mismatch.pt"
    saved["warp_touch_holder"].update(num_actions=12, hidden=[16])
    torch.save(saved, mismatch)
    return {"missing": (tmp_path / "none.pt", "does not exist"), "folder": (tmp_path, "folder"),
            "garbage": (garbage, "not a readable"), "other": (other, "not a holder policy"),
            "size": (wrong, "takes 38 observations"), "actions": (actions, "gives 6 actions"),
            "weights": (mismatch, "weights do not match")}


@pytest.mark.parametrize("case", ["missing", "folder", "garbage", "other", "size", "actions", "weights"])
def test_bad_policy_files_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, case):
    from warp_touch.cli import main

    path, message = _bad_files(tmp_path)[case]
    out = tmp_path / "run.npz"
    code = main(["explore", "--object", "box", "--holder", "policy", "--holder-policy", str(path), "--steps", "5", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists()
    with pytest.raises(InputError, match=message):
        load_holder_policy(path)


def test_policy_flags_are_checked(tmp_path, capsys, monkeypatch):
    from warp_touch.cli import main

    out = tmp_path / "run.npz"
    policy = save_holder_policy(tmp_path / "p.pt", HolderPolicy())
    for argv, message in (
        (["--holder", "scripted", "--holder-policy", str(policy)], "--holder-policy needs --holder policy"),
        (["--holder", "none", "--holder-policy", str(policy)], "--holder-policy needs --holder policy"),
    ):
        for command in (["explore", "--object", "box", "--steps", "5", "--out", str(out)],
                        ["evaluate", "--object", "box", "--trials", "1", "--steps", "5"]):
            assert main(command + argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and message in err[0], err
    monkeypatch.setattr(holder_policy, "SHIPPED_POLICY", tmp_path / "not_shipped.pt")
    assert main(["explore", "--object", "box", "--holder", "policy", "--steps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no holder policy is shipped" in err[0]
    assert not out.exists()


def test_explore_with_the_policy_holder_records_it(tmp_path):
    from warp_touch.cli import main
    from warp_touch.io import read_run

    out = tmp_path / "held.npz"
    assert main(["explore", "--object", "box", "--holder", "policy", "--steps", "10", "--seed", "1", "--out", str(out)]) == 0
    meta = read_run(out).meta["holder"]
    assert meta["mode"] == "policy" and meta["epsilon"] > 0 and meta["steps"] >= 0


def _soft_reference(scores, temperature):
    """The soft target by hand, state by state: softmax of the finite scores at temperature x
    (largest - smallest finite score, 1 where they are equal), 0 elsewhere; uniform without any."""
    out = np.zeros((len(scores), 12))
    for i, row in enumerate(scores):
        valid = [a for a in range(12) if np.isfinite(row[a])]
        if not valid:
            out[i] = 1 / 12
            continue
        spread = max(row[a] for a in valid) - min(row[a] for a in valid)
        scale = temperature * (spread if spread > 0 else 1.0)
        weights = {a: math.exp((row[a] - max(row[v] for v in valid)) / scale) for a in valid}
        for a in valid:
            out[i, a] = weights[a] / sum(weights.values())
    return out


def test_soft_targets_are_a_softmax_of_the_valid_scores_over_their_spread():
    """A hand-made outcome table: a state with excluded actions, one whose scores are all equal
    (uniform over all 12), one with a single valid action (one-hot on it), one on another scale
    (the same target as the first: the spread sets the temperature's scale), one of the
    expert's gap tier, one without a finite score (uniform); each against the by-hand softmax,
    and the limits of small and large temperatures (the argmax one-hot, uniform over the valid
    actions)."""
    inf = np.inf
    first = [0.002, -0.001, -inf, 0.0015, -0.01, -inf, 0.0, 0.001, -0.004, 0.002, -inf, -0.0005]
    table = np.array([
        first,
        [0.003] * 12,
        [-inf] * 5 + [-0.2] + [-inf] * 6,
        [v * 1000 for v in first],
        [0.01, 0.02, 0.015, 0.005, 0.0, 0.012, 0.018, 0.02 - 1e-4, 0.001, -inf, 0.007, 0.003],
        [-inf] * 12,
    ], dtype=np.float32)
    for temperature in (0.05, 0.1, 0.5):
        target = soft_targets(table, temperature)
        assert target.shape == (6, 12) and target.dtype == np.float32
        np.testing.assert_allclose(target, _soft_reference(table.astype(np.float64), temperature), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(target.sum(axis=1), 1.0, rtol=1e-6)
        assert (target[:5][~np.isfinite(table[:5])] == 0).all()
        np.testing.assert_allclose(target[5], np.full(12, 1 / 12), rtol=1e-6)
        np.testing.assert_allclose(target[3], target[0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(soft_targets(table, 1.0)[1], np.full(12, 1 / 12), rtol=1e-6)
    np.testing.assert_array_equal(soft_targets(table, 1.0)[2], np.eye(12)[5])
    sharp = soft_targets(table[[0, 2, 3]], 1e-4)
    np.testing.assert_allclose(sharp, np.eye(12)[[0, 5, 0]] * 0.5 + np.eye(12)[[9, 5, 9]] * 0.5, atol=1e-6)  # a tie at the top
    flat = soft_targets(table[[0]], 1e6)[0]
    np.testing.assert_allclose(flat, np.isfinite(table[0]) / np.isfinite(table[0]).sum(), rtol=1e-4)


@pytest.mark.parametrize("target", ["argmax", "soft"])
def test_training_writes_both_policies_the_curve_and_the_demonstrations(tmp_path, target):
    """A tiny training (two objects, one demonstration collection, one DAgger round, one
    self-imitation round) with either target: the three checkpoints load as holder policies and record it, the demonstrations are
    (state, expert action, expert scores) with the action the largest score and the undo of
    the last action excluded (-inf), and the curve has a loss per epoch and an entry per
    collection."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(REPO / "train" / "train_holder.py"), "--out", str(out), "--primitives", "1",
                           "--shapes", "1", "--demo-collections", "1", "--dagger-rounds", "1", "--epochs", "2",
                           "--adjust-steps", "3", "--rounds", "1", "--target", target, "--self-rounds", "1"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("holder_bc.pt", "holder_dagger.pt", "holder_self.pt"):
        load_holder_policy(out / name)
        assert torch.load(out / name, weights_only=True)["warp_touch_holder"]["target"] == target
    data = np.load(out / "demonstrations.npz")
    obs, act, scores = data["observations"], data["actions"], data["scores"]
    assert obs.shape[1] == OBS_SIZE and len(obs) == len(act) == len(scores) > 0 and scores.shape[1] == 12
    assert ((0 <= act) & (act < 12)).all()
    np.testing.assert_array_equal(scores[np.arange(len(act)), act], scores.max(axis=1))  # the expert's is the best
    assert np.isfinite(scores[np.arange(len(act)), act]).all()
    last = np.argmax(obs[:, 32:], axis=1)
    acted = obs[:, 32:].sum(axis=1) > 0
    assert acted.any() and np.isneginf(scores[np.flatnonzero(acted), last[acted] ^ 1]).all()
    curve = json.loads((out / "curve.json").read_text())
    assert len(curve["loss"]) == 6 and [c["name"] for c in curve["collections"]] == ["demonstrations", "dagger 1", "self 1"]
    assert (out / "curve.png").stat().st_size > 0
    assert not list(out.glob(".*.tmp*"))  # no temporary file left behind


def _demonstrations(path, n=40):
    rng = np.random.default_rng(1)
    np.savez(path, observations=rng.normal(size=(n, OBS_SIZE)).astype(np.float32), actions=rng.integers(0, 12, n),
             scores=rng.normal(size=(n, 12)).astype(np.float32))
    return path


def test_self_imitation_from_a_given_policy_runs_no_expert_and_fits_beside_the_demonstrations(tmp_path):
    """``--init`` (the shipped policy) ``--demonstrations`` ``--self-rounds 2``: only
    ``holder_self.pt`` is written (no expert collection), it records the stage's settings, and
    the curve has two self-imitation collections whose kept states and the fits' epochs add up."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(REPO / "train" / "train_holder.py"), "--out", str(out), "--primitives", "2",
                           "--shapes", "1", "--epochs", "3", "--adjust-steps", "4", "--rounds", "2", "--init",
                           str(holder_policy.SHIPPED_POLICY), "--demonstrations", str(_demonstrations(tmp_path / "d.npz")),
                           "--self-rounds", "2", "--self-temperature", "0.5"], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(p.name for p in out.glob("*.pt")) == ["holder_self.pt"] and not (out / "demonstrations.npz").exists()
    load_holder_policy(out / "holder_self.pt")
    info = torch.load(out / "holder_self.pt", weights_only=True)["warp_touch_holder"]
    assert info["self_rounds"] == 2 and info["self_temperature"] == 0.5 and info["trained_on"] == "self 2"
    curve = json.loads((out / "curve.json").read_text())
    assert [c["name"] for c in curve["collections"]] == ["self 1", "self 2"] and len(curve["loss"]) == 6
    assert info["states"] == 40 + sum(c["states"] for c in curve["collections"])
    assert "self 2: temperature 0.5, stable" in proc.stdout


@pytest.mark.parametrize("argv, message", [
    (["--self-temperature", "0"], "--self-temperature 0.0 is not a positive number"),
    (["--self-temperature", "inf"], "--self-temperature inf is not a positive number"),
    (["--self-rounds", "-1"], "--self-rounds"),
    (["--init", "x.pt", "--self-rounds", "1"], "--init and --demonstrations go together"),
    (["--init", "x.pt", "--demonstrations", "d.npz"], "--init starts the self-imitation rounds: pass --self-rounds"),
    (["--init", "missing.pt", "--demonstrations", "DEMO", "--self-rounds", "1"], "missing.pt"),
    (["--init", "SHIPPED", "--demonstrations", "missing.npz", "--self-rounds", "1"], "--demonstrations"),
    (["--init", "SHIPPED", "--demonstrations", "DEMO", "--self-rounds", "1", "--target", "soft"], "DEMO"),
])
def test_bad_self_imitation_flags_exit_2_with_one_line(tmp_path, argv, message):
    demo = _demonstrations(tmp_path / "d.npz")
    if "--target" in argv:  # a file without the scores soft targets need
        np.savez(demo, observations=np.zeros((3, OBS_SIZE), np.float32), actions=np.zeros(3, np.int64))
    argv = [{"DEMO": str(demo), "SHIPPED": str(holder_policy.SHIPPED_POLICY)}.get(a, a) for a in argv]
    message = message.replace("DEMO", str(demo))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(REPO / "train" / "train_holder.py"), "--out", str(out), "--primitives", "1",
                           "--shapes", "0"] + argv, capture_output=True, text=True, timeout=300)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and message in err[0], proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("argv, message", [(["--target", "best"], "invalid choice: 'best'"),
                                           (["--temperature", "0"], "--temperature 0.0 is not a positive number"),
                                           (["--temperature", "nan"], "--temperature nan is not a positive number")])
def test_bad_training_targets_exit_2_with_one_line(tmp_path, argv, message):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(REPO / "train" / "train_holder.py"), "--out", str(out)] + argv,
                          capture_output=True, text=True, timeout=300)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and message in err[0], proc.stderr
    assert not out.exists()


def test_sampled_actions_follow_the_softmax_at_the_temperature_and_the_seed():
    """``HolderPolicy.sample``: the same seed gives the same actions; the frequencies of 20,000
    draws of one observation match a NumPy softmax of its logits over the temperature (within 4
    standard errors); a tiny temperature gives the greedy ``act``."""
    with torch.random.fork_rng():
        torch.manual_seed(3)
        policy = HolderPolicy((16,)).eval()
    obs = np.random.default_rng(4).normal(size=(5, OBS_SIZE)).astype(np.float32)
    a = policy.sample(obs, 1.0, np.random.default_rng(7))
    np.testing.assert_array_equal(a, policy.sample(obs, 1.0, np.random.default_rng(7)))
    with torch.no_grad():
        logits = policy(torch.as_tensor(obs)).numpy().astype(np.float64)
    for temperature in (0.5, 2.0):
        z = logits[0] / temperature
        p = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
        draws = policy.sample(np.repeat(obs[:1], 20000, axis=0), temperature, np.random.default_rng(8))
        freq = np.bincount(draws, minlength=12) / len(draws)
        assert (np.abs(freq - p) <= 4 * np.sqrt(p * (1 - p) / len(draws)) + 1e-9).all(), (freq, p)
    np.testing.assert_array_equal(policy.sample(obs, 1e-6, np.random.default_rng(9)), policy.act(obs))


def test_stable_pairs_keep_the_steps_of_the_starts_that_held():
    """``train_holder.stable_pairs`` on a hand-made trace of three worlds against a loop over its
    rows: world 0 held in its second start (only that start's pairs are kept), world 1 never held
    (none), world 2 held in its first start (all of its pairs)."""
    sys.path.insert(0, str(REPO / "train"))
    from train_holder import stable_pairs

    rng = np.random.default_rng(0)
    rows = [(np.array([0, 1, 2]), np.array([1, 1, 1])), (np.array([0, 1, 2]), np.array([1, 1, 1])),
            (np.array([0, 1]), np.array([2, 1])), (np.array([0, 1]), np.array([2, 2])), (np.array([1]), np.array([2]))]
    trace = [(w, s, rng.normal(size=(len(w), OBS_SIZE)).astype(np.float32), rng.integers(0, 12, len(w))) for w, s in rows]
    stable, starts = np.array([True, False, True]), np.array([2, 2, 1])
    want_obs, want_act = [], []
    for worlds, start, obs, act in trace:
        for i, w in enumerate(worlds):
            if stable[w] and start[i] == starts[w]:
                want_obs.append(obs[i])
                want_act.append(act[i])
    obs, act = stable_pairs(trace, stable, starts)
    assert len(act) == 4  # world 2's two steps, world 0's two steps of its second start
    np.testing.assert_array_equal(obs, np.array(want_obs))
    np.testing.assert_array_equal(act, np.array(want_act))
    empty_obs, empty_act = stable_pairs([], stable, starts)
    assert empty_obs.shape == (0, OBS_SIZE) and empty_act.shape == (0,)


def test_self_imitation_records_the_actions_it_takes_and_keeps_those_of_stable_starts():
    """The Holder's trace in a sampled collection (the shipped policy, four primitives): the same
    seed gives the same actions; every recorded action is the one the env took (the holder's
    last action in the next observation of the same start); a world that held in its first start
    has as many trace rows as the holder report's steps, all of them kept by ``stable_pairs``;
    ``collect_stable`` gives the same pairs for the same seed."""
    sys.path.insert(0, str(REPO / "train"))
    from train_holder import collect_stable, stable_pairs

    def run():
        env = TouchEnv(_primitives(11, 4), 4, TouchConfig(), seed=5, holder=HolderConfig(mode="policy", max_poses=1, rounds=2))
        h = env.holder
        h.trace, h.temperature = [], 1.0
        env.reset()
        trace, report = h.trace, {k: v.copy() for k, v in env.holder_report.items()}
        h.trace, h.temperature = None, 0.0
        obs, act, outcome = collect_stable(env, 1.0)
        env.close()
        return trace, report, obs, act, outcome

    (trace, report, obs, act, outcome), again = run(), run()
    assert len(trace) > 0 and all((a == b).all() for t, u in zip(trace, again[0]) for a, b in zip(t, u))
    np.testing.assert_array_equal(act, again[3])
    # a step's observation records the action taken at the step before it in the same start
    for (w0, s0, _, a0), (w1, s1, o1, _) in zip(trace[:-1], trace[1:]):
        for i, w in enumerate(w1):
            j = np.flatnonzero((w0 == w) & (s0 == s1[i]))
            if len(j):
                assert np.argmax(o1[i, 32:]) == a0[j[0]] and o1[i, 32:].sum() == 1
    world, start = np.concatenate([t[0] for t in trace]), np.concatenate([t[1] for t in trace])
    first = np.flatnonzero(report["stable"] & (report["rounds"] == 1))
    assert len(first) > 0
    for w in first:
        assert (world == w).sum() == report["steps"][w]
    kept_obs, _ = stable_pairs(trace, report["stable"], report["rounds"])
    held = report["stable"][world] & (start == report["rounds"][world])
    assert len(kept_obs) == held.sum() >= report["steps"][first].sum()
    assert 0.0 <= outcome["stable"] <= 1.0 and len(act) == len(obs)
