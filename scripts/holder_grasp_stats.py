"""The scripted holder expert's share of stable grasps on the primitives and generated shapes, and
exploration steps per second with the holder against without it (same objects, worlds, seed and
actions, in the same run).

Usage: python scripts/holder_grasp_stats.py [--worlds W] [--objects N] [--seed S] [--thumb-rotator R|none]
                                            [--bench-steps N] [--repeats K]
Prints one line per object family: attempts, stable share, mean epsilon of the stable grasps,
object poses given up on (resets) and candidate rounds per attempt, and the wall time of the
holding adjustment; then, with --bench-steps, the random-action steps per second of the same
worlds without and with the holder (K alternated repeats, the median) and their ratio.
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
    ap.add_argument("--bench-steps", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rotator = None if args.thumb_rotator == "none" else float(args.thumb_rotator)
    holder = HolderConfig(thumb_rotator=rotator)
    rng = np.random.default_rng(args.seed)
    families = {
        "primitives": [random_primitive(rng) for _ in range(args.objects)],
        "generated shapes": [random_shape(rng) for _ in range(args.objects)],
    }
    for name, objects in families.items():
        env = TouchEnv(objects, args.worlds, TouchConfig(), seed=args.seed, device="cpu", holder=holder)
        t = time.perf_counter()
        env.reset()
        wall = time.perf_counter() - t
        r = env.holder_report
        print(f"{name}: {args.worlds} attempts on {len(objects)} objects, stable {r['stable'].mean():.0%}, "
              f"mean epsilon {r['epsilon'][r['stable']].mean():.4f}, resets/attempt {r['resets'].mean():.2f}, "
              f"rounds/attempt {r['rounds'].mean():.2f}, holding adjustment {wall:.1f} s", flush=True)
        if args.bench_steps:
            plain = TouchEnv(objects, args.worlds, TouchConfig(), seed=args.seed, device="cpu")
            plain.reset()
            rates = {"without": [], "with": []}
            for k in range(args.repeats):
                rates["without"].append(steps_per_second(plain, args.bench_steps, args.seed + k))
                rates["with"].append(steps_per_second(env, args.bench_steps, args.seed + k))
            a, b = np.median(rates["without"]), np.median(rates["with"])
            print(f"  {name}: {args.bench_steps} steps x {args.worlds} worlds, median of {args.repeats}: "
                  f"without the holder {a:.0f} steps/s, with it {b:.0f} steps/s, ratio {b / a:.2f} "
                  f"({int((r['stable']).sum())} of {args.worlds} worlds held)", flush=True)
            plain.close()
        env.close()


if __name__ == "__main__":
    main()
