"""``warp-touch bench sim``: env-steps per second and memory over world counts and meshes.

Every configuration runs twice, with exact mesh queries near the surface (``TouchConfig``'s
default) and with the grid alone (``exact_queries=False``, as the training script runs).
Objects: the demo primitive, a 16k-triangle YCB mesh from ``../shared/assets/ycb_dev`` (when
present beside the checkout or under ``$WARP_TOUCH_YCB_DEV``), and that mesh decimated to about
1k triangles, subdivided to 262k and that decimated to about 100k, to show how the cost per
step depends on the triangle count. Each configuration runs random actions with auto-reset, after a warm-up step
that compiles the kernels and bakes (or loads) the signed-distance grids.

``queries`` is "exact" or "grid"; ``steps_per_s`` counts env steps (one touch step of one world each); ``peak_mem_mb`` is the
process's peak resident memory so far (configurations run in increasing world count per object),
``state_mb`` the env's own arrays.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
import warp as wp
from tqdm import tqdm

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import RandomExplorer
from warp_touch.objects import DEMO_OBJECT, ObjectMesh, load_mesh, load_object

YCB_MESH = "003_cracker_box.obj"
MAX_WORLDS = 65_536
"""Most worlds ``bench sim`` runs in one configuration."""


def _ycb_dev_dir() -> Path | None:
    env = os.environ.get("WARP_TOUCH_YCB_DEV")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / "shared" / "assets" / "ycb_dev")
    candidates.append(Path.cwd().parent / "shared" / "assets" / "ycb_dev")
    return next((c for c in candidates if (c / YCB_MESH).exists()), None)


def _decimated(mesh: ObjectMesh, triangles: int, name: str) -> ObjectMesh:
    o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
    o3 = o3.simplify_quadric_decimation(triangles)
    return ObjectMesh(f"{name}_{len(o3.triangles)}", np.asarray(o3.vertices), np.asarray(o3.triangles), mesh.source, watertight=False)


def _subdivided(mesh: ObjectMesh, triangles: int) -> ObjectMesh:
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    while len(tm.faces) < triangles:
        tm = tm.subdivide()
    return ObjectMesh(f"{mesh.name}_{len(tm.faces)}", tm.vertices, tm.faces, mesh.source, watertight=mesh.watertight)


def _state_bytes(env: TouchEnv) -> int:
    """Bytes of the env's state arrays (all worlds)."""
    s = env.state
    arrays = [a for a in vars(s).values() if isinstance(a, wp.array)]
    arrays += [a for struct in (s.contacts, s.voxels) for a in vars(struct).values() if isinstance(a, wp.array)]
    return sum(a.capacity for a in arrays)


def _state_mb(env: TouchEnv) -> float:
    return _state_bytes(env) / 2**20


def available_memory(device) -> int:
    """Bytes free for new arrays on ``device``: a CUDA device's free memory, else the host's
    ``MemAvailable`` from /proc/meminfo (free physical pages from ``os.sysconf`` where there is none)."""
    device = wp.get_device(device)
    if device.is_cuda:
        return int(device.free_memory)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(worlds: int, device=None) -> int:
    """Refuse (InputError) ``worlds`` worlds whose state would not fit in the memory available;
    return the estimate in bytes: the state of a one-world env, measured, times ``worlds``."""
    env = TouchEnv([load_object(DEMO_OBJECT)], 1, device=device)
    try:
        per_world = _state_bytes(env)
    finally:
        env.close()
    need, free = per_world * worlds, available_memory(device)
    if need > free:
        raise InputError(f"--worlds {worlds:,} needs about {need / 2**30:.1f} GiB of state ({per_world / 2**20:.2f} MiB a world) "
                         f"but {free / 2**30:.1f} GiB is available: pass fewer worlds")
    return need


def bench_one(obj: ObjectMesh, worlds: int, steps: int, device=None, seed: int = 0, exact: bool = True) -> dict:
    env = TouchEnv([obj], worlds, seed=seed, device=device, config=TouchConfig(exact_queries=exact))
    try:
        agent = RandomExplorer(env, seed=seed)
        env.reset()
        env.step(agent.act())
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(agent.act())
        wp.synchronize_device(env.device)
        dt = time.perf_counter() - t0
        return {
            "bench": "sim",
            "object": obj.name,
            "triangles": int(len(obj.faces)),
            "worlds": worlds,
            "queries": "exact" if exact else "grid",
            "steps_per_s": worlds * steps / dt,
            "peak_mem_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "state_mb": _state_mb(env),
            "threads": len(env._shards),
        }
    finally:
        env.close()


def run(args) -> int:
    try:
        worlds = [int(w) for w in args.worlds.split(",")]
    except ValueError:
        raise InputError(f"--worlds {args.worlds!r} must be comma-separated integers") from None
    if not worlds or min(worlds) < 1 or args.steps < 1:
        raise InputError("--worlds must be positive integers and --steps at least 1")
    if max(worlds) > MAX_WORLDS:
        raise InputError(f"--worlds {max(worlds):,} is more than the {MAX_WORLDS:,} worlds bench sim runs: pass fewer worlds")
    if args.ycb_dir is not None and not (Path(args.ycb_dir) / YCB_MESH).is_file():
        raise InputError(f"--ycb-dir {args.ycb_dir} holds no {YCB_MESH}; pass the folder of the YCB development meshes")
    check_memory(max(worlds), args.device)
    objects = [load_object(DEMO_OBJECT)]
    ycb = Path(args.ycb_dir) if args.ycb_dir is not None else _ycb_dev_dir()
    if ycb is None:
        print(f"bench sim: no {YCB_MESH} found (pass --ycb-dir DIR); only the primitive is measured", file=sys.stderr)
        extra = []
    else:
        mesh = load_mesh(ycb / YCB_MESH)
        objects.append(mesh)
        fine = _subdivided(mesh, 100_000)
        extra = [_decimated(mesh, 1000, mesh.name), _decimated(fine, 100_000, mesh.name), fine]
    configs = [(o, w, e) for o in objects for w in worlds for e in (True, False)] + [(o, 256, e) for o in extra for e in (True, False)]
    rows = []
    for obj, w, exact in tqdm(configs, desc="bench sim", unit="config", file=sys.stderr):
        rows.append(bench_one(obj, w, args.steps, device=args.device, exact=exact))
    measured = sorted({r["object"] for r in rows})
    if args.json:
        print(json.dumps({"rows": rows, "objects": measured, "ycb_dir": None if ycb is None else str(ycb)}))
    else:
        print(f"measured: {', '.join(measured)}" + ("" if ycb is None else f" (YCB mesh from {ycb})"))
        print(f"{'object':28s} {'triangles':>9s} {'worlds':>6s} {'queries':>7s} {'steps/s':>10s} {'peak MB':>8s} {'state MB':>8s}")
        for r in rows:
            print(f"{r['object']:28s} {r['triangles']:9d} {r['worlds']:6d} {r['queries']:>7s} {r['steps_per_s']:10.0f} "
                  f"{r['peak_mem_mb']:8.0f} {r['state_mb']:8.1f}")
    return 0
