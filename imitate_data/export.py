"""Write datasets in other layouts: one HDF5 per split in D4RL's flat layout, or one standalone
Minari dataset per split."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from imitate_data import importers, storage
from imitate_data.collect import Episode
from imitate_data.dataset import ImitationDataset
from imitate_data.registry import VERSION

# Keys Minari and storage.write_minari_dataset fill in themselves for the new dataset.
_MINARI_MANAGED = ("observation_space", "action_space", "env_spec", "eval_env_spec", "dataset_id", "total_episodes",
                   "total_steps", "minari_version", "dataset_size", "data_format", "jpeg_encoding", "content_sha256")


def export_d4rl(dataset: ImitationDataset, out_dir: Path) -> list[Path]:
    """``<out_dir>/<name>-<split>.hdf5`` with D4RL's keys (observations, actions, rewards,
    terminals, timeouts), ``next_observations`` as in D4RL's later files, and the provenance
    flag as ``infos/is_expert``; episodes stay consecutive, as ``qlearning_dataset`` expects."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for split, transitions in (("offline", dataset.offline), ("expert", dataset.expert)):
        path = out_dir / f"{dataset.name}-{split}.hdf5"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=out_dir)
        os.close(fd)
        try:
            with h5py.File(tmp, "w") as f:
                for key in ("observations", "actions", "next_observations", "rewards", "terminals", "timeouts"):
                    f.create_dataset(key, data=np.asarray(getattr(transitions, key)))
                f.create_dataset("infos/is_expert", data=np.asarray(transitions.is_expert))
                f.attrs["imitate_data_metadata"] = json.dumps(
                    {k: v for k, v in dataset.metadata.items() if k not in ("observation_space", "action_space")},
                    default=list)
                f.attrs["minari_id"] = dataset.minari_ids[split]
            os.replace(tmp, path)
        finally:
            Path(tmp).unlink(missing_ok=True)
        written.append(path)
    return written


def default_minari_ids(dataset: ImitationDataset) -> dict[str, str]:
    """``<namespace>-export/<task>/<offline>-<expert>/<split>-v0``: beside the splits, never on them."""
    return {split: sid.replace("/", "-export/", 1) for split, sid in dataset.minari_ids.items()}


@contextlib.contextmanager
def _minari_root(root: Path | None) -> Iterator[None]:
    """storage resolves every dataset path from MINARI_DATASETS_PATH at each call: point it at
    ``root`` while writing (one thread; the variable is restored afterwards)."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).expanduser().resolve())
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def export_minari(dataset: ImitationDataset, prefix: str | None = None, root: Path | None = None) -> list[str]:
    """Each split as a standalone Minari dataset ``<prefix>/<split>-v0`` (default
    ``default_minari_ids``) in the Minari root ``root`` (default: the current one). Episodes are
    copied out of the sources, not linked, so the datasets can be moved or shared and read by
    Minari, d3rlpy or torchrl alone; metadata (reference scores, provenance) comes along."""
    if prefix is not None and "+" in prefix:
        raise ValueError(f"prefix {prefix!r}: Minari ids may not contain '+'; use '-' or '_'.")
    ids = default_minari_ids(dataset) if prefix is None else {s: f"{prefix}/{s}-v{VERSION}" for s in dataset.minari_ids}
    for split, sid in dataset.minari_ids.items():
        spaces = importers.spaces_of(sid)
        metadata = {k: v for k, v in storage.read_metadata(sid).items() if k not in _MINARI_MANAGED}
        metadata["imitate_data"] = {**metadata.get("imitate_data", {}), "kind": "export", "exported_from": sid}
        episodes, sources = [], []
        with storage.episode_groups(sid) as groups:  # follows the external links into the sources
            for i in range(len(groups)):
                episode = groups[i]
                episodes.append(Episode(**storage.read_episode(episode), seed=int(episode.attrs["seed"])))
                sources.append(str(episode.attrs["source"]))
        with _minari_root(root):
            storage.write_minari_dataset(ids[split], spaces, metadata, episodes=episodes, sources=sources)
    return [ids[split] for split in dataset.minari_ids]
