"""A small lossless image codec outside raydata (zlib over the pixels after a 12-byte header), for the
tests of the image codec table: registered at run time or through an entry point like a plugin's."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from raydata.store.codec_registry import ImageCodecOptions, ImageCodecSpec
from raydata.store.codecs import ImageCodec, check_declared_frame

ZARR_NAME = "tests.zlib"


@dataclass(frozen=True)
class ZlibFrameCodec(ImageCodec):
    """``tests.zlib``: each chunk is ``>III`` (height, width, channels), then the pixels deflated."""

    level: int = 6
    codec_name = ZARR_NAME

    def __init__(self, *, level: int = 6) -> None:
        object.__setattr__(self, "level", int(level))

    def to_dict(self) -> dict[str, Any]:
        return {"name": ZARR_NAME, "configuration": {"level": self.level}}

    def encode_frame(self, frame: np.ndarray) -> bytes:
        return struct.pack(">III", *frame.shape) + zlib.compress(frame.tobytes(), self.level)

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        raw = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
        h, w, c = struct.unpack(">III", raw[:12])
        check_declared_frame(ZARR_NAME, h, w, c, out.shape)
        out[...] = np.frombuffer(zlib.decompress(raw[12:], bufsize=out.nbytes), np.uint8).reshape(out.shape)


def _make(options: ImageCodecOptions) -> ZlibFrameCodec:
    return ZlibFrameCodec()


SPEC = ImageCodecSpec("zlib", "lossless, deflate", make=_make, zarr_codec=ZlibFrameCodec,
                      describe=lambda c: {"zlib_level": c.level})


def plugin_spec() -> ImageCodecSpec:
    """What an entry point may name instead of a spec: a function returning one (here under another name)."""
    return ImageCodecSpec("zlib2", "lossless, deflate", make=_make, zarr_codec=ZlibFrameCodec)
