"""Soak: peak memory of long ``explore`` runs on one world (``docs/sim.md``, "Memory of long runs").

Each run length (default 1,000, 10,000 and 100,000 steps) runs ``warp_touch.explore.explore``
in a fresh process (so that each peak is its own), with the grid-search explorer on the built-in
box, and reports the process's peak resident memory, its wall time, the run's contacts and the
free-space record's size. Usage::

    nice .venv/bin/python scripts/soak_explore.py [--steps 1000,10000,100000] [--object box] [--json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import time


def _soak(steps: int, name: str, queue) -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from warp_touch.explore import explore
    from warp_touch.objects import load_object

    start_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    run = explore(load_object(name), "grid", steps, seed=0, progress=False)
    queue.put({"steps": steps, "object": name, "seconds": round(time.perf_counter() - t0, 1),
               "contacts": int(len(run.points)), "free_space": int(len(run.free_space)),
               "peak_rss_mb_before_run": round(start_mb, 1),
               "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", default="1000,10000,100000")
    parser.add_argument("--object", default="box")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    ctx = multiprocessing.get_context("spawn")
    for steps in [int(s) for s in args.steps.split(",")]:
        queue = ctx.Queue()
        proc = ctx.Process(target=_soak, args=(steps, args.object, queue))
        proc.start()
        row = queue.get()
        proc.join()
        print(json.dumps(row) if args.json else
              f"{row['steps']:>7} steps: peak RSS {row['peak_rss_mb']:.0f} MB (before the run {row['peak_rss_mb_before_run']:.0f} MB), "
              f"{row['seconds']:.0f} s, {row['contacts']} contacts, {row['free_space']} free-space points", flush=True)


if __name__ == "__main__":
    main()
