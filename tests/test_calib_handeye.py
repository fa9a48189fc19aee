"""Modes 2 and 3 (hand-eye) on synthetic robot motions, the real ros-industrial wrist set, and bad motions."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from raydata.calib import HandEyeError
from raydata.calib.boards import BoardSpec, calibrate_intrinsics
from raydata.calib.handeye import calibrate_eye_in_hand, calibrate_eye_to_hand, check_motion, load_robot_poses
from raydata.calib.images import load_image_folder
from raydata.calib.result import FrameObservation
from raydata.geometry import Distortion, invert_transform, make_transform, project_points

K = np.array([[550.0, 0, 320], [0, 552, 240], [0, 0, 1]])
DIST = Distortion("plumb_bob", (0.02, -0.05, 0.001, -0.001, 0.0))
BOARD = BoardSpec("circles", 8, 6, 0.03).object_points()
BOARD = BOARD - BOARD.mean(axis=0) * [1, 1, 0]


def _rot(rotvec) -> np.ndarray:
    return Rotation.from_rotvec(rotvec).as_matrix()


def _views(n: int, rng, cam_from_target_of):
    poses, obs = {}, []
    for i in range(n):
        cam_from_target = make_transform(_rot(rng.normal(scale=0.35, size=3)) @ np.diag([1, -1, -1.0]),
                                         [rng.normal(scale=0.03), rng.normal(scale=0.03), 0.5 + rng.normal(scale=0.05)])
        base_from_ee = cam_from_target_of(cam_from_target)
        uv, _ = project_points(K, cam_from_target, BOARD, DIST)
        poses[f"{i}"] = base_from_ee
        obs.append(FrameObservation(f"{i}.png", uv + rng.normal(scale=0.2, size=uv.shape), BOARD,
                                    np.arange(len(BOARD))))
    return obs, poses


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(A[:3, :3] @ B[:3, :3].T).as_rotvec())))


def test_eye_in_hand_recovers_mount() -> None:
    rng = np.random.default_rng(0)
    cam_from_ee = make_transform(_rot([0.05, -0.1, -1.5]), [0.02, -0.06, 0.09])
    base_from_target = make_transform(_rot([np.pi, 0, 0.3]), [0.7, 0.05, 0.0])
    # base_from_ee = base_from_target @ target_from_cam @ cam_from_ee
    obs, poses = _views(12, rng, lambda c_t: base_from_target @ invert_transform(c_t) @ cam_from_ee)
    result = calibrate_eye_in_hand(obs, poses, K, DIST, (480, 640))
    assert np.linalg.norm(result.cam_from_ee[:3, 3] - cam_from_ee[:3, 3]) < 1e-3
    assert _angle_deg(result.cam_from_ee, cam_from_ee) < 0.1
    assert result.reprojection_rms_px < 0.35 and result.refinement.startswith("pycolmap")


def test_eye_to_hand_recovers_camera_in_base_without_knowing_the_tag_mount() -> None:
    rng = np.random.default_rng(1)
    cam_from_base = make_transform(_rot([2.2, 0.1, 0.3]), [0.1, 0.3, 1.1])
    ee_from_target = make_transform(_rot([0.0, 0.2, 0.1]), [0.0, 0.01, 0.08])
    # base_from_ee = base_from_cam @ cam_from_target @ target_from_ee
    obs, poses = _views(12, rng, lambda c_t: invert_transform(cam_from_base) @ c_t @ invert_transform(ee_from_target))
    result = calibrate_eye_to_hand(obs, poses, K, DIST, (480, 640))
    assert np.linalg.norm(result.cam_from_world[:3, 3] - cam_from_base[:3, 3]) < 1e-3
    assert _angle_deg(result.cam_from_world, cam_from_base) < 0.1
    np.testing.assert_allclose(np.asarray(result.extra["ee_from_target"])[:3, 3], ee_from_target[:3, 3], atol=2e-3)


def test_degenerate_motion_is_refused_with_the_spread() -> None:
    poses = np.stack([make_transform(_rot([0, 0, 0.3 * i]), [0.1 * i, 0, 0.5]) for i in range(10)])  # one axis only
    with pytest.raises(HandEyeError, match=r"second axis 0\.0 deg"):
        check_motion(poses)
    with pytest.raises(HandEyeError, match="at least 3 robot poses"):
        check_motion(poses[:2])
    with pytest.raises(HandEyeError, match="largest rotation 0.0 deg"):
        check_motion(np.stack([make_transform(np.eye(3), [0.1 * i, 0, 0]) for i in range(10)]))


@pytest.mark.corpus
def test_ros_industrial_wrist_camera_set(corpus_path: Callable[[str], Path]) -> None:
    root = corpus_path("handeye/ros-industrial_industrial_calibration/examples/data/test_set_10x10")
    intr = calibrate_intrinsics(load_image_folder(root / "images"), BoardSpec("circles", 10, 10, 0.0254))
    # Published (robot_cal_tools camera_intr_calibrated.yaml): fx 542.324, fy 543.515, cx 320.474, cy 226.039.
    # Measured here: 540.5, 541.9, 322.4, 225.5 with rms 0.20 px over 15 views.
    np.testing.assert_allclose(intr.K[[0, 1, 0, 1], [0, 1, 2, 2]], [542.324, 543.515, 320.474, 226.039], atol=3.0)
    assert intr.reprojection_rms_px < 0.3 and len(intr.frames_used) == 15
    result = calibrate_eye_in_hand(intr.observations, load_robot_poses(root / "poses"), intr.K,
                                   intr.distortion, (480, 640))
    # Measured: rms 4.0 px from calibrateHandEye, 1.05 px after bundle adjustment.
    assert result.reprojection_rms_px < 1.5 < result.rms_before_refinement_px
    ee_from_cam = invert_transform(result.cam_from_ee)
    # The dataset's own guess: camera rotated -90 deg about the wrist z axis.
    assert _angle_deg(ee_from_cam, make_transform(_rot([0, 0, -np.pi / 2]), [0, 0, 0])) < 3.0
