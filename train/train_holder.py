"""Train the holder's grasp policy by imitation: behaviour cloning on the scripted expert's
demonstrations, then DAgger rounds (paper, "Holding Policy"; ``docs/holder.md``).

    python train/train_holder.py --out runs/holder

The objects are random primitives and generated shapes (``warp_touch.objects.random_primitive``,
``warp_touch.shapes.random_shape``, seeded by ``--seed``), never the YCB meshes; world w holds
object w. Every collection is one holding adjustment of every world (a new random object pose
each, one pose per attempt): with the expert acting for the demonstrations, then in DAgger round k
with the policy acting and the expert's action taken instead with probability 0.5^k; the expert
labels every state in which an action is chosen, with its action and its score of all 12
actions (``Holder.expert_outcomes``). The policy (``warp_touch.holder_policy``, 44 -> 12 logits) is
fitted by cross-entropy on all the labelled states so far after each collection, against the
expert's action (``--target argmax``) or against a distribution over the actions from its
scores (``--target soft``, ``holder_policy.soft_targets``: a softmax of the valid actions' scores
at ``--temperature`` times the state's spread of scores, the actions the expert excludes 0).

Then ``--self-rounds`` rounds of self-imitation on the stable outcome (reward-filtered behaviour
cloning): a collection in which the policy acts alone, each action drawn from its softmax at
``--self-temperature`` (``Holder.temperature``, the Holder's seeded generator) and no expert
lookahead runs; the (observation, action taken) pairs of every start that ended in a stable
grasp are kept (``stable_pairs``), added to those of the earlier rounds, and the policy is fitted
on them together with the expert-labelled states (concatenated), continuing from its weights.
``--init CKPT --demonstrations NPZ`` starts this stage from a trained policy and the labelled
states of an earlier training (its ``demonstrations.npz``) without the expert's collections.

Writes (atomically) ``OUT/holder_bc.pt`` (behaviour cloning only), ``OUT/holder_dagger.pt`` (after
the last DAgger round; the policy ``--holder policy --holder-policy`` runs), ``OUT/holder_self.pt``
(after each self-imitation round, with ``--self-rounds``), ``OUT/demonstrations.npz``
(all labelled states: "observations" (n, 44) float32, "actions" (n,) the expert's, "scores"
(n, 12) float32 its scores of the 12 actions, -inf where it excludes one), ``OUT/curve.json`` (loss per epoch, and per collection its stable-grasp
rate, steps and wall time) and ``OUT/curve.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from warp_touch.cli import OneLineParser, int_at_least
from warp_touch.errors import InputError
from warp_touch.holder_policy import NUM_ACTIONS, OBS_SIZE, SOFT_TEMPERATURE, soft_targets

TARGETS = ("argmax", "soft")
from warp_touch.io import atomic_write, atomic_write_text


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output folder (policies, demonstrations, curve)")
    p.add_argument("--primitives", type=int_at_least(0), default=16, help="random primitives among the objects")
    p.add_argument("--shapes", type=int_at_least(0), default=16, help="generated shapes among the objects")
    p.add_argument("--demo-collections", type=int_at_least(1), default=2,
                   help="holding adjustments of every world with the expert acting, for behaviour cloning")
    p.add_argument("--dagger-rounds", type=int_at_least(0), default=3)
    p.add_argument("--epochs", type=int_at_least(1), default=200, help="epochs over all labelled states after each collection")
    p.add_argument("--hidden", default="64,64", help="hidden layer widths")
    p.add_argument("--adjust-steps", type=int_at_least(1), default=12, help="holder actions per start (HolderConfig.adjust_steps)")
    p.add_argument("--rounds", type=int_at_least(1), default=3, help="starts per object pose (HolderConfig.rounds)")
    p.add_argument("--target", choices=TARGETS, default="argmax",
                   help="fit the expert's action (argmax) or a distribution from its scores of all actions (soft)")
    p.add_argument("--temperature", type=float, default=SOFT_TEMPERATURE,
                   help="--target soft: the softmax temperature as a fraction of each state's spread of scores")
    p.add_argument("--self-rounds", type=int_at_least(0), default=0,
                   help="self-imitation rounds after DAgger: fit the policy's own actions of the starts that ended stable")
    p.add_argument("--self-temperature", type=float, default=1.0,
                   help="self-imitation collections: the policy's actions drawn from its softmax at this temperature")
    p.add_argument("--init", default=None,
                   help="start the self-imitation rounds from this policy file, skipping the expert's collections")
    p.add_argument("--demonstrations", default=None,
                   help="with --init: an earlier training's demonstrations.npz, the expert-labelled states to fit beside")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0"')
    return p.parse_args(argv)


def training_objects(primitives: int, shapes: int, seed: int) -> list:
    """``primitives`` random primitives then ``shapes`` generated shapes, seeded by ``seed``."""
    from warp_touch.objects import random_primitive
    from warp_touch.shapes import random_shape

    rng = np.random.default_rng(seed)
    return [random_primitive(rng) for _ in range(primitives)] + [random_shape(rng) for _ in range(shapes)]


def collect(env, share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One holding adjustment of every world of ``env`` (a holder in mode "policy") with the
    expert's action taken with probability ``share``; returns the labelled states (observations
    (n, OBS_SIZE), the expert's actions (n,), its scores (n, NUM_ACTIONS) float32) and the
    adjustment's outcome."""
    h = env.holder
    h.record, h.expert_share = [], share
    env.reset()
    record, h.record, h.expert_share = h.record, None, 0.0
    obs = np.concatenate([o for o, _, _ in record]) if record else np.zeros((0, OBS_SIZE), np.float32)
    act = np.concatenate([a for _, a, _ in record]) if record else np.zeros(0, np.int64)
    score = np.concatenate([c for _, _, c in record]).astype(np.float32) if record else np.zeros((0, NUM_ACTIONS), np.float32)
    return obs, act, score, _outcome(env)


