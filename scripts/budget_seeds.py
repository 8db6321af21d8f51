"""Touch-budget results of several training seeds side by side: success under 5 mm and AUC of
ADD-S per budget, mean and standard deviation over the seeds of each arm, from the ``--json``
outputs of ``warp-touch evaluate`` (the "ALL" rows of one explorer per file). An arm is
``NAME=A.json,B.json,...`` with one file per training seed; ``+`` joins the files of one seed
evaluated at several evaluation seeds (their rates are averaged first, as pooled trials).

    .venv/bin/python scripts/budget_seeds.py "TMB=s0.json+s0_e100.json,s1.json+s1_e100.json" \\
        "grid=grid.json" --plot budget_seeds.png

Prints a markdown table (one row per budget, one column per arm: "success ± sd / AUC ± sd",
the spread left out for an arm of one seed) and each file's touch budget to 90 %.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from warp_touch.errors import InputError
from warp_touch.io import check_outputs


def _all_rows(path: str) -> tuple[dict, object]:
    """{budget: "ALL" summary row} of one evaluate output with one explorer, and its touch budget to 90 %."""
    try:
        with open(path) as f:
            data = json.load(f)
        rows = {r["budget"]: r for r in data["summary"] if r["object"] == "ALL"}
        budget_90 = data["touch_budget_90"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{path}: not the --json output of warp-touch evaluate ({type(e).__name__})") from None
    if len(budget_90) != 1:
        raise InputError(f"{path} holds {len(budget_90)} explorers: pass one explorer's evaluation per file")
    return rows, next(iter(budget_90.values()))


def arm_rates(spec: str) -> tuple[str, list[int], np.ndarray, np.ndarray, list]:
    """(name, budgets, success (S, B), AUC (S, B), touch budgets to 90 % per file) of an arm
    ``NAME=seed,seed,...``, each seed ``file+file+...`` pooled over its files."""
    name, sep, files = spec.partition("=")
    if not sep or not name or not files:
        raise InputError(f"arm {spec!r}: write NAME=A.json,B.json (one file per training seed)")
    success, auc, budgets_90, budgets = [], [], [], None
    for seed in files.split(","):
        evals = [_all_rows(path) for path in seed.split("+")]
        mine = sorted(set.intersection(*(set(rows) for rows, _ in evals)))
        if budgets is not None and mine != budgets:
            raise InputError(f"arm {name}: the files score different budgets ({budgets} and {mine})")
        budgets = mine
        success.append([np.mean([rows[b]["success_5mm"] for rows, _ in evals]) for b in budgets])
        auc.append([np.mean([rows[b]["auc_add_s"] for rows, _ in evals]) for b in budgets])
        budgets_90 += [b90 for _, b90 in evals]
    return name, budgets, np.array(success), np.array(auc), budgets_90


def _cell(x: np.ndarray, digits: int) -> str:
    return f"{x.mean():.{digits}f}" + (f" ± {x.std(ddof=1):.{digits}f}" if len(x) > 1 else "")


def plot(arms: list, path: str) -> None:
    """Success under 5 mm and AUC of ADD-S against the budget, one curve per arm, bars one standard deviation."""
    import matplotlib.pyplot as plt

    from warp_touch.plotting import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for i, (name, budgets, success, auc, _) in enumerate(arms):
        for ax, rates in zip(axes, (success, auc)):
            spread = rates.std(axis=0, ddof=1) if len(rates) > 1 else None
            ax.errorbar(budgets, rates.mean(axis=0), yerr=spread, fmt="o-", color=f"C{i}", capsize=3,
                        label=f"{name} ({len(rates)} seeds)" if len(rates) > 1 else name)
    for ax, label in zip(axes, ("success (ADD-S under 5 mm)", "AUC of ADD-S")):
        ax.set_xscale("log")
        ax.set_xlabel("touch budget [steps]")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("arms", nargs="+", metavar="NAME=FILES", help="an arm: NAME=A.json,B.json (one file per seed; + pools files)")
    p.add_argument("--plot", metavar="PNG")
    args = p.parse_args(argv)
    files = [f for spec in args.arms for seed in spec.partition("=")[2].split(",") for f in seed.split("+")]
    try:
        check_outputs({"--plot": args.plot}, inputs=files, pictures=["--plot"])
        arms = [arm_rates(spec) for spec in args.arms]
        budgets = arms[0][1]
        if any(arm[1] != budgets for arm in arms):
            raise InputError("the arms score different budgets: evaluate every arm with the same --steps")
    except InputError as e:
        print(f"budget_seeds: error: {e}", file=sys.stderr)
        return 2
    print("| steps | " + " | ".join(arm[0] for arm in arms) + " |")
    print("| ---: |" + " --- |" * len(arms))
    for k, b in enumerate(budgets):
        print(f"| {b} | " + " | ".join(f"{_cell(s[:, k], 2)} / {_cell(a[:, k], 3)}" for _, _, s, a, _ in arms) + " |")
    for name, _, _, _, b90 in arms:
        print(f"{name}: touch budget to 90 % per file: " + ", ".join("not reached" if b is None else str(b) for b in b90))
    if args.plot:
        plot(arms, args.plot)
        print(f"picture -> {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
