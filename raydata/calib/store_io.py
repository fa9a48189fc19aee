"""Calibration against a raydata store: the K and end-effector poses it already holds, and a result
written back into it (``raydata calibrate --store S --camera C``)."""

from __future__ import annotations

import datetime
from typing import Any

import numpy as np

from raydata.calib.errors import CalibrationError
from raydata.calib.result import CalibrationResult
from raydata.geometry import Distortion, invert_transform

__all__ = ["store_ee_poses", "store_intrinsics", "write_store_calibration"]


def store_intrinsics(store: str, camera: str) -> tuple[np.ndarray, Distortion | None, str]:
    """The K and lens model ``camera`` already has in ``store``; one K for every frame (a zooming
    camera's per-frame K cannot stand for the whole calibration).

    Args:
        store: the store's URL or path.
        camera: the camera's name in it.

    Returns:
        ``(K (3, 3), distortion or None, where they came from)``.
    """
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    reader = StoreReader(store)
    info = reader.cameras.get(camera)
    if info is None:
        raise CalibrationError(f"{store}: no camera {camera!r}; cameras are {sorted(reader.cameras)}")
    if not info.has_intrinsics:
        raise CalibrationError(f"{store}: camera {camera} has no K; pass --intrinsics FILE (get one with "
                               "`raydata calibrate --board ...`)")
    K = np.asarray(reader.lowdim(fmt.camera_array(camera, "intrinsics")), dtype=np.float64).reshape(-1, 3, 3)
    if not np.allclose(K, K[0], rtol=1e-6, atol=1e-9):
        raise CalibrationError(f"{store}: camera {camera} has a K that changes over frames; pass --intrinsics FILE "
                               "with the one K to calibrate with")
    return K[0], info.distortion, f"{store} camera {camera} (the store's K)"


def store_ee_poses(store: str, key: str) -> np.ndarray:
    """``world_from_ee (N, 4, 4)`` of every store frame from state ``key``.

    Args:
        store: the store's URL or path.
        key: the state key, ``(N, 7)`` or ``(N, 16)`` (see :func:`raydata.calib.handeye.poses_from_state`).

    Returns:
        ``(N, 4, 4)`` poses, metres.
    """
    from raydata.calib.handeye import poses_from_state
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    reader = StoreReader(store)
    if key not in reader.state_keys:
        raise CalibrationError(f"{store}: no state key {key!r} for the end-effector pose; state keys are "
                               f"{reader.state_keys}")
    return poses_from_state(reader.lowdim(fmt.state_array(key)), f"{store}: {fmt.state_array(key)}")


def write_store_calibration(result: CalibrationResult, store: str, camera: str, world_from_ee: np.ndarray | None,
                            inputs: dict[str, Any]) -> None:
    """Set ``camera``'s K, distortion and per-frame pose in ``store`` from ``result`` (its rays recomputed).

    Args:
        result: the calibration.
        store: the store to write into.
        camera: the camera's name in it.
        world_from_ee: ``(N, 4, 4)`` every store frame's end-effector pose; an eye-in-hand result needs it.
        inputs: what the calibration was computed from, recorded with it (empty values left out).
    """
    from raydata.store import StoreReader, set_camera_geometry
    from raydata.store import format as fmt

    calibration: dict[str, Any] = {
        "method": result.method, "reprojection_rms_px": result.reprojection_rms_px,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "inputs": {k: v for k, v in inputs.items() if v}, "frames_used": len(result.frames_used),
    }
    if result.cam_from_world is not None:
        pose = result.cam_from_world
    elif result.cam_from_ee is not None:
        # A wrist camera moves with the arm: cam_from_world(t) = cam_from_ee @ ee_from_world(t) for
        # every frame, which needs the store's own end-effector poses (a poses file covers only the
        # calibration views); refuse rather than guess.
        if world_from_ee is None:
            raise CalibrationError(f"{store}: writing an eye-in-hand result needs every frame's end-effector pose: "
                                   "give --ee-pose-key STATE_KEY, or save it with -o and apply cam_from_ee when "
                                   "converting")
        pose = result.cam_from_ee @ invert_transform(world_from_ee)
        calibration["cam_from_ee"] = result.cam_from_ee.tolist()
    else:
        pose = StoreReader(store).lowdim(fmt.camera_array(camera, "cam_from_world"))
        calibration["extrinsics"] = "unchanged"
    set_camera_geometry(store, camera, intrinsics=result.K, cam_from_world=pose, distortion=result.distortion,
                        calibration=calibration)
