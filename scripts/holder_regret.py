"""Held-out regret of holder policies fitted to the expert's action against ones fitted to soft
targets from its whole outcome table, on the labelled states of a training run (its
``demonstrations.npz``: observations, the expert's actions, its scores of all 12 actions).

Usage: python scripts/holder_regret.py DEMONSTRATIONS.npz [--temperatures 0.05,0.1,0.2] [--epochs E]
                                       [--hidden 64,64] [--seed S] [--holdout 0.2] [--states N]

A seeded split of the states (the first ``--states`` only where given: the demonstrations are the
first states of a training's file) (``--holdout`` of them held out); on the others one fit (the
training's ``fit``, same epochs and widths) per target: the expert's argmax and ``soft_targets``
at each temperature. Prints per target, on the held-out states the expert ranks (a finite score): the share of picks that are
valid (a finite expert score: the hands stay clear, the move is not blocked, not the undo of the
last move), the mean regret of the valid picks (the expert's best score minus the picked
action's: the signed Ferrari-Canny distance, or the hands' gap in the few states where no action
keeps the clearance), the share of picks within 10 % of the state's spread of the best, and the
agreement with the expert's argmax.
"""

import argparse
import importlib.util
from pathlib import Path

import numpy as np
import torch

from warp_touch.holder_policy import HolderPolicy, soft_targets

REPO = Path(__file__).resolve().parents[1]


def _train_module():
    spec = importlib.util.spec_from_file_location("train_holder", REPO / "train" / "train_holder.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pick_stats(scores: np.ndarray, actions: np.ndarray, picks: np.ndarray) -> dict:
    """The picks (n,) scored by the expert's ``scores`` (n, 12) (states with a finite score only:
    ``ranked_by_expert``): valid share, mean regret of the valid picks, the share within 10 % of
    the state's spread of the best, agreement with ``actions``."""
    ranked = ranked_by_expert(scores)
    scores, actions, picks = scores[ranked], actions[ranked], picks[ranked]
    rows = np.arange(len(picks))
    picked = scores[rows, picks].astype(np.float64)
    finite = np.isfinite(scores)
    top = np.where(finite, scores, -np.inf).max(axis=1).astype(np.float64)
    spread = top - np.where(finite, scores, np.inf).min(axis=1)
    valid = np.isfinite(picked)
    regret = top[valid] - picked[valid]
    near = valid.copy()
    near[valid] = regret <= 0.1 * spread[valid]
    return {"valid": float(valid.mean()), "regret": float(regret.mean()), "near_best": float(near.mean()),
            "agreement": float((picks == actions).mean())}


def ranked_by_expert(scores: np.ndarray) -> np.ndarray:
    """(n,) bool: the states with a finite score (in the others no outcome the expert may take has
    a contact: it ranks no action, and its argmax is action 0 by default)."""
    return np.isfinite(scores).any(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("demonstrations")
    ap.add_argument("--temperatures", default="0.05,0.1,0.2")
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--hidden", default="64,64")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holdout", type=float, default=0.2)
    ap.add_argument("--states", type=int, default=None, help="only the first N labelled states")
    args = ap.parse_args()
    torch.set_num_threads(1)
    fit = _train_module().fit
    data = np.load(args.demonstrations)
    obs, act, scores = (data[k][: args.states] for k in ("observations", "actions", "scores"))
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(act))
    test, train = order[: round(args.holdout * len(act))], order[round(args.holdout * len(act)):]
    hidden = tuple(int(h) for h in args.hidden.split(","))
    targets = [("argmax", act[train])] + [(f"soft T={t}", soft_targets(scores[train], float(t)))
                                          for t in args.temperatures.split(",")]
    print(f"{len(act)} labelled states: {len(train)} fitted, {len(test)} held out (seed {args.seed}); "
          f"{np.isfinite(scores).mean(axis=1).mean() * 12:.1f} valid actions per state on average; "
          f"{int((~ranked_by_expert(scores[test])).sum())} held-out states without a finite score left out of the figures")
    chance = np.random.default_rng([args.seed, 1]).integers(0, 12, len(test))
    print(f"{'random action':>14}  " + "  ".join(f"{k} {v:.4g}" for k, v in pick_stats(scores[test], act[test], chance).items()))
    for name, target in targets:
        with torch.random.fork_rng():
            torch.manual_seed(args.seed)
            policy = HolderPolicy(hidden)
        losses = fit(policy, obs[train], target, args.epochs, torch.Generator().manual_seed(args.seed))
        stats = pick_stats(scores[test], act[test], policy.act(obs[test]))
        print(f"{name:>14}  " + "  ".join(f"{k} {v:.4g}" for k, v in stats.items()) + f"  (loss {losses[-1]:.3f})", flush=True)


if __name__ == "__main__":
    main()
