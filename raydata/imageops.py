"""Image + intrinsics operations that must stay consistent with each other.

Resizing an image without updating its K is the classic ray-map bug, so the two happen in one call
here, with K updated by :func:`raydata.geometry.crop_resize_intrinsics` (the same maths as
``cv2.resize``: pixel centres at integer coordinates).
"""

from __future__ import annotations

import cv2
import numpy as np

from raydata.geometry import center_crop_box, crop_resize_intrinsics

#: Largest stored image side: an 8192x8192 RGB frame is 200 MB, and frames are written in batches.
MAX_IMAGE_SIDE = 8192
#: Warn when the centre crop keeps less than this fraction of the source's width or height.
MIN_KEPT_FRACTION = 0.5
#: Warn when resizing enlarges the kept crop by more than this factor.
MAX_UPSCALE = 2.0


def size_problem(size: object, patch_size: int | None = None) -> str | None:
    """Why ``size = (H, W)`` cannot be a stored image size (``None`` if it can); with ``patch_size``,
    also when the ray-map patches do not tile it (checked before any input is read, as every
    recording or demo would otherwise fail alike after its work was done)."""
    if size is None:
        return None
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in size)):
        return f"image size must be (height, width) integers, got {size!r}"
    if not all(0 < v <= MAX_IMAGE_SIDE for v in size):
        return f"image size {size[0]}x{size[1]}: each side must be between 1 and {MAX_IMAGE_SIDE} pixels"
    if patch_size is not None and (size[0] % patch_size or size[1] % patch_size):
        return (f"image size {size[0]}x{size[1]} is not divisible by patch size {patch_size}; "
                "pick a --size that is a multiple of --patch-size")
    return None


def crop_warning(src_hw: tuple[int, int], size: tuple[int, int] | None) -> str | None:
    """A warning when :func:`crop_resize` from ``src_hw`` to ``size`` throws most of the image away
    (keeps under :data:`MIN_KEPT_FRACTION` of a side) or enlarges it more than :data:`MAX_UPSCALE` times."""
    if size is None or tuple(src_hw) == tuple(size):
        return None
    _, _, w, h = center_crop_box(src_hw, size)
    kept = min(w / src_hw[1], h / src_hw[0])
    upscale = size[0] / h
    notes = []
    if kept < MIN_KEPT_FRACTION:
        side = "width" if w / src_hw[1] < h / src_hw[0] else "height"
        notes.append(f"the centre crop keeps {kept:.0%} of the {side}")
    if upscale > MAX_UPSCALE:
        notes.append(f"the crop is enlarged {upscale:.1f}x")
    if not notes:
        return None
    return (f"images of {src_hw[0]}x{src_hw[1]} (HxW) stored as {size[0]}x{size[1]}: {' and '.join(notes)} "
            f"(a --size with the source's aspect ratio keeps the whole view)")


def crop_resize(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Centre-crop ``image`` to the aspect of ``size = (H, W)`` and resize to it (``None`` keeps it).

    Downscaling uses area averaging (alias-free); upscaling bilinear.
    """
    if size is None or image.shape[:2] == tuple(size):
        return image
    x0, y0, w, h = center_crop_box(image.shape[:2], size)
    crop = image[y0 : y0 + h, x0 : x0 + w]
    interp = cv2.INTER_AREA if size[0] < h else cv2.INTER_LINEAR
    return cv2.resize(crop, (size[1], size[0]), interpolation=interp)


def stored_intrinsics(K: np.ndarray, src_hw: tuple[int, int], size: tuple[int, int] | None) -> np.ndarray:
    """K of images of ``src_hw`` after :func:`crop_resize` to ``size``."""
    if size is None or tuple(src_hw) == tuple(size):
        return np.asarray(K, dtype=np.float64)
    return crop_resize_intrinsics(K, src_hw, size)[0]
