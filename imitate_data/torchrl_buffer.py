"""``Transitions.to_torchrl()``: a torchrl replay buffer over views of the transition cache
(imported only there: torchrl and tensordict are the optional extra ``torchrl``)."""
from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import ImmutableDatasetWriter, RandomSampler, TensorDictReplayBuffer, TensorStorage

from imitate_data.packed import FLOAT_KEYS, split_rows


def _view(array) -> torch.Tensor:
    with warnings.catch_warnings():  # the cache is mapped read-only; the buffer's writer refuses writes
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return torch.from_numpy(np.asarray(array))


def _tensordict(fields: dict[str, torch.Tensor], n: int) -> TensorDict:
    """TorchRL's layout of one transition per row (reward and flags as [n, 1], as its envs give them)."""
    return TensorDict({
        "observation": fields["observations"], "action": fields["actions"], "is_expert": fields["is_expert"],
        "next": TensorDict({"observation": fields["next_observations"], "reward": fields["rewards"][:, None],
                            "terminated": fields["terminals"][:, None], "truncated": fields["timeouts"][:, None],
                            "done": fields["done"][:, None]}, batch_size=[n]),
    }, batch_size=[n])


class PackedStorage(TensorStorage):
    """A ``TensorStorage`` over the cache's packed rows [observations | actions |
    next_observations | rewards]: ``get`` of a batch of indices gathers the four float fields with
    one ``index_select`` on the rows (as ``TorchTransitions.sample``) instead of one per field.
    Any other index goes through ``TensorStorage`` on the same views."""

    def __init__(self, data: TensorDict, rows: torch.Tensor, flags: dict[str, torch.Tensor], obs_dim: int,
                 act_dim: int):
        super().__init__(data, max_size=len(rows))
        self._rows, self._flags, self._dims = rows, flags, (obs_dim, act_dim)

    def get(self, index):
        if not (isinstance(index, torch.Tensor) and index.ndim == 1 and not index.dtype.is_floating_point
                and index.dtype != torch.bool):
            return super().get(index)
        fields = split_rows(self._rows.index_select(0, index), *self._dims)
        fields.update({key: flag.index_select(0, index) for key, flag in self._flags.items()})
        return _tensordict(fields, len(index))


def replay_buffer(arrays: dict[str, np.ndarray], block: np.ndarray | None, batch_size: int,
                  **kwargs) -> TensorDictReplayBuffer:
    """See ``Transitions.to_torchrl``: ``arrays`` are its fields, ``block`` their packed rows
    (None where the arrays are not laid out so)."""
    n = len(arrays["rewards"])
    flags = {key: _view(arrays[key]) for key in ("terminals", "timeouts", "is_expert")}
    flags["done"] = flags["terminals"] | flags["timeouts"]  # the one array computed: a byte per transition
    data = _tensordict({**{key: _view(arrays[key]) for key in FLOAT_KEYS}, **flags}, n)
    if block is None:  # arrays not laid out as the cache: per-field gathers
        storage = TensorStorage(data, max_size=n)
    else:
        storage = PackedStorage(data, _view(block), flags, arrays["observations"].shape[1], arrays["actions"].shape[1])
    kwargs.setdefault("sampler", RandomSampler())
    kwargs.setdefault("writer", ImmutableDatasetWriter())
    return TensorDictReplayBuffer(storage=storage, batch_size=batch_size, **kwargs)
