"""How well can any choice of touches do at a small touch budget, with this estimator? A greedy
oracle explorer that knows the object's true pose: at each step it simulates each of the 12
actions from the current wrist pose in a planning world at the true pose, estimates the pose
from the contacts and free space the run would then hold (the estimator and seed ``evaluate``
scores a run with), and takes the action whose estimate has the smallest ADD-S against the
true pose (before any candidate can be estimated: the action with the most new contacts, the
grid search's first among equals). Privileged and greedy (one step ahead): a reference for
the explorers, not an explorer a robot could run.

Usage: python scripts/oracle_explorer_bound.py --mesh M.obj [--mesh ...] [--trials 4] [--steps 5,10,15]
                                               [--seed 0] [--explorers oracle,grid] [--json OUT.json] [--ranked]

Each trial is the run ``warp-touch evaluate`` makes for its (object, trial): ``explore_budgets``
with the same seed (so the same object pose), the script's explorers passed to it as
factories, scored by ``evaluate.evaluate_runs`` at each budget and summarised by
``evaluate.summarise``. ``--explorers grid`` gives ``evaluate``'s grid rows. Prints per trial
the ADD-S at each budget and the summary table.
"""

import argparse
import copy
import dataclasses
import json
import sys
import time

import numpy as np

from warp_touch import metrics
from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.evaluate import evaluate_runs, summarise, touch_budgets
from warp_touch.explore import FreeSpaceRecord, explore_budgets, hand_points, parse_budgets
from warp_touch.explorers import GridExplorer
from warp_touch.io import RunData
from warp_touch.objects import load_object
from warp_touch.errors import InputError
from warp_touch.pose import ContactCloud, estimate, estimate_batch
from warp_touch.pose.estimator import MIN_POINTS
from warp_touch.teacher import InformationTeacher, information_logdet, object_radius


