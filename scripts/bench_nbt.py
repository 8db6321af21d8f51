"""Cost per step of the next-best-touch explorer beside the grid search, in one run.

    .venv/bin/python scripts/bench_nbt.py --mesh ../shared/assets/ycb_dev/035_power_drill.obj --steps 30

Explores the object with one world for ``--steps`` steps with each explorer (same seed) and
prints the wall time per step; for next-best-touch also its split into the pose estimates and
the planning simulation (12 actions x the hypotheses, one batched env step). The first step of
each explorer, which prepares the pose model and the planning env, is not counted.
"""

from __future__ import annotations

import argparse
import time

from warp_touch.env import TouchEnv
from warp_touch.explorers import make_explorer
from warp_touch.objects import load_mesh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", required=True)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    obj = load_mesh(args.mesh)
    for name in ("grid", "nbt"):
        env = TouchEnv([obj], 1, seed=args.seed)
        env.reset()
        agent = make_explorer(name, env, seed=args.seed)
        env.step(agent.act(), auto_reset=False)
        seconds = dict(getattr(agent, "seconds", {}))
        planned = 0
        start = time.perf_counter()
        for _ in range(args.steps - 1):
            env.step(agent.act(), auto_reset=False)
            planned += int(getattr(agent, "planned", [False])[0])
        per_step = (time.perf_counter() - start) / (args.steps - 1)
        line = f"{name}: {per_step * 1000:.1f} ms per step over {args.steps - 1} steps"
        if seconds:
            est = (agent.seconds["estimate"] - seconds["estimate"]) / (args.steps - 1)
            sim = (agent.seconds["simulate"] - seconds["simulate"]) / (args.steps - 1)
            line += (f" (estimate {est * 1000:.1f} ms, planning simulation {sim * 1000:.1f} ms; "
                     f"{planned} actions chosen by gain, the others the grid's)")
        print(line + f", {len(env.contacts(0)['points'])} contacts")
        env.close()


if __name__ == "__main__":
    main()
