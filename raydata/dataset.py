"""Datasets of shards: many complete raydata stores under one folder or prefix, read as one store.

A dataset is a folder (or object-store prefix) holding shard stores and a small manifest,
``dataset.json`` (layout in docs/format.md). Shards are ordinary stores, each written by one worker
with the episode-atomic :class:`~raydata.store.StoreWriter`; only the manifest says which shards, and
how many of each shard's episodes, belong to the dataset, so a shard becomes part of a dataset in one
atomic write of the manifest (temporary file + rename locally, one PUT on object stores), made by one
process (the conversion driver, ``merge``, ``split``, ``filter``) after the shard has committed.

:func:`open_store` returns a :class:`DatasetReader` for a dataset and a
:class:`~raydata.store.StoreReader` for a single store; a dataset reader *is* a ``StoreReader`` (same
methods, frame and episode indices concatenated over shards in manifest order), so everything that
reads a store reads a dataset. A shard's episodes can be selected (``filter``) and marked as
validation episodes (``split``); both are recorded per shard, by the shard's own episode indices,
so reordering or adding shards never moves them.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import posixpath
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from raydata.errors import DatasetError as DatasetError
from raydata.errors import StoreError
from raydata.store import format as fmt
from raydata.store.codecs import IndexedFrames
from raydata.store.reader import StoreReader
from raydata.store.spec import StoreInfo
from raydata.store.stats import RunningStats
from raydata.urls import filesystem
from raydata.urls import is_url as _is_url
from raydata.urls import local_path as _local

MANIFEST = "dataset.json"
DATASET_FORMAT = "raydata-dataset"
DATASET_VERSION = 1
SPLITS = ("train", "val")


# -- URLs --------------------------------------------------------------------------------------------


def shard_url(root: str, path: str) -> str:
    """Where the manifest entry ``path`` lives: relative to the dataset ``root``, or absolute."""
    if _is_url(path) or os.path.isabs(path):
        return path
    if _is_url(root):
        return posixpath.normpath(root.rstrip("/") + "/" + path).replace(":/", "://", 1)
    return os.path.normpath(os.path.join(_local(root), path))


def relative_path(root: str, url: str) -> str:
    """``url`` as a manifest entry of a dataset at ``root``: relative where both are local or share a
    prefix, else absolute (so a merged dataset may reference shards of other datasets)."""
    if not _is_url(root) and not _is_url(url):
        return os.path.relpath(os.path.abspath(_local(url)), os.path.abspath(_local(root)))
    prefix = root.rstrip("/") + "/"
    return url[len(prefix):] if url.startswith(prefix) else url


def _fs(url: str, storage_options: dict[str, Any] | None) -> tuple[Any, str]:
    from raydata.store.group import check_reachable

    check_reachable(url, storage_options)  # a wrong endpoint, credentials or bucket: one line, not botocore's retries
    return filesystem(url, storage_options, error=DatasetError)


def manifest_url(root: str) -> str:
    return shard_url(root, MANIFEST) if not _is_url(root) else root.rstrip("/") + "/" + MANIFEST


def is_dataset(url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> bool:
    """Whether ``url`` holds a dataset manifest (a plain store does not)."""
    url = str(url)
    if not _is_url(url):
        return (Path(_local(url)) / MANIFEST).is_file()
    try:
        fs, path = _fs(manifest_url(url), storage_options)
        return bool(fs.isfile(path))
    except (OSError, ValueError):
        return False


#: Set to 1 (or pass ``allow_external=True``, or ``raydata --allow-external-shards``) to read shards a
#: manifest lists outside its dataset, such as the inputs a ``merge`` or ``filter`` references.
ALLOW_EXTERNAL_ENV = "RAYDATA_ALLOW_EXTERNAL_SHARDS"


def external_allowed(allow_external: bool | None = None) -> bool:
    """``allow_external`` if given, else whether :data:`ALLOW_EXTERNAL_ENV` is set to a true value."""
    if allow_external is not None:
        return bool(allow_external)
    return os.environ.get(ALLOW_EXTERNAL_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def _url_parts(url: str) -> tuple[str, str]:
    scheme, rest = url.split("://", 1)
    return scheme, posixpath.normpath("/" + rest.lstrip("/"))


def _realpath(path: str, parents: dict[str, str] | None = None) -> str:
    """``os.path.realpath`` of a normalised absolute ``path``; with ``parents`` (one dict per pass over
    a manifest) its folder's resolution is reused by the entries sharing it, so resolving 10,000 shards
    under ``shards/`` costs one ``lstat`` each, not one per path component."""
    folder, name = os.path.split(path)
    if parents is None or not os.path.isabs(path) or name in ("", ".", ".."):
        return os.path.realpath(path)
    if folder not in parents:
        parents[folder] = os.path.realpath(folder)
    joined = os.path.join(parents[folder], name)
    return os.path.realpath(joined) if os.path.islink(joined) else joined


def _resolved(root: str, path: str, parents: dict[str, str] | None = None) -> str:
    """Where manifest entry ``path`` really is: symlinks of the shard and its parents resolved locally,
    the key normalised on an object store (the identity of a shard, for duplicates and containment).
    ``parents`` (see :func:`_realpath`) also keeps the answer, for the next check of the same pass."""
    key = f"\0{root}\0{path}"  # never a folder's path
    if parents is not None and key in parents:
        return parents[key]
    target = shard_url(root, path)
    if _is_url(target):
        scheme, rest = _url_parts(target)
        resolved = f"{scheme}://{rest.lstrip('/')}"
    else:
        resolved = _realpath(os.path.abspath(_local(target)), parents)
    if parents is not None:
        parents[key] = resolved
    return resolved


def outside_dataset(root: str, path: str, parents: dict[str, str] | None = None) -> str | None:
    """Where manifest entry ``path`` of the dataset at ``root`` resolves, if that is not strictly inside
    the dataset folder or prefix (``../``, an absolute path or URL elsewhere, a symlink pointing out, the
    dataset folder itself); ``None`` for a shard inside it. ``parents``: see :func:`_realpath`."""
    target = _resolved(root, path, parents)
    if _is_url(root) != _is_url(target):
        return target
    if _is_url(root):
        (scheme, base), (tscheme, rest) = _url_parts(root), _url_parts(target)
        inside = scheme == tscheme and rest.startswith(base.rstrip("/") + "/")
    else:
        base = _realpath(os.path.abspath(_local(root)), parents)
        inside = target != base and os.path.commonpath([base, target]) == base
    return None if inside else target


def _outside_reason(target: str) -> str:
    return (f"resolves outside the dataset (to {target}); reading it needs `raydata --allow-external-shards` or "
            f"{ALLOW_EXTERNAL_ENV}=1")


def check_readable(root: str, path: str, allow_external: bool | None = None,
                   parents: dict[str, str] | None = None) -> None:
    """Refuse, in one line, to read shard ``path`` of the dataset at ``root`` if it lies outside the
    dataset and reading outside was not asked for (:func:`external_allowed`; ``parents``: :func:`_realpath`)."""
    target = outside_dataset(root, path, parents)
    if target is not None and not external_allowed(allow_external):
        raise DatasetError(f"{manifest_url(root)}: shard {path!r} {_outside_reason(target)}")


def write_refusal(root: str, entry: dict[str, Any]) -> str | None:
    """Why no command may write to the shard of manifest ``entry`` of the dataset at ``root`` (it lies
    outside the dataset, or is a ``merge`` / ``filter`` reference), or ``None`` for the dataset's own shard."""
    target = outside_dataset(root, entry["path"])
    if target is not None:
        return f"it resolves outside the dataset (to {target})"
    return "it is a read-only reference to another store (merge, filter)" if entry.get("reference") else None


