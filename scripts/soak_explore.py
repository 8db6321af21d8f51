"""Soak: memory of one long ``explore`` run on one world (``docs/sim.md``, "Memory of long runs").

Runs ``warp_touch.explore.explore`` for ``--steps`` steps (default 100,000) with the grid-search
explorer on a built-in object and prints, at 1,000, 10,000, 100,000 steps (and each tenth of the
run), the process's peak resident memory (``ru_maxrss``), its current resident memory and the
elapsed time; the memory before the run (kernels and
grids loaded by a 2-step warm-up run) comes first. Usage::

    nice .venv/bin/python scripts/soak_explore.py [--steps 100000] [--object box]
"""

from __future__ import annotations

import argparse
import resource
import time


def _rss_mb() -> tuple[float, float]:
    """(peak, current) resident memory of this process [MB]."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with open("/proc/self/statm") as f:
        current = int(f.read().split()[1]) * resource.getpagesize() / 2**20
    return peak, current


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--object", default="box")
    args = parser.parse_args()

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    import warp_touch.explore as explore_module
    from warp_touch.objects import load_object

    obj = load_object(args.object)
    explore_module.explore(obj, "grid", 2, seed=0, progress=False)  # warm-up: kernels and grids
    peak, current = _rss_mb()
    print(f"before the run: peak RSS {peak:.0f} MB, current {current:.0f} MB", flush=True)

    marks = sorted({1000, 10_000, 100_000, *range(args.steps // 10, args.steps + 1, max(args.steps // 10, 1))})
    marks = [m for m in marks if 0 < m <= args.steps]
    t0 = time.perf_counter()

    def on_step(step: int) -> None:
        if step in marks:
            peak, current = _rss_mb()
            print(f"{step:>7} steps: peak RSS {peak:.0f} MB, current {current:.0f} MB, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)

    run = explore_module.explore(obj, "grid", args.steps, seed=0, progress=False, on_step=on_step)
    print(f"done: {len(run.points)} contacts, {len(run.free_space)} free-space points kept", flush=True)


if __name__ == "__main__":
    main()
