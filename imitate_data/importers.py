"""Bring your own data: D4RL files and Minari datasets, composed exactly like our own.

``load_dataset(name, source=...)`` builds the same compositions from foreign data:

- ``source="d4rl"``: D4RL's ``-v2`` MuJoCo files (``hopper_random-v2.hdf5`` ...), given as
  ``files={"random": ..., "expert": ...}`` or found in a folder (``folder=``, else
  ``$IMITATE_DATA_D4RL_DIR``, else D4RL's own cache ``$D4RL_DATASET_DIR`` or
  ``~/.d4rl/datasets``). They were recorded in gym's v2 environments; ``make_env()`` gives
  Gymnasium's v5 ones, so scores are approximate and the metadata says so.
- ``source="minari"``: Minari's ``mujoco/<task>/{simple,medium,expert}-v0`` from the local
  Minari root (``download=True`` lets Minari fetch them). That release has no uniform-random
  dataset: the ``random`` slot of a composition holds ``simple-v0``, the weakest policy it has.
- robotics, ``source="minari"`` only: Minari's ports of D4RL's Adroit (``D4RL/pen/human-v2``
  ...) and Franka Kitchen data, composed as the authors' released ReCOIL code composes them
  (see ``ROBOTICS_TASKS``), with gymnasium-robotics environments (extra ``robotics``). Their
  protocol numbers are the code's; of ``sizes`` only ``expert_trajectories`` applies.

Every input becomes a real Minari dataset in its own namespace (``imitate-d4rl/<task>/<level>-v0``
or ``imitate-minari/...``, never the canonical ``imitate/``), written atomically with the
sha256 of the files it came from; a changed input is imported again. The splits and their
transition caches are then made by ``compose.compose_splits``, as for our own data: the
offline split is the first N expert trajectories followed by all of the offline data, the
expert split the first expert transitions, d0 the first observation of every trajectory.

What is dropped from D4RL's flat files (``read_d4rl``): a transition is kept only when its true
next observation is known, and, as ``d4rl.qlearning_dataset`` (which SMODICE and ReCOIL used)
does, never when it is an episode's last step without a termination (a timeout, or the cut at
the end of the file). Files without ``next_observations`` (older D4RL releases) also lose the
last step of each terminated episode: its next state was never recorded, and
``qlearning_dataset``'s stand-in, the next episode's first observation, would be a wrong state.
"""
from __future__ import annotations

import dataclasses
import difflib
import os
import warnings
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
from gymnasium.envs.registration import EnvSpec

from imitate_data import compose, storage
from imitate_data.collect import Episode, base_seed, mean_return
from imitate_data.envs import KITCHEN_ENV, EnvironmentRefused, EnvironmentUnavailable, make_env, spec_from_json
from imitate_data.policies import UniformRandomPolicy
from imitate_data.registry import (D4RL_REF_SCORES, LEVELS, NAMESPACE, VERSION, Composition, DatasetSizes,
                                   check_name, env_id, parse_name)
from imitate_data.storage import DatasetError

SOURCES = ("d4rl", "minari")
FORMAT = 0  # of imported sources; another value makes them stale
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
D4RL_DIR_ENV = "IMITATE_DATA_D4RL_DIR"
# gym's Ant-v2 observes the contact forces of all 14 bodies; Gymnasium's Ant-v5 leaves out the
# world body's (columns 27-32 of the v2 observation), which are always zero.
ANT_V2_OBS_DIM = 111
ANT_V2_WORLD_CONTACT = slice(27, 33)
MINARI_MUJOCO_DATASETS = {"random": "simple-v0", "medium": "medium-v0", "expert": "expert-v0"}
NO_SEED = -1  # episode seed attribute when the source recorded none
NEXT_OBS_TOLERANCE = 1e-5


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


# --- environments ------------------------------------------------------------------------

@dataclass(frozen=True)
class EnvSpaces:
    """What ``storage.write_minari_dataset`` needs of an environment, without making it: the
    Adroit environments need gymnasium-robotics and FrankaKitchen-v1 cannot be made at all
    with current mujoco, yet their data must still import."""

    observation_space: gym.Space
    action_space: gym.Space
    spec: EnvSpec | None


