"""The ``raydata calibrate`` workflow: one :class:`CalibrationRequest` (target, views, robot poses,
mode, where to write) run by :func:`run_calibration`; and :func:`convert_calibration_file` for
``--from FORMAT FILE``.

The CLI only parses its options into these; progress lines ("intrinsics: ...", "wrote ...") go to
the ``say`` callback in the order the work happens, so a failure after them leaves them said.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from raydata.calib.errors import CalibrationError, CalibrationFileError
from raydata.calib.recording import RecordingCamera, load_recording_camera
from raydata.calib.result import CalibrationResult
from raydata.calibration_files import (
    CameraCalibration,
    detect_format,
    load_calibration_file,
    read_droid_calibration,
    save_calibration_file,
)
from raydata.geometry import Distortion

if TYPE_CHECKING:
    from raydata.calib.boards import BoardSpec

__all__ = [
    "CalibrationRequest",
    "CalibrationRequestError",
    "CalibrationRun",
    "convert_calibration_file",
    "resolve_intrinsics",
    "run_calibration",
]

Say = Callable[[str], None]
Frames = list[tuple[str, np.ndarray]]


def _silent(_: str) -> None:
    return None


class CalibrationRequestError(CalibrationError):
    """Options that do not go together (the CLI shows it as a usage error)."""


@dataclass(frozen=True)
class CalibrationRequest:
    """One ``raydata calibrate`` run: a target, one source of views, optional robot poses, the mode.

    Exactly one target (``use_apriltag`` with ``tags``, or ``board`` with ``cols rows spacing``) and
    one view source (``images``, ``store`` with ``camera``, or ``recording`` with ``topic``). Robot
    poses ``base_from_ee`` come from ``poses``, ``ee_pose_key`` (a store state key) or TF
    ``base_frame -> ee_frame`` of the recording; ``mount`` defaults to static, or eye-in-hand when
    robot poses are given. ``output``/``out_format``, ``report`` and ``store`` say where the result
    is written. Combinations that do not go together raise :class:`CalibrationRequestError` here.
    """

    use_apriltag: bool = False
    board: str | None = None
    images: str | None = None
    store: str | None = None
    camera: str | None = None
    recording: str | None = None
    topic: str | None = None
    stride: int = 1
    tags: str | None = None
    intrinsics: str | None = None
    poses: str | None = None
    ee_pose_key: str | None = None
    base_frame: str | None = None
    ee_frame: str | None = None
    mount: str | None = None
    cols: int | None = None
    rows: int | None = None
    spacing: float | None = None
    marker: float | None = None
    dictionary: str = "DICT_5X5_100"
    model: str = "plumb_bob"
    refine_intrinsics: bool = False
    max_rms: float = 3.0
    output: str | None = None
    out_format: str = "raydata"
    report: str | None = None

    def __post_init__(self) -> None:
        _check_target(self)
        _check_sources(self)
        _check_mode(self)

    @property
    def has_robot_poses(self) -> bool:
        """Whether robot poses come with the views (from a file, the store or TF)."""
        return bool(self.poses or self.ee_pose_key or self.ee_frame)

    @property
    def mode(self) -> str:
        """``static``, ``eye-to-hand`` or ``eye-in-hand``."""
        return self.mount or ("eye-in-hand" if self.has_robot_poses else "static")

    def inputs(self) -> dict[str, Any]:
        """What the calibration is computed from, as recorded with it in a store."""
        return {"images": self.images, "store": self.store, "recording": self.recording, "topic": self.topic,
                "tags": self.tags, "intrinsics": self.intrinsics, "poses": self.poses,
                "ee_pose_key": self.ee_pose_key, "base_frame": self.base_frame, "ee_frame": self.ee_frame,
                "board": self.board}


def _check_target(r: CalibrationRequest) -> None:
    if r.use_apriltag == (r.board is not None):
        raise CalibrationRequestError("choose one target: --apriltag (with --tags) or --board")
    if r.use_apriltag and r.tags is None:
        raise CalibrationRequestError("--apriltag needs --tags LAYOUT.yaml")
    if r.board is not None and None in (r.cols, r.rows, r.spacing):
        raise CalibrationRequestError("--board needs --cols, --rows and --spacing")


def _check_sources(r: CalibrationRequest) -> None:
    if sum(x is not None for x in (r.images, r.store, r.recording)) != 1:
        raise CalibrationRequestError("give exactly one of --images DIR, --store S --camera C or --recording PATH "
                                      "--topic T")
    if (r.recording is None) != (r.topic is None):
        raise CalibrationRequestError("--recording and --topic go together")
    if (r.base_frame is None) != (r.ee_frame is None) or (r.ee_frame and r.recording is None):
        raise CalibrationRequestError("--base-frame and --ee-frame go together, with --recording")
    if r.ee_frame and r.poses:
        raise CalibrationRequestError("give robot poses by --poses or --base-frame/--ee-frame (TF), not both")
    if r.store is not None and not r.camera:
        raise CalibrationRequestError("--store needs --camera")
    if r.ee_pose_key and r.store is None:
        raise CalibrationRequestError("--ee-pose-key reads robot poses from --store; with --images use --poses")
    if r.ee_pose_key and r.poses:
        raise CalibrationRequestError("give robot poses by --poses or --ee-pose-key, not both")


def _check_mode(r: CalibrationRequest) -> None:
    mode = r.mode
    if mode == "static" and r.has_robot_poses:
        raise CalibrationRequestError("--mount static takes no robot poses (--poses, --ee-pose-key, --ee-frame); "
                                      "with a tag on the gripper use --mount eye-to-hand")
    if mode != "static" and not r.has_robot_poses:
        raise CalibrationRequestError(f"--mount {mode} needs --poses (robot base_from_ee per frame), --ee-pose-key "
                                      "with --store, or --base-frame/--ee-frame with --recording")
    if r.refine_intrinsics and not (r.use_apriltag and mode == "static"):
        raise CalibrationRequestError("--refine-intrinsics applies to --apriltag static mode only")


@dataclass(frozen=True)
class CalibrationRun:
    """What :func:`run_calibration` computed and wrote."""

    result: CalibrationResult
    report: Path | None = None  # the PNG report, when one was asked for
    wrote_store: bool = False
    output: str | None = None  # the calibration file written, if any


@dataclass(frozen=True)
class _Views:
    """The loaded calibration views and what came with them."""

    frames: Frames
    recording: RecordingCamera | None
    world_from_ee: np.ndarray | None  # (N, 4, 4) every store frame's, with --ee-pose-key
    camera: str  # the name the result is given


def run_calibration(request: CalibrationRequest, say: Say = _silent) -> CalibrationRun:
    """Calibrate one camera as ``request`` asks and write the result where it says.

    Args:
        request: the checked request.
        say: receives each progress line (where the intrinsics came from, each file written).

    Returns:
        The result, and what was written (report, store, calibration file).
    """
    views = _load_views(request)
    result, k_source = _solve(request, views, say)
    if views.recording is not None and k_source:
        result.extra["intrinsics_source"] = k_source
    return _write(request, result, views, say)


def _load_views(r: CalibrationRequest) -> _Views:
    from raydata.calib.images import load_image_folder, load_store_camera
    from raydata.calib.store_io import store_ee_poses

    rec = None
    if r.recording:
        assert r.topic is not None  # checked with the request
        rec = load_recording_camera(r.recording, r.topic, r.stride)
        frames = rec.frames
    elif r.images:
        frames = load_image_folder(r.images)
    else:
        assert r.store is not None and r.camera is not None  # one source, --store with --camera
        frames = load_store_camera(r.store, r.camera, r.stride)
    assert r.store is not None or not r.ee_pose_key  # checked with the request
    world_from_ee = store_ee_poses(r.store, r.ee_pose_key) if r.store and r.ee_pose_key else None
    name = r.camera or (Path(r.images).name if r.images else rec.camera if rec else "camera")
    return _Views(frames, rec, world_from_ee, name)


def _board(r: CalibrationRequest) -> BoardSpec:
    from raydata.calib.boards import BoardSpec

    assert r.board is not None and r.cols is not None and r.rows is not None and r.spacing is not None
    return BoardSpec(r.board, r.cols, r.rows, r.spacing, r.marker, r.dictionary)


def _solve(r: CalibrationRequest, views: _Views, say: Say) -> tuple[CalibrationResult, str | None]:
    """The calibration of ``r.mode`` and where its intrinsics came from (None: computed from a board)."""
    from raydata.calib.apriltag import load_tag_layout
    from raydata.calib.boards import calibrate_intrinsics

    if r.use_apriltag and r.mode == "static":
        from raydata.calib.static import calibrate_static_camera

        assert r.tags is not None
        K, dist, k_source = resolve_intrinsics(r.intrinsics, r.camera, views.recording, r.store, say)
        result = calibrate_static_camera(views.frames, load_tag_layout(r.tags), K, dist, camera=views.camera,
                                         refine_intrinsics=r.refine_intrinsics, max_rms_px=r.max_rms)
        return result, k_source
    if r.mode == "static":  # no --apriltag: --board
        return calibrate_intrinsics(views.frames, _board(r), model=r.model, camera=views.camera,
                                    max_rms_px=r.max_rms), None
    return _solve_hand_eye(r, views, say)


def _robot_poses(r: CalibrationRequest, views: _Views) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``{frame name: base_from_ee}`` and the frames TF does not cover (why, by name)."""
    from raydata.calib.handeye import load_robot_poses

    if r.ee_frame:
        assert views.recording is not None and r.base_frame is not None  # --ee-frame comes with --recording
        return views.recording.base_from_ee(r.base_frame, r.ee_frame)
    if r.poses:
        return load_robot_poses(r.poses), {}
    assert views.world_from_ee is not None  # robot poses come from --poses, --ee-frame or --ee-pose-key
    return {f"frame {i}": T for i, T in enumerate(views.world_from_ee)}, {}


