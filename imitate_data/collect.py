"""Roll a policy in an environment into episodes: the builder's hot loop.

Episode ``k`` of a dataset depends only on ``(base_seed, k)``: the environment is reset with
``episode_seed(base_seed, k)`` and the policy draws its noise from a generator seeded with the
same pair. A seed therefore fixes every byte of a dataset, whatever else ran before, and how
many processes recorded it (``WorkerPool``: consecutive episodes are rolled out in chunks by
several processes and merged in order).
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import multiprocessing
import signal
import zlib
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec
import numpy as np
from imitate_data.progress import progress_bar

from imitate_data.envs import make_env, success_flag
from imitate_data.episode import Episode
from imitate_data.files import machine_cores
from imitate_data.registry import MAX_EPISODE_STEPS

if TYPE_CHECKING:
    from imitate_data.policies import Policy


def base_seed(*parts: object) -> int:
    """A stable 31-bit seed for a named stream (e.g. task, level, user seed)."""
    return zlib.crc32("/".join(map(str, parts)).encode()) & 0x7FFFFFFF


def episode_seed(base: int, k: int) -> int:
    return int(np.random.SeedSequence([base, k]).generate_state(1)[0] & 0x7FFFFFFF)


class _Scratch:
    """One episode's worth of buffers, reused across episodes (finished ones are copied out)."""

    def __init__(self, env: gym.Env):
        self.limit = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else MAX_EPISODE_STEPS
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        self.observations = np.empty((self.limit + 1, obs_dim), np.float32)
        self.actions = np.empty((self.limit, act_dim), np.float32)
        self.rewards = np.empty(self.limit, np.float32)


def rollout(env: gym.Env, policy: Policy, seed: int, rng: np.random.Generator,
            max_steps: int | None = None, scratch: _Scratch | None = None) -> Episode:
    """One episode from ``env.reset(seed=seed)``; cut after ``max_steps`` (marked truncated)."""
    scratch = scratch or _Scratch(env)
    steps = scratch.limit if max_steps is None else min(scratch.limit, max_steps)
    observations, actions, rewards = scratch.observations, scratch.actions, scratch.rewards
    obs, _ = env.reset(seed=seed)
    observations[0] = obs
    terminated = truncated = False
    t = 0
    while t < steps:
        action = policy(obs, rng)
        obs, reward, terminated, truncated, info = env.step(action)
        actions[t], rewards[t], observations[t + 1] = action, reward, obs
        t += 1
        if terminated or truncated:
            break
    terminations = np.zeros(t, bool)
    truncations = np.zeros(t, bool)
    terminations[-1] = terminated
    # Not ended by the environment: cut by the step budget, which is a truncation too.
    truncations[-1] = truncated or not terminated
    # A cut episode has no outcome (nor has it in a pool, which cuts a whole episode afterwards: _cut).
    success = success_flag(info) if terminated or truncated else None
    return Episode(observations[: t + 1].copy(), actions[:t].copy(), rewards[:t].copy(),
                   terminations, truncations, seed, success)