def stable_pairs(trace: list, stable: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (observation, action taken) pairs of the starts that ended stable: ``trace`` the
    Holder's (env worlds (n,), start counts (n,), observations (n, OBS_SIZE), actions (n,)) per
    chosen step (``Holder.trace``), ``stable`` (W,) bool and ``starts`` (W,) the adjustment's
    outcome per env world ("stable", "rounds": the start that held is the last one). Returns
    observations (m, OBS_SIZE) float32 and actions (m,) int64, in the trace's order."""
    if not trace:
        return np.zeros((0, OBS_SIZE), np.float32), np.zeros(0, np.int64)
    world, start, obs, act = (np.concatenate([t[k] for t in trace]) for k in range(4))
    keep = stable[world] & (start == starts[world])
    return obs[keep].astype(np.float32), act[keep].astype(np.int64)


def _outcome(env) -> dict:
    """The last holding adjustment's stable share, and mean steps and epsilon of the stable grasps."""
    r = env.holder_report
    stable = r["stable"]
    return {"stable": float(stable.mean()), "steps": float(r["steps"][stable].mean()) if stable.any() else None,
            "epsilon": float(r["epsilon"][stable].mean()) if stable.any() else None}


def collect_stable(env, temperature: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """One holding adjustment of every world of ``env`` (a holder in mode "policy") with the
    policy's actions drawn at ``temperature`` and no expert; returns the pairs of its starts that
    ended stable (``stable_pairs``: observations (m, OBS_SIZE), actions (m,)) and its outcome."""
    h = env.holder
    h.trace, h.temperature = [], temperature
    env.reset()
    trace, h.trace, h.temperature = h.trace, None, 0.0
    obs, act = stable_pairs(trace, env.holder_report["stable"], env.holder_report["rounds"])
    return obs, act, _outcome(env)


def load_demonstrations(path, soft: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Observations (n, OBS_SIZE), the expert's actions (n,) and, with ``soft``, its scores (n,
    NUM_ACTIONS) of a ``demonstrations.npz``; InputError, one line, for a file that is not one."""
    try:
        with np.load(path) as d:
            obs, act = d["observations"].astype(np.float32), d["actions"].astype(np.int64)
            score = d["scores"].astype(np.float32) if soft else None
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"--demonstrations {path}: not a demonstrations.npz with observations, actions"
                         f"{' and scores' if soft else ''} ({type(e).__name__}): pass one written by train/train_holder.py") from None
    if obs.ndim != 2 or obs.shape[1] != OBS_SIZE or len(act) != len(obs) or (soft and score.shape != (len(obs), NUM_ACTIONS)):
        raise InputError(f"--demonstrations {path}: observations {obs.shape} and actions {act.shape} are not the "
                         f"holder's (n, {OBS_SIZE}) and (n,): pass one written by this version of train/train_holder.py")
    return obs, act, score


def fit(policy, obs: np.ndarray, target: np.ndarray, epochs: int, generator: torch.Generator, lr: float = 1e-3,
        batch_size: int = 256, normalise: bool = True) -> list[float]:
    """Cross-entropy fit of ``policy``'s logits on ``obs`` to ``target``: the expert's actions (n,)
    int, or a distribution over the actions per state (n, NUM_ACTIONS) (``soft_targets``) (Adam,
    batches of about ``batch_size``); the input normalisation is reset to these observations
    unless ``normalise`` is False (fine-tuning: the weights keep the inputs they were fitted on).
    Returns the mean loss of each epoch."""
    x = torch.as_tensor(obs)
    y = torch.as_tensor(target, dtype=torch.int64 if np.ndim(target) == 1 else torch.float32)
    if normalise:
        policy.set_normalisation(x)
    optimizer = torch.optim.Adam(policy.net.parameters(), lr=lr)
    policy.train()
    losses = []
    for _ in range(epochs):
        total = 0.0
        # batches of equal size: a last batch of a few states would take as large an Adam step
        # as a full one (measured: it held the demonstrations' loss at 2.0 instead of 1.55)
        for idx in torch.randperm(len(y), generator=generator).chunk(max(1, round(len(y) / batch_size))):
            loss = torch.nn.functional.cross_entropy(policy(x[idx]), y[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(y))
    policy.eval()
    return losses


def _plot(curve: dict, path: Path) -> None:
    from warp_touch.plotting import plt, save_figure

    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    loss = np.asarray(curve["loss"])
    ax.plot(np.arange(1, len(loss) + 1), loss, color="k", lw=1.5)
    for c in curve["collections"][:-1]:
        if "epochs_before_next" in c:
            ax.axvline(c["epochs_before_next"], color="0.7", lw=0.8, ls="--")
    ax.set_xlabel("epoch (dashed: new labelled states aggregated)")
    ax.set_ylabel("cross-entropy on the labelled states")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    try:
        args = parse_args(argv)
        hidden = tuple(int(h) for h in args.hidden.split(","))
        if not hidden or min(hidden) < 1:
            raise ValueError
    except ValueError:
        print(f"error: --hidden {args.hidden!r} is not a comma-separated list of positive widths, e.g. 64,64", file=sys.stderr)
        return 2
    if not np.isfinite(args.temperature) or args.temperature <= 0:
        print(f"error: --temperature {args.temperature} is not a positive number, e.g. {SOFT_TEMPERATURE}", file=sys.stderr)
        return 2
    if not np.isfinite(args.self_temperature) or args.self_temperature <= 0:
        print(f"error: --self-temperature {args.self_temperature} is not a positive number, e.g. 1", file=sys.stderr)
        return 2
    if (args.init is None) != (args.demonstrations is None):
        print("error: --init and --demonstrations go together: the policy to start from and the expert-labelled "
              "states to fit beside", file=sys.stderr)
        return 2
    if args.init is not None and args.self_rounds == 0:
        print("error: --init starts the self-imitation rounds: pass --self-rounds 1 or more", file=sys.stderr)
        return 2
    try:
        return _train(args, hidden)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _train(args, hidden) -> int:
    from warp_touch.env import TouchConfig, TouchEnv
    from warp_touch.holder import HolderConfig
    from warp_touch.holder_policy import HolderPolicy, load_holder_policy, save_holder_policy

    objects = training_objects(args.primitives, args.shapes, args.seed)
    if not objects:
        raise InputError("no training objects: pass --primitives or --shapes above 0")
    if args.init is not None:
        policy = load_holder_policy(args.init)
        demo_obs, demo_act, demo_score = load_demonstrations(args.demonstrations, args.target == "soft")
    else:
        with torch.random.fork_rng():  # a seeded initialisation that leaves torch's global generator alone
            torch.manual_seed(args.seed)
            policy = HolderPolicy(hidden)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the MLP is small: one thread fits it fastest, and leaves the cores to the simulation
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(args.seed)
    config = HolderConfig(mode="policy", policy=policy, adjust_steps=args.adjust_steps, rounds=args.rounds, max_poses=1)
    env = TouchEnv(objects, len(objects), TouchConfig(), seed=args.seed, device=args.device, holder=config)
    info = {"seed": args.seed, "objects": {"primitives": args.primitives, "shapes": args.shapes},
            "adjust_steps": args.adjust_steps, "rounds": args.rounds, "target": args.target}
    if args.target == "soft":
        info["temperature"] = args.temperature
    if args.self_rounds:
        info.update({"self_rounds": args.self_rounds, "self_temperature": args.self_temperature, "init": args.init})
    curve = {"loss": [], "collections": []}
    data_obs, data_act, data_score = [], [], []
    t0 = time.perf_counter()
    schedule = [("demonstrations", 1.0)] * args.demo_collections + [(f"dagger {k}", 0.5 ** k) for k in range(1, args.dagger_rounds + 1)]
    if args.init is not None:
        schedule = []  # the expert's labelled states come from --demonstrations
    for i, (name, share) in enumerate(schedule):
        t = time.perf_counter()
        obs, act, score, outcome = collect(env, share)
        data_obs.append(obs)
        data_act.append(act)
        data_score.append(score)
        n = sum(len(a) for a in data_act)
        print(f"[{time.perf_counter() - t0:7.0f} s] {name}: expert share {share:.3f}, stable {outcome['stable']:.2f}, "
              f"{len(act)} states labelled ({n} in all), {time.perf_counter() - t:.0f} s", flush=True)
        curve["collections"].append({"name": name, "expert_share": share, **outcome, "states": int(len(act)),
                                     "seconds": time.perf_counter() - t})
        if i + 1 < args.demo_collections:
            continue  # behaviour cloning fits all demonstrations at once
        obs_all, act_all, score_all = np.concatenate(data_obs), np.concatenate(data_act), np.concatenate(data_score)
        target = act_all if args.target == "argmax" else soft_targets(score_all, args.temperature)
        losses = fit(policy, obs_all, target, args.epochs, generator)
        curve["loss"] += losses
        curve["collections"][-1]["epochs_before_next"] = len(curve["loss"])
        with torch.no_grad():
            agree = float((policy.act(obs_all) == act_all).mean())
        print(f"[{time.perf_counter() - t0:7.0f} s]   fit: loss {losses[0]:.3f} -> {losses[-1]:.3f}, "
              f"agrees with the expert on {agree:.2f} of the labelled states", flush=True)
        meta = {**info, "trained_on": name, "states": n, "seconds": time.perf_counter() - t0, "agreement": agree}
        if name == "demonstrations":
            save_holder_policy(out / "holder_bc.pt", policy, meta)
        if i + 1 == len(schedule) or name != "demonstrations":
            save_holder_policy(out / "holder_dagger.pt", policy, meta)
        atomic_write(out / "demonstrations.npz",
                     lambda tmp: np.savez_compressed(tmp, observations=obs_all, actions=act_all, scores=score_all))
        curve["seconds"] = time.perf_counter() - t0
        atomic_write_text(out / "curve.json", json.dumps(curve, indent=1))
    if schedule:
        demo_obs, demo_act, demo_score = obs_all, act_all, score_all
    expert_target = demo_act if args.target == "argmax" else soft_targets(demo_score, args.temperature)
    self_obs, self_act = [], []
    for k in range(1, args.self_rounds + 1):
        t = time.perf_counter()
        obs, act, outcome = collect_stable(env, args.self_temperature)
        self_obs.append(obs)
        self_act.append(act)
        kept_obs, kept_act = np.concatenate(self_obs), np.concatenate(self_act)
        steps = "-" if outcome["steps"] is None else f"{outcome['steps']:.2f}"
        print(f"[{time.perf_counter() - t0:7.0f} s] self {k}: temperature {args.self_temperature:g}, stable "
              f"{outcome['stable']:.2f}, mean steps {steps}, {len(act)} states kept ({len(kept_act)} in all), "
              f"{time.perf_counter() - t:.0f} s", flush=True)
        curve["collections"].append({"name": f"self {k}", "temperature": args.self_temperature, **outcome,
                                     "states": int(len(act)), "seconds": time.perf_counter() - t})
        own = kept_act if args.target == "argmax" else np.eye(NUM_ACTIONS, dtype=np.float32)[kept_act]
        losses = fit(policy, np.concatenate([demo_obs, kept_obs]), np.concatenate([expert_target, own]), args.epochs, generator,
                     normalise=False)
        curve["loss"] += losses
        curve["collections"][-1]["epochs_before_next"] = len(curve["loss"])
        print(f"[{time.perf_counter() - t0:7.0f} s]   fit on {len(demo_act)} expert-labelled and {len(kept_act)} own "
              f"states: loss {losses[0]:.3f} -> {losses[-1]:.3f}", flush=True)
        save_holder_policy(out / "holder_self.pt", policy, {**info, "trained_on": f"self {k}", "states": int(len(demo_act) + len(kept_act)),
                                                           "seconds": time.perf_counter() - t0})
        curve["seconds"] = time.perf_counter() - t0
        atomic_write_text(out / "curve.json", json.dumps(curve, indent=1))
    _plot(curve, out / "curve.png")
    env.close()
    written = ([out / "holder_bc.pt", out / "holder_dagger.pt"] if schedule else []) + ([out / "holder_self.pt"] if args.self_rounds else [])
    print(f"done in {time.perf_counter() - t0:.0f} s: {', '.join(map(str, written))}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
