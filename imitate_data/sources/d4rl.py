"""D4RL's files (``source="d4rl"``): the ``-v2`` MuJoCo datasets (``hopper_random-v2.hdf5`` ...),
given as ``files={"random": ..., "expert": ...}`` or found in a folder (``folder=``, else
``$IMITATE_DATA_D4RL_DIR``, else D4RL's own cache ``$D4RL_DATASET_DIR`` or ``~/.d4rl/datasets``).
They were recorded in gym's v2 environments; ``make_env()`` gives Gymnasium's v5 ones, so scores
are approximate and the metadata says so. Reference scores are D4RL's.

What is dropped from the flat files (``read_d4rl``): a transition is kept only when its true
next observation is known, and, as ``d4rl.qlearning_dataset`` (which SMODICE and ReCOIL used)
does, never when it is an episode's last step without a termination (a timeout, or the cut at
the end of the file). Files without ``next_observations`` (older D4RL releases) also lose the
last step of each terminated episode: its next state was never recorded, and
``qlearning_dataset``'s stand-in, the next episode's first observation, would be a wrong state.
"""
from __future__ import annotations

import contextlib
import os
import shlex
import warnings
from collections import Counter
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np

from imitate_data import storage
from imitate_data.collect import WorkerPool
from imitate_data.episode import Episode
from imitate_data.errors import DatasetError
from imitate_data.registry import D4RL_REF_SCORES, LEVELS, Composition, env_id
from imitate_data.sources.base import Inputs
from imitate_data.sources.imported import (NO_SEED, Imported, ImportedSource, ImportPlan, Input, as_flags,
                                           check_finite, check_inside, check_shape)
from imitate_data.minari_writer import EnvSpaces

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
D4RL_DIR_ENV = "IMITATE_DATA_D4RL_DIR"
# gym's Ant-v2 observes the contact forces of all 14 bodies; Gymnasium's Ant-v5 leaves out the
# world body's (columns 27-32 of the v2 observation), which are always zero.
ANT_V2_OBS_DIM = 111
ANT_V2_WORLD_CONTACT = slice(27, 33)
NEXT_OBS_TOLERANCE = 1e-5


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
    check_shape(where, "actions", data["actions"], (n, None))
    for key in ("rewards", "terminals", "timeouts"):
        check_shape(where, key, data[key], (n,))
    if "next_observations" in data:
        check_shape(where, "next_observations", data["next_observations"], data["observations"].shape)
    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in data:
            data[key] = np.asarray(data[key], dtype=np.float32)
            check_finite(where, key, data[key])
    for key in ("terminals", "timeouts"):
        data[key] = as_flags(where, key, data[key])
    check_inside(where, "actions", data["actions"], env.action_space, env.spec.id)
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


class D4RLSource(ImportedSource):
    """``source="d4rl"``."""

    name = "d4rl"
    inputs_hint = "--d4rl-dir FOLDER (or --file LEVEL=PATH ...)"

    def inputs(self, comp: Composition, levels: tuple[str, str], inputs: Inputs) -> dict[str, Input]:
        if inputs.download:
            raise ValueError("download=True is for source='minari'; D4RL files are given with files= or folder=.")
        return {lvl: Input(str(p), (p,)) for lvl, p in d4rl_paths(comp.task, levels, inputs.files, inputs.folder).items()}

    def input_arguments(self, plan: ImportPlan | None) -> str:
        files: dict[str, str] = {}
        if plan is not None and plan.inputs is not None:
            files = {level: str(inp.files[0].resolve()) for level, inp in plan.inputs.items()}
        elif plan is not None:  # as recorded: each source's metadata names the file it was imported from
            with contextlib.suppress(DatasetError, KeyError, IndexError, TypeError):
                files = {level: storage.read_metadata(sid)["imitate_data"]["inputs"][0]["path"]
                         for level, sid in plan.source_ids.items()}
        if not files:
            return super().input_arguments(plan)
        return "".join(f" --file {level}={shlex.quote(path)}" for level, path in files.items())

    def dims(self, plan: ImportPlan, level: str) -> tuple[int, int]:
        shapes = _d4rl_header(Path(plan.inputs[level].label))
        return shapes["observations"][1], shapes["actions"][1]

    def read(self, plan: ImportPlan, level: str) -> Imported:
        return read_d4rl(plan.inputs[level].label, plan.composition.task)

    def note(self, plan: ImportPlan, env_name: str) -> tuple[str, bool]:
        v2 = env_name.replace("-v5", "-v2")
        contact = (" Ant-v2's contact forces also read zero under mujoco-py 2.x (openai/gym#1541), Ant-v5's do not."
                   if plan.composition.task == "ant" else "")
        return (f"Recorded by D4RL in gym's {v2} (mujoco-py, MuJoCo 2.x); make_env() gives Gymnasium's {env_name}, "
                f"whose physics differ, so returns there and their normalised scores are approximate.{contact} The "
                f"paper's numbers need the original gym {v2} environment.", True)

    def reference(self, plan: ImportPlan, expert: Imported, progress: bool,
                  pool: WorkerPool | None) -> tuple[tuple[float, float], dict[str, str]]:
        task = plan.composition.task
        how = f"D4RL's reference score for {task} (its random and expert policies in gym's v2 environment)"
        return D4RL_REF_SCORES[task], {"ref_min_score": how, "ref_max_score": how}
