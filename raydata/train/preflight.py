"""Checks of a store against a training config that run before the model is built.

Building a model (backbone, weights, xLSTM blocks) takes tens of seconds; a store that cannot be
trained on (an uncalibrated camera, fewer frames than one batch, an array missing or of the wrong
shape, episode indices that do not add up) must fail in one line before that, not after it or as a
traceback from the loader. This is a structural check: array metadata and the small per-episode
arrays only, never a chunk of images (``raydata validate`` reads and checks those).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from raydata.errors import StoreError
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.config import TrainConfig
from raydata.train.data import pick_cameras
from raydata.train.errors import ConfigError
from raydata.train.registry import get_encoder_spec

_VALIDATE = "run `raydata validate` for the full list"


def check_store(cfg: TrainConfig, reader: StoreReader) -> None:
    """Raise one :class:`StoreError` / :class:`ConfigError` line naming what in ``reader`` keeps
    ``cfg`` from training: cameras, calibration, array shapes, episode indices and the batch size."""
    url = reader.url
    cameras = pick_cameras(reader, cfg.data.cameras)
    uses_rays = get_encoder_spec(cfg.encoder.name).uses_rays
    if uses_rays:
        uncalibrated = [c for c in cameras if reader.cameras[c].uncalibrated()]
        if uncalibrated:
            raise StoreError(f"{url}: camera(s) {uncalibrated} are uncalibrated (no K or pose, so no rays); "
                             f"calibrate them, pick others with --cameras, or train --encoder rgb")
    _check_episodes(reader)
    n = reader.num_frames
    o = cfg.optim
    micro = o.batch_size // max(o.grad_accum, 1)  # the sampler draws micro-batches of this many frames
    if n < micro:
        raise ConfigError(f"{url}: {n} frames, fewer than one batch of {micro} (optim.batch_size {o.batch_size}"
                          + (f" / grad_accum {o.grad_accum}" if o.grad_accum > 1 else "")
                          + "); lower --batch-size or add episodes")
    action = _array(reader, fmt.ACTION, n)
    if len(action.shape) != 2 or action.shape[1] < 1:
        raise StoreError(f"{url}: {fmt.ACTION} is {tuple(action.shape)}, expected (frames, action_dim); {_VALIDATE}")
    for cam in cameras:
        c = reader.cameras[cam]  # sizes are positive integers: the reader refuses others (spec.camera_problems)
        h, w, p = c.height, c.width, c.patch_size
        _shape(reader, fmt.camera_array(cam, "rgb"), n, (h, w, 3))
        if uses_rays:
            _shape(reader, fmt.camera_array(cam, "intrinsics"), n, (3, 3))
            _shape(reader, fmt.camera_array(cam, "cam_from_world"), n, (4, 4))
            _shape(reader, fmt.camera_array(cam, "rays"), n, (h // p, w // p, 6))


def _array(reader: StoreReader, path: str, frames: int) -> Any:
    """``reader.array(path)`` (metadata only), which must hold at least ``frames`` entries."""
    try:
        array = reader.array(path)
    except StoreError as exc:
        raise StoreError(f"{exc}".removesuffix("; run `raydata validate`") + f"; {_VALIDATE}") from None
    if array.shape[0] < frames:
        raise StoreError(f"{reader.url}: {path} has {array.shape[0]} entries, the episodes need {frames}; {_VALIDATE}")
    return array


def _shape(reader: StoreReader, path: str, frames: int, frame_shape: tuple[int, ...]) -> None:
    array = _array(reader, path, frames)
    if tuple(array.shape[1:]) != frame_shape:
        raise StoreError(f"{reader.url}: {path} is {tuple(array.shape[1:])} per frame, expected {frame_shape}; "
                         f"{_VALIDATE}")


def _check_episodes(reader: StoreReader) -> None:
    """Episode ends strictly increasing, and every episode's task index naming a task."""
    url, ends = reader.url, np.asarray(reader.episode_ends)
    if not len(ends):
        raise StoreError(f"{url}: no episodes to train on")
    steps = np.diff(np.concatenate([[0], ends]))
    if (steps <= 0).any():
        e = int(np.argmax(steps <= 0))
        raise StoreError(f"{url}: {fmt.EPISODE_ENDS}: episode {e} ends at {int(ends[e])}, not after "
                         f"{int(ends[e - 1]) if e else 0}; {_VALIDATE}")
    _array(reader, fmt.EPISODE_TASK, reader.num_episodes)  # the values are read (and cached) by the reader
    index = reader.episode_task_index
    bad = np.flatnonzero((index < 0) | (index >= len(reader.tasks)))
    if len(bad):
        e = int(bad[0])
        raise StoreError(f"{url}: {fmt.EPISODE_TASK}: episode {e} has task index {int(index[e])}, the store has "
                         f"{len(reader.tasks)} task(s); {_VALIDATE}")
