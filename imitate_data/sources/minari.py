"""Minari datasets (``source="minari"``), from the local Minari root (``download=True`` lets Minari
fetch them).

- MuJoCo: Minari's ``mujoco/<task>/{simple,medium,expert}-v0``. That release has no uniform-random
  dataset: the ``random`` slot of a composition holds ``simple-v0``, the weakest policy it has.
- Robotics: Minari's ports of D4RL's Adroit (``D4RL/pen/human-v2`` ...) and Franka Kitchen data,
  composed as the authors' released ReCOIL code composes them (``ROBOTICS_TASKS``, the task
  table of these compositions), with gymnasium-robotics environments (extra ``robotics``).
  Their protocol numbers are the code's; of ``sizes`` only ``expert_trajectories`` applies.

Reference scores come from the datasets' metadata where they record them, else (robotics)
D4RL's, else they are measured: uniform random actions, and the expert episodes' mean return.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from imitate_data import storage
from imitate_data.collect import WorkerPool
from imitate_data.envs import KITCHEN_ENV, make_env
from imitate_data.episode import Episode
from imitate_data.errors import DatasetError
from imitate_data.registry import Composition, DatasetSizes, env_id
from imitate_data.sources.base import Inputs, random_policy_return
from imitate_data.sources.imported import (NO_SEED, Imported, ImportedSource, ImportPlan, Input, as_flags,
                                           check_finite, check_inside, check_shape)
from imitate_data.minari_writer import EnvSpaces

if TYPE_CHECKING:
    from minari import MinariDataset

MINARI_MUJOCO_DATASETS = {"random": "simple-v0", "medium": "medium-v0", "expert": "expert-v0"}


@dataclass(frozen=True)
class RoboticsTask:
    """A robotics task as the authors' released ReCOIL code composes it (chufanchen/ReCOIL,
    offline/train_offline_imitate.py and dataset_utils.py): the offline data is D4RL's
    ``<task>-<level>`` plus the first ``expert_trajectories`` trajectories of the expert data,
    and the expert split its first ``expert_split_steps`` transitions."""

    env_id: str
    offline_levels: tuple[str, ...]
    expert_level: str
    expert_trajectories: int  # the code's --expert_trajectories default (200); 1 for kitchen
    expert_split_steps: int
    obs_dim: int
    act_dim: int
    d4rl_ref_scores: tuple[float, float]  # D4RL's REF_MIN_SCORE / REF_MAX_SCORE
    observation_key: str | None = None  # Dict observations: the entry holding the state

    def minari_id(self, task: str, level: str) -> str:
        return f"D4RL/{task}/{level}-v2"


_ADROIT = dict(offline_levels=("human", "cloned"), expert_level="expert", expert_trajectories=200)
ROBOTICS_TASKS: dict[str, RoboticsTask] = {
    "pen": RoboticsTask("AdroitHandPen-v1", **_ADROIT, expert_split_steps=100, obs_dim=45, act_dim=24,
                        d4rl_ref_scores=(96.262799, 3076.8331017826877)),
    "door": RoboticsTask("AdroitHandDoor-v1", **_ADROIT, expert_split_steps=200, obs_dim=39, act_dim=28,
                         d4rl_ref_scores=(-56.512833, 2880.5693087298737)),
    "hammer": RoboticsTask("AdroitHandHammer-v1", **_ADROIT, expert_split_steps=200, obs_dim=46, act_dim=26,
                           d4rl_ref_scores=(-274.856578, 12794.134825156867)),
    "relocate": RoboticsTask("AdroitHandRelocate-v1", **_ADROIT, expert_split_steps=200, obs_dim=39, act_dim=30,
                             d4rl_ref_scores=(-6.425911, 4233.877797728884)),
    # The released code takes the expert from kitchen-complete: 183 transitions, one trajectory
    # in the mixture. Goals are left out of the observation: each dataset fixes its own.
    "kitchen": RoboticsTask(KITCHEN_ENV, ("mixed", "partial"), "complete", expert_trajectories=1,
                            expert_split_steps=183, obs_dim=59, act_dim=9, d4rl_ref_scores=(0.0, 4.0),
                            observation_key="observation"),
}
ROBOTICS_COMPOSITIONS: dict[str, Composition] = {
    c.name: c for task, spec in ROBOTICS_TASKS.items()
    for c in (Composition(task, level, spec.expert_level) for level in spec.offline_levels)
}


def robotics_datasets() -> list[str]:
    """The robotics compositions ``load_dataset(..., source="minari")`` accepts."""
    return list(ROBOTICS_COMPOSITIONS)


def minari_dataset(dataset_id: str, download: bool) -> MinariDataset:
    """Minari's own reader of ``dataset_id`` in the current root (``download``: fetched if missing)."""
    import minari

    if not storage.exists(dataset_id) and not download:
        raise DatasetError(f"{dataset_id} is not in the local Minari root {storage.minari_root()}: get it with "
                           f"`minari download {dataset_id}` or load_dataset(..., download=True) where there is "
                           "internet, or point MINARI_DATASETS_PATH at the root that holds it.")
    try:
        with storage.minari_env():  # Minari reads MINARI_DATASETS_PATH itself: give it the absolute root
            return minari.load_dataset(dataset_id, download=download)
    except Exception as e:  # Minari's readers and downloaders raise many kinds; name the dataset once
        raise DatasetError(f"{dataset_id} cannot be loaded by Minari ({type(e).__name__}: {e}).") from e


