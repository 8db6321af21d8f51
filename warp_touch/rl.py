"""PPO for the explorer with rsl-rl: the VecEnv over :class:`~warp_touch.env.TouchEnv`, a
categorical action distribution for the 12 discrete actions, the training config and the
policy loader.

- :class:`ExplorerVecEnv`: rsl-rl's ``VecEnv`` contract. Observations are one group,
  ``"policy"``, the concatenated state terms (``warp_touch.observations``, e.g. "BFTRM"); the
  reward is ``warp_touch.rewards.RewardManager``'s, its terms logged under ``/reward/``, and
  what the worlds' buffers could not keep under ``/dropped/`` (:func:`dropped_log`).
  Worlds that end an episode are reset within the same step, so the returned observation of a
  done world is the first of its next episode (rsl-rl's convention); ``time_outs`` marks the
  episodes that ended at the horizon.
- :class:`CategoricalDistribution`: rsl-rl ``Distribution`` over ``num_actions`` classes; a
  sample is a one-hot (W, 12) float tensor, so rsl-rl's storage keeps its usual (W, num_actions)
  action layout; the env takes the argmax.
- :func:`collect_demonstrations` and :func:`behaviour_clone`: the paper's warm start, the
  actor fitted by cross-entropy to a scripted explorer's actions (the grid search) before PPO.
- :func:`train_config`: the plain dict ``rsl_rl.runners.OnPolicyRunner`` takes.
- :func:`load_policy`: rebuilds the actor of a checkpoint written by ``train/train_explorer.py``
  (it stores its settings under ``infos["warp_touch"]``).
"""

from __future__ import annotations

import dataclasses
import io
import json
import time

import numpy as np

import torch
import warp as wp
from rsl_rl.env import VecEnv
from rsl_rl.models import MLPModel, RNNModel
from rsl_rl.modules.distribution import Distribution
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict
from torch.distributions import Categorical

from warp_touch.belief import Belief
from warp_touch.env import NUM_ACTIONS, TouchEnv
from warp_touch.errors import InputError
from warp_touch.io import atomic_write, read_torch_file
from warp_touch.observations import check_terms, observe
from warp_touch.rewards import RewardConfig, RewardManager

OBS_GROUP = "policy"


