"""Run files (.npz), point clouds with normals (.ply) and atomic writes.

The ``.npz`` exploration run (every key, dtype, shape and unit: docs/formats.md):

- ``points`` (N, 3) float32, world frame, metres; ``normals`` (N, 3) float32 unit;
  ``step`` (N,) int32; ``finger`` (N,) int8; ``region`` (N,) int8
- ``wrist_poses`` (S, 7) float32, x y z qx qy qz qw (Warp's xyzw quaternion order) per step
- optional: ``viewpoint_origin`` (3,) float32 (the explorer's start position),
  ``object_pose`` (4, 4) float64 (ground-truth object-to-world), ``mesh`` str (the model's path),
  ``free_space`` (M, 3) float32 (world points known to lie outside the object; an extension
  used by synthetic clouds), ``contact_offset`` () float32 (how far, in metres, the object's
  surface lies in front of each contact along its normal: the touch sensor's sensing distance;
  0 when absent; an extension written by ``warp-touch explore``), ``finger_bends`` (S, 5)
  float32 (the explorer's finger bends s [rad] per step, beside ``wrist_poses``: the fingers'
  stops after each step's closing, open at step 0; ``HandModel.finger_joints`` turns them into
  joint angles; a replay needs them to pose the fingers); the holding hand's
  ``HOLDER_RUN_KEYS``: ``holder_wrist_pose`` (7,) float32 and ``holder_finger_bends`` (5,)
  float32 (its grasp), ``holder_points`` / ``holder_normals`` (H, 3) float32 (its own contacts),
  ``on_holder`` (N,) int8 (1: the contact was sensed on the holder; ground truth)
- ``meta`` str, JSON (version, seed, explorer, object, config)

Every write goes to a temporary file in the target's folder and is renamed over the target only
when complete, so an error never leaves a half-written file; several files written as a unit
(``atomic_write_all``) are all written before any is renamed. A target that is a special file
(``/dev/null``, a FIFO) is written directly, never replaced; a symbolic link is followed. New
files get the permissions the process's umask allows (like any other tool's).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from warp_touch.errors import InputError

UNIT_TOLERANCE = 1e-3
"""Largest accepted | ||n|| - 1 | of a stored normal."""

REQUIRED_RUN_KEYS = ("points", "normals", "step", "finger", "region", "wrist_poses")
HOLDER_RUN_KEYS = ("holder_wrist_pose", "holder_finger_bends", "holder_points", "holder_normals", "on_holder")
"""Optional keys of a run explored with a holding hand (``docs/formats.md``)."""


@dataclass
class RunData:
    """One exploration run (see the module docstring for the file layout).

    Attributes:
        points: (N, 3) float32 contact positions, world frame, metres.
        normals: (N, 3) float32 unit contact normals, world frame.
        step: (N,) int32 step at which each contact was recorded.
        finger: (N,) int8 finger index (0 thumb .. 4 pinky; -1 unknown).
        region: (N,) int8 FSR region index (-1 unknown).
        wrist_poses: (S, 7) float32 wrist pose per step, x y z qx qy qz qw (xyzw quaternion).
        viewpoint_origin: (3,) float32 explorer start position, or None.
        object_pose: (4, 4) float64 ground-truth object-to-world, or None.
        mesh: path of the object model, or None.
        free_space: (M, 3) float32 world points known to be outside the object, or None.
        contact_offset: distance [m] from each contact, along its normal, to the object's
            surface it sensed (the simulated FSRs fire ``contact_tol`` in front of the surface).
        meta: JSON-serialisable dict.
        finger_bends: (S, 5) float32 finger bends s [rad] per step (rows of ``wrist_poses``),
            thumb .. little, or None (files written before it was recorded).
        holder: the holding hand's entries {``HOLDER_RUN_KEYS`` name: array} (see
            :func:`check_holder`), empty for a run without a holder.
    """

    points: np.ndarray
    normals: np.ndarray
    step: np.ndarray
    finger: np.ndarray
    region: np.ndarray
    wrist_poses: np.ndarray
    viewpoint_origin: np.ndarray | None = None
    object_pose: np.ndarray | None = None
    mesh: str | None = None
    free_space: np.ndarray | None = None
    contact_offset: float = 0.0
    meta: dict = field(default_factory=dict)
    finger_bends: np.ndarray | None = None
    holder: dict = field(default_factory=dict)


@dataclass
class Cloud:
    """A contact cloud read by :func:`read_cloud`: points (N, 3) float32, unit normals (N, 3)
    float32, world frame, and whatever optional run-file entries the file held (else None)."""

    points: np.ndarray
    normals: np.ndarray
    viewpoint_origin: np.ndarray | None = None
    object_pose: np.ndarray | None = None
    mesh: str | None = None
    free_space: np.ndarray | None = None
    contact_offset: float = 0.0
    meta: dict = field(default_factory=dict)
    holder: dict = field(default_factory=dict)


def _target(path) -> Path:
    """``path`` with symbolic links followed (a link is written through, not replaced)."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def _special(path: Path) -> bool:
    """True for an existing file that is neither a regular file nor a folder (a device, a FIFO)."""
    return path.exists() and not path.is_file() and not path.is_dir()


