"""Rerun recordings of exploration runs (``warp-touch view``, ``explore --rrd``, ``evaluate --rrd``).

A recording has one timeline, ``step`` (the run's rows of ``wrist_poses``: 0 the start, 1..S-1
the steps), and these entities, world frame, metres:

- ``world/object``: the object's mesh at its true pose (static), when the run has it;
- ``world/estimate``: the model at the estimated pose: from a pose file, estimated from the
  whole run, or re-estimated every K steps (then posed at each of those steps);
- ``world/hand/<link>``: the 11 links of the hand (``hand_links.LINK_NAMES``) as meshes of
  their collision geometry, posed at every step (one ``Transform3D`` per link and step); a run
  file without ``finger_bends`` gives the palm only, posed by the wrist;
- ``world/contacts/<region>`` (tip, bottom, left, right, none): each contact logged at its
  step, coloured by finger (``FINGER_COLORS``); the recording's view shows all contacts up to
  the time cursor;
- ``world/holder/<link>`` and ``world/holder/contacts``: where the run has a holding hand, its
  11 links at its grasp (static, steel blue) and its own contacts (static, navy);
- ``world/free_space``: the points the hand swept (static); ``world/wrist_path`` (static);
- ``estimate/score``, ``estimate/add_s_m`` (with the true pose), ``estimate/contacts``:
  scalars at each step an estimate was made.

The Rerun SDK is the optional extra ``viewer`` (``pip install 'warp-touch[viewer]'``). A viewer
the project spawns runs with Rerun's anonymous usage analytics off (``viewer_env``).
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import warnings
from pathlib import Path

import numpy as np

from warp_touch.errors import InputError
from warp_touch.explore import FreeSpaceRecord, hand_surface_points
from warp_touch.hand import HandModel
from warp_touch.hand_links import LINK_NAMES, hand_for_run, link_meshes, link_poses
from warp_touch.io import RunData, as_array, check_pose, atomic_write, atomic_write_text, check_outputs, read_run
from warp_touch.objects import ObjectMesh, load_mesh, load_object
from warp_touch.transforms import matrix_to_transform

INSTALL_HINT = "pip install 'warp-touch[viewer]'"
APPLICATION_ID = "warp_touch"
TIMELINE = "step"
FINGER_COLORS = np.array([[228, 26, 28], [55, 126, 184], [77, 175, 74], [152, 78, 163], [255, 127, 0]], dtype=np.uint8)
"""RGB per finger (thumb, index, middle, ring, little)."""
REGION_NAMES = ("tip", "bottom", "left", "right")
"""Entity names of the FSR regions 0..3 (``world/contacts/<name>``; -1 is "none")."""
UNKNOWN_COLOR = np.array([90, 90, 90], dtype=np.uint8)
CONTACT_RADIUS = 0.0015
"""Drawn radius of a contact point [m]."""
FREE_SPACE_RADIUS = 0.0008
"""Drawn radius of a free-space point [m]."""
CACHE_ENV = "WARP_TOUCH_CACHE"


def import_rerun():
    """The ``rerun`` module; InputError with the install command when the extra is missing."""
    try:
        import rerun
    except ImportError:
        raise InputError(f"the Rerun SDK is not installed; install the viewer extra: {INSTALL_HINT}") from None
    return rerun


def check_rrd_output(path, option: str = "--out", inputs=()) -> Path:
    """``path`` as a recording to write: InputError unless it ends in ``.rrd``, passes
    ``io.check_outputs`` (its folder exists, it is no folder and none of the ``inputs``) and its
    folder takes a file (a temporary one, removed at once)."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise InputError(f"{option} {path} must end in .rrd (a Rerun recording); choose a .rrd path")
    check_outputs({option: path}, inputs=inputs)
    try:
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as e:
        raise InputError(f"{option} {path}: folder {path.parent} is not writable ({e.strerror or e}); "
                         "choose another output path") from None
    return path


