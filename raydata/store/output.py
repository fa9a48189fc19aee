"""What a writing command asks of the store it writes: image size, ray patch size, image codecs, shard length.

One spec for every writer of camera stores (``raydata convert``, ``raydata sim collect``,
``raydata demo``, the synthetic generator), each default defined here once. The store's physical
layout (:class:`raydata.store.format.StoreLayout`) derives from it with
:meth:`StoreLayout.from_output <raydata.store.format.StoreLayout.from_output>`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from raydata.errors import StoreInputError
from raydata.geometry import DEFAULT_PATCH_SIZE as DEFAULT_PATCH_SIZE
from raydata.imageops import size_problem
from raydata.store.codecs import DEFAULT_AVIF_QUALITY, DEFAULT_JPEG_QUALITY, check_avif_quality, check_image_codec

#: Ray-map patch size (pixels per side of one pooled ray) of every writing command.
#: Camera image codec of the commands that write recordings (the bare writer keeps ``raw`` pixels).
DEFAULT_IMAGE_CODEC = "jpeg"
#: Frames per shard of image and ray arrays (one frame per inner chunk).
DEFAULT_FRAMES_PER_SHARD = 64


@dataclass(frozen=True)
class StoreOutput:
    """The stored images and rays of a writing command: checked when made, so a typo fails before any input is read.

    Attributes:
        size: ``(height, width)`` of stored images (centre crop + resize, K updated); ``None`` keeps
            the source's size (a simulator renders its default).
        patch_size: ray-map patch size; must tile ``size``.
        image_codec: codec of camera ``rgb`` arrays (a name of :func:`raydata.store.codec_registry.image_codec_names`).
        jpeg_quality: quality of ``jpeg`` arrays (1..100).
        avif_quality: quality of ``avif`` arrays (libavif's 0..100).
        camera_codecs: per-camera overrides of ``image_codec``, ``((camera, codec), ...)`` sorted by
            camera; a mapping is accepted and normalised.
        frames_per_shard: frames per shard of image and ray arrays.

    >>> StoreOutput(size=(64, 64), camera_codecs={"wrist": "png"}).codec_of("wrist")
    'png'
    """

    size: tuple[int, int] | None = None
    patch_size: int = DEFAULT_PATCH_SIZE
    image_codec: str = DEFAULT_IMAGE_CODEC
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    avif_quality: int = DEFAULT_AVIF_QUALITY
    camera_codecs: tuple[tuple[str, str], ...] = ()
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD

    def __post_init__(self) -> None:
        if isinstance(self.size, list):
            object.__setattr__(self, "size", tuple(self.size))
        object.__setattr__(self, "camera_codecs", _codec_pairs(self.camera_codecs))
        for name in ("patch_size", "frames_per_shard"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise StoreInputError(f"{name} must be a positive integer, got {value!r}")
        for cam, codec in [("", self.image_codec), *self.camera_codecs]:
            where = f"camera {cam}" if cam else ""
            check_image_codec(codec, self.jpeg_quality, where)
            if codec == "avif":
                check_avif_quality(self.avif_quality, where)
        # 100000x100000 would be an unallocatable image; a size the patches do not tile fails every episode alike.
        problem = size_problem(self.size, self.patch_size)
        if problem:
            raise StoreInputError(problem)

    def codec_of(self, camera: str) -> str:
        """The codec of ``camera``'s ``rgb`` array: its override, else :attr:`image_codec`."""
        return dict(self.camera_codecs).get(camera, self.image_codec)

    def unknown_cameras(self, cameras: list[str] | tuple[str, ...] | None) -> list[str]:
        """Cameras with a codec override that ``cameras`` (the cameras chosen) lacks, sorted; none when
        ``cameras`` is ``None`` (all cameras of each source)."""
        return sorted({cam for cam, _ in self.camera_codecs} - set(cameras)) if cameras else []


def _codec_pairs(value: Any) -> tuple[tuple[str, str], ...]:
    """``camera_codecs`` as sorted ``(camera, codec)`` pairs, from a mapping, pairs or ``None``."""
    if value is None:
        return ()
    try:
        pairs = value.items() if isinstance(value, Mapping) else value
        out = tuple(sorted((cam, codec) for cam, codec in pairs))
    except (TypeError, ValueError):
        raise StoreInputError(f"camera_codecs must map camera names to codecs, got {value!r}") from None
    if not all(isinstance(cam, str) and isinstance(codec, str) for cam, codec in out):
        raise StoreInputError(f"camera_codecs must map camera names to codecs, got {value!r}")
    return out
