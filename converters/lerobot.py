"""LeRobot datasets (v3.0, and v2.1) in: parquet frames and MP4 videos decoded with PyAV.

One source per episode. Actions are the ``action`` column; every other numeric ``observation.*``
column becomes a state array (``observation.state`` -> ``state``), or, for a dataset raydata
exported, the store's own state keys again (``meta/raydata.json`` records the slices). Each video
feature is a camera (``observation.images.front`` -> ``front``); its K and ``cam_from_world`` come
from the ``camera_intrinsics.<cam>`` / ``camera_extrinsics.<cam>`` columns when present, else the
camera is stored uncalibrated for ``raydata calibrate --store`` to fill in. ``--calibration CAM=FILE``
(``ConvertOptions.calibration``) gives a camera K, distortion and pose from a calibration file
instead: ``cam_from_world`` for a static camera, or ``cam_from_ee`` composed with the end-effector
pose state (:func:`raydata.eef.eef_pose_keys`) for a wrist camera. What the file holds replaces the
columns (as a ROS recipe's ``calibration_file`` replaces ``camera_info``); the camera attrs and the
report say where each came from. The dataset's metadata is
checked before anything is converted: ``info.json`` totals against the episode table and the data
files, and every video file an episode points at must exist; a mismatch fails naming the file and
the numbers.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from converters.base import ConvertOptions, FrameStream, Source
from converters.lerobot_options import LeRobotOptions
from raydata.errors import ConversionError, InputError, RaydataError
from raydata.geometry import Distortion, invert_transform, transform_from_xyz_quat
from raydata.inputs import check_input, read_small
from raydata.jsonutil import plain
from raydata.store import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.format import uncalibrated_reason
from raydata.sync import fps_problem

if TYPE_CHECKING:
    from raydata.calibration_files import CameraCalibration

INFO = "meta/info.json"
SUPPORTED = ("v3.0", "v2.1", "v2.0")
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
DECODE_BLOCK = 64  # frames decoded per camera before they are handed to the writer
JSON_LIMIT = 256 * 2**20  # metadata files (info.json, episodes.jsonl, raydata.json) are read whole


def _json(path: Path, lines: bool = False) -> Any:
    """A metadata file's JSON (or JSON lines), read boundedly; a FIFO or device is refused, not opened."""
    try:
        text = read_small(path, JSON_LIMIT, "LeRobot metadata").decode()
        return [json.loads(line) for line in text.splitlines() if line.strip()] if lines else json.loads(text)
    except InputError as exc:
        raise ConversionError(str(exc)) from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise ConversionError(f"{path}: not readable JSON ({exc})") from None


def _file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a data or video file, or None."""
    if not path.exists() and not path.is_symlink():
        return f"{path}: missing"
    try:
        check_input(path, directory_ok=False)
    except InputError as exc:
        return str(exc)
    return None


def _read_info(path: Path) -> dict[str, Any]:
    info = _json(path / INFO)
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise ConversionError(f"{path / INFO}: no 'features' table; not a LeRobot dataset")
    return info


def _on_clock(timestamp_ns: np.ndarray, fps: float) -> bool:
    """Whether an episode's timestamps tick at ``fps`` (a raydata export keeps the store's own
    timestamps, which may be irregular although info.json must give a rate)."""
    if len(timestamp_ns) < 2:
        return True
    period = 1e9 / fps
    return bool(np.abs(np.diff(timestamp_ns.astype(np.float64)) - period).max() <= 1e-3 * period)


def _column(table: Any, name: str, n: int) -> np.ndarray:
    """A (fixed-size) list column as ``(n, D)``, a scalar column as ``(n,)``."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)
    return col.to_numpy(zero_copy_only=False)


#: calibration-file fields kept in a camera's attrs beside where K and the pose came from
FILE_PROVENANCE = ("method", "reprojection_rms_px", "date", "world_frame", "format")


