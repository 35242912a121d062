"""Builders shared by the tests (conftest.py holds the fixtures, built from these).

The test zoo and the small sizes live in the package (``imitate_data.testing``), so that the
benchmarks use them too; they are re-exported here. The D4RL and Minari builders write small
files in those libraries' exact layouts."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

import gymnasium as gym
import h5py
import minari
import numpy as np
import torch
from gymnasium.envs.registration import EnvSpec
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage

from imitate_data import storage
from imitate_data.testing import OBS_ACT, SMALL, constant_actor, make_zoo

__all__ = ["OBS_ACT", "SMALL", "box", "constant_actor", "episodes", "killed_at_update", "make_d4rl", "make_zoo",
           "state_keys", "synthetic_batch", "write_minari"]


# --- files in D4RL's layout --------------------------------------------------------------------

def make_d4rl(path: Path, obs_dim: int, act_dim: int, lengths: list[int], ends: list[str], tail: int = 0,
              next_observations: bool = True, seed: int = 0) -> list[tuple[int, int, str | None]]:
    """A D4RL -v2 file (observations, actions, rewards, terminals, timeouts, next_observations,
    infos/..., metadata/...): trajectories of ``lengths`` ending as ``ends`` says, then ``tail``
    rows cut by the end of the file, as D4RL's generator left its last trajectory. Returns
    (first row, length, end) per trajectory."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts")}
    layout, row = [], 0
    for length, end in list(zip(lengths, ends)) + ([(tail, None)] if tail else []):
        obs = rng.normal(size=(length + 1, obs_dim)).astype(np.float32).cumsum(0)
        cols["observations"].append(obs[:-1])
        cols["next_observations"].append(obs[1:])
        cols["actions"].append(rng.uniform(-1, 1, (length, act_dim)).astype(np.float32))
        cols["rewards"].append(rng.normal(size=length).astype(np.float32))
        cols["terminals"].append(np.arange(length) == length - 1 if end == "terminal" else np.zeros(length, bool))
        cols["timeouts"].append(np.arange(length) == length - 1 if end == "timeout" else np.zeros(length, bool))
        layout.append((row, length, end))
        row += length
    with h5py.File(path, "w") as f:
        for key, parts in cols.items():
            if key != "next_observations" or next_observations:
                f.create_dataset(key, data=np.concatenate(parts))
        f["infos/qpos"] = np.zeros((row, 6), np.float32)
        f["infos/qvel"] = np.zeros((row, 6), np.float32)
        f["infos/action_log_probs"] = np.zeros(row, np.float32)
        f["metadata/algorithm"] = np.bytes_("SAC")
    return layout


# --- datasets in Minari's layout -------------------------------------------------------------

def box(dim: int, bound: float = np.inf) -> gym.spaces.Box:
    return gym.spaces.Box(-bound, bound, (dim,), np.float64)


def write_minari(dataset_id: str, episodes: list[dict], obs_space, act_space, spec: EnvSpec | None, **metadata) -> None:
    """A dataset in Minari's own layout, written by Minari's storage (as its ports were)."""
    data = storage.dataset_path(dataset_id) / "data"
    data.parent.mkdir(parents=True)
    store = MinariStorage.new(data, observation_space=obs_space, action_space=act_space, env_spec=spec)
    store.update_episodes([EpisodeBuffer(id=i, seed=100 + i, **e) for i, e in enumerate(episodes)])
    store.update_metadata({"dataset_id": dataset_id, "minari_version": minari.__version__, **metadata})


def episodes(rng, n: int, steps: int, obs_dim: int, act_dim: int, end: str = "truncations",
             state_key: str | None = None) -> list[dict]:
    out = []
    for _ in range(n):
        obs = rng.normal(size=(steps + 1, obs_dim))
        if state_key is not None:  # a Dict observation, as FrankaKitchen-v1's
            obs = {state_key: obs, "achieved_goal": {"kettle": rng.normal(size=(steps + 1, 7))}}
        episode = {"observations": obs, "actions": rng.uniform(-1, 1, (steps, act_dim)), "rewards": rng.normal(size=steps),
                   "terminations": np.zeros(steps, bool), "truncations": np.zeros(steps, bool), "infos": {}}
        episode[end][-1] = True
        out.append(episode)
    return out


# --- batches for agents without a dataset ---------------------------------------------------------

def synthetic_batch(sizes: dict[str, int], keys: tuple[str, ...], generator: torch.Generator,
                    obs_dim: int = 11, act_dim: int = 3) -> dict:
    """A batch of the shape ``TrainingData.sample`` gives (random numbers, actions inside (-1, 1))."""
    out: dict = {}
    for source, n in sizes.items():
        if source in ("initial", "expert_initial"):
            out[source] = torch.randn(n, obs_dim, generator=generator)
            continue
        full = {"observations": torch.randn(n, obs_dim, generator=generator),
                "actions": torch.rand(n, act_dim, generator=generator) * 1.8 - 0.9,
                "next_observations": torch.randn(n, obs_dim, generator=generator),
                "rewards": torch.randn(n, generator=generator),
                "terminals": torch.rand(n, generator=generator) < 0.1, "timeouts": torch.zeros(n, dtype=torch.bool)}
        out[source] = {key: full[key] for key in keys}
    return out


def state_keys(state: dict, prefix: str = "") -> list[str]:
    """Every key of a nested state dict as a path, in order."""
    rows = []
    for key, value in state.items():
        rows.append(f"{prefix}{key}")
        if isinstance(value, dict):
            rows += state_keys(value, f"{prefix}{key}/")
    return rows


@contextlib.contextmanager
def environment(variables: dict[str, str]) -> Iterator[None]:
    """``variables`` set in ``os.environ`` inside the block, the old values back after it (a
    session-scoped fixture cannot use monkeypatch)."""
    old = {k: os.environ.get(k) for k in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def killed_at_update(monkeypatch, algorithm_cls: type, at: int) -> Iterator[None]:
    """Inside the ``with`` block, the ``at``-th update of ``algorithm_cls`` raises KeyboardInterrupt,
    as a kill in the middle of a run stops it; afterwards updates run as before."""
    original = algorithm_cls.update
    calls = {"n": 0}

    def interrupted(self, batch):
        calls["n"] += 1
        if calls["n"] == at:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(algorithm_cls, "update", interrupted)
    try:
        yield
    finally:
        monkeypatch.setattr(algorithm_cls, "update", original)