def writable_shards(url: str, storage_options: dict[str, Any] | None = None) -> list[str]:
    """The shard URLs of the dataset at ``url`` for a command that rewrites them in place, after
    refusing (before anything is written) any shard outside the dataset: a merged or filtered dataset's
    references to its inputs are read-only, whatever the opt-in to read them."""
    manifest = read_manifest(url, storage_options)
    for entry in manifest["shards"]:
        why = write_refusal(url, entry)
        if why is not None:
            raise DatasetError(f"{manifest_url(url)}: refusing to write shard {entry['path']!r}: {why}; edit that "
                               "store itself")
    return [shard_url(url, e["path"]) for e in manifest["shards"]]


def _is_count(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and bool(value >= 0)


def _check_episode_fields(entry: dict[str, Any], field: str, bad: Any) -> None:
    """The optional per-episode fields a reader builds its index from without opening the shard:
    ``lengths`` (frames per episode, summing to ``frames``), ``episode_tasks`` (indices into the
    entry's ``tasks``), ``episode_sources``; one per recorded episode. ``bytes``: stored sizes."""
    n = int(entry["episodes"])
    lengths = entry.get("lengths")
    if lengths is not None:
        if not isinstance(lengths, list) or len(lengths) != n or not all(map(_is_count, lengths)):
            raise bad(f"{field}.lengths", f"must be a list of {n} non-negative frame counts (one per episode)")
        if entry.get("frames") is not None and sum(lengths) != entry["frames"]:
            raise bad(f"{field}.lengths", f"sum to {sum(lengths)} frames, the entry records {entry['frames']}")
    tasks = entry.get("episode_tasks")
    if tasks is not None:
        names = entry.get("tasks")
        count = len(names) if isinstance(names, list) else 0
        if not isinstance(tasks, list) or len(tasks) != n or not all(_is_count(t) and t < count for t in tasks):
            raise bad(f"{field}.episode_tasks", f"must be a list of {n} indices into the entry's {count} tasks")
    sources = entry.get("episode_sources")
    if sources is not None and not (isinstance(sources, list) and len(sources) == n
                                    and all(isinstance(x, str) for x in sources)):
        raise bad(f"{field}.episode_sources", f"must be a list of {n} strings (one per episode)")
    stored = entry.get("bytes")
    if stored is not None and not (isinstance(stored, dict) and _is_count(stored.get("total"))
                                   and isinstance(stored.get("arrays", {}), dict)
                                   and all(map(_is_count, stored.get("arrays", {}).values()))):
        raise bad(f"{field}.bytes", "must be an object {total: bytes, arrays: {path: bytes}}")


def _check_header(manifest: Any, where: str, allow_empty: bool, bad: Callable[[str, str], DatasetError]) -> list[Any]:
    """The ``shards`` list of ``manifest`` after checking its format, version, shards and split."""
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{where}: not a raydata dataset manifest (format is not {DATASET_FORMAT!r})")
    if manifest.get("version") != DATASET_VERSION:
        raise DatasetError(f"{where}: dataset manifest version {manifest.get('version')!r} is not supported "
                           f"(expected {DATASET_VERSION})")
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        raise bad("shards", "must be a list of {path, episodes, ...} entries")
    if not shards and not allow_empty:
        raise bad("shards", "is empty: a dataset lists at least one shard")
    if "split" in manifest and not isinstance(manifest["split"], dict):
        raise bad("split", "must be an object")
    return shards


def _check_chosen(entry: dict[str, Any], field: str, bad: Callable[[str, str], DatasetError]) -> None:
    """The optional ``select`` / ``val`` lists of an entry: distinct episode numbers of the shard."""
    n = int(entry["episodes"])
    for key in ("select", "val"):
        chosen = entry.get(key)
        if chosen is None:  # absent (or null): every episode / no validation episode
            continue
        if not isinstance(chosen, list):
            raise bad(f"{field}.{key}", f"must be a list of episode numbers, got {chosen!r}")
        listed: set[int] = set()
        for j, e in enumerate(chosen):
            if not _is_count(e) or e >= n:
                raise bad(f"{field}.{key}[{j}]", f"{e!r} is not an episode number 0..{n - 1} of the shard")
            if e in listed:
                raise bad(f"{field}.{key}[{j}]", f"episode {e} is listed twice")
            listed.add(e)


def _check_described(entry: dict[str, Any], field: str, bad: Callable[[str, str], DatasetError]) -> None:
    """The optional descriptive fields of an entry: ``reference``, ``geometry``, ``stats`` and the string lists."""
    if not isinstance(entry.get("reference", False), bool):
        raise bad(f"{field}.reference", "must be true or false")
    for key in ("geometry", "stats"):
        if entry.get(key) is not None and not isinstance(entry[key], dict):
            raise bad(f"{field}.{key}", "must be an object")
    if isinstance(entry.get("geometry"), dict) and not isinstance(entry["geometry"].get("cameras", {}), dict):
        raise bad(f"{field}.geometry.cameras", "must be an object")
    for key in ("sources", "missing", "tasks"):
        if entry.get(key) is not None and not (isinstance(entry[key], list)
                                               and all(isinstance(x, str) for x in entry[key])):
            raise bad(f"{field}.{key}", "must be a list of strings")


def _check_entry(entry: Any, field: str, bad: Callable[[str, str], DatasetError]) -> str:
    """The shard path of one ``shards`` entry after checking every field it records."""
    if not isinstance(entry, dict):
        raise bad(field, "must be an object {path, episodes, ...}")
    path: Any = entry.get("path")
    n: Any = entry.get("episodes")
    if not isinstance(path, str) or not path.strip():
        raise bad(f"{field}.path", "must be a non-empty string (the shard store)")
    if not _is_count(n):
        raise bad(f"{field}.episodes", f"must be a non-negative integer, got {n!r}")
    if entry.get("frames") is not None and not _is_count(entry["frames"]):
        raise bad(f"{field}.frames", f"must be a non-negative integer, got {entry['frames']!r}")
    _check_episode_fields(entry, field, bad)
    _check_chosen(entry, field, bad)
    _check_described(entry, field, bad)
    return path


def check_manifest(manifest: Any, root: str, allow_empty: bool = False,
                   parents: dict[str, str] | None = None) -> dict[str, Any]:
    """``manifest`` (parsed ``dataset.json`` of the dataset at ``root``) if its schema holds, else a
    :class:`DatasetError` of one line naming ``dataset.json`` and the field: known format and version,
    a non-empty ``shards`` list (``allow_empty``: a conversion's manifest before its first shard) of
    entries with a path (each store listed once), a non-negative episode count and, optionally,
    ``select`` / ``val`` lists of distinct episode numbers ``0 .. episodes-1``."""
    where = manifest_url(root)

    def bad(field: str, problem: str) -> DatasetError:
        return DatasetError(f"{where}: {field}: {problem}")

    shards = _check_header(manifest, where, allow_empty, bad)
    seen: dict[str, int] = {}
    parents = {} if parents is None else parents  # resolutions, reused by the reader's containment check
    for i, entry in enumerate(shards):
        field = f"shards[{i}]"
        path = _check_entry(entry, field, bad)
        identity = _resolved(root, path, parents)
        if identity in seen:
            raise bad(f"{field}.path", f"{path!r} is the same store as shards[{seen[identity]}] "
                                       f"({shards[seen[identity]]['path']!r}); a shard is listed once")
        seen[identity] = i
    return manifest


def read_manifest(root: str, storage_options: dict[str, Any] | None = None,
                  allow_empty: bool = False, parents: dict[str, str] | None = None) -> dict[str, Any]:
    """The dataset manifest at ``root``, its schema checked once (:func:`check_manifest`, which
    leaves its path resolutions in ``parents`` for the caller's containment checks)."""
    url = manifest_url(root)
    try:
        if _is_url(url):
            fs, path = _fs(url, storage_options)
            text = fs.cat_file(path).decode()
        else:
            text = Path(url).read_text()
        manifest = json.loads(text)
    except FileNotFoundError:
        raise DatasetError(f"{root}: no {MANIFEST} here (not a dataset)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{url}: cannot read the dataset manifest: {exc}") from None
    return check_manifest(manifest, root, allow_empty, parents)


def write_manifest(root: str, manifest: dict[str, Any], storage_options: dict[str, Any] | None = None) -> None:
    """Replace the manifest in one atomic step: rename of a complete temporary file, or one PUT."""
    data = json.dumps(manifest, indent=1, sort_keys=False).encode()
    url = manifest_url(root)
    if _is_url(url):
        fs, path = _fs(url, storage_options)
        fs.pipe_file(path, data)
        return
    target = Path(url)
    made = [d for d in [target.parent, *target.parent.parents] if not d.exists()]
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{MANIFEST}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        # A failed write (full disk, interrupt) leaves the old manifest, or no output at all.
        tmp.unlink(missing_ok=True)
        for d in made:  # innermost first: only the folders made here, and only while empty
            try:
                d.rmdir()
            except OSError:
                break
        raise


# -- shard summaries (small: metadata only, never frames) ---------------------------------------------


def geometry_summary(info: StoreInfo) -> dict[str, Any]:
    """What every shard of a dataset must share, from a store's attrs: cameras and their model,
    action and state dimensions, world frame."""
    return {
        "cameras": {cam: c.geometry() for cam, c in sorted(info.cameras.items())},
        "action_dim": info.action_dim,
        "state": info.state_dims(),
        "world_frame": info.world_frame,
    }


def check_compatible(reference: dict[str, Any], summary: dict[str, Any], where: str, ref_where: str) -> None:
    """Raise :class:`DatasetError` naming the camera and key where ``summary`` differs from ``reference``."""
    a, b = reference["cameras"], summary["cameras"]
    if sorted(a) != sorted(b):
        raise DatasetError(f"{where}: cameras {sorted(b)} differ from {sorted(a)} of {ref_where}")
    for cam in a:
        for key, value in a[cam].items():
            if b[cam].get(key) != value:
                raise DatasetError(f"{where}: camera {cam!r} has {key} {b[cam].get(key)!r}, but {ref_where} has "
                                   f"{value!r}")
    for key in ("action_dim", "state", "world_frame"):
        if reference.get(key) and summary.get(key) and reference[key] != summary[key]:
            raise DatasetError(f"{where}: {key} {summary[key]!r} differs from {reference[key]!r} of {ref_where}")


def store_digest(reader: StoreReader, episodes: int) -> str:
    """A content marker of a store's first ``episodes`` episodes: their ends and source ids (metadata,
    cheap to recompute); a shard rewritten or truncated since the manifest was made no longer matches."""
    h = hashlib.sha256(np.ascontiguousarray(reader.episode_ends[:episodes], dtype="<i8").tobytes())
    h.update("\n".join(reader.episode_sources[:episodes]).encode())
    return "sha256:" + h.hexdigest()[:32]


def episode_fields(reader: StoreReader, episodes: int, sources: Sequence[str] | None = None) -> dict[str, Any]:
    """What a :class:`DatasetReader` indexes a shard by without opening it, for the store's first
    ``episodes`` episodes: their lengths and task indices, their source ids where they are not the
    entry's ``sources`` (a conversion lists the sources it was assigned, some may have failed)."""
    ends = reader.episode_ends[:episodes]
    held = reader.episode_sources[:episodes]
    fields: dict[str, Any] = {
        "lengths": np.diff(ends, prepend=0).astype(int).tolist(),
        "episode_tasks": reader.episode_task_index[:episodes].astype(int).tolist(),
    }
    if sources is not None and list(sources) != held:
        fields["episode_sources"] = held
    return fields


def stored_bytes(reader: StoreReader) -> dict[str, Any]:
    """A manifest entry's ``bytes`` (what ``info`` shows): the store's stored bytes, in all and per
    camera image array."""
    rgb = [fmt.camera_array(cam, "rgb") for cam in reader.cameras]
    return {"total": reader.nbytes_stored(),
            "arrays": {path: int(reader.array(path).nbytes_stored()) for path in rgb if reader.has_array(path)}}


def shard_entry(reader: StoreReader, path: str, sources: Sequence[str] | None = None) -> dict[str, Any]:
    """The manifest entry of a committed store at ``path`` (relative to the dataset): episode and
    frame counts, the content marker, geometry summary, tasks, stats, bytes stored and the
    per-episode fields of :func:`episode_fields`; ``sources`` are the source ids it was assigned (a conversion's resume
    key; defaults to those it holds)."""
    n = reader.num_episodes
    keys = ["action"] + [f"state/{k}" for k in reader.state_keys]
    return {
        "path": path,
        "episodes": n,
        "frames": reader.num_frames,
        "digest": store_digest(reader, n),
        "sources": list(sources) if sources is not None else reader.episode_sources,
        "tasks": reader.tasks,
        "fps": reader.fps,
        "geometry": geometry_summary(reader.info),
        "stats": {key: reader.stats(key).to_dict() for key in keys} if n else {},
        **episode_fields(reader, n, sources),
        "bytes": stored_bytes(reader),
    }


def _merged_stats(entries: Iterable[dict[str, Any]]) -> dict[str, Any]:
    merged: dict[str, RunningStats] = {}
    for entry in entries:
        if entry.get("select") is not None:
            return {}  # a selection's stats need the frames; readers recompute them
        for key, d in entry.get("stats", {}).items():
            s = RunningStats.from_dict(d)
            merged[key] = merged[key].merge(s) if key in merged else s
    return {key: s.to_dict() for key, s in merged.items()}


def build_manifest(entries: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    """A complete manifest from shard entries: totals, the shared geometry, merged tasks and stats."""
    tasks: list[str] = []
    for entry in entries:
        tasks.extend(t for t in entry.get("tasks", []) if t not in tasks)
    geometry = next((e["geometry"] for e in entries if e.get("episodes")), None)
    return {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "store_format_version": fmt.FORMAT_VERSION,
        "episodes": sum(len(_selected(e)) for e in entries),
        "frames": sum(e.get("frames", 0) for e in entries if e.get("select") is None),
        "fps": next((e.get("fps") for e in entries if e.get("episodes")), None),
        "geometry": geometry,
        "tasks": tasks,
        "stats": _merged_stats(entries),
        **extra,
        "shards": entries,
    }


def recorded_sources(entry: dict[str, Any]) -> list[str] | None:
    """The source ids of the episodes of a manifest entry, where the entry records them (entries
    written with ``lengths`` do: in ``episode_sources``, else ``sources`` are exactly those held)."""
    if entry.get("episode_sources") is not None:
        return list(entry["episode_sources"])
    if entry.get("lengths") is not None and entry.get("sources") is not None:
        return list(entry["sources"])
    return None


def _selected(entry: dict[str, Any]) -> list[int]:
    select = entry.get("select")
    return list(range(entry["episodes"])) if select is None else [int(e) for e in select]


# -- reading ------------------------------------------------------------------------------------------


#: Shards a :class:`DatasetReader` (and each streamed array over it) keeps open at once, least
#: recently read closed first: an open shard holds zarr handles and its cached low-dimensional arrays.
MAX_OPEN_SHARDS = 1024


class _ConcatArray:
    """One per-frame array over all shards, as ``StoreReader.array`` returns a zarr array: shape,
    dtype, ``nbytes_stored()`` and first-axis indexing (ints, slices, integer arrays)."""

    def __init__(self, reader: DatasetReader, path: str) -> None:
        self.reader, self.path = reader, path
        first = reader.shard(reader.first_shard).array(path)
        self.shape = (reader.num_frames,) + tuple(first.shape[1:])
        self.dtype = first.dtype
        self.chunks = first.chunks

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key: Any) -> np.ndarray:
        if isinstance(key, tuple):
            head, rest = key[0], key[1:]
            return self[head][(slice(None),) + rest] if not isinstance(head, (int, np.integer)) else self[head][rest]
        if isinstance(key, slice):
            start, stop, step = key.indices(self.shape[0])
            out = self.reader.read(self.path, start,
                                   max(start, stop)) if step == 1 else self[np.arange(start, stop, step)]
            return out
        if isinstance(key, (int, np.integer)):
            i = int(key) + (self.shape[0] if key < 0 else 0)
            return self.reader.read(self.path, i, i + 1)[0]
        return self.reader.gather(self.path, np.asarray(key, dtype=np.int64))

    def nbytes_stored(self) -> int:
        """Summed from the manifest's recorded sizes; shards without one are opened and listed."""
        total = 0
        for s, entry in enumerate(self.reader.entries):
            recorded = (entry.get("bytes") or {}).get("arrays", {}).get(self.path)
            total += int(recorded) if recorded is not None else self.reader.shard(s).array(self.path).nbytes_stored()
        return total


class DatasetReader(StoreReader):
    """A dataset read as one store: episodes of the shards (their selected episodes, in manifest
    order) concatenated. ``split="train"|"val"`` keeps only that side of the recorded split.

    Opening reads the manifest only: the frame and episode index, tasks, stats and sizes come from
    its per-shard entries (``lengths``, ``episode_tasks``, ... of :func:`shard_entry`), and a shard is
    opened when its frames or arrays are first read (:meth:`shard`; the first shard at once, for the
    cameras' attrs), then checked against its entry: a shard whose episodes or geometry differ from
    what the manifest records is one :class:`DatasetError` line. Entries of older manifests without
    ``lengths`` are opened at once, as before.

    A shard outside the dataset (``../``, an absolute path, a symlink out: a ``merge`` or ``filter``
    references its inputs so) is refused unless ``allow_external`` (default: :data:`ALLOW_EXTERNAL_ENV`).
    ``manifest`` reads that manifest as if it were at ``url`` (a dataset about to be written)."""

    def __init__(self, url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
                 split: str | None = None, allow_external: bool | None = None,
                 manifest: dict[str, Any] | None = None) -> None:
        self.url = str(url)
        self.storage_options = storage_options
        parents: dict[str, str] = {}  # path resolutions of the schema check, reused for containment
        self.manifest = (read_manifest(self.url, storage_options, parents=parents) if manifest is None
                         else check_manifest(manifest, self.url, parents=parents))
        if split is not None and split not in SPLITS:
            raise DatasetError(f"{self.url}: unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        if split is not None and "split" not in self.manifest:
            raise DatasetError(f"{self.url}: no split recorded (run `raydata split {self.url} --val 0.1`)")
        self.split = split
        self.entries: list[dict[str, Any]] = self.manifest["shards"]
        for entry in self.entries:
            check_readable(self.url, entry["path"], allow_external, parents)
        self.shard_urls = [shard_url(self.url, e["path"]) for e in self.entries]
        self._open: OrderedDict[int, StoreReader] = OrderedDict()
        nonempty = [s for s, e in enumerate(self.entries) if e["episodes"]]
        if not nonempty:
            raise DatasetError(f"{self.url}: the dataset has no episodes")
        self.first_shard = nonempty[0]
        # Older manifests record no episode lengths: those shards are opened now, many at once (on an
        # object store opening is a few latency-bound small reads).
        eager = [s for s in range(len(self.entries)) if self.entries[s].get("lengths") is None]
        with ThreadPoolExecutor(max_workers=min(16, max(1, len(eager)))) as pool:
            opened = list(pool.map(self._opened, eager))
        self._reference: tuple[dict[str, Any], str] | None = None
        first = self.entries[self.first_shard]
        if first.get("geometry") is None:  # older manifests: the first shard's own geometry
            first_reader = opened[eager.index(self.first_shard)] if self.first_shard in eager else None
            self._reference = (geometry_summary((first_reader or self._opened(self.first_shard)).info), first["path"])
        else:
            self._reference = (first["geometry"], first["path"])
        for s in nonempty:
            if self.entries[s].get("geometry") is not None:  # recorded: compared without opening
                check_compatible(self._reference[0], self.entries[s]["geometry"],
                                 f"{self.url}: shard {self.entries[s]['path']}", f"shard {self._reference[1]}")
        ends: dict[int, np.ndarray] = {}
        for s, reader in zip(eager, opened, strict=True):
            self._keep(s, self._verified(s, reader))
            ends[s] = reader.episode_ends[: self.entries[s]["episodes"]]
        self._build_index(ends)
        self._lowdim: dict[str, np.ndarray] = {}
        self.info = self._merged_info()
        self.root = None  # type: ignore[assignment]  # no single zarr group: use array() / read()

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers open the shards they read themselves (zarr handles do not cross processes).
        return {**self.__dict__, "_open": OrderedDict(), "_lowdim": {}}

    # -- shards ------------------------------------------------------------------------------------
    def _opened(self, s: int) -> StoreReader:
        entry = self.entries[s]
        try:
            return StoreReader(self.shard_urls[s], self.storage_options)
        except StoreError as exc:
            raise DatasetError(f"{self.url}: shard {entry['path']} listed in {MANIFEST} cannot be opened: "
                               f"{exc}") from None

    def _verified(self, s: int, reader: StoreReader) -> StoreReader:
        """``reader`` of shard ``s`` if it holds what the manifest entry records, else one line."""
        entry = self.entries[s]
        n, where = entry["episodes"], f"{self.url}: shard {entry['path']}"
        if reader.num_episodes < n:
            raise DatasetError(f"{where} has {reader.num_episodes} committed episodes, the manifest records {n}")
        recorded = entry.get("lengths")
        if recorded is not None:
            actual = np.diff(reader.episode_ends[:n], prepend=0)
            if not np.array_equal(actual, recorded):
                e = int(np.flatnonzero(actual != np.asarray(recorded))[0])
                raise DatasetError(f"{where}: episode {e} has {int(actual[e])} frames, {MANIFEST} records "
                                   f"{recorded[e]} (the shard changed after it was recorded; run `raydata validate`)")
        if n and self._reference is not None:
            check_compatible(self._reference[0], geometry_summary(reader.info), where, f"shard {self._reference[1]}")
        return reader

    def _keep(self, s: int, reader: StoreReader) -> StoreReader:
        self._open[s] = reader
        self._open.move_to_end(s)
        while len(self._open) > MAX_OPEN_SHARDS:
            self._open.popitem(last=False)
        return reader

    def shard(self, s: int) -> StoreReader:
        """The reader of shard ``s`` (manifest order), opened on first use and checked against its
        entry (:class:`DatasetError`: missing, fewer episodes, other lengths or geometry)."""
        reader = self._open.get(s)
        if reader is not None:
            self._open.move_to_end(s)
            return reader
        return self._keep(s, self._verified(s, self._opened(s)))

    @property
    def shards(self) -> list[tuple[dict[str, Any], StoreReader]]:
        """(manifest entry, reader) of every shard: opens them all (see :meth:`shard` for one)."""
        return [(entry, self.shard(s)) for s, entry in enumerate(self.entries)]

    def _episodes_of(self, entry: dict[str, Any]) -> list[int]:
        chosen = _selected(entry)  # in range and distinct: check_manifest
        if self.split is None:
            return chosen
        val = set(int(e) for e in entry.get("val", []))
        return [e for e in chosen if (e in val) == (self.split == "val")]

    def _build_index(self, opened_ends: dict[int, np.ndarray]) -> None:
        # One row per stored episode kept: shard, local episode, local frame range; runs of
        # consecutive episodes of a shard are merged into segments, so a read is one call per shard.
        rows: list[tuple[int, int, int, int]] = []
        for s, entry in enumerate(self.entries):
            ends = opened_ends[s] if s in opened_ends else np.cumsum(np.asarray(entry["lengths"], dtype=np.int64))
            starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
            rows.extend((s, e, int(starts[e]), int(ends[e])) for e in self._episodes_of(entry))
        if not rows:
            raise DatasetError(f"{self.url}: the {self.split} split has no episodes" if self.split
                               else f"{self.url}: the dataset has no episodes (every selection is empty)")
        self._episode_rows = rows
        lengths = np.asarray([b - a for _, _, a, b in rows], dtype=np.int64)
        self.episode_ends = np.cumsum(lengths)
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)
        segments: list[list[int]] = []  # [shard, local start, local stop, global start]
        for (s, _, a, b), g in zip(rows, self.episode_starts, strict=True):
            if segments and segments[-1][0] == s and segments[-1][2] == a:
                segments[-1][2] = b
            else:
                segments.append([s, a, b, int(g)])
        self._segments = segments
        self._segment_starts = np.asarray([seg[3] for seg in segments], dtype=np.int64)

    def _shard_tasks(self, s: int) -> list[str]:
        tasks = self.entries[s].get("tasks")
        return list(tasks) if tasks is not None else self.shard(s).tasks

    def _merged_info(self) -> StoreInfo:
        first = self.shard(self.first_shard)
        tasks: list[str] = []
        for s in range(len(self.entries)):
            tasks.extend(t for t in self._shard_tasks(s) if t not in tasks)
        source: dict[str, Any] = {"dataset": self.url, "shards": [e["path"] for e in self.entries]}
        if self.split:
            source["split"] = self.split
        return first.info.replace(tasks=tuple(tasks), stats={}, source=source)

    # -- structure ---------------------------------------------------------------------------------
    @property
    def num_shards(self) -> int:
        return len(self.entries)

    def episode_location(self, episode: int) -> tuple[str, int]:
        """(shard URL, the shard's own episode index) of dataset episode ``episode``."""
        s, e, _, _ = self._episode_rows[episode]
        return self.shard_urls[s], e

    def has_array(self, path: str) -> bool:
        """Whether the first shard has ``path`` (the others share its layout: a shard without it is
        one line when read)."""
        return self.shard(self.first_shard).has_array(path)

    def array(self, path: str) -> _ConcatArray:  # type: ignore[override]
        if not self.has_array(path):
            raise StoreError(f"{self.url}: array {path} is missing in shard {self.entries[self.first_shard]['path']}")
        return _ConcatArray(self, path)

    @functools.cached_property
    def episode_task_index(self) -> np.ndarray:
        index = {t: i for i, t in enumerate(self.info.tasks)}
        remap: dict[int, np.ndarray] = {}
        per_shard: dict[int, np.ndarray] = {}
        out = np.empty(len(self._episode_rows), dtype=np.int64)
        for row, (s, e, _, _) in enumerate(self._episode_rows):
            if s not in remap:
                entry = self.entries[s]
                remap[s] = np.asarray([index[t] for t in self._shard_tasks(s)], dtype=np.int64)
                recorded = entry.get("episode_tasks")
                per_shard[s] = (np.asarray(recorded, dtype=np.int64) if recorded is not None and entry.get("tasks")
                                is not None else self.shard(s).episode_task_index)
            out[row] = remap[s][per_shard[s][e]]
        return out

    @functools.cached_property
    def episode_sources(self) -> list[str]:
        def sources(s: int) -> list[str]:
            recorded = recorded_sources(self.entries[s])
            return recorded if recorded is not None else self.shard(s).episode_sources

        cache: dict[int, list[str]] = {}
        return [(cache[s] if s in cache else cache.setdefault(s, sources(s)))[e] for s, e, _, _ in self._episode_rows]

    # -- frames ------------------------------------------------------------------------------------
    def _pieces(self, start: int, stop: int) -> list[tuple[StoreReader, int, int]]:
        out = []
        i = max(int(np.searchsorted(self._segment_starts, start, side="right")) - 1, 0)
        while i < len(self._segments) and start < stop:
            s, a, b, g = self._segments[i]
            lo, hi = a + (start - g), min(b, a + (stop - g))
            if hi > lo:
                out.append((self.shard(s), lo, hi))
                start = g + (hi - a)
            i += 1
        return out

    def read(self, path: str, start: int, stop: int) -> np.ndarray:
        if not 0 <= start <= stop <= self.num_frames:
            raise IndexError(f"{self.url}: frames [{start}, {stop}) outside the committed 0..{self.num_frames}")
        pieces = [reader.read(path, lo, hi) for reader, lo, hi in self._pieces(start, stop)]
        if not pieces:
            first = self.shard(self.first_shard).array(path)
            return np.empty((0,) + tuple(first.shape[1:]), first.dtype)
        return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)

    def gather(self, path: str, frames: np.ndarray) -> np.ndarray:
        """Frames at arbitrary indices, one read per contiguous run (sorted runs read forwards)."""
        frames = np.asarray(frames, dtype=np.int64)
        arr = self.array(path)
        out = np.empty((len(frames),) + arr.shape[1:], dtype=arr.dtype)
        if not len(frames):
            return out
        order = np.argsort(frames, kind="stable")
        sorted_frames = frames[order]
        breaks = np.flatnonzero(np.diff(sorted_frames) != 1) + 1
        for run in np.split(np.arange(len(frames)), breaks):
            lo, hi = int(sorted_frames[run[0]]), int(sorted_frames[run[-1]]) + 1
            out[order[run]] = self.read(path, lo, hi)
        return out

    def lowdim(self, path: str) -> np.ndarray:
        values = self._lowdim.get(path)
        if values is None:
            values = self.read(path, 0, self.num_frames)
            values.setflags(write=False)
            self._lowdim[path] = values
        return values

    # -- statistics, tasks ---------------------------------------------------------------------------
    def _entry_stats(self, s: int, key: str) -> RunningStats | None:
        """Stats of shard ``s``'s recorded episodes: from its entry, else from the shard (``None``
        when the shard holds more episodes than recorded: its stats would cover too much)."""
        entry = self.entries[s]
        recorded = (entry.get("stats") or {}).get(key)
        if recorded is not None:
            try:
                return RunningStats.from_dict(recorded)
            except (KeyError, TypeError, ValueError) as exc:
                raise DatasetError(f"{manifest_url(self.url)}: shards[{s}].stats.{key}: malformed ({exc})") from None
        reader = self.shard(s)
        return reader.stats(key) if entry["episodes"] == reader.num_episodes else None

    def stats(self, key: str = "action") -> RunningStats:
        """Merged exactly from the shards' recorded stats when whole shards are read; else from the frames."""
        if self.split is None and all(e.get("select") is None for e in self.entries):
            merged: RunningStats | None = None
            for s, entry in enumerate(self.entries):
                if not entry["episodes"]:
                    continue
                part = self._entry_stats(s, key)
                if part is None:
                    break
                merged = part if merged is None else merged.merge(part)
            else:
                if merged is not None:
                    return merged
        path = fmt.ACTION if key == "action" else f"data/{key}"
        return RunningStats.of(self.lowdim(path))

    def task_embeddings(self) -> np.ndarray | None:
        """Rows of the dataset's tasks from the shards' tables, opening shards (in manifest order)
        only until every task has a row; ``None`` if a task has none."""
        rows: dict[str, np.ndarray] = {}
        for s in range(len(self.entries)):
            if all(t in rows for t in self.tasks):
                break
            if all(t in rows for t in self._shard_tasks(s)):
                continue
            reader = self.shard(s)
            table = reader.task_embeddings()
            if table is None:
                return None
            rows.update({t: table[i] for i, t in enumerate(reader.tasks) if i < len(table) and t not in rows})
        if any(t not in rows for t in self.tasks):
            return None
        return np.stack([rows[t] for t in self.tasks])

    def nbytes_stored(self) -> int:
        """Summed from the manifest's recorded sizes; shards without one are opened and listed."""
        return int(sum(int(e["bytes"]["total"]) if e.get("bytes") else self.shard(s).nbytes_stored()
                       for s, e in enumerate(self.entries)))


