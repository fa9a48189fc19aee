"""Pictures of geometry-annotated data: ray-map colouring, camera frustums, a store's contact sheet.

``ray_map_rgb`` shows a Plücker ray map's unit directions as colours (``(d + 1) / 2`` -> RGB, the
usual normal-map colouring), so cameras that look the same way have the same hue and a perturbed
camera's map visibly shifts. ``plot_frustums`` draws cameras in their world frame at equal scale on
all three axes (a geometric plot), with the world axes at the origin and a legend. Uses matplotlib's
Agg backend (no display needed).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raydata.eef import eef_position_key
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
        ax.plot(*zip(o, p, strict=True), color=color, lw=1, ls=ls, alpha=alpha)
    loop = np.vstack([corners, corners[:1]])
    ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color=color, lw=1.2, ls=ls, alpha=alpha, label=label)
    ax.plot(*zip(corners[0], corners[1], strict=True), color=color, lw=3, ls=ls, alpha=alpha)  # the image's top edge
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
        ax.plot(*zip(np.zeros(3), tip, strict=True), color=c, lw=2.5,
                label=f"{world_name} axes (x y z)" if k == 0 else None)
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


AXIS_SAMPLES = 24  # points per projected world axis, so lens distortion bends the drawn line


def eef_state_key(reader: StoreReader) -> str | None:
    """The state array holding end-effector positions in the world frame, if the store has one."""
    return eef_position_key({k: int(v or 0) for k, v in reader.info.state_dims().items()})


@dataclass(frozen=True)
class ProjectionCheck:
    """What a projection-check panel draws through one camera (``K``, pose, lens model): the world
    axes, ``axis_length`` metres long, and the end-effector path ``eef (T, 3)`` in the world frame,
    frame ``eef_now`` ringed; ``world_name`` labels the axes and ``title`` the panel."""

    K: np.ndarray
    cam_from_world: np.ndarray
    distortion: Any
    axis_length: float
    eef: np.ndarray | None = None
    eef_now: int = 0
    world_name: str = "world"
    title: str = "projection check"


def projection_panel(ax: Any, image: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                     distortion: Any, axis_length: float, eef: np.ndarray | None = None, eef_now: int = 0) -> None:
    """Draw ``image`` with the world axes and end-effector path projected through ``K`` and the pose
    (:func:`draw_projection_check` with the default labels).

    Args:
        ax: the matplotlib axes to draw on.
        image: the frame, ``(H, W, 3)``.
        K, cam_from_world, distortion, axis_length, eef, eef_now: as :class:`ProjectionCheck`'s.
    """
    draw_projection_check(ax, image, ProjectionCheck(K, cam_from_world, distortion, axis_length, eef, eef_now))


def draw_projection_check(ax: Any, image: np.ndarray, check: ProjectionCheck) -> None:
    """Draw ``image`` with ``check``'s world axes and end-effector path projected through its camera.

    A correct calibration puts the axes' origin on the robot base and the marked end-effector point
    on the gripper; a wrong K or pose shows as overlays off the objects.

    Args:
        ax: the matplotlib axes to draw on.
        image: the frame, ``(H, W, 3)``.
        check: the camera and what to project.
    """
    from raydata.geometry import project_points

    K, cam_from_world, distortion, axis_length = check.K, check.cam_from_world, check.distortion, check.axis_length
    eef, eef_now, world_name, title = check.eef, check.eef_now, check.world_name, check.title
    h, w = image.shape[:2]
    ax.imshow(image)
    origin, depth0 = project_points(K, cam_from_world, np.zeros((1, 3)), distortion)
    (u0, v0), inside = origin[0], depth0[0] > 0 and -0.5 <= origin[0, 0] <= w - 0.5 and -0.5 <= origin[0, 1] <= h - 0.5
    if not inside:  # say so, or an empty panel reads as "no overlay drawn"
        where = "behind the camera" if depth0[0] <= 0 else f"off-image at ({u0:.0f}, {v0:.0f})"
        ax.text(0.5, 0.96, f"{world_name} origin {where}", transform=ax.transAxes, ha="center", va="top",
                fontsize=5, color="white", bbox={"facecolor": "black", "alpha": 0.5, "pad": 1})
    for k, color in enumerate(("tab:red", "tab:green", "tab:blue")):
        pts = np.outer(np.linspace(0, axis_length, AXIS_SAMPLES), np.eye(3)[k])
        uv, depth = project_points(K, cam_from_world, pts, distortion)
        uv = np.where(depth[:, None] > 1e-6, uv, np.nan)
        ax.plot(uv[:, 0], uv[:, 1], color=color, lw=2.2,
                label=f"{world_name} axes ({axis_length:.2f} m)" if k == 0 else None)
    if eef is not None and len(eef):
        uv, depth = project_points(K, cam_from_world, eef, distortion)
        uv = np.where(depth[:, None] > 1e-6, uv, np.nan)
        ax.plot(uv[:, 0], uv[:, 1], color="yellow", lw=1.2, marker=".", ms=3, label="end effector path")
        ax.scatter(uv[eef_now, 0], uv[eef_now, 1], s=90, facecolors="none", edgecolors="magenta", lw=1.8,
                   label=f"end effector t={eef_now}")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=7)
    ax.legend(loc="lower left", fontsize=5, framealpha=0.7)


def contact_sheet(url: str | Path, out: str | Path, episode: int = 0, frames_per_camera: int = 3) -> Path:
    """Write a PNG: per camera, frames of ``episode``, the colour-coded ray map of the first and a
    projection check (world axes at the robot base and, where the store has them, end-effector
    positions projected with the camera's K and pose), beside a 3D plot of every camera's frustum
    (first frame) in the world frame. Returns ``out``."""
    from raydata.dataset import open_store

    reader = open_store(str(url))  # a store or a dataset of shards
    if reader.num_episodes == 0:
        from raydata.errors import StoreError

        raise StoreError(f"{url}: the store has no committed episodes to draw")
    start, stop = reader.episode_range(episode)
    picks = np.linspace(start, stop - 1, frames_per_camera).round().astype(int)
    cams = list(reader.cameras)
    rows = max(len(cams), 2)
    cols = frames_per_camera + 2
    fig = new_figure((2.0 * cols + 2.3 * rows, 2.1 * rows))
    grid = fig.add_gridspec(rows, cols + rows)
    geometry: dict[str, CameraGeometry] = {}
    trail: dict[str, np.ndarray] = {}
    world = reader.info.world_frame or "world"
    eef_key = eef_state_key(reader)
    eef = reader.lowdim(fmt.state_array(eef_key))[start:stop, :3].astype(np.float64) if eef_key else None
    calibrated = [c for c in cams if reader.cameras[c].calibrated]
    poses0 = {c: reader.read(fmt.camera_array(c, "cam_from_world"), start, start + 1)[0] for c in calibrated}
    distances = [float(np.linalg.norm(camera_center(p))) for p in poses0.values()]
    axis_length = 0.2 * float(np.median(distances)) if distances else 0.1
    for row, cam in enumerate(cams):
        info = reader.cameras[cam]
        h, w = info.height, info.width
        first = None
        for col, f in enumerate(picks):
            image = reader.read(fmt.camera_array(cam, "rgb"), int(f), int(f) + 1)[0]
            first = image if first is None else first
            image_panel(fig, grid[row, col], image, f"{cam} t={f - start}" if col == 0 else f"t={f - start}")
        if cam in calibrated:
            image_panel(fig, grid[row, frames_per_camera], ray_map_rgb(reader.rays(cam, start, start + 1)[0], (h, w)),
                        "ray directions")
            K = reader.read(fmt.camera_array(cam, "intrinsics"), start, start + 1)[0]
            poses = reader.read(fmt.camera_array(cam, "cam_from_world"), start, stop)
            geometry[cam] = (K, poses[0], h, w)
            if info.mount == "eye_in_hand":
                trail[cam] = poses
            assert first is not None  # picks is never empty
            draw_projection_check(fig.add_subplot(grid[row, frames_per_camera + 1]), first, ProjectionCheck(
                K, poses[0], reader.camera_info(cam).distortion, axis_length, eef, 0, world,
                f"projection check ({eef_key or 'no end-effector state'})"))
        else:
            ax = fig.add_subplot(grid[row, frames_per_camera])
            ax.axis("off")
            ax.text(0.5, 0.5, "uncalibrated:\nno rays, no projection", ha="center", va="center", fontsize=7)
    if geometry:
        ax3 = fig.add_subplot(grid[:, cols:], projection="3d")
        plot_frustums(ax3, geometry, trail=trail, world_name=world)
        ax3.set_title(f"cameras at t=0, world frame {world}", fontsize=8)
    task = reader.episode_task(episode)
    fig.suptitle(f"{Path(str(url)).name}: episode {episode} ({stop - start} frames) — {task}", fontsize=9)
    return save_figure(fig, out)
