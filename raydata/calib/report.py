"""PNG report per camera: detected vs reprojected points and target axes on frames, residuals per frame.

Reprojections are the calibration's own (:attr:`CalibrationResult.reprojected_px`), so the overlay
shows exactly the residuals that the per-frame bars and the headline rms sum up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from raydata.calib.pnp import solve_pose
from raydata.calib.result import CalibrationResult, FrameObservation
from raydata.geometry import project_points

__all__ = ["write_report"]

RESIDUAL_SCALE = 20.0  # residual arrows are drawn this many times their length, to be visible at all


def _target_axes(result: CalibrationResult, obs: FrameObservation) -> np.ndarray | None:
    """Pixels ``(4, 2)`` of the target's origin and x, y, z axis tips, or None if behind the camera.

    The target pose is solved from the *reprojected* points, i.e. the pose the calibration implies
    for this frame; its origin is moved to the points' centroid so that the axes sit on the target.
    """
    cam_from_target = solve_pose(result.K, result.distortion, obs.object_points, result.reprojected_px[obs.name])
    scale = 0.5 * float(np.ptp(obs.object_points, axis=0).max()) or 0.05
    origin = obs.object_points.mean(axis=0)
    uv, depth = project_points(result.K, cam_from_target, origin + np.vstack([np.zeros(3), np.eye(3) * scale]),
                               result.distortion)
    return uv if np.all(depth > 0) else None


def _frame_panel(ax, image: np.ndarray, result: CalibrationResult, obs: FrameObservation) -> None:
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None)
    det, rep = obs.image_points, result.reprojected_px[obs.name]
    tips = det + RESIDUAL_SCALE * (rep - det)
    ax.plot(np.c_[det[:, 0], tips[:, 0]].T, np.c_[det[:, 1], tips[:, 1]].T, color="yellow", lw=0.8)
    ax.scatter(det[:, 0], det[:, 1], s=14, facecolors="none", edgecolors="lime", linewidths=0.8)
    ax.scatter(rep[:, 0], rep[:, 1], s=14, marker="+", color="red", linewidths=0.8)
    axes = _target_axes(result, obs)
    if axes is not None:
        for k, (color, label) in enumerate(zip(("red", "lime", "dodgerblue"), "xyz", strict=True)):
            ax.annotate("", xy=axes[k + 1], xytext=axes[0], arrowprops={"arrowstyle": "->", "color": color, "lw": 2})
            ax.text(*axes[k + 1], label, color=color, fontsize=9, fontweight="bold")
    h, w = image.shape[:2]
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(f"{obs.name}: rms {result.per_frame_rms_px[obs.name]:.3f} px, {len(det)} points", fontsize=9)
    ax.axis("off")


def write_report(result: CalibrationResult, images: dict[str, np.ndarray], folder: Path, max_frames: int = 4) -> Path:
    """Write ``<folder>/<camera>_calibration.png`` and return its path.

    Up to ``max_frames`` used frames (the best and the worst by rms first) in a 2-column grid, then
    one bar per used frame (rms under the final calibration) with the rejected frames listed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    folder.mkdir(parents=True, exist_ok=True)
    rms = result.per_frame_rms_px
    by_rms = sorted((o for o in result.observations if o.name in images), key=lambda o: rms[o.name])
    shown = (by_rms[:1] + by_rms[-1:] + by_rms[1:-1])[:max_frames] if len(by_rms) > 1 else by_rms
    rows = (len(shown) + 1) // 2
    fig = plt.figure(figsize=(12, 4.2 * rows + 3.8))
    grid = fig.add_gridspec(rows + 1, 2, height_ratios=[4.2] * rows + [3.2])
    for i, o in enumerate(shown):
        _frame_panel(fig.add_subplot(grid[i // 2, i % 2]), images[o.name], result, o)

    ax = fig.add_subplot(grid[rows, :])
    names = list(rms)
    ax.bar(range(len(names)), [rms[n] for n in names], color="tab:blue")
    ax.axhline(result.reprojection_rms_px, color="tab:orange", lw=1, ls="--", label="overall rms")
    ax.set_xticks(range(len(names)), names, rotation=90 if len(names) > 12 else 0, fontsize=7)
    ax.set_xlabel("frame")
    ax.set_ylabel("rms reprojection error (px)")
    ax.legend(loc="upper right", fontsize=8)
    if result.frames_rejected:
        listed = ", ".join(list(result.frames_rejected)[:8]) + (" ..." if len(result.frames_rejected) > 8 else "")
        ax.set_title(f"{len(result.frames_rejected)} frames rejected (not shown): {listed}", fontsize=8, loc="left")

    before = result.rms_before_refinement_px
    fig.suptitle(f"{result.camera}: {result.method}, rms {result.reprojection_rms_px:.3f} px"
                 + (f" ({before:.3f} px before refinement)" if before is not None else "")
                 + f", {len(result.frames_used)} frames used, {len(result.frames_rejected)} rejected", fontsize=11)
    fig.legend(handles=[
        Line2D([], [], ls="none", marker="o", mfc="none", mec="lime", label="detected"),
        Line2D([], [], ls="none", marker="+", color="red", label="reprojected (calibration)"),
        Line2D([], [], color="yellow", label=f"residual x{RESIDUAL_SCALE:g}"),
        Line2D([], [], color="red", label="target x"), Line2D([], [], color="lime", label="target y"),
        Line2D([], [], color="dodgerblue", label="target z"),
    ], loc="upper center", ncol=6, fontsize=8, bbox_to_anchor=(0.5, 0.975), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = folder / f"{result.camera}_calibration.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
