"""Writing Minari datasets: own episodes, links to the episodes of datasets already in the root,
or checked copies of another dataset's episodes, with the spaces they are stored in.

Every write is atomic (``files.writing``: staged and renamed into place) and records the
dataset's ``content_sha256`` and ``metadata_sha256`` (``storage``), which every read checks.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import gymnasium as gym
import h5py
import numpy as np
from gymnasium.envs.registration import EnvSpec

from imitate_data.episode import EPISODE_KEYS, Episode, content_digest, episode_digest
from imitate_data.errors import DatasetError
from imitate_data.files import staging_dir, writing
from imitate_data.storage import dataset_path, episode_groups, metadata_digest, read_metadata, verify_hint


@dataclass(frozen=True)
class EpisodeLink:
    """An episode of a composition that lives in a source dataset."""

    source_id: str
    index: int
    steps: int
    sha256: str


class EnvLike(Protocol):
    """What writing a Minari dataset needs of an environment: a ``gym.Env``, or ``EnvSpaces``."""

    observation_space: gym.Space
    action_space: gym.Space
    spec: EnvSpec | None


@dataclass(frozen=True)
class EnvSpaces:
    """The spaces and spec of an environment without making it: the Adroit environments need
    gymnasium-robotics and FrankaKitchen-v1 cannot be made at all with current mujoco, yet their
    data must still import."""

    observation_space: gym.Space
    action_space: gym.Space
    spec: EnvSpec | None


def spaces_of(dataset_id: str, root: Path | None = None) -> EnvSpaces:
    """The spaces and environment spec recorded in a Minari dataset's metadata."""
    from minari.serialization import deserialize_space

    meta = read_metadata(dataset_id, root)
    try:  # parsing imports nothing: the spec is only ever made through envs.make_env
        spec = EnvSpec.from_json(meta["env_spec"]) if "env_spec" in meta else None
        return EnvSpaces(deserialize_space(meta["observation_space"]), deserialize_space(meta["action_space"]), spec)
    except Exception as e:  # noqa: BLE001 - json, EnvSpec and Minari's deserialisers raise several kinds
        raise DatasetError(f"{dataset_id}: the spaces or env_spec in its metadata.json cannot be read "
                           f"({type(e).__name__}: {e}).") from None


def stored_space(space: gym.Space) -> gym.Space:
    """``space`` as the data is stored: a floating ``Box`` becomes float32, the dtype of every
    observation and action written here (MuJoCo declares float64 observations), in a ``Dict`` too."""
    if isinstance(space, gym.spaces.Dict):
        return gym.spaces.Dict({key: stored_space(sub) for key, sub in space.spaces.items()})
    if isinstance(space, gym.spaces.Box) and np.issubdtype(space.dtype, np.floating) and space.dtype != np.float32:
        return gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), space.shape, np.float32)
    return space


def observation_layout(space: gym.Space) -> dict[str, list[int]] | None:
    """Where each entry of a ``Dict`` of flat boxes lies in its flat state, ``{key: [start, stop]}``
    (None for any other space). The flat state is ``gymnasium.spaces.flatten``'s: the entries side
    by side in the Dict's key order, which Gymnasium sorts and HDF5 lists groups in, so that a
    Dict episode is read back flat (``read_episode``) in the same order."""
    if not isinstance(space, gym.spaces.Dict):
        return None
    keys = list(space.spaces)
    if keys != sorted(keys) or not all(isinstance(sub, gym.spaces.Box) and len(sub.shape) == 1
                                       for sub in space.spaces.values()):
        raise DatasetError(f"Dict observations are stored only as flat boxes in sorted key order, not {space}.")
    layout, start = {}, 0
    for key in keys:
        layout[key] = [start, start + space[key].shape[0]]
        start += space[key].shape[0]
    return layout



