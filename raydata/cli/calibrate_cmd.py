"""``raydata calibrate``: AprilTag (static, eye-to-hand, eye-in-hand) and board calibration, and
``--from FORMAT FILE``: a calibration file read (DROID ``calibration_info.json``, ROS, Kalibr, ...),
shown and written in another format."""

from __future__ import annotations

from pathlib import Path

import click
from rich.markup import escape

from raydata.calib.workflow import (
    CalibrationRequest,
    CalibrationRequestError,
    convert_calibration_file,
    run_calibration,
)
from raydata.calibration_files import FORMATS, CameraCalibration
from raydata.cli.common import LENGTH, POSITIVE, console, console_err, print_json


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
        cams = convert_calibration_file(file, from_format, hand_cameras, output, out_format, say=console_err.print)
        _show_cameras(file, from_format, cams, as_json)
        return
    if hand_cameras:
        raise click.UsageError("--hand-camera applies to --from droid")
    try:
        request = CalibrationRequest(
            use_apriltag=use_apriltag, board=board, images=images, store=store, camera=camera, recording=recording,
            topic=topic, stride=stride, tags=tags, intrinsics=intrinsics, poses=poses, ee_pose_key=ee_pose_key,
            base_frame=base_frame, ee_frame=ee_frame, mount=mount, cols=cols, rows=rows, spacing=spacing,
            marker=marker, dictionary=dictionary, model=model, refine_intrinsics=refine_intrinsics,
            max_rms=max_rms, output=output, out_format=out_format, report=report)
    except CalibrationRequestError as exc:
        raise click.UsageError(str(exc)) from None
    result = run_calibration(request, say=console_err.print).result
    if as_json:
        print_json({"cameras": {result.camera: result.to_json()}})
    else:
        before = result.rms_before_refinement_px
        console_err.print(f"[bold]{escape(result.camera)}[/]: {escape(result.method)}, rms "
                          f"{result.reprojection_rms_px:.3f} px"
                          + (f" ({before:.3f} px before refinement)" if before is not None else "")
                          + f", frames used {len(result.frames_used)}, rejected {len(result.frames_rejected)}",
                          markup=True)


def _show_cameras(path: Path, from_format: str, cams: list[CameraCalibration], as_json: bool) -> None:
    """``--from``: print the cameras read from ``path`` (a table, or JSON with ``--json``)."""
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


def _camera_json(c: CameraCalibration) -> dict:
    from raydata.jsonutil import plain

    return {"height": c.height, "width": c.width, "K": None if c.K is None else c.K.tolist(),
            "distortion": c.distortion.to_dict() if c.distortion else None,
            "cam_from_world": None if c.cam_from_world is None else c.cam_from_world.tolist(),
            "cam_from_ee": None if c.cam_from_ee is None else c.cam_from_ee.tolist(), "extra": plain(c.extra)}


COMMANDS = [calibrate]
