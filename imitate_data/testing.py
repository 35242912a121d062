"""A throwaway policy zoo and small dataset sizes, for tests and benchmarks that must not wait
for the full-size datasets (the cost of an update or a build step does not depend on the data).

The toy zoo's actors hold one constant action with a little noise. On Hopper the "expert"
(0, 0, 0.6) survives about 120 steps for a return near 226; uniform random actions score about
15, the zero action 130 and a quarter of the expert's action 75, so a learner that averages
expert and random actions (bc-all on a mostly random mixture) scores well below one that
imitates the expert. Point ``IMITATE_DATA_ZOO`` at the folder ``make_zoo`` writes, and
``MINARI_DATASETS_PATH`` at a scratch root, before building from it::

    make_zoo(tmp / "zoo")
    os.environ.update(IMITATE_DATA_ZOO=str(tmp / "zoo"), MINARI_DATASETS_PATH=str(tmp / "minari"))
    load_dataset("hopper-random+expert", sizes=SMALL)
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from imitate_data.files import sha256_file
from imitate_data.policies import TanhGaussianActor
from imitate_data.registry import DatasetSizes

SMALL = DatasetSizes(offline_steps=3000, expert_trajectories=4, few_expert_trajectories=2,
                     expert_split_steps=100, reference_episodes=5)
OBS_ACT = {"hopper": (11, 3), "walker2d": (17, 6)}


def constant_actor(task: str, action_last: float, log_std: float, seed: int) -> dict:
    """The state dict of an actor whose mean action is 0 but for its last dimension, ``action_last``."""
    torch.manual_seed(seed)
    actor = TanhGaussianActor(*OBS_ACT[task])
    with torch.no_grad():
        actor.mean.weight.zero_()
        actor.mean.bias.zero_()
        actor.mean.bias[-1] = math.atanh(action_last)
        actor.log_std.weight.zero_()
        actor.log_std.bias.fill_(log_std)
    return actor.state_dict()


def make_zoo(folder: str | Path, tasks: tuple[str, ...] = ("hopper",), seed: int = 0) -> None:
    """Write a zoo of constant actors (``<task>/{expert,medium}.pt`` and ``zoo.json``) into ``folder``."""
    folder = Path(folder)
    manifest = {}
    for task in tasks:
        (folder / task).mkdir(parents=True, exist_ok=True)
        manifest[task] = {}
        for level, action_last in (("expert", 0.6), ("medium", 0.3)):
            path = folder / task / f"{level}.pt"
            torch.save(constant_actor(task, action_last, -3.0, seed), path)
            manifest[task][level] = {"sha256": sha256_file(path)}
    (folder / "zoo.json").write_text(json.dumps(manifest))
