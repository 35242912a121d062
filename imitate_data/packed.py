"""The packed rows of a split: its four float fields side by side in one row-major block
[observations | actions | next_observations | rewards], so that a sampled batch is one gather
(one cache miss per transition on a million-transition split) instead of four. The transition
cache stores them so (``storage``), and ``Transitions``, ``TorchTransitions`` and the torchrl
buffer sample them so."""
from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Rows = TypeVar("Rows", np.ndarray, torch.Tensor)
FLOAT_KEYS = ("observations", "actions", "next_observations", "rewards")  # packed in rows, in this order


def split_rows(rows: Rows, obs_dim: int, act_dim: int) -> dict[str, Rows]:
    """The four float fields as views of a packed block, numpy or torch."""
    d, a = obs_dim, act_dim
    return {"observations": rows[:, :d], "actions": rows[:, d:d + a], "next_observations": rows[:, d + a:-1],
            "rewards": rows[:, -1]}
