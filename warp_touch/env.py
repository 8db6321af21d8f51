"""The batched touch-exploration environment: many worlds, each one right Ability Hand (the
explorer) touching one still object.

Layout follows Newton: a static :class:`TouchModel` (hand, objects, workspace planes, config),
a changing :class:`TouchState` (wrist poses, contact buffers, voxel memory, observation
buffers), and :class:`TouchEnv`, which launches the kernels of ``warp_touch.kernels.touch`` and
``warp_touch.kernels.observe``. All arrays are world-major with fixed per-world capacities.

Quasi-static simulation: the object is held still (the holding hand's grasp is assumed rigid),
nothing is integrated in time, and each step is: move the wrist (clipped to the largest safe
fraction), bend every finger until one of its FSR regions fires or it reaches its threshold,
record finger angles F, touch states T, contact points P and normals N, reopen the fingers.
Contact normals come from the hand's kinematics (the firing proxy's surface normal, negated),
never from the object's mesh.

On the CPU the worlds are sharded over Python threads (Warp runs one CPU launch on one thread
and releases the GIL while it runs), ``TouchConfig.threads`` of them.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_touch.errors import InputError
from warp_touch.hand import HandModel
from warp_touch.kernels import memory as memory_kernels
from warp_touch.kernels import observe as observe_kernels
from warp_touch.kernels import touch as touch_kernels
from warp_touch.objects import ObjectMesh
from warp_touch.sdf import ObjectSDF
from warp_touch.transforms import matrix_to_transform, transform_to_matrix

NUM_FINGERS = touch_kernels.NUM_FINGERS
NUM_REGIONS = touch_kernels.NUM_REGIONS
NUM_ACTIONS = touch_kernels.NUM_ACTIONS


@dataclass
class TouchConfig:
    """Settings of the touch simulation (units: metres, radians)."""

    thumb_rotator: float = 0.0
    """Explorer's thumb rotator angle [rad] when the env builds the hand: 0 keeps the thumb
    alongside the palm so that all five fingers can reach a surface the palm faces (at the
    opposing -1.74 rad the open thumb stands 10 cm in front of the wrist, farther than any bent
    finger reaches, and only the thumb could touch)."""
    step_translate: float = 0.01
    """Translation of one translation action [m]."""
    step_rotate: float = 0.1
    """Rotation of one rotation action about the palm centre [rad] (about 5.7 degrees)."""
    contact_tol: float = 0.0015
    """An FSR region fires when a proxy of it comes within this distance of the surface [m]."""
    exact_band: float = 0.0025
    """Signed distances within this band of the surface are exact mesh queries, grid
    interpolation elsewhere [m]; it must exceed ``contact_tol`` and ``move_margin``."""
    move_margin: float = 0.001
    """Wrist moves stop this far from the surface (closest proxy, fingers open) [m]."""
    sweep_resolution: float = 0.004
    """A move is checked at poses at most this far apart in proxy travel [m]."""
    converge_tol: float = 0.0001
    """The finger bend search stops within this distance above ``contact_tol`` [m]."""
    cluster_refine: float = 0.002
    """Proxy clusters whose bounding sphere comes within this of the contact band are resolved
    into their proxies in the bend search [m]: smaller is cheaper per iteration, larger takes
    longer safe steps."""
    probe_travel: float = 0.006
    """Where the bend search's safe steps are short, it probes ahead by a step in which no proxy
    travels more than this beyond its own safe distance [m], and locates a contact the probe
    finds by regula falsi; a surface thinner than this could be passed over."""
    exact_queries: bool = True
    """Exact mesh queries near the surface (True, the default), or the signed-distance grid alone
    (False), which ``train/train_explorer.py`` uses. With the grid alone the finger bend search
    takes the grid's trilinear interpolation for the proxies' distances and checks each firing
    proxy with an exact query at the stop, and the wrist moves keep the grid's lower bound
    of every proxy's distance at least ``move_margin``. ``docs/sim.md`` measures both modes'
    speed and contact fidelity."""
    max_iterations: int = 64
    """Conservative-advancement iterations per sweep (a finger still short of contact then
    stops with reason ``STOP_ITERATIONS``)."""
    voxel_size: float = 0.005
    """Edge of the contact-memory voxels (M and the curiosity visit counts) [m]."""
    memory_radius: float = 0.1
    """Contacts within this distance of the palm centre enter M [m]."""
    max_rotation: float = 1.0
    """Episode ends when the wrist has turned more than this from its start [rad]."""
    max_steps: int = 400
    no_contact_limit: int = 5
    """Episode ends after more than this many consecutive steps without a touch."""
    approach_distance: float = 0.3
    start_clearance: float = 0.05
    """Start gap between the open hand and the object's bounding sphere [m]."""
    start_cone_deg: float = 60.0
    """Start directions lie within this angle of ``explorer_side`` [deg]."""
    explorer_side: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """World direction from the object to the explorer; the holder holds from the other side."""
    workspace_margin: float = 0.2
    """Workspace planes lie this far beyond the object's bounding sphere [m]."""
    holder_plane_offset: float = 0.0
    """The wrist stays on the explorer's side of the plane through the object centre, shifted
    by this distance along ``explorer_side`` [m] (the holder's half of the workspace)."""
    boundary_far: float = 1.0
    """B value along a direction with no plane ahead [m]."""
    contact_capacity: int = 4096
    voxel_capacity: int = 4096
    threads: int = 0
    """CPU threads to shard the worlds over; 0 = one per core (capped by the world count)."""

    @property
    def contact_offset(self) -> float:
        """Distance [m] from a recorded contact, along its normal, to the surface it sensed: the
        middle of the band (``contact_tol``, ``contact_tol + converge_tol``] in which the firing
        proxies stop. The pose estimator takes it as ``contact_offset``."""
        return self.contact_tol + 0.5 * self.converge_tol


