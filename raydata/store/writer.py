"""Episode-atomic, resumable writer for store format v1.

Crash safety rests on two facts: zarr writes every key atomically on local disk (temp file + rename)
and on object stores (one PUT), and an episode becomes visible only when ``meta/episode_ends`` grows,
after all of its data is written. Frames past the last committed end are an uncommitted tail that
readers ignore and the next writer truncates.
"""

from __future__ import annotations

import copy
import datetime as _dt
import math
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import zarr

from raydata import __version__
from raydata.errors import StoreError, StoreInputError
from raydata.geometry import GeometryError, patch_rays, validate_intrinsics, validate_transform
from raydata.store import binding
from raydata.store import format as fmt
from raydata.store.codecs import array_codec
from raydata.store.episode import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.group import array_at, create_group, open_group, walk_arrays
from raydata.store.lock import acquire_store_lock
from raydata.store.spec import CameraMeta, StoreInfo, apply_info, format_version, provenance_record, set_camera_entry
from raydata.store.stats import RunningStats, merge_optional
from raydata.store.target import (
    STORE,
    check_target,
    make_parents,
    recover_interrupted_swap,
    remove_created,
    remove_dirs,
    swap_interrupted,
)
from raydata.store.writerlock import WriterLock
from raydata.store.zarr_compat import append_then_grow, grow_and_write


