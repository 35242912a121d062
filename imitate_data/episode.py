"""One trajectory in Minari's layout and its checksum: what ``collect`` records, the sources
import and ``storage`` writes (below all three, so that none of them imports another for it)."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


@dataclass
class Episode:
    """One trajectory in Minari's layout: ``observations`` has T + 1 rows, the rest T."""

    observations: np.ndarray  # float32 [T + 1, obs_dim]
    actions: np.ndarray  # float32 [T, act_dim]
    rewards: np.ndarray  # float32 [T]
    terminations: np.ndarray  # bool [T]
    truncations: np.ndarray  # bool [T]
    seed: int
    # Whether the last step reached the goal, where the environment says (goal-conditioned tasks) and
    # the episode ended as the environment ended it; None otherwise (a cut episode, locomotion).
    success: bool | None = None

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(self.rewards.sum(dtype=np.float64))


def episode_digest(observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminations: np.ndarray,
                   truncations: np.ndarray) -> str:
    """The sha256 of an episode's arrays (with their shapes), as stored in its ``sha256`` attribute."""
    digest = hashlib.sha256()
    for array, dtype in ((observations, np.float32), (actions, np.float32), (rewards, np.float32),
                         (terminations, np.bool_), (truncations, np.bool_)):
        array = np.ascontiguousarray(array, dtype=dtype)
        digest.update(str(array.shape).encode())
        digest.update(memoryview(array))  # no copy
    return digest.hexdigest()


def content_digest(episode_digests: list[str]) -> str:
    """A dataset's ``content_sha256``: of its episodes' digests in order (so a composition's is
    computed from its sources' without reading their data)."""
    return hashlib.sha256("\n".join(episode_digests).encode()).hexdigest()