def _check_writable(name: str, path: Path) -> None:
    """InputError unless a file can be created in ``path``'s folder (tried, then removed: an
    immutable folder or a read-only file system refuses even root) and an existing ``path`` is
    writable, or ``path`` is a writable special file."""
    if _special(path):
        if not os.access(path, os.W_OK):
            raise InputError(f"{name} {path} is a special file that cannot be written; choose another output path")
        return
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"{name} {path} exists and cannot be replaced (read-only or immutable); "
                         "remove it or choose another output path")
    try:
        fd, probe = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".probe")
    except OSError as e:
        raise InputError(f"{name} {path}: folder {path.parent} is not writable ({e.strerror}); "
                         "choose another output path") from None
    os.close(fd)
    os.unlink(probe)


def check_outputs(outputs: dict, inputs=(), pictures=()) -> None:
    """Before any work, refuse output paths that cannot be written or would destroy something:
    ``outputs`` maps an option name (as the user typed it, e.g. ``"--plot"``) to a path or None;
    InputError when an output's folder does not exist or cannot be written to, when it names an
    existing folder, when two outputs are the same file, when an output is one of the ``inputs``
    paths, or when an output named in ``pictures`` has a suffix that is no picture format."""
    for name in pictures:
        if outputs.get(name) is not None:
            from warp_touch.plotting import picture_format  # matplotlib only where a picture is asked for

            picture_format(outputs[name], name)
    seen = {}
    read = {Path(p).resolve(): str(p) for p in inputs if p is not None}
    for name, path in outputs.items():
        if path is None:
            continue
        path = _target(path)
        if not path.parent.is_dir():
            raise InputError(f"{name} {path}: folder {path.parent} does not exist; create it or choose another output path")
        if path.is_dir():
            raise InputError(f"{name} {path} is a folder; pass a file path")
        resolved = path.resolve()
        if resolved in read:
            raise InputError(f"{name} {path} would overwrite the input {read[resolved]}; choose another output path")
        if resolved in seen and not _special(path):
            raise InputError(f"{name} {path} is also the path of {seen[resolved]}; choose different output paths")
        _check_writable(name, path)
        seen[resolved] = name


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_all(writers: dict) -> list[Path]:
    """Write several files as a unit: ``writers`` maps each path to a ``writer_fn(tmp_path)``
    that writes a temporary file in the path's folder (same suffix as the path). Only when every
    writer has finished are the temporary files renamed over their paths (``os.replace``, which
    replaces regular files only: a path that is a special file, such as ``/dev/null``, is
    written directly instead, and a symbolic link is written through). The new files get mode
    0666 less the umask.

    If a writer raises, every temporary file is removed and no path is touched; an ``OSError``
    while writing (a full disk, a vanished folder) becomes an InputError naming the path.
    Returns the paths as ``Path``.
    """
    targets = [(Path(p), _target(p), fn) for p, fn in writers.items()]
    for _, target, _ in targets:
        if not target.parent.is_dir():
            raise InputError(f"folder {target.parent} does not exist; create it or choose another output path")
        if target.is_dir():
            raise InputError(f"{target} is a folder; pass a file path")
    mode = 0o666 & ~_umask()
    temps = []
    try:
        for _, target, fn in targets:
            if _special(target):
                continue
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=f".tmp{target.suffix}")
            os.close(fd)
            temps.append((Path(tmp), target))
            os.chmod(tmp, mode)
        tmp_of = {target: tmp for tmp, target in temps}
        for _, target, fn in targets:
            try:
                fn(tmp_of.get(target, target))
            except OSError as e:
                raise InputError(f"cannot write {target} ({e.strerror or e}); free space or choose another output path") from None
        for tmp, target in temps:
            os.replace(tmp, target)
    finally:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)
    return [path for path, _, _ in targets]


