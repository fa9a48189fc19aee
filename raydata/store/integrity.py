"""Storage-level integrity of a zarr v3 hierarchy: which chunk keys must exist, which chunks decode.

Zarr reads a missing chunk as its fill value, so a deleted shard of images reads as black frames and
a deleted chunk of actions as zeros; only the storage keys tell damage from data. This module is the
one place raydata looks below zarr's array API (storage keys, codec pipelines, the shard index
bytes of the sharding spec); ``tests/test_validate_damage.py`` pins it against the installed zarr.
It works on any zarr store (local, fsspec/object storage, memory) through the store's own listing.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zarr
from zarr.abc.store import SuffixByteRequest
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync

#: Decoded bytes read per zarr call while scanning (several shards of images at once).
SCAN_BLOCK_BYTES = 32 << 20
INDEX_READS_IN_FLIGHT = 64
_EMPTY = np.uint64(2**64 - 1)  # a shard index entry of a chunk the shard does not hold


def list_keys(group: zarr.Group) -> set[str]:
    """Every key in the store below ``group`` (paths relative to the store's root)."""
    store = group.store
    prefix = group.store_path.path

    async def collect() -> set[str]:
        return {key async for key in store.list_prefix(prefix)}

    return sync(collect())


def node_paths(keys: set[str], root_path: str = "") -> list[str]:
    """Paths (relative to the root group) of every node whose ``zarr.json`` is among ``keys``."""
    prefix = f"{root_path}/" if root_path else ""
    out = []
    for key in keys:
        if key.endswith("/zarr.json") and key.startswith(prefix):
            out.append(key[len(prefix):-len("/zarr.json")])
    return sorted(out)


def open_node(group: zarr.Group, path: str) -> zarr.Array[Any] | zarr.Group:
    """``group[path]``: :class:`KeyError` if there is no such node, :class:`ValueError` (one line) if its
    ``zarr.json`` does not parse."""
    try:
        return group[path]
    except KeyError as exc:
        if exc.args and exc.args[0] == path:
            raise
        raise ValueError(f"unreadable zarr.json ({describe_error(exc)})") from None
    except Exception as exc:  # zarr raises JSONDecodeError, ValueError, TypeError... for bad metadata
        from raydata.store.codec_registry import load_codec_plugins
        from raydata.store.codecs import unknown_codec_message

        # a plugin image codec whose package declares no zarr.codecs entry point registers it on loading
        if unknown_codec_message(exc) and load_codec_plugins():
            return open_node(group, path)
        why = codec_problem(group, path) or describe_error(exc)
        raise ValueError(f"unreadable zarr.json ({why})") from None


def codec_problem(group: zarr.Group, path: str) -> str | None:
    """Which entry of the ``codecs`` list in ``path``'s ``zarr.json`` zarr cannot build, named (zarr's
    own error for a codec name that is not a string is a bare TypeError); None when the codecs parse."""
    key = f"{group.store_path.path}/{path}/zarr.json" if group.store_path.path else f"{path}/zarr.json"
    try:
        raw = sync(group.store.get(key, prototype=default_buffer_prototype()))
        codecs = json.loads(raw.to_bytes())["codecs"] if raw is not None else None
    except Exception:  # unreadable or not JSON: zarr's own error says so
        return None
    return _codec_list_problem(codecs, "codec")


def _codec_list_problem(codecs: Any, label: str) -> str | None:
    from zarr.errors import UnknownCodecError
    from zarr.registry import get_codec_class

    from raydata.store.codecs import unknown_codec_message

    if not isinstance(codecs, list):
        return None
    for n, entry in enumerate(codecs):
        where = f"{label} {n + 1} of {len(codecs)}"
        name = entry.get("name") if isinstance(entry, dict) else entry
        if not isinstance(name, str):
            return f"{where} has the name {json.dumps(name)[:40]}, not a codec name string"
        try:
            cls = get_codec_class(name)
        except KeyError:
            return f"{where}: {unknown_codec_message(UnknownCodecError(f'codec: {name}'))}"
        config = entry.get("configuration") if isinstance(entry, dict) else None
        if isinstance(config, dict):  # a sharding codec's inner and index codecs are codecs lists too
            for inner in ("codecs", "index_codecs"):
                problem = _codec_list_problem(config.get(inner), f"{where} ({name!r}), inner {inner[:-1]}")
                if problem:
                    return problem
        try:
            cls.from_dict(entry) if isinstance(entry, dict) else cls()
        except Exception as exc:
            return f"{where} ({name!r}): bad configuration ({describe_error(exc)})"
    return None


def describe_error(exc: BaseException) -> str:
    """One short line for a decode or metadata error of zarr, numcodecs or the store."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    from raydata.store.codecs import unknown_codec_message

    codec = unknown_codec_message(exc)  # a codec this install lacks, not damage: say what to install
    if codec:
        return codec
    if isinstance(exc, json.JSONDecodeError):
        return f"not JSON: {text}"
    if "checksum" in text.lower():
        return "checksum mismatch (bit flip or overwritten bytes)"
    if isinstance(exc, KeyError):
        return f"missing field {text}"
    text = text if len(text) <= 120 else text[:117] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def storage_shape(array: zarr.Array[Any]) -> tuple[int, ...]:
    """Shape of one stored object: a shard for sharded arrays, else a chunk."""
    return tuple(array.shards or array.chunks)


def _sharding(array: zarr.Array[Any]) -> ShardingCodec | None:
    codecs = getattr(array.metadata, "codecs", None)
    codec = codecs[0] if codecs else None
    return codec if isinstance(codec, ShardingCodec) else None


def has_checksum(array: zarr.Array[Any]) -> bool:
    """Whether every chunk of ``array`` carries a crc32c (for sharded arrays: every inner chunk)."""
    sharding = _sharding(array)
    codecs = sharding.codecs if sharding is not None else getattr(array.metadata, "codecs", ())
    return any(isinstance(c, Crc32cCodec) for c in codecs)


@dataclass
class ArrayScan:
    """What scanning the first ``length`` entries (along axis 0) of one array found.

    Frame ranges are ``[start, stop)`` along axis 0; ``reason`` is one line.
    """

    path: str
    length: int
    units: int = 0  # stored objects (shards or chunks) along axis 0 that were read
    missing: list[tuple[int, int]] = field(default_factory=list)
    unreadable: list[tuple[int, int, str]] = field(default_factory=list)
    nonfinite: list[int] = field(default_factory=list)

    def damaged_frames(self) -> np.ndarray:
        """``(length,)`` bool: frames that are missing, unreadable or not finite."""
        bad = np.zeros(self.length, dtype=bool)
        for start, stop, *_ in (*self.missing, *self.unreadable):
            bad[start:stop] = True
        bad[self.nonfinite] = True
        return bad


def frame_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``[start, stop)`` of True in a 1-d mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _missing_frames(array: zarr.Array[Any], keys: set[str], length: int) -> np.ndarray:
    """``(length,)`` bool: frames whose stored object (any along the other axes) is absent."""
    unit = storage_shape(array)
    extent = (length,) + tuple(array.shape[1:])
    missing = np.zeros(length, dtype=bool)
    if 0 in extent or 0 in unit:  # e.g. a (N, 0) action array of a recording with no action topic: no objects
        return missing
    grid = [range(-(-n // s)) for n, s in zip(extent, unit, strict=True)]
    base = array.store_path.path
    for coords in itertools.product(*grid):
        key = f"{base}/{array.metadata.encode_chunk_key(coords)}"
        if key not in keys:
            missing[coords[0] * unit[0]:(coords[0] + 1) * unit[0]] = True
    return missing


def _empty_inner_frames(array: zarr.Array[Any], keys: set[str], length: int, units: list[int]) -> np.ndarray:
    """``(length,)`` bool: frames whose inner chunk a shard's index lists as absent.

    Reads only the index at the end of each shard (the zarr v3 sharding spec: per inner chunk an
    ``(offset, nbytes)`` uint64 pair, both ``2**64 - 1`` when the chunk is absent, then a crc32c).
    A shard with a damaged index is left to the decode scan, which reports it.
    """
    sharding = _sharding(array)
    empty = np.zeros(length, dtype=bool)
    if sharding is None or [type(c) for c in sharding.index_codecs] != [BytesCodec, Crc32cCodec] \
            or sharding.index_location.value != "end":
        return empty
    inner, shard = tuple(sharding.chunk_shape), storage_shape(array)
    per_shard = tuple(s // c for s, c in zip(shard, inner, strict=True))
    size = int(np.prod(per_shard)) * 16 + 4
    store, base = array.store, array.store_path.path
    extent = (length,) + tuple(array.shape[1:])
    other = [range(-(-n // s)) for n, s in zip(extent[1:], shard[1:], strict=True)]

    shards = [(coords, key) for u in units for rest in itertools.product(*other)
              if (key := f"{base}/{array.metadata.encode_chunk_key(coords := (u, *rest))}") in keys]

    async def indexes() -> list[bytes | None]:
        # Concurrently: on object storage each is a round trip.
        limit = asyncio.Semaphore(INDEX_READS_IN_FLIGHT)

        async def one(key: str) -> bytes | None:
            async with limit:
                buf = await store.get(key, prototype=default_buffer_prototype(), byte_range=SuffixByteRequest(size))
            return None if buf is None else buf.to_bytes()

        return await asyncio.gather(*(one(key) for _, key in shards))

    for (coords, _), raw in zip(shards, sync(indexes()), strict=True):
        if raw is None or len(raw) != size:
            continue
        table = np.frombuffer(raw[:-4], dtype="<u8").reshape(per_shard + (2,))
        absent = (table == _EMPTY).all(axis=-1)
        for idx in zip(*np.nonzero(absent), strict=True):
            starts = [c * s + i * n for c, s, i, n in zip(coords, shard, idx, inner, strict=True)]
            if all(st < ext for st, ext in zip(starts, extent, strict=True)):  # inside the committed extent
                empty[starts[0]:min(starts[0] + inner[0], length)] = True
    return empty


def scan_array(array: zarr.Array[Any], keys: set[str] | None, length: int, *, units: list[int] | None = None,
               progress: Callable[[int], None] | None = None) -> ArrayScan:
    """Check that every stored object of the first ``length`` entries exists and decodes, and that
    float values are finite.

    Args:
        array: the zarr array.
        keys: the store's keys (:func:`list_keys`); None skips the checks for missing objects.
        length: entries along axis 0 to check (the committed frames or episodes).
        units: indices of the stored objects along axis 0 to read (all when None; ``--quick`` samples).
        progress: called with the number of stored objects read after each read.
    """
    result = ArrayScan(array.store_path.path, length)
    if length == 0:
        return result
    unit = storage_shape(array)[0]
    n_units = -(-length // unit)
    todo = list(range(n_units)) if units is None else sorted(u for u in set(units) if 0 <= u < n_units)
    if keys is not None:
        missing = _missing_frames(array, keys, length)
        if _sharding(array) is not None:
            missing |= _empty_inner_frames(array, keys, length, todo)
        result.missing = frame_runs(missing)
    float_kind = np.dtype(array.dtype).kind in "fc"
    frame_bytes = int(np.prod(array.shape[1:], dtype=np.int64)) * np.dtype(array.dtype).itemsize
    per_block = max(1, SCAN_BLOCK_BYTES // max(1, frame_bytes * unit))
    nonfinite: list[np.ndarray] = []
    for block in _contiguous_blocks(todo, per_block):
        for start, stop, exc in _read_ranges(array, block[0] * unit, min(length, (block[-1] + 1) * unit), unit,
                                             nonfinite if float_kind else None):
            reason = describe_error(exc)
            last = result.unreadable[-1] if result.unreadable else None
            if last is not None and last[1] == start and last[2] == reason:  # one line per damaged run
                result.unreadable[-1] = (last[0], stop, reason)
            else:
                result.unreadable.append((start, stop, reason))
        result.units += len(block)
        if progress is not None:
            progress(len(block))
    result.nonfinite = np.concatenate(nonfinite).tolist() if nonfinite else []
    return result


def _contiguous_blocks(units: list[int], size: int) -> Iterator[list[int]]:
    block: list[int] = []
    for u in units:
        if block and (u != block[-1] + 1 or len(block) == size):
            yield block
            block = []
        block.append(u)
    if block:
        yield block


def _read_ranges(array: zarr.Array[Any], start: int, stop: int, step: int,
                 nonfinite: list[np.ndarray] | None) -> Iterator[tuple[int, int, BaseException]]:
    """Read ``[start, stop)``; where that fails, narrow down to the ranges (of ``step``, then of the
    inner chunk) that do not decode, and yield each with its error."""
    try:
        values = np.asarray(array[start:stop])
    except Exception as exc:  # any decode failure of any codec: the point is to find and report it
        if stop - start <= step:
            inner = _sharding(array)
            inner_step = inner.chunk_shape[0] if inner is not None else step
            if inner_step >= stop - start:
                yield start, stop, exc
                return
            step = inner_step
        for a in range(start, stop, step):
            yield from _read_ranges(array, a, min(stop, a + step), step, nonfinite)
        return
    if nonfinite is not None:
        bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
        if bad.any():
            nonfinite.append(np.flatnonzero(bad) + start)


def sample_units(n_units: int, count: int) -> list[int]:
    """``count`` stored-object indices of ``n_units``: the first, the last and evenly spread ones between."""
    if n_units <= count:
        return list(range(n_units))
    return sorted(set(np.linspace(0, n_units - 1, count).round().astype(int).tolist()))


def storage_units(array: zarr.Array[Any], length: int) -> int:
    """Stored objects along axis 0 covering the first ``length`` entries."""
    return -(-length // storage_shape(array)[0]) if length else 0