def _solve_hand_eye(r: CalibrationRequest, views: _Views, say: Say) -> tuple[CalibrationResult, str]:
    from raydata.calib.apriltag import load_tag_layout, target_observations
    from raydata.calib.boards import board_observations
    from raydata.calib.handeye import calibrate_eye_in_hand, calibrate_eye_to_hand
    from raydata.calib.images import check_image_sizes

    size = check_image_sizes(views.frames)
    robot, no_tf = _robot_poses(r, views)
    K, dist, k_source = resolve_intrinsics(r.intrinsics, r.camera, views.recording, r.store, say)
    if r.use_apriltag:
        assert r.tags is not None
        obs, missing = target_observations(views.frames, load_tag_layout(r.tags))
    else:
        obs, missing = board_observations(views.frames, _board(r))
    solve = calibrate_eye_in_hand if r.mode == "eye-in-hand" else calibrate_eye_to_hand
    result = solve(obs, robot, K, dist, size, camera=views.camera)
    result.frames_rejected.update(missing)
    # A frame TF does not cover was rejected as "no robot pose": say why instead.
    result.frames_rejected.update({n: why for n, why in no_tf.items() if n in result.frames_rejected})
    return result, k_source


def _write(r: CalibrationRequest, result: CalibrationResult, views: _Views, say: Say) -> CalibrationRun:
    report = None
    if r.report:
        from raydata.calib.report import write_report

        report = write_report(result, dict(views.frames), Path(r.report))
        say(f"report: {report}")
    if r.store:
        from raydata.calib.store_io import write_store_calibration

        assert r.camera is not None  # --store comes with --camera
        write_store_calibration(result, r.store, r.camera, views.world_from_ee, r.inputs())
        say(f"wrote calibration of {r.camera} into {r.store} and recomputed its rays")
    if r.output:
        save_calibration_file(r.output, result.to_calibration(), format=r.out_format)
        say(f"wrote {r.output} ({r.out_format})")
    return CalibrationRun(result, report, bool(r.store), r.output)


