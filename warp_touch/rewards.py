"""The explorer's reward (paper, Sec. Reward Design) as small named terms combined by a config.

Per finger f, with R_T^f the finger's touch (any of its regions fired this step):

    R_f = R_T^f * R_M                     if the step repeats a (pose, action) pair of the history
    R_f = R_T^f * (alpha + beta * R_B^f)  otherwise

and the step's reward is R_t = mean_f R_f + gamma * R_P. The terms:

- T, :func:`touch` (W, 5) in {0, 1}: the finger touched.
- B, :func:`curiosity` (W, 5): 1 / N(f, T_t), N the finger's visit count of the voxel it
  touched (counted by the env's voxel memory, this visit included; 0 where it did not touch).
- M, :func:`repeated` (W,) bool: the wrist pose before the action lies within half a step of a
  pose of the last ``history`` steps at which the same action was taken (``ShortMemory``);
  such a step earns ``short_memory_penalty`` per touching finger instead of the touch reward.
- P, :func:`pose_feedback` (W,): AUC of ADD-S of ``warp_touch.pose.estimate`` on the
  episode's contacts so far, against the simulator's object pose, every ``pose_every`` steps of
  an episode (0 at the other steps).
- D, the dense pose gain (W,): at every ``pose_every``-th step of an episode, the AUC of ADD-S
  of the estimate then (:func:`pose_feedback`) less that of the episode's previous estimate (0
  before the first), so an episode's gains sum to its last estimate's AUC; 0 at the other steps.
  Beyond the paper, which pays P every 50 steps because an estimate took it 7 to 15 s: with
  estimates of 0.1 to 0.4 s, C = 5 pays each few touches by what they taught the estimator.

A reward variant is a string of the letters in use, as the paper names its ablations: "TMBP"
(all), "TMB", "TB", "TM"; "TMBD" the dense pose gain. Without B, beta counts 0; without M, no
step is a repeat; without P or D, gamma counts 0. Each term's contribution is logged per step (``RewardManager.compute``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from warp_touch.env import NUM_FINGERS, NUM_REGIONS, TouchEnv
from warp_touch.errors import InputError
from warp_touch.metrics import add_s, auc_add_s, sample_model_points
from warp_touch.pose import ContactCloud, PoseConfig, estimate_batch
from warp_touch.pose.estimator import Stage

TERMS = "TMBPD"

FAST_POSE = PoseConfig(
    grid_viewpoints=20,
    grid_inplane=8,
    stages=(
        Stage(keep=0, coverage_keep=0, iterations=3, sigma_point=0.010, sigma_normal=0.5, exact=False, all_points=False),
        Stage(keep=64, coverage_keep=0, iterations=4, sigma_point=0.006, sigma_normal=0.4, exact=False, all_points=False),
        Stage(keep=12, coverage_keep=4, iterations=4, sigma_point=0.004, sigma_normal=0.35, exact=False, all_points=True),
        Stage(keep=3, coverage_keep=1, iterations=4, sigma_point=0.002, sigma_normal=0.25, exact=True, all_points=True),
        Stage(keep=1, coverage_keep=0, iterations=5, sigma_point=0.0015, sigma_normal=0.25, exact=True, all_points=True),
    ),
)
"""A cheaper estimate for the pose reward (``--pose-fast`` of the training): a coarser rotation
grid (20 x 8 against 42 x 12 starts) and fewer hypotheses and iterations per stage than
``PoseConfig``'s defaults; cost and agreement with the default are measured by
``scripts/bench_pose_reward.py`` (``docs/train.md``)."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights and settings of the reward (units: metres, radians, steps)."""

    terms: str = "TMBP"
    """The reward variant: letters of T (touch), M (short memory), B (curiosity), P (pose), D (pose gain)."""
    alpha: float = 1.0
    """Touch reward per touching finger."""
    beta: float = 1.0
    """Weight of the curiosity bonus 1 / N."""
    short_memory_penalty: float = -1.0
    """R_M: reward per touching finger on a step that repeats a (pose, action) pair."""
    history: int = 10
    """k: the (pose, action) pairs of this many last steps form the short memory."""
    gamma: float = 1.0
    """Weight of the pose feedback R_P and of the pose gain D."""
    pose_every: int = 50
    """C: the pose feedback (P) and the pose gain (D) are computed at every C-th step of an episode."""

    def __post_init__(self):
        if not self.terms or "T" not in self.terms or set(self.terms) - set(TERMS):
            raise InputError(f"reward terms {self.terms!r}: use T and any of M, B, P, D (e.g. TMBP, TMB, TB, TM, TMBD)")
        if self.history < 1 or self.pose_every < 1:
            raise InputError(f"history and pose_every must be at least 1, got {self.history} and {self.pose_every}")