def collect(env: gym.Env, policy: Policy, base: int, *, steps: int | None = None,
            episodes: int | None = None, min_steps: int = 0, progress: bool = True,
            desc: str = "collect", pool: WorkerPool | None = None) -> list[Episode]:
    """Roll out until ``steps`` transitions (the last episode cut to fit), or until
    ``episodes`` whole episodes holding at least ``min_steps`` transitions.

    ``pool`` (a ``WorkerPool``): roll the episodes out in its processes, in chunks of
    consecutive episode indices merged in order; the result is the same, byte for byte (episode
    ``k`` depends only on ``(base, k)``; the cut last episode is the prefix a cut rollout
    gives, see ``_cut``)."""
    if (steps is None) == (episodes is None):
        raise ValueError("collect() takes exactly one of steps= or episodes=")
    out: list[Episode] = []
    total = 0
    bar = progress_bar(total=steps if steps is not None else episodes, desc=desc, disable=not progress,
               unit="step" if steps is not None else "episode", dynamic_ncols=True, leave=False)

    def more() -> bool:
        return (total < steps) if steps is not None else (len(out) < episodes or total < min_steps)

    chunks = None if pool is None else _rollouts(
        env, policy, base, pool, lambda: _episodes_needed(steps, episodes, min_steps, out, total))
    scratch = _Scratch(env)
    k = 0
    while more():
        if chunks is None:
            rng = np.random.default_rng([base, k])
            episode = rollout(env, policy, episode_seed(base, k), rng, None if steps is None else steps - total, scratch)
        else:
            episode = next(chunks)
            if steps is not None and len(episode) > steps - total:
                episode = _cut(episode, steps - total)
        out.append(episode)
        total += len(episode)
        bar.update(len(episode) if steps is not None else 1)
        k += 1
    if chunks is not None:
        chunks.close()
    bar.close()
    return out


def _episodes_needed(steps: int | None, episodes: int | None, min_steps: int, out: list[Episode],
                     total: int) -> int:
    """How many more episodes ``collect`` is expected to need (at least 1), by the mean length so far."""
    mean = total / len(out) if out else MEAN_EPISODE_STEPS_GUESS
    if steps is not None:
        return max(1, math.ceil((steps - total) / mean))
    return max(1, episodes - len(out), math.ceil((min_steps - total) / mean))


MEAN_EPISODE_STEPS_GUESS = 100  # mean episode length assumed before the first chunk comes back
CHUNK_STEPS = 5000  # about this many steps per chunk sent to a worker
_WORKER_ENVS: list[tuple[EnvSpec, gym.Env]] = []  # a worker's environments, made once per spec


def _cut(episode: Episode, steps: int) -> Episode:
    """The first ``steps`` transitions of ``episode``, as ``rollout(max_steps=steps)`` returns them:
    the episode did not end there, so no termination, and a truncation at the cut."""
    truncations = np.zeros(steps, bool)
    truncations[-1] = True
    return Episode(episode.observations[: steps + 1].copy(), episode.actions[:steps].copy(),
                   episode.rewards[:steps].copy(), np.zeros(steps, bool), truncations, episode.seed)


def _rollout_chunk(spec: EnvSpec, policy: Policy, base: int, first: int, count: int) -> list[Episode]:
    """Episodes ``first .. first + count - 1`` of the stream ``base``, whole (run in a worker)."""
    env = next((made for known, made in _WORKER_ENVS if known == spec), None)
    if env is None:
        env = make_env(spec)  # a fresh interpreter: through envs, which mends what it knows of the robotics envs
        _WORKER_ENVS.append((spec, env))
    scratch = _Scratch(env)
    return [rollout(env, policy, episode_seed(base, k), np.random.default_rng([base, k]), None, scratch)
            for k in range(first, first + count)]