def write_minari_dataset(dataset_id: str, env: EnvLike, metadata: dict,
                         episodes: list[Episode] | None = None, sources: list[str] | None = None,
                         links: list[EpisodeLink] | None = None, copy_of: str | None = None,
                         root: Path | None = None) -> None:
    """Write a Minari dataset atomically: own ``episodes`` (tagged by ``sources``, e.g.
    'random'/'expert'), ``links`` to episodes of datasets that already exist (in the same root), or
    a copy of every episode of dataset ``copy_of`` (of the current root; ``copy_episodes``)."""
    from minari import __version__ as minari_version
    from minari.dataset.minari_storage import MinariStorage

    final = dataset_path(dataset_id, root)
    with writing(final, "dataset"), staging_dir(final) as tmp:
        data = tmp / "data"
        storage = MinariStorage.new(data, observation_space=stored_space(env.observation_space),
                                    action_space=stored_space(env.action_space), env_spec=env.spec)
        digests: list[str] = []
        layout = observation_layout(env.observation_space)
        with h5py.File(data / "main_data.hdf5", "w", track_order=True) as f:
            if episodes is not None:
                for i, (episode, source) in enumerate(zip(episodes, sources, strict=True)):
                    group = f.create_group(f"episode_{i}")
                    for key in EPISODE_KEYS:
                        if key == "observations" and layout is not None:  # flat in memory, a Dict on disk
                            entries = group.create_group(key)
                            for entry, (start, stop) in layout.items():
                                entries.create_dataset(entry, data=episode.observations[:, start:stop])
                        else:
                            group.create_dataset(key, data=getattr(episode, key))
                    group.create_group("infos")  # Minari gives infos=None without it
                    sha = episode_digest(*(getattr(episode, key) for key in EPISODE_KEYS))
                    group.attrs.update({"id": i, "seed": episode.seed, "total_steps": len(episode),
                                        "source": source, "sha256": sha})
                    if episode.success is not None:
                        group.attrs["success"] = episode.success
                    digests.append(sha)
                total_steps = sum(len(e) for e in episodes)
            elif copy_of is not None:
                digests, total_steps = copy_episodes(copy_of, f)
            else:
                for i, link in enumerate(links):
                    target = os.path.relpath(dataset_path(link.source_id, root) / "data" / "main_data.hdf5",
                                             final / "data")
                    f[f"episode_{i}"] = h5py.ExternalLink(target, f"/episode_{link.index}")
                    digests.append(link.sha256)
                total_steps = sum(link.steps for link in links)
        storage.update_metadata({
            **metadata, "dataset_id": dataset_id, "total_episodes": len(digests),
            "total_steps": int(total_steps), "minari_version": minari_version,
            "content_sha256": content_digest(digests),
        })
        storage.update_metadata({"dataset_size": storage.get_size()})
        written = json.loads((data / "metadata.json").read_text())  # the values as JSON gives them back
        storage.update_metadata({"metadata_sha256": metadata_digest(written)})


def copy_episodes(dataset_id: str, f: h5py.File) -> tuple[list[str], int]:
    """Every episode of ``dataset_id`` (through its links) copied into ``f`` as ``episode_<i>``,
    each checked against its sha256 first (read as ``flatten`` reads it), so that damaged data is
    refused rather than given a new digest; returns (digests, steps). HDF5 copies each group in one
    call (datasets, ``infos`` and attributes), about four times faster than reading every array
    into Python and writing it back."""
    metadata = read_metadata(dataset_id)
    digests, steps = [], 0
    with episode_groups(dataset_id) as groups:
        for i in range(len(groups)):
            arrays, attrs = groups.read(i)
            digest = episode_digest(*(arrays[key] for key in EPISODE_KEYS))
            if digest != attrs["sha256"]:
                arrays, attrs = groups.read(i, direct=False)
                digest = episode_digest(*(arrays[key] for key in EPISODE_KEYS))
            steps += len(arrays["rewards"])
            del arrays  # views of the memory maps, which close with the files
            if digest != attrs["sha256"]:
                raise DatasetError(f"{dataset_id} episode {i} does not match its sha256: the Minari data is damaged, "
                                   f"and is not copied. {verify_hint(metadata)}")
            f.copy(groups[i], f"episode_{i}")
            f[f"episode_{i}"].attrs["id"] = i  # its index here, not in the dataset it came from
            digests.append(digest)
    return digests, steps
