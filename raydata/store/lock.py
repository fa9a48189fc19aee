"""One writer per store: the lock, keyed by the store's resolved location.

A local store is guarded by an advisory ``flock`` on ``.<name>.raydata-lock`` in the directory that
holds the store *after resolving symlinks* (of the store itself and of its parents), so two writers
reaching one store through different paths meet on one lock. The file sits beside the store, not in
it: zarr would list a foreign file inside the hierarchy.

The lock file is removed when its holder releases it, so a finished or failed run leaves nothing
behind. Removing a file others may be about to ``flock`` is racy unless every taker checks, after
its ``flock`` succeeds, that the path still names the inode it locked: a holder unlinks the path
*before* closing its descriptor, so a process that opened the old file and then got its lock sees
that the path is gone (or names a newer file) and starts over. Whoever holds the lock on the inode
the path currently names is the only writer.

Stores at other URLs (``s3://``, ``memory://``) get a lease object created with a conditional PUT
(:class:`raydata.store.objectlock.ObjectLock`) through the same :func:`acquire_store_lock`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path
from typing import Any

from raydata.errors import StoreError
from raydata.store.objectlock import ObjectLock
from raydata.store.writerlock import LOCK_SUFFIX, WriterLock, lock_name
from raydata.urls import is_local, local_path

__all__ = ["LOCK_SUFFIX", "StoreLock", "WriterLock", "acquire_store_lock", "lock_path", "resolved_store_path"]


def resolved_store_path(url: str | os.PathLike[str]) -> Path:
    """Where a local store really is: symlinks of the store and of every parent resolved, absolute."""
    return Path(os.path.realpath(local_path(url)))


def lock_path(url: str | os.PathLike[str]) -> Path:
    """The lock file of the local store at ``url``: ``.<name>.raydata-lock`` beside the resolved store."""
    real = resolved_store_path(url)
    return real.parent / lock_name(real.name)


class StoreLock:
    """An exclusive lock on one local store, held until :meth:`release` (or the process dies)."""

    def __init__(self, url: str, path: Path, fd: int) -> None:
        self.url = url
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, url: str) -> StoreLock:
        path = lock_path(url)
        while True:
            try:
                # O_NOFOLLOW: a symlink planted at the lock's name must not make us create files elsewhere.
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
            except OSError as exc:
                raise StoreError(f"{url}: cannot create the lock file {path}: {exc.strerror}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise StoreError(f"{url}: another process is writing this store (lock {path})") from None
                raise StoreError(f"{url}: cannot lock {path}: {exc.strerror}") from None
            try:
                current = os.stat(path, follow_symlinks=False)
            except FileNotFoundError:
                current = None
            mine = os.fstat(fd)
            if current is not None and (current.st_ino, current.st_dev) == (mine.st_ino, mine.st_dev):
                return cls(url, path, fd)
            os.close(fd)  # the holder we waited behind removed this file: take the lock afresh

    def release(self) -> None:
        """Remove the lock file and close it (the flock goes with the descriptor); a second call does nothing."""
        if self._fd is None:
            return
        # Unlink while still holding the lock (see the module docstring for why this order is safe).
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        """Whether this lock has not been released (a flock cannot be lost while its descriptor is open)."""
        return self._fd is not None

    def check(self) -> None:
        """Raise :class:`StoreError` if this lock was released: a writer must not commit without it."""
        if self._fd is None:
            raise StoreError(f"{self.url}: the writer lock {self.path} was released; this writer stopped before "
                             "committing")


def acquire_store_lock(url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> WriterLock:
    """Take the one-writer lock of the store at ``url``; raises :class:`StoreError` if another writer holds it.

    Stores that are not local get an object-store lease (:class:`~raydata.store.objectlock.ObjectLock`,
    same ``release()``; its ``check()`` says whether the lease is still held). The parent directory
    of a local store must exist (the writer creates it first).
    """
    url = str(url)
    if not is_local(url):
        return ObjectLock(url, storage_options)
    return StoreLock.acquire(url)

