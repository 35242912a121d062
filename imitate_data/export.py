"""Write datasets in other layouts: one HDF5 per split in D4RL's flat layout, or one standalone
Minari dataset per split."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from imitate_data import minari_writer, storage
from imitate_data.dataset import ImitationDataset
from imitate_data.files import atomic_file, check_folder, clear_stale_files
from imitate_data.registry import VERSION

# Keys Minari and minari_writer.write_minari_dataset fill in themselves for the new dataset.
_MINARI_MANAGED = ("observation_space", "action_space", "env_spec", "eval_env_spec", "dataset_id", "total_episodes",
                   "total_steps", "minari_version", "dataset_size", "data_format", "jpeg_encoding", "content_sha256",
                   "metadata_sha256")


def export_d4rl(dataset: ImitationDataset, out_dir: Path) -> list[Path]:
    """``<out_dir>/<name>-<split>.hdf5`` with D4RL's keys (observations, actions, rewards,
    terminals, timeouts), ``next_observations`` as in D4RL's later files, and the provenance
    flag as ``infos/is_expert``; episodes stay consecutive, as ``qlearning_dataset`` expects.
    ``timeouts`` follow D4RL's convention (never true where ``terminals`` is; see
    ``Transitions.d4rl_timeouts``); the Minari splits keep Gymnasium's flags as recorded."""
    splits = (("offline", dataset.offline), ("expert", dataset.expert))
    need = sum(_d4rl_bytes(t) for _, t in splits)
    out_dir = check_folder(Path(out_dir).expanduser(), "the export folder", need)
    written = []
    for split, transitions in splits:
        path = out_dir / f"{dataset.name}-{split}.hdf5"
        clear_stale_files(path)  # left by a killed export
        with atomic_file(path, "the export") as tmp, h5py.File(tmp, "w") as f:
            for key in ("observations", "actions", "next_observations", "rewards", "terminals"):
                f.create_dataset(key, data=np.asarray(getattr(transitions, key)))
            f.create_dataset("timeouts", data=transitions.d4rl_timeouts())  # terminal wins, as in D4RL
            f.create_dataset("infos/is_expert", data=np.asarray(transitions.is_expert))
            f.attrs["imitate_data_metadata"] = json.dumps(
                {k: v for k, v in dataset.metadata.items() if k not in ("observation_space", "action_space")},
                default=list)
            f.attrs["minari_id"] = dataset.minari_ids[split]
        written.append(path)
    return written


def _d4rl_bytes(transitions) -> int:
    """About what one split takes in D4RL's layout (its arrays; HDF5 adds little)."""
    return sum(np.asarray(getattr(transitions, key)[:1]).nbytes * len(transitions)
               for key in ("observations", "actions", "next_observations", "rewards", "terminals", "timeouts",
                           "is_expert"))


def default_minari_ids(dataset: ImitationDataset) -> dict[str, str]:
    """``<namespace>-export/<task>/<offline>-<expert>/<split>-v0``: beside the splits, never on them."""
    return {split: sid.replace("/", "-export/", 1) for split, sid in dataset.minari_ids.items()}


def export_minari(dataset: ImitationDataset, prefix: str | None = None, root: Path | None = None) -> list[str]:
    """Each split as a standalone Minari dataset ``<prefix>/<split>-v0`` (default
    ``default_minari_ids``) in the Minari root ``root`` (default: the current one). Episodes are
    copied out of the sources, not linked, so the datasets can be moved or shared and read by
    Minari, d3rlpy or torchrl alone; metadata (reference scores, provenance) comes along."""
    if prefix is not None and not isinstance(prefix, str):
        raise ValueError(f"prefix must be a string such as 'mine/hopper-mix', not {prefix!r}.")
    if prefix is not None and "+" in prefix:
        raise ValueError(f"prefix {prefix!r}: Minari ids may not contain '+'; use '-' or '_'.")
    ids = default_minari_ids(dataset) if prefix is None else {s: f"{prefix}/{s}-v{VERSION}" for s in dataset.minari_ids}
    for sid in ids.values():  # the prefix becomes folders under the root: nothing may climb out of it
        try:
            storage.check_dataset_id(sid)
        except ValueError as e:
            raise ValueError(f"prefix {prefix!r} gives {e}") from None
    if root is not None:
        root = check_folder(Path(root).expanduser(), "the Minari root to export to")
    for split, sid in dataset.minari_ids.items():
        spaces = minari_writer.spaces_of(sid)
        metadata = {k: v for k, v in storage.read_metadata(sid).items() if k not in _MINARI_MANAGED}
        for key in ("author", "author_email"):  # Minari stores sets, which JSON gives back as lists
            if isinstance(metadata.get(key), (list, tuple)):
                metadata[key] = set(metadata[key])
        metadata["imitate_data"] = {**metadata.get("imitate_data", {}), "kind": "export", "exported_from": sid}
        minari_writer.write_minari_dataset(ids[split], spaces, metadata, copy_of=sid, root=root)
    return [ids[split] for split in dataset.minari_ids]
