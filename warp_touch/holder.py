"""The holding hand: the project's left Ability Hand holding the object from the side opposite the
explorer, and the holding adjustment that brings it to a stable grasp (the paper's "Holding
Adjustment").

Set-up (``docs/holder.md``): both hands start on opposite sides of a randomly posed object, palms
towards it. The explorer approaches along its palm normal and stops at its first contact
(``touch_step_kernel``'s reset), then holds still as support. The holder starts at a random wrist
pose on the far side (a direction within ``HolderConfig.cone_deg`` of the side opposite the
explorer, random roll), approaches along its palm normal until it meets the object and closes its
fingers (the same kernel's reset of a holder world, with the holder's ``HandData``). Then, until
its grasp is stable, a chooser picks one of its 12 actions (the explorer's: 1 cm translations
and 0.1 rad rotations of the wrist, clipped against the object) and the holder world steps
(move, then every finger closes until an FSR fires: the same kernel), up to
``HolderConfig.adjust_steps`` actions per start; then a new start (``rounds`` starts per object
pose), then a new object pose (``max_poses``). The grasp is stable when the Ferrari-Canny epsilon
of both hands' contacts (``warp_touch.grasp``) is > 0 (force closure) and the two hands stay
``hand_clearance`` apart. The choosers (``HolderConfig.mode``):

- ``"scripted"``, the expert (privileged: the mesh and the pose): a one-step lookahead that
  simulates each of the 12 actions from the holder's current state as 12 extra worlds of the
  same launch and takes the one whose outcome has the largest signed Ferrari-Canny distance
  (``grasp.grasp_distance``; outcomes that break the hands' clearance are excluded unless all
  do). It can label any state, so it records demonstrations and relabels DAgger's states.
- ``"naive"``, the baseline: closes along its palm normal from each start and never adjusts.
- ``"random"``, the baseline of a chooser that knows nothing: each action uniformly at random
  (the Holder's seeded generator), so a policy's gain over it is what its observation told it.
- ``"policy"``, the imitation-trained MLP (``warp_touch.holder_policy``) on the holder's own
  observation (``holder_observation``: F, R, T and the last action A, 44 floats).

The holder's worlds are ``SLOTS`` per env world, world-major: slot 0 of world w (``w * SLOTS``)
is its holder, slots 1..12 the expert's lookahead of actions 0..11. The holder's touch states are
24 per world (its 20 finger FSR regions, finger-major as the explorer's, then its 4 palm FSRs):
a palm FSR fires where a palm proxy in its area lies within the contact band of the object
(``contact_tol + converge_tol``), recorded at its nearest proxy.
Units metres, radians; poses x y z qx qy qz qw (Warp's quaternion order).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import warp as wp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from warp_touch import grasp
from warp_touch.errors import InputError
from warp_touch.hand import HandModel
from warp_touch.hand_links import LINK_NAMES, link_shapes
from warp_touch.kernels import hand as hand_kernels
from warp_touch.kernels import touch as touch_kernels
from warp_touch.transforms import matrix_to_transform, transform_to_matrix

NUM_PALM_FSRS = 4
NUM_HOLDER_TOUCH = touch_kernels.NUM_FINGERS * touch_kernels.NUM_REGIONS + NUM_PALM_FSRS
"""Touch states of the holder: 20 finger FSR regions and 4 palm FSRs (T in B^24)."""
NUM_HOLDER_ACTIONS = int(touch_kernels.NUM_ACTIONS)
SLOTS = 1 + NUM_HOLDER_ACTIONS
"""Holder worlds per env world: the holder itself, then the expert's lookahead of each action."""
MODES = ("scripted", "naive", "random", "policy")
EXPLORER_APPROACHES = 3
"""Approaches of the explorer per object pose until it touches; a pose at which none touched
fails without a holder start."""


@dataclass
class HolderConfig:
    """Settings of the holding hand and its holding adjustment (units: metres, degrees)."""

    mode: str = "scripted"
    """Who picks the holder's actions: "scripted" (the expert's one-step lookahead), "naive"
    (close along the palm normal, no adjustment), "random" (uniformly random actions, seeded) or
    "policy" (the imitation-trained policy)."""
    policy: object = None
    """With mode "policy": a policy file (``train/train_holder.py``), None for the shipped one,
    or a ``warp_touch.holder_policy.HolderPolicy`` (training passes its current network)."""
    adjust_steps: int = 12
    """Holder actions per start before the attempt starts again from a new start pose."""
    rounds: int = 3
    """Starts per object pose before the world resets with a new object pose."""
    max_poses: int = 8
    """Object poses (resets) tried per world before its grasp attempt counts as failed."""
    cone_deg: float = 45.0
    """Holder start directions lie within this angle of the side opposite ``explorer_side``."""
    thumb_rotator: float | None = 0.0
    """Holder thumb rotator angle [rad]: 0 (the default) keeps the thumb alongside the palm, as the
    explorer's, so the palm and all five fingers close on the face the palm meets (the opposed
    thumb, None, stands in front of the palm and stops the approach early; ``docs/holder.md``
    compares the two); None: its lower limit, the thumb opposing the fingers."""
    friction: float = grasp.DEFAULT_FRICTION
    """Coulomb friction coefficient of the grasp's contacts (the epsilon's friction cones)."""
    hand_clearance: float = 0.02
    """A grasp counts only where every proxy of one hand lies at least this far from every
    proxy of the other (open and closed fingers) [m]: more than the two proxy sets' covering
    radii (palm proxies 12 mm apart, so no surface point is more than about 8.5 mm from a proxy)
    together, so no link of one hand can enter a link of the other."""
    max_object_radius: float = 0.2
    """Objects whose bounding radius about the centroid exceeds this are too large for the two
    hands [m]: a set limit of about the two open hands' spans, not derived from their kinematics."""