@dataclass
class TouchModel:
    """Static data of all worlds (device arrays). W worlds, O objects."""

    hand: HandModel
    hand_data: touch_kernels.HandData
    sdf: ObjectSDF
    params: touch_kernels.TouchParams
    object_index: wp.array  # (W,) int32
    object_centroid: wp.array  # (O,) vec3, object frame [m]
    object_center: wp.array  # (W,) vec3, world [m]
    object_radius: wp.array  # (W,) float32 [m]
    planes: wp.array  # (W, 6) vec4 (n, h), inside: n . x + h >= 0
    voxel_origin: wp.array  # (W,) vec3, world [m]
    fixed_pose: wp.array  # (W,) int32, 1: the object keeps the pose in TouchState.object_pose at resets
    objects: list[ObjectMesh]
    config: TouchConfig
    holder_geometry: touch_kernels.HolderGeometry  # the holder's link boxes per world (inactive without a holder)
    holder_hand: HandModel | None = None  # the holding (left) hand, None without a holder
    holder_data: touch_kernels.HandData | None = None  # its second HandData

    @property
    def num_worlds(self) -> int:
        return self.object_index.shape[0]


@dataclass
class TouchState:
    """Changing data of all worlds (device arrays), updated in place by :meth:`TouchEnv.step`."""

    episode: wp.array  # (W,) int32, episodes started
    step: wp.array  # (W,) int32, steps of the current episode
    no_contact: wp.array  # (W,) int32, consecutive steps without a touch
    object_pose: wp.array  # (W,) transform, object-to-world (xyzw)
    wrist: wp.array  # (W,) transform, wrist (hand base) to world
    wrist_start: wp.array  # (W,) transform, the wrist after the episode's approach
    contacts: memory_kernels.ContactBuffer  # (W, C) contacts of the episode (kernels/memory.py)
    voxels: memory_kernels.VoxelMemory  # (W, H) voxel table: M and the visit counts
    move_fraction: wp.array  # (W,) float32, executed fraction of the last move
    last_action: wp.array  # (W,) int32, the last action carried out, -1 after a reset
    finger_bend: wp.array  # (W, 5) float32, F [rad]
    finger_stop: wp.array  # (W, 5) int32, touch_kernels.STOP_*
    touch: wp.array  # (W, 20) float32, T in {0, 1}
    visits: wp.array  # (W, 5) int32, N(f, T_t) after this step's visit (0: no touch)
    rotation: wp.array  # (W, 3) float32, R [rad]
    boundary: wp.array  # (W, 6) float32, B [m]
    memory: wp.array  # (W, 4) float32, M [m]
    done: wp.array  # (W,) int32
    # the holding hand (``warp_touch.holder``), None without a holder
    holder_wrist: wp.array | None = None  # (W,) transform, holder wrist to world
    holder_bend: wp.array | None = None  # (W, 5) float32, holder finger bends [rad]
    holder_touch: wp.array | None = None  # (W, 24) float32 in {0, 1}: 20 finger regions (finger-major), 4 palm FSRs
    holder_contact_point: wp.array | None = None  # (W, 24) vec3, world [m]: the contact of each firing touch state
    holder_contact_normal: wp.array | None = None  # (W, 24) vec3, estimated outward object normal there


