"""``raydata calibrate``: AprilTag (static, eye-to-hand, eye-in-hand) and board calibration, and
``--from FORMAT FILE``: a calibration file read (DROID ``calibration_info.json``, ROS, Kalibr, ...),
shown and written in another format."""

from __future__ import annotations

import datetime
from pathlib import Path

import click
import numpy as np
from rich.markup import escape

from raydata.calib.errors import CalibrationError
from raydata.calib.recording import RecordingCamera, load_recording_camera
from raydata.calib.result import CalibrationResult
from raydata.calibration_files import (
    FORMATS,
    CameraCalibration,
    detect_format,
    load_calibration_file,
    read_droid_calibration,
    save_calibration_file,
)
from raydata.cli.common import LENGTH, POSITIVE, console, console_err, print_json
from raydata.geometry import Distortion, invert_transform


def _intrinsics(path: str | None, camera: str | None, rec: RecordingCamera | None = None,
                store: str | None = None) -> tuple[np.ndarray, Distortion | None, str]:
    """K, distortion and their source: ``--intrinsics``, else the recording's camera_info or the
    store camera's own K (said on stderr)."""
    if path is None and rec is not None:
        K, dist, source = rec.intrinsics()
        console_err.print(f"intrinsics: {source}")
        return K, dist, source
    if path is None and store is not None and camera:
        K, dist, source = _store_intrinsics(store, camera)
        console_err.print(f"intrinsics: {source}")
        return K, dist, source
    if path is None:
        raise CalibrationError("--apriltag and hand-eye need --intrinsics FILE (ROS camera_info, Kalibr, OpenCV or "
                               "raydata YAML); get one with `raydata calibrate --board ...`")
    cams = [c for c in load_calibration_file(path) if c.K is not None]
    if not cams:
        raise CalibrationError(f"{path}: holds no intrinsics")
    if len(cams) > 1:
        cams = [c for c in cams if c.name == camera] or cams
        console_err.print(f"intrinsics: camera {cams[0].name} of {path}")
    if rec is not None:
        console_err.print(f"intrinsics: {path} (--intrinsics; the recording's camera_info is not used)")
    chosen = cams[0].K
    assert chosen is not None  # cams holds only calibrations with K
    return chosen, cams[0].distortion, str(path)


@click.command("calibrate")
@click.argument("file", required=False, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--from", "from_format", type=click.Choice(FORMATS),
              help="Read the calibration FILE of this format instead of calibrating: print its cameras (--json) and "
                   "write them with -o in --format. droid: calibration_info.json, poses [x y z rx ry rz] = "
                   "parent_from_cam in metres with R = scipy Rotation.from_euler('xyz', [rx, ry, rz]) (extrinsic "
                   "x, then y, then z: R = Rz Ry Rx), radians; the parent is the robot base, or the gripper "
                   "flange for --hand-camera ids.")
@click.option("--hand-camera", "hand_cameras", multiple=True, metavar="ID",
              help="With --from droid: a wrist camera's id or serial prefix (its pose becomes cam_from_ee); "
                   "repeatable.")
@click.option("--apriltag", "use_apriltag", is_flag=True, help="Calibrate from AprilTags (needs --tags).")
@click.option("--board", type=click.Choice(["charuco", "checkerboard", "circles", "acircles"]),
              help="Intrinsics + distortion from a board (cv2.calibrateCamera).")
@click.option("--images", type=click.Path(exists=True, file_okay=False), help="Folder of calibration images.")
@click.option("--store", help="Read images from this raydata store (with --camera) and write the result into it.")
@click.option("--camera", help="Camera name (in --store, or the name to give the result).")
@click.option("--recording", type=click.Path(exists=True),
              help="Read images from this MCAP / ROS 1 bag / ROS 2 bag directory (with --topic).")
@click.option("--topic", help="With --recording: the image topic (sensor_msgs Image/CompressedImage, Foxglove images).")
@click.option("--stride", type=POSITIVE, default=1, show_default=True,
              help="Use every N-th store frame / recording image.")
