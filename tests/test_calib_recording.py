"""``raydata calibrate --recording R --topic T``: calibration views, camera_info and robot TF from a recording.

Recordings are written by the formats' own libraries (tests/ros_fixtures.py writers: mcap_ros2,
rosbags ROS 1 bag, rosbags ROS 2 bag) and hold synthetic AprilTag / board renders at known poses as
PNG CompressedImage messages, a camera_info topic, and TF of an arm whose wrist camera pose is known
at every image stamp (images fall between TF samples, so TF must be interpolated).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from calib_fixtures import (
    BOARDS,
    CAM_FROM_EE,
    CAM_FROM_WORLD,
    EE_FROM_TARGET,
    K_TRUE,
    LAYOUT,
    SIZE,
    K,
    board_args,
    board_views,
    gripper_tag_views,
    intrinsics_file,
    layout_file,
    pose_errors,
    rgb,
)
from click.testing import CliRunner
from ros_fixtures import WRITERS, Event
from scipy.spatial.transform import Rotation, Slerp

from raydata.calib.synthetic import look_at, render_tags
from raydata.cli import main
from raydata.geometry import invert_transform, make_transform

T0 = 1_700_000_000_000_000_000
SUFFIX = {"ros2_mcap": ".mcap", "ros1_bag": ".bag", "ros2_bag_sqlite3": "", "ros2_bag_mcap": ""}
FRONT, WRIST = "/front/image/compressed", "/wrist/image_raw/compressed"
FLANGE_FROM_TOOL = make_transform(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix(), [0.0, 0.0, 0.05])
SEGMENT_NS, TF_STEP_NS, IMAGE_DELAY_NS = 500_000_000, 50_000_000, 125_000_000


def _image(topic: str, t: int, gray: np.ndarray) -> Event:
    return Event(topic, "png", t, {"frame_id": topic.split("/")[1] + "_optical", "stamp": t, "rgb": rgb(gray)})


def _info(topic: str, t: int, K_info: np.ndarray = K, hw: tuple[int, int] = SIZE) -> Event:
    return Event(topic, "info", t, {"frame_id": topic.split("/")[1] + "_optical", "K": K_info,
                                    "D": ("plumb_bob", [0.0] * 5), "hw": hw})


def _write(tmp_path: Path, fmt: str, events: list[Event]) -> str:
    events = sorted(events, key=lambda e: e.t_ns)
    return str(WRITERS[fmt](tmp_path / f"rec{SUFFIX[fmt]}", events))


def _static_events(n: int, *, camera_info: bool = True, K_info: np.ndarray = K) -> list[Event]:
    rng = np.random.default_rng(0)
    ev = [_image(FRONT, T0 + i * 100_000_000, render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD, noise_std=2.0, rng=rng))
          for i in range(n)]
    return ev + ([_info("/front/camera_info", T0, K_info)] if camera_info else [])


def _invoke(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, ["calibrate", *args])
    return res.exit_code, res.stdout, res.stderr


def _json(stdout: str) -> dict:
    (cam,) = json.loads(stdout)["cameras"].values()
    return cam


@pytest.mark.parametrize("fmt", ["ros2_mcap", "ros1_bag", "ros2_bag_sqlite3"])
def test_static_camera_from_a_recording_topic_with_its_camera_info(tmp_path: Path, fmt: str) -> None:
    rec = _write(tmp_path, fmt, _static_events(4))
    code, out, err = _invoke("--apriltag", "--recording", rec, "--topic", FRONT, "--stride", "2",
                             "--tags", str(layout_file(tmp_path)), "--json")
    assert code == 0, err
    assert "intrinsics: camera_info /front/camera_info" in err
    cam = _json(out)
    assert cam["camera"] == "front" and cam["method"] == "apriltag-static"
    assert cam["frames_used"] == 2 and sorted(cam["per_frame_rms_px"]) == ["image 0", "image 2"]  # --stride 2
    assert cam["intrinsics_source"].startswith("camera_info /front/camera_info")
    np.testing.assert_allclose(cam["K"], K)
    mm, deg = pose_errors(np.asarray(cam["cam_from_world"]), CAM_FROM_WORLD)
    assert mm < 1.0 and deg < 0.1, (mm, deg)  # the issue's bound; the store test measures 0.29 mm, 0.026 deg


def test_intrinsics_file_overrides_the_recordings_camera_info(tmp_path: Path) -> None:
    wrong = K.copy()
    wrong[0, 0] = wrong[1, 1] = 650.0
    rec = _write(tmp_path, "ros2_mcap", _static_events(1, K_info=wrong))
    intr = intrinsics_file(tmp_path)
    code, out, err = _invoke("--apriltag", "--recording", rec, "--topic", FRONT, "--tags", str(layout_file(tmp_path)),
                             "--intrinsics", str(intr), "--json")
    assert code == 0, err
    assert f"intrinsics: {intr} (--intrinsics" in err
    cam = _json(out)
    assert cam["intrinsics_source"] == str(intr)
    np.testing.assert_allclose(cam["K"], K)
    assert pose_errors(np.asarray(cam["cam_from_world"]), CAM_FROM_WORLD)[0] < 1.0


def _wrist_scene(n_views: int = 12) -> tuple[list[Event], dict[str, np.ndarray]]:
    """A wrist camera over LAYOUT; the arm moves between waypoints at constant rate (lerp + slerp).

    TF: ``base_link -> flange`` on /tf every 50 ms (segment ends fall on samples, so interpolating
    TF reproduces the motion exactly), ``flange -> tool0`` on /tf_static. Image ``i`` is taken
    125 ms after waypoint ``i``, between TF samples; the last image is after TF ends.
    Returns the events and each image's true ``cam_from_world``.
    """
    rng = np.random.default_rng(4)
    base_from_flange = []
    for _ in range(n_views):
        azimuth, elevation = rng.uniform(-0.6, 0.6) - np.pi / 2, rng.uniform(np.radians(55), np.radians(75))
        eye = np.array([0.1, 0.1, 0.0]) + 0.5 * np.array([np.cos(azimuth) * np.cos(elevation),
                                                          np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        cam_from_world = look_at(eye, np.array([0.1, 0.1, 0.0]) + rng.normal(scale=0.01, size=3),
                                 roll_rad=rng.uniform(-0.4, 0.4))
        base_from_flange.append(invert_transform(cam_from_world) @ CAM_FROM_EE @ invert_transform(FLANGE_FROM_TOOL))
    waypoints = np.stack(base_from_flange)
    times = np.arange(n_views) * SEGMENT_NS
    slerp = Slerp(times, Rotation.from_matrix(waypoints[:, :3, :3]))

    def flange_at(t: np.ndarray) -> np.ndarray:
        xyz = np.stack([np.interp(t, times, waypoints[:, k, 3]) for k in range(3)], axis=-1)
        return make_transform(slerp(np.clip(t, times[0], times[-1])).as_matrix(), xyz)

    tf_t = np.arange(0, times[-1] + 1, TF_STEP_NS)
    ev = [Event("/tf", "tf", T0 + int(t), {"transforms": [("base_link", "flange", T0 + int(t), T)]})
          for t, T in zip(tf_t, flange_at(tf_t), strict=True)]
    ev.append(Event("/tf_static", "tf", T0, {"transforms": [("flange", "tool0", T0, FLANGE_FROM_TOOL),
                                                             ("map", "table", T0, np.eye(4))]}))
    truth = {}
    image_t = times + IMAGE_DELAY_NS
    for i, (t, flange) in enumerate(zip(image_t, flange_at(image_t), strict=True)):
        cam_from_world = CAM_FROM_EE @ invert_transform(flange @ FLANGE_FROM_TOOL)
        truth[f"image {i}"] = cam_from_world
        ev.append(_image(WRIST, T0 + int(t), render_tags(K, SIZE, LAYOUT, cam_from_world)))
    ev.append(_info("/wrist/camera_info", T0))
    return ev, truth


def test_eye_in_hand_with_robot_poses_from_recorded_tf(tmp_path: Path) -> None:
    events, _ = _wrist_scene()
    rec = _write(tmp_path, "ros1_bag", events)  # ROS 1: /tf as tf/tfMessage
    code, out, err = _invoke("--apriltag", "--recording", rec, "--topic", WRIST, "--tags", str(layout_file(tmp_path)),
                             "--base-frame", "base_link", "--ee-frame", "tool0", "--json")
    assert code == 0, err
    cam = _json(out)
    assert cam["camera"] == "wrist" and cam["method"] == "handeye-eye-in-hand" and "cam_from_world" not in cam
    # The last image is 125 ms after the last TF sample: no pose rather than an extrapolated one.
    assert cam["frames_used"] == 11 and cam["rejected"] == {"image 11": f"TF base_link -> tool0 not recorded at "
                                                                        f"t = {T0 + 11 * SEGMENT_NS + IMAGE_DELAY_NS} "
                                                                        "ns"}
    got = np.asarray(cam["cam_from_ee"])
    mm = np.linalg.norm(got[:3, 3] - CAM_FROM_EE[:3, 3]) * 1000
    deg = pose_errors(invert_transform(got), invert_transform(CAM_FROM_EE))[1]
    assert mm < 1.0 and deg < 0.1, (mm, deg)  # the issue's bound (noise-free renders)
    assert cam["reprojection_rms_px"] < 0.1


def test_eye_to_hand_with_a_tag_on_the_gripper_and_tf_poses(tmp_path: Path) -> None:
    """The arm stops for each view (two equal TF samples around the image), as in a scripted calibration."""
    images, base_from_ee = gripper_tag_views(12, np.random.default_rng(3), noise_std=3.0)
    events = [_info("/front/camera_info", T0)]
    for i, (gray, T) in enumerate(zip(images, base_from_ee, strict=True)):
        t = T0 + i * SEGMENT_NS
        events += [Event("/tf", "tf", t + dt, {"transforms": [("base_link", "tool0", t + dt, T)]})
                   for dt in (-20_000_000, 20_000_000)]
        events.append(_image(FRONT, t, gray))
    rec = _write(tmp_path, "ros2_bag_sqlite3", events)
    (tmp_path / "tag.yaml").write_text("family: tag36h11\ntags: {3: {size: 0.06}}\n")
    code, out, err = _invoke("--apriltag", "--mount", "eye-to-hand", "--recording", rec, "--topic", FRONT,
                             "--tags", str(tmp_path / "tag.yaml"), "--base-frame", "base_link", "--ee-frame", "tool0",
                             "--json")
    assert code == 0, err
    cam = _json(out)
    assert cam["method"] == "handeye-eye-to-hand" and cam["frames_used"] == 12 and cam["frames_rejected"] == 0
    mm, deg = pose_errors(np.asarray(cam["cam_from_world"]), CAM_FROM_WORLD)
    assert mm < 1.0 and deg < 0.1, (mm, deg)
    np.testing.assert_allclose(np.asarray(cam["ee_from_target"])[:3, 3], EE_FROM_TARGET[:3, 3], atol=3e-3)


def test_board_intrinsics_from_a_recording_topic(tmp_path: Path) -> None:
    spec, extra = BOARDS["checkerboard"]
    events = [_image(FRONT, T0 + i * 100_000_000,
                     gray) for i, gray in enumerate(board_views(spec, 10, np.random.default_rng(1)))]
    rec = _write(tmp_path, "ros2_bag_mcap", events)
    code, out, err = _invoke(*board_args(spec, extra), "--recording", rec, "--topic", FRONT, "--json")
    assert code == 0, err
    cam = _json(out)
    Kc = np.asarray(cam["K"])
    # Same bounds as the folder-of-images board test (tests/test_calib_cli.py).
    np.testing.assert_allclose(Kc[[0, 1], [0, 1]], K_TRUE[[0, 1], [0, 1]], rtol=4e-3)
    np.testing.assert_allclose(Kc[[0, 1], [2, 2]], K_TRUE[[0, 1], [2, 2]], atol=1.5)
    assert cam["frames_used"] == 10 and cam["reprojection_rms_px"] < 0.2 and "intrinsics_source" not in cam


@pytest.mark.parametrize("case", ["topic missing", "not an image topic", "no camera_info", "camera_info size",
                                  "no TF path", "no TF frame", "no TF at all"])
def test_bad_recording_input_gives_one_clear_error(tmp_path: Path, case: str) -> None:
    layout = str(layout_file(tmp_path))
    static = ["--apriltag", "--tags", layout, "--topic", FRONT]
    if case in ("topic missing", "not an image topic", "no camera_info", "camera_info size"):
        events = _static_events(1, camera_info=case != "no camera_info")
        if case == "camera_info size":
            events[-1] = _info("/front/camera_info", T0, hw=(240, 320))
        args = static
        if case == "topic missing":
            args = ["--apriltag", "--tags", layout, "--topic", "/cam/image_raw"]
        elif case == "not an image topic":
            args = ["--apriltag", "--tags", layout, "--topic", "/front/camera_info"]
    else:
        events = [e for e in _wrist_scene(3)[0] if case != "no TF at all" or e.kind != "tf"]
        frames = {"no TF path": ("map", "tool0"),
                  "no TF frame": ("base_link", "gripper")}.get(case, ("base_link", "tool0"))
        args = ["--apriltag", "--tags", layout, "--topic", WRIST, "--base-frame", frames[0], "--ee-frame", frames[1]]
    rec = _write(tmp_path, "ros2_mcap", events)
    code, out, err = _invoke("--recording", rec, *args, "--json")
    assert code == 1 and out == "", (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    message = " ".join(err.split())
    expected = {
        "topic missing": f"topic /cam/image_raw is not in the recording; image topics: {FRONT}",
        "not an image topic": "topic /front/camera_info has type sensor_msgs/msg/CameraInfo, not an image; image "
                              f"topics: {FRONT}",
        "no camera_info": f"no camera_info topic for {FRONT}",
        "camera_info size": f"camera_info is for 320x240 images but {FRONT} images are 640x480",
        "no TF path": "TF has no path from 'tool0' (tree root 'base_link') to 'map' (tree root 'map')",
        "no TF frame": "TF has no frame 'gripper'",
        "no TF at all": "no TF (/tf, /tf_static) for the robot poses base_link -> tool0",
    }[case]
    assert expected in message and rec in message, message
