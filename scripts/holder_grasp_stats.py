"""Share of stable grasps of the scripted holder expert on the primitives and generated shapes.

Usage: python scripts/holder_grasp_stats.py [--worlds W] [--objects N] [--seed S] [--thumb-rotator R|none]
Prints one line per object family: attempts, stable share, mean epsilon, mean object poses given
up on (resets) and candidate rounds per attempt, and the wall time of the holding adjustment.
"""

import argparse
import time

import numpy as np

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.holder import HolderConfig
from warp_touch.objects import random_primitive
from warp_touch.shapes import random_shape


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=int, default=16)
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thumb-rotator", default="0")
    args = ap.parse_args()
    rotator = None if args.thumb_rotator == "none" else float(args.thumb_rotator)
    rng = np.random.default_rng(args.seed)
    families = {
        "primitives": [random_primitive(rng) for _ in range(args.objects)],
        "generated shapes": [random_shape(rng) for _ in range(args.objects)],
    }
    for name, objects in families.items():
        env = TouchEnv(objects, args.worlds, TouchConfig(), seed=args.seed, device="cpu",
                       holder=HolderConfig(thumb_rotator=rotator))
        t = time.perf_counter()
        env.reset()
        wall = time.perf_counter() - t
        r = env.holder_report
        print(f"{name}: {args.worlds} attempts on {len(objects)} objects, stable {r['stable'].mean():.0%}, "
              f"mean epsilon {r['epsilon'][r['stable']].mean():.4f}, resets/attempt {r['resets'].mean():.2f}, "
              f"rounds/attempt {r['rounds'].mean():.2f}, holding adjustment {wall:.1f} s")
        env.close()


if __name__ == "__main__":
    main()