@click.option("--tags", type=click.Path(exists=True, dir_okay=False),
              help="Tag layout YAML: {family, tags: {ID: {size, world_from_tag}}}.")
@click.option("--intrinsics", type=click.Path(exists=True, dir_okay=False),
              help="Camera intrinsics file (ROS/Kalibr/OpenCV/raydata).")
@click.option("--poses", type=click.Path(exists=True),
              help="Robot base_from_ee poses: folder of N.yaml or one YAML/JSON.")
@click.option("--ee-pose-key",
              help="With --store: the state key holding world_from_ee per frame, (N, 7) x y z qx qy qz qw "
                                    "or (N, 16) row-major 4x4, metres (instead of --poses).")
@click.option("--base-frame", help="With --recording: TF frame of the robot base (e.g. base_link).")
@click.option("--ee-frame",
              help="With --recording: TF frame of the end effector (e.g. tool0); robot poses base_from_ee "
                                 "come from TF at each image's stamp (instead of --poses).")
@click.option("--mount", type=click.Choice(["static", "eye-to-hand", "eye-in-hand"]), default=None,
              help="static: tags with known poses; eye-to-hand: tag on gripper; eye-in-hand: wrist camera. "
                   "Default: static, or eye-in-hand when robot poses are given.")
@click.option("--cols", type=click.IntRange(min=2), help="Board columns (inner corners / dots / squares).")
@click.option("--rows", type=click.IntRange(min=2), help="Board rows.")
@click.option("--spacing", type=LENGTH, help="Board square / dot spacing in metres.")
@click.option("--marker", type=LENGTH, help="ChArUco marker edge in metres.")
@click.option("--dictionary", default="DICT_5X5_100", show_default=True, help="ChArUco marker dictionary.")
@click.option("--model", type=click.Choice(["plumb_bob", "rational_polynomial", "equidistant"]), default="plumb_bob",
              show_default=True, help="Distortion model for --board.")
@click.option("--refine-intrinsics", is_flag=True,
              help="--apriltag static mode: also refine focal lengths and principal point in BA.")
