"""Image codecs of camera ``rgb`` arrays, as registered zarr v3 codecs, and batched frame reads.

A camera's ``rgb`` array is sharded (64 frames per shard) with one frame per inner chunk; the inner
chunk's array-to-bytes codec is one of

- ``raydata.jpeg`` (``configuration: {quality, subsampling}``): each chunk is a baseline JPEG file
  (libjpeg-turbo through ``simplejpeg``, a 0.4 MB wheel, so a core install has it);
- ``raydata.png`` (``configuration: {level}``): each chunk is a PNG file (OpenCV, already core);
- ``raydata.avif`` (``configuration: {quality, speed, subsampling}``): each chunk is an AVIF file, one
  AV1 intra frame (libavif through ``imagecodecs``, a 26 MB wheel: the ``avif`` extra);
- zarr's own ``bytes`` codec followed by Blosc lz4 (``raw``: the exact pixels, today's default for
  non-camera sources).

These four are the built-in rows (:data:`BUILTIN_CODECS`) of the image codec table,
:mod:`raydata.store.codec_registry`, where another codec (a subclass of :class:`ImageCodec`) is added
at run time or by another package's ``raydata.image_codecs`` entry point.

Importing this module registers the image codecs with zarr, and raydata's package metadata declares
them as ``zarr.codecs`` entry points, so plain ``zarr.open`` reads the arrays wherever raydata is
installed. docs/format.md shows how to read them without raydata, and how to add a codec.

:class:`FrameBatchReader` reads a sorted batch of frames of one sharded array with one index read
per shard and one ranged read per frame, and decodes each frame straight into the caller's buffer:
the streaming training loader pays zarr's per-call overhead neither per sample nor per frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import zarr
from zarr.abc.codec import ArrayBytesCodec
from zarr.codecs import BloscCodec, ZstdCodec
from zarr.core.buffer import Buffer, NDBuffer, default_buffer_prototype
from zarr.core.common import JSON, parse_named_configuration

from raydata.errors import StoreError, StoreInputError
from raydata.limits import MAX_CHUNK_BYTES_ENV, max_chunk_bytes
from raydata.store.codec_registry import (
    ImageCodecOptions,
    ImageCodecSpec,
    image_codec_spec,
    register_image_codec,
    spec_of_codec,
)

if TYPE_CHECKING:
    from typing import Self

    from zarr.core.array_spec import ArraySpec

#: JPEG quality default: 256x256 corpus camera frames at q90 are 14x smaller than their pixels at
#: 43 dB PSNR (docs/format.md); q85 saves 20 % more bytes for 1.4 dB.
DEFAULT_JPEG_QUALITY = 90
DEFAULT_PNG_LEVEL = 3
JPEG_CODEC = "raydata.jpeg"
PNG_CODEC = "raydata.png"
_SUBSAMPLINGS = ("444", "422", "420")


def check_jpeg_quality(quality: int | None, where: str = "") -> int:
    """JPEG quality (1..100, None: the default) validated, or one :class:`StoreInputError` line."""
    q = DEFAULT_JPEG_QUALITY if quality is None else quality
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 1 <= q <= 100:
        prefix = f"{where}: " if where else ""
        raise StoreInputError(f"{prefix}JPEG quality must be an integer in 1..100, got {quality!r}")
    return int(q)


def check_image_codec(codec: str, quality: int | None = None, where: str = "",
                      avif_quality: int | None = None) -> tuple[str, int]:
    """``(codec, jpeg quality)`` validated, or one :class:`StoreInputError` line naming the problem.

    ``codec`` is any name of the codec table (:func:`raydata.store.codec_registry.image_codec_names`);
    ``--jpeg-quality`` exists whatever the codec, so its value is checked for every codec. Writers call
    it before any work: ``avif`` without its package raises :class:`MissingDependencyError` here.
    """
    spec = image_codec_spec(codec, where)
    q = check_jpeg_quality(quality, where)
    spec.check(ImageCodecOptions(jpeg_quality=q, avif_quality=avif_quality), where)
    return codec, q


def _simplejpeg() -> Any:
    try:
        import simplejpeg
    except ImportError:
        raise StoreError("reading or writing a jpeg camera array needs simplejpeg: pip install simplejpeg") from None
    return simplejpeg


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise StoreError("reading or writing a png camera array needs OpenCV: pip install "
                         "opencv-python-headless") from None
    return cv2


def _frame_shape(shape: tuple[int, ...], name: str) -> tuple[int, int, int]:
    """(H, W, C) of a one-frame chunk ``(1, H, W, C)`` or ``(H, W, C)`` with C in {1, 3}."""
    lead = shape[:-3]
    if len(shape) < 3 or int(np.prod(lead, dtype=np.int64)) != 1 or shape[-1] not in (1, 3):
        raise ValueError(f"{name} encodes one (H, W, 1 or 3) uint8 frame per chunk, got chunk shape {shape}")
    return shape[-3], shape[-2], shape[-1]


# -- sizes declared before decoding (decompression bombs) -------------------------------------------

def check_declared_frame(codec: str, height: int, width: int, channels: int, out_shape: tuple[int, ...]) -> None:
    """Refuse, before any decoder runs, an image chunk whose header declares another frame than the array's.

    Decoders allocate what a file's header declares: a 0.4 MB PNG declaring 20000x20000 pixels takes
    1.2 GB before any comparison with the array's chunk shape could refuse it. Every image codec's
    ``decode_into`` therefore parses its header first (cheap, no pixel decoded) and calls this with
    the declared height, width and channels and ``out.shape`` (H, W, C); only then decodes.
    A new codec (e.g. ``raydata.avif``: the ``ispe`` box's width/height and the ``pixi`` box's
    channel count, or the decoder's own header/info call such as ``avif.Decoder`` parse without
    ``next_image``) does the same; see :func:`_png_header` and :func:`_jpeg_header` for the pattern.

    Raises:
        ValueError: one line ``codec: chunk declares a WxHxC image, the array's chunks are wxhxc``
            (the store readers and ``validate`` add the array and frame).
    """
    h, w, c = (int(v) for v in out_shape[-3:])
    if (int(height), int(width)) != (h, w) or not 1 <= int(channels) <= 4:
        raise ValueError(f"{codec}: chunk declares a {width}x{height}x{channels} image, the array's frames are "
                         f"{w}x{h}x{c} (a decompression bomb or a chunk of another array)")


def _head(data: bytes | memoryview | np.ndarray, n: int) -> bytes:
    """The first ``n`` bytes of an encoded chunk (any of the buffer types the readers hand over)."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)[:n].tobytes()
    return bytes(data[:n])


