"""Modes 2 and 3: hand-eye calibration from target views and robot poses, refined by pycolmap BA.

* eye-in-hand (wrist camera, fixed target): ``cv2.calibrateHandEye`` gives ``ee_from_cam``; the
  target's pose in the base follows; bundle adjustment then refines ``cam_from_ee`` with the target
  points in the base frame (rig = end effector, known ``ee_from_base`` per frame).
* eye-to-hand (static camera, target on the gripper): ``cv2.calibrateRobotWorldHandEye`` with the
  roles renamed (OpenCV's "camera" is our target, its "world" our camera) gives ``cam_from_base``
  and ``ee_from_target`` at once, so where the tag sits on the gripper need not be known; bundle
  adjustment refines ``cam_from_base`` with the target points in the end-effector frame.

Robot poses are ``base_from_ee`` (the end effector's pose in the robot base), as ROS TF and the
industrial_calibration pose files give them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from raydata.calib.errors import CalibrationError, CalibrationFileError, HandEyeError
from raydata.calib.pnp import rms_px, solve_pose
from raydata.calib.refine import BundleAdjustOptions, bundle_adjust, reproject, stack_observations
from raydata.calib.result import CalibrationResult, FrameObservation
from raydata.geometry import (
    Distortion,
    GeometryError,
    invert_transform,
    make_transform,
    transform_from_xyz_quat,
    validate_transform,
)

__all__ = ["calibrate_eye_in_hand", "calibrate_eye_to_hand", "check_motion", "load_robot_poses", "poses_from_state"]

MIN_POSES = 3


def _pose_from_any(value: object, where: str) -> np.ndarray:
    try:
        if isinstance(value, dict):
            if "x" in value:
                return transform_from_xyz_quat(np.array([value["x"], value["y"], value["z"]], float),
                                               np.array([value["qx"], value["qy"], value["qz"], value["qw"]], float))
            if "position" in value:
                p, q = value["position"], value["orientation"]
                return transform_from_xyz_quat(np.array([p["x"], p["y"], p["z"]], float),
                                               np.array([q["x"], q["y"], q["z"], q["w"]], float))
            if "base_from_ee" in value:
                return _pose_from_any(value["base_from_ee"], where)
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape == (4, 4):
            return arr
        if arr.shape == (7,):
            return transform_from_xyz_quat(arr[:3], arr[3:])
    except (KeyError, TypeError, ValueError, GeometryError) as exc:
        raise CalibrationFileError(f"{where}: cannot read a pose ({exc})") from None
    raise CalibrationFileError(f"{where}: a pose is {{x, y, z, qx, qy, qz, qw}}, {{position, orientation}}, "
                               "[x, y, z, qx, qy, qz, qw] or a 4x4 base_from_ee matrix")


def load_robot_poses(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """``{frame stem: base_from_ee}`` from a folder of per-frame YAML files (``poses/N.yaml``, matching
    ``images/N.png``) or one YAML/JSON file mapping frame names (or a list, in frame order) to poses."""
    root = Path(path)
    if root.is_dir():
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in (".yaml", ".yml", ".json"))
        if not files:
            raise CalibrationFileError(f"{root}: no pose files (*.yaml, *.json)")
        return {p.stem: _pose_from_any(yaml.safe_load(p.read_text()), str(p)) for p in files}
    if not root.is_file():
        raise CalibrationFileError(f"{root}: no such poses file or folder")
    data = json.loads(root.read_text()) if root.suffix == ".json" else yaml.safe_load(root.read_text())
    if isinstance(data, dict) and "poses" in data:
        data = data["poses"]
    if isinstance(data, list):
        return {str(i): _pose_from_any(v, f"{root}[{i}]") for i, v in enumerate(data)}
    if isinstance(data, dict):
        return {Path(str(k)).stem: _pose_from_any(v, f"{root}:{k}") for k, v in data.items()}
    raise CalibrationFileError(f"{root}: expected a mapping or list of poses")


def poses_from_state(values: np.ndarray, where: str) -> np.ndarray:
    """``world_from_ee (N, 4, 4)`` from a store state array, in metres.

    Accepted layouts: ``(N, 7)`` ``x y z qx qy qz qw`` (ROS quaternion order) or ``(N, 16)`` a
    row-major flattened 4x4 ``world_from_ee``. ``where`` names the array in errors.
    """
    arr = np.asarray(values, dtype=np.float64)
    try:
        if arr.ndim == 2 and arr.shape[1] == 7:
            poses = transform_from_xyz_quat(arr[:, :3], arr[:, 3:])
        elif arr.ndim == 2 and arr.shape[1] == 16:
            poses = arr.reshape(-1, 4, 4)
            validate_transform(poses, where, atol=1e-4)
        else:
            raise CalibrationFileError(f"{where}: shape {arr.shape} is not an end-effector pose; expected (N, 7) "
                                       "x y z qx qy qz qw or (N, 16) a row-major 4x4 world_from_ee, in metres")
    except GeometryError as exc:
        raise CalibrationFileError(f"{where}: not a valid end-effector pose per frame ({exc})") from None
    return poses


def check_motion(base_from_ee: np.ndarray, *, min_angle_deg: float = 10.0) -> dict[str, float]:
    """Raise :class:`HandEyeError` unless the robot rotated enough about two different axes.

    Hand-eye is unobservable from pure translations or rotations about one axis. Returns the spread:
    the largest relative rotation and the rotation about the second-best axis (degrees).
    """
    n = len(base_from_ee)
    if n < MIN_POSES:
        raise HandEyeError(f"hand-eye needs at least {MIN_POSES} robot poses with a detected target (10 or more "
                           f"recommended), got {n}")
    rel = [Rotation.from_matrix(base_from_ee[0, :3, :3].T @ T[:3, :3]).as_rotvec() for T in base_from_ee[1:]]
    rel = np.degrees(np.asarray(rel))
    largest = float(np.linalg.norm(rel, axis=1).max())
    second_axis = float(np.linalg.svd(rel, compute_uv=False)[1] / np.sqrt(len(rel))) if len(rel) > 1 else 0.0
    spread = {"max_rotation_deg": largest, "second_axis_rotation_deg": second_axis, "poses": n}
    if largest < min_angle_deg or second_axis < 0.25 * min_angle_deg:
        raise HandEyeError(
            f"robot motions too degenerate for hand-eye: {n} poses, largest rotation {largest:.1f} deg, "
            f"rms rotation about the second axis {second_axis:.1f} deg (need >= {min_angle_deg:g} deg and "
            f">= {0.25 * min_angle_deg:g} deg: tilt the wrist about two different axes between views)")
    return spread


def _match(obs: list[FrameObservation],
           poses: dict[str, np.ndarray]) -> tuple[list[FrameObservation], np.ndarray, dict[str, str]]:
    used, T, missing = [], [], {}
    for o in obs:
        key = Path(o.name).stem
        if key in poses:
            used.append(o)
            T.append(poses[key])
        else:
            missing[o.name] = "no robot pose for this frame"
    if not used:
        raise CalibrationError(f"no frame has a robot pose: frames {[o.name for o in obs][:10]}, poses "
                               f"{sorted(poses)[:10]}")
    return used, np.asarray(T), missing


def _mean_transform(Ts: np.ndarray) -> np.ndarray:
    return make_transform(Rotation.from_matrix(Ts[:, :3, :3]).mean().as_matrix(), Ts[:, :3, 3].mean(axis=0))


def _refine(
    K: np.ndarray, distortion: Distortion | None, image_size: tuple[int, int], obs: list[FrameObservation],
    points: np.ndarray, rig_from_world: np.ndarray, cam_from_rig: np.ndarray, refine: bool,
) -> tuple[np.ndarray, float, float, dict[str, np.ndarray]]:
    """``cam_from_rig`` after bundle adjustment (or as given), rms before/after (px) and each frame's reprojection."""
    o, _ = stack_observations(obs)
    if refine:
        res = bundle_adjust(K, distortion, image_size, o, points, rig_from_world, cam_from_rig,
                            BundleAdjustOptions(refine_points=True))
        cam_from_rig, before, after, uv = res.cam_from_rig, res.rms_before_px, res.rms_after_px, res.reprojected_px
    else:
        uv = reproject(K, distortion, cam_from_rig, rig_from_world, points, o)
        before = after = rms_px(uv, o.uv)
    return cam_from_rig, before, after, {x.name: uv[o.frame_index == i] for i, x in enumerate(obs)}


