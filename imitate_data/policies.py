"""Policies that generate data: uniform random actions, the zoo's tanh-Gaussian actors, and the
scripted experts of the goal-conditioned tasks (``experts``).

A policy maps one observation to one action, given a numpy ``Generator`` that supplies all its
randomness, so a seed fixes every action it takes. Zoo actors are stored as float32 state
dicts and loaded with ``torch.load(weights_only=True)``; acting runs in numpy (a 256-256 MLP
on one observation costs a few microseconds there, far below a MuJoCo step).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import nn

from imitate_data import experts, goals
from imitate_data.files import TensorFileError, load_tensors, sha256_file
from imitate_data.nn import LOG_STD_MAX, LOG_STD_MIN, gaussian_log_density, tanh_log_det

SHIPPED_ZOO = Path(__file__).resolve().parent / "zoo"


def zoo_dir() -> Path:
    """The shipped zoo, or ``$IMITATE_DATA_ZOO`` (another zoo: tests, your own policies)."""
    return Path(os.environ.get("IMITATE_DATA_ZOO", SHIPPED_ZOO))


class Policy(Protocol):
    name: str

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return a float32 action for ``observation``, drawing any noise from ``rng``."""


class UniformRandomPolicy:
    """Uniform actions over the action box, as D4RL's random-level generator sampled them."""

    name = "random"

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.low, self.high).astype(np.float32)


class TanhGaussianActor(nn.Module):
    """SAC actor: 2-layer ReLU MLP, Gaussian head squashed by tanh (actions in [-1, 1])."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        return self.mean(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and its log-probability (with the tanh correction)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        pre_tanh = mean + std * torch.randn_like(mean)
        action = torch.tanh(pre_tanh)
        log_prob = (gaussian_log_density((pre_tanh - mean) / std, log_std) - tanh_log_det(pre_tanh)).sum(-1)
        return action, log_prob

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        mean, log_std = self(torch.as_tensor(obs, dtype=torch.float32))
        if deterministic:
            return torch.tanh(mean).numpy()
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean)).numpy()


class ZooPolicy:
    """A zoo actor evaluated in numpy: sampled actions by default, as D4RL recorded them."""

    def __init__(self, state_dict: dict[str, torch.Tensor], name: str, deterministic: bool = False):
        self.name = name
        self.deterministic = deterministic
        p = {k: v.detach().to(torch.float64).numpy() for k, v in state_dict.items()}
        self._w0, self._b0 = p["trunk.0.weight"].T.copy(), p["trunk.0.bias"]
        self._w1, self._b1 = p["trunk.2.weight"].T.copy(), p["trunk.2.bias"]
        self._wm, self._bm = p["mean.weight"].T.copy(), p["mean.bias"]
        self._ws, self._bs = p["log_std.weight"].T.copy(), p["log_std.bias"]
        self.obs_dim, self.act_dim = self._w0.shape[0], self._wm.shape[1]

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h = np.maximum(observation @ self._w0 + self._b0, 0.0)
        h = np.maximum(h @ self._w1 + self._b1, 0.0)
        mean = h @ self._wm + self._bm
        if self.deterministic:
            return np.tanh(mean).astype(np.float32)
        log_std = np.clip(h @ self._ws + self._bs, LOG_STD_MIN, LOG_STD_MAX)
        noise = rng.standard_normal(mean.shape)
        return np.tanh(mean + np.exp(log_std) * noise).astype(np.float32)


def zoo_manifest() -> dict:
    """The shipped ``zoo.json`` (empty if no policy has been shipped yet)."""
    path = zoo_dir() / "zoo.json"
    return json.loads(path.read_text()) if path.exists() else {}


class MissingPolicyError(FileNotFoundError):
    pass


def checkpoint_path(task: str, level: str) -> Path:
    return zoo_dir() / task / f"{level}.pt"


def load_policy(task: str, level: str, env_action_space=None, deterministic: bool = False) -> Policy:
    """The data-generating policy of ``level`` for ``task``.

    ``random`` needs ``env_action_space``; ``medium``/``expert`` load the shipped checkpoint,
    verify its sha256 against ``zoo.json`` and fail with the missing file's name if absent; those
    of a goal-conditioned task are scripted (``experts``), made for the task's environment.
    """
    if level == "random":
        if env_action_space is None:
            raise ValueError("the random policy needs the environment's action space")
        return UniformRandomPolicy(env_action_space.low, env_action_space.high)
    if goals.is_goal_task(task):
        return experts.policy(task, level, goals.make_env(task))
    path = checkpoint_path(task, level)
    entry = zoo_manifest().get(task, {}).get(level)
    if not path.exists() or entry is None:
        raise MissingPolicyError(
            f"The {level} policy for {task} is not in the zoo: {path} "
            f"{'is missing' if not path.exists() else 'has no entry in zoo.json'}. Train it with "
            f"`python -m imitate_data.zoo.train --task {task}` and ship it with "
            f"`python -m imitate_data.zoo.ship --task {task}`."
        )
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        raise ValueError(
            f"{path} does not match zoo.json (sha256 {digest[:12]}... != {entry['sha256'][:12]}...): "
            f"the checkpoint is corrupt or was replaced. {_restore_hint(path)}"
        )
    try:
        state = load_tensors(path)
    except TensorFileError as e:
        raise ValueError(f"{path} is not a zoo policy: {e}. {_restore_hint(path)}") from None
    keys = set(TanhGaussianActor(1, 1).state_dict())
    if not isinstance(state, dict) or set(state) != keys or not all(isinstance(v, torch.Tensor) for v in state.values()):
        found = sorted(map(str, state)) if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{path} is not a zoo policy: it holds {found}, not the tensors of an actor's state dict "
                         f"({', '.join(sorted(keys))}). {_restore_hint(path)}")
    return ZooPolicy(state, name=level, deterministic=deterministic)


def _restore_hint(path: Path) -> str:
    if path.is_relative_to(SHIPPED_ZOO):
        return f"Restore it from git (`git checkout -- {path}`)."
    return (f"Replace it (and its sha256 in zoo.json) with an actor's state dict, or unset IMITATE_DATA_ZOO (now "
            f"{zoo_dir()}) to use the shipped zoo.")


def policy_hash(task: str, level: str) -> str | None:
    """The sha256 recorded for a zoo checkpoint (None for the random policy); for a scripted
    policy, that of its code."""
    if level == "random":
        return None
    if goals.is_goal_task(task):
        return experts.code_sha256()
    return zoo_manifest().get(task, {}).get(level, {}).get("sha256")
