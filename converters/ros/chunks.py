"""A bound on how far one compressed chunk of a recording may inflate.

MCAP files, ROS 1 bags and ROS 2 bags with MCAP storage keep messages in compressed chunks (zstd, lz4,
bz2). The libraries that read them inflate a chunk whole, and none takes a limit: mcap lets zstd
allocate the size the zstd frame declares (else the chunk header's ``uncompressed_size``, whatever it
claims) and inflates lz4 without any bound; rosbags inflates bz2, lz4 and zstd without one. A 64 KiB
chunk of zeros can therefore inflate to many GiB (a decompression bomb) and exhaust memory. Each chunk
is checked against :func:`raydata.limits.max_chunk_bytes` before the library inflates it: from the headers where the
library's own allocation is bounded by them (zstd in mcap), by inflating it in bounded pieces where
it is not (lz4 chunks large enough to reach the limit, bz2, zstd in rosbags).
"""

from __future__ import annotations

import bz2
import os
import struct
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import IO, Any

from raydata.errors import ConversionError
from raydata.limits import MAX_CHUNK_BYTES_ENV, max_chunk_bytes

_PIECE = 1 << 22  # inflate in pieces this large, so a refused chunk costs at most this much beyond the limit
_ZSTD_FRAME_HEADER_MAX = 18
_MCAP_CHUNK_FIXED = 40  # bytes of a Chunk record's fields besides its compression name and data
# An lz4 block inflates at most 255 bytes per input byte (each length byte adds at most 255), so a
# chunk whose compressed size times this is within the limit cannot exceed it: at the default limit
# real chunks (under 4 MiB) are neither read nor inflated twice when the recording is opened.
_LZ4_MAX_RATIO = 256


def _too_large(path: Path, offset: int, size: int | None, limit: int) -> ConversionError:
    inflated = f"{size:,}" if size is not None else f"more than {limit:,}"
    return ConversionError(f"{path}: chunk at byte {offset:,} decompresses to {inflated} bytes (> limit {limit:,}); "
                           f"a decompression bomb or a corrupt file ({MAX_CHUNK_BYTES_ENV} raises the limit)")


def _pieces(new: Callable[[], Any], data: bytes, *, streams: bool) -> Iterator[bytes]:
    """``data`` inflated by ``new()`` decompressors in pieces of at most ``_PIECE`` bytes. ``streams``:
    go on through concatenated streams as ``bz2.decompress`` does (``lz4.frame.decompress`` stops after one)."""
    first = True
    while True:
        d = new()
        try:
            yield d.decompress(data, _PIECE)
        except OSError:
            if first:
                raise
            return  # trailing bytes that are not a stream: bz2.decompress ignores them too
        while not d.eof and not d.needs_input:
            yield d.decompress(b"", _PIECE)
        if not d.eof:
            raise ValueError("compressed data ended before the end-of-stream marker was reached")
        data, first = d.unused_data, False
        if not streams or not data:
            return


def _lz4_pieces(data: bytes) -> Iterator[bytes]:
    import lz4.frame

    return _pieces(lz4.frame.LZ4FrameDecompressor, data, streams=False)


def _bz2_pieces(data: bytes) -> Iterator[bytes]:
    return _pieces(bz2.BZ2Decompressor, data, streams=True)


def _inflated_beyond(pieces: Iterator[bytes], limit: int) -> bool:
    total = 0
    for piece in pieces:
        total += len(piece)
        if total > limit:
            return True
    return False


# -- MCAP ------------------------------------------------------------------------------------------


def check_mcap_chunks(f: IO[bytes], path: Path, chunk_offsets: list[int] | None) -> None:
    """Refuse the first chunk that would inflate beyond the limit. ``chunk_offsets``: the summary's
    chunk index offsets (exactly the chunks mcap's seeking reader inflates), or ``None`` when mcap
    reads the file linearly; then its own stream reader walks the records, as it will when reading."""
    limit = max_chunk_bytes()
    size = os.fstat(f.fileno()).st_size
    position = f.tell()
    try:
        if chunk_offsets is not None:
            for offset in chunk_offsets:
                _check_indexed_chunk(f, path, offset, size, limit)
            return
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader

        f.seek(0)
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                # A chunk record holds its fields and nothing else, so it began this many bytes back.
                offset = f.tell() - 9 - _MCAP_CHUNK_FIXED - len(record.compression.encode()) - len(record.data)
                _check_chunk(path, offset, record.compression, record.uncompressed_size, record.data, limit)
    finally:
        f.seek(position)


def _check_indexed_chunk(f: IO[bytes], path: Path, offset: int, size: int, limit: int) -> None:
    """The Chunk record at ``offset`` read field by field as ``mcap.records.Chunk.read`` does, without
    loading its data unless the check needs it. Fields it cannot read are left for mcap to report."""
    f.seek(offset)
    head = f.read(9 + 32)  # mcap skips the opcode and length without looking, so this does too
    if len(head) < 9 + 32:
        return
    (uncompressed_size,) = struct.unpack_from("<Q", head, 9 + 16)
    (name_len,) = struct.unpack_from("<I", head, 9 + 28)
    if name_len > 64:
        return  # no compression has a name that long: mcap refuses it as unsupported
    name = f.read(name_len)
    data_len_bytes = f.read(8)
    if len(name) < name_len or len(data_len_bytes) < 8:
        return
    (data_len,) = struct.unpack("<Q", data_len_bytes)
    if data_len > size - f.tell():
        return  # runs past the end of the file: mcap reports it truncated
    compression = name.decode("utf-8", "replace")
    lz4_needed = compression == "lz4" and data_len * _LZ4_MAX_RATIO > limit
    data = f.read(_ZSTD_FRAME_HEADER_MAX if compression == "zstd" else data_len if lz4_needed else 0)
    _check_chunk(path, offset, compression, uncompressed_size, data, limit)


