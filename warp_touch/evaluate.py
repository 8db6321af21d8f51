"""Explore + estimate per trial (``warp-touch evaluate``): IoU, ADD-S, AUC of ADD-S, ADD per
trial, per object and overall, for each explorer and each touch budget (``--steps 5,10,25``:
one run per trial to the largest budget, scored as it stood after each budget)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np

from warp_touch import metrics
from warp_touch.errors import InputError, NoGraspError
from warp_touch.explore import explore_budgets, holder_config, parse_budgets
from warp_touch.explorers import EXPLORERS, explorer_policy
from warp_touch.io import RunData, check_outputs
from warp_touch.objects import ObjectMesh, objects_from_args
from warp_touch.pose import ContactCloud, estimate_batch


NO_ESTIMATE = {"add_s_m": None, "auc_add_s": None, "add_m": None, "pose_s": None, "pose": None, "fit": None, "error": None}
"""The pose fields of a row without an estimate (``evaluate_run`` fills them when it has one)."""


def evaluate_run(run: RunData, obj: ObjectMesh, seed: int = 0, device=None, holder_contacts: bool = True) -> dict:
    """Estimate the pose of ``obj`` from ``run`` (with the run's free space) and score it against
    the run's true pose.

    Contacts that lie on the holder (a run with a holding hand) are dropped first, from its
    recorded pose and bends alone (``warp_touch.holder.holder_keep_mask``); ``holder_dropped``
    counts them. With ``holder_contacts`` the holder's own recorded contacts join the estimate
    (``warp_touch.holder.estimation_cloud``; ``holder_contacts`` in the row counts them; the
    coverage figures stay the explorer's). Returns a row: object, contacts, holder_dropped,
    holder_contacts, steps, iou (coverage, docs/cli.md), voxel_iou, add_s_m,
    auc_add_s, add_m, pose_s (seconds of the estimate), pose (4x4 list) and fit (the estimate's
    ``warp_touch.pose.fit`` verdict as a dict); the pose metrics are None when the run has too
    few contacts for an estimate (the reason is in ``error``).
    """
    return evaluate_runs([run], obj, seed, device, holder_contacts)[0]


def evaluate_runs(runs: list[RunData], obj: ObjectMesh, seed: int = 0, device=None, holder_contacts: bool = True) -> list[dict]:
    """``evaluate_run`` of several runs of ``obj`` (a trial cut at each of its budgets), their
    estimates in one ``estimate_batch`` call: the same rows as one call per run (``pose_s`` is
    the batch's time over its runs)."""
    from warp_touch.holder import estimation_cloud

    rows, clouds = [], []
    for run in runs:
        points, normals, keep, added = estimation_cloud(run.points, run.normals, run.holder, run.meta, holder_contacts, device)
        explorer = run.points[keep]
        rows.append({
            "object": obj.name,
            "contacts": int(len(explorer)),
            "holder_dropped": int((~keep).sum()),
            "holder_contacts": added,
            "steps": int(run.meta.get("steps", len(run.wrist_poses) - 1)),
            "iou": metrics.coverage_iou(explorer, obj.vertices, obj.faces, run.object_pose),
            "voxel_iou": metrics.voxel_iou(explorer, obj.vertices, obj.faces, run.object_pose),
            **NO_ESTIMATE,
        })
        clouds.append(ContactCloud(points, normals, obj.vertices, obj.faces, viewpoint_origin=run.viewpoint_origin,
                                   free_space=run.free_space, contact_offset=run.contact_offset))
    estimates = estimate_batch(clouds, seed=seed, device=device, skip_invalid=True)
    model_points = metrics.sample_model_points(obj.vertices, obj.faces)
    for row, run, est in zip(rows, runs, estimates):
        if isinstance(est, InputError):
            row["error"] = str(est)
            continue
        row["add_s_m"] = metrics.add_s(est.pose, run.object_pose, model_points)
        row["auc_add_s"] = metrics.auc_add_s([row["add_s_m"]])
        row["add_m"] = metrics.add(est.pose, run.object_pose, model_points)
        row["pose_s"] = est.time_s
        row["pose"] = est.pose.tolist()
        row["fit"] = est.fit.as_dict()
    return rows


def no_grasp_row(obj: ObjectMesh, error: str) -> dict:
    """The row of a trial whose holder found no stable grasp, so that no exploration ran: the
    keys of ``evaluate_run``'s rows, the contacts and coverage None (left out of the means) and the
    pose metrics None (a failure), ``error`` the holder's message."""
    return {"object": obj.name, "contacts": None, "holder_dropped": 0, "holder_contacts": 0, "steps": 0, "iou": None,
            "voxel_iou": None, **NO_ESTIMATE, "error": error}


def check_distinct(objects: list[ObjectMesh]) -> None:
    """InputError when an object is named twice (``--trials`` sets the repeats)."""
    seen = set()
    for obj in objects:
        key = obj.source if obj.source.startswith("primitive:") else str(Path(obj.source).resolve())
        if key in seen:
            raise InputError(f"the object {obj.name} is given twice; name each object once (--trials sets the repeats)")
        seen.add(key)


SUCCESS_THRESHOLDS = {"success_5mm": 0.005, "success_1cm": 0.01}
"""Success rates: the share of trials with an estimate under these ADD-S [m]."""
TOUCH_BUDGET_SUCCESS = 0.9
"""The touch budget of an explorer: the smallest budget at which this share of the trials is under 5 mm."""
EXPLORER_NAMES = (*EXPLORERS, "nbt", "policy")


def parse_names(text: str, option: str, choices, noun: str, one: str) -> list[str]:
    """The names of a comma-separated ``option`` list ("grid,nbt"), each in ``choices``; InputError
    for an unknown one (``noun``: what a name is) or one named twice (``one``: "an explorer")."""
    names = [t.strip() for t in str(text).split(",")]
    for name in names:
        if name not in choices:
            raise InputError(f"{option} {text!r}: unknown {noun} {name!r}; choose from {', '.join(choices)}")
    if len(set(names)) < len(names):
        raise InputError(f"{option} {text!r} names {one} twice; list each once")
    return names


def parse_explorers(text: str, policy=None) -> list[str]:
    """Explorer names from a comma-separated list ("grid,nbt"); InputError for an unknown name,
    a repeated one, or "policy" with no checkpoint given and none shipped (``explorer_policy``)."""
    names = parse_names(text, "--explorer", EXPLORER_NAMES, "explorer", "an explorer")
    if "policy" in names:
        explorer_policy(policy)
    return names


def summarise(rows: list[dict]) -> list[dict]:
    """Summary rows per (explorer, budget, object) and over all objects ("ALL"), in the order the
    rows first name them: trials, failures (trials without an estimate), the mean contacts, iou,
    voxel_iou, add_s_m, add_m over the trials that have them, auc_add_s (a failure counts 0) and
    the success rates of ``SUCCESS_THRESHOLDS`` (a failure counts as no success)."""
    keys = ["iou", "voxel_iou", "add_s_m", "add_m", "contacts"]
    summary = []
    groups = dict.fromkeys((r["explorer"], r["budget"]) for r in rows)
    for explorer, budget in groups:
        sel_eb = [r for r in rows if r["explorer"] == explorer and r["budget"] == budget]
        for name in [*dict.fromkeys(r["object"] for r in sel_eb), "ALL"]:
            sel = [r for r in sel_eb if name in ("ALL", r["object"])]
            mean = {"explorer": explorer, "budget": budget, "object": name, "trials": len(sel),
                    "failures": sum(r["add_s_m"] is None for r in sel)}
            for k in keys:
                vals = [r[k] for r in sel if r[k] is not None]
                mean[k] = float(np.mean(vals)) if vals else None
            add_s = [np.inf if r["add_s_m"] is None else r["add_s_m"] for r in sel]
            mean["auc_add_s"] = metrics.auc_add_s(add_s)
            for key, threshold in SUCCESS_THRESHOLDS.items():
                mean[key] = float(np.mean([d < threshold for d in add_s]))
            summary.append(mean)
    return summary


def touch_budgets(summary: list[dict], success: float = TOUCH_BUDGET_SUCCESS) -> dict:
    """Per explorer, the smallest budget whose "ALL" row has ``success_5mm`` of at least
    ``success``, or None when no budget reaches it."""
    out = {}
    for r in summary:
        if r["object"] == "ALL":
            out.setdefault(r["explorer"], None)
            if out[r["explorer"]] is None and r["success_5mm"] >= success:
                out[r["explorer"]] = r["budget"]
    return out


def plot_budgets(summary: list[dict], path) -> None:
    """Picture of the "ALL" rows: success rates (ADD-S under 5 mm, solid; under 1 cm, dashed) and
    AUC of ADD-S against the touch budget, one colour per explorer."""
    import matplotlib.pyplot as plt

    from warp_touch.plotting import save_figure

    fig, (ax_s, ax_a) = plt.subplots(1, 2, figsize=(10, 4))
    all_rows = [r for r in summary if r["object"] == "ALL"]
    for i, explorer in enumerate(dict.fromkeys(r["explorer"] for r in all_rows)):
        sel = [r for r in all_rows if r["explorer"] == explorer]
        steps = [r["budget"] for r in sel]
        color = f"C{i}"
        ax_s.plot(steps, [r["success_5mm"] for r in sel], "o-", color=color, label=f"{explorer} (< 5 mm)")
        ax_s.plot(steps, [r["success_1cm"] for r in sel], "s--", color=color, label=f"{explorer} (< 1 cm)")
        ax_a.plot(steps, [r["auc_add_s"] for r in sel], "o-", color=color, label=explorer)
    trials = all_rows[0]["trials"] if all_rows else 0
    for ax, label in ((ax_s, "success rate"), (ax_a, "AUC of ADD-S")):
        ax.set_xlabel("touch budget [steps]")
        ax.set_ylabel(label)
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"touch budget: {trials} trials per explorer and budget")
    fig.tight_layout()
    save_figure(fig, path)


def run(args) -> int:
    budgets = parse_budgets(args.steps)
    explorers = parse_explorers(args.explorer, args.policy)
    check_outputs({"--plot": args.plot}, inputs=[*(args.mesh or []), args.policy], pictures=["--plot"])
    if args.rrd:
        from warp_touch.viewer import check_rrd_output, import_rerun

        import_rerun()
        check_rrd_output(args.rrd, "--rrd", inputs=args.mesh or [])
    objects = objects_from_args(args)
    check_distinct(objects)
    holder = holder_config(args.holder, args.holder_policy)
    rows = []
    recordings = []
    for explorer in explorers:
        for obj in objects:
            for trial in range(args.trials):
                seed = args.seed + trial
                try:
                    runs = explore_budgets(obj, explorer, budgets, seed, device=args.device, progress=False,
                                           policy=args.policy, holder=holder)
                except NoGraspError as e:  # no exploration without a stable grasp: a failure at every budget
                    rows += [{**no_grasp_row(obj, str(e)), "explorer": explorer, "trial": trial, "budget": b} for b in budgets]
                    warnings.warn(f"{explorer} {obj.name} trial {trial}: {e}; it counts as a failure at every budget",
                                  stacklevel=1)
                    continue
                scored = []
                budget_rows = evaluate_runs(runs, obj, seed=seed, device=args.device, holder_contacts=not args.no_holder_contacts)
                for budget, row in zip(budgets, budget_rows):
                    row.update(explorer=explorer, trial=trial, budget=budget)
                    rows.append(row)
                    if row["error"] is not None:
                        warnings.warn(f"{explorer} {obj.name} trial {trial} at {budget} steps: no estimate ({row['error']}); "
                                      "it counts as a failure", stacklevel=1)
                    scored.append(f"{budget}: {row['contacts']} contacts, ADD-S "
                                  f"{'none' if row['add_s_m'] is None else round(row['add_s_m'], 4)}")
                if args.rrd:  # the whole run, with the estimate of the largest budget
                    recordings.append((runs[-1], obj, rows[-1], f"{explorer}_{obj.name}_trial{trial}"))
                print(f"{explorer} {obj.name} trial {trial}: " + "; ".join(scored), file=sys.stderr)
    summary = summarise(rows)
    budget_90 = touch_budgets(summary)
    if args.plot:
        plot_budgets(summary, args.plot)
    if args.rrd:
        from warp_touch.viewer import write_recordings

        write_recordings(args.rrd, [(run_data, obj, None if row["pose"] is None else np.array(row["pose"]), name)
                                    for run_data, obj, row, name in recordings], device=args.device)
        print(f"recording of {len(recordings)} trials -> {args.rrd}", file=sys.stderr)
    if args.json:
        print(json.dumps({"trials": rows, "summary": summary, "touch_budget_90": budget_90}))
    else:
        columns = ["explorer", "budget", "object", "trials", "failures", "contacts", "iou", "voxel_iou", "add_s_m",
                   "auc_add_s", "success_5mm", "success_1cm", "add_m"]
        print(metrics.summary_table(summary, columns))
        for explorer, budget in budget_90.items():
            reached = f"{budget} steps" if budget is not None else f"not reached within {budgets[-1]} steps"
            print(f"{explorer}: touch budget to {TOUCH_BUDGET_SUCCESS:.0%} of trials under 5 mm: {reached}")
    if args.plot:
        print(f"picture -> {args.plot}", file=sys.stderr)
    return 0
