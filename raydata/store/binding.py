"""Binding of every stored chunk under ``data/`` to its store, array and position.

The codecs' crc32c tells a flipped bit from data, but a chunk that is intact somewhere else passes
it: front and wrist rgb shards swapped, two frames' shards of one array swapped, or a shard copied
from another store with the same layout all decode and validate. A codec is never told where its
chunk lives, so the binding is recorded by the writer instead: its store is wrapped
(:func:`bind`) so that every chunk it writes is recorded as

    blake2b-64(store_id + "\\0" + key + "\\0" + stored bytes)

with ``key`` the chunk's full key relative to the store root (``data/cameras/front/rgb/c/3/0/0/0``)
and ``store_id`` a random id kept in ``attrs["raydata"]["binding"]``. The records live beside the
chunks, one small JSON file per array and block of :data:`BLOCK` positions along axis 0
(``<array>/raydata.binding/<block>.json``), and are written by :func:`flush` just before the attrs of
a commit, so they always describe at least the committed chunks: a kill before the flush leaves an
array longer than its committed frames whose partly committed last chunk differs from its record,
which :func:`check` only warns about and the next writer re-records (:func:`rerecord_tails`) when it
drops the uncommitted tail. The records are not signatures: this catches chunks moved by tools,
copies and mistakes, not someone who rewrites the records too.

Not crc32c, though zarr already uses it: every inner chunk and shard index of a zarr chunk ends with
its own crc32c, and the crc32c of bytes that end with their own crc32c is a constant, so two shards
of equal length would always get the same record whatever they hold.
"""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import json
import re
import uuid
from collections.abc import Iterable, Iterator
from typing import Any, NamedTuple

import numpy as np
import zarr
from zarr.abc.store import Store
from zarr.core.buffer import Buffer, default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import WrapperStore

from raydata.store import integrity

SCHEME = "blake2b64-key/1"
#: Positions (stored objects along axis 0) whose records share one file.
BLOCK = 4096
#: The folder inside each array that holds its records.
DIR = "raydata.binding"
#: Raw chunk reads in flight while checking (on object storage each is a round trip).
READS_IN_FLIGHT = 16
# A chunk key (default v3 encoding) of an array under data/: names are single path components, so the
# last "/c/" followed by digits only starts the chunk coordinates.
_CHUNK_KEY = re.compile(r"(data/.+)/(c(?:/\d+)+)")


def new_binding() -> dict[str, str]:
    """The binding record of a new store (:attr:`raydata.store.spec.StoreInfo.binding`)."""
    return {"scheme": SCHEME, "store_id": uuid.uuid4().hex}


def _store_id(record: object) -> str | None:
    if isinstance(record, dict) and record.get("scheme") == SCHEME and isinstance(record.get("store_id"), str):
        return str(record["store_id"])
    return None


def digest(store_id: str, key: str, data: Any) -> str:
    """The binding record (16 hex digits) of ``data`` (bytes-like) stored at ``key`` of the store ``store_id``."""
    h = hashlib.blake2b(f"{store_id}\0{key}\0".encode(), digest_size=8)
    h.update(data)
    return h.hexdigest()


def record_key(array_path: str, position: int) -> str:
    """Key (relative to the store root) of the records of ``array_path`` covering ``position``."""
    return f"{array_path}/{DIR}/{position // BLOCK}.json"