def _png_header(data: bytes | memoryview | np.ndarray) -> tuple[int, int, int]:
    """(height, width, channels) from a PNG's signature and IHDR chunk (which the format puts first)."""
    head = _head(data, 26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[8:16] != b"\x00\x00\x00\x0dIHDR":
        raise ValueError(f"{PNG_CODEC}: chunk is not a PNG file (no PNG signature and IHDR header)")
    width, height = struct.unpack(">II", head[16:24])
    channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(head[25], 0)  # by colour type; 0: not a PNG colour type
    return height, width, channels


def _jpeg_header(data: bytes | memoryview | np.ndarray) -> tuple[int, int, int]:
    """(height, width, channels) from a JPEG's frame header, without decoding a pixel."""
    try:
        height, width, colorspace, _ = _simplejpeg().decode_jpeg_header(data)
    except ValueError as exc:
        raise ValueError(f"{JPEG_CODEC}: chunk is not a JPEG file ({exc})") from None
    return height, width, {"Gray": 1, "CMYK": 4, "YCCK": 4}.get(colorspace, 3)


def check_blosc_header(data: bytes | memoryview | np.ndarray, most: int, exact: int | None = None) -> None:
    """Refuse a Blosc chunk whose header (its bytes 4-7: ``nbytes``) declares more than ``most`` bytes,
    or other than ``exact``; Blosc allocates that many before inflating."""
    head = _head(data, 16)
    if len(head) < 16:
        raise ValueError("blosc: chunk is shorter than a Blosc header")
    (nbytes,) = struct.unpack_from("<I", head, 4)
    if nbytes > most or (exact is not None and nbytes != exact):
        want = f"{exact:,}" if exact is not None else f"at most {most:,}"
        raise ValueError(f"blosc: chunk declares {nbytes:,} bytes, its chunk holds {want} (a decompression bomb "
                         f"or a chunk of another array; {MAX_CHUNK_BYTES_ENV} raises the limit)")


def _chunk_nbytes(spec: ArraySpec) -> int | None:
    """Bytes of one decoded chunk of ``spec``; None for variable-size items (strings)."""
    try:
        itemsize = int(np.dtype(spec.dtype.to_native_dtype()).itemsize)
    except (TypeError, AttributeError):
        return None
    if itemsize == 0 or np.dtype(spec.dtype.to_native_dtype()).kind in "OUSTV":
        return None
    return int(np.prod(spec.shape, dtype=np.int64)) * itemsize


def _bytes_bound(spec: ArraySpec) -> int:
    """The most bytes a bytes-to-bytes codec of a chunk of ``spec`` may inflate to: the decoded chunk
    (plus what an image encoder may add over raw pixels), and never more than the global limit."""
    limit = max_chunk_bytes(StoreInputError)
    n = _chunk_nbytes(spec)
    return limit if n is None else min(limit, n + n // 16 + 4096)


class BoundedBloscCodec(BloscCodec):
    """zarr's ``blosc`` codec, which first checks the size the chunk's Blosc header declares against
    the array's chunk shape (zarr and numcodecs allocate it unchecked)."""

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer:
        check_blosc_header(chunk_bytes.as_numpy_array(), _bytes_bound(chunk_spec))
        return await super()._decode_single(chunk_bytes, chunk_spec)


class BoundedZstdCodec(ZstdCodec):
    """zarr's ``zstd`` codec, which first checks the content size the frame header declares against
    the array's chunk shape; a frame that declares none would inflate without bound and is refused."""

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer:
        import zstandard  # numcodecs' zstd needs no import here; zstandard parses headers only

        data = chunk_bytes.as_numpy_array()
        try:
            size = zstandard.frame_content_size(_head(data, 18))
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: chunk is not a zstd frame ({exc})") from None
        most = _bytes_bound(chunk_spec)
        if size < 0 or size > most:
            declared = "no size" if size < 0 else f"{size:,} bytes"
            raise ValueError(f"zstd: chunk declares {declared}, its chunk holds at most {most:,} (a decompression "
                             f"bomb or a chunk of another array; {MAX_CHUNK_BYTES_ENV} raises the limit)")
        return await super()._decode_single(chunk_bytes, chunk_spec)


class ImageCodec(ArrayBytesCodec):
    """One uint8 frame per chunk <-> one image file: the base of every codec of the image codec table.

    A subclass names its zarr codec (``codec_name``, e.g. ``"raydata.png"``), implements
    :meth:`encode_frame`, :meth:`decode_into` and ``to_dict``, and is a frozen dataclass of its
    configuration (``from_dict`` passes the configuration to ``__init__``).
    """

    is_fixed_size = False
    codec_name = ""

    @classmethod
    def from_dict(cls, data: dict[str, JSON]) -> Self:
        _, config = parse_named_configuration(data, cls.codec_name, require_configuration=False)
        return cls(**(config or {}))

    def validate(self, *, shape: tuple[int, ...], dtype: Any, chunk_grid: Any) -> None:
        if np.dtype(dtype.to_native_dtype()) != np.uint8:
            raise ValueError(f"{self.codec_name} encodes uint8 frames, not {dtype}")

    def compute_encoded_size(self, input_byte_length: int, _chunk_spec: ArraySpec) -> int:
        raise NotImplementedError  # variable size: sharding stores each chunk's length in its index

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        """Decode one encoded frame into ``out`` (H, W, C) uint8, C-contiguous.

        Implementations parse the header first and call :func:`check_declared_frame` before decoding
        (the chunk is untrusted input: a header may declare any size).
        """
        raise NotImplementedError

    def encode_frame(self, frame: np.ndarray) -> bytes:
        raise NotImplementedError

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        h, w, c = _frame_shape(chunk_spec.shape, self.codec_name)
        out = np.empty((h, w, c), np.uint8)
        self.decode_into(chunk_bytes.as_numpy_array(), out)
        # numpy arrays are zarr's NDArrayLike at run time; its Protocol does not match numpy's stubs
        return chunk_spec.prototype.nd_buffer.from_ndarray_like(out.reshape(chunk_spec.shape))  # type: ignore[arg-type]

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        h, w, c = _frame_shape(chunk_spec.shape, self.codec_name)
        frame = np.ascontiguousarray(chunk_array.as_numpy_array().reshape(h, w, c))
        return chunk_spec.prototype.buffer.from_bytes(self.encode_frame(frame))


@dataclass(frozen=True)
class JpegCodec(ImageCodec):
    """``raydata.jpeg``: each chunk is one baseline JPEG file (RGB, or grey for C = 1)."""

    quality: int = DEFAULT_JPEG_QUALITY
    subsampling: str = "444"
    codec_name = JPEG_CODEC

    def __init__(self, *, quality: int = DEFAULT_JPEG_QUALITY, subsampling: str = "444") -> None:
        check_jpeg_quality(quality)
        if subsampling not in _SUBSAMPLINGS:
            raise ValueError(f"{JPEG_CODEC}: subsampling must be one of {_SUBSAMPLINGS}, got {subsampling!r}")
        object.__setattr__(self, "quality", int(quality))
        object.__setattr__(self, "subsampling", subsampling)

    def to_dict(self) -> dict[str, JSON]:
        return {"name": JPEG_CODEC, "configuration": {"quality": self.quality, "subsampling": self.subsampling}}

    def encode_frame(self, frame: np.ndarray) -> bytes:
        sj = _simplejpeg()
        if frame.shape[-1] == 1:
            encoded = sj.encode_jpeg(frame, quality=self.quality, colorspace="GRAY", colorsubsampling="Gray")
        else:
            encoded = sj.encode_jpeg(frame, quality=self.quality, colorspace="RGB", colorsubsampling=self.subsampling)
        return cast(bytes, encoded)  # simplejpeg ships no types

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        sj = _simplejpeg()
        buf = np.ascontiguousarray(data).data if isinstance(data, np.ndarray) else data
        check_declared_frame(JPEG_CODEC, *_jpeg_header(buf), out.shape)
        got = sj.decode_jpeg(buf, colorspace="GRAY" if out.shape[-1] == 1 else "RGB", buffer=out)
        if got.shape[:2] != out.shape[:2]:
            raise ValueError(f"{JPEG_CODEC}: frame is {got.shape[1]}x{got.shape[0]}, the array's "
                             f"{out.shape[1]}x{out.shape[0]}")


@dataclass(frozen=True)
class PngCodec(ImageCodec):
    """``raydata.png``: each chunk is one PNG file (lossless)."""

    level: int = DEFAULT_PNG_LEVEL
    codec_name = PNG_CODEC

    def __init__(self, *, level: int = DEFAULT_PNG_LEVEL) -> None:
        if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 9:
            raise ValueError(f"{PNG_CODEC}: level must be an integer in 0..9, got {level!r}")
        object.__setattr__(self, "level", level)

    def to_dict(self) -> dict[str, JSON]:
        return {"name": PNG_CODEC, "configuration": {"level": self.level}}

    def encode_frame(self, frame: np.ndarray) -> bytes:
        cv2 = _cv2()
        bgr = frame if frame.shape[-1] == 1 else frame[..., ::-1]
        ok, enc = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, self.level])
        if not ok:
            raise ValueError(f"{PNG_CODEC}: OpenCV could not encode a {frame.shape} frame")
        encoded: bytes = enc.tobytes()
        return encoded

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        cv2 = _cv2()
        flag = cv2.IMREAD_GRAYSCALE if out.shape[-1] == 1 else cv2.IMREAD_COLOR_RGB
        # The header first: OpenCV decodes whatever size it declares (and any format it recognises).
        check_declared_frame(PNG_CODEC, *_png_header(data), out.shape)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if img is None or img.shape[:2] != out.shape[:2]:
            raise ValueError(f"{PNG_CODEC}: chunk is not a {out.shape[1]}x{out.shape[0]} PNG frame")
        out[...] = img.reshape(out.shape)