def make_state(W: int, config: TouchConfig, device) -> TouchState:
    """A zeroed :class:`TouchState` of W worlds (identity poses) with ``config``'s capacities."""
    cfg, dev = config, device
    C, H = cfg.contact_capacity, cfg.voxel_capacity

    def z(shape, dtype):
        return wp.zeros(shape, dtype=dtype, device=dev)

    return TouchState(
        episode=z(W, wp.int32), step=z(W, wp.int32), no_contact=z(W, wp.int32),
        object_pose=wp.array(np.tile([0, 0, 0, 0, 0, 0, 1.0], (W, 1)), dtype=wp.transform, device=dev),
        wrist=wp.array(np.tile([0, 0, 0, 0, 0, 0, 1.0], (W, 1)), dtype=wp.transform, device=dev),
        wrist_start=wp.array(np.tile([0, 0, 0, 0, 0, 0, 1.0], (W, 1)), dtype=wp.transform, device=dev),
        contacts=memory_kernels.contact_buffer(W, C, dev), voxels=memory_kernels.voxel_memory(W, H, dev),
        move_fraction=z(W, float), last_action=z(W, wp.int32), finger_bend=z((W, NUM_FINGERS), float),
        finger_stop=z((W, NUM_FINGERS), wp.int32), touch=z((W, NUM_FINGERS * NUM_REGIONS), float),
        visits=z((W, NUM_FINGERS), wp.int32), rotation=z((W, 3), float), boundary=z((W, 6), float),
        memory=z((W, 4), float), done=z(W, wp.int32),
    )