def read_pose_file(path) -> np.ndarray:
    """The (4, 4) object-to-world ``pose`` of a JSON pose file (``estimate-pose --out``); InputError
    when it is missing, not JSON or holds no rigid 4x4 ``pose``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--estimate {path} does not exist; pass a pose file written by `warp-touch estimate-pose --out`")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"--estimate {path} is not JSON ({e}); pass a pose file written by `warp-touch estimate-pose --out`") from None
    if not isinstance(record, dict) or "pose" not in record:
        raise InputError(f"--estimate {path} has no 'pose' entry; it must hold {{\"pose\": 4x4 object-to-world}}")
    try:
        pose = as_array("pose", record["pose"], np.float64, (4, 4))
    except (ValueError, TypeError):
        raise InputError(f"--estimate {path}: 'pose' is not a 4x4 array of numbers") from None
    check_pose(pose)
    return pose


def run_object(run: RunData, mesh: str | None = None, scale: float = 1.0) -> ObjectMesh | None:
    """The model of ``run``'s object: ``mesh`` when given, else the run's ``mesh`` entry (a
    primitive's name or a mesh path); None, with a warning, when neither can be loaded."""
    if mesh is not None:
        return load_mesh(mesh, scale)
    if run.mesh is None:
        warnings.warn("the run file names no mesh: the object and the estimate are not drawn; pass --mesh PATH")
        return None
    name = run.mesh.removeprefix("primitive:")
    try:
        return load_object(name, scale)
    except InputError:
        warnings.warn(f"the run's mesh {run.mesh} cannot be loaded here: the object and the estimate are not drawn; pass --mesh PATH")
        return None


def free_space_until(run: RunData, hand: HandModel, step: int) -> np.ndarray:
    """(M, 3) float32 free space of ``run`` as it was known after ``step``: the hand's surface at
    rows 0..step of the wrist poses and finger bends, recorded and selected as ``explore`` does
    (``FreeSpaceRecord``) around the contacts recorded up to ``step``; needs ``finger_bends``."""
    record = FreeSpaceRecord()
    for k in range(step + 1):
        record.add(hand_surface_points(hand, run.wrist_poses[k], run.finger_bends[k]))
    return record.select(run.points[run.step <= step])


def estimates_over_time(run: RunData, obj: ObjectMesh, every: int, hand: HandModel | None = None, seed: int = 0,
                        device=None) -> list[dict]:
    """Re-estimate the pose at steps every, 2 every, ... and the last step (``every`` 0: the last
    step only), each from the contacts recorded up to it, skipping steps with fewer than the
    estimator's minimum. With a holding hand the cloud is the one ``estimate-pose`` and
    ``evaluate`` use (``holder.estimation_cloud``: the explorer's contacts on the holder dropped
    from its recorded pose, the holder's own contacts added). The free space: at the last step
    the run's own (as ``estimate-pose`` and ``evaluate`` use it); before, the free space known
    then (``free_space_until``) when the run has ``finger_bends`` and ``hand`` is given, else none.

    Returns rows {"step", "contacts", "pose" (4, 4), "score", "add_s_m" (None without the
    true pose)}.
    """
    from warp_touch.holder import estimation_cloud
    from warp_touch.metrics import add_s, sample_model_points
    from warp_touch.pose.estimator import MIN_POINTS, estimate

    last = len(run.wrist_poses) - 1
    steps = sorted(set(range(every, last + 1, every)) | {last}) if every > 0 else [last]
    model_points = sample_model_points(obj.vertices, obj.faces) if run.object_pose is not None else None
    # the whole run's cloud once (the drop is per contact); a step's cloud is its kept contacts up
    # to then and the holder's own, recorded at its grasp before the exploration
    cloud, cloud_normals, keep, added = estimation_cloud(run.points, run.normals, run.holder, run.meta, device=device)
    cloud_step = np.concatenate([run.step[keep], np.zeros(added, dtype=run.step.dtype)])
    rows = []
    for t in steps:
        sel = cloud_step <= t
        points, normals = cloud[sel], cloud_normals[sel]
        if len(points) < MIN_POINTS:
            continue
        if t == last:
            free = run.free_space
        elif hand is not None and run.finger_bends is not None:
            free = free_space_until(run, hand, t)
        else:
            free = None
        est = estimate(points, normals, obj.vertices, obj.faces, viewpoint_origin=run.viewpoint_origin,
                       free_space=free, seed=seed, device=device, contact_offset=run.contact_offset)
        rows.append({"step": t, "contacts": len(points), "pose": est.pose, "score": float(est.score),
                     "add_s_m": None if model_points is None else add_s(est.pose, run.object_pose, model_points)})
    return rows


def _holder_hand(run: RunData, device=None) -> HandModel | None:
    """The run's holding (left) hand (``holder.run_holder_hand``), or None for a run without one."""
    if "holder_wrist_pose" not in run.holder:
        return None
    from warp_touch.holder import run_holder_hand

    return run_holder_hand(run.meta, device)


def _pose_columns(rr, poses: np.ndarray):
    """Transform3D columns of (S, 7) poses x y z qx qy qz qw."""
    return rr.Transform3D.columns(translation=poses[:, :3], quaternion=poses[:, 3:])


def _log_mesh(rec, rr, path: str, vertices, faces, color) -> None:
    rec.log(path, rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces, albedo_factor=color), static=True)