class OracleExplorer:
    """The greedy explorers of the module docstring, for a one-world ``env``.

    ``criterion``: "add_s" (the oracle: the candidates' estimates against the true pose) or
    "information" (the candidates' contacts' ``information_logdet``, no estimate per candidate);
    ``pose``: where the planning worlds hold the object, "true" (privileged) or "estimate" (the
    run's own estimate of its contacts so far, as a robot could; the grid search moves until one
    is possible).

    It keeps the run's free space as ``explore_budgets`` records it (the hand's surface at the
    start and after every move), and ``history`` holds the chosen action's predicted ADD-S [m]
    per step (inf: no estimate; NaN: not predicted)."""

    def __init__(self, env: TouchEnv, seed: int, criterion: str = "add_s", pose: str = "true", hypotheses: int = 8):
        self.env, self.seed, self.criterion, self.pose = env, seed, criterion, pose
        self.free = FreeSpaceRecord()
        self.history: list[float] = []
        self.K = hypotheses if pose == "hypotheses" else 1
        self.grid = GridExplorer(env)
        obj = env.model.objects[0]
        self.obj = obj
        self.model_points = metrics.sample_model_points(obj.vertices, obj.faces)
        self.radius = object_radius(obj)
        config = dataclasses.replace(env.config, max_steps=2**30, threads=1)
        self.plan = TouchEnv([obj], NUM_ACTIONS * self.K, config=config, seed=seed, device=env.device, hand=env.model.hand)

    def _planning_poses(self, now: dict):
        """(K, 4, 4) poses the planning worlds hold the object at and their (K,) weights, or None
        (no estimate yet)."""
        if self.pose == "true":
            return self.env.object_pose_matrix(0)[None], np.ones(1)
        if len(now["points"]) < MIN_POINTS:
            return None
        env = self.env
        try:
            est = estimate(now["points"], now["normals"], self.obj.vertices, self.obj.faces,
                           viewpoint_origin=env.state.wrist_start.numpy()[0][:3], free_space=self.free.select(now["points"]),
                           seed=self.seed, device=env.device, contact_offset=env.config.contact_offset)
        except InputError:
            return None
        if self.pose == "estimate":
            return est.pose[None], np.ones(1)
        ranked = est.ranked[: self.K]
        poses = np.stack([p for p, _ in ranked])
        weights = np.array([w for _, w in ranked], dtype=np.float64)
        weights = weights / weights.sum() if weights.sum() > 0 else np.full(len(ranked), 1.0 / len(ranked))
        pad = self.K - len(ranked)  # padded hypotheses repeat the last one with no weight
        return np.concatenate([poses, np.repeat(poses[-1:], pad, axis=0)]), np.concatenate([weights, np.zeros(pad)])

    def act(self) -> np.ndarray:
        self.free.add(hand_points(self.env)[0])  # where the hand is now (the start, or after the last move)
        self.predicted = float("nan")
        action = self._choose()
        self.history.append(self.predicted)
        return action

    def _choose(self) -> np.ndarray:
        grid_action = int(self.grid.act()[0])
        env, plan, K = self.env, self.plan, self.K
        now = env.contacts(0)
        planning = self._planning_poses(now)
        if planning is None:
            return np.array([grid_action], dtype=np.int32)
        poses, weights = planning
        # planning world a * K + k: action a under pose k
        plan.set_object_poses(np.tile(poses, (NUM_ACTIONS, 1, 1)))
        plan.reset()  # a fresh contact buffer; the wrist is then placed where the run's is
        plan.touch_at(np.repeat(env.state.wrist.numpy(), NUM_ACTIONS * K, axis=0))
        before = plan.state.contacts.count.numpy().copy()
        plan.step(np.repeat(np.arange(NUM_ACTIONS, dtype=np.int32), K), auto_reset=False)
        moved = hand_points(plan)
        clouds, new, value = [], np.zeros(NUM_ACTIONS), np.zeros(NUM_ACTIONS)
        for a in range(NUM_ACTIONS):
            for k in range(K):
                c = plan.contacts(a * K + k)
                points = np.concatenate([now["points"], c["points"][before[a * K + k]:]])
                normals = np.concatenate([now["normals"], c["normals"][before[a * K + k]:]])
                new[a] += weights[k] * (len(c["points"]) - before[a * K + k])
                if self.criterion == "information":
                    value[a] += weights[k] * information_logdet(points, normals, poses[k][:3, 3], self.radius)
                    continue
                if self.criterion == "disagreement":
                    continue
                free = copy.deepcopy(self.free)
                free.add(moved[a * K + k])
                clouds.append(ContactCloud(points, normals, self.obj.vertices, self.obj.faces,
                                           viewpoint_origin=env.state.wrist_start.numpy()[0][:3],
                                           free_space=free.select(points), contact_offset=env.config.contact_offset))
        if self.criterion == "disagreement":
            value = self._disagreement(weights)
        if self.criterion == "add_s":  # the oracle: one pose, the true one
            estimates = estimate_batch(clouds, seed=self.seed, device=env.device, skip_invalid=True)
            value = -np.array([np.inf if isinstance(e, Exception) else metrics.add_s(e.pose, poses[0], self.model_points)
                               for e in estimates])
        if np.isfinite(value).any() and value.max() > value.min():
            action = int(np.argmax(value))
        else:
            most = np.flatnonzero(new == new.max())
            action = grid_action if grid_action in most else int(most[0])
        if self.criterion == "add_s":
            self.predicted = float(-value[action])
        self.grid.follow(np.array([action]), np.ones(1, bool))
        return np.array([action], dtype=np.int32)


    def _disagreement(self, weights: np.ndarray) -> np.ndarray:
        """(12,) per action the weighted share of hypothesis pairs whose predicted sensing after
        the move differs: sum_kl w_k w_l min(1, |o_k - o_l|^2), o the 20 touch states, the 5
        finger bends over ``BEND_RESOLUTION`` and the wrist position over ``WRIST_RESOLUTION``."""
        s, K = self.plan.state, self.K
        o = np.concatenate([s.touch.numpy() > 0.5, s.finger_bend.numpy() / BEND_RESOLUTION,
                            s.wrist.numpy()[:, :3] / WRIST_RESOLUTION], axis=1).reshape(NUM_ACTIONS, K, -1)
        d = np.minimum(1.0, ((o[:, :, None] - o[:, None]) ** 2).sum(-1))
        return np.einsum("akl,k,l->a", d, weights, weights)


BEND_RESOLUTION = 0.05
"""Finger bends that differ by less than this [rad] count as the same sensing (disagreement)."""
WRIST_RESOLUTION = 0.002
"""Wrist positions after a move that differ by less than this [m] count as the same (a blocked move)."""