def check_holder_config(config: HolderConfig) -> HolderConfig:
    """``config`` when its settings are usable, else ``InputError`` naming the setting."""
    if config.mode not in MODES:
        raise InputError(f"holder mode {config.mode!r} is not known: use one of {', '.join(MODES)}")
    if config.policy is not None and config.mode != "policy":
        raise InputError(f"a holder policy was given with holder mode {config.mode!r}: it is used only with mode policy "
                         "(--holder-policy needs --holder policy)")
    for name in ("adjust_steps", "rounds", "max_poses"):
        value = getattr(config, name)
        least = 0 if name == "adjust_steps" else 1
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < least:
            raise InputError(f"holder {name} must be an integer of at least {least}, got {value!r}")
    if not 0.0 < config.cone_deg <= 90.0:
        raise InputError(f"holder cone_deg must lie in (0, 90] degrees, got {config.cone_deg!r}")
    if not config.friction >= 0.0:
        raise InputError(f"holder friction must be >= 0, got {config.friction!r}")
    if not config.hand_clearance >= 0.0 or not config.max_object_radius > 0.0:
        raise InputError("holder hand_clearance must be >= 0 and max_object_radius > 0 (metres)")
    return config


def holder_observation(wrist, wrist_start, bend, touch, last_action, axes) -> np.ndarray:
    """The holder's observation, the paper's F, R, T and its last action A: (N, 44) float32 of its
    finger bends ``bend`` (N, 5) [rad], its wrist rotation relative to its start (the rotation
    vector of ``q_start^-1 q`` on the action axes right, up, forward, as the explorer's R) from
    its wrist poses ``wrist`` and ``wrist_start`` (N, 7) x y z qx qy qz qw, its touch states
    ``touch`` (N, 24) in {0, 1}, and the one-hot (12) of its last action ``last_action`` (N,)
    int (the touch kernel's, -1 after a start: all zeros; as the explorer's A). ``axes`` (3, 3):
    the action axes in the wrist frame, one per row."""
    wrist, wrist_start = np.asarray(wrist, dtype=np.float64), np.asarray(wrist_start, dtype=np.float64)
    rel = Rotation.from_quat(wrist_start[:, 3:7]).inv() * Rotation.from_quat(wrist[:, 3:7])
    rotation = rel.as_rotvec() @ np.asarray(axes, dtype=np.float64).T
    last = np.asarray(last_action, dtype=np.int64)
    one_hot = (last[:, None] == np.arange(NUM_HOLDER_ACTIONS)[None, :]).astype(np.float64)
    return np.concatenate([np.asarray(bend, dtype=np.float64), rotation, np.asarray(touch, dtype=np.float64), one_hot],
                          axis=1).astype(np.float32)