def _log_recording(rec, rr, run: RunData, obj, hand, links_mesh, estimate_pose, estimate_rows) -> None:
    per_step = [rr.TimeColumn(TIMELINE, sequence=np.arange(len(run.wrist_poses)))]
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if obj is not None and run.object_pose is not None:
        _log_mesh(rec, rr, "world/object", obj.vertices, obj.faces, [170, 170, 170, 255])
        rec.log("world/object", rr.Transform3D(mat3x3=run.object_pose[:3, :3], translation=run.object_pose[:3, 3]), static=True)
    if obj is not None and (estimate_pose is not None or estimate_rows):
        _log_mesh(rec, rr, "world/estimate", obj.vertices, obj.faces, [255, 140, 0, 150])
        if estimate_pose is not None:
            rec.log("world/estimate", rr.Transform3D(mat3x3=estimate_pose[:3, :3], translation=estimate_pose[:3, 3]), static=True)
        else:
            at = [rr.TimeColumn(TIMELINE, sequence=[r["step"] for r in estimate_rows])]
            poses = matrix_to_transform(np.stack([r["pose"] for r in estimate_rows]))
            rr.send_columns("world/estimate", indexes=at, columns=_pose_columns(rr, poses), recording=rec)
            rr.send_columns("estimate/score", indexes=at, columns=rr.Scalars.columns(scalars=[r["score"] for r in estimate_rows]),
                            recording=rec)
            rr.send_columns("estimate/contacts", indexes=at,
                            columns=rr.Scalars.columns(scalars=[r["contacts"] for r in estimate_rows]), recording=rec)
            if run.object_pose is not None:
                rr.send_columns("estimate/add_s_m", indexes=at,
                                columns=rr.Scalars.columns(scalars=[r["add_s_m"] for r in estimate_rows]), recording=rec)
    if run.finger_bends is not None:
        poses = link_poses(hand, run.wrist_poses, run.finger_bends)
    else:
        poses = {"base": run.wrist_poses.astype(np.float64)}
    for name, pose in poses.items():
        _log_mesh(rec, rr, f"world/hand/{name}", links_mesh[name].vertices, links_mesh[name].faces, [222, 184, 135, 255])
        rr.send_columns(f"world/hand/{name}", indexes=per_step, columns=_pose_columns(rr, pose), recording=rec)
    holder_hand = _holder_hand(run, hand.device)
    if holder_hand is not None:
        meshes = link_meshes(holder_hand)
        held = link_poses(holder_hand, run.holder["holder_wrist_pose"][None], run.holder["holder_finger_bends"][None])
        for name, pose in held.items():
            _log_mesh(rec, rr, f"world/holder/{name}", meshes[name].vertices, meshes[name].faces, [70, 130, 180, 255])
            rec.log(f"world/holder/{name}", rr.Transform3D(translation=pose[0, :3], quaternion=pose[0, 3:]), static=True)
        if len(run.holder.get("holder_points", ())):
            rec.log("world/holder/contacts", rr.Points3D(run.holder["holder_points"], colors=[0, 0, 128], radii=CONTACT_RADIUS),
                    static=True)
    finger_color = np.concatenate([FINGER_COLORS, UNKNOWN_COLOR[None]])  # finger -1 (unknown) takes the last row
    regions = {k: name for k, name in enumerate(REGION_NAMES)}
    for region in np.unique(run.region):
        name = regions.get(int(region), "none")
        for t in np.unique(run.step[run.region == region]):
            sel = (run.region == region) & (run.step == t)
            rec.set_time(TIMELINE, sequence=int(t))
            rec.log(f"world/contacts/{name}", rr.Points3D(run.points[sel], colors=finger_color[run.finger[sel]],
                                                          radii=CONTACT_RADIUS))
    rec.reset_time()
    if run.free_space is not None and len(run.free_space):
        rec.log("world/free_space", rr.Points3D(run.free_space, colors=[120, 160, 220], radii=FREE_SPACE_RADIUS), static=True)
    rec.log("world/wrist_path", rr.LineStrips3D([run.wrist_poses[:, :3]], colors=[200, 30, 30], radii=0.0005), static=True)


