"""Stores out as robomimic HDF5 and as diffusion_policy's ReplayBuffer (zarr v2).

robomimic (``robomimic.utils.dataset.SequenceDataset`` reads it)::

    data                     attrs: total (frames), env_args (JSON), raydata (the store's attrs, JSON)
      demo_<i>               attrs: num_samples, task, source
        actions              (T, A) float32
        rewards, dones       (T,) float32 / uint8 (zeros; dones[-1] = 1)
        obs/<cam>_image      (T, H, W, 3) uint8
        obs/<state key>      (T, D) float32
        obs/<cam>_intrinsics (T, 3, 3), obs/<cam>_cam_from_world (T, 4, 4)   calibrated cameras
        next_obs/...         obs shifted by one frame, the last repeated (robomimic loads it by default)
    mask/train               every demo name (robomimic's filter keys)

diffusion_policy (``diffusion_policy.common.replay_buffer.ReplayBuffer.create_from_path``)::

    data/action              (N, A) float32
    data/<state key>         (N, D) float32
    data/<cam>_image         (N, H, W, 3) uint8, one frame per chunk
    data/<cam>_intrinsics, data/<cam>_cam_from_world, data/timestamp (seconds since episode start)
    meta/episode_ends        (E,) int64, exclusive ends (as raydata's own meta/episode_ends)

Both are written to a temporary path beside the target and renamed into place when complete.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from raydata.dataset import open_store
from raydata.inputs import check_new_output
from raydata.interop import InteropError, discard_partial, partial_path
from raydata.interop.lerobot import _check_target, select_episodes
from raydata.jsonutil import plain
from raydata.store import StoreReader
from raydata.store import format as fmt

BLOCK = 64
DP_LOWDIM_CHUNK = 65536


def _episode_arrays(reader: StoreReader, e: int) -> tuple[dict[str, np.ndarray], dict[str, Any], int, int]:
    """Low-dimensional per-frame arrays of one episode (name -> values) and the image array paths."""
    start, stop = reader.episode_range(e)
    low: dict[str, np.ndarray] = {k: np.asarray(reader.lowdim(fmt.state_array(k))[start:stop], np.float32)
                                  for k in reader.state_keys}
    images: dict[str, Any] = {}
    for cam, c in reader.cameras.items():
        images[f"{cam}_image"] = fmt.camera_array(cam, "rgb")
        if c.has_intrinsics:
            low[f"{cam}_intrinsics"] = np.asarray(reader.lowdim(fmt.camera_array(cam, "intrinsics"))[start:stop])
        if c.has_extrinsics:
            pose = reader.lowdim(fmt.camera_array(cam, "cam_from_world"))
            low[f"{cam}_cam_from_world"] = np.asarray(pose[start:stop])
    clash = set(low) & set(images)
    if clash:
        raise InteropError(f"{reader.url}: state keys {sorted(clash)} collide with camera array names")
    return low, images, start, stop


def _prepare(url: str | os.PathLike[str], out: Path, episodes: str | None) -> tuple[StoreReader, list[int]]:
    _check_target(out)
    reader = open_store(str(url))
    if reader.num_episodes == 0:
        raise InteropError(f"{reader.url}: the store has no committed episodes to export")
    return reader, select_episodes(episodes, reader.num_episodes)


def export_robomimic(url: str | os.PathLike[str], out: str | os.PathLike[str], *, episodes: str | None = None,
                     on_progress: Callable[[int, int | None], None] | None = None) -> dict[str, Any]:
    import h5py

    out = Path(out)
    check_new_output(out, directory=False, error=InteropError)
    reader, selected = _prepare(url, out, episodes)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(out, directory=False)
    total = 0
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            names = []
            for i, e in enumerate(selected):
                low, images, start, stop = _episode_arrays(reader, e)
                n = stop - start
                demo = data.create_group(f"demo_{i}")
                names.append(f"demo_{i}")
                demo.attrs.update(num_samples=n, task=reader.episode_task(e), source=reader.episode_sources[e])
                demo.create_dataset("actions", data=np.asarray(reader.lowdim(fmt.ACTION)[start:stop], np.float32))
                demo.create_dataset("rewards", data=np.zeros(n, np.float32))
                dones = np.zeros(n, np.uint8)
                dones[-1] = 1
                demo.create_dataset("dones", data=dones)
                nxt = np.minimum(np.arange(n) + 1, n - 1)
                for group in ("obs", "next_obs"):
                    g = demo.create_group(group)
                    for k, v in low.items():
                        g.create_dataset(k, data=v if group == "obs" else v[nxt])
                for k, path in images.items():
                    shape = (n,) + tuple(reader.array(path).shape[1:])
                    obs = demo["obs"].create_dataset(k, shape=shape, dtype=np.uint8, chunks=(1,) + shape[1:],
                                                     compression="gzip", compression_opts=1)
                    nob = demo["next_obs"].create_dataset(k, shape=shape, dtype=np.uint8, chunks=(1,) + shape[1:],
                                                          compression="gzip", compression_opts=1)
                    for a in range(start, stop, BLOCK):
                        b = min(a + BLOCK, stop)
                        obs[a - start:b - start] = reader.read(path, a, b)
                        following = reader.read(path, a + 1, min(b + 1, stop))
                        if b == stop:  # the last frame has no successor: robomimic repeats it
                            following = np.concatenate([following, reader.read(path, stop - 1, stop)])
                        nob[a - start:b - start] = following
                total += n
                if on_progress is not None:
                    on_progress(total, None)
            data.attrs["total"] = total
            source = reader.info.source
            # robomimic builds its rollout env from env_args (type 1 = robosuite): name the task of a
            # robosuite-made store so that works; other stores get a placeholder name.
            robosuite_task = source.get("task") if source.get("simulator") == "robosuite" else None
            env_name = source.get("env_name") or robosuite_task
            data.attrs["env_args"] = json.dumps({"env_name": env_name or "raydata", "type": 1, "env_kwargs": {}})
            data.attrs["raydata"] = json.dumps(plain(reader.info.to_attrs()))
            f.create_group("mask").create_dataset("train", data=np.array(names, dtype="S"))
        os.replace(tmp, out)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):  # HDF5 names its temporary file: the user named ``out``
            raise OSError(exc.errno, exc.strerror, str(out)) from None
        raise
    return {"out": str(out), "format": "robomimic", "episodes": len(selected), "frames": total}


def export_diffusion_policy(url: str | os.PathLike[str], out: str | os.PathLike[str], *, episodes: str | None = None,
                            on_progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    import numcodecs
    import zarr

    out = Path(out)
    reader, selected = _prepare(url, out, episodes)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(out, directory=True)
    lengths = [int(np.diff(reader.episode_range(e))[0]) for e in selected]
    N = int(sum(lengths))
    try:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        data, meta = root.create_group("data"), root.create_group("meta")
        lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
        zstd = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
        arrays: dict[str, Any] = {}
        at = 0
        for e, n in zip(selected, lengths, strict=True):
            low, images, start, stop = _episode_arrays(reader, e)
            ts = reader.lowdim(fmt.TIMESTAMP)[start:stop]
            low = {"action": np.asarray(reader.lowdim(fmt.ACTION)[start:stop], np.float32),
                   "timestamp": ((ts - ts[0]) / 1e9).astype(np.float64), **low}
            for k, v in low.items():
                if k not in arrays:
                    arrays[k] = data.create_array(k, shape=(N,) + v.shape[1:],
                                                  chunks=(min(N, DP_LOWDIM_CHUNK),) + v.shape[1:],
                                                  dtype=v.dtype, compressors=zstd)
                arrays[k][at:at + n] = v
            for k, path in images.items():
                if k not in arrays:
                    tail = tuple(reader.array(path).shape[1:])
                    arrays[k] = data.create_array(k, shape=(N,) + tail, chunks=(1,) + tail, dtype=np.uint8,
                                                  compressors=lz4)
                for a in range(start, stop, BLOCK):
                    b = min(a + BLOCK, stop)
                    arrays[k][at + a - start:at + b - start] = reader.read(path, a, b)
            at += n
            if on_progress is not None:
                on_progress(at, N)
        meta.create_array("episode_ends", data=np.cumsum(lengths).astype(np.int64), chunks=(max(len(lengths), 1),),
                          compressors=None)
        root.attrs["raydata"] = plain(reader.info.to_attrs())
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        discard_partial(tmp)
        raise
    return {"out": str(out), "format": "diffusion-policy", "episodes": len(selected), "frames": N}
