"""Mode 1: a static camera from tags with known world poses.

Per frame: every detected tag gives IPPE_SQUARE ``cam_from_world`` guesses; the guess that best
explains all the frame's tags is refined with Levenberg-Marquardt (cv2.solvePnPRefineLM). Across
frames: the consensus is the frame pose under which the most frames stay within ``max_rms_px``
(ties: the smallest total rms of those frames, so of two frames that disagree the better one wins);
frames it does not explain are rejected; the rest go into one pycolmap bundle adjustment of the
camera pose (and, optionally, focal lengths and principal point). Frames above ``max_rms_px`` after
the adjustment are dropped and the rest adjusted again, until every frame used is within it; if
none is, the calibration fails rather than return a pose no frame supports.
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
from raydata.calib.refine import BundleAdjustOptions, bundle_adjust, stack_observations
from raydata.calib.result import CalibrationResult, FrameObservation
from raydata.geometry import Distortion

__all__ = ["calibrate_static_camera"]


def _reasons(rejected: dict[str, str], limit: int = 5) -> str:
    """``name: why; ...`` of the first ``limit`` rejected frames (one line, however many there were)."""
    items = [f"{name}: {why}" for name, why in list(rejected.items())[:limit]]
    more = len(rejected) - limit
    return "; ".join(items) + (f"; and {more} more" if more > 0 else "")


def calibrate_static_camera(
    frames: list[tuple[str, np.ndarray]],
    layout: TagLayout,
    K: np.ndarray,
    distortion: Distortion | None,
    *,
    camera: str = "camera",
    refine_intrinsics: bool = False,
    max_rms_px: float = 3.0,
    corner_refinement: str = "combined",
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
        raise DetectionError(f"no frame gives a tag pose within --max-rms {max_rms_px} px: {_reasons(rejected)}")

    def rms_under(T: np.ndarray) -> np.ndarray:
        return np.array([frame_rms(K, distortion, T, o.object_points, o.image_points) for o in observations])

    def support(T: np.ndarray) -> tuple[int, float]:
        r = rms_under(T)
        inside = r <= max_rms_px
        return int(inside.sum()), -float(r[inside].sum())

    consensus = max(poses, key=support)
    used = []
    for o, r in zip(observations, rms_under(consensus), strict=True):
        if r <= max_rms_px:
            used.append(o)
        else:
            rejected[o.name] = f"rms {r:.2f} px under the consensus pose > {max_rms_px} px (camera or tag moved?)"
    while True:  # refine; drop the frames the refined pose does not explain; refine the rest again
        if not used:
            raise DetectionError(f"no frame stays within --max-rms {max_rms_px} px after refinement: "
                                 f"{_reasons(rejected)}")
        obs, points = stack_observations(used)
        result = bundle_adjust(K, distortion, (height, width), obs, points,
                               np.broadcast_to(np.eye(4), (len(used), 4, 4)),
                               consensus, BundleAdjustOptions(refine_points=False, refine_intrinsics=refine_intrinsics))
        reprojected = {o.name: result.reprojected_px[obs.frame_index == i] for i, o in enumerate(used)}
        per_frame = {o.name: rms_px(reprojected[o.name], o.image_points) for o in used}
        keep = [o for o in used if per_frame[o.name] <= max_rms_px]
        if len(keep) == len(used):
            break
        for o in used:
            if per_frame[o.name] > max_rms_px:
                rejected[o.name] = f"rms {per_frame[o.name]:.2f} px after refinement > {max_rms_px} px"
        used = keep  # strictly fewer frames each pass, so this ends
    return CalibrationResult(
        camera=camera, method="apriltag-static", height=height, width=width, K=result.K,
        distortion=result.distortion, reprojection_rms_px=result.rms_after_px, observations=used,
        reprojected_px=reprojected, frames_rejected=rejected, cam_from_world=result.cam_from_rig,
        rms_before_refinement_px=result.rms_before_px,
        refinement="pycolmap bundle adjustment (pose"
                   + (", focal lengths, principal point)" if refine_intrinsics else ")"),
        extra={"tag_family": layout.family, "tags_seen": sorted({int(i) // 4 for o in used for i in o.ids})},
    )