def _blueprint(series: list[str]):
    """The 3-D scene, showing everything logged up to the time cursor (so the contacts
    accumulate; transforms are taken at the cursor), above one plot per ``series`` entity."""
    import rerun.blueprint as rrb

    upto_cursor = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.cursor_relative())
    scene = rrb.Spatial3DView(origin="world", name="exploration", time_ranges=upto_cursor)
    if not series:
        return rrb.Blueprint(scene)
    plots = rrb.Horizontal(*(rrb.TimeSeriesView(origin=path, name=path) for path in series))
    return rrb.Blueprint(rrb.Vertical(scene, plots, row_shares=[3, 1]))


def write_recording(path, run: RunData, obj: ObjectMesh | None = None, hand: HandModel | None = None,
                    estimate_pose: np.ndarray | None = None, estimate_every: int = 0, seed: int = 0, device=None,
                    name: str = "run") -> dict:
    """Write ``run`` as a Rerun recording (entities in the module docstring) to ``path`` (.rrd),
    atomically.

    ``obj``: the model (None: no object or estimate drawn); ``hand``: the explorer's hand (None:
    ``hand_for_run``); ``estimate_pose``: (4, 4) pose to draw the model at; else with
    ``estimate_every`` K > 0 the estimates of ``estimates_over_time``, else (with a model) one
    estimate from the whole run. Warns (one line each) about what the run cannot show.
    Returns {"steps", "contacts", "links", "estimates"}.
    """
    rr = import_rerun()
    if hand is None:
        hand = hand_for_run(run, device)
    if run.finger_bends is None:
        warnings.warn("the run file has no 'finger_bends' (written before they were recorded): the recording shows "
                      "the wrist and palm only, not the fingers")
    if obj is not None and run.object_pose is None:
        warnings.warn("the run file has no true 'object_pose': the object is not drawn, only the estimate")
    rows = []
    if obj is not None and estimate_pose is None:
        rows = estimates_over_time(run, obj, estimate_every, hand, seed=seed, device=device)
        if not rows:
            warnings.warn(f"the run has too few contacts ({len(run.points)}) for a pose estimate: none is drawn")
        elif estimate_every == 0:
            estimate_pose = rows[0]["pose"]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=name)
    stream = rec.binary_stream()
    series = []
    if estimate_pose is None and rows:
        series = ["estimate/score"] + (["estimate/add_s_m"] if run.object_pose is not None else []) + ["estimate/contacts"]
    rec.send_blueprint(_blueprint(series))
    _log_recording(rec, rr, run, obj, hand, link_meshes(hand), estimate_pose, rows)
    data = stream.read(flush=True)
    rec.disconnect()
    _write(path, lambda tmp: tmp.write_bytes(data))
    return {"steps": len(run.wrist_poses) - 1, "contacts": int(len(run.points)),
            "links": len(LINK_NAMES) if run.finger_bends is not None else 1, "estimates": len(rows)}