def resolve_intrinsics(path: str | None, camera: str | None, rec: RecordingCamera | None = None,
                       store: str | None = None, say: Say = _silent) -> tuple[np.ndarray, Distortion | None, str]:
    """K, distortion and their source: the file ``path`` (``--intrinsics``), else the recording's
    camera_info or the store camera's own K.

    Args:
        path: an intrinsics file (ROS camera_info, Kalibr, OpenCV or raydata YAML), or None.
        camera: the camera to pick from a file of several (and the store's camera).
        rec: the recording the views come from, if any.
        store: the store the views come from, if any.
        say: receives where the intrinsics came from, when not from ``path`` alone.

    Returns:
        ``(K (3, 3), distortion or None, source)``.
    """
    if path is None and rec is not None:
        K, dist, source = rec.intrinsics()
        say(f"intrinsics: {source}")
        return K, dist, source
    if path is None and store is not None and camera:
        from raydata.calib.store_io import store_intrinsics

        K, dist, source = store_intrinsics(store, camera)
        say(f"intrinsics: {source}")
        return K, dist, source
    if path is None:
        raise CalibrationError("--apriltag and hand-eye need --intrinsics FILE (ROS camera_info, Kalibr, OpenCV or "
                               "raydata YAML); get one with `raydata calibrate --board ...`")
    cams = [c for c in load_calibration_file(path) if c.K is not None]
    if not cams:
        raise CalibrationError(f"{path}: holds no intrinsics")
    if len(cams) > 1:
        cams = [c for c in cams if c.name == camera] or cams
        say(f"intrinsics: camera {cams[0].name} of {path}")
    if rec is not None:
        say(f"intrinsics: {path} (--intrinsics; the recording's camera_info is not used)")
    chosen = cams[0].K
    assert chosen is not None  # cams holds only calibrations with K
    return chosen, cams[0].distortion, str(path)


