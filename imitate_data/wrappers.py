"""Gymnasium wrappers for evaluating agents trained on these datasets."""
from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np

from imitate_data.envs import success_flag
from imitate_data.transitions import Transitions


class NormalizedScore(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds ``episode_return`` and ``normalized_score`` (0 = random, 100 = expert) to ``info``
    on the step that ends an episode, and ``episode_success`` where the environment reports
    whether it reached its goal (the goal-conditioned tasks)."""

    def __init__(self, env: gym.Env, ref_min_score: float, ref_max_score: float):
        gym.utils.RecordConstructorArgs.__init__(self, ref_min_score=ref_min_score, ref_max_score=ref_max_score)
        gym.Wrapper.__init__(self, env)
        if not ref_max_score > ref_min_score:
            raise ValueError(f"ref_max_score ({ref_max_score}) must exceed ref_min_score ({ref_min_score})")
        self.ref_min_score, self.ref_max_score = float(ref_min_score), float(ref_max_score)
        self._return = 0.0

    def reset(self, **kwargs):
        self._return = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._return += float(reward)
        if terminated or truncated:
            info = {**info, "episode_return": self._return,
                    "normalized_score": 100.0 * (self._return - self.ref_min_score)
                    / (self.ref_max_score - self.ref_min_score)}
            if (success := success_flag(info)) is not None:
                info["episode_success"] = success
        return obs, reward, terminated, truncated, info


def _append_indicator(space: gym.spaces.Box) -> gym.spaces.Box:
    low = np.append(space.low, 0.0).astype(space.dtype)
    high = np.append(space.high, 1.0).astype(space.dtype)
    return gym.spaces.Box(low, high, dtype=space.dtype)


class AbsorbingState(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """SMODICE's absorbing-state augmentation on the environment side: one extra observation
    dimension, 0 in every real state (the absorbing state, indicator 1, exists only in the
    data, see ``add_absorbing_state``; an episode ends before the agent could reach it)."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.observation_space = _append_indicator(env.observation_space)

    def observation(self, observation):
        return np.append(observation, 0.0).astype(self.observation_space.dtype)


def add_absorbing_state(transitions: Transitions) -> Transitions:
    """SMODICE's dataset augmentation: append a 0 indicator to every observation, send each
    terminal transition to the absorbing state e_{d+1}, and add one absorbing -> absorbing
    transition per terminal (same action, reward 0, terminal), as its released code does."""
    obs = np.asarray(transitions.observations)
    pad = np.zeros((len(obs), 1), np.float32)
    observations = np.concatenate([obs, pad], 1)
    next_observations = np.concatenate([np.asarray(transitions.next_observations), pad], 1)
    terminal = np.flatnonzero(transitions.terminals)
    absorbing = np.zeros(obs.shape[1] + 1, np.float32)
    absorbing[-1] = 1.0
    next_observations[terminal] = absorbing
    n_new = len(terminal)
    loops = np.broadcast_to(absorbing, (n_new, absorbing.size))
    d0 = np.asarray(transitions.initial_observations)
    return replace(
        transitions,
        observations=np.concatenate([observations, loops]),
        next_observations=np.concatenate([next_observations, loops]),
        actions=np.concatenate([np.asarray(transitions.actions), np.asarray(transitions.actions)[terminal]]),
        rewards=np.concatenate([np.asarray(transitions.rewards), np.zeros(n_new, np.float32)]),
        terminals=np.concatenate([np.asarray(transitions.terminals), np.ones(n_new, bool)]),
        timeouts=np.concatenate([np.asarray(transitions.timeouts), np.zeros(n_new, bool)]),
        is_expert=np.concatenate([np.asarray(transitions.is_expert), np.asarray(transitions.is_expert)[terminal]]),
        initial_observations=np.concatenate([d0, np.zeros((len(d0), 1), np.float32)], 1),
    )


class StandardizeObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """``(obs - mean) / std`` with statistics of the training data (e.g.
    ``Transitions.observation_stats()``), for agents trained on standardised observations."""

    def __init__(self, env: gym.Env, mean: np.ndarray, std: np.ndarray):
        gym.utils.RecordConstructorArgs.__init__(self, mean=np.asarray(mean).tolist(), std=np.asarray(std).tolist())
        gym.ObservationWrapper.__init__(self, env)
        shape = env.observation_space.shape
        self.mean = np.asarray(mean, np.float64).reshape(shape)
        self.std = np.asarray(std, np.float64).reshape(shape)
        if np.any(self.std <= 0):
            raise ValueError("StandardizeObservation: std must be positive everywhere")
        space = env.observation_space
        # Box bounds transform affinely; infinite bounds stay infinite.
        self.observation_space = gym.spaces.Box(
            ((space.low - self.mean) / self.std).astype(space.dtype),
            ((space.high - self.mean) / self.std).astype(space.dtype), dtype=space.dtype)

    def observation(self, observation):
        return ((observation - self.mean) / self.std).astype(self.observation_space.dtype)