class StoreWriter:
    """Appends episodes to a raydata store, creating it on first use.

    >>> with StoreWriter("demo.zarr", fps=20) as writer:           # doctest: +SKIP
    ...     if not writer.has_source("rec1.mcap"):
    ...         writer.append_episode(episode)

    The target must be absent, an empty directory or a raydata store; anything else is refused
    before anything is written (:func:`raydata.store.target.check_target`). One writer per store at
    a time (:func:`raydata.store.lock.acquire_store_lock`). Reopening a store that a killed writer
    left behind drops its uncommitted tail and carries on. A writer that created the store and
    closes with no committed episode (and no provenance recorded through :meth:`write_attrs`)
    removes the store again, so a run where every source failed leaves nothing behind. With
    ``create=False`` only an existing store is opened (updates of a store's geometry).
    """

    def __init__(
        self,
        url: str | os.PathLike[str],
        *,
        fps: float | None = None,
        world_frame: str | None = None,
        source: dict[str, Any] | None = None,
        layout: fmt.StoreLayout | None = None,
        storage_options: dict[str, Any] | None = None,
        create: bool = True,
    ) -> None:
        self.url = str(url)
        self.layout = layout or fmt.StoreLayout()
        self.storage_options = storage_options
        self._lock: WriterLock | None = None
        self._created: str | None = None  # target.ABSENT / EMPTY when this writer made the store
        self._keep = False  # a caller recorded provenance: keep the store even with no episode
        self._closed = False
        self._ends = np.zeros(0, dtype=np.int64)
        # Refused before anything is written, the lock file beside the target included.
        if check_target(self.url, storage_options) != STORE and not create and not swap_interrupted(self.url):
            raise StoreError(f"{self.url}: no raydata store here")
        self._made_dirs = make_parents(self.url)
        try:
            self._lock = acquire_store_lock(self.url, storage_options)
            recover_interrupted_swap(self.url)
            # Again under the lock: another writer may have created the store meanwhile.
            state = check_target(self.url, storage_options)
            if state != STORE and not create:
                raise StoreError(f"{self.url}: no raydata store here")
            self._open(state, fps, world_frame, source)
        except BaseException:
            self.close()
            raise

    def _open(self, state: str, fps: float | None, world_frame: str | None, source: dict[str, Any] | None) -> None:
        info: dict[str, Any]
        if state == STORE:
            self.root = open_group(self.url, "r+", self.storage_options)
            info = dict(self.root.attrs.get(fmt.ATTRS_KEY, {}))  # type: ignore[arg-type]  # checked: a raydata store
            if (version := format_version(info)) != fmt.FORMAT_VERSION:
                raise StoreError(f"{self.url}: store format version {version}, this raydata writes "
                                 f"{fmt.FORMAT_VERSION}")
        else:
            info = StoreInfo.new(
                fps=fps, world_frame=world_frame, source=source or {}, writer=f"raydata {__version__}",
                created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                binding=binding.new_binding(),
            ).to_attrs()
            self._created = state
            # The group and its attrs in one write: a kill right after still leaves a raydata store.
            self.root = create_group(self.url, {fmt.ATTRS_KEY: info}, self.storage_options)
        self.info = info
        # Records every chunk written from here on (stores created before bindings stay unbound).
        self.root = binding.bind(self.root, self.binding_record, created=self._created is not None)
        self._ensure_meta_arrays()
        self._ends = np.asarray(array_at(self.root, fmt.EPISODE_ENDS)[:], dtype=np.int64)
        self._sources = set(self.committed_sources())
        self._truncate_to_committed()
        if not self.num_episodes:
            # A first commit killed after its attrs write left a schema no episode backs; the next
            # first episode defines it afresh.
            self.update_info(self.store_info.replace(cameras={}, action={}, state={}, stats={}))
            if self.binding_record is None:  # nothing committed, so nothing unrecorded: bound from here on
                self.update_info(self.store_info.replace(binding=binding.new_binding()))
                self.root = binding.bind(self.root, self.binding_record, created=True)

    def _ensure_meta_arrays(self) -> None:
        """Create the meta arrays a store needs; after a kill during creation, the missing ones."""
        meta = ((fmt.EPISODE_ENDS, "int64"), (fmt.EPISODE_TASK, "int32"), (fmt.EPISODE_SOURCE, str))
        missing = [(path, dtype) for path, dtype in meta if path not in self.root]
        if not missing:
            return
        if fmt.EPISODE_ENDS in self.root and array_at(self.root, fmt.EPISODE_ENDS).shape[0] or "data" in self.root:
            # Only a store that never committed an episode may lack them; anything else is damage
            # that recreating empty arrays would hide.
            raise StoreError(f"{self.url}: {missing[0][0]} is missing; the store is damaged (run `raydata validate`)")
        for path, dtype in missing:
            self.root.create_array(path, shape=(0,), chunks=(self.layout.meta_chunk,), dtype=dtype,
                                   compressors=self.layout.meta_compressors())

    # -- context management --------------------------------------------------------------------
    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the lock; a store this writer created and committed nothing to is removed first."""
        if self._closed:
            return
        self._closed = True
        removed = self._created is None  # nothing was created (a failed open): only the parents go
        try:
            if self._created is not None and not self.num_episodes and not self._keep:
                # Under the lock, so no other writer is using what goes.
                remove_created(self.url, self._created, self.storage_options)
                removed = True
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None
            if removed:  # after the release: the lock file lived in the innermost of them
                remove_dirs(self._made_dirs)

    # -- state ---------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._ends)

    @property
    def num_frames(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def has_source(self, source_id: str) -> bool:
        """Whether an episode from ``source_id`` is already committed (resume skips it)."""
        return source_id in self._sources

    def committed_sources(self) -> list[str]:
        """Source ids of the committed episodes, in store order (``meta/episode_source``)."""
        n = self.num_episodes
        return [str(s) for s in np.asarray(array_at(self.root, fmt.EPISODE_SOURCE)[:n])] if n else []

    def _committed_stats(self, keys: Iterable[str]) -> dict[str, RunningStats]:
        """Stats of the committed frames per key: the attrs copy if it covers exactly the committed
        episodes, else recomputed from the data (a commit died after writing its stats)."""
        stored = self.store_info.stats_arrays(self.num_episodes)
        if stored is not None:
            return {key: RunningStats.from_dict(v) for key, v in stored.items()}
        if not self.num_episodes:
            return {}
        n = self.num_frames
        paths = {key: fmt.ACTION if key == "action" else f"data/{key}" for key in keys}
        return {key: RunningStats.of(np.asarray(array_at(self.root, path)[:n])) for key, path in paths.items()}

    def _data_arrays(self) -> list[zarr.Array[Any]]:
        data = self.root.get("data")
        return walk_arrays(data) if isinstance(data, zarr.Group) else []

    def _truncate_to_committed(self) -> None:
        n = self.num_frames
        if n == 0 and "data" in self.root:
            # Nothing under data/ is committed yet; arrays of a dead first episode would otherwise
            # outlive it (with zero frames) and bind the next first episode to their fields.
            del self.root["data"]
        arrays = self._data_arrays()
        binding.rerecord_tails(self.root, arrays, n)  # before the truncation hides the interrupted write
        for array in arrays:
            if array.shape[0] < n:
                raise StoreError(
                    f"{self.url}: {array.path} has {array.shape[0]} frames but committed episodes end at {n}; "
                    "the store is damaged (run `raydata validate`)"
                )
            if array.shape[0] > n:
                array.resize((n,) + array.shape[1:])
        for path in (fmt.EPISODE_TASK, fmt.EPISODE_SOURCE):
            array = array_at(self.root, path)
            if array.shape[0] != self.num_episodes:
                array.resize((self.num_episodes,))

    # -- writing -------------------------------------------------------------------------------
    @contextmanager
    def episode(
        self,
        source_id: str,
        task: str = "",
        cameras: dict[str, CameraInfo] | None = None,
        world_frame: str | None = None,
        fps: float | None = None,
    ) -> Iterator[EpisodeWriter]:
        """Stream an episode in batches of frames; it is committed when the block exits cleanly.

        On an exception the frames written so far are dropped and the store is as before.
        ``world_frame`` (the frame poses map from) is recorded by the first episode that names it;
        an episode naming another frame is refused, since its rays would not be comparable.
        ``fps`` (the source's uniform frame rate, if it has one) is recorded as in :class:`Episode`.
        """
        if self.has_source(source_id):
            raise StoreInputError(f"{self.url}: source {source_id!r} is already in the store")
        stored = self.store_info.world_frame
        if world_frame and stored and world_frame != stored:
            raise StoreInputError(
                f"{self.url}: episode {self.num_episodes} ({source_id}) has poses in frame {world_frame!r}, "
                f"but the store's world frame is {stored!r}"
            )
        for cam in cameras or {}:
            if problem := fmt.name_problem(cam):
                raise StoreInputError(f"{self.url}: episode {self.num_episodes} ({source_id}), camera name: {problem}")
        ep = EpisodeWriter(self, source_id, task, dict(cameras or {}), world_frame)
        ep.fps = fps
        # What a commit changes in the attrs; ``source`` is the caller's (it may record the failure).
        committed = copy.deepcopy(self.store_info)
        try:
            yield ep
            ep._commit()
        except BaseException:
            # The attrs on storage may already describe the dropped episode (tasks, stats); stats
            # carry their episode count, so readers and the next commit detect and ignore them.
            self.update_info(self.store_info.replace(
                tasks=committed.tasks, cameras=committed.cameras, action=committed.action, state=committed.state,
                stats=committed.stats, world_frame=committed.world_frame, fps=committed.fps))
            self._truncate_to_committed()
            raise

    def append_episode(self, episode: Episode) -> int:
        """Write one whole episode; returns its index."""
        batches = [episode.frames] if isinstance(episode.frames, Frames) else episode.frames
        with self.episode(episode.source_id, episode.task, episode.cameras, episode.world_frame, episode.fps) as ep:
            for batch in batches:
                ep.append(batch)
            # Names already in the store stay (the first episode that has them defines them).
            have = self.store_info
            ep.set_names(episode.action_names if have.action_names is None else None,
                         {k: v for k, v in episode.state_names.items() if have.state_names(k) is None})
        return self.num_episodes - 1

    def write_attrs(self) -> None:
        """Persist :attr:`info` (``attrs["raydata"]``) now, in one atomic write.

        For provenance a caller records into :attr:`provenance` between episodes (e.g. failed
        simulator attempts); the format's own keys are maintained by the writer.
        """
        self._keep = True
        self._write_info()

    def _write_info(self) -> None:
        binding.flush(self.root)  # the chunks' records first: they must cover whatever a commit publishes
        self.root.attrs[fmt.ATTRS_KEY] = self.info

    @property
    def store_info(self) -> StoreInfo:
        """:attr:`info` as a typed record (a snapshot: change it with :meth:`update_info`)."""
        return StoreInfo.from_attrs(self.info, self.url)

    def update_info(self, info: StoreInfo) -> None:
        """Make :attr:`info` hold ``info`` (persisted by the next attrs write), changing in place only
        what differs (:func:`raydata.store.spec.apply_info`): :attr:`info` stays the same dict and its
        unchanged values the same objects, since callers hold references into them."""
        apply_info(self.info, info)

    @property
    def provenance(self) -> dict[str, Any]:
        """The live ``source`` record of :attr:`info` (what produced the store): what a caller adds to it
        in place, :meth:`write_attrs` or the next commit persists."""
        return provenance_record(self.info)

    def stored_camera(self, camera: str) -> CameraMeta | None:
        """The attrs record of ``camera`` (set by the first committed episode), None before it has one."""
        return self.store_info.cameras.get(camera)

    def stored_cameras(self) -> dict[str, CameraMeta]:
        """Every camera's attrs record (empty before the first commit)."""
        return dict(self.store_info.cameras)

    def set_camera(self, camera: str, meta: CameraMeta) -> None:
        """Replace ``camera``'s attrs record in :attr:`info` (persisted by the next attrs write)."""
        set_camera_entry(self.info, camera, meta)

    @property
    def binding_record(self) -> Any:
        """The store's chunk binding record (None: a store written before bindings)."""
        return self.store_info.binding

    def ensure_array(self, path: str, tail: tuple[int, ...], dtype: Any, kind: str) -> zarr.Array[Any]:
        """The per-frame array ``path`` with frames of shape ``tail``, created at the committed length
        if missing. ``kind`` is ``"image"`` (sharded: rgb one frame per chunk, rays one shard per chunk) or ``"lowdim"``
        (one large chunk: timestamps, actions, state, K, poses). Raises :class:`StoreInputError` if the
        array exists with another frame shape."""
        if path in self.root:
            array = array_at(self.root, path)
            if array.shape[1:] != tail:
                raise StoreInputError(f"{self.url}: {path} holds frames of shape {array.shape[1:]}, got {tail}")
            return array
        attributes: dict[str, Any] = {}
        if kind == "image" and path.endswith("/rays"):
            # Many frames per inner chunk: a static camera's repeated map then compresses to nothing.
            chunks = (self.layout.ray_frames_per_chunk(),) + tail
            shards = (self.layout.frames_per_shard,) + tail
            codecs = self.layout.ray_codecs(tail)
            if self.layout.compact_rays:
                attributes = {fmt.RAY_ATTRS_KEY: {"quantum": fmt.RAY_QUANTUM}}
        elif kind == "image":
            chunks = (1,) + tail
            shards = (self.layout.frames_per_shard,) + tail
            codecs = self.layout.frame_codecs(path)  # a camera's image codec
        else:
            chunks = (self.layout.lowdim_chunk_frames,) + tail
            shards = None
            codecs = {"compressors": self.layout.with_checksum(self.layout.float_compressor())}
        return self.root.create_array(
            path, shape=(self.num_frames,) + tail, chunks=chunks, shards=shards, dtype=dtype, fill_value=0,
            attributes=attributes or None, **codecs,
        )


class EpisodeWriter:
    """Appends frame batches of one episode past the committed end of the store."""

    def __init__(
        self, writer: StoreWriter, source_id: str, task: str, cameras: dict[str, CameraInfo], world_frame: str | None
    ) -> None:
        self.writer = writer
        self.world_frame = world_frame
        self.fps: float | None = None  # the source's uniform frame rate, if it has one (StoreWriter.episode)
        self.source_id = source_id
        self.task = task
        self.cameras = cameras
        self.length = 0  # frames appended (validated), written or still buffered
        self._written = 0  # frames of this episode already in the image arrays
        self._pending: dict[str, tuple[str, list[np.ndarray]]] = {}  # path -> (kind, validated values not yet written)
        self._last_timestamp: int | None = None
        self._paths: set[str] | None = None  # arrays the first batch wrote; later batches must match
        self._stats: dict[str, RunningStats] = {}
        self.index = writer.num_episodes

    def _where(self, field: str, first: int | None = None) -> str:
        where = f"{self.writer.url}: episode {self.index} ({self.source_id}), {field}"
        return where if first is None else f"{where}, frame {first}"

    def append(self, frames: Frames) -> None:
        """Validate and write a batch of frames. Raises :class:`StoreInputError` naming the field."""
        T = len(frames)
        if T == 0:
            return
        validated = self._validated(frames, T)
        paths = {path for path, _, _ in validated}
        if self._paths is not None and paths != self._paths:
            # Every array must grow by the same frames, or the commit would publish unequal lengths.
            raise StoreInputError(
                self._where("frames", self.length) + ": this batch's fields differ from the episode's earlier batches "
                f"(missing {sorted(self._paths - paths)}, extra {sorted(paths - self._paths)})"
            )
        self._paths = paths
        self._last_timestamp = int(validated[0][1][-1])
        for path, value, kind in validated:
            self._pending.setdefault(path, (kind, []))[1].append(value)
        self.length += T
        self._flush(final=False)
        action = np.asarray(frames.action)
        self._stats["action"] = merge_optional(self._stats.get("action"), RunningStats.of(action))
        for key, value in frames.state.items():
            self._stats[f"state/{key}"] = merge_optional(self._stats.get(f"state/{key}"), RunningStats.of(value))

    def _flush(self, final: bool) -> None:
        """Write buffered image frames up to the last shard boundary; at the commit, everything.

        Image arrays are sharded by ``frames_per_shard`` frames; a write that ends inside a shard
        makes the next one read, merge and rewrite it, so image writes end on shard boundaries
        (counted in store frames) and the remainder waits. Low-dimensional arrays live in one large
        chunk, which every write would rewrite whole, so they are written once per episode, at the
        commit. Every array grows once per write and all arrays are written concurrently.
        """
        w = self.writer
        start = w.num_frames + self._written
        buffered = self.length - self._written
        shard = w.layout.frames_per_shard
        n = buffered if final else (start + buffered) // shard * shard - start
        if n <= 0 and not final:
            return
        writes: list[tuple[str, str, int, np.ndarray]] = []  # path, kind, first store frame, values
        for path, (kind, parts) in self._pending.items():
            if not parts or (kind == "lowdim" and not final):
                continue
            values = np.concatenate(parts) if len(parts) > 1 else parts[0]
            if kind == "lowdim":
                writes.append((path, kind, w.num_frames, values))
                parts.clear()
            elif n > 0:
                writes.append((path, kind, start, values[:n]))
                parts[:] = [values[n:]] if n < buffered else []
        # zarr's default (skip chunks equal to the fill value) compares every chunk with a fresh
        # array of zeros: half the CPU of a write. Camera frames are never all zeros worth skipping.
        with zarr.config.set({"array.write_empty_chunks": True}):
            arrays = [(w.ensure_array(path, v.shape[1:], v.dtype, kind), first, v) for path, kind, first, v in writes]

        grow_and_write(arrays)
        self._written += max(n, 0)

    def _validated(self, frames: Frames, T: int) -> list[tuple[str, np.ndarray, str]]:
        w = self.writer
        out: list[tuple[str, np.ndarray, str]] = []
        ts = np.asarray(frames.timestamp)
        if ts.shape != (T,) or not np.issubdtype(ts.dtype, np.integer):
            raise StoreInputError(self._where("timestamp") + f": expected ({T},) integer nanoseconds, got {ts.shape} "
                                                             f"{ts.dtype}")
        ts = ts.astype(np.int64)
        prev = self._last_timestamp
        steps = np.diff(ts if prev is None else np.concatenate([[prev], ts]))
        if (steps < 0).any():
            bad = int(np.argmax(steps < 0)) + (0 if prev is None else -1) + 1
            raise StoreInputError(
                self._where("timestamp", self.length + bad) + ": timestamps go backwards (sort the source first)")
        out.append((fmt.TIMESTAMP, ts, "lowdim"))
        out.append((fmt.ACTION, self._finite_2d(frames.action, "action", T), "lowdim"))
        # Names become array paths: checked before anything else uses them.
        for what, names in (("state key", frames.state), ("camera name", frames.cameras)):
            for name in names:
                if problem := fmt.name_problem(name):
                    raise StoreInputError(self._where(what) + f": {problem}")
        stored = w.store_info
        known_state = set(stored.state) if w.num_episodes else None
        if known_state is not None and known_state != set(frames.state):
            raise StoreInputError(self._where("state") + f": keys {sorted(frames.state)} differ from the store's "
                                                         f"{sorted(known_state)}")
        for key, value in frames.state.items():
            out.append((fmt.state_array(key), self._finite_2d(value, f"state/{key}", T), "lowdim"))
        known_cams = set(stored.cameras) if w.num_episodes else None
        if known_cams is not None and known_cams != set(frames.cameras):
            # A folder mixing camera rigs fails here once per recording: say what to do about it.
            raise StoreInputError(self._where("cameras") + f": {sorted(frames.cameras)} differ from the store's "
                                                           f"{sorted(known_cams)}; a store holds one camera rig: "
                                                           "convert each rig into its own store, or keep the cameras "
                                                           "they share with --cameras")
        for cam, data in frames.cameras.items():
            out.extend(self._camera_arrays(cam, data, T))
        return out

    def _finite_2d(self, value: Any, field: str, T: int) -> np.ndarray:
        arr = np.asarray(value, dtype=np.float32)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[0] != T:
            raise StoreInputError(self._where(field) + f": expected ({T}, D), got {np.shape(value)}")
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise StoreInputError(self._where(field, self.length + int(np.argmax(bad))) + ": NaN or inf")
        return arr

    def _camera_info(self, cam: str, rgb: np.ndarray) -> CameraInfo:
        info = self.cameras.get(cam)
        stored = self.writer.stored_camera(cam)
        if info is None:
            info = CameraInfo(
                height=stored.height if stored else rgb.shape[1], width=stored.width if stored else rgb.shape[2],
                patch_size=stored.patch_size if stored else 16, distortion=stored.distortion if stored else None,
            )
        elif stored is not None:
            # The attrs hold one camera model per camera: rays made with another could not be checked.
            differs = CameraMeta(info.height, info.width, info.patch_size, info.distortion).model_differs(stored)
            if differs:
                raise StoreInputError(self._where(f"camera {cam}") + f": {differs}")
        self.cameras[cam] = info
        return info

    def _camera_arrays(self, cam: str, data: CameraFrames, T: int) -> list[tuple[str, np.ndarray, str]]:
        rgb = np.asarray(data.rgb)
        if rgb.ndim != 4 or rgb.shape[0] != T or rgb.shape[3] != 3 or rgb.dtype != np.uint8:
            raise StoreInputError(self._where(f"camera {cam} rgb") + f": expected ({T}, H, W, 3) uint8, got "
                                                                     f"{rgb.shape} {rgb.dtype}")
        info = self._camera_info(cam, rgb)
        if rgb.shape[1:3] != (info.height, info.width):
            raise StoreInputError(
                self._where(f"camera {cam} rgb") + f": images are {rgb.shape[2]}x{rgb.shape[1]} (WxH), camera info "
                                                   f"says {info.width}x{info.height}"
            )
        stored = self.writer.stored_camera(cam)
        calibrated = (data.intrinsics is not None, data.cam_from_world is not None)
        if stored is not None and (stored.has_intrinsics, stored.has_extrinsics) != calibrated:
            raise StoreInputError(
                self._where(f"camera {cam}") + f": intrinsics/extrinsics given = {calibrated}, "
                f"but earlier episodes have {(stored.has_intrinsics, stored.has_extrinsics)}; "
                "calibrate all episodes alike"
            )
        out = [(fmt.camera_array(cam, "rgb"), rgb, "image")]
        # K is checked as stored (float32), so a K that only float64 holds (f = 1e-40) is refused here.
        K = self._checked(cam, "intrinsics", data.intrinsics, (T, 3, 3), validate_intrinsics, np.float32)
        pose = self._checked(cam, "cam_from_world", data.cam_from_world, (T, 4, 4), validate_transform)
        if K is not None:
            out.append((fmt.camera_array(cam, "intrinsics"), K.astype(np.float32), "lowdim"))
        if pose is not None:
            out.append((fmt.camera_array(cam, "cam_from_world"), np.ascontiguousarray(pose), "lowdim"))
        if K is not None and pose is not None:
            # Rays come from the K as stored (float32), so a reader recomputing them agrees exactly.
            rays = patch_rays(K.astype(np.float32), pose, info.height, info.width, info.patch_size, info.distortion)
            out.append((fmt.camera_array(cam, "rays"), self._stored_rays(cam, rays), "image"))
        return out

    def _stored_rays(self, cam: str, rays: np.ndarray) -> np.ndarray:
        """``rays`` as the camera's rays array stores them: rounded to its quantum (compact rays) or exact."""
        path = fmt.camera_array(cam, "rays")
        w = self.writer
        quantum = fmt.ray_quantum(array_at(w.root, path)) if path in w.root else (
            fmt.RAY_QUANTUM if w.layout.compact_rays else None)
        problem = fmt.ray_range_problem(rays) if quantum else None
        if problem:
            raise StoreInputError(f"camera {cam}: {problem}")
        return fmt.quantize_rays(rays, quantum)

    def _checked(self, cam: str, field: str, value: np.ndarray | None, shape: tuple[int, ...], check: Any,
                 stored_dtype: Any = np.float64) -> np.ndarray | None:
        """``value`` broadcast to ``shape`` and validated by ``check``, or None for an uncalibrated camera."""
        if value is None:
            return None
        try:
            full = np.broadcast_to(np.asarray(value, dtype=stored_dtype).astype(np.float64), shape)
        except ValueError:
            raise StoreInputError(
                self._where(f"camera {cam} {field}") + f": expected {shape[1:]} or {shape}, got {np.shape(value)}"
            ) from None
        try:
            check(full, field)
        except GeometryError as exc:
            raise StoreInputError(self._where(f"camera {cam} {field}") + f": {exc}") from None
        return full

    def _commit(self) -> None:
        w = self.writer
        if self.length == 0:
            raise StoreInputError(self._where("frames") + ": episode has no frames")
        self._flush(final=True)
        info = w.store_info
        if self.task not in info.tasks:
            info = info.replace(tasks=(*info.tasks, self.task))
        task_index = info.tasks.index(self.task)
        if w.num_episodes == 0:
            info = self._describe_first_episode(info)
        if self.world_frame and not info.world_frame:
            info = info.replace(world_frame=self.world_frame)
        if self.fps:
            # The first episode tells a store opened without fps its rate; a store holding two rates has none.
            if w.num_episodes == 0 and info.fps is None:
                info = info.replace(fps=float(self.fps))
            elif info.fps is not None and not math.isclose(float(info.fps), float(self.fps), rel_tol=1e-9):
                info = info.replace(fps=None)
        stats = w._committed_stats(self._stats)
        for key, s in self._stats.items():
            stats[key] = merge_optional(stats.get(key), s)
        w.update_info(info.with_stats(w.num_episodes + 1, {k: s.to_dict() for k, s in stats.items()}))
        w._write_info()
        e = w.num_episodes
        new_end = w.num_frames + self.length
        # Every chunk is written even when it equals the fill value (task index 0): `raydata validate`
        # reports a missing chunk as damage, so no chunk may be legitimately absent.
        with zarr.config.set({"array.write_empty_chunks": True}):
            for path, value in ((fmt.EPISODE_TASK, task_index), (fmt.EPISODE_SOURCE, self.source_id)):
                array = array_at(w.root, path)
                array.resize((e + 1,))
                array[e] = value
            if w._lock is not None:
                w._lock.check()  # an object-store lease lost while writing: another writer may own the store now
            append_then_grow(array_at(w.root, fmt.EPISODE_ENDS), e, new_end)  # the commit point
        w._ends = np.append(w._ends, new_end)
        w._sources.add(self.source_id)

    def _describe_first_episode(self, info: StoreInfo) -> StoreInfo:
        """``info`` with the schema the store's first episode defines: dimensions and camera records."""
        w = self.writer
        state_dims = {path.removeprefix(fmt.STATE_GROUP + "/"): int(array_at(w.root, path).shape[1])
                      for path in sorted(self._paths or ()) if path.startswith(fmt.STATE_GROUP + "/")}
        info = info.with_dims(int(array_at(w.root, fmt.ACTION).shape[1]), state_dims)
        cameras = dict(info.cameras)
        for cam, cinfo in self.cameras.items():
            has_k = fmt.camera_array(cam, "intrinsics") in w.root
            has_pose = fmt.camera_array(cam, "cam_from_world") in w.root
            cameras[cam] = CameraMeta(
                height=cinfo.height, width=cinfo.width, patch_size=cinfo.patch_size, distortion=cinfo.distortion,
                has_intrinsics=has_k, has_extrinsics=has_pose, calibration=cinfo.calibration,
                frame_id=cinfo.frame_id, mount=cinfo.mount,
                # read back from the array's metadata, the authority (e.g. a resumed store keeps its codec)
                codec=array_codec(array_at(w.root, fmt.camera_array(cam, "rgb"))),
            )
        return info.replace(cameras=cameras)

    def set_names(self, action_names: list[str] | None = None, state_names: dict[str, list[str]] | None = None) -> None:
        """Record human-readable names of action and state dimensions in the attrs."""
        w = self.writer
        w.update_info(w.store_info.with_names(action_names, state_names))