def open_store(url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
               split: str | None = None, allow_external: bool | None = None) -> StoreReader:
    """A reader for a single store or a dataset of shards at ``url`` (same interface).

    ``split`` (``"train"`` or ``"val"``) reads one side of a dataset's recorded split.
    ``allow_external`` lets a dataset read shards outside its folder or prefix (default: only with
    :data:`ALLOW_EXTERNAL_ENV` set; see :class:`DatasetReader`).
    """
    if is_dataset(url, storage_options):
        return DatasetReader(url, storage_options, split=split, allow_external=allow_external)
    if split is not None:
        raise DatasetError(f"{url}: a single store has no recorded split; make a dataset first "
                           f"(`raydata merge {url} -o DATASET`, then `raydata split DATASET`)")
    return StoreReader(url, storage_options)


# -- validation ---------------------------------------------------------------------------------------


def validate_dataset(url: str, storage_options: dict[str, Any] | None = None, check_rays: bool = True,
                     allow_external: bool | None = None, **checks: Any) -> list[Any]:
    """Problems of a dataset: its manifest, each listed shard (missing: one line; else every check of
    :func:`~raydata.store.validate_store`, prefixed by the shard), content markers and compatibility.
    A shard outside the dataset is one error unless ``allow_external`` (see :class:`DatasetReader`)."""
    from raydata.store.validate import Problem, validate_store

    try:
        manifest = read_manifest(url, storage_options)
    except DatasetError as exc:
        where = manifest_url(url)
        return [Problem("error", where, str(exc).removeprefix(f"{where}: ").removeprefix(f"{url}: "))]
    problems: list[Problem] = []
    reference: tuple[dict[str, Any], str] | None = None
    seen_sources: dict[str, str] = {}
    for entry in manifest["shards"]:
        where = f"{MANIFEST}: shard {entry['path']}"
        target = shard_url(url, entry["path"])
        elsewhere = outside_dataset(url, entry["path"])
        if elsewhere is not None and not external_allowed(allow_external):
            problems.append(Problem("error", where, _outside_reason(elsewhere)))
            continue
        try:
            reader = StoreReader(target, storage_options)
        except StoreError as exc:
            missing = "no zarr store here" in str(exc)
            problems.append(Problem("error", where,
                                    "missing (listed in the manifest, not on storage)" if missing else str(exc)))
            continue
        for p in validate_store(target, storage_options, check_rays=check_rays, **checks):
            problems.append(Problem(p.severity, f"shard {entry['path']}: {p.where}", p.message))
        n = entry["episodes"]
        if reader.num_episodes < n:
            problems.append(Problem("error", where,
                                    f"{reader.num_episodes} committed episodes, the manifest records {n}"))
            continue
        if entry.get("digest") and store_digest(reader, n) != entry["digest"]:
            problems.append(Problem("error", where, "episode ends or sources differ from the manifest's digest "
                                                    "(the shard was rewritten after it was recorded)"))
        for message in _recorded_mismatches(entry, reader):
            problems.append(Problem("error", where, message))
        if n:
            summary = geometry_summary(reader.info)
            if reference is None:
                reference = (summary, entry["path"])
            else:
                try:
                    check_compatible(reference[0], summary, where, f"shard {reference[1]}")
                except DatasetError as exc:
                    problems.append(Problem("error", where, str(exc).removeprefix(f"{where}: ")))
            for e in _selected(entry):
                if 0 <= e < reader.num_episodes:
                    source = reader.episode_sources[e]
                    if source in seen_sources:
                        problems.append(Problem("error", where,
                                                f"episode {e} ({source}) is also in shard {seen_sources[source]}"))
                    seen_sources[source] = entry["path"]
    return problems


