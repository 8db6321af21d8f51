"""Batched explorers that choose one of the 12 actions per world from the env's observations.

- :class:`RandomExplorer`: uniform random actions (seeded).
- :class:`GridExplorer`: the paper's grid-search baseline. Each world sweeps a two-dimensional
  grid in its wrist frame: up until the hand passes the top of the object (the touch is lost
  after an up move) or meets the workspace boundary, one step right, down to the bottom, one step
  right, up again, ... (when the hand rests on the object with no finger touching, its
  fingers overhang an edge, and it sweeps on in the current direction); with rule-based alignment to the surface: it turns about the up axis
  when the fingers on one side must bend much further than those on the other (the surface is
  farther on that side), moves forward to regain contact when nothing touches, and, when the
  object blocks a sweep move (less than half of it executed), backs off one step and repeats
  the move, starting the next row after ``max_retries`` such tries.

- ``warp_touch.nbt.NextBestTouchExplorer``: next-best-touch, the action whose simulated touch
  outcomes disagree most across the pose estimate's weighted hypotheses.
- ``warp_touch.rl.PolicyExplorer``: a PPO policy trained by ``train/train_explorer.py``.

An explorer has ``reset(mask)`` (forget the worlds in the boolean (W,) mask; call it for the
worlds that start a new episode) and ``act() -> (W,) int32`` actions.
"""

from __future__ import annotations

import numpy as np

from warp_touch.assets import ASSET_DIR
from warp_touch.env import NUM_ACTIONS, NUM_FINGERS, NUM_REGIONS, TouchEnv
from warp_touch.errors import InputError

SHIPPED_POLICY = ASSET_DIR / "explorer_policy.pt"
"""The explorer policy installed with the package (``--explorer policy`` without ``--policy``;
``docs/train.md``, "The shipped explorer policy")."""

RIGHT, LEFT, UP, DOWN, FORWARD, BACK = 0, 1, 2, 3, 4, 5
ROT_UP_POS, ROT_UP_NEG = 8, 9


class RandomExplorer:
    """Uniformly random actions from a seeded generator."""

    def __init__(self, env: TouchEnv, seed: int = 0):
        self.env = env
        self.rng = np.random.default_rng(seed)

    def reset(self, mask: np.ndarray) -> None:
        pass

    def act(self) -> np.ndarray:
        return self.rng.integers(0, NUM_ACTIONS, self.env.num_worlds).astype(np.int32)


