"""A small sim-like store for the interop tests: smooth pictures (so video codecs behave as on real
footage), two calibrated cameras (static, and a wrist camera on a moving end effector) and an
end-effector pose state (robosuite's robot0_eef_pos / robot0_eef_quat) whose position is drawn into
each frame as a dark disk."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from raydata.geometry import (
    Distortion,
    intrinsics_from_fovy,
    invert_transform,
    make_transform,
    project_points,
)
from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreWriter


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world of an OpenCV camera at ``eye`` looking at ``target``, image rows along -z."""
    up = np.array([0.0, 0.0, 1.0])
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return invert_transform(make_transform(np.stack([x, y, z], axis=1), eye))


def eef_path(T: int, episode: int) -> np.ndarray:
    t = np.linspace(0, 1, T)
    return np.stack([0.45 + 0.15 * np.cos(2 * t + episode), 0.1 * np.sin(3 * t), 0.1 + 0.15 * t], axis=1)


def render(K: np.ndarray, pose: np.ndarray, h: int, w: int, eef: np.ndarray, shade: int) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    img = np.stack([80 + 100 * u / w, 90 + 80 * v / h, np.full((h, w), 120.0 + shade)], axis=-1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    uv, depth = project_points(K, pose, eef[None])
    if depth[0] > 0:
        cv2.circle(img, (round(uv[0, 0]), round(uv[0, 1])), max(2, w // 16), (30, 30, 40), -1, cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


def sim_like_episode(index: int, T: int = 12, h: int = 64, w: int = 96, patch: int = 16) -> Episode:
    rng = np.random.default_rng(index)
    front = look_at(np.array([1.3, 0.0, 0.6]), np.array([0.45, 0.0, 0.1]))
    K_front, K_wrist = intrinsics_from_fovy(45, h, w), intrinsics_from_fovy(75, h, w)
    eef = eef_path(T, index)
    ee_from_wrist = make_transform(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.0, 0.0, 0.12])
    wrist = np.stack([invert_transform(make_transform(np.eye(3), p) @ ee_from_wrist) for p in eef])
    cube = np.array([0.5, 0.05, 0.0])
    cams = {
        "agentview": CameraFrames(np.stack([render(K_front, front, h, w, p, 4 * i) for i, p in enumerate(eef)]),
                                  K_front, front),
        "wrist": CameraFrames(np.stack([render(K_wrist, wrist[i], h, w, cube, 3 * i) for i in range(T)]), K_wrist,
                              wrist),
    }
    infos = {
        "agentview": CameraInfo(h, w, patch_size=patch, calibration={"method": "simulation"}, frame_id="agentview",
                                mount="static"),
        "wrist": CameraInfo(h, w, patch_size=patch, distortion=Distortion("plumb_bob", (-0.05, 0.01, 0.0, 0.0, 0.0)),
                            frame_id="robot0_eye_in_hand", mount="eye_in_hand"),
    }
    frames = Frames(
        timestamp=(1_000_000_000 * index + 50_000_000 * np.arange(T) + 123).astype(np.int64),
        action=rng.normal(size=(T, 7)).astype(np.float32),
        # the end effector keeps the world's orientation (world_from_ee = translation only): quaternion identity
        state={"robot0_eef_pos": eef.astype(np.float32), "robot0_eef_quat": np.tile(np.float32([0, 0, 0, 1]), (T, 1)),
               "qpos": rng.normal(size=(T, 9)).astype(np.float32)},
        cameras=cams,
    )
    return Episode(f"sim-{index}", frames, infos, task=["lift the cube", "stack"][index % 2], world_frame="robot0_base")


def write_sim_like_store(path: Path, episodes: int = 2, fps: float = 20, **kwargs: int) -> Path:
    with StoreWriter(str(path), fps=fps, world_frame="robot0_base") as writer:
        for e in range(episodes):
            writer.append_episode(sim_like_episode(e, **kwargs))
        writer.info["state"]["robot0_eef_pos"]["names"] = ["x", "y", "z"]
        writer.info["state"]["robot0_eef_quat"]["names"] = ["qx", "qy", "qz", "qw"]
        writer.write_attrs()
    return path
