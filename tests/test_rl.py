"""Reward terms against a NumPy reference of the paper's formulas, the categorical distribution
against closed forms, the VecEnv's in-step resets, PPO training through rsl-rl's runner, and the
trained policy as an explorer."""

import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import warp as wp
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from warp_touch.cli import main
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import GridExplorer, RandomExplorer
from warp_touch.io import read_run
from warp_touch.metrics import sample_model_points
from warp_touch.objects import PRIMITIVE_EXTENT_RANGE, load_object
from warp_touch.observations import observe
from warp_touch.rewards import RewardConfig, RewardManager, pose_feedback
from warp_touch.rl import (CategoricalDistribution, ExplorerVecEnv, PolicyExplorer, behaviour_clone,
                           collect_demonstrations, train_config)

ROOT = Path(__file__).resolve().parents[1]


def _train_module():
    return _module("train_explorer", ROOT / "train" / "train_explorer.py")


def _module(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _reference_rewards(touch, visits, wrists, actions, config: RewardConfig, step_translate, step_rotate):
    """NumPy twin of the paper's per-finger reward: touch (S, W, 20), visits (S, W, 5), wrists
    before each action (S, W, 7), actions (S, W). No episode ends in the window."""
    steps, worlds = actions.shape
    out = np.zeros((steps, worlds))
    for w in range(worlds):
        history = []
        for t in range(steps):
            pose, a = wrists[t, w], actions[t, w]
            repeat = "M" in config.terms and any(
                a == b and np.linalg.norm(pose[:3] - p[:3]) < 0.5 * step_translate
                and abs(np.dot(pose[3:], p[3:])) > np.cos(0.25 * step_rotate)
                for p, b in history[-config.history:]
            )
            history.append((pose, a))
            total = 0.0
            for f in range(5):
                r_t = float(touch[t, w, 4 * f : 4 * f + 4].max() > 0)
                if repeat:
                    total += r_t * config.short_memory_penalty
                else:
                    bonus = 1.0 / visits[t, w, f] if ("B" in config.terms and visits[t, w, f] > 0) else 0.0
                    total += r_t * (config.alpha + config.beta * bonus)
            out[t, w] = total / 5.0
    return out


@pytest.mark.parametrize("terms", ["TMB", "TB", "TM"])
def test_rewards_match_a_numpy_reference(device, terms):
    config = RewardConfig(terms=terms, beta=0.5, short_memory_penalty=-0.7, history=6)
    env = TouchEnv([load_object("box")], 6, seed=1, device=device, config=TouchConfig(no_contact_limit=1000))
    manager = RewardManager(env, config)
    agent = RandomExplorer(env, seed=2)
    env.reset()
    touch, visits, wrists, actions, rewards = [], [], [], [], []
    rng = np.random.default_rng(0)
    for t in range(40):
        # repeat earlier actions often, so that the short memory has pairs to find
        a = agent.act() if t < 3 or rng.random() < 0.5 else actions[-2].astype(np.int32)
        wrist = wp.to_torch(env.state.wrist).clone()
        env.step(a, auto_reset=False)
        r, log = manager.compute(wrist, torch.as_tensor(a, dtype=torch.int64, device=wrist.device))
        touch.append(env.state.touch.numpy().copy())  # numpy() of a CPU array is a view
        visits.append(env.state.visits.numpy().copy())
        wrists.append(wrist.cpu().numpy())
        actions.append(np.asarray(a))
        rewards.append(r.cpu().numpy())
        assert abs(sum(v for k, v in log.items()) - float(r.mean())) < 1e-5
    ref = _reference_rewards(np.array(touch), np.array(visits), np.array(wrists), np.array(actions), config,
                             env.config.step_translate, env.config.step_rotate)
    np.testing.assert_allclose(np.array(rewards), ref, atol=1e-6)
    assert ("M" in terms) == (ref.min() < 0)  # the window holds repeats, penalised only with M
    env.close()


def test_reward_config_rejects_unknown_variants():
    for bad in ["", "MB", "TX", "tmb"]:
        with pytest.raises(InputError, match="reward terms"):
            RewardConfig(terms=bad)
    with pytest.raises(InputError, match="history and pose_every"):
        RewardConfig(history=0)


def test_pose_feedback_is_paid_every_c_steps():
    env = TouchEnv([load_object("cylinder")], 2, seed=0, config=TouchConfig(no_contact_limit=1000))
    manager = RewardManager(env, RewardConfig(terms="TP", pose_every=4, gamma=3.0))
    env.reset()
    agent = GridExplorer(env)
    pose_logs = []
    for t in range(1, 9):
        wrist = wp.to_torch(env.state.wrist).clone()
        action = agent.act()
        env.step(action, auto_reset=False)
        reward, log = manager.compute(wrist, torch.as_tensor(action, dtype=torch.int64))
        pose_logs.append(log["/reward/pose"])
        touch_only = log["/reward/touch"]
        if t % 4:
            assert log["/reward/pose"] == 0.0 and abs(float(reward.mean()) - touch_only) < 1e-6
    # at steps 4 and 8 every world has enough contacts: 3 x an AUC of ADD-S in (0, 1]
    assert 0.0 < pose_logs[3] <= 3.0 and 0.0 < pose_logs[7] <= 3.0
    env.close()


def test_categorical_distribution_matches_closed_forms():
    dist = CategoricalDistribution(12)
    logits = torch.randn(7, 12, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    dist.update(logits)
    p = np.exp(logits.numpy()) / np.exp(logits.numpy()).sum(axis=1, keepdims=True)
    actions = torch.nn.functional.one_hot(torch.arange(7) % 12, 12).double()
    np.testing.assert_allclose(dist.log_prob(actions).numpy(), np.log(p[np.arange(7), np.arange(7) % 12]), rtol=1e-12)
    np.testing.assert_allclose(dist.entropy.numpy(), -(p * np.log(p)).sum(axis=1), rtol=1e-12)
    other = logits + torch.randn(7, 12, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    q = np.exp(other.numpy()) / np.exp(other.numpy()).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(dist.kl_divergence((logits,), (other,)).numpy(), (p * np.log(p / q)).sum(axis=1), rtol=1e-10)
    sample = dist.sample()
    assert sample.shape == (7, 12) and torch.all(sample.sum(dim=1) == 1)
    assert torch.equal(dist.deterministic_output(logits).argmax(dim=1), logits.argmax(dim=1))


def test_vecenv_resets_done_worlds_within_the_step(device):
    env = TouchEnv([load_object("cylinder")], 4, seed=0, device=device, config=TouchConfig(max_steps=3))
    vec = ExplorerVecEnv(env, "BFTRM", RewardConfig(terms="TMB"))
    episodes = env.state.episode.numpy().copy()
    for t in range(3):
        obs, reward, done, extras = vec.step(torch.full((4,), 4))  # forward, into the object
    assert done.tolist() == [1, 1, 1, 1] and extras["time_outs"].all()
    # the returned observation is the first of the next episode
    assert env.state.step.numpy().tolist() == [0, 0, 0, 0]
    assert (env.state.episode.numpy() == episodes + 1).all()
    assert obs["policy"].shape == (4, 38) and torch.isfinite(obs["policy"]).all()
    np.testing.assert_allclose(obs["policy"].cpu().numpy()[:, 6:11], env.state.finger_bend.numpy())
    env.close()


def test_vecenv_logs_what_the_buffers_dropped(device):
    """``extras["log"]`` holds the mean per world of the contacts dropped so far this episode:
    with room for 8 contacts, what the touch states fired beyond 8 (counted from them), and 0
    with the default buffers; the voxel visits turned away are logged beside them."""
    settings = dict(no_contact_limit=1000, max_rotation=100.0, workspace_margin=1.0)
    small = TouchEnv([load_object("box")], 4, seed=0, device=device,
                     config=TouchConfig(contact_capacity=8, voxel_capacity=8, **settings))
    roomy = TouchEnv([load_object("box")], 4, seed=0, device=device, config=TouchConfig(**settings))
    vecs = [ExplorerVecEnv(e, "BFTRM", RewardConfig(terms="TB")) for e in (small, roomy)]
    fired = small.state.touch.numpy().sum(axis=1)  # the reset's touch
    rng = np.random.default_rng(0)
    for _ in range(12):
        action = torch.as_tensor(rng.integers(0, 12, 4))
        logs = [vec.step(action)[3]["log"] for vec in vecs]
        fired = fired + small.state.touch.numpy().sum(axis=1)
        assert logs[0]["/dropped/contacts"] == pytest.approx(np.maximum(fired - 8, 0).mean())
        assert logs[1]["/dropped/contacts"] == 0.0 and logs[1]["/dropped/voxel_visits"] == 0.0
    assert logs[0]["/dropped/contacts"] > 0 and logs[0]["/dropped/voxel_visits"] >= 0
    for e in (small, roomy):
        e.close()


def test_observe_rejects_unknown_terms(device):
    env = TouchEnv([load_object("box")], 2, seed=0, device=device)
    for bad in ["", "BFX", "bftrm"]:
        with pytest.raises(InputError, match="observation terms"):
            observe(env, bad)
        with pytest.raises(InputError, match="observation terms"):
            ExplorerVecEnv(env, bad)
    env.close()


def test_reset_worlds_leaves_the_others_untouched(device):
    env = TouchEnv([load_object("box")], 4, seed=0, device=device)
    env.reset()
    for a in ([4, 0, 2, 8], [1, 4, 3, 9]):
        env.step(np.array(a))
    before = {k: getattr(env.state, k).numpy().copy() for k in ("wrist", "touch", "finger_bend", "step", "episode")}
    count = env.state.contacts.count.numpy().copy()
    env.reset_worlds(np.array([False, True, False, False]))
    after = {k: getattr(env.state, k).numpy() for k in before}
    for k in before:
        np.testing.assert_array_equal(np.delete(after[k], 1, axis=0), np.delete(before[k], 1, axis=0))
    assert after["step"][1] == 0 and after["episode"][1] == before["episode"][1] + 1
    np.testing.assert_array_equal(np.delete(env.state.contacts.count.numpy(), 1), np.delete(count, 1))
    env.close()


def test_last_action_term_is_the_one_hot_of_the_last_move(device):
    """A: the last action carried out, zeros after a reset; a touch in place keeps it."""
    env = TouchEnv([load_object("box")], 4, seed=0, device=device)
    env.reset()
    assert not observe(env, "A").any()
    env.step(np.array([4, 0, 7, 11]))
    env.reset_worlds(np.array([False, True, False, False]))
    env.touch_at(env.state.wrist.numpy())
    expected = np.zeros((4, 12), dtype=np.float32)
    expected[[0, 2, 3], [4, 7, 11]] = 1.0
    np.testing.assert_array_equal(observe(env, "A").cpu().numpy(), expected)
    full = observe(env, "BFTRMA")
    assert full.shape == (4, 50)
    np.testing.assert_array_equal(full[:, 38:].cpu().numpy(), expected)
    env.close()


def test_pose_feedback_scores_listed_worlds_with_enough_contacts():
    env = TouchEnv([load_object("box")], 2, seed=0)
    env.reset()
    agent = RandomExplorer(env, seed=0)
    for _ in range(40):
        env.step(agent.act(), auto_reset=False)
    obj = env.model.objects[0]
    points = [sample_model_points(obj.vertices, obj.faces)]
    counts = env.state.contacts.count.numpy()
    reward = pose_feedback(env, np.array([0]), points).numpy()
    assert reward[1] == 0.0  # not listed
    assert counts[0] >= 8 and 0.0 < reward[0] <= 1.0
    env.state.contacts.count.assign(np.array([5, counts[1]], dtype=np.int32))  # too few contacts to estimate
    assert pose_feedback(env, np.array([0, 1]), points).numpy()[0] == 0.0
    env.close()


def test_behaviour_cloning_reproduces_the_grid_search():
    env = TouchEnv([load_object("box"), load_object("cylinder")], 16, seed=0)
    vec = ExplorerVecEnv(env, "BFTRM", RewardConfig(terms="TB"))
    obs, actions = collect_demonstrations(vec, GridExplorer(env), 24)
    assert obs.shape == (16 * 24, 38) and actions.shape == (16 * 24,)
    cfg = {k: v for k, v in train_config()["actor"].items() if k != "class_name"}
    actor = MLPModel(TensorDict({"policy": obs[:1]}, batch_size=[1]), {"actor": ["policy"]}, "actor", 12, **cfg)
    majority = torch.bincount(actions, minlength=12).max().item() / len(actions)
    accuracy = behaviour_clone(actor, obs, actions, epochs=60)
    assert accuracy > majority + 0.15, (accuracy, majority)
    env.close()


def test_ppo_trains_and_the_policy_explores(tmp_path, capsys):
    train = _train_module()
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--worlds", "8", "--iterations", "3", "--steps-per-env", "8",
                       "--rewards", "TMB", "--objects", "box,cylinder", "--demo-steps", "8"]) == 0
    curve = json.loads((out / "curve.json").read_text())
    assert len(curve["reward"]) == 3 and {"/reward/touch", "/reward/curiosity", "/reward/short_memory"} <= set(curve)
    assert {"/dropped/contacts", "/dropped/voxel_visits"} <= set(curve)
    assert (out / "curve.png").stat().st_size > 0
    # the same per-term scalars in TensorBoard (rsl-rl's writer), one per iteration
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out))
    events.Reload()
    for key in ("/reward/touch", "/reward/curiosity", "/reward/short_memory", "/dropped/contacts"):
        assert [e.step for e in events.Scalars(key)] == [0, 1, 2], key
    ckpt = out / "explorer.pt"
    # the policy explorer acts deterministically: two runs are identical
    runs = []
    for k in range(2):
        run = tmp_path / f"policy{k}.npz"
        assert main(["explore", "--object", "box", "--explorer", "policy", "--policy", str(ckpt), "--steps", "10",
                     "--out", str(run)]) == 0
        runs.append(read_run(run))
    np.testing.assert_array_equal(runs[0].wrist_poses, runs[1].wrist_poses)
    np.testing.assert_array_equal(runs[0].points, runs[1].points)
    # its actor alone, written as a shipped policy would be, explores the same run
    ship = _module("ship_explorer_policy", ROOT / "scripts" / "ship_explorer_policy.py")
    slim = tmp_path / "slim.pt"
    assert ship.main([str(ckpt), "--out", str(slim), "--note", "test"]) == 0
    assert slim.stat().st_size < ckpt.stat().st_size
    assert main(["explore", "--object", "box", "--explorer", "policy", "--policy", str(slim), "--steps", "10",
                 "--out", str(tmp_path / "slim.npz")]) == 0
    np.testing.assert_array_equal(read_run(tmp_path / "slim.npz").wrist_poses, runs[0].wrist_poses)
    # its actions: the actor's argmax (greedy) or seeded samples of its distribution
    env = TouchEnv([load_object("box")], 3, seed=0)
    env.reset()
    greedy = PolicyExplorer(env, ckpt, greedy=True)
    obs = TensorDict({"policy": observe(env, "BFTRM")}, batch_size=[3])
    with torch.inference_mode():
        probs = torch.softmax(greedy.actor.mlp(greedy.actor.obs_normalizer(obs["policy"])), dim=1)
    assert torch.equal(greedy.act().long(), probs.argmax(dim=1))
    assert torch.equal(greedy.actor(obs).argmax(dim=1), probs.argmax(dim=1))  # rsl-rl's own deterministic output
    # a checkpoint whose state terms do not give its actor's width fails as bad input
    saved = torch.load(ckpt, weights_only=True)
    saved["infos"]["warp_touch"]["obs_terms"] = "BFTR"
    torch.save(saved, tmp_path / "narrow.pt")
    with pytest.raises(InputError, match="takes 38 observations, the env's BFTR terms give 34"):
        PolicyExplorer(env, tmp_path / "narrow.pt")
    capsys.readouterr()
    for command in (["explore", "--out", str(tmp_path / "narrow.npz")], ["evaluate", "--trials", "1", "--steps", "5"]):
        assert main([*command, "--object", "box", "--explorer", "policy", "--policy", str(tmp_path / "narrow.pt")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "takes 38 observations" in err[0], err
    assert not (tmp_path / "narrow.npz").exists()
    sampled = PolicyExplorer(env, ckpt, seed=5)
    expected = torch.multinomial(probs, 1, generator=torch.Generator().manual_seed(5))[:, 0]
    assert torch.equal(sampled.act().long(), expected)
    env.close()


@pytest.mark.parametrize("policy, fragment", [(None, "no explorer policy is shipped"), ("missing.pt", "does not exist"),
                                              ("garbage.pt", "not a readable torch checkpoint"),
                                              ("plain.pt", "not an explorer checkpoint"), (".", "is a folder")])
def test_policy_explorer_bad_checkpoints_exit_2(tmp_path, capsys, monkeypatch, policy, fragment):
    monkeypatch.setattr("warp_touch.explorers.SHIPPED_POLICY", tmp_path / "not_shipped.pt")  # None: none installed
    (tmp_path / "garbage.pt").write_text("not a checkpoint")
    torch.save({"actor_state_dict": {}}, tmp_path / "plain.pt")
    out = tmp_path / "run.npz"
    args = ["explore", "--object", "box", "--explorer", "policy", "--out", str(out)]
    if policy:
        args += ["--policy", str(tmp_path / policy)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not out.exists()


def test_the_shipped_explorer_policy_is_installed_small_and_explores(tmp_path):
    from warp_touch.explorers import SHIPPED_POLICY

    assert SHIPPED_POLICY.is_file() and SHIPPED_POLICY.stat().st_size < 2_000_000
    out = tmp_path / "run.npz"
    assert main(["explore", "--object", "box", "--explorer", "policy", "--steps", "10", "--out", str(out)]) == 0
    run = read_run(out)
    assert run.meta["policy"] == str(SHIPPED_POLICY) and run.meta["explorer"] == "policy" and len(run.points) > 0
    assert len(run.wrist_poses) == 11 and np.abs(np.diff(run.wrist_poses[:, :3], axis=0)).max() > 0  # it moved


def test_training_objects_add_seeded_random_primitives():
    train = _train_module()
    a = train.training_objects("box,cylinder", 3, seed=4)
    b = train.training_objects("", 3, seed=4)
    assert [o.name for o in a[:2]] == ["box", "cylinder"] and len(a) == 5
    assert [o.name for o in a[2:]] == [o.name for o in b]  # the same seed, the same primitives
    assert [o.name for o in train.training_objects("", 3, seed=5)] != [o.name for o in b]
    lo, hi = PRIMITIVE_EXTENT_RANGE
    for o in b:
        assert lo - 1e-6 <= o.extent.min() and o.extent.max() <= hi + 1e-6
    with pytest.raises(InputError, match="no training objects"):
        train.training_objects("", 0, seed=0)
    shapes = train.training_objects("", 2, seed=4, generated_shapes=3)
    assert [o.name for o in shapes[:2]] == [o.name for o in b[:2]] and len(shapes) == 5
    assert all(o.source.startswith("generated:") for o in shapes[2:])
    assert [o.name for o in train.training_objects("", 2, seed=4, generated_shapes=3)] == [o.name for o in shapes]


def test_train_script_rejects_bad_variants(tmp_path):
    train = _train_module()
    with pytest.raises(InputError, match="reward terms"):
        train.main(["--out", str(tmp_path / "x"), "--rewards", "TXB"])
    with pytest.raises(InputError, match="--worlds"):
        train.main(["--out", str(tmp_path / "x"), "--worlds", "0"])
    with pytest.raises(InputError, match="observation terms 'XYZ'"):
        train.main(["--out", str(tmp_path / "x"), "--obs", "XYZ"])
    with pytest.raises(InputError, match="with a holder: .* 2 would never be seen; pass --worlds 6 or more"):
        train.main(["--out", str(tmp_path / "x"), "--worlds", "4", "--holder", "policy"])  # the six primitives
    with pytest.raises(SystemExit) as stop:  # the parser's one line
        train.main(["--out", str(tmp_path / "x"), "--obs", "BFTRME", "--estimate-every", "0"])
    assert stop.value.code == 2
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="is a file"):
        train.main(["--out", str(tmp_path / "file"), "--iterations", "1"])
    assert not (tmp_path / "x").exists()


def _whole_half_resumed(tmp_path, common):
    """Train two iterations in one run ("whole"), one ("half"), and one more resumed from half's
    checkpoint ("resumed"), with the train script's arguments ``common``; returns the three
    final checkpoints (whole, half, resumed). The resumed run starts from a reseeded torch, so it
    cannot lean on the process's random state."""
    train = _train_module()
    assert train.main(["--out", str(tmp_path / "whole"), "--iterations", "2", *common]) == 0
    assert train.main(["--out", str(tmp_path / "half"), "--iterations", "1", *common]) == 0
    torch.manual_seed(123)
    assert train.main(["--out", str(tmp_path / "resumed"), "--iterations", "1", "--resume",
                       str(tmp_path / "half" / "explorer.pt"), *common]) == 0
    return tuple(torch.load(tmp_path / name / "explorer.pt", weights_only=True) for name in ("whole", "half", "resumed"))


def test_a_checkpoint_resumes_to_the_same_next_update(tmp_path, capsys):
    """Two iterations in one run, or one, a checkpoint, a fresh process state and one more:
    identical actor, critic and optimiser afterwards (the env's buffers, the short memory and
    the random state travel in the checkpoint)."""
    common = ["--worlds", "4", "--steps-per-env", "6", "--rewards", "TMB", "--objects", "box,cylinder",
              "--demo-steps", "0", "--max-steps", "9", "--seed", "3"]  # episodes end inside the rollouts
    whole, half, resumed = _whole_half_resumed(tmp_path, common)
    assert "after 1 iterations" in capsys.readouterr().out
    assert whole["iter"] == resumed["iter"] == 1 and half["iter"] == 0
    for key in ("actor_state_dict", "critic_state_dict"):
        assert whole[key].keys() == resumed[key].keys()
        for name in whole[key]:
            torch.testing.assert_close(resumed[key][name], whole[key][name], rtol=0, atol=0, msg=name)
        # and the update did change the parameters
        assert any(not torch.equal(half[key][n], whole[key][n]) for n in whole[key])
    for a, b in zip(whole["optimizer_state_dict"]["state"].values(), resumed["optimizer_state_dict"]["state"].values()):
        torch.testing.assert_close(b["exp_avg"], a["exp_avg"], rtol=0, atol=0)
    assert torch.equal(whole["infos"]["warp_touch"]["resume"]["env_state"], resumed["infos"]["warp_touch"]["resume"]["env_state"])
    # the periodic checkpoint is an ordinary, loadable policy
    assert (tmp_path / "half" / "model_0.pt").is_file()
    PolicyExplorer(TouchEnv([load_object("box")], 2, seed=0), tmp_path / "half" / "model_0.pt")


def test_a_checkpoint_with_the_holder_resumes_to_the_same_next_update(tmp_path):
    """--holder policy: the holder grasps at every reset; its link boxes, its own worlds and its
    random state travel in the checkpoint, so the resumed iteration is bit-identical, and a
    checkpoint trained with the holder does not resume without it."""
    common = ["--worlds", "4", "--steps-per-env", "6", "--rewards", "TMB", "--objects", "box,cylinder",
              "--demo-steps", "0", "--max-steps", "4", "--seed", "3", "--holder", "policy"]  # regrasps inside the rollouts
    whole, _half, resumed = _whole_half_resumed(tmp_path, common)
    for key in ("actor_state_dict", "critic_state_dict"):
        for name in whole[key]:
            torch.testing.assert_close(resumed[key][name], whole[key][name], rtol=0, atol=0, msg=name)
    info = whole["infos"]["warp_touch"]
    assert info["holder"] == {"mode": "policy", "policy": None}
    saved = np.load(io.BytesIO(info["resume"]["env_state"].numpy().tobytes()))
    assert "holder_geometry.link_center" in saved.files and "holder_worlds.wrist" in saved.files
    assert saved["holder_geometry.active"].any()  # some world holds the object: its boxes are obstacles
    assert torch.equal(info["resume"]["env_state"], resumed["infos"]["warp_touch"]["resume"]["env_state"])
    curve = json.loads((tmp_path / "whole" / "curve.json").read_text())
    assert 0.0 < max(curve["/holder/held"]) <= 1.0
    without = [a for a in common if a not in ("--holder", "policy")]
    with pytest.raises(InputError, match="trained with holder"):
        _train_module().main(["--out", str(tmp_path / "x"), "--iterations", "1", "--resume", str(tmp_path / "half" / "explorer.pt"), *without])


def test_a_run_started_from_a_checkpoint_takes_its_models_and_optimiser_under_another_reward(tmp_path, monkeypatch):
    """--init: a TMB checkpoint starts a TM run of another horizon and objects with the
    checkpoint's actor, critic and optimiser exactly (the run's state is saved where PPO's
    learning would begin, and the run stopped there); a checkpoint of other state terms, and
    --init beside --resume, are refused."""
    from warp_touch import rl

    class Started(Exception):
        pass

    def save_and_stop(self, iterations):
        self.save(str(tmp_path / "start.pt"))
        raise Started

    train = _train_module()
    common = ["--worlds", "2", "--steps-per-env", "2", "--iterations", "1", "--demo-steps", "0"]
    assert train.main(["--out", str(tmp_path / "tmb"), "--rewards", "TMB", "--objects", "box", *common]) == 0
    start = torch.load(tmp_path / "tmb" / "explorer.pt", weights_only=True)
    monkeypatch.setattr(rl.ExplorerRunner, "learn", save_and_stop)
    with pytest.raises(Started):
        train.main(["--out", str(tmp_path / "tm"), "--rewards", "TM", "--objects", "cylinder", "--max-steps", "7",
                    "--init", str(tmp_path / "tmb" / "explorer.pt"), *common])
    got = torch.load(tmp_path / "start.pt", weights_only=True)
    for key in ("actor_state_dict", "critic_state_dict"):
        for name in start[key]:
            torch.testing.assert_close(got[key][name], start[key][name], rtol=0, atol=0, msg=name)
    for a, b in zip(start["optimizer_state_dict"]["state"].values(), got["optimizer_state_dict"]["state"].values()):
        torch.testing.assert_close(b["exp_avg"], a["exp_avg"], rtol=0, atol=0)
    assert got["optimizer_state_dict"]["param_groups"][0]["lr"] == start["optimizer_state_dict"]["param_groups"][0]["lr"]
    assert got["infos"]["warp_touch"]["reward"]["terms"] == "TM" and got["infos"]["warp_touch"]["init"].endswith("explorer.pt")
    with pytest.raises(InputError, match="trained with obs_terms"):
        train.main(["--out", str(tmp_path / "x"), "--obs", "BFTR", "--objects", "box", "--init",
                    str(tmp_path / "tmb" / "explorer.pt"), *common])
    with pytest.raises(InputError, match="exclude each other"):
        train.main(["--out", str(tmp_path / "x"), "--init", str(tmp_path / "tmb" / "explorer.pt"),
                    "--resume", str(tmp_path / "tmb" / "explorer.pt"), *common])


@pytest.mark.parametrize("ckpt, fragment", [("missing.pt", "does not exist"), ("garbage.pt", "not a readable torch checkpoint"),
                                            ("plain.pt", "not an explorer checkpoint"), ("other.pt", "trained with obs_terms")])
def test_resume_from_a_bad_checkpoint_exits_2(tmp_path, ckpt, fragment):
    import subprocess
    import sys

    (tmp_path / "garbage.pt").write_bytes(b"PK\x03\x04 truncated")
    torch.save({"actor_state_dict": {}}, tmp_path / "plain.pt")
    common = ["--worlds", "2", "--steps-per-env", "2", "--iterations", "1", "--rewards", "TMB", "--objects", "box",
              "--demo-steps", "0"]
    if ckpt == "other.pt":
        train = _train_module()
        assert train.main(["--out", str(tmp_path / "other"), "--obs", "BFTR", *common]) == 0
        (tmp_path / "other" / "explorer.pt").rename(tmp_path / "other.pt")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "train" / "train_explorer.py"), "--out", str(out), *common,
                           "--resume", str(tmp_path / ckpt)], capture_output=True, text=True, timeout=600)
    err = [line for line in proc.stderr.strip().splitlines() if not line.startswith("Warp CUDA warning")]  # no GPU here
    assert proc.returncode == 2 and len(err) == 1 and fragment in err[0], proc.stderr
    assert not (out / "explorer.pt").exists()