class Holder:
    """The holding hand of a ``warp_touch.env.TouchEnv``: its hand model, its ``HandData``, its
    worlds (``SLOTS`` per env world, world-major: slot 0 the holder, slots 1..12 the expert's
    lookahead) sharing the env's object signed-distance data, and its chooser.

    Built by ``TouchEnv(..., holder=HolderConfig())``; :meth:`grasp` runs the holding adjustment.
    For training (``train/train_holder.py``): where ``record`` is a list, every state in which a
    chooser acts appends (observations (n, 44), the expert's actions (n,), its scores of all 12
    actions (n, 12), ``expert_outcomes``' "score"); in mode "policy"
    ``expert_share`` is the probability that the expert's action is taken instead of the
    policy's (DAgger's mixing; 0 by default), ``temperature`` > 0 draws the policy's action from
    its softmax at that temperature (``HolderPolicy.sample``; 0, the default: its greedy action),
    and where ``trace`` is a list every state in which it acts appends (env worlds (n,), their
    start counts so far in this adjustment (n,) (the ``grasp`` result's "rounds" then), observations (n,
    44), the actions taken (n,)), without the expert's lookahead (self-imitation's collections).
    """

    def __init__(self, env, config: HolderConfig, seed: int):
        from warp_touch.env import TouchModel, make_state

        self.config = check_holder_config(config)
        self.env = env
        m, cfg, dev = env.model, env.config, env.device
        radius = m.object_radius.numpy()
        if radius.max() > config.max_object_radius:
            big = int(np.argmax(radius))
            name = m.objects[int(m.object_index.numpy()[big])].name
            raise InputError(f"object {name} (radius {radius[big]:.3f} m) is too large for the two hands: "
                             f"the holder grasps objects up to {config.max_object_radius} m radius (HolderConfig.max_object_radius); "
                             "--holder none explores it without the holder")
        self.policy = None
        if config.mode == "policy":
            from warp_touch.holder_policy import HolderPolicy, load_holder_policy

            self.policy = config.policy if isinstance(config.policy, HolderPolicy) else load_holder_policy(config.policy)
        self.record = None
        self.expert_share = 0.0
        self.temperature = 0.0
        self.trace = None
        self._trees: dict[int, cKDTree] | None = None  # inside grasp: the explorers' trees
        self.rng = np.random.default_rng([seed, 2])
        """The generator of DAgger's mixing draws (``expert_share``), the policy's samples
        (``temperature``) and the random chooser's actions."""
        self.hand = HandModel.build("left", device=dev, thumb_rotator=config.thumb_rotator)
        self.data = touch_kernels.hand_data(self.hand, dev)
        self._axes = self.data.axes.numpy().astype(np.float64)
        self._boxes = link_boxes(self.hand)
        self.geometry = self.new_geometry(env.num_worlds)
        W, K = env.num_worlds, SLOTS
        side = -np.asarray(cfg.explorer_side, dtype=np.float64)
        # every finger region fires at most once per touch: 20 contacts per holder world and step
        self.world_config = replace(
            cfg, explorer_side=tuple(side / np.linalg.norm(side)), start_cone_deg=float(config.cone_deg),
            contact_capacity=touch_kernels.NUM_FINGERS * touch_kernels.NUM_REGIONS, voxel_capacity=16,
        )
        rep = np.repeat(np.arange(W), K)
        self._rep = rep

        def arr(a, dtype):
            return wp.array(a, dtype=dtype, device=dev)

        self.model = TouchModel(
            hand=self.hand, hand_data=self.data, sdf=m.sdf,
            params=touch_kernels.touch_params(self.world_config, seed + 1),
            object_index=arr(m.object_index.numpy()[rep], wp.int32), object_centroid=m.object_centroid,
            object_center=wp.zeros(W * K, dtype=wp.vec3, device=dev), object_radius=arr(radius[rep], float),
            planes=wp.zeros((W * K, 6), dtype=wp.vec4, device=dev), voxel_origin=wp.zeros(W * K, dtype=wp.vec3, device=dev),
            fixed_pose=wp.ones(W * K, dtype=wp.int32, device=dev), objects=m.objects, config=self.world_config,
            holder_geometry=touch_kernels.holder_geometry(W * K, device=dev),
        )
        self.state = make_state(W * K, self.world_config, dev)
        self._reset = wp.zeros(W * K, dtype=wp.int32, device=dev)
        self._actions = wp.full(W * K, touch_kernels.ACTION_SKIP, dtype=wp.int32, device=dev)
        self._shards = env._make_shards(W * K, len(env._shards) if dev.is_cpu else 1)
        palm_region = self.hand.proxy_palm_region.numpy()
        self._palm = np.flatnonzero(palm_region >= 0)
        self._palm_region = palm_region[self._palm]

    def _launch(self, rows: np.ndarray, actions: np.ndarray | None = None) -> None:
        """One batched launch (per shard) of the holder worlds ``rows`` (indices into the W *
        SLOTS worlds); the others are skipped. ``actions`` None: each starts (a random far-side
        start pose, the approach, the fingers closing: the kernel's reset); else ``actions``
        (len(rows),) in [0, 12): each steps (move, fingers closing), its contacts restarted so
        that they are this step's."""
        env, n = self.env, self.env.num_worlds * SLOTS
        m, s = env.model, self.state
        reset = np.zeros(n, dtype=np.int32)
        act = np.full(n, touch_kernels.ACTION_SKIP, dtype=np.int32)
        if actions is None:
            reset[rows] = 1
        else:
            act[rows] = actions
            count = s.contacts.count.numpy()
            count[rows] = 0
            s.contacts.count.assign(count)
        self._reset.assign(reset)
        self._actions.assign(act)
        s.object_pose.assign(env.state.object_pose.numpy()[self._rep])
        self.model.object_center.assign(m.object_center.numpy()[self._rep])

        def run(start, count):
            touch_kernels.touch_step(self.model, s, self._reset, self._actions, start, count)

        if env._pool is None:
            for start, count in self._shards:
                run(start, count)
        else:
            for fut in [env._pool.submit(run, a, c) for a, c in self._shards]:
                fut.result()

    def touches(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The grasps of the holder worlds ``rows`` (n indices into the W * SLOTS worlds) after
        their last launch: "wrist" and "wrist_start" (n, 7), "bend" (n, 5), "touch" (n, 24) in
        {0, 1}, "last_action" (n,) (-1 after a start), "points" and "normals" (n, 24, 3) (one contact per firing touch state, zeros
        elsewhere; normals the object's outward normal estimated from the holder's kinematics)."""
        s, cfg = self.state, self.world_config
        wrist = s.wrist.numpy()[rows].astype(np.float64)
        bend = s.finger_bend.numpy()[rows].astype(np.float64)
        n_rows = len(rows)
        touch = np.zeros((n_rows, NUM_HOLDER_TOUCH))
        points = np.zeros((n_rows, NUM_HOLDER_TOUCH, 3))
        normals = np.zeros((n_rows, NUM_HOLDER_TOUCH, 3))
        count = s.contacts.count.numpy()[rows]
        used = np.arange(s.contacts.point.shape[1])[None, :] < count[:, None]  # (n, C) filled slots
        row, col = np.nonzero(used)
        slot = s.contacts.finger.numpy()[rows][row, col] * touch_kernels.NUM_REGIONS + s.contacts.region.numpy()[rows][row, col]
        touch[row, slot] = 1.0
        points[row, slot] = s.contacts.point.numpy()[rows][row, col]
        normals[row, slot] = s.contacts.normal.numpy()[rows][row, col]
        # palm FSRs: the nearest palm proxy of each area within the contact band
        pos, nrm = self.hand.proxy_points_world(wrist[:, :3], wrist[:, 3:], bend)
        pos, nrm = pos[:, self._palm].astype(np.float64), nrm[:, self._palm].astype(np.float64)
        X_obj = s.object_pose.numpy()[rows].astype(np.float64)
        local = _to_local(X_obj, pos)
        obj = np.repeat(self.model.object_index.numpy()[rows], len(self._palm))
        dist = self.env.model.sdf.query_distance(obj, local.reshape(-1, 3)).reshape(n_rows, -1)
        band = cfg.contact_tol + cfg.converge_tol
        for k in range(NUM_PALM_FSRS):
            d = np.where((self._palm_region == k)[None, :], dist, np.inf)
            near = np.argmin(d, axis=1)
            fired = d[np.arange(n_rows), near] <= band
            slot = 20 + k
            touch[fired, slot] = 1.0
            points[fired, slot] = pos[fired, near[fired]]
            normals[fired, slot] = -nrm[fired, near[fired]]
        return {"wrist": wrist, "wrist_start": s.wrist_start.numpy()[rows].astype(np.float64), "bend": bend,
                "touch": touch, "last_action": s.last_action.numpy()[rows].astype(np.int64), "points": points,
                "normals": normals}

    def _hand_gap(self, grasps: dict, worlds: np.ndarray) -> np.ndarray:
        """(n,) least distance [m] from the holder's proxies of grasp row i (its bends) to the
        explorer's proxies of env world ``worlds[i]`` (at the explorer's bends and open); the
        hands are clear of each other where it is at least ``hand_clearance``."""
        env = self.env
        gaps = np.zeros(len(worlds))
        wr = grasps["wrist"]
        hp, _ = self.hand.proxy_points_world(wr[:, :3], wr[:, 3:], grasps["bend"])
        for w in np.unique(worlds):  # one query per world, all its rows at once
            i = np.flatnonzero(worlds == w)
            gap = self._explorer_tree(int(w)).query(hp[i].reshape(-1, 3), k=1)[0]
            gaps[i] = gap.reshape(len(i), -1).min(axis=1)
        return gaps

    def _explorer_tree(self, w: int) -> cKDTree:
        """A k-d tree of env world ``w``'s explorer proxies at its bends and open; the explorer
        holds still during an adjustment, so inside ``grasp`` each is built once per object pose;
        outside it, afresh at every call."""
        tree = None if self._trees is None else self._trees.get(w)
        if tree is None:
            env = self.env
            wrist = env.state.wrist.numpy()[w].astype(np.float64)
            closed, _ = env.model.hand.proxy_points_world(wrist[None, :3], wrist[None, 3:], env.state.finger_bend.numpy()[w][None])
            opened, _ = env.model.hand.proxy_points_world(wrist[None, :3], wrist[None, 3:], env.model.hand.finger_s_min.numpy()[None])
            tree = cKDTree(np.concatenate([closed, opened], axis=1).reshape(-1, 3))
            if self._trees is not None:
                self._trees[w] = tree
        return tree

    def _quality(self, grasps: dict, worlds: np.ndarray, metric=grasp.grasp_distance) -> np.ndarray:
        """(n,) ``metric`` of grasp row i's touch states' contacts with the explorer's contacts of
        env world ``worlds[i]``: the signed Ferrari-Canny distance (``grasp.grasp_distance``, the
        expert's ranking) or its positive part, the epsilon (``grasp.grasp_epsilon``, which skips
        the hull of a grasp without force closure: the stability test)."""
        env = self.env
        count = env.state.contacts.count.numpy()[worlds]
        ep, en = env.state.contacts.point.numpy()[worlds], env.state.contacts.normal.numpy()[worlds]
        center = env.model.object_center.numpy().astype(np.float64)
        radius = env.model.object_radius.numpy().astype(np.float64)
        # the explorer's filled contact slots, then the holder's firing touch states, row by row
        # (grasp_distance groups them by row, keeping this order within a row)
        row_e, slot = np.nonzero(np.arange(ep.shape[1])[None, :] < count[:, None])
        row_h, state = np.nonzero(grasps["touch"] > 0)
        return metric(
            np.concatenate([ep[row_e, slot], grasps["points"][row_h, state]]),
            np.concatenate([en[row_e, slot], grasps["normals"][row_h, state]]), center[worlds], radius[worlds],
            world=np.concatenate([row_e, row_h]).astype(np.int64), num_worlds=len(worlds), mu=self.config.friction,
        )

    def observation(self, grasps: dict) -> np.ndarray:
        """(n, 44) the holder's observation (``holder_observation``) of ``touches`` rows."""
        return holder_observation(grasps["wrist"], grasps["wrist_start"], grasps["bend"], grasps["touch"],
                                  grasps["last_action"], self._axes)

    def expert_outcomes(self, worlds: np.ndarray) -> dict[str, np.ndarray]:
        """The expert's one-step lookahead from the current holder (slot 0) of env ``worlds`` (n
        indices): each of the 12 actions simulated in its lookahead slot (one launch). Returns
        "quality" (n, 12) the outcomes' signed distance, "gap" (n, 12) their hands' gap [m],
        "moved" (n, 12) bool (the move was not blocked outright), "score" (n, 12) the expert's
        ranking of the actions and "action" (n,) its choice, the largest score: the quality of the
        outcomes that keep the hands' clearance and move (a blocked move would leave the holder
        where it is), else of those that keep the clearance, else the gap (away from the
        explorer), -inf for the others; the move that undoes the holder's last one is always
        -inf (a greedy lookahead would swing between two poses)."""
        worlds = np.asarray(worlds, dtype=np.int64)
        n, s = len(worlds), self.state
        here = worlds * SLOTS
        ahead = (here[:, None] + 1 + np.arange(NUM_HOLDER_ACTIONS)).ravel()
        for a in (s.wrist, s.wrist_start, s.step):  # the lookahead slots start from the holder's state
            v = a.numpy()
            v[ahead] = np.repeat(v[here], NUM_HOLDER_ACTIONS, axis=0)
            a.assign(v)
        self._launch(ahead, np.tile(np.arange(NUM_HOLDER_ACTIONS), n))
        grasps = self.touches(ahead)
        on = np.repeat(worlds, NUM_HOLDER_ACTIONS)
        quality = self._quality(grasps, on).reshape(n, NUM_HOLDER_ACTIONS)
        gap = self._hand_gap(grasps, on).reshape(n, NUM_HOLDER_ACTIONS)
        moved = (s.move_fraction.numpy()[ahead] > 0.0).reshape(n, NUM_HOLDER_ACTIONS)
        last = s.last_action.numpy()[here]
        undo = (last[:, None] >= 0) & (np.arange(NUM_HOLDER_ACTIONS)[None, :] == (last[:, None] ^ 1))
        gap = np.where(undo, -np.inf, gap)
        clear = gap >= self.config.hand_clearance
        valid = clear & moved
        score = np.where(valid, quality, -np.inf)
        score = np.where(valid.any(axis=1, keepdims=True), score, np.where(clear, quality, -np.inf))
        score = np.where(clear.any(axis=1, keepdims=True), score, gap)
        return {"quality": quality, "gap": gap, "moved": moved, "score": score, "action": np.argmax(score, axis=1)}

    def _choose(self, worlds: np.ndarray, grasps: dict, starts: np.ndarray) -> np.ndarray:
        """The actions (n,) of the holders of env ``worlds`` in their current ``grasps``
        (``touches`` of their slot 0), by the configured chooser; records demonstrations, and the
        actions taken with the worlds' start counts ``starts`` (n,) into ``trace``."""
        expert = score = None
        if self.config.mode == "scripted" or self.record is not None or self.expert_share > 0.0:
            outcome = self.expert_outcomes(worlds)
            expert, score = outcome["action"], outcome["score"]
        obs = self.observation(grasps)
        if self.record is not None:
            self.record.append((obs, expert, score))
        if self.config.mode == "scripted":
            return expert
        if self.config.mode == "random":
            action = self.rng.integers(0, NUM_HOLDER_ACTIONS, len(worlds))
        elif self.temperature <= 0.0:
            action = self.policy.act(obs)
        else:
            action = self.policy.sample(obs, self.temperature, self.rng)
        if self.expert_share > 0.0:
            take = self.rng.random(len(worlds)) < self.expert_share
            action[take] = expert[take]
        if self.trace is not None:
            self.trace.append((worlds.copy(), np.array(starts, dtype=np.int64), obs, action.copy()))
        return action

    def grasp(self, worlds: np.ndarray) -> dict[str, np.ndarray]:
        """The holding adjustment of ``worlds`` (indices) whose explorers have just reset (approached
        and touched): per start, the holder's approach and up to ``adjust_steps`` chosen actions
        until its grasp is stable; ``rounds`` starts per object pose, then a reset with a new
        object pose, up to ``max_poses`` poses. An explorer whose approach made no contact
        approaches again first (up to ``EXPLORER_APPROACHES`` approaches per pose, not counted as
        poses); a pose at which it never touched runs no holder start. Writes the stable grasps into the env's holder
        state and returns per world of ``worlds``: "stable" bool, "epsilon" float, "resets" int
        (object poses given up on), "rounds" int (starts run), "steps" int (holder actions taken,
        all starts and poses, until the stable grasp; all of them where none held)."""
        env, hc = self.env, self.config
        worlds = np.asarray(worlds, dtype=np.int64)
        out = {"stable": np.zeros(len(worlds), bool), "epsilon": np.zeros(len(worlds)),
               "resets": np.zeros(len(worlds), np.int64), "rounds": np.zeros(len(worlds), np.int64),
               "steps": np.zeros(len(worlds), np.int64)}
        pending = np.ones(len(worlds), bool)
        best = {}
        for pose_try in range(hc.max_poses):
            self._trees = {}  # the explorers' proxies, per world, until they reset
            if pose_try > 0:
                mask = np.zeros(env.num_worlds, bool)
                mask[worlds[pending]] = True
                out["resets"][pending] += 1
                env._reset_explorer(mask)
            # the holder closes in once the explorer has touched (its approach stops at its first
            # contact): an explorer whose approach missed the object approaches again, from a new
            # start (and a new object pose unless it is fixed), up to EXPLORER_APPROACHES times
            for _again in range(EXPLORER_APPROACHES - 1):
                missed = pending & (env.state.contacts.count.numpy()[worlds] == 0)
                if not missed.any():
                    break
                mask = np.zeros(env.num_worlds, bool)
                mask[worlds[missed]] = True
                env._reset_explorer(mask)
            touched = pending & (env.state.contacts.count.numpy()[worlds] > 0)
            for _round in range(hc.rounds):
                pos = np.flatnonzero(pending & touched)  # positions in worlds
                if not len(pos):
                    break
                self._launch(worlds[pos] * SLOTS)
                out["rounds"][pos] += 1
                for step in range(hc.adjust_steps + 1):
                    grasps = self.touches(worlds[pos] * SLOTS)
                    quality = self._quality(grasps, worlds[pos], grasp.grasp_epsilon)
                    held = (quality > grasp.HULL_TOLERANCE) & (self._hand_gap(grasps, worlds[pos]) >= hc.hand_clearance)
                    for i in np.flatnonzero(held):
                        best[int(worlds[pos[i]])] = {key: v[i] for key, v in grasps.items()}
                    out["stable"][pos[held]], out["epsilon"][pos[held]], pending[pos[held]] = True, quality[held], False
                    pos = pos[~held]
                    if not len(pos) or step == hc.adjust_steps or hc.mode == "naive":
                        break
                    action = self._choose(worlds[pos], {key: v[~held] for key, v in grasps.items()}, out["rounds"][pos])
                    out["steps"][pos] += 1
                    self._launch(worlds[pos] * SLOTS, action)
                if not pending.any():
                    break
            if not pending.any():
                break
        self._trees = None
        out["resets"][pending] = hc.max_poses  # every pose tried, none held
        self._store(worlds, best)
        self.place(worlds[out["stable"]], worlds[~out["stable"]])
        return out

    def place(self, held: np.ndarray, released: np.ndarray) -> None:
        """Pose the holder's link boxes of the ``held`` worlds (indices) in their object frames from
        the state's holder wrist and bends and make them obstacles; ``released`` worlds have none."""
        s = self.env.state
        self.place_links(self.geometry, held, s.holder_wrist.numpy()[held], s.holder_bend.numpy()[held],
                         s.object_pose.numpy()[held], released)

    def new_geometry(self, num_worlds: int):
        """An inactive ``kernels.touch.HolderGeometry`` of ``num_worlds`` worlds with this holder's
        link boxes (:meth:`place_links` poses it)."""
        return touch_kernels.holder_geometry(num_worlds, [(b["half"], b["radius"]) for b in self._boxes],
                                             device=self.env.device)

    def place_links(self, geometry, held, wrist, bend, object_pose, released=()) -> None:
        """Pose this holder's link boxes in the worlds ``held`` ((n,) indices into ``geometry``, made
        by :meth:`new_geometry`) and make them obstacles; the worlds ``released`` have none.
        ``wrist`` (n, 7) the holder's wrist poses and ``object_pose`` (n, 7) the objects' poses in
        the world (x y z qx qy qz qw), ``bend`` (n, 5) its finger bends [rad]. The boxes go into
        each object's frame, where the touch kernel looks them up (next-best-touch places them in
        its planning worlds too)."""
        g, held = geometry, np.asarray(held, dtype=np.int64)
        active = g.active.numpy()
        active[np.asarray(released, dtype=np.int64)] = 0
        if len(held):
            links = wp.empty((len(held), len(LINK_NAMES)), dtype=wp.transform, device=g.active.device)
            hand_kernels.link_transforms_world(
                self.hand, wp.array(np.asarray(wrist, dtype=np.float32), dtype=wp.transform, device=g.active.device),
                wp.array(np.asarray(bend, dtype=np.float32), dtype=float, device=g.active.device), links)
            obj = transform_to_matrix(np.asarray(object_pose))  # (n, 4, 4) object to world
            link = np.linalg.inv(obj)[:, None] @ transform_to_matrix(links.numpy())  # (n, L, 4, 4) link to object
            center, box_inv = g.link_center.numpy(), g.box_inv.numpy()
            center[held] = np.stack([link[:, k, :3, :3] @ b["center"] + link[:, k, :3, 3] for k, b in enumerate(self._boxes)], 1)
            box = np.concatenate([link[:, k, None] @ b["X"] for k, b in enumerate(self._boxes)], axis=1)
            box_inv[held] = matrix_to_transform(np.linalg.inv(box))
            box_center = g.box_center.numpy()
            box_center[held] = box[..., :3, 3]
            # one sphere around all the links' spheres: the hand's distance far from it in one test
            hand_center, hand_radius = g.hand_center.numpy(), g.hand_radius.numpy()
            hand_center[held] = center[held].mean(axis=1)
            hand_radius[held] = (np.linalg.norm(center[held] - hand_center[held][:, None], axis=2)
                                 + g.link_radius.numpy()[None]).max(axis=1)
            g.link_center.assign(center)
            g.hand_center.assign(hand_center)
            g.hand_radius.assign(hand_radius)
            g.box_inv.assign(box_inv)
            g.box_center.assign(box_center)
            active[held] = 1
        g.active.assign(active)

    def _store(self, worlds: np.ndarray, best: dict) -> None:
        """Write the chosen grasps of ``worlds`` into the env's holder state (a world without one:
        identity wrist, open fingers, no touches)."""
        s = self.env.state
        wrist, bend = s.holder_wrist.numpy(), s.holder_bend.numpy()
        touch, points, normals = s.holder_touch.numpy(), s.holder_contact_point.numpy(), s.holder_contact_normal.numpy()
        wrist[worlds], bend[worlds], touch[worlds] = (0, 0, 0, 0, 0, 0, 1), self.hand.finger_s_min.numpy(), 0.0
        points[worlds], normals[worlds] = 0.0, 0.0
        for w, g in best.items():
            wrist[w], bend[w], touch[w] = g["wrist"], g["bend"], g["touch"]
            points[w], normals[w] = g["points"], g["normals"]
        for a, v in ((s.holder_wrist, wrist), (s.holder_bend, bend), (s.holder_touch, touch),
                     (s.holder_contact_point, points), (s.holder_contact_normal, normals)):
            a.assign(v)


