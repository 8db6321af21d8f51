"""Held-out agreement of the holder's policy with the expert, with and without the observation's
grasp terms, on the labelled states of one training (``train/train_holder.py``'s
``demonstrations.npz`` and ``curve.json``).

Usage: python scripts/holder_agreement.py RUN_DIR [--epochs 200] [--hidden 64,64] [--seed 0]

A seeded 80 / 20 split of the demonstrations (the expert's own states: the first collections)
and, separately, of all labelled states; the training's fit (``train.train_holder.fit``, the same
epochs) on the 80 %, the share of the 20 % on which the greedy action is the expert's. "without
the grasp terms": the same states with the observation's columns 44 to 58 set to zero (a constant
column is normalised to zero: the 44-float observation F, R, T, A); "most frequent": always the
training part's most frequent action.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from train.train_holder import fit  # noqa: E402
from warp_touch.holder_policy import HolderPolicy  # noqa: E402

GRASP_TERMS = slice(44, 59)


def held_out(obs: np.ndarray, act: np.ndarray, epochs: int, hidden, seed: int) -> tuple[float, float, int]:
    """(agreement of the fitted policy, of the most frequent action, held-out states) on a seeded 20 % split."""
    order = np.random.default_rng(seed).permutation(len(act))
    test, train = order[: len(act) // 5], order[len(act) // 5:]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = HolderPolicy(hidden)
    fit(policy, obs[train], act[train], epochs, torch.Generator().manual_seed(seed))
    agree = float((policy.act(obs[test]) == act[test]).mean())
    frequent = float((act[test] == np.bincount(act[train], minlength=12).argmax()).mean())
    return agree, frequent, len(test)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--hidden", default="64,64")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run)
    data = np.load(run / "demonstrations.npz")
    obs, act = data["observations"], data["actions"]
    curve = json.loads((run / "curve.json").read_text())
    demos = sum(c["states"] for c in curve["collections"] if c["name"] == "demonstrations")
    hidden = tuple(int(h) for h in args.hidden.split(","))
    blind = obs.copy()
    blind[:, GRASP_TERMS] = 0.0
    for name, n in (("demonstrations", demos), ("all labelled states", len(act))):
        for label, x in (("with the grasp terms", obs), ("without the grasp terms", blind)):
            agree, frequent, tested = held_out(x[:n], act[:n], args.epochs, hidden, args.seed)
            print(f"{name} ({n}, {tested} held out), {label}: agreement {agree:.3f} (most frequent action {frequent:.3f})",
                  flush=True)


if __name__ == "__main__":
    main()
