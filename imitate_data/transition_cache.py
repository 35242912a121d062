"""The transition cache of a Minari dataset: its episodes flattened once into transition arrays
(``flatten``, the only per-episode pass over the HDF5 data), stored as ``.npy`` files beside the
Minari data with a manifest, stamped once verified, and memory-mapped on every load after a
check that costs a few ``stat`` calls.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path

import numpy as np

from imitate_data.episode import EPISODE_KEYS, content_digest, episode_digest
from imitate_data.errors import DatasetError
from imitate_data.files import atomic_write_text, available_memory, format_bytes, sha256_file, staging_dir, writing
from imitate_data.packed import FLOAT_KEYS, split_rows
from imitate_data.storage import dataset_path, episode_groups, read_metadata, verify_hint

CACHE_DIR = "transitions"
CACHE_FORMAT = 2
CACHE_FILES = ("transitions", "terminals", "timeouts", "is_expert", "episode_starts", "initial_observations")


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
                                   f"({', '.join(EPISODE_KEYS)}): the Minari data is damaged. {verify_hint(metadata)}")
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
        raise DatasetError(f"{dataset_id}: {where}: the Minari data is damaged. {verify_hint(metadata)}")
    return out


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
    return f"The cache is derived data: {verify_hint(read_metadata(dataset_id, root))}"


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
