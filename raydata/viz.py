"""Pictures of geometry-annotated data: ray-map colouring, camera frustums, a store's contact sheet.

``ray_map_rgb`` shows a Plücker ray map's unit directions as colours (``(d + 1) / 2`` -> RGB, the
usual normal-map colouring), so cameras that look the same way have the same hue and a perturbed
camera's map visibly shifts. ``plot_frustums`` draws cameras in their world frame at equal scale on
all three axes (a geometric plot), with the world axes at the origin and a legend. Uses matplotlib's
Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from raydata.geometry import camera_center, invert_transform, pixel_directions
from raydata.store import StoreReader
from raydata.store import format as fmt

CAMERA_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown")
FRUSTUM_FRACTION = 0.18  # frustum depth as a fraction of the plotted scene's extent
TRAIL_FRUSTUMS = 2  # faint frustums drawn along a moving camera's path

CameraGeometry = tuple[np.ndarray, np.ndarray, int, int]  # K (3x3), cam_from_world (4x4), H, W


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
    """World positions ``(4, 3)`` of the image corners' rays at ``depth`` metres along the optical axis
    (top-left, top-right, bottom-right, bottom-left)."""
    dirs = pixel_directions(K, height, width)[[0, 0, -1, -1], [0, -1, -1, 0]]
    world_from_cam = invert_transform(cam_from_world)
    pts_cam = dirs / dirs[:, 2:3] * depth
    return pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def _draw_frustum(ax: Any, geometry: CameraGeometry, depth: float, color: str, ls: str = "-",
                  alpha: float = 1.0, label: str | None = None) -> np.ndarray:
    """Draw one pyramid; returns its corners (4, 3)."""
    K, pose, h, w = geometry
    o = camera_center(pose)
    corners = frustum_corners(K, pose, h, w, depth)
    for p in corners:
        ax.plot(*zip(o, p), color=color, lw=1, ls=ls, alpha=alpha)
    loop = np.vstack([corners, corners[:1]])
    ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color=color, lw=1.2, ls=ls, alpha=alpha, label=label)
    ax.plot(*zip(corners[0], corners[1]), color=color, lw=3, ls=ls, alpha=alpha)  # the image's top edge
    ax.scatter(*o, color=color, s=14, alpha=alpha, depthshade=False)
    return corners


def plot_frustums(ax: Any, cameras: dict[str, CameraGeometry], trail: dict[str, np.ndarray] | None = None,
                  styles: dict[str, dict[str, str]] | None = None, depth: float | None = None,
                  world_name: str = "world") -> None:
    """Draw each camera ``label: (K, cam_from_world, H, W)`` as a pyramid on a 3D matplotlib axis.

    The thick edge is the image's top row. ``trail`` gives ``(T, 4, 4)`` poses per camera (an
    eye-in-hand camera through an episode): its centre path is drawn with a few faint frustums
    along it. ``styles`` overrides ``color`` / ``ls`` per label. ``depth`` (metres) defaults to
    ``FRUSTUM_FRACTION`` of the scene's extent. The world axes (x, y, z = red, green, blue) are drawn
    at the origin of the frame ``world_name``; all axes share one scale.
    """
    styles = styles or {}
    trail = trail or {}
    points = [np.zeros((1, 3))] + [camera_center(g[1])[None] for g in cameras.values()]
    points += [camera_center(trail[n]) for n in cameras if n in trail]
    pts = np.concatenate(points)
    extent = float((pts.max(0) - pts.min(0)).max()) or 1.0
    depth = depth or FRUSTUM_FRACTION * extent
    for i, (name, geometry) in enumerate(cameras.items()):
        style = {"color": CAMERA_COLORS[i % len(CAMERA_COLORS)], "ls": "-", **styles.get(name, {})}
        points.append(_draw_frustum(ax, geometry, depth, style["color"], style["ls"], label=name))
        if name in trail:
            poses = trail[name]
            path = camera_center(poses)
            ax.plot(path[:, 0], path[:, 1], path[:, 2], color="black", lw=1.8, marker=".", ms=3,
                    label=f"{name} path ({len(path)} frames, x = end)")
            ax.scatter(*path[-1], color="black", marker="x", s=40, depthshade=False)
            K, _, h, w = geometry
            for t in np.linspace(0, len(poses) - 1, TRAIL_FRUSTUMS + 1).round().astype(int)[1:]:
                _draw_frustum(ax, (K, poses[t], h, w), 0.35 * depth, style["color"], alpha=0.35)
    axis_len = 0.6 * depth
    for k, c in enumerate(("tab:red", "tab:green", "tab:blue")):
        tip = np.eye(3)[k] * axis_len
        ax.plot(*zip(np.zeros(3), tip), color=c, lw=2.5, label=f"{world_name} axes (x y z)" if k == 0 else None)
        ax.text(*(tip * 1.15), "xyz"[k], color=c, fontsize=7)
    pts = np.concatenate(points)  # centres, paths and frustum corners
    mid, half = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2 * 1.05 + 1e-3
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))  # equal limits + a cubic box = one scale on every axis
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.set_zlabel("z (m)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.view_init(elev=22, azim=-58)
    ax.legend(loc="upper left", fontsize=6, framealpha=0.8)


def image_panel(fig: Any, spec: Any, image: np.ndarray, title: str) -> Any:
    """An image subplot without ticks."""
    ax = fig.add_subplot(spec)
    ax.imshow(image)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=7)
    return ax


def new_figure(figsize: tuple[float, float]) -> Any:
    """A matplotlib figure on the Agg backend (no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.figure(figsize=figsize)


def save_figure(fig: Any, out: str | Path, dpi: int = 110) -> Path:
    """Lay out, write ``out`` (PNG; parent folders made) and release the figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def contact_sheet(url: str | Path, out: str | Path, episode: int = 0, frames_per_camera: int = 3) -> Path:
    """Write a PNG: per camera, frames of ``episode`` beside the colour-coded ray map of the first,
    and a 3D plot of every camera's frustum (first frame) in the world frame. Returns ``out``."""
    reader = StoreReader(str(url))
    start, stop = reader.episode_range(episode)
    picks = np.linspace(start, stop - 1, frames_per_camera).round().astype(int)
    cams = list(reader.cameras)
    rows = max(len(cams), 2)
    fig = new_figure((2.0 * (frames_per_camera + 1) + 2.3 * rows, 2.1 * rows))
    grid = fig.add_gridspec(rows, frames_per_camera + 1 + rows)
    geometry: dict[str, CameraGeometry] = {}
    trail: dict[str, np.ndarray] = {}
    for row, cam in enumerate(cams):
        info = reader.cameras[cam]
        h, w = info["height"], info["width"]
        for col, f in enumerate(picks):
            image_panel(fig, grid[row, col], reader.read(fmt.camera_array(cam, "rgb"), int(f), int(f) + 1)[0],
                        f"{cam} t={f - start}" if col == 0 else f"t={f - start}")
        if info.get("calibrated"):
            image_panel(fig, grid[row, frames_per_camera], ray_map_rgb(reader.rays(cam, start, start + 1)[0], (h, w)),
                        "ray directions")
            K = reader.read(fmt.camera_array(cam, "intrinsics"), start, start + 1)[0]
            poses = reader.read(fmt.camera_array(cam, "cam_from_world"), start, stop)
            geometry[cam] = (K, poses[0], h, w)
            if info.get("mount") == "eye_in_hand":
                trail[cam] = poses
    if geometry:
        world = reader.info.get("world_frame", "world")
        ax3 = fig.add_subplot(grid[:, frames_per_camera + 1 :], projection="3d")
        plot_frustums(ax3, geometry, trail=trail, world_name=world)
        ax3.set_title(f"cameras at t=0, world frame {world}", fontsize=8)
    task = reader.episode_task(episode)
    fig.suptitle(f"{Path(str(url)).name}: episode {episode} ({stop - start} frames) — {task}", fontsize=9)
    return save_figure(fig, out)
