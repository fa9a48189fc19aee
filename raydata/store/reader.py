"""Reader for store format v1: episodes, frames, action windows and normalisation stats.

Only committed frames (up to ``meta/episode_ends[-1]``) are visible. Low-dimensional arrays
(timestamps, actions, state, K, poses) are loaded into memory once; images and rays are read per
frame, one chunk each, or per contiguous range.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import zarr

from raydata.errors import StoreError
from raydata.store import format as fmt
from raydata.store.episode import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.group import open_group
from raydata.store.integrity import describe_error, list_keys, node_paths, open_node
from raydata.store.spec import CameraMeta, StoreInfo
from raydata.store.stats import RunningStats


class StoreReader:
    """Read access to one raydata store (format v1): its episodes, frames, cameras and statistics.

    Opening checks that ``url`` holds a raydata store of the supported format version and reads
    ``meta/episode_ends``, the commit point: the reader sees the episodes committed at that moment
    and never an uncommitted tail (a writer killed mid-episode, or one still appending). It takes
    no lock and holds nothing open to close, so it is cheap to make; processes that need one
    (DataLoader workers) open their own from :attr:`url` and :attr:`storage_options`.
    Low-dimensional arrays are read whole on first use and cached read-only; images and rays are
    read per frame range. :func:`raydata.dataset.open_store` opens a store or a dataset of shards
    (a :class:`raydata.dataset.DatasetReader`, a subclass with the same methods).

    Args:
        url: a local path or an fsspec URL (``s3://bucket/demos.zarr``, ``memory://...``).
        storage_options: fsspec options of a remote store (``endpoint_url``, credentials).

    What it offers: :attr:`num_episodes` / :attr:`num_frames`, :meth:`episode_range` (the global
    frame range ``[start, stop)`` of an episode) and :meth:`load_episode`; :meth:`frames` (a
    :class:`Frames` batch of any committed range, in the form :class:`StoreWriter` takes);
    :attr:`cameras` (per-camera :class:`raydata.store.spec.CameraMeta`: size, patch size, calibration
    flags and record, codec), :meth:`camera` and :meth:`camera_info`; :meth:`rays`, :meth:`read` and
    :meth:`lowdim` for single arrays;
    :meth:`stats` and :meth:`window_indices` for training; :attr:`info`, the store's
    ``attrs["raydata"]`` document as a :class:`raydata.store.spec.StoreInfo` (docs/format.md).

    Raises:
        StoreError: one line naming the store and the array: not a raydata store, an unsupported
            format version, malformed attrs, a missing or damaged array, a chunk that does not
            decode (each suggests ``raydata validate``), an unknown camera, or rays of an
            uncalibrated camera.
        IndexError: an episode or frame range outside the committed ones.

    Example (an in-memory store, so nothing touches the disk):

    >>> from raydata.train.synthetic import make_store
    >>> reader = StoreReader(make_store("memory://reader-docstring.zarr", episodes=2, frames=5, size=32))
    >>> reader.num_episodes, reader.num_frames, sorted(reader.cameras)
    (2, 10, ['agentview', 'robot0_eye_in_hand', 'sideview'])
    >>> start, stop = reader.episode_range(1)
    >>> batch = reader.frames(start, stop)
    >>> len(batch), batch.cameras["agentview"].rgb.shape, batch.action.shape
    (5, (5, 32, 32, 3), (5, 4))
    >>> reader.rays("agentview", start, stop).shape  # (frames, H/16, W/16, 6) patch-pooled Plücker rays
    (5, 2, 2, 6)
    >>> reader.episode_task(1) in reader.tasks
    True
    """

    def __init__(self, url: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> None:
        self.url = str(url)
        self.storage_options = storage_options  # for workers that reopen the store (DataLoader processes)
        self.root = open_group(self.url, "r", storage_options)
        self.info = StoreInfo.from_attrs(self.root.attrs.get(fmt.ATTRS_KEY), self.url)
        self._lowdim: dict[str, np.ndarray] = {}
        ends = self._read(self.array(fmt.EPISODE_ENDS), slice(None))
        if ends.ndim != 1 or ends.dtype.kind not in "iu":
            raise StoreError(f"{self.url}: {fmt.EPISODE_ENDS} is {ends.dtype} of shape {ends.shape}, not 1-d integers")
        self.episode_ends = ends.astype(np.int64)
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    # -- description ---------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.num_episodes else 0

    @property
    def cameras(self) -> Mapping[str, CameraMeta]:
        """Each camera's record of the attrs (size, patch size, lens, calibration flags and provenance, codec)."""
        return self.info.cameras

    @property
    def tasks(self) -> list[str]:
        return list(self.info.tasks)

    @property
    def fps(self) -> float | None:
        return self.info.fps

    @property
    def state_keys(self) -> list[str]:
        return self.info.state_keys

    def camera_info(self, camera: str) -> CameraInfo:
        c = self.camera(camera)
        return CameraInfo(
            height=c.height, width=c.width, patch_size=c.patch_size, distortion=c.distortion,
            calibration=dict(c.calibration), frame_id=c.frame_id, mount=c.mount,
        )

    def camera(self, camera: str) -> CameraMeta:
        """The record of ``camera``; raises :class:`StoreError` naming the store's cameras if it has none such."""
        if camera not in self.cameras:
            raise StoreError(f"{self.url}: no camera {camera!r}; cameras are {sorted(self.cameras)}")
        return self.cameras[camera]

    def has_array(self, path: str) -> bool:
        """Whether ``path`` exists (an array whose metadata is damaged exists; :meth:`array` says how)."""
        try:
            open_node(self.root, path)
        except KeyError:
            return False
        except ValueError:  # a damaged zarr.json (which ``path in root`` would call absent)
            return True
        return True

    def array(self, path: str) -> zarr.Array[Any]:
        """The raw zarr array (may hold an uncommitted tail past :attr:`num_frames`)."""
        try:
            node = open_node(self.root, path)
        except KeyError:
            raise StoreError(f"{self.url}: array {path} is missing") from None
        except ValueError as exc:
            raise StoreError(f"{self.url}: {path}: {exc}; run `raydata validate`") from None
        if not isinstance(node, zarr.Array):
            raise StoreError(f"{self.url}: {path} is a group, not an array")
        return node

    def _read(self, array: zarr.Array[Any], selection: slice) -> np.ndarray:
        """``array[selection]`` with a chunk that does not decode (damage) raised as one :class:`StoreError` line."""
        try:
            return np.asarray(array[selection])
        except Exception as exc:  # any codec's decode error; the message names the array and the frames
            where = f"frames [{selection.start or 0}, {array.shape[0] if selection.stop is None else selection.stop})"
            raise StoreError(f"{self.url}: {array.store_path.path}: {where} unreadable ({describe_error(exc)}); "
                             "run `raydata validate`") from None

    # -- episodes ------------------------------------------------------------------------------
    def episode_range(self, episode: int) -> tuple[int, int]:
        if not 0 <= episode < self.num_episodes:
            raise IndexError(f"{self.url}: episode {episode} out of range (0..{self.num_episodes - 1})")
        return int(self.episode_starts[episode]), int(self.episode_ends[episode])

    def episode_of_frame(self, frame: np.ndarray | int) -> np.ndarray | int:
        idx = np.searchsorted(self.episode_ends, frame, side="right")
        return int(idx) if np.ndim(idx) == 0 else idx

    @functools.cached_property
    def episode_task_index(self) -> np.ndarray:
        return self._read(self.array(fmt.EPISODE_TASK), slice(0, self.num_episodes)).astype(np.int64)

    @functools.cached_property
    def episode_sources(self) -> list[str]:
        return [str(s) for s in self._read(self.array(fmt.EPISODE_SOURCE), slice(0, self.num_episodes))]

    def episode_task(self, episode: int) -> str:
        return self.tasks[int(self.episode_task_index[episode])]

    # -- arrays --------------------------------------------------------------------------------
    def lowdim(self, path: str) -> np.ndarray:
        """A whole low-dimensional array (committed frames), cached in memory, read-only."""
        # A per-reader dict, not functools.lru_cache on the method, which would keep every reader alive.
        values = self._lowdim.get(path)
        if values is None:
            values = self._read(self.array(path), slice(0, self.num_frames))
            values.setflags(write=False)
            self._lowdim[path] = values
        return values

    def read(self, path: str, start: int, stop: int) -> np.ndarray:
        """Frames ``[start, stop)`` of any per-frame array, checked against the committed length."""
        if not 0 <= start <= stop <= self.num_frames:
            raise IndexError(f"{self.url}: frames [{start}, {stop}) outside the committed 0..{self.num_frames}")
        return self._read(self.array(path), slice(start, stop))

    def load_episode(self, episode: int) -> Episode:
        """Everything stored for one episode, as the writer was given it (plus rays)."""
        start, stop = self.episode_range(episode)
        return Episode(
            source_id=self.episode_sources[episode], frames=self.frames(start, stop),
            cameras={cam: self.camera_info(cam) for cam in self.cameras}, task=self.episode_task(episode),
        )

    def frames(self, start: int, stop: int) -> Frames:
        """Committed frames ``[start, stop)`` as one :class:`Frames` batch, in the form the writer takes
        (per-frame K and poses of calibrated cameras, ``None`` for uncalibrated ones; no rays)."""
        cams: dict[str, CameraFrames] = {}
        for cam, c in self.cameras.items():
            cams[cam] = CameraFrames(
                rgb=self.read(fmt.camera_array(cam, "rgb"), start, stop),
                intrinsics=(self.lowdim(fmt.camera_array(cam, "intrinsics"))[start:stop]
                            if c.has_intrinsics else None),
                cam_from_world=(self.lowdim(fmt.camera_array(cam, "cam_from_world"))[start:stop]
                                if c.has_extrinsics else None),
            )
        return Frames(
            timestamp=self.lowdim(fmt.TIMESTAMP)[start:stop],
            action=self.lowdim(fmt.ACTION)[start:stop],
            state={k: self.lowdim(fmt.state_array(k))[start:stop] for k in self.state_keys},
            cameras=cams,
        )

    def rays(self, camera: str, start: int, stop: int) -> np.ndarray:
        if not self.has_array(fmt.camera_array(camera, "rays")):
            raise StoreError(f"{self.url}: camera {camera!r} is uncalibrated and has no rays (run `raydata calibrate`)")
        return self.read(fmt.camera_array(camera, "rays"), start, stop)

    def action_window(self, frame: int, horizon: int) -> np.ndarray:
        """Actions ``frame .. frame+horizon-1``; past the episode's end the last action repeats."""
        idx = self.window_indices(np.asarray([frame]), horizon)[0]
        return np.asarray(self.lowdim(fmt.ACTION)[idx])

    def window_indices(self, frames: np.ndarray, horizon: int) -> np.ndarray:
        """Frame indices ``(len(frames), horizon)`` of action windows, clamped to each episode's end."""
        frames = np.asarray(frames, dtype=np.int64)
        last = self.episode_ends[self.episode_of_frame(frames)] - 1
        return np.asarray(np.minimum(frames[:, None] + np.arange(horizon), last[:, None]))

    # -- statistics ----------------------------------------------------------------------------
    def stats(self, key: str = "action") -> RunningStats:
        """Normalisation stats of ``"action"`` or ``"state/<key>"`` over all committed frames.

        The attrs copy is used when it covers exactly the committed episodes; otherwise (a writer was
        killed between writing stats and committing) they are recomputed from the data.
        """
        stored = self.info.stats_of(key, self.num_episodes)
        if stored is not None:
            return RunningStats.from_dict(dict(stored))
        path = fmt.ACTION if key == "action" else f"data/{key}"
        return RunningStats.of(self.lowdim(path))

    def task_embeddings(self) -> np.ndarray | None:
        return self._read(self.array(fmt.TASK_EMBEDDING), slice(None)) if self.has_array(fmt.TASK_EMBEDDING) else None

    def nbytes_stored(self) -> int:
        """Bytes on storage, summed over all arrays (compressed)."""
        total = 0
        # Nodes from the store's listing, not zarr's walk, which stops at a damaged zarr.json: the size
        # of the rest of a damaged store is still known (the damaged node is :meth:`array`'s to report).
        for path in node_paths(list_keys(self.root), self.root.store_path.path):
            try:
                node = open_node(self.root, path)
            except (KeyError, ValueError):
                continue
            if isinstance(node, zarr.Array):
                total += node.nbytes_stored()
        return total
