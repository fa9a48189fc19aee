"""Deterministic synthetic episodes for store tests (and the crash-test writer process)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from raydata.geometry import Distortion, intrinsics_from_fovy, make_transform
from raydata.store import CameraFrames, CameraInfo, Episode, Frames

H, W = 32, 48


def synthetic_episode(index: int, length: int | None = None, *, with_uncalibrated: bool = True) -> Episode:
    """Episode ``index``: fixed-K static camera, moving wrist camera with distortion, optional raw camera."""
    rng = np.random.default_rng(index)
    T = length or int(rng.integers(5, 15))
    t = np.arange(T)
    wrist_from_world = np.stack([
        make_transform(Rotation.from_euler("xyz", [0.1 * i, 0.05 * index, -0.02 * i]).as_matrix(), [0.3, 0.01 * i, 0.5])
        for i in t
    ])
    front = make_transform(Rotation.from_euler("x", 120, degrees=True).as_matrix(), [0.0, 0.2, 1.2])
    cams = {
        "front": CameraFrames(rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
                              intrinsics=intrinsics_from_fovy(45, H, W), cam_from_world=front),
        "wrist": CameraFrames(rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
                              intrinsics=np.broadcast_to(intrinsics_from_fovy(70, H, W), (T, 3, 3)),
                              cam_from_world=wrist_from_world),
    }
    infos = {
        "front": CameraInfo(H, W, patch_size=8, calibration={"method": "simulation"}, mount="static"),
        "wrist": CameraInfo(H, W, patch_size=16, distortion=Distortion("plumb_bob", (-0.1, 0.01, 0.0, 0.0, 0.0)),
                            mount="eye_in_hand"),
    }
    if with_uncalibrated:
        cams["raw"] = CameraFrames(rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8))
        infos["raw"] = CameraInfo(H, W)
    frames = Frames(
        timestamp=(1_000_000_000 * index + 50_000_000 * t).astype(np.int64),
        action=rng.normal(size=(T, 7)).astype(np.float32),
        state={"qpos": rng.normal(size=(T, 9)).astype(np.float32), "eef": rng.normal(size=(T, 3)).astype(np.float32)},
        cameras=cams,
    )
    return Episode(source_id=f"synthetic-{index}", frames=frames, cameras=infos, task=["lift", "stack"][index % 2])


def slice_frames(frames: Frames, start: int, stop: int) -> Frames:
    """Frames ``[start, stop)`` of a batch (per-frame K/poses sliced, broadcast ones kept)."""

    def cut(value: np.ndarray | None) -> np.ndarray | None:
        if value is None or np.ndim(value) == 2:
            return value
        return value[start:stop]

    return Frames(
        timestamp=frames.timestamp[start:stop],
        action=frames.action[start:stop],
        state={k: v[start:stop] for k, v in frames.state.items()},
        cameras={c: CameraFrames(f.rgb[start:stop], cut(f.intrinsics), cut(f.cam_from_world))
                 for c, f in frames.cameras.items()},
    )
