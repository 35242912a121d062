"""Goal-conditioned tasks (PointMaze, Fetch): Dict observations in the data, a flat state for learners.

gymnasium-robotics observes a Dict (``observation``, ``achieved_goal``, ``desired_goal``). The
Minari data keep it as the environment gives it (``data_spaces``: the Dict space and the
environment's own spec, so that Minari's ``recover_environment()`` observes what the data hold).
Learners see its flat state: the entries side by side in the Dict's key order (achieved_goal,
desired_goal, observation; ``layout``, recorded in every dataset's metadata), which is what
``Transitions`` hold. ``make_env`` gives that flat state, with Gymnasium's own
``FlattenObservation``: it records the data and evaluates the agents, so both see the same vectors.
"""
from __future__ import annotations

import gymnasium as gym

from imitate_data import minari_writer
from imitate_data.envs import make_env as make_registered
from imitate_data.registry import GOAL_TASKS, env_id
from imitate_data.minari_writer import EnvSpaces


def is_goal_task(task: str) -> bool:
    return task in GOAL_TASKS


def make_env(task: str, **kwargs) -> gym.Env:
    """``task``'s environment with flat observations (``kwargs`` go to ``gym.make``)."""
    return gym.wrappers.FlattenObservation(make_registered(env_id(task), **kwargs))


def data_spaces(env: gym.Env) -> EnvSpaces:
    """What the Minari data recorded in ``env`` (from ``make_env``) declare: the Dict observations
    and the spec of the environment inside the flattening wrapper."""
    return EnvSpaces(env.env.observation_space, env.action_space, env.env.spec)


def layout(env: gym.Env) -> dict[str, list[int]]:
    """``{entry: [start, stop]}`` of the flat state of ``env`` (from ``make_env``)."""
    return minari_writer.observation_layout(env.env.observation_space)
