"""``files``: the one home of atomic writes, staging folders and locks."""
from __future__ import annotations

import os

import pytest

from imitate_data import DatasetError
from imitate_data.files import (atomic_file, atomic_torch_save, atomic_write_text, clear_stale_files, file_mode,
                                staging_dir)


def test_an_atomic_write_replaces_the_file_whole_with_the_umasks_mode(tmp_path):
    path = tmp_path / "sub" / "log.csv"
    atomic_write_text(path, "a\n")
    atomic_write_text(path, "b\n")
    assert path.read_text() == "b\n"
    assert path.stat().st_mode & 0o777 == file_mode()  # not mkstemp's 0600
    assert sorted(p.name for p in path.parent.iterdir()) == ["log.csv"]


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary_one(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_write_text(path, "old")
    with pytest.raises(RuntimeError, match="killed"):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


def test_what_killed_writes_left_is_cleared(tmp_path):
    path = tmp_path / "hopper-random+expert-offline.hdf5"
    stale = tmp_path / f".{path.name}.x1y2.tmp"
    other = tmp_path / ".other.hdf5.x1y2.tmp"
    stale.write_text("half")
    other.write_text("half")
    clear_stale_files(path)
    assert not stale.exists() and other.exists()  # only the temporaries of that file


def test_a_write_into_a_file_in_the_way_is_a_clear_error(tmp_path):
    (tmp_path / "run").write_text("not a folder")
    with pytest.raises(DatasetError, match=r"Cannot write .*/run: it needs a folder there, but a file is in the way"):
        atomic_torch_save({"step": 1}, tmp_path / "run" / "checkpoint.pt")


def test_a_staging_folder_is_renamed_into_place_or_removed(tmp_path):
    final = tmp_path / "offline-v0"
    with staging_dir(final) as tmp:
        (tmp / "data").mkdir()
    assert (final / "data").is_dir()
    with pytest.raises(OSError):
        with staging_dir(final) as tmp:
            (tmp / "data").mkdir()
            raise OSError("disk full")
    assert (final / "data").is_dir() and [p.name for p in tmp_path.iterdir()] == ["offline-v0"]
    assert os.listdir(final) == ["data"]


HOLD = """
import sys, time
from pathlib import Path
from imitate_data.files import file_lock
with file_lock(Path(sys.argv[1]), busy="wait"):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_lock_held_elsewhere_refuses_at_once_and_a_dead_holder_s_lock_is_taken(tmp_path):
    """The run folders' lock (``busy`` given): refused while a live process holds it, naming that
    process; taken at once once the holder is killed (its file stays: the kernel drops the lock)."""
    import signal
    import subprocess
    import sys
    import threading

    from imitate_data import FolderInUse
    from imitate_data.files import file_lock

    lock = tmp_path / "run" / ".lock"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(FolderInUse, match=rf"{lock.parent} is in use by pid {holder.pid} on .* since .*: "
                                              "come back later"):
            with file_lock(lock, busy="come back later"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert lock.exists()
    with file_lock(lock, busy="come back later"):
        with file_lock(lock, busy="come back later"):  # the thread that holds it passes through
            refused = []
            other = threading.Thread(target=lambda: refused.append(_refused(lock)))
            other.start()
            other.join()
            assert refused == [True]  # another thread of the same process does not


def _refused(lock) -> bool:
    from imitate_data import FolderInUse
    from imitate_data.files import file_lock

    try:
        with file_lock(lock, busy="busy"):
            return False
    except FolderInUse:
        return True