def _target_poses(obs: list[FrameObservation], K: np.ndarray, distortion: Distortion | None) -> np.ndarray:
    return np.stack([solve_pose(K, distortion, o.object_points, o.image_points) for o in obs])


def calibrate_eye_in_hand(
    observations: list[FrameObservation], poses: dict[str, np.ndarray], K: np.ndarray, distortion: Distortion | None,
    image_size: tuple[int, int], *, camera: str = "wrist", method: int = cv2.CALIB_HAND_EYE_PARK, refine: bool = True,
) -> CalibrationResult:
    """``cam_from_ee`` of a wrist camera; ``observations`` are target points in the target frame."""
    obs, base_from_ee, rejected = _match(observations, poses)
    spread = check_motion(base_from_ee)
    cam_from_target = _target_poses(obs, K, distortion)
    R, t = cv2.calibrateHandEye(base_from_ee[:, :3, :3], base_from_ee[:, :3, 3], cam_from_target[:, :3, :3],
                                cam_from_target[:, :3, 3], method=method)
    cam_from_ee = invert_transform(make_transform(R, t.ravel()))
    base_from_target = _mean_transform(base_from_ee @ invert_transform(cam_from_ee) @ cam_from_target)
    _, target_points = stack_observations(obs)
    points_base = target_points @ base_from_target[:3, :3].T + base_from_target[:3, 3]
    cam_from_ee, before, after, reprojected = _refine(K, distortion, image_size, obs, points_base,
                                                    invert_transform(base_from_ee), cam_from_ee, refine)
    return CalibrationResult(
        camera=camera, method="handeye-eye-in-hand", height=image_size[0], width=image_size[1], K=K,
        distortion=distortion, reprojection_rms_px=after, observations=obs, reprojected_px=reprojected,
        frames_rejected=rejected, cam_from_ee=cam_from_ee, rms_before_refinement_px=before,
        refinement="pycolmap bundle adjustment (cam_from_ee + target points)" if refine else "none",
        extra={"base_from_target": base_from_target.tolist(), "motion": spread},
    )