@click.option("--max-rms", type=LENGTH, default=3.0, show_default=True,
              help="--board intrinsics and --apriltag static mode: reject frames above this rms (px).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), help="Write the calibration to this file.")
@click.option("--format", "out_format", type=click.Choice(FORMATS), default="raydata", show_default=True)
@click.option("--report", type=click.Path(file_okay=False), help="Write a PNG report per camera into this folder.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
def calibrate(file, from_format, hand_cameras, use_apriltag, board, images, store, camera, recording, topic, stride,
              tags, intrinsics, poses, ee_pose_key, base_frame, ee_frame, mount, cols, rows, spacing, marker,
              dictionary, model, refine_intrinsics, max_rms, output, out_format, report, as_json) -> None:
    """Calibrate a camera: intrinsics from a board, or its pose from AprilTags (static, eye-to-hand, eye-in-hand);
    or, with --from FORMAT FILE, read a calibration file and convert it to another format (docs/calibrate.md).

    \b
    raydata calibrate --apriltag --images DIR --tags LAYOUT.yaml --intrinsics camera_info.yaml --json
    raydata calibrate --board circles --cols 10 --rows 10 --spacing 0.0254 --images DIR -o cam.yaml
    raydata calibrate --board circles ... --poses poses/ --intrinsics cam.yaml --mount eye-in-hand --json
    raydata calibrate --apriltag --recording run.mcap --topic /wrist/image_raw --tags board.yaml \\
        --base-frame base_link --ee-frame tool0 --json
    raydata calibrate --from droid calibration_info.json --hand-camera 19824535 -o cams.yaml
    """
    if from_format is not None or file is not None:
        if from_format is None or file is None:
            raise click.UsageError("FILE and --from FORMAT go together: raydata calibrate --from droid FILE")
        given = [name for name, v in (("--apriltag", use_apriltag), ("--board", board), ("--images", images),
                                      ("--store", store), ("--recording", recording), ("--tags", tags),
                                      ("--poses", poses), ("--report", report)) if v]
        if given:
            raise click.UsageError(f"--from reads a calibration file; it takes no {given[0]}")
        if hand_cameras and from_format != "droid":
            raise click.UsageError("--hand-camera applies to --from droid")
        _convert_file(file, from_format, hand_cameras, output, out_format, as_json)
        return
    if hand_cameras:
        raise click.UsageError("--hand-camera applies to --from droid")
    from raydata.calib.apriltag import load_tag_layout, target_observations
    from raydata.calib.boards import BoardSpec, board_observations, calibrate_intrinsics
    from raydata.calib.handeye import calibrate_eye_in_hand, calibrate_eye_to_hand, load_robot_poses
    from raydata.calib.images import check_image_sizes, load_image_folder, load_store_camera

    if use_apriltag == (board is not None):
        raise click.UsageError("choose one target: --apriltag (with --tags) or --board")
    if use_apriltag and tags is None:
        raise click.UsageError("--apriltag needs --tags LAYOUT.yaml")
    if board is not None and None in (cols, rows, spacing):
        raise click.UsageError("--board needs --cols, --rows and --spacing")
    if sum(x is not None for x in (images, store, recording)) != 1:
        raise click.UsageError("give exactly one of --images DIR, --store S --camera C or --recording PATH --topic T")
    if (recording is None) != (topic is None):
        raise click.UsageError("--recording and --topic go together")
    if (base_frame is None) != (ee_frame is None) or (ee_frame and recording is None):
        raise click.UsageError("--base-frame and --ee-frame go together, with --recording")
    if ee_frame and poses:
        raise click.UsageError("give robot poses by --poses or --base-frame/--ee-frame (TF), not both")
    if store is not None and not camera:
        raise click.UsageError("--store needs --camera")
    if ee_pose_key and store is None:
        raise click.UsageError("--ee-pose-key reads robot poses from --store; with --images use --poses")
    if ee_pose_key and poses:
        raise click.UsageError("give robot poses by --poses or --ee-pose-key, not both")
    robot_poses = bool(poses or ee_pose_key or ee_frame)
    mode = mount or ("eye-in-hand" if robot_poses else "static")
    if mode == "static" and robot_poses:
        raise click.UsageError("--mount static takes no robot poses (--poses, --ee-pose-key, --ee-frame); "
                               "with a tag on the gripper use --mount eye-to-hand")
    if mode != "static" and not robot_poses:
        raise click.UsageError(f"--mount {mode} needs --poses (robot base_from_ee per frame), --ee-pose-key with "
                               "--store, or --base-frame/--ee-frame with --recording")
    if refine_intrinsics and not (use_apriltag and mode == "static"):
        raise click.UsageError("--refine-intrinsics applies to --apriltag static mode only")
    rec = None
    if recording:
        rec = load_recording_camera(recording, topic, stride)
        frames = rec.frames
    else:
        frames = load_image_folder(images) if images else load_store_camera(store, camera, stride)
    world_from_ee = _store_ee_poses(store, ee_pose_key) if ee_pose_key else None
    name = camera or (Path(images).name if images else rec.camera if rec else "camera")
    spec = BoardSpec(board, cols, rows, spacing, marker, dictionary) if board is not None else None
    k_source = None

    if use_apriltag and mode == "static":
        from raydata.calib.static import calibrate_static_camera

        K, dist, k_source = _intrinsics(intrinsics, camera, rec, store)
        result = calibrate_static_camera(frames, load_tag_layout(tags), K, dist, camera=name,
                                         refine_intrinsics=refine_intrinsics, max_rms_px=max_rms)
    elif mode == "static":
        assert spec is not None  # no --apriltag: --board was checked above
        result = calibrate_intrinsics(frames, spec, model=model, camera=name, max_rms_px=max_rms)
    else:
        size = check_image_sizes(frames)
        if ee_frame:
            assert rec is not None  # --ee-frame was checked to come with --recording
            robot, no_tf = rec.base_from_ee(base_frame, ee_frame)
        elif poses:
            robot = load_robot_poses(poses)
            no_tf = {}
        else:
            assert world_from_ee is not None  # robot poses come from --poses, --ee-frame or --ee-pose-key
            robot = {f"frame {i}": T for i, T in enumerate(world_from_ee)}
            no_tf = {}
        K, dist, k_source = _intrinsics(intrinsics, camera, rec, store)
        if use_apriltag:
            obs, missing = target_observations(frames, load_tag_layout(tags))
        else:
            assert spec is not None
            obs, missing = board_observations(frames, spec)
        solve = calibrate_eye_in_hand if mode == "eye-in-hand" else calibrate_eye_to_hand
        result = solve(obs, robot, K, dist, size, camera=name)
        result.frames_rejected.update(missing)
        # A frame TF does not cover was rejected as "no robot pose": say why instead.
        result.frames_rejected.update({n: why for n, why in no_tf.items() if n in result.frames_rejected})

    inputs = {"images": images, "store": store, "recording": recording, "topic": topic, "tags": tags,
              "intrinsics": intrinsics, "poses": poses, "ee_pose_key": ee_pose_key, "base_frame": base_frame,
              "ee_frame": ee_frame, "board": board}
    if rec is not None and k_source:
        result.extra["intrinsics_source"] = k_source
    _finish(result, frames, store, camera, world_from_ee, output, out_format, report, as_json, inputs)


def _convert_file(path: Path, from_format: str, hand_cameras: tuple[str, ...], output: str | None, out_format: str,
                  as_json: bool) -> None:
    """``--from``: read ``path`` as ``from_format``, print its cameras, write them to ``output`` as ``out_format``."""
    from raydata.errors import CalibrationFileError

    # both readers refuse a FIFO or an oversized file themselves (check_input / read_small)
    if from_format == "droid":  # a .json of any name: detection knows DROID files by their suffix only
        try:
            cams = read_droid_calibration(path, hand_cameras)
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
        console_err.print(f"wrote {output} ({out_format}, {len(cams)} camera{'s' * (len(cams) != 1)})")
    if as_json:
        print_json({"file": str(path), "format": from_format, "cameras": {c.name: _camera_json(c) for c in cams}})
        return
    from rich.table import Table

    table = Table("camera", "size", "K (fx fy cx cy)", "distortion", "pose", "world frame",
                  title=f"{path} ({from_format})")
    for c in cams:
        k = "none" if c.K is None else " ".join(f"{v:.2f}" for v in (c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]))
        pose = ("cam_from_world (static)" if c.cam_from_world is not None
                else "cam_from_ee (wrist)" if c.cam_from_ee is not None else "none")
        table.add_row(c.name, f"{c.width}x{c.height}" if c.width and c.height else "-", k, c.distortion_model, pose,
                      str(c.extra.get("world_frame") or "-"))
    console.print(table)


def _name_other_format(path: Path, wanted: str) -> None:
    """Raise naming what ``path`` is when it is a calibration file of another format than ``wanted``
    (a ROS YAML handed to ``--from droid`` is not "unreadable JSON"); return when it is none of them."""
    from raydata.errors import CalibrationFileError

    if path.suffix.lower() == ".json":  # detection by content only: a .json is taken for DROID by its name
        return
    try:
        detected = detect_format(path)
    except CalibrationFileError:
        return
    if detected != wanted:
        raise CalibrationFileError(f"{path}: is a {detected} calibration file, not {wanted} (--from {wanted}); "
                                   f"use --from {detected}") from None


def _camera_json(c: CameraCalibration) -> dict:
    from raydata.jsonutil import plain

    return {"height": c.height, "width": c.width, "K": None if c.K is None else c.K.tolist(),
            "distortion": c.distortion.to_dict() if c.distortion else None,
            "cam_from_world": None if c.cam_from_world is None else c.cam_from_world.tolist(),
            "cam_from_ee": None if c.cam_from_ee is None else c.cam_from_ee.tolist(), "extra": plain(c.extra)}


def _store_intrinsics(store: str, camera: str) -> tuple[np.ndarray, Distortion | None, str]:
    """The K and lens model ``camera`` already has in ``store``; one K for every frame (a zooming
    camera's per-frame K cannot stand for the whole calibration)."""
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    reader = StoreReader(store)
    info = reader.cameras.get(camera)
    if info is None:
        raise CalibrationError(f"{store}: no camera {camera!r}; cameras are {sorted(reader.cameras)}")
    if not info.get("has_intrinsics"):
        raise CalibrationError(f"{store}: camera {camera} has no K; pass --intrinsics FILE (get one with "
                               "`raydata calibrate --board ...`)")
    K = np.asarray(reader.lowdim(fmt.camera_array(camera, "intrinsics")), dtype=np.float64).reshape(-1, 3, 3)
    if not np.allclose(K, K[0], rtol=1e-6, atol=1e-9):
        raise CalibrationError(f"{store}: camera {camera} has a K that changes over frames; pass --intrinsics FILE "
                               "with the one K to calibrate with")
    return K[0], Distortion.from_dict(info.get("distortion")), f"{store} camera {camera} (the store's K)"


def _store_ee_poses(store: str, key: str) -> np.ndarray:
    """``world_from_ee (N, 4, 4)`` of every store frame from state ``key`` (see :func:`poses_from_state`)."""
    from raydata.calib.handeye import poses_from_state
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    reader = StoreReader(store)
    if key not in reader.state_keys:
        raise CalibrationError(f"{store}: no state key {key!r} for the end-effector pose; state keys are "
                               f"{reader.state_keys}")
    return poses_from_state(reader.lowdim(fmt.state_array(key)), f"{store}: {fmt.state_array(key)}")


def _finish(result: CalibrationResult, frames, store, camera, world_from_ee, output, out_format, report, as_json,
            inputs) -> None:
    if report:
        from raydata.calib.report import write_report

        path = write_report(result, dict(frames), Path(report))
        console_err.print(f"report: {path}")
    if store:
        _write_store(result, store, camera, world_from_ee, inputs)
    if output:
        save_calibration_file(output, result.to_calibration(), format=out_format)
        console_err.print(f"wrote {output} ({out_format})")
    if as_json:
        print_json({"cameras": {result.camera: result.to_json()}})
    else:
        before = result.rms_before_refinement_px
        console_err.print(f"[bold]{escape(result.camera)}[/]: {escape(result.method)}, rms "
                          f"{result.reprojection_rms_px:.3f} px"
                          + (f" ({before:.3f} px before refinement)" if before is not None else "")
                          + f", frames used {len(result.frames_used)}, rejected {len(result.frames_rejected)}",
                          markup=True)


def _write_store(result: CalibrationResult, store: str, camera: str, world_from_ee: np.ndarray | None,
                 inputs: dict) -> None:
    from raydata.store import StoreReader, set_camera_geometry
    from raydata.store import format as fmt

    calibration = {
        "method": result.method, "reprojection_rms_px": result.reprojection_rms_px,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "inputs": {k: v for k, v in inputs.items() if v}, "frames_used": len(result.frames_used),
    }
    if result.cam_from_world is not None:
        pose = result.cam_from_world
    elif result.cam_from_ee is not None:
        # A wrist camera moves with the arm: cam_from_world(t) = cam_from_ee @ ee_from_world(t) for
        # every frame, which needs the store's own end-effector poses (a poses file covers only the
        # calibration views); refuse rather than guess.
        if world_from_ee is None:
            raise CalibrationError(f"{store}: writing an eye-in-hand result needs every frame's end-effector pose: "
                                   "give --ee-pose-key STATE_KEY, or save it with -o and apply cam_from_ee when "
                                   "converting")
        pose = result.cam_from_ee @ invert_transform(world_from_ee)
        calibration["cam_from_ee"] = result.cam_from_ee.tolist()
    else:
        pose = StoreReader(store).lowdim(fmt.camera_array(camera, "cam_from_world"))
        calibration["extrinsics"] = "unchanged"
    set_camera_geometry(store, camera, intrinsics=result.K, cam_from_world=pose, distortion=result.distortion,
                        calibration=calibration)
    console_err.print(f"wrote calibration of {camera} into {store} and recomputed its rays")


COMMANDS = [calibrate]
