"""A privileged teacher for the explorer: the action whose touch would constrain the object's
pose the most, simulated at the object's true pose (``docs/train.md``, "A privileged teacher").

At each step, per world: each of the 12 actions is simulated from the current wrist pose in a
planning world that holds the object at its true pose (one batched ``TouchEnv`` step of W x 12
worlds), and the action is taken whose contacts, the world's contacts so far and the simulated
new ones together, give the pose the most information: the log-determinant of
``sum_i J_i J_i^T + prior I`` over the contacts, J_i = [n_i, (p_i - c) x n_i / r] (how the
contact's distance to its tangent plane changes with a translation of the object and with a
rotation of it about its centre c, in radians times its radius r), the point-to-plane
information of a least-squares pose fit. Where every action's value is the same (no contact
so far and none simulated), the grid search moves.

It reads the simulator's object pose, which no robot knows: it is for training only (the
demonstrations a policy is cloned from, ``train/train_explorer.py --demo-explorer teacher``),
and ``scripts/oracle_explorer_bound.py`` measures it as a bound, beside the same criterion at
the run's own estimate.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.errors import InputError
from warp_touch.explorers import GridExplorer
from warp_touch.transforms import transform_to_matrix

INFORMATION_PRIOR = 1e-2
"""The information's prior (a contact's worth of information is about 1 per direction)."""


def information_matrix(points: np.ndarray, normals: np.ndarray, valid: np.ndarray, center: np.ndarray,
                       radius: np.ndarray) -> np.ndarray:
    """The contacts' point-to-plane information about the object's pose, batched.

    Args:
        points: (..., N, 3) contact points [m], world frame.
        normals: (..., N, 3) their unit surface normals.
        valid: (..., N) bool, the contacts that count.
        center: (..., 3) the object's centre [m], about which rotations are taken.
        radius: (...) [m] the length that turns a rotation [rad] into a displacement.

    Returns:
        (..., 6, 6) ``sum_i J_i J_i^T`` over the valid contacts, J_i = [n_i, (p_i - c) x n_i / radius].
    """
    points, normals = np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64)
    center, radius = np.asarray(center, dtype=np.float64), np.asarray(radius, dtype=np.float64)
    J = np.concatenate([normals, np.cross(points - center[..., None, :], normals) / radius[..., None, None]], axis=-1)
    J = J * np.asarray(valid)[..., None]
    return np.einsum("...ni,...nj->...ij", J, J)


def information_logdet(points: np.ndarray, normals: np.ndarray, center: np.ndarray, radius: float,
                       prior: float = INFORMATION_PRIOR) -> float:
    """log det of the contacts' point-to-plane information about the object's pose.

    Args:
        points: (N, 3) contact points [m], world frame.
        normals: (N, 3) their unit surface normals.
        center: (3,) the object's centre [m], about which rotations are taken.
        radius: [m] the length that turns a rotation [rad] into a displacement.
        prior: added to the information's diagonal, so that an unconstrained direction counts
            ``log prior`` rather than minus infinity.

    Returns:
        ``log det(sum_i J_i J_i^T + prior I)``, J_i = [n_i, (p_i - c) x n_i / radius] (6,)
        (``information_matrix``).
    """
    info = information_matrix(points, normals, np.ones(len(points), bool), center, radius)
    return float(np.linalg.slogdet(info + prior * np.eye(6))[1])


class InformationTeacher:
    """The privileged teacher of the module docstring, for every world of ``env`` (no holder; the
    worlds keep their objects: an env whose worlds change objects is refused).

    After each ``act``, ``value`` (W, 12) holds each action's ``information_logdet`` (batched,
    ``information_matrix``) and ``taught`` (W,) marks the worlds whose action was chosen by it (the others: the grid's)."""

    def __init__(self, env: TouchEnv, prior: float = INFORMATION_PRIOR):
        if env.holder is not None:
            raise InputError("the information teacher plans without a holder: pass --holder none")
        self.env, self.prior = env, prior
        self.grid = GridExplorer(env)
        W = env.num_worlds
        self._objects = env.model.object_index.numpy().copy()
        self.radius = np.array([object_radius(env.model.objects[i]) for i in self._objects])
        config = dataclasses.replace(env.config, max_steps=2**30, threads=1)
        # planning world w * 12 + a: world w's object, action a
        self.plan = TouchEnv(env.model.objects, W * NUM_ACTIONS, config=config, seed=0, device=env.device,
                             hand=env.model.hand, object_index=np.repeat(self._objects, NUM_ACTIONS))
        self.plan.reset()
        self.value = np.zeros((W, NUM_ACTIONS))
        self.taught = np.zeros(W, dtype=bool)

    def reset(self, mask: np.ndarray) -> None:
        self.grid.reset(mask)

    def act(self) -> np.ndarray:
        env, plan, W = self.env, self.plan, self.env.num_worlds
        if not np.array_equal(env.model.object_index.numpy(), self._objects):
            raise InputError("the information teacher's worlds changed objects: train with as many worlds as objects or more")
        grid_action = self.grid.act()
        poses = transform_to_matrix(env.state.object_pose.numpy())
        plan.set_object_poses(np.repeat(poses, NUM_ACTIONS, axis=0))
        plan.state.contacts.count.zero_()  # only this step's planned contacts
        plan.touch_at(np.repeat(env.state.wrist.numpy(), NUM_ACTIONS, axis=0))
        before = plan.state.contacts.count.numpy().copy()
        plan.step(np.tile(np.arange(NUM_ACTIONS, dtype=np.int32), W), auto_reset=False)
        # the information of each world's contacts so far, plus each planned move's new ones
        # (the buffers' first columns only: the planned worlds hold this step's contacts alone)
        now, planned = env.state.contacts, plan.state.contacts
        count, after = now.count.numpy(), planned.count.numpy()
        n, m = max(int(count.max()), 1), max(int(after.max()), 1)
        current = information_matrix(now.point.numpy()[:, :n], now.normal.numpy()[:, :n], np.arange(n) < count[:, None],
                                     poses[:, :3, 3], self.radius)
        column = np.arange(m)
        new = information_matrix(planned.point.numpy()[:, :m], planned.normal.numpy()[:, :m],
                                 (column >= before[:, None]) & (column < after[:, None]),
                                 np.repeat(poses[:, :3, 3], NUM_ACTIONS, axis=0), np.repeat(self.radius, NUM_ACTIONS))
        self.value = np.linalg.slogdet(current[:, None] + new.reshape(W, NUM_ACTIONS, 6, 6) + self.prior * np.eye(6))[1]
        self.taught = self.value.max(axis=1) > self.value.min(axis=1)
        action = np.where(self.taught, self.value.argmax(axis=1), grid_action)
        self.grid.follow(action, self.taught)
        return action.astype(np.int32)


def object_radius(obj) -> float:
    """[m] the largest distance of the object's vertices from their mean: the teacher's ``r``."""
    v = np.asarray(obj.vertices, dtype=np.float64)
    return float(np.linalg.norm(v - v.mean(axis=0), axis=1).max())
