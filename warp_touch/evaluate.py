"""Explore + estimate per trial (``warp-touch evaluate``): IoU, ADD-S, AUC of ADD-S, ADD per
trial, per object and overall."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np

from warp_touch import metrics
from warp_touch.errors import InputError
from warp_touch.explore import explore
from warp_touch.io import RunData
from warp_touch.objects import ObjectMesh, objects_from_args
from warp_touch.pose import estimate


def evaluate_run(run: RunData, obj: ObjectMesh, seed: int = 0, device=None) -> dict:
    """Estimate the pose of ``obj`` from ``run`` (with the run's free space) and score it against
    the run's true pose.

    Returns a row: object, contacts, steps, iou (coverage, docs/cli.md), voxel_iou, add_s_m,
    auc_add_s, add_m, pose_s (seconds of the estimate), pose (4x4 list) and fit (the estimate's
    ``warp_touch.pose.fit`` verdict as a dict); the pose metrics are None when the run has too
    few contacts for an estimate (the reason is in ``error``).
    """
    row = {
        "object": obj.name,
        "contacts": int(len(run.points)),
        "steps": int(run.meta.get("steps", len(run.wrist_poses) - 1)),
        "iou": metrics.coverage_iou(run.points, obj.vertices, obj.faces, run.object_pose),
        "voxel_iou": metrics.voxel_iou(run.points, obj.vertices, obj.faces, run.object_pose),
        "add_s_m": None, "auc_add_s": None, "add_m": None, "pose_s": None, "pose": None, "fit": None, "error": None,
    }
    try:
        est = estimate(run.points, run.normals, obj.vertices, obj.faces, viewpoint_origin=run.viewpoint_origin,
                       free_space=run.free_space, seed=seed, device=device, contact_offset=run.contact_offset)
    except InputError as e:
        row["error"] = str(e)
        return row
    model_points = metrics.sample_model_points(obj.vertices, obj.faces)
    row["add_s_m"] = metrics.add_s(est.pose, run.object_pose, model_points)
    row["auc_add_s"] = metrics.auc_add_s([row["add_s_m"]])
    row["add_m"] = metrics.add(est.pose, run.object_pose, model_points)
    row["pose_s"] = est.time_s
    row["pose"] = est.pose.tolist()
    row["fit"] = est.fit.as_dict()
    return row


def check_distinct(objects: list[ObjectMesh]) -> None:
    """InputError when an object is named twice (``--trials`` sets the repeats)."""
    seen = set()
    for obj in objects:
        key = obj.source if obj.source.startswith("primitive:") else str(Path(obj.source).resolve())
        if key in seen:
            raise InputError(f"the object {obj.name} is given twice; name each object once (--trials sets the repeats)")
        seen.add(key)


def run(args) -> int:
    if args.rrd:
        from warp_touch.viewer import check_rrd_output, import_rerun

        import_rerun()
        check_rrd_output(args.rrd, "--rrd", inputs=args.mesh or [])
    objects = objects_from_args(args)
    check_distinct(objects)
    rows = []
    recordings = []
    for obj in objects:
        for trial in range(args.trials):
            seed = args.seed + trial
            run_data = explore(obj, args.explorer, args.steps, seed, device=args.device, progress=False, policy=args.policy)
            row = evaluate_run(run_data, obj, seed=seed, device=args.device)
            row["trial"] = trial
            rows.append(row)
            if row["error"] is not None:
                warnings.warn(f"{obj.name} trial {trial}: no estimate ({row['error']}); it scores AUC 0 in the mean",
                              stacklevel=1)
            if args.rrd:
                recordings.append((run_data, obj, row, f"{obj.name}_trial{trial}"))
            print(f"{obj.name} trial {trial}: {row['contacts']} contacts, IoU {row['iou']:.3f}, "
                  f"ADD-S {row['add_s_m'] if row['add_s_m'] is None else round(row['add_s_m'], 4)}", file=sys.stderr)
    keys = ["iou", "voxel_iou", "add_s_m", "auc_add_s", "add_m", "contacts"]
    summary = []
    for name in [o.name for o in objects] + ["ALL"]:
        sel = [r for r in rows if name in ("ALL", r["object"])]
        mean = {"object": name, "trials": len(sel)}
        for k in keys:
            vals = [r[k] for r in sel if r[k] is not None]
            mean[k] = float(np.mean(vals)) if vals else None
        # a trial without an estimate scores AUC 0 in the mean
        mean["auc_add_s"] = float(np.mean([r["auc_add_s"] or 0.0 for r in sel]))
        summary.append(mean)
    if args.rrd:
        from warp_touch.viewer import write_recordings

        write_recordings(args.rrd, [(run_data, obj, None if row["pose"] is None else np.array(row["pose"]), name)
                                    for run_data, obj, row, name in recordings], device=args.device)
        print(f"recording of {len(recordings)} trials -> {args.rrd}", file=sys.stderr)
    if args.json:
        print(json.dumps({"trials": rows, "summary": summary}))
    else:
        print(metrics.summary_table(summary, ["object", "trials", "contacts", "iou", "voxel_iou", "add_s_m", "auc_add_s", "add_m"]))
    return 0
