"""Minari datasets and their transition caches under a Minari root: ids to paths, reads,
writes, integrity.

Every dataset is a real Minari 0.5 dataset (``<root>/<id>/data/{metadata.json,
main_data.hdf5}``). Source datasets hold their episodes; the splits of a composition hold
HDF5 external links to the source episodes they contain, so the 1M random transitions are
stored once however many compositions use them, and ``minari.load_dataset`` still reads each
split as an ordinary dataset.

Every function that maps a dataset id to files takes the root explicitly (``root=None``: the
current one, ``minari_root()``), so that nothing here needs ``$MINARI_DATASETS_PATH`` changed to
write elsewhere. Writes go through ``files`` (staged and renamed into place; a per-task lock
serialises builders).

Integrity: each episode carries the sha256 of its arrays as an HDF5 attribute, and the
dataset's ``content_sha256`` is the sha256 of its episode digests in order (``episode``). A
composition's checksum is thus computed from its sources without reading their data, and
``verify`` recomputes every digest from the bytes.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol

import gymnasium as gym
import h5py
import numpy as np
from gymnasium.envs.registration import EnvSpec

from imitate_data.episode import EPISODE_KEYS, Episode, content_digest, episode_digest
from imitate_data.errors import DatasetError
from imitate_data.files import (atomic_write_text, available_memory, check_folder, clear_stale_staging, file_lock,
                                format_bytes, sha256_file, staging_dir, writing)
from imitate_data.hdf5_direct import EpisodeReader, Unsupported
from imitate_data.packed import FLOAT_KEYS, split_rows
from imitate_data.registry import DatasetSizes, sizes_argument

CACHE_DIR = "transitions"
CACHE_FORMAT = 2
CACHE_FILES = ("transitions", "terminals", "timeouts", "is_expert", "episode_starts", "initial_observations")

ROOT_ENV = "MINARI_DATASETS_PATH"
_RESOLVED_ROOTS: dict[str, Path] = {}
# A path component of a dataset id: what Minari ids are made of, and nothing that climbs out.
_ID_PART = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*\Z")
_ID_LAST = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*-v[0-9]+\Z")
MAX_ID_LENGTH = 200


def minari_root() -> Path:
    """``$MINARI_DATASETS_PATH`` (an empty value means the default), else Minari's default
    ``~/.minari/datasets``; always absolute. A relative value is resolved against the working
    folder the first time it is seen and keeps that meaning for the life of the process."""
    raw = os.environ.get(ROOT_ENV, "")
    if not raw.strip():
        return Path.home().absolute() / ".minari" / "datasets"
    if raw not in _RESOLVED_ROOTS:
        _RESOLVED_ROOTS[raw] = Path(os.path.abspath(os.path.expanduser(raw)))
    return _RESOLVED_ROOTS[raw]


def _root(root: Path | None) -> Path:
    return minari_root() if root is None else Path(os.path.abspath(os.path.expanduser(root)))


@contextlib.contextmanager
def minari_env(root: Path | None = None) -> Iterator[Path]:
    """``$MINARI_DATASETS_PATH`` set to ``root`` (default: ``minari_root()``, absolute) while Minari's own
    functions run, which read the variable themselves (an empty or relative value breaks them)."""
    root = _root(root)
    old = os.environ.get(ROOT_ENV)
    os.environ[ROOT_ENV] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop(ROOT_ENV, None)
        else:
            os.environ[ROOT_ENV] = old


def check_dataset_id(dataset_id: object) -> str:
    """``dataset_id`` if it is a Minari id that stays inside the root (``namespace/.../name-vN``,
    parts of letters, digits, '-' and '_'), else a ValueError saying what is wrong."""
    if not isinstance(dataset_id, str):
        raise ValueError(f"A dataset id must be a string, not {type(dataset_id).__name__} ({dataset_id!r}).")
    parts = dataset_id.split("/")
    bad = [p for p in parts[:-1] if not _ID_PART.match(p)]
    if len(dataset_id) > MAX_ID_LENGTH or bad or not _ID_LAST.match(parts[-1]):
        raise ValueError(f"Bad dataset id {dataset_id!r}: use NAMESPACE/.../NAME-vN of at most {MAX_ID_LENGTH} "
                         "characters, each part made of letters, digits, '-' and '_' and starting with a letter or "
                         "digit (no '.', '..', '+', spaces or empty parts), e.g. mine/hopper-mix/offline-v0.")
    return dataset_id


def dataset_path(dataset_id: str, root: Path | None = None) -> Path:
    return _root(root) / check_dataset_id(dataset_id)


def exists(dataset_id: str, root: Path | None = None) -> bool:
    return (dataset_path(dataset_id, root) / "data" / "metadata.json").exists()


@contextlib.contextmanager
def building(folder: Path) -> Iterator[None]:
    """Hold the lock of a task's folder under the root (every build of that task takes it) and
    clear what killed builds left there: datasets' and caches' staging folders."""
    with file_lock(folder / ".lock", f"Point {ROOT_ENV} at a writable folder (now {minari_root()})."):
        clear_stale_staging(folder)
        yield


def check_room(folder: Path, need_bytes: int) -> None:
    """A build that writes about ``need_bytes`` into ``folder`` checks this before it starts."""
    check_folder(folder, "the Minari root folder", need_bytes,
                 f"Point {ROOT_ENV} at a folder with more room (now {minari_root()}).")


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


def missing_sources(dataset_id: str, root: Path | None = None) -> list[str]:
    """The sources whose episodes split ``dataset_id`` links to and that are not in this Minari
    root (a split folder copied without them); empty for datasets that hold their own episodes."""
    try:
        recorded = read_metadata(dataset_id, root).get("imitate_data", {})
    except DatasetError:  # a damaged metadata.json is reported where it is read for the data
        return []
    if recorded.get("split") != "offline":  # the expert split holds copies of its episodes
        return []
    sources = recorded.get("sources") or {}
    return [sid for sid in sources if not (dataset_path(sid, root) / "data" / "main_data.hdf5").is_file()]


def command_arguments(metadata: dict) -> str:
    """The ``NAME [--source S] [--sizes ...]`` of the composition a split's metadata records: what
    a printed command needs to name exactly that dataset (a variant's own namespace, an import)."""
    recorded = metadata.get("imitate_data", {})
    try:
        sizes = sizes_argument(DatasetSizes(**recorded.get("sizes", {})))
    except (TypeError, ValueError):  # damaged provenance: the command cannot name the variant
        sizes = " --sizes SIZES"
    source = recorded.get("source")  # recorded by imports only: ours are the default source
    return f"{recorded.get('composition', 'NAME')}{f' --source {source}' if source else ''}{sizes}"


def missing_sources_message(dataset_id: str, missing: list[str], root: Path | None = None) -> str:
    """What to do about ``missing_sources``: copy them too, or export a standalone copy."""
    metadata = read_metadata(dataset_id, root)
    inputs = (" (with the --file or --d4rl-dir it was imported from)"
              if metadata.get("imitate_data", {}).get("source") == "d4rl" else "")
    folders = ", ".join(str(dataset_path(sid, root)) for sid in missing)
    return (f"{dataset_id} links to the episodes of {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
            f"not in the Minari root {_root(root)} (a split holds links to its sources, not their data). Copy the "
            f"source folder{'s' if len(missing) > 1 else ''} too ({folders}), or make a standalone copy with "
            f"`imitate-data export {command_arguments(metadata)} --format minari`{inputs} where the sources are.")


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
                                   f"and is not copied. {_verify_hint(metadata)}")
            f.copy(groups[i], f"episode_{i}")
            f[f"episode_{i}"].attrs["id"] = i  # its index here, not in the dataset it came from
            digests.append(digest)
    return digests, steps