def write_recordings(path, runs: list[tuple], hand: HandModel | None = None, device=None) -> None:
    """Write several runs as one .rrd holding one recording each (``evaluate --rrd``): ``runs``
    is a list of (RunData, ObjectMesh, estimated (4, 4) pose or None, recording name)."""
    with tempfile.TemporaryDirectory(prefix=".rrd-parts-", dir=Path(path).parent) as folder:
        parts = []
        for run, obj, pose, name in runs:
            parts.append(Path(folder) / f"{len(parts)}.rrd")
            write_recording(parts[-1], run, obj, hand=hand, estimate_pose=pose, device=device, name=name)
        merge_recordings(parts, path)


def _write(path, writer) -> None:
    """``io.atomic_write``, an OSError (a read-only folder, a full disk) as one InputError line."""
    try:
        atomic_write(path, writer)
    except OSError as e:
        raise InputError(f"cannot write {path} ({e.strerror or e}); choose another output path") from None


def rerun_executable() -> str:
    """Path of the ``rerun`` executable that the SDK installs."""
    from rerun_cli import __file__ as cli_init

    return str(Path(cli_init).parent / "rerun")


def merge_recordings(parts: list[Path], path) -> None:
    """Write the recordings ``parts`` (.rrd files) as one .rrd holding each of them, atomically
    (``rerun rrd merge``); InputError with the tool's last line if it fails."""
    def writer(tmp: Path) -> None:
        done = subprocess.run([rerun_executable(), "rrd", "merge", *map(str, parts), "-o", str(tmp)], env=viewer_env(),
                              capture_output=True, text=True)
        if done.returncode != 0:
            lines = (done.stderr or done.stdout).strip().splitlines() or ["no output"]
            raise InputError(f"rerun rrd merge failed for {path}: {lines[-1]}")

    _write(path, writer)


def viewer_env() -> dict:
    """The environment of a ``rerun`` process the project starts (a viewer, ``rerun rrd merge``):
    this process's, with Rerun's configuration and data folders (``XDG_CONFIG_HOME``,
    ``XDG_DATA_HOME``) moved under ``$WARP_TOUCH_CACHE/rerun`` (default
    ``~/.cache/warp_touch/rerun``), where the analytics configuration (the file ``rerun analytics
    disable`` writes, with an all-zero id) has Rerun's anonymous usage analytics off. It is
    written before any ``rerun`` runs there, so none records an event; the user's own Rerun
    configuration is left as it is."""
    root = Path(os.environ.get(CACHE_ENV) or "~/.cache/warp_touch").expanduser() / "rerun"
    config, data = root / "config", root / "data"
    settings = config / "rerun" / "analytics.json"
    if not settings.is_file():
        settings.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(settings, json.dumps({
            "analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
            "config_file_path": str(settings), "data_dir_path": str(data / "rerun" / "analytics")}))
    return dict(os.environ, XDG_CONFIG_HOME=str(config), XDG_DATA_HOME=str(data))


def spawn_viewer(path) -> subprocess.Popen:
    """Open the recording ``path`` in Rerun's native viewer, detached, analytics off (``viewer_env``)."""
    return subprocess.Popen([rerun_executable(), str(path)], env=viewer_env(), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run(args) -> int:
    """``warp-touch view RUN.npz [--mesh PATH] [--scale S] [--estimate POSE.json] [--estimate-every K]
    [--out RUN.rrd] [--spawn]``."""
    import_rerun()
    if args.estimate and args.estimate_every:
        raise InputError("--estimate and --estimate-every exclude each other: pass a pose file or re-estimate, not both")
    run_path = Path(args.run)
    out = check_rrd_output(args.out or run_path.with_suffix(".rrd"), inputs=[args.run, args.mesh, args.estimate])
    run_data = read_run(run_path)
    estimate_pose = read_pose_file(args.estimate) if args.estimate else None
    obj = run_object(run_data, args.mesh, args.scale)
    summary = write_recording(out, run_data, obj, estimate_pose=estimate_pose, estimate_every=args.estimate_every,
                              seed=args.seed, device=args.device, name=run_path.stem)
    print(f"recorded {summary['steps']} steps, {summary['contacts']} contacts, {summary['links']} hand links, "
          f"{summary['estimates']} estimates -> {out}")
    if args.spawn:
        viewer = spawn_viewer(out)
        print(f"opened {out} in the Rerun viewer (process {viewer.pid}; it needs a display)")
    return 0
