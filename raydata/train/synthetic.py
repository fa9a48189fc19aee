"""Small synthetic stores with real camera geometry, for tests, benchmarks and GPU smoke runs.

A coloured ball moves along a smooth per-episode 3D path above a table; static cameras look at
the table from different sides and an eye-in-hand camera follows the ball. Images are the ball's
true projection (so images, K and poses agree); the action is the ball's next displacement plus
a gripper-like channel, so a policy can read the action off the images.
"""

from __future__ import annotations

import os

import numpy as np

from raydata.errors import StoreInputError
from raydata.geometry import intrinsics_from_fovy, look_at, project_points
from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreLayout, StoreWriter
from raydata.store.output import DEFAULT_PATCH_SIZE, StoreOutput

STATIC_CAMERAS = {"agentview": (1.0, 0.0, 0.8), "sideview": (0.1, 1.0, 0.7), "frontview": (-0.9, 0.3, 0.9)}
HAND_CAMERA = "robot0_eye_in_hand"
#: Side of the square synthetic images.
DEFAULT_SIZE = 64


def render(K: np.ndarray, cam_from_world: np.ndarray, ball: np.ndarray, size: int, tint: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: a tinted gradient background and the ball's disc at its projection."""
    v, u = np.mgrid[0:size, 0:size]
    img = np.empty((size, size, 3), dtype=np.float32)
    img[..., 0] = 40 + 60 * v / size
    img[..., 1] = 40 + 60 * u / size
    img[..., 2] = 60
    img *= tint
    uv, depth = project_points(K, cam_from_world, ball[None])
    if depth[0] > 0:
        radius = max(2.0, 0.06 * K[0, 0] / depth[0])
        mask = (u - uv[0, 0]) ** 2 + (v - uv[0, 1]) ** 2 <= radius**2
        img[mask] = (230, 60, 40)
    return img.clip(0, 255).astype(np.uint8)


def make_store(url: str | os.PathLike[str], episodes: int = 4, frames: int = 32, size: int | None = None,
               patch_size: int | None = None, cameras: tuple[str, ...] = ("agentview", "sideview", HAND_CAMERA),
               tasks: tuple[str, ...] = ("lift the ball", "push the ball"), seed: int = 0,
               layout: StoreLayout | None = None, output: StoreOutput | None = None) -> str:
    """Write a synthetic store and return its URL.

    Args:
        url: where the store goes.
        episodes, frames: episodes, and frames in each.
        size: side of the square images (default :data:`DEFAULT_SIZE`).
        patch_size: ray-map patch size (default :data:`raydata.store.output.DEFAULT_PATCH_SIZE`).
        cameras, tasks, seed: the cameras rendered, the episodes' instructions (in turn), the seed.
        layout: the store layout (default the writer's: ``raw`` images).
        output: instead of ``size``, ``patch_size`` and ``layout``: a square size (default :data:`DEFAULT_SIZE`), the
            patch size and the codecs, as the writing commands take them.

    Returns:
        ``url`` as a string.
    """
    if output is not None:
        if size is not None or patch_size is not None or layout is not None:
            raise StoreInputError("make_store: give output= or size/patch_size/layout, not both")
        height, width = output.size or (DEFAULT_SIZE, DEFAULT_SIZE)
        if height != width:
            raise StoreInputError(f"make_store: synthetic images are square, got size {height}x{width}")
        size, patch_size, layout = height, output.patch_size, StoreLayout.from_output(output)
    size = DEFAULT_SIZE if size is None else size
    patch_size = DEFAULT_PATCH_SIZE if patch_size is None else patch_size
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fovy(60.0, size, size)
    target = np.array([0.0, 0.0, 0.1])
    with StoreWriter(url, fps=20, world_frame="table", source={"generator": "raydata.train.synthetic"},
                     layout=layout) as writer:
        for e in range(episodes):
            phase, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.25)
            t = np.linspace(0, np.pi, frames + 1)
            path = np.stack([radius * np.cos(t + phase), radius * np.sin(t + phase), 0.1 + 0.1 * t / np.pi], axis=1)
            ball = path[:-1]
            action = np.concatenate([(path[1:] - path[:-1]) * 20, (t[:-1, None] > np.pi / 2).astype(float)], axis=1)
            cams: dict[str, CameraFrames] = {}
            infos: dict[str, CameraInfo] = {}
            for c_i, cam in enumerate(cameras):
                if cam == HAND_CAMERA:
                    poses = np.stack([look_at(b + np.array([0.05, 0.0, 0.25]), b, up=(1.0, 0.0, 0.0)) for b in ball])
                else:
                    jitter = rng.normal(0, 0.02, 3)
                    poses = np.broadcast_to(look_at(np.array(STATIC_CAMERAS[cam]) + jitter, target), (frames, 4, 4))
                tint = np.array([1.0, 1.0, 1.0]) + 0.3 * np.eye(3)[c_i % 3]
                rgb = np.stack([render(K, poses[i], ball[i], size, tint) for i in range(frames)])
                cams[cam] = CameraFrames(rgb=rgb, intrinsics=K, cam_from_world=np.ascontiguousarray(poses))
                infos[cam] = CameraInfo(height=size, width=size, patch_size=patch_size,
                                        mount="eye_in_hand" if cam == HAND_CAMERA else "static",
                                        calibration={"method": "synthetic"})
            timestamp = (np.arange(frames) * 50_000_000).astype(np.int64)
            writer.append_episode(Episode(
                source_id=f"synthetic-{e}", task=tasks[e % len(tasks)], cameras=infos,
                frames=Frames(timestamp=timestamp, action=action.astype(np.float32),
                              state={"ball": ball.astype(np.float32)}, cameras=cams),
            ))
    return str(url)
