"""Pose of a camera from 2D-3D correspondences: Levenberg-Marquardt refinement and its residual."""

from __future__ import annotations

import cv2
import numpy as np

from raydata.geometry import Distortion, make_transform, project_points

__all__ = ["frame_rms", "pinhole_view", "refine_pose", "rms_px", "solve_pose"]


def pinhole_view(uv: np.ndarray, K: np.ndarray, distortion: Distortion | None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and coefficients OpenCV's PnP can take: fisheye pixels are undistorted onto K first."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if distortion is None:
        return uv, np.zeros(5)
    if distortion.model == "equidistant":
        return cv2.fisheye.undistortPoints(uv, K, distortion.array, P=K), np.zeros(5)
    return uv, distortion.array


def rms_px(predicted: np.ndarray, observed: np.ndarray) -> float:
    """RMS of the point-to-point distances (pixels) between two ``(N, 2)`` pixel arrays; nan if empty."""
    if not len(observed):
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((np.asarray(predicted) - np.asarray(observed)) ** 2, axis=-1))))


def frame_rms(K: np.ndarray, distortion: Distortion | None, cam_from_world: np.ndarray,
              points: np.ndarray, uv: np.ndarray) -> float:
    """RMS reprojection error (pixels) of ``points (N, 3)`` against ``uv (N, 2)``; inf if any is behind."""
    proj, depth = project_points(K, cam_from_world, points, distortion)
    if np.any(depth <= 0):
        return float("inf")
    return rms_px(proj, uv)


def refine_pose(K: np.ndarray, distortion: Distortion | None, cam_from_world: np.ndarray,
                points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``cam_from_world`` refined by cv2.solvePnPRefineLM from an initial guess."""
    pix, dist = pinhole_view(uv, K, distortion)
    rvec = cv2.Rodrigues(cam_from_world[:3, :3])[0]
    tvec = cam_from_world[:3, 3].reshape(3, 1).copy()
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    rvec, tvec = cv2.solvePnPRefineLM(np.asarray(points, np.float64).reshape(-1, 1, 3), pix, K, dist, rvec, tvec,
                                      criteria)
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


def solve_pose(K: np.ndarray, distortion: Distortion | None, points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``cam_from_target`` of a (planar or not) target by solvePnP + LM refinement."""
    pix, dist = pinhole_view(uv, K, distortion)
    pts = np.asarray(points, np.float64).reshape(-1, 1, 3)
    planar = np.ptp(pts[:, 0, 2]) < 1e-9
    flags = cv2.SOLVEPNP_IPPE if planar and len(pts) >= 4 else cv2.SOLVEPNP_ITERATIVE
    ok, rvec, tvec = cv2.solvePnP(pts, pix, K, dist, flags=flags)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(pts, pix, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    return refine_pose(K, distortion, make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), points, uv)
