"""Checkpoints that refuse what is not theirs: hashed, tied to their dataset, never overwritten
unasked.

A checkpoint is the ``torch.save`` of a plain dict (loaded with ``weights_only=True``) that
holds, besides the run's state, ``sha256``: a digest of everything else in it (every tensor's
dtype, shape and bytes, every number and string, in a fixed order), and ``dataset``: the name,
source, sizes and content checksums of the data it was trained on. Loading checks, in order:
the zip container's CRCs, that torch can read it, the digest, then that the dataset matches
(``train`` also checks the run's options). A checkpoint without these fields (written before
they existed, or with them removed) cannot be checked, and is refused.
"""
from __future__ import annotations

import hashlib
import shutil
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, is_dataclass
from pathlib import Path

import torch

from imitate_data.files import TensorFileError, check_folder, file_lock, load_tensors

FORMAT = 2
# What a checkpoint must hold to be checked and resumed: the run's identity (what ``train``
# compares with its arguments), its state, and the integrity fields of ``with_integrity``.
IDENTITY = ("name", "config", "seed", "precision", "compile", "step")
STATE = ("algorithm", "generator", "torch_rng", "history")
INTEGRITY = ("format", "dataset", "sha256")
LOCK = ".lock"  # in the run folder: held by the process that trains into it
# Left by a killed write: files.atomic_file's ".<name>.<random>.tmp", and the "log.csv.tmp" and
# "curve.tmp.png" of the versions before it (a run folder may hold what an older version left).
STALE_PATTERNS = (".*.tmp", "*.csv.tmp", "*.tmp.png")


class CheckpointError(ValueError):
    """A checkpoint that is damaged, from another run or dataset, or in the way of a new run."""


def _feed(digest, obj) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        digest.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, dict):
        digest.update(f"D{len(obj)}".encode())
        for key in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _feed(digest, key)
            _feed(digest, obj[key])
    elif isinstance(obj, (list, tuple)):
        digest.update(f"{type(obj).__name__[0]}{len(obj)}".encode())
        for item in obj:
            _feed(digest, item)
    elif obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        digest.update(f"{type(obj).__name__}:{obj!r};".encode())
    else:  # torch.load(weights_only=True) gives nothing else; refuse rather than hash a repr
        raise TypeError(f"cannot hash a {type(obj).__name__} in a checkpoint")


def state_digest(state: dict) -> str:
    """sha256 of ``state`` without its ``sha256`` entry."""
    digest = hashlib.sha256()
    _feed(digest, {k: v for k, v in state.items() if k != "sha256"})
    return digest.hexdigest()


def dataset_identity(dataset) -> dict:
    """What a run was trained on: name, source, sizes, and the content checksums of the data
    (the offline split's, and the sources' that fix the expert split)."""
    metadata = getattr(dataset, "metadata", None) or {}
    sizes = getattr(dataset, "sizes", None)
    return {"name": str(getattr(dataset, "name", None)), "source": str(metadata.get("imitate_data", {}).get("source", "zoo")),
            "sizes": asdict(sizes) if is_dataclass(sizes) else None,
            "content_sha256": metadata.get("content_sha256"),
            "sources": metadata.get("imitate_data", {}).get("sources")}


def with_integrity(state: dict, dataset) -> dict:
    """``state`` plus its ``format``, ``dataset`` and ``sha256`` entries, ready to save."""
    state = {**state, "format": FORMAT, "dataset": dataset_identity(dataset)}
    state["sha256"] = state_digest(state)
    return state


def _damaged(path: Path, why: str) -> CheckpointError:
    return CheckpointError(f"{path} is damaged ({why}): it cannot be resumed. Start the run again with "
                           "--overwrite (train(..., overwrite=True)), or restore the file from a copy.")


