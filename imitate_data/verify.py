"""Integrity checks of built datasets, shared by ``imitate-data verify`` and the tests.

Minari's own rules (summed episode lengths equal ``total_steps``; ``len(observations) ==
T + 1``; rewards, terminations and truncations of length T; every step inside the spaces),
plus ours: finite values, each episode's sha256, the dataset's ``content_sha256``, the
splits against their sources, and the transition cache against its manifest.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from imitate_data.progress import progress_bar

from imitate_data import compose, sources, storage, transition_cache
from imitate_data.envs import EnvironmentRefused, check_recorded_env, spec_from_json
from imitate_data.episode import content_digest
from imitate_data.errors import DatasetError
from imitate_data.registry import DatasetSizes


def _inside(space, array: np.ndarray) -> bool:
    """``space.contains`` for every row at once (Box: castable dtype, shape, bounds; a Dict of
    boxes: its flat state, as ``storage.read_episode`` reads it)."""
    if isinstance(space, gym.spaces.Dict):
        space = gym.spaces.flatten_space(space)
    return (np.can_cast(array.dtype, space.dtype) and array.shape[1:] == space.shape
            and bool(np.all(array >= space.low)) and bool(np.all(array <= space.high)))


def verify_minari_dataset(dataset_id: str, progress: bool = False, env_id: str | None = None) -> list[str]:
    """Problems found in one Minari dataset (empty list: it is sound). ``env_id``: the environment
    its recorded spec must name (``check_recorded_env``); None: only that the spec parses."""
    from minari.dataset.minari_storage import MinariStorage

    try:
        metadata = storage.read_metadata(dataset_id)
        spaces = MinariStorage.read(storage.dataset_path(dataset_id) / "data")
    except (DatasetError, ValueError, KeyError, TypeError) as e:
        return [f"{dataset_id}: metadata unreadable ({e})"]
    problems: list[str] = []
    if "imitate_data" in metadata and (problem := compose.metadata_problem(dataset_id, metadata)) is not None:
        problems.append(problem)  # edited reference scores, spaces, env spec or recipe
    if "env_spec" in metadata:  # what make_env would refuse, found here rather than at the first evaluation
        try:
            spec = spec_from_json(metadata["env_spec"], dataset_id)
            if env_id is not None:
                check_recorded_env(spec, dataset_id, env_id)
        except EnvironmentRefused as e:
            problems.append(str(e))
    digests: list[str] = []
    steps = 0
    try:
        with storage.episode_groups(dataset_id) as groups:
            if len(groups) != metadata["total_episodes"]:
                problems.append(f"{dataset_id}: {len(groups)} episodes, metadata says {metadata['total_episodes']}")
            for i in progress_bar(range(len(groups)), desc=f"verify {dataset_id}", disable=not progress, leave=False):
                where = f"{dataset_id} episode {i}"
                try:
                    group = groups[i]
                    episode = storage.read_episode(group)
                except (KeyError, OSError) as e:
                    problems.append(f"{where}: unreadable ({e})")
                    continue
                t = len(episode["rewards"])
                steps += t
                if len(episode["observations"]) != t + 1:
                    problems.append(f"{where}: {len(episode['observations'])} observations for {t} steps (need T + 1)")
                for key in ("actions", "terminations", "truncations"):
                    if len(episode[key]) != t:
                        problems.append(f"{where}: {len(episode[key])} {key} for {t} rewards")
                for key in ("observations", "actions", "rewards"):
                    if not np.isfinite(episode[key]).all():
                        problems.append(f"{where}: {key} holds NaN or inf")
                if not _inside(spaces.observation_space, episode["observations"]):
                    problems.append(f"{where}: observations outside the observation space")
                if not _inside(spaces.action_space, episode["actions"]):
                    problems.append(f"{where}: actions outside the action space")
                digest = storage.episode_digest(*(episode[k] for k in storage.EPISODE_KEYS))
                if digest != group.attrs.get("sha256"):
                    problems.append(f"{where}: data does not match its sha256")
                digests.append(digest)
    except DatasetError as e:
        return problems + [str(e)]
    if steps != metadata["total_steps"]:
        problems.append(f"{dataset_id}: episodes hold {steps} steps, metadata says {metadata['total_steps']}")
    if content_digest(digests) != metadata.get("content_sha256"):
        problems.append(f"{dataset_id}: content checksum differs from content_sha256 in its metadata")
    return problems


def verify(name: str, sizes: DatasetSizes = DatasetSizes(), progress: bool = True, source: str = "zoo") -> list[str]:
    """Every problem of composition ``name`` (built from the zoo, or imported from ``source``
    'd4rl' / 'minari'), its sources, its splits and their caches."""
    found = sources.get(source)
    try:
        plan = found.recorded(sources.composition(name, found), sizes)
    except DatasetError as e:
        return [str(e)]
    recipe = plan.recipe
    ids = [recipe.offline_source, recipe.expert_source, *recipe.split_ids.values()]
    missing = [sid for sid in ids if not storage.exists(sid)]
    if missing:
        copied = [storage.missing_sources_message(sid, gone) for sid in recipe.split_ids.values()
                  if storage.exists(sid) and (gone := storage.missing_sources(sid))]  # a split copied alone
        return [f"{sid} is not built" for sid in missing] + copied
    problems = [p for sid in ids for p in verify_minari_dataset(sid, progress, found.expected_env(plan))]
    # Zoo data is also checked against the shipped policies; imports have no inputs here to compare.
    try:
        problems += found.status(plan)
    except (DatasetError, ValueError) as e:
        problems.append(str(e))
    for sid in recipe.split_ids.values():
        try:
            problems += [f"{sid}: {p}" for p in transition_cache.verify_cache_files(sid)]
        except (DatasetError, ValueError) as e:
            problems.append(f"{sid}: {e}")
    return sorted(set(problems), key=problems.index)


def repair(name: str, problems: list[str], sizes: DatasetSizes = DatasetSizes(), source: str = "zoo") -> str:
    """The cheapest command that repairs ``problems`` (from ``verify``). Sources are the authority:
    only re-recording them (zoo: ``--force``) or importing them again repairs them. Splits and
    their caches are derived from the sources: a plain build composes whatever is wrong again."""
    found = sources.get(source)
    comp = sources.composition(name, found)
    try:
        plan = found.recorded(comp, sizes)
        damaged: list[str | None] = [sid for sid in (plan.recipe.offline_source, plan.recipe.expert_source)
                                     if any(sid in p for p in problems)]  # by id, or by a path holding it
    except (DatasetError, ValueError):  # the import's own record is unreadable
        plan, damaged = None, [None]
    return found.repair(comp, sizes, plan, damaged)
