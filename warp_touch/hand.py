"""The PSYONIC Ability Hand model for the batched touch kernels.

:class:`HandModel` is static (one hand shared by all worlds): the finger chains, the proxy
points sampled on the link collision geometry with their FSR regions, and the 30 FSR frames,
as device arrays. It is built from the project's description ``assets/ability_hand_{side}.urdf``
(collision boxes, see ``assets/make_hand.py``) or from any Ability Hand URDF with the same link
and joint names (``urdf_path``, e.g. PSYONIC's own, whose collision meshes are then sampled).

Wrist frame = the hand's base link: +z points along the fingers (``finger_direction``), +y is
the palm normal (the direction the palm faces, ``palm_normal``), x is lateral; the same for the
right and the left hand (the left is the right mirrored in x). The 12 exploration actions are
+- translation along and +- rotation about the wrist x, y and z axes; ``axis_up`` = +z,
``axis_forward`` = +y and ``axis_right`` = up x forward = -x (the right as seen from in front of
the palm, so right x up = forward).

FSR regions (the paper's tip, bottom, left, right) per finger come from the 6 FSR frames of its
link 2: each FSR's outward normal is its frame's +z; tip = the normal most along the fingertip's
long axis, bottom = the pad sensor, the other four are sides, "right" facing up x pad normal
(for index..pinky at rest: wrist -x = ``axis_right``), "left" the opposite side. Every link-2
proxy gets the region of the FSR area it lies in (``_partition``); the nail side and the
proximal end face of link 2 get -1, as do link 1 and the palm (no FSRs there).

Palm FSRs: a description may add frames ``palm_fsr0``, ``palm_fsr1``, ... fixed to the base
(the project's left, holding hand has four on the palm's front face, ``assets/make_hand.py``),
each with its outward normal along its frame's +z. A palm proxy facing a palm FSR's way (within
45 degrees) and within ``PALM_FSR_RADIUS`` of its axis belongs to its region
(``proxy_palm_region``; the nearest axis wins); the kernels do not read them yet.

Cache: what is built from the URDF (Newton parses it, the collision shapes are sampled) is stored
as NumPy arrays in ``<cache>/hand/<key>.npz`` (``warp_touch.cache``; the key is
``hand_cache_key``: this module's source, the URDF's bytes and its mesh files, the build
parameters), so a later build reads them back and imports neither Newton nor trimesh; an
unreadable or ill-shaped entry is rebuilt and rewritten.

Units metres and radians; quaternions are Warp's (x, y, z, w) everywhere.
"""

from __future__ import annotations

import hashlib
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch.assets import ASSET_DIR
from warp_touch.cache import CACHE_ENV, cache_root, read_npz, write_npz_atomic
from warp_touch.errors import InputError
from warp_touch.kernels import hand as hand_kernels

URDF_FINGERS = ("thumb", "index", "middle", "ring", "pinky")
"""Link/joint name prefixes of the fingers in the URDFs, in finger order f = 0..4 (the paper's
order of F = (q1..q5))."""
NUM_FSR = 30

FINGER_DIRECTION = (0.0, 0.0, 1.0)
PALM_NORMAL = (0.0, 1.0, 0.0)

SENSING_MARGIN = 0.015
"""Link-2 proxies up to this far [m] proximal of the innermost FSR (along the fingertip's long
axis) belong to the fingertip's sensing surface."""
BACK_COS = float(np.cos(np.radians(45.0)))
"""Link-2 proxies whose normal is within 45 degrees of the nail side (minus the bottom FSR's
normal) or of the link's proximal end face get no FSR region (-1)."""
PALM_FSR_RADIUS = 0.015
"""Radius [m] of a palm FSR's sensing area about its frame's +z axis."""
PALM_FSR_COS = float(np.cos(np.radians(45.0)))
"""Palm proxies whose normal is within 45 degrees of a palm FSR's normal can belong to its region."""
REGION_LENGTH = 0.005
"""Length [m] that weighs one radian of normal mismatch against distance when a fingertip proxy
picks the FSR whose area it lies in."""


@dataclass
class NewtonHand:
    """A Newton model of the hand replicated over worlds, for eval_fk-based checks.

    ``model`` has one articulation per world with a free base joint (7 coordinates: position,
    quaternion x, y, z, w) followed by the hand's 10 revolute coordinates; ``body_index`` maps a
    link name ("base", "index_L2", "fsr5", ...) to its body index in world 0 (world w adds
    ``w * bodies_per_world``).
    """

    model: newton.Model
    body_index: dict[str, int]
    bodies_per_world: int
    coords_per_world: int
    coord_index: dict[str, int]

    def joint_q(self, wrist_pos: np.ndarray, wrist_quat_xyzw: np.ndarray, joints: dict[str, np.ndarray]) -> wp.array:
        """Newton joint coordinates (W * coords_per_world,) float32 for wrist poses (W, 3),
        (W, 4) quaternions (x, y, z, w) and joint angles ``{"index_q1": (W,), ...}`` [rad]
        (unnamed joints 0)."""
        wrist_pos = np.asarray(wrist_pos, dtype=np.float64).reshape(-1, 3)
        q = np.zeros((wrist_pos.shape[0], self.coords_per_world))
        q[:, 0:3] = wrist_pos
        q[:, 3:7] = np.asarray(wrist_quat_xyzw, dtype=np.float64).reshape(-1, 4)
        for name, value in joints.items():
            q[:, self.coord_index[name]] = value
        return wp.array(q.reshape(-1), dtype=float, device=self.model.device)