def load(path: Path, device: str = "cpu") -> dict:
    """The state in checkpoint ``path``, after checking its container, its readability and its digest."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"resume=True but there is no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise _damaged(path, "the file is empty: a write was interrupted")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise _damaged(path, f"not a complete torch checkpoint: {e}") from None
    if bad is not None:
        raise _damaged(path, f"the CRC of its record {bad!r} is wrong: its bytes changed after it was written")
    try:
        state = load_tensors(path, map_location=device)
    except TensorFileError as e:
        raise _damaged(path, str(e)) from None
    if not isinstance(state, dict) or "algorithm" not in state:
        raise _damaged(path, "it does not hold a training state")
    missing = [key for key in (*IDENTITY, *STATE, *INTEGRITY) if key not in state]
    if missing:  # nothing says what it was trained on, or that its bytes are the ones saved
        raise CheckpointError(f"{path} lacks {', '.join(missing)}: without its run's identity, dataset and sha256 "
                              "it cannot be checked, so it is not resumed (written by a version before checkpoints "
                              "carried them, or edited). Start the run again with --overwrite "
                              "(train(..., overwrite=True)).")
    if state["sha256"] != state_digest(state):
        raise _damaged(path, "its contents do not match the sha256 it was saved with")
    return state


def check_dataset(path: Path, state: dict, dataset) -> None:
    """Refuse to resume ``state`` (``load``'s: it has a ``dataset``) on data other than it was trained on."""
    recorded, current = state["dataset"], dataset_identity(dataset)
    if not isinstance(recorded, dict) or set(recorded) != set(current):
        raise CheckpointError(f"{path} records its dataset as {recorded!r}, not by {', '.join(current)}: it cannot "
                              "be checked against this run's data, so it is not resumed. Start the run again with "
                              "--overwrite (train(..., overwrite=True)).")
    differs = [key for key in recorded if recorded[key] != current[key]]
    if differs:
        def show(d):
            return ", ".join(f"{k}={d.get(k)}" for k in differs)

        raise CheckpointError(f"{path} was trained on {recorded['name']} ({show(recorded)}), not on this run's "
                              f"{current['name']} ({show(current)}): not resuming it. Resume with the dataset and "
                              "--sizes it was trained on, or start a new run in another --out (or --overwrite).")


@contextmanager
def holding(out: Path) -> Iterator[None]:
    """``out``, a writable run folder, held by this process for the ``with`` block: a second run
    into it (another ``imitate-train``, a sweep task of the same run) is refused while it lasts,
    and a lock left by a killed run is taken over (``imitate_data.files.file_lock``)."""
    check_folder(out, "the run folder (--out)")
    with file_lock(out / LOCK, busy="another run trains into it. Wait for it to end (or stop it), or pass "
                                    "another --out."):
        yield


def check_flags(resume: bool, overwrite: bool) -> None:
    """``resume`` and ``overwrite`` ask for opposite things: one of them, or neither."""
    if resume and overwrite:
        raise CheckpointError("resume and overwrite contradict each other: pass --resume (resume=True) to continue "
                              "the run in --out, or --overwrite (overwrite=True) to replace it.")


def prepare_out(out: Path, resume: bool, overwrite: bool) -> None:
    """Make ``out`` (``holding``'s) ready for a run: without the temporary files of a killed
    write, and never holding an earlier run unless ``resume`` or ``overwrite`` says so (not both)."""
    check_flags(resume, overwrite)
    for pattern in STALE_PATTERNS:
        for stale in out.glob(pattern):
            if stale.is_file():
                stale.unlink(missing_ok=True)
    earlier = [name for name in ("checkpoint.pt", "log.csv") if (out / name).exists()]
    if resume or not earlier:
        return
    if not overwrite:
        raise CheckpointError(f"{out} already holds a run ({', '.join(earlier)}): pass --resume (resume=True) to "
                              "continue it, --overwrite (overwrite=True) to replace it, or another --out.")
    for name in ("checkpoint.pt", "log.csv", "curve.png"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "tensorboard", ignore_errors=True)  # the replaced run's events (train(log="tensorboard"))
