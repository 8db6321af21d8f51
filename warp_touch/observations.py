"""Observation terms of the paper's state S_t = {F, R, T, B, M} as small named functions, and one
extension, A (the last action).

Each term maps a :class:`~warp_touch.env.TouchEnv` to a zero-copy torch view (``wp.to_torch``)
of its state buffer, world-major (W, dim). A state representation is a string of term letters,
so the paper's ablations are configs: ``"BFTRM"`` (full), ``"FTRM"`` (no boundary), ``"BFTR"``
(no memory); ``"BFTRMA"`` adds the last action, a memory the paper's state does not have.
"""

from __future__ import annotations

import torch
import warp as wp

from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.errors import InputError


def finger_angles(env: TouchEnv) -> torch.Tensor:
    """F (W, 5) [rad]: finger bends at the stop (thumb, index, middle, ring, little)."""
    return wp.to_torch(env.state.finger_bend)


def hand_rotation(env: TouchEnv) -> torch.Tensor:
    """R (W, 3) [rad]: wrist rotation vector relative to the episode start, about right, up, forward."""
    return wp.to_torch(env.state.rotation)


def touch_state(env: TouchEnv) -> torch.Tensor:
    """T (W, 20) in {0, 1}: per finger (tip, bottom, left, right)."""
    return wp.to_torch(env.state.touch)


def boundary_distance(env: TouchEnv) -> torch.Tensor:
    """B (W, 6) [m]: distance to the workspace boundary along +right, -right, +up, -up, +forward, -forward."""
    return wp.to_torch(env.state.boundary)


def local_contact_memory(env: TouchEnv) -> torch.Tensor:
    """M (W, 4) [m]: local contact memory toward left, right, up, down."""
    return wp.to_torch(env.state.memory)


def last_action(env: TouchEnv) -> torch.Tensor:
    """A (W, 12) in {0, 1}: one-hot of the last action carried out (zeros after a reset). Not in
    the paper's state: a one-step memory of the move (e.g. the direction of a sweep)."""
    last = wp.to_torch(env.state.last_action).long()
    return torch.nn.functional.one_hot(last + 1, NUM_ACTIONS + 1)[:, 1:].to(torch.float32)


TERMS = {
    "B": boundary_distance,
    "F": finger_angles,
    "T": touch_state,
    "R": hand_rotation,
    "M": local_contact_memory,
    "A": last_action,
}
DIMS = {"B": 6, "F": 5, "T": 20, "R": 3, "M": 4, "A": NUM_ACTIONS}


def observe(env: TouchEnv, terms: str = "BFTRM") -> torch.Tensor:
    """The concatenated observation (W, sum of term dims), terms in the order given."""
    unknown = set(terms) - set(TERMS)
    if unknown or not terms:
        raise InputError(f"observation terms {terms!r}: use letters of {''.join(TERMS)}")
    return torch.cat([TERMS[t](env) for t in terms], dim=1)
