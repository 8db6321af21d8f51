"""Train the explorer policy with rsl-rl PPO on the touch env (paper, Sec. Explorer Policy).

    python train/train_explorer.py --out runs/tmb --rewards TMB --iterations 200

Worlds explore the training primitives (random poses, auto-reset; with ``--holder`` the holding
hand grasps each object at every reset and the explorer works around it); the state is ``--obs``
(default BFTRM) and the reward variant ``--rewards`` (default TMBP; TMB, TB, TM are the paper's
ablations). Writes ``OUT/explorer.pt`` (the checkpoint ``warp-touch explore --explorer policy
--policy OUT/explorer.pt`` runs), rsl-rl's TensorBoard logs and checkpoints under ``OUT/``,
``OUT/curve.json`` (mean reward and reward terms per iteration) and ``OUT/curve.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from warp_touch.cli import OneLineParser, add_holder_args, int_at_least
from warp_touch.errors import InputError
from warp_touch.io import atomic_write
from warp_touch.observations import check_terms
from warp_touch.rewards import FAST_POSE, RewardConfig

DEFAULT_OBJECTS = "box,cube,flat_box,cylinder,disc,sphere"


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output folder (checkpoints, logs, curve)")
    p.add_argument("--objects", default=DEFAULT_OBJECTS, help="comma-separated training objects (primitive names or mesh paths)")
    p.add_argument("--random-primitives", type=int_at_least(0), default=0, metavar="N",
                   help="add N random primitives (cuboids, cylinders, spheres, seeded by --seed) to the objects")
    p.add_argument("--generated-shapes", type=int_at_least(0), default=0, metavar="N",
                   help="add N generated shapes (unions, handles, notches, deformed; warp_touch.shapes, seeded by --seed)")
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per PPO iteration")
    p.add_argument("--rewards", default="TMBP", help="reward variant: T plus any of M, B, P, D (D: the pose gain every C steps)")
    p.add_argument("--obs", default="BFTRM", help="state terms: letters of B, F, T, R, M (and beyond the paper A, the last action, and E, "
                        "features of the pose estimate)")
    p.add_argument("--estimate-every", type=int_at_least(1), default=10, metavar="N",
                   help="with the E state term: refresh the pose estimate's features every N steps (warp_touch.belief)")
    p.add_argument("--rnn", choices=("gru", "lstm"), default=None,
                   help="recurrent actor and critic (rsl-rl RNNModel, 64 units before the MLP); needs --demo-steps 0")
    p.add_argument("--pose-every", type=int, default=50, help="C: pose feedback (P) or pose gain (D) every C steps of an episode")
    p.add_argument("--pose-fast", action="store_true",
                   help="estimate the pose reward with warp_touch.rewards.FAST_POSE (2.5 to 4 times cheaper, docs/train.md)")
    p.add_argument("--max-steps", type=int, default=400, help="episode horizon")
    p.add_argument("--exact-queries", action="store_true",
                   help="exact mesh queries near the surface in the simulator (default: the grid alone, faster; docs/sim.md)")
    p.add_argument("--demo-steps", type=int, default=64,
                   help="warm start: steps of grid-search demonstrations per world to clone before PPO (0: none)")
    p.add_argument("--demo-explorer", choices=("grid", "teacher"), default="grid",
                   help="who demonstrates the warm start: the grid search, or the privileged information teacher "
                        "(warp_touch.teacher: the action that constrains the true pose the most)")
    p.add_argument("--dagger-rounds", type=int_at_least(0), default=0, metavar="K",
                   help="after the warm start, K rounds of --demo-steps steps driven by the policy and labelled by the "
                        "--demo-explorer, each cloned with all the labelled states so far (DAgger)")
    p.add_argument("--alpha", type=float, default=RewardConfig.alpha, help="touch reward per touching finger")
    p.add_argument("--beta", type=float, default=RewardConfig.beta, help="weight of the curiosity bonus")
    p.add_argument("--gamma", type=float, default=RewardConfig.gamma, help="weight of the pose feedback")
    add_holder_args(p, default="none")  # training around the holder costs 2.3 to 4.8x the time (docs/train.md)
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0"')
    p.add_argument("--save-interval", type=int_at_least(1), default=50, metavar="N",
                   help="write OUT/model_<it>.pt every N iterations (each a loadable policy and a resume point)")
    p.add_argument("--resume", default=None, metavar="CKPT",
                   help="continue from a checkpoint of this script (OUT/model_<it>.pt or explorer.pt) trained with the "
                        "same settings: --iterations more PPO iterations, continuing exactly where it stopped")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from the actor, critic and optimiser of a checkpoint of this script with the same --obs "
                        "and actor, trained with any reward, horizon or objects (fine-tuning; no warm start)")
    return p.parse_args(argv)


def _plot(curve: dict, path: Path) -> None:
    from warp_touch.plotting import plt, save_figure

    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    it = np.arange(len(curve["reward"]))
    ax.plot(it, curve["reward"], color="k", lw=2.0, label="reward per step")
    for key, values in curve.items():
        if key.startswith("/reward/"):
            ax.plot(it, values, lw=1.0, label=key.removeprefix("/reward/"))
    ax.set_xlabel("PPO iteration")
    ax.set_ylabel("mean per world and step")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def training_objects(names: str, random_primitives: int, seed: int, generated_shapes: int = 0) -> list:
    """The objects named in the comma-separated ``names`` (primitive names, mesh paths or YCB ids,
    see ``load_object``), then ``random_primitives`` random primitives and ``generated_shapes``
    generated shapes (``warp_touch.shapes.random_shape``), both drawn with ``seed``."""
    from warp_touch.objects import load_object, random_primitive
    from warp_touch.shapes import random_shape

    objects = [load_object(name.strip()) for name in names.split(",") if name.strip()]
    rng = np.random.default_rng(seed)
    objects += [random_primitive(rng) for _ in range(random_primitives)]
    objects += [random_shape(rng) for _ in range(generated_shapes)]
    if not objects:
        raise InputError("no training objects: pass --objects, --random-primitives N or --generated-shapes N")
    return objects


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch
    import warp as wp
    from warp_touch.env import TouchConfig, TouchEnv
    from warp_touch.explore import holder_config
    from warp_touch.explorers import GridExplorer
    from warp_touch.teacher import InformationTeacher
    from warp_touch.rl import ExplorerRunner, ExplorerVecEnv, behaviour_clone, collect_demonstrations, read_checkpoint, train_config

    if args.worlds < 1 or args.iterations < 1 or args.steps_per_env < 2 or args.demo_steps < 0:
        raise InputError("--worlds and --iterations must be at least 1, --steps-per-env at least 2, --demo-steps at least 0")
    if args.dagger_rounds and not args.demo_steps:
        raise InputError("--dagger-rounds follow the warm start: pass --demo-steps above 0")
    if args.rnn and args.demo_steps:
        raise InputError("--rnn trains from scratch: pass --demo-steps 0 (the warm start clones a memoryless actor)")
    reward = RewardConfig(terms=args.rewards, pose_every=args.pose_every, alpha=args.alpha, beta=args.beta, gamma=args.gamma)
    check_terms(args.obs)
    holder = holder_config(args.holder, args.holder_policy)
    if args.resume is not None and args.init is not None:
        raise InputError("--resume and --init exclude each other: resume a training, or start a new one from a checkpoint")
    for ckpt in (args.resume, args.init):
        if ckpt is not None:
            read_checkpoint(ckpt)  # a missing or unreadable checkpoint fails before any work
    objects = training_objects(args.objects, args.random_primitives, args.seed, args.generated_shapes)
    if len(objects) > args.worlds and holder is not None:  # the holder's worlds keep the objects they were built with
        raise InputError(f"{len(objects)} training objects for --worlds {args.worlds} with a holder: each world would "
                         f"train on one object throughout and {len(objects) - args.worlds} would never be seen; pass "
                         f"--worlds {len(objects)} or more, or fewer objects")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file: pass a folder for the checkpoints, logs and curve")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    config = TouchConfig(max_steps=args.max_steps, exact_queries=args.exact_queries)
    env = TouchEnv(objects, args.worlds, config=config, seed=args.seed, device=args.device, holder=holder)
    try:
        vec = ExplorerVecEnv(env, args.obs, reward, seed=args.seed, pose_config=FAST_POSE if args.pose_fast else None,
                             estimate_every=args.estimate_every)
        cfg = train_config(num_steps_per_env=args.steps_per_env, rnn=args.rnn, save_interval=args.save_interval)
        device = str(wp.device_to_torch(env.device))
        info = {"obs_terms": args.obs, "estimate_every": args.estimate_every if "E" in args.obs else None,
                "actor": cfg["actor"], "reward": dataclasses.asdict(reward),
                "touch": dataclasses.asdict(env.config), "objects": [o.name for o in objects], "num_worlds": args.worlds,
                "pose_fast": args.pose_fast,
                "holder": None if holder is None else {"mode": holder.mode, "policy": args.holder_policy},
                "seed": args.seed, "demo_steps": args.demo_steps, "demo_explorer": args.demo_explorer,
                "dagger_rounds": args.dagger_rounds,
                "clone_accuracy": None, "init": args.init}
        if vec.deck_rng is not None:
            print(f"{len(objects)} objects for {args.worlds} worlds: each new episode takes the next object of a shuffled deck")
        runner = ExplorerRunner(vec, cfg, info, log_dir=str(out), device=device)
        if args.resume is not None:
            done = runner.resume(args.resume)
            print(f"resumed from {args.resume} after {done} iterations")
        elif args.init is not None:
            runner.init_from(args.init)
            print(f"started from the models and optimiser of {args.init}")
        elif args.demo_steps:
            demonstrator = GridExplorer(env) if args.demo_explorer == "grid" else InformationTeacher(env)
            t = time.perf_counter()
            obs, actions = collect_demonstrations(vec, demonstrator, args.demo_steps)
            info["clone_accuracy"] = behaviour_clone(runner.alg.actor, obs, actions, seed=args.seed)
            print(f"warm start: cloned {len(actions)} {args.demo_explorer} actions ({time.perf_counter() - t:.0f} s), "
                  f"{100 * info['clone_accuracy']:.0f} % reproduced")
            for k in range(1, args.dagger_rounds + 1):
                t = time.perf_counter()
                more_obs, more_actions = collect_demonstrations(vec, demonstrator, args.demo_steps, actor=runner.alg.actor,
                                                                seed=args.seed + k)
                obs, actions = torch.cat([obs, more_obs]), torch.cat([actions, more_actions])
                info["clone_accuracy"] = behaviour_clone(runner.alg.actor, obs, actions, seed=args.seed + k)
                print(f"DAgger round {k}: the policy drove, {len(more_actions)} states labelled "
                      f"({time.perf_counter() - t:.0f} s), {len(actions)} cloned, {100 * info['clone_accuracy']:.0f} % reproduced")
            vec.step_log.clear()
        start = time.perf_counter()
        runner.learn(args.iterations)
        seconds = time.perf_counter() - start
        runner.save(str(out / "explorer.pt"))
    finally:
        env.close()
    per_iter = [vec.step_log[i : i + args.steps_per_env] for i in range(0, len(vec.step_log), args.steps_per_env)]
    keys = dict.fromkeys(k for it in per_iter for step in it for k in step)
    curve = {k: [float(np.mean([s[k] for s in it if k in s])) for it in per_iter] for k in keys}
    atomic_write(out / "curve.json", lambda tmp: Path(tmp).write_text(json.dumps(curve)))
    _plot(curve, out / "curve.png")
    steps = args.iterations * args.steps_per_env * args.worlds
    print(f"trained {args.iterations} iterations on {len(objects)} objects x {args.worlds} worlds in {seconds:.0f} s "
          f"({steps / seconds:.0f} env steps per second, PPO updates included) -> {out / 'explorer.pt'}, {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InputError as e:
        print(f"train_explorer: error: {e}", file=sys.stderr)
        sys.exit(2)
