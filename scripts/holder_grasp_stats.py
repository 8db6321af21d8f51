"""The holders' share of stable grasps on random primitives and generated shapes, and exploration
steps per second with the holder against without it (same objects, worlds, seed and actions, in
the same run).

Usage: python scripts/holder_grasp_stats.py [--worlds W] [--objects N] [--seed S] [--thumb-rotator R|none]
                                            [--holders scripted,naive,NAME=POLICY.pt,...] [--max-poses P]
                                            [--cone-deg D]
                                            [--bench-steps N] [--repeats K]
Prints one line per object family and holder (each holder on the same objects, worlds and seed):
attempts, stable share, mean epsilon and mean holder actions (steps) of the stable grasps, object
poses given up on (resets) and starts (rounds) per attempt, and the wall time of the holding
adjustment; ``NAME=PATH`` is mode "policy" with that policy file. With --bench-steps (the first
holder), the random-action steps per second of the same worlds without and with the holder (K
alternated repeats, the median) and their ratio.
"""

import argparse
import time

import numpy as np

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.holder import HolderConfig
from warp_touch.objects import random_primitive
from warp_touch.shapes import random_shape


def steps_per_second(env: TouchEnv, steps: int, seed: int) -> float:
    """World steps per second of ``steps`` random actions; with a holder only the worlds that
    hold act (the others skip), so only theirs count."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 12, (steps, env.num_worlds))
    acting = env.num_worlds if env.holder is None else int(env.model.holder_geometry.active.numpy().sum())
    t = time.perf_counter()
    for a in actions:
        env.step(a, auto_reset=False)
    return steps * acting / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=int, default=16)
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thumb-rotator", default="0")
    ap.add_argument("--holders", default="scripted")
    ap.add_argument("--max-poses", type=int, default=HolderConfig.max_poses)
    ap.add_argument("--cone-deg", type=float, default=HolderConfig.cone_deg)
    ap.add_argument("--bench-steps", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rotator = None if args.thumb_rotator == "none" else float(args.thumb_rotator)
    common = {"thumb_rotator": rotator, "max_poses": args.max_poses, "cone_deg": args.cone_deg}
    holders = {}
    for item in args.holders.split(","):
        name, _, path = item.partition("=")
        holders[name] = HolderConfig(mode="policy", policy=path, **common) if path else HolderConfig(mode=name, **common)
    rng = np.random.default_rng(args.seed)
    families = {
        "primitives": [random_primitive(rng) for _ in range(args.objects)],
        "generated shapes": [random_shape(rng) for _ in range(args.objects)],
    }
    for name, objects in families.items():
        for k, (holder_name, holder) in enumerate(holders.items()):
            report(f"{name}, {holder_name}", objects, holder, args, bench=bool(args.bench_steps) and k == 0)


def report(label: str, objects: list, holder: HolderConfig, args, bench: bool) -> None:
    """One line of the holding adjustment's outcome on ``objects``; with ``bench`` the steps per
    second without and with the holder."""
    env = TouchEnv(objects, args.worlds, TouchConfig(), seed=args.seed, device="cpu", holder=holder)
    t = time.perf_counter()
    env.reset()
    wall = time.perf_counter() - t
    r = env.holder_report
    ok = r["stable"]
    print(f"{label}: {args.worlds} attempts on {len(objects)} objects, stable {ok.mean():.0%}, "
          f"mean epsilon {r['epsilon'][ok].mean():.4f}, mean steps {r['steps'][ok].mean():.2f}, "
          f"resets/attempt {r['resets'].mean():.2f}, rounds/attempt {r['rounds'].mean():.2f}, "
          f"holding adjustment {wall:.1f} s", flush=True)
    if bench:
        plain = TouchEnv(objects, args.worlds, TouchConfig(), seed=args.seed, device="cpu")
        plain.reset()
        rates = {"without": [], "with": []}
        for k in range(args.repeats):
            rates["without"].append(steps_per_second(plain, args.bench_steps, args.seed + k))
            rates["with"].append(steps_per_second(env, args.bench_steps, args.seed + k))
        a, b = np.median(rates["without"]), np.median(rates["with"])
        print(f"  {label}: {args.bench_steps} steps x {args.worlds} worlds, median of {args.repeats}: "
              f"without the holder {a:.0f} steps/s, with it {b:.0f} steps/s, ratio {b / a:.2f} "
              f"({int(ok.sum())} of {args.worlds} worlds held)", flush=True)
        plain.close()
    env.close()

if __name__ == "__main__":
    main()
