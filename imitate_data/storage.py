"""Minari datasets under a Minari root: ids to paths, locks, metadata, reference scores and
episode reads.

Every dataset is a real Minari 0.5 dataset (``<root>/<id>/data/{metadata.json,
main_data.hdf5}``). Source datasets hold their episodes; the splits of a composition hold
HDF5 external links to the source episodes they contain, so the 1M random transitions are
stored once however many compositions use them, and ``minari.load_dataset`` still reads each
split as an ordinary dataset. Writing them is ``minari_writer``'s; the flat transition arrays
made from them and cached beside them are ``transition_cache``'s.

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
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from imitate_data.episode import EPISODE_KEYS, episode_digest
from imitate_data.errors import DatasetError
from imitate_data.files import check_folder, clear_stale_staging, file_lock
from imitate_data.hdf5_direct import EpisodeReader, Unsupported
from imitate_data.registry import DatasetSizes, sizes_argument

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



def verify_hint(metadata: dict) -> str:
    """The command that names what is damaged in the dataset ``metadata`` describes, and its repair."""
    return f"`imitate-data verify {command_arguments(metadata)}` names what is damaged and the command that repairs it."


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
