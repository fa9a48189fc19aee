"""PNG report per camera: detected vs reprojected points and target axes on frames, residuals per frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from raydata.calib.pnp import solve_pose
from raydata.calib.result import CalibrationResult
from raydata.geometry import project_points

__all__ = ["write_report"]


def _overlay(image: np.ndarray, result: CalibrationResult, obs) -> np.ndarray:
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    K, dist = result.K, result.distortion
    cam_from_target = solve_pose(K, dist, obs.object_points, obs.image_points)
    proj, _ = project_points(K, cam_from_target, obs.object_points, dist)
    for p in obs.image_points:
        cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 4, (0, 255, 0), 1, cv2.LINE_AA)
    for p in proj:
        cv2.drawMarker(out, (int(round(p[0])), int(round(p[1]))), (255, 0, 0), cv2.MARKER_CROSS, 6, 1)
    scale = float(np.ptp(obs.object_points, axis=0).max()) * 0.5 or 0.05
    origin = obs.object_points.mean(axis=0)
    axes = origin + np.vstack([np.zeros(3), np.eye(3) * scale])
    uv, depth = project_points(K, cam_from_target, axes, dist)
    if np.all(depth > 0):
        o = tuple(int(v) for v in np.round(uv[0]))
        for k, color in enumerate([(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
            cv2.arrowedLine(out, o, tuple(int(v) for v in np.round(uv[k + 1])), color, 2, cv2.LINE_AA)
    return out


def write_report(result: CalibrationResult, images: dict[str, np.ndarray], folder: Path, max_frames: int = 4) -> Path:
    """Write ``<folder>/<camera>_calibration.png`` and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    obs = [o for o in result.extra.get("observations", []) if o.name in images][:max_frames]
    fig, axes = plt.subplots(1, len(obs) + 1, figsize=(4 * (len(obs) + 1), 3.6), squeeze=False)
    for ax, o in zip(axes[0], obs):
        ax.imshow(_overlay(images[o.name], result, o))
        ax.set_title(f"{o.name}: green detected, red reprojected", fontsize=7)
        ax.axis("off")
    ax = axes[0][-1]
    names = list(result.per_frame_rms_px)
    ax.bar(range(len(names)), [result.per_frame_rms_px[n] for n in names], color="tab:blue")
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=6)
    ax.set_ylabel("rms reprojection error (px)")
    ax.set_title(f"{result.camera}: {result.method}, rms {result.reprojection_rms_px:.3f} px", fontsize=8)
    fig.tight_layout()
    path = folder / f"{result.camera}_calibration.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