#: ``--avif-quality`` default (libavif's 0..100 scale): on 128x128 robosuite frames 1.0x a LeRobot
#: AV1 video's bytes at a higher PSNR, every frame still one file (docs/format.md).
DEFAULT_AVIF_QUALITY = 60
#: libavif encoder speed (0 slowest .. 10 fastest), libavif's own default: speed 8 encodes ~2.4x
#: faster but loses 0.8 dB at the same bytes on 128x128 frames (docs/format.md).
DEFAULT_AVIF_SPEED = 6
AVIF_CODEC = "raydata.avif"
_AVIF_SUBSAMPLINGS = ("420", "444")


def check_avif_quality(quality: int | None, where: str = "") -> int:
    """AVIF quality (0..100) validated, or one :class:`StoreInputError` line naming the problem."""
    q = DEFAULT_AVIF_QUALITY if quality is None else quality
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 0 <= q <= 100:
        prefix = f"{where}: " if where else ""
        raise StoreInputError(f"{prefix}AVIF quality must be an integer in 0..100, got {quality!r}")
    return int(q)


def require_avif() -> Any:
    """imagecodecs with its AVIF codec (libavif: aom encoder, dav1d decoder), or one line naming the extra.

    Shorter than :func:`raydata.optional.require_package`'s line: a reader quotes it inside its own
    line naming the array and frames, which keeps 120 characters of a cause.
    """
    from raydata.errors import MissingDependencyError

    ic: Any
    try:
        import imagecodecs as ic
    except ImportError:
        ic = None
    if ic is None or not ic.AVIF.available:
        raise MissingDependencyError("an avif camera array needs imagecodecs (with AVIF): install the raydata[avif] "
                                     "extra")
    return ic