def touch(env: TouchEnv) -> torch.Tensor:
    """R_T (W, 5) float32 in {0, 1}: finger f fired at least one of its regions this step."""
    t = wp.to_torch(env.state.touch).view(env.num_worlds, NUM_FINGERS, NUM_REGIONS)
    return (t.amax(dim=2) > 0).float()


def curiosity(env: TouchEnv) -> torch.Tensor:
    """R_B (W, 5) float32: 1 / N(f, T_t), the inverse visit count of the voxel finger f touched
    (0 where it did not touch, or the voxel table was full)."""
    n = wp.to_torch(env.state.visits).float()
    return torch.where(n > 0, 1.0 / n.clamp(min=1.0), torch.zeros_like(n))


class ShortMemory:
    """The last ``k`` (wrist pose, action) pairs of every world, (W, k) ring buffers.

    Two poses are the same when their positions differ by less than half ``step_translate`` and
    their rotations by less than half ``step_rotate``: a move that was blocked, or undone by its
    opposite, returns to the same pose.
    """

    def __init__(self, num_worlds: int, k: int, step_translate: float, step_rotate: float, device=None):
        self.position = torch.zeros(num_worlds, k, 3, device=device)
        self.rotation = torch.zeros(num_worlds, k, 4, device=device)
        self.action = torch.full((num_worlds, k), -1, dtype=torch.int64, device=device)
        self.slot = 0
        self.pos_tol = 0.5 * step_translate
        self.cos_half = float(np.cos(0.25 * step_rotate))

    def push(self, wrist: torch.Tensor, action: torch.Tensor) -> None:
        """Remember the pairs of this step (oldest dropped)."""
        self.position[:, self.slot] = wrist[:, :3]
        self.rotation[:, self.slot] = wrist[:, 3:]
        self.action[:, self.slot] = action
        self.slot = (self.slot + 1) % self.action.shape[1]

    def forget(self, mask: torch.Tensor) -> None:
        """Clear the worlds in the (W,) boolean mask (a new episode)."""
        self.action[mask] = -1