@dataclass
class HandModel:
    """Static hand arrays (device) for the touch kernels; see the module docstring for frames.

    Finger f (0..4 = thumb, index, middle, ring, pinky) is a 2-joint chain driven by one bend
    s [rad]: q_j1 = finger_j1_offset[f] + finger_j1_rate[f] * s, q_j2 = finger_j2_offset[f] +
    finger_j2_rate[f] * s. Index..pinky: j1 = s, j2 = mimic * s. Thumb: j1 is the rotator held
    at ``thumb_rotator`` (default its lower limit, -1.74 rad: the thumb opposing the fingers),
    j2 the flexor = s. Link 1 is at X_wrist * finger_X_j1 * rot(finger_axis_j1, q_j1), link 2
    at X_link1 * finger_X_j2 * rot(finger_axis_j2, q_j2) (``warp_touch.kernels.hand``).

    Proxies: palm proxies in [0, finger_proxy_start[0]), finger f's in
    [finger_proxy_start[f], finger_proxy_start[f + 1]).
    """

    side: str
    urdf_path: Path
    device: wp.context.Device
    thumb_rotator: float
    palm_normal: wp.vec3
    """Unit direction the palm faces, wrist frame (+y)."""
    finger_direction: wp.vec3
    """Unit direction along the open fingers, wrist frame (+z)."""
    palm_center: np.ndarray
    """(3,) float64 centroid of the palm's collision surface, wrist frame [m]."""

    finger_X_j1: wp.array  # (5,) transform: joint-1 frame in the wrist frame at q = 0
    finger_axis_j1: wp.array  # (5,) vec3: joint-1 axis in the joint-1 frame
    finger_X_j2: wp.array  # (5,) transform: joint-2 frame in the link-1 frame
    finger_axis_j2: wp.array  # (5,) vec3: joint-2 axis in the joint-2 frame
    finger_j1_offset: wp.array  # (5,) float32 [rad]
    finger_j1_rate: wp.array  # (5,) float32
    finger_j2_offset: wp.array  # (5,) float32 [rad]
    finger_j2_rate: wp.array  # (5,) float32
    finger_s_min: wp.array  # (5,) float32: open bend [rad]
    finger_s_max: wp.array  # (5,) float32: largest bend within both joints' limits [rad]
    finger_s_threshold: wp.array  # (5,) float32: default bend threshold = finger_s_max [rad]
    finger_reach: wp.array  # (5,) float32: upper bound of |dp/ds| over the finger's proxies [m/rad]

    proxy_pos: wp.array  # (P,) vec3: link frame [m]
    proxy_normal: wp.array  # (P,) vec3: outward unit normal, link frame
    proxy_link: wp.array  # (P,) int32: 0 palm (wrist frame), 1 finger link 1, 2 finger link 2
    proxy_finger: wp.array  # (P,) int32: finger 0..4, -1 palm
    proxy_region: wp.array  # (P,) int32: -1 none, 0 tip, 1 bottom, 2 left, 3 right
    finger_proxy_start: wp.array  # (6,) int32

    fsr_names: tuple[str, ...]  # (30,) "fsr0".."fsr29"
    fsr_finger: wp.array  # (30,) int32: finger 0..4
    fsr_link_X: wp.array  # (30,) transform: FSR frame in its finger's link-2 frame
    fsr_normal: wp.array  # (30,) vec3: outward unit normal (the frame's +z), link-2 frame
    fsr_region: wp.array  # (30,) int32: 0 tip, 1 bottom, 2 left, 3 right

    palm_fsr_X: wp.array  # (K,) transform: palm FSR frame in the wrist frame (K = 4 for the left hand, else 0)
    palm_fsr_normal: wp.array  # (K,) vec3: outward unit normal (the frame's +z), wrist frame
    proxy_palm_region: wp.array  # (P,) int32: the palm FSR k whose area a palm proxy lies in, -1 none

    @staticmethod
    def build(
        side: str = "right",
        device=None,
        urdf_path: str | Path | None = None,
        spacing: float = 0.005,
        spacing_link1: float = 0.008,
        spacing_palm: float = 0.012,
        thumb_rotator: float | None = None,
        seed: int = 0,
        cache: bool = True,
    ) -> HandModel:
        """Build the hand from a URDF.

        Args:
            side: "right" (explorer) or "left" (holder): picks the built-in description.
            device: Warp device of the arrays (None: Warp's default device).
            urdf_path: an Ability Hand URDF with the reference's link and joint names to load
                instead of the built-in description (its collision meshes are sampled).
            spacing: proxy spacing on finger link 2, the sensing fingertip [m].
            spacing_link1: proxy spacing on finger link 1 [m].
            spacing_palm: proxy spacing on the palm [m].
            thumb_rotator: thumb_q1 held during bends [rad] (None: its lower limit, opposed).
            seed: seed of the mesh surface sampling (only used for mesh collision shapes).
            cache: read the built arrays from the cache, or build and store them there
                (``hand_cache_key``); False always builds and stores nothing.
        """
        if side not in ("right", "left"):
            raise InputError(f"hand side {side!r} is not known: use 'right' or 'left'")
        path = Path(urdf_path) if urdf_path is not None else ASSET_DIR / f"ability_hand_{side}.urdf"
        if not path.is_file():
            raise InputError(f"hand URDF {path} does not exist: pass an existing Ability Hand URDF file")
        device = wp.get_device(device)
        spacings = (float(spacing_palm), float(spacing_link1), float(spacing))
        rotator = None if thumb_rotator is None else float(thumb_rotator)
        arrays = _cached_hand_arrays(path, spacings, rotator, int(seed), cache)
        return HandModel(
            side=side,
            urdf_path=path,
            device=device,
            thumb_rotator=float(arrays["thumb_rotator"]),
            palm_normal=wp.vec3(*PALM_NORMAL),
            finger_direction=wp.vec3(*FINGER_DIRECTION),
            palm_center=arrays["palm_center"],
            fsr_names=tuple(f"fsr{k}" for k in range(NUM_FSR)),
            **{name: wp.array(arrays[name], dtype=dtype, device=device) for name, (dtype, _) in _DEVICE_ARRAYS.items()},
        )

    @property
    def axis_up(self) -> np.ndarray:
        """(3,) action axis "up" = finger_direction (wrist +z)."""
        return np.array(FINGER_DIRECTION)

    @property
    def axis_forward(self) -> np.ndarray:
        """(3,) action axis "forward" = palm_normal (wrist +y)."""
        return np.array(PALM_NORMAL)

    @property
    def axis_right(self) -> np.ndarray:
        """(3,) action axis "right" = up x forward (wrist -x), so right x up = forward: the right
        as seen from in front of the palm (the right hand's thumb side)."""
        return np.cross(self.axis_up, self.axis_forward)

    def proxy_reach(self) -> np.ndarray:
        """(P,) float32 upper bound of |dp/ds| [m/rad] of every proxy over its finger's whole
        range (0 for the palm); ``finger_reach`` is its per-finger maximum."""
        chains = {
            "axis1": self.finger_axis_j1.numpy(),
            "axis2": self.finger_axis_j2.numpy(),
            "X_j2": self.finger_X_j2.numpy(),
        }
        chains = [{k: v[f] for k, v in chains.items()} for f in range(5)]
        return _proxy_reach(
            self.proxy_pos.numpy(),
            self.proxy_link.numpy(),
            self.proxy_finger.numpy(),
            chains,
            self.finger_j1_rate.numpy(),
            self.finger_j2_rate.numpy(),
        )

    def proxy_points_world(self, wrist_pos, wrist_quat_xyzw, s) -> tuple[np.ndarray, np.ndarray]:
        """World positions and outward normals of all proxies, computed by the Warp kernel.

        Args:
            wrist_pos: (W, 3) wrist positions in world [m].
            wrist_quat_xyzw: (W, 4) wrist orientations, quaternions (x, y, z, w).
            s: (W, 5) finger bends [rad].

        Returns:
            positions (W, P, 3) float32 [m] and unit normals (W, P, 3) float32, world frame.
        """
        wrist_pos = np.asarray(wrist_pos, dtype=np.float32).reshape(-1, 3)
        quat = np.asarray(wrist_quat_xyzw, dtype=np.float32).reshape(-1, 4)
        bend = np.asarray(s, dtype=np.float32).reshape(-1, 5)
        if not (len(wrist_pos) == len(quat) == len(bend)):
            raise InputError("wrist_pos (W,3), wrist_quat_xyzw (W,4) and s (W,5) disagree on W: pass one row per world")
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        wrist = wp.array(np.concatenate([wrist_pos, quat], axis=1), dtype=wp.transform, device=self.device)
        bend = wp.array(bend, dtype=float, device=self.device)
        shape = (len(wrist_pos), self.proxy_pos.shape[0])
        pos = wp.empty(shape, dtype=wp.vec3, device=self.device)
        normal = wp.empty(shape, dtype=wp.vec3, device=self.device)
        hand_kernels.proxy_points_world(self, wrist, bend, pos, normal)
        return pos.numpy(), normal.numpy()

    def proxy_positions_open(self) -> np.ndarray:
        """(P, 3) float32 proxy positions in the wrist frame with every finger open (s_min)."""
        pos, _ = self.proxy_points_world(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), self.finger_s_min.numpy())
        return pos[0]

    def finger_joints(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """URDF joint angles {"thumb_q1": (W,), ..., "pinky_q2": (W,)} [rad] for bends s (W, 5)."""
        s = np.asarray(s, dtype=np.float64).reshape(-1, 5)
        arrays = (self.finger_j1_offset, self.finger_j1_rate, self.finger_j2_offset, self.finger_j2_rate)
        o1, r1, o2, r2 = (a.numpy().astype(np.float64) for a in arrays)
        joints = {}
        for f, name in enumerate(URDF_FINGERS):
            joints[f"{name}_q1"] = o1[f] + r1[f] * s[:, f]
            joints[f"{name}_q2"] = o2[f] + r2[f] * s[:, f]
        return joints

    def to_newton_model(self, num_worlds: int) -> NewtonHand:
        """The hand's URDF as a Newton model with a free base, replicated over ``num_worlds``
        worlds (``newton.ModelBuilder.replicate``), on this hand's device."""
        import newton

        hand = newton.ModelBuilder()
        hand.add_urdf(str(self.urdf_path), floating=True)
        builder = newton.ModelBuilder()
        builder.replicate(hand, num_worlds)
        model = builder.finalize(device=self.device)
        coord_index = {}
        for j in range(hand.joint_count):
            if hand.joint_type[j] == newton.JointType.REVOLUTE:
                coord_index[link_label(hand.joint_label[j])] = hand.joint_q_start[j]
        return NewtonHand(
            model=model,
            body_index={link_label(n): i for i, n in enumerate(hand.body_label)},
            bodies_per_world=hand.body_count,
            coords_per_world=len(hand.joint_q),
            coord_index=coord_index,
        )


_DEVICE_ARRAYS = {
    "finger_X_j1": (wp.transform, (5, 7)),
    "finger_axis_j1": (wp.vec3, (5, 3)),
    "finger_X_j2": (wp.transform, (5, 7)),
    "finger_axis_j2": (wp.vec3, (5, 3)),
    "finger_j1_offset": (float, (5,)),
    "finger_j1_rate": (float, (5,)),
    "finger_j2_offset": (float, (5,)),
    "finger_j2_rate": (float, (5,)),
    "finger_s_min": (float, (5,)),
    "finger_s_max": (float, (5,)),
    "finger_s_threshold": (float, (5,)),
    "finger_reach": (float, (5,)),
    "proxy_pos": (wp.vec3, ("P", 3)),
    "proxy_normal": (wp.vec3, ("P", 3)),
    "proxy_link": (wp.int32, ("P",)),
    "proxy_finger": (wp.int32, ("P",)),
    "proxy_region": (wp.int32, ("P",)),
    "finger_proxy_start": (wp.int32, (6,)),
    "fsr_finger": (wp.int32, (NUM_FSR,)),
    "fsr_link_X": (wp.transform, (NUM_FSR, 7)),
    "fsr_normal": (wp.vec3, (NUM_FSR, 3)),
    "fsr_region": (wp.int32, (NUM_FSR,)),
    "palm_fsr_X": (wp.transform, ("K", 7)),
    "palm_fsr_normal": (wp.vec3, ("K", 3)),
    "proxy_palm_region": (wp.int32, ("P",)),
}
"""HandModel's device arrays: Warp dtype and the shape of the NumPy array they are made from
(P proxies, K palm FSRs). With ``thumb_rotator`` () and ``palm_center`` (3,) they are what is built from the
URDF and cached."""
_HOST_ARRAYS = {"thumb_rotator": (), "palm_center": (3,)}


def hand_cache_key(path: Path, spacings: tuple, thumb_rotator: float | None, seed: int) -> str | None:
    """Cache key of the arrays built from the URDF ``path``: a hash of this module's source, the
    Newton and trimesh versions, the build parameters, the URDF's bytes and those of every file
    it names by a plain path (collision and visual meshes, relative to its folder). None (not
    cached) when the URDF is not well-formed XML or names a file by URI (package://, file:,
    http://), which Newton resolves by rules the key does not follow."""
    from importlib.metadata import version

    urdf = path.read_bytes()
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError:
        return None
    h = hashlib.sha256()
    h.update(Path(__file__).read_bytes())
    h.update(repr((version("newton"), version("trimesh"), spacings, thumb_rotator, seed)).encode())
    h.update(urdf)
    for element in root.iter():
        name = element.get("filename")
        if name is None:
            continue
        if ":" in name.split("/", 1)[0]:
            return None
        asset = path.parent / name
        h.update(name.encode() + b"\0" + (asset.read_bytes() if asset.is_file() else b"(missing)"))
    return h.hexdigest()[:32]


def _cached_hand_arrays(path: Path, spacings: tuple, thumb_rotator: float | None, seed: int, cache: bool) -> dict:
    """``_hand_arrays``, read from ``<cache>/hand/<key>.npz`` when a whole, well-shaped entry is
    there, else built and written there (a failed write only warns)."""
    key = hand_cache_key(path, spacings, thumb_rotator, seed) if cache else None
    file = cache_root() / "hand" / f"{key}.npz"
    if key is not None:
        arrays = read_npz(file)
        if arrays is not None and _well_shaped(arrays):
            return arrays
    arrays = _hand_arrays(path, spacings, thumb_rotator, seed)
    if key is not None:
        try:
            write_npz_atomic(file, **arrays)
        except OSError as e:
            warnings.warn(f"cannot cache the hand model in {file.parent} ({e}); set {CACHE_ENV} to a writable folder", stacklevel=3)
    return arrays


def _well_shaped(arrays: dict) -> bool:
    """Whether ``arrays`` has every array of ``_DEVICE_ARRAYS`` and ``_HOST_ARRAYS`` with its
    shape, numeric, and proxy ranges that end at P."""
    if any(arrays.get(name) is None or arrays[name].ndim != 2 for name in ("proxy_pos", "palm_fsr_X")):
        return False
    count = {"P": arrays["proxy_pos"].shape[0], "K": arrays["palm_fsr_X"].shape[0]}
    shapes = {name: shape for name, (_, shape) in _DEVICE_ARRAYS.items()} | _HOST_ARRAYS
    for name, shape in shapes.items():
        a = arrays.get(name)
        if a is None or a.dtype.kind not in "fi" or a.shape != tuple(count.get(n, n) for n in shape):
            return False
    return int(arrays["finger_proxy_start"][-1]) == count["P"]


def _hand_arrays(path: Path, spacings: tuple, thumb_rotator: float | None, seed: int) -> dict:
    """Build the hand's arrays from the URDF with Newton's parser (``HandModel.build``'s
    arguments; ``spacings`` = (palm, link 1, link 2) [m]): the NumPy arrays of
    ``_DEVICE_ARRAYS`` and ``_HOST_ARRAYS`` (float64 and int32)."""
    import newton

    builder = newton.ModelBuilder()
    try:
        builder.add_urdf(str(path), floating=False)
    except Exception as exc:  # the URDF parser raises many types for a malformed file
        raise InputError(f"hand URDF {path} cannot be read ({exc}): pass a valid Ability Hand URDF") from exc
    bodies = {link_label(name): i for i, name in enumerate(builder.body_label)}
    joint_of = {builder.joint_child[j]: j for j in range(builder.joint_count)}

    chains = [_finger_chain(builder, bodies, joint_of, name) for name in URDF_FINGERS]
    thumb = chains[0]
    rotator = thumb["j1_limit"][0] if thumb_rotator is None else thumb_rotator
    if not thumb["j1_limit"][0] <= rotator <= thumb["j1_limit"][1]:
        limits = thumb["j1_limit"]
        raise InputError(f"thumb rotator {rotator} rad is outside its limits {limits}: pick a value inside")
    offset1 = np.array([rotator] + [0.0] * 4)
    rate1 = np.array([0.0] + [1.0] * 4)
    offset2 = np.array([0.0] + [c["mimic"][0] for c in chains[1:]])
    rate2 = np.array([1.0] + [c["mimic"][1] for c in chains[1:]])
    s_min, s_max = _bend_range(chains, offset1, rate1, offset2, rate2)

    names = [link_label(name) for name in builder.body_label]
    shapes = collision_shapes(builder)
    fsr = _fsrs(builder, bodies, joint_of, chains)
    prx = _proxies(shapes, names, bodies["base"], chains, fsr, spacings, seed)
    reach = _proxy_reach(prx["pos"], prx["link"], prx["finger"], chains, rate1, rate2)
    start = prx["start"]
    palm = _palm_fsrs(builder, bodies, joint_of, prx["pos"][: start[0]], prx["normal"][: start[0]])
    palm_region = np.full(len(prx["pos"]), -1, np.int32)
    palm_region[: start[0]] = palm["region"]
    return {
        "thumb_rotator": np.float64(rotator),
        "palm_center": prx["pos"][: start[0]].mean(axis=0),
        "finger_X_j1": np.stack([c["X_j1"] for c in chains]),
        "finger_axis_j1": np.stack([c["axis1"] for c in chains]),
        "finger_X_j2": np.stack([c["X_j2"] for c in chains]),
        "finger_axis_j2": np.stack([c["axis2"] for c in chains]),
        "finger_j1_offset": offset1,
        "finger_j1_rate": rate1,
        "finger_j2_offset": offset2,
        "finger_j2_rate": rate2,
        "finger_s_min": s_min,
        "finger_s_max": s_max,
        "finger_s_threshold": s_max.copy(),
        "finger_reach": np.array([reach[start[f] : start[f + 1]].max() for f in range(5)]),
        "proxy_pos": prx["pos"],
        "proxy_normal": prx["normal"],
        "proxy_link": prx["link"],
        "proxy_finger": prx["finger"],
        "proxy_region": prx["region"],
        "finger_proxy_start": start,
        "fsr_finger": fsr["finger"],
        "fsr_link_X": fsr["X"],
        "fsr_normal": prx["fsr_normal"],
        "fsr_region": prx["fsr_region"],
        "palm_fsr_X": palm["X"],
        "palm_fsr_normal": palm["normal"],
        "proxy_palm_region": palm_region,
    }


def link_label(name: str) -> str:
    """A Newton body/joint label without its articulation prefix ("ability_hand/fsr3" -> "fsr3")."""
    return name.rsplit("/", 1)[-1]


def _np_transform(X) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (3, 3), translation (3,)) of a Warp transform (p, q xyzw)."""
    X = np.asarray(X, dtype=np.float64)
    return Rotation.from_quat(X[3:7]).as_matrix(), X[0:3]


def _finger_chain(builder, bodies, joint_of, name: str) -> dict:
    """Joint frames, axes, limits and mimic (offset, multiplier) of one finger's 2 joints."""
    import newton

    for link in ("L1", "L2"):
        if f"{name}_{link}" not in bodies:
            raise InputError(
                f"hand URDF has no link {name}_{link}: use an Ability Hand URDF with the reference's link names"
            )
    chain = {"l1": bodies[f"{name}_L1"], "l2": bodies[f"{name}_L2"]}
    for k, body in ((1, chain["l1"]), (2, chain["l2"])):
        j = joint_of[body]
        if builder.joint_type[j] != newton.JointType.REVOLUTE:
            raise InputError(f"hand URDF joint {link_label(builder.joint_label[j])} is not revolute: fix the URDF")
        X_c = np.asarray(builder.joint_X_c[j])
        if not np.allclose(X_c, [0, 0, 0, 0, 0, 0, 1], atol=1e-7):
            raise InputError(
                f"hand URDF joint {link_label(builder.joint_label[j])} has a child offset: use URDF joint frames"
            )
        d = builder.joint_qd_start[j]
        chain[f"X_j{k}"] = np.asarray(builder.joint_X_p[j], dtype=np.float64)
        chain[f"axis{k}"] = np.asarray(builder.joint_axis[d], dtype=np.float64)
        chain[f"j{k}_limit"] = (float(builder.joint_limit_lower[d]), float(builder.joint_limit_upper[d]))
        if k == 2:
            ref = builder.joint_mimic_joint[j]
            chain["mimic"] = tuple(builder.joint_mimic_coeffs[j]) if ref == joint_of[chain["l1"]] else None
    if name != "thumb" and chain["mimic"] is None:
        raise InputError(f"hand URDF joint {name}_q2 does not mimic {name}_q1: add the <mimic> element")
    return chain


