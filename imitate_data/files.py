"""Writing files so that nothing half-written is ever read: the one home of atomic writes,
staging folders, locks, hashing and the clear errors of a write that fails; and of what the
machine has (disk, cores, memory), which bounds what an option may ask for.

A file is written into a hidden temporary sibling (``.<name>.<random>.tmp``), flushed to disk
and renamed over its final path; a folder is written into a hidden sibling folder
(``.tmp-<name>-<pid>-<random>``) and renamed into place. A kill leaves only hidden files, which
the next writer clears. Every ``OSError`` of a write becomes a ``StorageError`` naming the path
and what it needs (free space, write access, a folder).
"""
from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import glob
import hashlib
import json
import os
import pickle
import shlex
import shutil
import socket
import tempfile
import threading
import uuid
from pathlib import Path
from typing import Iterator

import torch

from imitate_data.errors import FolderInUse, StorageError

_NOT_WRITABLE = {errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied",
                 errno.EPERM: "operation not permitted"}


def storage_error(path: Path, e: OSError, what: str = "", fix: str = "") -> StorageError:
    """An OSError met while writing ``path`` as one message naming the path and what is needed."""
    what = f"{what} " if what else ""
    if e.errno == errno.ENOSPC or e.errno == getattr(errno, "EDQUOT", -1):
        need = "free space on that disk (or a quota raise)"
    elif e.errno in _NOT_WRITABLE:
        need = f"write access ({_NOT_WRITABLE[e.errno]})"
    elif e.errno in (errno.ENOTDIR, errno.EEXIST):
        need = "a folder there, but a file is in the way"
    else:
        need = f"a writable folder ({e.strerror or e})"
    return StorageError(f"Cannot write {what}{path}: it needs {need}.{' ' + fix if fix else ''}")


@contextlib.contextmanager
def writing(path: Path, what: str = "", fix: str = "") -> Iterator[None]:
    """Turn the OSErrors of a write under ``path`` (full disk, read-only, not a folder) into a ``StorageError``."""
    try:
        yield
    except StorageError:
        raise
    except OSError as e:
        if e.errno is None:
            raise
        raise storage_error(Path(getattr(e, "filename", None) or path), e, what, fix) from e


def file_mode() -> int:
    """The mode the umask gives a new file (0o666 & ~umask): what ``open`` would create."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def check_folder(path: Path, what: str, need_bytes: int = 0, fix: str = "") -> Path:
    """Create ``path`` if needed and check that it is a writable folder with ``need_bytes`` free;
    else a ``StorageError`` naming the path and what is needed."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StorageError(f"{what} {path} is a file, not a folder: name a folder (it is created if missing)."
                           + (f" {fix}" if fix else ""))
    with writing(path, what, fix):
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    if need_bytes:
        free = shutil.disk_usage(path).free
        if free < need_bytes:
            raise StorageError(f"{what} {path} has {free / 1e6:,.1f} MB free, but this needs about "
                               f"{need_bytes / 1e6:,.1f} MB: free space there, or write elsewhere."
                               + (f" {fix}" if fix else ""))
    return path


@contextlib.contextmanager
def atomic_file(path: Path, what: str = "", fix: str = "") -> Iterator[Path]:
    """A temporary sibling of ``path`` to write (by name: h5py, torch and matplotlib open it
    themselves); on success it is flushed to disk, given the mode the umask gives new files (not
    mkstemp's 0600: shipped checkpoints and results are read by other users) and renamed over
    ``path``; on any failure it is removed."""
    path = Path(path)
    with writing(path, what, fix):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            yield Path(tmp)
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.chmod(tmp, file_mode())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def clear_stale_files(path: Path) -> None:
    """Remove the temporary siblings of ``path`` that killed writes of ``atomic_file`` left."""
    path = Path(path)
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        stale.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str, what: str = "") -> None:
    """``path`` holds ``text`` (UTF-8), or is as it was: never half of it."""
    with atomic_file(path, what) as tmp:
        tmp.write_text(text)


class TensorFileError(ValueError):
    """A file ``load_tensors`` refused: its message is ours, since torch's advises loading it with
    ``weights_only=False``, which would run whatever code the file holds."""


