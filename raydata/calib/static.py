"""Mode 1: a static camera from tags with known world poses.

Per frame: every detected tag gives IPPE_SQUARE ``cam_from_world`` guesses; the guess that best
explains all the frame's tags is refined with Levenberg-Marquardt (cv2.solvePnPRefineLM). Across
frames: the frame pose that best explains *all* frames (smallest median rms) is the consensus;
frames that disagree with it by more than ``max_rms_px`` are rejected; the rest go into one pycolmap
bundle adjustment of the camera pose (and, optionally, focal lengths and principal point).
"""

from __future__ import annotations

import numpy as np

from raydata.calib.apriltag import (
    TagLayout,
    cam_from_world_candidates,
    detections_by_frame,
    world_from_tag_points,
)
from raydata.calib.errors import DetectionError
from raydata.calib.images import check_image_sizes
from raydata.calib.pnp import frame_rms, refine_pose, rms_px
from raydata.calib.refine import bundle_adjust, stack_observations
from raydata.calib.result import CalibrationResult, FrameObservation
from raydata.geometry import Distortion

__all__ = ["calibrate_static_camera"]


def calibrate_static_camera(
    frames: list[tuple[str, np.ndarray]],
    layout: TagLayout,
    K: np.ndarray,
    distortion: Distortion | None,
    *,
    camera: str = "camera",
    refine_intrinsics: bool = False,
    max_rms_px: float = 3.0,
    corner_refinement: str = "apriltag",
) -> CalibrationResult:
    """``cam_from_world`` of a static camera from frames ``[(name, image)]`` of tags in ``layout``."""
    layout.require_poses("a static camera calibration (--apriltag without robot poses)")
    height, width = check_image_sizes(frames)
    found, rejected = detections_by_frame(frames, layout, corner_refinement)
    observations: list[FrameObservation] = []
    poses: list[np.ndarray] = []
    for name, dets in found.items():
        uv, xyz, ids = world_from_tag_points(layout, dets)
        guesses = cam_from_world_candidates(layout, dets, K, distortion)
        best = min(guesses, key=lambda T: frame_rms(K, distortion, T, xyz, uv))
        pose = refine_pose(K, distortion, best, xyz, uv)
        rms = frame_rms(K, distortion, pose, xyz, uv)
        if not np.isfinite(rms) or rms > max_rms_px:
            rejected[name] = f"per-frame PnP rms {rms:.2f} px > {max_rms_px} px (bad detection?)"
            continue
        observations.append(FrameObservation(name, uv, xyz, ids))
        poses.append(pose)
    if not observations:
        raise DetectionError(f"no frame gives a consistent tag pose: {rejected}")

    def rms_under(T: np.ndarray) -> np.ndarray:
        return np.array([frame_rms(K, distortion, T, o.object_points, o.image_points) for o in observations])

    consensus = min(poses, key=lambda T: float(np.median(rms_under(T))))
    used = []
    for o, r in zip(observations, rms_under(consensus)):
        if r <= max_rms_px:
            used.append(o)
        else:
            rejected[o.name] = f"rms {r:.2f} px under the consensus pose > {max_rms_px} px (camera or tag moved?)"
    for attempt in range(2):  # refine, drop frames the refined pose no longer explains, refine again
        obs, points = stack_observations(used)
        result = bundle_adjust(K, distortion, (height, width), obs, points, np.broadcast_to(np.eye(4), (len(used), 4, 4)),
                               consensus, refine_points=False, refine_intrinsics=refine_intrinsics)
        reprojected = {o.name: result.reprojected_px[obs.frame_index == i] for i, o in enumerate(used)}
        per_frame = {o.name: rms_px(reprojected[o.name], o.image_points) for o in used}
        keep = [o for o in used if per_frame[o.name] <= max_rms_px]
        # The last pass keeps its frames: rejecting one there would report a pose it still shaped.
        if len(keep) == len(used) or not keep or attempt == 1:
            break
        for o in used:
            if per_frame[o.name] > max_rms_px:
                rejected[o.name] = f"rms {per_frame[o.name]:.2f} px after refinement > {max_rms_px} px"
        used = keep
    return CalibrationResult(
        camera=camera, method="apriltag-static", height=height, width=width, K=result.K,
        distortion=result.distortion, reprojection_rms_px=result.rms_after_px, observations=used,
        reprojected_px=reprojected, frames_rejected=rejected, cam_from_world=result.cam_from_rig,
        rms_before_refinement_px=result.rms_before_px,
        refinement="pycolmap bundle adjustment (pose" + (", focal lengths, principal point)" if refine_intrinsics else ")"),
        extra={"tag_family": layout.family, "tags_seen": sorted({int(i) // 4 for o in used for i in o.ids})},
    )
