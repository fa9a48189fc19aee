"""Calibration image inputs: a folder of images, or a camera of a raydata store."""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from raydata.calib.errors import CalibrationError, DetectionError

__all__ = ["check_image_sizes", "load_image_folder", "load_store_camera", "to_gray"]

_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


def _natural_key(path: Path) -> list[object]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def load_image_folder(folder: str | os.PathLike[str], pattern: str = "*") -> list[tuple[str, np.ndarray]]:
    """``[(file name, RGB uint8 image)]`` of the images in ``folder``, in natural order (2 before 10)."""
    root = Path(folder)
    if not root.is_dir():
        raise CalibrationError(f"{root}: not a folder of images")
    paths = sorted((p for p in root.glob(pattern) if p.suffix.lower() in _EXTENSIONS), key=_natural_key)
    if not paths:
        raise DetectionError(f"{root}: no images ({', '.join(sorted(_EXTENSIONS))}) matching {pattern!r}")
    frames = []
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CalibrationError(f"{p}: cannot decode image")
        frames.append((p.name, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    return frames


def load_store_camera(url: str, camera: str, stride: int = 1) -> list[tuple[str, np.ndarray]]:
    """Frames of ``camera`` in a raydata store as ``[("frame N", RGB)]`` (every ``stride``-th frame)."""
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    reader = StoreReader(url)
    if camera not in reader.cameras:
        raise CalibrationError(f"{url}: no camera {camera!r}; cameras are {sorted(reader.cameras)}")
    path = fmt.camera_array(camera, "rgb")
    return [(f"frame {i}", np.asarray(reader.read(path, i, i + 1)[0])) for i in range(0, reader.num_frames, stride)]


def check_image_sizes(frames: list[tuple[str, np.ndarray]]) -> tuple[int, int]:
    """The common ``(height, width)`` of the frames; one error naming the odd ones out otherwise."""
    if not frames:
        raise DetectionError("no frames to calibrate from")
    sizes: dict[tuple[int, int], list[str]] = {}
    for name, image in frames:
        sizes.setdefault(tuple(image.shape[:2]), []).append(name)
    if len(sizes) > 1:
        common = max(sizes, key=lambda s: len(sizes[s]))
        odd = {f"{h}x{w}": names[:5] for (h, w), names in sizes.items() if (h, w) != common}
        raise CalibrationError(f"inconsistent image sizes: most frames are {common[0]}x{common[1]} (HxW) but {odd}")
    return next(iter(sizes))


def to_gray(image: np.ndarray) -> np.ndarray:
    """A grey ``uint8`` view of an RGB, RGBA or already grey image."""
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    return image
