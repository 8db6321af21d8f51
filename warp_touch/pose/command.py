"""``warp-touch estimate-pose RUN --mesh PATH [--scale S] [--seed S] [--contact-offset M] [--json] [--out POSE.json] [--plot PNG]``.

Reads a run file (``.npz``, docs/formats.md) or a ``.ply`` with normals, estimates the
object's pose with ``warp_touch.pose.estimate`` (using the file's viewpoint origin, free space
and contact offset when it has them; ``--contact-offset`` overrides the offset) and reports it. With ``--json`` it prints exactly one JSON object
``{"pose": [[4x4]], "score", "time_s", "add_s_m", "auc_add_s", "add_m", "fit", "holder_dropped"}`` (contacts
on the holding hand, dropped first where the run records its pose); the metrics are null
unless the file holds the true ``object_pose``; ``fit`` is the verdict of ``warp_touch.pose.fit``
(accepted, inlier_fraction, median_residual_m, reason). An estimate that fits too few contacts
is refused (exit 2, nothing written) unless ``--accept-poor-fit`` is given. ``--out`` writes that object, plus the ranked
hypotheses, atomically; ``--plot`` draws the cloud with the model at the estimated (and true) pose.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import warp as wp

from warp_touch.errors import InputError
from warp_touch.io import atomic_write_text, check_contact_offset, check_outputs, read_cloud
from warp_touch.metrics import add, add_s, auc_add_s, sample_model_points, transform_points
from warp_touch.objects import load_mesh
from warp_touch.pose.estimator import estimate


def _plot(path, cloud, vertices, faces, pose, record) -> None:
    """Contacts, the model at the estimated pose and, when known, at the true pose."""
    from warp_touch.plotting import VIEWS, figure_3d, save_figure, scatter_3d, set_equal_3d

    model = sample_model_points(vertices, faces, 1500, seed=1)
    est = transform_points(pose, model)
    truth = transform_points(cloud.object_pose, model) if cloud.object_pose is not None else np.zeros((0, 3))
    title = f"estimated pose: score {record['score']:.3f}, {record['time_s']:.2f} s"
    if record["add_s_m"] is not None:
        title += f", ADD-S {1000 * record['add_s_m']:.1f} mm, ADD {1000 * record['add_m']:.1f} mm"
    fig, axes = figure_3d(title=title)
    everything = np.vstack([est, truth, cloud.points])
    for ax, view in zip(axes, VIEWS):
        if len(truth):
            scatter_3d(ax, truth, size=1.0, color="0.6", alpha=0.5, label="model, true pose")
        scatter_3d(ax, est, size=1.0, color="tab:orange", alpha=0.6, label="model, estimated pose")
        scatter_3d(ax, cloud.points, size=6.0, color="tab:blue", label="contacts")
        set_equal_3d(ax, everything, view)
    axes[0].legend(loc="upper left", fontsize=7, markerscale=4)
    save_figure(fig, path)


def pose_record(pose, score: float, time_s: float, fit, object_pose, vertices, faces) -> dict:
    """``estimate-pose``'s JSON object: {"pose" (4x4 list), "score", "time_s", "add_s_m",
    "auc_add_s", "add_m", "fit"}, the metrics against ``object_pose`` (None: null)."""
    record = {"pose": np.asarray(pose).tolist(), "score": score, "time_s": time_s,
              "add_s_m": None, "auc_add_s": None, "add_m": None, "fit": fit.as_dict()}
    if object_pose is not None:
        model_points = sample_model_points(vertices, faces)
        record["add_s_m"] = add_s(pose, object_pose, model_points)
        record["add_m"] = add(pose, object_pose, model_points)
        record["auc_add_s"] = auc_add_s([record["add_s_m"]])
    return record


def write_pose_json(path, record: dict, ranked) -> None:
    """Write ``record`` plus "ranked" ([(pose (4, 4), score), ...]) to ``path`` atomically (``--out``)."""
    ranked = [{"pose": np.asarray(p).tolist(), "score": s} for p, s in ranked]
    atomic_write_text(path, json.dumps({**record, "ranked": ranked}, indent=1) + "\n")


def run_estimate_pose(args) -> int:
    """Run the ``estimate-pose`` command (arguments as defined in ``warp_touch.cli``)."""
    wp.config.log_level = wp.LOG_WARNING  # stdout carries only the result (one JSON object with --json)
    device = wp.get_device(args.device)  # checked by the command line
    check_outputs({"--out": args.out, "--plot": args.plot}, inputs=[args.run, args.mesh], pictures=["--plot"])
    if args.contact_offset is not None:
        check_contact_offset(args.contact_offset, "--contact-offset")
    cloud = read_cloud(args.run)
    keep, added = np.ones(len(cloud.points), dtype=bool), 0
    if cloud.holder:  # drop the contacts on the holding hand (its recorded pose and joint angles), add its own
        from warp_touch.holder import estimation_cloud

        points, normals, keep, added = estimation_cloud(cloud.points, cloud.normals, cloud.holder, cloud.meta,
                                                        holder_contacts=not args.no_holder_contacts, device=device)
        if not keep.any():
            raise InputError(f"every contact of {args.run} lies on the holding hand at its recorded pose; nothing is left to estimate from")
        cloud = dataclasses.replace(cloud, points=points, normals=normals)
    mesh = load_mesh(args.mesh, args.scale)
    offset = cloud.contact_offset if args.contact_offset is None else args.contact_offset
    result = estimate(
        cloud.points, cloud.normals, mesh.vertices, mesh.faces,
        viewpoint_origin=cloud.viewpoint_origin, free_space=cloud.free_space, seed=args.seed, device=device,
        contact_offset=offset,
    )
    if not result.fit.accepted:
        if not args.accept_poor_fit:
            raise InputError(f"{result.fit.reason}; or pass --accept-poor-fit to report the pose anyway")
        warnings.warn(f"{result.fit.reason}; reported anyway (--accept-poor-fit)", stacklevel=1)
    record = pose_record(result.pose, result.score, result.time_s, result.fit, cloud.object_pose, mesh.vertices, mesh.faces)
    record["holder_dropped"] = int((~keep).sum())
    record["holder_contacts"] = added
    if args.out:
        write_pose_json(args.out, record, result.ranked)
    if args.plot:
        _plot(args.plot, cloud, mesh.vertices, mesh.faces, result.pose, record)
    if args.json:
        print(json.dumps(record))
    else:
        print(f"pose (object-to-world):\n{np.array2string(result.pose, precision=5, suppress_small=True)}")
        if cloud.holder:
            print(f"dropped {record['holder_dropped']} contacts on the holding hand (its recorded pose and joint angles); "
                  f"added its own {added} contacts")
        print(f"score {result.score:.4f}  time {result.time_s:.3f} s  surface {result.surface}  "
              f"fit {100 * result.fit.inlier_fraction:.0f} % of contacts on the model")
        if record["add_s_m"] is not None:
            print(f"ADD-S {record['add_s_m']:.5f} m  ADD {record['add_m']:.5f} m  AUC of ADD-S {record['auc_add_s']:.4f}")
    return 0