EXPLORERS = {"oracle": ("add_s", "true"), "information": ("information", "estimate"), "information_hypotheses": ("information", "hypotheses"),
             "disagreement": ("disagreement", "hypotheses")}
"""The script's explorers besides "grid" and "teacher" (``warp_touch.teacher.InformationTeacher``:
criterion "information" at the true pose): (criterion, planning pose)."""


def _make(explorer: str, seed: int, env: TouchEnv):
    """The script's explorer ``explorer`` on ``env`` (``explore_budgets``' factory)."""
    if explorer == "teacher":
        return InformationTeacher(env)
    if explorer in EXPLORERS:
        return OracleExplorer(env, seed, *EXPLORERS[explorer])
    return GridExplorer(env)


def run_trial(obj, explorer: str, budgets: list[int], seed: int) -> tuple[list[RunData], list[float]]:
    """``explore_budgets(obj, explorer, budgets, seed)``'s runs (no holder) and the oracle's
    predicted ADD-S at each budget (NaN for the others)."""
    agents = []

    def factory(env):
        agents.append(_make(explorer, seed, env))
        return agents[-1]

    factory.__name__ = explorer
    runs = explore_budgets(obj, factory, budgets, seed, progress=False)
    history = getattr(agents[0], "history", None)
    return runs, [history[b - 1] if history else float("nan") for b in budgets]


def print_ranked(runs: list[RunData], obj, seed: int, explorer: str, trial: int) -> None:
    """For each run whose estimate (``evaluate``'s: the same estimator and seed) is more than 5 mm
    off, the ADD-S [mm] and score of every ranked hypothesis, best first."""
    model_points = metrics.sample_model_points(obj.vertices, obj.faces)
    for run in runs:
        if len(run.points) < MIN_POINTS:
            continue
        est = estimate(run.points, run.normals, obj.vertices, obj.faces, viewpoint_origin=run.viewpoint_origin,
                       free_space=run.free_space, seed=seed, contact_offset=run.contact_offset)
        add_s = [1000 * metrics.add_s(pose, run.object_pose, model_points) for pose, _ in est.ranked]
        if add_s[0] > 5.0:
            ranked = ", ".join(f"{d:.1f} ({score:.2f})" for d, (_, score) in zip(add_s, est.ranked))
            print(f"{explorer} {obj.name} trial {trial} at {run.meta['steps']} steps, {len(run.points)} contacts: "
                  f"ranked ADD-S [mm] (score) {ranked}", file=sys.stderr, flush=True)


def _mm(d) -> str:
    return "none" if d is None else f"{1000 * d:.1f} mm"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", action="append", required=True)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--steps", default="5,10,15")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--explorers", default="oracle,grid")
    ap.add_argument("--json", default=None)
    ap.add_argument("--ranked", action="store_true",
                    help="print, for every estimate more than 5 mm off, each ranked hypothesis's ADD-S and score")
    args = ap.parse_args()
    budgets = parse_budgets(args.steps)
    rows = []
    t0 = time.perf_counter()
    for explorer in args.explorers.split(","):
        for path in args.mesh:
            obj = load_object(path)
            for trial in range(args.trials):
                seed = args.seed + trial
                runs, predicted = run_trial(obj, explorer, budgets, seed)
                scored = evaluate_runs(runs, obj, seed=seed)
                if args.ranked:
                    print_ranked(runs, obj, seed, explorer, trial)
                for budget, row, pred in zip(budgets, scored, predicted):
                    row.update(explorer=explorer, trial=trial, budget=budget, predicted_add_s_m=pred)
                    rows.append(row)
                text = "; ".join(f"{b}: {r['contacts']} contacts, ADD-S {_mm(r['add_s_m'])}" for b, r in zip(budgets, scored))
                print(f"[{time.perf_counter() - t0:5.0f} s] {explorer} {obj.name} trial {trial}: {text}", file=sys.stderr, flush=True)
    summary = summarise(rows)
    print(metrics.summary_table(summary, ["explorer", "budget", "object", "trials", "failures", "contacts", "add_s_m",
                                          "auc_add_s", "success_5mm", "success_1cm"]))
    print("touch budget to 90 % under 5 mm:", touch_budgets(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"trials": rows, "summary": summary}, f)


if __name__ == "__main__":
    main()
