"""Pictures of geometry-annotated data: ray-map colouring, camera frustums, a store's contact sheet.

``ray_map_rgb`` shows a Plücker ray map's unit directions as colours (``(d + 1) / 2`` -> RGB, the
usual normal-map colouring), so cameras that look the same way have the same hue and a perturbed
camera's map visibly shifts. Uses matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from raydata.geometry import camera_center, invert_transform, pixel_directions
from raydata.store import StoreReader
from raydata.store import format as fmt


def ray_map_rgb(rays: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """``(h, w, 3)`` uint8 colouring of a ray map's directions ``rays[..., :3]``, optionally upscaled
    (nearest neighbour: one block per patch) to ``size = (H, W)``."""
    d = np.asarray(rays, dtype=np.float64)[..., :3]
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    rgb = np.clip((d + 1.0) * 127.5, 0, 255).astype(np.uint8)
    if size is not None:
        rgb = np.repeat(np.repeat(rgb, size[0] // rgb.shape[0], axis=0), size[1] // rgb.shape[1], axis=1)
    return rgb


def frustum_corners(K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, depth: float) -> np.ndarray:
    """World positions ``(4, 3)`` of the image corners' rays at ``depth`` metres along the optical axis."""
    dirs = pixel_directions(K, height, width)[[0, 0, -1, -1], [0, -1, -1, 0]]
    world_from_cam = invert_transform(cam_from_world)
    pts_cam = dirs / dirs[:, 2:3] * depth
    return pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def plot_frustums(ax: Any, cameras: dict[str, tuple[np.ndarray, np.ndarray, int, int]], depth: float = 0.15,
                  trail: dict[str, np.ndarray] | None = None) -> None:
    """Draw each camera ``name: (K, cam_from_world, H, W)`` as a pyramid on a 3D matplotlib axis.

    ``trail`` optionally gives ``(T, 4, 4)`` poses per camera whose centres are drawn as a path
    (an eye-in-hand camera moving through an episode).
    """
    colors = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown"]
    every = []
    for i, (name, (K, pose, h, w)) in enumerate(cameras.items()):
        c = colors[i % len(colors)]
        o = camera_center(pose)
        corners = frustum_corners(K, pose, h, w, depth)
        for p in corners:
            ax.plot(*zip(o, p), color=c, lw=1)
        loop = np.vstack([corners, corners[:1]])
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color=c, lw=1.5)
        ax.plot(*zip(corners[0], corners[1]), color=c, lw=3)  # the image's top edge
        ax.text(*o, name, color=c, fontsize=7)
        every.extend([o, *corners])
        if trail and name in trail:
            path = camera_center(trail[name])
            ax.plot(path[:, 0], path[:, 1], path[:, 2], color=c, lw=0.8, ls="--")
            every.extend(path)
    pts = np.asarray(every)
    mid, half = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2 + 1e-3
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def contact_sheet(url: str | Path, out: str | Path, episode: int = 0, frames_per_camera: int = 3) -> Path:
    """Write a PNG: per camera, frames of ``episode`` beside the colour-coded ray map of the first,
    and a 3D plot of every camera's frustum (first frame) in the world frame. Returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reader = StoreReader(str(url))
    start, stop = reader.episode_range(episode)
    picks = np.linspace(start, stop - 1, frames_per_camera).round().astype(int)
    cams = list(reader.cameras)
    fig = plt.figure(figsize=(2.0 * (frames_per_camera + 1) + 4.5, 2.1 * max(len(cams), 2)))
    grid = fig.add_gridspec(len(cams), frames_per_camera + 3)
    geometry: dict[str, tuple[np.ndarray, np.ndarray, int, int]] = {}
    trail: dict[str, np.ndarray] = {}
    for row, cam in enumerate(cams):
        info = reader.cameras[cam]
        h, w = info["height"], info["width"]
        for col, f in enumerate(picks):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(reader.read(fmt.camera_array(cam, "rgb"), int(f), int(f) + 1)[0])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{cam} t={f - start}" if col == 0 else f"t={f - start}", fontsize=7)
        if info.get("calibrated"):
            ax = fig.add_subplot(grid[row, frames_per_camera])
            ax.imshow(ray_map_rgb(reader.rays(cam, start, start + 1)[0], (h, w)))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title("ray directions", fontsize=7)
            K = reader.read(fmt.camera_array(cam, "intrinsics"), start, start + 1)[0]
            poses = reader.read(fmt.camera_array(cam, "cam_from_world"), start, stop)
            geometry[cam] = (K, poses[0], h, w)
            if info.get("mount") == "eye_in_hand":
                trail[cam] = poses
    if geometry:
        ax3 = fig.add_subplot(grid[:, frames_per_camera + 1 :], projection="3d")
        plot_frustums(ax3, geometry, trail=trail)
        ax3.set_title(f"camera frustums, world frame ({reader.info.get('world_frame', 'world')})", fontsize=8)
    task = reader.episode_task(episode)
    fig.suptitle(f"{Path(str(url)).name}: episode {episode} ({stop - start} frames) — {task}", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
