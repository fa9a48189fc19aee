"""Chunks that inflate beyond ``RAYDATA_MAX_CHUNK_BYTES`` (decompression bombs, lying chunk headers)
through the real ``raydata convert`` / ``raydata inspect``: exit 1, one line naming the file and the
chunk's byte offset, no store left behind, and memory that stays small however far the chunk inflates.

The limit is set low (64 KiB) so real recordings of the test scene (one chunk of about 300 KiB) stand
in for bombs; the bombs built by hand inflate to GiB from a few KiB and are refused at the default limit
or at 1 MiB. ROS 1 chunk headers carry no size rosbags reads, so only MCAP has lying headers to test.
"""

from __future__ import annotations

import io
import os
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import ros_fixtures as F
from test_convert_hostile import _run, _snapshot

LIMIT = 64 * 1024
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _scene(fmt: str, d: Path) -> tuple[Path, int, int | None]:
    """The test scene in format ``fmt``, the size its (first) chunk inflates to, and that chunk's
    byte offset where the error names it in the file given (``None`` for bags)."""
    events = F.scene_events()
    if fmt == "ros2_mcap_lz4":
        path = F.write_ros2_mcap(d / "rec.mcap", events, compression="lz4")
    elif fmt.startswith("ros1_bag_"):
        return F.write_ros1_bag(d / "rec.bag", events, compression=fmt.rsplit("_", 1)[1]), 0, None
    elif fmt == "ros2_bag_mcap_zstd":
        bag = F.write_ros2_bag(d / "bag", events, "mcap", zstd_chunks=True)
        return bag, _chunk_indexes(next(bag.glob("*.mcap")))[0].uncompressed_size, None
    else:
        path = F.write_recording(fmt.removesuffix("_no_summary"), d)
    index = _chunk_indexes(path)[0]
    if fmt.endswith("_no_summary"):
        # End the file right after the first chunk, without a summary, so mcap reads it linearly.
        path.write_bytes(path.read_bytes()[: index.chunk_start_offset + index.chunk_length] + _no_summary_end())
    return path, index.uncompressed_size, index.chunk_start_offset


def _no_summary_end() -> bytes:
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer

    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return b.end() + MCAP_MAGIC


def _chunk_indexes(path: Path) -> list[Any]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return list(summary.chunk_indexes)


def _refused(tmp_path: Path, rec: Path, inflated: str, limit: int, at: int | None = None) -> None:
    """``convert`` and ``inspect`` of ``rec`` each fail with the one line naming the chunk (at byte ``at``)."""
    want = f"decompresses to {inflated} bytes (> limit {limit:,})"
    if at is not None:
        want = f"chunk at byte {at:,} {want}"
    out = tmp_path / "out" / "o.zarr"
    before = _snapshot(rec.parent, out)
    res = _run(["convert", str(rec), "-o", str(out), "--size", "32x32"], tmp_path)
    text = res.stdout + res.stderr
    assert res.returncode == 1, text
    assert "Traceback" not in text, text
    failed = [line for line in res.stderr.splitlines() if line.startswith(("failed ", "error: "))]
    assert len(failed) == 1 and str(rec) in failed[0] and "chunk at byte " in failed[0] and want in failed[0], text
    assert not out.exists() and not (tmp_path / "out").exists()
    assert _snapshot(rec.parent, out) == before

    res = _run(["inspect", str(rec)], tmp_path)
    errors = [line for line in res.stderr.splitlines() if line.lower().startswith("error")]
    assert res.returncode == 1, res.stdout + res.stderr
    assert len(errors) == 1 and want in errors[0] and "Traceback" not in res.stdout + res.stderr, res.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fmt", ["ros2_mcap", "ros2_mcap_lz4", "ros1_mcap", "ros2_mcap_no_summary",
                                 "ros1_bag_lz4", "ros1_bag_bz2", "ros2_bag_mcap_zstd"])
