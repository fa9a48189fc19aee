"""LeRobot dataset format v3.0 written from a raydata store, with the camera geometry kept.

Layout (as ``lerobot.datasets`` writes it; docs/interop.md maps every field)::

    meta/info.json                      codebase_version "v3.0", integer fps, features, path templates
    meta/stats.json                     per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                  task strings (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: data/video file indices,
                                        dataset_from/to_index, videos/<key>/from/to_timestamp, stats/*
    meta/raydata.json                   the store's attrs and how this export mapped them
    data/chunk-000/file-000.parquet     one row per frame
    videos/observation.images.<cam>/chunk-000/file-000.mp4   episodes concatenated

Geometry travels per frame as ``camera_intrinsics.<cam>`` (float32 ``[fx, fy, cx, cy]`` of the
stored image) and ``camera_extrinsics.<cam>`` (float64 ``cam_from_world`` as ``[x, y, z, qx, qy,
qz, qw]``), outside ``observation.*`` so LeRobot policies do not take it as robot state.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from raydata.dataset import open_store, parse_episodes
from raydata.geometry import xyz_quat_from_transform
from raydata.inputs import check_new_output
from raydata.interop import InteropError, partial_path
from raydata.interop import lerobot_stats as lstats
from raydata.interop import video as vid
from raydata.jsonutil import plain
from raydata.optional import require_package
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.store.spec import CameraMeta

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
RAYDATA_PATH = "meta/raydata.json"
IMAGE_PREFIX = "observation.images."
INTRINSICS_PREFIX = "camera_intrinsics."
EXTRINSICS_PREFIX = "camera_extrinsics."
TIMESTAMP_NS = "raydata.timestamp_ns"  # the store's clock, so an import restores it exactly
READ_BLOCK = 64  # frames read from the store at a time (one shard)
INTRINSICS_NAMES = ["fx", "fy", "cx", "cy"]
EXTRINSICS_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]


def pyarrow() -> tuple[Any, Any]:
    require_package("pyarrow", "lerobot", "LeRobot datasets")  # one line naming the extra if absent
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def chunk_file(n: int) -> tuple[int, int]:
    """``(chunk_index, file_index)`` of the ``n``-th file of a kind (``CHUNKS_SIZE`` files per chunk)."""
    return n // CHUNKS_SIZE, n % CHUNKS_SIZE


def select_episodes(spec: str | None, total: int) -> list[int]:
    """The episodes an export takes: ``"0,2,5-7"`` -> ``[0, 2, 5, 6, 7]`` (sorted, once each), ``None``
    -> all ``total``. Parsed by :func:`raydata.dataset.parse_episodes`, which refuses out-of-range ones."""
    if not spec:
        return list(range(total))
    out = parse_episodes(spec, total)
    if not out:
        raise InteropError(f"--episodes {spec!r}: selects no episode")
    return sorted(dict.fromkeys(out))


def export_fps(reader: StoreReader, fps: int | None) -> int:
    if fps is not None:
        if fps <= 0:
            raise InteropError(f"--fps {fps}: must be a positive integer")
        return int(fps)
    stored = reader.fps
    if stored is None:
        raise InteropError(f"{reader.url}: the store records no fps; LeRobot needs an integer frame rate: pass --fps N")
    if abs(stored - round(stored)) > 1e-6:
        raise InteropError(f"{reader.url}: fps {stored} is not an integer, which LeRobot v3 requires; pass --fps N "
                           "(timestamps become frame_index / N)")
    return round(stored)


@dataclass
class _State:
    """Where the export is: open files and what every episode row needs."""

    data_files: int = 0
    data_bytes_in_file: int = 0
    data_writer: Any = None
    videos: dict[str, vid.VideoWriter] = field(default_factory=dict)
    video_files: dict[str, int] = field(default_factory=dict)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    stats: list[dict[str, dict[str, np.ndarray]]] = field(default_factory=list)


class LeRobotExporter:
    """Writes one LeRobot v3.0 dataset from a store; see :func:`export_lerobot`."""

    def __init__(self, reader: StoreReader, out: Path, fps: int, vcodec: str, crf: int, episodes: list[int],
                 notes: list[str]) -> None:
        self.reader, self.out, self.fps, self.vcodec, self.crf = reader, out, fps, vcodec, crf
        self.selected = episodes
        self.notes = notes
        self.pa, self.pq = pyarrow()
        self.cameras = list(reader.cameras)
        self.state_keys = reader.state_keys
        self.state_slices: dict[str, list[int]] = {}
        at = 0
        for key in self.state_keys:
            dim = int(reader.info.state_dims()[key] or 0)
            self.state_slices[key] = [at, at + dim]
            at += dim
        self.state_dim = at
        self.action_dim = int(reader.info.action_dim or 0)
        self.sizes: dict[str, tuple[int, int]] = {}
        for cam in self.cameras:
            c = reader.cameras[cam]
            self.sizes[cam] = vid.even_size(c.height, c.width)
            if self.sizes[cam] != (c.height, c.width):
                notes.append(f"camera {cam}: {c.width}x{c.height} is odd for yuv420p; padded to "
                             f"{self.sizes[cam][1]}x{self.sizes[cam][0]} at the bottom/right (edge pixels repeated, "
                             "K unchanged; raydata import crops it off)")
        tasks_used = sorted({int(reader.episode_task_index[e]) for e in episodes})
        self.tasks = [reader.tasks[t] for t in tasks_used]
        self.task_index = {t: i for i, t in enumerate(tasks_used)}

    # -- features --------------------------------------------------------------------------------
    def _action_names(self) -> list[str] | None:
        return self.reader.info.action_names or None

    def features(self, video_infos: dict[str, dict[str, Any]]) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        info = self.reader.info
        for cam in self.cameras:
            c = info.cameras[cam]
            h, w = self.sizes[cam]
            feats[IMAGE_PREFIX + cam] = {
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {**video_infos[cam], "raydata.camera": self._camera_block(cam, c)},
            }
        if self.state_dim:
            names = []
            for key in self.state_keys:
                given = info.state_names(key) or []
                dim = self.state_slices[key][1] - self.state_slices[key][0]
                named = bool(given) and len(given) == dim
                names += [f"{key}.{n}" for n in given] if named else [f"{key}.{i}" for i in range(dim)]
            feats["observation.state"] = {"dtype": "float32", "shape": [self.state_dim], "names": names}
        feats["action"] = {"dtype": "float32", "shape": [self.action_dim], "names": self._action_names()}
        for cam in self.cameras:
            c = info.cameras[cam]
            if c.has_intrinsics:
                feats[INTRINSICS_PREFIX + cam] = {"dtype": "float32", "shape": [4], "names": INTRINSICS_NAMES}
            if c.has_extrinsics:
                feats[EXTRINSICS_PREFIX + cam] = {"dtype": "float64", "shape": [7], "names": EXTRINSICS_NAMES}
        feats[TIMESTAMP_NS] = {"dtype": "int64", "shape": [1], "names": None}
        for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            feats[key] = {"dtype": "float32" if key == "timestamp" else "int64", "shape": [1], "names": None}
        for ft in feats.values():
            ft["fps"] = self.fps
        return feats

    def _camera_block(self, cam: str, c: CameraMeta) -> dict[str, Any]:
        # The export's own "raydata.camera" block (docs/interop.md), read back by :class:`LeRobotImport`.
        return {
            "height": c.height, "width": c.width,
            "intrinsics_feature": INTRINSICS_PREFIX + cam if c.has_intrinsics else None,
            "extrinsics_feature": EXTRINSICS_PREFIX + cam if c.has_extrinsics else None,
            "extrinsics": "cam_from_world [x, y, z, qx, qy, qz, qw], metres, OpenCV camera axes",
            "world_frame": self.reader.info.world_frame,
            "distortion_model": c.distortion.model if c.distortion else "none",
            "distortion_coeffs": list(c.distortion.coeffs) if c.distortion else [],
            "frame_id": c.frame_id, "mount": c.mount, "calibration": dict(c.calibration),
            "patch_size": c.patch_size,
        }

    # -- writing ---------------------------------------------------------------------------------
    def run(self, on_progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
        st = _State()
        total = sum(b - a for a, b in map(self.reader.episode_range, self.selected))
        index = 0
        ok = False
        try:
            for new_e, e in enumerate(self.selected):
                row, stats, n = self._episode(st, new_e, e, index)
                st.episodes.append(row)
                st.stats.append(stats)
                index += n
                if on_progress is not None:
                    on_progress(index, total)
            ok = True
        finally:
            if st.data_writer is not None:
                st.data_writer.close()
            for w in st.videos.values():
                w.close(flush=ok)
        video_infos = {cam: self._video_info(cam) for cam in self.cameras}
        feats = self.features(video_infos)
        self._write_episodes(st, feats)
        self._write_tasks()
        agg = {k: lstats.aggregate([s[k] for s in st.stats]) for k in st.stats[0]}
        (self.out / STATS_PATH).write_text(json.dumps(lstats.jsonable(agg), indent=2))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.reader.info.source.get("robot"),
            "total_episodes": len(self.selected), "total_frames": index, "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_MB, "fps": self.fps,
            "splits": {"train": f"0:{len(self.selected)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": feats,
        }
        (self.out / INFO_PATH).write_text(json.dumps(info, indent=4))
        self._write_raydata_json()
        return {"episodes": len(self.selected), "frames": index, "fps": self.fps, "vcodec": self.vcodec,
                "crf": self.crf, "cameras": self.cameras, "tasks": len(self.tasks), "notes": self.notes}

    def _video_info(self, cam: str) -> dict[str, Any]:
        path = self.out / VIDEO_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=0, file_index=0)
        probed = vid.video_info(path)
        probed.pop("frames")
        return {**probed, "video.is_depth_map": False, "has_audio": False, "video.g": vid.DEFAULT_GOP,
                "video.crf": self.crf, "video.preset": vid.SVTAV1_PRESET if self.vcodec == "libsvtav1" else None,
                "video.fast_decode": 0, "video.video_backend": "pyav", "video.extra_options": {},
                "is_depth_map": False}

    def _episode(self, st: _State, new_e: int, e: int,
                 index0: int) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]], int]:
        r = self.reader
        start, stop = r.episode_range(e)
        n = stop - start
        if n < 1:
            raise InteropError(f"{r.url}: episode {e} has no frames")
        frame_index = np.arange(n, dtype=np.int64)
        cols: dict[str, np.ndarray] = {}
        if self.state_dim:
            cols["observation.state"] = np.concatenate(
                [r.lowdim(fmt.state_array(k))[start:stop] for k in self.state_keys], axis=1).astype(np.float32)
        cols["action"] = np.asarray(r.lowdim(fmt.ACTION)[start:stop], dtype=np.float32)
        for cam in self.cameras:
            c = r.cameras[cam]
            if c.has_intrinsics:
                K = r.lowdim(fmt.camera_array(cam, "intrinsics"))[start:stop]
                fxfycxcy = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1)
                cols[INTRINSICS_PREFIX + cam] = fxfycxcy.astype(np.float32)
                skew = np.abs(K[:, 0, 1]).max()
                if skew > 0:
                    self.notes.append(f"camera {cam}: K has skew {skew:g} px, which [fx, fy, cx, cy] cannot hold "
                                      "(dropped)")
            if c.has_extrinsics:
                xyz, quat = xyz_quat_from_transform(r.lowdim(fmt.camera_array(cam, "cam_from_world"))[start:stop])
                cols[EXTRINSICS_PREFIX + cam] = np.concatenate([xyz, quat], axis=1)
        cols[TIMESTAMP_NS] = np.asarray(r.lowdim(fmt.TIMESTAMP)[start:stop], dtype=np.int64)
        cols["timestamp"] = (frame_index / self.fps).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(n, new_e, dtype=np.int64)
        cols["index"] = index0 + frame_index
        cols["task_index"] = np.full(n, self.task_index[int(r.episode_task_index[e])], dtype=np.int64)
        stats = {k: lstats.vector_stats(v) for k, v in cols.items() if k != TIMESTAMP_NS}
        stats[TIMESTAMP_NS] = lstats.vector_stats(cols[TIMESTAMP_NS].astype(np.float64))

        data_ci, data_fi = self._write_data(st, cols, n)
        row: dict[str, Any] = {"episode_index": new_e, "data/chunk_index": data_ci, "data/file_index": data_fi,
                               "dataset_from_index": index0, "dataset_to_index": index0 + n}
        picks = set(lstats.sample_indices(n).tolist())
        for cam in self.cameras:
            key = IMAGE_PREFIX + cam
            writer = self._video_writer(st, cam)
            from_frames = writer.frames
            sampled = []
            for a in range(start, stop, READ_BLOCK):
                b = min(a + READ_BLOCK, stop)
                rgb = r.read(fmt.camera_array(cam, "rgb"), a, b)
                sampled += [rgb[i - (a - start)] for i in range(a - start, b - start) if i in picks]
                writer.write(vid.pad_even(rgb))
            ci, fi = chunk_file(st.video_files[cam])
            row.update({f"videos/{key}/chunk_index": ci, f"videos/{key}/file_index": fi,
                        f"videos/{key}/from_timestamp": from_frames / self.fps,
                        f"videos/{key}/to_timestamp": writer.frames / self.fps})
            stats[key] = lstats.image_stats(vid.pad_even(np.stack(sampled)))
        row.update({"tasks": [self.tasks[self.task_index[int(r.episode_task_index[e])]]], "length": n,
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    "raydata/source_episode": e, "raydata/source_id": r.episode_sources[e]})
        return row, stats, n

    def _write_data(self, st: _State, cols: dict[str, np.ndarray], n: int) -> tuple[int, int]:
        pa = self.pa
        arrays, names = [], []
        for k, v in cols.items():
            if v.ndim == 2:
                flat = pa.array(v.reshape(-1))
                # offsets from the row count, not arange(step=width): a 0-wide column (no action) is valid
                offsets = np.arange(v.shape[0] + 1, dtype=np.int32) * v.shape[1]
                arrays.append(pa.ListArray.from_arrays(pa.array(offsets), flat))
            else:
                arrays.append(pa.array(v))
            names.append(k)
        table = pa.Table.from_arrays(arrays, names=names)
        if st.data_writer is not None and st.data_bytes_in_file + table.nbytes > DATA_FILES_SIZE_MB * 1e6:
            st.data_writer.close()
            st.data_writer = None
            st.data_files += 1
            st.data_bytes_in_file = 0
        ci, fi = chunk_file(st.data_files)
        if st.data_writer is None:
            path = self.out / DATA_PATH.format(chunk_index=ci, file_index=fi)
            path.parent.mkdir(parents=True, exist_ok=True)
            st.data_writer = self.pq.ParquetWriter(str(path), table.schema)
        # One row group per episode, as LeRobot writes them, so a reader can fetch one episode alone.
        st.data_writer.write_table(table, row_group_size=max(n, 1))
        st.data_bytes_in_file += table.nbytes
        return ci, fi

    def _video_writer(self, st: _State, cam: str) -> vid.VideoWriter:
        writer = st.videos.get(cam)
        if writer is not None and writer.size_bytes() > VIDEO_FILES_SIZE_MB * 1e6:
            writer.close()
            st.video_files[cam] += 1
            writer = None
        if writer is None:
            st.video_files.setdefault(cam, 0)
            ci, fi = chunk_file(st.video_files[cam])
            h, w = self.sizes[cam]
            path = self.out / VIDEO_PATH.format(video_key=IMAGE_PREFIX + cam, chunk_index=ci, file_index=fi)
            writer = st.videos[cam] = vid.VideoWriter(path, self.fps, h, w, self.vcodec, self.crf)
        return writer

    def _write_episodes(self, st: _State, feats: dict[str, Any]) -> None:
        pa = self.pa
        rows = st.episodes
        columns: dict[str, Any] = {k: pa.array([r[k] for r in rows]) for k in rows[0]}
        for feat in st.stats[0]:
            for stat in st.stats[0][feat]:
                values = [np.asarray(s[feat][stat]) for s in st.stats]
                columns[f"stats/{feat}/{stat}"] = pa.array([v.tolist() for v in values])
        table = pa.table(columns)
        path = self.out / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pq.write_table(table, str(path))

    def _write_tasks(self) -> None:
        pa = self.pa
        # pandas metadata makes the task strings the DataFrame index, as LeRobot's
        # ``pd.read_parquet(meta/tasks.parquet)`` expects (``tasks.loc[task].task_index``).
        pandas_meta = {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None},
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3",
        }
        schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                           metadata={b"pandas": json.dumps(pandas_meta).encode()})
        table = pa.table({"task_index": pa.array(range(len(self.tasks)), pa.int64()),
                          "__index_level_0__": pa.array(self.tasks, pa.string())}, schema=schema)
        self.pq.write_table(table, str(self.out / TASKS_PATH))

    def _write_raydata_json(self) -> None:
        doc = {
            "raydata_export": 1,
            "store": self.reader.url,
            "attrs": self.reader.info.to_attrs(),
            "episodes": self.selected,
            "state_slices": self.state_slices,
            "timestamp_ns_feature": TIMESTAMP_NS,
            "cameras": {cam: {"video_feature": IMAGE_PREFIX + cam, "stored_height": self.reader.cameras[cam].height,
                              "stored_width": self.reader.cameras[cam].width} for cam in self.cameras},
            "notes": self.notes,
        }
        (self.out / RAYDATA_PATH).write_text(json.dumps(plain(doc), indent=2))


def _check_target(out: Path) -> None:
    check_new_output(out, directory=True, error=InteropError)


def export_lerobot(url: str | os.PathLike[str], out: str | os.PathLike[str], *, fps: int | None = None,
                   vcodec: str | None = None, crf: int = vid.DEFAULT_CRF, episodes: str | list[int] | None = None,
                   on_progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write the store at ``url`` as a LeRobot v3.0 dataset in the new directory ``out``.

    The dataset is built in a temporary directory beside ``out`` and renamed into place at the end,
    so a failed or killed export leaves ``out`` as it was. Returns a summary (episodes, frames,
    encoder, notes such as an encoder fallback or padded image sizes).
    """
    out = Path(out)
    _check_target(out)
    vid.av_module()
    pyarrow()
    reader = open_store(str(url))
    if reader.num_episodes == 0:
        raise InteropError(f"{reader.url}: the store has no committed episodes to export")
    if not reader.cameras:
        raise InteropError(f"{reader.url}: the store has no cameras; a LeRobot video dataset needs at least one")
    rate = export_fps(reader, fps)
    selected = episodes if isinstance(episodes, list) else select_episodes(episodes, reader.num_episodes)
    if not selected:
        raise InteropError(f"{reader.url}: no episodes selected")
    codec, note = vid.pick_encoder(vcodec)
    notes = [note] if note else []
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(out, directory=True)
    try:
        (tmp / "meta").mkdir()
        summary = LeRobotExporter(reader, tmp, rate, codec, crf, selected, notes).run(on_progress)
        if out.exists():
            out.rmdir()  # checked empty above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"out": str(out), **summary}
