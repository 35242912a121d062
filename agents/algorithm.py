"""The base of every algorithm: a ``Config`` dataclass, the batches it asks for, ``update`` and
``act``, and a checkpoint state that holds everything it trains.

The state of an algorithm, and of the components it is made of (``Discriminator``, ``TD3BC``),
is every attribute with a ``state_dict`` and a ``load_state_dict`` (networks, their targets,
optimisers, schedules, components), found on the instance in the order the attributes were
first assigned and under their names, followed by the plain values a class names in
``state_values`` (counters, last losses). Nothing else is listed by hand, so a network or
optimiser added to an ``__init__`` is in the checkpoint without anyone remembering it;
``tests/test_agents/test_algorithm.py`` pins the keys, and their order, of every algorithm's
checkpoint to those of the checkpoints runs were written with.
"""
from __future__ import annotations

import torch

from imitate_data import BATCH_KEYS


def _stateful(value: object) -> bool:
    return callable(getattr(value, "state_dict", None)) and callable(getattr(value, "load_state_dict", None))


class Stateful:
    """Checkpointed by its attributes (module docstring)."""

    state_values: tuple[str, ...] = ()  # plain attributes saved after the modules

    @property
    def modules(self) -> dict[str, object]:
        """Name -> every attribute with a state of its own, in the order first assigned."""
        return {name: value for name, value in vars(self).items() if _stateful(value)}

    def state_dict(self) -> dict:
        return {**{name: module.state_dict() for name, module in self.modules.items()},
                **{name: getattr(self, name) for name in self.state_values}}

    def load_state_dict(self, state: dict) -> None:
        for name, module in self.modules.items():
            module.load_state_dict(state[name])
        for name in self.state_values:
            setattr(self, name, state[name])


class Algorithm(Stateful):
    """Base of every algorithm: a ``Config`` dataclass, ``batch_sizes``, ``update``, ``act``."""

    Config: type
    name: str
    # Loss methods (pure: no backward, no optimiser) that ``train(compile=True)`` hands to
    # torch.compile: at batch 256 on one core the eager update is dominated by per-op overhead.
    compiled: tuple[str, ...] = ()
    # Loss methods that differentiate one module's parameters only (name -> attribute of that
    # module): compiled with their backward as one graph, see ``agents.compile.fused_backward``.
    fused: dict[str, str] = {}
    # Log keys drawn in the second panel of curve.png (value-learning health: Q and V scales, weights).
    diagnostics: tuple[str, ...] = ()

    def __init__(self, obs_dim: int, act_dim: int, cfg, total_steps: int):
        self.cfg, self.total_steps = cfg, total_steps

    batch_sizes: dict[str, int]
    batch_keys: tuple[str, ...] = BATCH_KEYS  # the fields of the expert and offline batches it reads

    @classmethod
    def dataset_defaults(cls, task: str, dataset: str) -> dict:
        """Config values for ``dataset`` (a dataset of ``task``) that replace the dataclass
        defaults (before user options)."""
        return {}

    @classmethod
    def reads_offline(cls, cfg) -> bool:
        """Whether training with ``cfg`` reads the offline mixture: a batch of it, its d0 or its
        observation statistics. An algorithm that reads the expert split only says False: its run
        on one of a task's compositions is its run on the others (``agents.campaign.runs.expert_split_twins``).
        ``tests/test_agents/test_algorithm.py`` holds every answer to the batches asked for."""
        return True

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError
