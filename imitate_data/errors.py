"""The errors of data on disk, below every module that reads or writes it."""
from __future__ import annotations


class DatasetError(RuntimeError):
    """A dataset on disk is missing, corrupt, truncated or of another version."""


class StorageError(DatasetError):
    """A folder cannot be written: read-only, not a folder, or without the free space needed."""


class FolderInUse(StorageError):
    """A folder another live process holds the lock of (a run training into it): refused at once, not waited for."""
