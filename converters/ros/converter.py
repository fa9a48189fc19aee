"""Teleoperation recordings (MCAP, ROS 1 bags, ROS 2 bag directories) -> raydata episodes.

A recording is read twice. Pass 1 reads everything small (TF, camera_info, joint states) and only
the timestamps of images; from it the frame clock, the image chosen per camera per frame, camera
poses (TF interpolated at each frame) and low-dimensional signals are fixed, and frames that some
stream cannot serve are dropped. Pass 2 streams the chosen images, decoding them on a small thread
pool (OpenCV releases the GIL), and yields batches of frames, so memory stays bounded.

A recording split into episodes (``episodes.split_gap_s``) is still read by pass 1 once: listing
its sources keeps what pass 1 learnt (per file path and modification time, in this process) and
each episode plans from that with its own time window. Recipes are parsed once per file version.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from converters.base import ConvertOptions, FrameStream, Source
from converters.ros import messages as M
from converters.ros.cameras import detect_cameras, image_topic_problem
from converters.ros.recipe import CameraRecipe, Recipe, Signal, load_recipe
from converters.ros.sources import Recording, is_recording, open_recording
from raydata.errors import ConversionError
from raydata.imageops import crop_resize, stored_intrinsics
from raydata.store import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.format import StoreLayout
from raydata.sync import check_monotonic, fixed_rate_clock, interpolate, nearest
from raydata.tf_tree import TFBuffer, TFError

BATCH_FRAMES = StoreLayout().frames_per_shard  # whole shards per store write
DEFAULT_TOLERANCE_NS = 50_000_000


@dataclass
class _Camera:
    """One camera's plan: its topic, what pass 1 learnt, and its calibration."""

    name: str
    topic: str
    kind: str
    info_topic: str | None
    frame_id: str | None = None
    recipe: CameraRecipe | None = None
    times: list[int] = field(default_factory=list)
    src_hw: tuple[int, int] | None = None
    info: M.CameraInfoRecord | None = None
    K: np.ndarray | None = None  # of the source image
    distortion: Any = None
    k_source: str = ""
    cam_from_world: np.ndarray | None = None  # (N, 4, 4) at the clock
    pose_source: str = ""
    cam_from_ee: np.ndarray | None = None
    pick: np.ndarray | None = None  # image index per clock tick


@dataclass
class _Signal:
    spec: Signal
    times: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    names: tuple[str, ...] | None = None


# The fields a recipe signal may name per message kind; the first is the default.
_SIGNAL_FIELDS = {M.JOINTS: ("position", "velocity", "effort"), M.SCALAR: ("data",), M.POSE: ("pose",)}