def spaces_of(dataset_id: str) -> EnvSpaces:
    """The spaces and environment spec recorded in a Minari dataset's metadata."""
    from minari.serialization import deserialize_space

    meta = storage.read_metadata(dataset_id)
    try:  # parsing imports nothing: the spec is only ever made through envs.make_env
        spec = EnvSpec.from_json(meta["env_spec"]) if "env_spec" in meta else None
        return EnvSpaces(deserialize_space(meta["observation_space"]), deserialize_space(meta["action_space"]), spec)
    except Exception as e:  # noqa: BLE001 - json, EnvSpec and Minari's deserialisers raise several kinds
        raise DatasetError(f"{dataset_id}: the spaces or env_spec in its metadata.json cannot be read "
                           f"({type(e).__name__}: {e}).") from None


def make_dataset_env(metadata: dict, **kwargs) -> gym.Env:
    """The environment recorded in an imported dataset's metadata (``ImitationDataset.make_env``),
    made only from a registered id with checked arguments (see ``envs``)."""
    if "env_spec" not in metadata:
        raise EnvironmentUnavailable(f"{metadata.get('dataset_id')} records no environment: its source had none.")
    return make_env(spec_from_json(metadata["env_spec"], str(metadata.get("dataset_id"))), **kwargs)


# --- validation helpers ----------------------------------------------------------------------

