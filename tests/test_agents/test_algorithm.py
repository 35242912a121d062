"""``agents.algorithm``: every algorithm's checkpoint state is collected from its attributes.

``checkpoint_keys.json`` holds the keys, in order, of each algorithm's state after two updates
(discriminators pretrained for one), as written by commit 9e23b17, whose algorithms listed their
modules by hand: the collected state must match them, so that the checkpoints of runs started
before resume now and the other way round."""
from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
import torch
from torch import nn

from agents import ALGORITHMS
from agents.bc import BC
from agents.loop import make_config
from helpers import state_keys, synthetic_batch

RECORDED = json.loads((Path(__file__).parent / "checkpoint_keys.json").read_text())
OPTIONS = {"smodice": {"disc_steps": 1}, "oril": {"disc_steps": 1}}  # both phases of their updates


def trained(name: str, seed: int = 0, updates: int = 2, **options):
    torch.manual_seed(seed)
    cls = ALGORITHMS[name]
    algorithm = cls(11, 3, make_config(cls, {**OPTIONS.get(name, {}), **options}), 10)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        algorithm.update(synthetic_batch(algorithm.batch_sizes, algorithm.batch_keys, generator))
    return algorithm


def test_every_algorithm_is_recorded():
    assert sorted(RECORDED) == sorted(ALGORITHMS)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_the_collected_state_has_the_recorded_keys_in_their_order(name):
    assert state_keys(trained(name).state_dict()) == RECORDED[name]


@pytest.mark.parametrize("name", ["recoil", "smodice", "oril", "iqlearn"])
def test_a_loaded_state_continues_as_the_algorithm_it_came_from(name):
    """Nothing the next update reads is missing from the state: a fresh algorithm (other initial
    weights) that loads it, through the bytes of a checkpoint, makes the same update as the original."""
    original, fresh = trained(name), trained(name, seed=1, updates=0)
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)  # a copy: optimisers load their state without copying it
    saved.seek(0)
    fresh.load_state_dict(torch.load(saved, weights_only=True))
    logs = []
    for algorithm in (original, fresh):
        torch.manual_seed(7)
        logs.append(algorithm.update(synthetic_batch(algorithm.batch_sizes, algorithm.batch_keys,
                                                     torch.Generator().manual_seed(7))))
    assert logs[0].keys() == logs[1].keys() and all(torch.equal(logs[0][k], logs[1][k]) for k in logs[0])


def test_a_module_added_to_an_algorithm_is_in_its_checkpoint():
    class WithExtra(BC):
        def __init__(self, *args):
            super().__init__(*args)
            self.extra = nn.Linear(2, 2)

    algorithm = WithExtra(11, 3, make_config(BC, {}), 10)
    assert list(algorithm.state_dict()) == ["policy", "optimizer", "extra"]


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize("standardize", [False, True])
def test_reads_offline_says_whether_a_run_touches_the_offline_mixture(name, standardize):
    """The answer a run's twins rest on (``agents.campaign.runs.expert_split_twins``), against the batches
    the algorithm asks for in every phase of its updates and the statistics it trains on."""
    cls = ALGORITHMS[name]
    if standardize and "standardize" not in cls.Config.__dataclass_fields__:
        pytest.skip(f"{name} has no standardize option")
    fields = cls.Config.__dataclass_fields__
    options = {"standardize": True} if standardize else {}
    algorithm = trained(name, updates=0, **options, **({"batch_size": 16} if "batch_size" in fields else {}))
    asked, generator = set(), torch.Generator().manual_seed(0)
    for _ in range(2):  # both phases where a discriminator pretrains (OPTIONS: one step of it)
        asked |= set(algorithm.batch_sizes)
        algorithm.update(synthetic_batch(algorithm.batch_sizes, algorithm.batch_keys, generator))
    reads = bool(asked & {"offline", "initial"}) or standardize
    assert cls.reads_offline(algorithm.cfg) is reads