def _check_chunk(path: Path, offset: int, compression: str, uncompressed_size: int, data: bytes, limit: int) -> None:
    if compression == "zstd":
        # zstandard.decompress(data, uncompressed_size), as mcap calls it, allocates the first frame's
        # declared content size when it has one (and ignores the header's claim), else the claim;
        # the output never exceeds that allocation, so the headers bound it.
        import zstandard

        try:
            declared = zstandard.frame_content_size(data)
        except zstandard.ZstdError:
            declared = -1  # not a frame: mcap's call fails before inflating anything
        bound = declared if declared >= 0 else uncompressed_size
        if bound > limit:
            raise _too_large(path, offset, bound, limit)
    elif compression == "lz4":
        if uncompressed_size > limit:
            raise _too_large(path, offset, uncompressed_size, limit)
        if len(data) * _LZ4_MAX_RATIO <= limit:
            return
        try:
            beyond = _inflated_beyond(_lz4_pieces(data), limit)
        except (RuntimeError, ValueError, OSError):
            return  # damaged: mcap reports it when it reaches the chunk
        if beyond:
            raise _too_large(path, offset, None, limit)


# -- ROS 2 bags with MCAP storage (rosbags' own MCAP reader) -----------------------------------------


def _zstd_pieces(data: bytes) -> Iterator[bytes]:
    """Every frame, as ``compression.zstd.decompress`` (rosbags' call) inflates them."""
    import io

    import zstandard

    with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True) as r:
        while piece := r.read(_PIECE):
            yield piece


def check_rosbag2_mcap_chunks(storage: Any, path: Path) -> None:
    """Refuse the first indexed chunk of an open rosbags ``McapReader`` that inflates beyond the limit.
    rosbags reads a chunk where and as its index says (offset, compression, compressed size) and
    inflates it with no limit (zstd across all frames), checking the size only afterwards; so each
    is inflated here once in pieces, exactly those bytes, before rosbags may."""
    limit = max_chunk_bytes()
    pieces = {"zstd": _zstd_pieces, "lz4": _lz4_pieces}
    for chunk in storage.chunks:
        if chunk.compression not in pieces:
            continue  # uncompressed, or a compression rosbags refuses by itself
        if chunk.uncompressed_size > limit:
            raise _too_large(path, chunk.chunk_start_offset, chunk.uncompressed_size, limit)
        if chunk.compression == "lz4" and chunk.compressed_size * _LZ4_MAX_RATIO <= limit:
            continue
        storage.bio.seek(chunk.chunk_start_offset + 9 + _MCAP_CHUNK_FIXED + len(chunk.compression))
        data = storage.bio.read(chunk.compressed_size)
        try:
            beyond = _inflated_beyond(pieces[chunk.compression](data), limit)
        except Exception:  # noqa: BLE001  (damaged: rosbags reports it when it reaches the chunk)
            continue
        if beyond:
            raise _too_large(path, chunk.chunk_start_offset, None, limit)


# -- ROS 1 bags (rosbags) --------------------------------------------------------------------------


def bound_ros1_chunks(reader: Any, path: Path) -> None:
    """Give every compressed chunk of an open ``rosbags.rosbag1.Reader`` a decompressor that stops at
    the limit. rosbags keeps one ``Chunk(datasize, datapos, decompressor)`` per chunk position and
    inflates with ``chunk.decompressor(data)`` when a message needs it; its own decompressors
    (``bz2.decompress``, ``lz4.frame.decompress``) take no limit."""
    from rosbags.rosbag1.reader import decompressors

    limit = max_chunk_bytes()
    kinds: dict[int, Callable[[bytes], Iterator[bytes]] | None] = {
        id(fn): {"bz2": _bz2_pieces, "lz4": _lz4_pieces}.get(name) for name, fn in decompressors.items()}
    for pos, chunk in reader.chunks.items():
        if id(chunk.decompressor) not in kinds:
            raise ConversionError(f"{path}: chunk at byte {pos:,} uses a compression this reader cannot bound")
        pieces = kinds[id(chunk.decompressor)]
        if pieces is not None:
            reader.chunks[pos] = chunk._replace(decompressor=partial(_inflate_ros1, pieces, path, pos, limit))


def _inflate_ros1(pieces: Callable[[bytes], Iterator[bytes]], path: Path, pos: int, limit: int,
                  data: bytes) -> bytes:
    out = bytearray()
    for piece in pieces(data):
        out += piece
        if len(out) > limit:
            raise _too_large(path, pos, None, limit)
    return bytes(out)
