"""The paper's reward and state ablations with three training seeds, by touch budget (docs/train.md).

    nohup .venv/bin/python scripts/ablation_campaign.py run --iterations 20 --stop-at 12:40 \\
        > runs/ablate/campaign.log 2>&1 &
    .venv/bin/python scripts/ablation_campaign.py summary --json docs/ablation_eval.json

``run`` trains the six distinct configurations (TMBP, TMB, TB, TM with the state BFTRM; TMB with
FTRM and BFTR) at training seeds 0, 1, 2 and evaluates each checkpoint on the seven development
YCB meshes, plus the grid search once, one process at a time, each under ``timeout``, with one
thread per process. Jobs run seed by seed (the state variants' third seed last), so a campaign cut
short by ``--stop-at`` (no job starts after that UTC time) loses the state table's third seed
first. A failed job is logged and the campaign goes on; a job whose output exists is skipped, so a
rerun resumes. Everything goes under ``runs/ablate/``.

``summary`` prints the table (mean and sample standard deviation over the training seeds of each
variant's all-object summary rows) and, with ``--json``, writes those figures and each run's.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "runs" / "ablate"
YCB = ["002_master_chef_can", "003_cracker_box", "005_tomato_soup_can", "009_gelatin_box",
       "010_potted_meat_can", "011_banana", "035_power_drill"]
# name: (rewards, state, extra training arguments)
VARIANTS = {
    "TMBP_BFTRM": ("TMBP", "BFTRM", ["--pose-every", "50", "--pose-fast", "--gamma", "50"]),
    "TMB_BFTRM": ("TMB", "BFTRM", []),
    "TB_BFTRM": ("TB", "BFTRM", []),
    "TM_BFTRM": ("TM", "BFTRM", []),
    "TMB_FTRM": ("TMB", "FTRM", []),
    "TMB_BFTR": ("TMB", "BFTR", []),
}
REWARD_TABLE = ["TMBP_BFTRM", "TMB_BFTRM", "TB_BFTRM", "TM_BFTRM"]
STATE_TABLE = ["TMB_BFTRM", "TMB_FTRM", "TMB_BFTR"]
SEEDS = (0, 1, 2)
BUDGETS = (25, 100)
METRICS = ("success_5mm", "auc_add_s", "failures", "contacts", "iou")


def evaluate_command(explorer: list[str]) -> list[str]:
    """``warp-touch evaluate`` on the seven YCB meshes, 4 trials, scored at 25 and 100 steps."""
    meshes = [a for name in YCB for a in ("--mesh", f"../shared/assets/ycb_dev/{name}.obj")]
    return [str(ROOT / ".venv" / "bin" / "warp-touch"), "evaluate", *meshes, *explorer,
            "--trials", "4", "--steps", ",".join(map(str, BUDGETS)), "--json"]


def jobs(iterations: int) -> list[tuple[str, list[str], Path, int]]:
    """(name, command, output file, timeout in s) of every job, in the order they run."""
    out = [("eval_grid", evaluate_command(["--explorer", "grid"]), OUT / "eval" / "grid.json", 900)]
    order = [(s, v) for s in (0, 1) for v in VARIANTS] + [(2, v) for v in VARIANTS if v in REWARD_TABLE]
    order += [(2, v) for v in VARIANTS if v not in REWARD_TABLE]
    for seed, name in order:
        rewards, obs, extra = VARIANTS[name]
        run = OUT / f"{name}_s{seed}"
        train = [str(ROOT / ".venv" / "bin" / "python"), "train/train_explorer.py", "--out", str(run),
                 "--rewards", rewards, "--obs", obs, *extra, "--demo-steps", "0", "--worlds", "64",
                 "--iterations", str(iterations), "--generated-shapes", "20", "--seed", str(seed)]
        out.append((f"train_{name}_s{seed}", train, run / "explorer.pt", 1500 if "P" in rewards else 900))
        ev = evaluate_command(["--explorer", "policy", "--policy", str(run / "explorer.pt")])
        out.append((f"eval_{name}_s{seed}", ev, OUT / "eval" / f"{name}_s{seed}.json", 900))
    return out


def log(message: str) -> None:
    print(f"[{datetime.datetime.now(datetime.timezone.utc):%H:%M:%S}] {message}", flush=True)


def run(args: argparse.Namespace) -> int:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    (OUT / "eval").mkdir(parents=True, exist_ok=True)
    stop = datetime.datetime.combine(datetime.datetime.now(datetime.timezone.utc).date(),
                                     datetime.time.fromisoformat(args.stop_at), datetime.timezone.utc)
    for name, command, target, timeout in jobs(args.iterations):
        if target.exists():
            log(f"skip {name}: {target} exists")
            continue
        if datetime.datetime.now(datetime.timezone.utc) >= stop:
            log(f"NOT RUN {name}: past --stop-at {args.stop_at}")
            continue
        log(f"start {name}: {' '.join(command)}")
        start = time.perf_counter()
        is_eval = name.startswith("eval")
        job_log = target.with_suffix(".log") if is_eval else target.parent.with_suffix(".log")
        tmp = target.with_suffix(".json.tmp")
        with open(job_log, "w") as err, open(tmp if is_eval else os.devnull, "w") as stdout:
            rc = subprocess.call(["timeout", str(timeout), *command], cwd=ROOT, env=env,
                                 stdout=stdout if is_eval else err, stderr=err)
        if is_eval and rc == 0:
            tmp.replace(target)
        tmp.unlink(missing_ok=True)
        status = "done" if rc == 0 else f"FAILED (exit code {rc}{', timeout' if rc == 124 else ''}; see {job_log})"
        log(f"{status} {name} in {time.perf_counter() - start:.0f} s")
    log("campaign finished")
    return 0


def _ms(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")


def _training(name: str, seed: int) -> dict | None:
    """Training time and env steps per second from the training log's last line, the job's wall time
    (start-up and shape baking included) from the campaign log, and the first and last iteration's
    mean reward per world and step from the curve."""
    path, run = OUT / f"{name}_s{seed}.log", OUT / f"{name}_s{seed}"
    m = re.search(r"in (\d+) s \((\d+) env steps per second", path.read_text()) if path.exists() else None
    if not m:
        return None
    wall = re.findall(rf"done train_{name}_s{seed} in (\d+) s", (OUT / "campaign.log").read_text())
    reward = json.loads((run / "curve.json").read_text())["reward"]
    return {"seconds": int(m.group(1)), "env_steps_per_s": int(m.group(2)), "job_wall_s": int(wall[-1]) if wall else None,
            "reward_first": reward[0], "reward_last": reward[-1]}


def summary(args: argparse.Namespace) -> int:
    def rows(path: Path) -> dict:
        data = json.loads(path.read_text())
        return {r["budget"]: r for r in data["summary"] if r["object"] == "ALL"}

    result = {"variants": {}, "grid": None}
    grid = OUT / "eval" / "grid.json"
    lines = ["| explorer | seeds | steps | under 5 mm | AUC of ADD-S | failures | contacts | coverage IoU |",
             "| --- | ---: | ---: | --- | --- | ---: | ---: | ---: |"]
    if grid.exists():
        g = rows(grid)
        result["grid"] = {b: {k: g[b][k] for k in METRICS} for b in BUDGETS}
        for b in BUDGETS:
            r = g[b]
            lines.append(f"| grid search | - | {b} | {r['success_5mm']:.2f} | {r['auc_add_s']:.3f} | {r['failures']} "
                         f"| {r['contacts']:.1f} | {r['iou']:.3f} |")
    for name in VARIANTS:
        runs = {s: rows(OUT / "eval" / f"{name}_s{s}.json") for s in SEEDS if (OUT / "eval" / f"{name}_s{s}.json").exists()}
        if not runs:
            continue
        entry = {"seeds": sorted(runs), "training": {s: _training(name, s) for s in runs}, "by_seed": {}, "mean_std": {}}
        for b in BUDGETS:
            entry["by_seed"][b] = {s: {k: runs[s][b][k] for k in METRICS} for s in runs}
            entry["mean_std"][b] = {k: _ms([runs[s][b][k] for s in runs]) for k in METRICS}
            m = entry["mean_std"][b]
            pm = lambda k, f: f"{m[k][0]:{f}} ± {m[k][1]:{f}}"  # noqa: E731
            lines.append(f"| {name.replace('_', ', ')} | {len(runs)} | {b} | {pm('success_5mm', '.2f')} "
                         f"| {pm('auc_add_s', '.3f')} | {pm('failures', '.1f')} | {m['contacts'][0]:.1f} | {pm('iou', '.3f')} |")
        result["variants"][name] = entry
    print("\n".join(lines))
    print()
    print("| run | training s | job wall s | env steps per s | reward per step, first -> last iteration |")
    print("| --- | ---: | ---: | ---: | --- |")
    for name, entry in result["variants"].items():
        for s, t in entry["training"].items():
            print(f"| {name} s{s} | {t['seconds']} | {t['job_wall_s']} | {t['env_steps_per_s']} "
                  f"| {t['reward_first']:.2f} -> {t['reward_last']:.2f} |" if t else f"| {name} s{s} | - | - | - | - |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and evaluate everything, one job at a time")
    r.add_argument("--iterations", type=int, required=True, help="PPO iterations of every training")
    r.add_argument("--stop-at", default="23:59", help="UTC time HH:MM after which no job starts")
    s = sub.add_parser("summary", help="mean and spread over the training seeds")
    s.add_argument("--json", default=None, help="also write the figures to this file")
    args = p.parse_args(argv)
    return run(args) if args.command == "run" else summary(args)


if __name__ == "__main__":
    sys.exit(main())
