"""The holder's imitation-trained grasp policy (``docs/holder.md``): a small torch MLP from the
holder's observation (its 5 finger bends F, its wrist rotation relative to its start R, its 24
touch states T, its last action A one-hot, and what it senses of its grasp from both hands'
contacts: their signed Ferrari-Canny distance, the wrench direction they resist least, the
centroids and counts of the explorer's and its own contacts in its wrist frame: ``OBS_SIZE`` =
59 floats, ``warp_touch.holder.holder_observation``) to the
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

OBS_SIZE = 59
"""Width of the holder's observation: F (5), R (3), T (24), A (12), the grasp's signed distance
(1), its least-resisted wrench direction (6), the explorer's contacts' centroid and count (4),
the holder's own (4)."""
NUM_ACTIONS = 12
"""The holder's actions: the touch kernel's 6 translations and 6 rotations of the wrist."""
SHIPPED_POLICY = ASSET_DIR / "holder_policy.pt"
"""The policy installed with the package (``HolderConfig(mode="policy", policy=None)``)."""
INFO_KEY = "warp_touch_holder"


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
