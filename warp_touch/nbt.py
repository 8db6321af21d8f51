"""Next-best-touch: an information-driven explorer, not learned (``--explorer nbt``).

At each step, per world: estimate the object's pose from the contacts and the free space so far
(``warp_touch.pose.estimate``), take its ranked hypotheses as a weighted set of poses (weights
proportional to their scores), simulate each of the 12 actions from the current wrist pose in a
planning world per (action, hypothesis) (one batched ``TouchEnv`` step), and choose the action
whose predicted touch outcomes (the 20 binary FSR states after the move) are the most uncertain
under the weighted hypotheses. With a noise-free simulator a hypothesis predicts one outcome, so
the expected information gain of an action about the hypothesis equals the entropy of its
predicted outcome distribution, ``-sum_o p(o) log p(o)``, p(o) the weight of the hypotheses
that predict outcome o (the Bayesian active-touch criterion, with the estimator's hypotheses as
the particles).

With a holding hand (``TouchEnv(..., holder=...)``) the estimates use what the final estimate of
the run uses (``warp_touch.holder.estimation_cloud``: the explorer's contacts less those on the
holder's known links, plus the holder's own contacts unless ``holder_contacts`` is off), and
every planning world holds the holder's links at their recorded pose, placed in the frame of
that world's hypothesis, so a predicted move is blocked by the holder, and a predicted touch
lands on it, as in the explored world.

Before an estimate is possible (fewer than the estimator's minimum of contacts), and when no
action separates the hypotheses (every action's gain is zero), it takes the grid search's move
(``GridExplorer``), which it keeps updated with the actions taken.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explore import FreeSpaceRecord, hand_points, holder_entries
from warp_touch.holder import estimation_cloud
from warp_touch.explorers import GridExplorer
from warp_touch.pose import PoseConfig, estimate
from warp_touch.pose.estimator import MIN_POINTS


def outcome_entropy(outcomes: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Entropy [nat] of the predicted outcome per action.

    Args:
        outcomes: (A, K, D) predicted outcome of action a under hypothesis k (compared exactly,
            e.g. D binary touch states).
        weights: (K,) non-negative hypothesis weights summing to 1.

    Returns:
        (A,) ``-sum_o p(o) log p(o)``, p(o) the summed weight of the hypotheses predicting o.
    """
    gain = np.zeros(len(outcomes))
    for a, rows in enumerate(outcomes):
        _, group = np.unique(rows, axis=0, return_inverse=True)
        p = np.bincount(group.ravel(), weights=weights)
        p = p[p > 0]
        gain[a] = float(-(p * np.log(p)).sum())
    return gain