def _bend_range(chains, offset1, rate1, offset2, rate2) -> tuple[np.ndarray, np.ndarray]:
    """Bend interval [s_min, s_max] per finger keeping both joints inside their limits."""
    s_min, s_max = np.zeros(5), np.zeros(5)
    for f, c in enumerate(chains):
        lo, hi = -np.inf, np.inf
        for (a, b), o, r in ((c["j1_limit"], offset1[f], rate1[f]), (c["j2_limit"], offset2[f], rate2[f])):
            if r != 0.0:
                s_a, s_b = sorted(((a - o) / r, (b - o) / r))
                lo, hi = max(lo, s_a), min(hi, s_b)
        s_min[f], s_max[f] = max(lo, 0.0), hi
    return s_min, s_max


def collision_shapes(builder) -> dict[int, list[tuple]]:
    """Collision shapes per body: (type, scale (3,), rotation (3, 3), translation (3,), source),
    the type a ``newton.GeoType`` name in lower case ("box", "sphere", "cylinder", "capsule", "mesh")."""
    import newton

    shapes = {}
    for i in range(builder.shape_count):
        if not builder.shape_flags[i] & newton.ShapeFlags.COLLIDE_SHAPES:
            continue
        rot, t = _np_transform(builder.shape_transform[i])
        scale = np.asarray(builder.shape_scale[i], dtype=np.float64)
        shape = (newton.GeoType(builder.shape_type[i]).name.lower(), scale, rot, t, builder.shape_source[i])
        shapes.setdefault(builder.shape_body[i], []).append(shape)
    return shapes