def atomic_write(path, writer_fn: Callable[[Path], None]) -> Path:
    """Write ``path`` atomically: ``writer_fn(tmp_path)`` writes a temporary file in the same
    folder (same suffix as ``path``), which then replaces ``path`` with ``os.replace`` (see
    :func:`atomic_write_all`: special files are written directly, new files respect the umask).

    If ``writer_fn`` raises, the temporary file is removed and ``path`` is left untouched.
    Returns ``path`` as a ``Path``.
    """
    return atomic_write_all({path: writer_fn})[0]


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def read_torch_file(path, what: str, fix: str):
    """What torch saved in ``path`` (tensors and plain data only: ``weights_only``), read onto the
    CPU. InputError, one line naming ``what`` (e.g. "holder policy") and ending in ``fix``, for a
    missing file, a folder and a file torch cannot read (torch is imported here, not at start-up)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} {path} does not exist: {fix}")
    if not path.is_file():
        raise InputError(f"{what} {path} is a folder: {fix}")
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any unreadable file: torch raises pickle, zip and runtime errors alike
        raise InputError(f"{what} {path} is not a readable torch checkpoint ({type(e).__name__}): {fix}") from None


def as_array(name: str, value, dtype, shape: tuple) -> np.ndarray:
    """``value`` as ``dtype`` with ``shape`` (None = any length), finite; else InputError."""
    a = np.asarray(value)
    if a.dtype.kind not in "biuf" or a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise InputError(f"'{name}' has shape {a.shape} and dtype {a.dtype}; it must be a numeric array of shape {want}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise InputError(f"'{name}' contains NaN or inf values; remove or fix those entries")
    if np.dtype(dtype).kind in "iu" and a.size:
        info = np.iinfo(dtype)
        if (a.dtype.kind == "f" and not np.array_equal(a, np.round(a))) or a.min() < info.min or a.max() > info.max:
            raise InputError(f"'{name}' holds values that are not {np.dtype(dtype).name} integers; "
                             f"store integers in [{info.min}, {info.max}]")
    return a.astype(dtype)


def _check_unit(name: str, normals: np.ndarray) -> None:
    if len(normals) and np.max(np.abs(np.linalg.norm(normals.astype(np.float64), axis=1) - 1.0)) > UNIT_TOLERANCE:
        raise InputError(f"'{name}' are not unit vectors (tolerance {UNIT_TOLERANCE}); normalise them before saving")


def check_pose(pose: np.ndarray) -> None:
    """InputError unless ``pose`` (4, 4) is a rigid object-to-world transform."""
    r = pose[:3, :3]
    if not (np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6) and np.allclose(r @ r.T, np.eye(3), atol=1e-4)
            and np.linalg.det(r) > 0.0):
        raise InputError("'object_pose' is not a rigid 4x4 transform (rotation + translation, last row 0 0 0 1); "
                         "pass an object-to-world rigid pose")


MAX_CONTACT_OFFSET = 0.01
"""Largest accepted ``contact_offset`` [m]."""


def check_contact_offset(value, name: str = "'contact_offset'") -> float:
    """``value`` as a contact offset in [0, MAX_CONTACT_OFFSET] metres; else InputError naming it
    as ``name`` (the file key, or the option the user typed)."""
    a = np.asarray(value)
    if a.ndim != 0 or a.dtype.kind not in "biuf" or not np.isfinite(a) or not 0.0 <= float(a) <= MAX_CONTACT_OFFSET:
        raise InputError(f"{name} must be one finite number of metres in [0, {MAX_CONTACT_OFFSET}], got {a.tolist()!r}")
    return float(a)


def check_holder(entries: dict, n: int) -> dict:
    """The holder entries of a run with ``n`` contacts, validated and converted: the present
    ones of ``HOLDER_RUN_KEYS`` ({} for none). ``holder_wrist_pose`` (7,) float32 x y z qx qy qz
    qw (unit quaternion) and ``holder_finger_bends`` (5,) float32 [rad] come together;
    ``holder_points`` and ``holder_normals`` (H, 3) float32 (unit normals) together and only with
    the pose; ``on_holder`` (n,) int8 in {0, 1}. InputError (one line) naming the key otherwise."""
    out = {k: entries[k] for k in HOLDER_RUN_KEYS if entries.get(k) is not None}
    if not out:
        return {}
    if ("holder_wrist_pose" in out) != ("holder_finger_bends" in out):
        raise InputError("a run file's 'holder_wrist_pose' and 'holder_finger_bends' come together; store both or neither")
    if ("holder_points" in out) != ("holder_normals" in out):
        raise InputError("a run file's 'holder_points' and 'holder_normals' come together; store both or neither")
    if "holder_points" in out and "holder_wrist_pose" not in out:
        raise InputError("'holder_points' need the holder's 'holder_wrist_pose' and 'holder_finger_bends'; store them too")
    if "holder_wrist_pose" in out:
        pose = as_array("holder_wrist_pose", out["holder_wrist_pose"], np.float32, (7,))
        if abs(np.linalg.norm(pose[3:].astype(np.float64)) - 1.0) > UNIT_TOLERANCE:
            raise InputError("'holder_wrist_pose' quaternion (qx qy qz qw) is not unit; normalise it")
        out["holder_wrist_pose"] = pose
        out["holder_finger_bends"] = as_array("holder_finger_bends", out["holder_finger_bends"], np.float32, (5,))
    if "holder_points" in out:
        out["holder_points"] = as_array("holder_points", out["holder_points"], np.float32, (None, 3))
        out["holder_normals"] = as_array("holder_normals", out["holder_normals"], np.float32, (len(out["holder_points"]), 3))
        _check_unit("holder_normals", out["holder_normals"])
    if "on_holder" in out:
        mark = as_array("on_holder", out["on_holder"], np.int8, (n,))
        if not np.isin(mark, (0, 1)).all():
            raise InputError("'on_holder' must hold 0 or 1 per contact (1: sensed on the holder)")
        out["on_holder"] = mark
    return out


def _validated(run: RunData) -> RunData:
    points = as_array("points", run.points, np.float32, (None, 3))
    n = len(points)
    normals = as_array("normals", run.normals, np.float32, (n, 3))
    _check_unit("normals", normals)
    step = as_array("step", run.step, np.int32, (n,))
    finger = as_array("finger", run.finger, np.int8, (n,))
    region = as_array("region", run.region, np.int8, (n,))
    wrist = as_array("wrist_poses", run.wrist_poses, np.float32, (None, 7))
    if len(wrist) and np.max(np.abs(np.linalg.norm(wrist[:, 3:].astype(np.float64), axis=1) - 1.0)) > UNIT_TOLERANCE:
        raise InputError("'wrist_poses' quaternions (columns qx qy qz qw) are not unit; normalise them")
    origin = None if run.viewpoint_origin is None else as_array("viewpoint_origin", run.viewpoint_origin, np.float32, (3,))
    pose = None if run.object_pose is None else as_array("object_pose", run.object_pose, np.float64, (4, 4))
    if pose is not None:
        check_pose(pose)
    free = None if run.free_space is None else as_array("free_space", run.free_space, np.float32, (None, 3))
    if run.mesh is not None and not isinstance(run.mesh, (str, os.PathLike)):
        raise InputError(f"'mesh' must be a path string, not {type(run.mesh).__name__}")
    if not isinstance(run.meta, dict):
        raise InputError(f"'meta' must be a dict (stored as JSON), not {type(run.meta).__name__}")
    bends = None if run.finger_bends is None else as_array("finger_bends", run.finger_bends, np.float32, (len(wrist), 5))
    if not isinstance(run.holder, dict):
        raise InputError(f"the run's holder entries must be a dict of {', '.join(HOLDER_RUN_KEYS)}, not {type(run.holder).__name__}")
    return RunData(points, normals, step, finger, region, wrist, origin, pose,
                   None if run.mesh is None else str(run.mesh), free, check_contact_offset(run.contact_offset), dict(run.meta),
                   finger_bends=bends, holder=check_holder(run.holder, n))


def write_run(path, run: RunData) -> Path:
    """Validate ``run`` and write it as a ``.npz`` run file (docs/formats.md), atomically."""
    return atomic_write(path, run_writer(run))


def run_writer(run: RunData) -> Callable[[Path], None]:
    """Validate ``run`` (InputError on any problem) and return the ``writer_fn`` of
    :func:`atomic_write_all` that writes it as a run file."""
    run = _validated(run)
    try:
        meta = json.dumps(run.meta)
    except TypeError as e:
        raise InputError(f"'meta' is not JSON-serialisable ({e}); store only plain numbers, strings, lists and dicts") from None
    arrays = {k: getattr(run, k) for k in REQUIRED_RUN_KEYS}
    for k in ("viewpoint_origin", "object_pose", "free_space", "finger_bends"):
        if getattr(run, k) is not None:
            arrays[k] = getattr(run, k)
    arrays.update(run.holder)
    if run.mesh is not None:
        arrays["mesh"] = np.array(run.mesh)
    if run.contact_offset:
        arrays["contact_offset"] = np.float32(run.contact_offset)
    arrays["meta"] = np.array(meta)

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    return writer


def _check_input_file(path: Path, what: str) -> None:
    """InputError unless ``path`` is an existing regular file (``what`` names what it should hold)."""
    if path.is_dir():
        raise InputError(f"{path} is a folder; pass the path of {what}")
    if not path.exists():
        raise InputError(f"{path} does not exist; pass the path of {what}")
    if not path.is_file():
        raise InputError(f"{path} is not a regular file (a device or a pipe); pass the path of {what}")


def _load_npz(path: Path) -> dict:
    _check_input_file(path, "a run file")
    if not zipfile.is_zipfile(path):
        raise InputError(f"{path} is not an .npz (zip) file; pass a run file written by `warp-touch explore` or np.savez")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise InputError(f"{path} is not a readable .npz ({e}); rewrite it with np.savez without object arrays") from None
    bad = [k for k, v in data.items() if not isinstance(v, np.ndarray)]
    if bad:
        raise InputError(f"{path} is not a readable .npz ({', '.join(bad)} not .npy arrays); rewrite it with np.savez")
    return data


def _string(data: dict, key: str) -> str | None:
    if key not in data:
        return None
    value = data[key]
    if value.dtype.kind not in "US" or value.ndim != 0:
        raise InputError(f"'{key}' must be a string (0-d str array), not {value.dtype} of shape {value.shape}")
    return str(value)


def _meta(data: dict, path: Path) -> dict:
    text = _string(data, "meta")
    if text is None:
        return {}
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"'meta' in {path} is not valid JSON ({e}); store json.dumps(dict)") from None
    if not isinstance(meta, dict):
        raise InputError(f"'meta' in {path} is JSON but not an object; store json.dumps(dict)")
    return meta


def read_run(path) -> RunData:
    """Read and validate a ``.npz`` run file (docs/formats.md); InputError (one line) on any problem."""
    path = Path(path)
    data = _load_npz(path)
    missing = [k for k in REQUIRED_RUN_KEYS if k not in data]
    if missing:
        raise InputError(f"{path} lacks the keys {', '.join(missing)}; a run file needs {', '.join(REQUIRED_RUN_KEYS)}")
    run = RunData(**{k: data[k] for k in REQUIRED_RUN_KEYS},
                  viewpoint_origin=data.get("viewpoint_origin"), object_pose=data.get("object_pose"),
                  mesh=_string(data, "mesh"), free_space=data.get("free_space"),
                  contact_offset=data.get("contact_offset", 0.0), meta=_meta(data, path),
                  finger_bends=data.get("finger_bends"), holder={k: data.get(k) for k in HOLDER_RUN_KEYS})
    return _validated(run)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def write_ply(path, points, normals, extras: dict | None = None, binary: bool = True) -> Path:
    """Write a point cloud with normals as PLY (readable by Open3D and MeshLab), atomically
    (arguments as :func:`ply_writer`'s, after the output ``.ply`` path)."""
    return atomic_write(path, ply_writer(points, normals, extras, binary))


def ply_writer(points, normals, extras: dict | None = None, binary: bool = True) -> Callable[[Path], None]:
    """Validate a point cloud with normals (InputError on any problem) and return the
    ``writer_fn`` of :func:`atomic_write_all` that writes it as PLY.

    Args:
        points: (N, 3) positions, metres (stored as float x y z).
        normals: (N, 3) unit normals (stored as float nx ny nz).
        extras: optional per-point scalar properties {name: (N,) integer or float array}, e.g.
            ``step``, ``finger``, ``region``.
        binary: binary little-endian (default) or ASCII.
    """
    points = as_array("points", points, np.float32, (None, 3))
    normals = as_array("normals", normals, np.float32, (len(points), 3))
    _check_unit("normals", normals)
    columns = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2]),
               ("nx", normals[:, 0]), ("ny", normals[:, 1]), ("nz", normals[:, 2])]
    for name, value in (extras or {}).items():
        value = np.asarray(value)
        columns.append((name, as_array(name, value, value.dtype.newbyteorder("<"), (len(points),))))
    dtype = np.dtype([(name, col.dtype.newbyteorder("<")) for name, col in columns])
    table = np.empty(len(points), dtype=dtype)
    for name, col in columns:
        table[name] = col
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"element vertex {len(points)}"]
    header += [f"property {_PLY_NAMES[dtype[name].str[1:]]} {name}" for name, _ in columns]
    header = ("\n".join(header + ["end_header"]) + "\n").encode("ascii")

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(header)
            if binary:
                f.write(table.tobytes())
            else:
                fmt = ["%d" if dtype[name].kind in "iu" else "%.9g" for name, _ in columns]
                np.savetxt(f, np.column_stack([table[name].astype(np.float64) for name, _ in columns]), fmt=fmt)

    return writer