class _Recorder:
    """Records of the chunks one writer wrote, until :meth:`flush` writes them beside the chunks."""

    def __init__(self, store: Store, store_id: str, root_path: str, fresh: bool) -> None:
        self.store = store  # the wrapped store: records are written past the recording
        self.store_id = store_id
        self.prefix = f"{root_path}/" if root_path else ""
        self.pending: dict[tuple[str, int], dict[str, str]] = {}  # (array, block) -> chunk -> digest
        self.loaded: dict[tuple[str, int], dict[str, str]] = {}  # record files as last read or written
        self.fresh = fresh  # a store this writer created: no record file to read yet (saves a round trip each)

    def add(self, key: str, data: Any) -> None:
        if not key.startswith(self.prefix):
            return
        rel = key[len(self.prefix):]
        match = _CHUNK_KEY.fullmatch(rel)
        if match is None:
            return
        array, chunk = match.groups()
        block = int(chunk.split("/")[1]) // BLOCK
        self.pending.setdefault((array, block), {})[chunk] = digest(self.store_id, rel, data)

    def forget(self, prefix: str) -> None:
        """Drop what is known below ``prefix`` (a deleted array or group: its records went with it)."""
        rel = prefix[len(self.prefix):].strip("/") if prefix.startswith(self.prefix) else None
        if rel is None:
            return
        for table in (self.pending, self.loaded):
            for entry in [e for e in table if not rel or e[0] == rel or e[0].startswith(rel + "/")]:
                del table[entry]

    def flush(self) -> None:
        if not self.pending:
            return
        pending, self.pending = self.pending, {}
        proto = default_buffer_prototype()

        async def one(array: str, block: int, records: dict[str, str]) -> None:
            key = f"{self.prefix}{array}/{DIR}/{block}.json"
            known = self.loaded.get((array, block))
            if known is None and not self.fresh:
                raw = await self.store.get(key, prototype=proto)
                known = _parse_records(raw.to_bytes()) if raw is not None else {}
            merged = {**(known or {}), **records}
            body = json.dumps({"scheme": SCHEME, "array": array, "block": block, "chunks": merged},
                              separators=(",", ":"), sort_keys=True).encode()
            await self.store.set(key, proto.buffer.from_bytes(body))
            self.loaded[(array, block)] = merged

        async def run() -> None:
            await asyncio.gather(*(one(a, b, r) for (a, b), r in pending.items()))

        try:
            sync(run())
        except BaseException:
            for entry, records in pending.items():  # not written: still owed
                self.pending[entry] = {**records, **self.pending.get(entry, {})}
            raise


def _parse_records(raw: bytes) -> dict[str, str] | None:
    """The chunk -> digest table of a record file; None when it is not one."""
    try:
        body = json.loads(raw)
    except ValueError:
        return None
    chunks = body.get("chunks") if isinstance(body, dict) else None
    if not isinstance(chunks, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in chunks.items()):
        return None
    return chunks


class _RecordingStore(WrapperStore[Store]):
    """A store that records every chunk written under ``data/`` (see the module docstring)."""

    def __init__(self, store: Store, recorder: _Recorder) -> None:
        super().__init__(store)
        self.recorder = recorder

    def _with_store(self, store: Store) -> _RecordingStore:
        return type(self)(store, self.recorder)

    async def set(self, key: str, value: Buffer) -> None:
        await self._store.set(key, value)
        self.recorder.add(key, value.as_numpy_array())

    async def set_if_not_exists(self, key: str, value: Buffer) -> None:
        if not await self._store.exists(key):
            await self.set(key, value)

    async def _set_many(self, values: Iterable[tuple[str, Buffer]]) -> None:
        await asyncio.gather(*(self.set(key, value) for key, value in values))

    async def delete_dir(self, prefix: str) -> None:
        await self._store.delete_dir(prefix)
        self.recorder.forget(prefix)


def bind(root: zarr.Group, record: object, *, created: bool = False) -> zarr.Group:
    """``root`` reopened on a store that records every chunk written below it, for a store whose
    binding ``record`` (:attr:`raydata.store.spec.StoreInfo.binding`) is one; ``root`` itself for a
    store without one (written before bindings: it stays unbound, since its earlier chunks were never
    recorded). ``created``: the caller just created the store, so it has no records yet."""
    store_id = _store_id(record)
    if store_id is None or isinstance(root.store, _RecordingStore):
        return root
    path = root.store_path.path
    store = _RecordingStore(root.store, _Recorder(root.store, store_id, path, created))
    return zarr.open_group(store=store, path=path, mode="r+", zarr_format=3)


def _recorder(root: zarr.Group) -> _Recorder | None:
    store = root.store
    return store.recorder if isinstance(store, _RecordingStore) else None


def flush(root: zarr.Group) -> None:
    """Write the records of the chunks written through ``root`` since the last flush (a writer calls
    it before the attrs write of each commit: the commit point comes after both)."""
    recorder = _recorder(root)
    if recorder is not None:
        recorder.flush()


