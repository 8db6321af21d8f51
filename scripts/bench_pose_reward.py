"""Cost and accuracy of the pose reward's estimate: default settings against the fast setting
of ``warp_touch.rewards.FAST_POSE``, each with one estimate call per world (``pose_feedback`` of
one world at a time) against one batched call for all worlds (``pose_feedback`` of all of them,
``estimate_batch``). Grid-search runs on seeded generated shapes (``warp_touch.shapes``),
estimated from the contacts after every C-th step as the reward does; the four arms run
alternately at each such step, and the batched and per-world rewards must agree exactly.

    .venv/bin/python scripts/bench_pose_reward.py --shapes 16 --steps 25 --every 5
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
    p.add_argument("--shapes", type=int, default=16, help="generated shapes, one world each")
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
    worlds = np.arange(len(objects))
    configs = {"default": None, "fast": FAST_POSE}
    times = {(c, m): [] for c in configs for m in ("per-world", "batched")}
    aucs = {c: [] for c in configs}
    pose_feedback(env, worlds[:2], points, pose_config=FAST_POSE)  # compile outside the timing
    for step in range(1, args.steps + 1):
        env.step(grid.act(), auto_reset=False)
        if step % args.every:
            continue
        for name, config in configs.items():
            start = time.perf_counter()
            single = sum(pose_feedback(env, worlds[w : w + 1], points, pose_config=config) for w in worlds)
            times[name, "per-world"].append((time.perf_counter() - start) / len(worlds))
            start = time.perf_counter()
            batched = pose_feedback(env, worlds, points, pose_config=config)
            times[name, "batched"].append((time.perf_counter() - start) / len(worlds))
            if not np.array_equal(single.numpy(), batched.numpy()):
                raise SystemExit(f"step {step}, {name}: the batched rewards differ from the per-world ones")
            aucs[name].append(batched.numpy())
    env.close()
    mean_ms = {k: 1000.0 * float(np.mean(v)) for k, v in times.items()}
    for (name, mode), ms in mean_ms.items():
        print(f"{name:8s} {mode:9s} {ms:7.1f} ms per estimate   mean AUC of ADD-S {np.mean(np.concatenate(aucs[name])):.3f}")
    for name in configs:
        print(f"{name}: per-world / batched time {mean_ms[name, 'per-world'] / mean_ms[name, 'batched']:.2f}")
    d, f = np.concatenate(aucs["default"]), np.concatenate(aucs["fast"])
    print(f"fast / default time (batched) {mean_ms['fast', 'batched'] / mean_ms['default', 'batched']:.2f}, "
          f"mean |AUC difference| {np.mean(np.abs(d - f)):.3f}, correlation {np.corrcoef(d, f)[0, 1]:.2f} ({len(d)} estimates)")


if __name__ == "__main__":
    main()