def link_boxes(hand: HandModel) -> list[dict]:
    """Per link of ``LINK_NAMES`` (palm, then link 1 and link 2 of each finger): its collision
    boxes from ``hand``'s URDF, {"half": (n, 3) half extents [m], "X": (n, 4, 4) box-to-link
    matrices, "center": (3,) and "radius": bounding sphere of the boxes' corners, link frame}.
    InputError for a link without collision geometry or with a shape other than a box (the
    kernels' holder distance is the boxes' exact signed distance)."""
    shapes = link_shapes(hand)
    out = []
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    for name in LINK_NAMES:
        link = shapes.get(name, [])
        if not link or any(shape[0] != "box" for shape in link):
            raise InputError(f"holder hand {hand.urdf_path}: link {name} needs collision geometry made of boxes only "
                             "(the holder's obstacle distance is exact for boxes); use the built-in left hand")
        half = np.array([shape[1] for shape in link], dtype=np.float64)
        X = np.tile(np.eye(4), (len(link), 1, 1))
        for i, shape in enumerate(link):
            X[i, :3, :3], X[i, :3, 3] = shape[2], shape[3]
        pts = np.concatenate([(corners * h) @ x[:3, :3].T + x[:3, 3] for h, x in zip(half, X)])
        center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        out.append({"half": half, "X": X, "center": center, "radius": float(np.linalg.norm(pts - center, axis=1).max())})
    return out


