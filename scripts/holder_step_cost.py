"""Where the holder's cost per exploration step goes: touch steps per second of the same worlds
without and with the holder, each env driven by its own grid explorer (as ``bench holder``),
measured three ways, alternated in one run (the median of the repeats): the whole ``env.step``
call; the touch and observation kernels' launches alone (``TouchEnv._run``, what ``step`` launches,
without its Python bookkeeping); and those launches with the whole holder moved 10 m away, so
that each of the kernel's holder distance queries costs its one whole-hand bounding-sphere test
alone (no link or box is ever near). Only the calls are timed, not the explorer's choice of actions.

Usage: python scripts/holder_step_cost.py [--poses P] [--steps N] [--repeats K] [--seed S] [--holder MODE]
On the 13 development objects (``bench holder``'s), P poses each, the grasps of ``--holder`` (the
scripted expert by default; one attempt per pose); only the worlds whose holder holds act and count with the holder.
"""

import argparse
import time

import numpy as np
import warp as wp

from warp_touch.env import TouchEnv
from warp_touch.explorers import GridExplorer
from warp_touch.holder import HolderConfig
from warp_touch.kernels import touch as touch_kernels
from warp_touch.pose.bench import _objects, _ycb_root

FAR = 10.0
"""Offset [m] of the holder's links in the far arm."""


def rate(env: TouchEnv, explorer: GridExplorer, steps: int, acting: int, launches_only: bool) -> float:
    """Steps per second of ``acting`` worlds over ``steps`` steps of ``explorer``, timing only the
    step call (``env.step``, or with ``launches_only`` its kernel launches ``env._run`` with the
    actions as the holder's step passes them on: skipped where no holder holds)."""
    skip = env.model.holder_geometry.active.numpy() == 0 if env.holder is not None else np.zeros(env.num_worlds, bool)
    spent = 0.0
    for _ in range(steps):
        a = explorer.act()
        if launches_only:
            a = wp.array(np.where(skip, touch_kernels.ACTION_SKIP, a).astype(np.int32), device=env.device)
            env._reset.zero_()
            start = time.perf_counter()
            env._run(env._reset, a)
        else:
            start = time.perf_counter()
            env.step(a, auto_reset=False)
        spent += time.perf_counter() - start
    return steps * acting / spent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holder", choices=("scripted", "naive", "policy"), default="scripted",
                    help="who grasps (HolderConfig.mode): naive grasps are quick to set up")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    objects = _objects(None, _ycb_root(None))
    W = len(objects) * args.poses
    index = np.repeat(np.arange(len(objects)), args.poses)
    plain = TouchEnv(objects, W, seed=args.seed, device="cpu", object_index=index)
    held = TouchEnv(objects, W, seed=args.seed, device="cpu", object_index=index, holder=HolderConfig(max_poses=1, mode=args.holder))
    plain.reset()
    held.reset()
    acting = int(held.model.holder_geometry.active.numpy().sum())
    g = held.model.holder_geometry
    near = (g.link_center.numpy().copy(), g.box_center.numpy().copy(), g.hand_center.numpy().copy())
    explorer = {"without": GridExplorer(plain), "with": GridExplorer(held)}
    arms = ["step without", "step with", "launches without", "launches with"]
    rates = {a: [] for a in arms + ["launches without (far runs)", "launches with, holder far"]}
    for _ in range(args.repeats):
        rates["step without"].append(rate(plain, explorer["without"], args.steps, W, False))
        rates["step with"].append(rate(held, explorer["with"], args.steps, acting, False))
        rates["launches without"].append(rate(plain, explorer["without"], args.steps, W, True))
        rates["launches with"].append(rate(held, explorer["with"], args.steps, acting, True))
    # last, as the explorers may move where the far holder's links were
    g.link_center.assign(near[0] + FAR)
    g.box_center.assign(near[1] + FAR)
    g.hand_center.assign(near[2] + FAR)
    for _ in range(args.repeats):
        rates["launches without (far runs)"].append(rate(plain, explorer["without"], args.steps, W, True))
        rates["launches with, holder far"].append(rate(held, explorer["with"], args.steps, acting, True))
    med = {a: float(np.median(v)) for a, v in rates.items()}
    print(f"{W} worlds ({len(objects)} objects x {args.poses} poses), {acting} held; median of {args.repeats} alternated "
          f"repeats of {args.steps} grid explorer steps, steps/s:")
    for a, base in [(a, "step without" if a.startswith("step") else "launches without") for a in arms] + [
            ("launches with, holder far", "launches without (far runs)")]:
        print(f"  {a:28s} {med[a]:8.0f}  ({med[a] / med[base]:.2f} of {base}: {med[base]:.0f})")
    plain.close()
    held.close()


if __name__ == "__main__":
    main()
