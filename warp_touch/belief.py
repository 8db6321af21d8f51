"""E: features of the current pose estimate, a state term beyond the paper's (``docs/train.md``).

The paper's state (B, F, T, R, M) tells the explorer what its hand feels and where it has been,
not what the pose estimate believes. :class:`Belief` keeps, per world, 8 numbers about the
estimate of the episode's contacts so far, refreshed at every ``every``-th step of an episode
(all due worlds in one ``estimate_batch`` call, ``warp_touch.rewards.FAST_POSE``) and held in
between; zeros after a reset and until a world has enough contacts to estimate:

- valid (1): 1 where the world has an estimate, else 0;
- centre (3) [m]: the estimated object's centre (the mean of its surface samples, posed by the
  best hypothesis), in the wrist frame;
- spread (1) [m]: over the surface samples, the score-weighted mean distance between each
  other ranked hypothesis's posing of a sample and the best's (0 with one hypothesis);
- disputed (3) [m]: where the hypotheses disagree, the best-posed samples' mean weighted by
  that per-sample distance (the centre where they all agree), in the wrist frame.

Only what a real system has goes in: the contacts, the model mesh, the explorer's start
position, and with a holding hand its known kinematics (contacts on it dropped, its own
contacts added: ``warp_touch.holder.estimation_cloud``); never the simulator's object pose.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch.env import TouchEnv
from warp_touch.errors import InputError
from warp_touch.metrics import sample_surface
from warp_touch.pose import estimate_batch
from warp_touch.rewards import FAST_POSE, world_clouds

WIDTH = 8
"""Floats of the E term per world."""
SAMPLES = 256
"""Surface samples per object for the centre, spread and disputed features."""


def features(ranked, samples: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """(8,) float32 E features of one estimate: ``ranked`` [(pose (4, 4), score), ...] best first
    (``PoseEstimate.ranked``), ``samples`` (S, 3) object-frame surface points, ``wrist`` (7,)
    wrist-to-world, xyz + quaternion xyzw."""
    poses = np.stack([p for p, _ in ranked])
    scores = np.array([s for _, s in ranked], dtype=np.float64)
    posed = samples[None] @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]  # (K, S, 3)
    centre = posed[0].mean(axis=0)
    disputed, spread = centre, 0.0
    if len(poses) > 1 and scores[1:].sum() > 0:
        apart = np.linalg.norm(posed[1:] - posed[0], axis=2)  # (K-1, S)
        per_sample = scores[1:] @ apart / scores[1:].sum()
        spread = float(per_sample.mean())
        if per_sample.sum() > 1e-12:
            disputed = per_sample @ posed[0] / per_sample.sum()
    to_wrist = Rotation.from_quat(wrist[3:7]).inv()
    local = to_wrist.apply(np.stack([centre, disputed]) - wrist[:3])
    return np.array([1.0, *local[0], spread, *local[1]], dtype=np.float32)


class Belief:
    """The E term's per-world features (``features``, (W, 8) float32 torch, on the env's device).

    Args:
        env: the touch env.
        every: refresh the features at every ``every``-th step of an episode.
        seed: seeds the estimates.
    """

    def __init__(self, env: TouchEnv, every: int = 10, seed: int = 0):
        if every < 1:
            raise InputError(f"the estimate features' interval must be at least 1 step, got {every}")
        self.env, self.every, self.seed, self.pose_config = env, every, seed, FAST_POSE
        W = env.num_worlds
        self.features = torch.zeros(W, WIDTH, device=wp.device_to_torch(env.device))
        self.updated_at = np.full(W, -1)  # the episode step of each world's last refresh, -1 none
        rng = np.random.default_rng(seed)
        self.samples = [sample_surface(o.vertices, o.faces, SAMPLES, seed=int(rng.integers(2**31)))[0]
                        for o in env.model.objects]

    def forget(self, mask) -> None:
        """Zero the worlds of the boolean (W,) ``mask`` (they start a new episode)."""
        mask = np.asarray(torch.as_tensor(mask).cpu(), dtype=bool)
        self.features[torch.as_tensor(mask, device=self.features.device)] = 0.0
        self.updated_at[mask] = -1

    def due(self) -> np.ndarray:
        """Indices of the worlds whose episode step is a positive multiple of ``every`` and that
        were not refreshed at this step yet."""
        step = self.env.state.step.numpy()
        return np.flatnonzero((step > 0) & (step % self.every == 0) & (self.updated_at != step))

    def update(self) -> np.ndarray:
        """Refresh the due worlds (``due``) in one ``estimate_batch`` call; a world with too few
        or degenerate contacts keeps zeros. Returns the refreshed worlds' indices."""
        worlds = self.due()
        if not len(worlds):
            return worlds
        env = self.env
        step = env.state.step.numpy()
        object_index = env.model.object_index.numpy()
        wrist = env.state.wrist.numpy()
        estimates = estimate_batch(world_clouds(env, worlds, holder_kinematics=True), seed=self.seed, device=env.device,
                                   config=self.pose_config, skip_invalid=True)
        out = np.zeros((len(worlds), WIDTH), dtype=np.float32)
        for i, (w, est) in enumerate(zip(worlds, estimates)):
            if not isinstance(est, InputError):
                out[i] = features(est.ranked, self.samples[object_index[w]], wrist[w])
        self.features[torch.as_tensor(worlds, device=self.features.device)] = torch.as_tensor(out, device=self.features.device)
        self.updated_at[worlds] = step[worlds]
        return worlds
