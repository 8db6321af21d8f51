"""``warp-touch bench pose``: pose accuracy and time of our estimator against Open3D baselines.

Objects: the YCB meshes of the folder named by ``WARP_TOUCH_YCB`` or, when that is unset, of
``../shared/assets/ycb_dev`` beside the checkout (skipped with a note when absent), and the
built-in primitives (``warp_touch.objects.PRIMITIVES``). For every object, density ('sparse',
'dense', 'local') and trial, one synthetic cloud (``warp_touch.pose.synthetic.make_cloud``, seed
derived from ``--seed``, the object's name, the density and the trial) is given to every method,
each called with a second seed of the same derivation (stream 1), so that no method's random
draws repeat the generator's (a method seeded like the cloud would, for example, draw the true
rotation as its first random rotation):

- ``ours``: ``warp_touch.pose.estimate`` with the cloud's viewpoint origin and free space;
- ``multistart_icp`` and ``fpfh_ransac_icp``: ``warp_touch.pose.baselines``.

Per object x density x method: AUC of ADD-S over the trials, mean ADD-S and ADD, the largest
ADD-S, the median wall-clock seconds per estimate (each method is called once untimed before its
first timed call, so that Warp's module loading is not counted), the number of trials and of
failures (an estimate that raised ``InputError``: never accurate in the AUC, left out of the
means); then "ALL" rows per density x method (means over objects, the largest ADD-S, the median
time over all trials). ``--plot`` draws the local-cloud case of median ADD-S of ``ours`` (of
``multistart_icp`` without ours). With ``--json``, non-finite numbers (every trial failed) are
null. Open3D runs on one thread (``open3d.utility.set_max_threads(1)``) so that the baselines
use one core, as a single-process estimate does.
"""

from __future__ import annotations

import json
import os
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from warp_touch.errors import InputError
from warp_touch.io import check_outputs
from warp_touch.metrics import add, add_s, auc_add_s, sample_model_points, summary_table, transform_points
from warp_touch.objects import PRIMITIVES, YCB_ENV, load_mesh, load_object, load_ycb_folder
from warp_touch.pose import baselines
from warp_touch.pose.synthetic import PATCHES, SyntheticCloud, make_cloud

DENSITIES = tuple(PATCHES)
DEFAULT_YCB = Path(__file__).resolve().parents[3] / "shared" / "assets" / "ycb_dev"
COLUMNS = ["object", "density", "method", "auc_add_s", "add_s_m", "add_m", "max_add_s_m", "median_s", "trials", "failures"]


@dataclass
class _Case:
    object: str
    density: str
    method: str
    cloud: SyntheticCloud
    pose: np.ndarray | None
    add_s: float
    add: float
    seconds: float


def _ycb_root(option: str | None = None) -> Path:
    """The YCB folder: ``--ycb-dir`` (InputError when it is no folder), else ``$WARP_TOUCH_YCB``,
    else ``DEFAULT_YCB``."""
    if option is not None:
        if not Path(option).is_dir():
            raise InputError(f"--ycb-dir {option} is not a folder; pass the folder of the YCB development meshes")
        return Path(option)
    return Path(os.environ.get(YCB_ENV, DEFAULT_YCB))


def _objects(selection: str | None, root: Path) -> list:
    """(name, vertices, faces) of the benchmark objects (the YCB meshes of ``root`` and the
    primitives), filtered by a comma-separated selection (a full name, or a YCB id's number or
    its name part)."""
    if root.is_dir():
        ycb = [load_mesh(path, name=name) for name, path in load_ycb_folder(root).items()]
    else:
        print(f"warp-touch bench: no YCB folder at {root} (pass --ycb-dir DIR); primitives only", file=sys.stderr)
        ycb = []
    objects = ycb + [load_object(name) for name in PRIMITIVES]
    if selection is None:
        return objects
    wanted = [s.strip() for s in selection.split(",") if s.strip()]
    keys = {o.name: {o.name, o.name.split("_", 1)[0], o.name.split("_", 1)[-1]} for o in objects}
    unknown = [w for w in wanted if not any(w in k for k in keys.values())]
    if unknown:
        raise InputError(f"unknown objects {', '.join(unknown)} for --objects; choose from {', '.join(keys)}")
    return [o for o in objects if any(w in keys[o.name] for w in wanted)]


def _methods(device) -> dict:
    """Method name -> callable(cloud, vertices, faces, seed) returning a 4x4 pose."""
    methods = {}
    try:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # Warp prints its banner and module loads on stdout
        from warp_touch.pose import estimate
    except ImportError as e:
        print(f"warp-touch bench pose: ours is missing (warp_touch.pose.estimate not importable: {e}); "
              "benchmarking the baselines only", file=sys.stderr)
    else:
        methods["ours"] = lambda c, v, f, seed: estimate(c.points, c.normals, v, f, viewpoint_origin=c.viewpoint_origin,
                                                         free_space=c.free_space, seed=seed, device=device).pose
    methods["multistart_icp"] = lambda c, v, f, seed: baselines.multistart_icp(c.points, c.normals, v, f, seed).pose
    methods["fpfh_ransac_icp"] = lambda c, v, f, seed: baselines.fpfh_ransac_icp(c.points, c.normals, v, f, seed).pose
    return methods


def _seed(seed: int, name: str, density: str, trial: int, stream: int = 0) -> int:
    """Seed of the cloud (stream 0) or of the methods (stream 1) of one case."""
    entropy = [seed, zlib.crc32(name.encode()), DENSITIES.index(density), trial] + ([stream] if stream else [])
    sequence = np.random.SeedSequence(entropy)
    return int(sequence.generate_state(1)[0] & 0x7FFFFFFF)


