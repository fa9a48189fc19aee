"""What every store's one-writer lock is, whichever kind guards the store.

A local store is guarded by a ``flock`` (:class:`raydata.store.lock.StoreLock`), one at another URL
by a lease object (:class:`raydata.store.objectlock.ObjectLock`); both sit beside the store under
:func:`lock_name` and both are :class:`WriterLock`. Both modules import this one and not each other.
"""

from __future__ import annotations

from typing import Protocol

LOCK_SUFFIX = ".raydata-lock"


def lock_name(store_name: str) -> str:
    """The name of the lock beside a store called ``store_name`` (a file, or an object in object storage)."""
    return f".{store_name}{LOCK_SUFFIX}"


class WriterLock(Protocol):
    """An exclusive write lock on one store, as :func:`raydata.store.lock.acquire_store_lock` returns it."""

    url: str

    @property
    def held(self) -> bool:
        """Whether the lock is still this writer's (not released, not lost)."""
        ...

    def check(self) -> None:
        """Raise :class:`~raydata.errors.StoreError` unless the lock is still held (before each commit)."""
        ...

    def release(self) -> None:
        """Give the lock up; releasing twice is harmless."""
        ...
