"""Teleoperation recordings (MCAP, ROS 1 bags, ROS 2 bag directories) -> raydata episodes.

A recording is read twice, in three steps that each only read what the one before made:

1. **Pass 1** (:func:`_read_pass_one`) reads everything small (TF, camera_info, joint states) and
   only the timestamps of images, into a frozen :class:`_PassOne`.
2. **Planning** (:func:`_plan`) fixes, for one episode's time window, the frame clock, the image
   chosen per camera per frame, camera poses (TF interpolated at each image's time), intrinsics
   and low-dimensional signals, and drops frames some stream cannot serve: a frozen :class:`_Plan`.
   It never writes to pass 1's TF buffer (recipe extrinsics are composed onto TF lookups), so
   episodes of one recording can plan from the same pass 1.
3. **Pass 2** (:meth:`_Plan.batches`) streams the chosen images, decoding them on a small thread
   pool (OpenCV releases the GIL), and yields batches of frames, so memory stays bounded.

A recording split into episodes (``episodes.split_gap_s``) is still read by pass 1 once: listing
its sources keeps what pass 1 learnt (per file path and modification time, in this process) and
each episode plans from that with its own time window. Recipes are parsed once per file version.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from converters.base import ConvertOptions, FrameStream, Source
from converters.ros import messages as M
from converters.ros.cameras import detect_cameras, image_topic_problem
from converters.ros.inspect import describe as describe_recording
from converters.ros.options import RosOptions
from converters.ros.recipe import (
    MAX_RECIPE_BYTES,
    SIGNAL_FIELDS,
    CameraRecipe,
    Recipe,
    Signal,
    default_signal_topics,
    load_recipe,
    name_problem,
    signal_key,
)
from converters.ros.sources import Recording, is_recording, open_recording
from raydata.errors import ConversionError, RaydataError
from raydata.geometry import invert_transform
from raydata.imageops import crop_resize, crop_warning, stored_intrinsics
from raydata.inputs import check_input, read_small
from raydata.store import CameraFrames, CameraInfo, Episode, Frames
from raydata.store.format import StoreLayout, uncalibrated_reason
from raydata.sync import check_monotonic, fixed_rate_clock, interpolate, nearest
from raydata.tf_tree import TFBuffer, TFError

BATCH_FRAMES = StoreLayout().frames_per_shard  # whole shards per store write
DEFAULT_TOLERANCE_NS = 50_000_000
_POSE_AXES = ("x", "y", "z", "qx", "qy", "qz", "qw")


# -- pass 1 --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SeenCamera:
    """One camera as pass 1 found it: its topic, image times and size, frame id and camera_info."""

    name: str
    topic: str
    kind: str
    info_topic: str | None
    frame_id: str | None
    recipe: CameraRecipe | None
    times: np.ndarray  # (n,) int64 ns, one per image message, in message order
    src_hw: tuple[int, int]
    info: M.CameraInfoRecord | None


@dataclass(frozen=True)
class _SeenSignal:
    """One action/state signal as sampled in pass 1: ``values`` ``(n, D)`` at ``times``, ``names`` of the D."""

    spec: Signal
    times: np.ndarray
    values: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class _PassOne:
    """What pass 1 learnt from a whole recording. Planning only reads it (the TF buffer included),
    so the episodes of a split recording share one."""

    path: Path
    cameras: tuple[_SeenCamera, ...]
    tf: TFBuffer
    action: tuple[_SeenSignal, ...]
    state: dict[str, tuple[_SeenSignal, ...]]
    time_source: str

    def segments(self, gap_ns: int) -> list[tuple[int, int]]:
        """``[start, end]`` ns of each stretch of images with no pause longer than ``gap_ns``.

        Images of all cameras count (in the recipe's time source), so a pause means no camera
        published; each stretch then becomes an episode with its own frame clock.
        """
        t = np.sort(np.concatenate([c.times for c in self.cameras]))
        cuts = np.flatnonzero(np.diff(t) > gap_ns)
        starts, ends = np.concatenate([[0], cuts + 1]), np.concatenate([cuts, [len(t) - 1]])
        return [(int(t[a]), int(t[b])) for a, b in zip(starts, ends, strict=True)]


@dataclass
class _CameraReader:
    """Collects one camera's image times during pass 1 (then frozen into a :class:`_SeenCamera`)."""

    name: str
    topic: str
    kind: str
    info_topic: str | None
    frame_id: str | None = None
    recipe: CameraRecipe | None = None
    times: list[int] = field(default_factory=list)
    src_hw: tuple[int, int] | None = None
    info: M.CameraInfoRecord | None = None

    def seen(self, where: str, time_source: str) -> _SeenCamera:
        if not self.times or self.src_hw is None:
            raise ConversionError(f"{where}: no image messages")
        times = np.asarray(self.times, dtype=np.int64)
        check_monotonic(times, f"{where} ({time_source} time)")
        return _SeenCamera(self.name, self.topic, self.kind, self.info_topic, self.frame_id, self.recipe, times,
                           self.src_hw, self.info)


@dataclass
class _SignalReader:
    """Samples one signal during pass 1, checking every message has the joints the first one had."""

    spec: Signal
    times: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    names: tuple[str, ...] | None = None

    def add(self, kind: str | None, m: Any, stamp: int, where: str) -> None:
        fields = SIGNAL_FIELDS.get(kind or "")
        if fields is None:
            raise ConversionError(f"{where}: type {m.msgtype} cannot be used as an action/state signal "
                                  "(use JointState, PoseStamped, Float32/Float64)")
        name = self.spec.field or fields[0]
        if name not in fields:
            raise ConversionError(f"{where}: recipe field {name!r} does not exist in {m.msgtype} "
                                  f"(fields: {', '.join(fields)})")
        if kind == M.JOINTS:
            value = self._joints(M.joint_state(m.msg), name, stamp, where)
        elif kind == M.SCALAR:
            value, self.names = np.array([M.scalar(m.msg)]), (signal_key(m.topic),)
        else:
            value, self.names = M.pose_vector(m.msg), tuple(f"{signal_key(m.topic)}.{k}" for k in _POSE_AXES)
        self.times.append(stamp)
        self.values.append(np.asarray(value, dtype=np.float64))

    def _joints(self, js: M.JointSample, name: str, stamp: int, where: str) -> np.ndarray:
        vec = getattr(js, name)
        # Unnamed joints (an empty ``name`` list) are known by position only.
        have = js.names or tuple(f"joint_{i}" for i in range(len(vec)))
        if self.names is None:
            self.names = tuple(self.spec.joints or have)
        elif not self.spec.joints and set(have) != set(self.names):
            raise ConversionError(
                f"{where}: the joints changed at {stamp} ns (message {len(self.times)}): {len(self.names)} joints "
                f"{list(self.names)[:8]} before, {len(have)} {list(have)[:8]} now; a signal must keep its joints "
                "(list the ones to keep under joints: in the recipe)")
        index = {n: i for i, n in enumerate(have)}
        missing = [n for n in self.names if n not in index]
        if missing or len(vec) < len(have):
            raise ConversionError(f"{where}: joint state at {stamp} ns (message {len(self.times)}) lacks {name} of "
                                  f"joints {missing or list(self.names)}")
        return vec[[index[n] for n in self.names]]

    def seen(self, where: str, time_source: str) -> _SeenSignal:
        times = np.asarray(self.times, dtype=np.int64)
        if times.size:
            check_monotonic(times, f"{where} ({time_source} time)")
        values = np.stack(self.values) if self.values else np.zeros((0, 0))
        return _SeenSignal(self.spec, times, values, self.names or ())


def _select_cameras(rec: Recording, recipe: Recipe, options: ConvertOptions) -> list[_CameraReader]:
    path, topics = rec.path, rec.topics
    detected = {d.topic: d for d in detect_cameras(topics)}
    if recipe.cameras:
        cams = []
        for c in recipe.cameras:
            problem = image_topic_problem(topics, c.topic)
            if problem:
                raise ConversionError(f"{path}: recipe camera {c.name}: {problem}")
            if c.camera_info and rec.topic(c.camera_info) is None:
                infos = M.topics_of(topics, M.CAMERA_INFO)
                raise ConversionError(f"{path}: recipe camera {c.name}: camera_info topic {c.camera_info} "
                                      f"is not in the recording; camera_info topics: {', '.join(infos) or 'none'}")
            d = detected[c.topic]
            cams.append(_CameraReader(c.name, c.topic, d.kind, c.camera_info or d.camera_info, c.frame_id, c))
    else:
        cams = [_CameraReader(d.name, d.topic, d.kind, d.camera_info) for d in detected.values()]
        for cam in cams:  # names from topics become store array paths: "/a/../image" must not
            problem = name_problem(cam.name)
            if problem:
                raise ConversionError(f"{path}: camera name {cam.name!r} from topic {cam.topic!r} cannot name store "
                                      f"arrays ({problem}); name the camera in a recipe "
                                      "(cameras: {name: {topic: ...}})")
    if not cams:
        listed = ", ".join(f"{t.topic} ({t.msgtype})" for t in topics) or "none"
        raise ConversionError(f"{path}: no image topics (sensor_msgs Image/CompressedImage or Foxglove "
                              f"RawImage/CompressedImage); topics: {listed}")
    if options.cameras:
        unknown = set(options.cameras) - {c.name for c in cams}
        if unknown:
            raise ConversionError(f"{path}: --cameras {sorted(unknown)} not found; cameras: {[c.name for c in cams]}")
        cams = [c for c in cams if c.name in options.cameras]
    if recipe.reference_camera and recipe.reference_camera not in {c.name for c in cams}:
        raise ConversionError(f"{path}: the recipe's reference_camera {recipe.reference_camera!r} is not among the "
                              f"cameras converted ({', '.join(c.name for c in cams)}): add it to --cameras, or "
                              "set another reference_camera")
    return cams


def _select_signals(rec: Recording, recipe: Recipe) -> tuple[list[_SignalReader], dict[str, list[_SignalReader]]]:
    for sig in [*recipe.action, *(s for v in recipe.state.values() for s in v)]:
        if rec.topic(sig.topic) is None:
            raise ConversionError(f"{rec.path}: recipe signal topic {sig.topic} is not in the recording; "
                                  f"topics: {', '.join(t.topic for t in rec.topics)}")
    if recipe.action or recipe.state:
        return ([_SignalReader(s) for s in recipe.action],
                {k: [_SignalReader(s) for s in v] for k, v in recipe.state.items()})
    action, state = default_signal_topics(M.topics_of(rec.topics, M.JOINTS))
    keys = {signal_key(t): t for t in state}
    for key, topic in keys.items():
        problem = name_problem(key)
        if problem:
            raise ConversionError(f"{rec.path}: state name {key!r} from topic {topic!r} cannot name store arrays "
                                  f"({problem}); name the state in a recipe")
    return ([_SignalReader(Signal(action))] if action else []), {k: [_SignalReader(Signal(t))] for k, t in keys.items()}


def _read_pass_one(rec: Recording, recipe: Recipe, options: ConvertOptions) -> _PassOne:
    """Pass 1 over ``rec``: TF, camera_info, signals, and image times (the first image of each camera decoded)."""
    def where(topic: str) -> str:
        return f"{rec.path}: topic {topic}"

    def stamp(msg: Any, log_time: int) -> int:
        return log_time if recipe.time_source == "log" else (M.header_stamp_ns(msg) or log_time)

    cameras = _select_cameras(rec, recipe, options)
    action, state = _select_signals(rec, recipe)
    tf = TFBuffer()
    by_image = {c.topic: c for c in cameras}
    by_info: dict[str, list[_CameraReader]] = {}
    for c in cameras:
        if c.info_topic:
            by_info.setdefault(c.info_topic, []).append(c)
    signals: dict[str, list[_SignalReader]] = {}
    for s in [*action, *(s for v in state.values() for s in v)]:
        signals.setdefault(s.spec.topic, []).append(s)
    tf_topics = set(M.topics_of(rec.topics, M.TF))
    for m in rec.messages(set(by_image) | set(by_info) | set(signals) | tf_topics):
        if m.topic in by_image:
            cam = by_image[m.topic]
            cam.times.append(stamp(m.msg, m.log_time))
            if cam.src_hw is None:
                image = M.decode_image(cam.kind, m.msg, where(m.topic))
                cam.src_hw = (int(image.shape[0]), int(image.shape[1]))
                cam.frame_id = cam.frame_id or M.frame_id(m.msg) or None
        for cam in by_info.get(m.topic, ()):
            if cam.info is None:
                cam.info = M.camera_info(m.msg, where(m.topic))
        if m.topic in tf_topics:
            M.add_transforms(tf, m, where(m.topic))
        for sig in signals.get(m.topic, ()):
            sig.add(M.kind_of(m.msgtype), m, stamp(m.msg, m.log_time), where(m.topic))
    ts = recipe.time_source
    return _PassOne(rec.path, tuple(c.seen(where(c.topic), ts) for c in cameras), tf,
                    tuple(s.seen(where(s.spec.topic), ts) for s in action),
                    {k: tuple(s.seen(where(s.spec.topic), ts) for s in v) for k, v in state.items()}, ts)


# -- planning ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Calibration:
    """A camera's intrinsics and where its pose comes from, before the clock is known."""

    frame_id: str | None
    K: np.ndarray | None  # of the source image
    distortion: Any
    k_source: str
    static_pose: np.ndarray | None = None  # cam_from_world from a calibration file
    static_source: str = ""
    cam_from_ee: np.ndarray | None = None  # hand-eye: cam_from_world = cam_from_ee @ ee_from_world
    cam_from_parent: np.ndarray | None = None  # recipe extrinsics, composed onto TF at lookup
    parent: str | None = None


def _calibrate(path: Path, cam: _SeenCamera) -> _Calibration:
    r = cam.recipe
    K = distortion = None
    k_source = ""
    frame_id = cam.frame_id
    static_pose = cam_from_ee = None
    static_source = ""
    if r is not None and r.calibration_file is not None:
        from raydata.calibration_files import load_calibration_file

        cal_file = r.calibration_file
        try:
            check_input(cal_file, directory_ok=False)  # a FIFO would block the calibration reader
        except RaydataError as exc:
            raise ConversionError(f"recipe camera {cam.name}: calibration_file {exc}") from None
        cals = load_calibration_file(cal_file)
        pick = [c for c in cals if c.name == r.calibration_camera] if r.calibration_camera else cals[:1]
        if not pick:
            raise ConversionError(f"{cal_file}: no camera {r.calibration_camera!r} "
                                  f"(cameras: {[c.name for c in cals]}) for recipe camera {cam.name}")
        cal = pick[0]
        if cal.K is not None:
            if cal.height and cal.width and (cal.height, cal.width) != cam.src_hw:
                raise ConversionError(f"{cal_file}: calibration of {cal.name} is for {cal.width}x{cal.height} "
                                      f"images but {cam.topic} images are {cam.src_hw[1]}x{cam.src_hw[0]}")
            K, distortion, k_source = cal.K, cal.distortion, f"file {cal_file.name}"
        cam_from_ee = cal.cam_from_ee if r.ee_frame else None
        if cal.cam_from_world is not None and r.parent_from_camera is None and not r.ee_frame:
            static_pose, static_source = cal.cam_from_world, f"file {cal_file.name}"
    elif cam.info is not None:
        info = cam.info
        if cam.src_hw != (info.height, info.width):
            raise ConversionError(
                f"{path}: topic {cam.info_topic}: camera_info is for {info.width}x{info.height} images "
                f"but {cam.topic} images are {cam.src_hw[1]}x{cam.src_hw[0]}")
        K, distortion, k_source = info.K, info.distortion, f"camera_info {cam.info_topic}"
        frame_id = frame_id or M.strip_frame(info.frame_id) or None
    frame_id = M.strip_frame(frame_id) if frame_id else None
    cam_from_parent = parent = None
    if r is not None and r.parent_from_camera is not None:
        frame_id = frame_id or f"{cam.name}_optical_frame"
        cam_from_parent, parent = invert_transform(r.parent_from_camera), M.strip_frame(r.extrinsics_parent or "")
    return _Calibration(frame_id, K, distortion, k_source, static_pose, static_source, cam_from_ee,
                        cam_from_parent, parent)


@dataclass(frozen=True)
class _CameraPlan:
    """One camera of a planned episode: the image index per kept frame and its calibration."""

    seen: _SeenCamera
    calib: _Calibration
    pick: np.ndarray  # (N,) image index per clock tick
    cam_from_world: np.ndarray | None  # (N, 4, 4) per clock tick
    pose_source: str

    @property
    def name(self) -> str:
        return self.seen.name


@dataclass(frozen=True)
class _Plan:
    """One episode, fixed before a single image is decoded: what pass 2 streams and what the store records."""

    path: Path
    cameras: tuple[_CameraPlan, ...]
    clock: np.ndarray  # (N,) ns
    keep: np.ndarray  # (N,) bool: frames every stream serves
    action: np.ndarray  # (N, A)
    action_names: list[str]
    state: dict[str, np.ndarray]
    state_names: dict[str, list[str]]
    dropped: dict[str, int]
    world: str
    fps: float | None
    skipped_state: list[str]
    size: tuple[int, int] | None
    warnings: list[str]

    @property
    def num_frames(self) -> int:
        return int(self.keep.sum())

    def camera_infos(self, patch_size: int) -> dict[str, CameraInfo]:
        out = {}
        for cam in self.cameras:
            h, w = self.size or cam.seen.src_hw
            pose = cam.cam_from_world
            moving = pose is not None and not np.allclose(pose[self.keep], pose[self.keep][:1])
            calibration = {"intrinsics": cam.calib.k_source or "none", "extrinsics": cam.pose_source or "none",
                           "topic": cam.seen.topic, "world_frame": self.world}
            out[cam.name] = CameraInfo(h, w, patch_size, cam.calib.distortion, calibration, cam.calib.frame_id,
                                       "eye_in_hand" if moving else ("static" if pose is not None else None))
        return out

    def report(self) -> dict[str, Any]:
        def describe(cam: _CameraPlan) -> str:
            if cam.calib.K is None:
                return "uncalibrated (no K: no camera_info or calibration file)"
            # the store's own rule (K and a pose), so convert's summary and `raydata info` agree
            status = uncalibrated_reason(True, cam.cam_from_world is not None)
            return (f"{status}; " if status else "") + f"K: {cam.calib.k_source}; pose: {cam.pose_source or 'none'}"

        out = {"dropped_frames": int((~self.keep).sum()),
               "dropped_reasons": {k: v for k, v in self.dropped.items() if v},
               "calibration": {c.name: describe(c) for c in self.cameras},
               "uncalibrated": [c.name for c in self.cameras if c.calib.K is None or c.cam_from_world is None],
               "skipped_state": [f"{k}: its messages cover none of the frames" for k in self.skipped_state],
               "world_frame": self.world, "fps": self.fps, "action_names": self.action_names}
        if self.warnings:
            out["warnings"] = list(self.warnings)
        return out

    # -- pass 2 --------------------------------------------------------------------------------------------
    def batches(self, rec: Recording, decode_threads: int) -> Iterator[Frames]:
        """Pass 2: decode the chosen images and yield frames in batches (the recording stays open:
        the episode's :class:`FrameStream` closes it).

        Decoding runs one batch ahead of the batch handed out, so the thread pool keeps decoding
        while the caller writes the store; that overlap is what brings conversion near the
        decode-only rate.
        """
        frames = np.flatnonzero(self.keep)
        picks = {c.name: c.pick[frames] for c in self.cameras}
        Ks = {c.name: None if c.calib.K is None else stored_intrinsics(c.calib.K, c.seen.src_hw, self.size)
              for c in self.cameras}
        by_topic = {c.seen.topic: c for c in self.cameras}
        needed = {c.name: set(picks[c.name].tolist()) for c in self.cameras}
        counters = {c.name: 0 for c in self.cameras}  # messages read per camera
        decoded: dict[str, dict[int, cf.Future[np.ndarray]]] = {c.name: {} for c in self.cameras}
        messages = rec.messages(by_topic)
        batch = BATCH_FRAMES
        try:
            with cf.ThreadPoolExecutor(max_workers=decode_threads) as pool:
                for start in range(0, len(frames), batch):
                    stop = min(start + batch, len(frames))
                    ahead = min(stop + batch, len(frames))
                    while any(counters[c] <= int(picks[c][ahead - 1]) for c in picks):
                        m = next(messages, None)
                        if m is None:
                            raise ConversionError(f"{self.path}: images ended before frame {start} (file changed while "
                                                  "reading?)")
                        cam = by_topic[m.topic]
                        i = counters[cam.name]
                        counters[cam.name] += 1
                        if i in needed[cam.name]:
                            decoded[cam.name][i] = pool.submit(self._decode, cam.seen, m.msg)
                    yield self._batch(frames, picks, Ks, decoded, start, stop)
        finally:
            close = getattr(messages, "close", None)
            if close is not None:
                close()

    def _decode(self, cam: _SeenCamera, msg: Any) -> np.ndarray:
        where = f"{self.path}: topic {cam.topic}"

        def prepare(image: np.ndarray) -> np.ndarray:
            if image.shape[:2] != cam.src_hw:
                raise ConversionError(f"{where}: image size changed from {cam.src_hw[1]}x{cam.src_hw[0]} "
                                      f"to {image.shape[1]}x{image.shape[0]} within the recording")
            return crop_resize(image, self.size)

        return M.decode_image(cam.kind, msg, where, prepare)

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
        return Frames(timestamp=self.clock[idx], action=self.action[idx].astype(np.float32),
                      state={k: v[idx].astype(np.float32) for k, v in self.state.items()}, cameras=cams)


def _window_times(times: np.ndarray, window: tuple[int, int] | None) -> np.ndarray:
    """Image times that may define frames: those inside the episode's window."""
    return times if window is None else times[(times >= window[0]) & (times <= window[1])]


def _clock(index: _PassOne, recipe: Recipe, options: ConvertOptions,
           window: tuple[int, int] | None) -> tuple[np.ndarray, int, float | None]:
    """The frame clock, the sync tolerance (ns) and the frame rate of one episode."""
    fps = options.fps or recipe.fps
    times = [_window_times(c.times, window) for c in index.cameras]
    if fps:
        covered = all(len(t) for t in times)
        start = max(int(t[0]) for t in times) if covered else 0
        end = min(int(t[-1]) for t in times) if covered else -1
        try:
            clock = fixed_rate_clock(start, end, fps) if end >= start else np.zeros(0, dtype=np.int64)
        except ConversionError as exc:
            raise ConversionError(f"{index.path}: {exc}") from None
        period = 1e9 / fps
    else:
        ref = (next(i for i, c in enumerate(index.cameras) if c.name == recipe.reference_camera)
               if recipe.reference_camera else 0)
        clock = times[ref]
        period = float(np.median(np.diff(clock))) if len(clock) > 1 else 2 * DEFAULT_TOLERANCE_NS
        if period <= 0:
            cam = index.cameras[ref]
            raise ConversionError(
                f"{index.path}: topic {cam.topic}: {int((np.diff(clock) == 0).sum()) + 1} of its {len(clock)} images "
                f"share one timestamp ({index.time_source} time), so they cannot define frames; use time_source: log, "
                "or --fps")
    tolerance = recipe.sync_tolerance_ns if recipe.sync_tolerance_ns is not None else int(period / 2)
    return clock, tolerance, fps or (1e9 / period if len(clock) > 1 else None)


def _world_frame(index: _PassOne, calibs: list[_Calibration], recipe: Recipe, options: ConvertOptions) -> str | None:
    explicit = options.world_frame or recipe.world_frame
    if explicit:
        return explicit
    for calib in calibs:
        frame = calib.parent if calib.cam_from_parent is not None else calib.frame_id
        if frame and frame in index.tf:
            return index.tf.root_of(frame)
        if calib.cam_from_parent is not None and frame:
            return frame  # extrinsics on a frame TF does not know: that frame is the world
    return None


def _camera_pose(index: _PassOne, cam: _SeenCamera, calib: _Calibration, pick: np.ndarray, world: str | None,
                 explicit_world: bool, tolerance: int) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """``cam_from_world`` per clock tick, the ticks TF covers, and where the pose comes from."""
    n = len(pick)
    if calib.static_pose is not None:
        return np.broadcast_to(calib.static_pose, (n, 4, 4)), None, calib.static_source
    if calib.cam_from_parent is not None:
        frame, last = calib.parent or "", calib.cam_from_parent
    elif cam.recipe is not None and calib.cam_from_ee is not None:
        frame, last = cam.recipe.ee_frame or "", calib.cam_from_ee
    else:
        frame, last = calib.frame_id or "", None
    if world is None or not frame:
        return None, None, "none (no TF for its frame)" if frame else "none (no frame_id)"
    if frame != world and frame not in index.tf and not explicit_world:
        return None, None, f"none (frame {frame} not in TF)"
    try:
        # The camera's pose when its chosen image was taken, not at the clock tick.
        pose, ok = index.tf.lookup(frame, world, cam.times[pick], tolerance)
    except TFError as exc:
        raise ConversionError(f"{index.path}: camera {cam.name} (topic {cam.topic}, frame {frame}): {exc}") from None
    if last is not None:
        pose = last @ pose
    edges = "static" if np.allclose(pose[ok], pose[ok][:1]) else "per frame"
    target = calib.frame_id if calib.cam_from_parent is not None else frame  # the camera's frame, as recipes name it
    return pose, ok, f"TF {world}->{target} ({edges})"


def _signal_values(index: _PassOne, signals: tuple[_SeenSignal, ...], what: str, clock: np.ndarray,
                   tolerance: int, drop: Callable[[str, np.ndarray], None]) -> tuple[np.ndarray, list[str]]:
    parts: list[np.ndarray] = []
    names: list[str] = []
    for s in signals:
        if not s.times.size:
            raise ConversionError(f"{index.path}: topic {s.spec.topic}: no messages for {what}")
        values, ok = interpolate(s.times, s.values, clock, tolerance)
        drop(f"{s.spec.topic} not covering the frame", ok)
        parts.append(values)
        names.extend(s.names)
    return (np.concatenate(parts, axis=1) if parts else np.zeros((len(clock), 0))), names


def _plan(index: _PassOne, recipe: Recipe, options: ConvertOptions, window: tuple[int, int] | None) -> _Plan:
    """Fix one episode (``window``: its ``[start, end]`` ns within the recording, ``None`` for all)."""
    calibs = [_calibrate(index.path, c) for c in index.cameras]
    clock, tolerance, fps = _clock(index, recipe, options, window)
    n = len(clock)
    keep = np.ones(n, dtype=bool)
    dropped: dict[str, int] = {}

    def drop(reason: str, ok: np.ndarray) -> None:
        nonlocal keep
        dropped[reason] = int((keep & ~ok).sum())
        keep = keep & ok

    picks = []
    for cam in index.cameras:
        pick, ok = nearest(cam.times, clock, tolerance)
        drop(f"no {cam.name} image within {tolerance / 1e6:g} ms", ok)
        picks.append(pick)
    world = _world_frame(index, calibs, recipe, options)
    explicit_world = bool(options.world_frame or recipe.world_frame)
    cameras = []
    for cam, calib, pick in zip(index.cameras, calibs, picks, strict=True):
        pose, covered, source = _camera_pose(index, cam, calib, pick, world, explicit_world, tolerance)
        if covered is not None:
            drop(f"{source.split(' (')[0]} not covering the frame", covered)
        cameras.append(_CameraPlan(cam, calib, pick, pose, source))
    action, action_names = _signal_values(index, index.action, "action", clock, tolerance, drop)
    auto = not (recipe.action or recipe.state)
    skipped = [k for k, v in index.state.items() if auto and not _covers_any(v, clock, tolerance)]
    state, state_names = {}, {}
    for key, signals in index.state.items():
        if key not in skipped:
            state[key], state_names[key] = _signal_values(index, signals, f"state {key}", clock, tolerance, drop)
    if not keep.any():
        reasons = "; ".join(f"{r}: {c}" for r, c in dropped.items() if c)
        raise ConversionError(f"{index.path}: no frame can be synchronised ({n} clock ticks; {reasons or 'no frames'})")
    warnings = [f"camera {c.name}: {w}" for c in index.cameras if (w := crop_warning(c.src_hw, options.size))]
    return _Plan(index.path, tuple(cameras), clock, keep, action, action_names, state, state_names, dropped,
                 world or "world", fps, skipped, options.size, warnings)


def states_left_out(rec: Recording) -> list[str]:
    """State keys a conversion without a recipe leaves out (their messages cover none of the frames).

    ``inspect`` must not suggest a recipe naming them: a recipe's states are required, so it would
    not convert the file it was suggested for. ``[]`` when the recording does not plan at all
    (``convert`` says why).
    """
    recipe, options = Recipe(), ConvertOptions()
    try:
        return list(_plan(_read_pass_one(rec, recipe, options), recipe, options, None).skipped_state)
    except RaydataError:
        return []


def _covers_any(signals: tuple[_SeenSignal, ...], clock: np.ndarray, tolerance: int) -> bool:
    """Whether auto-detected signals overlap the clock at all (else they are left out, not fatal)."""
    return all(s.times.size and interpolate(s.times, s.values, clock, tolerance)[1].any() for s in signals)


# -- caches ----------------------------------------------------------------------------------------------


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
    notice a quick rewrite. ``None`` contents (unreadable, a FIFO, too large) let
    :func:`load_recipe` say why."""
    recipe = options.format_options(RosOptions).recipe
    if not recipe:
        return None
    path = Path(recipe)
    try:
        return path, read_small(path, MAX_RECIPE_BYTES, "recipe")
    except RaydataError:
        return path, None


def _recipe(options: ConvertOptions) -> Recipe:
    """The options' recipe, parsed once per file contents (callers only read it)."""
    key = _recipe_key(options)
    return _parsed_recipe(*key) if key else Recipe()


# Pass 1 of split recordings, newest last. Sources of a recording are listed and converted one after
# the other, so two entries serve a serial run and a worker's window; more would only hold memory.
_PASS_ONE: OrderedDict[tuple[Any, ...], _PassOne] = OrderedDict()
_PASS_ONE_SIZE = 2


def _pass_one(recording: Recording, recipe: Recipe, options: ConvertOptions) -> _PassOne:
    """Pass 1 of ``recording``; a split recording reuses the one from when its sources were listed."""
    if not recipe.split_gap_ns:
        return _read_pass_one(recording, recipe, options)  # one episode: pass 1 is needed once anyway
    path = Path(recording.path)
    key = (str(path.resolve()), _file_stamp(path), _recipe_key(options), tuple(options.cameras or ()))
    index = _PASS_ONE.get(key) or _read_pass_one(recording, recipe, options)
    _PASS_ONE[key] = index
    _PASS_ONE.move_to_end(key)
    while len(_PASS_ONE) > _PASS_ONE_SIZE:
        _PASS_ONE.popitem(last=False)
    return index


class RosConverter:
    """MCAP (ROS 1/2 schemas, Foxglove protobuf/JSON), ROS 1 bags and ROS 2 bag directories.

    The :class:`converters.base.Converter` for teleoperation recordings (registered as ``ros``).
    ``claims`` looks at the name only (``.mcap``, ``.bag``, a directory with ``metadata.yaml``);
    ``sources`` lists one source per recording, or per stretch of a split recording (the recipe's
    ``episodes.split_gap_s``: pass 1 is read then and kept for ``convert``); ``convert`` runs pass 1
    and planning and returns the episode with pass 2 still to stream, as a :class:`FrameStream`
    that owns the open recording (closing it closes the file). ``inspect`` lists topics, cameras
    and the TF tree and suggests a recipe.

    The :class:`ConvertOptions` it reads: its :class:`converters.ros.options.RosOptions` (``recipe``:
    a YAML file naming the camera topics, the action and state signals, the time source, world
    frame, reference camera and calibration files, docs/convert.md, else every image topic is a
    camera and the joint-state topics give the action and state; ``decode_threads``), ``cameras``
    (a subset), ``size`` (centre crop + resize, K updated), ``patch_size``, ``fps`` (the frame
    clock; the recipe's or the reference camera's rate otherwise), ``task`` and ``world_frame``.
    ``--calibration`` is for LeRobot input; here a recipe's ``calibration_file`` gives a camera's K
    and pose.

    Raises:
        ConversionError: every problem with a recording or recipe, one line naming the file
            (and topic): unreadable or truncated files, a recipe that is not valid (or cannot be
            read safely), recipe topics or fields that are not in the recording, a TF lookup that
            fails (naming the camera, topic and frame), no frame that every stream can serve.
        InputError: a recording path that cannot be read safely (a symlink loop, a FIFO).
        CalibrationFileError: a recipe's ``calibration_file`` whose content is wrong.

    Example (needs a recording; ``raydata convert rec.mcap --recipe recipe.yaml -o demos.zarr``
    does the same with progress, resume and parallel workers)::

        from pathlib import Path
        from converters import ConvertOptions, converter_named
        from raydata.store import StoreWriter

        ros = converter_named("ros")
        options = ConvertOptions(size=(224, 224), recipe=Path("recipe.yaml"))
        with StoreWriter("demos.zarr") as writer:
            for source in ros.sources(Path("rec.mcap"), options):
                episode = ros.convert(source, options)
                try:
                    writer.append_episode(episode)
                finally:
                    episode.frames.close()  # the FrameStream closes the recording
    """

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
            windows = _pass_one(recording, recipe, options).segments(recipe.split_gap_ns)
        if len(windows) == 1:
            return [Source(source_id, path, self.name)]
        return [Source(f"{source_id}#episode_{k}", path, self.name,
                       key=f"{a}:{b}") for k, (a, b) in enumerate(windows, 1)]

    def convert(self, source: Source, options: ConvertOptions) -> Episode:
        """Plan ``source`` (pass 1) and return its episode with pass 2 still to stream.

        The episode's :class:`FrameStream` owns the open recording: closing it (the runner does,
        however the episode ends) closes the file; a failure while planning closes it here.
        """
        recipe = _recipe(options)
        recording = open_recording(source.path)
        try:
            window = None
            if source.key:
                start, end = (int(x) for x in source.key.split(":"))
                window = (start, end)
            plan = _plan(_pass_one(recording, recipe, options), recipe, options, window)
            # The store records the frame poses map from; poses from calibration files have their own.
            from_tf = any(c.pose_source.startswith("TF") for c in plan.cameras)
            threads = options.format_options(RosOptions).decode_threads
            stream = FrameStream(plan.batches(recording, threads), plan.num_frames, on_close=recording.close)
            return Episode(source.id, stream, plan.camera_infos(options.patch_size),
                           task=options.task or recipe.task or "",
                           report=plan.report(), world_frame=plan.world if from_tf else None,
                           action_names=plan.action_names or None, state_names=plan.state_names)
        except BaseException:
            recording.close()
            raise

    def inspect(self, path: Path) -> dict[str, Any]:
        return describe_recording(Path(path), states_left_out)
