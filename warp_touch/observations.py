"""Observation terms of the paper's state S_t = {F, R, T, B, M} as small named functions, and one
extension, A (the last action).

Each term maps a :class:`~warp_touch.env.TouchEnv` to a zero-copy torch view (``wp.to_torch``)
of its state buffer, world-major (W, dim). A state representation is a string of term letters,
so the paper's ablations are configs: ``"BFTRM"`` (full), ``"FTRM"`` (no boundary), ``"BFTR"``
(no memory); ``"BFTRMA"`` adds the last action, a memory the paper's state does not have, and
``"BFTRME"`` features of the current pose estimate (``warp_touch.belief``; the one term with state
of its own, passed to :func:`observe` as a ``Belief``).
"""

from __future__ import annotations

import torch
import warp as wp

from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.errors import InputError


def finger_angles(env: TouchEnv) -> torch.Tensor:
    """F (W, 5) [rad]: finger bends at the stop (thumb, index, middle, ring, pinky)."""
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


def estimate_features(env: TouchEnv, belief=None) -> torch.Tensor:
    """E (W, 8): features of the current pose estimate (``warp_touch.belief``): valid, centre
    (3) [m], spread [m], disputed (3) [m]. Needs the ``Belief`` that keeps them."""
    if belief is None:
        raise ValueError("the E term (features of the pose estimate) needs a warp_touch.belief.Belief")
    return belief.features


TERMS = {
    "B": boundary_distance,
    "F": finger_angles,
    "T": touch_state,
    "R": hand_rotation,
    "M": local_contact_memory,
    "A": last_action,
    "E": estimate_features,
}


def check_terms(terms: str) -> str:
    """``terms`` when it is a state representation (letters of ``TERMS``), else ``InputError``."""
    if not isinstance(terms, str) or not terms or set(terms) - set(TERMS):
        raise InputError(f"observation terms {terms!r}: use letters of {''.join(TERMS)} (e.g. BFTRM, FTRM, BFTR, BFTRMA, BFTRME)")
    return terms


def observe(env: TouchEnv, terms: str = "BFTRM", belief=None) -> torch.Tensor:
    """The concatenated observation (W, D), terms in the order given; D, the sum of the terms'
    widths, follows from the env's state buffers (38 for BFTRM, 46 for BFTRME). ``belief``: the
    ``warp_touch.belief.Belief`` of the E term (refreshed by its owner before this call)."""
    return torch.cat([estimate_features(env, belief) if t == "E" else TERMS[t](env) for t in check_terms(terms)], dim=1)