def test_chunk_over_the_limit_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fmt: str) -> None:
    (tmp_path / "in").mkdir()
    rec, size, at = _scene(fmt, tmp_path / "in")
    assert _run(["inspect", str(rec)], tmp_path).returncode == 0  # the default limit reads it
    monkeypatch.setenv("RAYDATA_MAX_CHUNK_BYTES", str(LIMIT))
    # MCAP headers (zstd frames, chunk records) say the size before inflating; ROS 1 bags stop at the limit.
    inflated = f"more than {LIMIT:,}" if fmt.startswith("ros1_bag") else f"{size:,}"
    _refused(tmp_path, rec, inflated, LIMIT, at)


def _claim(rec: Path, claimed: int) -> int:
    """Make the first chunk's record and its index claim ``claimed`` bytes; returns the true size."""
    index = _chunk_indexes(rec)[0]
    data = bytearray(rec.read_bytes())
    struct.pack_into("<Q", data, index.chunk_start_offset + 9 + 16, claimed)  # Chunk: start, end, uncompressed_size
    # ChunkIndex: start, end, chunk_start_offset, chunk_length, message index offsets (u32 length + map),
    # message_index_length, compression, compressed_size, uncompressed_size.
    at = data.index(struct.pack("<QQQ", index.message_start_time, index.message_end_time, index.chunk_start_offset))
    (map_len,) = struct.unpack_from("<I", data, at + 32)
    at += 32 + 4 + map_len + 8 + 4 + len(index.compression) + 8
    assert struct.unpack_from("<Q", data, at)[0] == index.uncompressed_size
    struct.pack_into("<Q", data, at, claimed)
    rec.write_bytes(bytes(data))
    assert _chunk_indexes(rec)[0].uncompressed_size == claimed
    return int(index.uncompressed_size)


def test_zstd_chunk_header_claiming_less_than_it_inflates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """mcap gives zstd the frame's own content size and ignores the chunk's ``uncompressed_size``,
    so a chunk (and its index) claiming 1,000 bytes still inflates to the frame's 300 KB."""
    (tmp_path / "in").mkdir()
    rec = F.write_recording("ros2_mcap", tmp_path / "in")
    size = _claim(rec, 1000)
    assert size > LIMIT
    assert _run(["inspect", str(rec)], tmp_path).returncode == 0  # the lie alone is harmless: the frame bounds it
    monkeypatch.setenv("RAYDATA_MAX_CHUNK_BYTES", str(LIMIT))
    _refused(tmp_path, rec, f"{size:,}", LIMIT)


