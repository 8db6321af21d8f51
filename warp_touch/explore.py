"""Explore one object with one world and write the run file (``warp-touch explore``)."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from warp_touch import __version__
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError, NoGraspError
from warp_touch.explorers import explorer_policy, make_explorer
from warp_touch.hand import HandModel
from warp_touch.io import RunData, atomic_write_all, check_outputs, ply_writer, run_writer
from warp_touch.objects import ObjectMesh, objects_from_args
from warp_touch.transforms import parse_pose

FREE_SPACE_VOXEL = 0.005
"""Free-space points are thinned to one per voxel of this edge [m]."""
FREE_SPACE_MAX = 512
"""At most this many free-space points are kept: those nearest to the contacts."""
MAX_OBJECT_DISTANCE = 10.0
"""Largest distance of an object's position from the world origin [m]: float32 positions resolve
about 1 micrometre there, a thousandth of the touch sensors' 1.5 mm band, and the hand's poses
stay finite."""
MAX_STEPS = 1_000_000
"""Most steps of one run (its wrist poses take 28 bytes a step; the free-space record is bounded)."""


def hand_surface_points(hand: HandModel, wrist: np.ndarray, bend: np.ndarray) -> np.ndarray:
    """World positions of the hand's proxies at wrist poses ``wrist`` (W, 7), x y z qx qy qz qw,
    with the fingers open and at the bends ``bend`` (W, 5) [rad] (their stops of a step):
    (W, 2P, 3), or (2P, 3) for one pose (7,) and bends (5,)."""
    wrist = np.asarray(wrist, dtype=np.float64)
    single = wrist.ndim == 1
    wrist, bend = np.atleast_2d(wrist), np.atleast_2d(np.asarray(bend, dtype=np.float32))
    W = len(wrist)
    bends = np.concatenate([np.tile(hand.finger_s_min.numpy(), (W, 1)), bend])
    points, _ = hand.proxy_points_world(np.tile(wrist[:, :3], (2, 1)), np.tile(wrist[:, 3:], (2, 1)), bends)
    points = points.reshape(2, W, -1, 3).transpose(1, 0, 2, 3).reshape(W, -1, 3)
    return points[0] if single else points


def hand_points(env: TouchEnv) -> np.ndarray:
    """(W, 2P, 3) ``hand_surface_points`` of every world of ``env`` at its current wrist pose and
    the fingers' stops of the last step."""
    return hand_surface_points(env.model.hand, env.state.wrist.numpy(), env.state.finger_bend.numpy())


class FreeSpaceRecord:
    """The points a run's hand surface occupied, kept as it goes: one per ``voxel`` cube (the
    first visited, in visiting order), 20 bytes each (its key and its float32 point), so its
    memory is bounded by the volume the hand sweeps (at most the workspace's), not by the run's
    length."""

    _BITS = 21  # per axis of a voxel key: +-2^20 voxels, 5 km at 5 mm

    def __init__(self, voxel: float = FREE_SPACE_VOXEL):
        self.voxel = voxel
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._points: list[np.ndarray] = []  # float32 chunks in visiting order

    def add(self, points: np.ndarray) -> None:
        """Record (K, 3) world points [m]: those in voxels not visited before."""
        points = np.asarray(points, dtype=np.float64)
        cells = np.floor(points / self.voxel).astype(np.int64) + (1 << (self._BITS - 1))
        keys = (cells[:, 0] << (2 * self._BITS)) | (cells[:, 1] << self._BITS) | cells[:, 2]
        keys, first = np.unique(keys, return_index=True)
        at = np.searchsorted(self._keys, keys)
        fresh = self._keys[np.minimum(at, len(self._keys) - 1)] != keys if len(self._keys) else np.ones(len(keys), bool)
        if fresh.any():
            self._keys = np.insert(self._keys, at[fresh], keys[fresh])
            self._points.append(points[np.sort(first[fresh])].astype(np.float32))
            if len(self._points) > 256:  # few large chunks, not one small array per step
                self._points = [np.concatenate(self._points)]

    def __len__(self) -> int:
        return len(self._keys)

    def select(self, contacts: np.ndarray, limit: int = FREE_SPACE_MAX) -> np.ndarray:
        """(M, 3) float32: at most ``limit`` recorded points, those nearest to the ``contacts``
        (N, 3) (with no contacts, the first visited), in visiting order."""
        points = np.concatenate(self._points) if self._points else np.zeros((0, 3), dtype=np.float32)
        if len(points) > limit:
            if len(contacts):
                tree = cKDTree(contacts)
                nearest = np.concatenate([tree.query(points[i:i + 8192])[0] for i in range(0, len(points), 8192)])
                points = points[np.sort(np.argsort(nearest, kind="stable")[:limit])]
            else:
                points = points[:limit]
        return points.astype(np.float32)