def _row(cases: list[_Case], obj: str, density: str, method: str) -> dict:
    ok = [c for c in cases if c.pose is not None]
    return {
        "bench": "pose", "object": obj, "density": density, "method": method,
        "auc_add_s": auc_add_s([c.add_s for c in cases]),
        "add_s_m": float(np.mean([c.add_s for c in ok])) if ok else float("nan"),
        "add_m": float(np.mean([c.add for c in ok])) if ok else float("nan"),
        "median_s": float(np.median([c.seconds for c in cases])),
        "max_add_s_m": float(max(c.add_s for c in ok)) if ok else float("nan"),
        "trials": len(cases), "failures": len(cases) - len(ok),
    }


def _all_rows(rows: list[dict], cases: list[_Case], methods, densities) -> list[dict]:
    out = []
    for density in densities:
        for method in methods:
            mine = [r for r in rows if r["density"] == density and r["method"] == method]
            seconds = [c.seconds for c in cases if c.density == density and c.method == method]
            out.append({
                "bench": "pose", "object": "ALL", "density": density, "method": method,
                "auc_add_s": float(np.mean([r["auc_add_s"] for r in mine])),
                "add_s_m": float(np.nanmean([r["add_s_m"] for r in mine])),
                "add_m": float(np.nanmean([r["add_m"] for r in mine])),
                "median_s": float(np.median(seconds)),
                "max_add_s_m": float(np.nanmax([r["max_add_s_m"] for r in mine])),
                "trials": sum(r["trials"] for r in mine), "failures": sum(r["failures"] for r in mine),
            })
    return out


def _plot(path, case: _Case, vertices, faces) -> None:
    from warp_touch.plotting import VIEWS, figure_3d, save_figure, scatter_3d, set_equal_3d

    model = sample_model_points(vertices, faces, 1500, seed=1)
    truth = transform_points(case.cloud.object_pose, model)
    est = transform_points(case.pose, model) if case.pose is not None else np.zeros((0, 3))
    title = (f"{case.object}, {case.density} cloud, {case.method}: ADD-S {1000 * case.add_s:.1f} mm, "
             f"ADD {1000 * case.add:.1f} mm")
    fig, axes = figure_3d(title=title)
    everything = np.vstack([truth, est, case.cloud.points])
    for ax, view in zip(axes, VIEWS):
        scatter_3d(ax, truth, size=1.0, color="0.6", alpha=0.5, label="model, true pose")
        scatter_3d(ax, est, size=1.0, color="tab:orange", alpha=0.6, label="model, estimated pose")
        scatter_3d(ax, case.cloud.points, size=6.0, color="tab:blue", label="contacts")
        set_equal_3d(ax, everything, view)
    axes[0].legend(loc="upper left", fontsize=7, markerscale=4)
    save_figure(fig, path)


def run(args) -> int:
    if args.trials < 1:
        raise InputError(f"--trials {args.trials}: pass at least 1")
    check_outputs({"--plot": args.plot}, pictures=["--plot"])
    o3d.utility.set_max_threads(1)
    root = _ycb_root(args.ycb_dir)
    objects = _objects(args.objects, root)
    methods = _methods(args.device)
    cases: list[_Case] = []
    meshes = {}
    warmed = set()
    with tqdm(total=len(objects) * len(DENSITIES) * args.trials, desc="bench pose", file=sys.stderr) as bar:
        for obj in objects:
            meshes[obj.name] = (obj.vertices, obj.faces)
            model_points = sample_model_points(obj.vertices, obj.faces)
            for density in DENSITIES:
                for trial in range(args.trials):
                    cloud = make_cloud(obj.vertices, obj.faces, density, seed=_seed(args.seed, obj.name, density, trial))
                    seed = _seed(args.seed, obj.name, density, trial, stream=1)
                    for method, fn in methods.items():
                        if method not in warmed:  # one untimed call: module loading and compilation
                            warmed.add(method)
                            try:
                                fn(cloud, obj.vertices, obj.faces, seed)
                            except InputError:
                                pass
                        start = time.perf_counter()
                        try:
                            pose = fn(cloud, obj.vertices, obj.faces, seed)
                        except InputError:
                            pose = None
                        seconds = time.perf_counter() - start
                        err_s = add_s(pose, cloud.object_pose, model_points) if pose is not None else float("inf")
                        err = add(pose, cloud.object_pose, model_points) if pose is not None else float("inf")
                        cases.append(_Case(obj.name, density, method, cloud, pose, err_s, err, seconds))
                    bar.update(1)
    rows = [_row([c for c in cases if (c.object, c.density, c.method) == (o.name, d, m)], o.name, d, m)
            for o in objects for d in DENSITIES for m in methods]
    rows += _all_rows(rows, cases, methods, DENSITIES)
    if args.json:
        finite = [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()} for r in rows]
        print(json.dumps({"rows": finite, "objects": [o.name for o in objects], "ycb_dir": str(root) if root.is_dir() else None}))
    else:
        print(summary_table(rows, COLUMNS))
        print(f"measured: {', '.join(o.name for o in objects)}" + (f" (YCB meshes from {root})" if root.is_dir() else ""))
        print(f"(open3d threads: 1; methods: {', '.join(methods)}; distances in metres)")
    if args.plot:
        primary = "ours" if "ours" in methods else "multistart_icp"
        mine = sorted((c for c in cases if c.method == primary and c.density == "local"), key=lambda c: c.add_s)
        typical = mine[len(mine) // 2]
        _plot(args.plot, typical, *meshes[typical.object])
    return 0