def repeated(memory: ShortMemory, wrist: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """R_M's condition (W,) bool: this step's pair (``wrist`` (W, 7) xyz + xyzw before the action,
    ``action`` (W,)) was taken in the last k steps (``memory``)."""
    near = (memory.position - wrist[:, None, :3]).norm(dim=2) < memory.pos_tol
    aligned = (memory.rotation * wrist[:, None, 3:]).sum(dim=2).abs() > memory.cos_half
    return (near & aligned & (memory.action == action[:, None])).any(dim=1)


def world_clouds(env: TouchEnv, worlds, holder_kinematics: bool = False) -> list[ContactCloud]:
    """The listed worlds' contacts as ``estimate_batch`` clouds: each world's object mesh, its
    explorer's start position as the viewpoint and the env's contact offset. With
    ``holder_kinematics``, a world whose holder holds its object drops the contacts on the
    holder and adds the holder's own (``warp_touch.holder.estimation_cloud``, as ``estimate-pose``
    does); otherwise every explorer contact goes in."""
    object_index = env.model.object_index.numpy()
    start = env.state.wrist_start.numpy()
    clouds = []
    for w in np.asarray(worlds, dtype=np.int64):
        contacts = env.contacts(int(w))
        points, normals = contacts["points"], contacts["normals"]
        obj = env.model.objects[object_index[w]]
        if holder_kinematics and env.holder is not None and env.holder_report["stable"][w]:
            from warp_touch.explore import holder_entries  # the holder's modules load only where a holder holds
            from warp_touch.holder import estimation_cloud

            held = holder_entries(env, obj, int(w))["arrays"]
            points, normals, _keep, _added = estimation_cloud(points, normals, held, {}, True, env.device, hand=env.holder.hand)
        clouds.append(ContactCloud(points, normals, obj.vertices, obj.faces, viewpoint_origin=start[w, :3],
                                   contact_offset=env.config.contact_offset))
    return clouds


def pose_feedback(env: TouchEnv, worlds: np.ndarray, model_points: list[np.ndarray], seed: int = 0, pose_config=None) -> torch.Tensor:
    """R_P (W,) float32: AUC of ADD-S of the pose estimated from each listed world's contacts
    (``worlds``, indices), against the world's true object pose; 0 for the other worlds and for
    worlds with too few contacts to estimate. ``model_points[o]``: ADD-S sample points of object o.
    All listed worlds are estimated in one ``estimate_batch`` call."""
    reward = torch.zeros(env.num_worlds)
    object_index = env.model.object_index.numpy()
    estimates = estimate_batch(world_clouds(env, worlds), seed=seed, device=env.device, config=pose_config,
                               skip_invalid=True)
    for w, est in zip(worlds, estimates):
        if not isinstance(est, InputError):
            reward[w] = auc_add_s([add_s(est.pose, env.object_pose_matrix(int(w)), model_points[object_index[w]])])
    return reward


class RewardManager:
    """Computes the configured reward of every world after each step and logs its terms.

    Call :meth:`compute` after ``env.step`` (before the done worlds are reset) with the wrist
    poses before the step and the actions, then :meth:`forget` for the worlds that start anew.
    """

    def __init__(self, env: TouchEnv, config: RewardConfig | None = None, seed: int = 0, pose_config=None):
        self.env = env
        self.config = config or RewardConfig()
        self.seed = seed
        self.pose_config = pose_config
        tc = env.config
        self.memory = ShortMemory(env.num_worlds, self.config.history, tc.step_translate, tc.step_rotate, wp.device_to_torch(env.device))
        pose = "P" in self.config.terms or "D" in self.config.terms
        self.model_points = [sample_model_points(o.vertices, o.faces) for o in env.model.objects] if pose else []
        self.last_auc = torch.zeros(env.num_worlds)
        """(W,) AUC of ADD-S of each world's last estimate this episode (D), 0 before the first."""

    def compute(self, wrist_before: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """(rewards (W,) float32, log {"/reward/<term>": mean contribution per world}) of this step."""
        c, env = self.config, self.env
        r_t = touch(env)
        fingers = {"touch": c.alpha * r_t}
        if "B" in c.terms:
            fingers["curiosity"] = c.beta * r_t * curiosity(env)
        if "M" in c.terms:
            rep = repeated(self.memory, wrist_before, action)
            self.memory.push(wrist_before, action)
            fingers = {k: torch.where(rep[:, None], torch.zeros_like(v), v) for k, v in fingers.items()}
            fingers["short_memory"] = torch.where(rep[:, None], c.short_memory_penalty * r_t, torch.zeros_like(r_t))
        terms = {k: v.mean(dim=1) for k, v in fingers.items()}
        reward = sum(terms.values())
        if "P" in c.terms or "D" in c.terms:
            step = wp.to_torch(env.state.step)
            due = np.flatnonzero(((step > 0) & (step % c.pose_every == 0)).cpu().numpy())
            auc = pose_feedback(env, due, self.model_points, self.seed, self.pose_config)
            if "P" in c.terms:
                terms["pose"] = c.gamma * auc.to(reward.device)
                reward = reward + terms["pose"]
            if "D" in c.terms:
                gain = torch.zeros_like(auc)
                gain[due] = auc[due] - self.last_auc[due]
                self.last_auc[due] = auc[due]
                terms["pose_gain"] = c.gamma * gain.to(reward.device)
                reward = reward + terms["pose_gain"]
        return reward, {f"/reward/{k}": float(v.mean()) for k, v in terms.items()}

    def forget(self, mask: torch.Tensor) -> None:
        self.memory.forget(mask)
        self.last_auc[mask.cpu()] = 0.0
