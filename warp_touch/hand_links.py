"""The hand's links as triangle meshes and their world poses over a run, for pictures and recordings.

The meshes are the links' collision geometry in the hand's URDF (the built-in description's
boxes, or the meshes of a URDF passed to ``HandModel.build``), in each link's frame; the poses
come from the touch kernels' kinematics (``kernels.hand``) at the run's wrist poses and finger
bends. Units metres; poses x y z qx qy qz qw (Warp's quaternion order).
"""

from __future__ import annotations

import functools
import hashlib
import warnings
from pathlib import Path

import numpy as np
import trimesh
import warp as wp

from warp_touch.cache import CACHE_ENV, cache_root, read_npz, write_npz_atomic
from warp_touch.errors import InputError
from warp_touch.hand import URDF_FINGERS, HandModel, collision_shapes, hand_cache_key, link_label
from warp_touch.kernels import hand as hand_kernels
from warp_touch.metrics import transform_points
from warp_touch.transforms import transform_to_matrix

LINK_NAMES = ("base",) + tuple(f"{name}_L{k}" for name in URDF_FINGERS for k in (1, 2))
"""The 11 links drawn: the palm (the wrist frame) and each finger's two links, thumb first."""


def hand_for_run(run, device=None) -> HandModel:
    """The explorer's hand of a ``RunData``: the built-in right hand with the thumb rotator the
    run's ``meta["config"]`` records (the ``TouchConfig`` default when it records none)."""
    from warp_touch.env import TouchConfig

    rotator = run.meta.get("config", {}).get("thumb_rotator", TouchConfig.thumb_rotator)
    return HandModel.build("right", device=device, thumb_rotator=rotator)


def _shape_mesh(shape) -> trimesh.Trimesh:
    """One collision shape ``(type name, scale, rotation, translation, source)`` as a triangle mesh
    in its body's frame (Newton's conventions: half extents; capsule and cylinder along z)."""
    geo, scale, rot, t, source = shape
    if geo == "box":
        mesh = trimesh.creation.box(extents=2.0 * scale)
    elif geo == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=scale[0])
    elif geo == "cylinder":
        mesh = trimesh.creation.cylinder(radius=scale[0], height=2.0 * scale[1], sections=16)
    elif geo == "capsule":
        mesh = trimesh.creation.capsule(height=2.0 * scale[1], radius=scale[0], count=(8, 8))
    elif geo == "mesh":
        mesh = trimesh.Trimesh(np.asarray(source.vertices) * scale, np.asarray(source.indices).reshape(-1, 3), process=False)
    else:
        raise InputError(f"hand collision shape type {geo} cannot be drawn: use boxes, spheres, cylinders, capsules or meshes")
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    return mesh.apply_transform(transform)


def link_shapes(hand: HandModel) -> dict[str, list[tuple]]:
    """{link name: its collision shapes (``hand.collision_shapes``' tuples, link frame)} for the
    ``LINK_NAMES`` links of ``hand``'s URDF that have collision geometry (read once per URDF
    file and modification time; do not modify the result). Links made of primitive shapes only
    (boxes, spheres, cylinders, capsules: the built-in hands) are cached on disk
    (``<cache>/link_shapes/<key>.npz``, the key ``hand_cache_key``'s hash of the URDF and its
    files, and this module's source), so that reading them needs no URDF parse."""
    path = Path(hand.urdf_path)
    return _urdf_link_shapes(str(path), path.stat().st_mtime_ns)


PRIMITIVES = ("box", "sphere", "cylinder", "capsule")
"""Shape types whose whole description is (scale, rotation, translation): cached by ``link_shapes``."""


@functools.lru_cache(maxsize=8)
def _urdf_link_shapes(path: str, _mtime_ns: int) -> dict[str, list[tuple]]:
    key = hand_cache_key(Path(path), ("link_shapes", hashlib.sha256(Path(__file__).read_bytes()).hexdigest()), None, 0)
    file = cache_root() / "link_shapes" / f"{key}.npz"
    if key is not None:
        shapes = _unpack_shapes(read_npz(file))
        if shapes is not None:
            return shapes
    import newton

    builder = newton.ModelBuilder()
    builder.add_urdf(path, floating=False)
    names = [link_label(name) for name in builder.body_label]
    shapes = {names[body]: shapes for body, shapes in collision_shapes(builder).items() if names[body] in LINK_NAMES}
    if key is not None and all(shape[0] in PRIMITIVES for link in shapes.values() for shape in link):
        try:
            write_npz_atomic(file, **_pack_shapes(shapes))
        except OSError as e:
            warnings.warn(f"cannot cache the hand's link shapes in {file.parent} ({e}); set {CACHE_ENV} to a writable folder",
                          stacklevel=4)
    return shapes