def calibrate_eye_to_hand(
    observations: list[FrameObservation], poses: dict[str, np.ndarray], K: np.ndarray, distortion: Distortion | None,
    image_size: tuple[int, int], *, camera: str = "camera", refine: bool = True,
) -> CalibrationResult:
    """``cam_from_world`` (world = robot base) of a static camera watching a target on the gripper."""
    obs, base_from_ee, rejected = _match(observations, poses)
    spread = check_motion(base_from_ee)
    target_from_cam = invert_transform(_target_poses(obs, K, distortion))
    ee_from_base = invert_transform(base_from_ee)
    R_cb, t_cb, R_te, t_te = cv2.calibrateRobotWorldHandEye(
        list(target_from_cam[:, :3, :3]), list(target_from_cam[:, :3, 3:4]),
        list(ee_from_base[:, :3, :3]), list(ee_from_base[:, :3, 3:4]))
    ee_from_target = invert_transform(make_transform(R_te, t_te.ravel()))
    _, target_points = stack_observations(obs)
    points_ee = target_points @ ee_from_target[:3, :3].T + ee_from_target[:3, 3]
    cam_from_base, before, after, reprojected = _refine(K, distortion, image_size, obs, points_ee, base_from_ee,
                                                      make_transform(R_cb, t_cb.ravel()), refine)
    return CalibrationResult(
        camera=camera, method="handeye-eye-to-hand", height=image_size[0], width=image_size[1], K=K,
        distortion=distortion, reprojection_rms_px=after, observations=obs, reprojected_px=reprojected,
        frames_rejected=rejected, cam_from_world=cam_from_base, rms_before_refinement_px=before,
        refinement="pycolmap bundle adjustment (cam_from_base + target points on the gripper)" if refine else "none",
        extra={"ee_from_target": ee_from_target.tolist(), "motion": spread, "world_frame": "base"},
    )
