"""Datasets -> tensors for training: the expert split, the offline mixture and d0, with the
optional observation standardisation and absorbing state, and the matching eval wrappers.

``agents`` reads data only through ``imitate_data``'s public API."""
from __future__ import annotations

from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np
import torch

from imitate_data import (BATCH_KEYS, AbsorbingState, ImitationDataset, StandardizeObservation, TorchTransitions,
                          Transitions, add_absorbing_state)


@dataclass
class TrainingData:
    expert: TorchTransitions
    offline: TorchTransitions
    obs_mean: np.ndarray | None  # standardisation statistics (of the offline mixture), or None
    obs_std: np.ndarray | None
    absorbing: bool

    @property
    def obs_dim(self) -> int:
        return self.offline.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.offline.actions.shape[1]

    def wrap_env(self, env: gym.Env) -> gym.Env:
        """The evaluation environment seen through the same transforms as the data."""
        if self.obs_mean is not None:
            env = StandardizeObservation(env, self.obs_mean, self.obs_std)
        if self.absorbing:
            env = AbsorbingState(env)
        return env

    def sample(self, sizes: dict[str, int], generator: torch.Generator, keys: tuple[str, ...] = BATCH_KEYS) -> dict:
        batch = {}
        if sizes.get("expert"):
            batch["expert"] = self.expert.sample(sizes["expert"], generator, keys)
        if sizes.get("offline"):
            batch["offline"] = self.offline.sample(sizes["offline"], generator, keys)
        if sizes.get("initial"):  # d0 of the mixture: starts of expert and offline trajectories
            batch["initial"] = self.offline.sample_initial_observations(sizes["initial"], generator)
        if sizes.get("expert_initial"):
            batch["expert_initial"] = self.expert.sample_initial_observations(sizes["expert_initial"], generator)
        return batch


def _standardize(t: Transitions, mean: np.ndarray, std: np.ndarray) -> Transitions:
    scale = lambda x: ((np.asarray(x) - mean) / std).astype(np.float32)
    return replace(t, observations=scale(t.observations), next_observations=scale(t.next_observations),
                   initial_observations=scale(t.initial_observations))


def transform(dataset: ImitationDataset, standardize: bool = False, absorbing: bool = False
              ) -> tuple[Transitions, Transitions, np.ndarray | None, np.ndarray | None]:
    """The expert and offline splits as the algorithm sees them (numpy), and the statistics."""
    if dataset.expert is None or len(dataset.expert) == 0:
        raise ValueError(f"{dataset.name} has no expert split: imitation needs expert transitions.")
    expert, offline = dataset.expert, dataset.offline
    mean = std = None
    if standardize:
        mean, std = offline.observation_stats()
        expert, offline = _standardize(expert, mean, std), _standardize(offline, mean, std)
    if absorbing:
        expert, offline = add_absorbing_state(expert), add_absorbing_state(offline)
    return expert, offline, mean, std


def prepare(dataset: ImitationDataset, standardize: bool = False, absorbing: bool = False,
            device: str = "cpu") -> TrainingData:
    expert, offline, mean, std = transform(dataset, standardize, absorbing)
    return TrainingData(expert.to_torch(device), offline.to_torch(device), mean, std, absorbing)