def _isobmff_boxes(buf: memoryview, start: int, end: int) -> list[tuple[bytes, int, int]]:
    """``(type, payload start, box end)`` of the boxes in ``buf[start:end]`` (ISO BMFF, AVIF's container)."""
    boxes = []
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack_from(">I4s", buf, pos)
        head = 8
        if size == 1 and pos + 16 <= end:
            (size,) = struct.unpack_from(">Q", buf, pos + 8)
            head = 16
        elif size == 0:
            size = end - pos
        if size < head or pos + size > end:
            raise ValueError(f"{AVIF_CODEC}: chunk is not an AVIF file (box {kind!r} overruns the chunk)")
        boxes.append((kind, pos + head, pos + size))
        pos += size
    return boxes


def _avif_header(data: bytes | memoryview | np.ndarray) -> tuple[int, int, int]:
    """(height, width, channels) an AVIF file declares (its ``ispe`` and ``pixi`` item properties),
    without decoding a pixel. Of several ``ispe`` (an alpha plane, a grid) the largest is returned,
    so any image larger than the array's frame is refused; an image sequence (``moov``) is refused."""
    buf = np.ascontiguousarray(data).data.cast("B") if isinstance(data, np.ndarray) else memoryview(data).cast("B")
    top = _isobmff_boxes(buf, 0, len(buf))
    kinds = [k for k, _, _ in top]
    if not top or kinds[0] != b"ftyp" or b"avif" not in bytes(buf[top[0][1]:top[0][2]]) or b"moov" in kinds:
        raise ValueError(f"{AVIF_CODEC}: chunk is not a single-image AVIF file")
    sizes: list[tuple[int, int]] = []
    channels = 3
    for kind, a, b in top:
        if kind != b"meta":
            continue
        for k1, a1, b1 in _isobmff_boxes(buf, a + 4, b):  # meta is a full box: 4 bytes of version and flags
            if k1 != b"iprp":
                continue
            for k2, a2, b2 in _isobmff_boxes(buf, a1, b1):
                if k2 != b"ipco":
                    continue
                for k3, a3, b3 in _isobmff_boxes(buf, a2, b2):
                    if k3 == b"ispe" and b3 - a3 >= 12:
                        w, h = struct.unpack_from(">II", buf, a3 + 4)
                        sizes.append((h, w))
                    elif k3 == b"pixi" and b3 - a3 >= 5:
                        channels = buf[a3 + 4]
    if not sizes:
        raise ValueError(f"{AVIF_CODEC}: chunk is not an AVIF file (no image size property)")
    h, w = max(sizes, key=lambda hw: hw[0] * hw[1])
    return h, w, channels


