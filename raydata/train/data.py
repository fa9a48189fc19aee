"""Training data over a raydata store: streamed or cached frames, batched Dataset, deterministic sampler.

Speed comes from these choices (see benchmarks/bench_loader.py):
- frames are read batch-wise: by default straight from the store (:class:`StreamedFrames`: one
  index read per shard and one ranged read per frame, each decoded (JPEG, PNG or Blosc) by the
  DataLoader worker straight into the batch tensor), or, for stores that fit a disk budget, from a
  decoded memmap copy (:class:`DecodedCache`). A zarr ``a[i]`` costs ~400 µs of per-call overhead
  and zarr's own multi-frame read of a sharded array ~4 ms per frame, so neither is on the path;
- one ``__getitem__`` call returns a whole batch, so the DataLoader overhead is paid per batch, not
  per sample; frames are written once, straight into the batch tensor (in a worker: into shared
  memory, which then crosses to the main process without the copy torch makes of ordinary tensors);
- action windows (``StoreReader.window_indices``, padded at episode ends) and z-scored actions are
  precomputed for every frame.
Rays are the store's patch-pooled Plücker rays; nothing is recomputed per sample, unless the store's
ray patch size differs from the backbone's: then :class:`GeometryRays` pools them at the backbone's
patch size from the stored K and poses (decoded once into the cache, or per batch when streaming).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import shutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, get_worker_info

from raydata.dataset import DatasetReader, streamed_frames
from raydata.errors import StoreError
from raydata.geometry import pooled_camera_directions, rays_from_camera_directions
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.store.codecs import FrameBatchReader, IndexedFrames
from raydata.store.group import array_at, open_group
from raydata.train.language import placeholder_embeddings
from raydata.urls import is_url, local_path

log = logging.getLogger(__name__)


class DecodedCache:
    """Decoded copies of per-frame store arrays as memory-mapped ``.npy`` files in a local folder.

    The folder is keyed by the store URL, its attrs and its committed episode ends, so appending
    episodes, editing camera geometry (or a different store) gets a fresh cache. Files are written under a temporary
    name and renamed, so
    concurrent builders (DDP ranks) and killed runs never leave a partial file behind.
    """

    def __init__(self, reader: StoreReader, cache_dir: str | os.PathLike[str], block_frames: int = 256) -> None:
        url = reader.url if is_url(reader.url) else os.path.abspath(local_path(reader.url))
        # attrs change when geometry is edited (set_camera_geometry / recompute_rays), ends when episodes land
        attrs = json.dumps(reader.info.to_attrs(), sort_keys=True, default=str)
        digest = hashlib.sha256(url.encode() + attrs.encode() + reader.episode_ends.tobytes())
        for cam in sorted(reader.cameras):  # rays follow K and poses: hash them too (small, in memory)
            for name in ("intrinsics", "cam_from_world"):
                if reader.has_array(fmt.camera_array(cam, name)):
                    digest.update(np.ascontiguousarray(reader.lowdim(fmt.camera_array(cam, name))).tobytes())
        key = digest.hexdigest()[:16]
        self.folder = Path(cache_dir) / key
        self.reader = reader
        self.block_frames = block_frames

    def path(self, array: str) -> Path:
        return self.folder / (array.replace("/", "__") + ".npy")

    def ensure(self, array: str, source: GeometryRays | None = None) -> Path:
        """Decode ``array`` (committed frames) into the cache unless it is there already; with
        ``source``, cache its frames under the name ``array`` instead of reading the store."""
        target = self.path(array)
        if target.exists():
            return target
        self.folder.mkdir(parents=True, exist_ok=True)
        n = self.reader.num_frames
        if source is not None:
            shape, dtype = tuple(source.shape), source.dtype
        else:
            stored = self.reader.array(array)
            shape, dtype = (n,) + tuple(stored.shape[1:]), stored.dtype
        tmp = target.with_suffix(f".tmp{os.getpid()}.npy")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
        for start in range(0, n, self.block_frames):  # one multi-chunk read per block, not one per frame
            stop = min(start + self.block_frames, n)
            out[start:stop] = source[start:stop] if source is not None else self.reader.read(array, start, stop)
        out.flush()
        del out
        os.replace(tmp, target)
        return target

    def open(self, array: str, source: GeometryRays | None = None) -> np.ndarray:
        return np.load(self.ensure(array, source), mmap_mode="r")

    def complete(self, cameras: list[str], with_rays: bool) -> bool:
        """Whether every frame array of these cameras is decoded already."""
        names = ["rgb"] + (["rays"] if with_rays else [])
        return all(self.path(fmt.camera_array(c, n)).exists() for c in cameras for n in names)


class StreamedFrames(IndexedFrames):
    """A per-frame store array (``rgb`` or ``rays``) read batch-wise from the store, never decoded whole.

    Picklable: DataLoader workers each reopen the array on first use (a zarr handle holds an event
    loop and file handles that do not cross processes). ``shape`` and ``dtype`` are those of the
    committed frames, as for the numpy arrays it stands in for.
    """

    def __init__(self, reader: StoreReader, path: str) -> None:
        array = reader.array(path)
        self.url, self.path, self.storage_options = reader.url, path, getattr(reader, "storage_options", None)
        self.shape = (reader.num_frames,) + tuple(array.shape[1:])
        self.dtype = np.dtype(array.dtype)
        self._frames: FrameBatchReader | None = FrameBatchReader(array, reader.num_frames)
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_frames": None}

    def __len__(self) -> int:
        return self.shape[0]

    def _reader(self) -> FrameBatchReader:
        if self._frames is None or self._pid != os.getpid():
            self._frames = FrameBatchReader(array_at(open_group(self.url, "r", self.storage_options), self.path),
                                            self.shape[0])
            self._pid = os.getpid()
        return self._frames

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        if len(idx) and not 0 <= int(np.min(idx)) <= int(np.max(idx)) < self.shape[0]:
            raise IndexError(f"{self.url}: {self.path}: frames outside the committed 0..{self.shape[0]}")
        try:
            return self._reader().read_into(idx, out)
        except Exception as exc:  # any decoder's or the file system's error, on a damaged chunk or shard
            raise self._unreadable(idx, exc) from None

    def _unreadable(self, idx: np.ndarray, exc: BaseException) -> StoreError:
        """The error naming the first frame of ``idx`` that does not read (the batch's error names none)."""
        import errno

        from raydata.store.integrity import describe_error

        frames = self._reader()
        where = f"frames {int(np.min(idx))}..{int(np.max(idx))}"
        for i in sorted(set(np.asarray(idx).tolist())):
            try:
                frames.read(np.array([i]))
            except Exception as one:
                exc, where = one, f"frame {i}"
                break
        if isinstance(exc, StoreError) and self.path in str(exc):  # the reader named array and frame itself
            return StoreError(f"{self.url}: {exc}" + ("" if "raydata validate" in str(exc) else
                                                      "; run `raydata validate`"))
        why = describe_error(exc)
        if isinstance(exc, OSError) and exc.errno == errno.EINVAL:  # a read below offset 0: the file is too short
            why = "its shard file is shorter than its own index (empty or truncated)"
        return StoreError(f"{self.url}: {self.path}: {where} unreadable ({why}); run `raydata validate`")



class GeometryRays:
    """Patch rays of one camera at ``patch_size``, pooled from the store's K and poses (held in RAM:
    ~100 bytes a frame) batch by batch, with the writer's code (:func:`raydata.geometry.patch_rays`:
    the pooled camera-frame directions of each distinct K, rotated by each pose), so they equal the
    rays a writer stores at this patch size; with ``quantum``, rounded like compact stored rays.

    Stands in for the stored ``rays`` when they were pooled at another patch size than the
    backbone's (``rays`` at patch 8, ViT-S/16), and for compact stored rays (:func:`streamed_rays`).
    A camera whose pose rarely changes (a static one: one pose per episode) has its few distinct
    maps pooled once. Picklable, like :class:`StreamedFrames`.
    """

    def __init__(self, reader: StoreReader, camera: str, patch_size: int, quantum: float | None = None) -> None:
        c = reader.cameras[camera]
        self.quantum = quantum
        self.height, self.width, self.patch_size = c.height, c.width, int(patch_size)
        if self.height % self.patch_size or self.width % self.patch_size:
            raise StoreError(f"{reader.url}: camera {camera} is {self.width}x{self.height}, not divisible by the "
                             f"backbone's patch size {self.patch_size}")
        n = reader.num_frames
        # float32 K, as the writer pools them, so the rays equal a store written at this patch size
        K = np.asarray(reader.lowdim(fmt.camera_array(camera, "intrinsics"))[:n], dtype=np.float32)
        self.T = np.ascontiguousarray(reader.lowdim(fmt.camera_array(camera, "cam_from_world"))[:n], dtype=np.float64)
        self.distortion = c.distortion
        self.shape = (n, self.height // self.patch_size, self.width // self.patch_size, 6)
        self.dtype = np.dtype(np.float32)
        # The stored K and poses were validated when written: per batch only the pooling is left.
        unique_k, k_of = np.unique(K.astype(np.float64).reshape(n, 9), axis=0, return_inverse=True)
        self._k_of = k_of.ravel()
        self._grids = [pooled_camera_directions(k.reshape(3, 3), self.height, self.width, self.patch_size,
                                                self.distortion) for k in unique_k]
        self._table: np.ndarray | None = None
        self._row: np.ndarray | None = None
        changes = np.ones(n, dtype=bool)
        changes[1:] = (self.T[1:] != self.T[:-1]).any(axis=(1, 2)) | (self._k_of[1:] != self._k_of[:-1])
        if n and int(changes.sum()) * 8 <= n:
            self._row = np.cumsum(changes) - 1
            self._table = self._pool(np.flatnonzero(changes))

    def _pool(self, frames: np.ndarray) -> np.ndarray:
        out = np.empty((len(frames),) + self.shape[1:], np.float32)
        k_of = self._k_of[frames]
        for j in np.unique(k_of):
            sel = k_of == j
            out[sel] = rays_from_camera_directions(self._grids[int(j)], self.T[frames[sel]])
        return fmt.quantize_rays(out, self.quantum)

    def __len__(self) -> int:
        return self.shape[0]

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        out[...] = self[idx]
        return out

    def __getitem__(self, idx: Any) -> np.ndarray:
        one = np.ndim(idx) == 0 and not isinstance(idx, slice)
        frames = np.arange(self.shape[0])[idx] if isinstance(idx, slice) else np.atleast_1d(np.asarray(idx, np.int64))
        if self._table is not None and self._row is not None:
            rays = self._table[self._row[frames]]
        else:
            rays = self._pool(frames)
        return rays[0] if one else rays


def streamed_rays(reader: StoreReader, path: str) -> StreamedFrames | GeometryRays:
    """The stored rays ``path`` of one store for the streaming loader, equal to them bit for bit.

    Rays stored one frame per inner chunk are read per frame. Compact rays hold a whole shard per
    chunk, which would be decoded for every sampled frame; pooling them from the K and poses in RAM
    with the writer's code and rounding (:func:`raydata.store.format.quantize_rays`) costs less.
    """
    array = reader.array(path)
    if tuple(array.chunks)[0] == 1:
        return StreamedFrames(reader, path)
    camera = path.split("/")[-2]
    return GeometryRays(reader, camera, reader.cameras[camera].patch_size, fmt.ray_quantum(array))


class LowdimFrames(IndexedFrames):
    """One store's low-dimensional per-frame array (actions, state), read whole on first use: the
    per-shard part of a dataset's :class:`~raydata.dataset.SegmentedFrames`. Picklable."""

    def __init__(self, reader: StoreReader, path: str) -> None:
        self.values = reader.lowdim(path)
        self.shape, self.dtype = tuple(self.values.shape), np.dtype(self.values.dtype)

    def __len__(self) -> int:
        return self.shape[0]

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        out[...] = self.values[idx]
        return out


class NormalizedActions:
    """Z-scored actions gathered per batch (``actions[windows]``, any integer index array) from a
    dataset's shards as they are read, in place of the whole (N, A) array a store's loader holds."""

    def __init__(self, source: IndexedFrames, mean: np.ndarray, std: np.ndarray) -> None:
        self.source, self.mean, self.std = source, mean, std
        self.shape, self.dtype = source.shape, np.dtype(np.float32)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx: Any) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        frames, inverse = np.unique(idx, return_inverse=True)
        # The same arithmetic, per frame, as the in-RAM array: equal values whichever is used.
        values = ((self.source[frames] - self.mean) / self.std).astype(np.float32)
        return values[inverse.reshape(idx.shape)]


def decoded_bytes(reader: StoreReader, cameras: list[str], with_rays: bool) -> int:
    """Bytes a decoded cache of these cameras' frames (and rays) takes on disk."""
    names = ["rgb"] + (["rays"] if with_rays else [])
    total = 0
    for cam in cameras:
        for name in names:
            path = fmt.camera_array(cam, name)
            if reader.has_array(path):
                a = reader.array(path)
                total += reader.num_frames * int(np.prod(a.shape[1:])) * np.dtype(a.dtype).itemsize
    return total


def resolve_cache(reader: StoreReader, cameras: list[str], with_rays: bool, cache: str,
                  default_dir: str | os.PathLike[str],
                  budget_gb: float) -> Path | None:
    """Where frames are cached, or None to stream them from the store.

    ``cache`` is ``off`` (stream), ``auto`` (cache under ``default_dir`` only when the decoded
    frames fit ``budget_gb`` and the free disk there, keeping 10 % of it free), or a folder (always
    cache there).
    """
    if cache == "off":
        return None
    if cache != "auto":
        return Path(cache)
    need = decoded_bytes(reader, cameras, with_rays)
    folder = Path(default_dir)
    if DecodedCache(reader, folder).complete(cameras, with_rays):
        return folder
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    fits = need <= budget_gb * 1e9 and need <= 0.9 * free
    log.info("decoded frames: %.2f GB, budget %.1f GB, free disk %.1f GB -> %s", need / 1e9, budget_gb, free / 1e9,
             f"cache in {folder}" if fits else "stream from the store")
    return folder if fits else None


@dataclass
class StoreArrays:
    """Everything a batch is gathered from, indexed by frame: (N, ...) arrays."""

    rgb: list[Any]                    # per camera (N, H, W, 3) uint8: memmaps, in-RAM arrays or StreamedFrames
    rays: list[Any] | None            # per camera (N, h, w, 6) float32, or None for the rgb encoder
    actions: Any                      # (N, A) float32, z-scored: an array or NormalizedActions
    windows: np.ndarray               # (N, horizon) int64 frame indices, clamped to the episode end
    task: np.ndarray                  # (N,) int64 task index
    lang: np.ndarray                  # (T, D) float32 task embeddings


def pick_cameras(reader: StoreReader, cameras: list[str] | None) -> list[str]:
    names = sorted(reader.cameras) if cameras is None else list(cameras)
    missing = [c for c in names if c not in reader.cameras]
    if missing:
        raise StoreError(f"{reader.url}: no camera(s) {missing}; cameras are {sorted(reader.cameras)}")
    sizes = {(reader.cameras[c].height, reader.cameras[c].width) for c in names}
    if len(sizes) != 1:
        raise StoreError(f"{reader.url}: cameras {names} have different image sizes {sorted(sizes)}; the encoder needs "
                         "one size")
    return names


def anchor_camera(reader: StoreReader, cameras: list[str], requested: str | None) -> str | None:
    """The cross-view loss anchor: ``requested``, else the eye-in-hand camera (by mount, then by name)."""
    if requested is not None:
        if requested not in cameras:
            raise StoreError(f"{reader.url}: anchor camera {requested!r} is not among the training cameras {cameras}")
        return requested
    by_mount = [c for c in cameras if reader.cameras[c].mount == "eye_in_hand"]
    by_name = [c for c in cameras if any(w in c.lower() for w in ("hand", "gripper", "wrist"))]
    found = by_mount or by_name
    return found[0] if found else None


def task_embedding_table(reader: StoreReader, dim: int) -> np.ndarray:
    table = reader.task_embeddings()
    if table is None:
        log.warning("%s has no meta/task_embedding: using PLACEHOLDER language embeddings "
                    "(run `raydata embed-tasks STORE --clip WEIGHTS` for CLIP)", reader.url)
        return placeholder_embeddings(reader.tasks, dim)
    if table.shape != (len(reader.tasks), dim):
        raise StoreError(f"{reader.url}: meta/task_embedding is {table.shape}, expected ({len(reader.tasks)}, {dim})")
    return np.asarray(table, dtype=np.float32)


def load_arrays(reader: StoreReader, cameras: list[str], horizon: int, with_rays: bool, lang_dim: int,
                cache_dir: str | os.PathLike[str] | None, action_mean: np.ndarray, action_std: np.ndarray,
                stream: bool = False, patch_size: int | None = None) -> StoreArrays:
    """Gather sources for a store: ``stream=True`` reads frames from the store batch by batch
    (``cache_dir`` unused); otherwise they are decoded into memmaps under ``cache_dir``, or into RAM
    for ``cache_dir=None``. ``patch_size`` is the backbone's: cameras whose rays were pooled at
    another patch size get :class:`GeometryRays` at this one."""
    if with_rays:
        uncalibrated = [c for c in cameras if not reader.has_array(fmt.camera_array(c, "rays"))]
        if uncalibrated:
            raise StoreError(f"{reader.url}: camera(s) {uncalibrated} have no rays (uncalibrated); "
                             "calibrate them or train the rgb encoder")
    get: Callable[[str], Any]
    if stream:
        def get_streamed(path: str) -> Any:
            return streamed_frames(reader, path, StreamedFrames)  # per shard for a dataset
        get = get_streamed
    elif cache_dir is None:
        def get_whole(path: str) -> np.ndarray:
            return reader.read(path, 0, reader.num_frames)
        get = get_whole
    else:
        cache = DecodedCache(reader, cache_dir)
        get = cache.open

    def rays(cam: str) -> Any:
        stored = reader.cameras[cam].patch_size
        if patch_size is None or stored == patch_size:
            if stream:
                return streamed_frames(reader, fmt.camera_array(cam, "rays"), streamed_rays)
            return get(fmt.camera_array(cam, "rays"))
        source = GeometryRays(reader, cam, patch_size)
        if stream:
            return source
        if cache_dir is None:
            return source[:]
        return cache.open(f"{fmt.camera_array(cam, 'rays')}_patch{patch_size}", source)

    if with_rays and patch_size is not None:
        other = {c: reader.cameras[c].patch_size for c in cameras if reader.cameras[c].patch_size != patch_size}
        if other:
            log.info("%s: rays of %s were pooled at patch size %s, the backbone's is %d: pooling them from the "
                     "stored K and poses", reader.url, ", ".join(other), sorted(set(other.values())), patch_size)
    frames = np.arange(reader.num_frames)
    actions: Any
    if stream and isinstance(reader, DatasetReader):  # per batch, from the shards it reads
        actions = NormalizedActions(streamed_frames(reader, fmt.ACTION, LowdimFrames), action_mean, action_std)
    else:
        actions = ((reader.lowdim(fmt.ACTION) - action_mean) / action_std).astype(np.float32)
    return StoreArrays(
        rgb=[get(fmt.camera_array(c, "rgb")) for c in cameras],
        rays=[rays(c) for c in cameras] if with_rays else None,
        actions=actions,
        windows=reader.window_indices(frames, horizon),
        task=reader.episode_task_index[reader.episode_of_frame(frames)],
        lang=task_embedding_table(reader, lang_dim),
    )


class StoreDataset(Dataset):
    """Map-style dataset whose index is a *batch* of frame indices; returns a dict of tensors:

    ``images`` (B, V, H, W, 3) uint8, ``rays`` (B, V, h, w, 6) float32 (absent for rgb),
    ``lang`` (B, D) float32, ``actions`` (B, horizon, A) float32 z-scored, ``frame`` (B,) int64.
    Use with :class:`BatchIndexSampler` and ``DataLoader(batch_size=None)``. With ``ring`` (a
    :class:`BatchRing`), a worker's batches also carry ``slot`` and the loader must be read through
    :func:`ring_batches`, which copies each batch out and releases its block.
    """

    def __init__(self, arrays: StoreArrays, ring: BatchRing | None = None) -> None:
        self.arrays = arrays
        self.ring = ring

    def __len__(self) -> int:
        return len(self.arrays.task)

    def __getitem__(self, index: list[int] | np.ndarray) -> dict[str, torch.Tensor]:
        a = self.arrays
        idx = np.asarray(index, dtype=np.int64)
        lang = a.lang[a.task[idx]]
        actions = a.actions[a.windows[idx]]
        worker = get_worker_info()
        if worker is None:
            batch = {"images": gather_views(a.rgb, idx), "lang": torch.from_numpy(lang),
                     "actions": torch.from_numpy(actions), "frame": torch.from_numpy(idx)}
            if a.rays is not None:
                batch["rays"] = gather_views(a.rays, idx)
            return batch
        # In a worker every tensor is a view of one shared-memory block: sending the batch then passes
        # one file descriptor, not one per tensor (each a socket round trip and, for the small ones, a
        # new shared segment and a copy). Measured: 2.6 ms less worker CPU per 128x128 batch of 32.
        specs = {"images": _views_spec(a.rgb, len(idx)), "lang": (lang.shape, lang.dtype),
                 "actions": (actions.shape, actions.dtype), "frame": (idx.shape, idx.dtype)}
        if a.rays is not None:
            specs["rays"] = _views_spec(a.rays, len(idx))
        if self.ring is None:
            batch = shared_tensors(specs)
        else:
            specs["slot"] = ((2,), np.dtype(np.int64))
            offsets, total = _block_layout(specs)
            slot, block = self.ring.take(worker.id, total)
            batch = _views_of(block, specs, offsets)
            batch["slot"].numpy()[...] = (worker.id, slot)
        gather_views(a.rgb, idx, out=batch["images"])
        if a.rays is not None:
            gather_views(a.rays, idx, out=batch["rays"])
        for name, value in (("lang", lang), ("actions", actions), ("frame", idx)):
            batch[name].numpy()[...] = value
        return batch


class BatchRing:
    """Shared-memory blocks that a DataLoader's workers reuse for :class:`StoreDataset` batches.

    A worker's batch must be in shared memory to reach the main process without a copy, and a fresh
    block costs ~5 ms per 4.8 MB batch (``fallocate`` zeroing it, then first-touch page faults): the
    largest part of what a worker spends beyond the in-process loader. With a ring each worker keeps
    up to ``slots`` blocks and writes a batch into one the main process has released;
    :func:`ring_batches` copies each batch out in the main process (~1.3 ms) and releases its block.
    A worker that finds no block released takes a fresh one, so it never waits. Create the ring
    before the DataLoader's workers start (it holds the release flags every process shares); give it
    ``slots`` > the loader's ``prefetch_factor`` x workers so a released block is always there.
    """

    def __init__(self, workers: int, slots: int) -> None:
        self.slots = slots
        # free[w, k] == 1: worker w may write its block k. The worker clears it, the main process sets
        # it again after copying the batch out; the lock orders those writes against the block's.
        self.free = torch.ones((max(workers, 1), slots), dtype=torch.uint8).share_memory_()
        self.lock = multiprocessing.Lock()
        self.blocks: dict[int, torch.UntypedStorage] = {}  # this worker's blocks, by slot

    def take(self, worker: int, nbytes: int) -> tuple[int, torch.UntypedStorage]:
        """A released block of at least ``nbytes`` of worker ``worker`` and its slot, or ``(-1, fresh block)``."""
        if not 0 <= worker < len(self.free):  # a loader with more workers than the ring was made for
            return -1, torch.UntypedStorage._new_shared(nbytes)
        flags = self.free[worker].numpy()
        with self.lock:
            slot = next((k for k in range(self.slots) if flags[k]), -1)
            if slot >= 0:
                flags[slot] = 0
        if slot < 0:
            return -1, torch.UntypedStorage._new_shared(nbytes)
        block = self.blocks.get(slot)
        if block is None or block.nbytes() < nbytes:
            block = self.blocks[slot] = torch.UntypedStorage._new_shared(nbytes)
        return slot, block

    def release(self, worker: int, slot: int) -> None:
        if slot >= 0:
            with self.lock:
                self.free[worker, slot] = 1


def ring_batches(batches: Iterable[dict[str, torch.Tensor]],
                 ring: BatchRing | None) -> Iterator[dict[str, torch.Tensor]]:
    """The batches of a loader over ``StoreDataset(..., ring=ring)``, each the caller's own memory: a
    worker's batch is copied out of its ring block (unless ``pin_memory`` copied it already) and the
    block released. Batches made in this process (0 workers) pass through."""
    for batch in batches:
        slot = batch.pop("slot", None)
        if slot is not None and ring is not None:
            worker, k = (int(x) for x in slot)
            if k >= 0:
                if not slot.is_pinned():
                    batch = {name: t.clone() if isinstance(t, torch.Tensor) else t for name, t in batch.items()}
                ring.release(worker, k)
        yield batch


def _views_spec(views: list[Any], n: int) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of :func:`gather_views` of ``n`` frames of ``views``."""
    return (n, len(views)) + tuple(views[0].shape[1:]), np.dtype(views[0].dtype)


def _block_layout(specs: dict[str, tuple[tuple[int, ...], np.dtype]]) -> tuple[list[int], int]:
    """Byte offsets of ``specs``' tensors in one block (each 64-byte aligned), and the block's size."""
    offsets, total = [], 0
    for shape, dtype in specs.values():
        offsets.append(total)
        total += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 64) * 64
    return offsets, max(total, 1)


def _views_of(block: torch.UntypedStorage, specs: dict[str, tuple[tuple[int, ...], np.dtype]],
              offsets: list[int]) -> dict[str, torch.Tensor]:
    out = {}
    for (name, (shape, dtype)), offset in zip(specs.items(), offsets, strict=True):
        tdtype = torch.from_numpy(np.empty(0, dtype)).dtype
        stride = tuple(int(np.prod(shape[i + 1:])) for i in range(len(shape)))  # C order
        out[name] = torch.empty(0, dtype=tdtype).set_(block, offset // np.dtype(dtype).itemsize, shape, stride)
    return out


def shared_tensors(specs: dict[str, tuple[tuple[int, ...], np.dtype]]) -> dict[str, torch.Tensor]:
    """Uninitialised tensors ``{name: (shape, dtype)}``, all views of one new block of shared memory
    (each 64-byte aligned), as a worker's batch should be: pickling it to the main process sends the
    block once."""
    offsets, total = _block_layout(specs)
    return _views_of(torch.UntypedStorage._new_shared(total), specs, offsets)


def gather_views(views: list[Any], idx: np.ndarray, out: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, V, ...)`` frames ``idx`` of per-view ``(N, ...)`` arrays, each frame written once.

    A per-frame copy into the preallocated output beats ``np.stack([a[idx] for a in views])``
    (a gather into a temporary, then a second copy) by ~2x on memmaps; :class:`StreamedFrames`
    decode each frame straight into its slot. ``out`` is a caller's tensor of that shape and dtype
    (in a worker, a view of the batch's shared block: see :func:`shared_tensors`).
    """
    shape, dtype_np = _views_spec(views, len(idx))
    if out is None:
        out = torch.empty(shape, dtype=torch.from_numpy(np.empty(0, dtype_np)).dtype)
    dst = out.numpy()
    for v, src in enumerate(views):
        if hasattr(src, "read_into"):  # StreamedFrames, or raydata.dataset.SegmentedFrames of them
            src.read_into(idx, dst[:, v])
            continue
        src = src.view(np.ndarray)        # a plain view: np.memmap's per-slice __array_finalize__ is slow
        for b, i in enumerate(idx):
            dst[b, v] = src[i]
    return out


class BatchIndexSampler(Sampler[list[int]]):
    """Yields this rank's share of global batches, deterministically from ``(seed, position)``.

    Epoch ``e`` is a permutation drawn from ``seed + e``; each global batch of ``global_batch`` frames
    is split into ``world`` equal slices, so N ranks see exactly the samples one process would see
    with the same global batch. ``start`` (in micro-batches) resumes mid-epoch. Infinite.
    """

    def __init__(self, num_frames: int, global_batch: int, seed: int = 0, rank: int = 0, world: int = 1,
                 start: int = 0) -> None:
        if global_batch % world:
            raise ValueError(f"global batch {global_batch} is not divisible by {world} ranks")
        if num_frames < global_batch:
            raise StoreError(f"store has {num_frames} frames, fewer than one batch of {global_batch}")
        self.num_frames, self.global_batch, self.seed = num_frames, global_batch, seed
        self.rank, self.world, self.start = rank, world, start

    @property
    def batches_per_epoch(self) -> int:
        return self.num_frames // self.global_batch

    def __iter__(self) -> Iterator[list[int]]:
        position = self.start
        local = self.global_batch // self.world
        while True:
            epoch, k = divmod(position, self.batches_per_epoch)
            order = np.random.default_rng(self.seed + epoch).permutation(self.num_frames)
            # Sorted, so memmap gathers run forwards; slicing after sorting keeps ranks == one process.
            batch = np.sort(order[k * self.global_batch : (k + 1) * self.global_batch])
            yield batch[self.rank * local : (self.rank + 1) * local].tolist()
            position += 1


def color_jitter(images: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """Brightness / contrast / saturation jitter of (B, V, H, W, 3) images, float in [0, 255].

    ``params`` (B, V, 3) are uniform in [-1, 1] (scaled to ±20 %). Photometric only: camera geometry,
    hence the rays, stays valid (a random crop or shift would need new intrinsics and rays).
    """
    x = images.float()
    b, c, s = (1 + 0.2 * params[..., i, None, None, None] for i in range(3))
    x = x * b
    mean = x.mean(dim=(-3, -2, -1), keepdim=True)
    x = (x - mean) * c + mean
    gray = x.mean(dim=-1, keepdim=True)
    x = (x - gray) * s + gray
    return x.clamp(0, 255)