def _recorded_mismatches(entry: dict[str, Any], reader: StoreReader) -> list[str]:
    """Where the per-episode fields a lazy reader indexes by (:func:`episode_fields`) disagree with
    the shard: each a line naming the first episode that differs."""
    n, out = entry["episodes"], []
    fresh = episode_fields(reader, n, entry.get("sources"))
    for key, what in (("lengths", "frames"), ("episode_tasks", "task index")):
        recorded = entry.get(key)
        if recorded is not None and recorded != fresh[key]:
            e = next(i for i, (a, b) in enumerate(zip(recorded, fresh[key], strict=True)) if a != b)
            out.append(f"episode {e} has {what} {fresh[key][e]}, {MANIFEST} records {recorded[e]} ({key}; readers "
                       "index the shard by it: the shard changed after it was recorded)")
    return out


def validate_any(url: str, storage_options: dict[str, Any] | None = None, check_rays: bool = True,
                 **checks: Any) -> list[Any]:
    """:func:`validate_dataset` for a dataset, :func:`~raydata.store.validate_store` for a store;
    ``checks`` (``quick``, ``progress``) go to each store's validation."""
    if is_dataset(url, storage_options):
        return validate_dataset(url, storage_options, check_rays, **checks)
    from raydata.store.validate import validate_store

    return validate_store(url, storage_options, check_rays=check_rays, **checks)


