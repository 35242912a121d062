"""Transitions: a split flattened into arrays, the form every learner consumes."""
from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from functools import cached_property
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
import torch

from imitate_data.packed import FLOAT_KEYS, split_rows

if TYPE_CHECKING:  # optional extras: imported only by the methods that need them
    from d3rlpy.dataset import MDPDataset
    from torchrl.data import TensorDictReplayBuffer

BATCH_KEYS = ("observations", "actions", "next_observations", "rewards", "terminals", "timeouts")


def _optional(module: str, extra: str, what: str) -> ModuleType:
    """``import module``, or one line naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{what}() needs {extra}, which is not installed ({e}): pip install "
                          f"'imitate-data[{extra}]'.") from None


@dataclass(frozen=True)
class Transitions:
    """Flat transitions of one split (arrays may be memory-mapped from the cache, read-only).

    ``terminals`` are environment terminations; ``timeouts`` are truncations (time limit, or
    the step budget that cut the last episode of a source). Every transition has its true
    ``next_observations``, timeouts included. ``is_expert`` says which transitions came from
    the expert policy (provenance, for analysis only: no method may train on it).
    """

    observations: np.ndarray  # float32 [N, obs_dim]
    actions: np.ndarray  # float32 [N, act_dim]
    next_observations: np.ndarray  # float32 [N, obs_dim]
    rewards: np.ndarray  # float32 [N]
    terminals: np.ndarray  # bool [N]
    timeouts: np.ndarray  # bool [N]
    is_expert: np.ndarray  # bool [N]
    episode_starts: np.ndarray  # int64 [episodes]: index of each episode's first transition
    initial_observations: np.ndarray  # float32 [episodes, obs_dim]: d0, first observation of each

    def __len__(self) -> int:
        return len(self.rewards)

    def __repr__(self) -> str:
        return (f"Transitions({len(self)} transitions, {self.num_episodes} episodes, "
                f"obs_dim={self.observations.shape[1]}, act_dim={self.actions.shape[1]}, "
                f"expert={int(np.count_nonzero(self.is_expert))})")

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts)

    @cached_property
    def _float_block(self) -> np.ndarray | None:
        """The cache's row-major block [observations | actions | next_observations | rewards]
        when the four fields are its columns (as loaded); None for any other arrays."""
        obs, act, nxt, rew = self.observations, self.actions, self.next_observations, self.rewards
        d, a = obs.shape[1], act.shape[1]
        width = 2 * d + a + 1
        row, item = width * 4, 4
        laid_out = (
            all(x.dtype == np.float32 for x in (obs, act, nxt, rew))
            and obs.strides == act.strides == nxt.strides == (row, item) and rew.strides == (row,)
            and act.ctypes.data == obs.ctypes.data + d * item
            and nxt.ctypes.data == act.ctypes.data + a * item
            and rew.ctypes.data == nxt.ctypes.data + d * item
        )
        if not laid_out:
            return None
        return np.lib.stride_tricks.as_strided(obs, shape=(len(rew), width), strides=(row, item), writeable=False)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch_size`` transitions drawn uniformly with replacement."""
        idx = rng.integers(0, len(self), batch_size)
        block = self._float_block
        if block is None:
            return {key: getattr(self, key)[idx] for key in BATCH_KEYS}
        return {**split_rows(block[idx], self.observations.shape[1], self.actions.shape[1]),
                "terminals": self.terminals[idx], "timeouts": self.timeouts[idx]}

    def sample_initial_observations(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        return self.initial_observations[rng.integers(0, self.num_episodes, batch_size)]

    def to_memory(self) -> Transitions:
        """A copy held in RAM (the cache is memory-mapped otherwise), packed like the cache."""
        block = self._float_block
        packed = () if block is None else FLOAT_KEYS
        copies = {f.name: np.array(getattr(self, f.name)) for f in fields(self) if f.name not in packed}
        if block is not None:
            copies.update(split_rows(np.array(block), self.observations.shape[1], self.actions.shape[1]))
        return Transitions(**copies)

    def to_torch(self, device: str | torch.device = "cpu") -> TorchTransitions:
        tensors = {f.name: torch.as_tensor(np.array(getattr(self, f.name)), device=device) for f in fields(self)
                   if f.name not in FLOAT_KEYS}
        rows = torch.as_tensor(np.concatenate([np.asarray(self.observations), np.asarray(self.actions),
                                               np.asarray(self.next_observations),
                                               np.asarray(self.rewards)[:, None]], axis=1), device=device)
        return TorchTransitions(**split_rows(rows, self.observations.shape[1], self.actions.shape[1]), rows=rows,
                                **tensors)

    def d4rl_timeouts(self) -> np.ndarray:
        """``timeouts`` as D4RL's files have them: never true where ``terminals`` is (terminal
        wins). Gymnasium allows both on one step (an episode that terminates on its last
        allowed step); the Minari data and ``self.timeouts`` keep that as recorded."""
        return np.asarray(self.timeouts) & ~np.asarray(self.terminals)

    def as_d4rl(self, drop_timeouts: bool = False) -> dict[str, np.ndarray]:
        """The dict of ``d4rl.qlearning_dataset``, with D4RL's flags (``d4rl_timeouts``: a step
        both terminal and truncated is terminal only, which d3rlpy's ``MDPDataset`` requires).
        D4RL dropped timeout transitions because its flat files had no next observation for
        them; ours do, so they are kept unless asked (a terminal step is never dropped)."""
        timeouts = self.d4rl_timeouts()
        keep = ~timeouts if drop_timeouts else slice(None)
        out = {key: np.asarray(getattr(self, key))[keep] for key in BATCH_KEYS if key != "timeouts"}
        if not drop_timeouts:
            out["timeouts"] = timeouts
        return out

    def to_d3rlpy(self, **kwargs) -> MDPDataset:
        """A ``d3rlpy.dataset.MDPDataset`` of these transitions (extra ``d3rlpy``), with D4RL's
        flags (``d4rl_timeouts``: d3rlpy refuses a step that is both). Episodes are this split's;
        d3rlpy takes each next observation from the following row, which within an episode is
        ours, and has none for the last step of a truncated episode, which it does not sample
        (92 of hopper-random+expert's 1.16M transitions). ``kwargs`` go to ``MDPDataset``."""
        dataset_module = _optional("d3rlpy.dataset", "d3rlpy", "to_d3rlpy")
        return dataset_module.MDPDataset(
            observations=np.asarray(self.observations), actions=np.asarray(self.actions),
            rewards=np.asarray(self.rewards)[:, None], terminals=np.asarray(self.terminals),
            timeouts=self.d4rl_timeouts(), **kwargs)

    def to_torchrl(self, batch_size: int = 256, **kwargs) -> TensorDictReplayBuffer:
        """A torchrl ``TensorDictReplayBuffer`` sampling ``batch_size`` transitions uniformly
        with replacement (extra ``torchrl``), in TorchRL's keys: ``observation``, ``action``,
        ``is_expert`` and ``next`` with ``observation``, ``reward``, ``terminated``,
        ``truncated``, ``done`` (Gymnasium's flags, as recorded). The tensors are views of the
        arrays (of the memory-mapped cache, as loaded): only ``done`` is computed, one byte per
        transition; a batch's float fields are gathered from the cache's packed rows at once
        (``torchrl_buffer.PackedStorage``). The buffer is for sampling: its writer refuses
        ``extend`` (torchrl's ``ImmutableDatasetWriter``, as its own offline datasets), which
        would write into the read-only cache. ``kwargs`` go to the buffer."""
        _optional("tensordict", "torchrl", "to_torchrl")
        _optional("torchrl", "torchrl", "to_torchrl")
        from imitate_data.torchrl_buffer import replay_buffer

        return replay_buffer({f.name: getattr(self, f.name) for f in fields(self)}, self._float_block, batch_size,
                             **kwargs)

    def observation_stats(self, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the observations (std floored at ``eps``), for standardisation."""
        obs = np.asarray(self.observations, dtype=np.float64)
        return obs.mean(0).astype(np.float32), np.maximum(obs.std(0), eps).astype(np.float32)


@dataclass(frozen=True)
class TorchTransitions:
    """``Transitions`` as tensors on one device, sampled there without a host round trip.

    The four float fields are views of one row-major block ``rows`` [observations | actions |
    next_observations | rewards], so that a batch costs one gather (one cache miss per sampled
    transition on a million-transition split) instead of four."""

    observations: torch.Tensor
    actions: torch.Tensor
    next_observations: torch.Tensor
    rewards: torch.Tensor
    terminals: torch.Tensor
    timeouts: torch.Tensor
    is_expert: torch.Tensor
    episode_starts: torch.Tensor
    initial_observations: torch.Tensor
    rows: torch.Tensor

    def __len__(self) -> int:
        return len(self.rewards)

    def sample(self, batch_size: int, generator: torch.Generator | None = None,
               keys: tuple[str, ...] = BATCH_KEYS) -> dict[str, torch.Tensor]:
        """``batch_size`` transitions drawn uniformly with replacement; only ``keys`` are gathered."""
        idx = torch.randint(0, len(self), (batch_size,), generator=generator, device=self.rows.device)
        batch = {}
        if any(key in FLOAT_KEYS for key in keys):
            rows = self.rows.index_select(0, idx)  # index_select: half the overhead of rows[idx] at 256 rows
            gathered = split_rows(rows, self.observations.shape[1], self.actions.shape[1])
            batch = {key: gathered[key] for key in keys if key in FLOAT_KEYS}
        for key in ("terminals", "timeouts"):
            if key in keys:
                batch[key] = getattr(self, key).index_select(0, idx)
        return batch

    def sample_initial_observations(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        n = len(self.initial_observations)
        return self.initial_observations[torch.randint(0, n, (batch_size,), generator=generator,
                                                       device=self.rewards.device)]