@dataclass(frozen=True)
class AvifCodec(ImageCodec):
    """``raydata.avif``: each chunk is one AVIF file, a single AV1 intra frame (YUV 4:2:0 or 4:4:4),
    through imagecodecs' libavif (aom encoder, dav1d decoder).

    Grey frames (C = 1) are stored as RGB with equal channels (a few bytes more than 4:0:0 would
    take: the chroma planes are flat) because imagecodecs encodes 4:0:0 losslessly whatever the quality.
    """

    quality: int = DEFAULT_AVIF_QUALITY
    speed: int = DEFAULT_AVIF_SPEED
    subsampling: str = "420"
    codec_name = AVIF_CODEC

    def __init__(self, *, quality: int = DEFAULT_AVIF_QUALITY, speed: int = DEFAULT_AVIF_SPEED,
                 subsampling: str = "420") -> None:
        check_avif_quality(quality, AVIF_CODEC)
        if isinstance(speed, bool) or not isinstance(speed, int) or not 0 <= speed <= 10:
            raise ValueError(f"{AVIF_CODEC}: speed must be an integer in 0..10, got {speed!r}")
        if subsampling not in _AVIF_SUBSAMPLINGS:
            raise ValueError(f"{AVIF_CODEC}: subsampling must be one of {_AVIF_SUBSAMPLINGS}, got {subsampling!r}")
        object.__setattr__(self, "quality", int(quality))
        object.__setattr__(self, "speed", speed)
        object.__setattr__(self, "subsampling", subsampling)

    def to_dict(self) -> dict[str, JSON]:
        return {"name": AVIF_CODEC,
                "configuration": {"quality": self.quality, "speed": self.speed, "subsampling": self.subsampling}}

    def encode_frame(self, frame: np.ndarray) -> bytes:
        ic = require_avif()
        rgb = np.repeat(frame, 3, axis=-1) if frame.shape[-1] == 1 else frame
        pixel_format = ic.AVIF.PIXEL_FORMAT.YUV420 if self.subsampling == "420" else ic.AVIF.PIXEL_FORMAT.YUV444
        # one thread: a frame this small gains nothing from more, and conversion runs one encoder per core
        encoded: bytes = ic.avif_encode(rgb, level=self.quality, speed=self.speed, pixelformat=pixel_format,
                                        numthreads=1)
        return encoded

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        ic = require_avif()
        h, w, c = _avif_header(data)
        check_declared_frame(AVIF_CODEC, h, w, c, out.shape)
        if c != 3:  # raydata writes RGB only (grey as equal channels): anything else is another writer's file
            raise ValueError(f"{AVIF_CODEC}: chunk declares {c} channels, raydata's AVIF frames have 3")
        rgb = out if out.shape[-1] == 3 else np.empty(out.shape[:-1] + (3,), np.uint8)
        try:
            ic.avif_decode(data, numthreads=1, out=rgb)
        except (RuntimeError, ValueError) as exc:  # imagecodecs.AvifError is a RuntimeError
            raise ValueError(f"{AVIF_CODEC}: chunk does not decode as a {w}x{h} RGB AVIF frame ({exc})") from None
        if rgb is not out:
            out[..., 0] = rgb[..., 1]  # green carries most of the luma; the channels are equal up to rounding


def _check_avif(options: ImageCodecOptions, where: str) -> None:
    check_avif_quality(options.avif_quality, where)
    require_avif()


# The built-in rows of the codec table (raydata.store.codec_registry), registered like any other codec.
BUILTIN_CODECS = (
    ImageCodecSpec("jpeg", "lossy, ~10-15x smaller", zarr_codec=JpegCodec,
                   make=lambda o: JpegCodec(quality=check_jpeg_quality(o.jpeg_quality)),
                   describe=lambda c: {"jpeg_quality": c.quality}),
    ImageCodecSpec("png", "lossless", zarr_codec=PngCodec, make=lambda o: PngCodec()),
    ImageCodecSpec("avif", "AV1 intra, ~3x smaller than jpeg", zarr_codec=AvifCodec,
                   make=lambda o: AvifCodec(quality=check_avif_quality(o.avif_quality)),
                   check=_check_avif, describe=lambda c: {"avif_quality": c.quality}, extra="avif"),
    ImageCodecSpec("raw", "exact pixels, Blosc", make=lambda o: None),
)