def _pack_shapes(shapes: dict[str, list[tuple]]) -> dict[str, np.ndarray]:
    """Primitive link shapes as arrays, one row per shape in link order: "link" (n,) its index in
    ``LINK_NAMES``, "type" (n,) its index in ``PRIMITIVES``, "scale" (n, 3), "rot" (n, 3, 3), "t" (n, 3)."""
    rows = [(LINK_NAMES.index(name), PRIMITIVES.index(geo), scale, rot, t)
            for name, link in shapes.items() for geo, scale, rot, t, _source in link]
    return {"link": np.array([r[0] for r in rows], np.int64), "type": np.array([r[1] for r in rows], np.int64),
            "scale": np.array([r[2] for r in rows], np.float64).reshape(-1, 3),
            "rot": np.array([r[3] for r in rows], np.float64).reshape(-1, 3, 3),
            "t": np.array([r[4] for r in rows], np.float64).reshape(-1, 3)}


def _unpack_shapes(arrays: dict | None) -> dict[str, list[tuple]] | None:
    """``_pack_shapes``' inverse (sources None), or None for a missing or ill-shaped entry."""
    if arrays is None or set(arrays) != {"link", "type", "scale", "rot", "t"}:
        return None
    n = len(arrays["link"])
    if n == 0 or arrays["type"].shape != (n,) or arrays["scale"].shape != (n, 3) or arrays["rot"].shape != (n, 3, 3) \
            or arrays["t"].shape != (n, 3) or not (0 <= arrays["link"]).all() or not (arrays["link"] < len(LINK_NAMES)).all() \
            or not (0 <= arrays["type"]).all() or not (arrays["type"] < len(PRIMITIVES)).all():
        return None
    shapes = {}
    for i in range(n):
        shapes.setdefault(LINK_NAMES[arrays["link"][i]], []).append(
            (PRIMITIVES[arrays["type"][i]], arrays["scale"][i], arrays["rot"][i], arrays["t"][i], None))
    return shapes


def link_meshes(hand: HandModel) -> dict[str, trimesh.Trimesh]:
    """{link name: its collision geometry as one triangle mesh in the link's frame [m]} for the
    ``LINK_NAMES`` links of ``hand``'s URDF."""
    meshes = {name: trimesh.util.concatenate([_shape_mesh(s) for s in shapes]) for name, shapes in link_shapes(hand).items()}
    missing = [name for name in LINK_NAMES if name not in meshes]
    if missing:
        raise InputError(f"hand URDF {hand.urdf_path} has no collision geometry on {', '.join(missing)}; "
                         "pass an Ability Hand URDF with collision shapes on every link")
    return meshes


def link_poses(hand: HandModel, wrist_poses: np.ndarray, finger_bends: np.ndarray) -> dict[str, np.ndarray]:
    """{link name: (S, 7) float64 world poses x y z qx qy qz qw} of the ``LINK_NAMES`` links at
    S wrist poses (S, 7) (x y z qx qy qz qw) and finger bends (S, 5) [rad], from the touch
    kernels' kinematics (``kernels.hand.link_transforms_world``)."""
    wrist_poses = np.asarray(wrist_poses, dtype=np.float32).reshape(-1, 7)
    finger_bends = np.asarray(finger_bends, dtype=np.float32).reshape(-1, 5)
    if len(wrist_poses) != len(finger_bends):
        raise InputError(f"{len(wrist_poses)} wrist poses but {len(finger_bends)} finger bends: pass one of each per step")
    wrist_poses = wrist_poses.copy()
    wrist_poses[:, 3:] /= np.linalg.norm(wrist_poses[:, 3:], axis=1, keepdims=True)
    links = wp.empty((len(wrist_poses), len(LINK_NAMES)), dtype=wp.transform, device=hand.device)
    hand_kernels.link_transforms_world(hand, wp.array(wrist_poses, dtype=wp.transform, device=hand.device),
                                       wp.array(finger_bends, dtype=float, device=hand.device), links)
    links = links.numpy().astype(np.float64)
    return {name: links[:, k] for k, name in enumerate(LINK_NAMES)}


def posed_link_vertices(meshes: dict[str, trimesh.Trimesh], poses: dict[str, np.ndarray], step: int) -> dict[str, np.ndarray]:
    """{link name: (V, 3) world vertices [m] of its mesh at row ``step`` of ``poses``}."""
    return {name: transform_points(transform_to_matrix(poses[name][step]), mesh.vertices) for name, mesh in meshes.items()}