class CategoricalDistribution(Distribution):
    """Categorical distribution over ``output_dim`` actions from the MLP's logits; samples,
    means and log-probabilities use one-hot (..., output_dim) action vectors."""

    def __init__(self, output_dim: int) -> None:
        super().__init__(output_dim)
        self._distribution: Categorical | None = None

    def update(self, mlp_output: torch.Tensor) -> None:
        self._distribution = Categorical(logits=mlp_output, validate_args=False)

    def sample(self) -> torch.Tensor:
        return torch.nn.functional.one_hot(self._distribution.sample(), self.output_dim).float()

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return _one_hot_argmax(mlp_output, self.output_dim)

    def as_deterministic_output_module(self) -> torch.nn.Module:
        return _ArgmaxOneHot(self.output_dim)

    @property
    def input_dim(self) -> int:
        return self.output_dim

    @property
    def mean(self) -> torch.Tensor:
        return self._distribution.probs

    @property
    def std(self) -> torch.Tensor:
        p = self._distribution.probs
        return (p * (1.0 - p)).sqrt()

    @property
    def entropy(self) -> torch.Tensor:
        return self._distribution.entropy()

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        return (self._distribution.logits,)

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        return self._distribution.log_prob(outputs.argmax(dim=-1))

    def kl_divergence(self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return torch.distributions.kl_divergence(Categorical(logits=old_params[0]), Categorical(logits=new_params[0]))


def _one_hot_argmax(x: torch.Tensor, n: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(x.argmax(dim=-1), n).float()


class _ArgmaxOneHot(torch.nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _one_hot_argmax(x, self.n)


def actor_logits(actor: MLPModel, observations: torch.Tensor) -> torch.Tensor:
    """(N, 12) action logits of an rsl-rl actor on (N, D) observations, normalised as it does. A
    recurrent actor (``RNNModel``) takes the N rows as one step of N worlds and advances its
    hidden state (reset per world with ``actor.reset(dones)``)."""
    latent = actor.obs_normalizer(observations)
    if getattr(actor, "is_recurrent", False):
        latent = actor.rnn(latent).squeeze(0)
    return actor.mlp(latent)


def sample_actions(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """(N,) int64 actions drawn from the categorical distributions of (N, 12) ``logits`` with the
    seeded ``generator``."""
    return torch.multinomial(torch.softmax(logits, dim=-1), 1, generator=generator)[:, 0]


def observation_width(actor: MLPModel) -> int:
    """The observation width D an actor (MLP or recurrent) takes."""
    return actor.rnn.rnn.input_size if getattr(actor, "is_recurrent", False) else actor.mlp[0].in_features


class ExplorerVecEnv(VecEnv):
    """rsl-rl VecEnv of the explorer (see the module docstring).

    Args:
        env: the touch env (its worlds are the VecEnv's envs).
        obs_terms: the state representation, letters of B, F, T, R, M, A ("BFTRM", "FTRM", "BFTR", "BFTRMA").
        reward: :class:`~warp_touch.rewards.RewardConfig` (variant "TMBP", "TMB", "TB", "TM", ...).
        seed: seeds the pose-feedback estimates.
        pose_config: ``warp_touch.pose.PoseConfig`` of the pose feedback (None: defaults).
        estimate_every: with the E term, its features are refreshed at every this many steps of
            an episode (``warp_touch.belief.Belief``).

    With more objects than worlds, each world that starts a new episode takes the next object
    of a deck (shuffled permutations of all the objects, seeded; ``TouchEnv.assign_objects``),
    so every object is trained on.
    """

    def __init__(self, env: TouchEnv, obs_terms: str = "BFTRM", reward: RewardConfig | None = None, seed: int = 0,
                 pose_config=None, estimate_every: int = 10):
        self.env = env
        self.obs_terms = check_terms(obs_terms)
        self.belief = Belief(env, estimate_every, seed) if "E" in obs_terms else None
        self.deck_rng = np.random.default_rng([seed, 1]) if len(env.model.objects) > env.num_worlds else None
        self.deck: list[int] = []
        """The objects the next resets take, in order (refilled with a permutation of all)."""
        self.rewards = RewardManager(env, reward, seed=seed, pose_config=pose_config)
        self.num_envs = env.num_worlds
        self.num_actions = NUM_ACTIONS
        self.max_episode_length = env.config.max_steps
        self.device = wp.device_to_torch(env.device)
        self.cfg = {"touch": dataclasses.asdict(env.config), "reward": dataclasses.asdict(self.rewards.config),
                    "obs_terms": obs_terms}
        self.step_log: list[dict[str, float]] = []
        """Per step: the mean reward ("reward") and the mean of each reward term ("/reward/<term>")."""
        env.reset()
        self.episode_length_buf = wp.to_torch(env.state.step)

    def get_observations(self) -> TensorDict:
        return TensorDict({OBS_GROUP: observe(self.env, self.obs_terms, self.belief).clone()}, batch_size=[self.num_envs])

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """``actions``: (W, 12) one-hot (or scores: the argmax is taken) or (W,) action indices.
        Logs ``/perf/env_steps_per_s``: W over the wall time of this step (simulation, reward and
        resets) [1/s]."""
        start = time.perf_counter()
        index = actions.argmax(dim=-1) if actions.dim() == 2 else actions.long()
        wrist_before = wp.to_torch(self.env.state.wrist).clone()
        done = wp.to_torch(self.env.step(index.to(torch.int32), auto_reset=False)).clone().bool()
        reward, log = self.rewards.compute(wrist_before, index)
        log.update(dropped_log(self.env))
        if self.env.holder is not None:
            log["/holder/held"] = float(self.env.model.holder_geometry.active.numpy().mean())
        time_outs = done & (wp.to_torch(self.env.state.step) >= self.max_episode_length)
        if self.deck_rng is not None and bool(done.any()):
            worlds = np.flatnonzero(done.cpu().numpy())
            self.env.assign_objects(worlds, self._next_objects(len(worlds)))
        self.env.reset_worlds(done)
        self.rewards.forget(done)
        if self.belief is not None:  # the new episodes' worlds start from zeros
            self.belief.forget(done)
            self.belief.update()
        log["/perf/env_steps_per_s"] = self.num_envs / max(time.perf_counter() - start, 1e-9)
        self.step_log.append({"reward": float(reward.mean()), **log})
        return self.get_observations(), reward, done.long(), {"time_outs": time_outs, "log": log}


    def _next_objects(self, n: int) -> list[int]:
        while len(self.deck) < n:
            self.deck += [int(i) for i in self.deck_rng.permutation(len(self.env.model.objects))]
        taken, self.deck = self.deck[:n], self.deck[n:]
        return taken


def dropped_log(env: TouchEnv) -> dict[str, float]:
    """{"/dropped/contacts": ..., "/dropped/voxel_visits": ...}: the mean per world of what the
    episodes so far could not keep (``TouchEnv.dropped``; nonzero means the contact buffer or
    the voxel table is too small for the episode length, and the curiosity bonus of the
    visits turned away was 0)."""
    return {f"/dropped/{k}": float(v.mean()) for k, v in env.dropped().items()}


def _state_arrays(obj, prefix: str = "") -> dict[str, wp.array]:
    """The Warp arrays of ``obj`` (a dataclass or Warp struct of arrays, nested; fields that are
    None, such as the holder's without a holder, skipped) by dotted name."""
    names = [f.name for f in dataclasses.fields(obj)] if dataclasses.is_dataclass(obj) else list(obj._cls.vars)
    out = {}
    for name in names:
        value = getattr(obj, name)
        if value is None:
            continue
        if isinstance(value, wp.array):
            out[prefix + name] = value
        else:
            out.update(_state_arrays(value, f"{prefix}{name}."))
    return out


def _env_arrays(env: TouchEnv) -> dict[str, wp.array]:
    """Every buffer a resumed training must restore, by dotted name: the env's state
    (``TouchState``, contacts and voxel table included) and, with a holder, the holder's link
    boxes (``holder_geometry.*``, set at each grasp) and the holder's own worlds' state
    (``holder_worlds.*``)."""
    arrays = _state_arrays(env.state)
    if env.holder is not None:
        arrays.update(_state_arrays(env.model.holder_geometry, "holder_geometry."))
        arrays.update(_state_arrays(env.holder.state, "holder_worlds."))
    return arrays


def _pack(arrays: dict[str, np.ndarray]) -> torch.Tensor:
    """``arrays`` as the bytes of a compressed ``.npz`` in a uint8 tensor (:func:`_unpack` reads it)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return torch.frombuffer(bytearray(buffer.getvalue()), dtype=torch.uint8)


def _unpack(packed: torch.Tensor) -> dict[str, np.ndarray]:
    saved = np.load(io.BytesIO(packed.numpy().tobytes()))
    return {k: saved[k] for k in saved.files}


_DECK_MODEL = ("object_index", "object_radius", "planes", "voxel_origin")
"""The model arrays that follow a world's object when objects outnumber worlds."""


def training_state(vec: ExplorerVecEnv) -> dict:
    """What a resumed training needs beyond the models and the optimiser: every buffer of
    :func:`_env_arrays` (compressed ``.npz`` bytes as a uint8 tensor), with a holder its last
    grasps' report and its random generator's state, the reward's short memory and last pose
    AUCs, with the E term its features and refresh steps, with more objects than worlds the
    worlds' objects, workspaces and the object deck, and torch's CPU random state."""
    env = vec.env
    memory = vec.rewards.memory
    state = {"env_state": _pack({k: a.numpy() for k, a in _env_arrays(env).items()}),
             "memory": {"position": memory.position.clone(), "rotation": memory.rotation.clone(),
                        "action": memory.action.clone(), "slot": memory.slot},
             "last_auc": vec.rewards.last_auc.clone(), "torch_rng": torch.get_rng_state()}
    if env.holder is not None:
        state["holder_report"] = _pack(env.holder_report)
        state["holder_rng"] = json.dumps(env.holder.rng.bit_generator.state)
    if vec.belief is not None:
        state["belief"] = {"features": vec.belief.features.clone(), "updated_at": torch.as_tensor(vec.belief.updated_at)}
    if vec.deck_rng is not None:
        m = env.model
        state["objects"] = {"model": _pack({k: getattr(m, k).numpy() for k in _DECK_MODEL}),
                            "deck": torch.as_tensor(vec.deck, dtype=torch.int64),
                            "rng": json.dumps(vec.deck_rng.bit_generator.state)}
    return state



def restore_training_state(vec: ExplorerVecEnv, state: dict) -> None:
    """Put back what :func:`training_state` saved (same env settings, objects and world count);
    InputError when its buffers do not fit this env."""
    env = vec.env
    arrays = _env_arrays(env)
    saved = _unpack(state["env_state"])
    if set(saved) != set(arrays) or any(saved[k].shape != tuple(a.numpy().shape) for k, a in arrays.items()):
        raise InputError("the checkpoint's env state does not fit this env: resume with the settings it was trained with "
                         "(--worlds, --objects, --max-steps, --holder and the buffer sizes)")
    for k, a in arrays.items():
        a.assign(saved[k])
    if env.holder is not None:
        env.holder_report = _unpack(state["holder_report"])
        env.holder.rng.bit_generator.state = json.loads(state["holder_rng"])
    memory = vec.rewards.memory
    if memory.action.shape != state["memory"]["action"].shape:
        raise InputError("the checkpoint's short memory does not fit this reward: resume with the --rewards settings it was trained with")
    memory.position.copy_(state["memory"]["position"])
    memory.rotation.copy_(state["memory"]["rotation"])
    memory.action.copy_(state["memory"]["action"])
    memory.slot = int(state["memory"]["slot"])
    vec.rewards.last_auc.copy_(state["last_auc"])
    if vec.deck_rng is not None:
        for k, a in _unpack(state["objects"]["model"]).items():
            getattr(env.model, k).assign(a)
        vec.deck = [int(i) for i in state["objects"]["deck"]]
        vec.deck_rng.bit_generator.state = json.loads(state["objects"]["rng"])
    if vec.belief is not None:
        vec.belief.features.copy_(state["belief"]["features"])
        vec.belief.updated_at[:] = state["belief"]["updated_at"].numpy()
    torch.set_rng_state(state["torch_rng"])


class ExplorerRunner(OnPolicyRunner):
    """rsl-rl's ``OnPolicyRunner`` whose checkpoints are written atomically (a temporary file
    renamed over the path: an interrupted save leaves the previous checkpoint intact) and carry
    ``infos["warp_touch"]``: ``info`` (the settings, given at construction) and ``resume``
    (:func:`training_state`), so any checkpoint resumes to the very next update
    (:meth:`resume`)."""

    def __init__(self, env: ExplorerVecEnv, train_cfg: dict, info: dict, log_dir: str | None = None,
                 device: str = "cpu") -> None:
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.info = info

    def save(self, path: str, infos: dict | None = None) -> None:
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        resume = training_state(self.env)
        resume["hidden"] = {name: _hidden(model) for name, model in (("actor", self.alg.actor), ("critic", self.alg.critic))}
        saved["infos"] = {"warp_touch": {**self.info, "resume": resume}, **(infos or {})}
        atomic_write(path, lambda tmp: torch.save(saved, tmp))
        self.logger.save_model(path, self.current_learning_iteration)

    def resume(self, path) -> int:
        """Load a checkpoint of this training (models, optimiser, env state, random state) so
        that the next ``learn`` continues exactly where it stopped. Returns the iterations done;
        InputError when the file is missing, unreadable, not a checkpoint of this script, or
        one of other settings (state terms, reward, objects, worlds)."""
        saved = read_checkpoint(path)
        info = saved["infos"]["warp_touch"]
        if "resume" not in info or "critic_state_dict" not in saved or "optimizer_state_dict" not in saved:
            raise InputError(f"{path} holds no training state to resume from: pass a checkpoint written by train/train_explorer.py")
        for key in ("obs_terms", "estimate_every", "reward", "pose_fast", "objects", "num_worlds", "actor", "holder"):
            if info.get(key) != self.info.get(key):
                raise InputError(f"{path} was trained with {key} {info.get(key)!r}, this run has {self.info.get(key)!r}: "
                                 "resume with the settings it was trained with")
        try:
            self.alg.load(saved, None, strict=True)
        except (RuntimeError, KeyError, ValueError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"{path}: its models do not fit this run ({first}): resume with the settings it was trained with") from None
        restore_training_state(self.env, info["resume"])
        for name, model in (("actor", self.alg.actor), ("critic", self.alg.critic)):
            if getattr(model, "is_recurrent", False):
                hidden = info["resume"]["hidden"][name]
                model.reset(None, tuple(hidden) if isinstance(hidden, list) else hidden)
        self.current_learning_iteration = int(saved["iter"]) + 1
        return self.current_learning_iteration


    def init_from(self, path) -> None:
        """Start from the actor, critic and optimiser (its adapted learning rate included) of a
        checkpoint of this script that has the same state terms and actor but any reward,
        horizon, objects or worlds: fine-tuning with another training signal. The env, the
        iteration count and the random state start fresh. InputError when the file is missing,
        unreadable, not a checkpoint of this script, or of other state terms or actor."""
        saved = read_checkpoint(path)
        info = saved["infos"]["warp_touch"]
        if "critic_state_dict" not in saved or "optimizer_state_dict" not in saved:
            raise InputError(f"{path} holds no training state to start from: pass a checkpoint written by train/train_explorer.py")
        for key in ("obs_terms", "actor"):
            if info.get(key) != self.info.get(key):
                raise InputError(f"{path} was trained with {key} {info.get(key)!r}, this run has {self.info.get(key)!r}: "
                                 "start from a checkpoint of the same state and actor")
        try:
            self.alg.load(saved, {"actor": True, "critic": True, "optimizer": True}, strict=True)
        except (RuntimeError, KeyError, ValueError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"{path}: its models do not fit this run ({first})") from None


def _hidden(model):
    """A recurrent model's hidden state (a tensor, or a list of two for an LSTM; None before
    its first step), None for an MLP."""
    if not getattr(model, "is_recurrent", False):
        return None
    hidden = model.get_hidden_state()
    return list(hidden) if isinstance(hidden, tuple) else hidden


def read_checkpoint(path) -> dict:
    """The dict of a checkpoint of ``train/train_explorer.py`` (tensors and plain data only);
    InputError when the file is missing, a folder, unreadable or holds no ``warp_touch`` settings
    and actor."""
    saved = read_torch_file(path, "checkpoint", "pass the explorer.pt of train/train_explorer.py")
    info = saved.get("infos", {}).get("warp_touch") if isinstance(saved, dict) and isinstance(saved.get("infos"), dict) else None
    if not isinstance(info, dict) or "actor_state_dict" not in saved:
        raise InputError(f"{path} is not an explorer checkpoint of train/train_explorer.py (no warp_touch settings or actor)")
    return saved


def collect_demonstrations(vec: ExplorerVecEnv, explorer, steps: int, actor: MLPModel | None = None,
                           seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Drive the VecEnv's worlds for ``steps`` steps, episodes resetting as in training, and
    label every state with a scripted ``explorer``'s action (e.g. ``GridExplorer`` or
    ``warp_touch.teacher.InformationTeacher`` on ``vec.env``). The worlds take the explorer's
    actions, or with ``actor`` the actor's, sampled from its distribution as ``PolicyExplorer``
    does (seeded by ``seed``): DAgger's states, the ones the policy visits, labelled by the
    explorer. Returns the observations (steps * W, D) and the explorer's actions (steps * W,)
    int64 on them."""
    observations, actions = [], []
    generator = torch.Generator(device=vec.device).manual_seed(seed)
    obs = vec.get_observations()[OBS_GROUP]
    for _ in range(steps):
        label = torch.as_tensor(explorer.act(), dtype=torch.int64, device=vec.device)
        observations.append(obs)
        actions.append(label)
        taken = label
        if actor is not None:
            with torch.inference_mode():
                logits = actor_logits(actor, obs)
            taken = sample_actions(logits, generator)
        obs_next, _reward, done, _extras = vec.step(taken)
        explorer.reset(done.bool().cpu().numpy())
        obs = obs_next[OBS_GROUP]
    return torch.cat(observations), torch.cat(actions)


def behaviour_clone(actor: MLPModel, observations: torch.Tensor, actions: torch.Tensor, epochs: int = 30,
                    batch_size: int = 512, learning_rate: float = 1e-3, seed: int = 0) -> float:
    """Fit the actor's logits to demonstrated ``actions`` (N,) on ``observations`` (N, D) by
    cross-entropy with Adam, after updating its observation normaliser with the
    demonstrations. Returns the fraction of demonstrations whose action is the actor's argmax."""
    actor.train()
    if actor.obs_normalization:
        actor.obs_normalizer.update(observations)
    optimizer = torch.optim.Adam(actor.mlp.parameters(), lr=learning_rate)
    generator = torch.Generator(device=observations.device).manual_seed(seed)
    for _ in range(epochs):
        for idx in torch.randperm(len(actions), generator=generator, device=observations.device).split(batch_size):
            logits = actor_logits(actor, observations[idx])
            loss = torch.nn.functional.cross_entropy(logits, actions[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        return float((actor_logits(actor, observations).argmax(dim=1) == actions).float().mean())


def train_config(hidden_dims=(128, 128), num_steps_per_env: int = 32, learning_rate: float = 3e-4,
                 entropy_coef: float = 0.01, save_interval: int = 50, rnn: str | None = None,
                 rnn_hidden_dim: int = 64) -> dict:
    """The ``OnPolicyRunner`` config: an MLP actor with :class:`CategoricalDistribution` and an
    MLP critic on the "policy" observations, PPO with an adaptive learning rate. With ``rnn``
    ("gru" or "lstm") both are rsl-rl ``RNNModel``s: a one-layer recurrent cell of
    ``rnn_hidden_dim`` units before the MLP, trained through PPO's trajectory mini-batches."""
    mlp = {"hidden_dims": list(hidden_dims), "activation": "elu", "obs_normalization": True}
    if rnn is not None:
        if rnn not in ("gru", "lstm"):
            raise InputError(f"--rnn {rnn!r}: use gru or lstm")
        mlp.update(rnn_type=rnn, rnn_hidden_dim=rnn_hidden_dim, rnn_num_layers=1)
    model = "rsl_rl.models.RNNModel" if rnn is not None else "rsl_rl.models.MLPModel"
    return {
        "num_steps_per_env": num_steps_per_env,
        "save_interval": save_interval,
        "obs_groups": {"actor": [OBS_GROUP], "critic": [OBS_GROUP]},
        "actor": {"class_name": model, **mlp,
                  "distribution_cfg": {"class_name": "warp_touch.rl:CategoricalDistribution"}},
        "critic": {"class_name": model, **mlp},
        "algorithm": {"class_name": "rsl_rl.algorithms.PPO", "num_learning_epochs": 4, "num_mini_batches": 4,
                      "clip_param": 0.2, "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0,
                      "entropy_coef": entropy_coef, "learning_rate": learning_rate, "max_grad_norm": 1.0,
                      "schedule": "adaptive", "desired_kl": 0.01},
        "logger": "tensorboard",
        "check_for_nan": True,
    }


def load_policy(path, device=None):
    """(actor MLPModel in eval mode, obs_terms, estimate_every) from a checkpoint of
    ``train/train_explorer.py`` (``estimate_every``: the E term's refresh interval, None without
    E); InputError when the file is missing or not such a checkpoint."""
    saved = read_checkpoint(path)
    info = saved["infos"]["warp_touch"]
    state, obs_terms, actor_cfg = saved["actor_state_dict"], info.get("obs_terms"), info.get("actor")
    if not isinstance(state, dict) or "mlp.0.weight" not in state or not isinstance(actor_cfg, dict):
        raise InputError(f"{path} is not an explorer checkpoint of train/train_explorer.py (its actor has no MLP)")
    recurrent = "rnn.rnn.weight_ih_l0" in state
    try:
        check_terms(obs_terms)
    except InputError as e:
        raise InputError(f"{path}: {e}; pass a checkpoint of train/train_explorer.py") from None
    estimate_every = info.get("estimate_every")
    if "E" in obs_terms and not (isinstance(estimate_every, int) and estimate_every >= 1):
        raise InputError(f"{path}: its state has the E term but no estimate_every setting: pass a checkpoint of "
                         "train/train_explorer.py written by this version")
    actor_cfg = {k: v for k, v in actor_cfg.items() if k != "class_name"}
    # the observation width the actor was trained on
    dim = state["rnn.rnn.weight_ih_l0" if recurrent else "mlp.0.weight"].shape[1]
    obs = TensorDict({OBS_GROUP: torch.zeros(1, dim)}, batch_size=[1])
    try:
        actor = (RNNModel if recurrent else MLPModel)(obs, {"actor": [OBS_GROUP]}, "actor", NUM_ACTIONS, **actor_cfg)
        actor.load_state_dict(state)
    except (RuntimeError, TypeError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: its actor does not match its settings ({first}): pass a checkpoint of "
                         "train/train_explorer.py written by this version") from None
    actor.eval()
    return actor.to(wp.device_to_torch(wp.get_device(device))), obs_terms, estimate_every if "E" in obs_terms else None


class PolicyExplorer:
    """A trained explorer: each world samples its action from the actor's categorical
    distribution on the state terms the policy was trained on (seeded: the same seed, the same
    actions), or with ``greedy`` takes the most likely action (the paper's
    a_t = argmax_a pi(a | s_t)).

    Sampling is the default because a policy without memory, where its most likely move is
    blocked by the object, sees the same state again and the greedy policy repeats the move
    for the rest of the episode (``docs/train.md``). A recurrent policy (``--rnn gru``) carries
    its hidden state across steps, per world, and :meth:`reset` zeroes it for the worlds that
    start anew; so does a policy with the E term for its ``Belief``, refreshed as in training."""

    def __init__(self, env: TouchEnv, checkpoint, seed: int = 0, greedy: bool = False):
        self.env = env
        self.greedy = greedy
        self.actor, self.obs_terms, every = load_policy(checkpoint, env.device)
        self.belief = Belief(env, every, seed) if every is not None else None
        width, trained = observe(env, self.obs_terms, self.belief).shape[1], observation_width(self.actor)
        if width != trained:
            raise InputError(f"{checkpoint}: its actor takes {trained} observations, the env's {self.obs_terms} terms give "
                             f"{width}: use a checkpoint trained with this hand and state terms")
        self.generator = torch.Generator(device=wp.device_to_torch(env.device)).manual_seed(seed)

    def reset(self, mask) -> None:
        if self.belief is not None:
            self.belief.forget(mask)
        if getattr(self.actor, "is_recurrent", False):
            with torch.inference_mode():  # the hidden state was made under inference mode
                self.actor.reset(torch.as_tensor(np.asarray(mask, dtype=bool), device=self.generator.device))

    def logits(self) -> torch.Tensor:
        """(W, 12) action logits of the current observations (a recurrent actor advances its
        hidden state: call once per step)."""
        if self.belief is not None:
            self.belief.update()
        with torch.inference_mode():
            return actor_logits(self.actor, observe(self.env, self.obs_terms, self.belief))

    def act(self) -> torch.Tensor:
        logits = self.logits()
        if self.greedy:
            return logits.argmax(dim=-1).to(torch.int32)
        return sample_actions(logits, self.generator).to(torch.int32)