def _ply_header(f, path: Path) -> tuple[str, list[tuple[str, int, list]]]:
    if f.readline().strip() != b"ply":
        raise InputError(f"{path} is not a PLY file (no 'ply' magic line); pass a .ply point cloud with normals")
    fmt, elements = None, []
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"{path} has no 'end_header' line; the PLY header is truncated")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"{path} has a malformed PLY element line {line.strip()!r}; it must be "
                                 "'element NAME COUNT' with a non-negative integer COUNT")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if len(words) != (5 if len(words) > 1 and words[1] == "list" else 3):
                raise InputError(f"{path} has a malformed PLY property line {line.strip()!r}; it must be "
                                 "'property TYPE NAME' or 'property list COUNT_TYPE TYPE NAME'")
            if words[-1] in [p for p, _ in elements[-1][2]]:
                raise InputError(f"{path} names the PLY property '{words[-1]}' twice in element '{elements[-1][0]}'")
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            elif words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(f"{path} has an unknown PLY property type '{words[1]}'")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path} has PLY format '{fmt}'; only ascii and binary PLY are supported")
    return fmt, elements


def read_ply(path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read the vertex element of a PLY point cloud.

    Returns points (N, 3) float32, unit normals (N, 3) float32 and a dict of the other scalar
    vertex properties (name -> (N,) array). InputError when the file is not a PLY, lacks
    x y z or nx ny nz, or holds non-finite values or non-unit normals.
    """
    path = Path(path)
    _check_input_file(path, "a .ply point cloud")
    size = path.stat().st_size
    with open(path, "rb") as f:
        fmt, elements = _ply_header(f, path)
        table = None
        for name, count, props in elements:
            if any(t is None for _, t in props):
                if name == "vertex":
                    raise InputError(f"{path} has list properties in its vertex element; store scalar properties only")
                if fmt != "ascii":
                    break
            order = ">" if fmt == "binary_big_endian" else "<"
            dtype = np.dtype([(p, order + t) for p, t in props]) if all(t for _, t in props) else None
            # the smallest the element's data can be: binary rows of the dtype's size, ASCII rows of
            # one character and one separator per property; a larger count is a lie of the header
            least = count * (dtype.itemsize if fmt != "ascii" else 2 * max(len(props), 1))
            if least > size - f.tell():
                raise InputError(f"{path} is truncated or its header is wrong: element '{name}' claims {count} rows, "
                                 f"which need at least {least} bytes, and the file has {size - f.tell()} after the header")
            if name == "vertex":
                if fmt == "ascii":
                    rows = [f.readline().split() for _ in range(count)]
                    try:
                        values = np.array(rows, dtype=np.float64).reshape(count, len(props))
                    except ValueError:
                        raise InputError(f"{path} has malformed ASCII vertex rows; rewrite the file") from None
                    table = {p: values[:, i].astype(t) for i, (p, t) in enumerate(props)}
                else:
                    raw = f.read(dtype.itemsize * count)
                    if len(raw) != dtype.itemsize * count:
                        raise InputError(f"{path} is truncated: the vertex data is shorter than the header says")
                    data = np.frombuffer(raw, dtype=dtype)
                    table = {p: data[p].astype(data[p].dtype.newbyteorder("=")) for p in data.dtype.names}
                break
            if fmt == "ascii":
                for _ in range(count):
                    f.readline()
            else:
                f.seek(dtype.itemsize * count, os.SEEK_CUR)
    if table is None:
        raise InputError(f"{path} has no readable 'vertex' element; write the points as PLY vertices")
    for need in (("x", "y", "z"), ("nx", "ny", "nz")):
        if not all(k in table for k in need):
            raise InputError(f"{path} lacks the vertex properties {' '.join(need)}; save the cloud with normals")
    points = as_array("points", np.column_stack([table.pop(k) for k in ("x", "y", "z")]), np.float32, (None, 3))
    normals = as_array("normals", np.column_stack([table.pop(k) for k in ("nx", "ny", "nz")]), np.float32, (None, 3))
    _check_unit("normals", normals)
    return points, normals, table


def read_cloud(path) -> Cloud:
    """Read a contact cloud with normals from a run ``.npz`` (only ``points`` and ``normals``
    are required there; the optional run entries are passed on) or a ``.ply``; InputError on
    any problem, including an empty cloud."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        points, normals, _ = read_ply(path)
        cloud = Cloud(points, normals)
    elif suffix == ".npz":
        data = _load_npz(path)
        missing = [k for k in ("points", "normals") if k not in data]
        if missing:
            raise InputError(f"{path} lacks the keys {', '.join(missing)}; a cloud file needs points (N, 3) and normals (N, 3)")
        points = as_array("points", data["points"], np.float32, (None, 3))
        normals = as_array("normals", data["normals"], np.float32, (len(points), 3))
        _check_unit("normals", normals)
        origin = data.get("viewpoint_origin")
        pose = data.get("object_pose")
        if pose is not None:
            pose = as_array("object_pose", pose, np.float64, (4, 4))
            check_pose(pose)
        free = data.get("free_space")
        cloud = Cloud(points, normals,
                      None if origin is None else as_array("viewpoint_origin", origin, np.float32, (3,)), pose,
                      _string(data, "mesh"), None if free is None else as_array("free_space", free, np.float32, (None, 3)),
                      check_contact_offset(data.get("contact_offset", 0.0)), _meta(data, path),
                      check_holder({k: data.get(k) for k in HOLDER_RUN_KEYS}, len(points)))
    else:
        raise InputError(f"{path} has suffix '{path.suffix}'; pass a run file (.npz) or a point cloud with normals (.ply)")
    if len(cloud.points) == 0:
        raise InputError(f"{path} holds no contact points; explore longer or pass a non-empty cloud")
    return cloud
