"""Updates of camera geometry in existing stores: new calibration, recomputed ray maps.

Every argument is checked before anything is written. On a local store an update is atomic: it is
made in a shadow copy of the store beside it (``.<name>.raydata-update``: a tree of hard links, so
only the arrays the update rewrites take new space), and the shadow is then swapped with the store
in one ``renameat2(RENAME_EXCHANGE)`` (Linux). A kill at any moment leaves the store as it was or as
the update made it, never a mix: the attrs (patch size, calibration) and the arrays they describe
change in the same step. The hard links are safe because zarr replaces a chunk by writing a new
file and renaming it over the old one, never by writing into it (pinned in tests/test_store_safety.py).

Where no atomic exchange exists (other kernels, filesystems without it), the swap is two renames:
a kill between them leaves the previous version at ``.<name>.raydata-old`` and no store, which the
next writer of that path (e.g. a rerun) puts back. Where hard links are impossible, and on object
stores (no rename at all), the update is made in place: a killed update leaves rays that
`raydata validate` reports as disagreeing with K and poses, and a rerun of the same command repairs
them (the attrs are written last, so a rerun sees the old patch size and rebuilds from K and poses).
"""

from __future__ import annotations

import copy
import ctypes
import errno
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from raydata.errors import StoreError, StoreInputError
from raydata.geometry import (
    Distortion,
    GeometryError,
    patch_rays,
    validate_intrinsics,
    validate_transform,
)
from raydata.store import binding
from raydata.store import format as fmt
from raydata.store.group import array_at, open_group
from raydata.store.lock import resolved_store_path
from raydata.store.spec import CameraMeta
from raydata.store.target import previous_path
from raydata.store.writer import StoreWriter
from raydata.urls import is_local

RAY_BLOCK_FRAMES = 4096

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def shadow_path(real: Path) -> Path:
    return real.parent / f".{real.name}.raydata-update"


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories; False where the kernel or filesystem cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # a libc without it (glibc < 2.28, musl < 1.2.? )
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise StoreError(f"{a}: cannot swap in the updated store: {os.strerror(err)}")


def _link_tree(src: Path, dst: Path) -> bool:
    """``dst`` as a copy of ``src`` made of hard links; False where the filesystem has none."""
    for dirpath, dirnames, filenames in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        (dst / rel).mkdir(exist_ok=True)
        for name in dirnames:
            if (Path(dirpath) / name).is_symlink():
                os.symlink(os.readlink(Path(dirpath) / name), dst / rel / name)
        for name in filenames:
            s = Path(dirpath) / name
            if s.is_symlink():
                os.symlink(os.readlink(s), dst / rel / name)
                continue
            try:
                os.link(s, dst / rel / name)
            except OSError as exc:
                if exc.errno in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP):
                    return False
                raise
    return True


@contextmanager
def _swapped(writer: StoreWriter) -> Iterator[None]:
    """Point ``writer`` at a shadow copy of its store for the block, then swap the copy in.

    On an exception the shadow is dropped and the store is untouched. Stores where no shadow can be
    made are updated in place (see the module docstring).
    """
    if not is_local(writer.url):
        yield
        return
    real = resolved_store_path(writer.url)
    shadow = shadow_path(real)
    shutil.rmtree(shadow, ignore_errors=True)  # a killed update's; we hold the lock
    if not _link_tree(real, shadow):
        shutil.rmtree(shadow, ignore_errors=True)
        yield
        return
    live_root, live_info = writer.root, copy.deepcopy(writer.info)
    try:
        writer.root = binding.bind(open_group(str(shadow), "r+"), writer.binding_record)
        yield
    except BaseException:
        writer.root, writer.info = live_root, live_info
        shutil.rmtree(shadow, ignore_errors=True)
        raise
    if not _exchange(real, shadow):
        old = previous_path(real)
        shutil.rmtree(old, ignore_errors=True)
        os.rename(real, old)
        os.rename(shadow, real)  # a kill before this line: recover_interrupted_swap puts `old` back
        os.rename(old, shadow)
    writer.root = binding.bind(open_group(writer.url, "r+", writer.storage_options), writer.binding_record)
    shutil.rmtree(shadow, ignore_errors=True)  # the previous version now


def _check_patch_size(url: str, patch_size: object) -> None:
    if patch_size is None:
        return
    if isinstance(patch_size, bool) or not isinstance(patch_size, (int, np.integer)) or patch_size <= 0:
        raise StoreInputError(f"{url}: patch size must be a positive integer, got {patch_size!r}")