def test_pose_gain_matches_a_numpy_reference():
    """D at every C-th step: the AUC of ADD-S of the estimate then less that of the episode's
    previous estimate, computed here by hand (brute-force ADD-S, the one-case AUC 1 - d / 10 cm)
    from the estimates the reward's settings give; zero at the other steps and again from zero
    after an episode starts anew."""
    from warp_touch.metrics import AUC_MAX_THRESHOLD
    from warp_touch.pose import estimate
    from warp_touch.rewards import FAST_POSE

    env = TouchEnv([load_object("cylinder"), load_object("box")], 2, seed=1, config=TouchConfig(no_contact_limit=1000))
    manager = RewardManager(env, RewardConfig(terms="TD", pose_every=3, alpha=0.0, gamma=2.0), seed=4, pose_config=FAST_POSE)
    env.reset()
    agent = GridExplorer(env)
    start = env.state.wrist_start.numpy()
    last = np.zeros(2)
    for t in range(1, 10):
        wrist = wp.to_torch(env.state.wrist).clone()
        action = agent.act()
        done = env.step(action, auto_reset=False).numpy()
        assert not done.any()
        reward, log = manager.compute(wrist, torch.as_tensor(action, dtype=torch.int64))
        expected = np.zeros(2)
        if t % 3 == 0:
            for w in range(2):
                obj, c = env.model.objects[w], env.contacts(w)
                est = estimate(c["points"], c["normals"], obj.vertices, obj.faces, viewpoint_origin=start[w, :3], seed=4,
                               config=FAST_POSE, contact_offset=env.config.contact_offset)
                p = sample_model_points(obj.vertices, obj.faces)
                truth = env.object_pose_matrix(w)
                a, b = p @ est.pose[:3, :3].T + est.pose[:3, 3], p @ truth[:3, :3].T + truth[:3, 3]
                d = np.sqrt(((a[:, None] - b[None]) ** 2).sum(axis=2)).min(axis=1).mean()
                auc = 1.0 - min(d, AUC_MAX_THRESHOLD) / AUC_MAX_THRESHOLD
                expected[w] = 2.0 * (auc - last[w])
                last[w] = auc
        np.testing.assert_allclose(reward.numpy(), expected, atol=1e-6, err_msg=f"step {t}")
        assert abs(log["/reward/pose_gain"] - expected.mean()) < 1e-6
    assert (last > 0).all()  # both worlds had an estimate
    # a new episode in world 0: its next gain is counted from zero again, world 1's from its last
    manager.forget(torch.tensor([True, False]))
    assert manager.last_auc[0] == 0.0 and manager.last_auc[1] == pytest.approx(last[1])
    env.close()


