"""``raydata calibrate --board`` and ``--poses`` through the CLI: synthetic boards, the real ros-industrial set."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from raydata.calib.boards import BoardSpec
from raydata.calib.synthetic import board_texture, look_at, render_planar, tag_texture
from raydata.cli import main
from raydata.geometry import invert_transform, make_transform, xyz_quat_from_transform
from tests.conftest import corpus_path
from tests.test_calib_store import CAM_FROM_WORLD, SIZE, _intrinsics_file, _pose_errors

KEYS = ("K", "distortion_model", "distortion", "reprojection_rms_px", "frames_used", "frames_rejected")
K_TRUE = np.array([[610.0, 0, 322.0], [0, 606.0, 236.5], [0, 0, 1]])
BOARDS = {
    "checkerboard": (BoardSpec("checkerboard", 9, 6, 0.03), []),
    "circles": (BoardSpec("circles", 7, 5, 0.04), []),
    "charuco": (BoardSpec("charuco", 7, 5, 0.04, marker=0.03), ["--marker", "0.03"]),
}


def _run(*args: str) -> dict:
    res = CliRunner().invoke(main, ["calibrate", *args, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    (cam,) = out["cameras"].values()
    for key in KEYS:
        assert key in cam, key
    return cam


def _write_images(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir()
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"{i}.png"), image)
    return folder


def _board_args(spec: BoardSpec, extra: list[str]) -> list[str]:
    return ["--board", spec.kind, "--cols", str(spec.cols), "--rows", str(spec.rows), "--spacing", str(spec.spacing), *extra]


@pytest.mark.parametrize("kind", sorted(BOARDS))
def test_board_intrinsics_from_synthetic_views(tmp_path: Path, kind: str) -> None:
    spec, extra = BOARDS[kind]
    texture, size = board_texture(spec)
    rng = np.random.default_rng(1)
    images = []
    for _ in range(12):
        # Board facing the camera, tilted up to ~35 degrees, filling a third to a half of the view.
        R = Rotation.from_rotvec(np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.3, 0.3)]).as_matrix() @ np.diag([1, -1, -1.0])
        cam_from_board = make_transform(R, [rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.5, 0.65)])
        images.append(render_planar(K_TRUE, SIZE, [(texture, cam_from_board, size)], noise_std=2.0, rng=rng))
    cam = _run(*_board_args(spec, extra), "--images", str(_write_images(tmp_path / "views", images)))
    K = np.asarray(cam["K"])
    # Measured here (noise sigma 2 grey levels): focal lengths within 0.4 px (0.06 %), principal point
    # within 0.5 px, rms 0.01-0.05 px, |k1| < 0.002.
    np.testing.assert_allclose(K[[0, 1], [0, 1]], K_TRUE[[0, 1], [0, 1]], rtol=4e-3)
    np.testing.assert_allclose(K[[0, 1], [2, 2]], K_TRUE[[0, 1], [2, 2]], atol=1.5)
    assert cam["distortion_model"] == "plumb_bob" and len(cam["distortion"]) == 5 and abs(cam["distortion"][0]) < 0.03
    assert cam["frames_used"] == 12 and cam["frames_rejected"] == 0 and cam["reprojection_rms_px"] < 0.2
    assert "cam_from_world" not in cam and "cam_from_ee" not in cam


@pytest.mark.corpus
def test_ros_industrial_set_board_then_hand_eye(tmp_path: Path) -> None:
    root = corpus_path("handeye/ros-industrial_industrial_calibration/examples/data/test_set_10x10")
    board = ["--board", "circles", "--cols", "10", "--rows", "10", "--spacing", "0.0254", "--images", str(root / "images")]
    intr = _run(*board, "-o", str(tmp_path / "cam.yaml"))
    # Published (robot_cal_tools camera_intr_calibrated.yaml): fx 542.324, fy 543.515, cx 320.474, cy 226.039.
    K = np.asarray(intr["K"])
    np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [542.324, 543.515, 320.474, 226.039], atol=3.0)
    assert intr["frames_used"] == 15 and intr["reprojection_rms_px"] < 0.3
    hand_eye = _run(*board, "--poses", str(root / "poses"), "--intrinsics", str(tmp_path / "cam.yaml"))
    assert hand_eye["method"] == "handeye-eye-in-hand" and "cam_from_ee" in hand_eye and "cam_from_world" not in hand_eye
    # Measured: 4.0 px from calibrateHandEye, 1.05 px after bundle adjustment.
    assert hand_eye["reprojection_rms_px"] < 1.5 < hand_eye["rms_before_refinement_px"]
    assert hand_eye["frames_used"] == 15


def test_eye_in_hand_charuco_with_a_poses_folder(tmp_path: Path) -> None:
    spec, extra = BOARDS["charuco"]
    texture, size = board_texture(spec)
    rng = np.random.default_rng(2)
    cam_from_ee = make_transform(Rotation.from_rotvec([0.05, -0.1, -1.5]).as_matrix(), [0.02, -0.06, 0.09])
    (tmp_path / "poses").mkdir()
    images = []
    for i in range(12):
        azimuth, elevation = rng.uniform(-0.6, 0.6) - np.pi / 2, rng.uniform(np.radians(55), np.radians(75))
        eye = 0.55 * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        cam_from_world = look_at(eye, rng.normal(scale=0.01, size=3), roll_rad=rng.uniform(-0.4, 0.4))
        images.append(render_planar(K_TRUE, SIZE, [(texture, cam_from_world, size)]))
        xyz, q = xyz_quat_from_transform(invert_transform(cam_from_world) @ cam_from_ee)  # base_from_ee
        (tmp_path / "poses" / f"{i}.yaml").write_text(yaml.safe_dump(dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"),
                                                                               map(float, [*xyz, *q])))))
    intr = tmp_path / "cam.yaml"
    intr.write_text(yaml.safe_dump({"image_width": SIZE[1], "image_height": SIZE[0], "camera_matrix": {
        "rows": 3, "cols": 3, "data": K_TRUE.ravel().tolist()}, "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}))
    cam = _run(*_board_args(spec, extra), "--images", str(_write_images(tmp_path / "images", images)),
               "--poses", str(tmp_path / "poses"), "--intrinsics", str(intr))
    got = np.asarray(cam["cam_from_ee"])
    assert cam["frames_used"] == 12 and cam["reprojection_rms_px"] < 0.1
    # Measured here: 0.24 mm, 0.02 deg (noise-free renders).
    assert np.linalg.norm(got[:3, 3] - cam_from_ee[:3, 3]) < 1e-3
    assert _pose_errors(invert_transform(got), invert_transform(cam_from_ee))[1] < 0.1


def test_eye_to_hand_apriltag_with_a_poses_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    ee_from_target = make_transform(Rotation.from_rotvec([0.0, 0.2, 0.1]).as_matrix(), [0.0, 0.01, 0.08])
    images, poses = [], {}
    for i in range(12):
        cam_from_target = make_transform(Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix() @ np.diag([1, -1, -1.0]),
                                         [rng.normal(scale=0.04), rng.normal(scale=0.03), 0.4 + rng.normal(scale=0.04)])
        images.append(render_planar(np.array([[600.0, 0, 319.5], [0, 600, 239.5], [0, 0, 1]]), SIZE,
                                    [(tag_texture("tag36h11", 3)[0], cam_from_target, 0.06)], noise_std=3.0, rng=rng))
        poses[f"{i}.png"] = (invert_transform(CAM_FROM_WORLD) @ cam_from_target @ invert_transform(ee_from_target)).tolist()
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    (tmp_path / "tag.yaml").write_text("family: tag36h11\ntags: {3: {size: 0.06}}\n")
    cam = _run("--apriltag", "--mount", "eye-to-hand", "--images", str(_write_images(tmp_path / "images", images)),
               "--tags", str(tmp_path / "tag.yaml"), "--poses", str(tmp_path / "poses.json"),
               "--intrinsics", str(_intrinsics_file(tmp_path)))
    assert cam["method"] == "handeye-eye-to-hand" and cam["frames_used"] == 12 and cam["frames_rejected"] == 0
    mm, deg = _pose_errors(np.asarray(cam["cam_from_world"]), CAM_FROM_WORLD)
    # Measured here with noise sigma 3 grey levels: 0.02 mm, 0.003 deg; the bound is the issue's.
    assert mm < 1.0 and deg < 0.1, (mm, deg)
    np.testing.assert_allclose(np.asarray(cam["ee_from_target"])[:3, 3], ee_from_target[:3, 3], atol=3e-3)