def test_ros2_bag_chunk_index_claiming_less_than_it_inflates(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """rosbags inflates what a chunk's index points at, all of it, and compares sizes only after:
    the chunk is refused from inflating it in pieces, not from its claim of 1,000 bytes."""
    (tmp_path / "in").mkdir()
    bag = F.write_ros2_bag(tmp_path / "in" / "bag", F.scene_events(), "mcap", zstd_chunks=True)
    assert _claim(next(bag.glob("*.mcap")), 1000) > LIMIT
    monkeypatch.setenv("RAYDATA_MAX_CHUNK_BYTES", str(LIMIT))
    _refused(tmp_path, bag, f"more than {LIMIT:,}", LIMIT)


# -- bombs built by hand ---------------------------------------------------------------------------


def _mcap_with_chunk(path: Path, compression: str, data: bytes, claimed: int) -> Path:
    """An MCAP of one chunk and no summary (so it is read linearly, as unfinished recordings are)."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, Header

    b = RecordBuilder()
    Header(profile="", library="bomb").write(b)
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0,
          uncompressed_crc=0, uncompressed_size=claimed).write(b)
    path.write_bytes(MCAP_MAGIC + b.end() + _no_summary_end())
    return path


def _zeros(compress: object, flush: object, n: int) -> bytes:
    out, block = io.BytesIO(), bytes(1 << 24)
    for _ in range(n >> 24):
        out.write(compress(block))  # type: ignore[operator]
    out.write(flush())  # type: ignore[operator]
    return out.getvalue()


def _zstd_bomb(path: Path, n: int, *, content_size: bool, claimed: int) -> Path:
    import zstandard

    c = zstandard.ZstdCompressor(write_content_size=content_size).compressobj(size=n if content_size else -1)
    return _mcap_with_chunk(path, "zstd", _zeros(c.compress, c.flush, n), claimed)


def _lz4_bomb(path: Path, n: int, claimed: int) -> Path:
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor()
    return _mcap_with_chunk(path, "lz4", c.begin() + _zeros(c.compress, c.flush, n), claimed)


def test_zstd_frame_without_a_size_and_a_huge_claim(tmp_path: Path) -> None:
    """Without a declared frame size mcap allocates what the chunk header claims: 1 TiB is refused
    from the header at the default limit (the library would fail to allocate, or take the machine)."""
    (tmp_path / "in").mkdir()
    rec = _zstd_bomb(tmp_path / "in" / "claim.mcap", 1 << 24, content_size=False, claimed=1 << 40)
    _refused(tmp_path, rec, f"{1 << 40:,}", 1 << 30)


# VmHWM, not getrusage's ru_maxrss: exec keeps the larger of the parent's and the child's peak in
# ru_maxrss, so under a long pytest run every child would report pytest's own RSS.
_PEAK_RSS = """
import sys
from raydata.cli import main
try:
    main(sys.argv[1:])
finally:
    with open("/proc/self/status") as f:
        hwm = next(line.split()[1] for line in f if line.startswith("VmHWM:"))
    print("peak_rss_kib", hwm, file=sys.stderr)
"""


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["zstd_declared_2GiB", "zstd_claimed_1GiB", "lz4_512MiB"])
def test_a_refused_bomb_costs_little_memory(tmp_path: Path, kind: str) -> None:
    """A few hundred KiB that inflate to GiB, refused by the real CLI in a child process whose peak
    RSS stays near that of any small inspect (well under what the chunk would inflate to)."""
    if kind == "zstd_declared_2GiB":  # the frame says 2 GiB (the chunk header claims 16 bytes)
        rec, env = _zstd_bomb(tmp_path / "z.mcap", 2 << 30, content_size=True, claimed=16), {}
    elif kind == "zstd_claimed_1GiB":  # no frame size; the header tells the truth, over a 1 MiB limit
        rec = _zstd_bomb(tmp_path / "z.mcap", 1 << 30, content_size=False, claimed=1 << 30)
        env = {"RAYDATA_MAX_CHUNK_BYTES": str(1 << 20)}
    else:  # lz4 ignores the header (16 bytes): only inflating in bounded pieces finds it
        rec, env = _lz4_bomb(tmp_path / "l.mcap", 512 << 20, claimed=16), {"RAYDATA_MAX_CHUNK_BYTES": str(1 << 20)}
    assert rec.stat().st_size < 4 << 20
    for command in (["inspect", str(rec)], ["convert", str(rec), "-o", str(tmp_path / "o.zarr")]):
        res = subprocess.run([sys.executable, "-c", _PEAK_RSS, *command], capture_output=True, text=True,
                             timeout=90, env={**os.environ, "OMP_NUM_THREADS": "1", **env})
        assert res.returncode == 1, res.stderr
        assert "decompresses to" in res.stderr and "Traceback" not in res.stderr, res.stderr
        peak_mib = int(res.stderr.rsplit("peak_rss_kib", 1)[1]) / 1024
        assert peak_mib < 400, (command[0], peak_mib)
        assert not (tmp_path / "o.zarr").exists()
        print(kind, command[0], f"peak RSS {peak_mib:.0f} MiB")


@pytest.mark.parametrize("block_size", ["BLOCKSIZE_MAX64KB", "BLOCKSIZE_MAX4MB"])
def test_lz4_inflates_no_further_than_the_ratio_the_check_skips_by(block_size: str) -> None:
    """Chunks whose compressed size times ``_LZ4_MAX_RATIO`` is within the limit are not inflated at
    open; zeros are lz4's best case, so if they inflated further a bomb could slip under the limit."""
    import lz4.frame

    from converters.ros.chunks import _LZ4_MAX_RATIO

    n = 64 << 20
    packed = lz4.frame.compress(bytes(n), block_size=getattr(lz4.frame, block_size), compression_level=16)
    assert n <= len(packed) * _LZ4_MAX_RATIO, n / len(packed)


def test_a_bad_limit_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = F.write_recording("ros2_mcap", tmp_path)
    monkeypatch.setenv("RAYDATA_MAX_CHUNK_BYTES", "1GiB")
    res = _run(["inspect", str(rec)], tmp_path)
    assert res.returncode == 1 and "RAYDATA_MAX_CHUNK_BYTES='1GiB': must be a positive whole number of bytes" \
        in res.stderr, res.stderr


# -- bombs in store chunks and HDF5 demos ----------------------------------------------------------

BOMB_SIDE = 10_000  # a 10000x10000 RGB frame: 300 MB of pixels from a ~0.3 MB PNG


def _png_bomb(side: int) -> bytes:
    """A valid PNG of ``side`` x ``side`` black RGB pixels, deflated row block by row block (never whole)."""
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    z, rows = zlib.compressobj(9), bytes(100 * (1 + 3 * side))  # 100 rows: filter byte 0, then black pixels
    idat = b"".join(z.compress(rows) for _ in range(side // 100)) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def _replace_inner_chunk(shard: Path, k: int, payload: bytes, per_shard: int) -> None:
    """Make inner chunk ``k`` of a zarr v3 shard (index at the end: (offset, nbytes) per chunk, crc32c)
    hold ``payload`` followed by its own crc32c, with a valid index checksum: only the content lies."""
    import google_crc32c
    import numpy as np

    data = shard.read_bytes()
    body = data[: -(per_shard * 16 + 4)]
    index = np.frombuffer(data[len(body):-4], "<u8").reshape(per_shard, 2).copy()
    chunk = payload + struct.pack("<I", google_crc32c.value(payload))
    index[k] = (len(body), len(chunk))
    raw = index.tobytes()
    shard.write_bytes(body + chunk + raw + struct.pack("<I", google_crc32c.value(raw)))


def _store_with_codec(path: Path, codec: str) -> Path:
    from raydata.store import StoreLayout
    from raydata.train.synthetic import make_store

    make_store(path, episodes=1, frames=8, size=32, layout=StoreLayout(rgb_codec=codec, frames_per_shard=8))
    return path


def _hostile_chunk(codec: str, shard: Path) -> bytes:
    """The inner chunk payload a hostile store holds for ``codec``: a real PNG bomb; a JPEG and a
    Blosc chunk whose headers declare more than their frame (their decoders allocate what is declared)."""
    import numpy as np

    if codec == "png":
        return _png_bomb(BOMB_SIDE)
    if codec == "jpeg":
        import simplejpeg

        jpeg = bytearray(simplejpeg.encode_jpeg(np.zeros((32, 32, 3), np.uint8), quality=90))
        sof = jpeg.index(b"\xff\xc0")
        struct.pack_into(">HH", jpeg, sof + 5, 60000, 60000)  # SOF0: precision, then height, width
        return bytes(jpeg)
    from numcodecs import blosc

    packed = bytearray(blosc.compress(bytes(32 * 32 * 3), b"lz4", 5, 0))
    struct.pack_into("<I", packed, 4, 1 << 31)  # nbytes: 2 GiB
    return bytes(packed)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("codec", ["png", "jpeg", "raw"])
def test_a_store_chunk_declaring_a_huge_frame_is_refused_before_decoding(tmp_path: Path, codec: str) -> None:
    """A chunk with a valid checksum whose header declares more than the array's frame: `validate` and
    the reader report it in one line naming the array and frame, and decode nothing first (peak RSS)."""
    store = _store_with_codec(tmp_path / "s.zarr", codec)
    cam = next(p.name for p in (store / "data" / "cameras").iterdir())
    rgb = f"data/cameras/{cam}/rgb"
    shard = store / rgb / "c" / "0" / "0" / "0" / "0"
    _replace_inner_chunk(shard, 5, _hostile_chunk(codec, shard), 8)
    read = _PEAK_RSS.replace("from raydata.cli import main", "from raydata.store import StoreReader").replace(
        "    main(sys.argv[1:])", "    StoreReader(sys.argv[1]).read(sys.argv[2], 0, 8)\n"
        "except Exception as exc:\n    print('error:', exc, file=sys.stderr)\n    sys.exit(1)")
    for how, code, args in (("validate", _PEAK_RSS, ["validate", str(store)]), ("read", read, [str(store), rgb])):
        res = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=90,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
        text = res.stdout + res.stderr
        assert res.returncode == 1 and "Traceback" not in text, text
        lines = [line for line in text.splitlines() if line.startswith("error") and rgb in line]
        assert len(lines) == 1 and "declares" in lines[0], text
        if how == "validate":
            assert "frame 5" in lines[0], lines
        peak_mib = int(re.findall(r"peak_rss_kib (\d+)", res.stderr)[-1]) / 1024
        assert peak_mib < 250, (how, peak_mib)  # the PNG alone would take 300 MB decoded
        print(codec, how, f"peak RSS {peak_mib:.0f} MiB")


def _robosuite_bomb(path: Path, rows: int, cols: int | None) -> Path:
    """A robomimic file whose ``states`` declare ``rows`` x ``cols`` float64 (the model's state size
    when None) in gzip chunks that are never written: a few kB on disk, read back as zeros."""
    import json

    import h5py

    from raydata.sim.env import default_model_xml
    from raydata.sim.modelxml import compile_model
    from raydata.sim.state import state_size

    xml = default_model_xml("Lift", "Panda")
    n = state_size(compile_model(xml)) if cols is None else cols
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": "Panda"}})
        demo = data.create_group("demo_0")
        demo.attrs["model_file"] = xml
        demo.create_dataset("states", shape=(rows, n), dtype="f8", chunks=(1024, n), compression="gzip")
        demo.create_dataset("actions", shape=(rows, 7), dtype="f8", chunks=(1024, 7), compression="gzip")
    return path


@pytest.mark.timeout(180)
@pytest.mark.parametrize("kind", ["rows_8GiB", "other_model_8GiB"])
def test_an_hdf5_demo_declaring_gigabytes_is_refused_before_reading(tmp_path: Path, kind: str) -> None:
    """`convert` of a robosuite file whose datasets declare 8 GiB (gzip chunks of zeros): one line naming
    the file and demo, exit 1, no store, and memory that stays far below what the datasets declare."""
    pytest.importorskip("robosuite")
    rows = (8 << 30) // 8 // (72 if kind == "rows_8GiB" else 1024)
    rec = _robosuite_bomb(tmp_path / "demo.hdf5", rows, None if kind == "rows_8GiB" else 1024)
    assert rec.stat().st_size < 1 << 20
    res = subprocess.run([sys.executable, "-c", _PEAK_RSS, "convert", str(rec), "-o", str(tmp_path / "o.zarr"),
                          "--size", "32x32"], capture_output=True, text=True, timeout=150,
                         env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    lines = [line for line in res.stderr.splitlines() if f"{rec}#demo_0" in line]
    want = "declares" if kind == "rows_8GiB" else "states have shape"
    assert len(lines) == 1 and want in lines[0], res.stderr
    peak_mib = int(res.stderr.rsplit("peak_rss_kib", 1)[1]) / 1024
    assert peak_mib < 1024, peak_mib  # 8 GiB declared; the interpreter, MuJoCo and robosuite take ~500 MiB
    assert not (tmp_path / "o.zarr").exists()
    print(kind, f"peak RSS {peak_mib:.0f} MiB")