def _to_local(X: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, M, 3) world into the frames of poses X (N, 7) (x y z qx qy qz qw)."""
    R = Rotation.from_quat(X[:, 3:7]).as_matrix()
    return np.einsum("nji,nmj->nmi", R, points - X[:, None, :3])


DROP_TOLERANCE = 0.003
"""Contacts within this distance of the holder's link surfaces are taken as sensed on the holder
[m]: a contact is the firing proxy's position, which lies within the contact band (1.6 mm) of the
surface it sensed; the rest is margin for the holder's recorded pose."""


def hand_distance(hand: HandModel, wrist, bends, points) -> np.ndarray:
    """(N,) float64 signed distance [m] of world ``points`` (N, 3) to ``hand``'s link collision
    shapes (``hand.shape_sdf``) with its wrist at ``wrist`` (7,) x y z qx qy qz qw and finger
    bends ``bends`` (5,) [rad]: what a robot knows of its own hand (description and joint angles)."""
    from warp_touch.hand import shape_sdf
    from warp_touch.hand_links import link_poses

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    poses = link_poses(hand, np.asarray(wrist, dtype=np.float64)[None], np.asarray(bends, dtype=np.float64)[None])
    d = np.full(len(points), np.inf)
    for name, shapes in link_shapes(hand).items():
        m = transform_to_matrix(poses[name][0])
        local = (points - m[:3, 3]) @ m[:3, :3]
        for shape in shapes:
            d = np.minimum(d, shape_sdf(shape, local))
    return d