def _check_shape(where: str, key: str, array: np.ndarray, expected: tuple) -> None:
    """``expected`` holds ints, or None for a free axis."""
    if array.ndim != len(expected) or any(e is not None and s != e for s, e in zip(array.shape, expected)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
        raise DatasetError(f"{where}: {key!r} has shape {array.shape}, expected {want}.")


def _check_finite(where: str, key: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
    if bad.any():
        raise DatasetError(f"{where}: {key!r} holds NaN or inf (first at row {int(np.flatnonzero(bad)[0])}); "
                           "the file is corrupt: download it again.")


def _check_inside(where: str, key: str, array: np.ndarray, space: gym.Space, env_name: str) -> None:
    """Every row of ``array`` inside the Box ``space`` (what ``verify`` checks later): refused at import."""
    if not isinstance(space, gym.spaces.Box):
        return
    outside = ((array < space.low) | (array > space.high)).reshape(len(array), -1)
    if outside.any():
        row, col = (int(i[0]) for i in np.nonzero(outside))
        value = array.reshape(len(array), -1)[row, col]
        low, high = space.low.reshape(-1)[col], space.high.reshape(-1)[col]
        raise DatasetError(f"{where}: {key!r} row {row} column {col} is {value}, outside {env_name}'s {key[:-1]} "
                           f"space [{low}, {high}] ({int(outside.any(axis=1).sum())} rows are): the data does not "
                           "come from that environment, or the file is damaged.")


def _as_flags(where: str, key: str, array: np.ndarray) -> np.ndarray:
    if array.dtype != bool and not np.isin(array, (0, 1)).all():
        raise DatasetError(f"{where}: {key!r} must hold booleans (or 0/1), found {np.unique(array)[:5]}.")
    return array.astype(bool)


# --- D4RL files ------------------------------------------------------------------------------

@dataclass
class Imported:
    """Episodes read from a foreign dataset, in Minari's layout (float32, T + 1 observations)."""

    episodes: list[Episode]
    spaces: EnvSpaces
    metadata: dict  # the input's own metadata (Minari), or {} (D4RL files carry none we use)
    notes: dict  # provenance: what was dropped or converted


def d4rl_file_name(task: str, level: str) -> str:
    """D4RL's file name (the last part of its download address)."""
    return f"{task}_{level}-v2.hdf5"


def _d4rl_header(path: Path) -> dict[str, tuple]:
    """Shapes of the arrays of a D4RL file, after checking that its keys are there."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such D4RL file.")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path} is not a readable HDF5 file ({e}).") from None
    with f:
        for key in D4RL_KEYS:
            if not isinstance(f.get(key), h5py.Dataset):
                raise DatasetError(f"{path}: key {key!r} is missing; a D4RL file holds {', '.join(D4RL_KEYS)} "
                                   "(and, from -v2 on, next_observations). Is it a D4RL dataset?")
        shapes = {key: f[key].shape for key in (*D4RL_KEYS, "next_observations") if isinstance(f.get(key), h5py.Dataset)}
    for key in ("observations", "actions"):
        if len(shapes[key]) != 2:
            raise DatasetError(f"{path}: {key!r} has shape {shapes[key]}, expected (rows, {key[:3]}_dim).")
    return shapes


def read_d4rl(path: str | Path, task: str, *, drop_timeouts: bool = True) -> Imported:
    """Read and check one D4RL file of ``task`` and cut it into episodes on terminals | timeouts.

    Kept: every transition whose next observation is known, except, when ``drop_timeouts``
    (the protocol: as ``qlearning_dataset``), the last step of an episode that ends without a
    termination. An episode whose last step was dropped ends, truncated, one step earlier;
    timeouts never become terminals. Ant's 111-dim v2 observations lose the world body's
    contact forces to match Ant-v5's 105. ``notes["dropped"]`` counts what was dropped and why.
    """
    path = Path(path)
    where = str(path)
    shapes = _d4rl_header(path)
    env = gym.make(env_id(task))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    accepted = {obs_dim, ANT_V2_OBS_DIM} if task == "ant" else {obs_dim}
    for key, dims in (("observations", accepted), ("actions", {act_dim})):
        if shapes[key][1] not in dims:
            raise DatasetError(f"{where}: {key!r} has {shapes[key][1]} columns but {env.spec.id} has "
                               f"{' or '.join(map(str, sorted(dims)))}: is this a {task} file?")
    with h5py.File(path, "r") as f:
        data = {key: f[key][()] for key in shapes}
    n = len(data["observations"])
    if n == 0:
        raise DatasetError(f"{where}: the file holds no transitions.")
    _check_shape(where, "actions", data["actions"], (n, None))
    for key in ("rewards", "terminals", "timeouts"):
        _check_shape(where, key, data[key], (n,))
    if "next_observations" in data:
        _check_shape(where, "next_observations", data["next_observations"], data["observations"].shape)
    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in data:
            data[key] = np.asarray(data[key], dtype=np.float32)
            _check_finite(where, key, data[key])
    for key in ("terminals", "timeouts"):
        data[key] = _as_flags(where, key, data[key])
    _check_inside(where, "actions", data["actions"], env.action_space, env.spec.id)
    notes: dict = {}
    if data["observations"].shape[1] != obs_dim:  # Ant-v2's
        for key in ("observations", "next_observations"):
            if key in data:
                data[key] = np.delete(data[key], np.arange(ANT_V2_OBS_DIM)[ANT_V2_WORLD_CONTACT], axis=1)
        notes["observation_conversion"] = ("Ant-v2's 111-dim observations without the world body's contact forces "
                                           "(columns 27-32, always zero) = Ant-v5's 105")
    episodes, dropped = d4rl_episodes(data, drop_timeouts, where)
    if dropped.get("terminal_without_next_observation"):
        warnings.warn(f"{where} has no next_observations: the last step of its "
                      f"{dropped['terminal_without_next_observation']} terminated episodes is dropped (its next "
                      "state was never recorded), and with it their termination. D4RL's -v2 files carry "
                      "next_observations.", stacklevel=2)
    notes.update(dropped=dict(dropped), drop_timeouts=drop_timeouts,
                 next_observations="next_observations" in data)
    return Imported(episodes, EnvSpaces(env.observation_space, env.action_space, env.spec), {}, notes)


def d4rl_episodes(data: dict[str, np.ndarray], drop_timeouts: bool, where: str) -> tuple[list[Episode], Counter]:
    """Flat D4RL arrays (checked) -> episodes in Minari's layout, and the dropped transitions
    by reason. An episode ends at a terminal, a timeout, or the file's last row; a row with
    both flags counts as a timeout, as in ``qlearning_dataset``."""
    obs, next_obs = data["observations"], data.get("next_observations")
    terminals, timeouts = data["terminals"], data["timeouts"]
    n = len(obs)
    ends = np.flatnonzero(terminals | timeouts)
    if len(ends) == 0 or ends[-1] != n - 1:
        ends = np.append(ends, n - 1)
    if next_obs is not None:
        inside = np.ones(n, bool)
        inside[ends] = False
        rows = np.flatnonzero(inside)
        bad = np.abs(next_obs[rows] - obs[rows + 1]).max(axis=1, initial=0.0) > NEXT_OBS_TOLERANCE
        if bad.any():
            row = int(rows[np.flatnonzero(bad)[0]])
            raise DatasetError(f"{where}: 'next_observations' row {row} differs from 'observations' row {row + 1} "
                               f"although row {row} ends no episode (terminals and timeouts are False there): the "
                               "rows are not consecutive trajectories.")
    episodes: list[Episode] = []
    dropped: Counter = Counter()
    start = 0
    for end in ends:
        terminated = bool(terminals[end]) and not timeouts[end]
        reason = ("terminal_without_next_observation" if terminated
                  else "timeout" if timeouts[end] else "end_of_file")
        keep_last = next_obs is not None and (terminated or not drop_timeouts)
        stop = end + 1 if keep_last else end
        if not keep_last:
            dropped[reason] += 1
        if stop == start:  # an episode of one dropped step leaves nothing
            dropped["empty_episodes"] += 1
            start = end + 1
            continue
        final = next_obs[end:end + 1] if keep_last else obs[end:end + 1]
        terminations = np.zeros(stop - start, bool)
        truncations = np.zeros(stop - start, bool)
        if keep_last and terminated:
            terminations[-1] = True
        else:  # cut by the time limit, the file's end, or here, where the next state is unknown
            truncations[-1] = True
        episodes.append(Episode(np.concatenate([obs[start:stop], final]), data["actions"][start:stop],
                                data["rewards"][start:stop], terminations, truncations, NO_SEED))
        start = end + 1
    return episodes, dropped


def d4rl_paths(task: str, levels: tuple[str, ...], files: dict | None, folder: str | Path | None) -> dict[str, Path]:
    """Where the D4RL file of each level is: ``files[level]``, or D4RL's file name in ``folder``
    (default ``$IMITATE_DATA_D4RL_DIR``, then D4RL's cache ``$D4RL_DATASET_DIR`` or ``~/.d4rl/datasets``)."""
    if files is not None:
        unknown = sorted(set(files) - set(LEVELS))
        if unknown:
            raise ValueError(f"files: unknown level(s) {', '.join(map(repr, unknown))}; keys are levels: {', '.join(LEVELS)}.")
        missing = [level for level in levels if level not in files]
        if missing:
            raise ValueError(f"files lacks {', '.join(map(repr, missing))}: {task} compositions need "
                             + ", ".join(f"{lvl!r}: <path of {d4rl_file_name(task, lvl)}>" for lvl in levels) + ".")
        paths = {level: Path(files[level]).expanduser() for level in levels}
        hint = "files= names a file that does not exist"
    else:
        folder = Path(folder or os.environ.get(D4RL_DIR_ENV) or os.environ.get("D4RL_DATASET_DIR")
                      or Path.home() / ".d4rl" / "datasets").expanduser()
        paths = {level: folder / d4rl_file_name(task, level) for level in levels}
        hint = (f"put D4RL's file there, pass folder= (or set {D4RL_DIR_ENV}), or give the files: "
                "files={'<level>': '<path>'}")
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: {hint}.")
    return paths


# --- Minari datasets -------------------------------------------------------------------------

def _minari_dataset(dataset_id: str, download: bool):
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
    ds = _minari_dataset(dataset_id, download)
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
            _check_shape(where, key, arrays[key], shape)
            _check_finite(where, key, arrays[key])
        _check_inside(where, "observations", arrays["observations"], obs_space, dataset_id)
        _check_inside(where, "actions", arrays["actions"], act_space, dataset_id)
        flags = {}
        for key in ("terminations", "truncations"):
            flags[key] = _as_flags(where, key, np.asarray(raw[key]))
            _check_shape(where, key, flags[key], (steps,))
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
    obs_space, act_space = _state_spaces(dataset_id, _minari_dataset(dataset_id, download=False), observation_key)
    return obs_space.shape[0], act_space.shape[0]


# --- import plans: which inputs make which composition -----------------------------------------

@dataclass(frozen=True)
class _Input:
    label: str  # the file, or the Minari id
    files: tuple[Path, ...]  # what its sha256 covers


@dataclass(frozen=True)
class _Plan:
    comp: Composition
    source: str
    sizes: DatasetSizes
    inputs: dict[str, _Input]  # data level -> input: the offline level, then the expert data's
    source_ids: dict[str, str]  # level -> our Minari id of the imported input
    recipe: compose.SplitRecipe
    robotics: RoboticsTask | None

    @property
    def expert_level(self) -> str:
        """The level of the expert data ('expert' also for few-expert compositions, 'complete' for the kitchen)."""
        return self.robotics.expert_level if self.robotics is not None else "expert"

    @property
    def folder(self) -> Path:
        return storage.minari_root() / namespace(self.source, self.sizes) / self.comp.task

    def tag(self, level: str) -> str:
        """The per-episode ``source`` attribute: 'expert' marks expert transitions (is_expert)."""
        return "expert" if level == self.expert_level else level


def namespace(source: str, sizes: DatasetSizes) -> str:
    """``imitate-d4rl`` / ``imitate-minari`` (plus the size suffix of a non-canonical variant)."""
    return f"{NAMESPACE}-{source}{sizes.namespace[len(NAMESPACE):]}"


def composition(name: str, source: str) -> tuple[Composition, RoboticsTask | None]:
    """The composition ``name`` names, and its robotics task if it is one (``source="minari"`` only)."""
    base = check_name(name).strip().removesuffix(f"-v{VERSION}")
    if base in ROBOTICS_COMPOSITIONS:
        if source != "minari":
            raise ValueError(f"{base} is a robotics composition, read from Minari's D4RL ports: use source='minari' "
                             "(datasets in the local Minari root, or download=True).")
        comp = ROBOTICS_COMPOSITIONS[base]
        return comp, ROBOTICS_TASKS[comp.task]
    try:
        return parse_name(name), None
    except ValueError as e:
        close = difflib.get_close_matches(base, ROBOTICS_COMPOSITIONS, n=3, cutoff=0.6)
        if close:
            raise ValueError(f"{e} Robotics compositions (source='minari') close to it: {', '.join(close)}.") from None
        raise


def _minari_id(comp: Composition, level: str, robotics: RoboticsTask | None) -> str:
    if robotics is not None:
        return robotics.minari_id(comp.task, level)
    return f"mujoco/{comp.task}/{MINARI_MUJOCO_DATASETS[level]}"


def _source_id(ns: str, comp: Composition, level: str, inp: _Input, source: str) -> str:
    """Our id of an imported input, named after what it holds (Minari's ``simple`` stays ``simple``)."""
    name = inp.label.rsplit("/", 1)[-1].rsplit("-v", 1)[0] if source == "minari" else level
    return f"{ns}/{comp.task}/{name}-v{VERSION}"


def _split_ids(ns: str, comp: Composition) -> dict[str, str]:
    return {split: f"{ns}/{comp.task}/{comp.minari_name}/{split}-v{VERSION}" for split in ("offline", "expert")}


def imported_recipe(name: str, source: str, sizes: DatasetSizes = DatasetSizes()) -> compose.SplitRecipe:
    """The recipe of composition ``name`` as imported from ``source`` earlier, read from its
    offline split's metadata: what ``verify`` and ``info`` need, without the input files."""
    comp, _ = composition(name, source)
    split_ids = _split_ids(namespace(source, sizes), comp)
    if not storage.exists(split_ids["offline"]):
        how = ("--d4rl-dir FOLDER or --file LEVEL=PATH" if source == "d4rl" else "[--download]")
        raise DatasetError(f"{comp.name} has not been imported from {source} ({split_ids['offline']} is not in "
                           f"{storage.minari_root()}): import it with `imitate-data build {comp.name} --source "
                           f"{source} {how}` or load_dataset({comp.name!r}, source={source!r}, ...).")
    return _recorded_recipe(comp.name, storage.read_metadata(split_ids["offline"])["imitate_data"], split_ids)


def _recorded_recipe(name: str, recorded: dict, split_ids: dict[str, str]) -> compose.SplitRecipe:
    try:
        recipe = recorded["recipe"]
        rec = compose.SplitRecipe(name, storage.check_dataset_id(recipe["offline_source"]),
                                  storage.check_dataset_id(recipe["expert_source"]), recipe["expert_trajectories"],
                                  recipe["expert_split_steps"], split_ids)
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{split_ids['offline']}: the recipe in its metadata.json is corrupt ({type(e).__name__}: "
                           f"{e}); import it again.") from None
    return rec


def imported_compositions(broken: list[str] | None = None) -> list[tuple[str, DatasetSizes, compose.SplitRecipe]]:
    """(source, sizes, recipe) of every import in the Minari root, one metadata read each; an
    import whose metadata cannot be read is skipped, and why is appended to ``broken``."""
    found = []
    root = storage.minari_root()
    for source in SOURCES:
        for offline in sorted(root.glob(f"{NAMESPACE}-{source}*/*/*/offline-v{VERSION}/data/metadata.json")):
            try:
                recorded = storage.read_metadata(offline.parent.parent.relative_to(root).as_posix()).get("imitate_data", {})
                if recorded.get("kind") == "split" and recorded.get("source") == source:
                    sizes = DatasetSizes(**recorded["sizes"])
                    comp, _ = composition(recorded["composition"], source)
                    split_ids = _split_ids(namespace(source, sizes), comp)
                    found.append((source, sizes, _recorded_recipe(comp.name, recorded, split_ids)))
            except (DatasetError, ValueError, KeyError, TypeError) as e:
                if broken is not None:
                    broken.append(f"{offline}: {e}")
    return found


def plan(name: str, source: str, sizes: DatasetSizes, files: dict | None, folder: str | Path | None,
         download: bool) -> _Plan:
    if source not in SOURCES:
        raise ValueError(f"source={source!r}: imported sources are {', '.join(SOURCES)} ('zoo' is our own data).")
    comp, robotics = composition(name, source)
    levels = (comp.offline_level, robotics.expert_level if robotics is not None else "expert")
    if source == "d4rl":
        if download:
            raise ValueError("download=True is for source='minari'; D4RL files are given with files= or folder=.")
        inputs = {lvl: _Input(str(p), (p,)) for lvl, p in d4rl_paths(comp.task, levels, files, folder).items()}
    else:
        if files is not None or folder is not None:
            raise ValueError("files= and folder= are for source='d4rl'; Minari datasets come from the Minari root "
                             "(MINARI_DATASETS_PATH).")
        inputs = {}
        for lvl in levels:
            mid = _minari_id(comp, lvl, robotics)
            if download and not storage.exists(mid):
                _minari_dataset(mid, download=True)
            data = storage.dataset_path(mid) / "data"
            if not data.is_dir():
                _minari_dataset(mid, download=False)  # raises the clear error
            inputs[lvl] = _Input(mid, tuple(sorted(p for p in data.rglob("*") if p.is_file())))
    ns = namespace(source, sizes)
    source_ids = {lvl: _source_id(ns, comp, lvl, inputs[lvl], source) for lvl in levels}
    if robotics is not None:
        n_expert, split_steps = sizes.expert_trajectories or robotics.expert_trajectories, robotics.expert_split_steps
    else:
        n_expert, split_steps = sizes.n_expert(comp.task, comp.expert_level), sizes.expert_split_steps
    recipe = compose.SplitRecipe(comp.name, source_ids[levels[0]], source_ids[levels[1]], n_expert,
                                 split_steps, _split_ids(ns, comp))
    return _Plan(comp, source, sizes, inputs, source_ids, recipe, robotics)


def _fingerprint(path: Path) -> dict:
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
            "sha256": storage.sha256_file(path)}


def _same_files(recorded: list[dict], files: tuple[Path, ...]) -> bool:
    """Whether ``files`` hold what was imported: unchanged path, size and time, else the same sha256."""
    if len(recorded) != len(files):
        return False
    for rec, path in zip(recorded, files):
        stat = path.stat()
        if (rec["path"], rec["size"], rec["mtime_ns"]) == (str(path.resolve()), stat.st_size, stat.st_mtime_ns):
            continue
        if stat.st_size != rec["size"] or storage.sha256_file(path) != rec["sha256"]:
            return False
    return True


def _source_problem(p: _Plan, level: str) -> str | None:
    sid, inp = p.source_ids[level], p.inputs[level]
    if not storage.exists(sid):
        return f"{sid} is not imported"
    meta = storage.read_metadata(sid)
    recorded = meta.get("imitate_data", {})
    if recorded.get("format") != FORMAT:
        return f"{sid} has import format {recorded.get('format')}, this package writes {FORMAT}"
    if (problem := compose.metadata_problem(sid, meta)) is not None:
        return problem
    if not _same_files(recorded.get("inputs", []), inp.files):
        return f"{sid} was imported from other data than {inp.label} (sha256 differs)"
    return None


def status(p: _Plan) -> list[str]:
    """What stands between the inputs and a ready-to-load composition (empty: ready)."""
    problems = [prob for level in p.inputs if (prob := _source_problem(p, level)) is not None]
    return problems or compose.splits_status(p.recipe, check_sources=False)


# --- building --------------------------------------------------------------------------------

def _dims(p: _Plan, level: str) -> tuple[int, int]:
    inp = p.inputs[level]
    if p.source == "d4rl":
        shapes = _d4rl_header(Path(inp.label))
        return shapes["observations"][1], shapes["actions"][1]
    return _minari_dims(inp.label, p.robotics.observation_key if p.robotics else None)


def _check_same_dims(p: _Plan) -> None:
    """The files of one composition must come from one environment: same observation and
    action sizes (checked on the headers, before any data is read)."""
    (a, dims_a), (b, dims_b) = ((p.inputs[lvl].label, _dims(p, lvl)) for lvl in p.inputs)
    for key, da, db in zip(("observations", "actions"), dims_a, dims_b):
        if da != db:
            raise DatasetError(f"{a} has {da}-dim {key!r} but {b} has {db}: the files of one composition must "
                               f"come from the same {p.comp.task} environment.")
    if p.robotics is not None and dims_a != (p.robotics.obs_dim, p.robotics.act_dim):
        raise DatasetError(f"{a}: observations and actions have sizes {dims_a}, {p.robotics.env_id} has "
                           f"({p.robotics.obs_dim}, {p.robotics.act_dim}).")


def _read(p: _Plan, level: str) -> Imported:
    if p.source == "d4rl":
        return read_d4rl(p.inputs[level].label, p.comp.task)
    return read_minari(p.inputs[level].label, observation_key=p.robotics.observation_key if p.robotics else None)


def _env_name(p: _Plan, spaces: EnvSpaces) -> str:
    return spaces.spec.id if spaces.spec is not None else (p.robotics.env_id if p.robotics else env_id(p.comp.task))


def _evaluation_note(p: _Plan, env_name: str) -> tuple[str, bool]:
    """(note, approximate): approximate means make_env() is not the environment the data was recorded in."""
    if p.source == "d4rl":
        v2 = env_name.replace("-v5", "-v2")
        contact = (" Ant-v2's contact forces also read zero under mujoco-py 2.x (openai/gym#1541), Ant-v5's do not."
                   if p.comp.task == "ant" else "")
        return (f"Recorded by D4RL in gym's {v2} (mujoco-py, MuJoCo 2.x); make_env() gives Gymnasium's {env_name}, "
                f"whose physics differ, so returns there and their normalised scores are approximate.{contact} The "
                f"paper's numbers need the original gym {v2} environment.", True)
    if p.robotics is not None:
        return (f"D4RL's {p.comp.task} data as Minari replayed it in gymnasium-robotics' {env_name}, which make_env() "
                f"gives; the paper evaluated in D4RL's own {p.comp.task} environment (mjrl, mujoco-py), so its "
                "numbers compare only approximately.", False)
    stand_in = (f" The 'random' slot holds {p.inputs[p.comp.offline_level].label}, a weak SB3 policy: Minari's MuJoCo "
                "release has no uniform-random dataset." if p.comp.offline_level == "random" else "")
    return (f"Recorded by Minari in {env_name}, which make_env() gives: scores there are exact for this data, but "
            f"other policies than D4RL's made it, so D4RL-based papers compare only approximately.{stand_in}", False)


def _reference(p: _Plan, expert: Imported, progress: bool) -> tuple[tuple[float, float], dict[str, str]]:
    """(ref_min_score, ref_max_score) and where each comes from."""
    task = p.comp.task
    if p.source == "d4rl":
        how = f"D4RL's reference score for {task} (its random and expert policies in gym's v2 environment)"
        return D4RL_REF_SCORES[task], {"ref_min_score": how, "ref_max_score": how}
    offline_label = p.inputs[p.comp.offline_level].label
    offline_meta = _minari_dataset(offline_label, download=False).storage.metadata
    for label, meta in ((p.inputs[p.expert_level].label, expert.metadata), (offline_label, offline_meta)):
        if meta.get("ref_min_score") is not None and meta.get("ref_max_score") is not None:
            how = f"taken from the metadata of {label}"
            return (float(meta["ref_min_score"]), float(meta["ref_max_score"])), {"ref_min_score": how,
                                                                                  "ref_max_score": how}
    if p.robotics is not None:  # no environment needed, and the kitchen's cannot be made anyway
        how = f"D4RL's reference score for {task} (neither Minari dataset records one)"
        return p.robotics.d4rl_ref_scores, {"ref_min_score": how, "ref_max_score": how}
    env = make_env(expert.spaces.spec or env_id(task))
    episodes = p.sizes.reference_episodes
    low = mean_return(env, UniformRandomPolicy(env.action_space.low, env.action_space.high),
                      base_seed(task, "reference", "random", p.sizes.seed), episodes, progress,
                      desc=f"{task} ref_min_score (random)")
    high = float(np.mean([e.episode_return for e in expert.episodes]))
    return (low, high), {
        "ref_min_score": f"measured: mean return of uniform random actions over {episodes} seeded episodes of "
                         f"{env.spec.id} (Minari issue 323: the datasets record none)",
        "ref_max_score": f"mean return of the {len(expert.episodes)} episodes of {p.inputs[p.expert_level].label}"}


def _score_metadata(p: _Plan, ref: tuple[float, float]) -> dict:
    d4rl = p.robotics.d4rl_ref_scores if p.robotics is not None else D4RL_REF_SCORES[p.comp.task]
    return {"ref_min_score": float(ref[0]), "ref_max_score": float(ref[1]),
            "d4rl_ref_min_score": d4rl[0], "d4rl_ref_max_score": d4rl[1]}


def build(p: _Plan, progress: bool = True) -> None:
    """Import whichever input is missing or changed, then compose the splits and caches."""
    with storage.building(p.folder):  # also clears the caches' .tmp-transitions-* of every split of the task
        _check_same_dims(p)
        stale = [level for level in p.inputs if _source_problem(p, level) is not None]
        # Room for the imported sources and the caches: about three times the inputs (an upper bound).
        need = 3 * sum(path.stat().st_size for level in stale for path in p.inputs[level].files) + (1 << 20)
        storage.check_room(p.folder, need)
        loaded = {level: _read(p, level) for level in stale}
        expert_id = p.source_ids[p.expert_level]
        if p.expert_level in loaded:
            expert = loaded[p.expert_level]
            ref, how = _reference(p, expert, progress)
            storage.reference_scores({"ref_min_score": ref[0], "ref_max_score": ref[1]}, p.inputs[p.expert_level].label,
                                     fix=f"(ref_min_score: {how['ref_min_score']}; ref_max_score: "
                                         f"{how['ref_max_score']}.) Nothing was imported.")
            note, approximate = _evaluation_note(p, _env_name(p, expert.spaces))
        else:  # measured once, when the expert data was imported
            recorded = storage.read_metadata(expert_id)
            ref, how = storage.reference_scores(recorded, expert_id), recorded["imitate_data"]["reference_scores"]
            note, approximate = recorded["imitate_data"]["evaluation_note"], recorded["imitate_data"]["approximate_scores"]
        common = {"format": FORMAT, "package_version": compose.package_version(), "source": p.source,
                  "task": p.comp.task, "sizes": asdict(p.sizes), "evaluation_note": note,
                  "approximate_scores": approximate, "reference_scores": how}
        for level, imported in loaded.items():
            sid = p.source_ids[level]
            steps = sum(len(e) for e in imported.episodes)
            metadata = {
                **_score_metadata(p, ref),
                "algorithm_name": imported.metadata.get("algorithm_name") or f"D4RL {p.comp.task} {level} level",
                "description": f"{p.inputs[level].label} ({level} level) imported by imitate-data: {steps} transitions "
                               f"in {len(imported.episodes)} episodes.",
                "imitate_data": {**common, "kind": "source", "level": level, "env_id": _env_name(p, imported.spaces),
                                 "inputs": [_fingerprint(path) for path in p.inputs[level].files], **imported.notes},
            }
            storage.write_minari_dataset(sid, imported.spaces, metadata, episodes=imported.episodes,
                                         sources=[p.tag(level)] * len(imported.episodes))
        spaces = spaces_of(expert_id)
        inputs = {level: [f["sha256"] for f in storage.read_metadata(sid)["imitate_data"]["inputs"]]
                  for level, sid in p.source_ids.items()}
        compose.compose_splits(
            p.recipe, spaces, {**_score_metadata(p, ref), "algorithm_name": f"composition of {p.source} data"},
            {**common, "env_id": _env_name(p, spaces), "inputs": inputs}, progress,
            f"{p.inputs[p.expert_level].label} is too small for the protocol; for a variant with fewer expert "
            "trajectories pass sizes=DatasetSizes(expert_trajectories=..., few_expert_trajectories=...).")


def prepare(name: str, source: str, *, sizes: DatasetSizes = DatasetSizes(), files: dict | None = None,
            folder: str | Path | None = None, download: bool = False, build_missing: bool = True,
            progress: bool = True) -> tuple[Composition, dict[str, str]]:
    """Make composition ``name`` from ``source`` ready (importing what is missing or changed
    unless ``build_missing`` is False); returns it and the Minari ids of its two splits."""
    p = plan(name, source, sizes, files, folder, download)
    problems = status(p)
    if problems:
        if not build_missing:
            raise DatasetError(f"{p.comp.name} (source={source!r}) is not ready: {'; '.join(problems)}. "
                               "load_dataset(..., build=True) imports it.")
        build(p, progress)
        problems = status(p)
        if problems:
            raise DatasetError(f"{p.comp.name} (source={source!r}): still not ready after importing: {'; '.join(problems)}")
    return p.comp, p.recipe.split_ids