@dataclass(frozen=True)
class _FileCalibration:
    """A camera's geometry from ``--calibration CAM=FILE``, checked against the dataset before any frame is read."""

    path: Path
    cal: CameraCalibration
    ee_keys: tuple[str, ...] | None  # state keys of world_from_ee, for a wrist camera (cam_from_ee only)

    @property
    def label(self) -> str:
        return f"file {self.path.name}"

    def attrs(self, k_source: str, pose_source: str) -> dict[str, Any]:
        """The camera's ``calibration`` attrs: the ROS converter's ``intrinsics``/``extrinsics`` keys, and the file."""
        extra = {k: self.cal.extra[k] for k in FILE_PROVENANCE if self.cal.extra.get(k) is not None}
        return {"intrinsics": k_source, "extrinsics": pose_source, "calibration_file": str(self.path),
                "calibration_camera": self.cal.name, **({"file": plain(extra)} if extra else {})}


@dataclass
class _EpisodeMeta:
    index: int
    length: int
    tasks: list[str]
    data_file: Path
    from_index: int | None
    videos: dict[str, tuple[Path, float, float]]  # video key -> (file, from_s, to_s)


@dataclass(frozen=True)
class _EpisodeRows:
    """One episode's rows of the data table in frame order, and the arrays read from them."""

    meta: _EpisodeMeta
    table: Any  # pyarrow.Table
    n: int
    timestamp: np.ndarray  # (n,) int64 ns
    action: np.ndarray  # (n, A) float32
    state: dict[str, np.ndarray]
    task: str


@dataclass(frozen=True)
class _CameraPlan:
    """One camera's frames to decode: its feature, where they are, and its K and pose per frame."""

    key: str  # the video or image feature
    path: Path  # the video file, or the data file for parquet images
    t0: float  # the episode's span in the video, seconds
    t1: float
    size: tuple[int, int]  # stored (h, w)
    K: np.ndarray | None  # (n, 3, 3)
    pose: np.ndarray | None  # (n, 4, 4) cam_from_world


_UNUSED = " (the dataset's {} column not used)"


def _camera_intrinsics(cam: str, rows: _EpisodeRows, fc: _FileCalibration | None, size: tuple[int, int],
                       options: ConvertOptions) -> tuple[np.ndarray | None, str]:
    """``cam``'s K per frame (None: uncalibrated) and where it came from: the file, else the K column."""
    from raydata.imageops import stored_intrinsics
    from raydata.interop import lerobot as lr

    table, n = rows.table, rows.n
    kcol = lr.INTRINSICS_PREFIX + cam
    K, k_source = None, "none"
    if fc is not None and fc.cal.K is not None:
        K = np.repeat(fc.cal.K[None], n, axis=0)
        k_source = fc.label + (_UNUSED.format(kcol) if kcol in table.column_names else "")
    elif kcol in table.column_names:
        f = _column(table, kcol, n).astype(np.float64).reshape(n, 4)
        K = np.zeros((n, 3, 3))
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f[:, 0], f[:, 1], f[:, 2], f[:, 3], 1.0
        k_source = f"column {kcol}"
    if K is not None and options.size:
        K = np.stack([stored_intrinsics(k, size, options.size) for k in K])
    return K, k_source


def _camera_pose(cam: str, rows: _EpisodeRows, fc: _FileCalibration | None) -> tuple[np.ndarray | None, str]:
    """``cam``'s cam_from_world per frame (None: no pose) and where it came from: the file, else the pose column."""
    from raydata.interop import lerobot as lr

    table, n, e = rows.table, rows.n, rows.meta
    pcol = lr.EXTRINSICS_PREFIX + cam
    if fc is not None and (fc.cal.cam_from_world is not None or fc.cal.cam_from_ee is not None):
        replaced = _UNUSED.format(pcol) if pcol in table.column_names else ""
        if fc.cal.cam_from_world is not None:
            return (np.repeat(fc.cal.cam_from_world[None], n, axis=0),
                    f"{fc.label} cam_from_world (static){replaced}")
        return _wrist_pose(cam, rows, fc), (f"{fc.label} cam_from_ee @ state {'+'.join(fc.ee_keys or ())} "
                                            f"(per frame){replaced}")
    if pcol in table.column_names:
        x = _column(table, pcol, n).astype(np.float64).reshape(n, 7)
        try:
            pose = transform_from_xyz_quat(x[:, :3], x[:, 3:])
        except RaydataError as exc:
            raise ConversionError(f"{e.data_file}: episode {e.index} {pcol}: {exc}") from None
        return pose, f"column {pcol}"
    return None, "none"


