"""Explore one object with one world and write the run file (``warp-touch explore``)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from warp_touch import __version__
from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import make_explorer
from warp_touch.hand import HandModel
from warp_touch.io import RunData, check_outputs, write_ply, write_run
from warp_touch.objects import ObjectMesh, objects_from_args
from warp_touch.transforms import parse_pose

FREE_SPACE_VOXEL = 0.005
"""Free-space points are thinned to one per voxel of this edge [m]."""
FREE_SPACE_MAX = 512
"""At most this many free-space points are kept: those nearest to the contacts."""


def _hand_points(env: TouchEnv, wrist: np.ndarray) -> np.ndarray:
    """(2P, 3) world positions of the hand's proxies in world 0 at wrist pose ``wrist`` (7,),
    with the fingers open and at their stops of the last step."""
    bends = np.stack([env.model.hand.finger_s_min.numpy(), env.state.finger_bend.numpy()[0]])
    points, _ = env.model.hand.proxy_points_world(np.tile(wrist[:3], (2, 1)), np.tile(wrist[3:], (2, 1)), bends)
    return points.reshape(-1, 3)


def free_space_points(hand_points: list[np.ndarray], contacts: np.ndarray, voxel: float = FREE_SPACE_VOXEL,
                      limit: int = FREE_SPACE_MAX) -> np.ndarray:
    """(M, 3) float32 points the hand's surface occupied during a run, which therefore lie
    outside the object (at least ``min(move_margin, contact_tol)`` from it): one per ``voxel``
    cube (the first visited), at most ``limit`` of them, those nearest to the ``contacts``
    (N, 3) first (with no contacts, in visiting order)."""
    points = np.concatenate(hand_points).astype(np.float64)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    points = points[np.sort(first)]
    if len(points) > limit:
        if len(contacts):
            order = np.argsort(cKDTree(contacts).query(points)[0], kind="stable")
            points = points[np.sort(order[:limit])]
        else:
            points = points[:limit]
    return points.astype(np.float32)


def warn_dropped(dropped: dict[str, int], config: TouchConfig) -> None:
    """One warning line on stderr for each nonzero count of ``TouchEnv.dropped`` of a run."""
    if dropped["contacts"]:
        print(f"warning: {dropped['contacts']} contacts past the contact buffer's capacity of {config.contact_capacity} "
              "are not in the run: explore fewer --steps", file=sys.stderr)
    if dropped["voxel_visits"]:
        print(f"warning: the voxel memory of {config.voxel_capacity} slots filled up and {dropped['voxel_visits']} touches "
              "are not in it (the local contact memory M a policy sees): explore fewer --steps", file=sys.stderr)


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
    ``policy``: the checkpoint of ``explorer="policy"`` (``train/train_explorer.py``).
    """
    if steps < 1:
        raise InputError(f"--steps must be at least 1, got {steps}")
    config = config or TouchConfig()
    config = dataclasses.replace(config, max_steps=max(config.max_steps, steps))
    env = TouchEnv([obj], 1, config=config, seed=seed, device=device, hand=hand)
    try:
        if object_pose is not None:
            env.set_object_poses(object_pose[None])
        env.reset()
        agent = make_explorer(explorer, env, seed=seed, policy=policy)
        wrists = [env.state.wrist.numpy()[0].copy()]
        hand_points = [_hand_points(env, wrists[-1])]
        terminations = []
        for step in tqdm(range(1, steps + 1), desc=f"explore {obj.name}", unit="step", disable=not progress):
            if env.step(agent.act(), auto_reset=False).numpy()[0]:
                terminations.append(step)
            wrists.append(env.state.wrist.numpy()[0].copy())
            hand_points.append(_hand_points(env, wrists[-1]))
        contacts = env.contacts(0)
        dropped = {k: int(v[0]) for k, v in env.dropped().items()}
        warn_dropped(dropped, config)
        meta = {
            "version": __version__,
            "seed": seed,
            "explorer": explorer,
            "policy": None if policy is None else str(policy),
            "object": obj.name,
            "steps": len(wrists) - 1,
            "terminations": terminations,
            "dropped": dropped,
            "config": dataclasses.asdict(config),
        }
        return RunData(
            points=contacts["points"],
            normals=contacts["normals"],
            step=contacts["step"],
            finger=contacts["finger"],
            region=contacts["region"],
            wrist_poses=np.asarray(wrists, dtype=np.float32),
            viewpoint_origin=env.state.wrist_start.numpy()[0][:3].astype(np.float32),
            object_pose=env.object_pose_matrix(0),
            mesh=obj.source,
            free_space=free_space_points(hand_points, contacts["points"]),
            contact_offset=config.contact_offset,
            meta=meta,
        )
    finally:
        env.close()


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise InputError(f"--out {out} must end in .npz")
    check_outputs({"--out": out, "--out (its .ply cloud)": out.with_suffix(".ply"), "--plot": args.plot},
                  inputs=[args.mesh, args.policy, args.hand_urdf], pictures=["--plot"])
    obj = objects_from_args(args)[0]
    pose = None
    if args.object_pose != "random":
        try:
            pose = parse_pose(args.object_pose)
        except ValueError as e:
            raise InputError(f"--object-pose: {e}") from None
    hand = None
    if args.hand_urdf:
        hand = HandModel.build("right", device=args.device, urdf_path=args.hand_urdf, thumb_rotator=TouchConfig.thumb_rotator)
    run_data = explore(obj, args.explorer, args.steps, args.seed, pose, device=args.device, hand=hand, policy=args.policy)
    write_run(out, run_data)
    write_ply(out.with_suffix(".ply"), run_data.points, run_data.normals)
    print(f"explored {obj.name}: {run_data.meta['steps']} steps, {len(run_data.points)} contacts -> {out} and {out.with_suffix('.ply')}")
    if args.plot:
        plot_run(run_data, obj, args.plot)
        print(f"picture -> {args.plot}")
    return 0


def plot_run(run_data: RunData, obj: ObjectMesh, path) -> None:
    """Picture of a run: the object at its pose, contacts coloured by step, the wrist path;
    three views."""
    from warp_touch.metrics import sample_surface
    from warp_touch.plotting import VIEWS, figure_3d, save_figure, scatter_3d, set_equal_3d

    pose = run_data.object_pose if run_data.object_pose is not None else np.eye(4)
    verts = obj.vertices @ pose[:3, :3].T + pose[:3, 3]
    surface = sample_surface(verts, obj.faces, 3000, seed=0)[0]
    wrist = run_data.wrist_poses[:, :3]
    fig, axes = figure_3d(len(VIEWS), title=f"{obj.name}: {len(run_data.points)} contacts, {len(wrist) - 1} steps")
    for ax, view in zip(axes, VIEWS):
        scatter_3d(ax, surface, size=0.5, color="0.75", alpha=0.4)
        if len(run_data.points):
            ax.scatter(*run_data.points.T, c=run_data.step, cmap="viridis", s=6, depthshade=False)
        ax.plot(*wrist.T, color="tab:red", linewidth=1.0)
        set_equal_3d(ax, np.concatenate([surface, wrist]), view)
    save_figure(fig, path)