# The metadata that decides results (what the data is, its spaces and environment, the
# reference scores that normalise every score, the recipe and provenance): covered by
# ``metadata_sha256``, checked wherever a dataset is used. Datasets written before this
# checksum existed have none; their scores are still validated and compared with their sources'.
METADATA_CHECKED = ("dataset_id", "total_episodes", "total_steps", "content_sha256", "observation_space",
                    "action_space", "env_spec", "ref_min_score", "ref_max_score", "d4rl_ref_min_score",
                    "d4rl_ref_max_score", "num_episodes_average_score", "ref_min_success_rate",
                    "ref_max_success_rate", "imitate_data")
_REQUIRED = {"content_sha256": str, "total_steps": int, "total_episodes": int}


def metadata_digest(metadata: dict) -> str:
    """sha256 of the ``METADATA_CHECKED`` entries (a deleted entry changes it too)."""
    picked = {key: metadata[key] for key in METADATA_CHECKED if key in metadata}
    return hashlib.sha256(json.dumps(picked, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def metadata_problem(dataset_id: str, metadata: dict) -> str | None:
    """None if the checked metadata matches its ``metadata_sha256`` (or predates it), else why not."""
    recorded = metadata.get("metadata_sha256")
    if recorded is None:
        return None
    if recorded != metadata_digest(metadata):
        return (f"{dataset_id}: metadata.json was edited or damaged (its reference scores, spaces, environment "
                "or recipe no longer match its metadata_sha256)")
    return None


def read_metadata(dataset_id: str, root: Path | None = None) -> dict:
    path = dataset_path(dataset_id, root) / "data" / "metadata.json"
    try:
        metadata = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{dataset_id} is not built ({path} is missing).") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is corrupt ({e}).") from None
    except OSError as e:
        raise DatasetError(f"{path} cannot be read ({e}).") from None
    if not isinstance(metadata, dict):
        raise DatasetError(f"{path} is corrupt: it holds a JSON {type(metadata).__name__}, not an object.")
    for key, kind in _REQUIRED.items():
        value = metadata.get(key)
        if isinstance(value, bool) or not isinstance(value, kind):
            what = "is missing" if key not in metadata else f"is {value!r}, not a {kind.__name__}"
            raise DatasetError(f"{path} is corrupt: {key} {what}.")
    if not isinstance(metadata.get("imitate_data", {}), dict):
        raise DatasetError(f"{path} is corrupt: imitate_data is not an object.")
    return metadata


def reference_scores(metadata: dict, where: str, keys: tuple[str, str] = ("ref_min_score", "ref_max_score"),
                     fix: str = "") -> tuple[float, float]:
    """``metadata``'s (min, max) reference scores, checked: both present, finite, max > min
    (else every normalised score would be infinite, NaN or inverted)."""
    fix = f" {fix}" if fix else ""
    values = []
    for key in keys:
        if key not in metadata:
            raise DatasetError(f"{where}: its metadata has no {key}, which normalises every score.{fix}")
        value = metadata[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DatasetError(f"{where}: {key} is {value!r}, not a finite number.{fix}")
        values.append(float(value))
    if not values[1] > values[0]:
        raise DatasetError(f"{where}: {keys[1]} ({values[1]}) must exceed {keys[0]} ({values[0]}), or normalised "
                           f"scores are infinite or inverted.{fix}")
    return values[0], values[1]


def recorded_success(attrs) -> bool | None:
    """An episode's ``success`` attribute (``Episode.success``) as written; None where it has none."""
    success = attrs.get("success")
    return None if success is None else bool(success)


def episode_attrs(dataset_id: str, root: Path | None = None) -> list[dict]:
    """Per-episode attributes (source, sha256, total_steps, seed) without reading the data."""
    with open_hdf5(dataset_id, root) as f:
        return [dict(f[f"episode_{i}"].attrs) for i in range(len(f))]


@contextlib.contextmanager
def open_hdf5(dataset_id: str, root: Path | None = None) -> Iterator[h5py.File]:
    path = dataset_path(dataset_id, root) / "data" / "main_data.hdf5"
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path} cannot be read ({e}): the file is truncated or corrupt.") from None
    with f:
        yield f


def read_episode(group: h5py.Group) -> dict[str, np.ndarray]:
    """An episode's arrays; Dict observations come back as their flat state (``observation_layout``)."""
    episode = {}
    for key in EPISODE_KEYS:
        item = group[key]
        if isinstance(item, h5py.Group):
            episode[key] = np.concatenate([item[entry][()] for entry in sorted(item)], axis=1)
        else:
            episode[key] = item[()]
    return episode


def structure_problem(dataset_id: str, metadata: dict, root: Path | None = None) -> str | None:
    """Cheap (no episode is read, no link followed): the HDF5 file opens and holds the episodes
    its metadata counts. None: fine."""
    try:
        with open_hdf5(dataset_id, root) as f:
            n = len(f)
    except DatasetError as e:
        return str(e)
    if n != metadata["total_episodes"]:
        return f"{dataset_id}: {n} episodes, metadata says {metadata['total_episodes']}"
    return None


def own_episodes_problem(dataset_id: str, root: Path | None = None) -> str | None:
    """The episodes stored in the file itself (not links to a source) against their sha256: the
    check of a small split such as the expert split. None: fine."""
    try:
        with open_hdf5(dataset_id, root) as f:
            for i in range(len(f)):
                if isinstance(f.get(f"episode_{i}", getlink=True), h5py.ExternalLink):
                    continue
                group = f[f"episode_{i}"]
                episode = read_episode(group)
                if episode_digest(*(episode[key] for key in EPISODE_KEYS)) != group.attrs.get("sha256"):
                    return f"{dataset_id} episode {i}: data does not match its sha256"
    except (DatasetError, KeyError, OSError) as e:
        return f"{dataset_id}: unreadable ({e})"
    return None


class EpisodeGroups:
    """``groups[i]``: the dataset's episode ``i`` (an HDF5 group); ``len(groups)``: how many
    the file holds; ``groups.read(i)``: its arrays and string attributes, read in bulk where the
    file's layout allows (``hdf5_direct``), else through h5py. External links resolve through
    files opened once each (HDF5 would otherwise open and close the target file at every link)."""

    def __init__(self, f: h5py.File, root: Path, dataset_id: str, stack: contextlib.ExitStack):
        self._f, self._root, self._dataset_id, self._stack = f, root, dataset_id, stack
        self._folder = dataset_path(dataset_id, root) / "data"
        self._targets: dict[str, h5py.File] = {}
        self._links: dict[bytes, tuple[bytes, bytes] | None] | None = None  # name -> external (file, path)
        self._readers: dict[int, EpisodeReader | None] = {}  # id of an open file -> its reader

    def __len__(self) -> int:
        return len(self._f)

    def _target(self, i: int) -> tuple[h5py.File, str]:
        """The open file that holds episode ``i`` and the group's path in it."""
        if self._links is None:  # every link at once: one C loop, instead of a lookup per episode
            links: dict[bytes, tuple[bytes, bytes] | None] = {}
            proxy = self._f.id.links
            proxy.iterate(lambda name, info: links.__setitem__(
                name, proxy.get_val(name) if info.type == h5py.h5l.TYPE_EXTERNAL else None), info=True)
            self._links = links
        name = f"episode_{i}"
        if name.encode() not in self._links:
            raise KeyError(f"{self._dataset_id} has no {name}")
        link = self._links[name.encode()]
        if link is None:
            return self._f, f"/{name}"
        filename = link[0].decode()
        if filename not in self._targets:
            path = Path(os.path.normpath(self._folder / filename))
            if not path.is_relative_to(self._root):
                raise DatasetError(f"{self._dataset_id} episode {i} links to {path}, outside the Minari root "
                                   f"{self._root}: the file is corrupt or was not written by imitate-data.")
            if not path.is_file() and path.parent.name == "data":  # a split copied without its sources
                missing = (missing_sources(self._dataset_id, self._root)
                           or [path.parent.parent.relative_to(self._root).as_posix()])
                raise DatasetError(missing_sources_message(self._dataset_id, missing, self._root))
            try:
                self._targets[filename] = self._stack.enter_context(h5py.File(path, "r"))
            except (OSError, ValueError) as e:
                raise DatasetError(f"{self._dataset_id} links to {path}, which cannot be read ({e}).") from None
        return self._targets[filename], link[1].decode()

    def __getitem__(self, i: int) -> h5py.Group:
        f, path = self._target(i)
        return f[path]

    def read(self, i: int, direct: bool = True) -> tuple[dict[str, np.ndarray], dict[str, str | None]]:
        """Episode ``i``'s ``EPISODE_KEYS`` arrays and its ``source`` and ``sha256`` attributes. ``direct``:
        from a memory map (views valid while the ``with`` block of ``episode_groups`` lasts; unchecked, as
        everything read: check the digest); else, or where the layout is not one ``hdf5_direct`` knows,
        through h5py."""
        f, path = self._target(i)
        if direct and path.count("/") == 1:
            if id(f) not in self._readers:
                try:
                    reader = EpisodeReader(Path(f.filename), f, ("source", "sha256"))
                    self._stack.callback(reader.close)
                except (OSError, ValueError):
                    reader = None
                self._readers[id(f)] = reader
            if (reader := self._readers[id(f)]) is not None:
                try:
                    arrays, attrs = reader.episode(path[1:], EPISODE_KEYS)
                    return arrays, {key: attrs.get(key) for key in ("source", "sha256")}
                except Unsupported:
                    pass
        group = f[path]
        return read_episode(group), {key: group.attrs.get(key) for key in ("source", "sha256")}


@contextlib.contextmanager
def episode_groups(dataset_id: str, root: Path | None = None) -> Iterator[EpisodeGroups]:
    """The episodes of ``dataset_id``'s HDF5 file, open for the ``with`` block."""
    with open_hdf5(dataset_id, root) as f, contextlib.ExitStack() as stack:
        yield EpisodeGroups(f, _root(root), dataset_id, stack)


def flatten(dataset_id: str, progress: bool = False, root: Path | None = None) -> dict[str, np.ndarray]:
    """Episodes -> flat transition arrays (the only per-episode pass over the HDF5 data).

    Each episode is read from a memory map of its file (``EpisodeGroups.read``) and checked as it
    is copied: its shapes, its sha256 against its attribute (an episode that disagrees is read
    again through h5py before it is called damaged) and, at the end, all digests against the
    dataset's ``content_sha256`` and the floats for NaN and inf."""
    from imitate_data.progress import progress_bar

    metadata = read_metadata(dataset_id, root)
    n, n_episodes = metadata["total_steps"], metadata["total_episodes"]
    with episode_groups(dataset_id, root) as groups:
        first, _ = groups.read(0)
        obs_dim, act_dim = first["observations"].shape[1], first["actions"].shape[1]
        del first
        # The flat arrays, and the packed block write_cache concatenates from them: checked before
        # they are allocated, since pages of an array too large are refused only when touched.
        need = n * ((2 * obs_dim + act_dim + 1) * 4 * 2 + 3) + n_episodes * (8 + obs_dim * 4)
        if (free := available_memory()) is not None and need > free:
            raise DatasetError(f"{dataset_id}: its transition cache is made in memory and needs about "
                               f"{format_bytes(need)} for {n} transitions, but {format_bytes(free)} are available: "
                               "free memory, or build a smaller variant (--sizes offline_steps=...).")
        out = {
            "observations": np.empty((n, obs_dim), np.float32),
            "next_observations": np.empty((n, obs_dim), np.float32),
            "actions": np.empty((n, act_dim), np.float32),
            "rewards": np.empty(n, np.float32),
            "terminals": np.empty(n, bool),
            "timeouts": np.empty(n, bool),
            "is_expert": np.empty(n, bool),
            "episode_starts": np.empty(n_episodes, np.int64),
            "initial_observations": np.empty((n_episodes, obs_dim), np.float32),
        }
        t = 0
        digests, damaged = [], None
        for i in progress_bar(range(n_episodes), desc=f"flatten {dataset_id}", disable=not progress,
                      leave=False, dynamic_ncols=True):
            episode, attrs = groups.read(i)
            digest = episode_digest(*(episode[key] for key in EPISODE_KEYS))
            if digest != attrs["sha256"]:
                episode, attrs = groups.read(i, direct=False)
                digest = episode_digest(*(episode[key] for key in EPISODE_KEYS))
            digests.append(digest)
            if damaged is None and digest != attrs["sha256"]:
                damaged = i
            obs = episode["observations"]
            steps = len(episode["rewards"])
            if t + steps > n:
                raise DatasetError(f"{dataset_id}: episodes hold more steps than total_steps={n}.")
            shapes = tuple(episode[key].shape for key in EPISODE_KEYS)
            expected = ((steps + 1, obs_dim), (steps, act_dim), (steps,), (steps,), (steps,))
            if shapes != expected:
                raise DatasetError(f"{dataset_id} episode {i}: arrays of shapes {shapes}, expected {expected} "
                                   f"({', '.join(EPISODE_KEYS)}): the Minari data is damaged. {_verify_hint(metadata)}")
            out["observations"][t:t + steps] = obs[:-1]
            out["next_observations"][t:t + steps] = obs[1:]
            out["actions"][t:t + steps] = episode["actions"]
            out["rewards"][t:t + steps] = episode["rewards"]
            out["terminals"][t:t + steps] = episode["terminations"]
            out["timeouts"][t:t + steps] = episode["truncations"]
            out["is_expert"][t:t + steps] = attrs["source"] == "expert"
            out["episode_starts"][i] = t
            out["initial_observations"][i] = obs[0]
            t += steps
            del episode, obs  # views of the memory maps, which close with the files
    if t != n:
        raise DatasetError(f"{dataset_id}: episodes hold {t} steps but total_steps is {n}.")
    for key in ("observations", "next_observations", "actions", "rewards"):
        if not np.isfinite(out[key]).all():
            bad = int(np.flatnonzero(~np.isfinite(out[key]).reshape(n, -1).all(1))[0])
            raise DatasetError(f"{dataset_id}: {key} holds NaN or inf (first at transition {bad}).")
    if damaged is not None or content_digest(digests) != metadata["content_sha256"]:
        where = f"episode {damaged} does not match its sha256" if damaged is not None else \
            "its episodes do not match its content_sha256"
        raise DatasetError(f"{dataset_id}: {where}: the Minari data is damaged. {_verify_hint(metadata)}")
    return out


def _verify_hint(metadata: dict) -> str:
    return f"`imitate-data verify {command_arguments(metadata)}` names what is damaged and the command that repairs it."


def write_cache(dataset_id: str, arrays: dict[str, np.ndarray], root: Path | None = None) -> None:
    """Store flat arrays as ``.npy`` files beside the Minari data, with a manifest naming the
    dataset checksum they were made from and a sha256 per file (and the verified stamp)."""
    content_sha256 = read_metadata(dataset_id, root)["content_sha256"]
    n = len(arrays["rewards"])
    # The float fields share one row-major block (``packed``: a random 256-batch costs 28 us
    # instead of 67 us on 1.1M transitions here).
    block = np.concatenate([arrays[k].reshape(n, -1) for k in FLOAT_KEYS], axis=1, dtype=np.float32)
    contents = {"transitions": block, **{k: arrays[k] for k in CACHE_FILES[1:]}}
    final = dataset_path(dataset_id, root) / CACHE_DIR
    with writing(final, "the transition cache"), staging_dir(final) as tmp:
        files = {}
        for key, array in contents.items():
            np.save(tmp / f"{key}.npy", array)
            files[key] = {"shape": list(array.shape), "dtype": str(array.dtype),
                          "sha256": sha256_file(tmp / f"{key}.npy")}
        manifest = {"format": CACHE_FORMAT, "content_sha256": content_sha256, "files": files}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    # Hashed as they were written (under the builder's lock): stamp them as verified.
    text = (final / "manifest.json").read_text()
    _record_verified(final, _stamp(final, text, [f"{key}.npy" for key in files]))


# --- integrity of the transition cache on load -----------------------------------------------
# Hashing the cache at every load would cost about as much as reading it (a 1.2M-transition
# Hopper cache is 125 MB, Ant's 1 GB); instead each file's sha256 is checked once and a stamp
# records the (inode, size, mtime, ctime) it had then. Any write to a file, a copy, or an
# mtime set back by hand changes the key (ctime cannot be set), and the next load hashes the
# files again. See benchmarks/bench_load.py for both costs.
STAMP_FILE = "verified.json"
_VERIFIED: dict[str, dict] = {}  # cache folder -> stamp, checked in this process (read-only roots)


def _file_key(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def _stamp(folder: Path, manifest_text: str, names: list[str]) -> dict:
    return {"manifest_sha256": hashlib.sha256(manifest_text.encode()).hexdigest(),
            "files": {name: _file_key(folder / name) for name in names}}


def _record_verified(folder: Path, stamp: dict) -> None:
    _VERIFIED[str(folder)] = stamp
    # Best effort: a read-only root keeps the check in this process only.
    with contextlib.suppress(OSError, DatasetError):
        atomic_write_text(folder / STAMP_FILE, json.dumps(stamp))


def _read_manifest(folder: Path) -> tuple[dict | None, str | None, str]:
    """(manifest, problem, text): the manifest if it is well formed, else the problem."""
    try:
        text = (folder / "manifest.json").read_text()
        manifest = json.loads(text)
        files = manifest["files"]
        for key in CACHE_FILES:
            spec = files[key]
            np.dtype(spec["dtype"])
            if not all(isinstance(d, int) for d in spec["shape"]) or not isinstance(spec["sha256"], str):
                raise TypeError(f"the entry of {key} is malformed")
        if set(files) != set(CACHE_FILES):
            raise KeyError(sorted(set(files) ^ set(CACHE_FILES)))
    except FileNotFoundError:
        return None, "missing", ""
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        return None, f"manifest.json is corrupt ({type(e).__name__}: {e})", ""
    return manifest, None, text


def cache_status(dataset_id: str, check_files: bool = True, root: Path | None = None) -> str | None:
    """None if the cache matches the dataset, else why not. ``check_files``: also check the
    files' sha256 (once; then only their stat key, see ``STAMP_FILE``)."""
    folder = dataset_path(dataset_id, root) / CACHE_DIR
    manifest, problem, text = _read_manifest(folder)
    if problem is not None:
        return problem
    return _cache_problem(dataset_id, folder, manifest, text, check_files, root)


def _cache_problem(dataset_id: str, folder: Path, manifest: dict, text: str, check_files: bool,
                   root: Path | None) -> str | None:
    if manifest.get("format") != CACHE_FORMAT:
        return f"cache format {manifest.get('format')} != {CACHE_FORMAT}"
    if manifest.get("content_sha256") != read_metadata(dataset_id, root)["content_sha256"]:
        return "made from other data (checksum differs)"
    for key, spec in manifest["files"].items():
        path = folder / f"{key}.npy"
        if not path.is_file():
            return f"{path.name} is missing"
        expected = np.dtype(spec["dtype"]).itemsize * int(np.prod(spec["shape"]))
        if path.stat().st_size < expected:
            return f"{path.name} is truncated ({path.stat().st_size} < {expected} bytes)"
    if not check_files:
        return None
    names = [f"{key}.npy" for key in CACHE_FILES]
    current = _stamp(folder, text, names)
    if _VERIFIED.get(str(folder)) == current:
        return None
    try:
        recorded = json.loads((folder / STAMP_FILE).read_text())
    except (OSError, ValueError):
        recorded = None
    if recorded == current:
        _VERIFIED[str(folder)] = current
        return None
    for key, spec in manifest["files"].items():
        if sha256_file(folder / f"{key}.npy") != spec["sha256"]:
            return f"{key}.npy does not match its sha256 (damaged or edited since it was written)"
    if _stamp(folder, text, names) == current:  # unchanged while it was hashed
        _record_verified(folder, current)
    return None


def cache_fix(dataset_id: str, root: Path | None = None) -> str:
    """How to remake a damaged cache: it is derived from the (verified) Minari files."""
    return f"The cache is derived data: {_verify_hint(read_metadata(dataset_id, root))}"


def load_cache(dataset_id: str, root: Path | None = None) -> dict[str, np.ndarray]:
    """Memory-map the cache, after checking it (``cache_status``; cheap once verified)."""
    folder = dataset_path(dataset_id, root) / CACHE_DIR
    manifest, problem, text = _read_manifest(folder)
    if problem is None:
        problem = _cache_problem(dataset_id, folder, manifest, text, True, root)
    if problem is not None:
        raise DatasetError(f"{dataset_id} transition cache: {problem}. {cache_fix(dataset_id, root)}")
    specs = manifest["files"]
    try:
        # Plain ndarray views of the maps: indexing a np.memmap subclass costs more per batch.
        arrays = {key: np.load(folder / f"{key}.npy", mmap_mode="r").view(np.ndarray) for key in CACHE_FILES}
    except Exception as e:  # noqa: BLE001 - a damaged .npy header raises ValueError, SyntaxError, TokenError...
        raise DatasetError(f"{folder} is corrupt ({type(e).__name__}: {e}). {cache_fix(dataset_id, root)}") from None
    for key, array in arrays.items():
        if list(array.shape) != list(specs[key]["shape"]) or str(array.dtype) != specs[key]["dtype"]:
            raise DatasetError(f"{folder / key}.npy holds {array.dtype} {array.shape}, its manifest says "
                               f"{specs[key]['dtype']} {tuple(specs[key]['shape'])}. {cache_fix(dataset_id, root)}")
    block = arrays.pop("transitions")
    obs_dim = arrays["initial_observations"].shape[1]
    return {**arrays, **split_rows(block, obs_dim, block.shape[1] - 2 * obs_dim - 1)}


def verify_cache_files(dataset_id: str, root: Path | None = None) -> list[str]:
    """Hash every cache file against its manifest (whatever the stamp says); returns the problems found."""
    folder = dataset_path(dataset_id, root) / CACHE_DIR
    status = cache_status(dataset_id, False, root)
    if status is not None:
        return [f"transition cache: {status}"]
    manifest = json.loads((folder / "manifest.json").read_text())
    return [f"transition cache: {key}.npy does not match its sha256"
            for key, spec in manifest["files"].items() if sha256_file(folder / f"{key}.npy") != spec["sha256"]]
