"""Image + intrinsics operations that must stay consistent with each other.

Resizing an image without updating its K is the classic ray-map bug, so the two happen in one call
here, with K updated by :func:`raydata.geometry.crop_resize_intrinsics` (the same maths as
``cv2.resize``: pixel centres at integer coordinates).
"""

from __future__ import annotations

import cv2
import numpy as np

from raydata.geometry import center_crop_box, crop_resize_intrinsics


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
