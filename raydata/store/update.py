"""In-place updates of camera geometry: new calibration, recomputed ray maps.

Each chunk write is atomic, but an update as a whole is not: a killed update leaves some frames
with the new geometry and some with the old, which `raydata validate` reports (rays disagree with
K/pose) and a rerun of the same update repairs.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from raydata.errors import StoreError, StoreInputError
from raydata.geometry import Distortion, GeometryError, patch_rays, validate_intrinsics, validate_transform
from raydata.store import format as fmt
from raydata.store.writer import StoreWriter

RAY_BLOCK_FRAMES = 4096


def recompute_rays(
    url: str | os.PathLike[str],
    cameras: list[str] | None = None,
    patch_size: int | None = None,
    progress: Any = None,
    storage_options: dict[str, Any] | None = None,
) -> dict[str, int]:
    """Rewrite ``rays`` of calibrated cameras from their stored K and poses; returns frames per camera.

    With ``patch_size`` the ray arrays are recreated at the new resolution and the attrs updated.
    ``progress`` is called with the number of frames done after each block.
    """
    with StoreWriter(url, storage_options=storage_options) as writer:
        names = cameras or sorted(writer.info["cameras"])
        done: dict[str, int] = {}
        for cam in names:
            c = writer.info["cameras"].get(cam)
            if c is None:
                raise StoreError(f"{url}: no camera {cam!r}; cameras are {sorted(writer.info['cameras'])}")
            if not c["calibrated"]:
                continue
            p = patch_size or c["patch_size"]
            if c["height"] % p or c["width"] % p:
                raise StoreInputError(f"{url}: camera {cam} is {c['width']}x{c['height']}, not divisible by patch size {p}")
            path = fmt.camera_array(cam, "rays")
            tail = (c["height"] // p, c["width"] // p, 6)
            if path in writer.root and writer.root[path].shape[1:] != tail:
                del writer.root[path]
            rays = writer._array(path, tail, np.float32, "image")
            rays.resize((writer.num_frames,) + tail)
            _fill_rays(writer, cam, p, Distortion.from_dict(c.get("distortion")), progress)
            if c["patch_size"] != p:
                c["patch_size"] = p
                writer.write_attrs()
            done[cam] = writer.num_frames
        return done


def _fill_rays(writer: StoreWriter, cam: str, patch_size: int, distortion: Distortion | None, progress: Any) -> None:
    c = writer.info["cameras"][cam]
    K_all = writer.root[fmt.camera_array(cam, "intrinsics")]
    T_all = writer.root[fmt.camera_array(cam, "cam_from_world")]
    rays = writer.root[fmt.camera_array(cam, "rays")]
    n = writer.num_frames
    for start in range(0, n, RAY_BLOCK_FRAMES):
        stop = min(n, start + RAY_BLOCK_FRAMES)
        rays[start:stop] = patch_rays(K_all[start:stop], T_all[start:stop], c["height"], c["width"], patch_size, distortion)
        if progress is not None:
            progress(stop - start)


def set_camera_geometry(
    url: str | os.PathLike[str],
    camera: str,
    *,
    intrinsics: np.ndarray,
    cam_from_world: np.ndarray,
    distortion: Distortion | None,
    calibration: dict[str, Any],
    storage_options: dict[str, Any] | None = None,
) -> None:
    """Store a (new) calibration for every frame of ``camera`` and recompute its rays.

    ``intrinsics`` is ``(3, 3)`` or ``(N, 3, 3)``; ``cam_from_world`` is ``(4, 4)`` or ``(N, 4, 4)``.
    Everything is validated before anything is written.
    """
    with StoreWriter(url, storage_options=storage_options) as writer:
        c = writer.info["cameras"].get(camera)
        if c is None:
            raise StoreError(f"{url}: no camera {camera!r}; cameras are {sorted(writer.info['cameras'])}")
        n = writer.num_frames
        K = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (n, 3, 3))
        T = np.broadcast_to(np.asarray(cam_from_world, dtype=np.float64), (n, 4, 4))
        try:
            validate_intrinsics(K, f"camera {camera} intrinsics")
            validate_transform(T, f"camera {camera} cam_from_world")
            if n:  # what only ray making checks (skew with distortion), before anything is written
                patch_rays(K[:1], T[:1], c["height"], c["width"], c["patch_size"], distortion)
        except GeometryError as exc:
            raise StoreInputError(f"{url}: {exc}") from None
        writer._array(fmt.camera_array(camera, "intrinsics"), (3, 3), np.float32, "lowdim")[:] = K.astype(np.float32)
        writer._array(fmt.camera_array(camera, "cam_from_world"), (4, 4), np.float64, "lowdim")[:] = T
        c.update(
            has_intrinsics=True, has_extrinsics=True, calibrated=True,
            distortion=distortion.to_dict() if distortion else None,
            distortion_model=distortion.model if distortion else "none",
            calibration=calibration,
        )
        writer.write_attrs()
        p = c["patch_size"]
        writer._array(fmt.camera_array(camera, "rays"), (c["height"] // p, c["width"] // p, 6), np.float32, "image")
        _fill_rays(writer, camera, p, distortion, None)