def recompute_rays(
    url: str | os.PathLike[str],
    cameras: list[str] | None = None,
    patch_size: int | None = None,
    progress: Any = None,
    storage_options: dict[str, Any] | None = None,
) -> dict[str, int]:
    """Rewrite ``rays`` of calibrated cameras from their stored K and poses; returns frames per camera.

    The new arrays have the writer's current layout (compact rays, docs/format.md), so this also
    converts a store written with one exact frame per chunk.

    With ``patch_size`` the ray arrays are rebuilt at the new resolution and the attrs updated.
    ``cameras`` defaults to every calibrated camera; naming an unknown or uncalibrated one is an
    error. ``progress`` is called with the number of frames done after each block.
    """
    url = str(url)
    _check_patch_size(url, patch_size)
    with StoreWriter(url, storage_options=storage_options, create=False) as writer:
        known = writer.stored_cameras()
        names = list(dict.fromkeys(cameras)) if cameras else sorted(c for c in known if known[c].calibrated)
        plan: list[tuple[str, int]] = []
        for cam in names:  # every check before the first write
            c = known.get(cam)
            if c is None:
                raise StoreInputError(f"{url}: no camera {cam!r}; cameras are {sorted(known)}")
            if not c.calibrated:
                raise StoreInputError(f"{url}: camera {cam!r} is uncalibrated, so it has no rays (run `raydata "
                                      "calibrate`)")
            p = int(patch_size or c.patch_size)
            if c.height % p or c.width % p:
                raise StoreInputError(f"{url}: camera {cam} is {c.width}x{c.height}, not divisible by patch size {p}")
            plan.append((cam, p))
        with _swapped(writer):
            for cam, p in plan:
                c = known[cam]
                path = fmt.camera_array(cam, "rays")
                if path in writer.root:
                    del writer.root[path]  # a new array (in the shadow: only its links go)
                writer.ensure_array(path, (c.height // p, c.width // p, 6), np.float32, "image")
                _fill_rays(writer, cam, c.replace(patch_size=p), progress)
                writer.set_camera(cam, c.replace(patch_size=p))
            writer._write_info()  # last: in place (no shadow), a rerun still sees the old patch sizes
        return {cam: writer.num_frames for cam, _ in plan}


def _fill_rays(writer: StoreWriter, cam: str, c: CameraMeta, progress: Any) -> None:
    """Write ``cam``'s rays array from its stored K and poses with the camera model ``c``."""
    K_all = array_at(writer.root, fmt.camera_array(cam, "intrinsics"))
    T_all = array_at(writer.root, fmt.camera_array(cam, "cam_from_world"))
    rays = array_at(writer.root, fmt.camera_array(cam, "rays"))
    quantum = fmt.ray_quantum(rays)
    n = writer.num_frames
    # Every chunk is written, zeros included: a missing chunk is damage to `raydata validate`.
    with zarr.config.set({"array.write_empty_chunks": True}):
        for start in range(0, n, RAY_BLOCK_FRAMES):
            stop = min(n, start + RAY_BLOCK_FRAMES)
            block = patch_rays(np.asarray(K_all[start:stop]), np.asarray(T_all[start:stop]), c.height, c.width,
                               c.patch_size, c.distortion)
            problem = fmt.ray_range_problem(block) if quantum else None
            if problem:
                raise StoreInputError(f"{writer.url}: camera {cam}: {problem}")
            rays[start:stop] = fmt.quantize_rays(block, quantum)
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
    Everything is validated before anything is written, and on a local store the new K, poses,
    rays and attrs replace the old ones in one atomic swap.
    """
    url = str(url)
    with StoreWriter(url, storage_options=storage_options, create=False) as writer:
        c = writer.stored_camera(camera)
        if c is None:
            raise StoreInputError(f"{url}: no camera {camera!r}; cameras are {sorted(writer.stored_cameras())}")
        n = writer.num_frames
        try:
            K = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (n, 3, 3))
            T = np.broadcast_to(np.asarray(cam_from_world, dtype=np.float64), (n, 4, 4))
        except ValueError:
            raise StoreInputError(f"{url}: camera {camera}: intrinsics {np.shape(intrinsics)} / cam_from_world "
                                  f"{np.shape(cam_from_world)} do not fit {n} frames") from None
        try:
            validate_intrinsics(K.astype(np.float32).astype(np.float64), f"camera {camera} intrinsics")
            validate_transform(T, f"camera {camera} cam_from_world")
            if n:  # what only ray making checks (skew with distortion), before anything is written
                patch_rays(K[:1], T[:1], c.height, c.width, c.patch_size, distortion)
        except GeometryError as exc:
            raise StoreInputError(f"{url}: {exc}") from None
        with _swapped(writer), zarr.config.set({"array.write_empty_chunks": True}):
            writer.ensure_array(fmt.camera_array(camera, "intrinsics"), (3, 3), np.float32,
                                "lowdim")[:] = K.astype(np.float32)
            writer.ensure_array(fmt.camera_array(camera, "cam_from_world"), (4, 4), np.float64, "lowdim")[:] = T
            p = c.patch_size
            writer.ensure_array(fmt.camera_array(camera, "rays"), (c.height // p, c.width // p, 6), np.float32,
                                "image")
            c = c.replace(has_intrinsics=True, has_extrinsics=True, distortion=distortion, calibration=calibration)
            _fill_rays(writer, camera, c, None)
            writer.set_camera(camera, c)
            writer._write_info()  # last: in place (no shadow), the attrs never claim rays not yet written
