"""The writer lock of a store in object storage: a lease object created with a conditional PUT.

Object stores have no ``flock``. The lock is a small JSON object beside the store
(``s3://bucket/prefix/.NAME.raydata-lock`` for ``s3://bucket/prefix/NAME``) naming its owner, created
with ``If-None-Match: *`` so that of two writers starting together exactly one creates it. The
owner renews it every ``ttl / 3`` seconds with ``If-Match: <its ETag>``; a writer that finds the
object keeps away until the lease has expired, then takes it over with ``If-Match`` on the ETag it
saw, so two writers racing for a dead one's lease cannot both win. Expiry is judged on the
server's clock (the object's ``Last-Modified`` against the ``Date`` of the response), so clock skew
between machines does not matter. A lease whose owner ran on this machine (same host and boot)
and whose process is gone is stale at once: rerunning a killed conversion does not wait.

On S3 (and servers with S3 conditional writes: MinIO, Ceph, moto) this is exclusive. Other fsspec
filesystems get the same protocol with their exclusive create (``mode="create"``) but without the
compare-and-swap on renewal and takeover, which is best effort.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import email.utils
import errno
import json
import os
import socket
import threading
import time
import uuid
from typing import Any

from raydata.errors import StoreError
from raydata.process import pid_alive
from raydata.store.group import S3_SCHEMES, check_reachable
from raydata.store.writerlock import lock_name
from raydata.urls import filesystem, scheme

#: Seconds a lease lives without renewal (``RAYDATA_LOCK_TTL`` overrides). A writer killed on another
#: machine blocks its store this long.
DEFAULT_TTL = 60.0


def default_ttl() -> float:
    raw = os.environ.get("RAYDATA_LOCK_TTL")
    if raw is None:
        return DEFAULT_TTL
    try:
        return float(raw)
    except ValueError:
        raise StoreError(f"RAYDATA_LOCK_TTL={raw!r}: expected a number of seconds") from None


def lock_path(fs: Any, path: str, url: str) -> str:
    """Where the lock object of the store at ``path`` on ``fs`` lives: beside it, dot-prefixed.

    Inside the store it would be a foreign object in the hierarchy, so a store at a bucket's root
    (nothing beside it) is refused.
    """
    path = path.rstrip("/")
    parent = fs._parent(path).rstrip("/")
    name = path.rsplit("/", 1)[-1]
    if not name or (parent == "" and fs.protocol and set(fs.protocol) & set(S3_SCHEMES)):
        raise StoreError(f"{url}: a store at a bucket's root has no place beside it for the writer's lock; "
                         "write to s3://BUCKET/NAME.zarr instead")
    return f"{parent}/{lock_name(name)}" if parent else lock_name(name)


def _boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return ""


def _precondition_failed(exc: BaseException) -> bool:
    """s3fs turns HTTP 412 into FileExistsError (If-None-Match) or OSError(EINVAL) (If-Match)."""
    return isinstance(exc, FileExistsError) or (isinstance(exc, OSError) and exc.errno == errno.EINVAL)


class ObjectLock:
    """Exclusive write lease on the store at ``url``; :meth:`close` releases it.

    >>> lock = ObjectLock("s3://bucket/demo.zarr", {"endpoint_url": "http://127.0.0.1:9000"})  # doctest: +SKIP
    >>> lock.check()  # StoreError if the lease was lost (paused past the TTL)  # doctest: +SKIP
    >>> lock.release()  # doctest: +SKIP
    """

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None, ttl: float | None = None,
                 renew: bool = True) -> None:
        self.url = url
        self.ttl = float(ttl if ttl is not None else default_ttl())
        if not 0 < self.ttl < float("inf"):
            raise StoreError(f"{url}: the write lease must last a positive, finite number of seconds, got {self.ttl}")
        check_reachable(url, storage_options)
        self._s3 = scheme(url) in S3_SCHEMES
        self.fs, store_path = filesystem(url, storage_options)
        self.path = lock_path(self.fs, store_path, url)
        self.lock_url = self.fs.unstrip_protocol(self.path)
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:12]}"
        self._etag: str | None = None
        self._renewed = time.monotonic()
        self._lost: str | None = None
        self._stop = threading.Event()
        self._mutex = threading.Lock()
        try:
            self._acquire()
        except StoreError:
            raise
        except Exception as exc:  # botocore's connection errors are not OSErrors
            raise StoreError(f"{url}: cannot take the writer lock {self.lock_url}: {type(exc).__name__}: "
                             f"{exc}") from None
        self._thread: threading.Thread | None = None
        if renew:
            self._thread = threading.Thread(target=self._renew_loop, name=f"raydata-lease {url}", daemon=True)
            self._thread.start()

    # -- the lease body ------------------------------------------------------------------------
    def _body(self) -> bytes:
        now = _dt.datetime.now(_dt.timezone.utc)
        return json.dumps({
            "raydata_lock": 1, "store": self.url, "owner": self.owner, "host": socket.gethostname(),
            "boot_id": _boot_id(), "pid": os.getpid(), "ttl_s": self.ttl,
            "renewed": now.isoformat(timespec="seconds"),
            "expires": (now + _dt.timedelta(seconds=self.ttl)).isoformat(timespec="seconds"),
        }).encode()

    def _bucket_key(self) -> tuple[str, str]:
        bucket, key, _ = self.fs.split_path(self.path)
        return bucket, key

    def _put(self, if_match: str | None = None) -> str | None:
        """Write the lease: create-only, or replace the version with ETag ``if_match``. Returns the new ETag.

        Without S3's conditional writes, a replacement is a plain overwrite (the caller compared owners).
        """
        body = self._body()
        if not self._s3:
            self.fs.pipe_file(self.path, body, mode="create" if if_match is None else "overwrite")
            return None
        bucket, key = self._bucket_key()
        match = {"IfMatch": if_match} if if_match else {"IfNoneMatch": "*"}
        out = self.fs.call_s3("put_object", Bucket=bucket, Key=key, Body=body, **match)
        etag: str | None = out.get("ETag")
        return etag

    def _held(self) -> tuple[dict[str, Any], str | None, float]:
        """The lease now on storage: its body, ETag and age in seconds (server clock where known)."""
        etag = None
        if self._s3:
            bucket, key = self._bucket_key()
            head = self.fs.call_s3("head_object", Bucket=bucket, Key=key)
            etag = head.get("ETag")
            date = head.get("ResponseMetadata", {}).get("HTTPHeaders", {}).get("date")
            now = email.utils.parsedate_to_datetime(date) if date else _dt.datetime.now(_dt.timezone.utc)
            age = (now - head["LastModified"]).total_seconds()
            raw = self.fs.cat_file(self.path)
        else:
            raw = self.fs.cat_file(self.path)
            age = None
        try:
            body = json.loads(raw)
            if not isinstance(body, dict):
                raise ValueError("not an object")
        except ValueError:
            body = {}
        if age is None:
            try:
                renewed = _dt.datetime.fromisoformat(str(body["renewed"]))
                age = (_dt.datetime.now(_dt.timezone.utc) - renewed).total_seconds()
            except (KeyError, ValueError, TypeError):
                age = float("inf")  # not a lease raydata wrote: treat as expired rather than block forever
        return body, etag, age

    def _lease_ttl(self, body: dict[str, Any]) -> float:
        """The lease length its holder chose (a garbled one counts as ours)."""
        try:
            return float(body.get("ttl_s", self.ttl))
        except (TypeError, ValueError):
            return self.ttl

    def _stale(self, body: dict[str, Any], age: float) -> bool:
        if age > self._lease_ttl(body):
            return True
        same_machine = body.get("host") == socket.gethostname() and body.get("boot_id") == _boot_id() and _boot_id()
        pid = body.get("pid")
        return bool(same_machine) and isinstance(pid, int) and pid != os.getpid() and not pid_alive(pid)

    # -- acquiring, renewing, releasing --------------------------------------------------------
    def _acquire(self) -> None:
        try:
            self._etag = self._put()
            return
        except OSError as exc:
            if not _precondition_failed(exc):
                raise StoreError(f"{self.url}: cannot create the writer lock {self.lock_url}: {exc}") from None
        try:
            body, etag, age = self._held()
        except FileNotFoundError:
            body, etag, age = {}, None, float("inf")  # released between our PUT and the look: try once more
        if not self._stale(body, age):
            left = max(0.0, self._lease_ttl(body) - age)
            raise StoreError(
                f"{self.url}: another process is writing this store ({body.get('host', '?')} pid "
                f"{body.get('pid', '?')}, "
                f"lease renewed {age:.0f} s ago); if it died, rerun in {left:.0f} s when its lease expires, "
                f"or delete {self.lock_url}"
            )
        try:
            if self._s3 and etag is not None:
                self._etag = self._put(if_match=etag)
            else:
                with contextlib.suppress(FileNotFoundError):
                    self.fs.rm_file(self.path)
                self._etag = self._put()
        except OSError as exc:
            if _precondition_failed(exc):
                raise StoreError(f"{self.url}: another process took over the expired writer lock {self.lock_url} "
                                 "at the same moment; it is writing this store now") from None
            raise StoreError(f"{self.url}: cannot take over the expired writer lock {self.lock_url}: {exc}") from None

    def renew(self) -> None:
        """Extend the lease now (the background thread calls this every ``ttl / 3`` seconds)."""
        with self._mutex:
            if self._lost or self._stop.is_set():
                return
            try:
                if self._s3:
                    self._etag = self._put(if_match=self._etag)
                else:
                    body, _, _ = self._held()
                    if body.get("owner") != self.owner:
                        raise FileExistsError(self.lock_url)
                    self._put(if_match=self.owner)
                self._renewed = time.monotonic()
            except FileNotFoundError:
                self._lost = f"the writer lock {self.lock_url} was deleted"
            except OSError as exc:
                if _precondition_failed(exc):
                    self._lost = f"another writer took over the lock {self.lock_url}"
                # Other errors (a network blip) are retried at the next renewal; check() enforces the TTL.
            except Exception:  # botocore connection errors are not OSErrors; same: retry, check() decides
                pass

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.ttl / 3):
            self.renew()

    def check(self) -> None:
        """Raise :class:`StoreError` unless the lease is still ours (called before each commit)."""
        if self._lost:
            raise StoreError(f"{self.url}: lost the write lease: {self._lost}; this writer stopped before committing")
        if time.monotonic() - self._renewed > self.ttl:
            # Renewals kept failing: another writer may already hold the store.
            raise StoreError(f"{self.url}: could not renew the write lease {self.lock_url} for {self.ttl:.0f} s; "
                             "this writer stopped before committing")

    @property
    def held(self) -> bool:
        return self._lost is None

    def release(self) -> None:
        """Stop renewing and delete the lease, only if it is still ours."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._mutex:
            if self._lost:
                return
            self._lost = "released"
            try:
                if self._s3:
                    bucket, key = self._bucket_key()
                    try:
                        self.fs.call_s3("delete_object", Bucket=bucket, Key=key, IfMatch=self._etag)
                    except OSError as exc:
                        if _precondition_failed(exc):
                            return  # no longer ours: leave the new owner's lease alone
                        # A server without conditional deletes: compare, then delete.
                        _, etag, _ = self._held()
                        if etag == self._etag:
                            self.fs.rm_file(self.path)
                    self.fs.invalidate_cache(self.path)
                else:
                    body, _, _ = self._held()
                    if body.get("owner") == self.owner:
                        self.fs.rm_file(self.path)
            except FileNotFoundError:
                pass
            except Exception:
                # Releasing is a courtesy: the lease expires by itself, and a rerun on this machine
                # sees the process gone. Never turn a finished write into a failure.
                pass

    def __enter__(self) -> ObjectLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    close = release
