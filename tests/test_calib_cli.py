"""``raydata calibrate --board`` and ``--poses`` through the CLI: synthetic boards, the real ros-industrial set."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from calib_fixtures import (
    BOARDS,
    CAM_FROM_EE,
    CAM_FROM_WORLD,
    EE_FROM_TARGET,
    K_TRUE,
    SIZE,
    board_args,
    board_views,
    gripper_tag_views,
    intrinsics_file,
    pose_errors,
    write_images,
)
from click.testing import CliRunner

from raydata.calib.synthetic import board_texture, look_at, render_planar
from raydata.cli import main
from raydata.geometry import invert_transform, xyz_quat_from_transform

KEYS = ("K", "distortion_model", "distortion", "reprojection_rms_px", "frames_used", "frames_rejected")


def _run(*args: str) -> dict:
    res = CliRunner().invoke(main, ["calibrate", *args, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    (cam,) = out["cameras"].values()
    for key in KEYS:
        assert key in cam, key
    return cam


@pytest.mark.parametrize("kind", sorted(BOARDS))
def test_board_intrinsics_from_synthetic_views(tmp_path: Path, kind: str) -> None:
    spec, extra = BOARDS[kind]
    images = board_views(spec, 12, np.random.default_rng(1))
    cam = _run(*board_args(spec, extra), "--images", str(write_images(tmp_path / "views", images)))
    K = np.asarray(cam["K"])
    # Measured here (noise sigma 2 grey levels): focal lengths within 0.4 px (0.06 %), principal point
    # within 0.5 px, rms 0.01-0.05 px, |k1| < 0.002.
    np.testing.assert_allclose(K[[0, 1], [0, 1]], K_TRUE[[0, 1], [0, 1]], rtol=4e-3)
    np.testing.assert_allclose(K[[0, 1], [2, 2]], K_TRUE[[0, 1], [2, 2]], atol=1.5)
    assert cam["distortion_model"] == "plumb_bob" and len(cam["distortion"]) == 5 and abs(cam["distortion"][0]) < 0.03
    assert cam["frames_used"] == 12 and cam["frames_rejected"] == 0 and cam["reprojection_rms_px"] < 0.2
    assert "cam_from_world" not in cam and "cam_from_ee" not in cam


@pytest.mark.corpus
def test_ros_industrial_set_board_then_hand_eye(tmp_path: Path, corpus_path: Callable[[str], Path]) -> None:
    root = corpus_path("handeye/ros-industrial_industrial_calibration/examples/data/test_set_10x10")
    board = ["--board", "circles", "--cols", "10", "--rows", "10", "--spacing", "0.0254", "--images",
             str(root / "images")]
    intr = _run(*board, "-o", str(tmp_path / "cam.yaml"))
    # Published (robot_cal_tools camera_intr_calibrated.yaml): fx 542.324, fy 543.515, cx 320.474, cy 226.039.
    K = np.asarray(intr["K"])
    np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [542.324, 543.515, 320.474, 226.039], atol=3.0)
    assert intr["frames_used"] == 15 and intr["reprojection_rms_px"] < 0.3
    hand_eye = _run(*board, "--poses", str(root / "poses"), "--intrinsics", str(tmp_path / "cam.yaml"))
    assert hand_eye["method"] == "handeye-eye-in-hand"
    assert "cam_from_ee" in hand_eye and "cam_from_world" not in hand_eye
    # Measured: 4.0 px from calibrateHandEye, 1.05 px after bundle adjustment.
    assert hand_eye["reprojection_rms_px"] < 1.5 < hand_eye["rms_before_refinement_px"]
    assert hand_eye["frames_used"] == 15


def test_eye_in_hand_charuco_with_a_poses_folder(tmp_path: Path) -> None:
    spec, extra = BOARDS["charuco"]
    texture, size = board_texture(spec)
    rng = np.random.default_rng(2)
    (tmp_path / "poses").mkdir()
    images = []
    for i in range(12):
        azimuth, elevation = rng.uniform(-0.6, 0.6) - np.pi / 2, rng.uniform(np.radians(55), np.radians(75))
        eye = 0.55 * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                               np.sin(elevation)])
        cam_from_world = look_at(eye, rng.normal(scale=0.01, size=3), roll_rad=rng.uniform(-0.4, 0.4))
        images.append(render_planar(K_TRUE, SIZE, [(texture, cam_from_world, size)]))
        xyz, q = xyz_quat_from_transform(invert_transform(cam_from_world) @ CAM_FROM_EE)  # base_from_ee
        pose = dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), map(float, [*xyz, *q]), strict=True))
        (tmp_path / "poses" / f"{i}.yaml").write_text(yaml.safe_dump(pose))
    cam = _run(*board_args(spec, extra), "--images", str(write_images(tmp_path / "images", images)),
               "--poses", str(tmp_path / "poses"), "--intrinsics", str(intrinsics_file(tmp_path, K_TRUE)))
    got = np.asarray(cam["cam_from_ee"])
    assert cam["frames_used"] == 12 and cam["reprojection_rms_px"] < 0.1
    # Measured here: 0.24 mm, 0.02 deg (noise-free renders).
    assert np.linalg.norm(got[:3, 3] - CAM_FROM_EE[:3, 3]) < 1e-3
    assert pose_errors(invert_transform(got), invert_transform(CAM_FROM_EE))[1] < 0.1


def test_eye_to_hand_apriltag_with_a_poses_file(tmp_path: Path) -> None:
    images, base_from_ee = gripper_tag_views(12, np.random.default_rng(3), noise_std=3.0)
    poses = {f"{i}.png": T.tolist() for i, T in enumerate(base_from_ee)}
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    (tmp_path / "tag.yaml").write_text("family: tag36h11\ntags: {3: {size: 0.06}}\n")
    cam = _run("--apriltag", "--mount", "eye-to-hand", "--images", str(write_images(tmp_path / "images", images)),
               "--tags", str(tmp_path / "tag.yaml"), "--poses", str(tmp_path / "poses.json"),
               "--intrinsics", str(intrinsics_file(tmp_path)))
    assert cam["method"] == "handeye-eye-to-hand" and cam["frames_used"] == 12 and cam["frames_rejected"] == 0
    mm, deg = pose_errors(np.asarray(cam["cam_from_world"]), CAM_FROM_WORLD)
    # Measured here with noise sigma 3 grey levels: 0.02 mm, 0.003 deg; the bound is the issue's.
    assert mm < 1.0 and deg < 0.1, (mm, deg)
    np.testing.assert_allclose(np.asarray(cam["ee_from_target"])[:3, 3], EE_FROM_TARGET[:3, 3], atol=3e-3)


@pytest.mark.parametrize("args,message", [
    (["--apriltag", "--board", "circles"], "choose one target"),
    (["--apriltag"], "--apriltag needs --tags"),
    (["--board", "circles", "--cols", "7"], "--board needs --cols, --rows and --spacing"),
    (["--board", "circles", "--cols", "7", "--rows", "5", "--spacing", "0.04", "--mount", "static", "--poses", "P"],
     "--mount static takes no robot poses"),
    (["--board", "circles", "--cols", "7", "--rows", "5", "--spacing", "0.04", "--mount", "eye-to-hand"],
     "--mount eye-to-hand needs --poses"),
    (["--board", "circles", "--cols", "7", "--rows", "5", "--spacing", "0.04", "--refine-intrinsics"],
     "--refine-intrinsics applies to --apriltag static mode only"),
])
def test_bad_flag_combinations_are_one_usage_error_each(tmp_path: Path, args: list[str], message: str) -> None:
    (tmp_path / "P").mkdir()
    args = [str(tmp_path / a) if a == "P" else a for a in args]
    res = CliRunner().invoke(main, ["calibrate", "--images", str(tmp_path), *args])
    assert res.exit_code == 2 and message in " ".join(res.output.split()), res.output


@pytest.mark.parametrize("change, says", [
    ({"cols": 5, "rows": 7}, "shows a 7x5 charuco board: swap --cols 5 and --rows 7"),
    ({"dictionary": "DICT_4X4_50"}, "DICT_5X5_50 markers (also read as DICT_5X5_100"),
    ({"cols": 8}, "DICT_5X5_100 markers (ids [0, 1"),
])
def test_charuco_not_detected_says_what_was_found(tmp_path, change, says):
    """Rows and columns swapped, the wrong dictionary or a wrong size: the error says what the images show."""
    import dataclasses

    spec, extra = BOARDS["charuco"]
    images = board_views(spec, 2, np.random.default_rng(0))
    wrong = dataclasses.replace(spec, **{k: v for k, v in change.items() if k != "dictionary"})
    args = board_args(wrong, extra) + ["--dictionary", change.get("dictionary", spec.dictionary)]
    result = CliRunner().invoke(main, ["calibrate", *args, "--images", str(write_images(tmp_path / "views", images))])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "no " in result.output and says in result.output, result.output


def test_without_pycolmap_boards_calibrate_and_bundle_adjustment_names_the_extra(tmp_path, monkeypatch):
    """pycolmap is the [calib] extra: only bundle adjustment needs it, and its absence is one line."""
    import sys

    from calib_fixtures import LAYOUT, K, layout_file

    from raydata.calib.synthetic import render_tags

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # what an install without the extra sees
    spec, extra = BOARDS["checkerboard"]
    images = board_views(spec, 6, np.random.default_rng(0))
    result = CliRunner().invoke(main, ["calibrate", *board_args(spec, extra), "--images",
                                       str(write_images(tmp_path / "views", images)), "--json"])
    assert result.exit_code == 0, result.output
    tags = write_images(tmp_path / "tags", [render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD)])
    result = CliRunner().invoke(main, ["calibrate", "--apriltag", "--images", str(tags), "--tags",
                                       str(layout_file(tmp_path)), "--intrinsics", str(intrinsics_file(tmp_path))])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "pip install '.[calib]'" in result.output and "pycolmap" in result.output
