"""The holder's imitation-trained grasp policy (``docs/holder.md``): a small torch MLP from the
holder's observation (its 5 finger bends F, its wrist rotation relative to its start R, its 24
touch states T, its last action A one-hot: ``OBS_SIZE`` = 44 floats,
``warp_touch.holder.holder_observation``) to the
logits of its 12 actions. ``train/train_holder.py`` trains it by behaviour cloning on the
scripted expert's demonstrations and DAgger rounds; ``assets/holder_policy.pt`` is the shipped
one, which ``HolderConfig(mode="policy")`` loads when no other is given.

A policy file is a torch checkpoint (tensors and plain data only, read with
``weights_only=True``): {"warp_touch_holder": {"obs_size", "num_actions", "hidden", ...training
info}, "state_dict": the MLP's weights and its observation normalisation}.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from warp_touch.assets import ASSET_DIR
from warp_touch.errors import InputError
from warp_touch.io import atomic_write, read_torch_file

OBS_SIZE = 44
"""Width of the holder's observation: F (5), R (3), T (24), A (12)."""
NUM_ACTIONS = 12
"""The holder's actions: the touch kernel's 6 translations and 6 rotations of the wrist."""
SHIPPED_POLICY = ASSET_DIR / "holder_policy.pt"
"""The policy installed with the package (``HolderConfig(mode="policy", policy=None)``)."""
INFO_KEY = "warp_touch_holder"
SOFT_TEMPERATURE = 0.1
"""``soft_targets``' default temperature, a fraction of each state's spread of scores."""


class HolderPolicy(torch.nn.Module):
    """MLP (tanh hidden layers) from a (N, OBS_SIZE) observation, normalised by the demonstrations'
    mean and standard deviation (buffers ``obs_mean``, ``obs_std``), to (N, NUM_ACTIONS) logits."""

    def __init__(self, hidden=(64, 64)):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        layers, width = [], OBS_SIZE
        for h in self.hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.Tanh()]
            width = h
        layers.append(torch.nn.Linear(width, NUM_ACTIONS))
        self.net = torch.nn.Sequential(*layers)
        self.register_buffer("obs_mean", torch.zeros(OBS_SIZE))
        self.register_buffer("obs_std", torch.ones(OBS_SIZE))

    def set_normalisation(self, observations: torch.Tensor) -> None:
        """Normalise inputs by the mean and standard deviation of ``observations`` (N, OBS_SIZE);
        a column that never changes keeps a unit scale."""
        std = observations.std(dim=0)
        self.obs_mean.copy_(observations.mean(dim=0))
        self.obs_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net((observations - self.obs_mean) / self.obs_std)

    @torch.no_grad()
    def act(self, observations: np.ndarray) -> np.ndarray:
        """(N,) int64 greedy actions (the largest logit) of (N, OBS_SIZE) observations."""
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        return self(x).argmax(dim=1).numpy().astype(np.int64)

    @torch.no_grad()
    def sample(self, observations: np.ndarray, temperature: float, rng: np.random.Generator) -> np.ndarray:
        """(N,) int64 actions of (N, OBS_SIZE) observations drawn from the softmax of the logits
        over ``temperature`` (> 0; 1 the policy's own distribution, towards 0 the greedy ``act``),
        one uniform draw of the seeded ``rng`` per row (inverse of the cumulative distribution)."""
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        p = torch.softmax(self(x).double() / temperature, dim=1).numpy()
        cdf = np.cumsum(p, axis=1)
        u = rng.random(len(p))[:, None] * cdf[:, -1:]
        return np.minimum((cdf <= u).sum(axis=1), NUM_ACTIONS - 1).astype(np.int64)


def soft_targets(scores: np.ndarray, temperature: float = SOFT_TEMPERATURE) -> np.ndarray:
    """(n, NUM_ACTIONS) float32 training targets from the expert's scores of every action
    (``Holder.expert_outcomes``' "score", (n, NUM_ACTIONS), -inf for the actions it excludes):
    per state, the softmax of its finite scores at ``temperature`` times their spread (largest
    minus smallest; 1 where they are all equal), 0 for the excluded actions. A small
    temperature tends to the expert's argmax, a large one to uniform over the valid actions; the
    spread makes it independent of the scores' scale. A state without a finite score (no
    outcome the expert may take has a contact: it ranks none) gets the uniform distribution."""
    s = np.asarray(scores, dtype=np.float64)
    ranked = np.isfinite(s).any(axis=1, keepdims=True)
    s = np.where(ranked, s, 0.0)
    finite = np.isfinite(s)
    top = np.where(finite, s, -np.inf).max(axis=1, keepdims=True)
    spread = top - np.where(finite, s, np.inf).min(axis=1, keepdims=True)
    scale = temperature * np.where(spread > 0, spread, 1.0)
    weight = np.where(finite, np.exp((np.where(finite, s, top) - top) / scale), 0.0)
    return (weight / weight.sum(axis=1, keepdims=True)).astype(np.float32)


def save_holder_policy(path, policy: HolderPolicy, info: dict | None = None) -> Path:
    """Write ``policy`` to ``path`` atomically (a temporary file renamed over it) with the plain
    data ``info`` (training settings and figures)."""
    saved = {INFO_KEY: {**(info or {}), "obs_size": OBS_SIZE, "num_actions": NUM_ACTIONS, "hidden": list(policy.hidden)},
             "state_dict": policy.state_dict()}
    return atomic_write(path, lambda tmp: torch.save(saved, tmp))


def load_holder_policy(path=None) -> HolderPolicy:
    """The policy in ``path`` (None: the shipped ``SHIPPED_POLICY``) in eval mode. InputError, one
    line, for a missing file (or none shipped), a folder, a file torch cannot read, a checkpoint
    that is not a holder policy, or one for another observation size or action count."""
    if path is None:
        if not SHIPPED_POLICY.is_file():
            raise InputError("no holder policy is shipped with this install: pass --holder-policy CKPT "
                             "(train one with train/train_holder.py)")
        path = SHIPPED_POLICY
    saved = read_torch_file(path, "holder policy", "pass a file written by train/train_holder.py")
    info = saved.get(INFO_KEY) if isinstance(saved, dict) else None
    if not isinstance(info, dict) or not isinstance(saved.get("state_dict"), dict):
        raise InputError(f"{path} is not a holder policy (no {INFO_KEY} settings or weights): "
                         "pass a file written by train/train_holder.py")
    if info.get("obs_size") != OBS_SIZE or info.get("num_actions") != NUM_ACTIONS:
        raise InputError(f"holder policy {path} takes {info.get('obs_size')} observations and gives "
                         f"{info.get('num_actions')} actions; the holder's are {OBS_SIZE} and {NUM_ACTIONS}: "
                         "pass a policy trained for this holder")
    hidden = info.get("hidden")
    if not isinstance(hidden, (list, tuple)) or not all(isinstance(h, int) and h > 0 for h in hidden):
        raise InputError(f"holder policy {path} has no valid hidden layer sizes: pass a file written by train/train_holder.py")
    policy = HolderPolicy(hidden)
    try:
        policy.load_state_dict(saved["state_dict"])
    except (RuntimeError, KeyError, TypeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"holder policy {path}: its weights do not match its settings ({first}): "
                         "pass a file written by train/train_holder.py") from None
    return policy.eval()