def holder_contact_mask(hand: HandModel, wrist, bends, points, tol: float = DROP_TOLERANCE) -> np.ndarray:
    """(N,) bool: the contacts ``points`` (N, 3) that lie within ``tol`` of the holder's links at
    its recorded wrist pose (7,) and bends (5,) (``hand_distance``), to be dropped before a pose
    estimate; never reads a ground-truth mark."""
    return hand_distance(hand, wrist, bends, points) <= tol


def run_holder_hand(meta: dict, device=None) -> HandModel:
    """The holding hand of a run: the built-in left hand with the thumb rotator its
    ``meta["holder"]`` records (the ``HolderConfig`` default when absent)."""
    rotator = meta.get("holder", {}).get("thumb_rotator", HolderConfig.thumb_rotator)
    return HandModel.build("left", device=device, thumb_rotator=rotator)


def holder_keep_mask(points, holder: dict, meta: dict, device=None, hand: HandModel | None = None) -> np.ndarray:
    """(N,) bool: the contacts ``points`` (N, 3) to keep for a pose estimate, dropping those on
    the holder (``holder_contact_mask``) where the run's ``holder`` entries (``io.HOLDER_RUN_KEYS``)
    record its wrist pose and bends; all kept otherwise. The holder is ``hand`` or, when None,
    ``run_holder_hand(meta)``."""
    keep = np.ones(len(points), dtype=bool)
    if "holder_wrist_pose" not in holder or not len(points):
        return keep
    if hand is None:
        hand = run_holder_hand(meta, device)
    return ~holder_contact_mask(hand, holder["holder_wrist_pose"], holder["holder_finger_bends"], points)


def estimation_cloud(points, normals, holder: dict, meta: dict, holder_contacts: bool = True, device=None,
                     hand: HandModel | None = None):
    """The contacts a pose estimate of a run uses: the explorer's ``points`` / ``normals`` (N, 3)
    less those on the holder (``holder_keep_mask``), then, when ``holder_contacts`` is set and the
    run records them, the holder's own contacts (``holder_points`` / ``holder_normals``: its
    touch states' contacts at its grasp, normals from its kinematics, the convention of the
    explorer's). Returns points (M, 3), normals (M, 3), keep (N,) bool (the explorer's contacts
    kept) and the number of holder contacts added. ``hand``: the holder's ``HandModel`` where the
    caller has it (``holder_keep_mask``)."""
    keep = holder_keep_mask(points, holder, meta, device, hand)
    points, normals = points[keep], normals[keep]
    added = 0
    if holder_contacts and "holder_points" in holder and len(holder["holder_points"]):
        points = np.concatenate([points, holder["holder_points"].astype(points.dtype)])
        normals = np.concatenate([normals, holder["holder_normals"].astype(normals.dtype)])
        added = len(holder["holder_points"])
    return points, normals, keep, added