def _grid(array: zarr.Array[Any], length: int) -> list[range]:
    """Stored-object coordinates along the axes after the first, for the first ``length`` entries."""
    unit = integrity.storage_shape(array)
    # an empty axis (a 0-wide action: no action topic) stores no objects, and its chunk size may be 0
    return [range(-(-n // s) if n else 0) for n, s in zip(array.shape[1:], unit[1:], strict=True)] if length else []


def _chunk_keys(array: zarr.Array[Any], position: int) -> list[str]:
    """Store keys of every stored object at ``position`` along axis 0."""
    base = array.store_path.path
    return [f"{base}/{array.metadata.encode_chunk_key((position, *rest))}"
            for rest in itertools.product(*_grid(array, array.shape[0]))]


def rerecord_tails(root: zarr.Group, arrays: list[zarr.Array[Any]], frames: int) -> None:
    """Record anew the partly committed last stored object of every array longer than ``frames``.

    An interrupted write may have rewritten it (merging uncommitted frames in) before its record
    was flushed; truncating keeps those bytes, so their record is taken before the truncation
    makes the array no longer look interrupted.
    """
    recorder = _recorder(root)
    if recorder is None or not frames:
        return
    proto = default_buffer_prototype()
    keys = [key for array in arrays if array.shape[0] > frames and frames % integrity.storage_shape(array)[0]
            for key in _chunk_keys(array, frames // integrity.storage_shape(array)[0])]

    async def read() -> list[Buffer | None]:
        return await asyncio.gather(*(recorder.store.get(key, prototype=proto) for key in keys))

    for key, raw in zip(keys, sync(read()), strict=True):
        if raw is not None:
            recorder.add(key, raw.as_numpy_array())
    recorder.flush()


class Finding(NamedTuple):
    """One line of :func:`check`: ``span`` is the ``[start, stop)`` frames of the chunk, if any."""

    severity: str
    path: str
    span: tuple[int, int] | None
    message: str


# A chunk to check: array path, position along axis 0, chunk key relative to the array.
_Todo = tuple[str, int, str]


def _unbound(record: object) -> Finding:
    """Why a store whose ``record`` gives no store id of :data:`SCHEME` has its chunks unchecked."""
    if record is None:
        return Finding("warning", "store", None,
                       "chunks are not bound to their array and position (written before raydata recorded bindings): "
                       "a chunk swapped between arrays or copied from another store would pass")
    scheme = record.get("scheme") if isinstance(record, dict) else None
    if isinstance(record, dict) and isinstance(scheme, str) and scheme != SCHEME and isinstance(
            record.get("store_id"), str):
        return Finding("warning", "attrs binding", None,
                       f"scheme {scheme!r} is unknown to this raydata ({SCHEME}); chunk bindings not checked")
    return Finding("error", "attrs binding", None,
                   f"is {json.dumps(record)[:80]}, not {{'scheme': '{SCHEME}', 'store_id': '...'}}")


def _chunks_to_check(arrays: dict[str, zarr.Array[Any]], keys: set[str], frames: int,
                     units: dict[str, list[int]] | None,
                     scans: dict[str, integrity.ArrayScan] | None) -> list[_Todo]:
    """The listed chunks of the committed frames of every ``data/`` array, less those the scan found damaged."""
    todo: list[_Todo] = []
    for path in sorted(p for p in arrays if p.startswith("data/")):
        array = arrays[path]
        length = min(array.shape[0], frames)
        unit = integrity.storage_shape(array)[0]
        if not length or not unit:
            continue
        positions: Iterable[int] = units[path] if units and path in units else range(-(-length // unit))
        damaged = scans[path].damaged_frames() if scans and path in scans else np.zeros(length, dtype=bool)
        for u in positions:
            if damaged[u * unit:(u + 1) * unit].any():
                continue
            for key in _chunk_keys(array, u):
                if key in keys:
                    todo.append((path, u, key[len(array.store_path.path) + 1:]))
    return todo


def _read_all(root: zarr.Group, store_id: str, todo: list[_Todo],
              record_files: list[tuple[str, int]]) -> tuple[list[Buffer | None], list[str | None]]:
    """The raw record files and the digest of every chunk of ``todo`` (None where it is gone), read concurrently."""
    store = root.store
    prefix = f"{root.store_path.path}/" if root.store_path.path else ""
    proto = default_buffer_prototype()

    async def read_all() -> tuple[list[Buffer | None], list[str | None]]:
        limit = asyncio.Semaphore(READS_IN_FLIGHT)

        async def one(path: str, chunk: str) -> str | None:
            async with limit:
                raw = await store.get(f"{prefix}{path}/{chunk}", prototype=proto)
            return None if raw is None else digest(store_id, f"{path}/{chunk}", raw.as_numpy_array())

        tables = await asyncio.gather(*(store.get(f"{prefix}{p}/{DIR}/{b}.json", prototype=proto)
                                        for p, b in record_files))
        digests = await asyncio.gather(*(one(p, c) for p, _, c in todo))
        return list(tables), list(digests)

    return sync(read_all())


def _parse_tables(record_files: list[tuple[str, int]], raw_tables: list[Buffer | None],
                  lines: dict[str, list[Finding]]) -> dict[tuple[str, int], dict[str, str] | None]:
    """The record tables by (array path, block); an unparsable file is None and a line in ``lines``."""
    tables: dict[tuple[str, int], dict[str, str] | None] = {}
    for (path, block), raw in zip(record_files, raw_tables, strict=True):
        tables[(path, block)] = parsed = _parse_records(raw.to_bytes()) if raw is not None else {}
        if parsed is None:
            lines.setdefault(path, []).append(Finding("error", path, None, f"{DIR}/{block}.json is not a binding "
                                                      "record file; the chunks it covers are unchecked"))
    return tables


def _compare(arrays: dict[str, zarr.Array[Any]], frames: int, todo: list[_Todo], digests: list[str | None],
             tables: dict[tuple[str, int], dict[str, str] | None], lines: dict[str, list[Finding]]) -> list[str]:
    """Add a line to ``lines`` for every chunk whose digest is not its record; returns the partly
    committed last chunks that differ (rewritten by a write that never committed), not errors."""
    interrupted: list[str] = []
    for (path, u, chunk), found in zip(todo, digests, strict=True):
        table = tables[(path, u // BLOCK)]
        if table is None or found is None:  # unreadable records (reported) or a chunk deleted meanwhile
            continue
        expected = table.get(chunk)
        if expected == found:
            continue
        array = arrays[path]
        unit = integrity.storage_shape(array)[0]
        span = (u * unit, min(frames, (u + 1) * unit))
        if array.shape[0] > frames and span[1] == frames and frames % unit:
            interrupted.append(f"{path}/{chunk}")  # rewritten by a write that never committed
            continue
        why = (f"chunk {chunk} has no binding record ({DIR}/{u // BLOCK}.json lacks it)" if expected is None else
               f"chunk {chunk} was not written at this array and position by this store's writer (swapped with "
               "another array's or frame range's chunk, or copied from another store)")
        lines.setdefault(path, []).append(Finding("error", path, span, why))
    return interrupted


def _report(lines: dict[str, list[Finding]], interrupted: list[str], max_lines: int) -> Iterator[Finding]:
    """At most ``max_lines`` lines per array, then one warning for every interrupted last chunk."""
    for path, found_lines in lines.items():
        yield from found_lines[:max_lines]
        if len(found_lines) > max_lines:
            yield Finding("error", path, None, f"and {len(found_lines) - max_lines} more chunks that fail their "
                                               "binding")
    if interrupted:
        yield Finding("warning", "store", None,
                      f"{len(interrupted)} partly committed last chunks differ from their binding records, rewritten "
                      f"by an interrupted write (the next writer records them again): {', '.join(interrupted[:3])}"
                      + (", ..." if len(interrupted) > 3 else ""))


def check(root: zarr.Group, record: object, arrays: dict[str, zarr.Array[Any]], keys: set[str], frames: int,
          *, units: dict[str, list[int]] | None = None, scans: dict[str, integrity.ArrayScan] | None = None,
          max_lines: int = 10) -> Iterator[Finding]:
    """Compare the stored bytes of every committed chunk under ``data/`` with its binding record.

    Args:
        record: the store's binding record (:attr:`raydata.store.spec.StoreInfo.binding`), None if unbound.
        arrays: the store's arrays by path (relative to ``root``); only ``data/`` ones are bound.
        keys: the store's listing; chunks absent from it are the storage scan's to report.
        frames: the committed frames.
        units: stored objects (along axis 0) to read per array (``--quick``); all where not given.
        scans: the storage scan's results: chunks holding frames it reported are not reported again.
    """
    store_id = None if record is None else _store_id(record)
    if store_id is None:
        yield _unbound(record)
        return
    todo = _chunks_to_check(arrays, keys, frames, units, scans)
    record_files = sorted({(path, u // BLOCK) for path, u, _ in todo})
    raw_tables, digests = _read_all(root, store_id, todo, record_files)
    lines: dict[str, list[Finding]] = {}
    tables = _parse_tables(record_files, raw_tables, lines)
    interrupted = _compare(arrays, frames, todo, digests, tables, lines)
    yield from _report(lines, interrupted, max_lines)