def convert_calibration_file(path: Path, from_format: str, hand_cameras: Sequence[str] = (),
                             output: str | None = None, out_format: str = "raydata",
                             say: Say = _silent) -> list[CameraCalibration]:
    """Read ``path`` as ``from_format`` and write its cameras to ``output`` as ``out_format``.

    Args:
        path: the calibration file.
        from_format: its format (one of :data:`raydata.calibration_files.FORMATS`).
        hand_cameras: with ``droid``: wrist cameras' ids or serial prefixes (their pose becomes cam_from_ee).
        output: where to write the cameras, or None.
        out_format: the format to write.
        say: receives the line naming the file written.

    Returns:
        The cameras read.
    """
    # both readers refuse a FIFO or an oversized file themselves (check_input / read_small)
    if from_format == "droid":  # a .json of any name: detection knows DROID files by their suffix only
        try:
            cams = read_droid_calibration(path, tuple(hand_cameras))
        except CalibrationFileError:
            _name_other_format(path, from_format)
            raise
        unknown = [h for h in hand_cameras if not any(c.name.startswith(h) for c in cams)]
        if unknown:
            raise CalibrationFileError(f"{path}: --hand-camera {unknown[0]} is none of its cameras "
                                       f"({', '.join(c.name for c in cams)})")
    else:
        detected = detect_format(path)
        if detected != from_format:
            raise CalibrationFileError(f"{path}: is a {detected} calibration file, not {from_format} "
                                       f"(--from {from_format})")
        cams = load_calibration_file(path)
    if output:
        if Path(output).resolve() == path.resolve():
            raise CalibrationFileError(f"{output}: is the input file; write the converted calibration elsewhere")
        save_calibration_file(output, cams, format=out_format)
        say(f"wrote {output} ({out_format}, {len(cams)} camera{'s' * (len(cams) != 1)})")
    return cams


def _name_other_format(path: Path, wanted: str) -> None:
    """Raise naming what ``path`` is when it is a calibration file of another format than ``wanted``
    (a ROS YAML handed to ``--from droid`` is not "unreadable JSON"); return when it is none of them."""
    if path.suffix.lower() == ".json":  # detection by content only: a .json is taken for DROID by its name
        return
    try:
        detected = detect_format(path)
    except CalibrationFileError:
        return
    if detected != wanted:
        raise CalibrationFileError(f"{path}: is a {detected} calibration file, not {wanted} (--from {wanted}); "
                                   f"use --from {detected}") from None