class GridExplorer:
    """The grid-search baseline (see the module docstring).

    Args:
        env: the environment.
        align_threshold: mean bend difference between the two sides of the hand that triggers a
            turn about the up axis [rad].
        max_retries: tries of a blocked sweep move (backing off one step before each) before
            the next row starts.
    """

    def __init__(self, env: TouchEnv, align_threshold: float = 0.35, max_retries: int = 2):
        self.env = env
        self.align_threshold = align_threshold
        self.max_retries = max_retries
        W = env.num_worlds
        self.vertical = np.full(W, UP)
        self.lateral = np.full(W, RIGHT)
        self.last = np.full(W, FORWARD)
        self.retry = np.full(W, -1)  # the sweep move to repeat after backing off, -1 none
        self.retries = np.zeros(W, dtype=np.int64)
        self.turned = np.zeros(W, dtype=bool)  # a row already ended since contact was lost
        # which of index..pinky lie on the +right side of the hand (wrist frame)
        hand = env.model.hand
        open_pos = hand.proxy_positions_open()
        finger = hand.proxy_finger.numpy()
        side = np.array([(open_pos[finger == f] @ hand.axis_right).mean() for f in range(1, NUM_FINGERS)])
        self.right_fingers = 1 + np.flatnonzero(side > np.median(side))
        self.left_fingers = 1 + np.flatnonzero(side <= np.median(side))

    def reset(self, mask: np.ndarray) -> None:
        self.vertical[mask] = UP
        self.lateral[mask] = RIGHT
        self.last[mask] = FORWARD
        self.retry[mask] = -1
        self.retries[mask] = 0
        self.turned[mask] = False

    def follow(self, action: np.ndarray, mask: np.ndarray) -> None:
        """Go on from ``action`` (W,) in the worlds of ``mask`` (W,) bool, whose move another
        chooser took instead of the grid's own (next-best-touch, the teacher): the sweep continues
        from the move actually taken, with no back-off pending."""
        self.last = np.where(mask, action, self.last)
        self.retry = np.where(mask, -1, self.retry)

    def act(self) -> np.ndarray:
        s = self.env.state
        touch = s.touch.numpy().reshape(-1, NUM_FINGERS, NUM_REGIONS).any(axis=2)
        bend = s.finger_bend.numpy()
        boundary = s.boundary.numpy()
        sweep_move = self.last < FORWARD  # right, left, up, down
        short = s.move_fraction.numpy() < 0.5
        blocked = short & sweep_move
        self.retries = np.where(sweep_move & ~blocked, 0, self.retries)
        step = self.env.config.step_translate
        W = self.env.num_worlds
        rows = np.arange(W)
        action = np.full(W, FORWARD)

        touching = touch.any(axis=1)
        was_vertical = (self.last == UP) | (self.last == DOWN)
        # contact lost after a vertical move (first time since the last touch): past the end of the row
        passed_edge = ~touching & was_vertical & ~self.turned
        # resting on the object with no finger touching: the hand is at an edge
        on_edge = ~touching & (self.last == FORWARD) & short
        at_boundary = touching & (boundary[rows, self.vertical] < step)
        stuck = blocked & (self.retries >= self.max_retries)
        turn_row = passed_edge | at_boundary | stuck
        lateral_blocked = boundary[rows, self.lateral] < step
        self.lateral = np.where(turn_row & lateral_blocked, self.lateral ^ 1, self.lateral)
        action = np.where(turn_row, self.lateral, action)
        self.vertical = np.where(turn_row, self.vertical ^ 1, self.vertical)
        self.retries = np.where(stuck, 0, self.retries)
        self.turned = np.where(touching, False, self.turned | passed_edge)

        imbalance = bend[:, self.right_fingers].mean(axis=1) - bend[:, self.left_fingers].mean(axis=1)
        align = touching & ~turn_row & (np.abs(imbalance) > self.align_threshold) & (self.last < 6)
        # the surface is farther on the side that bends more: turn that side forward
        action = np.where(align, np.where(imbalance > 0, ROT_UP_NEG, ROT_UP_POS), action)
        sweep = (touching | on_edge) & ~turn_row & ~align
        action = np.where(sweep, self.vertical, action)
        # a sweep move the object blocked: back off one step, then repeat it
        back_off = blocked & ~stuck
        action = np.where(back_off, BACK, action)
        repeat = self.retry >= 0
        action = np.where(repeat, self.retry, action)
        self.retry = np.where(back_off, self.last, -1)
        self.retries = np.where(back_off, self.retries + 1, self.retries)
        self.last = action
        return action.astype(np.int32)


EXPLORERS = {"grid": GridExplorer, "random": RandomExplorer}


def explorer_policy(policy=None):
    """The checkpoint ``--explorer policy`` runs: ``policy``, or None for the shipped one
    (``SHIPPED_POLICY``; InputError, one line, where none is installed)."""
    if policy is not None:
        return policy
    if not SHIPPED_POLICY.is_file():
        raise InputError(f"no explorer policy is shipped ({SHIPPED_POLICY} is missing): pass --policy CKPT "
                         "(a checkpoint of train/train_explorer.py) or reinstall the package")
    return SHIPPED_POLICY


def make_explorer(name, env: TouchEnv, seed: int = 0, policy=None):
    """An explorer by name: "grid", "random", "nbt" (next-best-touch, ``warp_touch.nbt``), or
    "policy" (a checkpoint ``policy`` of ``train/train_explorer.py``, None for the shipped one,
    run by ``warp_touch.rl.PolicyExplorer``); or, for an explorer of one's own, a callable
    ``name(env)`` that returns it."""
    if callable(name):
        return name(env)
    if name == "nbt":
        from warp_touch.nbt import NextBestTouchExplorer  # the estimator loads only for next-best-touch

        return NextBestTouchExplorer(env, seed=seed)
    if name == "policy":
        from warp_touch.rl import PolicyExplorer  # rsl-rl and torch models load only for a policy

        return PolicyExplorer(env, explorer_policy(policy), seed=seed)
    if name == "grid":
        return GridExplorer(env)  # deterministic, nothing to seed
    return EXPLORERS[name](env, seed=seed)