def register_codecs() -> None:
    """Register the built-in image codecs (``raydata.jpeg``, ``raydata.png``, ``raydata.avif``, ``raw``)
    in the codec table and with zarr (also done on import of this module), and make zarr read ``blosc``
    and ``zstd`` chunks through :class:`BoundedBloscCodec` and :class:`BoundedZstdCodec` (the same
    formats; their declared sizes checked before inflating)."""
    for spec in BUILTIN_CODECS:
        register_image_codec(spec, replace=True)
    for name, cls in (("blosc", BoundedBloscCodec), ("zstd", BoundedZstdCodec)):
        zarr.registry.register_codec(name, cls)
        zarr.config.set({f"codecs.{name}": f"{cls.__module__}.{cls.__qualname__}"})


register_codecs()


def image_serializer(codec: str, quality: int | None = None,
                     avif_quality: int | None = None) -> ArrayBytesCodec | None:
    """The inner-chunk array-to-bytes codec of ``codec``; None for zarr's ``bytes`` (``raw``).

    ``quality`` is JPEG's, ``avif_quality`` AVIF's (their scales differ).
    """
    codec, q = check_image_codec(codec, quality, avif_quality=avif_quality)
    return image_codec_spec(codec).make(ImageCodecOptions(jpeg_quality=q, avif_quality=avif_quality))


# -- describing arrays ------------------------------------------------------------------------------

def array_codecs(array: zarr.Array[Any]) -> tuple[Any, ...]:
    """The codec pipeline of a zarr v3 array (a v2 array has none here: empty)."""
    return tuple(getattr(array.metadata, "codecs", ()))


def _inner_codecs(array: zarr.Array[Any]) -> tuple[Any, ...]:
    """The codecs of one inner chunk (the sharding codec's), or the array's own when unsharded."""
    from zarr.codecs import ShardingCodec

    codecs = array_codecs(array)
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        return tuple(codecs[0].codecs)
    return tuple(codecs)


def array_codec(array: zarr.Array[Any]) -> dict[str, Any]:
    """``{"image_codec": name, ...}`` from the array's metadata: the codec table's name of its inner
    chunks' serializer and what that codec records (``jpeg_quality`` / ``avif_quality``); ``raw`` for bytes."""
    inner = _inner_codecs(array)
    first = next((c for c in inner if isinstance(c, ArrayBytesCodec)), None)
    spec = spec_of_codec(first) if isinstance(first, ImageCodec) else None
    if spec is None:
        return {"image_codec": "raw"}
    return {"image_codec": spec.name, **spec.describe(first)}


def unknown_codec_message(exc: BaseException) -> str | None:
    """One line for zarr's ``UnknownCodecError`` (an array names a codec this install lacks), else None."""
    from zarr.errors import UnknownCodecError

    if not isinstance(exc, UnknownCodecError):
        return None
    name = str(exc).split(":", 1)[-1].strip().strip("'\"")
    if name.startswith("raydata."):
        return (f"the store uses the zarr codec {name!r}, which this raydata does not provide: "
                "upgrade raydata (pip install -U raydata)")
    return f"the store uses the zarr codec {name!r}, which is not installed: install the package that provides it"


# -- batched frame reads ----------------------------------------------------------------------------

_EMPTY = np.uint64(2**64 - 1)


def _crc32c(data: bytes | memoryview) -> np.uint32:
    import google_crc32c  # a zarr dependency (its crc32c codec)

    return np.uint32(google_crc32c.value(data))