def read_minari(dataset_id: str, *, observation_key: str | None = None, download: bool = False) -> Imported:
    """Read and check the episodes of a Minari dataset (``observation_key``: the entry of a Dict
    observation that holds the state). An episode that ends without a termination or a
    truncation (the dataset stops there) is marked truncated."""
    ds = minari_dataset(dataset_id, download)
    obs_space, act_space = _state_spaces(dataset_id, ds, observation_key)
    spec = ds.env_spec
    if observation_key is not None and spec is not None:  # the environment must observe what the data holds
        spec = dataclasses.replace(spec, additional_wrappers=spec.additional_wrappers + (
            gym.wrappers.FilterObservation.wrapper_spec(filter_keys=[observation_key]),
            gym.wrappers.FlattenObservation.wrapper_spec()))
    obs_dim, act_dim = obs_space.shape[0], act_space.shape[0]
    indices = ds.episode_indices
    seeds = [meta.get("seed") for meta in ds.storage.get_episode_metadata(indices)]
    episodes, unflagged = [], 0
    for i, raw, seed in zip(indices, ds.storage.get_episodes(indices), seeds):
        where = f"{dataset_id} episode {i}"
        observations = raw["observations"]
        if observation_key is not None:
            if not isinstance(observations, dict) or observation_key not in observations:
                raise DatasetError(f"{where}: key 'observations/{observation_key}' is missing.")
            observations = observations[observation_key]
        arrays = {"observations": np.asarray(observations, np.float32), "actions": np.asarray(raw["actions"], np.float32),
                  "rewards": np.asarray(raw["rewards"], np.float32)}
        steps = len(arrays["rewards"])
        if steps == 0:
            raise DatasetError(f"{where}: the episode holds no steps.")
        for key, shape in (("observations", (steps + 1, obs_dim)), ("actions", (steps, act_dim)), ("rewards", (steps,))):
            check_shape(where, key, arrays[key], shape)
            check_finite(where, key, arrays[key])
        check_inside(where, "observations", arrays["observations"], obs_space, dataset_id)
        check_inside(where, "actions", arrays["actions"], act_space, dataset_id)
        flags = {}
        for key in ("terminations", "truncations"):
            flags[key] = as_flags(where, key, np.asarray(raw[key]))
            check_shape(where, key, flags[key], (steps,))
        if not (flags["terminations"][-1] or flags["truncations"][-1]):
            flags["truncations"][-1] = True
            unflagged += 1
        episodes.append(Episode(arrays["observations"], arrays["actions"], arrays["rewards"], flags["terminations"],
                                flags["truncations"], NO_SEED if seed is None else int(seed)))
    if not episodes:
        raise DatasetError(f"{dataset_id} holds no episodes.")
    notes = {"episodes_marked_truncated_at_dataset_end": unflagged}
    if observation_key is not None:
        notes["observation_key"] = observation_key
    return Imported(episodes, EnvSpaces(obs_space, act_space, spec), dict(ds.storage.metadata), notes)


def _state_spaces(dataset_id: str, ds, observation_key: str | None) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The observation and action spaces of the data we keep: flat boxes (``observation_key``
    picks the state out of a Dict observation)."""
    obs_space = ds.observation_space
    if observation_key is not None:
        if not isinstance(obs_space, gym.spaces.Dict) or observation_key not in obs_space.spaces:
            raise DatasetError(f"{dataset_id}: observations have no {observation_key!r} entry ({obs_space}).")
        obs_space = obs_space[observation_key]
    for key, space in (("observations", obs_space), ("actions", ds.action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise DatasetError(f"{dataset_id}: {key} must be flat vectors (a 1-D Box), not {space}.")
    return obs_space, ds.action_space


def _minari_dims(dataset_id: str, observation_key: str | None) -> tuple[int, int]:
    """(obs_dim, act_dim) from a Minari dataset's metadata, without reading its episodes."""
    obs_space, act_space = _state_spaces(dataset_id, minari_dataset(dataset_id, download=False), observation_key)
    return obs_space.shape[0], act_space.shape[0]