def workspace_planes(center: np.ndarray, radius: np.ndarray, config: TouchConfig) -> np.ndarray:
    """(W, 6, 4) float32 workspace planes (n, h) with inward unit normals n: the wrist must
    satisfy n . x + h >= 0 for all six. Planes: the holder plane through the object centre
    (offset along ``explorer_side``), the far plane on the explorer's side and four side planes,
    each ``radius + workspace_margin`` from the centre."""
    s = np.asarray(config.explorer_side, dtype=np.float64)
    s = s / np.linalg.norm(s)
    helper = np.array([0.0, 0.0, 1.0]) if abs(s[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(s, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(s, e1)
    reach = radius + config.workspace_margin
    planes = []
    for n, h in (
        (s, -(center @ s) - config.holder_plane_offset),
        (-s, center @ s + reach),
        (e1, -(center @ e1) + reach),
        (-e1, center @ e1 + reach),
        (e2, -(center @ e2) + reach),
        (-e2, center @ e2 + reach),
    ):
        planes.append(np.concatenate([np.broadcast_to(n, (len(center), 3)), h[:, None]], axis=1))
    return np.stack(planes, axis=1).astype(np.float32)


class TouchEnv:
    """Batched touch exploration of ``num_worlds`` worlds.

    Args:
        objects: the objects; world w holds ``objects[object_index[w]]`` (default ``w % O``).
        num_worlds: number of parallel worlds W.
        config: :class:`TouchConfig`.
        seed: seeds every random start (object rotation, wrist pose); same seed, same run.
        device: Warp device ("cpu", "cuda:0", ...; None = Warp's default).
        hand: the explorer :class:`HandModel` (default: the built-in right hand).
        object_index: optional (W,) ints.
        holder: a ``warp_touch.holder.HolderConfig`` to add the holding (left) hand to every
            world, whose holding adjustment grasps the object at every reset (``docs/holder.md``);
            None (the default): no holder, the holder's side is the workspace plane.
    """

    def __init__(
        self,
        objects: list[ObjectMesh],
        num_worlds: int,
        config: TouchConfig | None = None,
        seed: int = 0,
        device=None,
        hand: HandModel | None = None,
        object_index=None,
        holder=None,
    ):
        if not isinstance(num_worlds, (int, np.integer)) or isinstance(num_worlds, bool) or num_worlds < 1:
            raise InputError(f"num_worlds must be an integer of at least 1, got {num_worlds!r}")
        if not objects:
            raise InputError("no objects given: pass at least one object mesh")
        self.device = wp.get_device(device)
        self.config = config or TouchConfig()
        cfg = self.config
        if cfg.step_translate <= 0 or cfg.step_rotate <= 0:
            raise InputError("step_translate and step_rotate must be positive")
        if cfg.voxel_capacity & (cfg.voxel_capacity - 1):
            raise InputError(f"voxel_capacity must be a power of two, got {cfg.voxel_capacity}")
        hand = hand or HandModel.build("right", device=self.device, thumb_rotator=cfg.thumb_rotator)
        if object_index is None:
            object_index = np.arange(num_worlds) % len(objects)
        object_index = np.asarray(object_index, dtype=np.int32)
        if object_index.shape != (num_worlds,) or object_index.min() < 0 or object_index.max() >= len(objects):
            raise InputError(f"object_index must hold {num_worlds} indices in [0, {len(objects)})")

        if cfg.exact_band <= cfg.contact_tol + cfg.converge_tol or cfg.exact_band <= cfg.move_margin:
            raise InputError("exact_band must exceed contact_tol + converge_tol and move_margin")
        centroids = np.stack([o.centroid for o in objects])
        radii_o = np.array([np.linalg.norm(o.vertices - o.centroid, axis=1).max() for o in objects])
        self._object_radii = radii_o.astype(np.float32)
        center = np.zeros((num_worlds, 3))
        radius = radii_o[object_index]

        dev = self.device
        self.model = TouchModel(
            hand=hand,
            hand_data=touch_kernels.hand_data(hand, dev),
            sdf=ObjectSDF.build(objects, device=dev, band=cfg.exact_band),
            params=touch_kernels.touch_params(cfg, seed),
            object_index=wp.array(object_index, dtype=wp.int32, device=dev),
            object_centroid=wp.array(centroids, dtype=wp.vec3, device=dev),
            object_center=wp.zeros(num_worlds, dtype=wp.vec3, device=dev),
            object_radius=wp.array(radius, dtype=float, device=dev),
            planes=wp.zeros((num_worlds, 6), dtype=wp.vec4, device=dev),
            voxel_origin=wp.zeros(num_worlds, dtype=wp.vec3, device=dev),
            fixed_pose=wp.zeros(num_worlds, dtype=wp.int32, device=dev),
            objects=list(objects),
            config=cfg,
            holder_geometry=touch_kernels.holder_geometry(num_worlds, device=dev),
        )
        self.state = make_state(num_worlds, cfg, dev)
        self.num_worlds = num_worlds
        self._place_workspaces(center)
        self._reset = wp.ones(num_worlds, dtype=wp.int32, device=dev)
        self._actions = wp.zeros(num_worlds, dtype=wp.int32, device=dev)
        # compile (or load) the kernels once here, not concurrently in the shard threads
        wp.load_module(touch_kernels, device=dev)
        wp.load_module(observe_kernels, device=dev)
        threads = cfg.threads or (os.cpu_count() or 1)
        self._shards = self._make_shards(num_worlds, threads if dev.is_cpu else 1)
        self._pool = ThreadPoolExecutor(len(self._shards)) if len(self._shards) > 1 else None
        self.holder = None
        self.holder_report = None
        if holder is not None:
            from warp_touch.holder import NUM_HOLDER_TOUCH, Holder

            self.holder = Holder(self, holder, seed)
            m = self.model
            m.holder_hand, m.holder_data, m.holder_geometry = self.holder.hand, self.holder.data, self.holder.geometry
            s = self.state
            s.holder_wrist = wp.array(np.tile([0, 0, 0, 0, 0, 0, 1.0], (num_worlds, 1)), dtype=wp.transform, device=dev)
            s.holder_bend = wp.array(np.tile(self.holder.hand.finger_s_min.numpy(), (num_worlds, 1)), dtype=float, device=dev)
            s.holder_touch = wp.zeros((num_worlds, NUM_HOLDER_TOUCH), dtype=float, device=dev)
            s.holder_contact_point = wp.zeros((num_worlds, NUM_HOLDER_TOUCH), dtype=wp.vec3, device=dev)
            s.holder_contact_normal = wp.zeros((num_worlds, NUM_HOLDER_TOUCH), dtype=wp.vec3, device=dev)
            self.holder_report = {"stable": np.zeros(num_worlds, bool), "epsilon": np.zeros(num_worlds),
                                  "resets": np.zeros(num_worlds, np.int64), "rounds": np.zeros(num_worlds, np.int64),
                                  "steps": np.zeros(num_worlds, np.int64)}

    @staticmethod
    def _make_shards(W: int, threads: int) -> list[tuple[int, int]]:
        n = max(1, min(threads, W))
        edges = np.linspace(0, W, n + 1).astype(int)
        return [(int(a), int(b - a)) for a, b in zip(edges[:-1], edges[1:]) if b > a]

    def _launch_shard(self, start: int, count: int, reset: wp.array, actions: wp.array) -> None:
        touch_kernels.touch_step(self.model, self.state, reset, actions, start, count)
        observe_kernels.observe(self.model, self.state, start, count)

    def _run(self, reset: wp.array, actions: wp.array) -> None:
        if self._pool is None:
            for start, count in self._shards:
                self._launch_shard(start, count, reset, actions)
        else:
            futures = [self._pool.submit(self._launch_shard, a, n, reset, actions) for a, n in self._shards[1:]]
            self._launch_shard(*self._shards[0], reset, actions)
            for fut in futures:
                fut.result()

    def reset(self) -> None:
        """Start a new episode in every world (with a holder: and its holding adjustment)."""
        self._reset.fill_(1)
        self._run(self._reset, self._actions)
        self._reset.zero_()
        self._hold(np.ones(self.num_worlds, bool))

    def _hold(self, mask: np.ndarray) -> None:
        """With a holder: the holding adjustment of the worlds in ``mask`` whose explorers have just
        reset; its outcome goes into ``holder_report`` ((W,) "stable", "epsilon", "resets" (object
        poses given up on in the last adjustment), "rounds" (holder starts it ran), "steps"
        (holder actions it took until the stable grasp, all of them where none held)). A world
        left without a stable grasp is done and does not act until a reset grasps it."""
        if self.holder is None:
            return
        worlds = np.flatnonzero(mask)
        result = self.holder.grasp(worlds)
        for key, value in result.items():
            self.holder_report[key][worlds] = value
        failed = worlds[~result["stable"]]
        if len(failed):  # done: the next step with auto_reset tries again from a new pose
            done = self.state.done.numpy()
            done[failed] = 1
            self.state.done.assign(done)

    def step(self, actions, auto_reset: bool = True) -> wp.array:
        """Apply one action per world; returns ``done`` (W,) int32.

        ``actions``: (W,) integers in [0, 12) (a wp.array, NumPy array or torch tensor).
        With ``auto_reset`` the worlds that were done after the previous step start a new
        episode in this call instead of acting (their action is ignored); with a holder that
        episode starts with its holding adjustment, and a world without a stable grasp never acts.
        """
        actions = self._as_actions(actions)
        if self.holder is not None:
            # a world that ended resets with its holding adjustment (explorer reset, then the
            # holder's grasp) and skips this step's action, as a kernel reset would; a world
            # without a stable grasp never acts
            done = self.state.done.numpy().astype(bool) if auto_reset else np.zeros(self.num_worlds, bool)
            self.reset_worlds(done)
            skip = done | (self.model.holder_geometry.active.numpy() == 0)
            if skip.any():
                a = actions.numpy()
                a[skip] = touch_kernels.ACTION_SKIP
                self._actions.assign(a)
                actions = self._actions
            self._reset.zero_()
        elif auto_reset:
            wp.copy(self._reset, self.state.done)
        else:
            self._reset.zero_()
        self._run(self._reset, actions)
        return self.state.done

    def reset_worlds(self, mask) -> None:
        """Start a new episode now in the worlds where the (W,) boolean ``mask`` holds (their
        approach and first touch included); the other worlds are left exactly as they are."""
        mask = np.asarray(mask.cpu() if hasattr(mask, "cpu") else mask).astype(bool)
        if mask.shape != (self.num_worlds,):
            raise InputError(f"the reset mask must hold {self.num_worlds} booleans, got shape {mask.shape}")
        if not mask.any():
            return
        self._reset_explorer(mask)
        self._hold(mask)

    def _reset_explorer(self, mask: np.ndarray) -> None:
        """The explorer's reset (new object pose unless fixed, approach, first touch) of the worlds
        in the (W,) boolean ``mask``; the other worlds are skipped."""
        self._reset.assign(mask.astype(np.int32))
        self._actions.fill_(touch_kernels.ACTION_SKIP)
        self._run(self._reset, self._actions)
        self._reset.zero_()

    def assign_objects(self, worlds, objects) -> None:
        """Give the worlds ``worlds`` (n,) the objects ``objects`` (n,) (indices into the env's
        objects) from their next reset on: the object index, radius, workspace planes and memory
        grid of those worlds follow the new object (the other worlds are left as they are). For
        training on more objects than worlds; reset the worlds right after. InputError with a
        holder (its worlds keep the objects they were built with) or fixed object poses."""
        worlds = np.asarray(worlds, dtype=np.int64).reshape(-1)
        objects = np.asarray(objects, dtype=np.int64).reshape(-1)
        if worlds.shape != objects.shape or (len(worlds) and (worlds.min() < 0 or worlds.max() >= self.num_worlds
                                                              or objects.min() < 0 or objects.max() >= len(self.model.objects))):
            raise InputError(f"assign_objects takes as many world indices in [0, {self.num_worlds}) as object indices "
                             f"in [0, {len(self.model.objects)})")
        if self.holder is not None:
            raise InputError("objects cannot change worlds with a holder: its own worlds keep the objects they were built with")
        if self.model.fixed_pose.numpy()[worlds].any():
            raise InputError("objects cannot change worlds with fixed object poses (set_object_poses): pass None first")
        index = self.model.object_index.numpy()
        index[worlds] = objects
        self.model.object_index.assign(index)
        radius = self.model.object_radius.numpy()
        radius[worlds] = self._object_radii[objects]
        self.model.object_radius.assign(radius)
        self._place_workspaces(self.model.object_center.numpy().astype(np.float64))

    def touch_at(self, wrist_poses) -> None:
        """Place every wrist at ``wrist_poses`` ((W, 7) x y z qx qy qz qw, xyzw, world) and touch
        there without moving: the fingers bend, contacts and observations update, the episode's
        step count stays. The caller is responsible for a pose that does not penetrate."""
        poses = np.asarray(wrist_poses, dtype=np.float32)
        if poses.shape != (self.num_worlds, 7) or not np.isfinite(poses).all():
            raise InputError(f"wrist poses must be finite ({self.num_worlds}, 7) x y z qx qy qz qw rows")
        poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
        self.state.wrist.assign(poses)
        self._reset.zero_()
        self._actions.fill_(touch_kernels.ACTION_TOUCH)
        self._run(self._reset, self._actions)

    def _as_actions(self, actions) -> wp.array:
        if isinstance(actions, wp.array):
            a = actions
            if a.dtype != wp.int32 or a.shape != (self.num_worlds,):
                raise InputError(f"actions must be a ({self.num_worlds},) int32 array")
            check = a.numpy() if self.device.is_cpu else None
        else:
            check = np.asarray(actions.cpu() if hasattr(actions, "cpu") else actions)
            if check.shape != (self.num_worlds,) or not np.issubdtype(check.dtype, np.integer):
                raise InputError(f"actions must be {self.num_worlds} integers, got shape {check.shape} {check.dtype}")
            a = None
        if check is not None and (check.min() < 0 or check.max() >= NUM_ACTIONS):
            raise InputError(f"actions must lie in [0, {NUM_ACTIONS}), got {check.min()}..{check.max()}")
        if a is None:
            self._actions.assign(check.astype(np.int32))
            return self._actions
        return a

    def contacts(self, world: int) -> dict[str, np.ndarray]:
        """The contacts of world ``world`` so far this episode (NumPy copies): "points", "normals",
        "step", "finger", "region" and "on_holder" (1: sensed on the holder; ground truth)."""
        if not isinstance(world, (int, np.integer)) or isinstance(world, bool) or not 0 <= world < self.num_worlds:
            raise InputError(f"world {world!r} is not a world index: pass an integer in [0, {self.num_worlds})")
        c = self.state.contacts
        n = int(c.count.numpy()[world])
        return {
            "points": c.point.numpy()[world, :n].astype(np.float32),
            "normals": c.normal.numpy()[world, :n].astype(np.float32),
            "step": c.step.numpy()[world, :n].astype(np.int32),
            "finger": c.finger.numpy()[world, :n].astype(np.int8),
            "region": c.region.numpy()[world, :n].astype(np.int8),
            "on_holder": c.on_holder.numpy()[world, :n].astype(np.int8),
        }

    def dropped(self) -> dict[str, np.ndarray]:
        """What each world's episode so far could not keep, (W,) int32 counts: "contacts", the
        contacts past the contact buffer's capacity (``contact_capacity``; not in
        :meth:`contacts`), and "voxel_visits", the finger touches in a new voxel after the voxel
        table filled (``voxel_capacity``; left out of M, their curiosity bonus 0)."""
        return {"contacts": self.state.contacts.dropped.numpy().copy(),
                "voxel_visits": self.state.voxels.rejected.numpy().copy()}

    def _place_workspaces(self, center: np.ndarray) -> None:
        """Centre each world's object placement, workspace planes and voxel grid on ``center`` (W, 3)."""
        m, cfg = self.model, self.config
        radius = m.object_radius.numpy().astype(np.float64)
        m.object_center.assign(center)
        m.planes.assign(workspace_planes(center, radius, cfg))
        m.voxel_origin.assign(center - (radius + cfg.workspace_margin + 0.3)[:, None])

    def set_object_poses(self, poses) -> None:
        """Fix the object pose of every world for all later episodes: ``poses`` (W, 4, 4)
        object-to-world matrices (rotation orthonormal), or None to go back to random poses. The
        workspace (start poses, planes, memory grid) follows the object's centroid."""
        if poses is None:
            self.model.fixed_pose.zero_()
            self._place_workspaces(np.zeros((self.num_worlds, 3)))
            return
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (self.num_worlds, 4, 4) or not np.isfinite(poses).all():
            raise InputError(f"object poses must be finite ({self.num_worlds}, 4, 4) matrices")
        rot = poses[:, :3, :3]
        if np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max() > 1e-4:
            raise InputError("object pose rotations must be orthonormal")
        self.state.object_pose.assign(matrix_to_transform(poses))
        self.model.fixed_pose.fill_(1)
        centroids = self.model.object_centroid.numpy()[self.model.object_index.numpy()]
        self._place_workspaces(np.einsum("wij,wj->wi", poses[:, :3, :3], centroids) + poses[:, :3, 3])

    def object_pose_matrix(self, world: int) -> np.ndarray:
        """(4, 4) float64 object-to-world pose of ``world``."""
        return transform_to_matrix(self.state.object_pose.numpy()[world])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