def signal_key(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "signal"


def default_signal_topics(joint_topics: list[str]) -> tuple[str | None, list[str]]:
    """Without a recipe: the first JointState topic named like a command (leader/action/command)
    is the action, every other JointState topic is state. ``inspect``'s suggested recipe uses it too."""
    leader = [t for t in joint_topics if any(w in t.lower() for w in ("leader", "action", "command"))]
    return (leader[0] if leader else None), [t for t in joint_topics if t not in leader]


@dataclass
class _PassOne:
    """What pass 1 learnt from a whole recording: the cameras' image times, sizes, frame ids and
    camera_info, the TF buffer and the sampled signals. Planning an episode only reads it (each
    conversion copies the camera records it fills in), so episodes of one recording share it."""

    cameras: list[_Camera]
    tf: TFBuffer
    action: list[_Signal]
    state: dict[str, list[_Signal]]


def _file_stamp(path: Path) -> tuple[Any, ...] | None:
    """Changes whenever ``path`` (a file, or a bag directory's files) is rewritten; ``None`` if unreadable."""
    try:
        if path.is_dir():
            return tuple((f.name, f.stat().st_mtime_ns, f.stat().st_size) for f in sorted(path.iterdir()))
        st = path.stat()
        return (st.st_mtime_ns, st.st_size)
    except OSError:
        return None


@functools.lru_cache(maxsize=8)
def _parsed_recipe(path: Path, text: bytes | None) -> Recipe:
    return load_recipe(path)


def _recipe_key(options: ConvertOptions) -> tuple[Path, bytes | None] | None:
    """The recipe file and its contents: a recipe is tiny, and file times are too coarse (ms) to
    notice a quick rewrite. ``None`` contents (unreadable) let :func:`load_recipe` say why."""
    if not options.recipe:
        return None
    path = Path(options.recipe)
    try:
        return path, path.read_bytes()
    except OSError:
        return path, None


def _recipe(options: ConvertOptions) -> Recipe:
    """The options' recipe, parsed once per file contents (callers only read it)."""
    key = _recipe_key(options)
    return _parsed_recipe(*key) if key else Recipe()


# Pass 1 of split recordings, newest last. Sources of a recording are listed and converted one after
# the other, so two entries serve a serial run and a worker's window; more would only hold memory.
_PASS_ONE: OrderedDict[tuple[Any, ...], _PassOne] = OrderedDict()
_PASS_ONE_SIZE = 2


def _conversion(recording: Recording, recipe: Recipe, options: ConvertOptions) -> _Conversion:
    """A conversion of ``recording``; a split recording reuses pass 1 from when its sources were listed."""
    if not recipe.split_gap_ns:
        return _Conversion(recording, recipe, options)  # one episode: pass 1 is needed once anyway
    path = Path(recording.path)
    key = (str(path.resolve()), _file_stamp(path), _recipe_key(options), tuple(options.cameras or ()))
    index = _PASS_ONE.get(key)
    job = _Conversion(recording, recipe, options, index)
    _PASS_ONE[key] = job.index
    _PASS_ONE.move_to_end(key)
    while len(_PASS_ONE) > _PASS_ONE_SIZE:
        _PASS_ONE.popitem(last=False)
    return job


class RosConverter:
    name = "ros"
    description = "MCAP (ROS 1/2, Foxglove), ROS 1 .bag, ROS 2 bag directories"

    def claims(self, path: Path) -> bool:
        return is_recording(Path(path))

    def sources(self, path: Path, options: ConvertOptions) -> list[Source]:
        """One source per recording, or one per segment when the recipe sets ``episodes.split_gap_s``.

        Ids are the recording's resolved absolute path (``#episode_<k>`` for segments), so resume
        recognises a recording however it is spelt on the command line (see docs/convert.md).
        """
        path = Path(path)
        source_id = str(path.resolve())
        recipe = _recipe(options)
        if not recipe.split_gap_ns:
            return [Source(source_id, path, self.name)]
        with open_recording(path) as recording:
            windows = _conversion(recording, recipe, options).segments(recipe.split_gap_ns)
        if len(windows) == 1:
            return [Source(source_id, path, self.name)]
        return [Source(f"{source_id}#episode_{k}", path, self.name, key=f"{a}:{b}") for k, (a, b) in enumerate(windows, 1)]

    def convert(self, source: Source, options: ConvertOptions) -> Episode:
        """Plan ``source`` (pass 1) and return its episode with pass 2 still to stream.

        The episode's :class:`FrameStream` owns the open recording: closing it (the runner does,
        however the episode ends) closes the file; a failure while planning closes it here.
        """
        recipe = _recipe(options)
        recording = open_recording(source.path)
        try:
            job = _conversion(recording, recipe, options)
            if source.key:
                start, end = (int(x) for x in source.key.split(":"))
                job.window = (start, end)
            job.plan()
            # The store records the frame poses map from; poses from calibration files have their own.
            from_tf = any(c.pose_source.startswith("TF") for c in job.cameras)
            return Episode(source.id, FrameStream(job.batches(), int(job.keep.sum()), on_close=recording.close),
                           job.camera_infos(), task=options.task or recipe.task or "",
                           report=job.report(), world_frame=job.world if from_tf else None)
        except BaseException:
            recording.close()
            raise

    def inspect(self, path: Path) -> dict[str, Any]:
        from converters.ros.inspect import describe

        return describe(Path(path))


class _Conversion:
    def __init__(self, recording: Recording, recipe: Recipe, options: ConvertOptions,
                 index: _PassOne | None = None) -> None:
        """Runs pass 1 over ``recording`` unless ``index`` holds its result already."""
        self.rec = recording
        self.recipe = recipe
        self.options = options
        self.path = recording.path
        self.index = index or self._pass_one()
        self.tf = self.index.tf
        self.cameras = [replace(c) for c in self.index.cameras]  # planning fills these in per episode
        self.action, self.state = self.index.action, self.index.state
        self.clock = np.zeros(0, dtype=np.int64)
        self.keep = np.zeros(0, dtype=bool)
        self.dropped: dict[str, int] = {}
        self.action_names: list[str] = []
        self.static_pose: dict[str, np.ndarray] = {}  # cam_from_world from calibration files
        self.window: tuple[int, int] | None = None  # [start, end] ns of this episode within the recording

    # -- planning ----------------------------------------------------------------------------------
    def _where(self, topic: str) -> str:
        return f"{self.path}: topic {topic}"

    def _cameras(self) -> list[_Camera]:
        topics = self.rec.topics
        detected = {d.topic: d for d in detect_cameras(topics)}
        if self.recipe.cameras:
            cams = []
            for c in self.recipe.cameras:
                problem = image_topic_problem(topics, c.topic)
                if problem:
                    raise ConversionError(f"{self.path}: recipe camera {c.name}: {problem}")
                if c.camera_info and self.rec.topic(c.camera_info) is None:
                    infos = M.topics_of(topics, M.CAMERA_INFO)
                    raise ConversionError(f"{self.path}: recipe camera {c.name}: camera_info topic {c.camera_info} "
                                          f"is not in the recording; camera_info topics: {', '.join(infos) or 'none'}")
                d = detected[c.topic]
                cams.append(_Camera(c.name, c.topic, d.kind, c.camera_info or d.camera_info, c.frame_id, c))
        else:
            cams = [_Camera(d.name, d.topic, d.kind, d.camera_info) for d in detected.values()]
        if not cams:
            listed = ", ".join(f"{t.topic} ({t.msgtype})" for t in topics) or "none"
            raise ConversionError(f"{self.path}: no image topics (sensor_msgs Image/CompressedImage or Foxglove "
                                  f"RawImage/CompressedImage); topics: {listed}")
        if self.options.cameras:
            unknown = set(self.options.cameras) - {c.name for c in cams}
            if unknown:
                raise ConversionError(f"{self.path}: --cameras {sorted(unknown)} not found; cameras: {[c.name for c in cams]}")
            cams = [c for c in cams if c.name in self.options.cameras]
        return cams

    def _signals(self) -> tuple[list[_Signal], dict[str, list[_Signal]]]:
        recipe = self.recipe
        for sig in [*recipe.action, *(s for v in recipe.state.values() for s in v)]:
            if self.rec.topic(sig.topic) is None:
                raise ConversionError(f"{self.path}: recipe signal topic {sig.topic} is not in the recording; "
                                      f"topics: {', '.join(t.topic for t in self.rec.topics)}")
        if recipe.action or recipe.state:
            return [_Signal(s) for s in recipe.action], {k: [_Signal(s) for s in v] for k, v in recipe.state.items()}
        joints = M.topics_of(self.rec.topics, M.JOINTS)
        action, state = default_signal_topics(joints)
        return ([_Signal(Signal(action))] if action else []), {signal_key(t): [_Signal(Signal(t))] for t in state}

    def _stamp(self, msg: Any, log_time: int) -> int:
        if self.recipe.time_source == "log":
            return log_time
        return M.header_stamp_ns(msg) or log_time

    def segments(self, gap_ns: int) -> list[tuple[int, int]]:
        """``[start, end]`` ns of each stretch of images with no pause longer than ``gap_ns``.

        Images of all cameras count (in the recipe's time source), so a pause means no camera
        published; each stretch then becomes an episode with its own frame clock.
        """
        t = np.sort(np.concatenate([np.asarray(c.times, dtype=np.int64) for c in self.cameras]))
        cuts = np.flatnonzero(np.diff(t) > gap_ns)
        starts, ends = np.concatenate([[0], cuts + 1]), np.concatenate([cuts, [len(t) - 1]])
        return [(int(t[a]), int(t[b])) for a, b in zip(starts, ends)]

    def _clock_times(self, cam: _Camera) -> np.ndarray:
        """The camera's image times that may define frames: those inside this episode's window."""
        t = np.asarray(cam.times, dtype=np.int64)
        if self.window is None:
            return t
        return t[(t >= self.window[0]) & (t <= self.window[1])]

    def _pass_one(self) -> _PassOne:
        cameras = self._cameras()
        action, state = self._signals()
        tf = TFBuffer()
        by_image = {c.topic: c for c in cameras}
        by_info: dict[str, list[_Camera]] = {}
        for c in cameras:
            if c.info_topic:
                by_info.setdefault(c.info_topic, []).append(c)
        signals: dict[str, list[_Signal]] = {}
        for s in [*action, *(s for v in state.values() for s in v)]:
            signals.setdefault(s.spec.topic, []).append(s)
        tf_topics = set(M.topics_of(self.rec.topics, M.TF))
        wanted = set(by_image) | set(by_info) | set(signals) | tf_topics
        for m in self.rec.messages(wanted):
            kind = M.kind_of(m.msgtype)
            if m.topic in by_image:
                cam = by_image[m.topic]
                cam.times.append(self._stamp(m.msg, m.log_time))
                if cam.src_hw is None:
                    image = M.decode_image(cam.kind, m.msg, self._where(m.topic))
                    cam.src_hw = image.shape[:2]
                    cam.frame_id = cam.frame_id or M.frame_id(m.msg) or None
            if m.topic in by_info:
                for cam in by_info[m.topic]:
                    if cam.info is None:
                        cam.info = M.camera_info(m.msg, self._where(m.topic))
            if m.topic in tf_topics:
                M.add_transforms(tf, m, self._where(m.topic))
            for sig in signals.get(m.topic, ()):
                self._sample(sig, kind, m)
        for cam in cameras:
            if not cam.times:
                raise ConversionError(f"{self._where(cam.topic)}: no image messages")
            check_monotonic(np.asarray(cam.times), f"{self._where(cam.topic)} ({self.recipe.time_source} time)")
        return _PassOne(cameras, tf, action, state)

    def plan(self) -> None:
        """Fix this episode's frames from pass 1: calibration, clock (within ``window``), sync."""
        self._calibrate()
        self._make_clock()
        self._sync()

    def _sample(self, sig: _Signal, kind: str | None, m: Any) -> None:
        where = self._where(m.topic)
        fields = _SIGNAL_FIELDS.get(kind or "")
        if fields is None:
            raise ConversionError(f"{where}: type {m.msgtype} cannot be used as an action/state signal "
                                  "(use JointState, PoseStamped, Float32/Float64)")
        field = sig.spec.field or fields[0]
        if field not in fields:
            raise ConversionError(f"{where}: recipe field {field!r} does not exist in {m.msgtype} "
                                  f"(fields: {', '.join(fields)})")
        if kind == M.JOINTS:
            js = M.joint_state(m.msg)
            vec = getattr(js, field)
            names = sig.spec.joints or js.names
            if sig.names is None:
                sig.names = tuple(names)
            index = {n: i for i, n in enumerate(js.names)}
            missing = [n for n in sig.names if n not in index]
            if missing or len(vec) < len(js.names):
                raise ConversionError(f"{where}: joint state lacks {field} of joints {missing or list(sig.names)}")
            value = vec[[index[n] for n in sig.names]]
        elif kind == M.SCALAR:
            value, sig.names = np.array([M.scalar(m.msg)]), sig.names or (signal_key(m.topic),)
        else:
            value = M.pose_vector(m.msg)
            sig.names = sig.names or tuple(f"{signal_key(m.topic)}.{k}" for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))
        sig.times.append(self._stamp(m.msg, m.log_time))
        sig.values.append(np.asarray(value, dtype=np.float64))

    def _world_frame(self) -> str | None:
        explicit = self.options.world_frame or self.recipe.world_frame
        if explicit:
            return explicit
        for cam in self.cameras:
            frame = cam.frame_id
            if frame and frame in self.tf:
                return self.tf.root_of(frame)
        return None

    def _calibrate(self) -> None:
        for cam in self.cameras:
            r = cam.recipe
            if r is not None and r.calibration_file is not None:
                self._from_calibration_file(cam, r)
            elif cam.info is not None:
                info = cam.info
                if cam.src_hw != (info.height, info.width):
                    raise ConversionError(
                        f"{self._where(cam.info_topic or '?')}: camera_info is for {info.width}x{info.height} images "
                        f"but {cam.topic} images are {cam.src_hw[1]}x{cam.src_hw[0]}")  # type: ignore[index]
                cam.K, cam.distortion, cam.k_source = info.K, info.distortion, f"camera_info {cam.info_topic}"
                cam.frame_id = cam.frame_id or M.strip_frame(info.frame_id) or None
            if cam.frame_id:
                cam.frame_id = M.strip_frame(cam.frame_id)
            if r is not None and r.parent_from_camera is not None:
                if not cam.frame_id:
                    cam.frame_id = f"{cam.name}_optical_frame"
                self.tf.add(M.strip_frame(r.extrinsics_parent or ""), cam.frame_id, 0, r.parent_from_camera, static=True)

    def _from_calibration_file(self, cam: _Camera, r: CameraRecipe) -> None:
        from raydata.calib.files import load_calibration_file

        cals = load_calibration_file(r.calibration_file)  # type: ignore[arg-type]
        pick = [c for c in cals if c.name == r.calibration_camera] if r.calibration_camera else cals[:1]
        if not pick:
            raise ConversionError(f"{r.calibration_file}: no camera {r.calibration_camera!r} "
                                  f"(cameras: {[c.name for c in cals]}) for recipe camera {cam.name}")
        cal = pick[0]
        if cal.K is not None:
            if cal.height and cal.width and (cal.height, cal.width) != cam.src_hw:
                raise ConversionError(f"{r.calibration_file}: calibration of {cal.name} is for {cal.width}x{cal.height} "
                                      f"images but {cam.topic} images are {cam.src_hw[1]}x{cam.src_hw[0]}")  # type: ignore[index]
            cam.K, cam.distortion, cam.k_source = cal.K, cal.distortion, f"file {r.calibration_file.name}"  # type: ignore[union-attr]
        cam.cam_from_ee = cal.cam_from_ee if r.ee_frame else None
        if cal.cam_from_world is not None and r.parent_from_camera is None and not r.ee_frame:
            self.static_pose[cam.name] = cal.cam_from_world

    def _make_clock(self) -> None:
        fps = self.options.fps or self.recipe.fps
        ref_name = self.recipe.reference_camera
        times = [self._clock_times(c) for c in self.cameras]
        if fps:
            covered = all(len(t) for t in times)
            start = max(int(t[0]) for t in times) if covered else 0
            end = min(int(t[-1]) for t in times) if covered else -1
            self.clock = fixed_rate_clock(start, end, fps) if end >= start else np.zeros(0, dtype=np.int64)
            period = 1e9 / fps
        else:
            ref = next(i for i, c in enumerate(self.cameras) if c.name == ref_name) if ref_name else 0
            self.clock = times[ref]
            period = float(np.median(np.diff(self.clock))) if len(self.clock) > 1 else 2 * DEFAULT_TOLERANCE_NS
        self.tolerance = self.recipe.sync_tolerance_ns if self.recipe.sync_tolerance_ns is not None else int(period / 2)
        self.fps = fps or (1e9 / period if len(self.clock) > 1 else None)

    def _sync(self) -> None:
        n = len(self.clock)
        keep = np.ones(n, dtype=bool)

        def drop(reason: str, ok: np.ndarray) -> None:
            nonlocal keep
            self.dropped[reason] = int((keep & ~ok).sum())
            keep &= ok

        for cam in self.cameras:
            cam.pick, ok = nearest(np.asarray(cam.times), self.clock, self.tolerance)
            drop(f"no {cam.name} image within {self.tolerance / 1e6:g} ms", ok)
        world = self._world_frame()
        self.world = world or "world"
        for cam in self.cameras:
            if cam.name in self.static_pose:
                cam.cam_from_world, cam.pose_source = np.broadcast_to(self.static_pose[cam.name], (n, 4, 4)), f"file {cam.recipe.calibration_file.name}"  # type: ignore[union-attr]
                continue
            frame = cam.recipe.ee_frame if cam.recipe is not None and cam.cam_from_ee is not None else cam.frame_id
            if world is None or not frame:
                cam.pose_source = "none (no TF for its frame)" if frame else "none (no frame_id)"
                continue
            if frame not in self.tf and not (self.options.world_frame or self.recipe.world_frame):
                cam.pose_source = f"none (frame {frame} not in TF)"
                continue
            try:
                # The camera's pose when its chosen image was taken, not at the clock tick.
                pose, ok = self.tf.lookup(frame, world, np.asarray(cam.times)[cam.pick], self.tolerance)
            except TFError as exc:
                raise ConversionError(f"{self.path}: camera {cam.name} (topic {cam.topic}, frame {frame}): {exc}") from None
            if cam.cam_from_ee is not None:
                pose = cam.cam_from_ee @ pose
            cam.cam_from_world = pose
            edges = "static" if np.allclose(pose[ok], pose[ok][:1]) else "per frame"
            cam.pose_source = f"TF {world}->{frame} ({edges})"
            drop(f"TF {world}->{frame} not covering the frame", ok)
        self.action_values = self._interpolate(self.action, "action", drop)
        self.action_names = [n for s in self.action for n in (s.names or ())]
        auto = not (self.recipe.action or self.recipe.state)
        self.skipped_state = [k for k, v in self.state.items() if auto and not self._covers_any(v)]
        self.state = {k: v for k, v in self.state.items() if k not in self.skipped_state}
        self.state_values = {k: self._interpolate(v, f"state {k}", drop) for k, v in self.state.items()}
        self.keep = keep
        if not keep.any():
            reasons = "; ".join(f"{r}: {c}" for r, c in self.dropped.items() if c)
            raise ConversionError(f"{self.path}: no frame can be synchronised ({n} clock ticks; {reasons or 'no frames'})")

    def _covers_any(self, signals: list[_Signal]) -> bool:
        """Whether auto-detected signals overlap the clock at all (else they are left out, not fatal)."""
        return all(s.times and interpolate(np.asarray(s.times), np.stack(s.values), self.clock, self.tolerance)[1].any()
                   for s in signals)

    def _interpolate(self, signals: list[_Signal], what: str, drop: Any) -> np.ndarray:
        parts = []
        for s in signals:
            if not s.times:
                raise ConversionError(f"{self._where(s.spec.topic)}: no messages for {what}")
            t = np.asarray(s.times)
            check_monotonic(t, f"{self._where(s.spec.topic)} ({self.recipe.time_source} time)")
            values, ok = interpolate(t, np.stack(s.values), self.clock, self.tolerance)
            drop(f"{s.spec.topic} not covering the frame", ok)
            parts.append(values)
        return np.concatenate(parts, axis=1) if parts else np.zeros((len(self.clock), 0))

    # -- outputs -------------------------------------------------------------------------------------
    def _size(self, cam: _Camera) -> tuple[int, int]:
        return self.options.size or cam.src_hw  # type: ignore[return-value]

    def camera_infos(self) -> dict[str, CameraInfo]:
        out = {}
        for cam in self.cameras:
            h, w = self._size(cam)
            moving = cam.cam_from_world is not None and not np.allclose(cam.cam_from_world[self.keep], cam.cam_from_world[self.keep][:1])
            calibration = {"intrinsics": cam.k_source or "none", "extrinsics": cam.pose_source or "none",
                           "topic": cam.topic, "world_frame": self.world}
            out[cam.name] = CameraInfo(h, w, self.options.patch_size, cam.distortion, calibration, cam.frame_id,
                                       "eye_in_hand" if moving else ("static" if cam.cam_from_world is not None else None))
        return out

    def report(self) -> dict[str, Any]:
        def describe(cam: _Camera) -> str:
            if cam.K is None:
                return "uncalibrated (no camera_info or calibration file)"
            return f"K: {cam.k_source}; pose: {cam.pose_source or 'none'}"

        return {"dropped_frames": int((~self.keep).sum()),
                "dropped_reasons": {k: v for k, v in self.dropped.items() if v},
                "calibration": {c.name: describe(c) for c in self.cameras},
                "uncalibrated": [c.name for c in self.cameras if c.K is None or c.cam_from_world is None],
                "skipped_state": [f"{k}: its messages cover none of the frames" for k in self.skipped_state],
                "world_frame": self.world, "fps": self.fps, "action_names": self.action_names}

    def batches(self) -> Iterator[Frames]:
        """Pass 2: decode the chosen images and yield frames in batches (the recording stays open:
        the episode's :class:`FrameStream` closes it).

        Decoding runs one batch ahead of the batch handed out, so the thread pool keeps decoding
        while the caller writes the store; that overlap is what brings conversion near the
        decode-only rate.
        """
        frames = np.flatnonzero(self.keep)
        picks = {c.name: c.pick[frames] for c in self.cameras}  # type: ignore[index]
        Ks = {c.name: None if c.K is None else stored_intrinsics(c.K, c.src_hw, self.options.size)  # type: ignore[arg-type]
              for c in self.cameras}
        by_topic = {c.topic: c for c in self.cameras}
        needed = {c.name: set(picks[c.name].tolist()) for c in self.cameras}
        counters = {c.name: 0 for c in self.cameras}  # messages read per camera
        decoded: dict[str, dict[int, cf.Future[np.ndarray]]] = {c.name: {} for c in self.cameras}
        messages = self.rec.messages(by_topic)
        try:
            with cf.ThreadPoolExecutor(max_workers=int(self.options.extra.get("decode_threads", 2))) as pool:
                for start in range(0, len(frames), BATCH_FRAMES):
                    stop = min(start + BATCH_FRAMES, len(frames))
                    ahead = min(stop + BATCH_FRAMES, len(frames))
                    while any(counters[c] <= int(picks[c][ahead - 1]) for c in picks):
                        m = next(messages, None)
                        if m is None:
                            raise ConversionError(f"{self.path}: images ended before frame {start} (file changed while reading?)")
                        cam = by_topic[m.topic]
                        i = counters[cam.name]
                        counters[cam.name] += 1
                        if i in needed[cam.name]:
                            decoded[cam.name][i] = pool.submit(self._decode, cam, m.msg)
                    yield self._batch(frames, picks, Ks, decoded, start, stop)
        finally:
            messages.close()  # type: ignore[attr-defined]

    def _decode(self, cam: _Camera, msg: Any) -> np.ndarray:
        def prepare(image: np.ndarray) -> np.ndarray:
            if image.shape[:2] != cam.src_hw:
                raise ConversionError(f"{self._where(cam.topic)}: image size changed from {cam.src_hw[1]}x{cam.src_hw[0]} "  # type: ignore[index]
                                      f"to {image.shape[1]}x{image.shape[0]} within the recording")
            return crop_resize(image, self.options.size)

        return M.decode_image(cam.kind, msg, self._where(cam.topic), prepare)

    def _batch(self, frames: np.ndarray, picks: dict[str, np.ndarray], Ks: dict[str, np.ndarray | None],
               decoded: dict[str, dict[int, cf.Future[np.ndarray]]], start: int, stop: int) -> Frames:
        idx = frames[start:stop]
        cams = {}
        for cam in self.cameras:
            pick = picks[cam.name][start:stop]
            rgb = np.stack([decoded[cam.name][int(i)].result() for i in pick])
            if stop < len(frames):  # images before the next batch's first are no longer needed
                first_next = int(picks[cam.name][stop])
                for i in [k for k in decoded[cam.name] if k < first_next]:
                    del decoded[cam.name][i]
            pose = cam.cam_from_world[idx] if cam.cam_from_world is not None else None
            cams[cam.name] = CameraFrames(rgb, Ks[cam.name], pose)
        return Frames(timestamp=self.clock[idx], action=self.action_values[idx].astype(np.float32),
                      state={k: v[idx].astype(np.float32) for k, v in self.state_values.items()}, cameras=cams)