def load_tensors(path: Path, map_location: str = "cpu") -> object:
    """``torch.load(path, weights_only=True)``: tensors, containers and plain values only, never
    code. A file torch refuses or cannot read raises a ``TensorFileError`` saying why in words of
    ours (callers add the file and its fix)."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:  # what torch's weights-only reader raises for anything else than tensors
        raise TensorFileError("torch's weights-only reader refused it: it holds Python objects other than tensors "
                              "and plain values, or its pickle is damaged (nothing in it was run)") from None
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for damaged files
        why = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise TensorFileError(f"torch cannot read it ({type(e).__name__}"
                              f"{': ' + why if why and 'weights_only' not in why else ''})") from None


def atomic_torch_save(obj: object, path: Path) -> None:
    """``torch.save(obj)`` to ``path`` through ``atomic_file`` (a killed save leaves the old file)."""
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)


_HELD: set[tuple[str, int]] = set()  # (lock file, thread) of the locks this process holds


@contextlib.contextmanager
def file_lock(path: Path, fix: str = "", busy: str | None = None) -> Iterator[None]:
    """An exclusive ``flock`` on ``path``, which records its holder (pid, host, since when) while
    it holds it. ``busy`` None: the second holder waits, then finds the work done (builds); else
    it is refused at once with a ``FolderInUse`` naming the holder and saying ``busy`` (runs).
    The kernel drops the lock of a process that dies, so the file a killed holder left never
    blocks anyone. The thread that holds the lock passes through again (a sweep task holds its
    run folder and trains into it). ``fix``: what to do when the lock cannot be created there."""
    key = (os.path.realpath(path), threading.get_ident())
    if key in _HELD:
        yield
        return
    with writing(path.parent, "the lock of", fix):
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(path, "a+")
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if busy is None else fcntl.LOCK_NB))
        except BlockingIOError:
            handle.seek(0)
            raise FolderInUse(f"{path.parent} is in use by {_holder(handle.read())}: {busy}") from None
        _HELD.add(key)
        try:
            handle.seek(0)
            handle.truncate()
            handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                     "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}))
            handle.flush()
            yield
        finally:
            _HELD.discard(key)
            fcntl.flock(handle, fcntl.LOCK_UN)


def _holder(text: str) -> str:
    try:
        holder = json.loads(text)
        return f"pid {holder['pid']} on {holder['host']} since {holder['since']}"
    except (ValueError, KeyError, TypeError):  # written by a version that recorded no holder
        return "another process"


STAGING_PREFIX = ".tmp-"


@contextlib.contextmanager
def staging_dir(final: Path) -> Iterator[Path]:
    """A hidden sibling of ``final`` to write into; renamed onto ``final`` on success and
    removed on any failure (a kill leaves only a hidden folder, cleared by the next build)."""
    if final.is_symlink():  # its target is not ours to replace or remove, nor to write through
        raise StorageError(f"{final} is a symbolic link (to {os.readlink(final)}), where this package writes a "
                           f"folder of its own: remove the link (`rm {shlex.quote(str(final))}`; its target is left as it is) and "
                           "run the same command again.")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f"{STAGING_PREFIX}{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def clear_stale_staging(folder: Path) -> None:
    """Remove the staging folders left by killed writes anywhere under ``folder`` (call while
    holding the lock that covers ``folder``)."""
    for parent, dirs, _ in os.walk(folder):
        for name in [d for d in dirs if d.startswith(STAGING_PREFIX)]:
            shutil.rmtree(Path(parent) / name, ignore_errors=True)
            dirs.remove(name)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


# --- what the machine has: the bounds of options that ask for processes or memory ---------------

def machine_cores() -> int:
    """The cores this process may run on (its affinity mask: what `taskset` or a container allows)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def available_memory() -> int | None:
    """Bytes of memory new allocations can have without swapping out others (Linux's MemAvailable),
    or None where the system does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def format_bytes(n: float) -> str:
    """``n`` bytes in the largest binary unit that keeps it at least 1 (``1.5 GiB``)."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB")
    k = 0
    while abs(n) >= 1024 and k < len(units) - 1:
        n, k = n / 1024, k + 1
    return f"{int(n)} B" if k == 0 else f"{n:,.1f} {units[k]}"
