"""The result of one camera's calibration, as printed by ``raydata calibrate --json``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from raydata.calib.pnp import rms_px
from raydata.calibration_files import CameraCalibration
from raydata.geometry import Distortion


@dataclass
class FrameObservation:
    """Detected image points of one frame and the target points (in the target's frame) they match."""

    name: str
    image_points: np.ndarray  # (N, 2) pixels
    object_points: np.ndarray  # (N, 3) metres, in the frame the mode solves in
    ids: np.ndarray  # (N,) tag id * 4 + corner, or board corner index


@dataclass
class CalibrationResult:
    """One camera's calibration with its residuals.

    ``cam_from_world`` for static cameras, ``cam_from_ee`` for wrist cameras. ``observations`` are
    the frames used; ``reprojected_px[name]`` is where the final calibration puts that frame's
    ``object_points`` (pixels, same order as its ``image_points``), so the residuals, the per-frame
    rms and the report all come from one place. ``frames_rejected`` maps a frame name to why it
    was left out. ``extra`` holds plain-YAML, mode-specific outputs (printed with ``--json``).
    """

    camera: str
    method: str
    height: int
    width: int
    K: np.ndarray
    distortion: Distortion | None
    reprojection_rms_px: float
    observations: list[FrameObservation]
    reprojected_px: dict[str, np.ndarray]
    frames_rejected: dict[str, str]
    cam_from_world: np.ndarray | None = None
    cam_from_ee: np.ndarray | None = None
    rms_before_refinement_px: float | None = None
    refinement: str = "none"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def frames_used(self) -> list[str]:
        return [o.name for o in self.observations]

    @property
    def per_frame_rms_px(self) -> dict[str, float]:
        """RMS reprojection error (pixels) of each used frame under the final calibration."""
        return {o.name: rms_px(self.reprojected_px[o.name], o.image_points) for o in self.observations}

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "camera": self.camera,
            "method": self.method,
            "height": self.height,
            "width": self.width,
            "K": self.K.tolist(),
            "distortion_model": self.distortion.model if self.distortion else "none",
            "distortion": list(self.distortion.coeffs) if self.distortion else [],
        }
        if self.cam_from_world is not None:
            out["cam_from_world"] = self.cam_from_world.tolist()
        if self.cam_from_ee is not None:
            out["cam_from_ee"] = self.cam_from_ee.tolist()
        out.update(
            reprojection_rms_px=self.reprojection_rms_px,
            rms_before_refinement_px=self.rms_before_refinement_px,
            refinement=self.refinement,
            frames_used=len(self.frames_used),
            frames_rejected=len(self.frames_rejected),
            rejected=self.frames_rejected,
            per_frame_rms_px=self.per_frame_rms_px,
            **self.extra,
        )
        return out

    def to_calibration(self) -> CameraCalibration:
        return CameraCalibration(
            name=self.camera, height=self.height, width=self.width, K=self.K, distortion=self.distortion,
            cam_from_world=self.cam_from_world, cam_from_ee=self.cam_from_ee,
            extra={"method": self.method, "reprojection_rms_px": self.reprojection_rms_px,
                   "frames_used": len(self.frames_used), **self.extra},
        )
