"""Does memory help a holder policy predict the expert? Held-out agreement with the expert's
action, cross-validated by object, of three policies fitted to the same demonstrations: an MLP
on the current observation (the shipped policy's form), an MLP on the last K observations of the
start stacked (zeros before its first), and a GRU over the start's observations.

Usage: python scripts/holder_memory_screen.py --sequences OUT.npz [--collect] [--primitives 20]
                                              [--shapes 20] [--collections 4] [--seed 0]
                                              [--epochs 10,25,50,100,200] [--folds 5]

With --collect, first runs ``--collections`` holding adjustments of ``train/train_holder.py``'s
objects (``training_objects(primitives, shapes, seed)``, one world each, the expert acting, one
object pose per attempt) and writes every labelled state with its sequence ids to OUT.npz
("obs" (n, 44), "expert" (n,), "world", "start", "coll" (n,)); without it, reads OUT.npz. A
sequence is one start of one world in one collection, its states in the order they were chosen.
The folds split the worlds (objects), so held-out states are of objects the fit never saw.
Every fit: tanh layers of 64, Adam 1e-3, batches of about 256 states (the GRU: of whole
sequences, about 256 states each), inputs normalised by the training folds' states, seeded per
fold. Prints per epoch count and policy the held-out agreement over all folds, each fold's,
and the agreement on the fitted states.
"""

import argparse
import time

import numpy as np
import torch

from train.train_holder import training_objects
from warp_touch.holder_policy import NUM_ACTIONS


def collect(primitives: int, shapes: int, seed: int, collections: int, path: str) -> None:
    from warp_touch.env import TouchConfig, TouchEnv
    from warp_touch.holder import HolderConfig
    from warp_touch.holder_policy import HolderPolicy

    objects = training_objects(primitives, shapes, seed)
    config = HolderConfig(mode="policy", policy=HolderPolicy(), max_poses=1)  # the expert acts: share 1
    env = TouchEnv(objects, len(objects), TouchConfig(), seed=seed, holder=config)
    h = env.holder
    rows = {k: [] for k in ("obs", "expert", "world", "start", "coll")}
    t0 = time.perf_counter()
    for c in range(collections):
        h.record, h.trace, h.expert_share = [], [], 1.0
        env.reset()
        for (obs, expert, _score), (world, start, _obs, _act) in zip(h.record, h.trace):
            for key, value in zip(rows, (obs, expert, world, start, np.full(len(world), c))):
                rows[key].append(value)
        print(f"[{time.perf_counter() - t0:.0f} s] collection {c}: stable {env.holder_report['stable'].mean():.2f}, "
              f"{sum(len(w) for w in rows['world'])} states", flush=True)
    env.close()
    np.savez_compressed(path, **{k: np.concatenate(v) for k, v in rows.items()})


class _MLP(torch.nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(width, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(),
                                       torch.nn.Linear(64, NUM_ACTIONS))

    def forward(self, x):
        return self.net(x)


class _GRU(torch.nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.inp = torch.nn.Sequential(torch.nn.Linear(width, 64), torch.nn.Tanh())
        self.gru = torch.nn.GRU(64, 64, batch_first=True)
        self.out = torch.nn.Linear(64, NUM_ACTIONS)

    def forward(self, x):  # (S, L, width) -> (S, L, NUM_ACTIONS)
        return self.out(self.gru(self.inp(x))[0])


def _train(net, x, y, groups, epochs: int, seed: int, batches: int) -> None:
    """Cross-entropy fit of ``net`` on ``x[groups]`` (rows: states, or sequences with -100 padding)."""
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(epochs):
        for idx in groups[torch.randperm(len(groups), generator=generator)].chunk(batches):
            loss = torch.nn.functional.cross_entropy(net(x[idx]).reshape(-1, NUM_ACTIONS), y[idx].reshape(-1), ignore_index=-100)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", required=True)
    ap.add_argument("--collect", action="store_true")
    ap.add_argument("--primitives", type=int, default=20)
    ap.add_argument("--shapes", type=int, default=20)
    ap.add_argument("--collections", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", default="10,25,50,100,200")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--stack", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.collect:
        collect(args.primitives, args.shapes, args.seed, args.collections, args.sequences)
    with np.load(args.sequences) as d:
        obs, act, world = d["obs"].astype(np.float32), d["expert"].astype(np.int64), d["world"]
        key = d["coll"] * 10**6 + world * 10**3 + d["start"]
    n, width = obs.shape
    _, seq = np.unique(key, return_inverse=True)
    step = np.zeros(n, np.int64)
    seen = {}
    for i, s in enumerate(seq):
        step[i] = seen.get(s, 0)
        seen[s] = step[i] + 1
    length = int(step.max()) + 1
    stacked = np.zeros((n, width * args.stack), np.float32)
    row = {(s, t): i for i, (s, t) in enumerate(zip(seq, step))}
    for i in range(n):
        for j in range(args.stack):
            p = row.get((seq[i], step[i] - j))
            if p is not None:
                stacked[i, j * width:(j + 1) * width] = obs[p]
    worlds = np.unique(world)
    folds = np.array_split(np.random.default_rng(args.seed).permutation(worlds), args.folds)
    print(f"{n} states in {seq.max() + 1} sequences (starts) of up to {length}, {len(worlds)} worlds; "
          f"the most frequent action {np.bincount(act).max() / n:.3f}")
    for epochs in (int(e) for e in args.epochs.split(",")):
        results = {"mlp current": [], f"mlp last {args.stack}": [], "gru": []}
        for f, held in enumerate(folds):
            test = np.isin(world, held)
            fitted = {}
            for name, x in (("mlp current", obs), (f"mlp last {args.stack}", stacked)):
                mean, std = x[~test].mean(0), x[~test].std(0)
                xt = torch.as_tensor((x - mean) / np.where(std > 1e-6, std, 1.0))
                torch.manual_seed(f)
                net = _MLP(x.shape[1])
                _train(net, xt, torch.as_tensor(act), torch.as_tensor(np.flatnonzero(~test)), epochs, f,
                       max(1, round((~test).sum() / 256)))
                with torch.no_grad():
                    fitted[name] = net(xt).argmax(1).numpy()
            mean, std = obs[~test].mean(0), obs[~test].std(0)
            xs = np.zeros((seq.max() + 1, length, width), np.float32)
            ys = np.full((seq.max() + 1, length), -100, np.int64)
            xs[seq, step], ys[seq, step] = (obs - mean) / np.where(std > 1e-6, std, 1.0), act
            torch.manual_seed(f)
            net = _GRU(width)
            _train(net, torch.as_tensor(xs), torch.as_tensor(ys), torch.as_tensor(np.unique(seq[~test])), epochs, f,
                   max(1, round((~test).sum() / 256)))
            with torch.no_grad():
                fitted["gru"] = net(torch.as_tensor(xs)).argmax(-1).numpy()[seq, step]
            for name, pred in fitted.items():
                results[name].append(((pred[test] == act[test]).sum(), test.sum(), (pred[~test] == act[~test]).mean()))
        for name, r in results.items():
            r = np.array(r, dtype=np.float64)
            print(f"epochs {epochs:4d}  {name:12s} held-out {r[:, 0].sum() / r[:, 1].sum():.3f} "
                  f"(folds {', '.join(f'{a / b:.3f}' for a, b in r[:, :2])}), fitted {np.average(r[:, 2], weights=r[:, 1]):.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