# -- editing ------------------------------------------------------------------------------------------


def refresh_manifest(url: str, storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Re-read every shard's counts, geometry and stats into the manifest (after an in-place edit such
    as ``raydata rays --patch-size``), keeping what only the manifest knows (sources, selection, split)."""
    manifest = read_manifest(url, storage_options)
    entries = []
    for entry, shard in zip(manifest["shards"], writable_shards(url, storage_options), strict=True):
        reader = StoreReader(shard, storage_options)
        fresh = shard_entry(reader, entry["path"], entry.get("sources"))
        fresh["episodes"], fresh["frames"] = entry["episodes"], entry.get("frames", fresh["frames"])
        fresh["digest"] = store_digest(reader, entry["episodes"])
        if entry["episodes"] != reader.num_episodes:
            fresh["stats"] = entry.get("stats", {})
        fields = episode_fields(reader, entry["episodes"], entry.get("sources"))
        kept = {k: v for k, v in entry.items() if k != "episode_sources"}
        entries.append({**kept, **{k: fresh[k] for k in ("digest", "geometry", "stats", "tasks", "fps", "bytes")},
                        **fields,
                        "frames": int(sum(fields["lengths"]))})
    extra = {k: v for k, v in manifest.items() if k in ("split",)}
    manifest = build_manifest(entries, **extra)
    write_manifest(url, manifest, storage_options)
    return manifest


def recompute_dataset_rays(url: str, cameras: list[str] | None = None, patch_size: int | None = None,
                           progress: Any = None, storage_options: dict[str, Any] | None = None) -> dict[str, int]:
    """:func:`~raydata.store.recompute_rays` over a store, or over every shard of a dataset (then
    the manifest's geometry is refreshed); returns frames recomputed per camera."""
    from raydata.store.update import recompute_rays

    if not is_dataset(url, storage_options):
        return recompute_rays(url, cameras, patch_size, progress=progress, storage_options=storage_options)
    done: dict[str, int] = {}
    for shard in writable_shards(url, storage_options):  # refuses a shard outside before the first write
        for cam, n in recompute_rays(shard, cameras, patch_size, progress=progress,
                                     storage_options=storage_options).items():
            done[cam] = done.get(cam, 0) + n
    refresh_manifest(url, storage_options)
    return done


def _reference(entry: dict[str, Any], shard: str, out: str) -> dict[str, Any]:
    """``entry`` of the store at ``shard`` as a read-only reference of a new dataset at ``out``: its
    path rebased, and marked so that no command writes through it (:func:`writable_shards`)."""
    return {**entry, "path": relative_path(out, shard), "reference": True}


def _inputs_entries(url: str, out: str, storage_options: dict[str, Any] | None,
                    allow_external: bool | None = None) -> list[tuple[str, dict[str, Any]]]:
    """(name for messages, manifest entry rebased onto a dataset at ``out``) for each store of ``url``;
    a dataset's shards outside that dataset only with ``allow_external`` (:func:`check_readable`)."""
    if is_dataset(url, storage_options):
        entries = read_manifest(url, storage_options)["shards"]
        for entry in entries:
            check_readable(url, entry["path"], allow_external)
        return [(f"{url} shard {entry['path']}", _reference(entry, shard_url(url, entry["path"]), out))
                for entry in entries]
    try:
        reader = StoreReader(url, storage_options)
    except StoreError as exc:
        raise DatasetError(f"{url}: neither a dataset nor a store: {exc}") from None
    return [(url, _reference(shard_entry(reader, url), url, out))]


def _check_entries(out: str, entries: list[tuple[str, dict[str, Any]]], storage_options: dict[str, Any] | None) -> None:
    """Refuse, by name, stores whose cameras, patch size or dimensions differ, or an episode listed twice."""
    reference: tuple[dict[str, Any], str] | None = None
    seen: dict[str, str] = {}
    for name, entry in entries:
        # From the entry where it records them (readers check each shard against it when opened).
        sources = recorded_sources(entry)
        reader = (StoreReader(shard_url(out, entry["path"]), storage_options)
                  if sources is None or entry.get("geometry") is None else None)
        summary = entry["geometry"] if reader is None else geometry_summary(reader.info)
        if reference is None:
            reference = (summary, name)
        else:
            check_compatible(reference[0], summary, name, reference[1])
        held = sources if sources is not None else reader.episode_sources  # type: ignore[union-attr]
        for e in _selected(entry):
            source = held[e]
            if source in seen:
                raise DatasetError(f"episode {source} is in both {seen[source]} and {name}")
            seen[source] = name


def _refuse_existing(out: str, storage_options: dict[str, Any] | None) -> None:
    """A new manifest goes only where a store writer could write: a new location or an empty directory
    (never a file, a path under a file, or among a directory's files)."""
    from raydata.store.target import STORE, check_target

    if is_dataset(out, storage_options):
        raise DatasetError(f"{out}: a dataset exists here already; choose a new output")
    if check_target(out, storage_options) == STORE:
        raise DatasetError(f"{out}: a store exists here; choose a new output")


def merge(inputs: Sequence[str], out: str, storage_options: dict[str, Any] | None = None,
          allow_external: bool | None = None) -> dict[str, Any]:
    """A dataset at ``out`` referencing every shard of ``inputs`` (stores or datasets), in order.

    Nothing is copied: the manifest lists the input stores (relative paths where possible) as
    read-only references (``"reference": true``): reading them from ``out`` needs the opt-in of
    :class:`DatasetReader` where they lie outside it, and no command writes through them. Task lists
    are joined by name when read. Shards with other cameras, image sizes, patch sizes, distortion
    model, dimensions or world frame are refused by name, as is an episode in two inputs. Nothing is
    written unless every check passes.
    """
    if not inputs:
        raise DatasetError("merge needs at least one input")
    _refuse_existing(out, storage_options)
    named = [e for url in inputs for e in _inputs_entries(url, out, storage_options, allow_external)]
    _check_entries(out, named, storage_options)
    manifest = build_manifest([entry for _, entry in named])
    write_manifest(out, manifest, storage_options)
    return manifest


#: More episodes than one selection can name: a range beyond it is a typo, not a dataset.
MAX_SELECTED_EPISODES = 10_000_000


def parse_episodes(text: str, count: int | None = None) -> list[int]:
    """``"0,3,5-9"`` -> ``[0, 3, 5, 6, 7, 8, 9]``.

    Ranges are checked before they are expanded: an empty one (``9-5``) is refused, and so is one
    reaching past ``count - 1`` when ``count`` (the episodes there are) is given, or spanning more
    than :data:`MAX_SELECTED_EPISODES`, so ``0-99999999999`` is one line, not a list of that length.
    """
    out: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
            else:
                lo = hi = int(part)
        except ValueError:
            raise DatasetError(f"--episodes: {part!r} is not an episode number or range like 5-9") from None
        if hi < lo:
            raise DatasetError(f"--episodes: {part!r} is an empty range (write it low-high, like {hi}-{lo})")
        if count is not None and not (lo >= 0 and hi < count):
            raise DatasetError(f"--episodes: {part!r} is out of range (there are episodes 0..{count - 1})")
        if hi - lo >= MAX_SELECTED_EPISODES:
            raise DatasetError(f"--episodes: {part!r} spans more than {MAX_SELECTED_EPISODES:,} episodes")
        out.extend(range(lo, hi + 1))
    return out


def filter_episodes(url: str, out: str, episodes: Sequence[int] | None = None, tasks: Sequence[str] | None = None,
                    storage_options: dict[str, Any] | None = None,
                    allow_external: bool | None = None) -> dict[str, Any]:
    """A dataset at ``out`` holding the chosen episodes of ``url`` (a store or dataset), by dataset
    episode index and/or task name, as per-shard selections of read-only references (nothing is
    copied; see :func:`merge`). The manifest is written once, after every check and its stats."""
    if episodes is None and tasks is None:
        raise DatasetError("filter needs --episodes or --task")
    _refuse_existing(out, storage_options)
    reader = open_store(url, storage_options, allow_external=allow_external)
    keep = np.ones(reader.num_episodes, dtype=bool)
    if episodes is not None:
        bad = [e for e in episodes if not 0 <= e < reader.num_episodes]
        if bad:
            raise DatasetError(f"{url}: episode {bad[0]} out of range (0..{reader.num_episodes - 1})")
        chosen = np.zeros_like(keep)
        chosen[list(episodes)] = True
        keep &= chosen
    if tasks is not None:
        unknown = [t for t in tasks if t not in reader.tasks]
        if unknown:
            raise DatasetError(f"{url}: no task {unknown[0]!r}; tasks are {reader.tasks}")
        wanted = [reader.tasks.index(t) for t in tasks]
        keep &= np.isin(reader.episode_task_index, wanted)
    if not keep.any():
        raise DatasetError(f"{url}: no episode matches the filter")
    # Episodes are matched to shards by position (shard index), never by comparing URLs: the input
    # and the output may be named absolute and relative, or through symlinks.
    if isinstance(reader, DatasetReader):
        stores = list(zip(reader.entries, reader.shard_urls, strict=True))
        rows = [reader._episode_rows[int(e)][:2] for e in np.flatnonzero(keep)]
    else:
        stores = [(shard_entry(reader, url), url)]
        rows = [(0, int(e)) for e in np.flatnonzero(keep)]
    picked: dict[int, list[int]] = {}
    for s, local in rows:
        picked.setdefault(s, []).append(local)
    result = []
    for s, (entry, shard) in enumerate(stores):
        if s in picked:
            select = sorted(picked[s])
            ref = {**_reference(entry, shard, out), "select": select}
            kept = set(select)
            ref["val"] = [v for v in entry.get("val", []) if v in kept]
            if not ref["val"]:
                ref.pop("val")
            result.append(ref)
    manifest = build_manifest(result)
    # Stats of the selection need its frames: read them through the manifest before it is written.
    filtered = DatasetReader(out, storage_options, allow_external=True, manifest=manifest)
    keys = ["action"] + [f"state/{k}" for k in filtered.state_keys]
    manifest["stats"] = {k: filtered.stats(k).to_dict() for k in keys}
    manifest["frames"] = filtered.num_frames
    write_manifest(out, manifest, storage_options)
    return manifest


def split(url: str, val: float, seed: int = 0, storage_options: dict[str, Any] | None = None,
          allow_external: bool | None = None) -> dict[str, Any]:
    """Record a random episode split in the dataset's manifest: ``round(val x episodes)`` validation
    episodes (at least one, and at least one left to train on), drawn from ``seed``. Recorded per
    shard by the shard's own episode numbers; ``open_store(url, split="train"|"val")`` reads a side.
    Shards outside the dataset are read only with ``allow_external`` (:class:`DatasetReader`)."""
    if not 0 < val < 1:
        raise DatasetError(f"--val must be a fraction between 0 and 1 (exclusive), got {val}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise DatasetError(f"--seed must be a non-negative integer, got {seed!r}")
    if not is_dataset(url, storage_options):
        raise DatasetError(f"{url}: not a dataset; make one first (`raydata merge {url} -o DATASET`)")
    # without a split: every episode, whatever was recorded
    reader = DatasetReader(url, storage_options, allow_external=allow_external)
    manifest = reader.manifest
    n = reader.num_episodes
    if n < 2:
        raise DatasetError(f"{url}: {n} episode; a split needs at least 2")
    n_val = min(max(1, round(val * n)), n - 1)
    chosen = np.sort(np.random.default_rng(seed).permutation(n)[:n_val])
    per_shard: dict[str, list[int]] = {}
    for e in chosen:
        where, local = reader.episode_location(int(e))
        per_shard.setdefault(where, []).append(local)
    for entry, shard in zip(reader.entries, reader.shard_urls, strict=True):
        entry.pop("val", None)
        if shard in per_shard:
            entry["val"] = sorted(per_shard[shard])
    manifest["split"] = {"val_fraction": val, "seed": seed, "train_episodes": n - n_val, "val_episodes": n_val}
    write_manifest(url, manifest, storage_options)
    return manifest


# -- streaming training reads ---------------------------------------------------------------------------


class SegmentedFrames(IndexedFrames):
    """A dataset's per-frame array for the streaming loader: one per-store batch reader per shard
    (``make(shard_reader, path)``, e.g. :class:`raydata.train.data.StreamedFrames`), dataset frames
    mapped to their shard's frames, so a batch is still one batched read per shard and camera.
    Picklable when the per-shard readers are (DataLoader workers open the shards they read)."""

    def __init__(self, reader: DatasetReader, path: str, make: Any) -> None:
        self.reader, self.path, self.make = reader, path, make
        # Made on first read of each shard (LRU, as the reader's shards): a batch opens only its shards.
        self.parts: OrderedDict[int, Any] = OrderedDict()
        first = self._part(int(reader._segments[0][0]))
        self.shape = (reader.num_frames,) + tuple(first.shape[1:])
        self.dtype = np.dtype(first.dtype)
        seg = np.asarray(reader._segments, dtype=np.int64).reshape(-1, 4)
        self._shard, self._local, self._global = seg[:, 0], seg[:, 1], seg[:, 3]

    def _part(self, s: int) -> Any:
        part = self.parts.get(s)
        if part is None:
            part = self.parts[s] = self.make(self.reader.shard(s), self.path)
            while len(self.parts) > MAX_OPEN_SHARDS:
                self.parts.popitem(last=False)
        self.parts.move_to_end(s)
        return part

    def __len__(self) -> int:
        return self.shape[0]

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        if len(idx) and not 0 <= int(idx.min()) <= int(idx.max()) < self.shape[0]:
            raise IndexError(f"frames outside the dataset's 0..{self.shape[0]}")
        seg = np.searchsorted(self._global, idx, side="right") - 1
        shard = self._shard[seg]
        local = self._local[seg] + idx - self._global[seg]
        for s in np.unique(shard):
            rows = np.flatnonzero(shard == s)
            if len(rows) == len(idx):
                self._part(int(s)).read_into(local, out)
                return out
            part = np.empty((len(rows),) + self.shape[1:], self.dtype)
            self._part(int(s)).read_into(local[rows], part)
            out[rows] = part
        return out



def streamed_frames(reader: StoreReader, path: str, make: Any) -> Any:
    """``make(reader, path)`` for a store; a :class:`SegmentedFrames` over its shards for a dataset."""
    return SegmentedFrames(reader, path, make) if isinstance(reader, DatasetReader) else make(reader, path)
