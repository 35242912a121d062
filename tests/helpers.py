"""Builders shared by the tests and benchmarks (conftest.py holds the fixtures, built from these).

The test zoo's actors hold one constant action with a little noise. On Hopper the "expert"
(0, 0, 0.6) survives about 120 steps for a return near 226; uniform random actions score about
15, the zero action 130 and a quarter of the expert's action 75, so a learner that averages
expert and random actions (bc-all on a mostly random mixture) scores well below one that
imitates the expert. The D4RL and Minari builders write small files in those libraries' exact
layouts."""
from __future__ import annotations

import contextlib
import json
import math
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

from imitate_data import DatasetSizes, storage
from imitate_data.files import sha256_file
from imitate_data.policies import TanhGaussianActor

SMALL = DatasetSizes(offline_steps=3000, expert_trajectories=4, few_expert_trajectories=2,
                     expert_split_steps=100, reference_episodes=5)
OBS_ACT = {"hopper": (11, 3), "walker2d": (17, 6)}


def constant_actor(task: str, action_last: float, log_std: float, seed: int) -> dict:
    torch.manual_seed(seed)
    actor = TanhGaussianActor(*OBS_ACT[task])
    with torch.no_grad():
        actor.mean.weight.zero_()
        actor.mean.bias.zero_()
        actor.mean.bias[-1] = math.atanh(action_last)
        actor.log_std.weight.zero_()
        actor.log_std.bias.fill_(log_std)
    return actor.state_dict()


def make_zoo(folder, tasks=("hopper",), seed: int = 0) -> None:
    manifest = {}
    for task in tasks:
        (folder / task).mkdir(parents=True, exist_ok=True)
        manifest[task] = {}
        for level, action_last in (("expert", 0.6), ("medium", 0.3)):
            path = folder / task / f"{level}.pt"
            torch.save(constant_actor(task, action_last, -3.0, seed), path)
            manifest[task][level] = {"sha256": sha256_file(path)}
    (folder / "zoo.json").write_text(json.dumps(manifest))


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