def test_training_with_the_pose_gain_logs_it(tmp_path):
    train = _train_module()
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--worlds", "2", "--iterations", "1", "--steps-per-env", "6", "--rewards", "TMBD",
                       "--pose-every", "3", "--pose-fast", "--objects", "box", "--demo-steps", "0"]) == 0
    curve = json.loads((out / "curve.json").read_text())
    assert "/reward/pose_gain" in curve and "/perf/env_steps_per_s" in curve and curve["/perf/env_steps_per_s"][0] > 0
    info = torch.load(out / "explorer.pt", weights_only=True)["infos"]["warp_touch"]
    assert info["pose_fast"] is True and info["reward"]["terms"] == "TMBD" and info["reward"]["pose_every"] == 3


def test_a_recurrent_policy_trains_resumes_and_carries_its_memory(tmp_path):
    """--rnn gru: PPO trains a GRU actor-critic, a checkpoint resumes to the identical next
    update, and PolicyExplorer keeps each world's hidden state across steps and zeroes it on
    that world's reset only."""
    common = ["--worlds", "8", "--steps-per-env", "5", "--rewards", "TMB", "--objects", "box,sphere", "--demo-steps", "0",
              "--max-steps", "7", "--rnn", "gru", "--obs", "BFTRMA"]
    whole, _half, resumed = _whole_half_resumed(tmp_path, common)
    assert "rnn.rnn.weight_hh_l0" in whole["actor_state_dict"]
    for key in ("actor_state_dict", "critic_state_dict"):
        for name in whole[key]:
            torch.testing.assert_close(resumed[key][name], whole[key][name], rtol=0, atol=0, msg=name)
    env = TouchEnv([load_object("box"), load_object("sphere")], 2, seed=0)
    env.reset()
    explorer = PolicyExplorer(env, tmp_path / "whole" / "explorer.pt", seed=1)
    obs = [observe(env, "BFTRMA").clone()]
    first = explorer.logits()
    explorer.reset(np.array([False, False]))
    # the same observations, one step later: the logits differ (memory) ...
    second = explorer.logits()
    assert not torch.allclose(first, second)
    # ... and after a reset of world 0 alone, world 0 sees them as fresh, world 1 goes on
    explorer.reset(np.array([True, False]))
    third = explorer.logits()
    torch.testing.assert_close(third[0], first[0])
    assert not torch.allclose(third[1], second[1])
    # a NumPy-free check of the hidden state: a GRU cell step by hand from zero reproduces the first logits
    actor = explorer.actor
    with torch.inference_mode():
        h = actor.rnn.rnn(actor.obs_normalizer(obs[0]).unsqueeze(0))[0].squeeze(0)
        torch.testing.assert_close(actor.mlp(h), first)
    acts = explorer.act()
    assert acts.shape == (2,) and acts.dtype == torch.int32
    env.close()
    with pytest.raises(InputError, match="--demo-steps 0"):
        _train_module().main(["--out", str(tmp_path / "x"), "--rnn", "gru"])


