"""Image codecs of camera ``rgb`` arrays, as registered zarr v3 codecs, and batched frame reads.

A camera's ``rgb`` array is sharded (64 frames per shard) with one frame per inner chunk; the inner
chunk's array-to-bytes codec is one of

- ``raydata.jpeg`` (``configuration: {quality, subsampling}``): each chunk is a baseline JPEG file
  (libjpeg-turbo through ``simplejpeg``, a 0.4 MB wheel, so a core install has it);
- ``raydata.png`` (``configuration: {level}``): each chunk is a PNG file (OpenCV, already core);
- zarr's own ``bytes`` codec followed by Blosc lz4 (``raw``: the exact pixels, today's default for
  non-camera sources).

Importing this module registers both codecs with zarr, and raydata's package metadata declares
them as ``zarr.codecs`` entry points, so plain ``zarr.open`` reads the arrays wherever raydata is
installed. docs/format.md shows how to read them without raydata.

:class:`FrameBatchReader` reads a sorted batch of frames of one sharded array with one index read
per shard and one ranged read per frame, and decodes each frame straight into the caller's buffer:
the streaming training loader pays zarr's per-call overhead neither per sample nor per frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.buffer import Buffer, NDBuffer, default_buffer_prototype
from zarr.core.common import JSON, parse_named_configuration

from raydata.errors import StoreError, StoreInputError

if TYPE_CHECKING:
    from typing import Self

    from zarr.core.array_spec import ArraySpec

#: ``--image-codec`` choices: the store codec of camera ``rgb`` arrays.
IMAGE_CODECS = ("jpeg", "png", "raw")
#: JPEG quality default: 256x256 corpus camera frames at q90 are 14x smaller than their pixels at
#: 43 dB PSNR (docs/format.md); q85 saves 20 % more bytes for 1.4 dB.
DEFAULT_JPEG_QUALITY = 90
DEFAULT_PNG_LEVEL = 3
JPEG_CODEC = "raydata.jpeg"
PNG_CODEC = "raydata.png"
_SUBSAMPLINGS = ("444", "422", "420")


def check_image_codec(codec: str, quality: int | None = None, where: str = "") -> tuple[str, int]:
    """``(codec, jpeg quality)`` validated, or one :class:`StoreInputError` line naming the problem."""
    prefix = f"{where}: " if where else ""
    if codec not in IMAGE_CODECS:
        raise StoreInputError(f"{prefix}unknown image codec {codec!r}; expected one of {', '.join(IMAGE_CODECS)}")
    q = DEFAULT_JPEG_QUALITY if quality is None else quality
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 1 <= q <= 100:
        raise StoreInputError(f"{prefix}JPEG quality must be an integer in 1..100, got {quality!r}")
    return codec, int(q)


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


class _ImageCodec(ArrayBytesCodec):
    """One uint8 frame per chunk <-> one image file."""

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
        """Decode one encoded frame into ``out`` (H, W, C) uint8, C-contiguous."""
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
class JpegCodec(_ImageCodec):
    """``raydata.jpeg``: each chunk is one baseline JPEG file (RGB, or grey for C = 1)."""

    quality: int = DEFAULT_JPEG_QUALITY
    subsampling: str = "444"
    codec_name = JPEG_CODEC

    def __init__(self, *, quality: int = DEFAULT_JPEG_QUALITY, subsampling: str = "444") -> None:
        check_image_codec("jpeg", quality)
        if subsampling not in _SUBSAMPLINGS:
            raise ValueError(f"{JPEG_CODEC}: subsampling must be one of {_SUBSAMPLINGS}, got {subsampling!r}")
        object.__setattr__(self, "quality", int(quality))
        object.__setattr__(self, "subsampling", subsampling)

    def to_dict(self) -> dict[str, JSON]:
        return {"name": JPEG_CODEC, "configuration": {"quality": self.quality, "subsampling": self.subsampling}}

    def encode_frame(self, frame: np.ndarray) -> bytes:
        sj = _simplejpeg()
        encoded: bytes
        if frame.shape[-1] == 1:
            encoded = sj.encode_jpeg(frame, quality=self.quality, colorspace="GRAY", colorsubsampling="Gray")
        else:
            encoded = sj.encode_jpeg(frame, quality=self.quality, colorspace="RGB", colorsubsampling=self.subsampling)
        return encoded

    def decode_into(self, data: bytes | memoryview | np.ndarray, out: np.ndarray) -> None:
        sj = _simplejpeg()
        buf = np.ascontiguousarray(data).data if isinstance(data, np.ndarray) else data
        got = sj.decode_jpeg(buf, colorspace="GRAY" if out.shape[-1] == 1 else "RGB", buffer=out)
        if got.shape[:2] != out.shape[:2]:
            raise ValueError(f"{JPEG_CODEC}: frame is {got.shape[1]}x{got.shape[0]}, the array's "
                             f"{out.shape[1]}x{out.shape[0]}")


@dataclass(frozen=True)
class PngCodec(_ImageCodec):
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
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if img is None or img.shape[:2] != out.shape[:2]:
            raise ValueError(f"{PNG_CODEC}: chunk is not a {out.shape[1]}x{out.shape[0]} PNG frame")
        out[...] = img.reshape(out.shape)


def register_codecs() -> None:
    """Register ``raydata.jpeg`` and ``raydata.png`` with zarr (also done on import of this module)."""
    zarr.registry.register_codec(JPEG_CODEC, JpegCodec)
    zarr.registry.register_codec(PNG_CODEC, PngCodec)


register_codecs()


def image_serializer(codec: str, quality: int | None = None) -> ArrayBytesCodec | None:
    """The inner-chunk array-to-bytes codec of ``codec``; None for ``raw`` (zarr's ``bytes``)."""
    codec, q = check_image_codec(codec, quality)
    if codec == "jpeg":
        return JpegCodec(quality=q)
    if codec == "png":
        return PngCodec()
    return None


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
    """``{"image_codec": "jpeg"|"png"|"raw", "jpeg_quality": q (jpeg only)}`` from the array's metadata."""
    inner = _inner_codecs(array)
    first = next((c for c in inner if isinstance(c, ArrayBytesCodec)), None)
    if isinstance(first, JpegCodec):
        return {"image_codec": "jpeg", "jpeg_quality": first.quality}
    if isinstance(first, PngCodec):
        return {"image_codec": "png"}
    return {"image_codec": "raw"}


_CODEC_PACKAGES = {JPEG_CODEC: "simplejpeg", PNG_CODEC: "opencv-python-headless"}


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
        if not inner or not isinstance(inner[0], (JpegCodec, PngCodec, BytesCodec)):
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
        image = isinstance(self._serializer, (JpegCodec, PngCodec))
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
                    blosc.decompress(data, out)  # raw pixels straight into the batch slot
                    return
                data = blosc.decompress(data)
        if isinstance(self._serializer, (JpegCodec, PngCodec)):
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
                self._decode(chunk, out[k])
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
    "DEFAULT_JPEG_QUALITY",
    "IMAGE_CODECS",
    "FrameBatchReader",
    "JpegCodec",
    "PngCodec",
    "array_codec",
    "check_image_codec",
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
