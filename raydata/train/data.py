"""Training data over a raydata store: decoded memmap cache, batched Dataset, deterministic sampler.

Speed comes from three choices (see benchmarks/bench_loader.py):
- images and rays are decoded once into ``.npy`` files and memory-mapped (:class:`DecodedCache`);
  a zarr ``a[i]`` costs ~400 µs of per-call overhead, a memmap gather a few µs, and DataLoader
  workers share the page cache instead of each holding a copy;
- one ``__getitem__`` call returns a whole batch, so the DataLoader overhead is paid per batch, not
  per sample; frames are copied once, straight into the batch tensor (in a worker: into shared
  memory, which then crosses to the main process without the copy torch makes of ordinary tensors);
- action windows (``StoreReader.window_indices``, padded at episode ends) and z-scored actions are
  precomputed for every frame.
Rays are the store's patch-pooled Plücker rays; nothing is recomputed per sample.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, get_worker_info

from raydata.errors import StoreError
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.language import placeholder_embeddings

log = logging.getLogger(__name__)


class DecodedCache:
    """Decoded copies of per-frame store arrays as memory-mapped ``.npy`` files in a local folder.

    The folder is keyed by the store URL, its attrs and its committed episode ends, so appending
    episodes, editing camera geometry (or a different store) gets a fresh cache. Files are written under a temporary name and renamed, so
    concurrent builders (DDP ranks) and killed runs never leave a partial file behind.
    """

    def __init__(self, reader: StoreReader, cache_dir: str | os.PathLike[str], block_frames: int = 256) -> None:
        url = reader.url if "://" in reader.url else os.path.abspath(reader.url)
        # attrs change when geometry is edited (set_camera_geometry / recompute_rays), ends when episodes land
        attrs = json.dumps(reader.info, sort_keys=True, default=str)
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

    def ensure(self, array: str) -> Path:
        """Decode ``array`` (committed frames) into the cache unless it is there already."""
        target = self.path(array)
        if target.exists():
            return target
        self.folder.mkdir(parents=True, exist_ok=True)
        source = self.reader.array(array)
        n = self.reader.num_frames
        tmp = target.with_suffix(f".tmp{os.getpid()}.npy")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=source.dtype, shape=(n,) + source.shape[1:])
        for start in range(0, n, self.block_frames):  # one multi-chunk read per block, not one per frame
            stop = min(start + self.block_frames, n)
            out[start:stop] = self.reader.read(array, start, stop)
        out.flush()
        del out
        os.replace(tmp, target)
        return target

    def open(self, array: str) -> np.ndarray:
        return np.load(self.ensure(array), mmap_mode="r")


@dataclass
class StoreArrays:
    """Everything a batch is gathered from, indexed by frame: (N, ...) arrays."""

    rgb: list[np.ndarray]             # per camera (N, H, W, 3) uint8 (memmaps or in-RAM arrays)
    rays: list[np.ndarray] | None     # per camera (N, h, w, 6) float32, or None for the rgb encoder
    actions: np.ndarray               # (N, A) float32, z-scored
    windows: np.ndarray               # (N, horizon) int64 frame indices, clamped to the episode end
    task: np.ndarray                  # (N,) int64 task index
    lang: np.ndarray                  # (T, D) float32 task embeddings


def pick_cameras(reader: StoreReader, cameras: list[str] | None) -> list[str]:
    names = sorted(reader.cameras) if cameras is None else list(cameras)
    missing = [c for c in names if c not in reader.cameras]
    if missing:
        raise StoreError(f"{reader.url}: no camera(s) {missing}; cameras are {sorted(reader.cameras)}")
    sizes = {(reader.cameras[c]["height"], reader.cameras[c]["width"]) for c in names}
    if len(sizes) != 1:
        raise StoreError(f"{reader.url}: cameras {names} have different image sizes {sorted(sizes)}; the encoder needs one size")
    return names


def anchor_camera(reader: StoreReader, cameras: list[str], requested: str | None) -> str | None:
    """The cross-view loss anchor: ``requested``, else the eye-in-hand camera (by mount, then by name)."""
    if requested is not None:
        if requested not in cameras:
            raise StoreError(f"{reader.url}: anchor camera {requested!r} is not among the training cameras {cameras}")
        return requested
    by_mount = [c for c in cameras if reader.cameras[c].get("mount") == "eye_in_hand"]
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
                cache_dir: str | os.PathLike[str] | None, action_mean: np.ndarray, action_std: np.ndarray) -> StoreArrays:
    """Gather sources for a store. ``cache_dir=None`` decodes images into RAM instead of memmaps."""
    if with_rays:
        uncalibrated = [c for c in cameras if not reader.has_array(fmt.camera_array(c, "rays"))]
        if uncalibrated:
            raise StoreError(f"{reader.url}: camera(s) {uncalibrated} have no rays (uncalibrated); "
                             "calibrate them or train the rgb encoder")
    if cache_dir is None:
        def get(path: str) -> np.ndarray:
            return reader.read(path, 0, reader.num_frames)
    else:
        cache = DecodedCache(reader, cache_dir)
        get = cache.open
    frames = np.arange(reader.num_frames)
    actions = (reader.lowdim(fmt.ACTION) - action_mean) / action_std
    return StoreArrays(
        rgb=[get(fmt.camera_array(c, "rgb")) for c in cameras],
        rays=[get(fmt.camera_array(c, "rays")) for c in cameras] if with_rays else None,
        actions=actions.astype(np.float32),
        windows=reader.window_indices(frames, horizon),
        task=reader.episode_task_index[reader.episode_of_frame(frames)],
        lang=task_embedding_table(reader, lang_dim),
    )


class StoreDataset(Dataset):
    """Map-style dataset whose index is a *batch* of frame indices; returns a dict of tensors:

    ``images`` (B, V, H, W, 3) uint8, ``rays`` (B, V, h, w, 6) float32 (absent for rgb),
    ``lang`` (B, D) float32, ``actions`` (B, horizon, A) float32 z-scored, ``frame`` (B,) int64.
    Use with :class:`BatchIndexSampler` and ``DataLoader(batch_size=None)``.
    """

    def __init__(self, arrays: StoreArrays) -> None:
        self.arrays = arrays

    def __len__(self) -> int:
        return len(self.arrays.task)

    def __getitem__(self, index: list[int] | np.ndarray) -> dict[str, torch.Tensor]:
        a = self.arrays
        idx = np.asarray(index, dtype=np.int64)
        shared = get_worker_info() is not None
        batch = {
            "images": gather_views(a.rgb, idx, shared),
            "lang": torch.from_numpy(a.lang[a.task[idx]]),
            "actions": torch.from_numpy(a.actions[a.windows[idx]]),
            "frame": torch.from_numpy(idx),
        }
        if a.rays is not None:
            batch["rays"] = gather_views(a.rays, idx, shared)
        return batch


def gather_views(views: list[np.ndarray], idx: np.ndarray, shared: bool = False) -> torch.Tensor:
    """``(B, V, ...)`` frames ``idx`` of per-view ``(N, ...)`` arrays, each frame copied once.

    A per-frame copy into the preallocated output beats ``np.stack([a[idx] for a in views])``
    (a gather into a temporary, then a second copy) by ~2x on memmaps. ``shared=True`` allocates the
    output in shared memory, as ``default_collate`` does in workers, so sending it to the main
    process does not copy it again.
    """
    shape = (len(idx), len(views)) + views[0].shape[1:]
    dtype = torch.from_numpy(np.empty(0, views[0].dtype)).dtype
    if shared:
        nbytes = int(np.prod(shape)) * views[0].dtype.itemsize
        out = torch.empty(0, dtype=dtype).set_(torch.UntypedStorage._new_shared(nbytes), 0, shape)
    else:
        out = torch.empty(shape, dtype=dtype)
    dst = out.numpy()
    for v, src in enumerate(views):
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