def _grid(n: int) -> np.ndarray:
    """n cell centres in [-1, 1]."""
    return (np.arange(n) + 0.5) / n * 2.0 - 1.0


def _sample_box(h: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    pos, normal = [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        u = _grid(max(1, round(2.0 * h[b] / spacing))) * h[b]
        v = _grid(max(1, round(2.0 * h[c] / spacing))) * h[c]
        uu, vv = (x.ravel() for x in np.meshgrid(u, v))
        for sign in (1.0, -1.0):
            p = np.zeros((len(uu), 3))
            p[:, a], p[:, b], p[:, c] = sign * h[a], uu, vv
            n = np.zeros_like(p)
            n[:, a] = sign
            pos.append(p)
            normal.append(n)
    return np.concatenate(pos), np.concatenate(normal)


def _sample_sphere_cap(r: float, spacing: float, z_sign: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Fibonacci points on a sphere (z_sign None) or on its z_sign hemisphere."""
    area = 4.0 * np.pi * r * r * (1.0 if z_sign is None else 0.5)
    n = max(1, round(area / spacing**2))
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n if z_sign is None else z_sign * (1.0 - k / n)
    phi = np.pi * (1.0 + 5.0**0.5) * k
    rho = np.sqrt(1.0 - z * z)
    normal = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    return r * normal, normal


def _sample_cylinder_side(r: float, hh: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    na = max(3, round(2.0 * np.pi * r / spacing))
    nz = max(1, round(2.0 * hh / spacing))
    ang, z = (x.ravel() for x in np.meshgrid(np.pi * (_grid(na) + 1.0), _grid(nz) * hh))
    normal = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    return np.concatenate([r * normal[:, :2], z[:, None]], axis=1), normal


def _sample_disk(r: float, z: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    pos = [np.zeros((1, 2))]
    for ring in range(1, round(r / spacing) + 1):
        rr = min(ring * spacing, r)
        na = max(3, round(2.0 * np.pi * rr / spacing))
        ang = 2.0 * np.pi * np.arange(na) / na
        pos.append(rr * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    pos = np.concatenate(pos)
    pos = np.concatenate([pos, np.full((len(pos), 1), z)], axis=1)
    normal = np.zeros_like(pos)
    normal[:, 2] = np.sign(z)
    return pos, normal


def _sample_shape(shape, spacing: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and outward normals of one collision shape, in its body's frame."""
    geo, scale, rot, t, source = shape
    if geo == "box":
        p, n = _sample_box(scale, spacing)
    elif geo == "sphere":
        p, n = _sample_sphere_cap(scale[0], spacing, None)
    elif geo in ("cylinder", "capsule"):
        r, hh = scale[0], scale[1]
        parts = [_sample_cylinder_side(r, hh, spacing)]
        for z in (hh, -hh):
            if geo == "cylinder":
                parts.append(_sample_disk(r, z, spacing))
            else:
                cap_p, cap_n = _sample_sphere_cap(r, spacing, np.sign(z))
                parts.append((cap_p + [0.0, 0.0, z], cap_n))
        p, n = (np.concatenate(x) for x in zip(*parts))
    elif geo == "mesh":
        import trimesh

        faces = np.asarray(source.indices).reshape(-1, 3)
        mesh = trimesh.Trimesh(np.asarray(source.vertices) * scale, faces, process=True)
        count = max(1, round(mesh.area / spacing**2))
        p, face = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
        n = mesh.face_normals[face]
    else:
        raise InputError(
            f"hand collision shape type {geo} is not supported: use boxes, spheres, cylinders, capsules or meshes"
        )
    return p @ rot.T + t, n @ rot.T


def shape_sdf(shape, points: np.ndarray) -> np.ndarray:
    """Signed distance [m] of points (N, 3) in the body frame to a primitive collision shape
    (box, sphere, cylinder, capsule); +inf for meshes (never treated as containing a point)."""
    geo, scale, rot, t, _ = shape
    q = (points - t) @ rot
    if geo == "box":
        d = np.abs(q) - scale
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if geo == "sphere":
        return np.linalg.norm(q, axis=1) - scale[0]
    if geo == "cylinder":
        d = np.stack([np.linalg.norm(q[:, :2], axis=1) - scale[0], np.abs(q[:, 2]) - scale[1]], axis=1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if geo == "capsule":
        q[:, 2] -= np.clip(q[:, 2], -scale[1], scale[1])
        return np.linalg.norm(q, axis=1) - scale[0]
    return np.full(len(points), np.inf)


def _sample_link(shapes: list, spacing: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Proxies of one link: samples of every collision shape that lie outside all its other
    shapes (more than 0.1 mm), in the link frame."""
    pos, normal = [], []
    for i, shape in enumerate(shapes):
        p, n = _sample_shape(shape, spacing, seed)
        keep = np.ones(len(p), bool)
        for j, other in enumerate(shapes):
            if j != i:
                keep &= shape_sdf(other, p) > 1e-4
        pos.append(p[keep])
        normal.append(n[keep])
    if not pos:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pos), np.concatenate(normal)


def _proxies(shapes, names, palm_body, chains, fsr, spacings, seed) -> dict:
    """Proxies of the palm, then of each finger's link 1 and link 2, with the FSR regions.

    Returns a dict of NumPy arrays: pos, normal (P, 3) link frame; link, finger, region (P,)
    int32; start (6,) int32; fsr_normal (30, 3) link-2 frame; fsr_region (30,) int32.
    """
    spacing_palm, spacing_link1, spacing_link2 = spacings
    parts = [(palm_body, 0, -1, spacing_palm)]
    for f, c in enumerate(chains):
        parts += [(c["l1"], 1, f, spacing_link1), (c["l2"], 2, f, spacing_link2)]
    out = {key: [] for key in ("pos", "normal", "link", "finger", "region")}
    start = []
    fsr_normal, fsr_region = np.zeros((NUM_FSR, 3)), np.zeros(NUM_FSR, np.int32)
    for body, link, f, spacing in parts:
        p, n = _sample_link(shapes.get(body, []), spacing, seed)
        if len(p) == 0:
            raise InputError(f"hand URDF link {names[body]} has no collision geometry: add one")
        region = np.full(len(p), -1, np.int32)
        if link == 1:
            start.append(sum(len(x) for x in out["pos"]))
        if link == 2:
            ids = np.flatnonzero(fsr["finger"] == f)
            fsr_normal[ids], fsr_region[ids] = _fsr_regions(fsr["pos"][ids], fsr["rot"][ids], chains[f]["axis2"])
            spots = _fsr_spots(fsr["pos"][ids], fsr_normal[ids], _sample_link(shapes[body], 0.001, seed))
            region = _partition(p, n, fsr["pos"][ids], spots, fsr_normal[ids], fsr_region[ids])
        for key, value in (("pos", p), ("normal", n), ("link", np.full(len(p), link)), ("finger", np.full(len(p), f))):
            out[key].append(value)
        out["region"].append(region)
    out = {key: np.concatenate(value) for key, value in out.items()}
    for key in ("link", "finger", "region"):
        out[key] = out[key].astype(np.int32)
    out["start"] = np.array(start + [len(out["pos"])], np.int32)
    out["fsr_normal"], out["fsr_region"] = fsr_normal, fsr_region
    return out


def _fsrs(builder, bodies, joint_of, chains) -> dict:
    """The 30 FSR frames: finger (30,), transform in link 2 (30, 7), rotation (30, 3, 3), position (30, 3)."""
    import newton

    l2_finger = {c["l2"]: f for f, c in enumerate(chains)}
    finger, X = np.zeros(NUM_FSR, np.int32), np.zeros((NUM_FSR, 7))
    for k in range(NUM_FSR):
        body = bodies.get(f"fsr{k}")
        if body is None:
            raise InputError(
                f"hand URDF has no link fsr{k}: use an Ability Hand URDF with the reference's 30 FSR frames"
            )
        j = joint_of[body]
        parent = builder.joint_parent[j]
        if builder.joint_type[j] != newton.JointType.FIXED or parent not in l2_finger:
            raise InputError(f"hand URDF link fsr{k} is not fixed to a finger's link 2: fix the URDF")
        finger[k], X[k] = l2_finger[parent], np.asarray(builder.joint_X_p[j])
    rot = Rotation.from_quat(X[:, 3:7]).as_matrix()
    return {"finger": finger, "X": X, "rot": rot, "pos": X[:, 0:3]}


def _palm_fsrs(builder, bodies, joint_of, pos, normal) -> dict:
    """The palm FSR frames palm_fsr0, palm_fsr1, ... (as many as the URDF has, each fixed to the
    base) and the region of every palm proxy (positions and normals (P_palm, 3), wrist frame).

    Returns X (K, 7) transforms and normal (K, 3) in the wrist frame, region (P_palm,) int32.
    """
    import newton

    X = []
    while (body := bodies.get(f"palm_fsr{len(X)}")) is not None:
        j = joint_of[body]
        if builder.joint_type[j] != newton.JointType.FIXED or builder.joint_parent[j] != bodies["base"]:
            raise InputError(f"hand URDF link palm_fsr{len(X)} is not fixed to the base (palm): fix the URDF")
        X.append(np.asarray(builder.joint_X_p[j], dtype=np.float64))
    X = np.asarray(X, dtype=np.float64).reshape(-1, 7)
    fsr_normal = Rotation.from_quat(X[:, 3:7]).as_matrix()[:, :, 2] if len(X) else np.zeros((0, 3))
    d = pos[:, None, :] - X[None, :, 0:3]
    lateral = np.linalg.norm(d - np.einsum("pkj,kj->pk", d, fsr_normal)[..., None] * fsr_normal, axis=2)
    lateral[(normal @ fsr_normal.T <= PALM_FSR_COS) | (lateral > PALM_FSR_RADIUS)] = np.inf
    region = np.argmin(lateral, axis=1) if len(X) else np.zeros(len(pos), np.int64)
    region = np.where(np.isfinite(lateral.min(axis=1, initial=np.inf)), region, -1)
    return {"X": X, "normal": fsr_normal, "region": region.astype(np.int32)}


def _fsr_regions(pos, rot, axis2) -> tuple[np.ndarray, np.ndarray]:
    """Outward normals and regions of one finger's FSRs (positions (6, 3), rotations (6, 3, 3)
    in link 2) from their frames.

    The outward normal is the FSR frame's +z axis (the reference's convention; of the frame's
    six axis directions it is the one whose ray leaves the reference hull soonest). Tip: the
    normal most along the fingertip's long axis (link-2 origin to the FSRs' centroid); bottom: of
    the others, the normal most perpendicular to the flexion axis; the rest are sides, right
    when the normal points along long axis x bottom normal (the right as seen facing the pad
    with the tip up), else left.
    """
    normals = rot[:, :, 2]
    u = pos.mean(axis=0)
    u /= np.linalg.norm(u)
    region = np.full(len(pos), -1, np.int32)
    tip = int(np.argmax(normals @ u))
    region[tip] = 0
    rest = [k for k in range(len(pos)) if k != tip]
    bottom = rest[int(np.argmin(np.abs(normals[rest] @ axis2)))]
    region[bottom] = 1
    right = np.cross(u, normals[bottom])
    for k in rest:
        if k != bottom:
            region[k] = 3 if normals[k] @ right > 0.0 else 2
    if sorted(set(region.tolist())) != [0, 1, 2, 3]:
        raise InputError(
            "hand URDF FSR frames do not form the tip/bottom/left/right regions: check the FSR orientations"
        )
    return normals, region


def _fsr_spots(pos, normal, surface) -> np.ndarray:
    """Where each FSR's outward ray leaves the link's collision surface: the surface sample
    (``surface`` = (points, normals), dense) ahead of the FSR, facing the same way, nearest to
    its ray. Returns (6, 3) link-2 positions [m]."""
    points, normals = surface
    spots = np.zeros_like(pos)
    for k in range(len(pos)):
        d = points - pos[k]
        t = d @ normal[k]
        off = np.linalg.norm(d - np.outer(t, normal[k]), axis=1)
        off[(t <= 0.0) | (normals @ normal[k] <= 0.0)] = np.inf
        spots[k] = points[np.argmin(off)]
    return spots


def _partition(p, n, fsr_pos, fsr_spot, fsr_normal, fsr_region) -> np.ndarray:
    """Region of every link-2 proxy: the FSR whose area it lies in, the least normal angle [rad]
    + distance to the FSR's surface spot / REGION_LENGTH; -1 on the nail side, the proximal end
    face and beyond SENSING_MARGIN proximal of the FSRs."""
    u = fsr_pos.mean(axis=0)
    u /= np.linalg.norm(u)
    bottom = fsr_normal[fsr_region == 1][0]
    angle = np.arccos(np.clip(n @ fsr_normal.T, -1.0, 1.0))
    dist = np.linalg.norm(p[:, None, :] - fsr_spot[None, :, :], axis=2)
    region = fsr_region[np.argmin(angle + dist / REGION_LENGTH, axis=1)]
    back = (n @ -bottom > BACK_COS) | (n @ -u > BACK_COS) | (p @ u < (fsr_pos @ u).min() - SENSING_MARGIN)
    return np.where(back, -1, region).astype(np.int32)


def _proxy_reach(pos, link, finger, chains, rate1, rate2) -> np.ndarray:
    """Upper bound of |dp/ds| per proxy: |rate1| * (distance from joint-1 axis) + |rate2| *
    (distance from joint-2 axis), the link-2 distance to axis 1 bounded by |t_j2 perp| + |p|."""
    reach = np.zeros(len(pos))
    for f, c in enumerate(chains):
        a1, a2 = np.asarray(c["axis1"]), np.asarray(c["axis2"])
        t = np.asarray(c["X_j2"])[0:3]
        on1, on2 = (finger == f) & (link == 1), (finger == f) & (link == 2)
        p1, p2 = pos[on1], pos[on2]
        reach[on1] = abs(rate1[f]) * np.linalg.norm(p1 - np.outer(p1 @ a1, a1), axis=1)
        t_perp = np.linalg.norm(t - (t @ a1) * a1)
        reach[on2] = abs(rate1[f]) * (t_perp + np.linalg.norm(p2, axis=1)) + abs(rate2[f]) * np.linalg.norm(
            p2 - np.outer(p2 @ a2, a2), axis=1
        )
    return reach.astype(np.float32)