def _wrist_pose(cam: str, rows: _EpisodeRows, fc: _FileCalibration) -> np.ndarray:
    """A wrist camera's cam_from_world per frame: the file's cam_from_ee composed with the end-effector state."""
    from raydata.eef import eef_poses

    e = rows.meta
    assert fc.cal.cam_from_ee is not None and fc.ee_keys is not None  # file_calibrations checked
    absent = [k for k in fc.ee_keys if k not in rows.state]
    if absent:
        raise ConversionError(f"{e.data_file}: episode {e.index} has no end-effector state {absent[0]} "
                              f"for camera {cam} (--calibration {cam})")
    try:
        world_from_ee = eef_poses(rows.state, fc.ee_keys)
    except RaydataError as exc:
        raise ConversionError(f"{e.data_file}: episode {e.index} end-effector pose "
                              f"{'+'.join(fc.ee_keys)}: {exc}") from None
    return fc.cal.cam_from_ee @ invert_transform(world_from_ee)


def _decode_block(decoder: Any, plan: _CameraPlan, a: int, b: int, rows: _EpisodeRows,
                  options: ConvertOptions) -> CameraFrames:
    """Frames ``a:b`` of one camera from its decoder, cropped to the stored size (and resized)."""
    from raydata.imageops import crop_resize
    from raydata.interop import InteropError

    try:
        images = [rgb for _, rgb in itertools.islice(decoder, b - a)]
    except InteropError as exc:
        raise ConversionError(str(exc)) from None
    if len(images) < b - a:
        raise ConversionError(f"{plan.path}: episode {rows.meta.index} of {plan.key} has {a + len(images)} video "
                              "frames "
                              f"in [{plan.t0:.4f}, {plan.t1:.4f}) s, but {rows.n} data rows")
    h, w = plan.size
    rgb = np.stack(images)[:, :h, :w]
    if options.size:
        rgb = np.stack([crop_resize(im, options.size) for im in rgb])
    return CameraFrames(rgb, None if plan.K is None else plan.K[a:b], None if plan.pose is None else plan.pose[a:b])