def test_a_policy_with_the_estimate_term_trains_resumes_and_refreshes_its_belief(tmp_path):
    """--obs BFTRME: the E term's features travel in the checkpoint (the resumed update is
    bit-identical), the checkpoint records the refresh interval, and PolicyExplorer refreshes
    its own belief on that schedule; a checkpoint with E but no interval is refused."""
    common = ["--worlds", "4", "--steps-per-env", "6", "--rewards", "TMB", "--objects", "box,cylinder",
              "--demo-steps", "0", "--max-steps", "9", "--seed", "3", "--obs", "BFTRME", "--estimate-every", "3"]
    whole, _half, resumed = _whole_half_resumed(tmp_path, common)
    for key in ("actor_state_dict", "critic_state_dict"):
        for name in whole[key]:
            torch.testing.assert_close(resumed[key][name], whole[key][name], rtol=0, atol=0, msg=name)
    info = whole["infos"]["warp_touch"]
    assert info["estimate_every"] == 3 and info["resume"]["belief"]["features"][:, 0].any()  # estimates were made
    torch.testing.assert_close(resumed["infos"]["warp_touch"]["resume"]["belief"]["features"], info["resume"]["belief"]["features"])
    env = TouchEnv([load_object("box")], 2, seed=0)
    env.reset()
    explorer = PolicyExplorer(env, tmp_path / "whole" / "explorer.pt")
    assert explorer.belief.every == 3
    for step in range(1, 13):
        env.step(explorer.act(), auto_reset=False)
        if step == 11:
            held = explorer.belief.features.clone()
    explorer.logits()  # step 12: due
    assert not torch.equal(explorer.belief.features, held) and np.all(explorer.belief.updated_at == 12)
    env.close()
    other = [*common[:-1], "4"]  # another refresh interval does not resume
    with pytest.raises(InputError, match="trained with estimate_every 3"):
        _train_module().main(["--out", str(tmp_path / "x"), "--iterations", "1", "--resume", str(tmp_path / "half" / "explorer.pt"), *other])
    saved = torch.load(tmp_path / "whole" / "explorer.pt", weights_only=True)
    del saved["infos"]["warp_touch"]["estimate_every"]
    torch.save(saved, tmp_path / "no_interval.pt")
    with pytest.raises(InputError, match="no estimate_every setting"):
        PolicyExplorer(TouchEnv([load_object("box")], 1, seed=0), tmp_path / "no_interval.pt")


