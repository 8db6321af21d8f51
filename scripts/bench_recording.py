"""Time an exploration and the writing of its Rerun recording side by side (docs/viewer.md).

    python scripts/bench_recording.py [--steps N] [--repeats R]
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

from warp_touch.explore import explore
from warp_touch.objects import load_object
from warp_touch.viewer import write_recording


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    obj = load_object("box")
    out = Path(tempfile.mkdtemp()) / "bench.rrd"
    write_recording(out, explore(obj, "grid", 5, 0, progress=False), obj, estimate_pose=np.eye(4))  # warm-up
    for rep in range(args.repeats):
        t = time.perf_counter()
        run = explore(obj, "grid", args.steps, rep, progress=False)
        t_explore = time.perf_counter() - t
        t = time.perf_counter()
        write_recording(out, run, obj, estimate_pose=np.eye(4))
        t_rrd = time.perf_counter() - t
        print(f"repeat {rep}: explore {args.steps} steps {t_explore:.2f} s, its recording {t_rrd:.2f} s "
              f"({t_rrd / t_explore:.2f} of the exploration)")


if __name__ == "__main__":
    main()