def _rollouts(env: gym.Env, policy: Policy, base: int, pool: WorkerPool,
              needed: Callable[[], int]) -> Iterator[Episode]:
    """Episodes 0, 1, 2, ... of the stream ``base`` from ``pool``'s workers, in order. Chunks are
    sized so that the work in flight covers what ``needed()`` (episodes) says is still missing,
    and at most two per worker are in flight; those left when the caller stops are cancelled."""
    jobs = pool.jobs
    pending: deque[tuple[Future, int]] = deque()
    first = 0
    mean = MEAN_EPISODE_STEPS_GUESS
    try:
        while True:
            in_flight = sum(count for _, count in pending)
            while len(pending) < 2 * jobs and (not pending or in_flight < needed()):
                count = max(1, min(math.ceil((needed() - in_flight) / jobs), CHUNK_STEPS // max(1, int(mean))))
                pending.append((pool.submit(_rollout_chunk, env.spec, policy, base, first, count), count))
                first += count
                in_flight += count
            future, _ = pending.popleft()
            chunk = future.result()
            mean = sum(map(len, chunk)) / len(chunk)
            yield from chunk
    finally:
        for future, _ in pending:
            future.cancel()


def _die_with_parent() -> None:
    """Worker initializer: on Linux, end the worker when the process that made the pool dies
    (a killed build would otherwise leave its workers waiting for work forever)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class WorkerPool(ProcessPoolExecutor):
    """``jobs`` processes for ``collect(pool=...)``: fresh interpreters (``spawn``), which inherit
    nothing but the arguments of each chunk. Use it as a context manager, across collections."""

    def __init__(self, jobs: int):
        self.check_jobs(jobs)
        super().__init__(jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_die_with_parent)
        self.jobs = jobs

    @staticmethod
    def check_jobs(jobs: object) -> None:
        """At least one process, and no more than the cores this process may use: more only
        share them (the bytes are the same) and each holds an interpreter in memory."""
        cores = machine_cores()
        if not isinstance(jobs, int) or isinstance(jobs, bool) or not 1 <= jobs <= cores:
            raise ValueError(f"jobs must be a whole number of processes from 1 to {cores} (--jobs; {cores}: the cores "
                             f"this process may use), not {jobs!r}.")


@dataclass(frozen=True)
class Outcome:
    """What a policy achieves over some episodes: their mean undiscounted return and the fraction
    that ended at the goal (None where the environment reports no success)."""

    mean_return: float
    success_rate: float | None

    @classmethod
    def of(cls, episodes: list[Episode]) -> Outcome:
        """Of ``episodes``; the success rate counts those that have an outcome (not cut short)."""
        flags = [e.success for e in episodes if e.success is not None]
        return cls(float(np.mean([e.episode_return for e in episodes])), float(np.mean(flags)) if flags else None)


def evaluate(env: gym.Env, policy: Policy, base: int, episodes: int, progress: bool = True,
             desc: str = "evaluate", pool: WorkerPool | None = None) -> Outcome:
    """The ``Outcome`` of ``episodes`` seeded episodes (for the reference scores)."""
    return Outcome.of(collect(env, policy, base, episodes=episodes, progress=progress, desc=desc, pool=pool))


def mean_return(env: gym.Env, policy: Policy, base: int, episodes: int, progress: bool = True,
                desc: str = "evaluate", pool: WorkerPool | None = None) -> float:
    """Mean undiscounted return over ``episodes`` seeded episodes (for the reference scores)."""
    return evaluate(env, policy, base, episodes, progress, desc, pool).mean_return


@dataclass(frozen=True)
class Rollouts:
    """Seeded episodes of a policy: their undiscounted returns and, where the environment reports
    it (the goal-conditioned tasks), whether each ended at its goal (its last step's flag, as
    ``collect`` records ``Episode.success``)."""

    returns: np.ndarray
    successes: np.ndarray | None

    @property
    def success_rate(self) -> float | None:
        return None if self.successes is None else float(self.successes.mean())


def roll_out(env: gym.Env, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed_base: int) -> Rollouts:
    """``act`` (observation -> action) over ``episodes`` episodes reset with seeds ``seed_base + k``:
    the evaluation of the zoo's SAC trainer and of every agent. Unlike ``collect`` nothing is
    recorded, and any noise is the caller's (``act`` draws it)."""
    returns, successes = np.zeros(episodes), []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed_base + k)
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            returns[k] += reward
            done = terminated or truncated
        successes.append(success_flag(info))
    reported = episodes > 0 and all(flag is not None for flag in successes)
    return Rollouts(returns, np.array(successes, dtype=bool) if reported else None)


def episode_returns(env: gym.Env, act: Callable[[np.ndarray], np.ndarray], episodes: int,
                    seed_base: int) -> np.ndarray:
    """The returns of ``roll_out``."""
    return roll_out(env, act, episodes, seed_base).returns