def free_space_points(hand_points: list[np.ndarray], contacts: np.ndarray, voxel: float = FREE_SPACE_VOXEL,
                      limit: int = FREE_SPACE_MAX) -> np.ndarray:
    """(M, 3) float32 points the hand's surface occupied during a run, which therefore lie
    outside the object (at least ``min(move_margin, contact_tol)`` from it): one per ``voxel``
    cube (the first visited), at most ``limit`` of them, those nearest to the ``contacts``
    (N, 3) first (with no contacts, in visiting order). ``hand_points``: the (K, 3) points of
    each step, in order (see :class:`FreeSpaceRecord`, which ``explore`` fills as it goes)."""
    record = FreeSpaceRecord(voxel)
    for points in hand_points:
        record.add(points)
    return record.select(contacts, limit)


def check_object_pose(pose) -> np.ndarray:
    """``pose`` as a finite rigid (4, 4) object-to-world matrix whose position lies within
    ``MAX_OBJECT_DISTANCE`` of the world origin; else InputError."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise InputError(f"the object pose must be a finite 4x4 object-to-world matrix, got shape {pose.shape}")
    distance = float(np.linalg.norm(pose[:3, 3]))
    if distance > MAX_OBJECT_DISTANCE:
        raise InputError(f"--object-pose puts the object {distance:.3g} m from the world origin, outside the "
                         f"{MAX_OBJECT_DISTANCE:g} m workspace; give its position in metres within it")
    return pose


def warn_dropped(dropped: dict[str, int], config: TouchConfig) -> None:
    """One warning (a line on stderr from the command line) for each nonzero count of
    ``TouchEnv.dropped`` of a run."""
    if dropped["contacts"]:
        warnings.warn(f"{dropped['contacts']} contacts past the contact buffer's capacity of {config.contact_capacity} "
                      "are not in the run: explore fewer --steps")
    if dropped["voxel_visits"]:
        warnings.warn(f"the voxel memory of {config.voxel_capacity} slots filled up and {dropped['voxel_visits']} touches "
                      "are not in it (the local contact memory M a policy sees): explore fewer --steps")


def explore(
    obj: ObjectMesh,
    explorer: str = "grid",
    steps: int = 100,
    seed: int = 0,
    object_pose: np.ndarray | None = None,
    device=None,
    hand: HandModel | None = None,
    config: TouchConfig | None = None,
    progress: bool = True,
    policy=None,
    on_step: Callable[[int], None] | None = None,
    holder=None,
) -> RunData:
    """Run ``steps`` actions on ``obj`` in one world and return its contacts.

    ``object_pose``: (4, 4) object-to-world, or None for a random rotation about the workspace
    centre (seeded). The env's termination conditions (orientation limit, contact lost for more
    than ``no_contact_limit`` steps), which reset episodes in training, do not stop the run: the
    steps at which they held are listed in ``meta["terminations"]``; what the contact buffer or
    the voxel memory could not keep is counted in ``meta["dropped"]`` (``TouchEnv.dropped``)
    and warned about on stderr. The run's ``free_space``
    holds where the hand's surface was after each move, open and with the fingers stopped
    (``free_space_points``): the hand's own kinematics, no knowledge of the object.
    ``policy``: the checkpoint of ``explorer="policy"`` (``train/train_explorer.py``; None: the
    shipped one, ``explorers.SHIPPED_POLICY``).
    ``on_step``: called with the step number after each step (progress, ``scripts/soak_explore.py``).
    ``holder``: a ``warp_touch.holder.HolderConfig`` to explore around the holding hand's scripted
    grasp (``docs/holder.md``; its pose, bends, contacts and the per-contact on-holder mark go into
    the run's holder entries and ``meta["holder"]``), or None (no holder).
    """
    if not 1 <= steps <= MAX_STEPS:
        raise InputError(f"--steps must be between 1 and {MAX_STEPS:,}, got {steps}")
    return explore_budgets(obj, explorer, [steps], seed, object_pose, device, hand, config, progress, policy, on_step,
                           holder)[0]


def explore_budgets(
    obj: ObjectMesh,
    explorer,
    budgets: list[int],
    seed: int = 0,
    object_pose: np.ndarray | None = None,
    device=None,
    hand: HandModel | None = None,
    config: TouchConfig | None = None,
    progress: bool = True,
    policy=None,
    on_step: Callable[[int], None] | None = None,
    holder=None,
) -> list[RunData]:
    """One run of ``max(budgets)`` actions (``explore``), returned as it stood after each budget:
    the run of ``budgets[i]`` steps holds the contacts, wrist poses and free space recorded up to
    and including that step (contacts of step 0 come from the approach), exactly what ``explore``
    returns for ``steps=budgets[i]`` with the same arguments. ``budgets``: increasing positive
    integers (``check_budgets``). ``explorer``: a name, or a factory ``explorer(env)`` of one's own
    (``explorers.make_explorer``; the run's meta records its ``__name__``)."""
    budgets = check_budgets(budgets)
    if explorer == "policy":
        policy = explorer_policy(policy)
    steps = budgets[-1]
    if steps > MAX_STEPS:
        raise InputError(f"--steps must be between 1 and {MAX_STEPS:,}, got {steps}")
    if object_pose is not None:
        object_pose = check_object_pose(object_pose)
    config = config or TouchConfig()
    config = dataclasses.replace(config, max_steps=max(config.max_steps, steps))
    env = TouchEnv([obj], 1, config=config, seed=seed, device=device, hand=hand, holder=holder)
    try:
        if object_pose is not None:
            env.set_object_poses(object_pose[None])
        env.reset()
        held = holder_entries(env, obj)
        agent = make_explorer(explorer, env, seed=seed, policy=policy)
        wrists = np.empty((steps + 1, 7), dtype=np.float32)
        bends = np.empty((steps + 1, 5), dtype=np.float32)
        wrists[0] = env.state.wrist.numpy()[0]
        bends[0] = env.state.finger_bend.numpy()[0]
        free = FreeSpaceRecord()
        free.add(hand_surface_points(env.model.hand, wrists[0], bends[0]))
        terminations = []
        runs = []
        for step in tqdm(range(1, steps + 1), desc=f"explore {obj.name}", unit="step", disable=not progress):
            if env.step(agent.act(), auto_reset=False).numpy()[0]:
                terminations.append(step)
            wrists[step] = env.state.wrist.numpy()[0]
            bends[step] = env.state.finger_bend.numpy()[0]
            free.add(hand_surface_points(env.model.hand, wrists[step], bends[step]))
            if on_step is not None:
                on_step(step)
            if step not in budgets:
                continue
            contacts = env.contacts(0)
            dropped = {k: int(v[0]) for k, v in env.dropped().items()}
            if step == steps:  # one warning for the run
                warn_dropped(dropped, config)
            meta = {
                "version": __version__,
                "seed": seed,
                "explorer": explorer if isinstance(explorer, str) else getattr(explorer, "__name__", "custom"),
                "policy": None if policy is None else str(policy),
                "object": obj.name,
                "steps": step,
                "terminations": list(terminations),
                "dropped": dropped,
                "config": dataclasses.asdict(config),
            }
            if held is not None:
                meta["holder"] = held["meta"]
            runs.append(RunData(
                points=contacts["points"],
                normals=contacts["normals"],
                step=contacts["step"],
                finger=contacts["finger"],
                region=contacts["region"],
                wrist_poses=wrists[: step + 1].copy(),
                viewpoint_origin=env.state.wrist_start.numpy()[0][:3].astype(np.float32),
                object_pose=env.object_pose_matrix(0),
                mesh=obj.source,
                free_space=free.select(contacts["points"]),
                contact_offset=config.contact_offset,
                meta=meta,
                finger_bends=bends[: step + 1].copy(),
                holder={} if held is None else {**held["arrays"], "on_holder": contacts["on_holder"]},
            ))
        return runs
    finally:
        env.close()


def holder_entries(env: TouchEnv, obj: ObjectMesh, world: int = 0) -> dict | None:
    """World ``world``'s holder after its holding adjustment: {"arrays": the run file's holder
    pose, bends, contacts and normals, "meta": its settings and outcome}; None without a holder.
    ``NoGraspError`` when the holder found no stable grasp (exploration starts only from one)."""
    if env.holder is None:
        return None
    report = env.holder_report
    hc = env.holder.config
    if not report["stable"][world]:
        raise NoGraspError(f"the {hc.mode} holder found no stable grasp of {obj.name} in {hc.max_poses} object poses "
                         f"({hc.rounds} starts of up to {hc.adjust_steps} actions each); pass a random --object-pose, "
                         "another --seed, another --holder, or --holder none")
    s = env.state
    fired = s.holder_touch.numpy()[world] > 0
    arrays = {
        "holder_wrist_pose": s.holder_wrist.numpy()[world].astype(np.float32),
        "holder_finger_bends": s.holder_bend.numpy()[world].astype(np.float32),
        "holder_points": s.holder_contact_point.numpy()[world][fired].astype(np.float32),
        "holder_normals": s.holder_contact_normal.numpy()[world][fired].astype(np.float32),
    }
    meta = {**dataclasses.asdict(hc), "epsilon": float(report["epsilon"][world]),
            "resets": int(report["resets"][world]), "rounds": int(report["rounds"][world]), "steps": int(report["steps"][world])}
    if hc.policy is not None:
        meta["policy"] = str(hc.policy)
    return {"arrays": arrays, "meta": meta}


def holder_config(mode: str, policy=None):
    """The ``HolderConfig`` of ``--holder MODE [--holder-policy CKPT]``: None for "none", else the
    defaults with that mode (and policy file). InputError for an unknown mode, a policy without
    mode "policy", and (checked here, before anything runs) a policy file that does not load, or
    mode "policy" with no file given and none shipped."""
    from warp_touch.holder import MODES, HolderConfig
    from warp_touch.holder_policy import load_holder_policy

    if mode not in ("none", *MODES):
        raise InputError(f"--holder {mode!r} is not known: use none, {', '.join(MODES)}")
    if policy is not None and mode != "policy":
        raise InputError(f"--holder-policy needs --holder policy (got --holder {mode})")
    if mode == "policy":
        load_holder_policy(policy)
    return None if mode == "none" else HolderConfig(mode=mode, policy=policy)


def warn_if_no_contact(run_data: RunData, obj: ObjectMesh) -> None:
    """A warning (one line on stderr from the command line) when a run ended without a contact:
    it is still a valid run file, but nothing can be estimated from it."""
    if len(run_data.points) == 0:
        warnings.warn(f"the run on {obj.name} ({max(obj.extent):.3g} m across) ended after {run_data.meta['steps']} steps "
                      "without a contact: nothing to estimate a pose from; explore longer, or check the object's size "
                      "(--scale) and pose", stacklevel=2)


def check_budgets(budgets, option: str = "--steps") -> list[int]:
    """``budgets`` as a list of ints when they are strictly increasing positive integers (touch
    budgets, steps); InputError naming the problem otherwise."""
    budgets = list(budgets)
    text = ",".join(str(b) for b in budgets)
    if not budgets:
        raise InputError(f"{option} is empty: give one or more step counts separated by commas, e.g. 5,10,25")
    if not all(isinstance(b, (int, np.integer)) for b in budgets):
        raise InputError(f"{option} {text}: every budget must be an integer, e.g. 5,10,25")
    if min(budgets) < 1:
        raise InputError(f"{option} {text}: every budget must be at least 1 step")
    if any(b <= a for a, b in zip(budgets[:-1], budgets[1:])):
        raise InputError(f"{option} {text}: budgets must be strictly increasing, e.g. 5,10,25")
    return [int(b) for b in budgets]


def parse_budgets(text: str, option: str = "--steps") -> list[int]:
    """Touch budgets from a comma-separated list ("5,10,25"), checked by ``check_budgets``."""
    items = [t.strip() for t in str(text).split(",")]
    if not all(items):
        raise InputError(f"{option} {text!r}: give one or more step counts separated by commas, e.g. 5,10,25")
    try:
        budgets = [int(t) for t in items]
    except ValueError:
        raise InputError(f"{option} {text!r}: every budget must be an integer, e.g. 5,10,25") from None
    return check_budgets(budgets, option)


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise InputError(f"--out {out} must end in .npz")
    inputs = [args.mesh, args.policy, args.hand_urdf]
    check_outputs({"--out": out, "--out (its .ply cloud)": out.with_suffix(".ply"), "--plot": args.plot, "--rrd": args.rrd},
                  inputs=inputs, pictures=["--plot"])
    if args.rrd:
        from warp_touch.viewer import check_rrd_output, import_rerun

        import_rerun()
        check_rrd_output(args.rrd, "--rrd", inputs)
    pose = None
    if args.object_pose != "random":
        try:
            pose = parse_pose(args.object_pose)
        except ValueError as e:
            raise InputError(f"--object-pose: {e}") from None
        check_object_pose(pose)
    obj = objects_from_args(args)[0]
    hand = None
    if args.hand_urdf:
        hand = HandModel.build("right", device=args.device, urdf_path=args.hand_urdf, thumb_rotator=TouchConfig.thumb_rotator)
    run_data = explore(obj, args.explorer, args.steps, args.seed, pose, device=args.device, hand=hand, policy=args.policy,
                       holder=holder_config(args.holder, args.holder_policy))
    warn_if_no_contact(run_data, obj)
    # the run and its cloud are one result: both are written, or neither
    atomic_write_all({out: run_writer(run_data), out.with_suffix(".ply"): ply_writer(run_data.points, run_data.normals)})
    print(f"explored {obj.name}: {run_data.meta['steps']} steps, {len(run_data.points)} contacts -> {out} and {out.with_suffix('.ply')}")
    if args.plot:
        plot_run(run_data, obj, args.plot, hand=hand)
        print(f"picture -> {args.plot}")
    if args.rrd:
        from warp_touch.viewer import write_recording

        write_recording(args.rrd, run_data, obj, hand=hand, seed=args.seed, device=args.device, name=out.stem)
        print(f"recording -> {args.rrd}")
    return 0


HAND_POSES_SHOWN = 4
"""The run picture draws the hand at this many steps, spread over the run (the last one opaque)."""


def plot_run(run_data: RunData, obj: ObjectMesh, path, hand: HandModel | None = None) -> None:
    """Picture of a run, three views: the object at its pose, contacts coloured by step, the
    wrist path and the hand's links (``hand_links``) at the last step and, faded, at
    ``HAND_POSES_SHOWN - 1`` earlier steps (the palm only for run files without finger bends),
    and the holding hand's links at its grasp (steel blue) where the run has a holder, the
    explorer's contacts on the holder marked with crosses and the holder's own contacts with triangles. ``hand``: the explorer's hand (None: ``hand_for_run``)."""
    from warp_touch.hand_links import hand_for_run, link_meshes, link_poses, posed_link_vertices
    from warp_touch.metrics import sample_surface
    from warp_touch.plotting import VIEWS, figure_3d, mesh_3d, save_figure, scatter_3d, set_equal_3d

    pose = run_data.object_pose if run_data.object_pose is not None else np.eye(4)
    verts = obj.vertices @ pose[:3, :3].T + pose[:3, 3]
    surface = sample_surface(verts, obj.faces, 3000, seed=0)[0]
    wrist = run_data.wrist_poses[:, :3]
    hand = hand or hand_for_run(run_data)
    meshes = link_meshes(hand)
    shown = np.unique(np.linspace(0, len(wrist) - 1, HAND_POSES_SHOWN).round().astype(int))
    if run_data.finger_bends is not None:
        poses = link_poses(hand, run_data.wrist_poses[shown], run_data.finger_bends[shown])
    else:
        meshes = {"base": meshes["base"]}
        poses = {"base": run_data.wrist_poses[shown].astype(np.float64)}
    posed = [posed_link_vertices(meshes, poses, k) for k in range(len(shown))]
    holder_links = {}
    if "holder_wrist_pose" in run_data.holder:
        from warp_touch.holder import run_holder_hand

        holder_hand = run_holder_hand(run_data.meta, hand.device)
        holder_meshes = link_meshes(holder_hand)
        holder_poses = link_poses(holder_hand, run_data.holder["holder_wrist_pose"][None], run_data.holder["holder_finger_bends"][None])
        holder_links = {name: (v, holder_meshes[name].faces) for name, v in posed_link_vertices(holder_meshes, holder_poses, 0).items()}
    on_holder = run_data.holder.get("on_holder", np.zeros(len(run_data.points), np.int8)) > 0
    holder_points = run_data.holder.get("holder_points", np.zeros((0, 3), np.float32))
    title = f"{obj.name}: {len(run_data.points)} contacts, {len(wrist) - 1} steps, hand at steps {', '.join(map(str, shown))}"
    if holder_links:
        title += (f"\nheld by the left hand (blue): {len(holder_points)} contacts of its own (triangles), "
                  f"{int(on_holder.sum())} of the explorer's on it (crosses)")
    fig, axes = figure_3d(len(VIEWS), title=title)
    for ax, view in zip(axes, VIEWS):
        ax.computed_zorder = False  # drawn in order: the hand first, the object and the contacts over it
        for k, links in enumerate(posed):
            last = k == len(posed) - 1
            for name, link_verts in links.items():
                mesh_3d(ax, link_verts, meshes[name].faces, facecolor="burlywood", alpha=0.35 if last else 0.07,
                        edgecolor="0.45" if last else "none", linewidth=0.15)
        for link_verts, faces in holder_links.values():
            mesh_3d(ax, link_verts, faces, facecolor="steelblue", alpha=0.3, edgecolor="0.35", linewidth=0.15)
        scatter_3d(ax, surface, size=0.5, color="0.6", alpha=0.4)
        if len(run_data.points):
            ax.scatter(*run_data.points[~on_holder].T, c=run_data.step[~on_holder], cmap="viridis", s=6, depthshade=False)
            ax.scatter(*run_data.points[on_holder].T, color="tab:red", marker="x", s=12, depthshade=False)
        if len(holder_points):
            ax.scatter(*holder_points.T, color="navy", marker="^", s=18, depthshade=False)
        ax.plot(*wrist.T, color="tab:red", linewidth=1.0)
        set_equal_3d(ax, np.concatenate([surface, wrist, *posed[-1].values(), *(v for v, _ in holder_links.values())]), view)
    save_figure(fig, path)
