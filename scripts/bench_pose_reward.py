"""Cost and accuracy of the pose reward's estimate, default settings against the fast setting
of ``warp_touch.rewards.FAST_POSE``: grid-search runs on seeded generated shapes
(``warp_touch.shapes``), estimated from the contacts after every C-th step as the reward does.

    .venv/bin/python scripts/bench_pose_reward.py --shapes 6 --steps 25 --every 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.explorers import GridExplorer
from warp_touch.metrics import sample_model_points
from warp_touch.rewards import FAST_POSE, pose_feedback
from warp_touch.shapes import random_shape


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", type=int, default=6)
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    objects = [random_shape(rng) for _ in range(args.shapes)]
    env = TouchEnv(objects, len(objects), config=TouchConfig(exact_queries=False), seed=args.seed)
    env.reset()
    grid = GridExplorer(env)
    points = [sample_model_points(o.vertices, o.faces) for o in objects]
    rows = {"default": ([], []), "fast": ([], [])}
    worlds = np.arange(len(objects))
    pose_feedback(env, worlds[:1], points, pose_config=FAST_POSE)  # compile outside the timing
    for step in range(1, args.steps + 1):
        env.step(grid.act(), auto_reset=False)
        if step % args.every:
            continue
        for name, config in (("default", None), ("fast", FAST_POSE)):
            start = time.perf_counter()
            auc = pose_feedback(env, worlds, points, pose_config=config)
            rows[name][0].append((time.perf_counter() - start) / len(worlds))
            rows[name][1].append(auc.numpy())
    env.close()
    d, f = np.concatenate(rows["default"][1]), np.concatenate(rows["fast"][1])
    for name, (times, aucs) in rows.items():
        print(f"{name:8s} {1000 * np.mean(times):7.0f} ms per estimate   mean AUC of ADD-S {np.mean(np.concatenate(aucs)):.3f}")
    print(f"fast / default time {np.mean(rows['fast'][0]) / np.mean(rows['default'][0]):.2f}, "
          f"mean |AUC difference| {np.mean(np.abs(d - f)):.3f}, correlation {np.corrcoef(d, f)[0, 1]:.2f} "
          f"({len(d)} estimates)")


if __name__ == "__main__":
    main()