class MinariSource(ImportedSource):
    """``source="minari"``: also the robotics compositions."""

    name = "minari"
    compositions = ROBOTICS_COMPOSITIONS
    compositions_note = ("robotics composition, read from Minari's D4RL ports (datasets in the local Minari root, "
                         "or download=True)")
    inputs_hint = "[--download]"

    @staticmethod
    def robotics(comp: Composition) -> RoboticsTask | None:
        return ROBOTICS_TASKS.get(comp.task)

    def input_arguments(self, plan: ImportPlan | None) -> str:
        return ""  # the inputs are the Minari datasets of the root, found by name

    def minari_id(self, comp: Composition, level: str) -> str:
        if (robotics := self.robotics(comp)) is not None:
            return robotics.minari_id(comp.task, level)
        return f"mujoco/{comp.task}/{MINARI_MUJOCO_DATASETS[level]}"

    def observation_key(self, comp: Composition) -> str | None:
        robotics = self.robotics(comp)
        return robotics.observation_key if robotics is not None else None

    def inputs(self, comp: Composition, levels: tuple[str, str], inputs: Inputs) -> dict[str, Input]:
        if inputs.files is not None or inputs.folder is not None:
            raise ValueError("files= and folder= are for source='d4rl'; Minari datasets come from the Minari root "
                             "(MINARI_DATASETS_PATH).")
        found = {}
        for lvl in levels:
            mid = self.minari_id(comp, lvl)
            if inputs.download and not storage.exists(mid):
                minari_dataset(mid, download=True)
            data = storage.dataset_path(mid) / "data"
            if not data.is_dir():
                minari_dataset(mid, download=False)  # raises the clear error
            found[lvl] = Input(mid, tuple(sorted(p for p in data.rglob("*") if p.is_file())))
        return found

    def protocol(self, comp: Composition, sizes: DatasetSizes) -> tuple[str, int, int]:
        if (robotics := self.robotics(comp)) is not None:
            return (robotics.expert_level, sizes.expert_trajectories or robotics.expert_trajectories,
                    robotics.expert_split_steps)
        return super().protocol(comp, sizes)

    def source_name(self, comp: Composition, level: str, inp: Input) -> str:
        """Named after what it holds: Minari's ``simple`` stays ``simple``."""
        return inp.label.rsplit("/", 1)[-1].rsplit("-v", 1)[0]

    def dims(self, plan: ImportPlan, level: str) -> tuple[int, int]:
        return _minari_dims(plan.inputs[level].label, self.observation_key(plan.composition))

    def expected_dims(self, plan: ImportPlan) -> tuple[str, tuple[int, int]] | None:
        if (robotics := self.robotics(plan.composition)) is not None:
            return robotics.env_id, (robotics.obs_dim, robotics.act_dim)
        return None

    def read(self, plan: ImportPlan, level: str) -> Imported:
        return read_minari(plan.inputs[level].label, observation_key=self.observation_key(plan.composition))

    def env_name(self, plan: ImportPlan, spaces: EnvSpaces) -> str:
        if spaces.spec is None and (robotics := self.robotics(plan.composition)) is not None:
            return robotics.env_id
        return super().env_name(plan, spaces)

    def note(self, plan: ImportPlan, env_name: str) -> tuple[str, bool]:
        comp = plan.composition
        if self.robotics(comp) is not None:
            return (f"D4RL's {comp.task} data as Minari replayed it in gymnasium-robotics' {env_name}, which "
                    f"make_env() gives; the paper evaluated in D4RL's own {comp.task} environment (mjrl, mujoco-py), "
                    "so its numbers compare only approximately.", False)
        stand_in = (f" The 'random' slot holds {plan.inputs[comp.offline_level].label}, a weak SB3 policy: Minari's "
                    "MuJoCo release has no uniform-random dataset." if comp.offline_level == "random" else "")
        return (f"Recorded by Minari in {env_name}, which make_env() gives: scores there are exact for this data, but "
                f"other policies than D4RL's made it, so D4RL-based papers compare only approximately.{stand_in}", False)

    def reference(self, plan: ImportPlan, expert: Imported, progress: bool,
                  pool: WorkerPool | None) -> tuple[tuple[float, float], dict[str, str]]:
        comp = plan.composition
        offline_label = plan.inputs[comp.offline_level].label
        offline_meta = minari_dataset(offline_label, download=False).storage.metadata
        for label, meta in ((plan.inputs[plan.expert_level].label, expert.metadata), (offline_label, offline_meta)):
            if meta.get("ref_min_score") is not None and meta.get("ref_max_score") is not None:
                how = f"taken from the metadata of {label}"
                return (float(meta["ref_min_score"]), float(meta["ref_max_score"])), {"ref_min_score": how,
                                                                                      "ref_max_score": how}
        if (robotics := self.robotics(comp)) is not None:  # no environment needed, and the kitchen's cannot be made anyway
            how = f"D4RL's reference score for {comp.task} (neither Minari dataset records one)"
            return robotics.d4rl_ref_scores, {"ref_min_score": how, "ref_max_score": how}
        env = make_env(expert.spaces.spec or env_id(comp.task))
        low = random_policy_return(env, comp.task, plan.sizes, progress, pool)
        high = float(np.mean([e.episode_return for e in expert.episodes]))
        return (low, high), {
            "ref_min_score": f"measured: mean return of uniform random actions over {plan.sizes.reference_episodes} "
                             f"seeded episodes of {env.spec.id} (the datasets record none: Farama-Foundation/Minari#323)",
            "ref_max_score": f"mean return of the {len(expert.episodes)} episodes of {plan.inputs[plan.expert_level].label}"}

    def d4rl_scores(self, comp: Composition) -> tuple[float, float]:
        if (robotics := self.robotics(comp)) is not None:
            return robotics.d4rl_ref_scores
        return super().d4rl_scores(comp)