def test_a_world_given_another_object_touches_that_object_and_the_others_go_on():
    """TouchEnv.assign_objects: the world's radius and workspace become those of an env built
    for the new object, its contacts lie on the new object's surface (trimesh), and the other
    world is untouched."""
    import trimesh

    objects = [load_object("box"), load_object("sphere"), load_object("flat_box")]
    env = TouchEnv(objects, 2, seed=2)
    env.reset()
    grid = GridExplorer(env)
    for _ in range(3):
        env.step(grid.act(), auto_reset=False)
    before = {k: getattr(env.state, k).numpy()[0].copy() for k in ("wrist", "object_pose", "finger_bend")}
    env.assign_objects([1], [2])
    env.reset_worlds(np.array([False, True]))
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(env.state, k).numpy()[0], v)
    alone = TouchEnv([objects[2]], 1, seed=2)
    m, a = env.model, alone.model
    assert m.object_index.numpy().tolist() == [0, 2]
    for key in ("object_radius", "planes", "voxel_origin"):
        np.testing.assert_array_equal(getattr(m, key).numpy()[1], getattr(a, key).numpy()[0])
    grid.reset(np.array([False, True]))
    for _ in range(15):
        env.step(grid.act(), auto_reset=False)
    points = env.contacts(1)["points"]
    pose = env.object_pose_matrix(1)
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    dist = np.abs(trimesh.proximity.signed_distance(trimesh.Trimesh(objects[2].vertices, objects[2].faces), local))
    assert len(points) > 8 and dist.max() < 0.002
    with pytest.raises(InputError, match="as many world indices"):
        env.assign_objects([0, 1], [3, 0])
    env.set_object_poses(np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(InputError, match="fixed object poses"):
        env.assign_objects([0], [1])
    env.close()
    alone.close()


def test_more_objects_than_worlds_are_all_trained_on_and_resume_bit_identically(tmp_path):
    """Five objects on two worlds: each new episode takes the next object of a seeded deck, so
    every object is met; the worlds' objects and the deck travel in the checkpoint."""
    common = ["--worlds", "2", "--steps-per-env", "6", "--rewards", "TMB", "--objects", "box,cylinder,sphere,disc,flat_box",
              "--demo-steps", "0", "--max-steps", "3", "--seed", "3"]
    whole, _half, resumed = _whole_half_resumed(tmp_path, common)
    for key in ("actor_state_dict", "critic_state_dict"):
        for name in whole[key]:
            torch.testing.assert_close(resumed[key][name], whole[key][name], rtol=0, atol=0, msg=name)
    for state in (whole, resumed):
        assert "objects" in state["infos"]["warp_touch"]["resume"]
    torch.testing.assert_close(resumed["infos"]["warp_touch"]["resume"]["objects"]["model"],
                               whole["infos"]["warp_touch"]["resume"]["objects"]["model"])
    env = TouchEnv([load_object(n) for n in ("box", "cylinder", "sphere", "disc", "flat_box")], 2, seed=0,
                   config=TouchConfig(max_steps=3))
    vec = ExplorerVecEnv(env, "BFTRM", RewardConfig(terms="TMB"), seed=0)
    seen = set(env.model.object_index.numpy().tolist())
    agent = RandomExplorer(env, seed=0)
    for _ in range(40):
        vec.step(torch.as_tensor(agent.act()))
        seen |= set(env.model.object_index.numpy().tolist())
    assert seen == {0, 1, 2, 3, 4}
    env.close()


def test_dagger_states_are_driven_by_the_actor_and_labelled_by_the_explorer():
    """collect_demonstrations with an actor: the worlds take the actor's sampled actions (an actor
    that all but always picks one action moves the worlds as that action does) and every state
    is labelled with the explorer's action there (a grid search kept along the same trajectory
    in a second env of the same seed)."""
    from warp_touch.explorers import UP

    envs = [TouchEnv([load_object("box"), load_object("cylinder")], 2, seed=4) for _ in range(2)]
    vecs = [ExplorerVecEnv(env, "BFTRM", RewardConfig(terms="TB")) for env in envs]
    obs = vecs[0].get_observations()["policy"]
    cfg = {k: v for k, v in train_config()["actor"].items() if k != "class_name"}
    actor = MLPModel(TensorDict({"policy": obs[:1]}, batch_size=[1]), {"actor": ["policy"]}, "actor", 12, **cfg)
    with torch.no_grad():
        actor.mlp[-1].weight.zero_()
        actor.mlp[-1].bias.fill_(-50.0)
        actor.mlp[-1].bias[UP] = 50.0
    observations, labels = collect_demonstrations(vecs[0], GridExplorer(envs[0]), 3, actor=actor, seed=1)
    grid, expected = GridExplorer(envs[1]), []
    for _ in range(3):
        expected.append(torch.as_tensor(grid.act(), dtype=torch.int64))
        _obs, _r, done, _x = vecs[1].step(torch.full((2,), UP))
        grid.reset(done.bool().numpy())
    torch.testing.assert_close(labels, torch.cat(expected))
    np.testing.assert_array_equal(envs[0].state.wrist.numpy(), envs[1].state.wrist.numpy())
    assert observations.shape == (6, obs.shape[1])
    for env in envs:
        env.close()


def test_a_warm_start_from_the_teacher_with_dagger_rounds_trains(tmp_path, capsys):
    """--demo-explorer teacher --dagger-rounds K: the warm start clones the information teacher,
    then K rounds of the policy's own states labelled by it; the checkpoint records both;
    DAgger rounds without a warm start are refused."""
    train = _train_module()
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--worlds", "2", "--iterations", "1", "--steps-per-env", "2",
                       "--rewards", "TMB", "--objects", "box,cylinder", "--demo-steps", "3", "--demo-explorer", "teacher",
                       "--dagger-rounds", "2"]) == 0
    printed = capsys.readouterr().out
    assert "cloned 6 teacher actions" in printed and "DAgger round 2" in printed and "18 cloned" in printed
    info = torch.load(out / "explorer.pt", weights_only=True)["infos"]["warp_touch"]
    assert info["demo_explorer"] == "teacher" and info["dagger_rounds"] == 2
    with pytest.raises(InputError, match="--dagger-rounds follow the warm start"):
        train.main(["--out", str(tmp_path / "x"), "--demo-steps", "0", "--dagger-rounds", "1"])
