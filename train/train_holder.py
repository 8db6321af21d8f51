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

Writes (atomically) ``OUT/holder_bc.pt`` (behaviour cloning only), ``OUT/holder_dagger.pt`` (after
the last DAgger round; the policy ``--holder policy --holder-policy`` runs), ``OUT/demonstrations.npz``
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
    r = env.holder_report
    stable = r["stable"]
    return obs, act, score, {"stable": float(stable.mean()), "steps": float(r["steps"][stable].mean()) if stable.any() else None,
                      "epsilon": float(r["epsilon"][stable].mean()) if stable.any() else None}


def fit(policy, obs: np.ndarray, target: np.ndarray, epochs: int, generator: torch.Generator, lr: float = 1e-3,
        batch_size: int = 256) -> list[float]:
    """Cross-entropy fit of ``policy``'s logits on ``obs`` to ``target``: the expert's actions (n,)
    int, or a distribution over the actions per state (n, NUM_ACTIONS) (``soft_targets``) (Adam,
    batches of about ``batch_size``); the input normalisation is reset to these observations.
    Returns the mean loss of each epoch."""
    x = torch.as_tensor(obs)
    y = torch.as_tensor(target, dtype=torch.int64 if np.ndim(target) == 1 else torch.float32)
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
    try:
        return _train(args, hidden)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _train(args, hidden) -> int:
    from warp_touch.env import TouchConfig, TouchEnv
    from warp_touch.holder import HolderConfig
    from warp_touch.holder_policy import HolderPolicy, save_holder_policy

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the MLP is small: one thread fits it fastest, and leaves the cores to the simulation
    torch.set_num_threads(1)
    objects = training_objects(args.primitives, args.shapes, args.seed)
    if not objects:
        raise InputError("no training objects: pass --primitives or --shapes above 0")
    with torch.random.fork_rng():  # a seeded initialisation that leaves torch's global generator alone
        torch.manual_seed(args.seed)
        policy = HolderPolicy(hidden)
    generator = torch.Generator().manual_seed(args.seed)
    config = HolderConfig(mode="policy", policy=policy, adjust_steps=args.adjust_steps, rounds=args.rounds, max_poses=1)
    env = TouchEnv(objects, len(objects), TouchConfig(), seed=args.seed, device=args.device, holder=config)
    info = {"seed": args.seed, "objects": {"primitives": args.primitives, "shapes": args.shapes},
            "adjust_steps": args.adjust_steps, "rounds": args.rounds, "target": args.target}
    if args.target == "soft":
        info["temperature"] = args.temperature
    curve = {"loss": [], "collections": []}
    data_obs, data_act, data_score = [], [], []
    t0 = time.perf_counter()
    schedule = [("demonstrations", 1.0)] * args.demo_collections + [(f"dagger {k}", 0.5 ** k) for k in range(1, args.dagger_rounds + 1)]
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
    _plot(curve, out / "curve.png")
    env.close()
    print(f"done in {time.perf_counter() - t0:.0f} s: {out / 'holder_bc.pt'}, {out / 'holder_dagger.pt'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