class LeRobotDataset:
    """The metadata of one dataset directory, checked for consistency on open."""

    def __init__(self, root: Path) -> None:
        from raydata.interop.lerobot import pyarrow

        self.root = Path(root)
        self.pa, self.pq = pyarrow()
        self.info = _read_info(self.root)
        self.version = str(self.info.get("codebase_version"))
        if self.version not in SUPPORTED:
            raise ConversionError(f"{self.root / INFO}: codebase_version {self.version!r} is not supported "
                                  f"(supported: {', '.join(SUPPORTED)})")
        fps: Any = self.info.get("fps")  # a JSON value: fps_problem says what is wrong with it
        problem = fps_problem(fps)
        if problem is not None:
            raise ConversionError(f"{self.root / INFO}: fps: {problem}")
        self.fps = float(fps)
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        # image features: encoded frames (PNG/JPEG bytes) inside the data parquet, as HF datasets' Image()
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        if "action" not in self.features:
            raise ConversionError(f"{self.root / INFO}: no 'action' feature")
        raydata_json = self.root / "meta/raydata.json"
        self.raydata: dict[str, Any] = {}
        if raydata_json.exists():
            self.raydata = _json(raydata_json)
            if not isinstance(self.raydata, dict):
                raise ConversionError(f"{raydata_json}: expected a JSON object")
        self.tasks = self._tasks()
        self.episodes = self._episodes_v3() if self.version == "v3.0" else self._episodes_v21()
        self._check()

    # -- metadata -------------------------------------------------------------------------------
    def _read_table(self, path: Path, **kwargs: Any) -> Any:
        problem = _file_problem(path)
        if problem:
            raise ConversionError(problem)
        try:
            return self.pq.read_table(str(path), **kwargs)
        except (self.pa.ArrowException, OSError, ValueError) as exc:
            raise ConversionError(f"{path}: not a readable parquet file ({exc})") from None

    def _jsonl(self, rel: str) -> list[dict[str, Any]]:
        rows = _json(self.root / rel, lines=True)
        if not all(isinstance(r, dict) for r in rows):
            raise ConversionError(f"{self.root / rel}: expected one JSON object per line")
        return rows

    def _tasks(self) -> dict[int, str]:
        if self.version != "v3.0":
            return {int(r["task_index"]): str(r["task"]) for r in self._jsonl("meta/tasks.jsonl")}
        table = self._read_table(self.root / "meta/tasks.parquet")
        names = [n for n in ("__index_level_0__", "task") if n in table.column_names]
        if not names or "task_index" not in table.column_names:
            raise ConversionError(f"{self.root / 'meta/tasks.parquet'}: expected columns task_index and the task "
                                  f"strings, got {table.column_names}")
        return dict(zip((int(i) for i in table.column("task_index").to_pylist()),
                        map(str, table.column(names[0]).to_pylist()), strict=True))

    def _episodes_v3(self) -> list[_EpisodeMeta]:
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise ConversionError(f"{self.root / 'meta/episodes'}: no episode parquet files")
        rows: list[dict[str, Any]] = []
        for f in files:
            table = self._read_table(f)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            rows += table.select(keep).to_pylist()
        out = []
        data_t = self.info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
        video_t = self.info.get("video_path") or "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        for r in sorted(rows, key=lambda r: r["episode_index"]):
            try:
                videos = {k: (self.root / video_t.format(video_key=k, chunk_index=r[f"videos/{k}/chunk_index"],
                                                         file_index=r[f"videos/{k}/file_index"]),
                              float(r[f"videos/{k}/from_timestamp"]), float(r[f"videos/{k}/to_timestamp"]))
                          for k in self.video_keys}
                out.append(_EpisodeMeta(
                    int(r["episode_index"]), int(r["length"]), list(r.get("tasks") or []),
                    self.root / data_t.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]),
                    int(r["dataset_from_index"]), videos))
                if int(r["dataset_to_index"]) - int(r["dataset_from_index"]) != int(r["length"]):
                    raise ConversionError(
                        f"{files[0].parent.parent}: episode {r['episode_index']} has length {r['length']} but "
                        f"dataset_from/to_index {r['dataset_from_index']}..{r['dataset_to_index']}")
            except KeyError as exc:
                raise ConversionError(f"{files[0].parent.parent}: episode {r.get('episode_index')} lacks column "
                                      f"{exc}") from None
        return out

    def _episodes_v21(self) -> list[_EpisodeMeta]:
        chunk = int(self.info.get("chunks_size", 1000))
        data_t = self.info.get("data_path", V21_DATA)
        video_t = self.info.get("video_path") or V21_VIDEO
        out = []
        for r in sorted(self._jsonl("meta/episodes.jsonl"), key=lambda r: r["episode_index"]):
            e, n = int(r["episode_index"]), int(r["length"])
            fmt_args = {"episode_chunk": e // chunk, "episode_index": e}
            videos = {k: (self.root / video_t.format(video_key=k, **fmt_args), 0.0,
                          n / self.fps) for k in self.video_keys}
            out.append(_EpisodeMeta(e, n, list(r.get("tasks") or []), self.root / data_t.format(**fmt_args), None,
                                    videos))
        return out

    def _check(self) -> None:
        """Every inconsistency in one line: totals, data rows, video files."""
        problems = []
        lengths = sum(e.length for e in self.episodes)
        if self.info.get("total_frames") not in (None, lengths):
            problems.append(f"{self.root / INFO}: total_frames is {self.info['total_frames']} but the episode table "
                            f"holds {len(self.episodes)} episodes of {lengths} frames")
        if self.info.get("total_episodes") not in (None, len(self.episodes)):
            problems.append(f"{self.root / INFO}: total_episodes is {self.info['total_episodes']} but the episode "
                            f"table lists {len(self.episodes)}")
        rows = 0
        for f in sorted({e.data_file for e in self.episodes}):
            problem = _file_problem(f)
            if problem:
                problems.append(f"{problem} (data of episodes "
                                f"{[e.index for e in self.episodes if e.data_file == f][:5]})")
                continue
            try:
                rows += self.pq.read_metadata(str(f)).num_rows
            except (self.pa.ArrowException, OSError, ValueError) as exc:
                problems.append(f"{f}: not a readable parquet file ({exc})")
        if rows and rows != lengths:
            problems.append(f"{self.root / 'data'}: the data files hold {rows} rows but the episodes' lengths sum to "
                            f"{lengths}")
        for key in self.video_keys:
            bad = {str(p): _file_problem(p) for p in sorted({e.videos[key][0] for e in self.episodes})}
            bad = {p: why for p, why in bad.items() if why}
            if bad:
                eps = [e.index for e in self.episodes if str(e.videos[key][0]) in bad]
                first = next(iter(bad.values()))
                problems.append(f"{first} (video {key} of episodes {eps[:5]}{'...' if len(eps) > 5 else ''}"
                                f"{f'; {len(bad) - 1} more video files unreadable' if len(bad) > 1 else ''})")
        if problems:
            raise ConversionError("; ".join(problems))

    # -- one episode ---------------------------------------------------------------------------
    def camera_name(self, key: str) -> str:
        for prefix in ("observation.images.", "observation."):
            if key.startswith(prefix):
                return key[len(prefix):].replace(".", "_")
        return key.replace(".", "_")

    def state_dims(self) -> dict[str, int]:
        """State key -> width, named as :meth:`episode` names the state arrays, from the metadata alone."""
        slices = self.raydata.get("state_slices") or {}
        dims: dict[str, int] = {}
        for key, ft in self.features.items():
            if not key.startswith("observation.") or ft.get("dtype") in ("video", "image", "string"):
                continue
            if key == "observation.state" and slices:
                dims.update({name: int(b) - int(a) for name, (a, b) in slices.items()})
            else:
                dims[key[len("observation."):].replace(".", "_")] = int(np.prod(ft.get("shape") or [1]))
        return dims

    def _stored_size(self, key: str, cam: str) -> tuple[int, int]:
        """(height, width) of a camera's frames as imported: an export's yuv420p padding cropped back."""
        block = (self.features[key].get("info") or {}).get("raydata.camera") or {}
        stored = self.raydata.get("cameras", {}).get(cam, {})
        h, w = self._video_size(key)
        return (int(stored.get("stored_height") or block.get("height") or h),
                int(stored.get("stored_width") or block.get("width") or w))

    def file_calibrations(self, options: ConvertOptions) -> dict[str, _FileCalibration]:
        """``options.calibration`` read and checked: the camera exists, the file names it (or holds one
        camera), its image size is the video's, and a wrist camera has an end-effector pose to ride on."""
        from raydata.calibration_files import load_calibration_file
        from raydata.eef import EEF_KEYS, EEF_POSE_KEYS, eef_pose_keys

        keys = {self.camera_name(k): k for k in self.video_keys + self.image_keys}
        out: dict[str, _FileCalibration] = {}
        for cam, path in (options.format_options(LeRobotOptions).calibration or {}).items():
            path = Path(path)
            if cam not in keys:
                raise ConversionError(f"--calibration {cam}: {self.root} has no camera {cam!r} (cameras: "
                                      f"{', '.join(keys) or 'none'})")
            try:
                cals = load_calibration_file(path)
            except RaydataError as exc:
                raise ConversionError(f"--calibration {cam}: {exc}") from None
            named = [c for c in cals if c.name == cam]
            if not named and len(cals) != 1:
                raise ConversionError(f"{path}: holds cameras {[c.name for c in cals]}, none named {cam!r} "
                                      f"(--calibration {cam})")
            cal = (named or cals)[0]
            h, w = self._stored_size(keys[cam], cam)
            if cal.K is not None and cal.height and cal.width and (cal.height, cal.width) != (h, w):
                raise ConversionError(f"{path}: calibration of {cal.name} is for {cal.width}x{cal.height} images "
                                      f"but {keys[cam]} frames are {w}x{h}")
            if cal.K is None and cal.cam_from_world is None and cal.cam_from_ee is None:
                raise ConversionError(f"{path}: camera {cal.name} has neither K nor a pose")
            ee_keys = None
            if cal.cam_from_world is None and cal.cam_from_ee is not None:
                dims = self.state_dims()
                ee_keys = eef_pose_keys(dims)
                if ee_keys is None:
                    raise ConversionError(
                        f"{path}: camera {cal.name} is a wrist camera (cam_from_ee), whose pose needs the "
                        f"end-effector pose per frame, but {self.root} has no end-effector pose state (a 7-wide "
                        f"{'/'.join(EEF_POSE_KEYS)}, or {'/'.join(EEF_KEYS[:4])} with its _quat; state: "
                        f"{', '.join(sorted(dims)) or 'none'})")
            out[cam] = _FileCalibration(path, cal, ee_keys)
        return out

    def episode(self, e: _EpisodeMeta, options: ConvertOptions) -> Episode:
        rows = self._episode_rows(e)
        files = self.file_calibrations(options)
        infos: dict[str, CameraInfo] = {}
        plans: dict[str, _CameraPlan] = {}
        sources: dict[str, str] = {}  # camera -> where its K and pose came from, for the report
        wanted = set(options.cameras) if options.cameras else None
        for key in self.video_keys + self.image_keys:
            cam = self.camera_name(key)
            if wanted is not None and cam not in wanted:
                continue
            infos[cam], sources[cam], plans[cam] = self._camera(key, rows, files.get(cam), options)
        attrs = self.raydata.get("attrs") or {}
        return Episode(
            source_id=f"{self.root}#episode_{e.index:06d}",
            frames=FrameStream(self._batches(rows, plans, options), rows.n),
            cameras=infos, task=options.task or rows.task,
            report={"calibration": sources},
            world_frame=options.world_frame or attrs.get("world_frame"),
            fps=self.fps if _on_clock(rows.timestamp, self.fps) else None,
        )

    def _episode_rows(self, e: _EpisodeMeta) -> _EpisodeRows:
        """Episode ``e``'s rows in frame order, with its timestamps, actions, state and task."""
        import pyarrow.compute as pc

        from raydata.interop import lerobot as lr

        table = self._read_table(e.data_file)
        table = table.filter(pc.equal(table.column("episode_index"), e.index))
        n = table.num_rows
        if n != e.length:
            raise ConversionError(f"{e.data_file}: episode {e.index} has {n} rows, the episode table says {e.length}")
        if "frame_index" in table.column_names:
            table = table.take(pc.sort_indices(table, sort_keys=[("frame_index", "ascending")]))
        frame_index = _column(table, "frame_index",
                              n).astype(np.int64) if "frame_index" in table.column_names else np.arange(n)
        if lr.TIMESTAMP_NS in table.column_names:
            timestamp = _column(table, lr.TIMESTAMP_NS, n).astype(np.int64).reshape(n)
        else:
            timestamp = np.round(frame_index * (1e9 / self.fps)).astype(np.int64)
        action = _column(table, "action", n).astype(np.float32).reshape(n, -1)
        state = self._state(table, n)
        task = e.tasks[0] if e.tasks else ""
        if not task and "task_index" in table.column_names:
            task = self.tasks.get(int(_column(table, "task_index", n)[0]), "")
        return _EpisodeRows(e, table, n, timestamp, action, state, task)

    def _state(self, table: Any, n: int) -> dict[str, np.ndarray]:
        """State arrays of the numeric ``observation.*`` columns (a raydata export's own slices again)."""
        state: dict[str, np.ndarray] = {}
        slices = self.raydata.get("state_slices") or {}
        for key, ft in self.features.items():
            if (not key.startswith("observation.") or ft.get("dtype") in ("video", "image", "string")
                    or key not in table.column_names):
                continue
            values = _column(table, key, n).astype(np.float32).reshape(n, -1)
            if key == "observation.state" and slices:
                for name, (a, b) in slices.items():
                    state[name] = values[:, a:b]
            else:
                state[key[len("observation."):].replace(".", "_")] = values
        return state

    def _camera(self, key: str, rows: _EpisodeRows, fc: _FileCalibration | None,
                options: ConvertOptions) -> tuple[CameraInfo, str, _CameraPlan]:
        """Camera feature ``key``'s info, where its K and pose came from, and its frames to decode."""
        cam = self.camera_name(key)
        block = (self.features[key].get("info") or {}).get("raydata.camera") or {}
        # an export padded odd sizes at the bottom/right for yuv420p: crop back to the stored size
        h, w = self._stored_size(key, cam)
        K, k_source = _camera_intrinsics(cam, rows, fc, (h, w), options)
        pose, pose_source = _camera_pose(cam, rows, fc)
        if fc is not None and fc.cal.K is not None:
            dist = fc.cal.distortion  # the file's lens model goes with the file's K
        else:
            try:
                dist = Distortion.parse(block.get("distortion_model"), block.get("distortion_coeffs"))
            except RaydataError as exc:
                raise ConversionError(f"{self.root / INFO}: {key} distortion: {exc}") from None
        hh, ww = options.size or (h, w)
        patch = int(block.get("patch_size") or options.patch_size)
        if fc is not None:
            calibration = fc.attrs(k_source, pose_source)
            mount = ("static" if fc.cal.cam_from_world is not None
                     else "eye_in_hand" if fc.cal.cam_from_ee is not None else block.get("mount"))
        else:
            calibration, mount = dict(block.get("calibration") or {}), block.get("mount")
        info = CameraInfo(hh, ww, patch if hh % patch == 0 and ww % patch == 0 else options.patch_size,
                          dist, calibration, block.get("frame_id"), mount)
        status = uncalibrated_reason(K is not None, pose is not None)  # the store's rule, as `raydata info`
        source = (f"{status}; " if status else "") + f"K: {k_source}; pose: {pose_source}"
        e = rows.meta
        path, t0, t1 = e.videos[key] if key in e.videos else (e.data_file, 0.0, rows.n / self.fps)
        return info, source, _CameraPlan(key, path, t0, t1, (h, w), K, pose)

    def _batches(self, rows: _EpisodeRows, plans: dict[str, _CameraPlan], options: ConvertOptions) -> Any:
        """Frames in blocks, decoding every camera's video alongside, so an episode never sits in memory whole."""
        from raydata.interop.video import decode_range

        e, n = rows.meta, rows.n
        decoders = {cam: decode_range(p.path, p.t0, p.t1) if p.key in self.video_keys
                    else self._parquet_images(rows.table, p.key, e) for cam, p in plans.items()}
        try:
            for a in range(0, n, DECODE_BLOCK):
                b = min(a + DECODE_BLOCK, n)
                cams = {cam: _decode_block(decoders[cam], p, a, b, rows, options) for cam, p in plans.items()}
                yield Frames(timestamp=rows.timestamp[a:b], action=rows.action[a:b],
                             state={k: v[a:b] for k, v in rows.state.items()},
                             cameras=cams)
            for cam, p in plans.items():
                extra = sum(1 for _ in decoders[cam])
                if extra:
                    raise ConversionError(f"{p.path}: episode {e.index} of {p.key} has {n + extra} video frames in "
                                          f"[{p.t0:.4f}, {p.t1:.4f}) s, but {n} data rows")
        finally:
            for decoder in decoders.values():
                decoder.close()

    def _parquet_images(self, table: Any, key: str, e: _EpisodeMeta) -> Any:
        """``(frame_index, rgb)`` of an image feature's encoded frames (``{bytes, path}`` structs)."""
        import cv2

        col = table.column(key).combine_chunks()
        if not hasattr(col, "field") or col.type.get_field_index("bytes") < 0:
            raise ConversionError(f"{e.data_file}: image feature {key} is {col.type}, expected structs with 'bytes'")
        for i, data in enumerate(col.field("bytes").to_pylist()):
            if not data:
                # A frame given only as a path would make us open whatever file the dataset names.
                raise ConversionError(f"{e.data_file}: episode {e.index} {key} frame {i} has no embedded image bytes")
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ConversionError(f"{e.data_file}: episode {e.index} {key} frame {i} is not a decodable image")
            yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _video_size(self, key: str) -> tuple[int, int]:
        """(height, width) of a video feature, from its info or its shape and axis names."""
        ft = self.features[key]
        info = ft.get("info") or {}
        if info.get("video.height") and info.get("video.width"):
            return int(info["video.height"]), int(info["video.width"])
        shape, names = list(ft.get("shape") or []), list(ft.get("names") or [])
        if len(shape) == 3 and "height" in names and "width" in names:
            return int(shape[names.index("height")]), int(shape[names.index("width")])
        if len(shape) == 3:
            return (int(shape[1]), int(shape[2])) if shape[0] in (1, 3) else (int(shape[0]), int(shape[1]))
        raise ConversionError(f"{self.root / INFO}: feature {key} has no video.height/width and shape {shape}")


class LeRobotConverter:
    """LeRobot dataset directories (v3.0, v2.1, v2.0): the :class:`converters.base.Converter`
    registered as ``lerobot``; the module docstring says how columns become arrays.

    ``claims`` takes a directory whose ``meta/info.json`` reads as LeRobot's (a damaged one too,
    so opening it says what is wrong); ``sources`` opens the dataset, checks its metadata and the
    ``--calibration`` files once, and lists one source per episode (id
    ``<dataset>#episode_NNNNNN``); ``convert`` returns the episode as a :class:`FrameStream` that
    decodes every camera's video (or embedded images) in blocks of :data:`DECODE_BLOCK` frames;
    ``inspect`` summarises ``info.json`` (version, fps, episodes, frames, features).

    The :class:`ConvertOptions` it reads: ``cameras`` (a subset of the video and image
    features), ``size`` (centre crop + resize, K updated), ``patch_size`` (unless a raydata
    export recorded its own), ``task`` (default the episode's task), ``world_frame`` and
    ``calibration`` (``takes_calibration_files``: K, distortion and pose from calibration files).

    Raises:
        ConversionError: one line naming the file (and episode, feature or camera): an
            unsupported version, metadata that disagrees with the data files, a missing or
            unreadable parquet or video file, a video with more or fewer frames than data rows,
            a calibration file for another camera or image size.
        MissingDependencyError: without pyarrow or PyAV (the ``raydata[lerobot]`` extra).

    Example (needs a dataset and the ``lerobot`` extra; the command line is
    ``raydata convert DATASET_DIR -o demos.zarr [--calibration wrist=wrist.yaml]``)::

        from pathlib import Path
        from converters import ConvertOptions, converter_named
        from raydata.convert import convert

        dataset = Path("my_dataset")
        print(converter_named("lerobot").inspect(dataset)["episodes"])
        options = ConvertOptions(size=(224, 224), calibration={"wrist": Path("wrist.yaml")})
        summary = convert([dataset], "demos.zarr", options)  # sources -> convert -> StoreWriter, per episode
        print([r.error for r in summary.failed])
    """

    name = "lerobot"
    description = "LeRobot datasets v3.0 / v2.1 (parquet + mp4)"
    takes_calibration_files = True  # --calibration CAM=FILE (LeRobotOptions.calibration)

    def claims(self, path: Path) -> bool:
        path = Path(path)
        info = path / INFO
        if not (path.is_dir() and info.is_file()):  # is_file: a regular file, never a FIFO
            return False
        # A damaged info.json, or one of another LeRobot version, is still LeRobot's: opening it then
        # says what is wrong ("not readable JSON", "codebase_version 'v9.9' is not supported") rather
        # than "no converter recognises". Only a readable file that is plainly something else (no
        # codebase_version or features) leaves a folder of recordings to the other converters.
        try:
            meta = json.loads(read_small(info, 2**20, "info.json"))
        except InputError:
            return False
        except ValueError:
            return True
        return isinstance(meta, dict) and ("codebase_version" in meta or "features" in meta)

    def _open(self, path: Path) -> LeRobotDataset:
        return LeRobotDataset(Path(path).resolve())

    def sources(self, path: Path, options: ConvertOptions) -> list[Source]:
        ds = self._open(path)
        ds.file_calibrations(options)  # a wrong camera, file or size fails the dataset once, before any episode
        return [Source(f"{ds.root}#episode_{e.index:06d}", ds.root, self.name, str(e.index)) for e in ds.episodes]

    def convert(self, source: Source, options: ConvertOptions) -> Episode:
        ds = self._open(source.path)
        wanted = int(source.key or 0)
        for e in ds.episodes:
            if e.index == wanted:
                return ds.episode(e, options)
        raise ConversionError(f"{source.path}: no episode {wanted}")

    def inspect(self, path: Path) -> dict[str, Any]:
        info = _read_info(Path(path))
        return {
            "format": f"LeRobot {info.get('codebase_version')}", "fps": info.get("fps"),
            "episodes": info.get("total_episodes"), "frames": info.get("total_frames"),
            "features": {k: {"dtype": f.get("dtype"), "shape": f.get("shape")} for k, f in info["features"].items()},
        }
