"""Wall and CPU time of short warp-touch commands, for one or more checkouts side by side.

    python scripts/bench_startup.py --mesh ../shared/assets/ycb_dev/011_banana.obj \
        --policy runs/tmb/explorer.pt --repeat 5 /path/to/old/checkout .

Each checkout is run with its own ``.venv`` and in its own folder (``python -c`` imports the
package from the current folder first); the rounds interleave the checkouts (round 1: every
command of every checkout, round 2: ...) so that a change in the machine's load hits all of
them alike. Every command runs once untimed first, so the caches (Warp kernels, distance grids,
the hand model) are warm; Python's bytecode goes to a temporary folder (``PYTHONPYCACHEPREFIX``),
so nothing is written into the checkouts. Prints the median and the range of the wall time and the median CPU
time (user + system, all threads) per command and checkout; ``--json`` prints them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def commands(mesh: str, policy: str | None, out: Path) -> dict[str, list[str]]:
    """The timed commands (``python`` and ``warp-touch`` resolved per checkout), by label."""
    run = str(out / "run.npz")
    cmds = {
        "import warp_touch.explore": ["python", "-c", "import warp_touch.explore"],
        "import warp_touch.pose.command": ["python", "-c", "import warp_touch.pose.command"],
        "explore --explorer grid --steps 50": ["warp-touch", "explore", "--mesh", mesh, "--steps", "50", "--out", run],
        "estimate-pose": ["warp-touch", "estimate-pose", run, "--mesh", mesh],
    }
    if policy:
        cmds["explore --explorer policy --steps 50"] = [
            "warp-touch", "explore", "--mesh", mesh, "--explorer", "policy", "--policy", policy, "--steps", "50",
            "--out", str(out / "run_policy.npz"),
        ]
    return cmds


def timed(argv: list[str], env: dict, cwd: str) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the child) of one run in ``cwd``; raises when it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkouts", nargs="+", help="checkout folders, each with its .venv")
    p.add_argument("--mesh", required=True)
    p.add_argument("--policy", help="explorer checkpoint; without it the policy command is left out")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    mesh = str(Path(args.mesh).resolve())
    policy = str(Path(args.policy).resolve()) if args.policy else None
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPYCACHEPREFIX=str(Path(tmp) / "pycache"))
        trees = {}
        for checkout in args.checkouts:
            root = Path(checkout).resolve()
            out = Path(tmp) / str(len(trees))
            out.mkdir()
            bin_dir = root / ".venv" / "bin"
            cmds = commands(mesh, policy, out)
            trees[str(root)] = {k: [str(bin_dir / v[0]), *v[1:]] for k, v in cmds.items()}
        for root, cmds in trees.items():  # warm every cache
            for argv in cmds.values():
                timed(argv, env, root)
        times = {root: {label: [] for label in cmds} for root, cmds in trees.items()}
        for _ in range(args.repeat):
            for root, cmds in trees.items():
                for label, argv in cmds.items():
                    times[root][label].append(timed(argv, env, root))
    result = {
        root: {
            label: {
                "wall_median_s": statistics.median(w for w, _ in runs),
                "wall_min_s": min(w for w, _ in runs),
                "wall_max_s": max(w for w, _ in runs),
                "cpu_median_s": statistics.median(c for _, c in runs),
            }
            for label, runs in per.items()
        }
        for root, per in times.items()
    }
    if args.json:
        print(json.dumps({"load_average": os.getloadavg(), "repeat": args.repeat, "results": result}, indent=1))
        return 0
    for root, per in result.items():
        print(root)
        for label, r in per.items():
            print(f"  {label:40s} wall {r['wall_median_s']:6.2f} s ({r['wall_min_s']:.2f}-{r['wall_max_s']:.2f})"
                  f"  cpu {r['cpu_median_s']:6.2f} s")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
