"""The Gymnasium wrappers pass gymnasium's env checker and do what they say."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from imitate_data import AbsorbingState, NormalizedScore, StandardizeObservation, add_absorbing_state


def _hopper():
    return gym.make("Hopper-v5")


@pytest.mark.parametrize("wrap", [
    lambda env: NormalizedScore(env, -20.0, 3000.0),
    AbsorbingState,
    lambda env: StandardizeObservation(env, np.ones(11), np.full(11, 2.0)),
])
def test_env_checker_passes(wrap):
    check_env(wrap(_hopper()), skip_render_check=True)


def test_normalized_score_at_episode_end():
    env = NormalizedScore(_hopper(), ref_min_score=0.0, ref_max_score=50.0)
    env.reset(seed=0)
    total, done, info = 0.0, False, {}
    while not done:
        _, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        total += reward
        done = terminated or truncated
        if not done:
            assert "normalized_score" not in info
    assert info["episode_return"] == pytest.approx(total)
    assert info["normalized_score"] == pytest.approx(100 * total / 50.0)
    with pytest.raises(ValueError, match="must exceed"):
        NormalizedScore(_hopper(), 10.0, 10.0)


def test_absorbing_state_env_and_data(small_dataset):
    env = AbsorbingState(_hopper())
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12,) and obs[-1] == 0.0 and env.observation_space.contains(obs)
    off = small_dataset.offline
    aug = add_absorbing_state(off)
    n_term = int(off.terminals.sum())
    assert len(aug) == len(off) + n_term and aug.observations.shape[1] == 12
    absorbing = np.eye(12, dtype=np.float32)[-1]
    terminal = np.flatnonzero(off.terminals)
    np.testing.assert_array_equal(aug.next_observations[terminal], np.broadcast_to(absorbing, (n_term, 12)))
    loops = slice(len(off), None)
    np.testing.assert_array_equal(aug.observations[loops], aug.next_observations[loops])
    assert (aug.rewards[loops] == 0).all() and aug.terminals[loops].all()
    assert (aug.observations[: len(off), -1] == 0).all() and aug.initial_observations.shape[1] == 12


def test_standardize_observation_uses_dataset_statistics(small_dataset):
    mean, std = small_dataset.offline.observation_stats()
    env = StandardizeObservation(_hopper(), mean, std)
    raw_env = _hopper()
    obs, _ = env.reset(seed=3)
    raw, _ = raw_env.reset(seed=3)
    np.testing.assert_allclose(obs, (raw - mean) / std, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="std must be positive"):
        StandardizeObservation(_hopper(), mean, np.zeros(11))