class NextBestTouchExplorer:
    """The next-best-touch explorer (see the module docstring).

    Args:
        env: the environment (any number of worlds; each is estimated on its own).
        seed: seeds the estimates and the planning env.
        hypotheses: at most this many of the estimate's ranked hypotheses are simulated per action.
        pose_config: settings of the estimates (default ``PoseConfig()``).
        min_gain: an action is informative when its gain exceeds this [nat]; below it for all
            actions the grid search moves.
        holder_contacts: with a holder, whether its own contacts join the estimates.

    After each ``act``, ``last_gain`` (W, 12) holds the actions' gains (0 where the grid moved)
    and ``planned`` (W,) bool marks the worlds whose action was chosen by gain; ``seconds``
    accumulates the wall time of the estimates ("estimate") and of the planning simulation
    ("simulate") over all calls.
    """

    def __init__(self, env: TouchEnv, seed: int = 0, hypotheses: int = 8, pose_config: PoseConfig | None = None,
                 min_gain: float = 1e-6, holder_contacts: bool = True):
        if hypotheses < 1:
            raise InputError(f"next-best-touch needs at least 1 hypothesis per action, got {hypotheses}")
        self.env = env
        self.seed = seed
        self.hypotheses = hypotheses
        self.pose_config = pose_config
        self.min_gain = min_gain
        self.grid = GridExplorer(env)
        W = env.num_worlds
        self._free = [FreeSpaceRecord() for _ in range(W)]
        self.last_gain = np.zeros((W, NUM_ACTIONS))
        self.planned = np.zeros(W, dtype=bool)
        self.seconds = {"estimate": 0.0, "simulate": 0.0}
        # planning world (w, a, k) = (w * NUM_ACTIONS + a) * hypotheses + k, same objects, no horizon,
        # one thread (no pool to shut down; the estimates dominate the cost)
        config = dataclasses.replace(env.config, max_steps=2**30, threads=1)
        object_index = np.repeat(env.model.object_index.numpy(), NUM_ACTIONS * hypotheses)
        self.plan = TouchEnv(env.model.objects, len(object_index), config=config, seed=seed, device=env.device,
                             hand=env.model.hand, object_index=object_index)
        self.plan.reset()
        self.holder_contacts = holder_contacts
        if env.holder is not None:  # the planning worlds' own copy of the holder's links
            self.plan.model.holder_geometry = env.holder.new_geometry(len(object_index))

    def reset(self, mask: np.ndarray) -> None:
        self.grid.reset(mask)
        for w in np.flatnonzero(mask):
            self._free[w] = FreeSpaceRecord()

    def _weighted_hypotheses(self, w: int):
        """(K, 4, 4) poses and (K,) normalised weights of world ``w``'s estimate, or None before
        one is possible."""
        c = self.env.contacts(w)
        points, normals = c["points"], c["normals"]
        obj = self.env.model.objects[int(self.env.model.object_index.numpy()[w])]
        if self.env.holder is not None and self.env.holder_report["stable"][w]:
            held = holder_entries(self.env, obj, w)["arrays"]
            points, normals, _keep, _added = estimation_cloud(points, normals, held, {}, self.holder_contacts,
                                                              self.env.device, hand=self.env.holder.hand)
        if len(points) < MIN_POINTS:
            return None
        try:
            est = estimate(points, normals, obj.vertices, obj.faces,
                           viewpoint_origin=self.env.state.wrist_start.numpy()[w][:3],
                           free_space=self._free[w].select(points), seed=self.seed,
                           device=self.env.device, config=self.pose_config, contact_offset=self.env.config.contact_offset)
        except InputError:  # a degenerate cloud (collinear contacts, say): no estimate yet
            return None
        ranked = est.ranked[: self.hypotheses]
        poses = np.stack([p for p, _ in ranked])
        scores = np.array([s for _, s in ranked], dtype=np.float64)
        total = scores.sum()
        weights = scores / total if total > 0 else np.full(len(scores), 1.0 / len(scores))
        return poses, weights

    def _simulate(self, hyps: list) -> np.ndarray:
        """(W, 12, K, 20) predicted touch states after each action under each hypothesis (worlds
        without hypotheses are simulated at an arbitrary pose and ignored)."""
        W, K, A = self.env.num_worlds, self.hypotheses, NUM_ACTIONS
        poses = np.tile(np.eye(4), (W, A, K, 1, 1))
        for w, h in enumerate(hyps):
            if h is not None:
                p = h[0]
                poses[w, :, :, :, :] = p[np.minimum(np.arange(K), len(p) - 1)][None]
        self.plan.set_object_poses(poses.reshape(-1, 4, 4))
        if self.env.holder is not None:
            self._place_holders()
        wrist = np.repeat(self.env.state.wrist.numpy(), A * K, axis=0)
        self.plan.touch_at(wrist)
        actions = np.tile(np.repeat(np.arange(A, dtype=np.int32), K), W)
        self.plan.step(actions, auto_reset=False)
        return self.plan.state.touch.numpy().reshape(W, A, K, -1) > 0.5

    def _place_holders(self) -> None:
        """Each planning world (w, a, k) holds world w's holder (where w holds the object) at its
        recorded wrist pose and bends, its links placed in the frame of hypothesis k."""
        env, plan = self.env, self.plan
        per = NUM_ACTIONS * self.hypotheses
        rep = np.repeat(np.arange(env.num_worlds), per)
        active = env.model.holder_geometry.active.numpy()[rep] > 0
        s = env.state
        env.holder.place_links(plan.model.holder_geometry, np.flatnonzero(active), s.holder_wrist.numpy()[rep][active],
                               s.holder_bend.numpy()[rep][active], plan.state.object_pose.numpy()[active],
                               np.flatnonzero(~active))

    def act(self) -> np.ndarray:
        grid_action = self.grid.act()
        points = hand_points(self.env)
        for w in range(self.env.num_worlds):
            self._free[w].add(points[w])
        start = time.perf_counter()
        hyps = [self._weighted_hypotheses(w) for w in range(self.env.num_worlds)]
        self.seconds["estimate"] += time.perf_counter() - start
        self.last_gain[:] = 0.0
        self.planned[:] = False
        action = grid_action.copy()
        if any(h is not None for h in hyps):
            start = time.perf_counter()
            outcomes = self._simulate(hyps)
            self.seconds["simulate"] += time.perf_counter() - start
            for w, h in enumerate(hyps):
                if h is None:
                    continue
                K = len(h[1])  # padded hypotheses repeat the last one with zero weight
                weights = np.zeros(self.hypotheses)
                weights[:K] = h[1]
                gain = outcome_entropy(outcomes[w], weights)
                self.last_gain[w] = gain
                if gain.max() > self.min_gain:
                    action[w] = int(np.argmax(gain))
                    self.planned[w] = True
        self.grid.follow(action, self.planned)
        return action.astype(np.int32)
