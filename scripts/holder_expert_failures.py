"""Why the scripted expert fails its one-pose grasp attempts: the attempts of ``warp-touch bench
holder`` (the same objects, poses and seed: the bench's worlds ``i * poses + p``), the expert's
holding adjustment traced, and each failed attempt described.

Usage: python scripts/holder_expert_failures.py [--poses 20] [--seed 0] [--objects ycb|all]

Per failed attempt, from every state the adjustment checked (all its starts and steps) and every
lookahead the expert ran:

- ``closure too near``: some checked state was force closure (signed distance > 0) but the hands
  were closer than ``hand_clearance``;
- ``flat at the end``: otherwise, the wrenches of the last checked state (both hands' contacts)
  do not span 6-D (no 6-D hull: too few or aligned contacts);
- ``outside``: otherwise, the origin outside a 6-D hull at every checked state.

and, per step the expert took, whether none of its 12 outcomes both kept the clearance and moved
(``stuck``: it then took a blocked or a too-near move, or the largest gap). Prints per object the
attempts, stable ones and these counts, and the failed attempts' best signed distance and hands'
gap (the gap of the checked state with the best distance).
"""

import argparse
from collections import Counter

import numpy as np

from warp_touch import grasp
from warp_touch.env import TouchEnv
from warp_touch.holder import SLOTS, HolderConfig
from warp_touch.pose.bench import _objects, _ycb_root


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", choices=("ycb", "all"), default="ycb")
    args = ap.parse_args()
    objects = _objects(None, _ycb_root(None))
    primitive = [o.source.startswith("primitive:") for o in objects]
    # the YCB meshes come first: their worlds are the bench's first ones, so their poses are the bench's
    # (world w's random pose depends on the seed and w)
    keep = [not p for p in primitive] if args.objects == "ycb" else [True] * len(objects)
    objects = [o for o, k in zip(objects, keep) if k]
    W = len(objects) * args.poses
    env = TouchEnv(objects, W, seed=args.seed, object_index=np.repeat(np.arange(len(objects)), args.poses),
                   holder=HolderConfig(max_poses=1))
    h = env.holder
    trace = {"checked": [], "stuck": Counter(), "steps": Counter()}
    lookahead = [False]
    expert_outcomes, quality, gap = h.expert_outcomes, h._quality, h._hand_gap

    def traced_outcomes(worlds):
        lookahead[0] = True
        try:
            out = expert_outcomes(worlds)
        finally:
            lookahead[0] = False
        ok = ((out["gap"] >= h.config.hand_clearance) & out["moved"]).any(axis=1)
        for w, fine in zip(worlds, ok):
            trace["steps"][int(w)] += 1
            trace["stuck"][int(w)] += int(not fine)
        return out

    def traced_quality(grasps, worlds):
        q = quality(grasps, worlds)
        if not lookahead[0]:
            trace["checked"].append(["q", np.asarray(worlds).copy(), q.copy()])
        return q

    def traced_gap(grasps, worlds):
        g = gap(grasps, worlds)
        if not lookahead[0]:
            trace["checked"].append(["g", np.asarray(worlds).copy(), g.copy()])
        return g

    h.expert_outcomes, h._quality, h._hand_gap = traced_outcomes, traced_quality, traced_gap
    env.reset()
    report = env.holder_report
    # pair each check's quality with its gap (the adjustment computes both, in this order)
    best_q, best_gap, near = np.full(W, -np.inf), np.full(W, np.nan), np.zeros(W, bool)
    for (kind_q, wq, q), (kind_g, wg, g) in zip(trace["checked"][::2], trace["checked"][1::2]):
        assert kind_q == "q" and kind_g == "g" and np.array_equal(wq, wg)
        near[wq[(q > grasp.HULL_TOLERANCE) & (g < h.config.hand_clearance)]] = True
        better = q > best_q[wq]
        best_q[wq[better]], best_gap[wq[better]] = q[better], g[better]
    failed = np.flatnonzero(~report["stable"])
    grasps = h.touches(failed * SLOTS)  # the last start's last state of each failed attempt
    points, normals, row, _ = h._sensed(grasps, failed)
    center = env.model.object_center.numpy().astype(np.float64)[failed]
    radius = env.model.object_radius.numpy().astype(np.float64)[failed]
    wrenches = grasp.contact_wrenches(points, normals, center[row], radius[row], mu=h.config.friction)
    flat = np.array([np.linalg.matrix_rank(wrenches[row == i].reshape(-1, 6) - wrenches[row == i].reshape(-1, 6).mean(0),
                                           tol=1e-9) < 6 if (row == i).any() else True for i in range(len(failed))])
    kind = {}
    for i, w in enumerate(failed):
        kind[w] = "closure too near" if near[w] else "flat at the end" if flat[i] else "outside"
    print(f"expert, one pose per attempt, {args.poses} poses per object, seed {args.seed}")
    total = Counter()
    for o, obj in enumerate(objects):
        worlds = np.arange(o * args.poses, (o + 1) * args.poses)
        fails = [w for w in worlds if w in kind]
        c = Counter(kind[w] for w in fails)
        total.update(c)
        steps = sum(trace["steps"][int(w)] for w in fails)
        stuck = sum(trace["stuck"][int(w)] for w in fails)
        detail = ", ".join(f"{k} {c[k]}" for k in ("closure too near", "flat at the end", "outside") if c[k])
        print(f"{obj.name}: {len(worlds)} attempts, {int(report['stable'][worlds].sum())} stable, {len(fails)} failed"
              + (f" ({detail}); the failed attempts' expert steps {steps}, stuck {stuck}; best signed distance "
                 + ", ".join(f"{best_q[w]:+.3f} (gap {1000 * best_gap[w]:.0f} mm)" for w in fails) if fails else ""))
    print("failed attempts:", dict(total))


if __name__ == "__main__":
    main()