class FrameBatchReader:
    """Reads frames ``idx`` (any order; sorted batches read each shard's ranges forwards) of one
    sharded per-frame array into a caller's buffer.

    Per shard it reads the shard index once (cached for shards wholly below ``committed`` frames,
    whose bytes a writer no longer rewrites), then one byte range per frame; the frame is decoded by
    the inner codec straight into ``out[k]``. Local stores are read with ``os.pread``, other stores through the zarr
    store API with all ranges of a batch requested concurrently. Arrays whose inner codec chain it
    does not know (anything but raydata's image codecs, ``bytes``, Blosc and crc32c) fall back to
    one zarr orthogonal read per batch.
    """

    def __init__(self, array: zarr.Array[Any], committed: int | None = None) -> None:
        from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec

        self.array = array
        # Frames no writer rewrites: appends start at the committed end, so only shards wholly
        # below it are final (their index and open file may be kept).
        self._final_frames = array.shape[0] if committed is None else min(committed, array.shape[0])
        self.frame_shape = tuple(array.shape[1:])
        self.dtype = np.dtype(array.dtype)
        self._fast = False
        self._index_cache: dict[int, np.ndarray] = {}
        # Open files of full shards (a writer never rewrites those; a partial one may be replaced).
        self._fds: dict[str, int] = {}
        codecs = array_codecs(array)
        if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec):
            return
        sharding = codecs[0]
        if (tuple(sharding.chunk_shape) != (1,) + self.frame_shape
                or tuple(array.shards or array.chunks)[1:] != self.frame_shape):
            return
        index_codecs = tuple(sharding.index_codecs)
        if (sharding.index_location.value != "end" or len(index_codecs) != 2
                or not isinstance(index_codecs[0], BytesCodec)
                or getattr(index_codecs[0].endian, "value", "little") != "little"
                or not isinstance(index_codecs[1], Crc32cCodec)):
            return
        inner = tuple(sharding.codecs)
        if not inner or not isinstance(inner[0], (ImageCodec, BytesCodec)):
            return
        if isinstance(inner[0], BytesCodec) and self.dtype.itemsize > 1 and inner[0].endian is not None \
                and inner[0].endian.value != ("little" if self.dtype.byteorder in "<=|" else "big"):
            return
        self._bytes_codecs: list[Any] = []
        for c in inner[1:]:
            if isinstance(c, Crc32cCodec):
                self._bytes_codecs.append("crc32c")
            elif isinstance(c, BloscCodec):
                self._bytes_codecs.append("blosc")
            else:
                return
        self._serializer = inner[0]
        self.frames_per_shard = int((array.shards or array.chunks)[0])
        self._index_bytes = self.frames_per_shard * 16 + 4
        store = array.store_path.store
        self._store = store
        self._prefix = array.store_path.path
        root = getattr(store, "root", None)
        self._local_root = str(root) if root is not None and type(store).__name__ == "LocalStore" else None
        self._keys: dict[int, str] = {}
        self._fast = True

    @property
    def fast(self) -> bool:
        return self._fast

    def _key(self, shard: int) -> str:
        key = self._keys.get(shard)
        if key is None:
            key = self.array.metadata.encode_chunk_key((shard,) + (0,) * len(self.frame_shape))
            key = self._keys[shard] = f"{self._prefix}/{key}" if self._prefix else key
        return key

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown
            self.close()

    # raw byte access ------------------------------------------------------------------------
    def _read_local(self, key: str, ranges: list[tuple[int, int]] | None, keep: bool = False) -> list[bytes] | None:
        """Byte ranges of one local shard file (``None``: its index), or None if the file is absent."""
        fd = self._fds.get(key)
        cached = fd is not None
        if fd is None:
            try:
                fd = os.open(os.path.join(self._local_root, key), os.O_RDONLY)  # type: ignore[arg-type]
            except FileNotFoundError:
                return None
        try:
            if ranges is None:
                size = os.fstat(fd).st_size
                return [os.pread(fd, self._index_bytes, size - self._index_bytes)]
            return [os.pread(fd, n, off) for off, n in ranges]
        finally:
            if not cached:
                if keep and len(self._fds) < 512:
                    self._fds[key] = fd
                else:
                    os.close(fd)

    async def _get(self, key: str, byte_range: Any) -> bytes | None:
        buf = await self._store.get(key, prototype=default_buffer_prototype(), byte_range=byte_range)
        return None if buf is None else buf.to_bytes()

    def _parse_index(self, raw: bytes, key: str) -> np.ndarray:
        body, crc = raw[:-4], raw[-4:]
        if _crc32c(body).tobytes() != crc:
            raise StoreError(f"{self.array.path}: shard {key} has a damaged index (checksum mismatch)")
        return np.frombuffer(body, dtype="<u8").reshape(self.frames_per_shard, 2)

    def _indexes(self, shards: list[int]) -> dict[int, np.ndarray | None]:
        out: dict[int, np.ndarray | None] = {}
        todo = [s for s in shards if s not in self._index_cache]
        for s in shards:
            if s in self._index_cache:
                out[s] = self._index_cache[s]
        if todo:
            keys = [self._key(s) for s in todo]
            if self._local_root is not None:
                raws = [self._read_local(k, None) for k in keys]
                got = [None if r is None else r[0] for r in raws]
            else:
                from zarr.abc.store import SuffixByteRequest
                from zarr.core.sync import sync

                async def fetch() -> list[bytes | None]:
                    return await asyncio.gather(*(self._get(k, SuffixByteRequest(self._index_bytes)) for k in keys))
                got = sync(fetch())
            full_shards = self._final_frames // self.frames_per_shard
            for s, k, raw in zip(todo, keys, got, strict=True):
                index = None if raw is None else self._parse_index(raw, k)
                out[s] = index
                if index is not None and s < full_shards:
                    self._index_cache[s] = index
        return out

    # decoding -------------------------------------------------------------------------------
    def _decode(self, data: bytes | memoryview, out: np.ndarray) -> None:
        image = isinstance(self._serializer, ImageCodec)
        steps = self._bytes_codecs[::-1]  # undo the last-applied codec first
        for n, step in enumerate(steps):
            if step == "crc32c":
                view = memoryview(data)
                if _crc32c(view[:-4]).tobytes() != view[-4:]:
                    raise StoreError(f"{self.array.path}: a chunk fails its crc32c checksum")
                data = view[:-4]
            else:
                from numcodecs import blosc

                if n == len(steps) - 1 and not image:
                    check_blosc_header(data, out.nbytes, exact=out.nbytes)
                    blosc.decompress(data, out)  # raw pixels straight into the batch slot
                    return
                check_blosc_header(data, min(max_chunk_bytes(StoreInputError), out.nbytes + out.nbytes // 16 + 4096))
                data = blosc.decompress(data)
        if isinstance(self._serializer, ImageCodec):
            self._serializer.decode_into(data, out)
        else:
            out[...] = np.frombuffer(data, dtype=self.dtype).reshape(out.shape)

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Frames ``idx`` (any order, repeats allowed) into ``out`` (len(idx), *frame_shape)."""
        idx = np.asarray(idx, dtype=np.int64)
        if not self._fast:
            order = np.argsort(idx, kind="stable")
            out[order] = self.array.get_orthogonal_selection((idx[order],))
            return out
        fps = self.frames_per_shard
        shard_of = idx // fps
        shards = sorted(set(shard_of.tolist()))
        indexes = self._indexes(shards)
        full_shards = self._final_frames // fps
        datas: list[bytes | None] = [None] * len(idx)
        for s in shards:
            rows = np.flatnonzero(shard_of == s)
            index = indexes[s]
            entries = None if index is None else index[idx[rows] - s * fps]
            present = ([] if entries is None
                       else [k for k, e in zip(rows.tolist(), entries, strict=True) if e[0] != _EMPTY])
            if entries is None or len(present) < len(rows):
                missing = rows if entries is None else rows[entries[:, 0] == _EMPTY]
                out[missing] = self.array.fill_value or 0  # never-written chunks read as the fill value
            if not present:
                continue
            assert entries is not None  # present is empty without an index
            ranges = [(int(e[0]), int(e[1])) for e in entries if e[0] != _EMPTY]
            got = self._read_shard(s, ranges, keep=s < full_shards)
            for k, data in zip(present, got, strict=True):
                datas[k] = data
        for k, chunk in enumerate(datas):
            if chunk is not None:
                try:
                    self._decode(chunk, out[k])
                except ValueError as exc:  # a header or decoder refusing the chunk: name the frame
                    raise StoreError(f"{self.array.path}: frame {int(idx[k])}: chunk does not decode: {exc}") from None
        return out

    def _read_shard(self, shard: int, ranges: list[tuple[int, int]], keep: bool) -> list[bytes]:
        key = self._key(shard)
        if self._local_root is not None:
            got = self._read_local(key, ranges, keep)
        else:
            from zarr.abc.store import RangeByteRequest
            from zarr.core.sync import sync

            async def fetch() -> list[bytes | None]:
                return await asyncio.gather(*(self._get(key, RangeByteRequest(off, off + n)) for off, n in ranges))
            fetched = sync(fetch())
            got = [g for g in fetched if g is not None]
            if len(got) < len(fetched):
                got = None
        if got is None:
            raise StoreError(f"{self.array.path}: shard {key} disappeared while reading")
        return got

    def encoded(self, idx: np.ndarray) -> list[bytes]:
        """The stored inner chunks of frames ``idx`` (e.g. JPEG files followed by their crc32c), not decoded."""
        if not self._fast:
            raise StoreError(f"{self.array.path}: not a sharded one-frame-per-chunk array")
        idx = np.asarray(idx, dtype=np.int64)
        out = []
        for i in idx.tolist():
            s = i // self.frames_per_shard
            index = self._indexes([s])[s]
            if index is None or index[i - s * self.frames_per_shard][0] == _EMPTY:
                raise StoreError(f"{self.array.path}: frame {i} was never written")
            off, n = index[i - s * self.frames_per_shard]
            out.extend(self._read_shard(s, [(int(off), int(n))], keep=False))
        return out

    @property
    def serializer(self) -> Any:
        """The inner chunks' array-to-bytes codec (a :class:`JpegCodec`, :class:`PngCodec` or zarr's bytes)."""
        return self._serializer if self._fast else None

    @property
    def checksummed(self) -> bool:
        """Whether each inner chunk ends with a crc32c (the last of its bytes-to-bytes codecs)."""
        return self._fast and bool(self._bytes_codecs) and self._bytes_codecs[-1] == "crc32c"

    def read(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx),) + self.frame_shape, self.dtype)
        return self.read_into(idx, out)


__all__ = [
    "DEFAULT_AVIF_QUALITY",
    "BUILTIN_CODECS",
    "DEFAULT_JPEG_QUALITY",
    "AvifCodec",
    "FrameBatchReader",
    "ImageCodec",
    "JpegCodec",
    "PngCodec",
    "array_codec",
    "check_avif_quality",
    "require_avif",
    "check_image_codec",
    "check_jpeg_quality",
    "image_serializer",
    "register_codecs",
    "unknown_codec_message",
]


class IndexedFrames:
    """``obj[idx]`` (an int, a slice or an index array) for a batch reader of per-frame arrays that
    defines ``shape``, ``dtype`` and ``read_into(frames, out)``; the loaders' numpy-like face."""

    shape: tuple[int, ...]
    dtype: np.dtype[Any]

    def read_into(self, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __getitem__(self, idx: Any) -> np.ndarray:
        one = np.ndim(idx) == 0 and not isinstance(idx, slice)
        frames = np.arange(self.shape[0])[idx] if isinstance(idx, slice) else np.atleast_1d(np.asarray(idx, np.int64))
        out = np.empty((len(frames),) + self.shape[1:], self.dtype)
        self.read_into(frames, out)
        return out[0] if one else out
